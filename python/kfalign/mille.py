"""Millepede-II interoperability: binary records, steering files, pede results.

``kfalign mille`` writes every fitted track as one Millepede-II record (the
C binary format that Mille.cc writes and pede reads), with a track model for
which pede, eliminating the local parameters of each record, obtains exactly
kfalign's normal equations b, M with multiple scattering (theory sections 3-4);
with a vertex constraint, every accepted vertex as one record of all its tracks,
so that pede obtains kfalign's vertex-constrained b, M (theory section 6).

Binary format (Millepede-II documentation: the ``Mille`` class, Mille.cc/Mille.h,
and the draft manual, section "Writing data files with Mille"; the layout read
by pede and tools/readMilleBinary.py). A file is a sequence of records, with no
file header and, for C files, no Fortran record markers. One record:

    int32  nwords                 = 2 n  (float variant) or -2 n (double variant)
    n      float32 | float64      the real array
    n      int32                  the integer array

in native byte order. The two arrays are read in pairs (real[i], int[i]):

    i = 0          0.0              0       (the record's error counter: zero)
    per measurement:
                   rMeas            0       the residual z = y - f
                   df/dq_j          j       local derivatives, j = 1..n_local, only the non-zero ones
                   sigma            0       the measurement's standard deviation (> 0)
                   df/dp_l          l       global derivatives, l = the global label (> 0), only non-zero
    special data (optional, once): (0.0, 0), (-n_special, 0), then n_special (float, int) pairs.

A measurement's derivatives are those of the model prediction f (not of the
residual): pede minimises sum (z - sum_j df/dq_j dq_j - sum_l df/dp_l dp_l)^2 / sigma^2
and its corrections dp are then kfalign's alignment step delta.

The track model of a record. Local parameters: the state at the first site
x_0 (D = 4: x, y, tx, ty; D = 5 in a field: + q/p), then, for every transport
s with non-zero process noise Q_s (x_{s+1} = F_s x_s + b_s + w_s,
cov(w_s) = Q_s), the kink parameters z_s with w_s = L_s z_s, L_s = U sqrt(lambda)
from the eigen-decomposition of Q_s (its non-zero eigenvalues; two for
multiple scattering), z_s ~ N(0, 1). So x_k = Phi_k x_0 + sum_{s<k} Phi_{k,s+1} L_s z_s
+ offsets and, for a hit row a at site k with measurement row h_a:

    rMeas = r_a = m_a - h_a . x_k          (the residual at the fitted track)
    df/dq  = h_a dx_k/dq                   (x_0 and the kinks before site k)
    sigma  = sqrt(V_a)
    df/dp  = -dr_a/dalpha                  (labels: the alignment parameters)

and every kink component is a pseudo-measurement y = 0 of its own local
parameter: rMeas = -z_s,i (z_s = L_s^+ (x_{s+1} - F_s x_s - b_s) at the fitted
states), df/dz_s,i = 1, sigma = 1, no globals. The records are written at the
fitted tracks: the local fit of each record gives zero corrections and its
chi2 is the track's chi2 (hits and kinks); then pede's reduced matrix
C_gg - C_gl C_ll^-1 C_lg is M = sum D^T V^-1 (V - H C H^T) V^-1 D and its
vector -b (the sign of pede's equations C p = g). Measurements come in the
order of the track's sites: the site's hit rows, then the kink after it.

With the kinks that move with their sensors (solver.gradient profile or marginal,
docs/theory.md 8.1), a hit row after a site s whose sensor a free parameter moves
along the track also has df/dp += -kappa_a dz_s/dalpha on those parameters:
kappa_a = -h_a . F_{k<-s+1} shift_s, the refitted residual's response to the kink
of s moved by dz (straight: shift_s = -theta_s, the fitted kink). pede then solves
profile: C_gg - C_gl C_ll^-1 C_lg = (D + K)^T V^-1 R V^-1 (D + K), kfalign's M.
The marginal correction (8.2) has no place in a record; vertex records carry D.

Global labels: the 1-based index of the free parameter in the order
kfalign.align uses (for each alignable not fixed, for each of its dofs; the
alignables of the geometry or the config). Fixed alignables (constraints.fix,
or fewer than cuts.min_hits hits on accepted tracks, as in kfalign.align)
have no labels and are left out of every file. Tracks: those kfalign.align
accumulates (fit status ok, chi2/ndf at most cuts.track_chi2_ndf, default the
adaptive max(10, 5 x median), at most cuts.track_chi2_ndf_ceiling); a track without alignment derivatives (all its
planes fixed) writes no record.

The vertex record (config ``vertex:``, or ``--vertex-constraint``). The tracks of
one (event, vertex) group (kfalign.align.vertex_groups: at least min_tracks, split
above max_tracks) whose vertex kfalign accepts (fit ok, chi2/ndf at most
vertex.max_chi2_ndf) are one record; tracks of rejected vertices are written alone,
as kfalign accumulates them (``det.vertex_model`` applies the same cuts). Each
track i has a reference site r_i (its site nearest the vertex: the first for tracks
leaving the vertex towards +z, the last for backward ones) and its reference state
p_i at z0 near the vertex: p_i = F_i x_{r_i} + sum_m G_m L_m z_m, with F_i the
transport to z0 and z_m the kinks of the material m crossed on the way (G_m its
transport to z0, L_m L_m^T = Q_m, the noise on the reference trajectory). The
vertex model p_i = h_i(v, q_i) (v the vertex position, q_i the slopes, and q/p in
a field, at the vertex) is linearised at the fitted vertex: p_i = p_i' + dh/dv dv
+ dh/dq dq_i. Local parameters, in this order: v (3), then per track q_i (2 or 3),
its material kinks z_m and its own kinks z_s. A track's x_0 is a linear function of
them: x_{r} = F^-1 (p_i - sum G_m L_m z_m) and, for r > 0, x_0 = Phi_r^-1 (x_r -
sum_{s<r} Phi_{r,s+1} L_s z_s) through the track's own transports. Its hit rows are
those of its track record with df/dq chained through x_0; every kink (own or
material) is a pseudo-measurement (y = 0, sigma 1) of its parameter. A beam spot
b adds two rows: residual W (b - v), df/dv = W, sigma 1, with W^T W the inverse of
its covariance (W = diag(1/sigma_x, 1/sigma_y) for kfalign's beam spot). The mass
constraint m^2(q) = M^2 is exact (a Lagrange constraint in kfalign's fit): it is
linearised at the fitted vertex, where it holds, g . dtheta = 0 (theta = v, q_1..),
and the theta component j with the largest |g_j| sigma_j is eliminated from the
local parameters (dtheta_j = -sum_{l != j} g_l dtheta_l / g_j): pede's local fit
then stays on the constraint surface, as kfalign's bordered fit does. The record is
written at the vertex-constrained solution (the local fit of the linear model from
the fitted tracks and vertex, moved into the residuals): the hit residuals are
kfalign's r', the local fit gives zero corrections, the record's chi2 is the
tracks' plus the vertex's, and the reduced C_gg - C_gl C_ll^-1 C_lg is kfalign's
vertex M (with H C' H^T including the blocks between tracks), -g its b.

Steering files (draft manual, "Text files"), beside the binary FILE (stem = FILE
without its extension): ``stem_steer.txt`` (``Cfiles``, the binary, the text
files, ``entries 1 1``: kfalign has already fixed parameters with too few hits,
``method inversion 1 0.001``, ``end``); ``stem_parameters.txt`` (``Parameter``,
then ``label 0.0 0.0 ! name.dof`` for every label: variable, initial value 0;
fixed parameters have no label and are omitted); ``stem_constraints.txt``
(each Lagrange constraint of the config/geometry, from
kfalign.moves.mode_constraints, as ``Constraint value`` and ``label factor``
lines, redundant ones dropped as kfalign.solve does; each survey penalty as
``Measurement value sigma`` and ``label 1.0``); ``stem_labels.json``
(``kfalign-mille-labels/1``: the parameters in label order and the start
deltas). Constraint and survey values are on the corrections: value minus the
start parameters (the records are written at the start geometry, pede's
initial values are 0). Run ``cd DIR && pede stem_steer.txt``; read the result
with ``read_pede_result`` and ``pede_deltas`` (total = compose(start, dp)).

API: ``MilleWriter`` (mille/special/end/kill, like Mille), ``read_mille``
(iterates the records of a file, each a list of ``MilleMeasurement``),
``track_record`` (the record of one ``det.track_model`` dict), ``vertex_record``
(of one ``det.vertex_model`` dict),
``write_mille`` (geometry + hits -> binary and steering files, ``MilleResult``),
``write_steering``, ``read_pede_result``, ``pede_deltas``, and for the CLI
``add_arguments`` / ``run``. Cost: about 0.4 ms per track (one core; the fits in
Rust, the records in numpy); a VELO track of 40 sites has about 80 local parameters.
``write_mille`` builds the records of all accepted vertices in Rust, in one call
(``Detector.vertex_records``; ``Detector.vertex_record`` for one vertex): the same linear
model as ``vertex_record`` here, which stays the reference, written at its minimum
without a local solve (the vertex fit with each track's states updated through its
global covariance: pede's local fit moves it by ~1e-9). A VELO vertex of 10-20 tracks
(about 290 local parameters, one core) costs about what kfalign's own accumulation of
it costs (0.9-1.2x, about 0.25 ms), where this module's ``vertex_record`` takes 12-18
ms (benchmarks/bench_mille.py).
"""
from __future__ import annotations

import copy
import json
import os
import sys
from dataclasses import dataclass, field
from typing import Iterator, NamedTuple, Optional, Sequence

import numpy as np

from .errors import InputError
from .geometry import DOFS, NDOF, Geometry

__all__ = [
    "MilleMeasurement",
    "MilleWriter",
    "MilleResult",
    "TrackRecord",
    "read_mille",
    "track_record",
    "VertexRecord",
    "vertex_record",
    "write_mille",
    "write_steering",
    "read_pede_result",
    "pede_deltas",
    "add_arguments",
    "run",
]

#: largest label pede accepts (31-bit positive integers)
MAX_LABEL = 2**31 - 1
#: an eigenvalue of Q_s below this fraction of its largest is not a kink direction
KINK_EIGEN_RTOL = 1e-10

LABELS_FORMAT = "kfalign-mille-labels/1"


class MilleMeasurement(NamedTuple):
    """One measurement of a record, as pede reads it."""

    residual: float  # rMeas, z = y - f
    sigma: float
    local_labels: np.ndarray  # int32, 1-based local parameter indices
    local_derivatives: np.ndarray  # df/dq of those
    global_labels: np.ndarray  # int32 global labels
    global_derivatives: np.ndarray  # df/dp of those

    def dense_local(self, n_local: int) -> np.ndarray:
        """The local derivatives as a dense (n_local,) vector."""
        out = np.zeros(n_local)
        out[np.asarray(self.local_labels, np.int64) - 1] = self.local_derivatives
        return out


# --------------------------------------------------------------------------------------
# the binary format
# --------------------------------------------------------------------------------------

def _real_dtype(double: bool):
    return np.dtype(np.float64 if double else np.float32)


def _encode(reals: np.ndarray, ints: np.ndarray, double: bool) -> bytes:
    """One record from its real and integer arrays (the leading zero pair included)."""
    n = len(reals)
    nwords = 2 * n
    if nwords > MAX_LABEL:
        raise ValueError(f"Mille record too long ({n} words)")
    head = np.array([-nwords if double else nwords], dtype=np.int32)
    return (head.tobytes() + np.ascontiguousarray(reals, dtype=_real_dtype(double)).tobytes()
            + np.ascontiguousarray(ints, dtype=np.int32).tobytes())


def _check_labels(labels, what: str, upper: int = MAX_LABEL) -> np.ndarray:
    lab = np.asarray(labels, dtype=np.int64).ravel()
    if lab.size and (lab.min() < 1 or lab.max() > upper):
        raise ValueError(f"Mille: {what} must be in 1..{upper}, got {lab.min()}..{lab.max()}")
    return lab.astype(np.int32)


class MilleWriter:
    """Writes Millepede-II C binary records, with the calls of Mille.cc.

    ``file``: a path (created/truncated) or a binary file object. ``double``:
    the double-precision variant (negative word count, float64 reals).
    ``write_zero``: keep zero derivatives (Mille's debugging option; pede is not
    tested with them). Use as a context manager or call close().
    """

    def __init__(self, file, double: bool = False, write_zero: bool = False):
        if hasattr(file, "write"):
            self._f = file
            self._own = False
        else:
            self._f = open(os.fspath(file), "wb")
            self._own = True
        self.double = bool(double)
        self.write_zero = bool(write_zero)
        self._dt = _real_dtype(self.double)
        self.n_records = 0
        self.n_bytes = 0
        self._kill()

    def _kill(self):
        self._reals: list = []
        self._ints: list = []
        self._n = 0
        self._special = False

    def mille(self, local_derivatives, global_derivatives=(), labels=(), residual: float = 0.0,
              sigma: float = 1.0) -> None:
        """Add a measurement: dense local derivatives (index i -> local label i + 1),
        global derivatives with their labels, the residual rMeas and sigma (> 0)."""
        dl = np.asarray(local_derivatives, dtype=float).ravel()
        self.add(residual, sigma, np.arange(1, dl.size + 1), dl, labels, global_derivatives)

    def add(self, residual: float, sigma: float, local_labels=(), local_derivatives=(), global_labels=(),
            global_derivatives=()) -> None:
        """Add a measurement with sparse local derivatives (1-based local labels)."""
        ll = _check_labels(local_labels, "local labels")
        ld = np.asarray(local_derivatives, dtype=float).ravel()
        gl = _check_labels(global_labels, "global labels")
        gd = np.asarray(global_derivatives, dtype=float).ravel()
        if ll.size != ld.size or gl.size != gd.size:
            raise ValueError("Mille: labels and derivatives differ in length")
        vals = np.concatenate([[residual, sigma], ld, gd])
        if not np.all(np.isfinite(vals)):
            raise ValueError("Mille: residual, sigma and derivatives must be finite")
        if not sigma > 0:
            raise ValueError(f"Mille: sigma must be > 0, got {sigma}")
        ldc = ld.astype(self._dt)
        gdc = gd.astype(self._dt)
        if not self.write_zero:  # as Mille: only non-zero derivatives (as stored)
            kl, kg = ldc != 0, gdc != 0
            ll, ldc, gl, gdc = ll[kl], ldc[kl], gl[kg], gdc[kg]
        self._reals += [np.array([residual], self._dt), ldc, np.array([sigma], self._dt), gdc]
        self._ints += [np.zeros(1, np.int32), ll, np.zeros(1, np.int32), gl]
        self._n += 1

    def special(self, floats, ints) -> None:
        """Special data (at most once per record): (0, 0), (-n, 0), then the n pairs."""
        f = np.asarray(floats, dtype=float).ravel()
        i = np.asarray(ints, dtype=np.int64).ravel()
        if f.size != i.size:
            raise ValueError("Mille.special: floats and ints differ in length")
        if f.size == 0:
            return
        if self._special:
            raise ValueError("Mille.special: special data already stored for this record")
        self._special = True
        self._reals += [np.array([0.0, -float(f.size)], self._dt), f.astype(self._dt)]
        self._ints += [np.zeros(2, np.int32), i.astype(np.int32)]

    def add_encoded(self, reals: np.ndarray, ints: np.ndarray) -> None:
        """Append already interleaved pairs (measurements built elsewhere, zeros already suppressed)."""
        self._reals.append(np.asarray(reals, self._dt))
        self._ints.append(np.asarray(ints, np.int32))
        self._n += 1

    def end(self) -> int:
        """Write the record (if anything was added); returns the bytes written."""
        if not self._reals:
            self._kill()
            return 0
        reals = np.concatenate([np.zeros(1, self._dt)] + self._reals)
        ints = np.concatenate([np.zeros(1, np.int32)] + self._ints)
        data = _encode(reals, ints, self.double)
        self._f.write(data)
        self.n_records += 1
        self.n_bytes += len(data)
        self._kill()
        return len(data)

    def write_record_bytes(self, data) -> int:
        """Write one whole record already encoded as pede reads it (its word count, reals
        and ints: what `Detector.vertex_records` returns); returns the bytes written."""
        if self._reals:
            raise ValueError("Mille: a record is open (call end() first)")
        data = memoryview(np.ascontiguousarray(data, np.uint8))
        self._f.write(data)
        self.n_records += 1
        self.n_bytes += data.nbytes
        return data.nbytes

    def kill(self) -> None:
        """Discard the measurements of the current record."""
        self._kill()

    def close(self) -> None:
        if self._own and not self._f.closed:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _decode(reals: np.ndarray, ints: np.ndarray, where: str) -> list:
    """The measurements of one record's arrays (pede's reading: groups separated by int 0)."""
    n = len(ints)
    out = []
    if n == 0:
        return out
    zeros = np.flatnonzero(ints == 0)
    # zero positions after the error-counter slot
    zpos = zeros[zeros > 0]
    k = 0
    nz = len(zpos)
    while k < nz:
        ja = int(zpos[k])
        if k + 1 >= nz:
            raise InputError(f"{where}: measurement at word {ja} has no sigma")
        jb = int(zpos[k + 1])
        if jb == ja + 1 and reals[jb] < 0:  # special data: (0, 0), (-n, 0), n pairs
            nsp = int(round(-float(reals[jb])))
            end = jb + nsp
            if end >= n:
                raise InputError(f"{where}: special data run past the end of the record")
            k += 2
            while k < nz and zpos[k] <= end:
                k += 1
            continue
        end = int(zpos[k + 2]) if k + 2 < nz else n
        sigma = float(reals[jb])
        if not (sigma > 0 and np.isfinite(sigma)):
            raise InputError(f"{where}: measurement {len(out) + 1} (word {ja}): sigma must be > 0 and finite, "
                             f"got {sigma!r}")
        out.append(MilleMeasurement(residual=float(reals[ja]), sigma=sigma,
                                    local_labels=ints[ja + 1:jb].copy(), local_derivatives=reals[ja + 1:jb].copy(),
                                    global_labels=ints[jb + 1:end].copy(),
                                    global_derivatives=reals[jb + 1:end].copy()))
        k += 2
    return out


def _is_fortran(f) -> bool:
    """Whether a file is a Fortran unformatted sequential file of Millepede records (as pede's
    mille.f writes them: each record framed by 4-byte length markers, WRITE(lun) 2n, n REAL,
    n INTEGER). A C-format file's second word is its first real, always 0 (the error-counter
    slot); a Fortran file's is the record's word count, never 0, and its first word is the
    record's length in bytes, repeated after the record."""
    pos = f.tell()
    try:
        head = f.read(8)
        if len(head) < 8:
            return False
        m, k = (int(x) for x in np.frombuffer(head, np.int32))
        n = abs(k) // 2
        if m <= 0 or k == 0 or k % 2 or m not in (4 + 8 * n, 4 + 12 * n):
            return False
        f.seek(pos + 4 + m)
        tail = f.read(4)
        return len(tail) == 4 and int(np.frombuffer(tail, np.int32)[0]) == m
    finally:
        f.seek(pos)


def read_mille(path, with_format: bool = False) -> Iterator[list]:
    """Iterate the records of a Millepede-II binary file: the C format (Mille.cc; float or
    double variant, both may be mixed) or the Fortran format (mille.f: an unformatted
    sequential file, 4-byte record markers), told apart from the file's first words. Each
    record is a list of MilleMeasurement (reals as float64: float32 values are converted
    exactly). Special data are skipped. A measurement with sigma <= 0 (or not finite) is an
    InputError naming the record. with_format: yield (record, double) pairs."""
    path = os.fspath(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e.strerror}") from None
    with f:
        fortran = _is_fortran(f)
        irec = 0
        while True:
            if fortran:
                head = f.read(4)
                if not head:
                    return
                if len(head) < 4:
                    raise InputError(f"{path}: Fortran-format Millepede file: truncated record marker after record {irec}")
                m = int(np.frombuffer(head, np.int32)[0])
                if m < 4:
                    raise InputError(f"{path}: Fortran-format Millepede file: record {irec + 1}: bad record length {m}")
                payload = f.read(m)
                tail = f.read(4)
                if len(payload) < m or len(tail) < 4:
                    raise InputError(f"{path}: Fortran-format Millepede file: record {irec + 1} is truncated")
                if int(np.frombuffer(tail, np.int32)[0]) != m:
                    raise InputError(f"{path}: Fortran-format Millepede file: record {irec + 1}: the record markers "
                                     f"disagree ({m} and {int(np.frombuffer(tail, np.int32)[0])} bytes)")
                nw = int(np.frombuffer(payload[:4], np.int32)[0])
                n = abs(nw) // 2
                if nw == 0 or nw % 2 or m not in (4 + 8 * n, 4 + 12 * n):
                    raise InputError(f"{path}: Fortran-format Millepede file: record {irec + 1}: word count {nw} "
                                     f"does not match the record length {m}")
                double = m == 4 + 12 * n
                dt = _real_dtype(double)
                rb, ib = payload[4:4 + n * dt.itemsize], payload[4 + n * dt.itemsize:]
            else:
                head = f.read(4)
                if not head:
                    return
                if len(head) < 4:
                    raise InputError(f"{path}: truncated record header after record {irec}")
                nw = int(np.frombuffer(head, np.int32)[0])
                if nw == 0 or nw % 2:
                    raise InputError(f"{path}: record {irec + 1}: bad word count {nw}")
                n = abs(nw) // 2
                double = nw < 0
                dt = _real_dtype(double)
                rb = f.read(n * dt.itemsize)
                ib = f.read(n * 4)
                if len(rb) < n * dt.itemsize or len(ib) < n * 4:
                    raise InputError(f"{path}: record {irec + 1} is truncated")
            irec += 1
            reals = np.frombuffer(rb, dt).astype(np.float64)
            ints = np.frombuffer(ib, np.int32).copy()
            rec = _decode(reals, ints, f"{path}: record {irec}")
            yield (rec, double) if with_format else rec


# --------------------------------------------------------------------------------------
# the track model of one record
# --------------------------------------------------------------------------------------

@dataclass
class TrackRecord:
    """The record of one track as arrays: one row per measurement (hit rows and kink
    pseudo-measurements, in site order)."""

    residual: np.ndarray  # (m,)
    sigma: np.ndarray  # (m,)
    local: np.ndarray  # (m, n_local) dense df/dq
    global_labels: np.ndarray  # (m, G >= 6) int, 0: none
    global_derivatives: np.ndarray  # (m, G) df/dp
    is_hit: np.ndarray  # (m,) bool
    n_kinks: int
    chi2: float  # sum (residual / sigma)^2: the track's chi2 at the fitted states

    @property
    def n_local(self) -> int:
        return self.local.shape[1]

    def encoded(self, double: bool):
        """(reals, ints) of the measurements, interleaved as in a record (zeros suppressed)."""
        dt = _real_dtype(double)
        m, nl = self.local.shape
        vals = np.concatenate([self.residual[:, None], self.local, self.sigma[:, None], self.global_derivatives],
                              axis=1).astype(dt)
        ints = np.zeros(vals.shape, np.int32)
        ints[:, 1:1 + nl] = np.arange(1, nl + 1, dtype=np.int32)
        ints[:, 2 + nl:] = self.global_labels
        keep = vals != 0
        keep[:, 0] = True
        keep[:, 1 + nl] = True
        keep[:, 2 + nl:] &= self.global_labels > 0
        return vals[keep], ints[keep]

    def measurements(self) -> list:
        out = []
        for a in range(len(self.residual)):
            nzl = np.flatnonzero(self.local[a])
            g = np.flatnonzero((self.global_labels[a] > 0) & (self.global_derivatives[a] != 0))
            out.append(MilleMeasurement(float(self.residual[a]), float(self.sigma[a]), (nzl + 1).astype(np.int32),
                                        self.local[a, nzl], self.global_labels[a, g].astype(np.int32),
                                        self.global_derivatives[a, g]))
        return out


def track_record(model: dict) -> TrackRecord:
    """The record of one fitted track from ``det.track_model(...)`` (status 0)."""
    return _track_linear(model)[0]


def _track_linear(model: dict):
    """(TrackRecord, J): J[k] = dx_k / d(local parameters) (n_sites, D, n_local), the
    columns in the record's order (x_0, then the kinks)."""
    if int(model["status"]) != 0:
        raise ValueError("track_record: the track fit failed")
    if "b" not in model:
        raise ValueError("track_record: the track model has no transport offsets 'b' (rebuild kfalign's extension)")
    x = np.asarray(model["states"], float)
    n, D = x.shape
    ns = max(n - 1, 0)
    F = np.asarray(model["F"], float).reshape(ns, D, D)
    Q = np.asarray(model["Q"], float).reshape(ns, D, D)
    bvec = np.asarray(model["b"], float).reshape(ns, D)
    # kinks: w_s = L_s z_s over the non-zero eigenvalues of Q_s (row-major: by transport, then eigenvector)
    if ns:
        lam, U = np.linalg.eigh(0.5 * (Q + np.swapaxes(Q, 1, 2)))
        lmax = lam.max(axis=1, keepdims=True)
        ks, ke = np.nonzero((lmax > 0) & (lam > KINK_EIGEN_RTOL * lmax))
        sq = np.sqrt(lam[ks, ke])
        Uk = U[ks, :, ke]  # (nk, D) unit eigenvectors
        wfit = x[1:] - np.einsum("sij,sj->si", F, x[:-1]) - bvec  # fitted w_s
        z = np.einsum("kd,kd->k", Uk, wfit[ks]) / sq  # z = L^+ w
    else:
        ks = np.zeros(0, np.int64)
        sq = z = np.zeros(0)
        Uk = np.zeros((0, D))
    nk = len(ks)
    nloc = D + nk
    # J_k = dx_k / d(local parameters): J_0 = [1, 0], J_{s+1} = F_s J_s + (L_s in the columns of z_s)
    E = np.zeros((n, D, nloc))
    E[0, :, :D] = np.eye(D)
    E[ks + 1, :, D + np.arange(nk)] = Uk * sq[:, None]
    # the affine recurrence as a parallel prefix scan (log2 n batched steps): after the step
    # with distance d, J[k] = sum_{k-2d < j <= k} Phi_{k,j} E_j and A[k] = Phi_{k,k-2d} (0 before site 0)
    J = E
    A = np.zeros((n, D, D))
    A[1:] = F
    d = 1
    while d < n:
        Jn = np.matmul(A[d:], J[:-d])
        Jn += J[d:]
        A[d:] = np.matmul(A[d:], A[:-d])
        J[d:] = Jn
        d *= 2
    h = np.asarray(model["h"], float)
    V = np.asarray(model["V"], float)
    r = np.asarray(model["residual"], float)
    site = np.asarray(model["row_site"], np.int64)
    dal = np.asarray(model["dalpha"], float)
    dix = np.asarray(model["dalpha_index"], np.int64)
    nr = len(r)
    m = nr + nk
    res = np.concatenate([r, -z])
    sig = np.concatenate([np.sqrt(V), np.ones(nk)])
    loc = np.zeros((m, nloc))
    if nr:
        loc[:nr] = np.einsum("ad,adl->al", h, J[site])
    loc[nr + np.arange(nk), D + np.arange(nk)] = 1.0
    glab, gder = _global_columns(model, nr, m, dix, dal)
    # order: per site, its hit rows, then the kink of the transport after it
    order = np.argsort(np.concatenate([2 * site, 2 * ks + 1]), kind="stable")
    is_hit = np.arange(m) < nr
    rec = TrackRecord(residual=res[order], sigma=sig[order], local=loc[order], global_labels=glab[order],
                      global_derivatives=gder[order], is_hit=is_hit[order], n_kinks=int(len(np.unique(ks))),
                      chi2=float(np.sum((res / sig) ** 2)))
    return rec, J


def _global_columns(model: dict, nr: int, m: int, dix: np.ndarray, dal: np.ndarray):
    """(labels, derivatives), (m, G) each, of the record's rows (the hit rows first; the
    kink rows have none): d(model)/dalpha = -dalpha, and with the kinks that move with
    their sensors (a model built with gradient profile or marginal, theory 8.1) every row
    after a moving kink's site also -kappa_a dz/dalpha along the parameters that move it,
    so that the record gives pede (D + K)^T V^-1 r and (D + K)^T V^-1 R V^-1 (D + K).
    A label that comes twice in a row (a row's own alignable moving an earlier kink, as
    the two sensors of one module) is one entry."""
    kk = np.asarray(model.get("kink_kappa", np.zeros((0, nr))), float).reshape(-1, nr)
    if not len(kk):
        glab = np.zeros((m, NDOF), np.int64)
        gder = np.zeros((m, NDOF))
        glab[:nr] = np.where(dix >= 0, dix + 1, 0)
        gder[:nr] = np.where(dix >= 0, -dal, 0.0)
        return glab, gder
    kix = np.asarray(model["kink_index"], np.int64).reshape(len(kk), NDOF)
    kdz = np.asarray(model["kink_dz"], float).reshape(len(kk), NDOF)
    # (row, label, value) of every entry, summed per (row, label)
    own = dix >= 0
    ka, kr, ki = np.nonzero((kk.T != 0)[:, :, None] & (kix >= 0)[None])
    rows = np.concatenate([np.nonzero(own)[0], ka])
    labs = np.concatenate([dix[own], kix[kr, ki]]) + 1
    vals = np.concatenate([-dal[own], -kk[kr, ka] * kdz[kr, ki]])
    base = int(labs.max(initial=0)) + 1
    key, inv = np.unique(rows * base + labs, return_inverse=True)
    summed = np.zeros(len(key))
    np.add.at(summed, inv, vals)
    urow, ulab = np.divmod(key, base)
    # per row, its entries side by side (np.unique sorts by row, then label)
    pos = np.arange(len(key)) - np.searchsorted(urow, urow)
    width = max(int(pos.max(initial=-1)) + 1, NDOF)
    glab = np.zeros((m, width), np.int64)
    gder = np.zeros((m, width))
    glab[urow, pos] = ulab
    gder[urow, pos] = summed
    return glab, gder


def _kink_factor(Q: np.ndarray) -> np.ndarray:
    """L with L L^T = Q over Q's non-zero eigenvalues (D x n_kink), as for the track kinks."""
    lam, U = np.linalg.eigh(0.5 * (Q + Q.T))
    lmax = lam.max()
    keep = (lmax > 0) & (lam > KINK_EIGEN_RTOL * lmax)
    return U[:, keep] * np.sqrt(lam[keep])


@dataclass
class VertexRecord(TrackRecord):
    """The record of one vertex: all its tracks' measurements, the kinks of the material
    between the vertex and each track's reference site, and the beam spot (see the module
    docstring). Rows: per track (in the vertex's order) its material kinks then its own
    record's rows, then the beam spot; ``row_track`` is -1 for the beam spot."""

    row_track: np.ndarray = None  # (m,) track of each row within the vertex
    n_tracks: int = 0
    local_correction: float = 0.0  # largest |correction| of the local fit moved into the residuals


def vertex_record(vmodel: dict, beamspot=None) -> VertexRecord:
    """The record of one accepted vertex from ``det.vertex_model(...)`` (vertex_status 0,
    every vertex track with status 0). ``beamspot``: (x, y, sigma_x, sigma_y) or a 2-vector
    centre with a 2x2 covariance as ((x, y), cov); the same as given to the vertex fit."""
    if int(vmodel["vertex_status"]) != 0:
        raise ValueError("vertex_record: the vertex was not accepted")
    vt = np.asarray(vmodel["vertex_tracks"], np.int64)
    tracks = [vmodel["tracks"][t] for t in vt]
    if any(int(t["status"]) != 0 for t in tracks):
        raise ValueError("vertex_record: a track of the vertex has no model (status != 0)")
    theta = np.asarray(vmodel["theta"], float)
    Ftot = np.asarray(vmodel["F_tot"], float)
    nv, D, _ = Ftot.shape
    k = D - 2
    ref_site = np.asarray(vmodel["ref_site"], np.int64)
    dp = np.asarray(vmodel["p_new"], float) - np.asarray(vmodel["ref_p"], float)
    Jv, Jq = np.asarray(vmodel["dp_dv"], float), np.asarray(vmodel["dp_dq"], float)
    ktrack = np.asarray(vmodel["kink_track"], np.int64)
    kG, kQ = np.asarray(vmodel["kink_G"], float), np.asarray(vmodel["kink_Q"], float)
    parts = []  # per track: (record, X = d(measurement)/dp, material factors)
    ncol = 3
    tcol = [0, 1, 2]  # record column of each theta component
    for i, mdl in enumerate(tracks):
        rec, J = _track_linear(mdl)
        # x_0 from the reference state and the track's own kinks: x_r = Phi_r x_0 + J_r,z z
        Jr = J[ref_site[i]]
        Tx = np.linalg.inv(Jr[:, :D])
        Tz = -Tx @ Jr[:, D:]
        A0 = rec.local[:, :D]
        # the measurements' derivative w.r.t. p_i (state at z0): x_ref = F^-1 (p_i - sum G_m w_m)
        X = A0 @ Tx @ np.linalg.inv(Ftot[i])
        Ls = [G @ _kink_factor(Q) for G, Q in zip(kG[ktrack == i], kQ[ktrack == i])]
        nmat = sum(L.shape[1] for L in Ls)
        tcol += list(range(ncol, ncol + k))
        parts.append((rec, X, Ls, Tz, ncol, nmat))
        ncol += k + nmat + rec.n_local - D
    bs_rows = 0
    if beamspot is not None:
        bsc, bs_w = _beamspot_whitening(beamspot)
        bs_rows = 2
    m = sum(len(p[0].residual) + p[5] for p in parts) + bs_rows
    loc = np.zeros((m, ncol))
    res = np.zeros(m)
    sig = np.ones(m)
    width = max([NDOF] + [p[0].global_labels.shape[1] for p in parts])
    glab = np.zeros((m, width), np.int64)
    gder = np.zeros((m, width))
    is_hit = np.zeros(m, bool)
    row_track = np.full(m, -1, np.int64)
    row = 0
    for i, (rec, X, Ls, Tz, c0, nmat) in enumerate(parts):
        # the material kinks' pseudo-measurements (z = 0 at the written point, sigma 1)
        cm = c0 + k
        for L in Ls:
            for c in range(L.shape[1]):
                loc[row, cm] = 1.0
                row_track[row] = i
                row += 1
                cm += 1
        nm = len(rec.residual)
        sl = slice(row, row + nm)
        # p_i = h(v, q_i) linearised at the fitted vertex: the written point has p_i = p_i'
        loc[sl, 0:3] = X @ Jv[i]
        loc[sl, c0:c0 + k] = X @ Jq[i]
        cm = c0 + k
        for L in Ls:
            loc[sl, cm:cm + L.shape[1]] = -X @ L
            cm += L.shape[1]
        A0 = rec.local[:, :D]
        loc[sl, cm:cm + rec.n_local - D] = rec.local[:, D:] + A0 @ Tz
        res[sl] = rec.residual - X @ dp[i]
        sig[sl] = rec.sigma
        gw = rec.global_labels.shape[1]
        glab[sl, :gw], gder[sl, :gw] = rec.global_labels, rec.global_derivatives
        is_hit[sl] = rec.is_hit
        row_track[sl] = i
        row += nm
    if bs_rows:
        # whitened beam-spot measurements of (v_x, v_y): W (b - v), W^T W = cov^-1
        loc[row:row + 2, 0:2] = bs_w
        res[row:row + 2] = bs_w @ (bsc - theta[:2])
    if "mass_gradient" in vmodel:
        # the exact mass constraint, linearised at the fitted vertex (where it holds):
        # g . dtheta = 0. Eliminate the theta component j best determined by it,
        # dtheta_j = -sum_{l != j} g_l dtheta_l / g_j, from the local parameters.
        g = np.asarray(vmodel["mass_gradient"], float)
        cov = np.asarray(vmodel["theta_cov"], float)
        tc = np.asarray(tcol)
        j = int(np.argmax(np.abs(g) * np.sqrt(np.abs(np.diag(cov)))))  # |dm^2| per sigma of theta_j
        others = np.flatnonzero(np.arange(len(g)) != j)
        loc[:, tc[others]] -= np.outer(loc[:, tc[j]], g[others] / g[j])
        loc = np.delete(loc, tc[j], axis=1)
    # move the written point to the local fit's minimum (the vertex-constrained tracks):
    # the model is linear, so this changes the residuals only, not pede's reduced system
    w = 1.0 / sig
    Aw = loc * w[:, None]
    u = np.linalg.solve(Aw.T @ Aw, Aw.T @ (res * w))
    res = res - loc @ u
    return VertexRecord(residual=res, sigma=sig, local=loc, global_labels=glab, global_derivatives=gder,
                        is_hit=is_hit, n_kinks=int(sum(p[0].n_kinks + len(p[2]) for p in parts)),
                        chi2=float(np.sum((res / sig) ** 2)), row_track=row_track, n_tracks=nv,
                        local_correction=float(np.abs(u).max()) if u.size else 0.0)


def _beamspot_whitening(beamspot):
    """(centre (2,), W (2, 2)) with W^T W = cov^-1 (the Cholesky factor of the inverse)."""
    if len(beamspot) == 4 and np.ndim(beamspot[0]) == 0:
        x, y, sx, sy = (float(b) for b in beamspot)
        return np.array([x, y]), np.diag([1.0 / sx, 1.0 / sy])
    c, cov = beamspot
    cov = np.asarray(cov, float).reshape(2, 2)
    try:
        Lc = np.linalg.cholesky(0.5 * (cov + cov.T))  # cov = Lc Lc^T -> W = Lc^-1
    except np.linalg.LinAlgError:
        raise ValueError(f"beam spot covariance is not positive definite: {cov.tolist()}") from None
    return np.asarray(c, float).reshape(2), np.linalg.inv(Lc)


# --------------------------------------------------------------------------------------
# geometry + hits -> records and steering files
# --------------------------------------------------------------------------------------

@dataclass
class SurveyRow:
    """A survey of one total delta, as a pede Measurement on the corrections: value (minus
    the start) and sigma of ``param_index``, measured by ``row`` . dp (None: dp of
    ``param_index`` alone, the start deltas' Jacobian being 1)."""

    param_index: int
    value: float
    sigma: float
    row: Optional[np.ndarray] = None


@dataclass
class MilleResult:
    """What write_mille wrote."""

    path: str
    parameters: list  # [(name, dof)]: label = index + 1
    n_records: int
    n_measurements: int
    tracks_used: int  # tracks accepted as kfalign.align would (records + tracks without derivatives)
    track_status: dict
    chi2: float  # of the accepted tracks
    ndf: int
    chi2_ndf_cut: float
    fixed_low_hits: list
    constraints: list  # kfalign.solve.Constraint on the corrections (value minus row . start)
    survey: list  # SurveyRow on the corrections
    alpha0: np.ndarray  # start parameters
    files: dict = field(default_factory=dict)  # steering, parameters, constraints, labels
    double: bool = False
    notes: list = field(default_factory=list)
    vertex_records: int = 0  # records of accepted vertices (the rest are single tracks)
    vertex_status: dict = field(default_factory=dict)  # as kfalign.align's: used / rejected (reason), notes

    @property
    def labels(self) -> dict:
        return {f"{n}.{d}": i + 1 for i, (n, d) in enumerate(self.parameters)}


def _binary_name_ok(path: str) -> None:
    ext = os.path.splitext(os.path.basename(path))[1].lower()
    if "tx" in ext or "xt" in ext:
        raise InputError(f"{path}: pede takes a file whose extension contains 'tx' or 'xt' for a text file; "
                         f"name the binary e.g. .bin or .dat")


def _sidecars(stem: str) -> dict:
    return {"steering": stem + "_steer.txt", "parameters": stem + "_parameters.txt",
            "constraints": stem + "_constraints.txt", "labels": stem + "_labels.json"}


def write_mille(geometry: Geometry, hits, path, dofs=None, config=None, start: Optional[dict] = None,
                double: bool = False, steering: bool = True, threads: Optional[int] = None,
                log=None) -> MilleResult:
    """Write one Millepede-II record per accepted track of ``hits`` or, with a vertex
    constraint in the config, per accepted vertex (its tracks together; the tracks of
    rejected vertices alone), and the steering files beside ``path`` unless ``steering``
    is false; see the module docstring.

    dofs / config (AlignConfig): as for kfalign.align (alignables, fix, Lagrange and
    survey constraints, cuts, fit options). start: name -> 6 start deltas (the records
    are then written at that geometry). double: the double-precision variant.
    """
    from . import align as A
    from . import moves
    from . import solve as solver
    from . import _core as core
    from .fit import build_detector, track_batch

    from .outputs import check_dir_writable

    log = log or (lambda s: None)
    path = os.fspath(path)
    _binary_name_ok(path)
    check_dir_writable(path, "out")
    config = copy.deepcopy(config) if config is not None else A.AlignConfig()
    if dofs is not None:
        config.dofs = A.dof_list(dofs, "dofs")
    config.check()
    notes = []
    vo = config.vertex
    vkw = {}
    if vo is not None:
        vo.validate()
        vkw = vo.core_kwargs(geometry)  # names a mass constraint without a field
    if config.local:
        notes.append("solver.local has no meaning for Millepede records (ignored)")
    # the gradient the records give pede: track records carry the kinks that move with
    # their sensors (K of theory 8.1) unless the gradient is fixed; vertex records carry
    # the measurement derivatives only
    rec_gradient = "fixed" if config.gradient == "fixed" or vo is not None else "profile"
    if config.gradient != rec_gradient:
        why = ("the vertex records carry the measurement derivatives" if rec_gradient == "fixed" else
               "the records carry the kinks that move with their sensors; the marginal correction (8.2) has no "
               "place in a record")
        notes.append(f"{why}: pede solves solver.gradient {rec_gradient}, not {config.gradient!r} "
                     f"(docs/theory.md section 8)")
    alignables, geo_al, names, fix, frames, deltas = A.setup_run(geometry, config, start)
    cur = moves.apply_deltas(geo_al, deltas, frames=frames)
    backend = A.LocalBackend(geometry, hits, config.fit, threads, vertex=vo)
    if config.max_chi2_ndf is not None:
        cut = float(config.max_chi2_ndf)
    else:
        cut = min(max(10.0, 5.0 * backend.median_chi2_ndf(cur)), float(config.chi2_ndf_ceiling))
    fixed = set(fix)
    fixed_low_hits: list = []
    det = build_detector(cur)
    core_kw = config.fit.core_kwargs()
    plane, mm, sg, off, pp, qq = backend.hit_args
    nt = len(off) - 1
    groups = backend.groups if backend.groups is not None else np.arange(nt + 1)
    tmp = f"{path}.tmp{os.getpid()}"

    def one_pass(params):
        spec = A.spec_arrays(cur, alignables, frames, params)
        plane_al = spec[0]
        spec_core = core.AlignSpec(*spec, max(int(np.max(spec[3], initial=-1)) + 1, 0), gradient=rec_gradient)
        batch = track_batch(plane, mm, sg, off, pp, qq)
        vertex_core = core.VertexOptions(**vkw) if vo is not None else None
        bs_rust = None
        if vkw.get("beamspot") is not None:
            bsc, bsw = _beamspot_whitening(vkw["beamspot"])
            bs_rust = [float(bsc[0]), float(bsc[1])] + [float(v) for v in np.ravel(bsw)]
        hits_al = np.zeros(len(alignables), np.int64)
        status = np.zeros(len(A.TRACK_STATUS), np.int64)
        vstatus = np.zeros(len(A.VERTEX_STATUS), np.int64)
        stats = {"records": 0, "measurements": 0, "tracks": 0, "chi2": 0.0, "ndf": 0, "vertex_records": 0,
                 "vertex_parallel": 0}

        def use(mdls, extra_chi2=0.0, extra_ndf=0):
            """Count accepted tracks (one record's: models, or (chi2, ndf, planes of the
            measured sites) triples); returns a function that undoes it."""
            before = (status[0], stats["tracks"], stats["chi2"], stats["ndf"], hits_al.copy())
            for mdl in mdls:
                if isinstance(mdl, dict):
                    rs = np.unique(np.asarray(mdl["row_site"], np.int64))
                    mdl = (mdl["chi2"], mdl["ndf"], np.asarray(mdl["site_plane"], np.int64)[rs])
                chi2, ndf, planes = mdl
                status[0] += 1
                stats["tracks"] += 1
                stats["chi2"] += float(chi2)
                stats["ndf"] += int(ndf)
                al = plane_al[planes]
                np.add.at(hits_al, al[al >= 0], 1)
            stats["chi2"] += extra_chi2
            stats["ndf"] += extra_ndf

            def undo():
                status[0], stats["tracks"], stats["chi2"], stats["ndf"] = before[:4]
                hits_al[:] = before[4]
            return undo

        def write(rec, undo, n_tracks) -> None:
            reals, ints = rec.encoded(double)
            if not np.all(np.isfinite(reals)):
                undo()
                status[A.TRACK_STATUS.index("numerical failure")] += n_tracks
                return
            w.add_encoded(reals, ints)
            w.end()
            stats["records"] += 1
            stats["measurements"] += len(rec.residual)

        def single(mdl) -> None:
            """A fitted track (status 0) alone: bookkeeping and its record."""
            undo = use([mdl])
            if np.any(np.asarray(mdl["dalpha_index"]) >= 0):
                write(track_record(mdl), undo, 1)

        # every vertex candidate's record at once, in Rust (the same track cuts and vertex
        # selection as kfalign's accumulation); a group without one (a rejected vertex, a
        # track without derivatives, a numerical failure) goes through the vertex model below
        vr = None
        if vo is not None:
            vr = det.vertex_records(batch, np.asarray(groups, np.int64), spec_core, vertex_core, cut, beamspot=bs_rust,
                                    double=bool(double), threads=backend.threads, **core_kw)
            vr_bytes, vr_off = vr["bytes"], vr["bytes_offsets"]
            # the bookkeeping of the groups with a record, at once: their vertex tracks are used
            # (unless the record holds a non-finite number: numerical failures)
            ng = len(groups) - 1
            rec = np.asarray(vr["has_record"], bool)
            group_of = np.repeat(np.arange(ng), np.diff(groups))
            in_rec = np.asarray(vr["in_vertex"], bool) & rec[group_of]
            bad = np.asarray(vr["not_finite"], bool)
            used = in_rec & ~bad[group_of]
            vstatus[0] += int(rec.sum())
            status[A.TRACK_STATUS.index("numerical failure")] += int((in_rec & bad[group_of]).sum())
            n_used = int(used.sum())
            status[0] += n_used
            stats["tracks"] += n_used
            ok_g = rec & ~bad
            stats["chi2"] += float(np.sum(vr["track_chi2"][used])) + float(np.sum(vr["vertex_chi2"][ok_g]))
            stats["ndf"] += int(np.sum(vr["track_ndf"][used])) + int(np.sum(vr["vertex_ndf"][ok_g]))
            po = np.asarray(vr["track_planes_offsets"])
            al = plane_al[np.asarray(vr["track_planes"], np.int64)[np.repeat(used, np.diff(po))]]
            np.add.at(hits_al, al[al >= 0], 1)
            written = ok_g & np.asarray(vr["has_derivatives"], bool)
            stats["records"] += int(written.sum())
            stats["vertex_records"] += int(written.sum())
            stats["measurements"] += int(np.sum(vr["measurements"][written]))
        with open(tmp, "wb") as f, MilleWriter(f, double=double) as w:
            for g in range(len(groups) - 1):
                t0, t1 = int(groups[g]), int(groups[g + 1])
                a, b = off[t0], off[t1]
                if vr is not None and rec[g]:
                    if written[g]:
                        w.write_record_bytes(vr_bytes[vr_off[g]:vr_off[g + 1]])
                    continue
                if vo is None or t1 - t0 < 2:
                    try:
                        mdl = det.track_model(batch, spec_core, track=t0, **core_kw)
                    except ValueError:
                        status[A.TRACK_STATUS.index("no derivative")] += 1  # a track parallel to a plane
                        continue
                    st = int(mdl["status"])
                    ndf = int(mdl["ndf"])
                    if st != 0:
                        status[st] += 1
                    elif ndf > 0 and float(mdl["chi2"]) / ndf > cut:
                        status[A.TRACK_STATUS.index("outlier")] += 1
                    else:
                        single(mdl)
                    continue
                # a vertex without a record from Rust: its model, and the Python reference's record
                group = track_batch(plane[a:b], mm[a:b], sg[a:b], off[t0:t1 + 1] - a, pp[t0:t1], qq[t0:t1])
                vm = det.vertex_model(group, spec_core, vertex_core, max_chi2_ndf=cut, **core_kw)
                tracks = vm["tracks"]
                vs = int(vm["vertex_status"])
                vt = [int(t) for t in vm["vertex_tracks"]]
                if vs == 0 and any(int(tracks[t]["status"]) != 0 for t in vt):
                    vs = 1  # a track parallel to a plane: no derivatives, the others go alone
                    stats["vertex_parallel"] += 1
                vstatus[vs] += 1
                if vs == 0:
                    mdls = [tracks[t] for t in vt]
                    undo = use(mdls, float(vm["vertex_chi2"]), int(vm["vertex_ndf"]))
                    if any(np.any(np.asarray(m["dalpha_index"]) >= 0) for m in mdls):
                        write(vertex_record(vm, beamspot=vkw.get("beamspot")), undo, len(mdls))
                        stats["vertex_records"] += 1
                    continue
                # a rejected vertex releases its tracks
                for mdl in tracks:
                    st = int(mdl["status"])
                    if st != 0:
                        status[st] += 1
                    else:
                        single(mdl)
        return hits_al, status, stats, vstatus

    params = [(a.name, d) for a in alignables if a.name not in fixed for d in a.dofs]
    if not params:
        raise InputError("nothing to align: every alignable is fixed or has no free dofs")
    try:
        hits_al, status, stats, vstatus = one_pass(params)
        try:
            low_params = A.fix_low_hits(alignables, names, hits_al, params, fixed, fixed_low_hits, config.min_hits,
                                        log)
        except InputError as e:  # say why: what became of the tracks
            st = np.repeat(np.arange(len(status)), status)
            raise InputError(f"{e}; {A.track_outcomes(st, backend.n_bad_input, cut)}") from None
        if low_params is not None:
            params = low_params
            hits_al, status, stats, vstatus = one_pass(params)
        alpha0 = np.array([deltas[n][DOFS.index(d)] for n, d in params])
        # the sets of the constraints are selected among the alignables in use (the config's, if it has any);
        # redundant ones are dropped and contradictory ones raise, as in kfalign.solve
        cons, surv = A.build_constraints(geometry, geo_al, alignables, params, config, fixed)
        _, _, kept, _, cnotes, _ = solver._prepare_constraints(cons, len(params), alpha0)
        notes.extend(cnotes)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    # pede's parameters are the corrections dp, composed after the start deltas: the total
    # deltas move by J dp (align.step_map), so a constraint row on them is row J on dp and
    # a survey of one total delta measures a row of J
    J = A.step_map(params, deltas, inverse=False)
    cons_corr = [solver.Constraint(name=cons[k].name,
                                   row=np.asarray(cons[k].row, float).copy() if J is None
                                   else np.asarray(J.T @ np.asarray(cons[k].row, float)).ravel(),
                                   value=float(cons[k].value - np.dot(cons[k].row, alpha0))) for k in kept]
    surv_corr = [SurveyRow(param_index=s.param_index, value=float(s.value - alpha0[s.param_index]),
                           sigma=float(s.sigma),
                           row=None if J is None else J.getrow(s.param_index).toarray().ravel()) for s in surv]
    counts = {A.TRACK_STATUS[k]: int(c) for k, c in enumerate(status) if c}
    if backend.n_bad_input:
        counts["bad input"] = int(backend.n_bad_input)
    vcounts = {}
    if vo is not None:
        vcounts = {A.VERTEX_STATUS[k]: int(c) for k, c in enumerate(vstatus) if c}
        vcounts.update(backend.vertex_notes)
        if stats["vertex_parallel"]:
            vcounts["vertices with a track parallel to a plane (tracks written alone)"] = stats["vertex_parallel"]
    res = MilleResult(path=path, parameters=params, n_records=stats["records"], n_measurements=stats["measurements"],
                      tracks_used=stats["tracks"], track_status=counts, chi2=stats["chi2"], ndf=stats["ndf"],
                      chi2_ndf_cut=cut, fixed_low_hits=fixed_low_hits, constraints=cons_corr, survey=surv_corr,
                      alpha0=alpha0, double=bool(double), notes=notes, vertex_records=stats["vertex_records"],
                      vertex_status=vcounts)
    if steering:
        res.files = write_steering(path, params, cons_corr, surv_corr, start=deltas if start else None)
    return res


def _num(x: float) -> str:
    return repr(float(x))  # the shortest text that reads back to the same double


def _atomic_text(path: str, text: str) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def write_steering(binary, parameters: Sequence, constraints: Sequence = (), survey: Sequence = (),
                   start: Optional[dict] = None, method: str = "inversion 1 0.001", prefix=None) -> dict:
    """Write the pede steering, parameter, constraint and label files for ``binary``
    (see the module docstring); returns {kind: path}. ``constraints``: objects with
    name, row (over ``parameters``), value (on the corrections); ``survey``: with
    param_index, value, sigma. ``prefix``: the files' stem (default: the binary's)."""
    binary = os.fspath(binary)
    files = _sidecars(os.fspath(prefix) if prefix is not None else os.path.splitext(binary)[0])
    params = [tuple(p) for p in parameters]
    base = os.path.dirname(os.path.abspath(files["steering"]))

    def rel(p):
        return os.path.relpath(os.path.abspath(p), base)

    lines = ["Parameter  ! kfalign: label, initial value, pre-sigma (0: variable)"]
    for i, (n, d) in enumerate(params):
        lines.append(f"{i + 1:d} 0.0 0.0 ! {n}.{d}")
    _atomic_text(files["parameters"], "\n".join(lines) + "\n")
    out = {"steering": files["steering"], "parameters": files["parameters"], "labels": files["labels"]}
    clines = []
    for c in constraints:
        row = np.asarray(c.row, float)
        clines.append(f"Constraint {_num(c.value)} ! {c.name}")
        for j in np.flatnonzero(row):
            clines.append(f"{j + 1:d} {_num(row[j])} ! {params[j][0]}.{params[j][1]}")
    for s in survey:
        i = int(s.param_index)
        clines.append(f"Measurement {_num(s.value)} {_num(s.sigma)} ! survey of {params[i][0]}.{params[i][1]}")
        row = getattr(s, "row", None)
        if row is None:
            clines.append(f"{i + 1:d} 1.0")
        else:
            for j in np.flatnonzero(row):
                clines.append(f"{j + 1:d} {_num(row[j])} ! {params[j][0]}.{params[j][1]}")
    if clines:
        _atomic_text(files["constraints"], "\n".join(clines) + "\n")
        out["constraints"] = files["constraints"]
    elif os.path.exists(files["constraints"]):
        os.remove(files["constraints"])
    steer = ["! kfalign mille: Millepede-II steering file; run: pede " + os.path.basename(files["steering"]),
             "Cfiles", rel(binary), rel(files["parameters"])]
    if "constraints" in out:
        steer.append(rel(files["constraints"]))
    # pede's default entries cut (25) would fix more parameters than kfalign's cuts.min_hits did
    steer += ["", "entries 1 1  ! parameters with too few hits are already fixed (left out) by kfalign",
              f"method {method}", "end"]
    _atomic_text(files["steering"], "\n".join(steer) + "\n")
    lab = {"format": LABELS_FORMAT, "binary": os.path.basename(binary),
           "parameters": [f"{n}.{d}" for n, d in params],
           "start": {n: [float(x) for x in v] for n, v in (start or {}).items()}}
    _atomic_text(files["labels"], json.dumps(lab, indent=1) + "\n")
    return out


def read_pede_result(path) -> dict:
    """pede's millepede.res: label -> (value, error) (error NaN where pede gives none,
    e.g. fixed parameters or methods without errors)."""
    out = {}
    try:
        with open(os.fspath(path)) as f:
            lines = f.readlines()
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e.strerror}") from None
    for ln in lines:
        s = ln.split("!")[0].split()
        if not s or not s[0].lstrip("-").isdigit():
            continue
        label = int(s[0])
        value = float(s[1])
        err = float(s[4]) if len(s) >= 5 else float("nan")
        out[label] = (value, err)
    return out


def pede_deltas(result, parameters, start: Optional[dict] = None) -> dict:
    """name -> 6-vector of total deltas from a pede result (read_pede_result's dict or a
    path) for the labelled ``parameters``: compose(start, correction)."""
    from . import moves

    if not isinstance(result, dict):
        result = read_pede_result(result)
    step: dict = {}
    for i, p in enumerate(moves.parse_params(parameters)):
        n, d = p
        v = result.get(i + 1, (0.0, float("nan")))[0]
        step.setdefault(n, np.zeros(NDOF))[DOFS.index(d)] = v
    out = {}
    names = set(step) | set(start or {})
    for n in names:
        s0 = np.asarray((start or {}).get(n, np.zeros(NDOF)), float)
        out[n] = moves.compose(s0, step.get(n, np.zeros(NDOF)))
    return out


# --------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------

def add_arguments(parser) -> None:
    """The options of `kfalign mille`."""
    parser.add_argument("--geometry", required=True, help="geometry file (YAML or JSON)")
    parser.add_argument("--hits", required=True, nargs="+", help="hits table(s): Parquet or ROOT")
    parser.add_argument("--out", required=True,
                        help="Millepede-II binary (e.g. mp2.bin); the steering files are written beside it")
    parser.add_argument("--config", default=None, help="align YAML: alignables, dofs, constraints, cuts, fit")
    parser.add_argument("--dofs", default=None, help="restrict the free dofs of every alignable, e.g. Tx,Ty,Rz")
    parser.add_argument("--double", action="store_true", help="double-precision records (default float)")
    parser.add_argument("--start", default=None, help="constants file: write the records at these deltas")
    parser.add_argument("--no-steering", action="store_true", help="write only the binary")
    from .outputs import threads_arg

    parser.add_argument("--threads", type=threads_arg, default=None,
                        help="threads of the pre-fit for the chi2 cut, 1 to 4 per core")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing --out that is not a Millepede binary written by kfalign mille")
    parser.add_argument("--vertex-constraint", action="store_true",
                        help="one record per (event, vertex): its tracks with a common vertex (options: config "
                             "'vertex:', e.g. beam_spot, mass, max_chi2_ndf)")


def run(args) -> int:
    from .align import AlignConfig, VertexOptions
    from .io import read_constants, read_geometry, read_hits

    from .outputs import check_output

    inputs = [("--geometry", args.geometry), ("--hits", args.hits), ("--config", args.config), ("--start", args.start)]
    check_output(args.out, "--out", "mille", inputs, getattr(args, "force", False))
    if not args.no_steering:
        for side in _sidecars(os.path.splitext(os.fspath(args.out))[0]).values():
            check_output(side, "--out", "mille", inputs, force=True)  # the steering files: never an input
    geo = read_geometry(args.geometry)
    cfg = AlignConfig.from_yaml(args.config) if args.config else AlignConfig()
    if getattr(args, "vertex_constraint", False) and cfg.vertex is None:
        cfg.vertex = VertexOptions()
    parts = [read_hits(h, geometry=geo) for h in args.hits]
    if len(parts) == 1:
        hits = parts[0]
    else:
        from .io import concat_hits

        hits = concat_hits(parts)
    start = None
    if args.start:
        c = read_constants(args.start)
        start = {n: [v["delta"].get(d, 0.0) for d in DOFS] for n, v in c["alignables"].items()}
    res = write_mille(geo, hits, args.out, dofs=args.dofs, config=cfg, start=start, double=args.double,
                      steering=not args.no_steering, threads=args.threads, log=lambda s: print(s, file=sys.stderr))
    print(f"wrote {res.n_records} records ({res.n_measurements} measurements, "
          f"{'double' if res.double else 'float'}) with {len(res.parameters)} global labels to {res.path}")
    print(f"tracks: {res.tracks_used} used, chi2/ndf {res.chi2 / max(res.ndf, 1):.4f} (cut {res.chi2_ndf_cut:.3g}); "
          + ", ".join(f"{k}: {v}" for k, v in res.track_status.items()))
    if res.vertex_status:
        print(f"vertices: {res.vertex_records} records; " + ", ".join(f"{k}: {v}" for k, v in res.vertex_status.items()))
    if res.fixed_low_hits:
        print(f"fixed for too few hits: {', '.join(res.fixed_low_hits)}")
    for n in res.notes:
        print(f"note: {n}")
    if res.files:
        print(f"{len(res.constraints)} constraints, {len(res.survey)} survey measurements; steering: "
              f"{res.files['steering']}")
        print(f"run: cd {os.path.dirname(os.path.abspath(res.files['steering']))} && pede "
              f"{os.path.basename(res.files['steering'])}")
    return 0
