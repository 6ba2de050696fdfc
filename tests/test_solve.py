"""Tests of kfalign.solve (Newton step, Lagrange constraints, survey, eigen-analysis).

Truths used (independent of the solver's own algebra):
1. numpy.linalg.lstsq on the least-squares problem |y - A alpha|^2 whose normal
   equations are M = A^T A, b = -A^T (y - A alpha0), and the inverse of A^T A;
2. with constraints G alpha = g: the explicit parametrisation alpha = alpha_p + Z theta
   (scipy.linalg.null_space Z, minimum-norm particular alpha_p) and a reduced lstsq;
3. survey penalties as pseudo-measurement rows appended to A;
4. a joint least-squares fit of a straight-line 'telescope' (track parameters and
   plane offsets fitted together), whose profiled normal equations have the
   translation (and shear) null modes;
5. matrices built with a known spectrum Q diag(w) Q^T and numpy.linalg.pinv;
6. the validation error paths.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from kfalign.errors import InputError
from kfalign.solve import (Constraint, Solution, SolveError, Survey, UnconstrainedModesError,
                           solve)

RTOL = 1e-10


# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------

def rel_err(a, b) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = np.max(np.abs(b))
    return float(np.max(np.abs(a - b)) / scale) if scale > 0 else float(np.max(np.abs(a)))


def assert_rel(a, b, rtol=RTOL, what=""):
    e = rel_err(a, b)
    assert e <= rtol, f"{what}: relative difference {e:.3g} > {rtol:.1g}"


def names(n, dof="Tx"):
    return [(f"mod{i:02d}", dof) for i in range(n)]


def ls_problem(seed, m=40, n=6):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((m, n))
    y = rng.standard_normal(m)
    alpha0 = rng.standard_normal(n)
    return A, y, alpha0


def normal_equations(A, y, alpha0):
    """chi2(alpha0 + delta) = |r - A delta|^2, r = y - A alpha0 = chi2_0 + 2 b.delta + delta^T M delta."""
    r = y - A @ alpha0
    return A.T @ A, -A.T @ r


def chi2(A, y, alpha):
    return float(np.sum((y - A @ alpha) ** 2))


def telescope(seed, n_planes=6, n_tracks=40, slopes=True, sigma=0.1):
    """Straight-line tracks x = a + t z through planes with offsets alpha_j.

    Measurement m_ij = a_i + t_i z_j + alpha_j + noise. Returns the joint design
    (track parameters then the plane offsets), the data, z, and the profiled
    normal equations M = sum P_perp / sigma^2, b = -sum r_i / sigma^2 at alpha0 = 0
    (r_i the residuals of each track fitted with alpha = 0).
    """
    rng = np.random.default_rng(seed)
    z = np.linspace(0.0, 1.0, n_planes) + 0.3
    true_alpha = 0.05 * rng.standard_normal(n_planes)
    H = np.column_stack([np.ones(n_planes), z]) if slopes else np.ones((n_planes, 1))
    npar = H.shape[1]
    P = np.eye(n_planes) - H @ np.linalg.solve(H.T @ H, H.T)
    M = np.zeros((n_planes, n_planes))
    b = np.zeros(n_planes)
    rows, data = [], []
    for i in range(n_tracks):
        trk = rng.standard_normal(npar)
        meas = H @ trk + true_alpha + sigma * rng.standard_normal(n_planes)
        r = P @ meas
        M += P / sigma**2
        b += -r / sigma**2
        block = np.zeros((n_planes, n_tracks * npar + n_planes))
        block[:, i * npar:(i + 1) * npar] = H
        block[:, n_tracks * npar:] = np.eye(n_planes)
        rows.append(block / sigma)
        data.append(meas / sigma)
    return np.vstack(rows), np.concatenate(data), z, M, b, n_tracks * npar


def spectrum_matrix(seed, w):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((len(w), len(w))))
    return Q @ np.diag(w) @ Q.T, Q


# ----------------------------------------------------------------------------
# 1. unconstrained: lstsq
# ----------------------------------------------------------------------------

@pytest.mark.parametrize("precondition", [True, False])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_unconstrained_matches_lstsq(seed, precondition):
    A, y, alpha0 = ls_problem(seed)
    M, b = normal_equations(A, y, alpha0)
    sol = solve(M, b, names(6), alpha0=alpha0, precondition=precondition)
    assert isinstance(sol, Solution)
    alpha_ls, *_ = np.linalg.lstsq(A, y, rcond=None)
    assert_rel(alpha0 + sol.delta, alpha_ls, what="alpha")
    cov = np.linalg.inv(A.T @ A)
    assert_rel(sol.covariance, cov, what="covariance")
    assert_rel(sol.errors, np.sqrt(np.diag(cov)), what="errors")
    dchi2 = chi2(A, y, alpha0) - chi2(A, y, alpha_ls)
    assert sol.delta_chi2 > 0
    assert abs(sol.delta_chi2 - dchi2) <= RTOL * dchi2
    assert abs(sol.delta_chi2 - (-b @ sol.delta)) <= RTOL * dchi2
    assert sol.n_free == 6 and sol.n_constraints == 0
    assert sol.eigenvalues.shape == (6,) and sol.eigenvectors.shape == (6, 6)
    assert np.all(np.diff(sol.eigenvalues) >= 0)
    assert len(sol.weak_modes) == 5 and all("mod" in t for t in sol.weak_modes)


def test_one_newton_step_zeroes_the_gradient():
    A, y, alpha0 = ls_problem(7)
    M, b = normal_equations(A, y, alpha0)
    sol = solve(M, b, names(6), alpha0=alpha0)
    _, b1 = normal_equations(A, y, alpha0 + sol.delta)
    assert np.max(np.abs(b1)) <= 1e-12 * np.max(np.abs(b))


# ----------------------------------------------------------------------------
# 2. Lagrange constraints: null-space parametrisation
# ----------------------------------------------------------------------------

def constrained_truth(A, y, G, g):
    Z = scipy.linalg.null_space(G)
    alpha_p = np.linalg.lstsq(G, g, rcond=None)[0]
    theta = np.linalg.lstsq(A @ Z, y - A @ alpha_p, rcond=None)[0]
    alpha = alpha_p + Z @ theta
    MA = A.T @ A
    cov = Z @ np.linalg.inv(Z.T @ MA @ Z) @ Z.T
    return alpha, cov, Z


@pytest.mark.parametrize("precondition", [True, False])
@pytest.mark.parametrize("seed", [4, 5])
def test_constraints_match_nullspace_parametrisation(seed, precondition):
    A, y, alpha0 = ls_problem(seed, m=30, n=7)
    rng = np.random.default_rng(100 + seed)
    G = rng.standard_normal((2, 7))
    g = rng.standard_normal(2)
    M, b = normal_equations(A, y, alpha0)          # alpha0 does not satisfy G alpha = g
    cons = [Constraint("c0", G[0], g[0]), Constraint("c1", G[1], g[1])]
    sol = solve(M, b, names(7), alpha0=alpha0, constraints=cons, precondition=precondition)
    alpha, cov, Z = constrained_truth(A, y, G, g)
    total = alpha0 + sol.delta
    assert_rel(total, alpha, what="alpha")
    assert np.max(np.abs(G @ total - g)) <= 1e-10
    assert_rel(sol.covariance, cov, what="covariance")
    # the covariance is also the top-left block of the bordered matrix's inverse
    K = np.block([[M, G.T], [G, np.zeros((2, 2))]])
    assert_rel(sol.covariance, np.linalg.inv(K)[:7, :7], rtol=1e-9, what="bordered inverse")
    # stationarity of chi2 + 2 lambda (G alpha - g): M delta + b + G^T lambda = 0
    lam = sol.lagrange_multipliers
    assert lam.shape == (2,)
    assert np.max(np.abs(M @ sol.delta + b + G.T @ lam)) <= 1e-10 * np.max(np.abs(b))
    # expected decrease of the quadratic model = the true chi2 difference (linear model)
    dchi2 = chi2(A, y, alpha0) - chi2(A, y, alpha)
    assert abs(sol.delta_chi2 - dchi2) <= 1e-9 * abs(chi2(A, y, alpha0))
    assert sol.n_free == 5 and sol.n_constraints == 2
    # spectrum of the constrained subspace (no preconditioning: Z^T M Z itself)
    assert sol.eigenvalues.shape == (5,)
    if not precondition:
        assert_rel(sol.eigenvalues, np.linalg.eigvalsh(Z.T @ M @ Z), what="eigenvalues")
    assert_rel(sol.eigenvalues_unscaled, np.linalg.eigvalsh(Z.T @ M @ Z), what="unscaled spectrum")
    # eigenvectors lie in the null space of G
    assert np.max(np.abs(G @ sol.eigenvectors)) <= 1e-10 * np.max(np.abs(G))


def test_constraints_satisfied_at_alpha0_give_minus_b_delta():
    A, y, _ = ls_problem(8, m=30, n=5)
    G = np.array([[1.0, 1, 1, 1, 1]])
    alpha0 = np.array([0.1, -0.2, 0.3, -0.4, 0.2])   # sums to 0
    M, b = normal_equations(A, y, alpha0)
    sol = solve(M, b, names(5), alpha0=alpha0, constraints=[Constraint("sum", G[0], 0.0)])
    assert abs(sol.delta_chi2 - (-b @ sol.delta)) <= 1e-10 * abs(sol.delta_chi2)
    assert abs(np.sum(alpha0 + sol.delta)) <= 1e-12


def test_all_parameters_fixed_by_constraints():
    A, y, alpha0 = ls_problem(9, m=10, n=3)
    M, b = normal_equations(A, y, alpha0)
    cons = [Constraint(f"fix{i}", np.eye(3)[i], 0.5 * i) for i in range(3)]
    sol = solve(M, b, names(3), alpha0=alpha0, constraints=cons)
    assert_rel(alpha0 + sol.delta, [0.0, 0.5, 1.0])
    assert np.max(np.abs(sol.covariance)) <= 1e-12
    assert sol.n_free == 0 and sol.eigenvalues.size == 0


# ----------------------------------------------------------------------------
# 3. survey penalties = pseudo-measurements
# ----------------------------------------------------------------------------

@pytest.mark.parametrize("precondition", [True, False])
def test_survey_equals_pseudo_measurements(precondition):
    A, y, alpha0 = ls_problem(10, m=25, n=5)
    M, b = normal_equations(A, y, alpha0)
    surv = [Survey(1, 0.3, 0.2), Survey(3, -0.1, 0.05), Survey(1, 0.2, 0.5)]
    sol = solve(M, b, names(5), alpha0=alpha0, survey=surv, precondition=precondition)
    rows = [np.eye(5)[s.param_index] / s.sigma for s in surv]
    vals = [s.value / s.sigma for s in surv]
    A2 = np.vstack([A] + rows)
    y2 = np.concatenate([y, vals])
    alpha, *_ = np.linalg.lstsq(A2, y2, rcond=None)
    assert_rel(alpha0 + sol.delta, alpha, what="alpha")
    assert_rel(sol.covariance, np.linalg.inv(A2.T @ A2), what="covariance")
    dchi2 = chi2(A2, y2, alpha0) - chi2(A2, y2, alpha)
    assert abs(sol.delta_chi2 - dchi2) <= 1e-10 * dchi2


def test_survey_removes_telescope_translation_mode():
    D, data, z, M, b, ntp = telescope(11, slopes=False)
    sol = solve(M, b, names(6), survey=[Survey(0, 0.0, 0.01)])
    row = np.zeros(D.shape[1])
    row[ntp + 0] = 1.0 / 0.01
    D2 = np.vstack([D, row])
    y2 = np.append(data, 0.0)
    full, *_ = np.linalg.lstsq(D2, y2, rcond=None)
    assert_rel(sol.delta, full[ntp:], rtol=1e-9, what="alpha")
    cov_full = np.linalg.inv(D2.T @ D2)[ntp:, ntp:]
    assert_rel(sol.covariance, cov_full, rtol=1e-8, what="covariance")


# ----------------------------------------------------------------------------
# 4. unconstrained modes of a telescope
# ----------------------------------------------------------------------------

def test_telescope_translation_mode_raises_and_names_it():
    _, _, z, M, b, _ = telescope(12, slopes=False)
    rng = np.random.default_rng(0)
    mv = {"Tx": np.ones(6), "other": rng.standard_normal(6)}
    with pytest.raises(UnconstrainedModesError) as exc:
        solve(M, b, names(6), mode_vectors=mv)
    err = exc.value
    assert isinstance(err, InputError)
    assert len(err.modes) == 1 and err.eigenvalues.shape == (1,)
    assert err.matches == [["Tx"]]
    msg = str(err)
    assert "1 unconstrained mode" in msg
    assert "Tx (1.00)" in msg and "mod0" in msg
    assert "constraints: {fix: [" in msg
    assert "constraints: {lagrange: [{alignables: all, modes: [Tx]}]}" in msg
    assert "constraints: {survey: [" in msg and "solver: {eigenvalue_cut: " in msg
    # the mode vector is the uniform translation
    v = err.vectors[:, 0]
    assert abs(abs(v @ np.ones(6)) / np.sqrt(6) - 1) <= 1e-10


def test_telescope_without_mode_vectors_still_describes():
    _, _, z, M, b, _ = telescope(13, slopes=False)
    with pytest.raises(UnconstrainedModesError) as exc:
        solve(M, b, names(6), precondition=False)
    assert "+0.41 mod00.Tx" in exc.value.modes[0]


@pytest.mark.parametrize("precondition", [True, False])
def test_telescope_with_slopes_has_two_null_modes(precondition):
    _, _, z, M, b, _ = telescope(14, slopes=True)
    mv = {"Tx": np.ones(6), "Sx": z, "other": np.arange(6.0) ** 3 - 20}
    with pytest.raises(UnconstrainedModesError) as exc:
        solve(M, b, names(6), mode_vectors=mv, precondition=precondition)
    err = exc.value
    assert len(err.modes) == 2
    for m in err.matches:
        assert m and set(m) <= {"Tx", "Sx"}
    # with one constraint (the average translation) exactly one null mode is left
    with pytest.raises(UnconstrainedModesError) as exc:
        solve(M, b, names(6), mode_vectors=mv, precondition=precondition,
              constraints=[Constraint("Tx", np.ones(6) / 6)])
    assert len(exc.value.modes) == 1


@pytest.mark.parametrize("precondition", [True, False])
def test_telescope_with_constraints_matches_joint_fit(precondition):
    D, data, z, M, b, ntp = telescope(15, slopes=True)
    alpha0 = 0.01 * np.arange(6.0)
    # normal equations at alpha0: the measurements minus the offsets alpha0, refitted
    r0 = data - D[:, ntp:] @ alpha0
    beta, *_ = np.linalg.lstsq(D[:, :ntp], r0, rcond=None)
    res = r0 - D[:, :ntp] @ beta
    b0 = -D[:, ntp:].T @ res
    zc = z.mean()
    G = np.array([np.ones(6) / 6, (z - zc) / np.sum((z - zc) ** 2)])
    g = np.array([0.002, -0.001])
    cons = [Constraint("Tx", G[0], g[0]), Constraint("Sx", G[1], g[1])]
    sol = solve(M, b0, names(6), alpha0=alpha0, constraints=cons, precondition=precondition)
    # joint fit of track parameters and offsets with alpha = alpha_p + Z theta
    Z = scipy.linalg.null_space(G)
    alpha_p = np.linalg.lstsq(G, g, rcond=None)[0]
    X = np.hstack([D[:, :ntp], D[:, ntp:] @ Z])
    p, *_ = np.linalg.lstsq(X, data - D[:, ntp:] @ alpha_p, rcond=None)
    alpha = alpha_p + Z @ p[ntp:]
    assert_rel(alpha0 + sol.delta, alpha, rtol=1e-9, what="alpha")
    assert np.max(np.abs(G @ (alpha0 + sol.delta) - g)) <= 1e-10
    cov_theta = np.linalg.inv(X.T @ X)[ntp:, ntp:]
    assert_rel(sol.covariance, Z @ cov_theta @ Z.T, rtol=1e-8, what="covariance")
    assert sol.n_free == 4


# ----------------------------------------------------------------------------
# 5. exactly k zero eigenvalues
# ----------------------------------------------------------------------------

@pytest.mark.parametrize("precondition", [True, False])
@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_exactly_k_zero_eigenvalues(k, precondition):
    n = 8
    rng = np.random.default_rng(20 + k)
    B = rng.standard_normal((n, n - k))
    M = B @ B.T
    b = M @ rng.standard_normal(n)        # b in the range of M (a consistent problem)
    if k == 0:
        sol = solve(M, b, names(n), precondition=precondition)
        assert np.all(sol.eigenvalues > 1e-6 * sol.eigenvalues[-1])
    else:
        with pytest.raises(UnconstrainedModesError) as exc:
            solve(M, b, names(n), precondition=precondition)
        assert len(exc.value.modes) == k
        assert f"{k} unconstrained mode" in str(exc.value)
        # the null vectors found span null(B^T)
        N = scipy.linalg.null_space(B.T)
        V = exc.value.vectors
        assert np.max(np.abs(V - N @ (N.T @ V))) <= 1e-8
    # with a cut between the zero and the non-zero eigenvalues exactly k are dropped
    sol = solve(M, b, names(n), precondition=precondition, eigenvalue_cut=1e-8)
    assert sol.dropped_mode_indices == list(range(k))
    assert len(sol.dropped_modes) == k
    assert sol.n_free == n - k
    assert int(np.sum(np.abs(sol.eigenvalues) < 1e-10 * sol.eigenvalues[-1])) == k


# ----------------------------------------------------------------------------
# 6. error paths
# ----------------------------------------------------------------------------

def small_problem():
    A, y, alpha0 = ls_problem(30, m=20, n=4)
    M, b = normal_equations(A, y, alpha0)
    return A, y, alpha0, M, b


def test_zero_constraint_row_is_named():
    _, _, alpha0, M, b = small_problem()
    cons = [Constraint("ok", np.ones(4), 0.0), Constraint("on_nothing", np.zeros(4), 0.0)]
    with pytest.raises(InputError, match="'on_nothing'.*zero"):
        solve(M, b, names(4), alpha0=alpha0, constraints=cons)


def test_contradictory_constraints_name_both():
    _, _, alpha0, M, b = small_problem()
    r = np.array([1.0, -1.0, 0.5, 0.0])
    cons = [Constraint("first", r, 1.0), Constraint("second", 2 * r, 3.0)]
    with pytest.raises(InputError) as exc:
        solve(M, b, names(4), alpha0=alpha0, constraints=cons)
    msg = str(exc.value)
    assert "contradictory" in msg and "'first'" in msg and "'second'" in msg


def test_contradictory_combination_names_all():
    _, _, alpha0, M, b = small_problem()
    r1, r2 = np.array([1.0, 0, 0, 0]), np.array([0, 1.0, 1.0, 0])
    cons = [Constraint("a", r1, 0.1), Constraint("b", r2, 0.2), Constraint("c", r1 + 2 * r2, 0.4)]
    with pytest.raises(InputError) as exc:
        solve(M, b, names(4), alpha0=alpha0, constraints=cons)
    msg = str(exc.value)
    assert "'a'" in msg and "'b'" in msg and "'c'" in msg and "0.5" in msg


@pytest.mark.parametrize("precondition", [True, False])
def test_redundant_consistent_constraints_are_dropped(precondition):
    A, y, alpha0, M, b = small_problem()
    r1, r2 = np.array([1.0, 0, 0, 0]), np.array([0, 1.0, 1.0, 0])
    cons = [Constraint("a", r1, 0.1), Constraint("twice_a", 2 * r1, 0.2),
            Constraint("b", r2, 0.2), Constraint("a_plus_2b", r1 + 2 * r2, 0.5)]
    sol = solve(M, b, names(4), alpha0=alpha0, constraints=cons, precondition=precondition)
    assert sol.redundant_constraints == ["twice_a", "a_plus_2b"]
    assert any("'twice_a'" in t and "redundant" in t for t in sol.notes)
    assert sol.n_constraints == 2 and sol.n_free == 2
    alpha, cov, _ = constrained_truth(A, y, np.array([r1, r2]), np.array([0.1, 0.2]))
    assert_rel(alpha0 + sol.delta, alpha, what="alpha")
    assert_rel(sol.covariance, cov, what="covariance")
    lam = sol.lagrange_multipliers
    assert lam.shape == (4,) and lam[1] == 0.0 and lam[3] == 0.0
    assert np.max(np.abs(M @ sol.delta + b + np.array([r1, r2]).T @ lam[[0, 2]])) <= 1e-10


@pytest.mark.parametrize("sigma", [0.0, -1.0, float("nan")])
def test_bad_survey_sigma(sigma):
    _, _, alpha0, M, b = small_problem()
    with pytest.raises(InputError, match="sigma"):
        solve(M, b, names(4), survey=[Survey(2, 0.0, sigma)])


def test_bad_inputs():
    _, _, alpha0, M, b = small_problem()
    with pytest.raises(InputError, match="param_index"):
        solve(M, b, names(4), survey=[Survey(4, 0.0, 1.0)])
    bad = M.copy()
    bad[1, 2] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        solve(bad, b, names(4))
    bad = M.copy()
    bad[0, 1] += 1.0
    with pytest.raises(InputError, match="symmetric"):
        solve(bad, b, names(4))
    with pytest.raises(InputError, match="params"):
        solve(M, b, names(3))
    with pytest.raises(InputError, match="twice"):
        solve(M, b, names(3) + [("mod00", "Tx")])
    with pytest.raises(InputError, match="b has shape"):
        solve(M, b[:3], names(4))
    with pytest.raises(InputError, match="mode vector 'Tx'"):
        solve(M, b, names(4), mode_vectors={"Tx": np.ones(3)})
    with pytest.raises(InputError, match="row"):
        solve(M, b, names(4), constraints=[Constraint("short", np.ones(3))])
    with pytest.raises(InputError, match="eigenvalue_cut"):
        solve(M, b, names(4), eigenvalue_cut=-1.0)


def test_indefinite_matrix_is_rejected():
    M, _ = spectrum_matrix(31, [-1.0, 1.0, 2.0])
    M[np.diag_indices(3)] = np.abs(np.diag(M))     # keep the diagonal non-negative
    w = np.linalg.eigvalsh(M)
    assert w[0] < 0
    with pytest.raises(InputError, match="positive semi-definite") as exc:
        solve(M, np.ones(3), names(3), precondition=False)
    assert not isinstance(exc.value, UnconstrainedModesError)


def test_slightly_negative_eigenvalue_is_an_unconstrained_mode():
    M, Q = spectrum_matrix(32, [-1e-12, 1.0, 2.0, 3.0])
    with pytest.raises(UnconstrainedModesError) as exc:
        solve(M, np.ones(4), names(4), precondition=False)
    assert len(exc.value.modes) == 1 and exc.value.eigenvalues[0] < 0
    sol = solve(M, np.ones(4), names(4), precondition=False, eigenvalue_cut=1e-6)
    assert sol.dropped_mode_indices == [0] and sol.mode_chi2[0] == 0.0
    assert abs(sol.delta @ Q[:, 0]) <= 1e-12


def test_overflow_gives_error_not_nan():
    M = np.diag([1e-300, 1.0])
    b = np.array([1e300, 0.0])
    with pytest.raises(SolveError, match="not finite"):
        solve(M, b, names(2))


# ----------------------------------------------------------------------------
# 7. preconditioning
# ----------------------------------------------------------------------------

def test_preconditioning_gives_the_same_answer():
    A, y, alpha0 = ls_problem(40, m=50, n=8)
    A = A * np.linspace(0.5, 3.0, 8)
    M, b = normal_equations(A, y, alpha0)
    G = np.array([np.ones(8), np.arange(8.0)])
    cons = [Constraint("T", G[0], 0.1), Constraint("S", G[1], -0.2)]
    s1 = solve(M, b, names(8), alpha0=alpha0, constraints=cons, precondition=True)
    s0 = solve(M, b, names(8), alpha0=alpha0, constraints=cons, precondition=False)
    assert_rel(s1.delta, s0.delta, rtol=1e-12, what="delta")
    assert_rel(s1.covariance, s0.covariance, rtol=1e-12, what="covariance")
    assert_rel(s1.lagrange_multipliers, s0.lagrange_multipliers, rtol=1e-11, what="lambda")
    assert abs(s1.delta_chi2 - s0.delta_chi2) <= 1e-12 * abs(s0.delta_chi2)
    # reported spectra: the scaled one (preconditioned) and the plain one agree with numpy
    assert_rel(s1.eigenvalues_unscaled, s0.eigenvalues, rtol=1e-12, what="unscaled spectrum")
    s = 1 / np.sqrt(np.diag(M))
    Ms = M * np.outer(s, s)
    Gs = G * s
    Zs = scipy.linalg.null_space(Gs)
    assert_rel(s1.eigenvalues, np.linalg.eigvalsh(Zs.T @ Ms @ Zs), rtol=1e-12, what="scaled spectrum")
    # mode chi2 sums to the total expected decrease when there is no constraint offset
    sA = solve(M, b, names(8), alpha0=alpha0)
    assert abs(np.sum(sA.mode_chi2) - sA.delta_chi2) <= 1e-10 * sA.delta_chi2


def test_badly_scaled_problem():
    A, y, alpha0 = ls_problem(41, m=40, n=6)
    scales = np.array([1e-4, 1e3, 1e-4, 1e3, 1e-4, 1e3])   # mm vs mrad-like units
    Ab = A * scales                      # Ab (alpha / scales) = A alpha
    a0 = alpha0 / scales
    M, b = normal_equations(Ab, y, a0)
    truth = np.linalg.lstsq(A, y, rcond=None)[0] / scales
    sol = solve(M, b, names(6), alpha0=a0)
    got = a0 + sol.delta
    assert np.max(np.abs(got - truth) / np.abs(truth)) <= 1e-10
    cov_truth = np.linalg.inv(A.T @ A) / np.outer(scales, scales)
    assert np.max(np.abs(sol.covariance - cov_truth) / np.sqrt(np.outer(np.diag(cov_truth),
                                                                        np.diag(cov_truth)))) <= 1e-10
    # without preconditioning the spectrum spans ~1e14: flagged as (numerically) singular
    with pytest.raises(UnconstrainedModesError):
        solve(M, b, names(6), alpha0=a0, precondition=False)
    # a constraint on a mixed-scale combination, checked in the well-scaled variables
    Gb = np.array([[scales[0], scales[1], 0, 0, 0, 0]])   # alpha_0 + alpha_1 (well-scaled) = 0.3
    sol = solve(M, b, names(6), alpha0=a0, constraints=[Constraint("mix", Gb[0], 0.3)])
    alpha_w, _, _ = constrained_truth(A, y, np.array([[1.0, 1.0, 0, 0, 0, 0]]), np.array([0.3]))
    got = (a0 + sol.delta) * scales
    assert np.max(np.abs(got - alpha_w) / np.abs(alpha_w)) <= 1e-10


# ----------------------------------------------------------------------------
# 8. eigenvalue cut
# ----------------------------------------------------------------------------

def test_eigenvalue_cut_is_the_restricted_pseudo_inverse():
    w = np.array([1e-6, 1e-3, 0.5, 1.0, 2.0, 5.0])
    M, Q = spectrum_matrix(50, w)
    b = np.random.default_rng(51).standard_normal(6)
    sol = solve(M, b, names(6), eigenvalue_cut=1e-2, precondition=False)
    assert sol.dropped_mode_indices == [0, 1]
    assert sol.n_free == 4
    assert_rel(sol.eigenvalues, w, rtol=1e-12, what="eigenvalues")
    Mk = Q[:, 2:] @ np.diag(w[2:]) @ Q[:, 2:].T
    Pk = np.linalg.pinv(Mk, rcond=1e-10)
    assert_rel(sol.delta, -Pk @ b, what="delta")
    assert_rel(sol.covariance, Pk, what="covariance")
    assert abs(sol.delta_chi2 - b @ Pk @ b) <= 1e-10 * (b @ Pk @ b)
    assert_rel(sol.mode_chi2, (Q.T @ b) ** 2 / w, rtol=1e-9, what="mode chi2")
    assert np.all(np.isfinite(sol.delta))
    # a cut below every eigenvalue is the full solution
    full = solve(M, b, names(6), eigenvalue_cut=1e-7, precondition=False)
    assert full.dropped_mode_indices == []
    assert_rel(full.delta, -np.linalg.solve(M, b), what="full delta")


def test_eigenvalue_cut_with_preconditioning_counts_scaled_modes():
    w = np.array([1e-5, 1e-2, 0.5, 1.0, 3.0])
    M, _ = spectrum_matrix(52, w)
    s = 1 / np.sqrt(np.diag(M))
    ws = np.linalg.eigvalsh(M * np.outer(s, s))
    cut = np.sqrt(ws[1] * ws[2])
    sol = solve(M, np.ones(5), names(5), eigenvalue_cut=cut)
    assert sol.dropped_mode_indices == [0, 1]
    assert_rel(sol.eigenvalues, ws, rtol=1e-12, what="scaled eigenvalues")


def test_eigenvalue_cut_with_constraints():
    w = np.array([1e-7, 1e-4, 0.3, 1.0, 2.0, 4.0, 6.0])
    M, _ = spectrum_matrix(53, w)
    rng = np.random.default_rng(54)
    b = rng.standard_normal(7)
    alpha0 = rng.standard_normal(7)
    G = rng.standard_normal((2, 7))
    g = rng.standard_normal(2)
    cons = [Constraint("c0", G[0], g[0]), Constraint("c1", G[1], g[1])]
    Z = scipy.linalg.null_space(G)
    wr, Yr = np.linalg.eigh(Z.T @ M @ Z)
    cut = np.sqrt(wr[0] * wr[1])
    sol = solve(M, b, names(7), alpha0=alpha0, constraints=cons, eigenvalue_cut=cut,
                precondition=False)
    assert sol.dropped_mode_indices == [0]
    d_p = np.linalg.lstsq(G, g - G @ alpha0, rcond=None)[0]
    Mr_kept = Yr[:, 1:] @ np.diag(wr[1:]) @ Yr[:, 1:].T
    theta = -np.linalg.pinv(Mr_kept, rcond=1e-12) @ (Z.T @ (b + M @ d_p))
    assert_rel(sol.delta, d_p + Z @ theta, what="delta")
    assert np.max(np.abs(G @ (alpha0 + sol.delta) - g)) <= 1e-10
    assert_rel(sol.covariance, Z @ np.linalg.pinv(Mr_kept, rcond=1e-12) @ Z.T, what="covariance")
    assert sol.n_free == 7 - 2 - 1


def test_eigenvalue_cut_drops_telescope_null_modes():
    _, _, z, M, b, _ = telescope(55, slopes=True)
    sol = solve(M, b, names(6), eigenvalue_cut=1e-6, precondition=False,
                mode_vectors={"Tx": np.ones(6), "Sx": z})
    assert len(sol.dropped_mode_indices) == 2
    assert all("matches" in t for t in sol.dropped_modes)
    assert_rel(sol.delta, -np.linalg.pinv(M, rcond=1e-10) @ b, rtol=1e-9, what="delta")
    assert abs(sol.delta @ np.ones(6)) <= 1e-10 and abs(sol.delta @ z) <= 1e-10


def test_cut_below_numerical_zero_raises():
    M, _ = spectrum_matrix(56, [1e-13, 1.0, 2.0, 3.0])
    with pytest.raises(UnconstrainedModesError, match="too low"):
        solve(M, np.ones(4), names(4), eigenvalue_cut=1e-15, precondition=False)
    sol = solve(M, np.ones(4), names(4), eigenvalue_cut=1e-6, precondition=False)
    assert sol.dropped_mode_indices == [0]


# ----------------------------------------------------------------------------
# 9. weak-mode descriptions
# ----------------------------------------------------------------------------

def test_weak_mode_is_described_and_matched():
    _, _, z, M, b, _ = telescope(60, slopes=False)
    sol = solve(M, b, names(6), survey=[Survey(2, 0.0, 100.0)],
                mode_vectors={"Tx": np.ones(6), "Sx": z - z.mean()}, n_weak=3)
    assert len(sol.weak_modes) == 3
    first = sol.weak_modes[0]
    assert first.startswith("mode 0: w=") and "matches Tx (1.00)" in first
    assert "mod0" in first
    assert sol.eigenvalues[0] < 1e-3 * sol.eigenvalues[1]


# ----------------------------------------------------------------------------
# sparse solves (solve_sparse): LU ("direct") and LDL^T ("ldlt") equal the dense solve
# ----------------------------------------------------------------------------

def _chain(n=60, seed=3):
    """Springs between neighbours (null mode: the common translation) plus noise couplings."""
    rng = np.random.default_rng(seed)
    M = np.zeros((n, n))
    for i in range(n - 1):
        w = rng.uniform(0.5, 2.0)
        M[[i, i + 1], [i, i + 1]] += w
        M[i, i + 1] -= w
        M[i + 1, i] -= w
    b = rng.standard_normal(n)
    return M, b - b.mean()      # b in the range of M


def _sparse_cases():
    A, y, alpha0 = ls_problem(4, m=30, n=7)
    rng = np.random.default_rng(104)
    G = rng.standard_normal((2, 7))
    M, b = normal_equations(A, y, alpha0)
    yield "lagrange", M, b, dict(alpha0=alpha0, constraints=[Constraint(f"c{i}", G[i], v)
                                                             for i, v in enumerate(rng.standard_normal(2))])
    A, y, alpha0 = ls_problem(10, m=25, n=5)
    M, b = normal_equations(A, y, alpha0)
    yield "survey", M, b, dict(alpha0=alpha0, survey=[Survey(1, 0.3, 0.2), Survey(3, -0.1, 0.05)])
    # singular M: the null modes removed by Lagrange constraints (regularised pivots in LDL^T)
    _, _, z, M, b, _ = telescope(15, slopes=True)
    zc = z.mean()
    cons = [Constraint("Tx", np.ones(6) / 6, 0.002), Constraint("Sx", (z - zc) / np.sum((z - zc) ** 2), -0.001)]
    yield "telescope", M, b, dict(alpha0=0.01 * np.arange(6.0), constraints=cons)
    M, b = _chain()
    yield "chain+sum", M, b, dict(constraints=[Constraint("sum", np.ones(len(b)), 0.1)],
                                  survey=[Survey(5, 0.01, 0.5)])
    # the translation removed by a survey term alone
    yield "chain+survey", M, b, dict(survey=[Survey(0, 0.0, 0.1)])


@pytest.mark.parametrize("case", list(_sparse_cases()), ids=lambda c: c[0])
def test_sparse_solves_equal_the_dense_solve(case):
    import scipy.sparse as sp

    from kfalign.solve import solve_sparse
    name, M, b, kw = case
    n = len(b)
    dense = solve(M, b, names(n), **kw)
    out = {}
    for method in ("direct", "ldlt"):
        s = solve_sparse(sp.csr_matrix(M), b, names(n), method=method, **kw)
        assert_rel(s.delta, dense.delta, rtol=1e-9, what=f"{name} {method} delta")
        assert_rel(s.errors, np.sqrt(np.diag(dense.covariance)), rtol=1e-9, what=f"{name} {method} errors")
        if dense.lagrange_multipliers.size:   # (zero up to rounding where b is in the range of M)
            lam = dense.lagrange_multipliers
            scale = max(np.abs(lam).max(), np.abs(b).max())
            assert np.abs(s.lagrange_multipliers - lam).max() <= 1e-9 * scale, f"{name} {method} lambda"
        assert abs(s.delta_chi2 - dense.delta_chi2) <= 1e-9 * abs(dense.delta_chi2)
        out[method] = s
    assert_rel(out["ldlt"].delta, out["direct"].delta, rtol=1e-10, what=f"{name} ldlt vs LU")
    assert_rel(out["ldlt"].errors, out["direct"].errors, rtol=1e-10, what=f"{name} ldlt vs LU errors")


def test_ldlt_regularises_the_null_mode_and_refines_it_away():
    # AMD orders the dense constraint row last: the translation pivot is regularised
    import scipy.sparse as sp

    from kfalign.solve import solve_sparse
    M, b = _chain(400)
    s = solve_sparse(sp.csr_matrix(M), b, names(len(b)), method="ldlt",
                     constraints=[Constraint("sum", np.ones(len(b)), 0.1)])
    note = next(x for x in s.notes if x.startswith("sparse LDL^T"))
    assert "0 regularised" not in note
    K = np.block([[M, np.ones((len(b), 1))], [np.ones((1, len(b))), np.zeros((1, 1))]])
    x = np.linalg.solve(K, np.r_[-b, 0.1])
    assert_rel(s.delta, x[:-1], rtol=1e-10, what="delta")   # (cond(K) ~ 1e6)
    assert_rel(s.errors, np.sqrt(np.diag(np.linalg.inv(K))[:-1]), rtol=1e-10, what="errors")


@pytest.mark.parametrize("method", ["direct", "ldlt"])
@pytest.mark.parametrize("slopes", [False, True])
def test_sparse_singular_system_raises(method, slopes):
    import scipy.sparse as sp

    from kfalign.solve import solve_sparse
    _, _, z, M, b, _ = telescope(16, slopes=slopes)   # b lies in the range of M
    with pytest.raises(InputError, match="the alignment system is singular: unconstrained modes"):
        solve_sparse(sp.csr_matrix(M), b, names(6), method=method)
    # one constraint leaves the shear mode when there are slopes
    cons = [Constraint("Tx", np.ones(6) / 6)]
    if slopes:
        with pytest.raises(InputError, match="singular"):
            solve_sparse(sp.csr_matrix(M), b, names(6), method=method, constraints=cons)
    else:
        s = solve_sparse(sp.csr_matrix(M), b, names(6), method=method, constraints=cons)
        assert_rel(s.delta, solve(M, b, names(6), constraints=cons).delta, rtol=1e-9)
