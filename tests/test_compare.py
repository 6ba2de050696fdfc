"""kfalign.compare: the truth in the alignment's gauge, the validation table, the record in
the constants file and `kfalign compare` (issue 12, item 3)."""
import json

import numpy as np
import pytest

from kfalign import cli, moves, scenarios
from kfalign import compare as C
from kfalign import simulate as S
from kfalign.align import AlignConfig, align
from kfalign.errors import InputError
from kfalign.geometry import DOFS
from kfalign.io import read_constants, write_constants, write_geometry, write_hits


def velo():
    return scenarios.with_alignables(S.velo(), "modules")


def params_of(geo, dofs=("Tx", "Ty", "Rz"), fixed=()):
    return [(a.name, d) for a in geo.alignables if a.name not in fixed for d in dofs]


def estimate_dict(geo, params, values=None, cov=None):
    values = np.zeros(len(params)) if values is None else values
    al = {a.name: {"delta": {d: 0.0 for d in DOFS}, "error": {d: 0.0 for d in DOFS}} for a in geo.alignables}
    for (n, d), v in zip(params, values):
        al[n]["delta"][d] = float(v)
        al[n]["error"][d] = 1e-3
    cov = np.eye(len(params)) * 1e-6 if cov is None else cov
    return {"format": "alignment-constants/1", "alignables": al,
            "parameters": [f"{n}.{d}" for n, d in params], "covariance": cov}


def truth_dict(deltas):
    return {"format": "alignment-constants/1", "alignables": {
        n: {"delta": dict(zip(DOFS, map(float, v))), "error": None} for n, v in deltas.items()}}


def tvec(t, params):
    return np.array([t["alignables"][n]["delta"][d] for n, d in params])


def global_motion(geo, names="all"):
    """A pure combination of the global modes Tx, Ty, Rz, Szx, Szy of the set (exact, rigid)."""
    return moves.add_deltas(moves.rigid_set_motion(geo, names, T=[0.03, -0.02, 0.0], W=[0.0, 0.0, 3e-4]),
                            moves.z_shear(geo, names, 2e-5, -1e-5))


def test_pure_global_mode_projects_to_zero_lagrange():
    geo = velo()
    params = params_of(geo)
    cfg = AlignConfig(lagrange=[{"alignables": "all", "modes": ["Tx", "Ty", "Rz", "Szx", "Szy"]}])
    gauge = C.gauge_from_config(geo, params, cfg)
    t0 = truth_dict(global_motion(geo))
    assert np.max(np.abs(tvec(t0, params))) > 0.02
    tp, info = C.gauge_fixed_truth(estimate_dict(geo, params), t0, gauge)
    # the rotation is exact (not linearised), so its second order remains: ~ |W|^2 * r
    assert np.max(np.abs(tvec(tp, params))) < 1e-6
    assert not info["warnings"]


def test_pure_global_mode_projects_to_zero_fixed():
    geo = velo()
    fixed = ["L00", "R00", "L20", "R20"]
    params = params_of(geo, fixed=fixed)
    gauge = C.gauge_from_config(geo, params, AlignConfig(fix=fixed))
    assert gauge["fixed"] == fixed and not gauge["constraints"]
    tp, info = C.gauge_fixed_truth(estimate_dict(geo, params), truth_dict(global_motion(geo)), gauge)
    assert np.max(np.abs(tvec(tp, params))) < 1e-6
    assert not info["warnings"]


def test_fixed_gauge_with_unmoved_fixed_alignables_is_the_identity():
    geo = velo()
    fixed = ["L00", "R00", "L20", "R20"]
    params = params_of(geo, fixed=fixed)
    gauge = C.gauge_from_config(geo, params, AlignConfig(fix=fixed))
    deltas = moves.random_misalignment(geo, {"Tx": 0.01, "Ty": 0.01, "Rz": 2e-4}, seed=4, exclude=fixed)
    t = truth_dict(deltas)
    tp, info = C.gauge_fixed_truth(estimate_dict(geo, params), t, gauge)
    assert np.array_equal(tvec(tp, params), tvec(t, params))
    # a fixed alignable that the truth moves (not as a global mode): warned
    deltas["L00"] = np.array([0.01, 0, 0, 0, 0, 0])
    _, info = C.gauge_fixed_truth(estimate_dict(geo, params), truth_dict(deltas), gauge)
    assert any("fixed alignables" in w for w in info["warnings"])


def test_lagrange_projection_meets_the_estimates_constraint_values_along_modes_only():
    geo = velo()
    params = params_of(geo)
    modes = ["Tx", "Ty", "Rz", "Szx", "Szy"]
    cfg = AlignConfig(lagrange=[{"alignables": "all", "modes": modes,
                                 "value": {"Tx": 0.002, "Szy": 1e-6}}])
    gauge = C.gauge_from_config(geo, params, cfg)
    names, G = moves.mode_constraints(geo, [a.name for a in geo.alignables], params, modes)
    rng = np.random.default_rng(1)
    e = rng.normal(0, 0.01, len(params))
    # an estimate meeting its constraints exactly: project e onto G e = g
    g = np.array([0.002, 0, 0, 0, 1e-6])
    e = e - G.T @ np.linalg.solve(G @ G.T, G @ e - g)
    t = truth_dict(moves.random_misalignment(geo, {"Tx": 0.01, "Ty": 0.01, "Rz": 2e-4}, seed=2))
    tp, _ = C.gauge_fixed_truth(estimate_dict(geo, params, e), t, gauge)
    tv, tpv = tvec(t, params), tvec(tp, params)
    assert np.allclose(G @ tpv, g, atol=1e-12)
    V = np.column_stack([moves.mode_vectors(geo, "all", params)[m] for m in modes])
    c, *_ = np.linalg.lstsq(V, tpv - tv, rcond=None)
    assert np.allclose(V @ c, tpv - tv, atol=1e-12)      # moved along the modes only


def test_each_half_anchored_uses_each_halfs_modes():
    geo = velo()
    params = params_of(geo, dofs=("Tx", "Ty"))
    cfg = AlignConfig(lagrange=[{"alignables": "L*", "modes": ["Tx", "Ty"]},
                                {"alignables": "R*", "modes": ["Tx", "Ty"]}])
    gauge = C.gauge_from_config(geo, params, cfg)
    halves = moves.add_deltas(moves.rigid_set_motion(geo, "L*", T=[0.02, 0.01, 0]),
                              moves.rigid_set_motion(geo, "R*", T=[-0.03, 0.005, 0]))
    tp, info = C.gauge_fixed_truth(estimate_dict(geo, params), truth_dict(halves), gauge)
    assert np.max(np.abs(tvec(tp, params))) < 1e-12
    assert set(info["modes"]) == {"Tx of [L00, ..., L20] (21)", "Ty of [L00, ..., L20] (21)",
                                  "Tx of [R00, ..., R20] (21)", "Ty of [R00, ..., R20] (21)"}


def test_table_pulls_chi2_and_collective_modes():
    geo = velo()
    params = params_of(geo)
    cfg = AlignConfig(lagrange=[{"alignables": "all", "modes": ["Tx", "Ty", "Rz", "Szx", "Szy"]}])
    gauge = C.gauge_from_config(geo, params, cfg)
    names, G = moves.mode_constraints(geo, [a.name for a in geo.alignables], params,
                                      ["Tx", "Ty", "Rz", "Szx", "Szy"])
    n = len(params)
    sig = np.where([d == "Rz" for _, d in params], 2e-5, 1e-3)
    P = np.eye(n) - G.T @ np.linalg.solve(G @ G.T, G)           # onto G x = 0
    cov = P @ np.diag(sig ** 2) @ P.T
    rng = np.random.default_rng(7)
    truth = moves.add_deltas(moves.random_misalignment(geo, {"Tx": 0.01, "Ty": 0.01, "Rz": 2e-4}, seed=3),
                             global_motion(geo))
    t = truth_dict(truth)
    tp, _ = C.gauge_fixed_truth(estimate_dict(geo, params), t, gauge)
    est = tvec(tp, params) + P @ (sig * rng.standard_normal(n))      # estimate = gauge truth + noise
    r = C.compare(estimate_dict(geo, params, est, cov), t, gauge=gauge)
    assert r["ndf"] == n - 5
    assert 0.6 < r["chi2_ndf"] < 1.4          # chi2(121)/121: sd 0.13
    pr = {d["dof"]: d["pull_rms"] for d in r["dofs"]}
    assert all(0.7 < v < 1.3 for v in pr.values()), pr
    m = {(x["set"], x["mode"]): x for x in r["modes"]}
    assert all(m[("all", k)]["fixed_by_gauge"] for k in ("Tx", "Ty", "Rz", "Szx", "Szy"))
    assert ("L*", "Tx") in m and not m[("L*", "Tx")]["fixed_by_gauge"]
    assert m[("L*", "Tx")]["value"] == pytest.approx(-m[("R*", "Tx")]["value"], abs=1e-12)
    # against the raw truth the same estimate fails: the global modes are in it
    r_raw = C.compare(estimate_dict(geo, params, est, cov), t,
                      gauge={**gauge, "constraints": [], "fixed": []})     # no gauge: the raw truth
    assert max(d["pull_rms"] for d in r_raw["dofs"]) > 10


@pytest.fixture(scope="module")
def aligned(tmp_path_factory):
    d = tmp_path_factory.mktemp("cmp")
    geo = velo()
    truth = scenarios.misalign(geo, {"random": {"Tx": 0.01, "Ty": 0.01, "Rz": 2e-4},
                                     "halves": {"alignables": "R*", "T": [0.03, -0.02, 0.0]}}, seed=5)
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 6000, seed=6, kind="vertex")
    cfg = AlignConfig(lagrange=[{"alignables": "all", "modes": ["Tx", "Ty", "Rz", "Szx", "Szy"]}])
    res = align(geo, hits, dofs=["Tx", "Ty", "Rz"], config=cfg, vertex_constraint=True)
    write_geometry(geo, d / "geometry.yaml")
    write_hits(hits, d / "hits.parquet")
    res.write(d / "c.json")
    write_constants(d / "truth.json", {n: {"delta": list(map(float, v))} for n, v in truth.items()})
    (d / "align.yaml").write_text("dofs: [Tx, Ty, Rz]\nconstraints:\n  lagrange:\n"
                                  "    - {alignables: all, modes: [Tx, Ty, Rz, Szx, Szy]}\n")
    return d, geo, res


def test_constants_record_the_gauge_of_the_solve(aligned):
    d, geo, res = aligned
    c = read_constants(d / "c.json")
    g = c["gauge"]
    assert g["format"] == C.GAUGE_FORMAT and g["fixed"] == []
    assert [r["mode"] for r in g["constraints"]] == ["Tx", "Ty", "Rz", "Szx", "Szy"]
    rebuilt = C.gauge_from_config(geo, res.parameters, AlignConfig.from_yaml(d / "align.yaml"))
    for a, b in zip(g["constraints"], rebuilt["constraints"]):
        assert a["row"].keys() == b["row"].keys()
        assert np.allclose(list(a["row"].values()), list(b["row"].values()), rtol=1e-14, atol=0)


def test_cli_compare_on_an_alignment(aligned, capsys, tmp_path):
    d, _, _ = aligned
    out = tmp_path / "cmp.json"
    assert cli.main(["compare", str(d / "c.json"), str(d / "truth.json"), "--json", str(out),
                     "--truth-out", str(tmp_path / "tg.json")]) == 0
    text = capsys.readouterr().out
    assert "chi2/ndf of (estimate - truth), full covariance" in text and "fixed by the constraints" in text
    r = json.load(open(out))
    assert 0.5 < r["chi2_ndf"] < 2.0, r["chi2_ndf"]
    assert {x["set"] for x in r["modes"]} == {"all", "L*", "R*"}
    assert read_constants(tmp_path / "tg.json")["alignables"].keys() == read_constants(d / "truth.json")["alignables"].keys()
    # the same from the geometry and config, without the record
    assert cli.main(["compare", str(d / "c.json"), str(d / "truth.json"), "--geometry", str(d / "geometry.yaml"),
                     "--config", str(d / "align.yaml"), "--json", "-"]) == 0
    r2 = json.loads(capsys.readouterr().out)
    assert r2["chi2"] == pytest.approx(r["chi2"], rel=1e-9)


def test_cli_compare_errors(aligned, capsys, tmp_path):
    d, _, _ = aligned
    doc = json.load(open(d / "c.json"))
    del doc["gauge"]
    old = tmp_path / "old.json"
    old.write_text(json.dumps(doc))
    assert cli.main(["compare", str(old), str(d / "truth.json")]) == 2
    assert "has no gauge record" in capsys.readouterr().err
    assert cli.main(["compare", str(d / "c.json"), str(d / "truth.json"), "--json", str(d / "truth.json")]) == 2
    assert "is an input" in capsys.readouterr().err


def test_one_half_anchored_moves_the_whole_detector():
    # Lagrange rows on L* only (the halves linked by tracks or vertices): the unseen motion is
    # the whole detector's, so a global translation of the truth projects to zero everywhere
    geo = velo()
    params = params_of(geo, dofs=("Tx", "Ty"))
    gauge = C.gauge_from_config(geo, params, AlignConfig(lagrange=[{"alignables": "L*", "modes": ["Tx", "Ty"]}]))
    t = truth_dict(moves.rigid_set_motion(geo, "all", T=[0.02, -0.01, 0.0]))
    tp, info = C.gauge_fixed_truth(estimate_dict(geo, params), t, gauge)
    assert np.max(np.abs(tvec(tp, params))) < 1e-12
    assert set(info["modes"]) == {"Tx", "Ty"}
