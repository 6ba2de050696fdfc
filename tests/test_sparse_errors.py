"""Errors of the sparse solver (issue 17): selected inversion against the dense inverse,
the iterative path against the direct one, and `errors: all | selected | none` end to end."""
import json

import numpy as np
import pytest
import scipy.sparse as sp

from kfalign import simulate as S
from kfalign.align import AlignConfig, align
from kfalign.cli import main
from kfalign.errors import InputError
from kfalign.geometry import DOFS
from kfalign.io import read_constants, write_geometry, write_hits
from kfalign.solve import Constraint, Survey, solve_sparse


def _chain(nm=30, ndof=2, tracks=400, seed=0, null_tx=False):
    """M of a chain of modules, each 'track' a rank-one term over three neighbours; with
    null_tx the global Tx translation is projected out (a null mode a constraint removes)."""
    rng = np.random.default_rng(seed)
    dofs = list(DOFS[:ndof])
    params = [(f"m{i:02d}", d) for i in range(nm) for d in dofs]
    n = len(params)
    M = np.zeros((n, n))
    for _ in range(tracks):
        i = rng.integers(0, nm - 2)
        idx = np.arange(ndof * i, ndof * (i + 3))
        v = rng.normal(size=len(idx))
        M[np.ix_(idx, idx)] += np.outer(v, v)
    if null_tx:
        t = np.tile(np.eye(ndof)[0], nm)
        P = np.eye(n) - np.outer(t, t) / (t @ t)
        M = P @ M @ P
    return M, rng.normal(size=n), params


def _dense_cov(M, cons, survey=()):
    n = len(M)
    Ms = M.copy()
    for s in survey:
        Ms[s.param_index, s.param_index] += 1 / s.sigma**2
    G = np.array([c.row for c in cons]).reshape(len(cons), n)
    K = np.block([[Ms, G.T], [G, np.zeros((len(cons), len(cons)))]])
    return np.linalg.inv(K)[:n, :n]


def _check_blocks(sol, Z, params, rtol):
    pidx = {p: i for i, p in enumerate(params)}
    assert sol.error_blocks
    for name, (dofs, blk) in sol.error_blocks.items():
        ii = [pidx[(name, d)] for d in dofs]
        np.testing.assert_allclose(blk, Z[np.ix_(ii, ii)], rtol=0, atol=rtol * np.abs(Z).max())


@pytest.mark.parametrize("ndof", [1, 2, 3])
def test_selected_inversion_equals_dense_inverse(ndof):
    M, b, params = _chain(ndof=ndof)
    M += 0.01 * np.eye(len(M))
    surv = [Survey(param_index=3, value=0.01, sigma=0.1)]
    sol = solve_sparse(sp.csr_matrix(M), b, params, survey=surv, method="ldlt", errors="all")
    Z = _dense_cov(M, [], surv)
    np.testing.assert_allclose(sol.errors, np.sqrt(np.diag(Z)), rtol=1e-10)
    _check_blocks(sol, Z, params, 1e-10)
    assert len(sol.error_blocks) == len(params) // ndof
    assert sol.errors_computed == "all"


def test_selected_inversion_with_constraints_and_a_regularised_pivot():
    """M singular along Tx, a Lagrange constraint on the Tx sum: a regularised pivot,
    corrected by the rank-one identity (with a refactorisation at a larger regularisation)."""
    M, b, params = _chain(null_tx=True)
    n = len(params)
    cons = [Constraint(name="Tx sum", row=np.tile([1.0, 0.0], n // 2), value=0.0),
            Constraint(name="a Ty combination", row=np.tile([0.0, 0.5], n // 2) * (np.arange(n) % 5), value=0.0)]
    sol = solve_sparse(sp.csr_matrix(M), b, params, constraints=cons, method="ldlt", errors="all")
    assert "1 regularised pivots" in sol.notes[0]
    Z = _dense_cov(M, cons)
    np.testing.assert_allclose(sol.errors, np.sqrt(np.diag(Z)), rtol=1e-9)
    _check_blocks(sol, Z, params, 1e-9)


def test_selected_errors_only_for_the_selection():
    M, b, params = _chain()
    M += 0.01 * np.eye(len(M))
    sel = np.array([nm in ("m03", "m17") for nm, _ in params])
    sol = solve_sparse(sp.csr_matrix(M), b, params, method="ldlt", errors="selected", error_params=sel)
    Z = _dense_cov(M, [])
    assert np.all(np.isnan(sol.errors[~sel]))
    np.testing.assert_allclose(sol.errors[sel], np.sqrt(np.diag(Z))[sel], rtol=1e-10)
    assert set(sol.error_blocks) == {"m03", "m17"}
    _check_blocks(sol, Z, params, 1e-10)
    none = solve_sparse(sp.csr_matrix(M), b, params, method="ldlt", errors="none")
    assert np.all(np.isnan(none.errors)) and not none.error_blocks
    np.testing.assert_allclose(none.delta, sol.delta, rtol=0, atol=1e-14 * np.abs(sol.delta).max())
    with pytest.raises(InputError, match="errors 'selected' needs error_params"):
        solve_sparse(sp.csr_matrix(M), b, params, errors="selected")
    with pytest.raises(InputError, match="errors must be one of all, selected, none"):
        solve_sparse(sp.csr_matrix(M), b, params, errors="some")


@pytest.mark.parametrize("constrained", [False, True])
def test_iterative_equals_direct(constrained):
    """MINRES (block-Jacobi) to 1e-12 relative residual equals the sparse LDL^T to 1e-10."""
    M, b, params = _chain(nm=60, ndof=3, null_tx=constrained)
    n = len(params)
    cons = [Constraint(name="Tx sum", row=np.tile([1.0, 0.0, 0.0], n // 3), value=0.002)] if constrained else []
    if not constrained:
        M += 0.01 * np.eye(n)
    d = solve_sparse(sp.csr_matrix(M), b, params, constraints=cons, method="ldlt", errors="none")
    i = solve_sparse(sp.csr_matrix(M), b, params, constraints=cons, method="minres", errors="none")
    assert "MINRES" in i.notes[0] and "relative residual" in i.notes[0]
    np.testing.assert_allclose(i.delta, d.delta, rtol=0, atol=1e-10 * np.abs(d.delta).max())
    dense = np.linalg.solve(np.block([[M, np.array([c.row for c in cons]).reshape(len(cons), n).T],
                                      [np.array([c.row for c in cons]).reshape(len(cons), n),
                                       np.zeros((len(cons), len(cons)))]]),
                            np.r_[-b, [c.value for c in cons]])[:n]
    np.testing.assert_allclose(i.delta, dense, rtol=0, atol=1e-10 * np.abs(dense).max())
    # errors with the iterative path: one factorisation for them
    e = solve_sparse(sp.csr_matrix(M), b, params, constraints=cons, method="minres", errors="all")
    np.testing.assert_allclose(e.errors, np.sqrt(np.diag(_dense_cov(M, cons))), rtol=1e-9)


# --------------------------------------------------------------------------
# end to end


@pytest.fixture(scope="module")
def tiled_files(tmp_path_factory):
    nl, nx, ny, tile, dz = 6, 4, 4, (10.0, 10.0), 40.0
    geo = S.tiled_tracker(nl, nx, ny, tile, dz, x_over_x0=0.003)
    rng = np.random.default_rng(1)
    fixed = [m.name for m in geo.modules if m.position[2] in (0.0, (nl - 1) * dz)]
    truth = {m.name: np.r_[rng.normal(0, 0.02, 2), np.zeros(4)] for m in geo.modules if m.name not in fixed}
    hits, _ = S.simulate_tiled(geo, nl, nx, ny, tile, dz, 8000, seed=2, divergence=0.05, deltas=truth)
    d = tmp_path_factory.mktemp("tiled")
    write_geometry(geo, d / "g.yaml")
    write_hits(hits, d / "h.parquet")
    geo.constraints = {"fix": fixed}
    return d, geo, hits, fixed


def _run(d, fixed, solver, tag, extra=()):
    cfg = d / f"{tag}.yaml"
    # no secant acceleration: it needs the errors (compared below with and without them)
    cfg.write_text(json.dumps({"dofs": ["Tx", "Ty"], "constraints": {"fix": fixed}, "solver": solver,
                               "convergence": {"accelerate": False}}))
    out = d / f"{tag}.json"
    rc = main(["align", "--geometry", str(d / "g.yaml"), "--hits", str(d / "h.parquet"), "--out", str(out),
               "--config", str(cfg), "--iterations", "2", "--no-progress", *extra])
    return rc, out


@pytest.mark.parametrize("method", ["ldlt", "minres"])
def test_errors_none_end_to_end(tiled_files, capsys, method):
    d, geo, hits, fixed = tiled_files
    rc, out = _run(d, fixed, {"sparse": True, "method": method, "errors": "none"}, f"none_{method}")
    assert rc == 0
    text = capsys.readouterr().out
    assert "errors: none (solver: errors)" in text and "(no errors)" in text
    doc = json.loads(out.read_text())
    assert doc["errors"] == "none"
    free = {p.rsplit(".", 1)[0] for p in doc["parameters"]}
    assert free and all("error" not in doc["alignables"][n] for n in free)
    c = read_constants(out)
    assert all(c["alignables"][n]["error"] is None for n in free)
    hist = json.loads((d / f"none_{method}.json.history.json").read_text())["history"]
    assert all(h["largest_step_over_error"] is None and h["errors"] == "none" for h in hist)
    # the same constants as with every error
    ref = align(geo, hits, dofs=["Tx", "Ty"], config=AlignConfig(sparse=True, errors="all", accelerate=False),
                iterations=2)
    for n in free:
        for k, dof in enumerate(DOFS):
            assert abs(c["alignables"][n]["delta"][dof] - ref.deltas[n][k]) < 1e-9


def test_errors_selected_and_default_end_to_end(tiled_files, capsys):
    d, geo, hits, fixed = tiled_files
    rc, out = _run(d, fixed, {"sparse": True}, "sel", ["--errors", "selected", "--error-alignables", "m1?,m20"])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["errors"] == "selected"
    free = {p.rsplit(".", 1)[0] for p in doc["parameters"]}
    with_err = {n for n in free if "error" in doc["alignables"][n]}
    assert with_err and with_err == {n for n in free if n == "m20" or (n.startswith("m1") and len(n) == 3)}
    ref = align(geo, hits, dofs=["Tx", "Ty"], config=AlignConfig(sparse=False, accelerate=False), iterations=2)
    for n in with_err:
        for dof in ("Tx", "Ty"):
            i = ref.parameters.index((n, dof))
            assert abs(doc["alignables"][n]["error"][dof] - ref.errors[i]) < 1e-6 * ref.errors[i]
    capsys.readouterr()
    rc, out = _run(d, fixed, {"sparse": True}, "default")
    assert rc == 0
    text = capsys.readouterr().out
    assert "errors: auto (the default with ldlt" in text and "solver: errors: all (the selected inversion holds" in text
    assert json.loads(out.read_text())["errors"] == "all"


def test_default_errors_only_where_they_fit(tiled_files, capsys, monkeypatch):
    """The default with ldlt takes every error when the selected inversion's workspace fits
    in the memory available, and none (saying why) when it does not; an explicit
    errors: all insists."""
    import kfalign.solve as solve_mod

    d, geo, hits, fixed = tiled_files
    monkeypatch.setattr(solve_mod, "available_memory", lambda: 1000.0)
    rc, out = _run(d, fixed, {"sparse": True}, "tight")
    text = capsys.readouterr().out
    assert rc == 0 and "errors: none: the selected inversion would hold" in text and "errors: all to insist" in text
    doc = json.loads(out.read_text())
    assert doc["errors"] == "none" and all("error" not in doc["alignables"][p.rsplit(".", 1)[0]]
                                           for p in doc["parameters"])
    rc, out = _run(d, fixed, {"sparse": True, "errors": "all"}, "insist")
    assert rc == 0 and json.loads(out.read_text())["errors"] == "all"
    # the workspace is the largest supernode's dense blocks, from the factor's structure
    M, b, params = _chain(nm=40)
    M += 0.01 * np.eye(len(M))
    monkeypatch.setattr(solve_mod, "available_memory", lambda: None)
    sol = solve_sparse(sp.csr_matrix(M), b, params, errors="auto")
    assert sol.errors_computed == "all" and any(x.startswith("errors: all (the selected inversion holds")
                                                for x in sol.notes)
    np.testing.assert_allclose(sol.errors, np.sqrt(np.diag(_dense_cov(M, []))), rtol=1e-10)


@pytest.mark.parametrize("solver, msg", [
    ({"errors": "some"}, "solver.errors must be one of all, selected, none"),
    ({"errors": "selected"}, "solver.errors: selected needs solver.error_alignables"),
    ({"error_alignables": "m1*"}, "solver.error_alignables is given but solver.errors is not set"),
    ({"errors": "selected", "error_alignables": 3}, "solver.error_alignables must be a string .* got integer 3"),
])
def test_errors_config_is_checked(solver, msg):
    with pytest.raises(InputError, match=msg):
        AlignConfig.from_dict({"solver": solver}, "a.yaml")


def test_unknown_error_alignable_names_the_key(tiled_files, capsys):
    d, geo, hits, fixed = tiled_files
    rc, _ = _run(d, fixed, {"sparse": True, "errors": "selected", "error_alignables": ["nosuch*"]}, "bad")
    assert rc != 0
    assert "solver.error_alignables" in capsys.readouterr().err


def test_a_given_ordering_gives_the_same_step_and_errors():
    from kfalign import _core

    M, b, params = _chain(nm=40)
    M += 0.01 * np.eye(len(M))
    n = len(params)
    ref = solve_sparse(sp.csr_matrix(M), b, params, errors="all")
    perm = np.random.default_rng(3).permutation(n)
    got = solve_sparse(sp.csr_matrix(M), b, params, errors="all", perm=perm)
    np.testing.assert_allclose(got.delta, ref.delta, rtol=0, atol=1e-12 * np.abs(ref.delta).max())
    np.testing.assert_allclose(got.errors, np.sqrt(np.diag(_dense_cov(M, []))), rtol=1e-10)
    # a random order fills in more than AMD; the symbolic count is the factor's size
    Mc = sp.csc_matrix(M)
    amd, amd_flops = _core.sparse_ldlt_factor_values(n, Mc.indptr, Mc.indices)
    rnd, rnd_flops = _core.sparse_ldlt_factor_values(n, Mc.indptr.astype(np.int64), Mc.indices.astype(np.int64),
                                          perm=perm.astype(np.int64))
    assert f"{rnd} factor values" in got.notes[0] and f"{amd} factor values" in ref.notes[0]
    assert amd < rnd and 0 < amd_flops < rnd_flops
    with pytest.raises(InputError, match="perm must be a permutation"):
        solve_sparse(sp.csr_matrix(M), b, params, perm=np.zeros(n, int))


def _decoupled(nm=30, tracks=400):
    """M of two dofs per module whose x and y chains nothing couples (Tx against Ty is zero,
    as on pixel planes without material): two independent 1-dof chains interleaved."""
    Mx, bx, _ = _chain(nm=nm, ndof=1, tracks=tracks, seed=1)
    My, by, _ = _chain(nm=nm, ndof=1, tracks=tracks, seed=2)
    n = 2 * nm
    M = np.zeros((n, n))
    M[0::2, 0::2], M[1::2, 1::2] = Mx + 0.01 * np.eye(nm), My + 0.01 * np.eye(nm)
    b = np.zeros(n)
    b[0::2], b[1::2] = bx, by
    return M, b, [(f"m{i:02d}", d) for i in range(nm) for d in ("Tx", "Ty")]


@pytest.mark.parametrize("method", ["ldlt", "minres"])
@pytest.mark.parametrize("joined", [False, True])
def test_errors_of_parts_that_nothing_couples(method, joined):
    """Tx and Ty of one alignable in parts of the system that M does not couple: their
    covariance is zero, the factorisations stay apart (no explicit zero joins them), and the
    errors equal the dense inverse; a constraint over both parts joins them (and then the
    Tx-Ty entries come from the factor)."""
    M, b, params = _decoupled()
    n = len(params)
    cons = []
    if joined:
        row = np.zeros(n)
        row[0::2], row[1::2] = 1.0, np.linspace(-1, 1, n // 2)
        cons = [Constraint(name="an x-y combination", row=row, value=0.0)]
    sol = solve_sparse(sp.csr_matrix(M), b, params, constraints=cons, method=method, errors="all")
    Z = _dense_cov(M, cons)
    np.testing.assert_allclose(sol.errors, np.sqrt(np.diag(Z)), rtol=1e-10)
    _check_blocks(sol, Z, params, 1e-10)
    off = np.array([blk[0, 1] for _, blk in sol.error_blocks.values()])
    if joined:
        assert np.abs(off).max() > 1e-6 * np.abs(Z).max()
    else:
        assert np.all(off == 0.0)
    if method == "ldlt" and not joined:
        # two chains of 30 apart: the factor of one tridiagonal-band chain each, not of the
        # interleaved 60 (which the per-alignable zeros would make)
        Mc = sp.csc_matrix(M)
        apart, _ = _core_values(Mc)
        assert f"{apart} factor values" in sol.notes[0]


def _core_values(Mc):
    from kfalign import _core

    return _core.sparse_ldlt_factor_values(Mc.shape[0], Mc.indptr, Mc.indices)


def test_nested_dissection_gives_the_same_step_and_errors():
    """solver.ordering: nested_dissection (METIS) against AMD and the dense inverse, with a
    constraint (ordered last) and a regularised pivot."""
    M, b, params = _chain(nm=40, null_tx=True)
    n = len(params)
    cons = [Constraint(name="Tx sum", row=np.tile([1.0, 0.0], n // 2), value=0.0)]
    amd = solve_sparse(sp.csr_matrix(M), b, params, constraints=cons, errors="all")
    nd = solve_sparse(sp.csr_matrix(M), b, params, constraints=cons, errors="all", ordering="nested_dissection")
    assert "(nested dissection)" in nd.notes[0] and "(AMD)" in amd.notes[0]
    np.testing.assert_allclose(nd.delta, amd.delta, rtol=0, atol=1e-10 * np.abs(amd.delta).max())
    Z = _dense_cov(M, cons)
    np.testing.assert_allclose(nd.errors, np.sqrt(np.diag(Z)), rtol=1e-9)
    _check_blocks(nd, Z, params, 1e-9)
    with pytest.raises(InputError, match="ordering must be auto, amd or nested_dissection"):
        solve_sparse(sp.csr_matrix(M), b, params, ordering="metis")
    # auto: AMD for a small system, nested dissection from ND_FROM parameters on
    from kfalign.schema import ND_FROM
    from kfalign.solve import resolved_ordering

    auto = solve_sparse(sp.csr_matrix(M), b, params, constraints=cons, errors="none")
    assert "(AMD)" in auto.notes[0]
    assert resolved_ordering("auto", ND_FROM - 1) == "amd"
    assert resolved_ordering("auto", ND_FROM) == "nested_dissection"
    assert resolved_ordering("amd", 10 * ND_FROM) == "amd"


def test_ordering_is_a_config_key(tiled_files, capsys):
    d, geo, hits, fixed = tiled_files
    rc, out = _run(d, fixed, {"sparse": True, "ordering": "nested_dissection"}, "nd")
    assert rc == 0 and "ordering nested_dissection" in capsys.readouterr().out
    rc, _ = _run(d, fixed, {"sparse": True, "ordering": "metis"}, "nd_bad")
    assert rc != 0 and "ordering" in capsys.readouterr().err


def test_the_summary_table_of_many_alignables_is_capped(tiled_files, capsys):
    """More alignables than cli.TABLE_ROWS: the table shows the ones with the most significant
    steps and says how many are left out; --full-table prints them all."""
    from kfalign import cli

    d, geo, hits, fixed = tiled_files
    n_al = len(geo.alignables)
    assert n_al > 40
    old = cli.TABLE_ROWS
    cli.TABLE_ROWS = 40
    try:
        rc, out = _run(d, fixed, {"sparse": True}, "table")
        text = capsys.readouterr().out
        rows = [ln for ln in text.splitlines() if ln.split(" ")[0] in {a.name for a in geo.alignables}]
        assert rc == 0 and len(rows) == 40
        assert f"... and {n_al - 40} more alignables" in text
        # the rows shown are the largest steps in error units
        c = read_constants(out)
        sig = {n: max(abs(v["delta"][x]) / v["error"][x] for x in ("Tx", "Ty")) for n, v in c["alignables"].items()
               if n not in fixed}
        shown = {ln.split(" ")[0] for ln in rows}
        assert min(sig[n] for n in shown if n in sig) >= max(sig[n] for n in sig if n not in shown)
        rc, _ = _run(d, fixed, {"sparse": True}, "table_full", extra=("--full-table",))
        text = capsys.readouterr().out
        assert rc == 0 and "more alignables" not in text
        assert len([ln for ln in text.splitlines() if ln.split(" ")[0] in {a.name for a in geo.alignables}]) == n_al
    finally:
        cli.TABLE_ROWS = old


def test_lower_triangle_handed_over_factorises_the_same():
    """SparseLdlt.from_lower(LowerCsc(...)): the matrix copied into the core first (so that the
    caller's arrays can go before the factorisation), given in full or as its lower triangle,
    int32 or int64 indices: the same solve as the full-matrix constructor; a LowerCsc serves once."""
    from kfalign import _core

    rng = np.random.default_rng(5)
    n = 40
    A = sp.random(n, n, density=0.1, random_state=rng)
    K = (A @ A.T + sp.eye(n)).tocsc()
    b = rng.standard_normal(n)
    ref, _ = _core.SparseLdlt(n, K.indptr.astype(np.int64), K.indices.astype(np.int64), K.data,
                              np.ones(n, np.int8), 1e-10, 1e-8).solve(b)
    assert np.allclose(K @ ref, b, atol=1e-12)
    L = sp.tril(K, format="csc")
    for M, cast in [(K, np.int32), (K, np.int64), (L, np.int32), (L, np.int64)]:
        low = _core.LowerCsc(n, M.indptr.astype(cast), M.indices.astype(cast), M.data)
        assert low.nnz == L.nnz
        fac = _core.SparseLdlt.from_lower(low, np.ones(n, np.int8), 1e-10, 1e-8)
        assert low.nnz == 0
        x, _ = fac.solve(b)
        assert np.allclose(x, ref, rtol=0, atol=1e-12)
        with pytest.raises(ValueError, match="already factorised"):
            _core.SparseLdlt.from_lower(low, np.ones(n, np.int8), 1e-10, 1e-8)
    bad = K.indices.astype(np.int32).copy()
    bad[3] = -1
    with pytest.raises(ValueError, match="row index -1 out of range"):
        _core.LowerCsc(n, K.indptr, bad, K.data)


@pytest.mark.parametrize("method", ["ldlt", "minres"])
def test_uncoupled_parameters_without_constraints(method):
    """A diagonal M (parameters that nothing couples, no constraint rows; one parameter alone):
    delta = -b / M and error = 1 / sqrt(M) exactly (the factorisation was refused before)."""
    for d in ([4.0], [4.0, 9.0, 0.25]):
        d = np.array(d)
        b = np.arange(1.0, len(d) + 1)
        params = [("a", dof) for dof in DOFS[:len(d)]]
        s = solve_sparse(sp.csr_matrix(np.diag(d)), b, params, method=method, errors="all")
        np.testing.assert_allclose(s.delta, -b / d, rtol=1e-12)
        np.testing.assert_allclose(s.errors, 1 / np.sqrt(d), rtol=1e-12)
