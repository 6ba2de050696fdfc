"""Moving alignables: frames, deltas, global modes, misalignment scenarios.

Conventions (shared spec/formats.md, "Alignment parameters"): an alignable is
moved rigidly by delta = (Tx, Ty, Tz, Rx, Ry, Rz) expressed in its alignable
frame F (origin o, axes the columns of Q). A point with nominal global position
p moves to

    p' = o + Q (dR (Q^T (p - o)) + t),   dR = Rz(Rz) @ Ry(Ry) @ Rx(Rx),   t = (Tx, Ty, Tz)

so a module's position moves that way and its rotation becomes R' = Q dR Q^T R.
Frames are always those of the NOMINAL geometry: pass ``frames`` (see
``alignable_frames``) to ``apply_deltas`` when the geometry passed in is
already moved.

Global modes (shared theory.md section 5), linearised: for a set of alignables
with frames (o_i, Q_i), centre c = mean of the o_i and z_c its z, an alignable's
small delta (t_i, omega_i) is transformed to a global-frame rotation
W_i = Q_i omega_i and a translation at the centre T_i = Q_i t_i - W_i x (o_i - c).
The modes are the averages of T_i (Tx, Ty, Tz) and W_i (Rx, Ry, Rz) over the
set, the z-shearings Szx, Szy (x, y += a (z - z_c)) and the z-scale Szz
(z += s (z - z_c)), weighted by z_i - z_c = the z of o_i minus z_c.

Parameter lists (``params``) are sequences of (alignable_name, dof) pairs or of
"name.dof" strings (as in the constants file's ``parameters``).
"""
from __future__ import annotations

import copy
import fnmatch
import warnings
from typing import Mapping, Optional

import numpy as np

from .errors import InputError
from .geometry import DOFS, NDOF, Alignable, Geometry, rot_x, rot_y, rot_z

__all__ = [
    "ALL_MODES",
    "ModeWarning",
    "alignable_frame",
    "alignable_frames",
    "frames_of",
    "delta_rotation",
    "angles_from_rotation",
    "apply_deltas",
    "compose",
    "parse_params",
    "deltas_from_params",
    "params_from_deltas",
    "mode_vectors",
    "mode_constraints",
    "select_alignables",
    "set_center",
    "random_misalignment",
    "rigid_set_motion",
    "z_shear",
    "z_scale",
    "twist",
    "bowing",
    "add_deltas",
]

ALL_MODES = ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz", "Szx", "Szy", "Szz")
_DOF_INDEX = {d: k for k, d in enumerate(DOFS)}
_AXES = {"x": 0, "y": 1, "z": 2}


class ModeWarning(UserWarning):
    """A requested global mode was dropped (no free parameter moves it, or it is undefined)."""


def _names_list(names, limit: int = 12) -> str:
    names = list(names)
    s = ", ".join(str(n) for n in names[:limit])
    return s + (f", ... ({len(names)} in all)" if len(names) > limit else "")


# --------------------------------------------------------------------------------------
# frames and rotations
# --------------------------------------------------------------------------------------

def _get_alignable(geometry: Geometry, alignable) -> Alignable:
    if isinstance(alignable, Alignable):
        return alignable
    for a in geometry.alignables:
        if a.name == alignable:
            return a
    raise InputError(f"unknown alignable {alignable!r} (known: {_names_list(a.name for a in geometry.alignables)})")


def _frame(alignable: Alignable, modules_by_id: dict):
    if not alignable.modules:
        raise InputError(f"alignable {alignable.name!r} has no modules")
    missing = [m for m in alignable.modules if m not in modules_by_id]
    if missing:
        raise InputError(f"alignable {alignable.name!r}: unknown module id(s) {_names_list(missing)}")
    if alignable.frame == "local":
        m = modules_by_id[alignable.modules[0]]
        return (np.array(m.position, dtype=float).reshape(3), np.array(m.rotation, dtype=float).reshape(3, 3))
    if alignable.frame == "global":
        pos = np.array([np.asarray(modules_by_id[i].position, dtype=float).reshape(3) for i in alignable.modules])
        return pos.mean(axis=0), np.eye(3)
    raise InputError(f"alignable {alignable.name!r}: unknown frame {alignable.frame!r} (valid: local, global)")


def alignable_frame(geometry: Geometry, alignable) -> tuple:
    """(o (3,), Q (3, 3)) of an alignable (an Alignable or its name) in this geometry.

    frame "local": origin and axes of its FIRST module (the first id of
    ``alignable.modules``); "global": origin at the mean position of its
    modules, axes the global ones (Q = identity). Returns copies.
    """
    a = _get_alignable(geometry, alignable)
    return _frame(a, {m.id: m for m in geometry.modules})


def frames_of(geometry: Geometry, alignables) -> dict:
    """name -> (o, Q) of the given Alignable objects in this geometry (one module index
    for all of them: linear in the number of modules, unlike alignable_frame per alignable)."""
    by_id = {m.id: m for m in geometry.modules}
    return {a.name: _frame(a, by_id) for a in alignables}


def alignable_frames(geometry: Geometry, names=None) -> dict:
    """name -> (o, Q) for the named alignables (default: all), for ``frames=`` arguments."""
    by_id = {m.id: m for m in geometry.modules}
    if names is None:
        als = list(geometry.alignables)
    else:
        als = [_get_alignable(geometry, n) for n in select_alignables(geometry, names)]
    return {a.name: _frame(a, by_id) for a in als}


def delta_rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """dR = Rz(rz) @ Ry(ry) @ Rx(rx) (the contract's delta rotation)."""
    return rot_z(rz) @ rot_y(ry) @ rot_x(rx)


def angles_from_rotation(R) -> tuple:
    """(rx, ry, rz) with delta_rotation(rx, ry, rz) == R, for |ry| < pi/2.

    R must be a rotation matrix; at |ry| = pi/2 (gimbal lock) rx and rz are not
    separately defined and the result is one of the solutions.
    """
    rx, ry, rz = _angles(np.asarray(R, dtype=float).reshape(1, 3, 3))[0]
    return float(rx), float(ry), float(rz)


def _angles(R: np.ndarray) -> np.ndarray:
    """`angles_from_rotation` of a stack of rotations (n, 3, 3) -> (n, 3)."""
    # R = Rz(c) Ry(b) Rx(a): R[2,0] = -sin b, R[2,1] = cos b sin a, R[2,2] = cos b cos a,
    # R[1,0] = sin c cos b, R[0,0] = cos c cos b
    ry = np.arctan2(-R[:, 2, 0], np.hypot(R[:, 2, 1], R[:, 2, 2]))
    rx = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    rz = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    return np.column_stack([rx, ry, rz])


def _delta_vector(name, value) -> np.ndarray:
    """A delta as a float (6,) array: 6 values (Tx..Rz), {dof: value} or {"delta": {...}}."""
    if isinstance(value, Mapping):
        if "delta" in value and not (set(value) <= set(DOFS)):
            return _delta_vector(name, value["delta"])
        bad = [k for k in value if k not in _DOF_INDEX]
        if bad:
            raise InputError(f"delta of {name!r}: unknown dof(s) {_names_list(bad)}; valid: {', '.join(DOFS)}")
        out = np.zeros(NDOF)
        for k, v in value.items():
            out[_DOF_INDEX[k]] = float(v)
        return out
    arr = np.asarray(value, dtype=float).ravel()
    if arr.shape != (NDOF,):
        raise InputError(f"delta of {name!r}: expected 6 values ({', '.join(DOFS)}), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"delta of {name!r}: values must be finite, got {arr.tolist()}")
    return arr


# --------------------------------------------------------------------------------------
# applying and composing deltas
# --------------------------------------------------------------------------------------

def apply_deltas(geometry: Geometry, deltas: Mapping, frames: Optional[Mapping] = None) -> Geometry:
    """A new Geometry with each named alignable moved by its delta (the contract's formula).

    ``deltas``: name -> 6 values (Tx, Ty, Tz, Rx, Ry, Rz), or {dof: value}
    (missing dofs 0), or a constants entry {"delta": {...}, ...}.
    ``frames``: name -> (o, Q) to use instead of the frames of ``geometry``
    (pass the nominal frames when ``geometry`` is already moved); when given,
    it must have an entry for every moved alignable. The input is not modified;
    scatterers, alignables, constraints, field and name are kept. A module in
    several moved alignables is moved by each in turn (the order of ``deltas``).
    Unknown alignable names raise InputError.
    """
    known = {a.name: a for a in geometry.alignables}
    unknown = [n for n in deltas if n not in known]
    if unknown:
        raise InputError(f"apply_deltas: unknown alignable(s) {_names_list(unknown)} "
                         f"(known: {_names_list(known)})")
    if frames is not None:
        missing = [n for n in deltas if n not in frames]
        if missing:
            raise InputError(f"apply_deltas: no frame given for alignable(s) {_names_list(missing)}")
    out = copy.deepcopy(geometry)
    by_id = {m.id: m for m in out.modules}
    nominal_by_id = {m.id: m for m in geometry.modules}
    if frames is not None and len(deltas) > 64 and _apply_many(deltas, known, frames, by_id):
        return out
    for name, value in deltas.items():
        d = _delta_vector(name, value)
        a = known[name]
        if frames is not None:
            o, Q = frames[name]
            o = np.asarray(o, dtype=float).reshape(3)
            Q = np.asarray(Q, dtype=float).reshape(3, 3)
        else:
            o, Q = _frame(a, nominal_by_id)
        dR = delta_rotation(*d[3:])
        t = d[:3]
        A = Q @ dR @ Q.T
        for mid in a.modules:
            m = by_id[mid]
            p = np.asarray(m.position, dtype=float).reshape(3)
            m.position = o + Q @ (dR @ (Q.T @ (p - o)) + t)
            m.rotation = A @ np.asarray(m.rotation, dtype=float).reshape(3, 3)
    return out


def _apply_many(deltas: Mapping, known: dict, frames: Mapping, by_id: dict) -> bool:
    """`apply_deltas`' moves of many alignables at once, vectorised; False (nothing done) when
    a module is in two moved alignables (their order matters: the loop does them in turn).
    A zero delta leaves its modules as they are."""
    names = list(deltas)
    d = np.array([_delta_vector(n, deltas[n]) for n in names]).reshape(len(names), NDOF)
    moved = np.flatnonzero(np.any(d != 0.0, axis=1))
    mods = [known[names[k]].modules for k in moved]
    ids = [mid for ms in mods for mid in ms]
    if len(set(ids)) != len(ids):
        return False
    o = np.array([np.asarray(frames[names[k]][0], dtype=float).reshape(3) for k in moved]).reshape(-1, 3)
    Q = np.array([np.asarray(frames[names[k]][1], dtype=float).reshape(3, 3) for k in moved]).reshape(-1, 3, 3)
    dR = delta_rotations(d[moved, 3:])
    t = d[moved, :3]
    owner = np.repeat(np.arange(len(moved)), [len(ms) for ms in mods])
    ms = [by_id[mid] for mid in ids]
    p = np.array([np.asarray(m.position, dtype=float).reshape(3) for m in ms]).reshape(-1, 3)
    R = np.array([np.asarray(m.rotation, dtype=float).reshape(3, 3) for m in ms]).reshape(-1, 3, 3)
    Qo, oo = Q[owner], o[owner]
    # p' = o + Q (dR Q^T (p - o) + t),  R' = Q dR Q^T R
    u = np.einsum("nji,nj->ni", Qo, p - oo)
    u = np.einsum("nij,nj->ni", dR[owner], u) + t[owner]
    p_new = oo + np.einsum("nij,nj->ni", Qo, u)
    A = np.einsum("kij,kjl,kml->kim", Q, dR, Q)
    R_new = np.einsum("nij,njk->nik", A[owner], R)
    for m, pn, rn in zip(ms, p_new, R_new):
        m.position, m.rotation = pn, rn
    return True


def delta_rotations(angles) -> np.ndarray:
    """`delta_rotation` of many (rx, ry, rz) rows at once: (n, 3, 3)."""
    a = np.asarray(angles, dtype=float).reshape(-1, 3)
    ca, sa = np.cos(a[:, 0]), np.sin(a[:, 0])
    cb, sb = np.cos(a[:, 1]), np.sin(a[:, 1])
    cc, sc = np.cos(a[:, 2]), np.sin(a[:, 2])
    # Rz(c) Ry(b) Rx(a)
    return np.stack([np.stack([cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa], axis=-1),
                     np.stack([sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa], axis=-1),
                     np.stack([-sb, cb * sa, cb * ca], axis=-1)], axis=1)


def compose_many(alpha, delta) -> np.ndarray:
    """`compose` of many rows at once: alpha, delta (n, 6) -> (n, 6)."""
    a = np.asarray(alpha, dtype=float).reshape(-1, NDOF)
    d = np.asarray(delta, dtype=float).reshape(-1, NDOF)
    dRa, dRd = delta_rotations(a[:, 3:]), delta_rotations(d[:, 3:])
    t = np.einsum("nij,nj->ni", dRd, a[:, :3]) + d[:, :3]
    return np.column_stack([t, _angles(np.einsum("nij,njk->nik", dRd, dRa))])


def compose(alpha, delta) -> np.ndarray:
    """The single delta (same frame) equivalent to applying ``alpha`` and then ``delta``.

    From the contract, with u = Q^T (p - o): alpha gives u1 = dR_a u + t_a,
    then delta gives dR_d u1 + t_d = (dR_d dR_a) u + (dR_d t_a + t_d), so
    dR_tot = dR_d dR_a and t_tot = dR_d t_a + t_d (both steps in the same frame).
    """
    return compose_many(_delta_vector("alpha", alpha)[None], _delta_vector("delta", delta)[None])[0]


def compose_jacobian(alpha) -> np.ndarray:
    """J = d compose(alpha, delta) / d delta at delta = 0 (6 x 6, dofs in DOFS order).

    The alignment's steps are small deltas applied after the current ones, so the
    constants' covariance is J C_step J^T and a constraint on the total deltas is
    linear in the step through J. From compose: t = dR_d t_a + t_d with
    dR_d = 1 + [w_d]x, so dt/dt_d = 1 and dt/dw_d = -[t_a]x (a rotation about the
    frame origin moves the translated centre); the angles of dR_d dR_a change by
    E^-1 w_d, where E = [Rz Ry e_x, Rz e_y, e_z] maps the rates of the angles
    (rx, ry, rz) of Rz Ry Rx to the rotation vector.
    """
    a = _delta_vector("alpha", alpha)
    tx, ty, tz = a[:3]
    J = np.eye(NDOF)
    J[:3, 3:] = -np.array([[0.0, -tz, ty], [tz, 0.0, -tx], [-ty, tx, 0.0]])
    Rz, Ry = rot_z(a[5]), rot_y(a[4])
    E = np.column_stack([Rz @ Ry @ np.array([1.0, 0.0, 0.0]), Rz @ np.array([0.0, 1.0, 0.0]),
                         np.array([0.0, 0.0, 1.0])])
    J[3:, 3:] = np.linalg.inv(E)
    return J


# --------------------------------------------------------------------------------------
# selections and parameter lists
# --------------------------------------------------------------------------------------

def select_alignables(geometry: Geometry, spec) -> list:
    """Alignable names matching ``spec``, in the geometry's order, without duplicates.

    spec: "all" or "*" (every alignable), a name or glob pattern (fnmatch,
    case-sensitive: "L*" is the left VELO half), or a list of names/patterns.
    Each pattern must match at least one alignable: otherwise InputError naming
    it (a constraint on nothing).
    """
    names = [a.name for a in geometry.alignables]
    name_set = set(names)
    if spec is None:
        raise InputError("alignable selection is empty (a constraint on nothing)")
    if isinstance(spec, str):
        patterns = [spec]
    else:
        patterns = list(spec)
    if not patterns:
        raise InputError("alignable selection is empty (a constraint on nothing)")
    chosen = set()
    for pat in patterns:
        if not isinstance(pat, str):
            raise InputError(f"alignable selection: expected a name or pattern, got {pat!r}")
        if pat in ("all", "*"):
            hits = names
        elif pat in name_set:
            hits = [pat]
        else:
            hits = [n for n in names if fnmatch.fnmatchcase(n, pat)]
        if not hits:
            raise InputError(f"alignable selection {pat!r} matches no alignable (a constraint on nothing); "
                             f"known: {_names_list(names)}")
        chosen.update(hits)
    return [n for n in names if n in chosen]


def parse_params(params) -> list:
    """[(name, dof)] from (name, dof) pairs or "name.dof" strings; InputError on a bad dof."""
    out = []
    for p in params:
        if isinstance(p, str):
            if "." not in p:
                raise InputError(f"parameter {p!r}: expected 'alignable.dof'")
            name, dof = p.rsplit(".", 1)
        else:
            name, dof = p
        if dof not in _DOF_INDEX:
            raise InputError(f"parameter {name}.{dof}: unknown dof {dof!r}; valid: {', '.join(DOFS)}")
        out.append((str(name), str(dof)))
    return out


def deltas_from_params(params, values) -> dict:
    """name -> (6,) delta from a parameter list and its values (unlisted dofs 0)."""
    params = parse_params(params)
    values = np.asarray(values, dtype=float).ravel()
    if values.shape != (len(params),):
        raise InputError(f"expected {len(params)} parameter values, got {values.size}")
    out = {}
    for (name, dof), v in zip(params, values):
        out.setdefault(name, np.zeros(NDOF))[_DOF_INDEX[dof]] += v
    return out


def params_from_deltas(params, deltas: Mapping) -> np.ndarray:
    """The values of the listed parameters in ``deltas`` (0 where absent)."""
    params = parse_params(params)
    vecs = {n: _delta_vector(n, v) for n, v in deltas.items()}
    return np.array([vecs[n][_DOF_INDEX[d]] if n in vecs else 0.0 for n, d in params])


# --------------------------------------------------------------------------------------
# global modes
# --------------------------------------------------------------------------------------

def _set_frames(geometry, names, frames):
    names = select_alignables(geometry, names)
    if frames is None:
        fr = alignable_frames(geometry, names)
    else:
        missing = [n for n in names if n not in frames]
        if missing:
            raise InputError(f"no frame given for alignable(s) {_names_list(missing)}")
        fr = {n: (np.asarray(frames[n][0], dtype=float).reshape(3),
                  np.asarray(frames[n][1], dtype=float).reshape(3, 3)) for n in names}
    return names, fr


def set_center(geometry: Geometry, names, frames=None) -> np.ndarray:
    """c = the mean of the set's alignable-frame origins (nominal frames)."""
    names, fr = _set_frames(geometry, names, frames)
    return np.mean([fr[n][0] for n in names], axis=0)


def _check_param_names(geometry, params):
    known = {a.name for a in geometry.alignables}
    unknown = sorted({n for n, _ in params if n not in known})
    if unknown:
        raise InputError(f"parameters name unknown alignable(s) {_names_list(unknown)}")


def mode_vectors(geometry: Geometry, names, params, frames=None, tol: float = 1e-12) -> dict:
    """mode -> (len(params),) parameter change produced by a unit global motion of the set.

    Linearised, about the set's centre c (mean of its frame origins, z_c its z):
    Tx/Ty/Tz: t_i = Q_i^T e, omega_i = 0; Rx/Ry/Rz (about c): omega_i = Q_i^T e,
    t_i = Q_i^T (e x (o_i - c)); Szx/Szy: t_i = Q_i^T ((z_i - z_c) e_x / e_y);
    Szz: t_i = Q_i^T ((z_i - z_c) e_z). Only parameters of the set's
    alignables are non-zero; dofs not in ``params`` are dropped. Modes whose
    vector is zero over ``params`` (max |v| <= tol: e.g. Tz when no Tz is free,
    or the shearings when all z_i are equal) are left out; the others come in
    the order of ALL_MODES.
    """
    params = parse_params(params)
    _check_param_names(geometry, params)
    names, fr = _set_frames(geometry, names, frames)
    c = np.mean([fr[n][0] for n in names], axis=0)
    eye = np.eye(3)
    motions = {}  # mode -> name -> (6,) delta
    for k, ax in enumerate("xyz"):
        e = eye[k]
        motions[f"T{ax}"] = {n: np.concatenate([fr[n][1].T @ e, np.zeros(3)]) for n in names}
        motions[f"R{ax}"] = {n: np.concatenate([fr[n][1].T @ np.cross(e, fr[n][0] - c), fr[n][1].T @ e])
                             for n in names}
        motions[f"Sz{ax}"] = {n: np.concatenate([fr[n][1].T @ ((fr[n][0][2] - c[2]) * e), np.zeros(3)])
                              for n in names}
    out = {}
    for mode in ALL_MODES:
        mv = motions[mode]
        v = np.array([mv[n][_DOF_INDEX[d]] if n in mv else 0.0 for n, d in params])
        if np.max(np.abs(v), initial=0.0) > tol:
            out[mode] = v
    return out


def mode_constraints(geometry: Geometry, names, params, modes=None, frames=None, tol: float = 1e-12):
    """(mode_names, G (n_modes, len(params))): linear constraint rows on the set's global modes.

    Each alignable's delta (t_i, omega_i) becomes W_i = Q_i omega_i and
    T_i = Q_i t_i - W_i x (o_i - c). Rows: Tx, Ty, Tz = mean over the set of
    T_i; Rx, Ry, Rz = mean of W_i; Szx = sum (z_i - z_c) T_i,x / sum (z_i - z_c)^2
    (Szy: T_i,y; Szz: T_i,z). Means run over all alignables of the set (also
    those without free parameters, which contribute 0). ``modes``: subset of
    ALL_MODES (default all). A mode is dropped when its row is zero over
    ``params`` (max |row| <= tol; e.g. Tz with no Tz free) or, for Szx/Szy/Szz,
    when all z_i are equal; a dropped mode that was explicitly requested gives
    a ModeWarning saying why.
    """
    params = parse_params(params)
    _check_param_names(geometry, params)
    explicit = modes is not None
    if modes is None:
        modes = list(ALL_MODES)
    elif isinstance(modes, str):
        modes = [modes]
    bad = [m for m in modes if m not in ALL_MODES]
    if bad:
        raise InputError(f"unknown global mode(s) {_names_list(bad)}; valid: {', '.join(ALL_MODES)}")
    names, fr = _set_frames(geometry, names, frames)
    n_set = len(names)
    c = np.mean([fr[n][0] for n in names], axis=0)
    dz = {n: fr[n][0][2] - c[2] for n in names}
    s_zz = sum(v * v for v in dz.values())
    z_extent = max(dz.values()) - min(dz.values())
    flat = z_extent <= 1e-9 * max(1.0, float(np.max(np.abs([fr[n][0] for n in names]))))
    rows = {m: np.zeros(len(params)) for m in ALL_MODES}
    for j, (n, d) in enumerate(params):
        if n not in fr:
            continue
        o, Q = fr[n]
        k = _DOF_INDEX[d]
        e = np.zeros(NDOF)
        e[k] = 1.0
        W = Q @ e[3:]
        T = Q @ e[:3] - np.cross(W, o - c)
        for a, ax in enumerate("xyz"):
            rows[f"T{ax}"][j] = T[a] / n_set
            rows[f"R{ax}"][j] = W[a] / n_set
            if not flat:
                rows[f"Sz{ax}"][j] = dz[n] * T[a] / s_zz
    kept = []
    for m in modes:
        if m in kept:
            continue
        why = None
        if m.startswith("Sz") and flat:
            why = "all alignables of the set are at the same z"
        elif np.max(np.abs(rows[m]), initial=0.0) <= tol:
            why = "no free parameter of the set moves it"
        if why is not None:
            if explicit:
                warnings.warn(f"global mode {m} of {_names_list(names, 4)} dropped: {why}", ModeWarning,
                              stacklevel=2)
            continue
        kept.append(m)
    G = np.array([rows[m] for m in kept]).reshape(len(kept), len(params))
    return kept, G


# --------------------------------------------------------------------------------------
# misalignment scenarios
# --------------------------------------------------------------------------------------

def _rigid_delta(o, Q, center, D, T) -> np.ndarray:
    """The delta in frame (o, Q) that moves every point as x -> center + D (x - center) + T (exact)."""
    dR = Q.T @ D @ Q
    t = Q.T @ (center + D @ (o - center) + T - o)
    return np.concatenate([t, angles_from_rotation(dR)])


def random_misalignment(geometry: Geometry, sigma: Mapping, seed, alignables=None, exclude=()) -> dict:
    """name -> (6,) Gaussian deltas, sigma[dof] per dof (dofs not in sigma: 0).

    All dofs in ``sigma`` are misaligned, whether or not the alignable aligns
    them. ``alignables``: a selection spec (default all); ``exclude``: names or
    patterns left out (each must match). The draws are made for every
    alignable of the geometry in its order, so an alignable's delta depends
    only on the seed and its position, not on the selection.
    """
    bad = [k for k in sigma if k not in _DOF_INDEX]
    if bad:
        raise InputError(f"random_misalignment: unknown dof(s) {_names_list(bad)}; valid: {', '.join(DOFS)}")
    s = np.zeros(NDOF)
    for k, v in sigma.items():
        v = float(v)
        if not np.isfinite(v) or v < 0:
            raise InputError(f"random_misalignment: sigma of {k} must be finite and >= 0, got {v}")
        s[_DOF_INDEX[k]] = v
    all_names = [a.name for a in geometry.alignables]
    chosen = set(all_names if alignables is None else select_alignables(geometry, alignables))
    if exclude:
        chosen -= set(select_alignables(geometry, [exclude] if isinstance(exclude, str) else list(exclude)))
    rng = np.random.default_rng(seed)
    draws = rng.standard_normal((len(all_names), NDOF))
    return {n: draws[i] * s for i, n in enumerate(all_names) if n in chosen}


def rigid_set_motion(geometry: Geometry, names, T=(0.0, 0.0, 0.0), W=(0.0, 0.0, 0.0), frames=None) -> dict:
    """Deltas moving the whole set rigidly about its centre c, exactly.

    Every point moves as x -> c + dR_W (x - c) + T with dR_W =
    delta_rotation(*W) (the contract's angle convention) and c = set_center.
    """
    names, fr = _set_frames(geometry, names, frames)
    T = np.asarray(T, dtype=float).reshape(3)
    D = delta_rotation(*np.asarray(W, dtype=float).reshape(3))
    c = np.mean([fr[n][0] for n in names], axis=0)
    return {n: _rigid_delta(fr[n][0], fr[n][1], c, D, T) for n in names}


def _dz(geometry, names, frames):
    names, fr = _set_frames(geometry, names, frames)
    c = np.mean([fr[n][0] for n in names], axis=0)
    return names, fr, c, {n: fr[n][0][2] - c[2] for n in names}


def z_shear(geometry: Geometry, names, ax: float, ay: float = 0.0, frames=None) -> dict:
    """Translations x += ax (z_i - z_c), y += ay (z_i - z_c) of each alignable (no rotation)."""
    names, fr, c, dz = _dz(geometry, names, frames)
    return {n: np.concatenate([fr[n][1].T @ np.array([ax * dz[n], ay * dz[n], 0.0]), np.zeros(3)])
            for n in names}


def z_scale(geometry: Geometry, names, s: float, frames=None) -> dict:
    """Translations z += s (z_i - z_c) of each alignable (no rotation)."""
    names, fr, c, dz = _dz(geometry, names, frames)
    return {n: np.concatenate([fr[n][1].T @ np.array([0.0, 0.0, s * dz[n]]), np.zeros(3)]) for n in names}


def twist(geometry: Geometry, names, k: float, frames=None) -> dict:
    """Each alignable rotated rigidly (exactly) by the angle k (z_i - z_c) about the
    line parallel to z through the set's centre c."""
    names, fr, c, dz = _dz(geometry, names, frames)
    return {n: _rigid_delta(fr[n][0], fr[n][1], c, rot_z(k * dz[n]), np.zeros(3)) for n in names}


def bowing(geometry: Geometry, names, amplitude: float, axis: str = "x", half_length: Optional[float] = None,
           z_center: Optional[float] = None, frames=None) -> dict:
    """Translations along ``axis`` (x, y or z) of amplitude (1 - ((z_i - z0) / h)^2).

    z0 = ``z_center`` (default z_c, the z of the set's centre); h = ``half_length``
    (default max |z_i - z0|, so the farthest alignable does not move).
    """
    if axis not in _AXES:
        raise InputError(f"bowing: axis must be x, y or z, got {axis!r}")
    names, fr, c, _ = _dz(geometry, names, frames)
    z0 = c[2] if z_center is None else float(z_center)
    dz = {n: fr[n][0][2] - z0 for n in names}
    h = max(abs(v) for v in dz.values()) if half_length is None else float(half_length)
    if not h > 0:
        raise InputError("bowing: half_length must be > 0 (all alignables of the set at the same z?)")
    e = np.eye(3)[_AXES[axis]]
    return {n: np.concatenate([fr[n][1].T @ (amplitude * (1.0 - (dz[n] / h) ** 2) * e), np.zeros(3)])
            for n in names}


def add_deltas(*dicts: Mapping) -> dict:
    """The sum, name by name, of delta dicts (a small-motion superposition, not compose)."""
    out = {}
    for d in dicts:
        for n, v in d.items():
            vec = _delta_vector(n, v)
            out[n] = out[n] + vec if n in out else vec.copy()
    return out
