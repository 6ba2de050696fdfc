"""Large systems: a synthetic tracker of 20 000 pixel modules (20 layers of 40 x 25
tiles), Tx and Ty free (about 34 000 parameters, the first and last layers and the
modules with fewer than 10 hits fixed): time and peak memory of the sparse (block)
accumulation and of the sparse solve.

    python benchmarks/bench_large.py [--tracks 100000] [--layers 20 --nx 40 --ny 25]
        [--no-solve] [--errors 200] [--method both|direct|ldlt]

--method both (default) solves the same M by sparse LDL^T (faer) and then by sparse
LU (SuperLU), reporting each one's time, the peak RSS sampled during it, and their
difference.
"""
import argparse
import os
import resource
import threading
import time

import numpy as np

from kfalign import moves
from kfalign import simulate as S
from kfalign.align import LocalBackend, _spec_arrays, sparse_normal_matrix
from kfalign.fit import FitOptions
from kfalign.solve import solve_sparse


def rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class PeakRss:
    """Peak resident memory (MB) while the block runs, sampled every 20 ms from /proc."""

    def __enter__(self):
        self.peak, self._stop = 0.0, threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        page = os.sysconf("SC_PAGE_SIZE") / 2**20
        while True:
            with open("/proc/self/statm") as f:
                self.peak = max(self.peak, int(f.read().split()[1]) * page)
            if self._stop.wait(0.02):
                return

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def cpu_s():
    """CPU seconds of this process (on a shared machine less disturbed than the wall time)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tracks", type=int, default=100_000)
    ap.add_argument("--layers", type=int, default=20)
    ap.add_argument("--nx", type=int, default=40)
    ap.add_argument("--ny", type=int, default=25)
    ap.add_argument("--errors", type=int, default=200, help="parameters whose error is computed (0: none)")
    ap.add_argument("--no-solve", action="store_true", help="the accumulation only")
    ap.add_argument("--method", choices=["both", "direct", "ldlt"], default="both",
                    help="sparse solver(s): ldlt (faer LDL^T), direct (SuperLU), both on the same M")
    a = ap.parse_args()
    tile, dz = (10.0, 10.0), 50.0
    t0 = time.perf_counter()
    geo = S.tiled_tracker(a.layers, a.nx, a.ny, tile, dz)
    rng = np.random.default_rng(1)
    zl = (a.layers - 1) * dz
    fixed = {m.name for m in geo.modules if m.position[2] in (0.0, zl)}
    truth = {m.name: np.r_[rng.normal(0, 0.02, 2), np.zeros(4)] for m in geo.modules if m.name not in fixed}
    hits, _ = S.simulate_tiled(geo, a.layers, a.nx, a.ny, tile, dz, a.tracks, seed=2, divergence=0.05, deltas=truth)
    t_sim = time.perf_counter() - t0
    # modules with too few hits are fixed, as the alignment driver does
    counts = np.bincount(hits.module, minlength=len(geo.modules))
    fixed |= {m.name for m in geo.modules if counts[m.id] < 10}
    params = [(al.name, d) for al in geo.alignables if al.name not in fixed for d in ("Tx", "Ty")]
    frames = {al.name: moves.alignable_frame(geo, al) for al in geo.alignables}
    spec = _spec_arrays(geo, geo.alignables, frames, params)
    threads = os.cpu_count()
    be = LocalBackend(geo, hits, FitOptions(), threads=threads)
    rss0 = rss_mb()
    cpu0 = cpu_s()
    t1 = time.perf_counter()
    acc = be.accumulate(geo, spec, len(params), np.inf, False, sparse=True)
    t_acc = time.perf_counter() - t1
    cpu_acc = cpu_s() - cpu0
    rss1 = rss_mb()
    n = len(params)
    M = sparse_normal_matrix(acc, n)
    print(f"synthetic tracker: {len(geo.modules)} modules, {n} free parameters, {acc['tracks']} tracks "
          f"({len(hits)} hits; simulated in {t_sim:.1f} s)")
    print(f"sparse accumulation ({threads} threads): {t_acc:.2f} s ({1e6 * t_acc / acc['tracks']:.1f} us/track; "
          f"CPU {1e6 * cpu_acc / acc['tracks']:.1f} us/track), "
          f"M non-zeros {M.nnz} ({M.nnz / n:.0f} per row, {100 * M.nnz / n**2:.3f}% dense), "
          f"peak RSS {rss0:.0f} -> {rss1:.0f} MB", flush=True)
    if a.no_solve:
        return
    methods = ["ldlt", "direct"] if a.method == "both" else [a.method]
    sols = {}
    for meth in methods:
        cpu0 = cpu_s()
        t2 = time.perf_counter()
        with PeakRss() as pk:
            sols[meth] = solve_sparse(M, acc["b"], params, errors="none", method=meth)
        t_solve = time.perf_counter() - t2
        label = {"ldlt": "sparse LDL^T (faer)", "direct": "sparse LU (SuperLU)"}[meth]
        print(f"{label} solve: {t_solve:.2f} s (CPU {cpu_s() - cpu0:.1f} s), peak RSS during it {pk.peak:.0f} MB"
              f" (process peak so far {rss_mb():.0f} MB)" + "".join(f"; {x}" for x in sols[meth].notes), flush=True)
    if len(sols) == 2:
        dl, dd = sols["ldlt"].delta, sols["direct"].delta
        print(f"max |delta_LDLT - delta_LU| / max |delta_LU| = {np.abs(dl - dd).max() / np.abs(dd).max():.2e}")
    sol = sols[methods[0]]
    d = sol.delta
    t = np.array([truth[nm][0 if dof == "Tx" else 1] for nm, dof in params])
    print(f"rms(estimate - truth) {1e3 * np.sqrt(np.mean((d - t) ** 2)):.3f} um (misalignment rms 20 um)")
    if a.errors <= 0:
        return
    sel = np.linspace(0, n - 1, a.errors).astype(int)
    t3 = time.perf_counter()
    E = np.zeros((n, len(sel)))
    E[sel, np.arange(len(sel))] = 1.0
    if methods[0] == "ldlt":   # M alone (no constraints here): one factorisation, the columns in one block
        from kfalign import _core

        Mc = M.tocsc()
        Mc.sum_duplicates()
        fac = _core.SparseLdlt(n, Mc.indptr.astype(np.int64), Mc.indices.astype(np.int64), Mc.data,
                               np.ones(n, np.int8), 1e-10 * Mc.diagonal().max(), 1e-8 * Mc.diagonal().max(),
                               threads=os.cpu_count())
        X, _ = fac.solve(E, refine=3 if fac.n_regularized else 0, tol=1e-14)   # as solve_sparse
    else:
        import scipy.sparse.linalg as spla

        X = spla.splu(M.tocsc()).solve(E)
    err = np.sqrt(X[sel, np.arange(len(sel))])
    t_err = time.perf_counter() - t3
    print(f"errors of {len(sel)} selected parameters: {t_err:.2f} s (median {1e3 * np.median(err):.2f} um); "
          f"pull rms of those {np.sqrt(np.mean(((d - t)[sel] / err) ** 2)):.2f}")


if __name__ == "__main__":
    main()
