"""Large systems: a synthetic tracker of pixel modules (default 20 layers of 40 x 25 tiles,
Tx and Ty free: about 34 000 parameters, the first and last layers and the modules with
fewer than 10 hits fixed), 100 000 tracks. Prints each step of one alignment iteration with
its wall time, CPU time and the peak resident memory sampled during it: simulate,
accumulate (sparse, per alignable pair blocks), assemble (the scaled bordered matrix),
order (fill-reducing ordering + symbolic analysis), factor (sparse LDL^T), solve, errors
(selected inversion of the factor: every error).

    python benchmarks/bench_large.py [--size 34k|100k] [--tracks N] [--layers L --nx X --ny Y]
        [--method ldlt|minres|direct|all] [--errors all|none] [--ordering auto|amd|nested_dissection]
        [--e2e] [--no-solve]

--size 100k: 24 layers of 50 x 50 tiles (60 000 modules, about 10^5 parameters) and
300 000 tracks. --method all runs ldlt (with the chosen errors) then minres (no errors)
on the same M and compares the steps. --e2e also runs `kfalign align --iterations 1` as
a user does (geometry, hits and config written to a temporary folder), once with every
error (ldlt) and once by the iterative path without errors (minres), and reports its wall
time and peak memory (GNU time's maximum resident set size).
"""
import argparse
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from kfalign import moves
from kfalign import simulate as S
from kfalign.align import LocalBackend, spec_arrays, sparse_normal_matrix
from kfalign.fit import FitOptions
from kfalign.solve import resolved_ordering, solve_sparse


class RssTimeline:
    """Resident memory (MB) of this process sampled every 10 ms from /proc, with the times."""

    def __enter__(self):
        self.t, self.rss, self._stop = [], [], threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()
        return self

    def _run(self):
        page = os.sysconf("SC_PAGE_SIZE") / 2**20
        while True:
            with open("/proc/self/statm") as f:
                r = int(f.read().split()[1]) * page
            self.t.append(time.perf_counter())
            self.rss.append(r)
            if self._stop.wait(0.01):
                return

    def __exit__(self, *exc):
        self._stop.set()
        self._th.join()

    def peak(self, t0, t1):
        k = min(len(self.t), len(self.rss))  # the sampler may be between its two appends
        t, r = np.asarray(self.t[:k]), np.asarray(self.rss[:k])
        m = (t >= t0) & (t <= t1)
        # the sample before the window too: a short step may fall between samples
        i0 = max(int(np.searchsorted(t, t0)) - 1, 0)
        return float(max(r[m].max() if m.any() else 0.0, r[i0] if len(r) else 0.0))


def cpu_s():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def line(step, dt, cpu, peak, extra=""):
    cpu_txt = f"{cpu:7.1f}" if cpu is not None else "      -"
    print(f"  {step:22s} {dt:8.2f} s  CPU {cpu_txt} s  peak {peak / 1024:6.2f} GB  {extra}", flush=True)


def compare_orderings(tl, M, params):
    """The factor's size and flops (symbolic analysis only) with AMD (faer) and with nested
    dissection (METIS_NodeND, kfalign's vendored METIS), and each ordering's time."""
    from kfalign import _core

    ip, ind = M.indptr.astype(np.int64), M.indices.astype(np.int64)
    n = M.shape[0]
    out = {}
    for key, nd in (("amd", False), ("nested_dissection", True)):
        t0 = time.perf_counter()
        out[key] = _core.sparse_ldlt_factor_values(n, ip, ind, nd=nd) + (time.perf_counter() - t0,)
    for k, (v, fl, dt) in out.items():
        print(f"  ordering {LABEL[k]:26s}: factor {v / 1e6:7.1f}M values ({v * 8 / 2**30:5.2f} GB), "
              f"{fl / 1e12:5.2f} Tflop; ordering + symbolic {dt:.1f} s", flush=True)
    return out


LABEL = {"amd": "AMD (faer)", "nested_dissection": "nested dissection (METIS)"}


def run_solve(tl, M, b, params, method, errors, ordering="amd"):
    c0, t0 = cpu_s(), time.perf_counter()
    sol = solve_sparse(M, b, params, errors=errors, method=method, ordering=ordering)
    t1 = time.perf_counter()
    label = {"ldlt": "sparse LDL^T (supernodal, tree-parallel)", "minres": "MINRES, block-Jacobi", "direct": "sparse LU (SuperLU)"}[method]
    if method == "ldlt":
        label += f", ordering {LABEL[ordering]}"
    print(f"{label}, errors: {errors}: {t1 - t0:.2f} s (CPU {cpu_s() - c0:.1f} s), peak {tl.peak(t0, t1) / 1024:.2f} GB"
          + "".join(f"; {x}" for x in sol.notes), flush=True)
    for st in ("assemble", "order", "factor", "solve", "errors"):
        if st in sol.steps:
            a, z = sol.steps[st]
            line(st, z - a, None, tl.peak(a, z))
    return sol, t1 - t0


def e2e(geo, hits, fixed, method, errors, threads, ordering="amd"):
    """`kfalign align --iterations 1` in a fresh process: (wall s, peak RSS GB, its output)."""
    from kfalign.io import write_geometry, write_hits

    import yaml

    with tempfile.TemporaryDirectory() as d:
        gp, hp, cp, op = (os.path.join(d, x) for x in ("geometry.json", "hits.parquet", "config.yaml", "c.json"))
        write_geometry(geo, gp)
        write_hits(hits, hp)
        with open(cp, "w") as f:
            yaml.safe_dump({"dofs": ["Tx", "Ty"], "constraints": {"fix": sorted(fixed)},
                            "solver": {"sparse": True, "method": method, "errors": errors,
                                       "ordering": ordering}}, f)
        cmd = ["/usr/bin/time", "-f", "MAXRSS_KB %M", sys.executable, "-m", "kfalign", "align", "--geometry", gp,
               "--hits", hp, "--out", op, "--config", cp, "--iterations", "1", "--no-progress",
               "--threads", str(threads)]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            raise SystemExit(f"kfalign align failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
        rss = [int(x.split()[1]) for x in p.stderr.splitlines() if x.startswith("MAXRSS_KB")]
        info = [x for x in p.stdout.splitlines() if x.startswith(("iteration", "solver:"))]
        return wall, rss[-1] / 2**20, info


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", choices=["34k", "100k"], default="34k",
                    help="34k: 20 x 40 x 25 modules, 100k tracks; 100k: 24 x 50 x 50 modules, 300k tracks")
    ap.add_argument("--tracks", type=int, default=None, help="override the number of tracks")
    ap.add_argument("--layers", type=int, default=None)
    ap.add_argument("--nx", type=int, default=None)
    ap.add_argument("--ny", type=int, default=None)
    ap.add_argument("--errors", choices=["all", "none"], default="all", help="errors of the ldlt/direct solve")
    ap.add_argument("--no-solve", action="store_true", help="the accumulation only")
    ap.add_argument("--method", choices=["ldlt", "minres", "direct", "all"], default="all",
                    help="ldlt (sparse LDL^T), minres (iterative, no errors), direct (SuperLU), all: ldlt then minres")
    ap.add_argument("--ordering", choices=["auto", "amd", "nested_dissection"], default="auto",
                    help="the LDL^T's ordering: auto (the library's default: nested dissection from 50 000 "
                         "parameters on), AMD (faer) or nested dissection (METIS)")
    ap.add_argument("--max-factor-gb", type=float, default=10.0,
                    help="skip the LDL^T when the symbolic analysis predicts a larger factor (default 10)")
    ap.add_argument("--e2e", action="store_true", help="also `kfalign align --iterations 1` end to end, twice")
    a = ap.parse_args()
    size = {"34k": (20, 40, 25, 100_000), "100k": (24, 50, 50, 300_000)}[a.size]
    layers, nx, ny = a.layers or size[0], a.nx or size[1], a.ny or size[2]
    tracks = a.tracks or size[3]
    threads = os.cpu_count()
    tile, dz = (10.0, 10.0), 50.0
    ld = []
    with RssTimeline() as tl:
        c0, t0 = cpu_s(), time.perf_counter()
        geo = S.tiled_tracker(layers, nx, ny, tile, dz)
        rng = np.random.default_rng(1)
        zl = (layers - 1) * dz
        fixed = {m.name for m in geo.modules if m.position[2] in (0.0, zl)}
        truth = {m.name: np.r_[rng.normal(0, 0.02, 2), np.zeros(4)] for m in geo.modules if m.name not in fixed}
        hits, _ = S.simulate_tiled(geo, layers, nx, ny, tile, dz, tracks, seed=2, divergence=0.05, deltas=truth)
        t1 = time.perf_counter()
        print(f"synthetic tracker: {len(geo.modules)} modules ({layers} layers of {nx} x {ny}), {tracks} tracks, "
              f"{len(hits)} hits; {threads} threads")
        print(f"  {'step':22s} {'wall':>10s}  {'CPU':>11s}    {'peak RSS':>9s}")
        line("simulate", t1 - t0, cpu_s() - c0, tl.peak(t0, t1))
        counts = np.bincount(hits.module, minlength=len(geo.modules))
        fixed_all = fixed | {m.name for m in geo.modules if counts[m.id] < 10}
        params = [(al.name, d) for al in geo.alignables if al.name not in fixed_all for d in ("Tx", "Ty")]
        frames = moves.frames_of(geo, geo.alignables)
        spec = spec_arrays(geo, geo.alignables, frames, params)
        be = LocalBackend(geo, hits, FitOptions(), threads=threads)
        c0, t0 = cpu_s(), time.perf_counter()
        acc = be.accumulate(geo, spec, len(params), np.inf, False, sparse=True)
        M = sparse_normal_matrix(acc, len(params))
        t1 = time.perf_counter()
        n = len(params)
        line("accumulate", t1 - t0, cpu_s() - c0, tl.peak(t0, t1),
             f"{n} parameters, M: {M.nnz} non-zeros ({M.nnz / n:.0f} per row)")
        if a.no_solve:
            return
        print("fill-reducing orderings, symbolic analysis only:")
        orders = compare_orderings(tl, M, params)
        ordering = resolved_ordering(a.ordering, n)
        ld = [("ldlt", a.errors, ordering)]
        fv = orders[ordering][0]
        if fv * 8 / 2**30 > a.max_factor_gb:
            print(f"  LDL^T skipped: the factor alone would take {fv * 8 / 2**30:.1f} GB (> --max-factor-gb "
                  f"{a.max_factor_gb:g})")
            ld = []
        methods = {"all": ld + [("minres", "none", "amd")], "ldlt": ld,
                   "minres": [("minres", "none", "amd")], "direct": [("direct", a.errors, "amd")]}[a.method]
        t = np.array([truth[nm][0 if dof == "Tx" else 1] for nm, dof in params])
        sols = {}
        for meth, err, ordering in methods:
            sol, _ = run_solve(tl, M, acc["b"], params, meth, err, ordering)
            sols[meth] = sol
            d = sol.delta
            extra = ""
            if np.isfinite(sol.errors).all():
                extra = (f"; errors: median {1e3 * np.median(sol.errors):.2f} um, pull rms "
                         f"{np.sqrt(np.mean(((d - t) / sol.errors) ** 2)):.3f}")
            print(f"  rms(estimate - truth) {1e3 * np.sqrt(np.mean((d - t) ** 2)):.3f} um "
                  f"(misalignment rms 20 um){extra}", flush=True)
        if len(sols) == 2:
            (m1, s1), (m2, s2) = sols.items()
            print(f"max |delta_{m2} - delta_{m1}| / max |delta_{m1}| = "
                  f"{np.abs(s2.delta - s1.delta).max() / np.abs(s1.delta).max():.2e}")
    del acc, M, be, sols
    if a.e2e:
        print("kfalign align --iterations 1, end to end (a fresh process: reading the files included; the "
              "modules with fewer than 10 hits fixed in the config, so that the tracks are accumulated once):")
        runs = ([("ldlt", "all")] if ld else []) + [("minres", "none")]
        for meth, err in runs:
            wall, rss, info = e2e(geo, hits, fixed_all, meth, err, threads, ordering)
            print(f"  method {meth}, errors {err}: {wall:.1f} s, peak {rss:.2f} GB")
            for x in info:
                print(f"    {x}")


if __name__ == "__main__":
    main()
