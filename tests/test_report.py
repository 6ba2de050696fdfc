"""The alignment report (kfalign.report): files, numbers, optional inputs, errors."""
import argparse
import json
import re
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from kfalign import moves
from kfalign import report as R
from kfalign import simulate as S
from kfalign.align import AlignConfig, align
from kfalign.errors import InputError
from kfalign.fit import fit
from kfalign.io import write_constants, write_geometry, write_hits

DOFS = ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    geo = S.telescope(n_planes=8)
    truth = moves.random_misalignment(geo, {"Tx": 0.03, "Ty": 0.03, "Rz": 5e-4}, seed=1, exclude=("mod00", "mod07"))
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 1500, seed=2)
    res = align(geo, hits, dofs=["Tx", "Ty", "Rz"], config=AlignConfig(fix=["mod00", "mod07"]))
    write_geometry(geo, d / "g.yaml")
    write_hits(hits, d / "h.parquet")
    res.write(d / "c.json")
    write_constants(d / "truth.json", {n: {"delta": list(v)} for n, v in truth.items()})
    rng = np.random.default_rng(3)
    ndf = rng.integers(3, 30, 500)
    chi2 = rng.chisquare(ndf)
    status = ["used" if c / k < 3 else "vertex chi2/ndf above the cut" for c, k in zip(chi2, ndf)]
    pq.write_table(pa.table({"status": status, "chi2": chi2, "ndf": ndf.astype(np.int32)}),
                   d / "c.json.vertices.parquet")
    index = R.make_report(str(d / "g.yaml"), str(d / "h.parquet"), str(d / "c.json"), str(d / "truth.json"),
                          out_dir=str(d / "rep"))
    return {"dir": d, "geo": geo, "hits": hits, "truth": truth, "index": index}


def test_index_references_existing_pngs(run):
    text = open(run["index"], encoding="utf-8").read()
    imgs = re.findall(r"<img src='([^']+)'", text)
    assert set(imgs) == {"residual_mean.png", "residual_width.png", "pull_width.png", "track_chi2.png",
                         "parameters.png", "differences.png", "pulls.png", "convergence.png", "eigenvalues.png", "vertices.png"}
    for name in imgs:
        f = run["dir"] / "rep" / name
        assert f.stat().st_size > 5000
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "<ul id='weak-modes'>" in text and "mode 0:" in text
    assert "Vertices by status: used: " in text
    assert "id='skipped'" not in text


def _independent_rows(d):
    c = json.load(open(d / "c.json"))
    t = json.load(open(d / "truth.json"))
    rows = {}
    for dof in DOFS:
        names = [n for n, e in c["alignables"].items() if e["error"][dof] > 0]
        if not names:
            continue
        est = np.array([c["alignables"][n]["delta"][dof] for n in names])
        err = np.array([c["alignables"][n]["error"][dof] for n in names])
        tv = np.array([t["alignables"][n]["delta"][dof] if n in t["alignables"] else 0.0 for n in names])
        rows[dof] = (len(names), np.sqrt(np.mean((est - tv) ** 2)), np.median(err),
                     np.sqrt(np.mean(((est - tv) / err) ** 2)))
    return rows


def test_summary_table_matches_independent_computation(run):
    d = run["dir"]
    want = _independent_rows(d)
    assert set(want) == {"Tx", "Ty", "Rz"} and all(w[0] == 6 for w in want.values())
    s = json.load(open(d / "rep" / "summary.json"))
    got = {r["dof"]: r for r in s["dofs"]}
    assert set(got) == set(want)
    text = open(run["index"], encoding="utf-8").read()
    for dof, (n, rms, med, prms) in want.items():
        r = got[dof]
        assert r["n"] == n
        assert r["rms_diff"] == pytest.approx(rms, rel=1e-12)
        assert r["median_error"] == pytest.approx(med, rel=1e-12)
        assert r["pull_rms"] == pytest.approx(prms, rel=1e-12)
        scale = 1e3 if dof.startswith("T") else 1e6
        row = re.search(rf"<tr class='dof' data-dof='{dof}'>(.*?)</tr>", text).group(1)
        cells = re.findall(r"<td>([^<]*)</td>", row)
        assert cells[:4] == [dof, str(n), f"{scale * rms:.3g}", f"{scale * med:.3g}"]
        assert cells[5] == f"{prms:.3g}"
    # the alignment worked on this easy case: the pulls are of order 1 and the errors are small
    assert all(0.2 < w[3] < 3 for w in want.values())
    assert want["Tx"][1] < 0.002


def test_headline_chi2_is_that_of_the_fits(run):
    s = json.load(open(run["dir"] / "rep" / "summary.json"))
    geo, hits = run["geo"], run["hits"]
    c = json.load(open(run["dir"] / "c.json"))
    aligned = moves.apply_deltas(geo, {n: [e["delta"][k] for k in DOFS] for n, e in c["alignables"].items()})
    assert s["chi2_ndf_before"] == pytest.approx(fit(geo, hits).summary()["mean_chi2_ndf"], rel=1e-9)
    assert s["chi2_ndf_after"] == pytest.approx(fit(aligned, hits).summary()["mean_chi2_ndf"], rel=1e-9)
    assert s["chi2_ndf_before"] > 5 and 0.9 < s["chi2_ndf_after"] < 1.1
    assert s["iterations"] >= 1 and s["converged"] is True and s["tracks"] == 1500


def test_module_stats_against_direct_computation(run):
    geo, hits = run["geo"], run["hits"]
    res = fit(geo, hits)
    stats = R.module_stats(res, geo)
    assert len(stats) == 16  # 8 pixel planes x (u, v)
    h = res.hits
    for s in stats:
        sel = (h["module"] == s["id"]) & np.isfinite(h[f"res_{s['coord']}"])
        r = h[f"res_{s['coord']}"][sel]
        assert s["n"] == len(r) == 1500
        assert s["mean"] == pytest.approx(np.mean(r), rel=1e-12, abs=1e-15)
        assert s["width"] == pytest.approx(np.std(r), rel=1e-12)
    # misaligned planes: mean residuals of tens of um before alignment
    assert max(abs(s["mean"]) for s in stats) > 0.005


def test_chi2_sf_matches_scipy():
    from scipy.stats import chi2

    x = np.array([0.0, 0.3, 1.0, 2.5, 7.0, 15.0, 40.0, 120.0])
    for k in (1, 2, 3, 4, 7, 10, 25, 60):
        np.testing.assert_allclose(R.chi2_sf(x, k), chi2.sf(x, k), rtol=1e-9, atol=1e-14)
    assert np.isnan(R.chi2_sf([1.0], [0])).all()


def test_missing_optional_inputs_are_skipped(run, tmp_path):
    d = run["dir"]
    shutil.copy(d / "c.json", tmp_path / "c.json")  # no history, no vertices beside it
    index = R.make_report(run["geo"], run["hits"], tmp_path / "c.json", out_dir=tmp_path / "rep", max_tracks=300)
    text = open(index, encoding="utf-8").read()
    imgs = set(re.findall(r"<img src='([^']+)'", text))
    assert imgs == {"residual_mean.png", "residual_width.png", "pull_width.png", "track_chi2.png", "parameters.png"}
    s = json.load(open(tmp_path / "rep" / "summary.json"))
    assert s["tracks"] == 300 and s["converged"] is None and s["iterations"] == 0
    assert all(r["rms_diff"] is None and r["pull_rms"] is None for r in s["dofs"])
    assert len(s["skipped"]) == 3
    assert any("no --truth" in x for x in s["skipped"])
    assert any("history.json not found" in x for x in s["skipped"])
    assert any("vertices.parquet not found" in x for x in s["skipped"])
    assert not (tmp_path / "rep" / "pulls.png").exists() and not (tmp_path / "rep" / "differences.png").exists()


def test_bad_paths_name_the_file(run, tmp_path):
    d = run["dir"]
    g, h, c = str(d / "g.yaml"), str(d / "h.parquet"), str(d / "c.json")
    out = str(tmp_path / "rep")
    for args, name in (((str(tmp_path / "nog.yaml"), h, c), "nog.yaml"), ((g, str(tmp_path / "noh.parquet"), c),
                       "noh.parquet"), ((g, h, str(tmp_path / "noc.json")), "noc.json")):
        with pytest.raises(InputError, match=re.escape(name)):
            R.make_report(*args, out_dir=out)
    with pytest.raises(InputError, match="not.json: file not found"):
        R.make_report(g, h, c, truth_path=str(tmp_path / "not.json"), out_dir=out)
    # malformed optional inputs beside the constants are errors naming them
    shutil.copy(c, tmp_path / "c2.json")
    (tmp_path / "c2.json.history.json").write_text("{bad json")
    with pytest.raises(InputError, match=r"c2\.json\.history\.json: malformed JSON"):
        R.make_report(g, h, str(tmp_path / "c2.json"), out_dir=out)
    shutil.copy(c, tmp_path / "c3.json")
    pq.write_table(pa.table({"chi": [1.0]}), tmp_path / "c3.json.vertices.parquet")
    with pytest.raises(InputError, match=r"c3\.json\.vertices\.parquet: missing column\(s\) chi2, ndf"):
        R.make_report(g, h, str(tmp_path / "c3.json"), out_dir=out)
    # constants of alignables the geometry does not have
    write_constants(tmp_path / "c4.json", {"nosuch": {"delta": {"Tx": 0.1}}})
    with pytest.raises(InputError, match=r"c4\.json: alignable\(s\) nosuch"):
        R.make_report(g, h, str(tmp_path / "c4.json"), out_dir=out)


def test_command_line(run, tmp_path, capsys):
    d = run["dir"]
    p = argparse.ArgumentParser()
    R.add_arguments(p)
    a = p.parse_args(["--geometry", str(d / "g.yaml"), "--hits", str(d / "h.parquet"), "--constants",
                      str(d / "c.json"), "--out", str(tmp_path / "cli"), "--max-tracks", "200", "--threads", "2"])
    assert a.truth is None and a.config is None
    assert R.run(a) == 0
    line = capsys.readouterr().out
    assert "chi2/ndf" in line and "index.html" in line and "200 of 1500 tracks" in line  # a sample, said so
    assert (tmp_path / "cli" / "index.html").exists()
    with pytest.raises(SystemExit):
        p.parse_args(["--geometry", "g"])


def test_hits_of_failed_tracks_are_left_out():
    from types import SimpleNamespace

    # tracks (event, track) with large, unordered numbers; hits in shuffled order
    ev = np.array([5, 5, 9, 1_000_000_007, 9])
    tr = np.array([70, 3, 3, 2**40, 12])
    ok = np.array([True, False, True, True, False])
    rng = np.random.default_rng(0)
    k = rng.integers(0, 5, 200)
    perm = rng.permutation(200)
    res = SimpleNamespace(tracks={"event": ev, "track": tr}, hits={"event": ev[k][perm], "track": tr[k][perm]}, ok=ok)
    np.testing.assert_array_equal(R._ok_hit_mask(res), ok[k][perm])


def test_side_by_side_with_labels_sample_and_collective_modes(run, tmp_path):
    """Two alignments on one page (issue 12, item 5): one headline row and one summary block
    each, the sample size said, the collective-mode table with one column per alignment."""
    d = run["dir"]
    geo, hits = run["geo"], run["hits"]
    res = align(geo, hits, dofs=["Tx", "Ty"], config=AlignConfig(fix=["mod00", "mod07"]))
    res.write(tmp_path / "txty.json")
    lines = []
    index = R.make_report(str(d / "g.yaml"), str(d / "h.parquet"), [str(d / "c.json"), str(tmp_path / "txty.json")],
                          str(d / "truth.json"), out_dir=str(tmp_path / "rep"), labels=["Tx Ty Rz", "Tx Ty"],
                          max_tracks=400, log=lines.append)
    text = open(index, encoding="utf-8").read()
    s = json.load(open(tmp_path / "rep" / "summary.json"))
    assert [a["label"] for a in s["alignments"]] == ["Tx Ty Rz", "Tx Ty"]
    assert s["tracks"] == 400 and s["tracks_total"] == 1500 and s["sample"] is True
    assert "400 of 1500 (sample)" in text and "id='sample'" in text
    assert len(re.findall(r"<tr><td>Tx Ty(?: Rz)?</td><td>400 of 1500", text)) == 2
    assert [r["dof"] for r in s["alignments"][1]["dofs"]] == ["Tx", "Ty"]
    modes = re.findall(r"<tr class='mode' data-set='all' data-mode='(\w+)'>(.*?)</tr>", text)
    assert {m for m, _ in modes} >= {"Tx", "Ty", "Szx", "Szy"}
    assert all(row.count("<td>") == 5 for _, row in modes)   # set, mode, one cell per alignment, unit
    assert any("fitting 400 of 1500 tracks" in x for x in lines)
    with pytest.raises(InputError, match="one per file"):
        R.make_report(str(d / "g.yaml"), str(d / "h.parquet"), [str(d / "c.json")], out_dir=str(tmp_path / "r2"),
                      labels=["a", "b"])


def test_report_compares_in_the_gauge(tmp_path):
    """A truth with a global translation: the report's pulls are those of the gauge-fixed
    truth (the raw truth would give pulls of tens), as kfalign compare computes them."""
    from kfalign import compare as C

    geo = S.telescope(n_planes=8)
    names = [a.name for a in geo.alignables]
    truth = moves.add_deltas(moves.random_misalignment(geo, {"Tx": 0.02, "Ty": 0.02}, seed=1),
                             moves.rigid_set_motion(geo, names, T=[0.05, -0.04, 0.0]))
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 1500, seed=2)
    cfg = AlignConfig(lagrange=[{"alignables": "all", "modes": ["Tx", "Ty", "Szx", "Szy"]}])
    res = align(geo, hits, dofs=["Tx", "Ty"], config=cfg)
    res.write(tmp_path / "c.json")
    write_constants(tmp_path / "t.json", {n: {"delta": list(v)} for n, v in truth.items()})
    R.make_report(geo, hits, tmp_path / "c.json", tmp_path / "t.json", out_dir=tmp_path / "rep")
    s = json.load(open(tmp_path / "rep" / "summary.json"))
    want = C.compare(str(tmp_path / "c.json"), str(tmp_path / "t.json"))
    assert s["chi2_diff"]["chi2"] == pytest.approx(want["chi2"], rel=1e-12)
    assert [r["pull_rms"] for r in s["dofs"]] == pytest.approx([r["pull_rms"] for r in want["dofs"]], rel=1e-12)
    assert all(r["pull_rms"] < 3 for r in s["dofs"])
    raw = R.summary_rows(json.load(open(tmp_path / "c.json")),
                         {"alignables": {n: {"delta": dict(zip(DOFS, v))} for n, v in truth.items()}})
    assert max(r["pull_rms"] for r in raw) > 10


def test_weak_mode_lines_without_empty_overlaps():
    old = "mode 3: w=0.1: +0.5 a.Tx; no named global mode matches well (best overlaps: Tx (0.00), Ty (0.00), Rz (0.00))"
    assert R.clean_weak_mode(old) == "mode 3: w=0.1: +0.5 a.Tx; no named global mode overlaps it"
    mixed = "mode 1: w=2: x; no named global mode matches well (best overlaps: Szx (0.62), Tx (0.03))"
    assert R.clean_weak_mode(mixed) == "mode 1: w=2: x; no named global mode matches well (best overlaps: Szx (0.62))"
    assert R.clean_weak_mode("mode 0: w=1: x; matches Tx (0.99)") == "mode 0: w=1: x; matches Tx (0.99)"
