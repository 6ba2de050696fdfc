"""Per-track cost of the track fit + global covariance, beside a plain-numpy reference.

Prints microseconds per track for the Rust fit (with and without all the
H C H^T blocks between measured sites) at 1 thread and all threads, and the
same computation with kfalign.kalman.smooth (numpy) on the same linear model,
as a ratio measured in the same run. Not a test: figures only.

    python benchmarks/bench_fit.py [--tracks N]
"""
from __future__ import annotations

import argparse
import os

import numpy as np

from _common import best_of, core_batch, core_fit
from kfalign import simulate as S
from kfalign.fit import FitOptions, build_detector, prepare
from kfalign.kalman import smooth




def numpy_reference(geo, prep, ntracks, niter):
    """kalman.smooth + residual_covariance on a linear model of each track's size
    (sites = hits + material crossings, the same rows), niter times per track."""
    d = geo.state_dim
    cases = []
    for t in range(ntracks):
        a, b = prep.offsets[t], prep.offsets[t + 1]
        planes = prep.plane[a:b]
        z = np.sort([geo.modules[p].position[2] for p in planes])
        n = len(z)
        k = 2 if geo.modules[planes[0]].dim == 2 else 1
        F = np.tile(np.eye(d), (n - 1, 1, 1))
        F[:, 0, 2] = F[:, 1, 3] = np.diff(z)
        G = F[:, :, 2:4]
        Q = np.einsum("nij,nkj->nik", G, G) * 1e-8
        H = np.zeros((n, k, d))
        H[:, 0, 0] = 1
        if k == 2:
            H[:, 1, 1] = 1
        V = np.tile(np.eye(k) * prep.sigma[a, 0] ** 2, (n, 1, 1))
        m = np.zeros((n, k))
        cases.append((F, Q, H, V, m, np.zeros(d), np.eye(d)))

    def run():
        for c in cases:
            for _ in range(niter):
                r = smooth(*c)
            r.residual_covariance()

    return best_of(run, reps=2) / ntracks


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tracks", type=int, default=20000)
    ap.add_argument("--ref-tracks", type=int, default=200)
    a = ap.parse_args()
    nthreads = os.cpu_count() or 1
    setups = [
        ("12-plane pixel telescope", S.telescope(n_planes=12), dict()),
        ("20-plane pixel telescope", S.telescope(n_planes=20), dict()),
        ("VELO-like R/phi", S.velo(), dict(kind="vertex")),
    ]
    print(f"track fit + global covariance, us per track (best of 5), {a.tracks} tracks, {nthreads} cores")
    hdr = f"{'detector':26s} {'sites':>5s} {'iter':>4s} {'fit 1T':>8s} {'+gcov 1T':>9s} {'+gcov {}T'.format(nthreads):>9s} {'numpy 1T':>9s} {'ratio':>7s}"
    print(hdr)
    print("-" * len(hdr))
    for name, geo, kw in setups:
        hits, _ = S.simulate_tracks(geo, a.tracks, seed=11, **kw)
        prep = prepare(geo, hits, FitOptions())
        det = build_detector(geo)
        nt = len(prep.event)
        args = core_batch((prep.plane, prep.m, prep.sigma, prep.offsets, prep.p, prep.q))
        out = core_fit(det, args, threads=1)
        niter = float(np.mean(out["niter"]))
        t_fit = best_of(lambda: core_fit(det, args, threads=1), 5) / nt
        t_gc1 = best_of(lambda: core_fit(det, args, threads=1, global_cov=True), 5) / nt
        t_gcn = best_of(lambda: core_fit(det, args, threads=nthreads, global_cov=True), 5) / nt
        t_ref = numpy_reference(geo, prep, min(a.ref_tracks, nt), max(1, int(round(niter))))
        sites = float(np.mean(np.diff(prep.offsets)))
        print(f"{name:26s} {sites:5.1f} {niter:4.2f} {1e6 * t_fit:8.2f} {1e6 * t_gc1:9.2f} {1e6 * t_gcn:9.2f} "
              f"{1e6 * t_ref:9.1f} {t_ref / t_gc1:6.0f}x")
    print("numpy: kfalign.kalman.smooth + residual_covariance on the same-size linear model, x iterations")


if __name__ == "__main__":
    main()
