"""Large systems: sparse normal equations and sparse solves equal the dense ones."""
import numpy as np
import pytest

from kfalign import simulate as S
from kfalign.align import AlignConfig, align
from kfalign.geometry import DOFS


@pytest.fixture(scope="module")
def tiled():
    nl, nx, ny, tile, dz = 6, 4, 4, (10.0, 10.0), 40.0
    geo = S.tiled_tracker(nl, nx, ny, tile, dz, x_over_x0=0.003)
    rng = np.random.default_rng(1)
    fixed = [m.name for m in geo.modules if m.position[2] in (0.0, (nl - 1) * dz)]
    truth = {m.name: np.r_[rng.normal(0, 0.02, 2), np.zeros(4)] for m in geo.modules if m.name not in fixed}
    hits, _ = S.simulate_tiled(geo, nl, nx, ny, tile, dz, 20000, seed=2, divergence=0.05, deltas=truth)
    geo.constraints = {"fix": fixed}
    return geo, hits, truth


@pytest.mark.parametrize("method", ["direct", "minres"])
def test_sparse_alignment_equals_dense(tiled, method):
    geo, hits, truth = tiled
    dense = align(geo, hits, dofs=["Tx", "Ty"], config=AlignConfig(sparse=False))
    sparse = align(geo, hits, dofs=["Tx", "Ty"], config=AlignConfig(sparse=True, sparse_method=method))
    assert sparse.parameters == dense.parameters
    assert sparse.covariance is None
    e_d = np.array([dense.deltas[n][DOFS.index(d)] for n, d in dense.parameters])
    e_s = np.array([sparse.deltas[n][DOFS.index(d)] for n, d in sparse.parameters])
    tol = 1e-9 if method == "direct" else 1e-6
    np.testing.assert_allclose(e_s, e_d, rtol=0, atol=tol * np.abs(e_d).max())
    np.testing.assert_allclose(sparse.errors, dense.errors, rtol=tol * 10)
    # and both find the truth
    t = np.array([truth[n][DOFS.index(d)] for n, d in dense.parameters])
    pulls = (e_s - t) / sparse.errors
    assert 0.8 < np.sqrt(np.mean(pulls**2)) < 1.25


def test_sparse_normal_equations_equal_dense(tiled):
    from kfalign import moves
    from kfalign.align import LocalBackend, _spec_arrays
    from kfalign.fit import FitOptions
    geo, hits, _ = tiled
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    params = [(a.name, d) for a in geo.alignables for d in ("Tx", "Ty", "Rz")]
    be = LocalBackend(geo, hits, FitOptions())
    spec = _spec_arrays(geo, geo.alignables, frames, params)
    d = be.accumulate(geo, spec, len(params), np.inf, False)
    s = be.accumulate(geo, spec, len(params), np.inf, False, sparse=True)
    M = np.zeros((len(params),) * 2)
    M[s["M_rows"], s["M_cols"]] = s["M_vals"]
    np.testing.assert_allclose(M, d["M"], rtol=0, atol=1e-12 * np.abs(d["M"]).max())
    # (the sparse sums run over larger chunks: the same sums in another grouping)
    np.testing.assert_allclose(s["b"], d["b"], rtol=0, atol=1e-12 * np.abs(d["b"]).max())
    # only what the tracks couple is stored
    assert len(s["M_vals"]) < 0.5 * len(params) ** 2


def test_sparse_singular_system_is_reported(tiled):
    from kfalign.errors import InputError
    geo, hits, _ = tiled
    import copy
    g = copy.copy(geo)
    g.constraints = {}
    with pytest.raises(InputError, match="singular"):
        align(g, hits, dofs=["Tx", "Ty"], config=AlignConfig(sparse=True), iterations=1)
