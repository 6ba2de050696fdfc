"""The collective modes under multiple scattering (theory section 8): a reduced
version of the study benchmarks/ms_bias.py. On a scattering-dominated telescope
with all six dofs free (two planes fixed), the fixed-scattering gradient biases
the mean Tz of the free planes by tens of its errors; the marginal gradient does
not."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import ms_bias  # noqa: E402


def test_marginal_gradient_removes_the_collective_mode_bias():
    res = ms_bias.study("telescope", seeds=[0, 1], n_tracks=6000, gradients=("fixed", "marginal"), log=None)
    print(ms_bias.table("telescope", res))
    fixed, marg = res["fixed"], res["marginal"]
    # the old gradient: the common Tz of the free planes many sigma off, every seed
    assert np.all(np.abs(fixed["Tz"]) > 10), fixed["Tz"]
    # the marginal gradient: every collective mode within a few of its errors
    for mode, pulls in marg.items():
        if mode != "chi2/ndf":
            assert np.all(np.abs(pulls) < 3.5), (mode, pulls)
    assert np.all(marg["chi2/ndf"] < 0.1 * fixed["chi2/ndf"])
