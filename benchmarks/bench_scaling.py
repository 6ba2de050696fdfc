"""Scaling of the fit + global covariance + accumulation: with the number of tracks
(1k to 1M: linear), with hits per track (the n^2 part of the global covariance),
with threads; peak memory. Figures only.

    python benchmarks/bench_scaling.py [--max-tracks 1000000]
"""
import argparse
import os
import resource

import numpy as np

from _common import best_of as best, core_batch, core_fit
from kfalign import moves
from kfalign import simulate as S
from kfalign.align import LocalBackend, spec_arrays
from kfalign.fit import FitOptions, build_detector, prepare




def rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--max-tracks", type=int, default=1_000_000)
    a = ap.parse_args()
    nthreads = os.cpu_count() or 1

    print("1. tracks (12-plane telescope, fit + accumulation of 72 parameters, all threads)")
    geo = S.telescope(n_planes=12)
    frames = {al.name: moves.alignable_frame(geo, al) for al in geo.alignables}
    params = [(al.name, d) for al in geo.alignables for d in ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz")]
    spec = spec_arrays(geo, geo.alignables, frames, params)
    print(f"{'tracks':>9s} {'seconds':>9s} {'us/track':>9s} {'peak RSS MB':>12s}")
    n = 1000
    while n <= a.max_tracks:
        hits, _ = S.simulate_tracks(geo, n, seed=1)
        be = LocalBackend(geo, hits, FitOptions(), threads=nthreads)
        t = best(lambda: be.accumulate(geo, spec, len(params), np.inf, False), reps=2 if n >= 100_000 else 3)
        print(f"{n:9d} {t:9.3f} {1e6 * t / n:9.2f} {rss_mb():12.0f}")
        del hits, be
        n *= 10

    print("\n2. hits per track (pixel telescopes, 1 thread, 10k tracks): fit, fit + all H C H^T blocks")
    print(f"{'planes':>7s} {'fit us':>8s} {'+gcov us':>9s} {'gcov us':>8s} {'gcov/n^2 ns':>12s} {'fit/n ns':>9s}")
    for npl in (6, 12, 24, 48):
        g = S.telescope(n_planes=npl, spacing=240.0 / npl)
        hits, _ = S.simulate_tracks(g, 10000, seed=2)
        p = prepare(g, hits, FitOptions())
        det = build_detector(g)
        args = core_batch((p.plane, p.m, p.sigma, p.offsets, p.p, p.q))
        nt = len(p.event)
        t_fit = best(lambda: core_fit(det, args, threads=1)) / nt
        t_gc = best(lambda: core_fit(det, args, threads=1, global_cov=True)) / nt
        nr = 2 * npl
        print(f"{npl:7d} {1e6 * t_fit:8.2f} {1e6 * t_gc:9.2f} {1e6 * (t_gc - t_fit):8.2f} "
              f"{1e9 * (t_gc - t_fit) / nr**2:12.2f} {1e9 * t_fit / npl:9.1f}")

    print("\n3. threads (VELO-like, 30k tracks, fit + accumulation, modules Tx, Ty, Rz)")
    from kfalign.scenarios import with_alignables

    vg = with_alignables(S.velo(), "modules")
    hits, _ = S.simulate_tracks(vg, 30000, seed=3, kind="vertex")
    frames = {al.name: moves.alignable_frame(vg, al) for al in vg.alignables}
    params = [(al.name, d) for al in vg.alignables for d in ("Tx", "Ty", "Rz")]
    spec = spec_arrays(vg, vg.alignables, frames, params)
    base = None
    for th in sorted({1, 2, nthreads}):
        be = LocalBackend(vg, hits, FitOptions(), threads=th)
        nt = len(be.prep.event)
        t = best(lambda: be.accumulate(vg, spec, len(params), np.inf, False)) / nt
        base = base or t
        print(f"  {th} thread(s): {1e6 * t:.2f} us/track (speed-up {base / t:.2f})")


if __name__ == "__main__":
    main()
