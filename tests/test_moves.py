"""Tests of kfalign.moves: frames, the contract's delta convention, global modes, scenarios."""
import copy
import warnings

import numpy as np
import pytest

from kfalign import moves
from kfalign.errors import InputError
from kfalign.geometry import Alignable, Geometry, Module, Scatterer
from kfalign.moves import (
    ALL_MODES,
    ModeWarning,
    add_deltas,
    alignable_frame,
    alignable_frames,
    angles_from_rotation,
    apply_deltas,
    bowing,
    compose,
    delta_rotation,
    deltas_from_params,
    mode_constraints,
    mode_vectors,
    params_from_deltas,
    random_misalignment,
    rigid_set_motion,
    select_alignables,
    twist,
    z_scale,
    z_shear,
)
from kfalign.simulate import telescope, velo

DOFS = ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz")


# ---------------------------------------------------------------------------------------
# independent reference formulas (written out here, not taken from the module)
# ---------------------------------------------------------------------------------------

def Rx(a):
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def Ry(a):
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def Rz(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def ref_move(p, o, Q, d):
    """The contract: p' = o + Q (dR (Q^T (p - o)) + t)."""
    dR = Rz(d[5]) @ Ry(d[4]) @ Rx(d[3])
    return o + Q @ (dR @ (Q.T @ (p - o)) + np.asarray(d[:3]))


def random_rotation(rng):
    A = rng.standard_normal((3, 3))
    Q, r = np.linalg.qr(A)
    Q = Q * np.sign(np.diag(r))
    if np.linalg.det(Q) < 0:
        Q[:, 0] = -Q[:, 0]
    return Q


def tilted_geometry(seed=1):
    """Off-axis, arbitrarily rotated modules; alignables: 6 single-module (local
    frame) and two multi-module ones (one global frame, one local frame whose
    first module is not the first in the geometry)."""
    rng = np.random.default_rng(seed)
    mods = []
    for i in range(10):
        mods.append(Module(id=i, position=np.array([rng.uniform(-30, 30), rng.uniform(-30, 30), 40.0 * i]),
                           rotation=random_rotation(rng), measurement="pixel",
                           resolution=np.array([0.01, 0.01]), name=f"m{i}"))
    als = [Alignable(name=f"m{i}", modules=[i]) for i in range(6)]
    als.append(Alignable(name="G", modules=[6, 7], frame="global"))
    als.append(Alignable(name="B", modules=[9, 8], frame="local"))
    scat = [Scatterer(position=np.array([1.0, 2.0, -50.0]), rotation=np.eye(3), x_over_x0=0.01)]
    return Geometry(name="tilted", modules=mods, scatterers=scat, alignables=als,
                    constraints={"fix": ["m0"]})


def all_params(geometry):
    return [(a.name, d) for a in geometry.alignables for d in DOFS]


def plane_points(m):
    """The module origin and two points on its plane (local (3, -2, 0) and (-5, 7, 0))."""
    return [m.position, m.position + m.rotation @ np.array([3.0, -2.0, 0.0]),
            m.position + m.rotation @ np.array([-5.0, 7.0, 0.0])]


def frames_of(geometry):
    """Reference frames written out from the contract."""
    by_id = {m.id: m for m in geometry.modules}
    out = {}
    for a in geometry.alignables:
        if a.frame == "local":
            m = by_id[a.modules[0]]
            out[a.name] = (m.position.copy(), m.rotation.copy())
        else:
            out[a.name] = (np.mean([by_id[i].position for i in a.modules], axis=0), np.eye(3))
    return out


def random_deltas(geometry, rng, t=1.0, r=0.1):
    return {a.name: np.concatenate([rng.normal(0, t, 3), rng.normal(0, r, 3)]) for a in geometry.alignables}


# ---------------------------------------------------------------------------------------
# rotations and frames
# ---------------------------------------------------------------------------------------

def test_delta_rotation_convention():
    a, b, c = 0.3, -0.7, 1.9
    assert np.allclose(delta_rotation(a, 0, 0), Rx(a), atol=1e-15)
    assert np.allclose(delta_rotation(0, b, 0), Ry(b), atol=1e-15)
    assert np.allclose(delta_rotation(0, 0, c), Rz(c), atol=1e-15)
    R = delta_rotation(a, b, c)
    assert np.allclose(R, Rz(c) @ Ry(b) @ Rx(a), atol=1e-15)
    assert not np.allclose(R, Rx(a) @ Ry(b) @ Rz(c), atol=1e-3)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-15)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)


def test_angles_round_trip():
    rng = np.random.default_rng(5)
    angs = np.column_stack([rng.uniform(-np.pi, np.pi, 300), rng.uniform(-1.55, 1.55, 300),
                            rng.uniform(-np.pi, np.pi, 300)])
    angs = np.vstack([angs, [[0, 0, 0], [1e-9, -2e-9, 3e-9], [3.1, 1.5, -3.1], [-0.2, -1.5, 2.0]]])
    for a in angs:
        back = np.array(angles_from_rotation(delta_rotation(*a)))
        assert np.allclose(back, a, atol=1e-12, rtol=0), (a, back)
    # and the other way: any rotation is reproduced
    for _ in range(50):
        Q = random_rotation(rng)
        assert np.allclose(delta_rotation(*angles_from_rotation(Q)), Q, atol=1e-12)


def test_alignable_frame_local_and_global():
    g = tilted_geometry()
    o, Q = alignable_frame(g, "B")  # local: its FIRST module is id 9
    assert np.array_equal(o, g.module(9).position)
    assert np.array_equal(Q, g.module(9).rotation)
    o, Q = alignable_frame(g, "G")  # global: mean position, identity axes
    assert np.allclose(o, 0.5 * (g.module(6).position + g.module(7).position), atol=1e-14)
    assert np.array_equal(Q, np.eye(3))
    o, Q = alignable_frame(g, g.alignable("m3"))
    assert np.array_equal(o, g.module(3).position) and np.array_equal(Q, g.module(3).rotation)
    # copies: modifying them leaves the geometry alone
    o[0] += 1.0
    Q[0, 0] += 1.0
    assert g.module(3).position[0] != o[0] and g.module(3).rotation[0, 0] != Q[0, 0]
    fr = alignable_frames(g)
    ref = frames_of(g)
    assert set(fr) == set(ref)
    for n in ref:
        assert np.allclose(fr[n][0], ref[n][0], atol=1e-14) and np.allclose(fr[n][1], ref[n][1], atol=1e-14)
    with pytest.raises(InputError, match="nope"):
        alignable_frame(g, "nope")


def test_velo_right_half_frames_rotated_by_pi():
    g = velo(n_stations=4)
    for a in g.alignables:
        o, Q = alignable_frame(g, a.name)
        expect = Rz(np.pi) if a.name.startswith("R") else np.eye(3)
        assert np.allclose(Q, expect, atol=1e-12), a.name


# ---------------------------------------------------------------------------------------
# apply_deltas and compose
# ---------------------------------------------------------------------------------------

def test_apply_deltas_contract_point_by_point():
    g = tilted_geometry()
    nominal = copy.deepcopy(g)
    rng = np.random.default_rng(2)
    deltas = random_deltas(g, rng)
    frames = frames_of(g)
    moved = apply_deltas(g, deltas)
    owner = {m: a.name for a in g.alignables for m in a.modules}
    for m0, m1 in zip(nominal.modules, moved.modules):
        assert m0.id == m1.id
        o, Q = frames[owner[m0.id]]
        d = deltas[owner[m0.id]]
        # every point of the plane, expressed in local coordinates, moves by the contract's formula
        for p0, p1 in zip(plane_points(m0), plane_points(m1)):
            assert np.allclose(p1, ref_move(p0, o, Q, d), atol=1e-11, rtol=0)
        assert np.allclose(m1.rotation.T @ m1.rotation, np.eye(3), atol=1e-13)
        assert np.linalg.det(m1.rotation) == pytest.approx(1.0, abs=1e-13)
        assert not np.allclose(m1.position, m0.position)
    # the input is untouched
    for m0, mg in zip(nominal.modules, g.modules):
        assert np.array_equal(m0.position, mg.position) and np.array_equal(m0.rotation, mg.rotation)
    # scatterers do not move; the rest is kept
    assert np.array_equal(moved.scatterers[0].position, g.scatterers[0].position)
    assert [a.name for a in moved.alignables] == [a.name for a in g.alignables]
    assert moved.constraints == g.constraints and moved.name == g.name and moved.field is None
    assert moved.modules[0] is not g.modules[0]


def test_apply_deltas_partial_inputs_and_errors():
    g = tilted_geometry()
    d = {"m2": {"Tx": 0.5, "Rz": 0.01}, "G": [0, 0.2, 0, 0.01, 0, 0]}
    moved = apply_deltas(g, d)
    ref = apply_deltas(g, {"m2": [0.5, 0, 0, 0, 0, 0.01], "G": [0, 0.2, 0, 0.01, 0, 0]})
    for a, b in zip(moved.modules, ref.modules):
        assert np.array_equal(a.position, b.position)
    untouched = {0, 1, 3, 4, 5, 8, 9}
    for m0, m1 in zip(g.modules, moved.modules):
        assert np.array_equal(m0.position, m1.position) == (m0.id in untouched)
    # a constants entry is accepted as well
    moved2 = apply_deltas(g, {"m2": {"delta": {"Tx": 0.5, "Rz": 0.01}, "error": None}})
    assert np.array_equal(moved2.module(2).position, moved.module(2).position)
    with pytest.raises(InputError, match="bogus"):
        apply_deltas(g, {"m1": np.zeros(6), "bogus": np.zeros(6)})
    with pytest.raises(InputError, match="6 values"):
        apply_deltas(g, {"m1": np.zeros(5)})
    with pytest.raises(InputError, match="Tq"):
        apply_deltas(g, {"m1": {"Tq": 1.0}})
    with pytest.raises(InputError, match="m1"):
        apply_deltas(g, {"m1": np.zeros(6)}, frames={"m2": alignable_frame(g, "m2")})


def test_apply_deltas_uses_given_frames():
    """On a moved geometry, frames= keeps the nominal frames; without it the moved frame is used."""
    g = tilted_geometry()
    rng = np.random.default_rng(3)
    alpha = random_deltas(g, rng)
    moved = apply_deltas(g, alpha)
    delta = random_deltas(g, rng)
    nominal_frames = frames_of(g)
    twice = apply_deltas(moved, delta, frames=nominal_frames)
    owner = {m: a.name for a in g.alignables for m in a.modules}
    for m1, m2 in zip(moved.modules, twice.modules):
        o, Q = nominal_frames[owner[m1.id]]
        assert np.allclose(m2.position, ref_move(m1.position, o, Q, delta[owner[m1.id]]), atol=1e-11)
    other = apply_deltas(moved, delta)  # frames of the moved geometry: different
    assert not np.allclose(other.module(3).position, twice.module(3).position, atol=1e-6)


def test_compose_equals_successive_application():
    g = tilted_geometry()
    rng = np.random.default_rng(4)
    frames = alignable_frames(g)
    alpha = random_deltas(g, rng, t=0.5, r=0.2)
    delta = random_deltas(g, rng, t=0.5, r=0.2)
    two = apply_deltas(apply_deltas(g, alpha, frames), delta, frames)
    one = apply_deltas(g, {n: compose(alpha[n], delta[n]) for n in alpha}, frames)
    for a, b in zip(two.modules, one.modules):
        assert np.allclose(a.position, b.position, atol=1e-12, rtol=0)
        assert np.allclose(a.rotation, b.rotation, atol=1e-12, rtol=0)
    # the naive sum is not the composition at this size; the order matters
    summed = apply_deltas(g, {n: alpha[n] + delta[n] for n in alpha}, frames)
    assert not np.allclose(summed.module(3).position, one.module(3).position, atol=1e-4)
    assert not np.allclose(compose(alpha["m3"], delta["m3"]), compose(delta["m3"], alpha["m3"]), atol=1e-4)
    assert np.allclose(compose(np.zeros(6), delta["m3"]), delta["m3"], atol=1e-15)
    assert np.allclose(compose(delta["m3"], np.zeros(6)), delta["m3"], atol=1e-15)


# ---------------------------------------------------------------------------------------
# global modes
# ---------------------------------------------------------------------------------------

def intended_motion(mode, p, c, dz):
    """Displacement of the point p of an alignable whose frame origin is dz from z_c, per unit mode."""
    e = np.eye(3)
    k = "xyz".index(mode[-1])
    if mode[0] == "T":
        return e[k]
    if mode[0] == "R":
        return np.cross(e[k], p - c)
    return dz * e[k]  # Szx, Szy, Szz: translations


GEOMETRIES = {
    "telescope": lambda: telescope(n_planes=8),
    "velo": lambda: velo(n_stations=5),
    "tilted": tilted_geometry,
}


@pytest.mark.parametrize("which", sorted(GEOMETRIES))
def test_mode_vectors_move_as_global_motion(which):
    g = GEOMETRIES[which]()
    params = all_params(g)
    frames = frames_of(g)
    c = np.mean([frames[n][0] for n in frames], axis=0)
    owner = {m: a.name for a in g.alignables for m in a.modules}
    eps = 1e-6
    vecs = mode_vectors(g, "all", params)
    assert tuple(vecs) == ALL_MODES
    for mode, v in vecs.items():
        assert v.shape == (len(params),)
        moved = apply_deltas(g, deltas_from_params(params, eps * v))
        scale = 0.0
        errs = []
        for m0, m1 in zip(g.modules, moved.modules):
            dz = frames[owner[m0.id]][0][2] - c[2]
            pts0, pts1 = plane_points(m0), plane_points(m1)
            if mode[0] == "S":  # translations only: the origins are what move as intended
                pts0, pts1 = pts0[:1], pts1[:1]
                assert np.allclose(m1.rotation, m0.rotation, atol=1e-15)
            for p0, p1 in zip(pts0, pts1):
                want = eps * intended_motion(mode, p0, c, dz)
                scale = max(scale, np.max(np.abs(want)))
                errs.append(np.max(np.abs((p1 - p0) - want)))
        assert scale > 0, mode
        assert max(errs) <= 1e-5 * scale, (mode, max(errs), scale)


@pytest.mark.parametrize("which", sorted(GEOMETRIES))
def test_G_times_mode_vectors_is_identity(which):
    g = GEOMETRIES[which]()
    params = all_params(g)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        names, G = mode_constraints(g, "all", params)
    assert names == list(ALL_MODES)
    vecs = mode_vectors(g, "all", params)
    V = np.column_stack([vecs[m] for m in names])
    assert np.allclose(G @ V, np.eye(len(names)), atol=1e-12)


def test_G_times_mode_vectors_partial_dofs_velo_half():
    """Subset of the set (the left half), parameters of everything, only some dofs free."""
    g = velo(n_stations=6)
    params = [(a.name, d) for a in g.alignables for d in ("Tx", "Ty", "Rz")]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        names, G = mode_constraints(g, "L*", params)
    assert names == ["Tx", "Ty", "Rz", "Szx", "Szy"]
    vecs = mode_vectors(g, "L*", params)
    # Tz and Szz move no free parameter: left out; Rx, Ry about c move the modules in y, x
    assert list(vecs) == ["Tx", "Ty", "Rx", "Ry", "Rz", "Szx", "Szy"]
    assert np.allclose(vecs["Rx"], -vecs["Szy"], atol=1e-12) and np.allclose(vecs["Ry"], vecs["Szx"], atol=1e-12)
    V = np.column_stack([vecs[m] for m in names])
    assert np.allclose(G @ V, np.eye(len(names)), atol=1e-12)
    right = np.array([n.startswith("R") for n, _ in params])
    assert np.all(G[:, right] == 0) and np.all(V[right] == 0)
    # the right half's frames are rotated by pi: its Tx enters the global Tx with sign -1
    names_all, G_all = mode_constraints(g, "all", params)
    tx = [i for i, (n, d) in enumerate(params) if d == "Tx"]
    signs = np.sign(G_all[0, tx])
    assert np.all(signs[[params[i][0].startswith("R") for i in tx]] == -1)
    assert np.all(signs[[params[i][0].startswith("L") for i in tx]] == 1)


@pytest.mark.parametrize("which", sorted(GEOMETRIES))
def test_G_exact_for_rigid_motions(which):
    g = GEOMETRIES[which]()
    params = all_params(g)
    names, G = mode_constraints(g, "all", params)
    rng = np.random.default_rng(7)
    for _ in range(5):
        T = rng.normal(0, 1e-4, 3)
        W = rng.normal(0, 1e-6, 3)
        p = params_from_deltas(params, rigid_set_motion(g, "all", T, W))
        got = G @ p
        assert np.allclose(got[:3], T, atol=1e-9, rtol=0), (got[:3], T)
        assert np.allclose(got[3:6], W, atol=1e-11, rtol=0), (got[3:6], W)
        assert np.allclose(got[6:], 0.0, atol=1e-9)


def test_mode_constraints_drops_modes_with_message():
    g = telescope(n_planes=6)
    params = [(a.name, d) for a in g.alignables for d in ("Tx", "Ty")]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        names, G = mode_constraints(g, "all", params)  # default: silent
    assert names == ["Tx", "Ty", "Szx", "Szy"] and G.shape == (4, len(params))
    with pytest.warns(ModeWarning, match="Tz"):
        names, G = mode_constraints(g, "all", params, modes=["Tx", "Tz"])
    assert names == ["Tx"] and np.allclose(G[0], [1 / 6, 0] * 6)
    # a set at one z: no shearing / z-scale
    with pytest.warns(ModeWarning, match="same z"):
        names, G = mode_constraints(g, ["mod02"], all_params(g), modes=["Tx", "Szx", "Szz"])
    assert names == ["Tx"]
    assert list(mode_vectors(g, ["mod02"], all_params(g))) == ["Tx", "Ty", "Tz", "Rx", "Ry", "Rz"]
    assert list(mode_vectors(g, "all", params)) == ["Tx", "Ty", "Rx", "Ry", "Szx", "Szy"]
    assert list(mode_vectors(g, "all", [(a.name, "Tz") for a in g.alignables])) == ["Tz", "Szz"]
    with pytest.raises(InputError, match="Sxx"):
        mode_constraints(g, "all", params, modes=["Sxx"])
    with pytest.raises(InputError, match="nothing"):
        mode_constraints(g, "X*", params)
    # "name.dof" strings are accepted as parameters
    names2, G2 = mode_constraints(g, "all", [f"{n}.{d}" for n, d in params])
    assert names2 == ["Tx", "Ty", "Szx", "Szy"] and np.array_equal(G2, mode_constraints(g, "all", params)[1])


def test_mode_constraints_values():
    """The rows written out for a two-module set."""
    g = telescope(n_planes=2, spacing=10.0)  # z = 0, 10; c = (0, 0, 5)
    params = all_params(g)
    names, G = mode_constraints(g, "all", params, modes=["Ry", "Tx", "Szx"])
    assert names == ["Ry", "Tx", "Szx"]
    row = dict(zip(params, G[1]))
    # a rotation Ry of module 0 about its own origin (z = 0) is a translation at the centre
    # T = -W x (o - c) = -(e_y x (0, 0, -5)) = (5, 0, 0)
    assert row[("mod00", "Ry")] == pytest.approx(5 / 2)
    assert row[("mod01", "Ry")] == pytest.approx(-5 / 2)
    assert row[("mod00", "Tx")] == pytest.approx(0.5)
    szx = dict(zip(params, G[2]))
    assert szx[("mod00", "Tx")] == pytest.approx(-5 / 50) and szx[("mod01", "Tx")] == pytest.approx(5 / 50)
    assert dict(zip(params, G[0]))[("mod01", "Ry")] == pytest.approx(0.5)


# ---------------------------------------------------------------------------------------
# selections
# ---------------------------------------------------------------------------------------

def test_select_alignables():
    g = velo(n_stations=4)
    names = [a.name for a in g.alignables]
    assert select_alignables(g, "all") == names
    assert select_alignables(g, "*") == names
    left = select_alignables(g, "L*")
    assert len(left) == 8 and all(n.startswith("L") for n in left)
    assert select_alignables(g, ["R01Phi", "L00*", "R01Phi"]) == [n for n in names if n in ("L00R", "L00Phi", "R01Phi")]
    assert select_alignables(g, "?0[12]R") == [n for n in names if n in ("L01R", "R01R", "L02R", "R02R")]
    assert select_alignables(g, ["L03R"]) == ["L03R"]
    with pytest.raises(InputError, match=r"X\*"):
        select_alignables(g, "X*")
    with pytest.raises(InputError, match="Q9"):
        select_alignables(g, ["L*", "Q9"])
    with pytest.raises(InputError, match="nothing"):
        select_alignables(g, [])
    with pytest.raises(InputError):
        select_alignables(g, "l*")  # case-sensitive


# ---------------------------------------------------------------------------------------
# misalignment scenarios
# ---------------------------------------------------------------------------------------

def test_random_misalignment_seed_and_width():
    g = telescope(n_planes=3000)
    sigma = {"Tx": 0.01, "Ty": 0.02, "Rz": 0.001}
    a = random_misalignment(g, sigma, seed=11)
    b = random_misalignment(g, sigma, seed=11)
    c = random_misalignment(g, sigma, seed=12)
    assert set(a) == {al.name for al in g.alignables}
    assert all(np.array_equal(a[n], b[n]) for n in a)
    assert not np.allclose(a["mod05"], c["mod05"])
    arr = np.array([a[n] for n in a])
    for k, d in enumerate(DOFS):
        s = sigma.get(d, 0.0)
        if s == 0:
            assert np.all(arr[:, k] == 0)
        else:
            assert np.std(arr[:, k]) == pytest.approx(s, rel=0.05)
            assert abs(np.mean(arr[:, k])) < 4 * s / np.sqrt(len(arr))
    # a selection does not change the draws of the alignables it keeps
    sub = random_misalignment(g, sigma, seed=11, alignables="mod1*", exclude=["mod1?", "mod100"])
    assert set(sub) == {f"mod{i}" for i in list(range(101, 200)) + list(range(1000, 2000))}
    assert all(np.array_equal(sub[n], a[n]) for n in sub)
    ex = random_misalignment(g, sigma, seed=11, exclude="mod0*")
    assert "mod05" not in ex and "mod100" in ex
    with pytest.raises(InputError, match="Tw"):
        random_misalignment(g, {"Tw": 1.0}, seed=1)
    with pytest.raises(InputError, match="zzz"):
        random_misalignment(g, sigma, seed=1, exclude=["zzz"])


@pytest.mark.parametrize("which", ["velo", "tilted"])
def test_rigid_set_motion_exact(which):
    g = GEOMETRIES[which]()
    T = np.array([1.0, -2.0, 3.0])
    W = np.array([0.05, -0.1, 0.2])
    D = Rz(W[2]) @ Ry(W[1]) @ Rx(W[0])
    frames = frames_of(g)
    c = np.mean([frames[n][0] for n in frames], axis=0)
    moved = apply_deltas(g, rigid_set_motion(g, "all", T, W))
    for m0, m1 in zip(g.modules, moved.modules):
        for p0, p1 in zip(plane_points(m0), plane_points(m1)):
            assert np.allclose(p1, c + D @ (p0 - c) + T, atol=1e-11, rtol=0)
        assert np.allclose(m1.rotation, D @ m0.rotation, atol=1e-13)


def test_rigid_set_motion_of_velo_half():
    g = velo(n_stations=5)
    T = np.array([0.1, 0.0, 0.0])
    W = np.array([0.0, 0.0, 0.01])
    d = rigid_set_motion(g, "R*", T, W)
    assert set(d) == set(select_alignables(g, "R*"))
    # the right half's frames are rotated by pi: a global +x offset is Tx = -0.1 locally (no rotation)
    dd = rigid_set_motion(g, "R*", T)
    assert all(np.allclose(v, [-0.1, 0, 0, 0, 0, 0], atol=1e-15) for v in dd.values())
    right = [a.name for a in g.alignables if a.name.startswith("R")]
    fr = frames_of(g)
    c = np.mean([fr[n][0] for n in right], axis=0)
    moved = apply_deltas(g, d)
    ids_right = {m for a in g.alignables if a.name.startswith("R") for m in a.modules}
    for m0, m1 in zip(g.modules, moved.modules):
        p = plane_points(m0)[1]
        want = c + Rz(0.01) @ (p - c) + T if m0.id in ids_right else p
        assert np.allclose(plane_points(m1)[1], want, atol=1e-12)


def test_distortions_displacements():
    g = velo(n_stations=6)
    fr = frames_of(g)
    c = np.mean([fr[n][0] for n in fr], axis=0)
    owner = {m: a.name for a in g.alignables for m in a.modules}

    def disp(deltas):
        moved = apply_deltas(g, deltas)
        return {m0.id: (m0, m1) for m0, m1 in zip(g.modules, moved.modules)}

    ax, ay, s = 2e-4, -3e-4, 1e-3
    for mid, (m0, m1) in disp(z_shear(g, "all", ax, ay)).items():
        dz = fr[owner[mid]][0][2] - c[2]
        assert np.allclose(m1.position - m0.position, [ax * dz, ay * dz, 0], atol=1e-13)
        assert np.allclose(m1.rotation, m0.rotation, atol=1e-15)
    for mid, (m0, m1) in disp(z_scale(g, "all", s)).items():
        dz = fr[owner[mid]][0][2] - c[2]
        assert np.allclose(m1.position - m0.position, [0, 0, s * dz], atol=1e-13)
    k = 1e-4
    for mid, (m0, m1) in disp(twist(g, "all", k)).items():
        dz = fr[owner[mid]][0][2] - c[2]
        Rt = Rz(k * dz)
        assert np.allclose(m1.rotation, Rt @ m0.rotation, atol=1e-14)
        for p0, p1 in zip(plane_points(m0), plane_points(m1)):
            assert np.allclose(p1, c + Rt @ (p0 - c), atol=1e-12)
    amp = 0.05
    b = bowing(g, "all", amp, axis="y")
    h = max(abs(fr[n][0][2] - c[2]) for n in fr)
    seen_max = 0.0
    for mid, (m0, m1) in disp(b).items():
        dz = fr[owner[mid]][0][2] - c[2]
        want = amp * (1 - (dz / h) ** 2)
        seen_max = max(seen_max, want)
        assert np.allclose(m1.position - m0.position, [0, want, 0], atol=1e-14)
    assert 0.5 * amp < seen_max <= amp
    far = max(fr, key=lambda n: abs(fr[n][0][2] - c[2]))
    assert np.allclose(b[far], 0, atol=1e-15)
    with pytest.raises(InputError):
        bowing(g, "all", amp, axis="w")
    with pytest.raises(InputError):
        bowing(g, ["L00R"], amp)  # a single z: no half length
    # add_deltas: a name-wise sum
    tot = add_deltas(z_shear(g, "L*", ax, 0.0), z_scale(g, "all", s))
    assert set(tot) == set(fr)
    assert np.allclose(tot["L02R"], z_shear(g, "L*", ax, 0.0)["L02R"] + z_scale(g, "all", s)["L02R"])
    assert np.allclose(tot["R02R"], z_scale(g, "all", s)["R02R"])


def test_distortions_on_tilted_offaxis_geometry():
    """Rotated frames (all axes mixed) and an off-axis centre: the displacements are global."""
    g = tilted_geometry()
    fr = frames_of(g)
    c = np.mean([fr[n][0] for n in fr], axis=0)
    assert np.hypot(c[0], c[1]) > 1.0
    owner = {m: a.name for a in g.alignables for m in a.modules}
    cases = [
        (z_shear(g, "all", 1e-3, 2e-3), lambda p, dz: p + np.array([1e-3 * dz, 2e-3 * dz, 0])),
        (z_scale(g, "all", 1e-3), lambda p, dz: p + np.array([0, 0, 1e-3 * dz])),
        (twist(g, "all", 2e-3), lambda p, dz: c + Rz(2e-3 * dz) @ (p - c)),
        (bowing(g, "all", 0.3, axis="z"),
         lambda p, dz: p + np.array([0, 0, 0.3 * (1 - (dz / max(abs(fr[n][0][2] - c[2]) for n in fr)) ** 2)])),
    ]
    for deltas, want in cases:
        moved = apply_deltas(g, deltas)
        for m0, m1 in zip(g.modules, moved.modules):
            dz = fr[owner[m0.id]][0][2] - c[2]
            assert np.allclose(m1.position, want(m0.position, dz), atol=1e-12)


@pytest.mark.parametrize("alpha", [[0.0] * 6, [0.004, -0.003, 0.05, 2e-3, -1.5e-3, 3e-3], [1.0, -2.0, 0.5, 0.3, -0.4, 1.2]])
def test_compose_jacobian_is_the_derivative_of_compose(alpha):
    """d compose(alpha, delta)/d delta at 0 against central differences: the translations move
    by -[t]x w (a rotation step about the frame origin), the angles by E^-1 w."""
    alpha = np.array(alpha)
    J = moves.compose_jacobian(alpha)
    h = 1e-6
    num = np.column_stack([(moves.compose(alpha, h * e) - moves.compose(alpha, -h * e)) / (2 * h) for e in np.eye(6)])
    assert np.max(np.abs(J - num)) < 1e-8
    assert np.array_equal(moves.compose_jacobian(np.zeros(6)), np.eye(6))


def test_geometry_deep_copy_is_deep_and_keeps_shared_objects_shared():
    """Module and Alignable copy themselves field by field (fast for 10^4+ modules): the copy
    shares no mutable field with the original, and an object held twice is copied once."""
    import copy

    from kfalign import simulate as S

    geo = S.telescope(n_planes=3)
    geo.modules[0].bounds = {"u": (-1.0, 1.0), "v": [-2.0, 2.0]}  # a list value: the generic path
    pair = [geo.modules[1], geo.modules[1]]
    g2, p2 = copy.deepcopy((geo, pair))
    for m, c in zip(geo.modules, g2.modules):
        assert c is not m and np.array_equal(c.position, m.position) and c.name == m.name
        assert c.position is not m.position and c.rotation is not m.rotation and c.resolution is not m.resolution
        assert c.bounds is None or c.bounds is not m.bounds
    assert g2.modules[0].bounds["v"] is not geo.modules[0].bounds["v"]
    assert p2[0] is p2[1] and p2[0] is not pair[0]
    g2.modules[2].position[0] += 1.0
    g2.alignables[0].modules.append(99)
    assert geo.modules[2].position[0] != g2.modules[2].position[0] and 99 not in geo.alignables[0].modules
