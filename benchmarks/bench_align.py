"""Per-track cost of fit + accumulation of the alignment normal equations.

Prints microseconds per track (VELO-like R/phi detector with module alignables
Tx, Ty, Rz and with all six dofs per sensor; 12-plane pixel telescope, six dofs
per plane) at 1 thread and all threads, the cost of the fit alone in the same
run (the ratio is what the accumulation adds), and the time of one iteration
for 1M VELO tracks extrapolated from a measurement on --tracks (>= 100k).

    python benchmarks/bench_align.py [--tracks 100000]
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from kfalign import moves
from _common import best_of, core_accumulate, core_batch, core_fit
from kfalign import simulate as S
from kfalign.align import AlignConfig, spec_arrays, align
from kfalign.fit import FitOptions, build_detector, prepare
from kfalign.scenarios import with_alignables


def velo_modules(geo):
    return with_alignables(geo, "modules")




def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tracks", type=int, default=100_000)
    a = ap.parse_args()
    nthreads = os.cpu_count() or 1
    velo = S.velo()
    setups = [
        ("VELO modules Tx,Ty,Rz", velo_modules(velo), ("Tx", "Ty", "Rz"), dict(kind="vertex")),
        ("VELO sensors 6 dofs", velo, ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz"), dict(kind="vertex")),
        ("12-plane telescope 6 dofs", S.telescope(n_planes=12), ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz"), dict()),
    ]
    print(f"fit + accumulation, us per track (best of 3), {nthreads} cores")
    hdr = f"{'setup':28s} {'tracks':>7s} {'params':>6s} {'fit 1T':>8s} {'fit+acc 1T':>11s} {'fit+acc {}T'.format(nthreads):>11s} {'acc/fit':>8s}"
    print(hdr)
    print("-" * len(hdr))
    grad_rows = []
    for name, geo, dofs, kw in setups:
        n = min(a.tracks, 30000)
        hits, _ = S.simulate_tracks(geo, n, seed=3, **kw)
        prep = prepare(geo, hits, FitOptions())
        det = build_detector(geo)
        frames = {al.name: moves.alignable_frame(geo, al) for al in geo.alignables}
        params = [(al.name, d) for al in geo.alignables for d in dofs]
        spec = spec_arrays(geo, geo.alignables, frames, params)
        args = core_batch((prep.plane, prep.m, prep.sigma, prep.offsets, prep.p, prep.q))
        nt = len(prep.event)
        t_fit = best_of(lambda: core_fit(det, args, threads=1)) / nt
        t1 = best_of(lambda: core_accumulate(det, args, spec, len(params), threads=1)) / nt
        tn = best_of(lambda: core_accumulate(det, args, spec, len(params), threads=nthreads)) / nt
        print(f"{name:28s} {nt:7d} {len(params):6d} {1e6 * t_fit:8.2f} {1e6 * t1:11.2f} {1e6 * tn:11.2f} {t1 / t_fit:8.2f}")
        grad_rows.append((name, det, args, spec, len(params), nt))

    # the gradient's treatment of the scattering (theory section 8), side by side at 1 thread:
    # rounds alternate between the modes, best of 5 rounds each
    print(f"\nfit + accumulation by gradient, us per track at 1 thread (best of 5 alternating rounds)")
    print(f"{'setup':28s} {'fixed':>8s} {'profile':>8s} {'marginal':>9s} {'marg/fixed':>11s}")
    for name, det, args, spec, npar, nt in grad_rows:
        best = {g: float("inf") for g in ("fixed", "profile", "marginal")}
        for _ in range(5):
            for g in best:
                t = time.perf_counter()
                core_accumulate(det, args, spec, npar, threads=1, gradient=g)
                best[g] = min(best[g], (time.perf_counter() - t) / nt)
        print(f"{name:28s} {1e6 * best['fixed']:8.2f} {1e6 * best['profile']:8.2f} {1e6 * best['marginal']:9.2f} "
              f"{best['marginal'] / best['fixed']:11.3f}")

    # vertices: the same tracks accumulated alone and in vertices of at most 15 tracks
    from kfalign.align import LocalBackend, VertexOptions

    geo = velo_modules(velo)
    hits, _ = S.simulate_tracks(geo, min(a.tracks, 30000), seed=7, kind="vertex", tracks_per_vertex=(15, 15))
    frames = {al.name: moves.alignable_frame(geo, al) for al in geo.alignables}
    params = [(al.name, d) for al in geo.alignables for d in ("Tx", "Ty", "Rz")]
    spec = spec_arrays(geo, geo.alignables, frames, params)
    single = LocalBackend(geo, hits, FitOptions(), threads=1)
    vtx = LocalBackend(geo, hits, FitOptions(), threads=1, vertex=VertexOptions(max_tracks=15))
    nt = len(single.prep.event)
    t_s = best_of(lambda: single.accumulate(geo, spec, len(params), np.inf, False)) / nt
    out = vtx.accumulate(geo, spec, len(params), np.inf, False)
    nv = int((out["vertex_status"] == 0).sum())
    t_v = best_of(lambda: vtx.accumulate(geo, spec, len(params), np.inf, False)) / nt
    print(f"\nvertex constraint, VELO modules Tx,Ty,Rz, 15-track vertices, 1 thread: fit + accumulation "
          f"{1e6 * t_s:.2f} us/track alone, {1e6 * t_v:.2f} us/track in vertices "
          f"(+{100 * (t_v / t_s - 1):.0f}%), {1e6 * (t_v - t_s) * nt / max(nv, 1):.1f} us per vertex ({nv} vertices)")

    # one full alignment iteration (fit + accumulate + solve), VELO modules, all threads
    geo = velo_modules(velo)
    hits, truth = S.simulate_tracks(geo, a.tracks, seed=5, kind="vertex")
    cfg = AlignConfig(lagrange=[{"alignables": "all", "modes": ["Tx", "Ty", "Rz", "Szx", "Szy"]}], max_iterations=1)
    t = time.perf_counter()
    res = align(geo, hits, dofs=["Tx", "Ty", "Rz"], config=cfg)
    dt = time.perf_counter() - t
    nt = res.history[-1]["tracks_used"]
    print(f"\none alignment iteration, VELO modules (Tx,Ty,Rz), {nt} tracks, {nthreads} threads: {dt:.2f} s "
          f"(incl. validation and solve) -> {dt / nt * 1e6:.1f} s for 1M tracks")


if __name__ == "__main__":
    main()
