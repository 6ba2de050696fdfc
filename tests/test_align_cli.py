"""kfalign align from the shell: config file, constants, aligned geometry, errors."""
import json

import numpy as np

from kfalign import moves
from kfalign import simulate as S
from kfalign.cli import main
from kfalign.geometry import DOFS
from kfalign.io import read_constants, read_geometry, write_geometry, write_hits


def _setup(tmp_path, n=4000):
    geo = S.telescope(n_planes=8)
    truth = moves.random_misalignment(geo, {"Tx": 0.03, "Ty": 0.03, "Rz": 5e-4}, seed=1, exclude=("mod00", "mod07"))
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), n, seed=2)
    write_geometry(geo, tmp_path / "g.yaml")
    write_hits(hits, tmp_path / "h.parquet")
    return geo, truth


def test_align_cli_with_config(tmp_path, capsys):
    geo, truth = _setup(tmp_path)
    (tmp_path / "align.yaml").write_text(
        "dofs: [Tx, Ty, Rz]\nconstraints:\n  fix: [mod00, mod07]\nconvergence:\n  max_iterations: 5\n")
    out = tmp_path / "c.json"
    rc = main(["align", "--geometry", str(tmp_path / "g.yaml"), "--hits", str(tmp_path / "h.parquet"),
               "--out", str(out), "--config", str(tmp_path / "align.yaml"), "--aligned-geometry",
               str(tmp_path / "aligned.yaml"), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "iteration 1:" in text and "converged" in text
    c = read_constants(out)
    assert len(c["parameters"]) == 6 * 3
    assert c["covariance"].shape == (18, 18)
    for name in ("mod03", "mod05"):
        for i, d in enumerate(("Tx", "Ty", "Rz")):
            est, err = c["alignables"][name]["delta"][d], c["alignables"][name]["error"][d]
            assert abs(est - truth[name][DOFS.index(d)]) < 5 * err
        assert c["alignables"][name]["error"]["Tz"] == 0.0
    assert c["alignables"]["mod00"]["delta"]["Tx"] == 0.0
    hist = json.loads((tmp_path / "c.json.history.json").read_text())["history"]
    assert hist[0]["iteration"] == 1
    # the aligned geometry moves the modules by the constants
    al = read_geometry(tmp_path / "aligned.yaml")
    dx = al.module(3).position[0] - geo.module(3).position[0]
    assert abs(dx - c["alignables"]["mod03"]["delta"]["Tx"]) < 1e-12


def test_align_cli_reports_unconstrained_modes(tmp_path, capsys):
    _setup(tmp_path, n=500)
    rc = main(["align", "--geometry", str(tmp_path / "g.yaml"), "--hits", str(tmp_path / "h.parquet"),
               "--out", str(tmp_path / "c.json"), "--dofs", "Tx,Ty", "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unconstrained mode" in err and "Tx" in err and "fix" in err


def test_align_cli_bad_config(tmp_path, capsys):
    _setup(tmp_path, n=100)
    (tmp_path / "a.yaml").write_text("convergence:\n  max_iteration: 3\n")
    rc = main(["align", "--geometry", str(tmp_path / "g.yaml"), "--hits", str(tmp_path / "h.parquet"),
               "--out", str(tmp_path / "c.json"), "--config", str(tmp_path / "a.yaml"), "--no-progress"])
    assert rc == 2
    assert "a.yaml" in capsys.readouterr().err


def test_low_hit_alignables_are_fixed_and_reported():
    geo = S.telescope(n_planes=8)
    geo.constraints = {"fix": ["mod00", "mod07"]}
    hits, _ = S.simulate_tracks(geo, 300, seed=3)
    keep = ~((hits.module == 4) & (hits.event % 50 != 0))  # mod04 keeps 6 hits
    from kfalign.io import Hits
    h = Hits(**{c: getattr(hits, c)[keep] for c in ("event", "track", "module", "u", "v", "p")})
    from kfalign.align import align
    res = align(geo, h, dofs=["Tx", "Ty"])
    assert res.fixed_low_hits == ["mod04"]
    assert all(n != "mod04" for n, _ in res.parameters)
    assert np.all(res.deltas["mod04"] == 0)


def test_config_alignables_with_lagrange_constraints(tmp_path):
    """Alignables from the config (pairs of planes) define the sets of the Lagrange constraints."""
    from kfalign.align import AlignConfig, align
    from kfalign.geometry import Alignable
    geo = S.telescope(n_planes=8)
    hits, _ = S.simulate_tracks(geo, 2000, seed=5)
    pairs = [Alignable(name=f"pair{i}", modules=[2 * i, 2 * i + 1], frame="global") for i in range(4)]
    cfg = AlignConfig(alignables=pairs, lagrange=[{"alignables": "all", "modes": ["Tx", "Ty", "Szx", "Szy"]}])
    res = align(geo, hits, dofs=["Tx", "Ty"], config=cfg)
    assert [n for n, _ in res.parameters][::2] == ["pair0", "pair1", "pair2", "pair3"]
    assert res.converged
