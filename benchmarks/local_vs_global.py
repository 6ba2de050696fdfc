"""What the global covariance's cross terms bring: the same alignment with and
without them (the 'local' method keeps only the per-plane blocks of M).

Prints, per iteration, the rms of (estimate - truth) and the chi2/ndf of
(estimate - truth) with the output covariance, for both methods.
"""
import numpy as np

from kfalign import moves
from kfalign import simulate as S
from kfalign.align import AlignConfig, align
from kfalign.geometry import DOFS


def main():
    geo = S.telescope(n_planes=10)
    geo.constraints = {"fix": ["mod00", "mod09"]}
    truth = moves.random_misalignment(geo, {"Tx": 0.05, "Ty": 0.05}, seed=13, exclude=("mod00", "mod09"))
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 20000, seed=14)
    print("10-plane pixel telescope, 4 um resolution, 50 um random Tx/Ty misalignments, 20k tracks")
    print(f"{'method':8s} {'iter':>4s} {'rms(est-truth) um':>18s} {'chi2/ndf(est-truth)':>20s}")
    for local in (False, True):
        for it in (1, 2, 4, 8):
            r = align(geo, hits, dofs=["Tx", "Ty"], iterations=it,
                      config=AlignConfig(local=local, delta_chi2_per_dof=0.0))
            d = np.array([r.deltas[n][DOFS.index(k)] - truth[n][DOFS.index(k)] for n, k in r.parameters])
            c = d @ np.linalg.solve(r.covariance, d) / len(d)
            print(f"{'local' if local else 'global':8s} {it:4d} {1e3 * np.sqrt(np.mean(d**2)):18.3f} {c:20.2f}")


if __name__ == "__main__":
    main()
