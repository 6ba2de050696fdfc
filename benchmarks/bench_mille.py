"""Cost of Millepede-II vertex records beside kfalign's own vertex accumulation.

A VELO-like detector (21 stations, module alignables, Tx Ty Rz), primary vertices of
10-20 tracks. Prints, per accepted vertex at 1 thread: the time of
``mille.vertex_record`` (the record from ``det.vertex_model``), of the whole
``write_mille`` pass, and of kfalign's accumulation of the same vertices, with the
ratio of record writing to accumulation (issue 13 asks for at most 2). Not a test:
figures only.

    python benchmarks/bench_mille.py [--tracks N]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from kfalign import mille, moves, scenarios
from kfalign import simulate as S
from kfalign.align import AlignConfig, LocalBackend, VertexOptions, spec_arrays


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=6000, help="tracks to simulate (default 6000)")
    args = ap.parse_args()
    geo = scenarios.with_alignables(S.velo(n_stations=21), "modules")
    hits, _ = S.simulate_tracks(geo, args.tracks, seed=6, kind="vertex", tracks_per_vertex=(10, 20))
    cfg = AlignConfig(gradient="fixed", dofs=["Tx", "Ty", "Rz"],
                      lagrange=[{"alignables": "all", "modes": ["Tx", "Ty", "Rz", "Szx", "Szy"]}],
                      vertex=VertexOptions(max_chi2_ndf=1e6))
    spent = {"t": 0.0, "n": 0, "local": []}
    original = mille.vertex_record

    def timed(vm, beamspot=None):
        t = time.perf_counter()
        rec = original(vm, beamspot=beamspot)
        spent["t"] += time.perf_counter() - t
        spent["n"] += 1
        spent["local"].append(rec.local.shape[1])
        return rec

    mille.vertex_record = timed
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        res = mille.write_mille(geo, hits, os.path.join(d, "v.bin"), config=cfg, threads=1)
        total = time.perf_counter() - t
    mille.vertex_record = original
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    spec = spec_arrays(geo, geo.alignables, frames, res.parameters)
    be = LocalBackend(geo, hits, cfg.fit, 1, vertex=cfg.vertex)
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        acc = be.accumulate(geo, spec, len(res.parameters), res.chi2_ndf_cut, False, gradient="fixed")
        best = min(best, time.perf_counter() - t)
    nv = int((acc["vertex_status"] == 0).sum())
    per_acc = 1e3 * best / nv
    per_rec = 1e3 * spent["t"] / spent["n"]
    print(f"{spent['n']} vertex records (median {np.median(spent['local']):.0f} local parameters), 1 thread")
    print(f"  vertex_record            {per_rec:8.2f} ms per vertex")
    print(f"  write_mille, whole pass  {1e3 * total / spent['n']:8.2f} ms per vertex (single-track records included)")
    print(f"  kfalign accumulation     {per_acc:8.2f} ms per vertex ({nv} vertices, best of 3)")
    print(f"  record / accumulation    {per_rec / per_acc:8.1f}")


if __name__ == "__main__":
    main()
