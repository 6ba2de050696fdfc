"""Collective-mode bias of the alignment under multiple scattering (theory section 8).

A study, not a test: for N seeds of a detector with scattering in every sensor and
all six dofs free (the gauge fixed by fixed alignables), misalign, simulate, align
with each gradient (``solver: gradient: fixed | profile | marginal``) and print, per
collective mode of the free alignables (mean Tx..Rz, the z-shearings Szx, Szy, the
z-scale Szz, and for the VELO the left half against the right), the mean and the
spread over seeds of the pull (estimate - truth) / error, with the mode's error
from the full covariance.

    python benchmarks/ms_bias.py [--detector telescope|velo|both] [--seeds 10] [--tracks N] [--vertex]
                                 [--gradients fixed,profile,marginal]

The pytest version (tests/test_ms_bias.py) runs `study` with fewer seeds and tracks.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from kfalign import moves
from kfalign import simulate as S
from kfalign.align import AlignConfig, VertexOptions, align
from kfalign.geometry import DOFS
from kfalign.scenarios import with_alignables

GRADIENTS = ("fixed", "profile", "marginal")


def setup(detector: str):
    """(nominal geometry, fixed alignables, simulation keywords, misalignment sigmas)."""
    if detector == "telescope":
        geo = S.telescope(n_planes=12, x_over_x0=0.01)
        names = [a.name for a in geo.alignables]
        fixed = [names[0], names[-1]]
        sim = dict(kind="beam", momentum=2.0, divergence=0.01)
        sigma = {"Tx": 0.01, "Ty": 0.01, "Tz": 0.05, "Rx": 2e-4, "Ry": 2e-4, "Rz": 2e-4}
    elif detector == "velo":
        geo = with_alignables(S.velo(), "modules")
        names = [a.name for a in geo.alignables]
        # two modules at each end fix the gauge (translations, rotations, shearings, z-scale)
        fixed = [names[0], names[1], names[-2], names[-1]]
        sim = dict(kind="vertex")
        sigma = {"Tx": 0.01, "Ty": 0.01, "Tz": 0.03, "Rx": 2e-4, "Ry": 2e-4, "Rz": 2e-4}
    else:
        raise SystemExit(f"unknown detector {detector!r}")
    return geo, fixed, sim, sigma


def collective_modes(geo, free: list, params: list) -> dict:
    """mode -> vector over params: the global motions of the free alignables and, where
    the names have halves (L.., R..), the left half's mean translation minus the right's."""
    modes = moves.mode_vectors(geo, free, params)
    left = [n for n in free if n.startswith("L")]
    right = [n for n in free if n.startswith("R")]
    if left and right:
        for ax in "xyz":
            vl = moves.mode_vectors(geo, left, params).get(f"T{ax}")
            vr = moves.mode_vectors(geo, right, params).get(f"T{ax}")
            if vl is not None and vr is not None:
                modes[f"L-R T{ax}"] = vl / len(left) - vr / len(right)
    return modes


def one_seed(detector: str, seed: int, n_tracks: int, gradients=GRADIENTS, threads=None, iterations=None,
             vertex: bool = False) -> dict:
    """gradient -> (mode -> pull) for one seed."""
    geo, fixed, sim, sigma = setup(detector)
    free = [a.name for a in geo.alignables if a.name not in fixed]
    truth = moves.random_misalignment(geo, sigma, seed=1000 + seed, alignables=free)
    true_geo = moves.apply_deltas(geo, truth)
    hits, _ = S.simulate_tracks(true_geo, n_tracks, seed=seed, **sim)
    out = {}
    for g in gradients:
        # the VELO's tracks come from the beam line, a quarter of them backward
        cfg = AlignConfig(fix=list(fixed), gradient=g, max_iterations=iterations or 8,
                          tracks_from="upstream" if detector == "telescope" else "beam_line",
                          vertex=VertexOptions() if vertex else None)
        if iterations:  # a fixed number of iterations, whatever the convergence criteria say
            cfg.delta_chi2_per_dof = cfg.max_mode_chi2 = cfg.max_step_sigma = 0.0
        res = align(geo, hits, dofs=list(DOFS), config=cfg, threads=threads)
        params = res.parameters
        est = np.array([res.deltas[n][DOFS.index(d)] for n, d in params])
        tru = np.array([truth.get(n, np.zeros(6))[DOFS.index(d)] for n, d in params])
        modes = collective_modes(geo, free, params)
        cov = res.covariance
        pulls = {}
        for m, v in modes.items():
            err = float(np.sqrt(v @ cov @ v))
            pulls[m] = float(v @ (est - tru)) / err
        d = est - tru
        pulls["chi2/ndf"] = float(d @ np.linalg.solve(cov, d)) / len(d)
        out[g] = pulls
        out[g + ":converged"] = res.converged
    return out


def study(detector: str, seeds, n_tracks: int, gradients=GRADIENTS, threads=None, log=print, iterations=None,
          vertex: bool = False) -> dict:
    """gradient -> mode -> array of pulls over seeds."""
    per = {g: {} for g in gradients}
    for s in seeds:
        t0 = time.time()
        r = one_seed(detector, s, n_tracks, gradients, threads, iterations, vertex)
        for g in gradients:
            for m, p in r[g].items():
                per[g].setdefault(m, []).append(p)
        if log:
            log(f"  {detector} seed {s}: " + "  ".join(f"{g} Szz {r[g].get('Szz', np.nan):+.2f} Tz {r[g].get('Tz', np.nan):+.2f}"
                                                    for g in gradients) + f"  ({time.time() - t0:.0f} s)")
    return {g: {m: np.array(v) for m, v in d.items()} for g, d in per.items()}


def table(detector: str, res: dict) -> str:
    gradients = list(res)
    modes = list(res[gradients[0]])
    lines = [f"{detector}: pull of each collective mode, mean +- error of the mean (spread) over "
             f"{len(res[gradients[0]][modes[0]])} seeds"]
    lines.append(f"{'mode':10s}" + "".join(f"{g:>26s}" for g in gradients))
    for m in modes:
        row = f"{m:10s}"
        for g in gradients:
            x = res[g][m]
            row += f"{x.mean():+10.2f} +- {x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else 0:4.2f} ({x.std(ddof=1) if len(x) > 1 else 0:4.2f})"
        lines.append(row)
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--detector", default="both", choices=["telescope", "velo", "both"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--tracks", type=int, default=None, help="tracks per seed (default 20000 telescope, 30000 VELO)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=None,
                    help="run exactly this many iterations (default: up to 8, until converged)")
    ap.add_argument("--gradients", default=",".join(GRADIENTS),
                    help="comma-separated, among " + ", ".join(GRADIENTS) + " (default all)")
    ap.add_argument("--vertex", action="store_true",
                    help="VELO: align with the primary-vertex constraint (theory section 6)")
    a = ap.parse_args()
    gradients = tuple(g.strip() for g in a.gradients.split(",") if g.strip())
    bad = [g for g in gradients if g not in GRADIENTS]
    if bad or not gradients:
        raise SystemExit(f"--gradients: unknown {bad or a.gradients!r}; choose among {', '.join(GRADIENTS)}")
    dets = ["telescope", "velo"] if a.detector == "both" else [a.detector]
    if a.vertex and "telescope" in dets:
        raise SystemExit("--vertex: the telescope's tracks have no vertices (use --detector velo)")
    for det in dets:
        n = a.tracks or (20000 if det == "telescope" else 30000)
        r = study(det, range(a.seeds), n, gradients, threads=a.threads, iterations=a.iterations, vertex=a.vertex)
        print(table(det + (" with vertices" if a.vertex else ""), r), flush=True)


if __name__ == "__main__":
    main()
