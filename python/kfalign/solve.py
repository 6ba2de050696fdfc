"""Solve the alignment normal equations: Newton step, constraints, eigen-analysis.

Theory: shared theory.md sections 4-5 (Hulsbergen, NIM A 600 (2009) 471).
The accumulated half-derivatives of the total chi2 with respect to the free
alignment parameters alpha (n of them),

    b = sum D^T V^-1 r,      M = sum D^T V^-1 R V^-1 D,

define the quadratic model chi2(alpha0 + delta) = chi2_0 + 2 b.delta + delta^T M delta.
:func:`solve` minimises it, optionally

- with Lagrange constraints ``row . (alpha0 + delta) = value``: the bordered
  system [[M, G^T], [G, 0]] [delta; lambda] = [-b; g - G alpha0], whose inverse's
  top-left n x n block is the covariance of alpha;
- with survey penalties ((alpha0 + delta)_i - value)^2 / sigma^2 added to chi2;
- with an eigenvalue cut: modes of the (constrained, preconditioned) matrix
  below the cut are dropped, delta = -sum_kept z_k (z_k.b) / w_k.

Preconditioning scales the parameters by s = 1/sqrt(diag M) (1 where the
diagonal is 0): u = delta / s, M_s = S M S, b_s = S b, G_s = G S. The solution is
mathematically unchanged; the eigen-analysis (and hence the zero-mode test and
the eigenvalue cut) is done on the preconditioned matrix.

Only numpy.linalg (eigh, solve, qr, lstsq) is used: the runtime dependencies of
kfalign stay numpy-only.
"""
from __future__ import annotations

import functools
import itertools
import operator
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from .errors import InputError

__all__ = [
    "Constraint",
    "Survey",
    "Solution",
    "solve",
    "UnconstrainedModesError",
    "SolveError",
]

#: relative tolerance of the symmetry check of M
_SYM_RTOL = 1e-8
#: a unit-normalised constraint row whose distance to the span of the previous
#: rows is below this is linearly dependent on them
_DEP_TOL = 1e-9
#: relative tolerance on the value of a dependent constraint (consistent vs contradictory)
_VAL_RTOL = 1e-8
#: relative tolerance on negative diagonal elements of the covariance (rounding)
_NEG_VAR_RTOL = 1e-9
#: an eigenvalue below -this * max eigenvalue means M is not positive semi-definite
_NEG_GROSS_RTOL = 1e-4
#: the unscaled spectrum is computed only up to this many free parameters
_UNSCALED_SPECTRUM_MAX_N = 3000
#: a named global mode (or combination) matches when its overlap reaches this
_MATCH_GOOD = 0.95
#: overlaps below this are not listed in a weak mode's description (they round to 0.0x)
_OVERLAP_SHOWN = 0.05


# ----------------------------------------------------------------------------
# public types
# ----------------------------------------------------------------------------

class UnconstrainedModesError(InputError):
    """M has (numerically) zero eigenvalues in the subspace allowed by the constraints.

    Attributes: ``modes`` (list of human-readable descriptions, one per mode),
    ``eigenvalues`` (their eigenvalues, preconditioned scaling), ``vectors``
    (n x k, unit vectors in parameter space), ``matches`` (per mode the matched
    named global modes, possibly empty).
    """

    def __init__(self, message: str, modes: list[str], eigenvalues: np.ndarray,
                 vectors: np.ndarray, matches: list[list[str]]):
        super().__init__(message)
        self.modes = modes
        self.eigenvalues = eigenvalues
        self.vectors = vectors
        self.matches = matches


class SolveError(InputError):
    """The solution could not be computed reliably (non-finite or failed factorisation)."""


@dataclass
class Constraint:
    """Lagrange constraint ``row . (alpha0 + delta) = value`` on the total alpha."""

    name: str
    row: np.ndarray
    value: float = 0.0
    mode: str = ""           # the global mode it constrains (Tx, ..., Szz), when it is one
    members: tuple = ()      # the alignables of the mode's set


@dataclass
class Survey:
    """Survey penalty ((alpha0 + delta)_i - value)^2 / sigma^2 with i = ``param_index``."""

    param_index: int
    value: float
    sigma: float


@dataclass
class Solution:
    """Result of :func:`solve`.

    delta:        the step (n,); the new parameters are alpha0 + delta
    covariance:   covariance of alpha (n, n)
    errors:       sqrt(diag(covariance))
    delta_chi2:   the expected chi2 decrease chi2(alpha0) - chi2(alpha0 + delta) of the
                  quadratic model (survey terms included); equals -b.delta when alpha0
                  satisfies the constraints
    eigenvalues:  ascending eigenvalues w_k of the constrained-subspace matrix Z^T M Z
                  (preconditioned scaling when ``precondition``; M itself without
                  constraints); length n - n_constraints
    eigenvectors: (n, len(eigenvalues)); column k is mode k as a unit vector in
                  parameter (delta) space (largest component positive). With
                  preconditioning the columns are not mutually orthogonal.
    eigenvalues_unscaled: the same spectrum without preconditioning (None if not
                  computed: n too large)
    mode_chi2:    (z_k.b)^2 / w_k per mode, b the reduced gradient (constraint offset
                  included); 0 where w_k <= 0
    weak_modes:   descriptions of the lowest modes (``n_weak`` of them)
    dropped_modes: descriptions of the modes dropped by the eigenvalue cut
    dropped_mode_indices: their indices into ``eigenvalues``
    n_free:       n - independent constraints - dropped modes
    n_constraints: number of independent (kept) constraints
    lagrange_multipliers: (number of constraints given,) in the order given; 0 for
                  redundant (dropped) constraints
    redundant_constraints: names of the constraints dropped as redundant
    notes:        remarks (redundant constraints, dropped modes, scaling)
    params:       the parameter names "alignable.dof"
    errors_computed: which errors were computed: "all", "selected" (the others NaN) or
                  "none" (all NaN; the sparse solvers' choice ``errors``)
    error_blocks: sparse solver: {alignable: (dof names, covariance block)} for the
                  alignables whose errors were computed (the diagonal blocks of M^-1)
    steps:        sparse solver: {"assemble" | "order" | "factor" | "solve" | "errors":
                  (start, end)} in time.perf_counter() seconds (for benchmarks)
    """

    delta: np.ndarray
    covariance: np.ndarray
    errors: np.ndarray
    delta_chi2: float
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    mode_chi2: np.ndarray
    weak_modes: list[str]
    dropped_modes: list[str]
    dropped_mode_indices: list[int]
    n_free: int
    n_constraints: int
    lagrange_multipliers: np.ndarray
    redundant_constraints: list[str]
    notes: list[str] = field(default_factory=list)
    params: list[str] = field(default_factory=list)
    eigenvalues_unscaled: np.ndarray | None = None
    errors_computed: str = "all"
    error_blocks: dict = field(default_factory=dict)
    steps: dict = field(default_factory=dict)  # sparse solver: step -> (start, end), time.perf_counter()

    @property
    def max_mode_chi2(self) -> float:
        """The largest single-mode chi2 (a convergence criterion)."""
        return float(np.max(self.mode_chi2)) if self.mode_chi2.size else 0.0


# ----------------------------------------------------------------------------
# input validation
# ----------------------------------------------------------------------------

def _param_names(params, n: int) -> list[str]:
    try:
        plist = list(params)
    except TypeError:
        raise InputError("params must be a list of (alignable, dof) pairs") from None
    if len(plist) != n:
        raise InputError(f"params has {len(plist)} entries but M is {n} x {n}")
    names = []
    for i, p in enumerate(plist):
        if isinstance(p, str) or not hasattr(p, "__len__") or len(p) != 2:
            raise InputError(f"params[{i}] = {p!r} is not an (alignable, dof) pair")
        names.append(f"{p[0]}.{p[1]}")
    seen: dict[str, int] = {}
    for i, nm in enumerate(names):
        if nm in seen:
            raise InputError(f"parameter {nm} appears twice in params (entries {seen[nm]} and {i})")
        seen[nm] = i
    return names


def _finite_array(x, what: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.array(x, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{what} is not numeric") from None
    if a.shape != shape:
        raise InputError(f"{what} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise InputError(f"{what} has a non-finite entry at index {tuple(int(i) for i in bad)}")
    return a


def _finite_scalar(x, what: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise InputError(f"{what} is not a number: {x!r}") from None
    if not np.isfinite(v):
        raise InputError(f"{what} is not finite: {v}")
    return v


def _check_matrix(M) -> np.ndarray:
    try:
        M = np.array(M, dtype=float)
    except (TypeError, ValueError):
        raise InputError("M is not numeric") from None
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise InputError(f"M must be a square matrix, got shape {M.shape}")
    if M.shape[0] == 0:
        raise InputError("M is empty: there are no alignment parameters to solve for")
    if not np.all(np.isfinite(M)):
        i, j = np.argwhere(~np.isfinite(M))[0]
        raise InputError(f"M has a non-finite entry at ({i}, {j})")
    scale = np.max(np.abs(M))
    asym = np.max(np.abs(M - M.T))
    if asym > _SYM_RTOL * scale:
        raise InputError(f"M is not symmetric (max |M - M^T| = {asym:.3g}, max |M| = {scale:.3g})")
    diag = np.diag(M)
    if np.any(diag < 0):
        i = int(np.argmin(diag))
        raise InputError(f"M is not positive semi-definite: diagonal element {i} is {diag[i]:.3g} < 0")
    return 0.5 * (M + M.T)


# ----------------------------------------------------------------------------
# constraints
# ----------------------------------------------------------------------------

def _prepare_constraints(constraints, n: int, alpha0: np.ndarray):
    """Validate constraints; drop consistent redundant ones.

    Returns (G_kept (c, n), g_kept (c,), kept indices into the given order,
    redundant names, notes, number of constraints given).
    """
    clist = list(constraints)
    rows, values, cnames = [], [], []
    for k, c in enumerate(clist):
        cname = getattr(c, "name", None)
        if cname is None or not hasattr(c, "row"):
            raise InputError(f"constraint {k} is not a Constraint(name, row, value): {c!r}")
        cname = str(cname)
        row = _finite_array(c.row, f"constraint '{cname}' row", (n,))
        value = _finite_scalar(getattr(c, "value", 0.0), f"constraint '{cname}' value")
        rows.append(row)
        values.append(value)
        cnames.append(cname)

    # zero rows: a constraint on nothing
    norms = [float(np.linalg.norm(r)) for r in rows]
    big = max(norms, default=0.0)
    for k, nrm in enumerate(norms):
        if nrm == 0.0 or nrm <= 1e-14 * big:
            raise InputError(
                f"constraint '{cnames[k]}' has an all-zero row: it constrains none of the "
                f"{n} free parameters (is its alignable fixed or not in the alignment?)")

    alpha_scale = float(np.max(np.abs(alpha0))) if alpha0.size else 0.0
    kept: list[int] = []
    khat: list[np.ndarray] = []   # unit-normalised kept rows
    kval: list[float] = []        # their normalised values
    redundant: list[str] = []
    notes: list[str] = []
    for k in range(len(rows)):
        rhat = rows[k] / norms[k]
        vhat = values[k] / norms[k]
        if khat:
            K = np.array(khat)                       # (c, n)
            coef, *_ = np.linalg.lstsq(K.T, rhat, rcond=None)
            resid = float(np.linalg.norm(K.T @ coef - rhat))
            if resid <= _DEP_TOL:
                implied = float(coef @ np.array(kval))
                scale = max(abs(vhat), float(np.sum(np.abs(coef * np.array(kval)))), alpha_scale)
                on = [cnames[kept[j]] for j in range(len(kept)) if abs(coef[j]) > 1e-8]
                on_txt = ", ".join(f"'{x}'" for x in on)
                if abs(vhat - implied) > _VAL_RTOL * scale:
                    # express the implied value in the constraint's own normalisation
                    raise InputError(
                        f"contradictory constraints: '{cnames[k]}' (value {values[k]:.6g}) "
                        f"constrains the same combination of parameters as {on_txt}, which "
                        f"imply the value {implied * norms[k]:.6g}; remove one or make the "
                        f"values agree")
                redundant.append(cnames[k])
                notes.append(f"constraint '{cnames[k]}' is redundant (a combination of {on_txt} "
                             f"with a consistent value) and was dropped")
                continue
        kept.append(k)
        khat.append(rhat)
        kval.append(vhat)
    if len(kept):
        G = np.array([rows[k] for k in kept])
        g = np.array([values[k] for k in kept])
    else:
        G = np.zeros((0, n))
        g = np.zeros(0)
    return G, g, kept, redundant, notes, len(clist)


def _apply_survey(survey, M: np.ndarray, b: np.ndarray, alpha0: np.ndarray, names: list[str]):
    M = M.copy()
    b = b.copy()
    n = M.shape[0]
    count = 0
    for k, s in enumerate(survey):
        if not all(hasattr(s, a) for a in ("param_index", "value", "sigma")):
            raise InputError(f"survey entry {k} is not a Survey(param_index, value, sigma): {s!r}")
        try:
            i = operator.index(s.param_index)
        except TypeError:
            raise InputError(f"survey entry {k}: param_index {s.param_index!r} is not an integer") from None
        if not 0 <= i < n:
            raise InputError(f"survey entry {k}: param_index {i} is outside 0..{n - 1}")
        value = _finite_scalar(s.value, f"survey entry {k} ({names[i]}) value")
        sigma = _finite_scalar(s.sigma, f"survey entry {k} ({names[i]}) sigma")
        if sigma <= 0:
            raise InputError(f"survey entry {k} ({names[i]}): sigma must be > 0, got {sigma:g}")
        w = 1.0 / sigma**2
        M[i, i] += w
        b[i] += (alpha0[i] - value) * w
        count += 1
    return M, b, count


def _check_mode_vectors(mode_vectors, n: int) -> dict[str, np.ndarray]:
    if mode_vectors is None:
        return {}
    if not isinstance(mode_vectors, Mapping):
        raise InputError("mode_vectors must be a mapping name -> vector of length n")
    out = {}
    for name, v in mode_vectors.items():
        a = _finite_array(v, f"mode vector '{name}'", (n,))
        nrm = float(np.linalg.norm(a))
        if nrm == 0.0:
            raise InputError(f"mode vector '{name}' is zero")
        out[str(name)] = a / nrm
    return out


# ----------------------------------------------------------------------------
# mode descriptions
# ----------------------------------------------------------------------------

class _ModeSet:
    """The named global modes: unit vectors (columns of V) and their Gram matrix."""

    def __init__(self, mvecs: dict[str, np.ndarray]):
        self.names = list(mvecs)
        self.V = np.array([mvecs[k] for k in self.names]).T if mvecs else np.zeros((0, 0))
        self.gram = self.V.T @ self.V if mvecs else np.zeros((0, 0))

    def __bool__(self) -> bool:
        return bool(self.names)

    def span_overlaps(self, c: np.ndarray, combos: np.ndarray) -> np.ndarray:
        """Overlaps |P e| of a unit vector e with the spans of V[:, combo] for each row of
        ``combos`` (m, k), from c = V^T e: |P e|^2 = c_S^T (V_S^T V_S)^+ c_S."""
        cs = c[combos]                                          # (m, k)
        g = self.gram[combos[:, :, None], combos[:, None, :]]   # (m, k, k)
        ginv = np.linalg.pinv(g, rcond=1e-10, hermitian=True)
        ov2 = np.einsum("mi,mij,mj->m", cs, ginv, cs)
        return np.sqrt(np.clip(ov2, 0.0, 1.0))


def _match_modes(e: np.ndarray, modes: _ModeSet) -> tuple[str, list[str]]:
    """Describe the overlap of unit vector e with the named global modes.

    Returns (text, matched names). The smallest set (at most 3) of named vectors
    whose span overlaps e by >= 0.95 is reported (the best such set of that size;
    with more than 16 named vectors only sets among the 8 best individual matches
    are tried); otherwise the best individual overlaps.
    """
    if not modes:
        return "", []
    c = modes.V.T @ e
    cos = np.abs(c)
    order = [int(i) for i in np.argsort(-cos, kind="stable")]
    pool = order if len(order) <= 16 else order[:8]
    nm = modes.names
    for k in range(1, min(3, len(pool)) + 1):
        if k == 1:
            best, best_ov = [pool[0]], float(cos[pool[0]])
        else:
            combos = np.array(list(itertools.combinations(pool, k)), dtype=int)
            ov = modes.span_overlaps(c, combos)
            j = int(np.argmax(ov))
            best, best_ov = [int(i) for i in combos[j]], float(ov[j])
        if best_ov >= _MATCH_GOOD:
            if k == 1:
                return f"matches {nm[best[0]]} ({best_ov:.2f})", [nm[best[0]]]
            best.sort(key=lambda i: -cos[i])
            parts = ", ".join(f"{nm[i]} {cos[i]:.2f}" for i in best)
            return (f"matches {'+'.join(nm[i] for i in best)} ({best_ov:.2f}; single overlaps "
                    f"{parts})"), [nm[i] for i in best]
    top = [i for i in order[:3] if cos[i] >= _OVERLAP_SHOWN]
    if not top:
        return "no named global mode overlaps it", []
    return ("no named global mode matches well (best overlaps: "
            + ", ".join(f"{nm[i]} ({cos[i]:.2f})" for i in top) + ")"), []


def _describe(e: np.ndarray, names: list[str], w: float, chi2: float | None,
              mvecs: _ModeSet, index: int, max_terms: int = 5) -> tuple[str, list[str]]:
    a = np.abs(e)
    order = np.argsort(-a, kind="stable")
    amax = a[order[0]]
    sel = [i for i in order[:max_terms] if a[i] >= 0.1 * amax]
    more = int(np.sum(a >= 0.1 * amax)) - len(sel)
    terms = ", ".join(f"{e[i]:+.2f} {names[i]}" for i in sel)
    if more > 0:
        terms += f", ... (+{more} more)"
    head = f"mode {index}: w={w:.3g}"
    if chi2 is not None:
        head += f", chi2={chi2:.3g}"
    text = f"{head}: {terms}"
    mtext, matched = _match_modes(e, mvecs)
    if mtext:
        text += f"; {mtext}"
    return text, matched


def _sign_fix(Y: np.ndarray) -> np.ndarray:
    """Flip columns so that each column's largest-|.| component is positive."""
    if Y.size == 0:
        return Y
    idx = np.argmax(np.abs(Y), axis=0)
    sgn = np.sign(Y[idx, np.arange(Y.shape[1])])
    sgn[sgn == 0] = 1.0
    return Y * sgn


# ----------------------------------------------------------------------------
# the solver
# ----------------------------------------------------------------------------

def _quiet_fp(f):
    """Run f with floating-point warnings off: non-finite results are checked explicitly."""
    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            return f(*args, **kwargs)
    return wrapper


@_quiet_fp
def solve(M, b, params: Sequence, *, constraints: Sequence[Constraint] = (),
          survey: Sequence[Survey] = (), alpha0=None, eigenvalue_cut: float | None = None,
          precondition: bool = True, mode_vectors: Mapping[str, np.ndarray] | None = None,
          zero_tol: float = 1e-9, n_weak: int = 5) -> Solution:
    """Solve M delta = -b for the alignment step, with constraints and eigen-analysis.

    Parameters
    ----------
    M, b:   the accumulated half-Hessian (n, n; symmetric PSD) and half-gradient (n,)
    params: n (alignable, dof) pairs naming the parameters
    constraints: Lagrange constraints on the total alpha = alpha0 + delta; zero rows
            and contradictory (dependent rows, other value) constraints raise
            InputError; consistent redundant ones are dropped with a note
    survey: penalties ((alpha0 + delta)_i - value)^2 / sigma^2 (sigma > 0)
    alpha0: current parameter values (default 0)
    eigenvalue_cut: drop the constrained-subspace modes (eigenvalues in the
            preconditioned scaling when ``precondition``) below this value
    precondition: scale by 1/sqrt(diag M) before solving and eigen-analysis
    mode_vectors: name -> n-vector of named global modes (in parameter space) used to
            describe weak modes
    zero_tol: an eigenvalue below zero_tol * max eigenvalue is an unconstrained mode
            (small negative eigenvalues, rounding in M, included):
            UnconstrainedModesError without eigenvalue_cut; an eigenvalue below
            -1e-4 * max means M is not positive semi-definite: InputError. With a
            cut, the modes it keeps must still be above zero_tol * max (else the cut
            is too low: UnconstrainedModesError)
    n_weak: how many of the lowest modes to describe in ``weak_modes``

    Raises InputError (bad input), UnconstrainedModesError, SolveError.
    """
    M = _check_matrix(M)
    n = M.shape[0]
    b = _finite_array(b, "b", (n,))
    names = _param_names(params, n)
    alpha0 = np.zeros(n) if alpha0 is None else _finite_array(alpha0, "alpha0", (n,))
    zero_tol = _finite_scalar(zero_tol, "zero_tol")
    if zero_tol < 0:
        raise InputError(f"zero_tol must be >= 0, got {zero_tol:g}")
    if eigenvalue_cut is not None:
        eigenvalue_cut = _finite_scalar(eigenvalue_cut, "eigenvalue_cut")
        if eigenvalue_cut < 0:
            raise InputError(f"eigenvalue_cut must be >= 0, got {eigenvalue_cut:g}")
    try:
        n_weak = operator.index(n_weak)
    except TypeError:
        raise InputError(f"n_weak must be an integer, got {n_weak!r}") from None
    mvecs = _ModeSet(_check_mode_vectors(mode_vectors, n))

    notes: list[str] = []
    Mp, bp, n_survey = _apply_survey(survey, M, b, alpha0, names)     # M', b' (unscaled)
    if n_survey:
        notes.append(f"{n_survey} survey penalt{'y' if n_survey == 1 else 'ies'} added")
    G, g, kept, redundant, cnotes, n_given = _prepare_constraints(constraints, n, alpha0)
    notes.extend(cnotes)
    c = G.shape[0]

    # --- preconditioning -------------------------------------------------------
    diag = np.diag(Mp)
    if precondition:
        s = np.ones(n)
        pos = diag > 0
        s[pos] = 1.0 / np.sqrt(diag[pos])
        nzero = int(np.sum(~pos))
        notes.append("preconditioned with 1/sqrt(diag M); eigenvalues are of the scaled matrix")
        if nzero:
            notes.append(f"{nzero} parameter(s) have a zero diagonal in M (no track or survey "
                         f"information): scale 1 used")
    else:
        s = np.ones(n)
    Msc = Mp * s[:, None] * s[None, :]          # S M' S
    bsc = s * bp                                 # S b'
    Gsc = G * s[None, :]                         # G S
    nu = np.linalg.norm(Gsc, axis=1) if c else np.zeros(0)
    Ghat = Gsc / nu[:, None] if c else Gsc       # unit rows
    rc = (g - G @ alpha0) / nu if c else np.zeros(0)   # normalised constraint offset

    # --- null space of the constraints and particular solution (scaled space) ---
    if c:
        Q, _ = np.linalg.qr(Ghat.T, mode="complete")
        Z = Q[:, c:]
        u_p, *_ = np.linalg.lstsq(Ghat, rc, rcond=None)
    else:
        Z = np.eye(n)
        u_p = np.zeros(n)

    # --- eigen-analysis of Z^T M_s Z ------------------------------------------
    Mr = Z.T @ Msc @ Z
    Mr = 0.5 * (Mr + Mr.T)
    br = Z.T @ (bsc + Msc @ u_p)                 # reduced gradient (constraint offset included)
    if Mr.shape[0]:
        w, Y = np.linalg.eigh(Mr)
    else:
        w, Y = np.zeros(0), np.zeros((0, 0))
    Y = _sign_fix(Y)
    Vs = Z @ Y                                    # modes in scaled space (orthonormal)
    E = s[:, None] * Vs                           # modes in delta space
    if E.size:
        E = E / np.linalg.norm(E, axis=0)[None, :]
        E = _sign_fix(E)
    proj = Y.T @ br if Y.size else np.zeros(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        mode_chi2 = np.where(w > 0, proj**2 / np.where(w > 0, w, 1.0), 0.0)
    if np.any(w <= 0):
        notes.append("mode_chi2 is set to 0 for modes with eigenvalue <= 0")

    eig_unscaled = None
    if not precondition:
        eig_unscaled = w.copy()
    elif n <= _UNSCALED_SPECTRUM_MAX_N:
        if c:
            Gu = G / np.linalg.norm(G, axis=1)[:, None]
            Qu, _ = np.linalg.qr(Gu.T, mode="complete")
            Zu = Qu[:, c:]
            Mu = Zu.T @ Mp @ Zu
        else:
            Mu = Mp
        eig_unscaled = np.linalg.eigvalsh(0.5 * (Mu + Mu.T)) if Mu.shape[0] else np.zeros(0)

    def describe(k: int) -> tuple[str, list[str]]:
        chi2 = float(mode_chi2[k]) if w[k] > 0 else None
        return _describe(E[:, k], names, float(w[k]), chi2, mvecs, k)

    weak = [describe(k)[0] for k in range(min(max(n_weak, 0), w.size))]

    # --- zero / negative modes and the cut -----------------------------------
    # w <= zero_tol * max: unconstrained (slightly negative values are rounding in
    # the accumulation of M and count as such); w < -_NEG_GROSS_RTOL * max cannot
    # be rounding: M is not positive semi-definite (an accumulation bug), always an error.
    wmax = float(np.max(w)) if w.size else 0.0
    thresh = zero_tol * max(wmax, 0.0)
    if w.size and wmax <= 0:
        zero = np.ones(w.size, dtype=bool)
    else:
        zero = w <= thresh
    gross = w < -_NEG_GROSS_RTOL * max(wmax, 0.0)
    if np.any(gross):
        k = int(np.argmin(w))
        raise InputError(
            f"M is not positive semi-definite in the constrained subspace: "
            f"{int(np.sum(gross))} eigenvalue(s) below -{_NEG_GROSS_RTOL:g} * max, the lowest "
            f"{w[k]:.3g} (max {wmax:.3g}); check the accumulation of M. {describe(k)[0]}")
    if eigenvalue_cut is None:
        dropped = np.zeros(w.size, dtype=bool)
        bad = zero
    else:
        dropped = w < eigenvalue_cut
        bad = zero & ~dropped
    if np.any(bad):
        _raise_unconstrained(np.flatnonzero(bad), w, E, describe, thresh, eigenvalue_cut, names, mvecs)

    dropped_idx = [int(k) for k in np.flatnonzero(dropped)]
    dropped_desc = [describe(k)[0] for k in dropped_idx]
    if dropped_idx:
        notes.append(f"eigenvalue cut {eigenvalue_cut:.3g} dropped {len(dropped_idx)} mode(s) "
                     f"(chi2 {float(np.sum(mode_chi2[dropped_idx])):.3g} in total)")

    # --- solve ----------------------------------------------------------------
    if not dropped_idx:
        u, Cu, lam_hat = _bordered(Msc, bsc, Ghat, rc)
    else:
        keep = ~dropped
        Yk, wk = Y[:, keep], w[keep]
        theta = -Yk @ (proj[keep] / wk)
        u = u_p + Z @ theta
        Vk = Z @ Yk
        Cu = (Vk / wk[None, :]) @ Vk.T
        if c:
            lam_hat, *_ = np.linalg.lstsq(Ghat.T, -(bsc + Msc @ u), rcond=None)
        else:
            lam_hat = np.zeros(0)

    delta = s * u
    cov = Cu * s[:, None] * s[None, :]
    cov = 0.5 * (cov + cov.T)
    lam_kept = lam_hat / nu if c else np.zeros(0)
    lam = np.zeros(n_given)
    for j, k in enumerate(kept):
        lam[k] = lam_kept[j]
    dchi2 = -float(2.0 * bp @ delta + delta @ Mp @ delta)

    var = np.diag(cov).copy()
    # rounding scale of a variance: the largest variance, or 1/M_ii (the variance
    # of parameter i alone), whichever is larger (all variances ~0 when constraints fix all)
    vscale = float(np.max(np.abs(var))) if var.size else 0.0
    ref = np.where(diag > 0, 1.0 / np.where(diag > 0, diag, 1.0), 0.0)
    if np.any(var < -_NEG_VAR_RTOL * np.maximum(vscale, ref)):
        i = int(np.argmin(var))
        raise SolveError(f"the covariance has a negative variance {var[i]:.3g} for {names[i]}: "
                         f"the problem is numerically singular; add constraints or an eigenvalue cut")
    errors = np.sqrt(np.clip(var, 0.0, None))

    for what, val in (("delta", delta), ("covariance", cov), ("errors", errors),
                      ("delta_chi2", dchi2), ("lagrange_multipliers", lam),
                      ("eigenvalues", w), ("mode_chi2", mode_chi2)):
        if not np.all(np.isfinite(val)):
            raise SolveError(f"the solution is not finite ({what} has NaN or inf): the system is "
                             f"numerically singular; add constraints, survey penalties or an "
                             f"eigenvalue cut")

    return Solution(
        delta=delta,
        covariance=cov,
        errors=errors,
        delta_chi2=dchi2,
        eigenvalues=w,
        eigenvectors=E,
        mode_chi2=mode_chi2,
        weak_modes=weak,
        dropped_modes=dropped_desc,
        dropped_mode_indices=dropped_idx,
        n_free=n - c - len(dropped_idx),
        n_constraints=c,
        lagrange_multipliers=lam,
        redundant_constraints=redundant,
        notes=notes,
        params=names,
        eigenvalues_unscaled=eig_unscaled,
    )


def _bordered(Msc: np.ndarray, bsc: np.ndarray, Ghat: np.ndarray, rc: np.ndarray):
    """Solve [[M, G^T], [G, 0]] [u; lambda] = [-b; rc]; return u, top-left block of the inverse, lambda."""
    n, c = Msc.shape[0], Ghat.shape[0]
    K = np.zeros((n + c, n + c))
    K[:n, :n] = Msc
    K[:n, n:] = Ghat.T
    K[n:, :n] = Ghat
    rhs = np.zeros((n + c, n + 1))
    rhs[:n, 0] = -bsc
    rhs[n:, 0] = rc
    rhs[:n, 1:] = np.eye(n)
    try:
        X = np.linalg.solve(K, rhs)
    except np.linalg.LinAlgError as exc:
        raise SolveError(f"the bordered system [[M, G^T], [G, 0]] could not be solved ({exc}); "
                         f"the problem is singular: add constraints or an eigenvalue cut") from None
    u = X[:n, 0]
    lam = X[n:, 0]
    Cu = X[:n, 1:]
    return u, 0.5 * (Cu + Cu.T), lam


def _raise_unconstrained(idx, w, E, describe, thresh, cut, names, mvecs: _ModeSet) -> None:
    descs, matches = [], []
    for k in idx:
        d, m = describe(int(k))
        descs.append(d)
        matches.append(m)
    nm = len(idx)
    # Zero eigenvalues are degenerate: within their space the eigenvectors are an
    # arbitrary (rounding-dependent) basis, so the per-mode names above are one reading
    # of it. What does not depend on the basis is which named global modes lie in the
    # space: |P v| for each unit v, P the projector onto the modes' span.
    basis, _ = np.linalg.qr(E[:, np.asarray(idx)])   # E's columns: unit, not orthogonal
    inside = []
    if mvecs:
        ov = np.clip(np.linalg.norm(basis.T @ mvecs.V, axis=0), 0.0, 1.0)
        inside = [(mvecs.names[j], float(ov[j])) for j in np.argsort(-ov, kind="stable") if ov[j] >= _MATCH_GOOD]
    named = [x for x, _ in inside]
    for m in matches:
        for x in m:
            if x not in named:
                named.append(x)
    if cut is None:
        head = (f"{nm} unconstrained mode{'s' if nm != 1 else ''} in the alignment "
                f"(eigenvalue <= zero_tol * max = {thresh:.3g}; M is singular along "
                f"{'them' if nm != 1 else 'it'}):")
    else:
        head = (f"{nm} unconstrained mode{'s' if nm != 1 else ''} with eigenvalue <= zero_tol * max = "
                f"{thresh:.3g} survive the eigenvalue cut {cut:.3g} (the cut is too low):")
    span = ""
    if inside:
        span = ("Together they contain the global modes " + ", ".join(f"{x} ({o:.2f})" for x, o in inside)
                + " (overlap of each with their span).\n")
    msg = head + "\n  " + "\n  ".join(descs) + "\n" + span + _remedies(basis, names, w, idx, thresh, named, mvecs)
    raise UnconstrainedModesError(msg, descs, w[np.asarray(idx)], E[:, np.asarray(idx)], matches)


def _rank(A: np.ndarray, tol: float = 1e-3, rel: bool = False) -> int:
    if A.size == 0:
        return 0
    sv = np.linalg.svd(A, compute_uv=False)
    return int(np.sum(sv > (tol * sv[0] if rel else tol)))


def _remedies(basis: np.ndarray, names: list, w: np.ndarray, idx, thresh: float, named: list,
              mvecs: "_ModeSet") -> str:
    """Remedies in the exact syntax of the --config YAML (one flow-style line each, to
    paste into the config), each chosen so that it removes all the modes in ``basis``
    (n x k, orthonormal): fixing (or surveying) a set of parameters removes them when
    the modes restricted to those parameters have rank k; Lagrange constraints on named
    global modes when k of them span the modes."""
    k = basis.shape[1]
    alignable = [p.rsplit(".", 1)[0] for p in names]
    order = np.argsort(-np.abs(basis).max(axis=1), kind="stable")
    chosen: list = []      # alignables, in the order they add rank
    rows: list = []
    for i in order:
        a = alignable[int(i)]
        if a in chosen:
            continue
        cand = rows + [j for j, b in enumerate(alignable) if b == a]
        if _rank(basis[cand]) > _rank(basis[rows]):
            chosen.append(a)
            rows = cand
            if _rank(basis[rows]) >= k:
                break
    out = ["Remedies (each line is a --config YAML section that removes these modes; merge it into "
           "the config's own constraints/solver section):"]

    def flow(xs):
        return "[" + ", ".join(xs) + "]"

    if chosen and _rank(basis[rows]) >= k:
        out.append(f"  fix alignables:     constraints: {{fix: {flow(chosen)}}}")
        moved = [names[j] for j in rows if np.max(np.abs(basis[j])) > 1e-3]
        dofs = [d for d in ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz") if any(p.endswith("." + d) for p in moved)]
        sig = ", ".join(f"{d}: {0.1 if d.startswith('T') else 0.001}" for d in dofs)
        out.append(f"  survey penalties:   constraints: {{survey: [{{alignables: {flow(chosen)}, dofs: {flow(dofs)}, "
                   f"value: 0.0, sigma: {{{sig}}}}}]}}   (sigma in mm and rad: your survey's precision)")
    if mvecs and named:
        sel: list = []
        # translations, rotations about z and shearings read best; Rx, Ry over transverse
        # parameters only are shearings too
        pref = ("Tx", "Ty", "Tz", "Rz", "Szx", "Szy", "Szz", "Rx", "Ry")
        for m in sorted(named, key=lambda x: pref.index(x) if x in pref else len(pref)):
            if m not in mvecs.names:
                continue
            cand = sel + [m]
            V = mvecs.V[:, [mvecs.names.index(x) for x in cand]]
            # independent within the modes' span (a rotation over transverse translations is
            # nearly a shearing, but its Lagrange row on the rotation dofs is not)
            if _rank(basis.T @ V, 1e-6, rel=True) > len(sel):
                sel = cand
            if len(sel) >= k:
                break
        if len(sel) >= k:
            out.append(f"  Lagrange:           constraints: {{lagrange: [{{alignables: all, modes: {flow(sel)}}}]}}")
    cut = 10.0 * thresh if thresh > 0 else 1e-12
    out.append(f"  eigenvalue cut:     solver: {{eigenvalue_cut: {cut:.1e}}}   (drops them: the constants are "
               f"then arbitrary along these modes)")
    return "\n".join(out)


SPARSE_ERRORS = ("all", "selected", "none")


def _error_groups(params, sel: np.ndarray) -> dict:
    """{alignable: [parameter indices]} of the selected parameters, in parameter order."""
    groups: dict = {}
    for i in np.flatnonzero(sel):
        groups.setdefault(params[i][0], []).append(int(i))
    return groups


def _block_pairs(groups: dict):
    """Row and column indices of every entry of the per-alignable blocks."""
    rows, cols = [], []
    for idx in groups.values():
        ii = np.asarray(idx)
        rows.append(np.repeat(ii, len(ii)))
        cols.append(np.tile(ii, len(ii)))
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(rows).astype(np.int64), np.concatenate(cols).astype(np.int64)


def _blocks_from_entries(groups: dict, params, vals: np.ndarray):
    out, k = {}, 0
    for name, idx in groups.items():
        m = len(idx)
        blk = vals[k:k + m * m].reshape(m, m)
        out[name] = ([params[i][1] for i in idx], 0.5 * (blk + blk.T))
        k += m * m
    return out


def _block_jacobi(Ms, scn, Gs, groups_all: dict):
    """SPD preconditioner of the scaled bordered matrix: the inverse of each alignable's
    diagonal block of the scaled M + S (Ms canonical CSR, scaled by scn on both sides here;
    eigenvalues clipped from below; the blocks of one size inverted together), and for the
    constraint rows (Gs, scaled) the inverse of their Schur complement G P^-1 G^T (dense, k x k)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    n, k = Ms.shape[0], Gs.shape[0]
    idx_list = [np.asarray(v) for v in groups_all.values()]
    sizes = np.array([len(v) for v in idx_list])
    bid = np.full(n, -1)
    pos = np.zeros(n, dtype=np.int64)
    for b_, ii in enumerate(idx_list):
        bid[ii] = b_
        pos[ii] = np.arange(len(ii))
    # the entries of the diagonal blocks, by chunks of rows
    eb, er_, ec_, ev = [], [], [], []
    ip, ind, dat = Ms.indptr, Ms.indices, Ms.data
    for r0 in range(0, n, 4096):
        r1 = min(n, r0 + 4096)
        rr = np.repeat(np.arange(r0, r1), np.diff(ip[r0:r1 + 1]))
        cc = ind[ip[r0]:ip[r1]]
        m = bid[cc] == bid[rr]
        eb.append(bid[rr[m]])
        er_.append(pos[rr[m]])
        ec_.append(pos[cc[m]])
        ev.append(dat[ip[r0]:ip[r1]][m] * scn[rr[m]] * scn[cc[m]])
    eb, er_, ec_, ev = (np.concatenate(x) for x in (eb, er_, ec_, ev))
    prow, pcol, pval = [], [], []
    for sz in np.unique(sizes):
        blocks = np.flatnonzero(sizes == sz)
        local = np.full(len(idx_list), -1)
        local[blocks] = np.arange(len(blocks))
        A = np.zeros((len(blocks), sz, sz))
        m = sizes[eb] == sz
        A[local[eb[m]], er_[m], ec_[m]] = ev[m]
        w, V = np.linalg.eigh(0.5 * (A + np.swapaxes(A, 1, 2)))
        w = np.maximum(w, 1e-12 * np.maximum(w.max(axis=1, keepdims=True), 1e-300))
        Binv = np.einsum("bij,bj,bkj->bik", V, 1.0 / w, V)
        gidx = np.stack([idx_list[b_] for b_ in blocks])  # (nb, sz)
        prow.append(np.repeat(gidx, sz, axis=1).ravel())
        pcol.append(np.tile(gidx, (1, sz)).ravel())
        pval.append(Binv.reshape(len(blocks), -1).ravel())
    Pinv = sp.csr_matrix((np.concatenate(pval), (np.concatenate(prow), np.concatenate(pcol))), shape=(n, n))
    if k:
        C = Gs @ (Pinv @ Gs.T.toarray())
        w, V = np.linalg.eigh(0.5 * (C + C.T))
        w = np.maximum(w, 1e-12 * max(w.max(), 1e-300))
        Cinv = (V / w) @ V.T
    else:
        Cinv = np.zeros((0, 0))

    def apply(x):
        x = np.asarray(x).ravel()
        return np.concatenate([Pinv @ x[:n], Cinv @ x[n:]])

    return spla.LinearOperator((n + k, n + k), matvec=apply, dtype=np.float64)


def available_memory():
    """Bytes of memory available to a new allocation now (Linux: MemAvailable), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    return None


def resolved_ordering(ordering: str, n: int) -> str:
    """The sparse LDL^T's ordering for n parameters: "auto" is nested dissection from
    schema.ND_FROM on (at 10^5 parameters of a tracker 35% fewer flops and 24% less memory
    than AMD; at 34k the same time, its ordering twice as slow, and a 6% lower peak with
    every error), AMD below."""
    from .schema import ND_FROM

    if ordering == "auto":
        return "nested_dissection" if n >= ND_FROM else "amd"
    return ordering


def solve_sparse(M, b, params, *, constraints=(), survey=(), alpha0=None, method: str = "ldlt",
                 errors: str = "all", error_params=None, tol: float = 1e-12, perm=None,
                 ordering: str = "auto") -> Solution:
    """The Newton step for large systems (10^4-10^5 parameters) with a sparse M
    (scipy.sparse), constraints and survey terms included: the bordered system
    [[M + S, G^T], [G, 0]] [delta; lambda] = [-b - S (alpha0 - value); g - G alpha0]
    solved by sparse LDL^T with iterative refinement (method "ldlt", the default: faer,
    in Rust), sparse LU ("direct", SuperLU, partial pivoting) or MINRES with a block-Jacobi
    preconditioner (one block per alignable, the constraints' Schur complement for their
    rows; "minres": memory of the order of M's non-zeros), iterated until the relative
    residual ||K x - f|| / ||f|| is below `tol`. No eigen-analysis (use `solve` for that).

    `errors`: "all" (the diagonal blocks of the constrained covariance M^-1, one per
    alignable, by selected inversion of the sparse LDL^T factor: about twice the
    factorisation's flops, in place in the factor (beside it only the largest supernode's dense blocks); with "minres" the one factorisation is made for them), "selected" (those
    of the parameters in `error_params`, indices or a boolean mask; the others NaN),
    "none" (errors NaN) or "auto" ("all" where the selected inversion's workspace fits in
    the memory available after the factorisation, else "none"; a note says which). `perm`: the LDL^T's elimination order of the parameters (a
    permutation of 0..n-1; the constraint rows follow); otherwise `ordering` on M's rows:
    "amd" (faer's AMD), "nested_dissection" (METIS_NodeND) or "auto" (nested dissection
    from schema.ND_FROM parameters on, AMD below). A singular system
    (unconstrained modes) is an InputError."""
    import time

    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    steps = {}
    t_start = time.perf_counter()
    M = sp.csr_matrix(M, dtype=np.float64)
    n = M.shape[0]
    b = np.asarray(b, float).ravel()
    if M.shape != (n, n) or len(b) != n or len(params) != n:
        raise InputError(f"solve_sparse: M {M.shape}, b {b.shape} and {len(params)} params do not match")
    if not (np.all(np.isfinite(M.data)) and np.all(np.isfinite(b))):
        raise InputError("solve_sparse: M or b is not finite")
    if ordering not in ("auto", "amd", "nested_dissection"):
        raise InputError(f"solve_sparse: ordering must be auto, amd or nested_dissection, got {ordering!r}")
    ordering = resolved_ordering(ordering, n)
    if errors not in SPARSE_ERRORS + ("auto",):
        raise InputError(f"solve_sparse: errors must be one of {', '.join(SPARSE_ERRORS + ('auto',))}, got {errors!r}")
    sel = np.zeros(n, bool)
    if errors in ("all", "auto"):
        sel[:] = True
    elif errors == "selected":
        if error_params is None:
            raise InputError("solve_sparse: errors 'selected' needs error_params (parameter indices or a mask)")
        ep = np.asarray(error_params)
        if ep.dtype == bool:
            if ep.shape != (n,):
                raise InputError(f"solve_sparse: error_params mask of shape {ep.shape}, expected ({n},)")
            sel = ep.copy()
        else:
            if ep.size and (not np.issubdtype(ep.dtype, np.integer) or ep.min() < 0 or ep.max() >= n):
                raise InputError(f"solve_sparse: error_params must be parameter indices in [0, {n}), got {ep!r}")
            sel[ep.astype(int)] = True
    if not (isinstance(tol, (int, float)) and 0 < tol < 1):
        raise InputError(f"solve_sparse: tol must be a number in (0, 1), got {tol!r}")
    alpha0 = np.zeros(n) if alpha0 is None else np.asarray(alpha0, float)
    diag_s = np.zeros(n)
    rhs = -b.copy()
    for s in survey:
        if not (s.sigma > 0):
            raise InputError(f"survey on parameter {s.param_index}: sigma must be > 0, got {s.sigma}")
        w = 1.0 / s.sigma**2
        diag_s[s.param_index] += w
        rhs[s.param_index] -= w * (alpha0[s.param_index] - s.value)
    Ms = M + sp.diags(diag_s) if np.any(diag_s) else M
    rows = [np.asarray(c.row, float) for c in constraints]
    for c, r in zip(constraints, rows):
        if not np.any(r):
            raise InputError(f"constraint {c.name!r} is a constraint on nothing (all coefficients zero)")
    k = len(rows)
    G = sp.csr_matrix(np.array(rows)) if k else sp.csr_matrix((0, n))
    g = np.array([c.value for c in constraints]) - (G @ alpha0 if k else np.zeros(0))
    # Jacobi scaling (1/sqrt(diag M); constraint rows to unit length) so that pivots compare
    dm = Ms.diagonal()
    sc = np.where(dm > 0, 1.0 / np.sqrt(np.where(dm > 0, dm, 1.0)), 1.0)
    if k:
        gs = G.multiply(sc[None, :]).tocsr()
        cs = 1.0 / np.maximum(np.sqrt(np.asarray(gs.multiply(gs).sum(axis=1)).ravel()), 1e-300)
        sc = np.concatenate([sc, cs])
    if not Ms.has_canonical_format:
        Ms = Ms.copy()
        Ms.sum_duplicates()
    scn = sc[:n]
    Gs = (sp.diags(sc[n:]) @ gs).tocsr() if k else sp.csr_matrix((0, n))  # the scaled constraint rows

    def bordered():
        # the scaled bordered matrix S K S in one copy (CSR; K is symmetric, so that its CSR arrays
        # are also its CSC arrays), for the factorisations; MINRES multiplies by M itself
        Kb = sp.bmat([[Ms, G.T], [G, None]], format="csr") if k else Ms.copy()
        Kb.sum_duplicates()
        Kb.data *= sc[Kb.indices]
        Kb.data *= np.repeat(sc, np.diff(Kb.indptr))
        return Kb

    def bordered_upper():
        # the upper triangle of S K S (CSR), read by the factorisation as the lower triangle in
        # CSC: half the entries of `bordered`, and no coo copy of M on the way
        rows = np.repeat(np.arange(n, dtype=Ms.indices.dtype), np.diff(Ms.indptr))
        keep = Ms.indices >= rows
        ip = np.concatenate([[0], np.cumsum(np.bincount(rows[keep], minlength=n))])
        del rows
        U = sp.csr_matrix((Ms.data[keep], Ms.indices[keep], ip.astype(Ms.indptr.dtype)), shape=(n, n))
        del keep
        if k:
            U = sp.vstack([sp.hstack([U, sp.csr_matrix(G.T)], format="csr"), sp.csr_matrix((k, n + k))], format="csr")
        U.sum_duplicates()
        U.data *= sc[U.indices]
        U.data *= np.repeat(sc, np.diff(U.indptr))
        return U

    def k_times(x):
        """K x of the unscaled bordered matrix."""
        return np.concatenate([Ms @ x[:n] + G.T @ x[n:], G @ x[:n]])

    full_rhs = np.concatenate([rhs, g])
    fnorm = max(np.linalg.norm(full_rhs), 1e-300)
    notes = []
    singular = ("the alignment system is singular: unconstrained modes; add constraints (fix, lagrange, "
                "survey), or run the dense solver (config: solver: {sparse: false}) for the eigen-analysis "
                "naming them")
    groups = _error_groups(params, sel)
    er, ec = _block_pairs(groups)
    coupled = np.ones(len(er), bool)
    Ks = (bordered() if method == "direct" else bordered_upper()) if method != "minres" or len(er) else None
    # the factorisations' copy of Ks: dropped once the factor holds the matrix (the factor
    # keeps its lower triangle for the refinement), rebuilt if a refactorisation needs it
    held = {"K": Ks}
    if len(er):
        from scipy.sparse.csgraph import connected_components

        _, part = connected_components(Ks, directed=False)
        coupled = part[er] == part[ec]
    if method != "direct":
        Ks = None   # only in `held` (the direct path keeps it for SuperLU)
    ent = None  # the covariance entries (er, ec)

    def factorise(delta=1e-8, quiet=False):
        # sparse LDL^T (faer, AMD, supernodal) of the scaled bordered matrix, no pivoting: a pivot
        # of the wrong sign or below 1e-10 (the parameter diagonal is 1 after scaling) becomes
        # +-1e-8 (+ for parameters, - for constraints); refinement against the unregularised
        # matrix removes that perturbation. A regularised pivot is either a null mode of M + S
        # that a constraint removes (eliminated before the constraint) or an unconstrained mode:
        # then a generic right-hand side cannot be matched.
        import os

        from . import _core

        Kc = held["K"] if held["K"] is not None else bordered_upper()
        if len(er):
            # the per-alignable blocks' entries that K lacks, as explicit zeros: then they are on the
            # factor's pattern (selected inversion gives K^-1 on that pattern). Not between parts of
            # K that nothing couples (e.g. Tx and Ty when x and y decouple): K^-1 is zero there, and
            # such a zero would join the parts' factorisations into one
            # (the upper triangle: each pair as (lower index, higher index))
            lo, hi = np.minimum(er, ec), np.maximum(er, ec)
            miss = (np.asarray(Kc[lo, hi]).ravel() == 0) & coupled
            if miss.any():
                Kq = Kc.tocoo()
                Kc = sp.coo_matrix((np.concatenate([Kq.data, np.zeros(miss.sum())]),
                                    (np.concatenate([Kq.row, lo[miss]]), np.concatenate([Kq.col, hi[miss]]))),
                                   shape=Kc.shape).tocsr()
                del Kq
                Kc.sum_duplicates()
        signs = np.concatenate([np.ones(n), -np.ones(k)]).astype(np.int8)
        t0 = time.perf_counter()
        order = {"n_last": k, "nd": ordering == "nested_dissection"}
        if perm is not None:
            pv = np.asarray(perm)
            if pv.shape != (n,) or not np.array_equal(np.sort(pv), np.arange(n)):
                raise InputError(f"solve_sparse: perm must be a permutation of 0..{n - 1}")
            order = {"perm": np.concatenate([pv, np.arange(n, n + k)]).astype(np.int64)}
        try:
            # K's upper triangle as CSR = its lower triangle as CSC (scipy's int32 or int64
            # indices as they are), copied into the core; the copies here are let go before
            # the factorisation
            low = _core.LowerCsc(Kc.shape[0], Kc.indptr, Kc.indices, np.ascontiguousarray(Kc.data, dtype=np.float64))
            del Kc
            held["K"] = None
            fac = _core.SparseLdlt.from_lower(low, signs, 1e-10, delta, threads=min(os.cpu_count() or 1, 8), **order)
        except ValueError as e:
            raise InputError(f"{singular} ({e})") from None
        refine = 20 if fac.n_regularized else 3
        if quiet:
            return fac, refine
        t_order, t_factor = fac.timings
        steps["order"] = (t0, t0 + t_order)
        steps["factor"] = (t0 + t_order, time.perf_counter())
        if fac.n_regularized:
            probe = np.random.default_rng(0).standard_normal(n + k)
            _, pres = fac.solve(probe, refine=refine, tol=1e-12)
            if not pres <= 1e-9:
                raise InputError(f"{singular} ({fac.n_regularized} regularised pivot"
                                 f"{'s' if fac.n_regularized != 1 else ''}; a generic right-hand side "
                                 f"leaves a relative residual {pres:.1e})")
        how = "the given order" if perm is not None else {"amd": "AMD", "nested_dissection": "nested dissection"}[ordering]
        notes.append(f"sparse LDL^T ({how}): {fac.factor_nnz} factor values, {fac.n_regularized} regularised pivots")
        return fac, refine

    def selected_inverse(fac, refine):
        """The entries (er, ec) of K^-1 by selected inversion (destroys the factor). With
        regularised pivots the factor is of F = K + E (E diagonal at those pivots, rank q):
        K^-1 = F^-1 + (A - B) W^-1 B^T with A = K^-1 U (refined solves), B = F^-1 U, W = U^T B,
        exact for any size of E: F is then refactorised with the pivots regularised to +-1e-2
        instead of +-1e-8, so that F^-1 and the correction do not cancel to 1e-8 (the same pivots
        must be regularised; else the first factor is used, to about 1e-7 relative)."""
        t0 = time.perf_counter()
        corr = None
        if fac.n_regularized:
            q = np.flatnonzero(np.abs(fac.pivots) == 1e-8)
            perm = np.asarray(fac.perm, dtype=np.int64)
            qi = perm[q]
            U = np.zeros((n + k, len(qi)))
            U[qi, np.arange(len(qi))] = 1.0
            A, _ = fac.solve(U, refine=refine, tol=1e-14)
            fac2, _ = factorise(delta=1e-2, quiet=True)
            q2 = np.flatnonzero(np.abs(fac2.pivots) == 1e-2)
            if np.array_equal(np.asarray(fac2.perm)[q2], qi):
                fac = fac2
            del fac2
            B, _ = fac.solve(U, refine=0, tol=1e-14)
            W = B[qi, :]
            corr = (np.linalg.solve(W.T, (A - B).T).T, B)   # (A - B) W^-1 and B
        z = np.asarray(fac.inverse_entries(er, ec))
        if corr is not None:
            X, B = corr
            z = z + np.einsum("ij,ij->i", X[er], B[ec])
        z[~coupled] = 0.0   # off the pattern: K^-1 is zero between uncoupled parts
        if not np.all(np.isfinite(z)):
            raise InputError("selected inversion: a covariance entry is off the factor's pattern (an alignable "
                             "whose dofs M does not couple)")
        steps["errors"] = (t0, time.perf_counter())
        return z * sc[er] * sc[ec]

    def affordable(fac):
        """errors "auto": every error when the selected inversion's workspace beside the factor
        (its largest supernode's dense blocks) fits in 80% of the memory available now, else
        none; a note says which and why."""
        need = 8.0 * fac.selinv_workspace
        avail = available_memory()
        if avail is not None and need > 0.8 * avail:
            notes.append(f"errors: none: the selected inversion would hold {need / 2**30:.1f} GB beside the factor "
                         f"and {avail / 2**30:.1f} GB are available (solver: errors: all to insist)")
            return "none"
        notes.append(f"errors: all (the selected inversion holds {need / 2**30:.2f} GB beside the factor"
                     + (f", {avail / 2**30:.1f} GB available)" if avail is not None else ")"))
        return "all"

    steps["assemble"] = (t_start, time.perf_counter())
    if method == "direct":
        errors = "all" if errors == "auto" else errors  # SuperLU's errors are solves: no factor to invert
        try:
            lu = spla.splu(Ks.tocsc())
        except RuntimeError as e:
            raise InputError(f"{singular} ({e})") from None
        piv = np.abs(lu.U.diagonal())
        if not np.all(np.isfinite(piv)) or piv.min() <= 1e-10 * piv.max():
            raise InputError(f"{singular} (smallest/largest pivot {piv.min() / piv.max():.1e})")
        sol = lu.solve(full_rhs * sc) * sc
        if len(er):
            # solves for the selected columns, in blocks of 256
            cols = np.flatnonzero(sel)
            X = np.zeros((n, 0))
            pos = np.full(n, -1)
            pos[cols] = np.arange(len(cols))
            parts = []
            for j0 in range(0, len(cols), 256):
                c = cols[j0:j0 + 256]
                E = np.zeros((Ks.shape[0], len(c)))
                E[c, np.arange(len(c))] = sc[c]
                parts.append((lu.solve(E) * sc[:, None])[:n])
            X = np.hstack(parts) if parts else X
            ent = X[er, pos[ec]]
    elif method == "ldlt":
        fac, refine = factorise()
        t0 = time.perf_counter()
        x, _ = fac.solve(full_rhs * sc, refine=refine, tol=1e-14)
        sol = x * sc
        steps["solve"] = (t0, time.perf_counter())
        if errors == "auto":
            errors = affordable(fac)
        if len(er) and errors != "none":
            ent = selected_inverse(fac, refine)
        del fac
    elif method == "minres":
        t0 = time.perf_counter()
        all_groups = _error_groups(params, np.ones(n, bool))
        P = _block_jacobi(Ms, scn, Gs, all_groups)
        # the scaled system S K S without a copy of M
        Ksr = spla.LinearOperator((n + k, n + k), dtype=np.float64,
                                  matvec=lambda y: sc * k_times(sc * np.asarray(y).ravel()))
        fs = full_rhs * sc
        fsn = max(np.linalg.norm(fs), 1e-300)
        y = np.zeros(n + k)
        its = [0]

        def count(_):
            its[0] += 1

        res = 1.0
        for _restart in range(6):
            r = fs - Ksr @ y
            res = np.linalg.norm((r / sc)) / fnorm   # the unscaled system's relative residual
            if res <= tol:
                break
            dy, info = spla.minres(Ksr, r, M=P, rtol=max(tol * fsn / max(np.linalg.norm(r), 1e-300), 1e-15) / 10,
                                   maxiter=10 * (n + k), callback=count)
            if not np.all(np.isfinite(dy)):
                break
            y = y + dy
        if not res <= tol:
            raise InputError(f"MINRES did not reach the relative residual {tol:.0e} (got {res:.1e} after "
                             f"{its[0]} iterations): {singular}")
        sol = y * sc
        steps["solve"] = (t0, time.perf_counter())
        notes.append(f"MINRES (block-Jacobi preconditioner, {len(all_groups)} blocks): {its[0]} iterations, "
                     f"relative residual {res:.1e}")
        if len(er):
            fac, refine = factorise()
            if errors == "auto":
                errors = affordable(fac)
            if errors != "none":
                ent = selected_inverse(fac, refine)
            del fac
    else:
        raise InputError(f"solve_sparse: unknown method {method!r} (direct, ldlt, minres)")
    delta = sol[:n]
    # the residual tells a (near-)singular system from a good solve
    res = k_times(sol) - full_rhs
    if not np.all(np.isfinite(sol)) or np.linalg.norm(res) > 1e-6 * fnorm:
        raise InputError("the alignment system is (nearly) singular: unconstrained modes; add constraints "
                         "(fix, lagrange, survey), or run the dense solver (config: solver: {sparse: false}) "
                         "for the eigen-analysis naming them")
    err = np.full(n, np.nan)
    blocks = {}
    if ent is not None:
        blocks = _blocks_from_entries(groups, params, ent)
        diag = er == ec
        err[er[diag]] = np.sqrt(np.clip(ent[diag], 0, None))
    # the expected chi2 decrease of the quadratic model, survey terms included
    sval = np.zeros(n)
    for s in survey:
        sval[s.param_index] = s.value
    dchi2 = -float(2 * b @ delta + delta @ (M @ delta)
                   + np.sum(diag_s * ((alpha0 + delta - sval) ** 2 - (alpha0 - sval) ** 2)))
    return Solution(delta=delta, covariance=None, errors=err, delta_chi2=dchi2, eigenvalues=np.zeros(0),
                    eigenvectors=np.zeros((n, 0)), mode_chi2=np.zeros(0), weak_modes=[], dropped_modes=[],
                    dropped_mode_indices=[], n_free=n - k, n_constraints=k,
                    lagrange_multipliers=sol[n:], redundant_constraints=[], notes=notes,
                    params=[f"{a}.{d}" for a, d in params], errors_computed=errors, error_blocks=blocks, steps=steps)
