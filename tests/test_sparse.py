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


@pytest.mark.parametrize("method", ["direct", "ldlt", "minres"])
def test_sparse_alignment_equals_dense(tiled, method):
    geo, hits, truth = tiled
    dense = align(geo, hits, dofs=["Tx", "Ty"], config=AlignConfig(sparse=False))
    sparse = align(geo, hits, dofs=["Tx", "Ty"], config=AlignConfig(sparse=True, sparse_method=method, errors="all"))
    assert sparse.parameters == dense.parameters
    assert sparse.covariance is None
    e_d = np.array([dense.deltas[n][DOFS.index(d)] for n, d in dense.parameters])
    e_s = np.array([sparse.deltas[n][DOFS.index(d)] for n, d in sparse.parameters])
    tol = 1e-9
    np.testing.assert_allclose(e_s, e_d, rtol=0, atol=tol * np.abs(e_d).max())
    np.testing.assert_allclose(sparse.errors, dense.errors, rtol=tol * 10)
    # and both find the truth
    t = np.array([truth[n][DOFS.index(d)] for n, d in dense.parameters])
    pulls = (e_s - t) / sparse.errors
    assert 0.8 < np.sqrt(np.mean(pulls**2)) < 1.25


def test_sparse_normal_equations_equal_dense(tiled):
    from kfalign import moves
    from kfalign.align import LocalBackend, spec_arrays, sparse_normal_matrix
    from kfalign.fit import FitOptions
    geo, hits, _ = tiled
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    params = [(a.name, d) for a in geo.alignables for d in ("Tx", "Ty", "Rz")]
    be = LocalBackend(geo, hits, FitOptions())
    spec = spec_arrays(geo, geo.alignables, frames, params)
    d = be.accumulate(geo, spec, len(params), np.inf, False)
    s = be.accumulate(geo, spec, len(params), np.inf, False, sparse=True)
    M = sparse_normal_matrix(s, len(params)).toarray()
    np.testing.assert_allclose(M, d["M"], rtol=0, atol=1e-12 * np.abs(d["M"]).max())
    # (the sparse sums run over larger chunks: the same sums in another grouping)
    np.testing.assert_allclose(s["b"], d["b"], rtol=0, atol=1e-12 * np.abs(d["b"]).max())
    # only what the tracks couple is stored
    assert len(s["M_data"]) < 0.5 * len(params) ** 2


@pytest.mark.parametrize("method", ["direct", "ldlt"])
def test_sparse_singular_system_is_reported(tiled, method):
    from kfalign.errors import InputError
    geo, hits, _ = tiled
    import copy
    g = copy.copy(geo)
    g.constraints = {}
    with pytest.raises(InputError, match="the alignment system is singular: unconstrained modes"):
        align(g, hits, dofs=["Tx", "Ty"], config=AlignConfig(sparse=True, sparse_method=method), iterations=1)


def test_solver_method_key():
    from kfalign.errors import InputError
    assert AlignConfig().sparse_method == "ldlt"
    assert AlignConfig.from_dict({"solver": {"method": "direct"}}, "a.yaml").sparse_method == "direct"
    with pytest.raises(InputError, match="solver.method must be one of ldlt, direct, minres"):
        AlignConfig.from_dict({"solver": {"method": "cholesky"}}, "a.yaml")


# --------------------------------------------------------------------------
# the block-sparse accumulation: blocks per pair of alignables, equal to the dense M

DOF_SETS = (["Tx", "Ty", "Rz"], list(DOFS), ["Tz"], ["Rx", "Ry", "Tx"], ["Ty"])


def _block_case(name):
    """(geometry, hits, vertex options): alignables of one or two planes with different dof sets."""
    from kfalign.align import VertexOptions
    from kfalign.geometry import Alignable
    from kfalign.scenarios import with_alignables
    if name.startswith("velo"):  # R/phi strips (one measured coordinate: zero derivatives dropped), R + phi per module
        geo = with_alignables(S.velo(n_stations=6), "modules")
        hits, _ = S.simulate_tracks(geo, 1500, seed=3, kind="vertex", tracks_per_vertex=(2, 8), eta_range=(2.2, 3.5),
                                    backward_fraction=0.0, beam_spot_center=(0.0, 0.0, -250.0))
        return geo, hits, VertexOptions(max_tracks=6) if name == "velo-vertex" else None
    # a pixel telescope in a field, planes paired into alignables, J/psi -> mu mu with a mass constraint
    geo = S.telescope(n_planes=10, spacing=50.0, half_size=(80.0, 80.0), field=[0.0, 1.0, 0.0])
    ids = [m.id for m in geo.modules]
    geo.alignables = [Alignable(name=f"pair{k}", modules=ids[2 * k:2 * k + 2]) for k in range(len(ids) // 2)]
    hits, _ = S.simulate_tracks(geo, 1500, seed=2, kind="decay", beam_spot_center=(0, 0, -150),
                                eta_range=(2.5, 3.2), momentum=(20, 60))
    return geo, hits, VertexOptions(mass={"mother": 3.0969, "daughters": [0.10566, 0.10566]})


def _block_accumulate(name, numbering, local=False, threads=None):
    from kfalign import moves
    from kfalign.align import LocalBackend, spec_arrays
    from kfalign.fit import FitOptions
    geo, hits, vo = _block_case(name)
    rng = np.random.default_rng(4)
    if numbering == "interleaved":  # alignables not in z order, and their parameters not contiguous ranges
        geo.alignables = [geo.alignables[i] for i in rng.permutation(len(geo.alignables))]
    params = [(a.name, d) for k, a in enumerate(geo.alignables) for d in DOF_SETS[k % len(DOF_SETS)]]
    if numbering == "interleaved":
        params = [params[i] for i in rng.permutation(len(params))]
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    spec = spec_arrays(geo, geo.alignables, frames, params)
    be = LocalBackend(geo, hits, FitOptions(), threads=threads, vertex=vo)
    return be, geo, spec, params, local


@pytest.mark.parametrize("name, numbering, local", [("velo", "by alignable", False), ("velo", "interleaved", False),
                                                    ("velo", "by alignable", True),
                                                    ("velo-vertex", "by alignable", False),
                                                    ("velo-vertex", "interleaved", False),
                                                    ("decay-mass", "interleaved", False)])
def test_block_sparse_m_equals_dense(name, numbering, local):
    from kfalign.align import sparse_normal_matrix
    be, geo, spec, params, local = _block_accumulate(name, numbering, local)
    n = len(params)
    d = be.accumulate(geo, spec, n, np.inf, local)
    s = be.accumulate(geo, spec, n, np.inf, local, sparse=True)
    if be.vertex is not None:
        assert (d["vertex_status"] == 0).sum() > 50
        np.testing.assert_array_equal(s["vertex_status"], d["vertex_status"])
    M = sparse_normal_matrix(s, n)
    # canonical CSR: columns strictly increasing within each row
    ip, ix = s["M_indptr"], s["M_indices"]
    assert all(np.all(np.diff(ix[ip[r]:ip[r + 1]]) > 0) for r in range(n))
    scale = np.abs(d["M"]).max()
    np.testing.assert_allclose(M.toarray(), d["M"], rtol=0, atol=1e-13 * scale)
    np.testing.assert_allclose(s["b"], d["b"], rtol=0, atol=1e-13 * np.abs(d["b"]).max())
    assert s["chi2"] == pytest.approx(d["chi2"], rel=1e-13) and s["ndf"] == d["ndf"] and s["tracks"] == d["tracks"]
    np.testing.assert_array_equal(s["hits"], d["hits"])
    # what the dense M couples is stored, but for rounding noise (NOISE sqrt(M_ii M_jj)); the
    # off-diagonal blocks are exact transposes
    stored = M.toarray() != 0
    _assert_only_noise_dropped(d["M"], M)
    assert np.array_equal(stored, stored.T)
    upper = sps_offdiag_blocks(M, params)
    assert np.array_equal(upper, upper.T)


def _assert_only_noise_dropped(dense, M):
    dg = np.sqrt(np.abs(np.diag(dense)))
    missing = (dense != 0) & ~sps_pattern(M)
    assert np.all(np.abs(dense[missing]) <= 1e-14 * np.outer(dg, dg)[missing])


def test_sparse_m_leaves_out_what_rounding_alone_couples():
    """Pixel planes normal to z without material: x and y decouple, and the Tx-Ty entries
    of M are rounding noise (the split fit works in axes along and across each track's slope);
    the sparse M leaves them out, so its solves see two systems, and keeps every real
    coupling: the same step and errors as the dense solve."""
    from kfalign import moves
    from kfalign.align import LocalBackend, spec_arrays, sparse_normal_matrix
    from kfalign.fit import FitOptions
    nl, nx, ny, tile, dz = 5, 3, 3, (10.0, 10.0), 40.0
    geo = S.tiled_tracker(nl, nx, ny, tile, dz)
    fixed = [m.name for m in geo.modules if m.position[2] in (0.0, (nl - 1) * dz)]
    rng = np.random.default_rng(5)
    truth = {m.name: np.r_[rng.normal(0, 0.02, 2), np.zeros(4)] for m in geo.modules if m.name not in fixed}
    hits, _ = S.simulate_tiled(geo, nl, nx, ny, tile, dz, 5000, seed=3, divergence=0.05, deltas=truth)
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    params = [(a.name, d) for a in geo.alignables if a.name not in fixed for d in ("Tx", "Ty")]
    be = LocalBackend(geo, hits, FitOptions())
    spec = spec_arrays(geo, geo.alignables, frames, params)
    d = be.accumulate(geo, spec, len(params), np.inf, False)["M"]
    M = sparse_normal_matrix(be.accumulate(geo, spec, len(params), np.inf, False, sparse=True), len(params))
    tx = np.array([dof == "Tx" for _, dof in params])
    cross = tx[:, None] != tx[None, :]
    dg = np.sqrt(np.diag(d))
    assert np.abs(d[cross]).max() > 0 and np.all(np.abs(d[cross]) < 1e-16 * np.outer(dg, dg)[cross])
    assert not np.any(M.toarray()[cross])
    _assert_only_noise_dropped(d, M)
    np.testing.assert_allclose(M.toarray(), d, rtol=0, atol=1e-13 * np.abs(d).max())
    geo.constraints = {"fix": fixed}
    dense = align(geo, hits, dofs=["Tx", "Ty"], config=AlignConfig(sparse=False), iterations=1)
    sparse = align(geo, hits, dofs=["Tx", "Ty"], config=AlignConfig(sparse=True, errors="all"), iterations=1)
    e_d = np.array([dense.deltas[n][DOFS.index(x)] for n, x in dense.parameters])
    e_s = np.array([sparse.deltas[n][DOFS.index(x)] for n, x in sparse.parameters])
    np.testing.assert_allclose(e_s, e_d, rtol=0, atol=1e-10 * np.abs(e_d).max())
    np.testing.assert_allclose(sparse.errors, dense.errors, rtol=1e-9)


def sps_pattern(M):
    P = M.copy()
    P.data[:] = 1.0
    return P.toarray() != 0


def sps_offdiag_blocks(M, params):
    """M with the blocks within one alignable zeroed: what must be exactly symmetric."""
    A = M.toarray()
    owner = np.array([p[0] for p in params])
    A[owner[:, None] == owner[None, :]] = 0.0
    return A


def test_block_sparse_is_reproducible_for_any_thread_count():
    """Bit for bit the same b and M on 1 and 2 threads (fixed chunks; every block summed in
    track order whatever the chunks and threads)."""
    out = []
    for threads in (1, 2):
        be, geo, spec, params, _ = _block_accumulate("velo-vertex", "interleaved", threads=threads)
        out.append(be.accumulate(geo, spec, len(params), np.inf, False, sparse=True))
    for k in ("b", "M_indptr", "M_indices", "M_data"):
        assert np.array_equal(out[0][k], out[1][k]), k
    assert out[0]["chi2"] == out[1]["chi2"]


def test_block_sparse_rejects_a_parameter_shared_by_two_alignables():
    be, geo, spec, params, _ = _block_accumulate("velo", "by alignable")
    pa, fo, fa, pi = spec
    pi = pi.copy()
    pi[1, 0] = pi[0, 0]  # alignable 1's Tx is alignable 0's
    with pytest.raises(ValueError, match="belongs to two alignable dofs"):
        be.accumulate(geo, (pa, fo, fa, pi), len(params), np.inf, False, sparse=True)


def test_a_backend_without_the_sparse_mode_is_reported(tiled):
    from kfalign.align import LocalBackend
    from kfalign.errors import InputError
    from kfalign.fit import FitOptions
    geo, hits, _ = tiled

    class DenseOnly(LocalBackend):
        supports_sparse = False  # the Backend protocol's declaration

        def accumulate(self, geometry, spec, n_par, max_chi2_ndf, local, sparse=False, gradient="marginal",
                       tracks_from="upstream"):
            assert not sparse
            return super().accumulate(geometry, spec, n_par, max_chi2_ndf, local, gradient=gradient,
                                      tracks_from=tracks_from)

    with pytest.raises(InputError, match="DenseOnly does not support the sparse normal equations"):
        align(geo, hits, dofs=["Tx", "Ty"], config=AlignConfig(sparse=True), backend=DenseOnly(geo, hits, FitOptions()))
    with pytest.raises(InputError, match="not a kfalign.backend.Backend"):
        align(geo, hits, dofs=["Tx", "Ty"], backend=object())
