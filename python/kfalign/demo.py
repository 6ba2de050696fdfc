"""The paper's application end to end (`make demo`, `python -m kfalign.demo`):
an LHCb-VELO-like detector (R and phi sensors, two halves) is misaligned,
simulated, and aligned back without and with the vertex constraint; a table of
(estimate - truth) per dof kind is printed and an HTML report written."""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from . import moves, scenarios
from .compare import compare
from . import simulate as S
from .align import AlignConfig, VertexOptions, align
from .geometry import DOFS
from .io import write_constants, write_geometry, write_hits

DOF_KINDS = ("Tx", "Ty", "Rz")
MODES = ["Tx", "Ty", "Rz", "Szx", "Szy"]


def table(res_path, truth_path):
    """Per dof kind: rms(estimate - truth), median error, pull rms, and the full-covariance
    chi2/ndf, with the truth in the alignment's gauge (kfalign.compare, from the gauge the
    constants file records)."""
    r = compare(res_path, truth_path)
    rows = {d["dof"]: (d["rms_diff"], d["median_error"], d["pull_rms"]) for d in r["dofs"]}
    return rows, r["chi2_ndf"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--tracks", type=int, default=200_000, help="tracks simulated (default 200000)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the misalignment and the simulation (default 1)")
    ap.add_argument("--out", default="demo-out", help="output folder (default demo-out)")
    ap.add_argument("--threads", type=int, default=None, help="worker threads (default all cores)")
    ap.add_argument("--report-tracks", type=int, default=50_000,
                    help="tracks fitted for the report's plots (a sample; default 50000)")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    t0 = time.perf_counter()
    geo = scenarios.with_alignables(S.velo(), "modules")
    spec = {"random": {"Tx": 0.010, "Ty": 0.010, "Rz": 0.0002},
            "halves": {"alignables": "R*", "T": [0.030, -0.020, 0.0]}}
    truth = scenarios.misalign(geo, spec, seed=a.seed)
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), a.tracks, seed=a.seed + 1, kind="vertex")
    write_geometry(geo, os.path.join(a.out, "geometry.yaml"))
    write_hits(hits, os.path.join(a.out, "hits.parquet"))
    write_constants(os.path.join(a.out, "truth.json"), {n: {"delta": dict(zip(DOFS, map(float, v)))} for n, v in truth.items()})
    print(f"VELO-like detector: {len(geo.modules)} sensors in {len(geo.alignables)} modules; misaligned "
          f"(modules: 10 um Tx/Ty, 0.2 mrad Rz; right half +30/-20 um); {len(np.unique(hits.event))} events, "
          f"{len(hits)} hits ({time.perf_counter() - t0:.1f} s)")
    lag = [{"alignables": "all", "modes": MODES}]
    results = {}
    for label, vo in (("tracks", None), ("tracks + vertices", VertexOptions())):
        t1 = time.perf_counter()
        cfg = AlignConfig(lagrange=lag, vertex=vo, tracks_from="beam_line")  # tracks from the beam line, some backward
        out = os.path.join(a.out, "constants.json" if vo is None else "constants-vertex.json")
        res = align(geo, hits, dofs=list(DOF_KINDS), config=cfg, threads=a.threads, out=out,
                    log=lambda s: print("  " + s))
        results[label] = (res, time.perf_counter() - t1, out)
    print()
    print(f"{'alignment':18s} {'dof':4s} {'rms(est-truth)':>15s} {'median error':>13s} {'pull rms':>9s} "
          f"{'chi2/ndf':>9s} {'iter':>5s} {'time':>7s}")
    for label, (res, dt, out) in results.items():
        rows, chi2 = table(out, os.path.join(a.out, "truth.json"))
        for i, (kind, (rms, med, pr)) in enumerate(rows.items()):
            unit, scale = ("um", 1e3) if kind.startswith("T") else ("urad", 1e6)
            tail = f"{chi2:9.2f} {len(res.history):5d} {dt:6.1f}s" if i == 0 else ""
            print(f"{label if i == 0 else '':18s} {kind:4s} {scale * rms:10.2f} {unit:4s} {scale * med:8.2f} {unit:4s} "
                  f"{pr:9.2f} {tail}")
    from .report import make_report

    # both alignments side by side; the report compares each with the truth in its own gauge
    page = make_report(os.path.join(a.out, "geometry.yaml"), os.path.join(a.out, "hits.parquet"),
                       [out for _, _, out in results.values()], truth_path=os.path.join(a.out, "truth.json"),
                       labels=list(results), out_dir=os.path.join(a.out, "report"),
                       max_tracks=min(a.report_tracks, a.tracks), threads=a.threads)
    print(f"\nreport: {page}   (total {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
