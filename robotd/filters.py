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
covariance of (z, x) under that prediction, [[S, Pxz^T], [Pxz, P]]; the measurement
update for both is one routine, `_measurement_update`, the block Cholesky factorisation
of that joint covariance (the KF's `_linear_update` forms S and Pxz from H, then calls
it). The linear algebra is written on lists of entries, floats for one run and arrays for
a stack of runs, and traced once per shape into straight-line code (`robotd.unroll`).
The numerical guards live in `_Filter.predict`, `_correct` and `cholesky` only:

- ``dt <= 0`` (or NaN) predicts nothing, per run;
- a non-finite z never enters the state: that run's update is skipped and flagged;
- optional chi-square gating on NIS (off by default) rejects a measurement, flagged;
- P and Q are exactly symmetric (their lower triangle mirrored when set), the update
  writes the posterior mirrored, and the posterior is the Schur complement P - K S K^T
  whose Cholesky factor exists (positive definite, see `_measurement_update`);
- a covariance that Cholesky cannot factor is repaired (eigenvalues clipped, counted in
  ``recoveries``), or a `FilterError` says which matrix failed.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from robotd.unroll import unrolled

LOG_2PI = math.log(2.0 * math.pi)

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


class Estimate(NamedTuple):
    """One filter step's posterior over x = [vx, vy, wz] (body frame) and innovation figures.

    ``nis`` = y^T S^-1 y and ``loglik`` = log N(z; z_pred, S) (nan when ``skipped``);
    ``gated``: the measurement was rejected by the NIS gate; ``skipped``: it was not finite.
    In both cases mean/cov are the prediction. Immutable (a named tuple: a filter step
    makes one, and a frozen dataclass takes twice as long to build).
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


# --------------------------------------------------------------------------------------
# The linear algebra, on entries: floats for one run, arrays (one value per run) for many
# --------------------------------------------------------------------------------------
#
# These routines take flat lists of entries and loop as the textbook does; each is used
# through `unrolled`, which traces it once per size into straight-line code (at these
# sizes CPython's loop and index overhead is three times the arithmetic). An entry is a
# float (the online filter) or an array with one value per run (a stack of runs: the
# same operations, each over all runs at once); a float entry meets array entries where
# one covariance serves runs with different data.


def _chol(A: list[list[Any]], sqrt: Callable[[Any], Any]) -> list[list[Any]]:
    """Cholesky-Banachiewicz: the rows of lower L with L L^T = A (row i is L[i, :i+1])
    for a k x k A given as rows, of which the lower triangle is read.

    A matrix that is not positive definite gives a pivot L[i][i] that is NaN or not > 0
    (on floats sqrt or a zero pivot may raise ValueError or ZeroDivisionError instead);
    `_pivots_ok` checks.
    """
    L: list[list[Any]] = []
    inv: list[Any] = []  # 1 / pivot (a product costs CPython less than a quotient)
    for i, Ai in enumerate(A):
        row: list[Any] = []
        for j in range(i):
            s = Ai[j]
            for p in range(j):
                s = s - row[p] * L[j][p]
            row.append(s * inv[j])
        s = Ai[i]
        for v in row:
            s = s - v * v
        d = sqrt(s)
        row.append(d)
        inv.append(1.0 / d)
        L.append(row)
    return L


def _forward(L: list[list[Any]], b: list[Any]) -> list[Any]:
    """L^-1 b by forward substitution (L as rows from `_chol`)."""
    e: list[Any] = []
    for row, bi in zip(L, b, strict=True):
        s = bi
        for lp, ep in zip(row, e, strict=False):  # row ends in the pivot
            s = s - lp * ep
        e.append(s * (1.0 / row[-1]))  # traced, 1 / pivot is the one `_chol` made
    return e


def _dot(a: list[Any], b: list[Any]) -> Any:
    s = a[0] * b[0]
    for p, q in zip(a[1:], b[1:], strict=True):
        s = s + p * q
    return s


def _measurement_update(
    x: list[Any],
    P: list[list[Any]],
    S0: list[list[Any]],
    R: list[list[Any]],
    Pxz: list[list[Any]],
    y: list[Any],
    sqrt: Callable[[Any], Any],
) -> tuple[list[Any], list[list[Any]], list[list[Any]], list[list[Any]], Any, Any, Any]:
    """Eqs. 26-28 for both filters, on entries: the prediction x (n) and P (n x n), the
    joint covariance of (z, x) under it, [[S, Pxz^T], [Pxz, P]] with S = S0 + R
    (m x m) and Pxz (n x m), and the innovation y = z - z_pred (m).

    Block Cholesky of that joint covariance: Ls Ls^T = S, A = Pxz Ls^-T, e = Ls^-1 y and
    Lp Lp^T = P - A A^T = P - Pxz S^-1 Pxz^T = P - K S K^T, the posterior (the Schur
    complement). So K y = A e, NIS = |e|^2 and log det S = 2 sum log diag Ls; the gain
    K = A Ls^-1 is formed only when read. The posterior is a covariance exactly when Lp
    exists (the joint covariance is positive definite): the property the Joseph form
    secures in the textbook KF, at no extra products. Returns the posterior mean x + K y
    and covariance (flat: n + n*n entries, the covariance exactly symmetric, its lower
    triangle mirrored), the rows of Lp, A and Ls, NIS, and the products of the pivots of
    Ls (sqrt det S) and Lp: positive and finite when every pivot is (they are square
    roots, >= 0 or NaN), unless the product itself overflows or underflows.
    """
    n = len(x)
    S = [[a + b for a, b in zip(Si, Ri, strict=True)] for Si, Ri in zip(S0, R, strict=True)]
    Ls = _chol(S, sqrt)
    A = [_forward(Ls, row) for row in Pxz]  # rows of Pxz Ls^-T
    e = _forward(Ls, y)
    C = [[P[a][b] - _dot(A[a], A[b]) for b in range(a + 1)] for a in range(n)]
    P_post = [[C[max(i, j)][min(i, j)] for j in range(n)] for i in range(n)]
    Lp = _chol(P_post, sqrt)
    x_post = [x[a] + _dot(A[a], e) for a in range(n)]
    flat = x_post + [v for row in P_post for v in row]
    return flat, Lp, A, Ls, _dot(e, e), _product(Ls), _product(Lp)


def _product(L: list[list[Any]]) -> Any:
    """The product of a factor's pivots (its determinant)."""
    d = L[0][0]
    for row in L[1:]:
        d = d * row[-1]
    return d


def _pivots_ok(*factors: list[list[Any]]) -> Any:
    """True (per run, for array entries) where every pivot of these factors (rows from
    `_chol`) is > 0 and finite; NaN counts as bad."""
    d = [row[-1] for L in factors for row in L]
    if all(isinstance(v, float) for v in d):
        return all(0.0 < v < math.inf for v in d)
    a = _array(d, (len(d),), np.shape(next(v for v in d if not isinstance(v, float))))
    return ((a > 0.0) & (a < math.inf)).all(axis=-1)


def _positive(d: Any) -> bool:
    """d (a float or an array) > 0 and finite, everywhere."""
    if isinstance(d, float):
        return 0.0 < d < math.inf
    return bool(((d > 0.0) & (d < math.inf)).all())


def _entries(a: np.ndarray, core: int) -> list[Any]:
    """The entries of a (..., *core shape) (``core`` = 1 or 2 trailing axes) as a list
    (of rows): floats when a has no leading axes, else one array over the runs
    (flattened) per entry, rows of one entry-major block (a view, no copy, when a is
    what `_array` made)."""
    if a.ndim == core:
        return a.tolist()
    shape = a.shape[a.ndim - core :]
    k = math.prod(shape)
    E = np.ascontiguousarray(a.reshape(-1, k).T).reshape(*shape, -1)
    return list(E) if core == 1 else [list(row) for row in E]


def _array(entries: list[Any], shape: tuple[int, ...], lead: tuple[int, ...]) -> np.ndarray:
    """Flat entries back to an array (*lead, *shape); when they are all floats, one
    array of ``shape`` (shared by every run). A stack is a view of one entry-major block
    (k, runs), which `_entries` reads back without a copy."""
    if all(isinstance(v, float) for v in entries):
        return np.array(entries).reshape(shape)
    block = np.empty((len(entries), math.prod(lead)))
    for row, v in zip(block, entries, strict=True):
        row[...] = v
    return block.T.reshape(*lead, *shape)


def _lower(rows: list[list[Any]], lead: tuple[int, ...]) -> np.ndarray:
    """Rows of a lower-triangular factor (from `_chol`) as an array (*lead, k, k)."""
    k = len(rows)
    return _array([rows[i][j] if j <= i else 0.0 for i in range(k) for j in range(k)], (k, k), lead)


#: Matrices of at most this many rows are factored by the unrolled `_chol`.
_UNROLLED_K = 6


def _factor(a: np.ndarray) -> np.ndarray | None:
    """The Cholesky factor of a (stack of) matrices, or None when any failed.

    Matrices of at most `_UNROLLED_K` rows are factored by the unrolled `_chol` (floats
    for one matrix, one array per entry for a stack: numpy's LAPACK call costs 3-5 us of
    wrapper for one matrix and about 0.1-0.3 us per matrix of a stack, the unrolled
    routine about 0.5 us and 0.03 us); larger ones by LAPACK, which passes NaN (and an
    infinite pivot) through without an error, so a factor whose diagonal is not finite
    counts as failed too.
    """
    k = a.shape[-1]
    if k <= _UNROLLED_K:
        chol = unrolled(_chol, ((k, k),))
        if a.ndim == 2:
            try:
                rows = chol(a.tolist(), math.sqrt)
            except (ValueError, ZeroDivisionError):
                return None
        else:
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                rows = chol(_entries(a, 2), np.sqrt)
        ok = _positive(_product(rows)) or np.all(_pivots_ok(rows))
        return _lower(rows, a.shape[:-2]) if ok else None
    try:
        L = np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        return None
    d = L.diagonal(0, -2, -1)
    return L if np.count_nonzero(np.isfinite(d)) == d.size else None


def _repaired(A: np.ndarray, name: str, bad: Any = None) -> tuple[np.ndarray, int]:
    """A (k, k) or a stack, with each matrix that cannot be factored (or each one ``bad``
    marks, (...) bool) repaired (symmetrised from its lower triangle, eigenvalues clipped
    to 1e-12 of the largest), and how many were; `FilterError` naming ``name`` when one is
    not finite or stays unfactorable."""
    k = A.shape[-1]
    flat = np.array(A, dtype=float).reshape(-1, k, k)
    marked = None if bad is None else np.broadcast_to(bad, A.shape[:-2]).reshape(-1)
    repaired = 0
    for i, a in enumerate(flat):
        if marked[i] if marked is not None else _factor(a) is None:
            lower = np.tril(a)
            if not np.isfinite(lower).all():
                raise FilterError(f"{name} is not finite: {lower.tolist()}")
            flat[i] = _repair(lower + np.tril(lower, -1).T)
            if _factor(flat[i]) is None:
                raise FilterError(f"{name} is not positive definite and could not be repaired")
            repaired += 1
    return flat.reshape(A.shape), repaired


def cholesky(A: np.ndarray, name: str = "matrix") -> tuple[np.ndarray, int]:
    """Lower L with L L^T = A for every matrix of a stack (..., k, k), and how many were repaired.

    A matrix that cannot be factored is repaired (symmetrised, eigenvalues clipped to
    1e-12 of the largest). Raises `FilterError` naming ``name`` when a matrix is not
    finite or stays unfactorable. Only the lower triangle is read.
    """
    L = _factor(A)
    if L is not None:
        return L, 0
    fixed, repaired = _repaired(A, name)
    L = _factor(fixed)
    if L is None:  # pragma: no cover - each matrix factored alone just now
        raise FilterError(f"{name} is not positive definite and could not be repaired")
    return L, repaired


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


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
# The one measurement update, with its guards
# --------------------------------------------------------------------------------------


_NEW = tuple.__new__  # builds a named tuple from a full tuple of its fields


class _Posterior(NamedTuple):
    """What `_correct` hands back (entries as `_entries` gives them)."""

    x: np.ndarray  # (..., n)
    P: np.ndarray  # (..., n, n) or (n, n) when shared
    L: Any  # chol(P): rows of entries, an array, or None (not known)
    A: list[list[Any]]  # rows of Pxz Ls^-T (the gain is A Ls^-1)
    Ls: list[list[Any]]  # rows of chol(S)
    nis: Any  # float or (...)
    loglik: Any  # float or (...)
    gated: Any = None  # (...) bool or None: no run was
    skipped: Any = None
    repaired: int = 0


def _T(A: np.ndarray) -> np.ndarray:
    """A^T over the last two axes; contiguous for a stack (numpy multiplies stacks of
    transposed views several times slower)."""
    return A.swapaxes(-1, -2) if A.ndim <= 2 else np.ascontiguousarray(A.swapaxes(-1, -2))


def _joint_repaired(
    S: np.ndarray, Pxz: np.ndarray, P: np.ndarray, name: str, bad: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """S, Pxz and P with the joint covariance [[S, Pxz^T], [Pxz, P]] of each run that
    ``bad`` marks (True: all) repaired (`_repaired`), and how many were. The runs are
    those whose update met a bad pivot: another factorisation of J, in another order,
    may pass a nearly singular J that the update's does not."""
    m, n = S.shape[-1], P.shape[-1]
    lead = max(S.shape[:-2], Pxz.shape[:-2], P.shape[:-2], key=len)
    J = np.empty((*lead, m + n, m + n))
    J[..., :m, :m] = S
    J[..., m:, :m] = Pxz
    J[..., :m, m:] = _T(np.broadcast_to(Pxz, (*lead, n, m)))
    J[..., m:, m:] = P
    J, repaired = _repaired(J, name, bad)
    return J[..., :m, :m], J[..., m:, :m], J[..., m:, m:], repaired


def _linear_joint(
    x: list[Any], P: list[list[Any]], H: list[list[Any]], z: list[Any]
) -> tuple[list[list[Any]], list[list[Any]], list[Any]]:
    """The KF's joint covariance under z = H x + v (eqs. 26-27), on entries: S0 = H P H^T
    (m x m), Pxz = P H^T (n x m) and the innovation y = z - H x (m); P's lower triangle
    is read."""
    n = len(x)
    Pl = [[P[max(a, b)][min(a, b)] for b in range(n)] for a in range(n)]
    Pxz = [[_dot(Pl[a], Hi) for Hi in H] for a in range(n)]
    S0 = [[_dot(Hi, [Pxz[b][j] for b in range(n)]) for j in range(len(H))] for Hi in H]
    y = [zi - _dot(Hi, x) for zi, Hi in zip(z, H, strict=True)]
    return S0, Pxz, y


def _linear_update(
    x: list[Any],
    P: list[list[Any]],
    H: list[list[Any]],
    R: list[list[Any]],
    z: list[Any],
    sqrt: Callable[[Any], Any],
) -> Any:
    """The KF's measurement update: `_linear_joint`, then `_measurement_update`."""
    S0, Pxz, y = _linear_joint(x, P, H, z)
    return _measurement_update(x, P, S0, R, Pxz, y, sqrt)


def _linear_joint_sqrt(x: Any, P: Any, H: Any, z: Any, sqrt: Any) -> Any:
    return _linear_joint(x, P, H, z)  # the signature `unrolled` calls


Arrays = tuple[np.ndarray, np.ndarray, np.ndarray]
#: What a filter's ``_correction`` hands `_correct`: routine, inputs, inputs as floats.
Correction = tuple[Callable[..., Any], tuple[np.ndarray, ...], "tuple[list[Any], ...] | None"]


def _linear_joint_arrays(args: tuple[np.ndarray, ...]) -> Arrays:
    """(S0, Pxz, y) as arrays for `_linear_update`'s inputs (x, P, H, R, z)."""
    x, P, H, _, z = args
    n, m = x.shape[-1], z.shape[-1]
    lead = x.shape[:-1]
    ents = [_entries(a, c) for a, c in zip((x, P, H, z), _cores(_linear_joint_sqrt), strict=True)]
    with np.errstate(invalid="ignore", over="ignore"):
        S0, Pxz, y = _routine(_linear_joint_sqrt, n, m)(*ents, np.sqrt)
    return (
        _array([v for row in S0 for v in row], (m, m), lead),
        _array([v for row in Pxz for v in row], (n, m), lead),
        _array(y, (m,), lead),
    )


def _given_joint(args: tuple[np.ndarray, ...]) -> Arrays:
    """(S0, Pxz, y) of `_measurement_update`'s inputs (x, P, S0, R, Pxz, y)."""
    return args[2], args[4], args[5]


class _Spec(NamedTuple):
    """An update routine's inputs, each as its shape in n (states) and m (measurements)
    ("nm": n x m), and the joint (S0, Pxz, y) of its inputs as arrays (for the repair,
    and the `y` and `S` read after an update)."""

    inputs: tuple[str, ...]
    joint: Callable[[tuple[np.ndarray, ...]], Arrays] | None


_SPECS = {
    _measurement_update: _Spec(("n", "nn", "mm", "mm", "nm", "m"), _given_joint),
    _linear_update: _Spec(("n", "nn", "mn", "mm", "m"), _linear_joint_arrays),
    _linear_joint_sqrt: _Spec(("n", "nn", "mn", "m"), None),
}
_ROUTINES: dict[tuple[Any, ...], Callable[..., Any]] = {}


def _cores(fn: Callable[..., Any]) -> list[int]:
    """How many trailing axes an entry of each input of routine ``fn`` has (x: 1, P: 2)."""
    return [len(shape) for shape in _SPECS[fn].inputs]


def _joint_of(fn: Callable[..., Any], args: tuple[np.ndarray, ...]) -> Arrays:
    joint = _SPECS[fn].joint
    assert joint is not None
    return joint(args)


def _routine(fn: Callable[..., Any], n: int, m: int) -> Callable[..., Any]:
    """One of the update routines unrolled for n states and m measurements (made once)."""
    key = (fn, n, m)
    f = _ROUTINES.get(key)
    if f is None:
        size = {"n": n, "m": m}
        shapes = tuple(tuple(size[c] for c in shape) for shape in _SPECS[fn].inputs)
        f = _ROUTINES[key] = unrolled(fn, shapes)
    return f


def _correct(
    routine: Callable[..., Any],
    args: tuple[np.ndarray, ...],
    rows: tuple[list[Any], ...] | None,
    nis_gate: float | None,
    name: str,
    L_prior: Any,
) -> _Posterior:
    """The measurement update of both filters with its guards: ``routine`` (the KF's
    `_linear_update` or the UKF's `_measurement_update`) on the entries of ``args``:
    the prediction x (..., n) and P (..., n, n), then the model, with the measurement
    noise R (m, m) or one per run fourth, and last the data (z or y, (..., m)) whose
    finiteness decides which runs are skipped; chol(P) when known (``L_prior``). For
    one run (x (n,)) ``rows`` are the same inputs as floats.

    Inputs other than x and the data may lack the leading axes (one covariance for every
    run): their entries are then floats and the covariance part of the update is done
    once for all runs. One run (x (n,)) is done on floats throughout.

    A joint covariance that is not positive definite is repaired (counted) and the
    update done again (`_SPECS` gives its S0, Pxz and y), or `FilterError` says which
    covariance is not finite. A run whose data is not finite is skipped (nis, loglik
    nan); a run over the NIS gate is gated. Both keep the prediction.
    """
    x, P, R, data = args[0], args[1], args[3], args[-1]
    n, m = x.shape[-1], R.shape[-1]
    update = _routine(routine, n, m)
    if rows is not None:  # one run, every entry a float: the common case, nothing to reject
        try:
            flat, Lp, A, Ls, nis, det_Ls, det_Lp = update(*rows, math.sqrt)
        except (ValueError, ZeroDivisionError):  # sqrt(< 0), a zero pivot
            det_Ls = math.nan
        if (
            0.0 < det_Ls < math.inf and 0.0 < det_Lp < math.inf and nis < math.inf
            and (nis_gate is None or nis <= nis_gate)
        ):  # fmt: skip
            post = np.array(flat)
            loglik = -0.5 * (nis + m * LOG_2PI) - math.log(det_Ls)
            fields = (post[:n], post[n:].reshape(n, n), Lp, A, Ls, nis, loglik, None, None, 0)
            return _NEW(_Posterior, fields)  # tuple.__new__: a third of the named tuple's
    lead = x.shape[:-1]
    cores = _cores(routine)
    entries = [_entries(a, core) for a, core in zip(args, cores, strict=True)]
    # one covariance for every run: its entries are floats, and stay floats under math.sqrt
    shared = all(a.ndim == c for a, c in zip(args[1:-1], cores[1:-1], strict=True))
    repaired = 0
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        got: Any = None
        if shared:
            with contextlib.suppress(ValueError, ZeroDivisionError):  # sqrt(< 0), a zero pivot
                got = update(*entries, math.sqrt)
        else:
            got = update(*entries, np.sqrt)
        if got is not None and _positive(got[5]) and _positive(got[6]):
            half_logdet = np.log(got[5])  # every pivot positive and finite
        else:
            ok = False if got is None else _pivots_ok(got[3], got[1])
            if not np.all(ok):
                S0, Pxz, y = _joint_of(routine, args)
                bad = np.logical_not(ok)
                if not shared:
                    bad = bad.reshape(lead)
                S, Pxz, P_fixed, repaired = _joint_repaired(S0 + R, Pxz, P, name, bad)
                fixed = (_entries(P_fixed, 2), _entries(S, 2), [[0.0] * m] * m, _entries(Pxz, 2))
                got = _routine(_measurement_update, n, m)(
                    entries[0], *fixed, _entries(y, 1), np.sqrt
                )
                if not np.all(_pivots_ok(got[3], got[1])):
                    raise FilterError(f"{name} is not positive definite and could not be repaired")
            half_logdet = np.log(_array([row[-1] for row in got[3]], (m,), lead)).sum(axis=-1)
        flat, Lp, A, Ls, nis, _, _ = got
    size = math.prod(lead)
    nis = np.array(np.broadcast_to(nis, (size,))).reshape(lead)  # flat over the runs
    half_logdet = np.broadcast_to(half_logdet, (size,)).reshape(lead)
    loglik = -0.5 * (nis + m * LOG_2PI) - half_logdet
    x_post = _array(flat[:n], (n,), lead)
    P_post = _array(flat[n:], (n, n), lead)
    finite = None
    if not np.isfinite(nis).all():
        # a run with a non-finite z (or state) is skipped
        finite = np.isfinite(data).all(axis=-1) & np.isfinite(x).all(axis=-1)
        if finite.all():
            finite = None
    if finite is None and (nis_gate is None or np.all(nis <= nis_gate)):
        return _Posterior(x_post, P_post, Lp, A, Ls, nis, loglik, repaired=repaired)
    accepted = np.ones(lead, dtype=bool) if nis_gate is None else np.asarray(nis <= nis_gate)
    skipped = np.zeros(lead, dtype=bool)
    if finite is not None:
        accepted = accepted & finite
        skipped = ~finite
    gated = ~(accepted | skipped)
    rejected = ~accepted
    L_post = None
    if L_prior is not None:
        prior = L_prior if isinstance(L_prior, np.ndarray) else _lower(L_prior, lead)
        L_post = np.where(rejected[..., None, None], prior, _lower(Lp, lead))
    return _Posterior(
        np.where(rejected[..., None], x, x_post),
        np.where(rejected[..., None, None], P, P_post),
        L_post, A, Ls,
        np.where(skipped, np.nan, nis),
        np.where(skipped, np.nan, loglik),
        gated, skipped, repaired,
    )  # fmt: skip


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
        self.Q = Q
        self.R = R
        #: Chi-square gate on NIS; None = off (the default).
        self.nis_gate: float | None = None
        #: How many times a covariance had to be repaired to factor it (summed over runs).
        self.recoveries = 0
        #: The last update's routine and inputs (for `y` and `S`).
        self._last: tuple[Callable[..., Any], tuple[np.ndarray, ...]] | None = None
        self._gain: tuple[list[list[Any]], list[list[Any]], tuple[int, ...]] | None = None
        self._what = f"{self._name} covariance"

    @property
    def y(self) -> np.ndarray:
        """Innovation z - z_pred of the last update (..., m), formed when read."""
        if self._last is None:
            return np.zeros(self.dim_z)
        routine, args = self._last
        return _joint_of(routine, args)[2]

    @property
    def S(self) -> np.ndarray:
        """Innovation covariance of the last update (..., m, m), formed when read."""
        if self._last is None:
            return np.eye(self.dim_z)
        routine, args = self._last
        return _joint_of(routine, args)[0] + args[3]

    @property
    def K(self) -> np.ndarray:
        """Kalman gain Pxz S^-1 of the last update (..., n, m), formed when read."""
        if self._gain is None:
            return np.zeros((self.dim_x, self.dim_z))
        A_rows, Ls_rows, lead = self._gain
        A = _array([v for row in A_rows for v in row], (len(A_rows), len(Ls_rows)), lead)
        Ls = _lower(Ls_rows, lead)
        return np.linalg.solve(Ls.swapaxes(-1, -2), A.swapaxes(-1, -2)).swapaxes(-1, -2)

    @property
    def P(self) -> np.ndarray:
        """State covariance (..., n, n), exactly symmetric (set: its lower triangle mirrored)."""
        return self._P

    @P.setter
    def P(self, value: Any) -> None:
        self._P = symmetrise(np.asarray(value, dtype=float))
        self._L: Any = None  # chol(P) when known: an array or rows of entries

    @property
    def R(self) -> np.ndarray:
        """Measurement noise (m, m) of an update (read-only: assign a new one)."""
        return self._R

    @R.setter
    def R(self, value: Any) -> None:
        self._R = _read_only(_as_matrix(value, (self.dim_z, self.dim_z), "R"))
        self._R_rows = self._R.tolist()

    def _noise_rows(self, R: np.ndarray) -> list[list[float]]:
        """R as rows of floats (the filter's own made once)."""
        return self._R_rows if R is self._R else R.tolist()

    @property
    def Q(self) -> np.ndarray:
        """Process noise (n, n) of a step, exactly symmetric (set: its lower triangle mirrored)."""
        return self._Q

    @Q.setter
    def Q(self, value: Any) -> None:
        self._Q = symmetrise(_as_matrix(value, (self.dim_x, self.dim_x), "Q"))

    def _propagate(self, dt: Any, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The prediction (x, P) of every run over dt (...) with process noise Q."""
        raise NotImplementedError

    def _correction(self, z: np.ndarray, R: np.ndarray, model: Any) -> Correction:
        """The update routine, its inputs (see `_correct`) and, for one run, the inputs
        as rows of floats, for measurement z (..., m) with noise R under ``model``
        (None: the filter's own)."""
        raise NotImplementedError

    def predict(self, dt: Any = 1.0, Q: np.ndarray | None = None) -> None:
        """Prior over dt (s): a float for every run, or one per run (...); nothing for the
        runs whose dt is not > 0 (or NaN).

        ``Q`` is this step's process noise (n, n) or one per run (..., n, n); default ``self.Q``.
        """
        if Q is None:
            Qk = self._Q
        else:
            Qk = np.asarray(Q, dtype=float)
            if Qk.ndim == 0:
                Qk = Qk * np.eye(self.dim_x)
            if Qk.shape[-2:] != (self.dim_x, self.dim_x):
                raise ValueError(
                    f"Q must have shape (..., {self.dim_x}, {self.dim_x}), got {Qk.shape}"
                )
            Qk = symmetrise(Qk)
        self._predict(dt, Qk)

    def _predict(self, dt: Any, Qk: np.ndarray) -> None:
        """`predict` with a Q known to be exactly symmetric."""
        moving = None
        if isinstance(dt, (int, float)):
            if not dt > 0:
                return
        else:
            dt = np.asarray(dt, dtype=float)
            moving = dt > 0
            if not moving.any():
                return
        x, P = self._propagate(dt, Qk)  # P exactly symmetric, as P and Q are
        if moving is not None and not moving.all():
            x = np.where(moving[..., None], x, self.x)
            P = np.where(moving[..., None, None], P, self._P)
        self.x = x
        self._P = P
        self._L = None

    def _update(self, z: Any, R: Any, model: Any) -> _Posterior:
        zz = np.asarray(z, dtype=float)
        lead = self.x.shape[:-1]
        Rm = self.R if R is None else _as_noise(R, lead, zz.shape[-1])
        m = Rm.shape[-1]
        if zz.shape != (*lead, m):
            raise ValueError(f"measurement must have shape {(*lead, m)}, got {zz.shape}")
        routine, args, rows = self._correction(zz, Rm, model)
        self._last = (routine, args)
        post = _correct(routine, args, rows, self.nis_gate, self._what, self._L)
        self.x, self._P, self._L, A, Ls, _, _, _, _, repaired = post
        self._gain = (A, Ls, lead)
        if repaired:
            self.recoveries += repaired
        return post

    def update_runs(self, z: Any, R: Any = None, model: Any = None) -> Estimates:
        """Correct every run with its measurement z (..., m); the vectorised `update`.

        ``R`` (m, m), or one per run (..., m, m), and ``model`` (the KF's H, the UKF's hx)
        replace the filter's own for this step, with their own measurement dimension m.
        """
        post = self._update(z, R, model)
        none = np.zeros(np.shape(post.nis), dtype=bool)
        return Estimates(
            post.x,
            post.P,
            np.asarray(post.nis),
            np.asarray(post.loglik),
            none if post.gated is None else post.gated,
            none if post.skipped is None else post.skipped,
        )

    def _estimate(self, post: _Posterior) -> Estimate:
        x, P, _, _, _, nis, loglik, gated, skipped, _ = post
        if gated is None:
            if nis.__class__ is float:  # the float path (else a 0-d array)
                return _NEW(Estimate, (x, P, nis, loglik, False, False))
            return Estimate(x, P, float(nis), float(loglik))
        return Estimate(x, P, float(nis), float(loglik), bool(gated), bool(skipped))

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

    def _propagate(self, dt: Any, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x = F x, P = F P F^T + Q."""
        if self._F_is_I:
            return self.x, self._P + Q
        F = self.F
        P = F.dot(self.P).dot(F.T) if self.P.ndim == 2 else F @ self.P @ F.T
        return self.x.dot(F.T), symmetrise(P + Q)

    @property
    def H(self) -> np.ndarray:
        """Measurement model (m, n) (read-only: assign a new one)."""
        return self._H

    @H.setter
    def H(self, value: Any) -> None:
        self._H = _read_only(_as_matrix(value, (self.dim_z, self.dim_x), "H"))
        self._H_rows = self._H.tolist()

    def _correction(self, z: np.ndarray, R: np.ndarray, model: Any) -> Correction:
        """`_linear_update` with H (or this step's ``model``)."""
        x, P = self.x, self._P
        if model is None:
            H, H_rows = self._H, self._H_rows
        else:
            H = _as_matrix(model, (R.shape[-1], self.dim_x), "H")
            H_rows = H.tolist()
        rows = None
        if x.ndim == 1:
            R_rows = self._R_rows if R is self._R else R.tolist()
            rows = (x.tolist(), P.tolist(), H_rows, R_rows, z.tolist())
        return _linear_update, (x, P, H, R, z), rows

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


def _products_by_entry(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A @ B for stacks (runs, a, k) @ (runs, k, b), written into an entry-major block
    (a, b, runs) (the layout `_entries` reads without a copy; numpy writes it as fast as
    the stack's own). Joining A's of two products into one instead costs more than the
    second product: numpy copies along a last axis of 3-7 entries in pieces that small."""
    runs, a, b = A.shape[0], A.shape[1], B.shape[2]
    out = np.empty((a, b, runs)).transpose(2, 0, 1)
    return np.matmul(A, B, out=out)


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
        """chol(P), computed once per covariance (the guard repairs and counts); the
        update hands it over as rows of entries."""
        L = self._L
        if L is None:
            L, repaired = cholesky(self.P, "UKF state covariance P")
            self.recoveries += repaired
        elif not isinstance(L, np.ndarray):
            L = _lower(L, self.P.shape[:-2])
        self._L = L
        return L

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

    def _joint(self, m: int, model: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sigma points redrawn from the prediction (``sigmas_f``), through hx (``sigmas_h``):
        zp and S0 = sum Wc dz dz^T by the unscented transform (S = S0 + R), Pxz =
        sum Wc dx dz^T (eqs. 25, 27)."""
        hx = self.hx if model is None else model
        N = self.points.num_sigmas
        dx = self.points.offsets(self._factor())  # sigmas_f - x
        self.sigmas_f = dx + _rows(self.x, N)
        self.sigmas_h = self._map(hx, self.sigmas_f, m)
        zp = _weighted_sum(self.Wm, self.sigmas_h)
        dz = self.sigmas_h - _rows(zp, N)
        dzW = _times_rows(dz, self.Wc)
        if dz.ndim == 2:
            return dz.T.dot(dzW), dx.T.dot(dzW), zp
        return (
            _products_by_entry(dz.swapaxes(-1, -2), dzW),
            _products_by_entry(dx.swapaxes(-1, -2), dzW),
            zp,
        )

    def _correction(self, z: np.ndarray, R: np.ndarray, model: Any) -> Correction:
        """`_measurement_update` with the sigma points' S0, Pxz and y."""
        x, P = self.x, self._P
        S0, Pxz, zp = self._joint(R.shape[-1], model)
        y = z - zp
        rows = None
        if x.ndim == 1:
            rows = (
                x.tolist(),
                P.tolist(),
                S0.tolist(),
                self._noise_rows(R),
                Pxz.tolist(),
                y.tolist(),
            )
        return _measurement_update, (x, P, S0, R, Pxz, y), rows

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
        # Q times each run's scale, on Q flattened (numpy adds an (n, n) to a stack in
        # n-element pieces, several times slower)
        Qs = (s[:, None] * Q.reshape(-1)).reshape(-1, n, n) if s.shape[0] > 1 else Q * s[0]
        flt._predict(dt if dt.shape[0] > 1 else float(dt[0]), Qs)  # Qs: symmetric, as Q is
        post = flt._update(zk[k], None, None)
        mean[k], cov[k], nis[k], loglik[k] = post.x, post.P, post.nis, post.loglik
        if post.gated is not None:
            gated[k] = post.gated
        if post.skipped is not None:
            skipped[k] = post.skipped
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
