"""The response of the alignment gradient to a displacement along a collective mode
(theory section 8.1): is M the Jacobian of the estimating equation on the weak modes?

A study, not a test. Simulates tracks through the nominal detector (the truth is
alpha = 0), accumulates b and M at the truth and at the geometry displaced by 3 errors
along a collective mode (the minimum-norm parameter vector), on the same tracks, and
prints for each gradient the fraction of the displacement that the Newton step from
the displaced geometry returns, v.(s_0 - s_d) / v.d with s = -M^-1 b: 1 where M is the
gradient's Jacobian along the mode, below 1 where M overstates the information.

    python benchmarks/newton_response.py [--detector telescope|velo] [--chunks 4] [--tracks 20000]
        [--modes Tz,Szz,Rx,Ry,Tx]
"""
from __future__ import annotations

import argparse

import numpy as np

import ms_bias as MB
from kfalign import moves
from kfalign import simulate as S
from kfalign.align import AlignConfig, LocalBackend, setup_run, spec_arrays
from kfalign.fit import FitOptions
from kfalign.geometry import DOFS


def system(geo_true, geo_base, fixed, sim, chunks, tracks, tracks_from, grads, threads):
    """(params, b per gradient, M per gradient, alignables, alignment geometry) at geo_base."""
    alignables, geo_al, _, _, frames, _ = setup_run(geo_base, AlignConfig())
    params = [(al.name, d) for al in alignables if al.name not in fixed for d in DOFS]
    n = len(params)
    spec = spec_arrays(geo_al, alignables, frames, params)
    b = {g: np.zeros(n) for g in grads}
    m = {g: np.zeros((n, n)) for g in grads}
    for c in range(chunks):
        hits, _ = S.simulate_tracks(geo_true, tracks, seed=100 + c, **sim)
        be = LocalBackend(geo_true, hits, FitOptions(), threads=threads)
        for g in grads:
            acc = be.accumulate(geo_al, spec, n, 10.0, False, gradient=g, tracks_from=tracks_from)
            b[g] += acc["b"]
            m[g] += np.asarray(acc["M"]).reshape(n, n)
    return params, b, m, alignables, geo_al


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--detector", default="telescope", choices=["telescope", "velo"])
    ap.add_argument("--chunks", type=int, default=4)
    ap.add_argument("--tracks", type=int, default=20000, help="tracks per chunk")
    ap.add_argument("--modes", default="Tz,Szz,Rx,Ry,Tx")
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args()
    geo, fixed, sim, _ = MB.setup(a.detector)
    tf = "upstream" if a.detector == "telescope" else "beam_line"
    grads = list(MB.GRADIENTS)
    args = (fixed, sim, a.chunks, a.tracks, tf, grads, a.threads)
    params, b0, m0, als, gal = system(geo, geo, *args)
    covs = {g: np.linalg.inv(m0[g]) for g in grads}
    free = [al.name for al in als if al.name not in fixed]
    modes = MB.collective_modes(gal, free, params)
    print(f"{a.detector}: {a.chunks * a.tracks} tracks; fraction of a 3-error displacement along each mode "
          f"that the Newton step returns (1: M is the Jacobian there)")
    print(f"{'mode':6s} {'error (fixed M)':>16s} {'error (marginal M)':>19s} " + " ".join(f"{g:>9s}" for g in grads))
    for mode in a.modes.split(","):
        v = modes[mode]
        sig = np.sqrt(v @ covs["fixed"] @ v)
        d = 3 * sig * v / (v @ v)
        deltas = {}
        for (nm, dof), x in zip(params, d):
            deltas.setdefault(nm, np.zeros(6))[DOFS.index(dof)] += x
        _, b1, m1, _, _ = system(geo, moves.apply_deltas(geo, deltas), *args)
        frac = [(v @ (-covs[g] @ b0[g] + np.linalg.solve(m1[g], b1[g]))) / (v @ d) for g in grads]
        print(f"{mode:6s} {sig:16.4g} {np.sqrt(v @ covs['marginal'] @ v):19.4g} " + " ".join(f"{f:9.3f}" for f in frac),
              flush=True)


if __name__ == "__main__":
    main()
