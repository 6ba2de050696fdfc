"""The gradient's expectation at the truth, along the collective modes (theory section 8).

A study, not a test. Simulates chunks of tracks through the nominal detector (no
misalignment: the truth is alpha = 0), accumulates b and M there with each gradient,
and prints the Newton step from the truth, -M^-1 b (the summed b and M of all
chunks, the gauge fixed by the fixed alignables of ``ms_bias.setup``), as pulls along
each collective mode. For an unbiased gradient each pull is one draw of unit
variance, however many tracks; a bias grows like the square root of the tracks.
With no iterations and no misalignment it isolates the estimating equation's bias
from the convergence and the non-linearity that ms_bias.py also sees, and it reaches
10^6 tracks in a minute.

    python benchmarks/gradient_at_truth.py [--detector velo|velo-sensors|velo-left|velo-left-modules|telescope]
        [--chunks 20] [--tracks 40000] [--gradients fixed,profile,marginal] [--sim JSON]
        [--tracks-from upstream|beam_line] [--per-alignable] [--vertex]

--sim: extra keywords of simulate_tracks, e.g. '{"backward_fraction": 0.0}'.
--tracks-from: the marginal gradient's reference end (solver.tracks_from); default
beam_line on the VELOs, upstream on the telescope.
--per-alignable: b_alpha / sqrt(M_alpha,alpha) of every free Tz (where along z a bias
sits).
--vertex: the VELOs' tracks with the primary-vertex constraint (theory section 6).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

import ms_bias as MB
from kfalign import simulate as S
from kfalign.align import AlignConfig, LocalBackend, VertexOptions, setup_run, spec_arrays
from kfalign.fit import FitOptions
from kfalign.geometry import DOFS, Geometry


def detector(name: str):
    """(geometry, fixed alignables, simulation keywords)."""
    if name in ("velo", "telescope"):
        geo, fixed, sim, _ = MB.setup(name)
        return geo, fixed, sim
    left = name.startswith("velo-left")
    geo = S.velo(phi_overlap=np.pi / 2) if left else S.velo()
    if left:  # one half, sensors covering the full azimuth
        geo = Geometry(name="velo-left", modules=[m for m in geo.modules if m.name.startswith("L")], field=geo.field)
    elif name != "velo-sensors":
        raise SystemExit(f"unknown detector {name!r}")
    if name == "velo-left-modules":
        geo = MB.with_alignables(geo, "modules")
        names = [a.name for a in geo.alignables]
        return geo, names[:2] + names[-2:], dict(kind="vertex")
    names = [a.name for a in geo.alignables]
    return geo, names[:4] + names[-4:], dict(kind="vertex")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--detector", default="velo", choices=["velo", "velo-sensors", "velo-left", "velo-left-modules", "telescope"])
    ap.add_argument("--chunks", type=int, default=20)
    ap.add_argument("--tracks", type=int, default=40000, help="generated tracks per chunk")
    ap.add_argument("--gradients", default=",".join(MB.GRADIENTS))
    ap.add_argument("--sim", default="{}", help="extra simulate_tracks keywords (JSON)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--tracks-from", choices=["upstream", "beam_line"], default=None)
    ap.add_argument("--per-alignable", action="store_true")
    ap.add_argument("--vertex", action="store_true", help="with the primary-vertex constraint (VELOs)")
    a = ap.parse_args()
    grads = a.gradients.split(",")
    tracks_from = a.tracks_from or ("upstream" if a.detector == "telescope" else "beam_line")
    geo, fixed, sim = detector(a.detector)
    sim.update(json.loads(a.sim))
    alignables, geo_al, names, _, frames, _ = setup_run(geo, AlignConfig())
    meas = {m.id: m.measurement for m in geo.modules}
    fixed = set(fixed)
    # an R sensor alone does not see its Rz
    params = [(al.name, d) for al in alignables if al.name not in fixed for d in DOFS
              if not (d == "Rz" and all(meas[m] == "radial" for m in al.modules))]
    n = len(params)
    spec = spec_arrays(geo_al, alignables, frames, params)
    b = {g: np.zeros(n) for g in grads}
    m = np.zeros((n, n))
    t0 = time.time()
    generated = 0
    for c in range(a.chunks):
        hits, _ = S.simulate_tracks(geo, a.tracks, seed=100 + c, **sim)
        generated += a.tracks
        backend = LocalBackend(geo, hits, FitOptions(), threads=a.threads, vertex=VertexOptions() if a.vertex else None)
        for k, g in enumerate(grads):
            # track cut chi2/ndf 10: align's adaptive cut, max(10, 5 x median), at a median near 1
            acc = backend.accumulate(geo_al, spec, n, 10.0, False, gradient=g, tracks_from=tracks_from)
            b[g] += acc["b"]
            if k == 0:
                m += np.asarray(acc["M"]).reshape(n, n)
    cov = np.linalg.inv(m)
    free = [nm for nm in names if nm not in fixed]
    modes = MB.collective_modes(geo_al, free, params)
    print(f"{a.detector}: {generated} tracks generated in {a.chunks} chunks ({time.time() - t0:.0f} s), sim {sim}, "
          f"tracks_from {tracks_from}{', vertex constraint' if a.vertex else ''}")
    print("pull of the Newton step from the truth along each mode (unit variance when unbiased)")
    print(f"{'gradient':>9s} " + " ".join(f"{mo:>9s}" for mo in modes))
    for g in grads:
        step = -cov @ b[g]
        print(f"{g:>9s} " + " ".join(f"{v @ step / np.sqrt(v @ cov @ v):+9.2f}" for v in modes.values()))
    if a.per_alignable:
        zpos = {mod.id: mod.position[2] for mod in geo.modules}
        amap = {al.name: al for al in alignables}
        print("per free Tz: b / sqrt(M_aa) at the truth")
        for i, (nm, d) in enumerate(params):
            if d == "Tz":
                z = np.mean([zpos[k] for k in amap[nm].modules])
                print(f"  {nm:>8s} z {z:7.1f} " + " ".join(f"{g} {b[g][i] / np.sqrt(m[i, i]):+8.2f}" for g in grads))


if __name__ == "__main__":
    main()
