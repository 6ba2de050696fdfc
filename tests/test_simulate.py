"""Tests of the Monte Carlo (kfalign.simulate) against independent truths."""
import time

import numpy as np
import pytest

from kfalign.geometry import Geometry, Module, Scatterer
from kfalign.simulate import (
    KAPPA,
    highland_theta0,
    simulate_tracks,
    telescope,
    velo,
    velo_pixel,
)

MPI = 0.13957


def theta0_ref(p, x, mass=MPI):
    """Highland, written out independently of the module."""
    beta = p / np.sqrt(p**2 + mass**2)
    return 0.0136 / (beta * p) * np.sqrt(x) * (1 + 0.038 * np.log(x))


def local(module, pts):
    return (pts - module.position) @ module.rotation


def measured_value(module, loc):
    u, v = loc[:, 0], loc[:, 1]
    return {
        "pixel": (u, v),
        "strip": (u, None),
        "radial": (np.sqrt(u * u + v * v), None),
        "azimuthal": (np.arctan2(v, u), None),
    }[module.measurement]


def in_bounds(module, loc):
    b = module.bounds or {}
    u, v = loc[:, 0], loc[:, 1]
    ok = np.ones(len(loc), bool)
    if "u" in b:
        ok &= (u >= b["u"][0]) & (u <= b["u"][1])
    if "v" in b:
        ok &= (v >= b["v"][0]) & (v <= b["v"][1])
    if "r" in b:
        r = np.sqrt(u * u + v * v)
        ok &= (r >= b["r"][0]) & (r <= b["r"][1])
    if "phi" in b:
        phi = np.arctan2(v, u)  # the VELO ranges lie inside (-pi, pi] up to the overlap
        lo, hi = b["phi"]
        ok &= ((phi >= lo) & (phi <= hi)) | ((phi + 2 * np.pi >= lo) & (phi + 2 * np.pi <= hi)) \
            | ((phi - 2 * np.pi >= lo) & (phi - 2 * np.pi <= hi))
    return ok


def track_slices(hits):
    """(start, stop) of each track's rows (rows of a track are contiguous)."""
    key = hits.event * 1000003 + hits.track
    change = np.nonzero(np.diff(key))[0] + 1
    starts = np.concatenate([[0], change])
    stops = np.concatenate([change, [len(key)]])
    return starts, stops


GEOMETRIES = {
    "pixel-telescope": lambda: telescope(),
    "strip-tilted": lambda: telescope(measurement="strip", stereo=[0.0, 0.1, np.pi / 2, -0.1],
                                      tilt=(0.25, -0.15), resolution=0.006),
    "pixel-field": lambda: telescope(field=(0.2, -1.0, 0.5), tilt=(0.1, 0.2)),
    "velo": lambda: velo(),
    "velo-pixel": lambda: velo_pixel(),
}


def simulate_for(name, n, seed=1):
    g = GEOMETRIES[name]()
    kind = "vertex" if name.startswith("velo") else "beam"
    mom = 2.0 if name == "pixel-field" else None
    hits, truth = simulate_tracks(g, n, seed=seed, kind=kind, momentum=mom)
    return g, hits, truth


# ----------------------------------------------------------------------------- hits

@pytest.mark.parametrize("name", list(GEOMETRIES))
def test_hits_on_planes_inside_bounds_and_values(name):
    g, hits, truth = simulate_for(name, 20000)
    assert len(hits) > 0
    assert len(truth.point) == len(hits)
    mods = {m.id: m for m in g.modules}
    for mid in np.unique(hits.module):
        m = mods[int(mid)]
        sel = hits.module == mid
        pts = truth.point[sel]
        # on the plane n.(x - o) = 0
        dist = (pts - m.position) @ m.rotation[:, 2]
        assert np.max(np.abs(dist)) < 1e-9
        loc = local(m, pts)
        assert np.all(in_bounds(m, loc))
        u_exp, v_exp = measured_value(m, loc)
        np.testing.assert_allclose(truth.u_true[sel], u_exp, rtol=0, atol=1e-12)
        if v_exp is None:
            assert np.all(np.isnan(truth.v_true[sel])) and np.all(np.isnan(hits.v[sel]))
        else:
            np.testing.assert_allclose(truth.v_true[sel], v_exp, rtol=0, atol=1e-12)
        np.testing.assert_allclose(truth.x[sel], pts[:, 0])
        np.testing.assert_allclose(truth.z[sel], pts[:, 2])
    # every output track is fittable: enough measured coordinates
    dim = np.array([mods[int(i)].dim for i in hits.module])
    starts, stops = track_slices(hits)
    coords = np.add.reduceat(dim, starts)
    min_coords = 6 if g.field is not None else 5
    assert coords.min() >= min_coords
    assert len(starts) == truth.n_tracks
    np.testing.assert_array_equal(coords, truth.n_coords)
    # truth per track aligned with the hits
    np.testing.assert_array_equal(hits.event[starts], truth.event)
    np.testing.assert_array_equal(hits.track[starts], truth.track)
    np.testing.assert_array_equal(truth.hit_track[starts], np.arange(truth.n_tracks))
    np.testing.assert_allclose(hits.p, truth.p[truth.hit_track])
    np.testing.assert_array_equal(hits.q, truth.q[truth.hit_track])
    assert set(np.unique(hits.q)) <= {-1, 1}
    np.testing.assert_allclose(truth.qop, truth.q[truth.hit_track] / truth.p[truth.hit_track])
    # (event, track) unique per track
    pairs = set(zip(truth.event.tolist(), truth.track.tolist()))
    assert len(pairs) == truth.n_tracks


@pytest.mark.parametrize("name", ["pixel-telescope", "strip-tilted", "velo"])
def test_pulls_have_module_resolution(name):
    g, hits, truth = simulate_for(name, 40000, seed=5)
    mods = {m.id: m for m in g.modules}
    for meas in sorted({m.measurement for m in g.modules}):
        ids = [m.id for m in g.modules if m.measurement == meas]
        sel = np.isin(hits.module, ids)
        res = np.array([mods[int(i)].resolution for i in hits.module[sel]])
        pu = (hits.u[sel] - truth.u_true[sel]) / res[:, 0]
        assert sel.sum() > 50000
        assert abs(np.mean(pu)) < 0.02
        assert abs(np.std(pu) - 1) < 0.02
        if meas == "pixel":
            pv = (hits.v[sel] - truth.v_true[sel]) / res[:, 1]
            assert abs(np.std(pv) - 1) < 0.02
            assert abs(np.corrcoef(pu, pv)[0, 1]) < 0.02


def test_hits_ordered_along_flight():
    g, hits, truth = simulate_for("velo", 20000, seed=2)
    starts, stops = track_slices(hits)
    fwd = truth.direction[:, 2] > 0
    assert 0 < fwd.sum() < len(fwd)
    for i, (a, b) in enumerate(zip(starts[:3000], stops[:3000])):
        dz = np.diff(truth.z[a:b])
        assert np.all(dz > 0) if fwd[i] else np.all(dz < 0)


def test_truth_state_slopes_lower_z_side():
    """The state's slopes at the higher-z hit of a pair extrapolate straight to the lower-z hit.

    (No field and no scatterer between consecutive hits: the direction on the lower-z side
    of a plane is the straight segment to the previous plane below, for forward and
    backward tracks alike.)
    """
    g, hits, truth = simulate_for("velo", 20000, seed=4)
    starts, stops = track_slices(hits)
    n_checked = 0
    for a, b in zip(starts[:4000], stops[:4000]):
        o = np.argsort(truth.z[a:b]) + a
        lo, hi = o[:-1], o[1:]
        dz = truth.z[lo] - truth.z[hi]
        np.testing.assert_allclose(truth.x[hi] + truth.tx[hi] * dz, truth.x[lo], atol=1e-9)
        np.testing.assert_allclose(truth.y[hi] + truth.ty[hi] * dz, truth.y[lo], atol=1e-9)
        n_checked += len(lo)
    assert n_checked > 10000
    # the slopes actually change through scattering (the test would notice the wrong side)
    d = truth.direction_out - truth.direction_in
    assert np.median(np.linalg.norm(d, axis=1)) > 1e-6


# ----------------------------------------------------------------------------- acceptance

def test_velo_acceptance_against_straight_lines():
    """Without material tracks are straight: recompute which sensors each track crosses."""
    g = velo(x_over_x0=0.0)
    hits, truth = simulate_tracks(g, 20000, seed=7, kind="vertex")
    o, d = truth.origin, truth.direction
    got = np.zeros((truth.n_tracks, len(g.modules)), bool)
    col = {m.id: j for j, m in enumerate(g.modules)}
    got[truth.hit_track, [col[int(i)] for i in hits.module]] = True
    exp = np.zeros_like(got)
    for j, m in enumerate(g.modules):
        s = (m.position[2] - o[:, 2]) / d[:, 2]
        pts = o + s[:, None] * d
        exp[:, j] = (s > 0) & in_bounds(m, local(m, pts))
    np.testing.assert_array_equal(got, exp)


def test_velo_halves_sides_and_overlap():
    g = velo()
    hits, truth = simulate_tracks(g, 30000, seed=8, kind="vertex")
    mods = {m.id: m for m in g.modules}
    left = np.array([mods[int(i)].name.startswith("L") for i in hits.module])
    x = truth.point[:, 0]
    r = np.hypot(truth.point[:, 0], truth.point[:, 1])
    margin = r * np.sin(0.1) + 1e-9  # the overlap
    assert np.all(x[left] >= -margin[left])
    assert np.all(x[~left] <= margin[~left])
    # x > 0 away from the overlap: only left-half sensors
    assert not np.any(~left & (x > margin))
    assert np.any(left) and np.any(~left)
    # overlap tracks exist: some tracks have hits in both halves
    t_left = np.bincount(truth.hit_track, weights=left, minlength=truth.n_tracks)
    t_right = np.bincount(truth.hit_track, weights=~left, minlength=truth.n_tracks)
    assert np.sum((t_left > 0) & (t_right > 0)) > 50
    # names and ids
    assert len({m.id for m in g.modules}) == len(g.modules) == 84
    assert {a.name for a in g.alignables} == {m.name for m in g.modules}
    assert "L03R" in {m.name for m in g.modules} and "R03Phi" in {m.name for m in g.modules}
    z = sorted(m.position[2] for m in g.modules)
    assert -176 < z[0] < -174 and 748 < z[-1] < 753


def test_telescope_acceptance_against_straight_lines():
    g = telescope(x_over_x0=0.0, half_size=(5.0, 3.0))
    hits, truth = simulate_tracks(g, 5000, seed=3, spot=(6.0, 4.0), divergence=0.02)
    o, d = truth.origin, truth.direction
    got = np.zeros((truth.n_tracks, len(g.modules)), bool)
    got[truth.hit_track, hits.module] = True
    exp = np.zeros_like(got)
    for j, m in enumerate(g.modules):
        s = (m.position[2] - o[:, 2]) / d[:, 2]
        exp[:, j] = in_bounds(m, local(m, o + s[:, None] * d))
    np.testing.assert_array_equal(got, exp)
    assert truth.n_tracks < 5000  # some tracks left the acceptance and were dropped
    assert not got.all()


def test_degenerate_tracks_dropped():
    """Radial sensors alone cannot fix the azimuth of a track from the axis: dropped."""
    mods = [Module(id=i, position=np.array([0.0, 0.0, 30.0 * i]), rotation=np.eye(3),
                   measurement="radial", resolution=np.array([0.01]), bounds={"r": (5.0, 40.0)})
            for i in range(8)]
    g = Geometry(name="r-only", modules=mods)
    hits, truth = simulate_tracks(g, 2000, seed=1, kind="vertex", beam_spot=(0.0, 0.0, 10.0))
    assert truth.n_tracks == 0 and len(hits) == 0
    # with enough coordinates, the count alone is the criterion
    g2 = telescope(measurement="strip", stereo=[0.0], n_planes=8)  # u only: v unmeasured
    hits2, truth2 = simulate_tracks(g2, 500, seed=1)
    assert truth2.n_tracks == 0


# ----------------------------------------------------------------------------- scattering

def _single_scatterer_geometry(x_over_x0):
    big = {"u": (-1e4, 1e4), "v": (-1e4, 1e4)}
    mods = [Module(id=i, position=np.array([0.0, 0.0, z]), rotation=np.eye(3), measurement="pixel",
                   resolution=np.array([0.01, 0.01]), x_over_x0=0.0, bounds=big)
            for i, z in enumerate([0.0, 10.0, 20.0, 200.0, 210.0, 220.0])]
    sc = [Scatterer(position=np.array([0.0, 0.0, 100.0]), rotation=np.eye(3), x_over_x0=x_over_x0)]
    return Geometry(name="one-scatterer", modules=mods, scatterers=sc)


def test_highland_helper():
    for p, x in [(1.0, 0.01), (5.0, 0.0032), (0.5, 0.1)]:
        assert highland_theta0(p, x) == pytest.approx(theta0_ref(p, x), rel=1e-12)
    assert highland_theta0(5.0, 0.0) == 0.0
    assert highland_theta0(2.0, 0.02, q=2) == pytest.approx(2 * theta0_ref(2.0, 0.02), rel=1e-12)
    assert highland_theta0(0.3, 0.02, mass=0.105) == pytest.approx(theta0_ref(0.3, 0.02, 0.105), rel=1e-12)


@pytest.mark.parametrize("slope", [(0.0, 0.0), (0.3, 0.2)])
def test_scattering_against_highland(slope):
    x0 = 0.05
    p = 1.0
    n = 100000
    g = _single_scatterer_geometry(x0)
    hits, truth = simulate_tracks(g, n, seed=11, momentum=p, divergence=0.0, beam_slope=slope, spot=(1.0, 1.0))
    assert truth.n_tracks == n
    # the direction before the scatterer (= at module 2, z = 20) and after it (module 3, z = 200)
    before = truth.direction_out[hits.module == 2]
    after = truth.direction_in[hits.module == 3]
    tx, ty = slope
    np.testing.assert_allclose(before, np.tile(truth.direction[0], (n, 1)), atol=1e-14)
    cos = 1.0 / np.sqrt(1 + tx * tx + ty * ty)
    th0 = theta0_ref(p, x0 / cos)
    # projected angles in two directions perpendicular to the incoming track
    d0 = before[0]
    e1 = np.cross(d0, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d0, e1)
    for e in (e1, e2):
        ang = np.arctan2(after @ e, after @ d0)
        assert abs(np.std(ang) / th0 - 1) < 0.03
        assert abs(np.mean(ang)) < 4 * th0 / np.sqrt(n)
    # slope covariance
    dtx = after[:, 0] / after[:, 2]
    dty = after[:, 1] / after[:, 2]
    C = np.cov(np.vstack([dtx, dty]))
    n2 = 1 + tx * tx + ty * ty
    exp = th0**2 * np.array([[(1 + tx * tx) * n2, tx * ty * n2], [tx * ty * n2, (1 + ty * ty) * n2]])
    tol = 4 * np.sqrt(2.0 / n)  # statistical, relative
    assert abs(C[0, 0] / exp[0, 0] - 1) < tol
    assert abs(C[1, 1] / exp[1, 1] - 1) < tol
    # correlation: absolute tolerance in units of sqrt(C00 C11)
    ref = np.sqrt(exp[0, 0] * exp[1, 1])
    assert abs(C[0, 1] - exp[0, 1]) / ref < 4 / np.sqrt(n)
    if tx != 0:
        assert C[0, 1] / ref > 10 / np.sqrt(n)  # clearly nonzero for inclined tracks
    # no energy loss, direction unit
    np.testing.assert_allclose(np.linalg.norm(after, axis=1), 1.0, atol=1e-12)


def test_scattering_in_module_planes_telescope():
    """Kinks at the modules of a telescope have the Highland width of the module's material."""
    g = telescope(x_over_x0=0.01, half_size=(1e3, 1e3))
    p = 2.0
    hits, truth = simulate_tracks(g, 30000, seed=12, momentum=p, divergence=0.0, beam_slope=(0.1, 0.0))
    sel = (hits.module > 0) & (hits.module < 11)
    kink_x = np.arctan(truth.direction_out[sel, 0] / truth.direction_out[sel, 2]) - \
        np.arctan(truth.direction_in[sel, 0] / truth.direction_in[sel, 2])
    # projected on the x-z plane, the angle of a track with slopes (tx, ~0) has width theta0 *
    # sqrt(1 + ty^2)... here ty ~ 0 so the x-z projected angle has width theta0 (1 + O(theta0^2))
    th0 = theta0_ref(p, 0.01 * np.sqrt(1 + 0.1**2))
    assert abs(np.std(kink_x) / th0 - 1) < 0.03


# ----------------------------------------------------------------------------- field

def _field_telescope(B):
    return telescope(n_planes=11, spacing=100.0, x_over_x0=0.0, half_size=(1e4, 1e4), field=B)


@pytest.mark.parametrize("B", [(0.0, 1.0, 0.0), (0.3, -0.8, 0.6)])
def test_helix_consistency(B):
    g = _field_telescope(B)
    hits, truth = simulate_tracks(g, 200, seed=21, momentum=(0.5, 5.0), divergence=0.05, spot=(5.0, 5.0))
    assert truth.n_tracks == 200
    Bv = np.asarray(B)
    Bm = np.linalg.norm(Bv)
    b = Bv / Bm
    np.testing.assert_allclose(np.linalg.norm(truth.direction_in, axis=1), 1.0, atol=1e-12)
    starts, stops = track_slices(hits)
    for i, (a, e) in enumerate(zip(starts, stops)):
        # pitch to the field conserved
        np.testing.assert_allclose(truth.direction_in[a:e] @ b, truth.direction[i] @ b, atol=1e-12)
        # radius of curvature in the plane perpendicular to B
        pts = truth.point[[a, (a + e) // 2, e - 1]]
        pp = pts - np.outer(pts @ b, b)
        A, Bp, C = pp
        la, lb, lc = np.linalg.norm(Bp - C), np.linalg.norm(A - C), np.linalg.norm(A - Bp)
        area2 = np.linalg.norm(np.cross(Bp - A, C - A))
        radius = la * lb * lc / (2 * area2)
        pt = truth.p[i] * np.sqrt(1 - (truth.direction[i] @ b) ** 2)
        assert radius == pytest.approx(pt / (KAPPA * abs(truth.q[i]) * Bm), rel=1e-6)
        # sense of rotation follows the charge: d(dir)/ds ~ q (dir x B)
        d0, d1 = truth.direction_in[a], truth.direction_in[a + 1]
        assert np.dot(d1 - d0, truth.q[i] * np.cross(d0, Bv)) > 0


@pytest.mark.parametrize("B", [(0.0, 1.0, 0.0), (0.3, -0.8, 0.6)])
def test_helix_against_numerical_integration(B):
    from scipy.integrate import solve_ivp

    g = _field_telescope(B)
    hits, truth = simulate_tracks(g, 12, seed=22, momentum=(1.0, 5.0), divergence=0.05, spot=(5.0, 5.0))
    Bx, By, Bz = B
    zs = np.array([m.position[2] for m in g.modules])
    starts, stops = track_slices(hits)
    worst = 0.0
    for i, (a, e) in enumerate(zip(starts, stops)):
        qop = truth.q[i] / truth.p[i]

        def rhs(z, s):  # LHCb track equations with z as the free parameter
            x, y, tx, ty = s
            nrm = np.sqrt(1 + tx * tx + ty * ty)
            return [tx, ty,
                    KAPPA * qop * nrm * (tx * ty * Bx - (1 + tx * tx) * By + ty * Bz),
                    KAPPA * qop * nrm * ((1 + ty * ty) * Bx - tx * ty * By - tx * Bz)]

        o, d = truth.origin[i], truth.direction[i]
        sol = solve_ivp(rhs, (o[2], zs[-1]), [o[0], o[1], d[0] / d[2], d[1] / d[2]], method="DOP853",
                        t_eval=zs, rtol=1e-13, atol=1e-13)
        assert sol.success
        np.testing.assert_allclose(truth.z[a:e], zs, atol=1e-9)
        dev = np.max(np.abs(np.column_stack([truth.x[a:e], truth.y[a:e]]) - sol.y[:2].T))
        tdev = np.max(np.abs(np.column_stack([truth.tx[a:e], truth.ty[a:e]]) - sol.y[2:].T))
        worst = max(worst, dev)
        assert tdev < 1e-9
    assert worst < 1e-6
    # the field bends: the tracks are far from straight over 1 m
    assert np.max(np.abs(truth.tx[stops - 1] - truth.tx[starts])) > 0.01


# ----------------------------------------------------------------------------- vertices

def test_vertex_distribution_and_kinematics():
    g = velo()
    spot = (0.05, 0.04, 50.0)
    hits, truth = simulate_tracks(g, 100000, seed=31, kind="vertex", beam_spot=spot,
                                  beam_spot_center=(0.1, -0.2, 5.0), tracks_per_vertex=(5, 20))
    v = truth.event_vertex
    n_ev = len(v)
    assert 100000 / 20 <= n_ev <= 100000 / 5 + 1
    for k, (c, s) in enumerate(zip((0.1, -0.2, 5.0), spot)):
        assert abs(v[:, k].mean() - c) < 4 * s / np.sqrt(n_ev)
        assert abs(v[:, k].std() / s - 1) < 0.03
    # tracks start at their event's vertex
    np.testing.assert_array_equal(truth.gen_origin, v[truth.gen_event])
    np.testing.assert_array_equal(truth.origin, v[truth.event])
    # multiplicity uniform in 5..20 (the last event may be cut)
    mult = np.bincount(truth.gen_event)
    assert mult[:-1].min() == 5 and mult.max() == 20
    assert abs(mult[:-1].mean() - 12.5) < 0.2
    # pseudo-rapidity, azimuth, backward fraction
    d = truth.gen_direction
    theta = np.arccos(np.abs(d[:, 2]))
    eta = -np.log(np.tan(theta / 2))
    assert eta.min() >= 2.0 - 1e-12 and eta.max() <= 5.0 + 1e-12
    assert abs(np.mean(eta) - 3.5) < 0.01
    back = np.mean(d[:, 2] < 0)
    assert abs(back - 0.25) < 4 * np.sqrt(0.25 * 0.75 / len(d))
    phi = np.arctan2(d[:, 1], d[:, 0])
    assert abs(np.mean(np.cos(phi))) < 0.01 and abs(np.mean(np.sin(phi))) < 0.01
    # momentum log-uniform in 2-100 GeV, charge symmetric
    assert truth.gen_p.min() >= 2.0 and truth.gen_p.max() <= 100.0
    assert abs(np.mean(np.log(truth.gen_p)) - 0.5 * (np.log(2) + np.log(100))) < 0.01
    assert abs(np.mean(truth.gen_q)) < 0.01
    # output tracks: both directions present, eta range respected
    assert np.any(truth.direction[:, 2] < 0) and np.any(truth.direction[:, 2] > 0)
    # vertex column: 0 for events with >= 2 output tracks, else -1
    n_out = np.bincount(truth.event, minlength=n_ev)
    np.testing.assert_array_equal(truth.vertex, np.where(n_out[truth.event] >= 2, 0, -1))
    assert np.all(hits.vertex == truth.vertex[truth.hit_track])
    assert np.mean(hits.vertex == 0) > 0.99


def test_beam_kind_columns():
    g = telescope()
    hits, truth = simulate_tracks(g, 1000, seed=2)
    assert np.all(hits.vertex == -1)
    assert np.all(hits.p == 5.0)
    assert np.all(truth.origin[:, 2] < 0)
    assert np.isnan(hits.sigma_u).all()
    # spot: every track crosses all 12 planes of the default telescope
    assert truth.n_tracks == 1000 and len(hits) == 12000


# ----------------------------------------------------------------------------- determinism, speed

@pytest.mark.parametrize("name", ["strip-tilted", "pixel-field", "velo"])
def test_deterministic_with_seed(name):
    _, h1, t1 = simulate_for(name, 3000, seed=9)
    _, h2, t2 = simulate_for(name, 3000, seed=9)
    _, h3, _ = simulate_for(name, 3000, seed=10)
    for col in ("event", "track", "module", "u", "v", "p", "q", "vertex"):
        np.testing.assert_array_equal(getattr(h1, col), getattr(h2, col))
    np.testing.assert_array_equal(t1.point, t2.point)
    assert len(h1) != len(h3) or not np.array_equal(h1.u, h3.u)


def test_speed_100k_telescope():
    g = telescope()
    t = time.perf_counter()
    hits, truth = simulate_tracks(g, 100000, seed=0)
    dt = time.perf_counter() - t
    assert len(hits) == 1200000
    assert dt < 10.0, f"100k telescope tracks took {dt:.2f} s"
