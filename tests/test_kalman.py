"""Tests of kfalign.kalman (filter, RTS smoother, global covariance).

Truths used:
1. a dense global least-squares fit of the same model (parameters x_0 and all
   process-noise terms), solved directly with numpy;
2. pykalman's independent filter/smoother (smoothed moments and the lag-one
   covariances of ``pykalman.standard._smooth_pair``);
3. exact identities of the residual covariance (theory.md section 3);
4. the validation error paths.
"""
from __future__ import annotations

import numpy as np
import pytest

from kfalign.errors import InputError
from kfalign.kalman import SmoothResult, smooth

RTOL = 1e-9


# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------

def rel_err(a, b) -> float:
    """max|a - b| / max|b| (norm-based relative difference)."""
    a, b = np.asarray(a), np.asarray(b)
    scale = np.max(np.abs(b))
    return float(np.max(np.abs(a - b)) / scale) if scale > 0 else float(np.max(np.abs(a)))


def assert_rel(a, b, rtol=RTOL, what=""):
    e = rel_err(a, b)
    assert e <= rtol, f"{what}: relative difference {e:.3g} > {rtol:.1g}"


def make_model(seed, n, d, k, qkind, missing=0.2, length=10.0):
    """Random, well-conditioned track-like model.

    F: straight-line transport (positions += dz * slopes; for d = 5 a q/p term
    bends the track) plus a small random perturbation; dz ~ 1, scaled down so
    that the track is about ``length`` long (None: no scaling). Q per site: 'full'
    (rank d), 'singular' (random rank 1 for d = 2, rank 2 otherwise), 'zero',
    or 'mixed' (a random choice among these per site). The data are simulated
    from the model; a fraction ``missing`` of sites is unmeasured (NaN rows).
    """
    rng = np.random.default_rng(seed)
    F = np.empty((n - 1, d, d))
    Q = np.zeros((n - 1, d, d))
    npos = 1 if d == 2 else 2
    for s in range(n - 1):
        dz = rng.uniform(0.5, 1.5) * (1.0 if length is None else min(1.0, length / n))
        f = np.eye(d)
        for p in range(npos):
            f[p, npos + p] = dz
        if d == 5:
            f[0, 4] = 0.15 * dz**2
            f[2, 4] = 0.3 * dz
        F[s] = f + 0.01 * rng.standard_normal((d, d))
        kind = qkind if qkind != "mixed" else rng.choice(["full", "singular", "zero"])
        if kind == "full":
            g = rng.standard_normal((d, d))
            Q[s] = 1e-3 * (g @ g.T / d + 0.1 * np.eye(d))
        elif kind == "singular":
            g = rng.standard_normal((d, 1 if d == 2 else 2))
            Q[s] = 1e-3 * g @ g.T
    H = rng.standard_normal((n, k, d))
    V = np.empty((n, k, k))
    for s in range(n):
        g = rng.standard_normal((k, k))
        V[s] = 1e-2 * (0.3 * g @ g.T + np.diag(rng.uniform(0.5, 2.0, k)))
    x0 = rng.standard_normal(d)
    g = rng.standard_normal((d, d))
    C0 = 0.5 * g @ g.T + np.diag(rng.uniform(1.0, 5.0, d))
    # simulate
    x = rng.multivariate_normal(x0, C0)
    m = np.empty((n, k))
    for s in range(n):
        if s > 0:
            x = F[s - 1] @ x + rng.multivariate_normal(np.zeros(d), Q[s - 1], method="eigh")
        m[s] = rng.multivariate_normal(H[s] @ x, V[s])
    m[rng.random(n) < missing] = np.nan
    return dict(F=F, Q=Q, H=H, V=V, m=m, x0=x0, C0=C0)


def dense_lsq(F, Q, H, V, m, x0, C0):
    """The model as one linear least-squares problem.

    Parameters p = (x_0, z_0, ..., z_{n-2}) with w_s = L_s z_s, z_s ~ N(0, 1),
    L_s = U sqrt(lambda) over the non-zero eigenvalues of Q_s (no parameters
    for Q_s = 0). States are linear in p: x_s = T_s p with T_0 = [1, 0, ...],
    T_{s+1} = F_s T_s + L_s E_s. The prior, the kinks (z_s measured as 0 with
    unit covariance) and the hits are whitened and solved with QR.
    Returns (states (n,d), global covariance (nd,nd), chi2 at the minimum).
    """
    n, k, d = H.shape
    Ls = []
    for s in range(n - 1):
        w, U = np.linalg.eigh(Q[s])
        keep = w > 1e-12 * max(w.max(), 0.0) if w.max() > 0 else np.zeros(d, bool)
        Ls.append(U[:, keep] * np.sqrt(w[keep]))
    npar = d + sum(L.shape[1] for L in Ls)
    T = np.zeros((n, d, npar))
    T[0, :, :d] = np.eye(d)
    col = d
    for s in range(n - 1):
        T[s + 1] = F[s] @ T[s]
        r = Ls[s].shape[1]
        T[s + 1, :, col:col + r] += Ls[s]
        col += r
    rows, rhs = [], []

    def add(cov, design, value):
        W = np.linalg.inv(np.linalg.cholesky(cov))        # whitening, W cov W^T = 1
        rows.append(W @ design)
        rhs.append(W @ value)

    add(C0, T[0], x0)                                     # prior
    if npar > d:                                          # kinks z = 0 +- 1
        rows.append(np.hstack([np.zeros((npar - d, d)), np.eye(npar - d)]))
        rhs.append(np.zeros(npar - d))
    for s in range(n):
        if not np.isnan(m[s]).any():
            add(V[s], H[s] @ T[s], m[s])                  # hits
    J, y = np.vstack(rows), np.concatenate(rhs)
    q, R = np.linalg.qr(J)
    p = np.linalg.solve(R, q.T @ y)
    Rinv = np.linalg.solve(R, np.eye(npar))
    cov_p = Rinv @ Rinv.T
    Tall = T.reshape(n * d, npar)
    chi2 = float(np.sum((J @ p - y) ** 2))
    return (Tall @ p).reshape(n, d), Tall @ cov_p @ Tall.T, chi2


def full_chi2(res: SmoothResult, F, Q, H, V, m, x0, C0) -> float:
    """hits + kinks (w^T Q^+ w) + prior, evaluated at the smoothed states."""
    x = res.states
    c = (x[0] - x0) @ np.linalg.solve(C0, x[0] - x0)
    for s in range(len(F)):
        w = x[s + 1] - F[s] @ x[s]
        c += w @ np.linalg.pinv(Q[s], rcond=1e-12, hermitian=True) @ w
    for s in range(len(m)):
        if not np.isnan(m[s]).any():
            r = m[s] - H[s] @ x[s]
            c += r @ np.linalg.solve(V[s], r)
    return float(c)


def block_diag(blocks):
    size = sum(b.shape[0] for b in blocks)
    out = np.zeros((size, size))
    i = 0
    for b in blocks:
        out[i:i + b.shape[0], i:i + b.shape[0]] = b
        i += b.shape[0]
    return out


# ----------------------------------------------------------------------------
# 1. dense least squares
# ----------------------------------------------------------------------------

CASES = [
    (d, n, q, k)
    for d in (2, 4, 5)
    for n in (2, 3, 7, 20)
    for q in ("full", "singular", "zero", "mixed")
    for k in (1, 2)
] + [  # long tracks: every d, Q kind and k once (the dense fit is O((nd)^3))
    (2, 50, "full", 1), (2, 50, "singular", 2), (4, 50, "zero", 2), (4, 50, "mixed", 1),
    (4, 50, "singular", 1), (5, 50, "full", 2), (5, 50, "mixed", 2), (5, 50, "zero", 1),
]


@pytest.mark.parametrize("d,n,qkind,k", CASES)
def test_against_dense_least_squares(d, n, qkind, k):
    qi = ("full", "singular", "zero", "mixed").index(qkind)
    model = make_model(1000 * d + 10 * n + k + 100 * qi, n, d, k, qkind)
    res = smooth(**model)
    xs, G, chi2 = dense_lsq(**model)

    assert_rel(res.states, xs, what="smoothed states")
    for s in range(n):
        assert_rel(res.states[s], xs[s], what=f"state {s}")
        assert_rel(res.covariances[s], G[s * d:(s + 1) * d, s * d:(s + 1) * d],
                   what=f"covariance {s}")
    g = res.global_covariance()
    assert_rel(g, G, what="global covariance")
    # every element relative to its natural scale sqrt(G_ii G_jj): this makes
    # small far-off-diagonal (weakly correlated) blocks count as much as the rest
    sd = np.sqrt(np.diag(G))
    err = np.abs(g - G) / np.outer(sd, sd)
    assert err.max() <= RTOL, f"global covariance element-wise: {err.max():.3g}"
    # cross_covariance(i, j) for every pair (a sample of 300 pairs plus the
    # first/last rows and lag-one pairs for long tracks, to keep the test fast)
    if n <= 20:
        pairs = [(i, j) for i in range(n) for j in range(n)]
    else:
        rng = np.random.default_rng(n)
        pairs = [(0, j) for j in range(n)] + [(i, n - 1) for i in range(n)]
        pairs += [(i, i + 1) for i in range(n - 1)] + [(i + 1, i) for i in range(n - 1)]
        pairs += [tuple(p) for p in rng.integers(0, n, (300, 2))]
    for i, j in pairs:
        blk = G[i * d:(i + 1) * d, j * d:(j + 1) * d]
        e = np.abs(res.cross_covariance(i, j) - blk) / np.outer(
            sd[i * d:(i + 1) * d], sd[j * d:(j + 1) * d])
        assert e.max() <= RTOL, f"cross covariance ({i},{j}): {e.max():.3g}"
    assert res.chi2 == pytest.approx(chi2, rel=RTOL, abs=1e-12)
    assert full_chi2(res, **model) == pytest.approx(chi2, rel=RTOL, abs=1e-12)
    n_meas = int((~np.isnan(model["m"]).any(axis=1)).sum()) * k
    assert res.ndf == n_meas - d


@pytest.mark.parametrize("d,k", [(4, 1), (4, 2), (5, 1), (5, 2)])
def test_long_track_weak_prior_precision(d, k):
    """Numerical stress: 50 sites at dz ~ 1 (a long lever arm), Q = 0 (the
    dense truth then has only x_0 as parameters and is accurate to ~1e-14) and
    a prior 3x wider than in the other tests, so the smoothed covariance at
    site 0 is ~1e7 times smaller than the filtered one. The classical RTS
    update C + A (C^n - C^p) A^T loses ~1e-9 here through cancellation; the
    PSD-sum form used by smooth() stays at ~1e-11 (element-wise, relative to
    sqrt(G_ii G_jj))."""
    model = make_model(5 + d + k, 50, d, k, "zero", missing=0.1, length=None)
    model["C0"] = 3.0 * model["C0"]
    res = smooth(**model)
    xs, G, chi2 = dense_lsq(**model)
    sd = np.sqrt(np.diag(G))
    err = np.abs(res.global_covariance() - G) / np.outer(sd, sd)
    assert err.max() <= 5e-10, f"global covariance element-wise: {err.max():.3g}"
    assert_rel(res.states, xs, what="states")
    assert res.chi2 == pytest.approx(chi2, rel=RTOL)


def test_chi2_and_pulls_on_simulated_tracks():
    """Against the simulation itself: over 100 simulated tracks the summed
    chi2 (with the prior, n_meas dof per track) follows chi2(N) and the pulls
    r_k / sqrt(R_kk) are unit Gaussian (4-sigma bounds)."""
    chi2, dof, pulls = 0.0, 0, []
    for seed in range(100):
        model = make_model(seed, 10, 4, 2, "mixed", missing=0.1)
        res = smooth(**model)
        chi2 += res.chi2
        dof += res.ndf + 4              # the prior is a measurement: n_meas dof
        r = res.residuals()[res.measured].ravel()
        pulls.append(r / np.sqrt(np.diag(res.residual_covariance())))
    pulls = np.concatenate(pulls)
    assert abs(chi2 - dof) < 4 * np.sqrt(2 * dof), (chi2, dof)
    assert abs(pulls.mean()) < 4 / np.sqrt(pulls.size)
    assert abs(pulls.var() - 1) < 4 * np.sqrt(2 / pulls.size)


# ----------------------------------------------------------------------------
# 2. pykalman
# ----------------------------------------------------------------------------

@pytest.mark.parametrize("d,n,qkind,k", [
    (2, 2, "full", 1), (4, 7, "singular", 2), (5, 20, "full", 1),
    (4, 50, "mixed", 1), (5, 30, "zero", 2), (2, 1, "full", 1),
])
def test_against_pykalman(d, n, qkind, k):
    std = pytest.importorskip("pykalman.standard")
    from pykalman import KalmanFilter

    model = make_model(7 * n + d + k, n, d, k, qkind)
    res = smooth(**model)
    # pykalman: prior = prediction at t = 0, observation at every t (masked =
    # missing), transition_matrices[t] maps t -> t+1; offsets are zero here.
    # It inverts with pinv, so singular and zero Q need no restriction (the
    # predicted covariances stay positive definite). n = 1 takes the
    # constant-matrix path of KalmanFilter (no transitions).
    obs = np.ma.masked_invalid(model["m"])
    args = (model["F"], model["H"], model["Q"], model["V"],
            np.zeros((max(n - 1, 1), d)), np.zeros((n, k)), model["x0"], model["C0"])
    if n > 1:
        xp, Cp, _, xf, Cf = std._filter(*args, obs)
        xs, Cs, A = std._smooth(model["F"], xf, Cf, xp, Cp)
        pair = std._smooth_pair(Cs, A)            # pair[t] = cov(x_t, x_{t-1})
        assert_rel(res.predicted_states, xp, what="predicted states")
        assert_rel(res.predicted_covariances, Cp, what="predicted covariances")
        assert_rel(res.filtered_states, xf, what="filtered states")
        assert_rel(res.filtered_covariances, Cf, what="filtered covariances")
        assert_rel(res.gains, A, what="smoother gains")
        for t in range(1, n):
            assert_rel(res.cross_covariance(t, t - 1), pair[t], what=f"lag-one {t}")
            assert_rel(res.cross_covariance(t - 1, t), pair[t].T, what=f"lag-one {t}")
        kf = KalmanFilter(transition_matrices=model["F"], observation_matrices=model["H"],
                          transition_covariance=model["Q"],
                          observation_covariance=model["V"],
                          initial_state_mean=model["x0"],
                          initial_state_covariance=model["C0"])
    else:
        kf = KalmanFilter(observation_matrices=model["H"][0],
                          observation_covariance=model["V"][0],
                          initial_state_mean=model["x0"],
                          initial_state_covariance=model["C0"])
    mean, cov = kf.smooth(obs)
    assert_rel(res.states, mean, what="smoothed states")
    for t in range(n):
        assert_rel(res.covariances[t], cov[t], what=f"smoothed covariance {t}")


# ----------------------------------------------------------------------------
# 3. residual-covariance identities (theory.md section 3)
# ----------------------------------------------------------------------------

def extended_residuals(res: SmoothResult, model, kinks: bool):
    """Residuals, their covariance R and the measurement covariance Vx over
    all 'measurements' of the chi2: the prior (x_0 measured as x0 with C0),
    optionally the kinks (0 = x_{s+1} - F_s x_s measured with Q_s), and the hits.

    With every chi2 term counted as a measurement, the fit is an ordinary
    linear least-squares fit with n*d parameters, so P = R Vx^-1 is exactly
    idempotent with trace (measurements - n*d), and P r = r: no weak-prior
    limit is needed.
    """
    n, d = res.n, res.d
    G = res.global_covariance()
    blocks_H, blocks_V, r = [], [], []
    h = np.zeros((d, n * d))
    h[:, :d] = np.eye(d)
    blocks_H.append(h)
    blocks_V.append(model["C0"])
    r.append(model["x0"] - res.states[0])
    if kinks:
        for s in range(n - 1):
            h = np.zeros((d, n * d))
            h[:, s * d:(s + 1) * d] = -model["F"][s]
            h[:, (s + 1) * d:(s + 2) * d] = np.eye(d)
            blocks_H.append(h)
            blocks_V.append(model["Q"][s])
            r.append(-(res.states[s + 1] - model["F"][s] @ res.states[s]))
    hits = res.residuals()
    for s in np.flatnonzero(res.measured):
        h = np.zeros((hits.shape[1], n * d))
        h[:, s * d:(s + 1) * d] = model["H"][s]
        blocks_H.append(h)
        blocks_V.append(model["V"][s])
        r.append(hits[s])
    Hx = np.vstack(blocks_H)
    Vx = block_diag(blocks_V)
    return np.concatenate(r), Vx - Hx @ G @ Hx.T, Vx


@pytest.mark.parametrize("d,n,k", [(2, 5, 1), (4, 20, 1), (5, 20, 2), (4, 50, 2)])
def test_projection_identities_q_zero(d, n, k):
    """Q = 0, prior as d extra measurement rows: P = R V^-1 idempotent, trace
    = n_meas(hits) + d - d = n_meas, P r = r; the hit block equals
    residual_covariance()."""
    model = make_model(3 * n + d + k, n, d, k, "zero")
    res = smooth(**model)
    r, R, Vx = extended_residuals(res, model, kinks=False)
    P = R @ np.linalg.inv(Vx)
    n_meas = res.measured_sites().size
    assert_rel(P @ P, P, rtol=1e-9, what="P idempotent")
    assert np.trace(P) == pytest.approx(n_meas, abs=1e-9 * n_meas)
    assert_rel(P @ r, r, rtol=1e-9, what="P r = r")
    assert_rel(res.residual_covariance(), R[d:, d:], rtol=1e-12, what="hit block of R")


@pytest.mark.parametrize("d,n,k", [(2, 5, 1), (4, 20, 2), (5, 30, 1)])
def test_projection_identities_with_kinks(d, n, k):
    """Full-rank Q, prior and kinks as pseudo-measurements: P idempotent with
    trace = n_meas + d + (n-1)d - nd = n_meas and P r = r. This checks the
    whole global covariance in the presence of process noise."""
    model = make_model(5 * n + d + k, n, d, k, "full")
    res = smooth(**model)
    r, R, Vx = extended_residuals(res, model, kinks=True)
    P = R @ np.linalg.inv(Vx)
    n_meas = res.measured_sites().size
    assert_rel(P @ P, P, rtol=1e-9, what="P idempotent")
    assert np.trace(P) == pytest.approx(n_meas, abs=1e-9 * n_meas)
    assert_rel(P @ r, r, rtol=1e-9, what="P r = r")


def test_projection_identities_weak_prior():
    """Hits only, with a weak prior C0 = 1e6 * 1 instead of the prior rows:
    the identities (trace = n_meas - d) then hold only up to O(C_fit / C0)
    ~ 1e-9 (the infinite-prior limit), and the covariance-form filter adds
    round-off of order eps * C0 / V (~1e-7 here, ~1e-5 with C0 = 1e8), hence
    the loose tolerance. The rigorous versions are the two tests above."""
    model = make_model(11, 20, 4, 1, "zero", missing=0.0)
    model["C0"] = 1e6 * np.eye(4)
    res = smooth(**model)
    R = res.residual_covariance()
    Vinv = block_diag([np.linalg.inv(model["V"][s]) for s in np.flatnonzero(res.measured)])
    P = R @ Vinv
    r = res.residuals()[res.measured].ravel()
    assert_rel(P @ P, P, rtol=1e-5, what="P idempotent (weak prior)")
    assert np.trace(P) == pytest.approx(res.ndf, abs=1e-5)
    assert_rel(P @ r, r, rtol=1e-5, what="P r = r (weak prior)")


@pytest.mark.parametrize("seed", range(20))
def test_hch_over_v_between_0_and_1(seed):
    rng = np.random.default_rng(seed)
    d, k = int(rng.choice([2, 4, 5])), int(rng.choice([1, 2]))
    model = make_model(seed, int(rng.integers(2, 30)), d, k, "mixed")
    res = smooth(**model)
    R = res.residual_covariance()
    V = block_diag([model["V"][s] for s in np.flatnonzero(res.measured)])
    hch = V - R
    ratio = np.diag(hch) / np.diag(V)
    assert np.all(ratio >= -1e-12) and np.all(ratio <= 1 + 1e-12), ratio
    assert np.linalg.eigvalsh(R).min() >= -1e-12 * np.abs(R).max()   # R is a covariance


# ----------------------------------------------------------------------------
# API consistency
# ----------------------------------------------------------------------------

def test_api_consistency():
    model = make_model(42, 12, 4, 2, "mixed", missing=0.3)
    model["m"][3] = np.nan
    model["H"][3] = np.nan                 # ignored at an unmeasured site
    model["V"][3] = np.nan
    res = smooth(**model)
    n, d = 12, 4
    assert res.states.shape == (n, d) and res.covariances.shape == (n, d, d)
    assert res.gains.shape == (n - 1, d, d)
    for a in (res.predicted_states, res.filtered_states):
        assert a.shape == (n, d)
    for a in (res.predicted_covariances, res.filtered_covariances):
        assert a.shape == (n, d, d)
    np.testing.assert_array_equal(res.predicted_states[0], model["x0"])
    np.testing.assert_array_equal(res.predicted_covariances[0], model["C0"])
    np.testing.assert_allclose(res.states[-1], res.filtered_states[-1])
    for s in range(n - 1):   # A_s = C_s F_s^T (C_{s+1}^s)^-1
        A = res.filtered_covariances[s] @ model["F"][s].T @ np.linalg.inv(
            res.predicted_covariances[s + 1])
        assert_rel(res.gains[s], A, rtol=1e-10, what=f"gain {s}")
    g = res.global_covariance()
    np.testing.assert_array_equal(g, g.T)
    for i in range(n):
        for j in range(n):
            np.testing.assert_allclose(res.cross_covariance(i, j),
                                       g[i * d:(i + 1) * d, j * d:(j + 1) * d],
                                       rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(res.cross_covariance(-1, 0), res.cross_covariance(n - 1, 0))
    with pytest.raises(IndexError):
        res.cross_covariance(0, n)
    r = res.residuals()
    assert np.isnan(r[3]).all()
    assert np.array_equal(np.isnan(r).all(axis=1), ~res.measured)
    sites = res.measured_sites()
    assert np.array_equal(sites, np.repeat(np.flatnonzero(res.measured), 2))
    R = res.residual_covariance()
    assert R.shape == (sites.size, sites.size)
    # R from the full global covariance
    Hbig = np.zeros((sites.size, n * d))
    for row, s in enumerate(np.flatnonzero(res.measured)):
        Hbig[2 * row:2 * row + 2, s * d:(s + 1) * d] = model["H"][s]
    V = block_diag([model["V"][s] for s in np.flatnonzero(res.measured)])
    assert_rel(R, V - Hbig @ g @ Hbig.T, rtol=1e-12, what="R")


def test_single_site_and_no_measurements():
    rng = np.random.default_rng(3)
    d = 3
    x0, C0 = rng.standard_normal(d), np.diag([1.0, 2.0, 3.0])
    H, V, m = rng.standard_normal((1, 1, d)), np.array([[[0.5]]]), np.array([[0.7]])
    res = smooth(np.zeros((0, d, d)), np.zeros((0, d, d)), H, V, m, x0, C0)
    # a single measurement update
    S = V[0] + H[0] @ C0 @ H[0].T
    K = C0 @ H[0].T @ np.linalg.inv(S)
    np.testing.assert_allclose(res.states[0], x0 + K @ (m[0] - H[0] @ x0), rtol=1e-13)
    np.testing.assert_allclose(res.covariances[0], C0 - K @ H[0] @ C0, rtol=1e-12, atol=1e-15)
    assert res.global_covariance().shape == (d, d) and res.ndf == 1 - d
    # nothing measured: pure propagation of the prior, chi2 = 0
    model = make_model(5, 6, 4, 1, "full")
    model["m"][:] = np.nan
    res = smooth(**model)
    assert res.chi2 == 0.0 and res.ndf == -4
    np.testing.assert_allclose(res.states, res.predicted_states, rtol=1e-12)
    np.testing.assert_allclose(res.covariances, res.predicted_covariances, rtol=1e-12)
    assert res.residual_covariance().shape == (0, 0)


# ----------------------------------------------------------------------------
# 4. bad input
# ----------------------------------------------------------------------------

def _bad(mutate):
    model = make_model(9, 5, 4, 1, "singular", missing=0.0)
    mutate(model)
    return model


def _set(name, index, value):
    def f(model):
        model[name] = np.array(model[name], dtype=float)
        model[name][index] = value
    return f


def _replace(name, value):
    def f(model):
        model[name] = value(model) if callable(value) else value
    return f


BAD = [
    ("x0 2-d", _replace("x0", lambda mo: np.zeros((4, 1))), ["x0"]),
    ("H 2-d", _replace("H", lambda mo: mo["H"][:, 0]), ["H", "(n, k, d)"]),
    ("no sites", lambda mo: mo.update(F=np.zeros((0, 4, 4)), Q=np.zeros((0, 4, 4)),
                                      H=np.zeros((0, 1, 4)), V=np.zeros((0, 1, 1)),
                                      m=np.zeros((0, 1)),), ["n >= 1"]),
    ("H wrong d", _replace("H", lambda mo: mo["H"][:, :, :3]), ["H", "shape"]),
    ("V wrong", _replace("V", lambda mo: mo["V"][:4]), ["V", "shape"]),
    ("m wrong", _replace("m", lambda mo: mo["m"][:, 0]), ["m", "shape"]),
    ("F wrong", _replace("F", lambda mo: mo["F"][:3]), ["F", "(n-1, d, d)"]),
    ("Q wrong", _replace("Q", lambda mo: mo["Q"][:, :3, :3]), ["Q", "shape"]),
    ("C0 wrong", _replace("C0", np.eye(3)), ["C0", "shape"]),
    ("x0 nan", _set("x0", 1, np.nan), ["x0", "non-finite"]),
    ("C0 inf", _set("C0", (0, 0), np.inf), ["C0", "non-finite"]),
    ("C0 not pd", _set("C0", (0, 0), -1.0), ["C0", "positive definite"]),
    ("C0 asym", _set("C0", (0, 1), 0.3), ["C0", "symmetric"]),
    ("F nan", _set("F", (2, 0, 1), np.nan), ["F[2]", "site 2", "non-finite"]),
    ("Q inf", _set("Q", (1, 0, 0), np.inf), ["Q[1]", "site 1", "non-finite"]),
    ("Q not psd", _set("Q", (3, 0, 0), -1.0), ["Q[3]", "site 3", "semi-definite"]),
    ("Q asym", _set("Q", (0, 0, 1), 1e-3), ["Q[0]", "site 0", "symmetric"]),
    ("H nan", _set("H", (4, 0, 2), np.nan), ["H[4]", "site 4", "non-finite"]),
    ("V nan", _set("V", (2, 0, 0), np.nan), ["V[2]", "site 2", "non-finite"]),
    ("V not pd", _set("V", (1, 0, 0), 0.0), ["V[1]", "site 1", "positive definite"]),
    ("m inf", _set("m", (3, 0), np.inf), ["m[3]", "site 3", "infinite"]),
    ("complex", _replace("F", lambda mo: mo["F"] + 0j), ["F", "complex"]),
    ("strings", _replace("x0", ["a", "b", "c", "d"]), ["x0", "float64"]),
    ("singular F", lambda mo: mo.update(F=np.zeros_like(mo["F"]), Q=np.zeros_like(mo["Q"])),
     ["site 1", "F[0]", "singular"]),
]


@pytest.mark.parametrize("label,mutate,words", BAD, ids=[b[0] for b in BAD])
def test_bad_input(label, mutate, words):
    model = _bad(mutate)
    with pytest.raises(InputError) as exc:
        smooth(**model)
    msg = str(exc.value)
    for w in words:
        assert w in msg, f"{label}: {w!r} not in {msg!r}"


def test_partly_nan_measurement_row():
    model = make_model(9, 5, 4, 2, "full", missing=0.0)
    model["m"][2, 1] = np.nan
    with pytest.raises(InputError, match=r"m\[2\].*site 2.*partly NaN"):
        smooth(**model)
    model["m"][2, 0] = np.nan                # a whole NaN row is fine
    smooth(**model)


def test_input_error_is_value_error():
    assert issubclass(InputError, ValueError)
