"""Figures, not tests: the cost of reading and checking hostile or large inputs (issue 13).

Prints seconds for: reading a geometry of N modules (YAML and JSON: parse, validate against
the typed schema, build the objects), setting up an alignment over it (alignables, frames,
constraints, the fit's arrays), and preparing a hits table whose every track names a module
that is not in the geometry (the bad rows' messages). Each should grow linearly with N.
Run from the repository root:

    python benchmarks/bench_input.py [--quick] [--baseline PYTHONPATH]

``--baseline``: the same measurements with another kfalign (e.g. an older commit's
``python/`` directory with the extension copied in), run side by side on the same files,
each reading in a fresh process, alternating, so that a noisy machine affects both alike.
"""
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python")


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def worker(path):
    """In a fresh process: read one geometry file and set up an alignment over it."""
    from kfalign.align import AlignConfig, setup_run
    from kfalign.io import read_geometry

    t_read, g = timed(lambda: read_geometry(path))
    t_setup, _ = timed(lambda: setup_run(g, AlignConfig()))
    print(json.dumps({"read": t_read, "setup": t_setup, "modules": len(g.modules)}))


def measure(pythonpath, path):
    env = dict(os.environ, PYTHONPATH=pythonpath)
    out = subprocess.run([sys.executable, __file__, "--worker", path], env=env, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"worker failed ({pythonpath}): {out.stderr.strip().splitlines()[-1:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    if "--worker" in sys.argv:
        return worker(sys.argv[sys.argv.index("--worker") + 1])
    sys.path.insert(0, HERE)
    from kfalign import simulate as S
    from kfalign.fit import FitOptions, prepare
    from kfalign.io import Hits, write_geometry

    quick = "--quick" in sys.argv
    base = sys.argv[sys.argv.index("--baseline") + 1] if "--baseline" in sys.argv else None
    kinds = [("now", HERE)] + ([("base", os.path.abspath(base))] if base else [])
    sizes = (1000, 10000) if quick else (10000, 100000)
    with tempfile.TemporaryDirectory() as d:
        head = f"{'modules':>8s} {'format':>6s} " + " ".join(f"{k + ' read s':>12s} {k + ' setup s':>13s}" for k, _ in kinds)
        print(head, flush=True)
        for n in sizes:
            geo = S.telescope(n_planes=n)
            for ext in ("yaml", "json"):
                path = os.path.join(d, f"g{n}.{ext}")
                write_geometry(geo, path)
                res = {k: measure(pp, path) for k, pp in (kinds if n % 2 else kinds[::-1])}
                assert len({r["modules"] for r in res.values()}) == 1
                cells = " ".join(f"{res[k]['read']:12.2f} {res[k]['setup']:13.2f}" for k, _ in kinds)
                print(f"{n:8d} {ext:>6s} {cells}", flush=True)
                os.remove(path)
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
