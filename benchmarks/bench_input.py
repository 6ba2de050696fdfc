"""Figures, not tests: the cost of reading and checking hostile or large inputs (issue 13).

Prints seconds for: reading a geometry of N modules (YAML), setting up an alignment over
it (alignables, frames, constraints, the fit's arrays), and preparing a hits table whose
every track names a module that is not in the geometry (the bad rows' messages).
Each should grow linearly with N. Run from the repository root:

    python benchmarks/bench_input.py [--quick]
"""
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "python"))

from kfalign import simulate as S  # noqa: E402
from kfalign.align import AlignConfig, setup_run  # noqa: E402
from kfalign.fit import FitOptions, prepare  # noqa: E402
from kfalign.io import Hits, read_geometry, write_geometry  # noqa: E402


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def main():
    quick = "--quick" in sys.argv
    sizes = (1000, 10000) if quick else (5000, 10000, 20000, 100000)
    with tempfile.TemporaryDirectory() as d:
        print(f"{'modules':>8s} {'read YAML s':>12s} {'read JSON s':>12s} {'setup_run s':>12s}")
        for n in sizes:
            geo = S.telescope(n_planes=n)
            times = []
            for ext in ("yaml", "json"):
                path = os.path.join(d, f"g{n}.{ext}")
                write_geometry(geo, path)
                t_read, g = timed(lambda: read_geometry(path))
                times.append(t_read)
                os.remove(path)
            t_setup, _ = timed(lambda: setup_run(g, AlignConfig()))
            print(f"{n:8d} {times[0]:12.2f} {times[1]:12.2f} {t_setup:12.2f}", flush=True)
    geo = S.telescope(n_planes=6)
    print(f"{'tracks':>8s} {'prepare s (every track has an unknown module)':>46s}")
    for nt in ((1000, 3000) if quick else (3000, 10000, 100000)):
        ev = np.repeat(np.arange(nt), 6)
        mod = np.tile(np.arange(6), nt).astype(np.int32)
        mod[::6] = 99  # not in the geometry
        h = Hits(event=ev, track=np.zeros_like(ev), module=mod, u=np.zeros(len(ev)), v=np.zeros(len(ev)))
        t, prep = timed(lambda: prepare(geo, h, FitOptions()))
        assert all(b is not None and "not in the geometry" in b for b in prep.bad)
        print(f"{nt:8d} {t:46.2f}", flush=True)


if __name__ == "__main__":
    main()
