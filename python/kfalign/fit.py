"""Track fits on a detector: Kalman filter + smoother with the global covariance.

``fit(geometry, hits)`` groups the hits table by (event, track), fits every
track in Rust in parallel (GIL released) and returns per-track and per-hit
arrays. Bad input rows fail their own track with a reason naming the row
(or raise with ``on_bad="raise"``); all other tracks are fitted.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .errors import InputError
from . import _core
from .geometry import MEASUREMENTS, Geometry
from .io import Hits, bad_hits_mask, group_hits, hit_problem, hit_problems, module_planes

KIND_CODE = {m: i for i, m in enumerate(MEASUREMENTS)}
STATUS_OK = "ok"


def track_batch(plane, m, sigma, offsets, p, q):
    """The core's `TrackBatch` (hits of many tracks, track t = rows offsets[t]..offsets[t+1])
    from arrays of any integer / float dtype."""
    f = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    i = lambda a: np.ascontiguousarray(a, dtype=np.int64)  # noqa: E731
    return _core.TrackBatch(i(plane), f(m), f(sigma), i(offsets), f(p), f(q))


def _bounds_row(b: Optional[dict]):
    if not b:
        return 0, [0.0, 0.0, 0.0, 0.0]
    if "r" in b or "phi" in b:
        r = b.get("r", (0.0, np.inf))
        ph = b.get("phi", (-np.pi, np.pi))
        if "phi" not in b:
            ph = (-4.0, 4.0)  # > 2 pi wide: every azimuth
        return 2, [float(r[0]), float(r[1]), float(ph[0]), float(ph[1])]
    u = b.get("u", (-np.inf, np.inf))
    v = b.get("v", (-np.inf, np.inf))
    return 1, [float(u[0]), float(u[1]), float(v[0]), float(v[1])]


def build_detector(geometry: Geometry):
    """The Rust detector: modules (plane index = position in geometry.modules), then scatterers."""
    planes = list(geometry.modules) + list(geometry.scatterers)
    n = len(planes)
    origin = np.zeros((n, 3))
    rot = np.zeros((n, 3, 3))
    kind = np.full(n, -1, np.int32)
    sigma = np.ones((n, 2))
    xx0 = np.zeros(n)
    bkind = np.zeros(n, np.int32)
    bounds = np.zeros((n, 4))
    for i, p in enumerate(planes):
        origin[i] = p.position
        rot[i] = p.rotation
        xx0[i] = p.x_over_x0
        bkind[i], bounds[i] = _bounds_row(p.bounds)
        if i < len(geometry.modules):
            kind[i] = KIND_CODE[p.measurement]
            res = np.asarray(p.resolution, float).ravel()
            sigma[i, : len(res)] = res
    fld = None if geometry.field is None else np.asarray(geometry.field, float)
    return _core.Detector(origin, rot, kind, sigma, xx0, bkind, bounds, fld)


@dataclass
class FitOptions:
    """Settings of the track fit."""

    momentum: float = 10.0  # GeV, for the scattering of tracks without a p column (the hits' p sets it, in a field too)
    mass: float = 0.13957  # GeV, mass hypothesis for beta in Highland
    max_iterations: int = 10
    tol_chi2: float = 1e-3  # converged when one more pass could not move the chi2 by more (theory 9.4a)
    # prior widths of the seed (position mm, slope, q/p 1/GeV), removed exactly after the
    # fit; None: automatic, (1, 0.01, 1) without a field, (10, 0.1, 1) in one (rounding
    # grows like the widths squared; in a field the straight seed misses the bending)
    seed_sigma: Optional[tuple] = None
    material: bool = True
    # a track with more hits is bad input (refused before the core allocates for it)
    max_hits_per_track: int = 1000

    def core_kwargs(self) -> dict:
        """The keyword arguments of the core's fitting methods: {"fit": _core.FitConfig}."""
        if not (np.isfinite(self.momentum) and self.momentum > 0):
            raise InputError(f"fit options: momentum must be > 0 GeV, got {self.momentum}")
        if not (np.isfinite(self.mass) and self.mass >= 0):
            raise InputError(f"fit options: mass must be >= 0 GeV, got {self.mass}")
        if int(self.max_iterations) < 1:
            raise InputError(f"fit options: max_iterations must be >= 1, got {self.max_iterations}")
        if self.seed_sigma is None:
            seed = (float("nan"),) * 3
        else:
            seed = tuple(float(s) for s in self.seed_sigma)
            if len(seed) != 3 or not all(np.isfinite(s) and s > 0 for s in seed):
                raise InputError(f"fit options: seed_sigma must be three widths > 0 (position mm, slope, "
                                 f"q/p 1/GeV), got {self.seed_sigma}")
        return dict(fit=_core.FitConfig(mass=float(self.mass), default_p=float(self.momentum),
                                          max_iter=int(self.max_iterations), tol_chi2=float(self.tol_chi2),
                                          seed_sigma=seed, material=bool(self.material),
                                          max_hits_per_track=int(self.max_hits_per_track)))


@dataclass
class PreparedHits:
    """The hits grouped by track, in the arrays the core takes."""

    order: np.ndarray  # row of the hits table for each sorted hit
    offsets: np.ndarray  # (T+1,) into the sorted hits
    event: np.ndarray
    track: np.ndarray
    plane: np.ndarray
    m: np.ndarray
    sigma: np.ndarray
    p: np.ndarray
    q: np.ndarray
    bad: list  # per track: None or the reason it cannot be fitted
    n_meas: np.ndarray  # measured coordinates per track
    in_order: bool = False  # the hits table was sorted by track already (order is the identity)


def prepare(geometry: Geometry, hits: Hits, options: FitOptions, on_bad: str = "fail") -> PreparedHits:
    """Validate and group the hits (one entry per track, ordered by event and track)."""
    if on_bad not in ("fail", "raise"):
        raise ValueError("on_bad must be 'fail' or 'raise'")
    if not isinstance(geometry, Geometry):
        raise InputError(f"geometry must be a kfalign Geometry (kfalign.io.read_geometry), got {type(geometry).__name__}")
    if not isinstance(hits, Hits):
        raise InputError(f"hits must be a kfalign Hits table (kfalign.io.read_hits or kfalign.io.Hits(...)), "
                         f"got {type(hits).__name__}")
    mh = options.max_hits_per_track
    if isinstance(mh, bool) or not isinstance(mh, (int, np.integer)) or mh < 1:
        raise InputError(f"fit options: max_hits_per_track must be an integer >= 1, got {mh!r}")
    src = hits.source or "hits"
    order, starts, dup_first = group_hits(hits)
    bad_rows = np.flatnonzero(bad_hits_mask(hits, geometry, dup_first))
    if len(bad_rows) and on_bad == "raise":
        more = f" (and {len(bad_rows) - 1} more bad rows)" if len(bad_rows) > 1 else ""
        raise InputError(f"{src}: {hit_problem(hits, geometry, int(bad_rows[0]))}{more}")
    # a table already sorted by track (the usual file) is not copied by the gathers
    in_order = bool(len(order) == 0 or (order[0] == 0 and order[-1] == len(order) - 1
                                        and np.all(order[1:] > order[:-1])))
    take = (lambda a: a) if in_order else (lambda a: a[order])  # noqa: E731
    ev, tr = take(hits.event), take(hits.track)
    n = len(order)
    offsets = np.append(starts, n).astype(np.int64)
    nt = len(starts)
    # plane index of each hit (unknown modules map to 0; their tracks are marked bad)
    plane, known = module_planes(geometry, take(hits.module))
    res = np.ones((len(geometry.modules), 2))
    dims = np.zeros(len(geometry.modules), np.int64)
    for i, mdl in enumerate(geometry.modules):
        r = np.asarray(mdl.resolution, float).ravel()
        res[i, : len(r)] = r
        dims[i] = mdl.dim
    su, sv = take(hits.sigma_u), take(hits.sigma_v)
    sigma = np.empty((n, 2))
    np.copyto(sigma[:, 0], su)
    np.copyto(sigma[:, 1], sv)
    for k, s_ in enumerate((su, sv)):
        nf = ~np.isfinite(s_)
        if nf.any():
            sigma[nf, k] = res[plane[nf], k]
    u, v = take(hits.u), take(hits.v)
    m = np.zeros((n, 2))
    np.copyto(m[:, 0], u)
    np.copyto(m[:, 1], v, where=dims[plane] == 2)
    if not np.isfinite(m).all():
        np.nan_to_num(m, copy=False)
    dim_hit = np.where(known, dims[plane], 0)
    n_meas = np.add.reduceat(dim_hit, starts) if nt else np.zeros(0, np.int64)

    bad: list = [None] * nt
    if len(bad_rows):
        # one message per affected track: its first bad row (messages cost microseconds each)
        inv = np.empty(n, np.int64)
        inv[order] = np.arange(n)
        track_of_sorted = np.repeat(np.arange(nt), np.diff(offsets))
        t_bad = track_of_sorted[inv[bad_rows]]
        _, first = np.unique(t_bad, return_index=True)
        for msg, t in zip(hit_problems(hits, geometry, bad_rows[first]), t_bad[first]):
            bad[t] = f"bad input: {src}: {msg}"
    # per-track momentum and charge: the contract repeats them on every hit of a track
    pr, qr = take(hits.p), take(hits.q).astype(np.float64)
    p = pr[starts] if nt else np.zeros(0)
    q = qr[starts] if nt else np.zeros(0)
    if nt:
        # a hit whose p or q differs from the one before it in its track (so, the track's
        # first one where none before did)
        first_of = np.zeros(n, bool)
        first_of[starts] = True
        incons_p = np.zeros(n, bool)
        incons_q = np.zeros(n, bool)
        incons_p[1:] = ~((pr[1:] == pr[:-1]) | (np.isnan(pr[1:]) & np.isnan(pr[:-1])))
        incons_q[1:] = qr[1:] != qr[:-1]
        incons_p &= ~first_of
        incons_q &= ~first_of
        for name, mask in (("p", incons_p), ("q", incons_q)):
            for k in np.flatnonzero(mask)[:1000]:
                t = int(np.searchsorted(starts, k, side="right") - 1)
                if bad[t] is None:
                    msg = (f"bad input: {src}: row {int(order[k])} (event {int(ev[k])}, track {int(tr[k])}): "
                           f"{name} differs between the hits of the track")
                    if on_bad == "raise":
                        raise InputError(msg[len("bad input: "):])
                    bad[t] = msg
    mh = int(options.max_hits_per_track)
    nh_track = np.diff(offsets)
    for t in np.flatnonzero(nh_track > mh):
        if bad[t] is None:
            msg = (f"too many hits: {src}: event {int(ev[starts[t]])}, track {int(tr[starts[t]])} has "
                   f"{int(nh_track[t])} hits, more than max_hits_per_track = {mh} (fit options)")
            if on_bad == "raise":
                raise InputError(msg[len("too many hits: "):])
            bad[t] = msg
    d = geometry.state_dim
    for t in np.flatnonzero(n_meas < d + 1):
        if bad[t] is None:
            msg = (f"too few measurements: {src}: event {int(ev[starts[t]])}, track {int(tr[starts[t]])} has "
                   f"{int(n_meas[t])} measured coordinates, a {d}-parameter state needs at least {d + 1}")
            if on_bad == "raise":
                raise InputError(msg[len("too few measurements: "):])
            bad[t] = msg
    return PreparedHits(order=order, offsets=offsets, event=ev[starts], track=tr[starts], plane=plane, m=m,
                        sigma=sigma, p=p, q=q, bad=bad, n_meas=n_meas, in_order=in_order)


@dataclass
class ResidualCovariance:
    """The full residual covariance of one track over its measured coordinates."""

    R: np.ndarray  # (n_rows, n_rows) = V - H C H^T
    rows: np.ndarray  # row of the hits table of each R row
    coords: np.ndarray  # 0: u, 1: v
    residuals: np.ndarray  # smoothed residuals r = m - h(x)
    V: np.ndarray  # measurement variances of the rows
    site_z: np.ndarray
    site_states: np.ndarray
    chi2: float
    ndf: int


@dataclass
class FitResult:
    """Per-track arrays (`tracks`) and per-hit arrays in the hits table's row order (`hits`)."""

    tracks: dict
    hits: dict
    geometry: Geometry = field(repr=False)
    options: FitOptions = field(repr=False)
    _hits_in: Hits = field(repr=False, default=None)
    _prep: PreparedHits = field(repr=False, default=None)

    @property
    def ok(self) -> np.ndarray:
        return self.tracks["status"] == STATUS_OK

    def summary(self) -> dict:
        """Tracks fitted and failed (by reason), mean chi2/ndf, pull rms per measurement type."""
        ok = self.ok
        st = self.tracks["status"]
        reasons: dict = {}
        for s in st[~ok]:
            key = s.split(":")[0]
            reasons[key] = reasons.get(key, 0) + 1
        ndf = self.tracks["ndf"][ok]
        chi2 = self.tracks["chi2"][ok]
        out = {
            "tracks": int(len(st)),
            "fitted": int(ok.sum()),
            "failed": int((~ok).sum()),
            "failures": reasons,
            "mean_chi2_ndf": float(np.sum(chi2) / np.sum(ndf)) if ok.any() and np.sum(ndf) > 0 else float("nan"),
            "pull_rms": {},
        }
        kinds = np.array([m.measurement for m in self.geometry.modules])
        idx = self.geometry.module_index()
        mod = self.hits["module"]
        known = np.array([x in idx for x in np.unique(mod)])
        if len(mod) and known.all():
            lut = {k: kinds[v] for k, v in idx.items()}
            mk = np.vectorize(lut.get, otypes=[object])(mod) if len(mod) else np.zeros(0, object)
            for kind in np.unique(kinds):
                sel = mk == kind
                pu = self.hits["pull_u"][sel]
                pv = self.hits["pull_v"][sel]
                vals = np.concatenate([pu[np.isfinite(pu)], pv[np.isfinite(pv)]])
                if len(vals):
                    out["pull_rms"][str(kind)] = float(np.sqrt(np.mean(vals**2)))
        return out

    def residual_covariance(self, event: int, track: int) -> ResidualCovariance:
        """Refit one track and return its full R = V - H C H^T (theory section 3)."""
        prep = self._prep
        sel = np.flatnonzero((prep.event == event) & (prep.track == track))
        if not len(sel):
            raise KeyError(f"no track (event {event}, track {track})")
        t = int(sel[0])
        if prep.bad[t] is not None:
            raise InputError(prep.bad[t])
        a, b = prep.offsets[t], prep.offsets[t + 1]
        det = build_detector(self.geometry)
        out = det.track_covariance(track_batch(prep.plane[a:b], prep.m[a:b], prep.sigma[a:b], np.array([0, b - a]),
                                               prep.p[t:t + 1], prep.q[t:t + 1]), **self.options.core_kwargs())
        if "R" not in out:
            raise RuntimeError(f"track (event {event}, track {track}) failed: {_core.STATUS_NAMES[out['status']]}")
        rh = out["row_hit"]
        sig = prep.sigma[a:b]
        return ResidualCovariance(R=out["R"], rows=prep.order[a:b][rh], coords=out["row_coord"], residuals=out["residual"],
                                  V=sig[rh, out["row_coord"]] ** 2, site_z=out["site_z"], site_states=out["site_states"],
                                  chi2=float(out["chi2"]), ndf=int(out["ndf"]))

    def write(self, outdir) -> None:
        """DIR/tracks.parquet and DIR/residuals.parquet."""
        import os

        import pyarrow as pa
        import pyarrow.parquet as pq

        if os.path.exists(outdir) and not os.path.isdir(outdir):
            raise InputError(f"{outdir}: exists and is not a folder (fit writes tracks.parquet and "
                             "residuals.parquet into a folder)")
        try:
            os.makedirs(outdir, exist_ok=True)
        except OSError as e:
            raise InputError(f"{outdir}: cannot create the output folder: {e.strerror or e}") from None
        t = self.tracks
        d = t["state"].shape[1]
        names = ["x", "y", "tx", "ty", "qop"][:d]
        cols = {
            "event": pa.array(t["event"], pa.int64()),
            "track": pa.array(t["track"], pa.int64()),
            "chi2": pa.array(t["chi2"]),
            "ndf": pa.array(t["ndf"], pa.int32()),
            "status": pa.array(list(t["status"]), pa.string()),
            "z": pa.array(t["z"]),
        }
        for i, nme in enumerate(names):
            cols[nme] = pa.array(t["state"][:, i])
        for i, nme in enumerate(names):
            cols[f"err_{nme}"] = pa.array(np.sqrt(np.abs(t["covariance"][:, i, i])))
        _write_atomic(pa.table(cols), os.path.join(outdir, "tracks.parquet"), pq)
        h = self.hits
        rcols = {
            "event": pa.array(h["event"], pa.int64()),
            "track": pa.array(h["track"], pa.int64()),
            "module": pa.array(h["module"], pa.int32()),
            "res_u": pa.array(h["res_u"]),
            "res_v": pa.array(h["res_v"]),
            "pull_u": pa.array(h["pull_u"]),
            "pull_v": pa.array(h["pull_v"]),
        }
        _write_atomic(pa.table(rcols), os.path.join(outdir, "residuals.parquet"), pq)


def _write_atomic(table, path, pq) -> None:
    """A temporary file in the same folder, then os.replace: a failure leaves the old file whole."""
    from .io import _atomic_write

    _atomic_write(path, lambda f: pq.write_table(table, f))


def fit(geometry: Geometry, hits: Hits, threads: Optional[int] = None, options: Optional[FitOptions] = None,
        on_bad: str = "fail", progress: bool = False, chunk_tracks: int = 100_000, **kwargs) -> FitResult:
    """Fit every track of `hits` on `geometry`.

    threads: worker threads (None: all cores). options / kwargs: FitOptions fields
    (momentum, mass, max_iterations, tol_chi2, seed_sigma, material).
    on_bad: "fail" (a track with bad input gets a failed status naming the row) or
    "raise" (InputError at the first bad row).
    """
    from .outputs import check_threads

    options = options or FitOptions()
    for k, v in kwargs.items():
        if not hasattr(options, k):
            raise TypeError(f"fit() got an unexpected keyword argument {k!r}")
        setattr(options, k, v)
    threads = check_threads(threads, "threads")
    core_kw = options.core_kwargs()
    prep = prepare(geometry, hits, options, on_bad)
    det = build_detector(geometry)
    nt = len(prep.event)
    d = geometry.state_dim
    good = np.array([b is None for b in prep.bad], bool)
    gidx = np.flatnonzero(good)
    chi2 = np.zeros(nt)
    ndf = np.zeros(nt, np.int32)
    niter = np.zeros(nt, np.int32)
    z = np.full(nt, np.nan)
    state = np.full((nt, d), np.nan)
    cov = np.full((nt, d, d), np.nan)
    codes = np.full(nt, -1, np.int32)
    nh = len(prep.order)
    res = np.full((nh, 2), np.nan)
    pull = np.full((nh, 2), np.nan)
    names = _core.STATUS_NAMES
    chunks = [gidx[i : i + chunk_tracks] for i in range(0, len(gidx), chunk_tracks)] or []
    bar = None
    if progress and len(chunks) > 1:
        from tqdm import tqdm

        bar = tqdm(total=len(gidx), unit="track", desc="fit")
    for ch in chunks:
        if len(ch) == nt:
            # every track, in one chunk: the prepared arrays as they are
            rows, off = slice(None), prep.offsets
            batch = track_batch(prep.plane, prep.m, prep.sigma, off, prep.p, prep.q)
        else:
            lens = prep.offsets[ch + 1] - prep.offsets[ch]
            rows = np.concatenate([np.arange(prep.offsets[t], prep.offsets[t + 1]) for t in ch]) if len(ch) < 64 \
                else hit_ranges(prep.offsets[ch], lens)
            off = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
            batch = track_batch(prep.plane[rows], prep.m[rows], prep.sigma[rows], off, prep.p[ch], prep.q[ch])
        out = det.fit(batch, threads=int(threads or 0), **core_kw)
        codes[ch] = out["status"]
        chi2[ch] = out["chi2"]
        ndf[ch] = out["ndf"]
        niter[ch] = out["niter"]
        z[ch] = out["z"]
        state[ch] = out["state"]
        cov[ch] = out["covariance"]
        if isinstance(rows, slice):
            res, pull = out["residual"], out["pull"]
        else:
            res[rows] = out["residual"]
            pull[rows] = out["pull"]
        if bar is not None:
            bar.update(len(ch))
    if bar is not None:
        bar.close()
    # the status names by code (one object array of the few names, indexed), then the bad
    # tracks' reasons
    status = np.array(list(names) + [None], dtype=object)[np.where(codes >= 0, codes, len(names))]
    for t in np.flatnonzero(~good):
        status[t] = prep.bad[t]
    failed = codes > 0
    chi2[~good | failed] = np.nan
    # per-hit arrays back in the input row order
    if prep.in_order:
        back = lambda a: np.ascontiguousarray(a)  # noqa: E731
    else:
        inv = np.empty(nh, np.int64)
        inv[prep.order] = np.arange(nh)
        back = lambda a: a[inv]  # noqa: E731
    hit_out = {
        "event": hits.event,
        "track": hits.track,
        "module": hits.module,
        "res_u": back(res[:, 0]),
        "res_v": back(res[:, 1]),
        "pull_u": back(pull[:, 0]),
        "pull_v": back(pull[:, 1]),
    }
    tracks = {"event": prep.event, "track": prep.track, "chi2": chi2, "ndf": ndf, "status": status, "niter": niter,
              "z": z, "state": state, "covariance": cov, "n_hits": np.diff(prep.offsets)}
    return FitResult(tracks=tracks, hits=hit_out, geometry=geometry, options=options, _hits_in=hits, _prep=prep)


def hit_ranges(starts: np.ndarray, lens: np.ndarray) -> np.ndarray:
    """Concatenation of arange(s, s + l) for each (s, l), vectorised."""
    total = int(lens.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    base = np.repeat(starts - np.concatenate([[0], np.cumsum(lens)[:-1]]), lens)
    return base + np.arange(total)
