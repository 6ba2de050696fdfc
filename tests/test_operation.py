"""Alignment as an operation: `kfalign simulate --runs`, `kfalign align --db`, `kfalign db
history/diff`, `kfalign report --db`, and a reduced kfalign.demo_operation whose updates must
be deployed exactly at the runs where the constructed drift exceeds the limit."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import yaml

from kfalign import conditions as C
from kfalign import demo_operation, runs
from kfalign.cli import main
from kfalign.errors import InputError
from kfalign.geometry import DOFS
from kfalign.io import read_constants


def test_runs_scenario_truths(tmp_path):
    from kfalign import scenarios, simulate

    geo = scenarios.with_alignables(simulate.velo(n_stations=4), "halves")
    assert [a.name for a in geo.alignables] == ["Left", "Right"]
    spec, _ = runs.load_runs_spec(yaml.safe_dump({
        "runs": [3, 10],
        "base": {"halves": {"alignables": "Left", "T": [0.001, 0, 0]}},
        "steps": {5: {"halves": {"alignables": "Right", "T": [0, 0.004, 0]}},
                  8: {"halves": {"alignables": "Right", "T": [0, -0.001, 0]}}},
        "drift": [{"from": 6, "to": 7, "halves": {"alignables": "Right", "T": [0.002, 0, 0]}},
                  {"halves": {"alignables": "Left", "T": [0, 0, 0.0005]}}]}))
    t = runs.run_truths(geo, spec)
    assert sorted(t) == list(range(3, 11))
    for r in range(3, 11):
        right_x = 0.002 * max(0, min(r, 7) - 6 + 1)
        right_y = 0.004 * (r >= 5) - 0.001 * (r >= 8)
        np.testing.assert_allclose(t[r]["Right"][:3], [right_x, right_y, 0.0], atol=1e-15)
        np.testing.assert_allclose(t[r]["Left"][:3], [0.001, 0.0, 0.0005 * (r - 3)], atol=1e-15)
    for bad, msg in (({"runs": 3, "drift": {"from": 0, "halves": {"T": [0, 0, 0]}}}, "from/to"),
                     ({"runs": 3, "steps": {7: {}}}, "outside runs"),
                     ({"runs": 3, "wobble": {}}, "unknown key"),
                     ({"steps": {}}, "missing required key 'runs'")):
        with pytest.raises(InputError, match=msg):
            runs.load_runs_spec(yaml.safe_dump(bad))
    with pytest.raises(InputError, match="halves: module 0 .* is not named"):
        scenarios.with_alignables(simulate.telescope(n_planes=4), "halves")


def _align(tmp, r, db, tag="velo-halves", cfg="align.yaml", extra=()):
    d = runs.run_dir(str(tmp), r)
    return main(["align", "--geometry", str(tmp / "geometry.yaml"), "--hits", os.path.join(d, "hits.parquet"),
                 "--config", str(tmp / cfg), "--out", os.path.join(d, "constants.json"), "--db", str(db),
                 "--tag", tag, "--run", str(r), "--no-progress", *extra])


def test_reduced_demo_deploys_exactly_where_the_drift_exceeds_the_limit(tmp_path, capsys):
    """Six runs: the right half stable, then moving 4 um per run in x (runs 3-5), then a 10 um
    step in y (run 6); limit 6 um on Tx, Ty (the demo's rule with its limit): the truth says
    deploy at runs 1, 4, 6 (the margins are several errors of the difference)."""
    limit = 0.006
    scen = tmp_path / "scenario.yaml"
    scen.write_text(yaml.safe_dump({
        "runs": 6,
        "drift": {"from": 3, "to": 5, "halves": {"alignables": "Right", "T": [0.004, 0, 0]}},
        "steps": {6: {"halves": {"alignables": "Right", "T": [0, 0.010, 0]}}}}))
    out = tmp_path / "ops"
    rc = demo_operation.main(["--out", str(out), "--tracks", "3000", "--scenario", str(scen), "--limit", "6"])
    text = capsys.readouterr().out
    truths = runs.read_truths(out / "runs.json")
    # the expectation from the constructed truth, computed here independently
    expected, ref = [], None
    for r in sorted(truths):
        t = truths[r]["Right"]
        if ref is None or np.any(np.abs(t[:2] - ref[:2]) > limit):
            expected.append(r)
            ref = t
    assert expected == [1, 4, 6]
    store = C.open_store(out / "conditions.sqlite", create=False)
    entries = store.entries("velo-halves")
    assert [e.run for e in entries] == [1, 2, 3, 4, 5, 6]  # every run stored, deployed or not
    assert [e.run for e in entries if e.deployed] == expected
    assert [(a, b) for a, b, _ in store.iovs("velo-halves")] == [(1, 3), (4, 5), (6, None)]
    assert rc == 0 and "deployed updates at runs 1, 4, 6" in text and "(the same)" in text
    for e in entries:
        dec = e.decision
        assert dec["deploy"] == e.deployed
        if e.run > 1:  # the figures: changes from the constants in use, with their errors
            in_use = max(x for x in expected if x < e.run)
            assert dec["compared_with"]["payload"] == [x.id for x in entries if x.run == in_use][0]
            named = {x["parameter"]: x for x in dec["named"]}
            ch = named["Right.Tx"]["change"]
            est = e.constants["alignables"]["Right"]["delta"]["Tx"]
            was = [x for x in entries if x.run == in_use][0].constants["alignables"]["Right"]["delta"]["Tx"]
            assert ch == pytest.approx(est - was, abs=1e-12)
        # provenance: the inputs and their digests, chi2/ndf, tracks
        roles = [i["role"] for i in e.provenance["inputs"]]
        assert roles[:2] == ["geometry", "hits"] and "config" in roles
        assert e.provenance["tracks"] > 2000 and e.provenance["chi2"] > 0 and e.provenance["ndf"] > 0
        # estimates near the truth (a few errors)
        t = truths[e.run]["Right"]
        c = e.constants["alignables"]["Right"]
        for k, d in enumerate(("Tx", "Ty")):
            assert abs(c["delta"][d] - t[k]) < 5 * c["error"][d]
    # the constants files carry the geometry digest, equal to the tag's
    c = read_constants(runs.run_dir(str(out), 3) + "/constants.json")
    assert c["geometry"]["digest"] == store.tag_geometry("velo-halves")["digest"]
    assert os.path.getsize(out / "history.png") > 10000
    page = (out / "report" / "index.html").read_text()
    assert page.count("<tr><td>[") == 3 and "conditions_history.png" in page
    store.close()


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ops")
    scen = {"runs": 2, "steps": {2: {"halves": {"alignables": "Right", "T": [0.01, 0, 0]}}}}
    assert main(["simulate", "--detector", "velo", "--alignables", "halves", "--runs", yaml.safe_dump(scen),
                 "--tracks", "1500", "--out", str(tmp)]) == 0
    (tmp / "align.yaml").write_text(yaml.safe_dump(demo_operation.config()))
    return tmp


def test_align_db_cli(two_runs, tmp_path, capsys):
    tmp = two_runs
    db = tmp_path / "c.sqlite"
    assert _align(tmp, 1, db) == 0
    out = capsys.readouterr().out
    assert "no constants in use for run 1" in out and "update decision: DEPLOY (no constants in use" in out
    assert _align(tmp, 2, db) == 0
    out = capsys.readouterr().out
    assert "starting from payload 1 (IOV [1, open))" in out
    assert "DEPLOY (Right.Tx: |change|" in out
    # aligning a run that lies inside the history is refused before any fit
    assert _align(tmp, 1, db) == 2
    assert "already has an IOV starting at run 1" in capsys.readouterr().err
    assert main(["db", "diff", "--db", str(db), "--tag", "velo-halves", "--runs", "1", "2"]) == 0
    out = capsys.readouterr().out
    row = [ln for ln in out.splitlines() if ln.startswith("Right") and " Tx " in ln][0].split()
    assert float(row[4]) == pytest.approx(10.0, abs=2.0) and float(row[6]) > 10  # um, and in errors
    assert main(["db", "history", "--db", str(db), "--tag", "velo-halves", "--alignables", "Right",
                 "--alignables", "R*", "--plot", str(tmp_path / "h.png")]) == 0
    out = capsys.readouterr().out
    assert out.count("# Right: 3 free parameter(s)") == 1 and "# R*: 3 free parameter(s)" in out
    assert os.path.exists(tmp_path / "h.png")
    assert main(["db", "history", "--db", str(db), "--tag", "velo-halves", "--alignables", "Nope"]) == 2
    assert "matches none of the tag's alignables" in capsys.readouterr().err
    # another geometry (other alignables) is refused before aligning
    (tmp_path / "mods.yaml").write_text(yaml.safe_dump({"alignables": [
        {"name": "Right", "modules": [2, 3], "frame": "global"}]}))
    assert main(["align", "--geometry", str(tmp / "geometry.yaml"), "--hits",
                 runs.run_dir(str(tmp), 2) + "/hits.parquet", "--config", str(tmp_path / "mods.yaml"),
                 "--out", str(tmp_path / "x.json"), "--db", str(db), "--tag", "velo-halves", "--run", "5",
                 "--no-progress"]) == 2
    assert "refused: tag 'velo-halves' holds constants of geometry" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "x.json")
    assert main(["align", "--geometry", str(tmp / "geometry.yaml"), "--hits",
                 runs.run_dir(str(tmp), 2) + "/hits.parquet", "--out", str(tmp_path / "y.json"),
                 "--tag", "velo-halves", "--run", "5"]) == 2
    assert "--tag and --run belong to --db" in capsys.readouterr().err


def test_report_with_db(two_runs, tmp_path, capsys):
    tmp = two_runs
    db = tmp_path / "c.sqlite"
    for r in (1, 2):
        assert _align(tmp, r, db) == 0
    d2 = runs.run_dir(str(tmp), 2)
    assert main(["report", "--geometry", str(tmp / "geometry.yaml"), "--hits", d2 + "/hits.parquet",
                 "--constants", d2 + "/constants.json", "--db", str(db), "--tag", "velo-halves",
                 "--out", str(tmp_path / "rep"), "--max-tracks", "300"]) == 0
    page = (tmp_path / "rep" / "index.html").read_text()
    assert "Conditions: tag <code>velo-halves</code>" in page and page.count("<tr><td>[") == 2
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert [x["run"] for x in s["conditions"]["deployed"]] == [1, 2]
    assert main(["report", "--db", str(db), "--out", str(tmp_path / "r2")]) == 2
    assert "--db and --tag go together" in capsys.readouterr().err
    assert main(["report", "--out", str(tmp_path / "r3")]) == 2
    assert "needs --geometry, --hits and --constants" in capsys.readouterr().err


def test_example_files_are_the_demos():
    """docs/conditions.md runs the demo by hand with these files: they must be the demo's own."""
    from kfalign.io import _load_document

    ex = os.path.join(os.path.dirname(__file__), "..", "examples")
    assert _load_document(os.path.join(ex, "drift-runs.yaml")) == demo_operation.SCENARIO
    assert _load_document(os.path.join(ex, "align-ops.yaml")) == demo_operation.config()
    assert C.UpdatePolicy.from_config(os.path.join(ex, "align-ops.yaml")).dofs[0]["limit"]["Tx"] == 0.003
