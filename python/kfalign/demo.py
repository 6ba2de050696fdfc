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
from . import simulate as S
from .align import AlignConfig, VertexOptions, align
from .geometry import DOFS
from .io import write_constants, write_geometry, write_hits

DOF_KINDS = ("Tx", "Ty", "Rz")
MODES = ["Tx", "Ty", "Rz", "Szx", "Szy"]


def constrained_truth(geo, truth, params):
    """The truth without its part along the global modes that the Lagrange constraints fix
    (no track sees them): what the alignment can recover."""
    names = [a.name for a in geo.alignables]
    t = np.array([truth[n][DOFS.index(d)] for n, d in params])
    nm, G = moves.mode_constraints(geo, names, params, MODES)
    mv = moves.mode_vectors(geo, names, params)
    V = np.column_stack([mv[n] for n in nm])
    return t - V @ np.linalg.solve(G @ V, G @ t), len(nm)


def table(geo, res, truth):
    """Per dof kind: rms(estimate - truth), median error, pull rms, with the constrained truth."""
    params = res.parameters
    t, n_modes = constrained_truth(geo, truth, params)
    e = np.array([res.deltas[n][DOFS.index(d)] for n, d in params])
    err = res.errors
    rows = {}
    for kind in DOF_KINDS:
        sel = np.array([d == kind for _, d in params])
        d = e[sel] - t[sel]
        rows[kind] = (np.sqrt(np.mean(d**2)), np.median(err[sel]), np.sqrt(np.mean((d / err[sel]) ** 2)))
    dd = e - t
    chi2 = float(dd @ np.linalg.pinv(res.covariance, rcond=1e-10, hermitian=True) @ dd) / (len(e) - n_modes)
    return rows, chi2


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--tracks", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="demo-out")
    ap.add_argument("--threads", type=int, default=None)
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
        cfg = AlignConfig(lagrange=lag, vertex=vo)
        out = os.path.join(a.out, "constants.json" if vo is None else "constants-vertex.json")
        res = align(geo, hits, dofs=list(DOF_KINDS), config=cfg, threads=a.threads, out=out,
                    log=lambda s: print("  " + s))
        results[label] = (res, time.perf_counter() - t1)
    print()
    print(f"{'alignment':18s} {'dof':4s} {'rms(est-truth)':>15s} {'median error':>13s} {'pull rms':>9s} "
          f"{'chi2/ndf':>9s} {'iter':>5s} {'time':>7s}")
    for label, (res, dt) in results.items():
        rows, chi2 = table(geo, res, truth)
        for i, (kind, (rms, med, pr)) in enumerate(rows.items()):
            unit, scale = ("um", 1e3) if kind.startswith("T") else ("urad", 1e6)
            tail = f"{chi2:9.2f} {len(res.history):5d} {dt:6.1f}s" if i == 0 else ""
            print(f"{label if i == 0 else '':18s} {kind:4s} {scale * rms:10.2f} {unit:4s} {scale * med:8.2f} {unit:4s} "
                  f"{pr:9.2f} {tail}")
    from .report import make_report

    # the report compares with the truth the constraints allow to measure
    res = results["tracks + vertices"][0]
    tc, _ = constrained_truth(geo, truth, res.parameters)
    tdict = {n: {"delta": {d: 0.0 for d in DOFS}} for n in truth}
    for (n, d), v in zip(res.parameters, tc):
        tdict[n]["delta"][d] = float(v)
    write_constants(os.path.join(a.out, "truth-constrained.json"), tdict)
    page = make_report(os.path.join(a.out, "geometry.yaml"), os.path.join(a.out, "hits.parquet"),
                       os.path.join(a.out, "constants-vertex.json"),
                       truth_path=os.path.join(a.out, "truth-constrained.json"),
                       out_dir=os.path.join(a.out, "report"), max_tracks=50_000, threads=a.threads)
    print(f"\nreport: {page}   (total {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
