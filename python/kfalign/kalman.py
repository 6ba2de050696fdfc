"""Linear-Gaussian Kalman filter, RTS smoother and the global covariance matrix.

Plain-numpy reference implementation of the track fit of Hulsbergen,
NIM A 600 (2009) 471 (see shared theory.md, sections 2-3). A track is a chain
of sites s = 0..n-1 with state x_s (dimension d):

    transport     x_{s+1} = F_s x_s + w_s,      cov(w_s) = Q_s  (may be singular)
    measurement   m_s     = H_s x_s + eps_s,    cov(eps_s) = V_s
    prior         x_0 ~ N(x0, C0)               (a measurement of x_0)

The filter runs forward (prediction + Joseph-form update), the
Rauch-Tung-Striebel smoother runs backward with the gains
A_s = C_s F_s^T (C_{s+1}^s)^-1 (its covariance update also written as a sum of
positive semi-definite terms). The smoothed states are jointly Gaussian;
their covariance ("global covariance") has the blocks

    C_ss = C_s^n,    C_ij = A_i C_{i+1,j} = A_i ... A_{j-1} C_j^n  (i < j),
    C_ji = C_ij^T,

from which the covariance of the hit residuals follows,
R_kl = V_k delta_kl - H_k C_kl H_l^T.

Only numpy is used; loops over sites keep the code close to the formulas.
"""
from __future__ import annotations

import operator

import numpy as np

from .errors import InputError

__all__ = ["smooth", "SmoothResult"]

#: relative tolerance of the symmetry checks of V, C0 and Q
_SYM_RTOL = 1e-9
#: relative tolerance on negative eigenvalues of Q (positive semi-definiteness)
_PSD_RTOL = 1e-10


def _sym(a: np.ndarray) -> np.ndarray:
    """Symmetric part of a square matrix (or of a stack of them)."""
    return 0.5 * (a + np.swapaxes(a, -1, -2))


# ----------------------------------------------------------------------------
# input validation
# ----------------------------------------------------------------------------

def _as_float(name: str, a) -> np.ndarray:
    """Convert to a float64 array, refusing complex and non-numeric input."""
    if np.iscomplexobj(a):
        raise InputError(f"{name} must be real, got a complex array")
    try:
        return np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} cannot be converted to a float64 array: {exc}") from None


def _check_shape(name: str, a: np.ndarray, shape: tuple, meaning: str) -> None:
    if a.shape != shape:
        raise InputError(f"{name} has shape {a.shape}, expected {shape} {meaning}")


def _check_finite(name: str, a: np.ndarray, what: str, sites) -> None:
    """Every matrix a[s] for s in sites must be finite."""
    for s in sites:
        if not np.all(np.isfinite(a[s])):
            raise InputError(f"{name}[{s}] ({what} at site {s}) contains non-finite values")


def _check_symmetric(label: str, a: np.ndarray) -> None:
    scale = np.max(np.abs(a)) if a.size else 0.0
    if np.max(np.abs(a - a.T), initial=0.0) > _SYM_RTOL * scale:
        raise InputError(f"{label} is not symmetric")


def _check_pd(label: str, a: np.ndarray) -> None:
    """Symmetric positive definite (Cholesky must succeed)."""
    _check_symmetric(label, a)
    try:
        np.linalg.cholesky(_sym(a))
    except np.linalg.LinAlgError:
        raise InputError(f"{label} is not positive definite") from None


def _check_psd(label: str, a: np.ndarray) -> None:
    """Symmetric positive semi-definite (smallest eigenvalue >= -tol * largest)."""
    _check_symmetric(label, a)
    ev = np.linalg.eigvalsh(_sym(a))
    if ev.size and ev[0] < -_PSD_RTOL * max(np.max(np.abs(ev)), np.finfo(float).tiny):
        raise InputError(
            f"{label} is not positive semi-definite (smallest eigenvalue {ev[0]:.3g})"
        )


def _validate(F, Q, H, V, m, x0, C0):
    F, Q, H, V, m, x0, C0 = (
        _as_float(name, a)
        for name, a in zip(("F", "Q", "H", "V", "m", "x0", "C0"), (F, Q, H, V, m, x0, C0))
    )
    if x0.ndim != 1 or x0.shape[0] < 1:
        raise InputError(f"x0 must be a non-empty vector (d,), got shape {x0.shape}")
    d = x0.shape[0]
    if H.ndim != 3:
        raise InputError(f"H must have shape (n, k, d), got shape {H.shape}")
    n, k = H.shape[0], H.shape[1]
    if n < 1:
        raise InputError("H has no sites: a track needs n >= 1 sites")
    if k < 1:
        raise InputError(f"H has shape {H.shape}: the measurement dimension k must be >= 1")
    _check_shape("H", H, (n, k, d), "(n, k, d) with d = len(x0)")
    _check_shape("V", V, (n, k, k), "(n, k, k)")
    _check_shape("m", m, (n, k), "(n, k)")
    _check_shape("F", F, (n - 1, d, d), "(n-1, d, d)")
    _check_shape("Q", Q, (n - 1, d, d), "(n-1, d, d)")
    _check_shape("C0", C0, (d, d), "(d, d)")

    if not np.all(np.isfinite(x0)):
        raise InputError("x0 (prior state at site 0) contains non-finite values")
    if not np.all(np.isfinite(C0)):
        raise InputError("C0 (prior covariance at site 0) contains non-finite values")
    _check_pd("C0 (prior covariance at site 0)", C0)

    _check_finite("F", F, "transport to the next site", range(n - 1))
    _check_finite("Q", Q, "process-noise covariance", range(n - 1))
    for s in range(n - 1):
        _check_psd(f"Q[{s}] (process-noise covariance at site {s})", Q[s])

    nan = np.isnan(m)
    measured = ~nan.any(axis=1)
    for s in range(n):
        if nan[s].any() and not nan[s].all():
            raise InputError(
                f"m[{s}] (measurement at site {s}) is partly NaN: a row must be "
                "all finite (measured) or all NaN (no measurement)"
            )
        if measured[s] and not np.all(np.isfinite(m[s])):
            raise InputError(f"m[{s}] (measurement at site {s}) contains infinite values")
    sites = np.flatnonzero(measured)
    # H and V of unmeasured sites are ignored (they may hold anything, NaN too)
    _check_finite("H", H, "measurement matrix", sites)
    _check_finite("V", V, "measurement covariance", sites)
    for s in sites:
        _check_pd(f"V[{s}] (measurement covariance at site {s})", V[s])

    return F, _sym(Q), H, _sym(V), m, x0, _sym(C0), measured


# ----------------------------------------------------------------------------
# the fit
# ----------------------------------------------------------------------------

class SmoothResult:
    """Output of :func:`smooth`: filtered, predicted and smoothed states and the
    global covariance of the smoothed states.

    Arrays (site index first): ``states`` (n,d), ``covariances`` (n,d,d),
    ``gains`` (n-1,d,d), ``predicted_states``/``predicted_covariances`` and
    ``filtered_states``/``filtered_covariances`` (n,...) (the prediction at
    site 0 is the prior); ``measured`` (n,) bool; scalars ``chi2`` and ``ndf``.
    """

    def __init__(self, *, F, H, V, m, measured, predicted_states, predicted_covariances,
                 filtered_states, filtered_covariances, states, covariances, gains,
                 chi2, ndf):
        self.F = F
        self.H = H
        self.V = V
        self.m = m
        self.measured = measured
        self.predicted_states = predicted_states
        self.predicted_covariances = predicted_covariances
        self.filtered_states = filtered_states
        self.filtered_covariances = filtered_covariances
        self.states = states
        self.covariances = covariances
        self.gains = gains
        self.chi2 = chi2
        self.ndf = ndf

    @property
    def n(self) -> int:
        """Number of sites."""
        return self.states.shape[0]

    @property
    def d(self) -> int:
        """State dimension."""
        return self.states.shape[1]

    def _site(self, i) -> int:
        i = operator.index(i)
        if i < 0:
            i += self.n
        if not 0 <= i < self.n:
            raise IndexError(f"site index out of range for a track with {self.n} sites")
        return i

    def cross_covariance(self, i, j) -> np.ndarray:
        """cov(x_i^n, x_j^n), (d,d): A_i A_{i+1} ... A_{j-1} C_j^n for i < j,
        the transpose of cov(x_j, x_i) for i > j, the smoothed covariance for i = j."""
        i, j = self._site(i), self._site(j)
        if i > j:
            return self.cross_covariance(j, i).T
        c = self.covariances[j].copy()
        for s in range(j - 1, i - 1, -1):
            c = self.gains[s] @ c
        return c

    def global_covariance(self) -> np.ndarray:
        """Joint covariance of all smoothed states, (n*d, n*d), block (i,j) =
        cov(x_i, x_j). Built column by column with C_ij = A_i C_{i+1,j}:
        O(n^2) products of d x d matrices."""
        n, d = self.n, self.d
        g = np.empty((n * d, n * d))
        for j in range(n):
            c = self.covariances[j]
            g[j * d:(j + 1) * d, j * d:(j + 1) * d] = c
            for i in range(j - 1, -1, -1):
                c = self.gains[i] @ c
                g[i * d:(i + 1) * d, j * d:(j + 1) * d] = c
                g[j * d:(j + 1) * d, i * d:(i + 1) * d] = c.T
        return g

    def residuals(self) -> np.ndarray:
        """Smoothed residuals m_s - H_s x_s^n, (n,k); NaN rows at unmeasured sites."""
        r = np.full(self.m.shape, np.nan)
        for s in np.flatnonzero(self.measured):
            r[s] = self.m[s] - self.H[s] @ self.states[s]
        return r

    def measured_sites(self) -> np.ndarray:
        """Site index of each row of :meth:`residual_covariance` (and of the
        measured coordinates stacked in site order), shape (n_meas,)."""
        k = self.m.shape[1]
        return np.repeat(np.flatnonzero(self.measured), k)

    def residual_covariance(self) -> np.ndarray:
        """Covariance of the smoothed residuals over all measured coordinates,
        R_kl = V_k delta_kl - H_k C_kl H_l^T, (n_meas, n_meas), rows ordered as
        :meth:`measured_sites`.

        For each measured column site l the d x k block C_il H_l^T is carried
        down to i = 0 with C_il H_l^T = A_i (C_{i+1,l} H_l^T), so the cost is
        O(n^2) products of d x d by d x k matrices (no full global covariance)."""
        sites = np.flatnonzero(self.measured)
        k = self.m.shape[1]
        row = {s: r for r, s in enumerate(sites)}
        R = np.empty((sites.size * k, sites.size * k))
        for b, l in enumerate(sites):
            cols = slice(b * k, (b + 1) * k)
            c = self.covariances[l] @ self.H[l].T          # C_ll H_l^T
            R[cols, cols] = _sym(self.V[l] - self.H[l] @ c)
            for i in range(l - 1, -1, -1):
                c = self.gains[i] @ c                      # C_il H_l^T
                if i in row:
                    a = row[i]
                    blk = -self.H[i] @ c
                    R[a * k:(a + 1) * k, cols] = blk
                    R[cols, a * k:(a + 1) * k] = blk.T
        return R


def smooth(F, Q, H, V, m, x0, C0) -> SmoothResult:
    """Kalman filter + RTS smoother of a linear-Gaussian chain of n sites.

    Parameters (float64 arrays)
    ---------------------------
    F : (n-1, d, d)  transport from site s to s+1, x_{s+1} = F_s x_s + w_s
    Q : (n-1, d, d)  covariance of w_s (symmetric positive semi-definite;
                     singular, e.g. scattering on the slopes only, or zero)
    H : (n, k, d)    measurement matrices, m_s = H_s x_s + eps_s
    V : (n, k, k)    measurement covariances (positive definite)
    m : (n, k)       measurements; a row of NaN = no measurement at that site
                     (H and V of such a site are ignored)
    x0, C0 : (d,), (d, d)  prior of x_0, used as a measurement of x_0

    Returns a :class:`SmoothResult`. ``chi2`` is the sum over measured sites of
    the predicted-residual chi2 r^T S^-1 r, which equals the minimum of the
    full chi2 (hits + kinks w^T Q^-1 w + prior); ``ndf`` = measured
    coordinates - d (the prior is counted as an uninformative seed).

    Numerics: covariance form throughout (Joseph update, PSD-sum smoother
    update), so a very wide prior costs precision, about eps * C0 / V
    relative (C0 = 1e8 with V ~ 1e-2 leaves ~1e-5): make the seed wide enough
    to be uninformative, not wider.

    Raises :class:`kfalign.errors.InputError` for inconsistent shapes,
    non-finite values, partly-NaN measurement rows, V or C0 not positive
    definite, or Q not positive semi-definite; and when a predicted covariance
    is singular (then the smoother gain does not exist: F is singular).
    """
    F, Q, H, V, m, x0, C0, measured = _validate(F, Q, H, V, m, x0, C0)
    n, k, d = H.shape
    eye = np.eye(d)

    xp = np.empty((n, d))
    Cp = np.empty((n, d, d))
    xf = np.empty((n, d))
    Cf = np.empty((n, d, d))
    chi2 = 0.0

    # forward filter
    for s in range(n):
        if s == 0:
            xp[0], Cp[0] = x0, C0
        else:
            xp[s] = F[s - 1] @ xf[s - 1]
            Cp[s] = _sym(F[s - 1] @ Cf[s - 1] @ F[s - 1].T + Q[s - 1])
            try:        # the smoother gain needs (C_s^{s-1})^-1
                np.linalg.cholesky(Cp[s])
            except np.linalg.LinAlgError:
                raise InputError(
                    f"predicted covariance at site {s} is not positive definite: "
                    f"the smoother gain does not exist (is F[{s - 1}] singular?)"
                ) from None
        if not measured[s]:
            xf[s], Cf[s] = xp[s], Cp[s]
            continue
        Hs = H[s]
        r = m[s] - Hs @ xp[s]                          # predicted residual
        S = _sym(V[s] + Hs @ Cp[s] @ Hs.T)             # its covariance
        K = np.linalg.solve(S, Hs @ Cp[s]).T           # C H^T S^-1 (S, C symmetric)
        xf[s] = xp[s] + K @ r
        IKH = eye - K @ Hs                             # Joseph form:
        Cf[s] = _sym(IKH @ Cp[s] @ IKH.T + K @ V[s] @ K.T)   # (1-KH)C(1-KH)^T + KVK^T
        chi2 += float(r @ np.linalg.solve(S, r))

    # backward RTS smoother
    xs = np.empty((n, d))
    Cs = np.empty((n, d, d))
    A = np.empty((n - 1, d, d))
    xs[-1], Cs[-1] = xf[-1], Cf[-1]
    for s in range(n - 2, -1, -1):
        # A = C_s F^T (C_{s+1}^s)^-1  <=>  A^T = (C_{s+1}^s)^-1 F C_s
        A[s] = np.linalg.solve(Cp[s + 1], F[s] @ Cf[s]).T
        xs[s] = xf[s] + A[s] @ (xs[s + 1] - xp[s + 1])
        # C_s^n = C_s + A (C_{s+1}^n - C_{s+1}^s) A^T, written as a sum of
        # positive semi-definite terms (using C_s - A C_{s+1}^s A^T = (1 - AF) C_s):
        #   C_s^n = (1 - AF) C_s (1 - AF)^T + A Q_s A^T + A C_{s+1}^n A^T.
        # This avoids the cancellation of the classical form when C_s^n << C_s
        # (e.g. a weak prior at site 0), much like the Joseph form of the filter.
        IAF = eye - A[s] @ F[s]
        Cs[s] = _sym(IAF @ Cf[s] @ IAF.T + A[s] @ (Q[s] + Cs[s + 1]) @ A[s].T)

    return SmoothResult(
        F=F, H=H, V=V, m=m, measured=measured,
        predicted_states=xp, predicted_covariances=Cp,
        filtered_states=xf, filtered_covariances=Cf,
        states=xs, covariances=Cs, gains=A,
        chi2=chi2, ndf=int(measured.sum()) * k - d,
    )
