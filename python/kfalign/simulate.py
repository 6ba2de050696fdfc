"""Monte Carlo of tracks through a Geometry, and built-in detectors.

Vectorised over tracks (numpy), looping over the planes. Units: mm, GeV, rad, tesla.

Model (shared theory.md section 1, spec/formats.md):

- Propagation is a straight line without field and an exact helix in a constant
  field B of any direction (Lorentz force, dd/ds = kappa q/p d x B with
  kappa = 0.299792458e-3 GeV/(T mm)). The crossing with a plane n.(x - o) = 0 of
  any orientation is found analytically (straight line) or by Newton iteration on
  the path length (helix).
- Planes (modules and scatterers) are visited in the order of their origin z:
  increasing z for forward tracks (d_z > 0 at the start), decreasing for backward
  ones; a plane is crossed only if it lies ahead (path length > 0) and the crossing
  point is inside its bounds (a local u/v box and/or an r/phi range; no bounds: an
  infinite plane).
- A crossed module records the contract's measured value(s) of the true crossing
  point (pixel u, v; strip u; radial r; azimuthal phi) plus Gaussian noise of the
  module resolution. Then, if x_over_x0 > 0, the direction is deflected by two
  independent Gaussian projected angles of width theta0 (Highland, with the path
  length x_over_x0 / |cos(angle to the normal)|) in two directions perpendicular
  to the momentum. No energy loss.
- Tracks that are not fittable are dropped: fewer than ``min_hits`` measured
  coordinates (default 5 without field, 6 with), or a degenerate straight-line
  fit (position or slope error at the centre of the track's hits above
  ``max_fit_error``; this removes e.g. VELO tracks with R hits only).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Union

import numpy as np

from .geometry import Geometry, Module, rot_x, rot_y, rot_z
from .io import Hits

__all__ = [
    "KAPPA",
    "PION_MASS",
    "Truth",
    "highland_theta0",
    "telescope",
    "velo",
    "velo_pixel",
    "VELO_Z_LEFT",
    "simulate_tracks",
    "helix_step",
]

#: GeV / (T mm): curvature 1/R = KAPPA |q| B / p_T
KAPPA = 0.299792458e-3
PION_MASS = 0.13957
#: silicon radiation length, mm
SI_X0 = 93.7

#: z (mm) of the left-half VELO modules (R sensor); the right half is +15 mm
VELO_Z_LEFT = (-175.0, -145.0, -115.0, -85.0, -55.0, -25.0, 5.0, 35.0, 65.0, 95.0,
               125.0, 155.0, 185.0, 215.0, 245.0, 275.0, 435.0, 585.0, 635.0, 685.0, 735.0)


# --------------------------------------------------------------------------------------
# physics helpers
# --------------------------------------------------------------------------------------

def highland_theta0(p, x_over_x0_path, mass: float = PION_MASS, q=1):
    """Highland width of the projected scattering angle (rad).

    theta0 = 13.6e-3 GeV / (beta p) * |q| * sqrt(x) * (1 + 0.038 ln x),
    x = path length in radiation lengths (the plane's x_over_x0 over |cos| of the
    crossing angle), beta = p / sqrt(p^2 + m^2). Returns 0 where x <= 0.
    """
    p = np.asarray(p, dtype=float)
    x = np.asarray(x_over_x0_path, dtype=float)
    q = np.asarray(q, dtype=float)
    beta = p / np.sqrt(p * p + mass * mass)
    xs = np.where(x > 0, x, 1.0)
    th = 13.6e-3 / (beta * p) * np.abs(q) * np.sqrt(xs) * (1.0 + 0.038 * np.log(xs))
    th = np.where(x > 0, th, 0.0)
    return th if th.ndim else float(th)


def helix_step(x, d, s, K, b):
    """Move along an exact helix by path length s.

    x, d: (N, 3) positions and unit directions; s: (N,) path lengths;
    K: (N,) signed curvature kappa q |B| / p (1/mm); b: (3,) unit field direction,
    or None for a straight line. dd/ds = K d x b. Returns the new (x, d).
    """
    if b is None:
        return x + s[:, None] * d, d
    dpar = d @ b
    dperp = d - dpar[:, None] * b
    dxb = np.cross(d, b)
    th = K * s
    f1 = s * np.sinc(th / np.pi)  # sin(K s) / K
    f2 = s * np.sin(0.5 * th) * np.sinc(th / (2.0 * np.pi))  # (1 - cos K s) / K
    xn = x + (dpar * s)[:, None] * b + f1[:, None] * dperp + f2[:, None] * dxb
    dn = dpar[:, None] * b + np.cos(th)[:, None] * dperp + np.sin(th)[:, None] * dxb
    return xn, dn


def _intersect(x, d, K, b, o, n, tol=1e-10, max_iter=50):
    """Crossing of the plane n.(x - o) = 0 ahead of each track.

    Returns (idx, xn, dn): the indices of the tracks that cross the plane ahead
    (path length s > 0; Newton converged in a field), their crossing points and
    directions there.
    """
    nd = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((o - x) @ n) / nd
    ok = np.isfinite(s) & (np.abs(nd) > 1e-12)
    if b is None:
        idx = np.nonzero(ok & (s > 0))[0]
        return idx, x[idx] + s[idx, None] * d[idx], d[idx]
    idx = np.nonzero(ok)[0]
    x, d, K, s = x[idx], d[idx], K[idx], s[idx]
    good = np.ones(len(idx), bool)
    for _ in range(max_iter):
        xn, dn = helix_step(x, d, s, K, b)
        g = (xn - o) @ n
        gp = dn @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            ds = g / gp
        good &= np.isfinite(ds)
        ds = np.where(good, ds, 0.0)
        s = s - ds
        if np.all(np.abs(ds) <= 1e-13 * (1.0 + np.abs(s))):
            break
    xn, dn = helix_step(x, d, s, K, b)
    good &= np.abs((xn - o) @ n) < tol
    good &= s > 0
    return idx[good], xn[good], dn[good]


def _in_bounds(loc, bounds):
    """loc: (N, 3) local coordinates; bounds: contract bounds dict or None."""
    inside = np.ones(len(loc), dtype=bool)
    if not bounds:
        return inside
    u, v = loc[:, 0], loc[:, 1]
    if "u" in bounds:
        lo, hi = bounds["u"]
        inside &= (u >= lo) & (u <= hi)
    if "v" in bounds:
        lo, hi = bounds["v"]
        inside &= (v >= lo) & (v <= hi)
    if "r" in bounds:
        lo, hi = bounds["r"]
        r = np.hypot(u, v)
        inside &= (r >= lo) & (r <= hi)
    if "phi" in bounds:
        lo, hi = bounds["phi"]
        width = hi - lo
        if width < 2 * np.pi:
            phi = np.arctan2(v, u)
            inside &= np.mod(phi - lo, 2 * np.pi) <= width
    return inside


def _measure(loc, measurement):
    """Noise-free measured values (N, 2) of local points (v column NaN for 1-D)."""
    u, v = loc[:, 0], loc[:, 1]
    out = np.full((len(loc), 2), np.nan)
    if measurement == "pixel":
        out[:, 0], out[:, 1] = u, v
    elif measurement == "strip":
        out[:, 0] = u
    elif measurement == "radial":
        out[:, 0] = np.hypot(u, v)
    elif measurement == "azimuthal":
        out[:, 0] = np.arctan2(v, u)
    else:
        raise ValueError(f"unknown measurement type {measurement!r}")
    return out


def _local_gradient(loc, measurement):
    """d(measured)/d(u, v): (N, 2, 2), rows = measured coordinates (row 1 zero for 1-D)."""
    u, v = loc[:, 0], loc[:, 1]
    A = np.zeros((len(loc), 2, 2))
    if measurement == "pixel":
        A[:, 0, 0] = 1.0
        A[:, 1, 1] = 1.0
    elif measurement == "strip":
        A[:, 0, 0] = 1.0
    elif measurement == "radial":
        r = np.hypot(u, v)
        A[:, 0, 0], A[:, 0, 1] = u / r, v / r
    elif measurement == "azimuthal":
        r2 = u * u + v * v
        A[:, 0, 0], A[:, 0, 1] = -v / r2, u / r2
    return A


def _scatter(d, theta0, rng):
    """Deflect unit directions d (N, 3) by two Gaussian projected angles of width theta0.

    With e1, e2 orthonormal and perpendicular to d, d' = norm(d + tan(a1) e1 + tan(a2) e2):
    the projected angles atan2(d'.e_i, d'.d) are exactly a_i ~ N(0, theta0).
    """
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    use_y = np.abs(dy) < 0.9
    # e1 = d x a, a = y (or x where d is close to y)
    e1 = np.where(use_y[:, None], np.column_stack([-dz, np.zeros_like(dz), dx]),
                  np.column_stack([np.zeros_like(dz), dz, -dy]))
    e1 /= np.sqrt(np.einsum("ij,ij->i", e1, e1))[:, None]
    e2 = np.column_stack([dy * e1[:, 2] - dz * e1[:, 1], dz * e1[:, 0] - dx * e1[:, 2],
                          dx * e1[:, 1] - dy * e1[:, 0]])
    ang = np.tan(rng.standard_normal((len(d), 2)) * theta0[:, None])
    dn = d + ang[:, :1] * e1 + ang[:, 1:] * e2
    return dn / np.sqrt(np.einsum("ij,ij->i", dn, dn))[:, None]


# --------------------------------------------------------------------------------------
# built-in detectors
# --------------------------------------------------------------------------------------

def _field_vec(field):
    if field is None:
        return None
    f = np.asarray(field, dtype=float).reshape(3)
    return f


def telescope(n_planes: int = 12, spacing: float = 20.0, resolution=0.004,
              x_over_x0: float = 0.0032, measurement: str = "pixel",
              half_size=(20.0, 10.0), field=None, stereo=None, tilt=None,
              name: str = "telescope") -> Geometry:
    """A beam telescope: n_planes planes at z = 0, spacing, 2 spacing, ...

    measurement: "pixel" (u, v) or "strip" (u). ``stereo``: rotation angle(s)
    about each plane's normal w (a list, cycled over the planes; a scalar applies
    to all); default for strips: alternating 0, pi/2 so both coordinates are
    measured. ``tilt``: (a, b), every plane rotated about x by a and about y by b
    (R = Ry(b) Rx(a) Rz(stereo)). Bounds: u in [-hu, hu], v in [-hv, hv] (local).
    Module ids 0..n-1, names mod00, mod01, ...; field: None or (3,) tesla.
    """
    if measurement not in ("pixel", "strip"):
        raise ValueError("telescope measurement must be 'pixel' or 'strip'")
    if stereo is None:
        stereo = [0.0, np.pi / 2] if measurement == "strip" else [0.0]
    stereo = list(np.atleast_1d(np.asarray(stereo, dtype=float)))
    a, b = (0.0, 0.0) if tilt is None else (float(tilt[0]), float(tilt[1]))
    hu, hv = float(half_size[0]), float(half_size[1])
    dim = 2 if measurement == "pixel" else 1
    res = np.broadcast_to(np.atleast_1d(np.asarray(resolution, dtype=float)), (dim,)).copy()
    modules = []
    for i in range(n_planes):
        R = rot_y(b) @ rot_x(a) @ rot_z(stereo[i % len(stereo)])
        modules.append(Module(id=i, position=np.array([0.0, 0.0, i * spacing]), rotation=R,
                              measurement=measurement, resolution=res.copy(),
                              x_over_x0=float(x_over_x0),
                              bounds={"u": (-hu, hu), "v": (-hv, hv)}, name=f"mod{i:02d}"))
    return Geometry(name=name, modules=modules, field=_field_vec(field))


def _velo_z(n_stations, z_positions):
    if z_positions is not None:
        z = [float(v) for v in z_positions]
        if len(z) != n_stations:
            raise ValueError("z_positions must have n_stations entries")
        return z
    z = list(VELO_Z_LEFT[:n_stations])
    while len(z) < n_stations:
        z.append(z[-1] + 50.0)
    return z


def velo(n_stations: int = 21, z_positions: Optional[Sequence[float]] = None,
         half_offset: float = 15.0, sensor_gap: float = 2.0,
         r_resolution: float = 0.010, phi_resolution: float = 0.0004,
         x_over_x0: float = 0.3 / SI_X0, r_range=(8.2, 42.0), phi_overlap: float = 0.1,
         field=None, name: str = "velo") -> Geometry:
    """An LHCb-VELO-like R/phi vertex detector.

    Stations s = 0..n-1; the left half (x > 0) has its R sensor at z_s
    (default VELO_Z_LEFT: -175 .. 275 every 30 mm, then 435, 585, 635, 685, 735)
    and its phi sensor at z_s + sensor_gap; the right half (x < 0) sits at
    z_s + half_offset (and + sensor_gap), rotated by pi about z. Each sensor:
    300 um silicon, bounds r in r_range, local phi in
    [-pi/2 - phi_overlap, pi/2 + phi_overlap] (halves overlap near x = 0).
    Module ids: 4 s + (0: left R, 1: left phi, 2: right R, 3: right phi);
    names L03R, L03Phi, R03R, R03Phi; one alignable per sensor.
    """
    zs = _velo_z(n_stations, z_positions)
    bounds = {"r": (float(r_range[0]), float(r_range[1])),
              "phi": (-np.pi / 2 - phi_overlap, np.pi / 2 + phi_overlap)}
    modules = []
    for s, z in enumerate(zs):
        for h, (half, dz, R) in enumerate((("L", 0.0, np.eye(3)), ("R", half_offset, rot_z(np.pi)))):
            for k, (kind, meas, res) in enumerate((("R", "radial", r_resolution),
                                                   ("Phi", "azimuthal", phi_resolution))):
                modules.append(Module(id=4 * s + 2 * h + k,
                                      position=np.array([0.0, 0.0, z + dz + k * sensor_gap]),
                                      rotation=R.copy(), measurement=meas,
                                      resolution=np.array([float(res)]),
                                      x_over_x0=float(x_over_x0), bounds=dict(bounds),
                                      name=f"{half}{s:02d}{kind}"))
    modules.sort(key=lambda m: (m.position[2], m.id))
    return Geometry(name=name, modules=modules, field=_field_vec(field))


def velo_pixel(n_stations: int = 21, z_positions: Optional[Sequence[float]] = None,
               half_offset: float = 15.0, resolution: float = 0.012,
               x_over_x0: float = 0.3 / SI_X0, r_range=(8.2, 42.0), phi_overlap: float = 0.1,
               field=None, name: str = "velo-pixel") -> Geometry:
    """Like velo() but one 2-D pixel plane per module half (resolution 0.012 mm in u and v).

    Module ids 2 s + (0: left, 1: right); names L03, R03; same z layout as velo().
    """
    zs = _velo_z(n_stations, z_positions)
    bounds = {"r": (float(r_range[0]), float(r_range[1])),
              "phi": (-np.pi / 2 - phi_overlap, np.pi / 2 + phi_overlap)}
    modules = []
    for s, z in enumerate(zs):
        for h, (half, dz, R) in enumerate((("L", 0.0, np.eye(3)), ("R", half_offset, rot_z(np.pi)))):
            modules.append(Module(id=2 * s + h, position=np.array([0.0, 0.0, z + dz]),
                                  rotation=R.copy(), measurement="pixel",
                                  resolution=np.array([float(resolution)] * 2),
                                  x_over_x0=float(x_over_x0), bounds=dict(bounds),
                                  name=f"{half}{s:02d}"))
    return Geometry(name=name, modules=modules, field=_field_vec(field))


# --------------------------------------------------------------------------------------
# truth
# --------------------------------------------------------------------------------------

@dataclass
class Truth:
    """True quantities of a simulation.

    Per output track (aligned with the distinct (event, track) of the Hits, in
    the same order): event, track, p, q, origin (N, 3), direction (N, 3) unit
    initial direction, vertex (vertex id as in the Hits), n_coords (measured
    coordinates).

    Per hit (aligned with the Hits rows): hit_track (index into the per-track
    arrays), point (M, 3) true global crossing point, u_true / v_true (noise-free
    measured values, v_true NaN for 1-D), x, y, z (= point), tx, ty (dx/dz, dy/dz
    on the lower-z side of the plane: before the scattering in that plane for a
    forward track, after it for a backward one), qop (q/p), direction_in /
    direction_out (unit directions before and after the plane along the flight).

    Generated (all tracks, including those dropped): gen_event, gen_track, gen_p,
    gen_q, gen_origin, gen_direction, gen_accepted; event_vertex (n_events, 3):
    the generated vertex (or, for beam events, the origin of the event's first
    track) indexed by event number.
    """

    event: np.ndarray
    track: np.ndarray
    p: np.ndarray
    q: np.ndarray
    origin: np.ndarray
    direction: np.ndarray
    vertex: np.ndarray
    n_coords: np.ndarray
    hit_track: np.ndarray
    point: np.ndarray
    u_true: np.ndarray
    v_true: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    tx: np.ndarray
    ty: np.ndarray
    qop: np.ndarray
    direction_in: np.ndarray
    direction_out: np.ndarray
    gen_event: np.ndarray
    gen_track: np.ndarray
    gen_p: np.ndarray
    gen_q: np.ndarray
    gen_origin: np.ndarray
    gen_direction: np.ndarray
    gen_accepted: np.ndarray
    event_vertex: np.ndarray
    kind: str = "beam"
    seed: Optional[int] = None

    @property
    def state(self) -> np.ndarray:
        """(M, 5) true state (x, y, tx, ty, q/p) at each hit."""
        return np.column_stack([self.x, self.y, self.tx, self.ty, self.qop])

    @property
    def n_tracks(self) -> int:
        return len(self.event)


# --------------------------------------------------------------------------------------
# generation of the initial kinematics
# --------------------------------------------------------------------------------------

def _sample_momentum(momentum, n, rng):
    if callable(momentum):
        p = np.asarray(momentum(rng, n), dtype=float)
        if p.shape != (n,):
            raise ValueError("momentum sampler must return an array of shape (n,)")
        return p
    m = np.atleast_1d(np.asarray(momentum, dtype=float))
    if m.size == 1:
        return np.full(n, float(m[0]))
    if m.size == 2:  # log-uniform between the two values
        lo, hi = float(m[0]), float(m[1])
        return np.exp(rng.uniform(np.log(lo), np.log(hi), n))
    raise ValueError("momentum: a number, (lo, hi) for log-uniform, or a callable(rng, n)")


def _lowest_z(position, rotation, bounds):
    """Lowest global z of a (bounded) plane; its origin z for an unbounded one."""
    z0 = float(position[2])
    if not bounds:
        return z0
    ru, rv = abs(rotation[2, 0]), abs(rotation[2, 1])
    ext = 0.0
    if "u" in bounds and "v" in bounds:
        ext = ru * max(abs(b) for b in bounds["u"]) + rv * max(abs(b) for b in bounds["v"])
    elif "r" in bounds:
        ext = float(bounds["r"][1]) * np.hypot(ru, rv)
    return z0 - ext


def _default_spot(geometry):
    halves = []
    for m in geometry.modules:
        if m.bounds and "u" in m.bounds and "v" in m.bounds:
            hu = min(abs(b) for b in m.bounds["u"])
            hv = min(abs(b) for b in m.bounds["v"])
            halves.append(min(hu, hv))
    h = 0.8 * min(halves) if halves else 5.0
    return (h, h)


def _generate_beam(geometry, n, rng, momentum, spot, spot_shape, divergence, beam_slope,
                   z_start, tracks_per_event):
    sites_z = [m.position[2] for m in geometry.modules] + [s.position[2] for s in geometry.scatterers]
    z_ref = 0.5 * (min(m.position[2] for m in geometry.modules) + max(m.position[2] for m in geometry.modules))
    if z_start is None:
        lows = [_lowest_z(m.position, m.rotation, m.bounds) for m in geometry.modules]
        lows += [_lowest_z(s.position, s.rotation, s.bounds) for s in geometry.scatterers]
        z_start = min(min(lows), min(sites_z)) - 1.0
    if spot is None:
        spot = _default_spot(geometry)
    sx, sy = float(spot[0]), float(spot[1])
    if spot_shape == "uniform":
        xs, ys = rng.uniform(-sx, sx, n), rng.uniform(-sy, sy, n)
    elif spot_shape == "gaussian":
        xs, ys = rng.normal(0.0, sx, n), rng.normal(0.0, sy, n)
    else:
        raise ValueError("spot_shape must be 'uniform' or 'gaussian'")
    tx = float(beam_slope[0]) + rng.normal(0.0, divergence, n)
    ty = float(beam_slope[1]) + rng.normal(0.0, divergence, n)
    p = _sample_momentum(5.0 if momentum is None else momentum, n, rng)
    q = rng.choice(np.array([-1, 1]), n)
    dz = z_start - z_ref
    origin = np.column_stack([xs + tx * dz, ys + ty * dz, np.full(n, float(z_start))])
    d = np.column_stack([tx, ty, np.ones(n)])
    d /= np.linalg.norm(d, axis=1)[:, None]
    tpe = max(1, int(tracks_per_event))
    idx = np.arange(n)
    event, track = idx // tpe, idx % tpe
    n_ev = int(event[-1]) + 1 if n else 0
    first = np.searchsorted(event, np.arange(n_ev))
    event_vertex = origin[first] if n else np.zeros((0, 3))
    return event, track, p, q, origin, d, event_vertex


def _generate_vertex(n, rng, momentum, beam_spot, beam_spot_center, tracks_per_vertex, eta_range,
                     backward_fraction):
    lo, hi = (int(tracks_per_vertex), int(tracks_per_vertex)) if np.isscalar(tracks_per_vertex) \
        else (int(tracks_per_vertex[0]), int(tracks_per_vertex[1]))
    mult = []
    total = 0
    while total < n:
        m = int(rng.integers(lo, hi + 1))
        m = min(m, n - total)
        mult.append(m)
        total += m
    mult = np.asarray(mult, dtype=np.int64)
    n_ev = len(mult)
    c = np.asarray(beam_spot_center, dtype=float)
    sig = np.asarray(beam_spot, dtype=float)
    event_vertex = c + rng.standard_normal((n_ev, 3)) * sig
    event = np.repeat(np.arange(n_ev), mult)
    starts = np.concatenate([[0], np.cumsum(mult)[:-1]])
    track = np.arange(n) - np.repeat(starts, mult)
    eta = rng.uniform(eta_range[0], eta_range[1], n)
    phi = rng.uniform(-np.pi, np.pi, n)
    backward = rng.random(n) < backward_fraction
    theta = 2.0 * np.arctan(np.exp(-eta))
    theta = np.where(backward, np.pi - theta, theta)
    d = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    p = _sample_momentum((2.0, 100.0) if momentum is None else momentum, n, rng)
    q = rng.choice(np.array([-1, 1]), n)
    origin = event_vertex[event]
    return event, track, p, q, origin, d, event_vertex


def _generate_decay(n, rng, momentum, beam_spot, beam_spot_center, eta_range, mother_mass, daughter_masses):
    """Two-body decays at rest-frame-isotropic angles, boosted along a mother with
    pseudo-rapidity in eta_range (forward) and momentum from `momentum`; charges +1, -1."""
    n_ev = max(1, n // 2)
    c = np.asarray(beam_spot_center, dtype=float)
    sig = np.asarray(beam_spot, dtype=float)
    event_vertex = c + rng.standard_normal((n_ev, 3)) * sig
    M = float(mother_mass)
    m1, m2 = (float(daughter_masses[0]), float(daughter_masses[1]))
    if M <= m1 + m2:
        raise ValueError("mother mass must exceed the sum of the daughter masses")
    pstar = np.sqrt((M**2 - (m1 + m2) ** 2) * (M**2 - (m1 - m2) ** 2)) / (2 * M)
    cos_t = rng.uniform(-1, 1, n_ev)
    phi_s = rng.uniform(-np.pi, np.pi, n_ev)
    sin_t = np.sqrt(1 - cos_t**2)
    dstar = np.column_stack([sin_t * np.cos(phi_s), sin_t * np.sin(phi_s), cos_t])
    P = _sample_momentum((20.0, 100.0) if momentum is None else momentum, n_ev, rng)
    eta = rng.uniform(eta_range[0], eta_range[1], n_ev)
    phi = rng.uniform(-np.pi, np.pi, n_ev)
    theta = 2.0 * np.arctan(np.exp(-eta))
    u = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    E = np.sqrt(P**2 + M**2)
    gamma, bg = E / M, P / M
    out_p, out_d = [], []
    for sgn, m in ((1.0, m1), (-1.0, m2)):
        ps = sgn * pstar * dstar
        es = np.sqrt(pstar**2 + m**2)
        par = np.einsum("ij,ij->i", ps, u)
        lab = ps + ((gamma - 1) * par + bg * es)[:, None] * u
        pm = np.linalg.norm(lab, axis=1)
        out_p.append(pm)
        out_d.append(lab / pm[:, None])
    event = np.repeat(np.arange(n_ev), 2)
    track = np.tile([0, 1], n_ev)
    p = np.column_stack(out_p).ravel()
    d = np.stack(out_d, axis=1).reshape(-1, 3)
    q = np.tile([1, -1], n_ev)
    origin = event_vertex[event]
    return event, track, p, q, origin, d, event_vertex


# --------------------------------------------------------------------------------------
# simulation
# --------------------------------------------------------------------------------------

def _sites(geometry):
    """Modules and scatterers as (z, order, position, rotation, x_over_x0, bounds, module)."""
    sites = []
    for m in geometry.modules:
        sites.append((float(m.position[2]), 0, np.asarray(m.position, float),
                      np.asarray(m.rotation, float), float(m.x_over_x0), m.bounds, m))
    for s in geometry.scatterers:
        sites.append((float(s.position[2]), 1, np.asarray(s.position, float),
                      np.asarray(s.rotation, float), float(s.x_over_x0), s.bounds, None))
    sites.sort(key=lambda t: (t[0], t[1]))
    return sites


def _propagate(sites, tid, x, d, p, q, b, Bmag, mass, efficiency, rng, step0, rec):
    """Move the tracks tid (state x, d) through the sites in the given order; append hits to rec."""
    x = x.copy()
    d = d.copy()
    K = KAPPA * q * Bmag / p if b is not None else np.zeros(len(x))
    for k, (_, _, o, R, x0, bounds, mod) in enumerate(sites):
        n = R[:, 2]
        idx, xn, dn = _intersect(x, d, K, b, o, n)
        if len(idx) == 0:
            continue
        loc = (xn - o) @ R
        inb = _in_bounds(loc, bounds)
        if not np.all(inb):
            idx, xn, dn, loc = idx[inb], xn[inb], dn[inb], loc[inb]
        if len(idx) == 0:
            continue
        x[idx] = xn
        d_in = dn
        if mod is not None:
            mtrue = _measure(loc, mod.measurement)
            dim = mod.dim
            res = np.broadcast_to(np.atleast_1d(np.asarray(mod.resolution, float)), (dim,))
            meas = mtrue.copy()
            meas[:, :dim] += rng.standard_normal((len(idx), dim)) * res
            keep = None if efficiency >= 1.0 else rng.random(len(idx)) < efficiency
        if x0 > 0:
            cosang = np.abs(dn @ n)
            theta0 = highland_theta0(p[idx], x0 / cosang, mass, q[idx])
            d_out = _scatter(dn, theta0, rng)
        else:
            d_out = dn
        d[idx] = d_out
        if mod is None:
            continue
        # information of the hit on (X, Y) at fixed z (for the fittability check)
        A = _local_gradient(loc, mod.measurement)  # d m / d(u, v)
        P = np.array([[R[0, 0], R[1, 0]], [R[0, 1], R[1, 1]]])  # d(u, v) / d(X, Y)
        G = A @ P
        w = np.zeros(2)
        w[:dim] = 1.0 / np.asarray(res, float) ** 2
        info = np.column_stack([
            w[0] * G[:, 0, 0] ** 2 + w[1] * G[:, 1, 0] ** 2,
            w[0] * G[:, 0, 0] * G[:, 0, 1] + w[1] * G[:, 1, 0] * G[:, 1, 1],
            w[0] * G[:, 0, 1] ** 2 + w[1] * G[:, 1, 1] ** 2,
        ])
        r = dict(tid=tid[idx], step=step0 + k, module=mod.id, point=xn, d_in=d_in, d_out=d_out,
                 mtrue=mtrue, meas=meas, dim=dim, info=info)
        if keep is not None:
            for key in ("tid", "point", "d_in", "d_out", "mtrue", "meas", "info"):
                r[key] = r[key][keep]
        if len(r["tid"]):
            rec.append(r)


def _fit_errors(rec, n_tracks):
    """Straight-line least-squares position and slope errors at each track's mean hit z.

    Per hit, M = sum over its coordinates of grad^T grad / sigma^2 with grad = d m / d(X, Y);
    the 4x4 information on (x, y, tx, ty) at z_ref is [[M, M dz], [M dz, M dz^2]].
    """
    tid = np.concatenate([r["tid"] for r in rec])
    z = np.concatenate([r["point"][:, 2] for r in rec])
    info = np.concatenate([r["info"] for r in rec])
    cnt = np.bincount(tid, minlength=n_tracks).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        zmean = np.bincount(tid, weights=z, minlength=n_tracks) / np.maximum(cnt, 1.0)
    dz = z - zmean[tid]
    S = [[np.bincount(tid, weights=info[:, e] * dz ** k, minlength=n_tracks) for e in range(3)]
         for k in range(3)]
    J = np.empty((n_tracks, 4, 4))
    for k0, k1, blk in ((0, 0, 0), (0, 2, 1), (2, 0, 1), (2, 2, 2)):
        J[:, k0, k1] = S[blk][0]
        J[:, k0, k1 + 1] = J[:, k0 + 1, k1] = S[blk][1]
        J[:, k0 + 1, k1 + 1] = S[blk][2]
    wv, V = np.linalg.eigh(J)
    scale = np.max(np.abs(wv), axis=1, keepdims=True)
    good = wv > 1e-14 * np.where(scale > 0, scale, 1.0)
    inv = np.where(good, 1.0 / np.where(good, wv, 1.0), np.inf)
    with np.errstate(invalid="ignore"):
        C_diag = np.einsum("nai,ni,nai->na", V, inv, V)
    C_diag = np.where(np.isnan(C_diag), np.inf, C_diag)
    return np.sqrt(np.maximum(C_diag[:, 0], C_diag[:, 1])), np.sqrt(np.maximum(C_diag[:, 2], C_diag[:, 3]))


def simulate_tracks(geometry: Geometry, n_tracks: int, seed: int = 0, kind: str = "beam",
                    momentum: Union[None, float, Sequence[float], Callable] = None,
                    mass: float = PION_MASS, *,
                    spot=None, spot_shape: str = "uniform", divergence: float = 0.002,
                    beam_slope=(0.0, 0.0), z_start: Optional[float] = None, tracks_per_event: int = 1,
                    beam_spot=(0.05, 0.05, 50.0), beam_spot_center=(0.0, 0.0, 0.0),
                    tracks_per_vertex=(5, 20), eta_range=(2.0, 5.0), backward_fraction: float = 0.25,
                    efficiency: float = 1.0, min_hits: Optional[int] = None,
                    mother_mass: float = 3.0969, daughter_masses=(0.10566, 0.10566),
                    max_fit_error=(0.5, 0.005)):
    """Simulate n_tracks tracks through ``geometry``; returns (Hits, Truth).

    kind="beam": tracks start upstream of every plane (z_start, default just below
    the lowest plane) and pass through a spot centred on the axis at the middle z
    of the modules: uniform in [-spot, spot] (spot_shape="uniform", default spot =
    0.8 x the smallest module half-size) or Gaussian with sigmas ``spot``; slopes
    beam_slope + Gaussian(divergence); events of ``tracks_per_event`` tracks;
    vertex column -1. Default momentum 5 GeV.

    kind="vertex": events with a primary vertex Gaussian around beam_spot_center
    with sigmas beam_spot (x, y, z); tracks_per_vertex (lo, hi) tracks per event
    (uniform integers; the last event is cut to give exactly n_tracks generated);
    pseudo-rapidity uniform in eta_range, a fraction backward_fraction going
    backward (-z), uniform azimuth; default momentum log-uniform in 2-100 GeV.
    Vertex column 0, or -1 for events left with fewer than 2 tracks.

    kind="decay": two-body decays (default J/psi -> mu+ mu-: mother_mass,
    daughter_masses), n_tracks // 2 mothers at the beam spot, mother momentum
    log-uniform in 20-100 GeV (or `momentum`), mother eta in eta_range, decay
    isotropic in the rest frame; daughters q = +1, -1; vertex column as for "vertex".

    momentum: a number (fixed), (lo, hi) (log-uniform), or callable(rng, n) -> p.
    Charge +-1 at random. No energy loss.

    Dropped tracks (not fittable): fewer than min_hits measured coordinates
    (default 5 without field, 6 with), or a straight-line fit position/slope error
    above max_fit_error (mm, rad). n_tracks counts generated tracks.
    Hits rows: sorted by event, track, then along the flight.
    """
    rng = np.random.default_rng(seed)
    if kind == "beam":
        gen = _generate_beam(geometry, n_tracks, rng, momentum, spot, spot_shape, divergence,
                             beam_slope, z_start, tracks_per_event)
    elif kind == "vertex":
        gen = _generate_vertex(n_tracks, rng, momentum, beam_spot, beam_spot_center,
                               tracks_per_vertex, eta_range, backward_fraction)
    elif kind == "decay":
        gen = _generate_decay(n_tracks, rng, momentum, beam_spot, beam_spot_center, eta_range,
                              mother_mass, daughter_masses)
    else:
        raise ValueError("kind must be 'beam', 'vertex' or 'decay'")
    g_event, g_track, g_p, g_q, g_origin, g_dir, event_vertex = gen
    N = len(g_p)

    if geometry.field is not None and np.linalg.norm(geometry.field) > 0:
        B = np.asarray(geometry.field, float)
        Bmag = float(np.linalg.norm(B))
        b = B / Bmag
    else:
        b, Bmag = None, 0.0

    sites = _sites(geometry)
    rec = []
    all_ids = np.arange(N)
    fwd = all_ids[g_dir[:, 2] > 0]
    bwd = all_ids[g_dir[:, 2] < 0]
    for ids, order, step0 in ((fwd, sites, 0), (bwd, sites[::-1], len(sites))):
        if len(ids):
            _propagate(order, ids, g_origin[ids], g_dir[ids], g_p[ids], g_q[ids].astype(float),
                       b, Bmag, mass, efficiency, rng, step0, rec)

    if min_hits is None:
        min_hits = 5 if b is None else 6
    n_coords = np.zeros(N, np.int64)
    n_hit = np.zeros(N, np.int64)
    for r in rec:
        n_coords[r["tid"]] += r["dim"]
        n_hit[r["tid"]] += 1
    if rec:
        pos_err, slope_err = _fit_errors(rec, N)
        accepted = (n_coords >= min_hits) & (pos_err <= max_fit_error[0]) & (slope_err <= max_fit_error[1])
    else:
        accepted = np.zeros(N, bool)

    # output layout: tracks in generation order (event, track), hits in step order
    acc_ids = np.nonzero(accepted)[0]
    n_out = np.where(accepted, n_hit, 0)
    start = np.concatenate([[0], np.cumsum(n_out)[:-1]]) if N else np.zeros(0, np.int64)
    M = int(n_out.sum())
    filled = np.zeros(N, np.int64)
    h_tid = np.empty(M, np.int64)
    module = np.empty(M, np.int32)
    meas = np.empty((M, 2))
    mtrue = np.empty((M, 2))
    point = np.empty((M, 3))
    din = np.empty((M, 3))
    dout = np.empty((M, 3))
    for r in sorted(rec, key=lambda r: r["step"]):
        t = r["tid"]
        sel = accepted[t]
        every = bool(np.all(sel))
        if not every:
            t = t[sel]
        pos = start[t] + filled[t]
        filled[t] += 1
        h_tid[pos] = t
        module[pos] = r["module"]
        for dst, key in ((meas, "meas"), (mtrue, "mtrue"), (point, "point"), (din, "d_in"), (dout, "d_out")):
            dst[pos] = r[key] if every else r[key][sel]

    if kind in ("vertex", "decay"):
        n_ev = len(event_vertex)
        n_acc_ev = np.bincount(g_event[accepted], minlength=n_ev)
        g_vertex = np.where(n_acc_ev[g_event] >= 2, 0, -1).astype(np.int64)
    else:
        g_vertex = np.full(N, -1, np.int64)

    trk_index = np.full(N, -1, np.int64)
    trk_index[acc_ids] = np.arange(len(acc_ids))
    hp = g_p[h_tid]
    hq = g_q[h_tid]
    hits = Hits(event=g_event[h_tid], track=g_track[h_tid], module=module,
                u=meas[:, 0], v=meas[:, 1], p=hp, q=hq.astype(np.int8), vertex=g_vertex[h_tid])

    low = np.where((din[:, 2] > 0)[:, None], din, dout)
    truth = Truth(
        event=g_event[acc_ids], track=g_track[acc_ids], p=g_p[acc_ids], q=g_q[acc_ids],
        origin=g_origin[acc_ids], direction=g_dir[acc_ids], vertex=g_vertex[acc_ids],
        n_coords=n_coords[acc_ids],
        hit_track=trk_index[h_tid], point=point, u_true=mtrue[:, 0], v_true=mtrue[:, 1],
        x=point[:, 0].copy(), y=point[:, 1].copy(), z=point[:, 2].copy(),
        tx=low[:, 0] / low[:, 2], ty=low[:, 1] / low[:, 2], qop=hq / hp,
        direction_in=din, direction_out=dout,
        gen_event=g_event, gen_track=g_track, gen_p=g_p, gen_q=g_q, gen_origin=g_origin,
        gen_direction=g_dir, gen_accepted=accepted, event_vertex=event_vertex,
        kind=kind, seed=seed,
    )
    return hits, truth


def tiled_tracker(n_layers: int = 20, nx: int = 40, ny: int = 25, tile=(10.0, 10.0), spacing: float = 50.0,
                  resolution: float = 0.01, x_over_x0: float = 0.0, name: str = "tiled") -> Geometry:
    """A large synthetic tracker for scale tests: n_layers layers perpendicular to z,
    each tiled by nx x ny pixel modules of size tile (mm), without overlaps
    (n_layers * nx * ny modules; ids layer * nx * ny + iy * nx + ix)."""
    mods = []
    w, h = float(tile[0]), float(tile[1])
    for layer in range(n_layers):
        for iy in range(ny):
            for ix in range(nx):
                mid = layer * nx * ny + iy * nx + ix
                pos = np.array([(ix - (nx - 1) / 2) * w, (iy - (ny - 1) / 2) * h, layer * spacing])
                mods.append(Module(id=mid, position=pos, rotation=np.eye(3), measurement="pixel",
                                   resolution=np.array([resolution, resolution]), x_over_x0=x_over_x0,
                                   bounds={"u": (-w / 2, w / 2), "v": (-h / 2, h / 2)}, name=f"m{mid}"))
    return Geometry(name=name, modules=mods)


def simulate_tiled(geometry: Geometry, n_layers: int, nx: int, ny: int, tile, spacing: float, n_tracks: int,
                   seed: int = 0, divergence: float = 0.02, momentum=5.0, deltas=None):
    """Tracks through a `tiled_tracker` (optionally moved by per-module translation
    deltas {name: (Tx, Ty, ...)}): simulated through one plane per layer, then each hit
    assigned to the tile it falls in, in tile-local coordinates. Fast for 10^4+ modules
    (the per-plane simulation would visit every tile for every track)."""
    w, h = float(tile[0]), float(tile[1])
    m0 = geometry.modules[0]
    layers = [Module(id=k, position=np.array([0.0, 0.0, k * spacing]), rotation=np.eye(3), measurement="pixel",
                     resolution=np.asarray(m0.resolution, float), x_over_x0=m0.x_over_x0,
                     bounds={"u": (-w * nx / 2, w * nx / 2), "v": (-h * ny / 2, h * ny / 2)})
              for k in range(n_layers)]
    lg = Geometry(name="layers", modules=layers)
    hits, truth = simulate_tracks(lg, n_tracks, seed=seed, spot=(0.45 * w * nx, 0.45 * h * ny), divergence=divergence,
                                  momentum=momentum)
    layer = hits.module.astype(np.int64)
    # the true crossing point decides the tile; the measurement keeps its noise
    xt, yt = truth.point[:, 0], truth.point[:, 1]
    ix = np.clip(np.floor(xt / w + nx / 2).astype(np.int64), 0, nx - 1)
    iy = np.clip(np.floor(yt / h + ny / 2).astype(np.int64), 0, ny - 1)
    mid = layer * nx * ny + iy * nx + ix
    cx = (ix - (nx - 1) / 2) * w
    cy = (iy - (ny - 1) / 2) * h
    u, v = hits.u - cx, hits.v - cy
    if deltas:
        names = np.array([m.name for m in geometry.modules])
        t = np.zeros((len(names), 2))
        for k, nm in enumerate(names):
            if nm in deltas:
                t[k] = np.asarray(deltas[nm], float)[:2]
        u, v = u - t[mid, 0], v - t[mid, 1]
    out = Hits(event=hits.event, track=hits.track, module=mid.astype(np.int32), u=u, v=v, p=hits.p, q=hits.q)
    return out, truth
