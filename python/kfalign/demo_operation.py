"""Alignment as an operation (`make demo-ops`, `python -m kfalign.demo_operation --out ops-out`).

A VELO-like detector whose right half drifts against the left one over 20 runs
(`kfalign simulate --runs`): stable for runs 1-6, moving 2 um per run in x in
runs 7-12, stable again, and a 5 um step in y at run 16. Every run is aligned
with `kfalign align --db ops-out/conditions.sqlite --tag velo-halves --run R`
(the halves as alignables, the left one fixed, Tx, Ty, Rz of the right one
free), starting from the constants in use; the update decision deploys a new
IOV when the right half's Tx or Ty moved by more than 3 um from the constants
in use (or its Rz by more than 5 of its errors). Then `kfalign db history
--plot` and `kfalign report --db`. The table compares the deployed runs with
those where the true drift since the last deployment exceeds the limit.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import time

import numpy as np
import yaml

from .geometry import DOFS

LIMIT = 0.003  # mm: the deployment limit on the right half's Tx, Ty

SCENARIO = {
    "runs": 20,
    "drift": {"from": 7, "to": 12, "halves": {"alignables": "Right", "T": [0.002, 0.0, 0.0]}},
    "steps": {16: {"halves": {"alignables": "Right", "T": [0.0, 0.005, 0.0]}}},
}

def config(limit: float = LIMIT) -> dict:
    """The align config of every run, with its update rule (limit in mm on the right half's Tx, Ty)."""
    return {
        "dofs": ["Tx", "Ty", "Rz"],
        "constraints": {"fix": ["Left"]},
        "update": {
            "max_chi2_ndf": None,
            "dofs": [{"alignables": "Right", "dofs": ["Tx", "Ty"], "limit": float(limit)},
                     {"alignables": "Right", "dofs": ["Rz"], "sigma": 5}],
        },
    }


def expected_deployments(truths: dict, limit: float = LIMIT, dofs=("Tx", "Ty"), alignable="Right") -> list:
    """The runs where the TRUE position moved by more than `limit` (in any of `dofs`) from
    the truth at the last deployed run (the first run always deploys)."""
    out, ref = [], None
    for r in sorted(truths):
        t = np.asarray(truths[r][alignable])
        if ref is None or any(abs(t[DOFS.index(d)] - ref[DOFS.index(d)]) > limit for d in dofs):
            out.append(r)
            ref = t
    return out


def _kf(argv, log=None) -> str:
    """Run `kfalign ARGV` in this process; its output as text (raises on a non-zero exit)."""
    from .cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        rc = main([str(x) for x in argv])
    text = buf.getvalue()
    if log is not None:
        with open(log, "w") as f:
            f.write("$ kfalign " + " ".join(map(str, argv)) + "\n" + text)
    if rc != 0:
        raise SystemExit(f"kfalign {' '.join(map(str, argv))} failed ({rc}):\n{text}")
    return text


def main(argv=None) -> int:
    from . import runs
    from .conditions import _fmt_iov, open_store

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="ops-out")
    ap.add_argument("--tracks", type=int, default=5000, help="tracks per run (default 5000)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenario", default=None, help="a runs scenario file instead of the built-in drift")
    ap.add_argument("--db", default=None, help="store URL (default OUT/conditions.sqlite)")
    ap.add_argument("--limit", type=float, default=1e3 * LIMIT, help="deployment limit on Tx, Ty in um (default 3)")
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args(argv)
    limit = 1e-3 * a.limit
    t0 = time.perf_counter()
    os.makedirs(a.out, exist_ok=True)
    scen = a.scenario
    if scen is None:
        scen = os.path.join(a.out, "drift.yaml")
        with open(scen, "w") as f:
            yaml.safe_dump(SCENARIO, f, sort_keys=False)
    cfg = os.path.join(a.out, "align.yaml")
    with open(cfg, "w") as f:
        yaml.safe_dump(config(limit), f, sort_keys=False)
    db = a.db or os.path.join(a.out, "conditions.sqlite")
    if a.db is None and os.path.exists(db):
        os.remove(db)  # a fresh store for every demo run
    tag = "velo-halves"
    print(f"$ kfalign simulate --detector velo --alignables halves --runs {scen} --tracks {a.tracks} "
          f"--seed {a.seed} --out {a.out}")
    _kf(["simulate", "--detector", "velo", "--alignables", "halves", "--runs", scen, "--tracks", a.tracks,
         "--seed", a.seed, "--out", a.out], log=os.path.join(a.out, "simulate.log"))
    truths = runs.read_truths(os.path.join(a.out, "runs.json"))
    thr = [] if a.threads is None else ["--threads", a.threads]
    geo = os.path.join(a.out, "geometry.yaml")
    print(f"$ kfalign align --geometry {geo} --hits {a.out}/runNNNN/hits.parquet --config {cfg} "
          f"--out {a.out}/runNNNN/constants.json --db {db} --tag {tag} --run NNNN   (for every run)")
    for r in sorted(truths):
        d = runs.run_dir(a.out, r)
        _kf(["align", "--geometry", geo, "--hits", os.path.join(d, "hits.parquet"), "--config", cfg,
             "--out", os.path.join(d, "constants.json"), "--db", db, "--tag", tag, "--run", r, "--no-progress"]
            + thr, log=os.path.join(d, "align.log"))
    with open_store(db, create=False) as store:
        entries = {e.run: e for e in store.entries(tag)}
        iovs = store.iovs(tag)
    print()
    print(f"{'run':>3s} {'true Tx':>8s} {'true Ty':>8s} {'fitted Tx':>15s} {'fitted Ty':>15s} "
          f"{'change Tx':>9s} {'change Ty':>9s} {'chi2/ndf':>8s}  decision")
    print(f"{'':3s} {'(um)':>8s} {'(um)':>8s} {'(um)':>15s} {'(um)':>15s} {'(um)':>9s} {'(um)':>9s} {'(change)':>8s}")
    for r in sorted(truths):
        e = entries[r]
        t = truths[r]["Right"]
        c = e.constants["alignables"]["Right"]
        dec = e.decision
        ch = {x["parameter"]: x["change"] for x in dec.get("named", [])}
        iov = [x for x in iovs if x[2] == e.id]
        what = (f"DEPLOY -> IOV {_fmt_iov(*iov[0][:2])}" if e.deployed else "keep")
        if e.deployed and dec.get("compared_with") is None:
            what += " (first)"
        print(f"{r:3d} {1e3 * t[0]:8.2f} {1e3 * t[1]:8.2f} {1e3 * c['delta']['Tx']:7.2f} +-{1e3 * c['error']['Tx']:5.2f} "
              f"{1e3 * c['delta']['Ty']:7.2f} +-{1e3 * c['error']['Ty']:5.2f} {1e3 * ch.get('Right.Tx', 0.0):9.2f} "
              f"{1e3 * ch.get('Right.Ty', 0.0):9.2f} {dec['chi2_ndf']:8.1f}  {what}")
    deployed = [r for r in sorted(entries) if entries[r].deployed]
    expected = expected_deployments(truths, limit)
    print(f"\ndeployed updates at runs {', '.join(map(str, deployed))}; "
          f"runs where the true drift since the last update exceeds {a.limit:g} um: "
          f"{', '.join(map(str, expected))} ({'the same' if deployed == expected else 'DIFFERENT'})")
    plot = os.path.join(a.out, "history.png")
    rj = os.path.join(a.out, "runs.json")
    print(f"$ kfalign db history --db {db} --tag {tag} --alignables Right --plot {plot} --truth {rj}")
    _kf(["db", "history", "--db", db, "--tag", tag, "--alignables", "Right", "--plot", plot, "--truth", rj],
        log=os.path.join(a.out, "history.log"))
    rep = os.path.join(a.out, "report")
    print(f"$ kfalign report --db {db} --tag {tag} --out {rep}")
    _kf(["report", "--db", db, "--tag", tag, "--out", rep], log=os.path.join(a.out, "report.log"))
    print(f"\n{len(truths)} runs, {len(deployed)} deployed IOVs; plot {plot}, report {rep}/index.html "
          f"(total {time.perf_counter() - t0:.0f} s)")
    return 0 if deployed == expected else 1


if __name__ == "__main__":
    raise SystemExit(main())
