"""Bayes filters of paper section 4: a linear Kalman filter and an unscented Kalman filter.

Plain numpy, no I/O; time comes in as ``dt``. Names follow filterpy: state ``x`` with
covariance ``P``, motion ``F`` / ``fx(x, dt)`` with process noise ``Q``, measurement ``H`` /
``hx(x)`` with noise ``R``, sigma points ``sigmas_f`` (state space) and ``sigmas_h``
(measurement space), cross-covariance ``Pxz``, innovation ``y`` with covariance ``S``,
gain ``K``. Each ``update`` returns an `Estimate` with the normalised innovation squared
(NIS) ``y^T S^-1 y`` and the log-likelihood ``log N(z; z_pred, S)`` (eq. 29).

One implementation, vectorised over leading axes: ``x`` has shape (..., n) and ``P``
(..., n, n), where ``...`` is () online and (runs,) when many recorded runs are filtered
at once (`batch_kf`, `batch_ukf`). ``P`` may keep a shorter leading shape than ``x``
(one covariance shared by every run) for as long as nothing makes the runs differ.

Both filters reduce a step to the same two pieces: a prediction of (x, P), and the joint
covariance of (z, x) under that prediction, [[S, Pxz^T], [Pxz, P]] (``_joint`` hands S
and Pxz); `_correct` then does the measurement update for both, from one Cholesky
factorisation of that joint covariance bordered by the innovation (`_factor_joint`:
one LAPACK call online, block by block in closed form over a stack of runs). The
numerical guards live in `_Filter.predict`, `_correct` and `cholesky` only:

- ``dt <= 0`` (or NaN) predicts nothing, per run;
- a non-finite z never enters the state: that run's update is skipped and flagged;
- optional chi-square gating on NIS (off by default) rejects a measurement, flagged;
- P is made exactly symmetric (its lower triangle mirrored) after every predict and
  update, and the posterior is the Schur complement P - K S K^T whose Cholesky factor
  exists (positive definite, see `_correct`);
- a covariance that Cholesky cannot factor is repaired (eigenvalues clipped, counted in
  ``recoveries``), or a `FilterError` says which matrix failed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

LOG_2PI = math.log(2.0 * math.pi)

#: Corner b of the border in `_correct`'s factorisation (see there): it only has to exceed
#: the squared norms the border row picks up (y^T S^-1 y and the like); nothing read from
#: the factor depends on it.
_BORDER = 1e150

Fx = Callable[..., np.ndarray]
Hx = Callable[[np.ndarray], np.ndarray]

__all__ = [
    "BatchEstimates",
    "Estimate",
    "Estimates",
    "FilterError",
    "KalmanFilter",
    "MerweScaledSigmaPoints",
    "UnscentedKalmanFilter",
    "batch_kf",
    "batch_ukf",
    "cholesky",
    "unscented_transform",
]


class FilterError(np.linalg.LinAlgError):
    """A covariance that stays unusable (not finite or not positive definite) after repair."""


@dataclass(frozen=True, eq=False)
class Estimate:
    """One filter step's posterior over x = [vx, vy, wz] (body frame) and innovation figures.

    ``nis`` = y^T S^-1 y and ``loglik`` = log N(z; z_pred, S) (nan when ``skipped``);
    ``gated``: the measurement was rejected by the NIS gate; ``skipped``: it was not finite.
    In both cases mean/cov are the prediction.
    """

    mean: np.ndarray  # (n,)
    cov: np.ndarray  # (n, n)
    nis: float
    loglik: float
    gated: bool = False
    skipped: bool = False


@dataclass(frozen=True, eq=False)
class Estimates:
    """One step for every run (leading axes ``...``): the vectorised form of `Estimate`.

    ``cov`` may have a shorter leading shape than ``mean`` (one covariance for all runs).
    """

    mean: np.ndarray  # (..., n)
    cov: np.ndarray  # (..., n, n)
    nis: np.ndarray  # (...)
    loglik: np.ndarray  # (...)
    gated: np.ndarray  # (...) bool
    skipped: np.ndarray  # (...) bool


# --------------------------------------------------------------------------------------
# Small dense linear algebra, with the repair guard
# --------------------------------------------------------------------------------------


_MIRRORS: dict[int, np.ndarray] = {}


def _mirror_index(n: int) -> np.ndarray:
    """Flat indices that gather an n x n matrix from its lower triangle (made once per n)."""
    idx = _MIRRORS.get(n)
    if idx is None:
        idx = _MIRRORS[n] = np.array(
            [max(i, j) * n + min(i, j) for i in range(n) for j in range(n)]
        )
    return idx


def symmetrise(P: np.ndarray) -> np.ndarray:
    """P's lower triangle mirrored onto its upper one, over the last two axes: exactly
    symmetric (one gather; (P + P^T) / 2 takes three numpy operations and differs from it
    by rounding only)."""
    n = P.shape[-1]
    if P.ndim == 2:
        return P.reshape(n * n)[_mirror_index(n)].reshape(n, n)
    return P.reshape(*P.shape[:-2], n * n)[..., _mirror_index(n)].reshape(P.shape)


def _repair(A: np.ndarray, floor_rel: float = 1e-12) -> np.ndarray:
    """The symmetric matrix nearest A with eigenvalues >= floor_rel * the largest one."""
    w, V = np.linalg.eigh(symmetrise(A))
    if not float(w.max()) > 0:
        raise FilterError("covariance has no positive eigenvalue; nothing to repair")
    return (V * np.maximum(w, floor_rel * float(w.max()))) @ V.T


#: Stacks of at least `_CLOSED_MIN` matrices of at most `_CLOSED_K` rows are factored in
#: closed form, one elementwise numpy operation per entry of L over the whole stack:
#: numpy's LAPACK call costs about 0.1-0.3 us per matrix in a stack, the closed form
#: about 0.03 us for 3 x 3. Single matrices and larger ones go to LAPACK.
_CLOSED_MIN = 16
_CLOSED_K = 4


def _closed_cholesky(A: np.ndarray) -> np.ndarray:
    """Cholesky-Banachiewicz over a stack (..., k, k), reading the lower triangle only:
    `_cholesky_rows` on the stack turned entry-major (one contiguous pass over the runs
    per entry and term) and back.

    A matrix that is not positive definite gets a NaN, infinite or zero pivot, which
    reaches the last one; `_factor` rejects it. The floating-point errors that produces
    are expected here, so they are silenced for this block only (no warnings filter).
    """
    k = A.shape[-1]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        L = _cholesky_rows(A.reshape(-1, k, k).transpose(1, 2, 0))
    return np.ascontiguousarray(L.transpose(2, 0, 1)).reshape(A.shape)


_FILLED: dict[tuple[int, float], np.ndarray] = {}


def _filled(k: int, value: float) -> np.ndarray:
    """A constant vector (k,) of ``value`` (made once; never written to)."""
    v = _FILLED.get((k, value))
    if v is None:
        v = _FILLED[(k, value)] = np.full(k, value)
    return v


def _factor(a: np.ndarray) -> np.ndarray | None:
    """The Cholesky factor of a (stack of) matrices, or None when any failed.

    LAPACK passes NaN (and an infinite pivot) through without an error, so a factor whose
    diagonal is not finite counts as failed too; the closed form also passes a zero last
    pivot, so its last pivots must be positive (a bad pivot anywhere else makes the last
    one NaN).
    """
    k = a.shape[-1]
    if a.ndim > 2 and k <= _CLOSED_K and a.size >= _CLOSED_MIN * k * k:
        L = _closed_cholesky(a)
        if not (L[..., -1, -1] > 0).all():
            return None
    else:
        try:
            L = np.linalg.cholesky(a)
        except np.linalg.LinAlgError:
            return None
    d = L.diagonal(0, -2, -1)
    return L if np.count_nonzero(np.isfinite(d)) == d.size else None


def cholesky(
    A: np.ndarray, name: str = "matrix", core: int | None = None
) -> tuple[np.ndarray, int]:
    """Lower L with L L^T = A for every matrix of a stack (..., k, k), and how many were repaired.

    A matrix that cannot be factored is repaired (symmetrised, eigenvalues clipped to
    1e-12 of the largest); when ``core`` is given only its leading core x core block is a
    covariance and is repaired, the rest is a fixed border. Raises `FilterError` naming
    ``name`` when a matrix is not finite or stays unfactorable. Only the lower triangle is
    read.
    """
    L = _factor(A)
    if L is not None:
        return L, 0
    k = A.shape[-1]
    c = k if core is None else core
    flat = np.array(A, dtype=float).reshape(-1, k, k)
    out = np.empty_like(flat)
    repaired = 0
    for i, a in enumerate(flat):
        Li = _factor(a)
        if Li is None:
            lower = np.tril(a[:c, :c])
            if not np.isfinite(lower).all():
                raise FilterError(f"{name} is not finite: {lower.tolist()}")
            a = a.copy()
            a[:c, :c] = _repair(lower + np.tril(lower, -1).T)
            Li = _factor(a)
            if Li is None:
                raise FilterError(f"{name} is not positive definite and could not be repaired")
            repaired += 1
        out[i] = Li
    return out.reshape(A.shape), repaired


def _as_matrix(M: Any, shape: tuple[int, int], name: str) -> np.ndarray:
    a = np.array(M, dtype=float)
    if a.ndim == 0:
        a = a * np.eye(shape[0])
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite")
    return a


def _as_noise(R: Any, lead: tuple[int, ...], m: int) -> np.ndarray:
    """A step's measurement noise: scalar * I, (m, m), or one per run (*lead, m, m)."""
    a = np.asarray(R, dtype=float)
    if a.ndim == 0:
        a = a * np.eye(m)
    if a.shape not in ((m, m), (*lead, m, m)):
        raise ValueError(f"R must have shape {(m, m)} or {(*lead, m, m)}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("R must be finite")
    return a


# --------------------------------------------------------------------------------------
# The one measurement update
# --------------------------------------------------------------------------------------


def _T(A: np.ndarray) -> np.ndarray:
    """A^T over the last two axes; contiguous for a stack (numpy multiplies stacks of
    transposed views several times slower)."""
    return A.swapaxes(-1, -2) if A.ndim <= 2 else np.ascontiguousarray(A.swapaxes(-1, -2))


def _vecmat(v: np.ndarray, M: np.ndarray) -> np.ndarray:
    """v (..., a) times M (a, b) or (..., a, b) -> (..., b)."""
    return v.dot(M) if M.ndim == 2 else np.einsum("...i,...ij->...j", v, M)


def _matvec(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """M (a, b) or (..., a, b) times v (..., b) -> (..., a)."""
    return v.dot(M.T) if M.ndim == 2 else np.einsum("...ij,...j->...i", M, v)


#: What `_correct` returns: posterior x, P and chol(P) (None when not known), y, S, the
#: gain's factors (A, Ls) with K = A Ls^-1, nis, loglik, gated, skipped (None: no run was)
#: and how many matrices were repaired.
_Posterior = tuple[
    np.ndarray, np.ndarray, "np.ndarray | None", np.ndarray, np.ndarray,
    tuple[np.ndarray, np.ndarray], np.ndarray, np.ndarray, "np.ndarray | None",
    "np.ndarray | None", int,
]  # fmt: skip


def _plus_noise(C: np.ndarray, R: np.ndarray) -> np.ndarray:
    """C + R for a new C (..., m, m) and R (m, m) or one per run; a shared R is added to
    the flattened stack (numpy adds an (m, m) to a stack in m-element pieces, several
    times slower)."""
    if R.ndim == 2 and C.ndim > 2:
        flat = C.reshape(*C.shape[:-2], -1)
        flat += R.reshape(-1)
        return C
    return C + R


_TEMPLATES: dict[tuple[int, int, bool], np.ndarray] = {}


def _bordered(
    S: np.ndarray, Pxz: np.ndarray, P: np.ndarray, y: np.ndarray, shared: bool
) -> np.ndarray:
    """The matrix `_correct` factors: the joint covariance of (z, x) bordered by y,
    [[S, Pxz^T, y], [Pxz, P, 0], [y^T, 0, b]] ((..., m+n+1, m+n+1), one per run), or by
    an identity when one S serves runs with different y (``shared``),
    [[S, Pxz^T, I], [Pxz, P, 0], [I, 0, b I]] ((..., 2m+n, 2m+n)). Lower triangle only."""
    m, n = S.shape[-1], P.shape[-1]
    k = m + n
    C = _TEMPLATES.get((m, n, shared))
    if C is None:  # the constant part: zeros and the border (made once per shape)
        extra = m if shared else 1
        C = np.zeros((k + extra, k + extra))
        if shared:
            C[k:, :m] = np.eye(m)
        C[k:, k:] = _BORDER * np.eye(extra)
        _TEMPLATES[(m, n, shared)] = C
    if S.ndim == Pxz.ndim == P.ndim == 2 and (shared or y.ndim == 1):  # one matrix
        J = C.copy()
        J[:m, :m] = S
        J[m:k, :m] = Pxz
        J[m:k, m:k] = P
        if not shared:
            J[k, :m] = y
        return J
    # the runs' shape: each of S, Pxz, P (and y unless shared) has it or none
    lead = max(S.shape[:-2], Pxz.shape[:-2], P.shape[:-2], () if shared else y.shape[:-1], key=len)
    J = np.broadcast_to(C, (*lead, *C.shape)).copy()
    J[..., :m, :m] = S
    J[..., m:k, :m] = Pxz
    J[..., m:k, m:k] = P
    if not shared:
        J[..., k, :m] = y
    return J


def _cholesky_rows(A: np.ndarray) -> np.ndarray:
    """Cholesky-Banachiewicz of matrices stored entry-major, A (k, k, runs) -> L (k, k,
    runs), reading the lower triangle only; a NaN, infinite or zero pivot reaches the
    last one (the caller checks it; the caller silences the floating-point errors)."""
    k = A.shape[0]
    L = np.zeros(A.shape)
    for j in range(k):
        s = A[j, j]
        for p in range(j):
            s = s - L[j, p] * L[j, p]
        d = np.sqrt(s)
        L[j, j] = d
        if j + 1 < k:
            t = A[j + 1 :, j]
            for p in range(j):
                t = t - L[j + 1 :, p] * L[j, p]
            L[j + 1 :, j] = t * (1.0 / d)
    return L


def _block_factor(
    S: np.ndarray, Pxz: np.ndarray, P: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """`_factor_joint` block by block over a stack of runs, in closed form: Ls = chol(S),
    X = [Pxz; y^T] Ls^-T by forward substitution, the Schur complement C = P - A A^T
    (A = X's first n rows; P - K S K^T) and Lp = chol(C). C is the posterior (positive
    definite, as Lp exists). The same factor as LAPACK's of the bordered matrix
    (`_bordered`) without forming it. The work is done entry-major (the stack seen as
    (a, b, runs): one pass over the runs per entry and term) and the results handed back
    as views in the stack's layout. None
    when a pivot of Ls or Lp is not positive and finite (the caller then takes the
    guarded path)."""
    m, n = S.shape[-1], P.shape[-1]
    lead = S.shape[:-2]
    St = S.reshape(-1, m, m).transpose(1, 2, 0)  # entry-major views: each entry read once
    runs = St.shape[2]
    Bt = np.empty((m, n + 1, runs))  # column i of [Pxz; y^T], entry-major
    Bt[:, :n] = np.broadcast_to(Pxz, (*lead, n, m)).reshape(runs, n, m).transpose(2, 1, 0)
    Bt[:, n] = y.reshape(runs, m).T
    Pt = np.broadcast_to(P, (*lead, n, n)).reshape(runs, n, n).transpose(1, 2, 0)
    X = np.empty(Bt.shape)
    C = np.empty(Pt.shape)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        Ls = _cholesky_rows(St)
        for i in range(m):
            t = Bt[i]
            for p in range(i):
                t = t - X[p] * Ls[i, p]
            X[i] = t * (1.0 / Ls[i, i])
        for b in range(n):  # lower triangle of P - A A^T, then its mirror
            C[b:, b] = Pt[b:, b] - (X[:, b:n] * X[:, b, None]).sum(axis=0)
            C[b, b + 1 :] = C[b + 1 :, b]
        Lp = _cholesky_rows(C)
    last = np.concatenate([Ls[-1, -1], Lp[-1, -1]])
    if not ((last > 0) & (last < np.inf)).all():
        return None
    back = (2, 0, 1)  # Ls, X and Lp as views (read a few times), C contiguous (kept)
    return (
        Ls.transpose(back).reshape(S.shape),
        X.transpose(2, 1, 0).reshape(*lead, n + 1, m),
        Lp.transpose(back).reshape(*lead, n, n),
        np.ascontiguousarray(C.transpose(back)).reshape(*lead, n, n),
    )


def _factor_joint(
    S: np.ndarray, Pxz: np.ndarray, P: np.ndarray, y: np.ndarray, shared: bool, name: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """The Cholesky factor L of the bordered joint covariance (`_bordered`) in the pieces
    `_correct` reads: Ls = L[:m, :m], X = L[m:, :m], Lp = L[m:k, m:k], and the posterior
    Lp Lp^T; and how many matrices were repaired.

    One LAPACK call online (one matrix). A stack of runs with blocks of at most
    `_CLOSED_K` rows is factored block by block in closed form (`_block_factor`: numpy's
    LAPACK loop costs about 0.3 us per 8 x 8 matrix, and forming the bordered stack as
    much again); where that meets a bad pivot, and for everything else, `cholesky`
    factors the bordered matrix with the repair guard.
    """
    m, n = S.shape[-1], P.shape[-1]
    if (
        not shared and S.ndim > 2 and max(m, n) <= _CLOSED_K
        and S.size >= _CLOSED_MIN * m * m
    ):  # fmt: skip
        got = _block_factor(S, Pxz, P, y)
        if got is not None:
            return (*got, 0)
    k = m + n
    L, repaired = cholesky(_bordered(S, Pxz, P, y, shared), name, core=k)
    if L.ndim == 2:
        Lp = L[m:k, m:k]
        return L[:m, :m], L[m:, :m], Lp, symmetrise(Lp.dot(Lp.T)), repaired
    Lp = L[..., m:k, m:k]
    return L[..., :m, :m], L[..., m:, :m], Lp, symmetrise(Lp @ _T(Lp)), repaired


def _correct(
    x: np.ndarray,
    P: np.ndarray,
    S: np.ndarray,
    Pxz: np.ndarray,
    y: np.ndarray,
    nis_gate: float | None,
    name: str,
    L_prior: np.ndarray | None,
) -> _Posterior:
    """The measurement update of both filters (eqs. 26-28), with its guards.

    Inputs: the prediction x (..., n), P (..., n, n); S (..., m, m) (with R) and Pxz
    (..., n, m), which with P make the joint covariance of (z, x) under the prediction,
    J = [[S, Pxz^T], [Pxz, P]]; the innovation y = z - z_pred (..., m); chol(P) when
    known (``L_prior``).

    One Cholesky factorisation of J, bordered by the innovation y = z - zp,
    [[S, Pxz^T, y], [Pxz, P, 0], [y^T, 0, b]] = L L^T, gives every factor at once:
    L = [[Ls, 0, 0], [A, Lp, 0], [e^T, ., .]] with Ls Ls^T = S, A = Pxz Ls^-T,
    e = Ls^-1 y and Lp Lp^T = P - Pxz S^-1 Pxz^T = P - K S K^T, the posterior (the Schur
    complement). So K y = Pxz S^-1 y = A e, NIS = |e|^2 and log det S = 2 sum log diag Ls
    (K = A Ls^-1 itself is formed only when read). The corner b only has to keep the last
    entry positive; nothing else depends on it. The posterior Lp Lp^T is positive
    semi-definite by construction, which is what the Joseph form secures in the textbook
    KF; unlike the Joseph form it costs no extra products. `_factor_joint` does it with one
    LAPACK call for one matrix and block by block over a stack (the same factor).

    When J is shared by runs with different y (the KF's covariance does not depend on the
    data), the border is an identity block instead, [[S, Pxz^T, I], [Pxz, P, 0],
    [I, 0, b I]], whose first columns end in Ls^-T: then e = Ls^-1 y for every run from
    that one factorisation.

    A run whose z is not finite is skipped (its y counts as 0; nis, loglik nan); a run over
    the NIS gate is gated. Both keep the prediction.
    """
    m, n = y.shape[-1], x.shape[-1]
    finite = None
    if np.count_nonzero(np.isfinite(y)) != y.size:
        finite = np.isfinite(y).all(axis=-1)
        y = np.where(finite[..., None], y, 0.0)
    shared = S.ndim - 2 < y.ndim - 1  # one S for runs with different y
    Ls, X, Lp, P_post, repaired = _factor_joint(S, Pxz, P, y, shared, name)
    if X.ndim == 2 and not shared:
        A, e = X[:n], X[n]
    else:
        A = X[..., :n, :]
        e = _vecmat(y, X[..., n:, :]) if shared else X[..., n, :]  # Ls^-1 y
    ones = _filled(m, 1.0)
    nis = (e * e).dot(ones)
    loglik = -0.5 * (nis + m * LOG_2PI) - np.log(Ls.diagonal(0, -2, -1)).dot(ones)
    x_post = x + _matvec(A, e)  # x + K y
    if nis_gate is None:
        if finite is None:
            return x_post, P_post, Lp, y, S, (A, Ls), nis, loglik, None, None, repaired
        accepted = finite
    else:
        accepted = nis <= nis_gate if finite is None else finite & (nis <= nis_gate)
        if accepted.all():
            return x_post, P_post, Lp, y, S, (A, Ls), nis, loglik, None, None, repaired
    skipped = np.zeros(nis.shape, dtype=bool) if finite is None else ~finite
    gated = ~(accepted | skipped)
    rejected = ~accepted
    x_post = np.where(rejected[..., None], x, x_post)
    P_post = np.where(rejected[..., None, None], P, P_post)
    L_post = None if L_prior is None else np.where(rejected[..., None, None], L_prior, Lp)
    nis = np.where(skipped, np.nan, nis)
    loglik = np.where(skipped, np.nan, loglik)
    return x_post, P_post, L_post, y, S, (A, Ls), nis, loglik, gated, skipped, repaired


# --------------------------------------------------------------------------------------
# Shared state and the predict/update drivers
# --------------------------------------------------------------------------------------


class _Filter:
    """State, noises, gating and the predict/update drivers common to both filters."""

    _name = "filter"

    def __init__(self, x0: Any, P0: Any, Q: Any, R: Any, dim_z: int) -> None:
        x = np.array(x0, dtype=float).reshape(-1)
        n = x.shape[0]
        if not np.isfinite(x).all():
            raise ValueError("x0 must be finite")
        P = _as_matrix(P0, (n, n), "P0")
        if not float(np.linalg.eigvalsh(P).min()) > 0:
            raise FilterError("P0 is not positive definite")
        self.dim_x = n
        self.dim_z = dim_z
        self.x = x
        self.P = P
        self.Q = _as_matrix(Q, (n, n), "Q")
        self.R = _as_matrix(R, (dim_z, dim_z), "R")
        #: Chi-square gate on NIS; None = off (the default).
        self.nis_gate: float | None = None
        #: How many times a covariance had to be repaired to factor it (summed over runs).
        self.recoveries = 0
        #: Innovation and its covariance of the last update (the gain: `K`).
        self.y = np.zeros(dim_z)
        self.S = np.eye(dim_z)
        self._gain: tuple[np.ndarray, np.ndarray] = (np.zeros((n, dim_z)), np.eye(dim_z))
        self._what = f"{self._name} covariance"

    @property
    def K(self) -> np.ndarray:
        """Kalman gain Pxz S^-1 of the last update (..., n, m), formed when read."""
        A, Ls = self._gain
        return np.linalg.solve(Ls.swapaxes(-1, -2), A.swapaxes(-1, -2)).swapaxes(-1, -2)

    @property
    def P(self) -> np.ndarray:
        """State covariance (..., n, n)."""
        return self._P

    @P.setter
    def P(self, value: np.ndarray) -> None:
        self._P = value
        self._L: np.ndarray | None = None  # chol(P) when known

    def _propagate(self, dt: Any, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The prediction (x, P) of every run over dt (...) with process noise Q."""
        raise NotImplementedError

    def _joint(self, R: np.ndarray, model: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(S, Pxz, zp) under the prediction: the innovation covariance S (..., m, m)
        (with R), the cross-covariance Pxz (..., n, m) of x and z, and the predicted
        measurement zp (..., m)."""
        raise NotImplementedError

    def predict(self, dt: Any = 1.0, Q: np.ndarray | None = None) -> None:
        """Prior over dt (s): a float for every run, or one per run (...); nothing for the
        runs whose dt is not > 0 (or NaN).

        ``Q`` is this step's process noise (n, n) or one per run (..., n, n); default ``self.Q``.
        """
        moving = None
        if isinstance(dt, (int, float)):
            if not dt > 0:
                return
        else:
            dt = np.asarray(dt, dtype=float)
            moving = dt > 0
            if not moving.any():
                return
        x, P = self._propagate(dt, self.Q if Q is None else np.asarray(Q, dtype=float))
        if moving is not None and not moving.all():
            x = np.where(moving[..., None], x, self.x)
            P = np.where(moving[..., None, None], P, self.P)
        self.x = x
        self.P = P

    def _update(self, z: Any, R: Any, model: Any) -> _Posterior:
        zz = np.asarray(z, dtype=float)
        lead = self.x.shape[:-1]
        Rm = self.R if R is None else _as_noise(R, lead, zz.shape[-1])
        m = Rm.shape[-1]
        if zz.shape != (*lead, m):
            raise ValueError(f"measurement must have shape {(*lead, m)}, got {zz.shape}")
        S, Pxz, zp = self._joint(Rm, model)
        post = _correct(self.x, self.P, S, Pxz, zz - zp, self.nis_gate, self._what, self._L)
        self.x = post[0]
        self.P = post[1]
        self._L = post[2]
        self.y, self.S, self._gain = post[3], post[4], post[5]
        self.recoveries += post[10]
        return post

    def update_runs(self, z: Any, R: Any = None, model: Any = None) -> Estimates:
        """Correct every run with its measurement z (..., m); the vectorised `update`.

        ``R`` (m, m), or one per run (..., m, m), and ``model`` (the KF's H, the UKF's hx)
        replace the filter's own for this step, with their own measurement dimension m.
        """
        x, P, _, _, _, _, nis, loglik, gated, skipped, _ = self._update(z, R, model)
        none = np.zeros(nis.shape, dtype=bool)
        return Estimates(
            x,
            P,
            nis,
            loglik,
            none if gated is None else gated,
            none if skipped is None else skipped,
        )

    def _estimate(self, post: _Posterior) -> Estimate:
        x, P, _, _, _, _, nis, loglik, gated, skipped, _ = post
        return Estimate(
            x, P, float(nis), float(loglik),
            gated is not None and bool(gated), skipped is not None and bool(skipped),
        )  # fmt: skip

    def update(self, z: Any, R: Any = None) -> Estimate:
        """Correct with measurement z (dim_z,) (``R``: this step's noise); the posterior."""
        return self._estimate(self._update(z, R, None))

    def step(self, z: Any, dt: Any = 1.0) -> Estimate:
        """``predict(dt)`` (nothing when dt <= 0) then ``update(z)``."""
        self.predict(dt)
        return self.update(z)


# --------------------------------------------------------------------------------------
# Kalman filter (section 4.3)
# --------------------------------------------------------------------------------------


class KalmanFilter(_Filter):
    """Linear Kalman filter: x' = F x + w, w ~ N(0, Q); z = H x + v, v ~ N(0, R).

    ``predict(dt, Q)`` uses the given Q (default ``self.Q``) as the noise of this step;
    F is fixed, so ``dt`` only says whether to predict at all (dt <= 0: no prediction).
    ``update(z, R=None, H=None)`` may use another measurement model for one step (its own
    dimension m: z (m,), H (m, n), R (m, m)).
    """

    _name = "KF"

    def __init__(self, x0: Any, P0: Any, F: Any, H: Any, Q: Any, R: Any) -> None:
        Hm = np.array(H, dtype=float)
        if Hm.ndim != 2:
            raise ValueError(f"H must be a matrix, got shape {Hm.shape}")
        super().__init__(x0, P0, Q, R, Hm.shape[0])
        n = self.dim_x
        self.F = _as_matrix(F, (n, n), "F")
        self.H = _as_matrix(Hm, (self.dim_z, n), "H")
        self._F_is_I = bool(np.array_equal(self.F, np.eye(n)))
        #: (H, H^T, [(H kron H)^T | (I kron H)^T]) of the last update's H
        self._products: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _propagate(self, dt: Any, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x = F x, P = F P F^T + Q."""
        if self._F_is_I:
            return self.x, symmetrise(self.P + Q)
        F = self.F
        P = F.dot(self.P).dot(F.T) if self.P.ndim == 2 else F @ self.P @ F.T
        return self.x.dot(F.T), symmetrise(P + Q)

    def _joint(self, R: np.ndarray, model: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """zp = H x, S = H P H^T + R and Pxz = P H^T, the last two in one product with
        vec(P): [vec(H P H^T), vec(P H^T)] = vec(P) [(H kron H)^T | (I kron H)^T] (made
        once per H)."""
        n = self.dim_x
        m = R.shape[-1]
        H = self.H if model is None else _as_matrix(model, (m, n), "H")
        P = self.P
        plead = P.shape[:-2]
        c = self._products
        if c is None or c[0] is not H:
            M = np.hstack([np.kron(H, H).T, np.kron(np.eye(n), H).T])  # (n n, m m + n m)
            c = self._products = (H, np.ascontiguousarray(H.T), np.ascontiguousarray(M))
        mm = m * m
        if P.ndim == 2:
            v = P.reshape(n * n).dot(c[2])
            return v[:mm].reshape(m, m) + R, v[mm:].reshape(n, m), self.x.dot(c[1])
        v = P.reshape(*plead, n * n).dot(c[2])
        S = _plus_noise(v[..., :mm].reshape(*plead, m, m), R)
        return S, v[..., mm:].reshape(*plead, n, m), self.x.dot(c[1])

    def update(self, z: Any, R: Any = None, H: Any = None) -> Estimate:
        """Correct with measurement z (m,) (``R``, ``H``: this step's model); the posterior."""
        return self._estimate(self._update(z, R, H))


# --------------------------------------------------------------------------------------
# Unscented Kalman filter (section 4.4)
# --------------------------------------------------------------------------------------


class MerweScaledSigmaPoints:
    """Van der Merwe's scaled sigma points (Algorithm 2): 2n+1 points and weights Wm, Wc.

    Point 0 is the mean; points 1..n and n+1..2n are x +- the columns of L, where
    L L^T = (n + lambda) P and lambda = alpha^2 (n + kappa) - n.
    """

    def __init__(self, n: int, alpha: float = 0.1, beta: float = 2.0, kappa: float = 0.0) -> None:
        if n < 1 or not alpha > 0:
            raise ValueError("sigma points need n >= 1 and alpha > 0")
        self.n = n
        self.alpha, self.beta, self.kappa = alpha, beta, kappa
        lambda_ = alpha**2 * (n + kappa) - n
        self.scale = n + lambda_
        if not self.scale > 0:
            raise ValueError(f"n + lambda must be > 0 (alpha={alpha}, kappa={kappa})")
        c = 0.5 / self.scale
        self.Wm = np.full(2 * n + 1, c)
        self.Wc = np.full(2 * n + 1, c)
        self.Wm[0] = lambda_ / self.scale
        self.Wc[0] = lambda_ / self.scale + (1.0 - alpha**2 + beta)
        # offsets of the points as multiples of the columns of chol(P): [0 | I | -I] * root;
        # point i, component j is sum_a L[j, a] U[a, i], one product with vec(L)
        root = math.sqrt(self.scale)
        U = root * np.hstack([np.zeros((n, 1)), np.eye(n), -np.eye(n)])
        M = np.zeros((n, n, 2 * n + 1, n))
        for j in range(n):
            M[j, :, :, j] = U
        self._spread = M.reshape(n * n, (2 * n + 1) * n)
        self._U = U

    def offsets(self, L: np.ndarray) -> np.ndarray:
        """The points minus the mean, (..., 2n+1, n), for L = chol(P) (..., n, n)."""
        if L.ndim <= 2:
            return L.dot(self._U).T
        n, lead = self.n, L.shape[:-2]
        return L.reshape(*lead, n * n).dot(self._spread).reshape(*lead, 2 * n + 1, n)

    @property
    def num_sigmas(self) -> int:
        return 2 * self.n + 1

    def from_factor(self, x: np.ndarray, L: np.ndarray) -> np.ndarray:
        """Sigma points (..., 2n+1, n) for mean x (..., n) and L = chol(P) (..., n, n)."""
        return self.offsets(L) + _rows(x, 2 * self.n + 1)

    def sigma_points(self, x: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Sigma points (..., 2n+1, n) for mean x (..., n) and covariance P (..., n, n)."""
        return self.from_factor(
            np.asarray(x, dtype=float), cholesky(np.asarray(P, dtype=float), "P")[0]
        )


_CONSTANTS: dict[tuple[Any, ...], np.ndarray] = {}


def _constant(key: tuple[Any, ...], make: Callable[[], np.ndarray]) -> np.ndarray:
    """A constant array made once per key (never written to)."""
    c = _CONSTANTS.get(key)
    if c is None:
        c = _CONSTANTS[key] = make()
    return c


# numpy runs an elementwise operation between a stack of points (..., N, k) and one row
# per stack (..., 1, k) in k-element pieces, and a stack of vector-matrix products one
# stack entry at a time; for a stack, the helpers below make each of these one product or
# one contiguous operation on the stack flattened to (..., N k). Online they are the plain
# broadcast forms (the same arithmetic).


def _rows(v: np.ndarray, N: int) -> np.ndarray:
    """v (..., k) as N equal rows (..., N, k), to add to or subtract from N points."""
    if v.ndim <= 1:
        return v[None, :]
    k = v.shape[-1]
    tile = _constant(("tile", k, N), lambda: np.tile(np.eye(k), N))
    return v.dot(tile).reshape(*v.shape[:-1], N, k)


def _times_rows(d: np.ndarray, W: np.ndarray) -> np.ndarray:
    """d (..., N, k) with row i times W[i]."""
    if d.ndim <= 2:
        return d * W[:, None]
    N, k = d.shape[-2:]
    w = _constant(("repeat", W.tobytes(), k), lambda: np.repeat(W, k))
    return (d.reshape(*d.shape[:-2], N * k) * w).reshape(d.shape)


def _weighted_sum(W: np.ndarray, sigmas: np.ndarray) -> np.ndarray:
    """sum_i W_i sigmas[..., i, :] (..., k)."""
    if sigmas.ndim <= 2:
        return W.dot(sigmas)
    N, k = sigmas.shape[-2:]
    Wk = _constant(("weights", W.tobytes(), k), lambda: np.kron(W[:, None], np.eye(k)))
    return sigmas.reshape(*sigmas.shape[:-2], N * k).dot(Wk)


def unscented_transform(
    sigmas: np.ndarray, Wm: np.ndarray, Wc: np.ndarray, noise: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 3: weighted mean (..., k) and covariance (..., k, k) (+ additive noise)
    of transformed points ``sigmas`` (..., 2n+1, k)."""
    mean = _weighted_sum(Wm, sigmas)
    d = sigmas - _rows(mean, sigmas.shape[-2])
    dW = _times_rows(d, Wc)
    cov = d.T.dot(dW) if d.ndim == 2 else d.swapaxes(-1, -2) @ dW
    if noise is not None:
        cov = cov + noise if np.shape(noise) != cov.shape else np.add(cov, noise, out=cov)
    return mean, cov


class UnscentedKalmanFilter(_Filter):
    """UKF (Algorithm 4) with Van der Merwe sigma points, additive noises Q and R.

    ``fx(x, dt) -> x'`` is the motion model and ``hx(x) -> z`` the measurement model. With
    ``vectorized=True`` both are called once on all sigma points, ``sigmas`` of shape
    (..., 2n+1, n) with ``dt`` of shape (..., 1, 1), and return (..., 2n+1, n) /
    (..., 2n+1, m); otherwise once per point (x (n,), dt a float). As filterpy >= 2.0
    does, the sigma points are redrawn from the predicted mean and covariance before each
    update. On a linear model this equals `KalmanFilter`. ``update(z, R=None, hx=None)``
    may use another measurement model for one step (its own dimension m).
    """

    _name = "UKF"

    def __init__(
        self,
        x0: Any,
        P0: Any,
        fx: Fx,
        hx: Hx,
        Q: Any,
        R: Any,
        alpha: float = 0.1,
        beta: float = 2.0,
        kappa: float = 0.0,
        *,
        vectorized: bool = False,
    ) -> None:
        x = np.array(x0, dtype=float).reshape(-1)
        Rm = np.array(R, dtype=float)
        dim_z = (
            int(np.asarray(hx(x), dtype=float).reshape(-1).shape[0])
            if Rm.ndim == 0
            else Rm.shape[0]
        )
        super().__init__(x, P0, Q, R, dim_z)
        self.fx, self.hx = fx, hx
        self.vectorized = vectorized
        self.points = MerweScaledSigmaPoints(self.dim_x, alpha, beta, kappa)
        self.Wm, self.Wc = self.points.Wm, self.points.Wc
        self.sigmas_f = np.zeros((self.points.num_sigmas, self.dim_x))
        self.sigmas_h = np.zeros((self.points.num_sigmas, dim_z))

    def _factor(self) -> np.ndarray:
        """chol(P), computed once per covariance (the guard repairs and counts)."""
        if self._L is None:
            L, repaired = cholesky(self.P, "UKF state covariance P")
            self.recoveries += repaired
            self._L = L
        return self._L

    def _map(
        self, fn: Callable[..., np.ndarray], sigmas: np.ndarray, k: int, *args: Any
    ) -> np.ndarray:
        if self.vectorized:
            return np.asarray(fn(sigmas, *args), dtype=float)
        out = np.empty((*sigmas.shape[:-1], k))
        flat_in, flat_out = sigmas.reshape(-1, sigmas.shape[-1]), out.reshape(-1, k)
        per_run = sigmas.shape[-2]
        dts = None if not args else np.broadcast_to(args[0], (*sigmas.shape[:-2], 1, 1)).reshape(-1)
        for i, s in enumerate(flat_in):
            flat_out[i] = fn(s, float(dts[i // per_run])) if dts is not None else fn(s)
        return out

    def _propagate(self, dt: Any, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Prior: sigma points through fx (eq. 24) and the unscented transform + Q."""
        sigmas = self.points.from_factor(self.x, self._factor())
        dt_b = dt if isinstance(dt, (int, float)) else dt[..., None, None]
        sigmas_f = self._map(self.fx, sigmas, self.dim_x, dt_b)
        x, P = unscented_transform(sigmas_f, self.Wm, self.Wc, Q)
        return x, symmetrise(P)

    def _joint(self, R: np.ndarray, model: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sigma points redrawn from the prediction (``sigmas_f``), through hx (``sigmas_h``):
        zp and S = sum Wc dz dz^T + R by the unscented transform, Pxz = sum Wc dx dz^T
        (eqs. 25, 27)."""
        hx = self.hx if model is None else model
        m = R.shape[-1]
        N = self.points.num_sigmas
        dx = self.points.offsets(self._factor())  # sigmas_f - x
        self.sigmas_f = dx + _rows(self.x, N)
        self.sigmas_h = self._map(hx, self.sigmas_f, m)
        zp = _weighted_sum(self.Wm, self.sigmas_h)
        dz = self.sigmas_h - _rows(zp, N)
        dzW = _times_rows(dz, self.Wc)
        if dz.ndim == 2:
            return dz.T.dot(dzW) + R, dx.T.dot(dzW), zp
        S = _plus_noise(dz.swapaxes(-1, -2) @ dzW, R)
        return S, dx.swapaxes(-1, -2) @ dzW, zp

    def update(self, z: Any, R: Any = None, hx: Hx | None = None) -> Estimate:
        """Correct with measurement z (m,) (``R``, ``hx``: this step's model); the posterior."""
        return self._estimate(self._update(z, R, hx))


# --------------------------------------------------------------------------------------
# Many recorded runs at once: the same filters with a leading runs axis
# --------------------------------------------------------------------------------------


@dataclass
class BatchEstimates:
    """Filter outputs for ``runs`` runs of ``steps`` steps: arrays with a leading runs axis."""

    mean: np.ndarray  # (runs, steps, n)
    cov: np.ndarray  # (runs, steps, n, n)
    nis: np.ndarray  # (runs, steps)
    loglik: np.ndarray  # (runs, steps)
    gated: np.ndarray  # (runs, steps) bool
    skipped: np.ndarray  # (runs, steps) bool
    shared_covariance: bool  # True when one covariance sequence served every run


def _per_step(values: Any, runs: int, steps: int, name: str, default: float) -> np.ndarray:
    """(steps, runs) view of a per-step (steps,) or per-run-and-step (runs, steps) array;
    one shared value per step when every run has the same."""
    if values is None:
        return np.full((steps, 1), default)
    a = np.asarray(values, dtype=float)
    if a.shape == (steps,):
        return a[:, None]
    if a.shape != (runs, steps):
        raise ValueError(f"{name} must have shape ({steps},) or ({runs}, {steps}), got {a.shape}")
    if runs > 0 and np.array_equal(a, np.broadcast_to(a[:1], a.shape), equal_nan=True):
        return a[0][:, None]
    return a.T


def _run_batch(
    flt: _Filter, zs: np.ndarray, dts: np.ndarray, scales: np.ndarray, nis_gate: float | None
) -> BatchEstimates:
    runs, steps, _ = zs.shape
    n = flt.dim_x
    flt.x = np.broadcast_to(flt.x, (runs, n)).copy()
    flt.nis_gate = nis_gate
    # step-major buffers (each step writes one contiguous block), returned as runs-major views
    mean = np.empty((steps, runs, n))
    cov = np.empty((steps, runs, n, n))
    nis = np.empty((steps, runs))
    loglik = np.empty((steps, runs))
    gated = np.zeros((steps, runs), dtype=bool)
    skipped = np.zeros((steps, runs), dtype=bool)
    Q = flt.Q
    # step-major copies of the inputs: each step reads contiguous rows
    zk = np.ascontiguousarray(zs.swapaxes(0, 1))
    dts, scales = np.ascontiguousarray(dts), np.ascontiguousarray(scales)
    for k in range(steps):
        dt, s = dts[k], scales[k]
        # Q times each run's scale, on Q flattened (see `_plus_noise`)
        Qs = (s[:, None] * Q.reshape(-1)).reshape(-1, n, n) if s.shape[0] > 1 else Q * s[0]
        flt.predict(dt if dt.shape[0] > 1 else dt[0], Qs)
        post = flt._update(zk[k], None, None)
        mean[k], cov[k], nis[k], loglik[k] = post[0], post[1], post[6], post[7]
        if post[8] is not None:
            gated[k] = post[8]
        if post[9] is not None:
            skipped[k] = post[9]
    return BatchEstimates(
        mean.swapaxes(0, 1), cov.swapaxes(0, 1), nis.T, loglik.T, gated.T, skipped.T,
        flt.P.ndim == 2,
    )  # fmt: skip


def _check_zs(zs: Any) -> np.ndarray:
    z = np.asarray(zs, dtype=float)
    if z.ndim != 3:
        raise ValueError(f"zs must have shape (runs, steps, dim_z), got {z.shape}")
    return z


def batch_kf(
    zs: np.ndarray,
    x0: Any,
    P0: Any,
    F: Any,
    H: Any,
    Q: Any,
    R: Any,
    *,
    q_scale: Any = None,
    nis_gate: float | None = None,
) -> BatchEstimates:
    """Kalman-filter ``runs`` runs at once: zs (runs, steps, dim_z) -> `BatchEstimates`.

    Step k of run j predicts with ``Q * q_scale[j, k]`` (or ``q_scale[k]`` for all runs; 1
    when None) and not at all when that scale is not > 0 (dt <= 0), then updates. This is
    `KalmanFilter` itself with a leading runs axis. While every run shares its scales and
    no run has been skipped or gated, one covariance serves them all (it does not depend on
    the data), so only the means are per run.
    """
    z = _check_zs(zs)
    runs, steps, _ = z.shape
    scales = _per_step(q_scale, runs, steps, "q_scale", 1.0)
    return _run_batch(KalmanFilter(x0, P0, F, H, Q, R), z, scales, scales, nis_gate)


def batch_ukf(
    zs: np.ndarray,
    x0: Any,
    P0: Any,
    fx: Fx,
    hx: Hx,
    Q: Any,
    R: Any,
    *,
    dts: Any,
    alpha: float = 0.1,
    beta: float = 2.0,
    kappa: float = 0.0,
    q_scale: Any = None,
    nis_gate: float | None = None,
) -> BatchEstimates:
    """`UnscentedKalmanFilter` over ``runs`` runs at once: zs (runs, steps, dim_z).

    ``fx(sigmas, dt)`` and ``hx(sigmas)`` must be vectorised: sigmas (runs, 2n+1, n), dt
    (runs, 1, 1). ``dts`` (runs, steps) or (steps,) are passed to fx; ``q_scale`` as in
    `batch_kf` (default ``dts``).
    """
    z = _check_zs(zs)
    runs, steps, _ = z.shape
    dt = _per_step(dts, runs, steps, "dts", 1.0)
    scales = dt if q_scale is None else _per_step(q_scale, runs, steps, "q_scale", 1.0)
    ukf = UnscentedKalmanFilter(x0, P0, fx, hx, Q, R, alpha, beta, kappa, vectorized=True)
    return _run_batch(ukf, z, dt, scales, nis_gate)
