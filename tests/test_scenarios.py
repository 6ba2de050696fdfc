"""Misalignment scenarios and the simulate command (kfalign.scenarios)."""
import argparse
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from kfalign import moves
from kfalign import scenarios as SC
from kfalign import simulate as S
from kfalign.errors import InputError
from kfalign.fit import fit
from kfalign.geometry import DOFS
from kfalign.io import read_constants, read_geometry, read_hits


def _geo(n=8):
    return S.telescope(n_planes=n)


def _positions(geo):
    return {m.id: np.asarray(m.position, float) for m in geo.modules}


def _rotz(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def _parser():
    p = argparse.ArgumentParser()
    SC.add_base_arguments(p)
    SC.add_arguments(p)
    return p


# ---------------------------------------------------------------------------------------
# scenarios -> deltas
# ---------------------------------------------------------------------------------------

def test_no_spec_gives_zero_deltas_for_every_alignable():
    geo = _geo()
    d = SC.misalign(geo, None, seed=1)
    assert list(d) == [a.name for a in geo.alignables]
    assert all(np.all(v == 0) for v in d.values())


def test_random_equals_moves_random_misalignment():
    geo = _geo()
    sigma = {"Tx": 0.02, "Ty": 0.03, "Rz": 2e-4}
    d = SC.misalign(geo, {"random": dict(sigma)}, seed=7)
    ref = moves.random_misalignment(geo, sigma, seed=7)
    for n in ref:
        np.testing.assert_array_equal(d[n], ref[n])
    arr = np.array(list(d.values()))
    assert np.all(arr[:, [2, 3, 4]] == 0) and np.all(arr[:, [0, 1, 5]] != 0)
    # a restricted set: the others stay at zero, the chosen ones keep their draws
    d2 = SC.misalign(geo, {"random": dict(sigma, alignables=["mod02", "mod05"])}, seed=7)
    for n in d2:
        np.testing.assert_array_equal(d2[n], ref[n] if n in ("mod02", "mod05") else np.zeros(6))
    # a second random entry draws independently
    d3 = SC.misalign(geo, {"random": [{"Tx": 0.02}, {"Tx": 0.02}]}, seed=7)
    first = moves.random_misalignment(geo, {"Tx": 0.02}, seed=7)
    second = moves.random_misalignment(geo, {"Tx": 0.02}, seed=[7, 1])
    for n in d3:
        np.testing.assert_allclose(d3[n], first[n] + second[n], rtol=0, atol=1e-15)
    assert not np.allclose(first["mod03"], second["mod03"])


def test_halves_move_the_set_rigidly_about_its_centre():
    geo = S.velo(n_stations=6)
    T, W = np.array([0.05, -0.03, 0.01]), np.array([1e-3, -2e-3, 3e-3])
    d = SC.misalign(geo, {"halves": {"alignables": "L*", "T": T.tolist(), "W": W.tolist()}}, seed=0)
    ref = moves.rigid_set_motion(geo, "L*", T=T, W=W)
    left = [a.name for a in geo.alignables if a.name.startswith("L")]
    for n in d:
        np.testing.assert_allclose(d[n], ref[n] if n in left else np.zeros(6), atol=1e-15)
    # geometric check: every left module position goes to c + D (x - c) + T, the right ones stay
    moved = moves.apply_deltas(geo, d)
    p0, p1 = _positions(geo), _positions(moved)
    lids = [m.id for m in geo.modules if m.name.startswith("L")]
    c = np.mean([p0[i] for i in lids], axis=0)
    D = _rotz(W[2]) @ np.array([[np.cos(W[1]), 0, np.sin(W[1])], [0, 1, 0], [-np.sin(W[1]), 0, np.cos(W[1])]]) \
        @ np.array([[1, 0, 0], [0, np.cos(W[0]), -np.sin(W[0])], [0, np.sin(W[0]), np.cos(W[0])]])
    for i in p0:
        want = c + D @ (p0[i] - c) + T if i in lids else p0[i]
        np.testing.assert_allclose(p1[i], want, atol=1e-12)


@pytest.mark.parametrize("kind", ["z_shear", "z_scale", "twist", "bowing"])
def test_z_dependent_scenarios_match_geometry(kind):
    geo = _geo(9)
    spec = {"z_shear": {"ax": 1e-4, "ay": -2e-4}, "z_scale": {"s": 3e-4}, "twist": {"k": 2e-5},
            "bowing": {"amplitude": 0.01, "axis": "y"}}[kind]
    d = SC.misalign(geo, {kind: spec}, seed=0)
    fn = {"z_shear": lambda: moves.z_shear(geo, "all", 1e-4, -2e-4), "z_scale": lambda: moves.z_scale(geo, "all", 3e-4),
          "twist": lambda: moves.twist(geo, "all", 2e-5), "bowing": lambda: moves.bowing(geo, "all", 0.01, axis="y")}[kind]
    ref = fn()
    for n in d:
        np.testing.assert_allclose(d[n], ref[n], atol=1e-15)
    p0, p1 = _positions(geo), _positions(moves.apply_deltas(geo, d))
    zc = np.mean([p[2] for p in p0.values()])
    h = max(abs(p[2] - zc) for p in p0.values())
    off = np.array([0.0, 1.0, 0.0])  # a point on the plane away from the axis, for the twist
    for m in geo.modules:
        x, dz = p0[m.id], p0[m.id][2] - zc
        if kind == "z_shear":
            want = x + np.array([1e-4 * dz, -2e-4 * dz, 0])
        elif kind == "z_scale":
            want = x + np.array([0, 0, 3e-4 * dz])
        elif kind == "bowing":
            want = x + np.array([0, 0.01 * (1 - (dz / h) ** 2), 0])
        else:
            want = x  # on the axis: a rotation about z leaves it in place
            moved = moves.apply_deltas(geo, d)
            mm = next(q for q in moved.modules if q.id == m.id)
            # the plane's v axis rotated by k dz about z
            np.testing.assert_allclose(mm.rotation @ off, _rotz(2e-5 * dz) @ (m.rotation @ off), atol=1e-12)
        np.testing.assert_allclose(p1[m.id], want, atol=1e-12)


def test_explicit_deltas_sum_and_exclude():
    geo = _geo()
    spec = {"deltas": {"mod03": {"Tx": 0.01, "Rz": 1e-3}, "mod04": [0, 0.02, 0, 0, 0, 0]},
            "z_shear": {"ax": 1e-4}, "exclude": ["mod00", "mod07"]}
    d = SC.misalign(geo, spec, seed=0)
    sh = moves.z_shear(geo, "all", 1e-4)
    expl = {"mod03": np.array([0.01, 0, 0, 0, 0, 1e-3]), "mod04": np.array([0, 0.02, 0, 0, 0, 0])}
    for n in d:
        want = np.zeros(6) if n in ("mod00", "mod07") else sh[n] + expl.get(n, np.zeros(6))
        np.testing.assert_allclose(d[n], want, atol=1e-15)
    # exclude does not change the others (the shear stays about the full set's centre)
    d_all = SC.misalign(geo, {"z_shear": {"ax": 1e-4}}, seed=0)
    np.testing.assert_array_equal(d["mod02"] - expl.get("mod02", 0), d_all["mod02"])
    assert np.any(d_all["mod00"] != 0)


@pytest.mark.parametrize("spec, words", [
    ({"randum": {"Tx": 1}}, ["randum", "known"]),
    ({"random": {"Tq": 0.01}}, ["random", "Tq"]),
    ({"halves": {"alignables": "mod0*", "Q": [0, 0, 0]}}, ["halves", "'Q'"]),
    ({"halves": {"alignables": "X*", "T": [0, 0, 0.1]}}, ["halves", "X*"]),
    ({"halves": {"T": [0, 0]}}, ["halves.T", "3 numbers"]),
    ({"twist": {}}, ["twist", "missing", "'k'"]),
    ({"z_scale": {"s": "big"}}, ["z_scale.s", "number"]),
    ({"random": {"Tx": -1}}, ["random", ">= 0"]),
    ({"bowing": {"amplitude": 0.01, "axis": "w"}}, ["bowing", "axis"]),
    ({"deltas": {"nosuch": {"Tx": 1}}}, ["deltas", "nosuch"]),
    ({"deltas": {"mod01": {"Tw": 1}}}, ["deltas.mod01", "Tw"]),
    ({"exclude": ["nosuch"]}, ["exclude", "nosuch"]),
    ({"random": 0.02}, ["random", "mapping"]),
])
def test_bad_specs_raise_input_error(spec, words):
    with pytest.raises(InputError) as e:
        SC.misalign(_geo(), spec, seed=0, source="spec.yaml")
    msg = str(e.value)
    assert msg.startswith("spec.yaml")
    for w in words:
        assert w in msg, msg


def test_load_spec_inline_file_and_constants(tmp_path):
    spec, src = SC.load_spec("{random: {Tx: 2e-2, Ty: 0.01}, exclude: [mod00]}")
    assert spec == {"random": {"Tx": 0.02, "Ty": 0.01}, "exclude": ["mod00"]} and src == "--misalign"
    f = tmp_path / "m.yaml"
    f.write_text("z_shear:\n  ax: 1.0e-4\n")
    assert SC.load_spec(str(f)) == ({"z_shear": {"ax": 1e-4}}, str(f))
    j = tmp_path / "m.json"
    j.write_text(json.dumps({"twist": {"k": 1e-6}}))
    assert SC.load_spec(str(j))[0] == {"twist": {"k": 1e-6}}
    # a constants file (another run's truth) becomes explicit deltas
    from kfalign.io import write_constants

    c = tmp_path / "truth.json"
    write_constants(c, {"mod02": {"delta": {"Tx": 0.01}}})
    spec, _ = SC.load_spec(str(c))
    d = SC.misalign(_geo(), spec, seed=0)
    np.testing.assert_array_equal(d["mod02"], [0.01, 0, 0, 0, 0, 0])
    with pytest.raises(InputError, match="missing.yaml: file not found"):
        SC.load_spec("missing.yaml")
    with pytest.raises(InputError, match="neither an existing file nor"):
        SC.load_spec("justaword")
    bad = tmp_path / "bad.yaml"
    bad.write_text("random: {Tx: [1,\n")
    with pytest.raises(InputError, match="bad.yaml: malformed YAML"):
        SC.load_spec(str(bad))


def test_module_alignables_group_velo_sensors():
    geo = S.velo(n_stations=4)
    als = SC.module_alignables(geo)
    assert [a.name for a in als] == ["L00", "R00", "L01", "R01", "L02", "R02", "L03", "R03"]
    names = {m.id: m.name for m in geo.modules}
    for a in als:
        assert a.frame == "global" and len(a.modules) == 2
        assert sorted(names[i] for i in a.modules) == sorted([a.name + "Phi", a.name + "R"])
    # the telescope and the pixel VELO have one plane per module already
    assert [a.name for a in SC.module_alignables(_geo(5))] == [f"mod{i:02d}" for i in range(5)]
    # fix entries follow the sensors into their module
    g = S.velo(n_stations=3)
    g.constraints = {"fix": ["L00R", "L00Phi", "R02Phi"]}
    g2 = SC.with_alignables(g, "modules")
    assert g2.constraints["fix"] == ["L00", "R02"] and g.constraints["fix"] == ["L00R", "L00Phi", "R02Phi"]
    assert len(SC.with_alignables(g2, "sensors").alignables) == 12


# ---------------------------------------------------------------------------------------
# the simulate command
# ---------------------------------------------------------------------------------------

def _run(tmp_path, name, *extra):
    out = tmp_path / name
    args = _parser().parse_args(["--out", str(out), *extra])
    assert SC.run(args) == 0
    return out


def test_simulate_writes_nominal_geometry_hits_and_truth(tmp_path, capsys):
    spec = "{random: {Tx: 0.03, Ty: 0.03, Rz: 5.0e-4}, exclude: [mod00, mod07]}"
    out = _run(tmp_path, "a", "--detector", "telescope", "--planes", "8", "--tracks", "1500", "--seed", "3",
               "--misalign", spec, "--misalign-seed", "11")
    line = capsys.readouterr().out
    assert "simulated" in line and "6 misaligned" in line and str(out) in line
    for f in ("geometry.yaml", "hits.parquet", "truth.json"):
        assert (out / f).stat().st_size > 0
    nominal = S.telescope(n_planes=8)
    geo = read_geometry(out / "geometry.yaml")
    for m, n in zip(geo.modules, nominal.modules):  # the NOMINAL geometry is written
        np.testing.assert_array_equal(m.position, n.position)
        np.testing.assert_array_equal(m.rotation, n.rotation)
    truth = read_constants(out / "truth.json")
    assert truth["alignables"]["mod03"]["error"] is None
    want = SC.misalign(nominal, SC.load_spec(spec)[0], seed=11)
    assert set(truth["alignables"]) == set(want)
    for n, v in want.items():
        np.testing.assert_array_equal([truth["alignables"][n]["delta"][d] for d in DOFS], v)
    # the hits are those of the TRUE geometry
    hits = read_hits(out / "hits.parquet")
    true_geo = moves.apply_deltas(geo, {n: [e["delta"][d] for d in DOFS] for n, e in truth["alignables"].items()})
    c_true = fit(true_geo, hits).summary()["mean_chi2_ndf"]
    c_nom = fit(geo, hits).summary()["mean_chi2_ndf"]
    assert 0.9 < c_true < 1.1, c_true
    assert c_nom > 5, c_nom


def test_simulate_without_misalignment_matches_plain_simulation(tmp_path):
    out = _run(tmp_path, "plain", "--tracks", "300", "--seed", "5", "--planes", "6")
    hits, _ = S.simulate_tracks(S.telescope(n_planes=6), 300, seed=5, kind="beam")
    t = pq.read_table(out / "hits.parquet")
    np.testing.assert_array_equal(np.asarray(t.column("u")), hits.u)
    truth = read_constants(out / "truth.json")
    assert all(v == 0 for e in truth["alignables"].values() for v in e["delta"].values())


def test_simulate_deterministic_with_seed(tmp_path):
    spec = "random: {Tx: 0.02, Ty: 0.02}"
    a = _run(tmp_path, "a", "--tracks", "400", "--seed", "9", "--misalign", spec)
    b = _run(tmp_path, "b", "--tracks", "400", "--seed", "9", "--misalign", spec)
    c = _run(tmp_path, "c", "--tracks", "400", "--seed", "10", "--misalign", spec)
    assert pq.read_table(a / "hits.parquet").equals(pq.read_table(b / "hits.parquet"))
    assert (a / "truth.json").read_text() == (b / "truth.json").read_text()
    assert (a / "truth.json").read_text() != (c / "truth.json").read_text()
    assert not pq.read_table(a / "hits.parquet").equals(pq.read_table(c / "hits.parquet"))


def test_simulate_velo_module_alignables(tmp_path):
    out = _run(tmp_path, "v", "--detector", "velo", "--tracks", "400", "--alignables", "modules",
               "--misalign", "halves: [{alignables: 'L*', T: [0.05, 0, 0]}, {alignables: 'R*', T: [-0.05, 0, 0]}]",
               "--tracks-per-vertex", "10")
    geo = read_geometry(out / "geometry.yaml")
    assert len(geo.alignables) == 42
    l03 = geo.alignable("L03")
    assert l03.frame == "global" and sorted(l03.modules) == [12, 13]
    truth = read_constants(out / "truth.json")
    assert truth["alignables"]["L03"]["delta"]["Tx"] == pytest.approx(0.05)
    assert truth["alignables"]["R10"]["delta"]["Tx"] == pytest.approx(-0.05)
    hits = read_hits(out / "hits.parquet")
    n_per_event = np.bincount(np.unique(np.stack([hits.event, hits.track], 1), axis=0)[:, 0])
    assert n_per_event.max() <= 10


def test_simulate_options_and_errors(tmp_path):
    p = _parser()
    a = p.parse_args(["--out", "x", "--misalign", "random: {Tx: 1}", "--alignables", "sensors",
                      "--tracks-per-vertex", "5,20", "--vertices-per-event", "2", "--misalign-seed", "3"])
    assert (a.misalign, a.alignables, a.tracks_per_vertex, a.vertices_per_event, a.misalign_seed) == \
        ("random: {Tx: 1}", "sensors", "5,20", 2, 3)
    with pytest.raises(SystemExit):
        p.parse_args(["--out", "x", "--alignables", "stations"])
    cases = [
        (["--detector", "nosuch"], "nosuch"),
        (["--kind", "cosmic"], "cosmic"),
        (["--tracks", "0"], "--tracks"),
        (["--misalign", "random: {Tq: 1}"], "Tq"),
        (["--tracks-per-vertex", "5", "--kind", "beam"], "--tracks-per-vertex"),
        (["--kind", "vertex", "--tracks-per-vertex", "9,3"], "LO <= HI"),
        (["--geometry", str(tmp_path / "none.yaml")], "none.yaml"),
    ]
    for extra, word in cases:
        with pytest.raises(InputError, match=word.replace("-", r"\-").replace(".", r"\.")):
            SC.run(p.parse_args(["--out", str(tmp_path / "o"), "--tracks", "10", *extra]))
    import inspect

    if "vertices_per_event" not in inspect.signature(S.simulate_tracks).parameters:
        with pytest.raises(InputError, match="one vertex per event"):
            SC.run(p.parse_args(["--out", str(tmp_path / "o"), "--detector", "velo", "--vertices-per-event", "2"]))
