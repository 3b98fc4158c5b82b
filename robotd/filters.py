"""Bayes filters of paper section 4: a linear Kalman filter and an unscented Kalman filter.

Plain numpy, no I/O; time comes in as ``dt``. The notation follows the paper and filterpy:
state ``x`` with covariance ``P``, motion ``F`` / ``fx(x, dt)`` with process noise ``Q``,
measurement ``H`` / ``hx(x)`` with noise ``R``, innovation ``y`` with covariance ``S``,
gain ``K``. Each ``update`` returns an `Estimate` with the normalised innovation squared
(NIS) ``y^T S^-1 y`` and the log-likelihood ``log N(z; z_pred, S)`` (eq. 29).

Numerical guards: P is symmetrised after every step (the KF uses the Joseph form); a
covariance that cannot be Cholesky-factored is repaired (eigenvalues clipped, counted in
``recoveries``) or a `FilterError` says which matrix failed; a non-finite measurement
never enters the state (the update is skipped and reported); optional chi-square gating
rejects outliers by NIS (off by default); ``dt <= 0`` (or NaN) predicts nothing.

Speed: the matrices here are 3x3 and 4x4, where numpy's per-call Python overhead, not
arithmetic, is the cost. The hot paths therefore call the LAPACK gufuncs behind
``numpy.linalg`` directly (falling back to the public functions) and keep the number of
numpy calls small; ``vectorized=True`` lets the UKF pass all sigma points to ``fx``/``hx``
in one call. The KF goes further for 3 states: sequential scalar updates on Python floats
(`KalmanFilter._scalar_update`), with the matrix Joseph form as the general path.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

try:  # the LAPACK gufuncs behind numpy.linalg, without ~3 us of argument checks per call
    from numpy.linalg import _umath_linalg as _lapack

    _chol_lo: Callable[[np.ndarray], np.ndarray] = _lapack.cholesky_lo
    _inv: Callable[[np.ndarray], np.ndarray] = _lapack.inv
except (ImportError, AttributeError):  # pragma: no cover - other numpy layouts

    def _chol_lo(a: np.ndarray) -> np.ndarray:
        try:
            return np.linalg.cholesky(a)
        except np.linalg.LinAlgError:
            return np.full_like(a, np.nan)

    _inv = np.linalg.inv

# A failed raw factorisation fills its result with nan and sets the FP "invalid" flag; we
# detect the nan ourselves (and repair or raise), so numpy's warning about it is noise.
warnings.filterwarnings("ignore", r"invalid value encountered in (cholesky_lo|inv)", RuntimeWarning)

LOG_2PI = math.log(2.0 * math.pi)
_log = math.log
_fromiter = np.fromiter

FloatArray = np.ndarray
Fx = Callable[[np.ndarray, float], np.ndarray]
Hx = Callable[[np.ndarray], np.ndarray]

__all__ = [
    "SCALAR_MAX_DIM_Z",
    "BatchEstimates",
    "Estimate",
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

    @classmethod
    def _fast(
        cls, mean: np.ndarray, cov: np.ndarray, nis: float, loglik: float,
        gated: bool = False, skipped: bool = False,
    ) -> Estimate:  # fmt: skip
        # The generated frozen __init__ costs ~1 us (object.__setattr__ per field); the
        # filters' hot paths fill the instance dict directly. Same object, same fields.
        e = object.__new__(cls)
        e.__dict__.update(mean=mean, cov=cov, nis=nis, loglik=loglik, gated=gated, skipped=skipped)
        return e


# --------------------------------------------------------------------------------------
# Small dense linear algebra
# --------------------------------------------------------------------------------------


def _repair(A: np.ndarray, floor_rel: float = 1e-12) -> np.ndarray:
    """The symmetric matrix nearest A with eigenvalues >= floor_rel * max(|eig|, tiny)."""
    S = 0.5 * (A + A.T)
    w, V = np.linalg.eigh(S)
    if not float(w.max()) > 0:
        raise FilterError("covariance has no positive eigenvalue; nothing to repair")
    floor = floor_rel * float(w.max())
    return (V * np.maximum(w, floor)) @ V.T


def cholesky(A: np.ndarray, name: str = "matrix") -> tuple[np.ndarray, bool]:
    """Lower Cholesky factor L (L L^T = A) and whether A had to be repaired first.

    Raises `FilterError` naming ``name`` when A is not finite or cannot be repaired.
    """
    with np.errstate(invalid="ignore"):
        L = _chol_lo(A)
    if math.isfinite(L[-1, -1]):
        return L, False
    if not np.all(np.isfinite(A)):
        raise FilterError(f"{name} is not finite: {A.tolist()}")
    try:
        with np.errstate(invalid="ignore"):
            L = _chol_lo(_repair(A))
    except np.linalg.LinAlgError:
        L = np.full_like(A, np.nan)
    if not math.isfinite(L[-1, -1]):
        raise FilterError(f"{name} is not positive definite and could not be repaired")
    return L, True


def _chol_fast(A: np.ndarray, name: str) -> tuple[np.ndarray, bool]:
    # LAPACK fills a failed factor with nan (see the warnings filter above).
    L = _chol_lo(A)
    if math.isfinite(L[-1, -1]):
        return L, False
    return cholesky(A, name)


def _symmetric(P: np.ndarray) -> np.ndarray:
    P = P + P.T
    P *= 0.5
    return P


def _as_matrix(M: Any, shape: tuple[int, int], name: str) -> np.ndarray:
    a = np.array(M, dtype=float)
    if a.ndim == 0:
        a = a * np.eye(shape[0])
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


# --------------------------------------------------------------------------------------
# Shared predict/update plumbing
# --------------------------------------------------------------------------------------


class _Filter:
    """State, noise matrices, gating and the step() driver common to both filters."""

    x: np.ndarray
    P: np.ndarray

    def __init__(self, x0: Any, P0: Any, Q: Any, R: Any, dim_z: int) -> None:
        x = np.array(x0, dtype=float).reshape(-1)
        n = x.shape[0]
        if not np.all(np.isfinite(x)):
            raise ValueError("x0 must be finite")
        self.dim_x = n
        self.dim_z = dim_z
        self.x = x
        self.P = _as_matrix(P0, (n, n), "P0")
        if not float(np.linalg.eigvalsh(self.P).min()) > 0:
            raise FilterError("P0 is not positive definite")
        self.Q = _as_matrix(Q, (n, n), "Q")
        self.R = _as_matrix(R, (dim_z, dim_z), "R")
        #: Chi-square gate on NIS; None = off (the default).
        self.nis_gate: float | None = None
        #: How many times a covariance had to be repaired to factor it.
        self.recoveries = 0
        self._logdet_const = dim_z * LOG_2PI
        self.y = np.zeros(dim_z)
        self.S = np.eye(dim_z)

    def predict(self, dt: float = 1.0, Q: np.ndarray | None = None) -> None:
        raise NotImplementedError

    def update(self, z: Any) -> Estimate:
        raise NotImplementedError

    def step(self, z: Any, dt: float = 1.0) -> Estimate:
        """``predict(dt)`` (nothing when dt <= 0) then ``update(z)``."""
        self.predict(dt)
        return self.update(z)

    def _rejected(self, nis: float, loglik: float, gated: bool) -> Estimate:
        return Estimate._fast(self.x, self.P, nis, loglik, gated, not gated)

    def _check_z(self, z: Any) -> np.ndarray | None:
        """z as a float array, or None when it is not finite (the update is then skipped)."""
        zz = np.asarray(z, dtype=float)
        if zz.shape != (self.dim_z,):
            raise ValueError(f"measurement must have shape ({self.dim_z},), got {zz.shape}")
        return zz if math.isfinite(sum(zz.tolist())) else None


# --------------------------------------------------------------------------------------
# Kalman filter (section 4.3)
# --------------------------------------------------------------------------------------


#: Largest measurement size for which `KalmanFilter` uses scalar updates (dim_x must be 3).
SCALAR_MAX_DIM_Z = 8


class KalmanFilter(_Filter):
    """Linear Kalman filter: x' = F x + w, w ~ N(0, Q); z = H x + v, v ~ N(0, R).

    ``predict(dt, Q)`` uses the given Q (default ``self.Q``) as the noise of this step;
    F is fixed, so ``dt`` only says whether to predict at all (dt <= 0: no prediction).

    Two update paths, equal to rounding (~1e-13): for a 3-state model with at most
    `SCALAR_MAX_DIM_Z` measurements (the paper's) and a positive-definite R, ``update``
    processes the measurements one scalar at a time on Python floats (`_scalar_update`);
    otherwise, or with ``fast_path = False``, it uses the matrix Joseph form. ``y`` and
    ``S`` are computed on first read after a scalar update. H and R may be reassigned
    (not edited in place) between steps; the derived constants follow.
    """

    _pending: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # z, prior x, P

    def __init__(self, x0: Any, P0: Any, F: Any, H: Any, Q: Any, R: Any) -> None:
        Hm = np.array(H, dtype=float)
        if Hm.ndim != 2:
            raise ValueError(f"H must be a matrix, got shape {Hm.shape}")
        super().__init__(x0, P0, Q, R, Hm.shape[0])
        n = self.dim_x
        self.F = _as_matrix(F, (n, n), "F")
        self.H = _as_matrix(Hm, (self.dim_z, n), "H")
        self._F_is_I = bool(np.array_equal(self.F, np.eye(n)))
        #: Use the scalar-update fast path when it applies (see the class docstring).
        self.fast_path = True
        self._prepare()

    # y and S: public; after a scalar update they are computed from the prior on first read.
    @property
    def y(self) -> np.ndarray:
        """Innovation z - H x of the last update (dim_z,)."""
        if self._pending is not None:
            self._materialise()
        return self._y

    @y.setter
    def y(self, value: np.ndarray) -> None:
        self._pending = None
        self._y = value

    @property
    def S(self) -> np.ndarray:
        """Innovation covariance H P H^T + R of the last update (dim_z, dim_z)."""
        if self._pending is not None:
            self._materialise()
        return self._S

    @S.setter
    def S(self, value: np.ndarray) -> None:
        self._pending = None
        self._S = value

    def _materialise(self) -> None:
        assert self._pending is not None
        z, x, P = self._pending
        self._pending = None
        self._y = z - self.H.dot(x)
        self._S = self.H.dot(P).dot(self.H.T) + self.R

    def _prepare(self) -> None:
        """Constants derived from H and R: Joseph-form blocks and the scalar-update rows."""
        H, R = self.H, self.R
        n, m = self.dim_x, self.dim_z
        self._seen = (H, R)
        self._Ht = np.ascontiguousarray(H.T)
        # Joseph form as one product: [I - KH, K] diag(P, R) [I - KH, K]^T
        self._E = np.hstack([np.eye(n), np.zeros((n, m))])  # [I, 0]
        self._G = np.hstack([H, -np.eye(m)])  # [H, -I]: [I - KH, K] = E - K G
        self._blk = np.zeros((n + m, n + m))
        self._blk[n:, n:] = R
        # Scalar updates need independent measurement noises. A diagonal R has them; any
        # other positive-definite R = L L^T is whitened: z' = L^-1 z, H' = L^-1 H, R' = I.
        # Then log N(z; Hx, S) = log N(z'; H'x, S') - log det L (change of variables).
        self._rows: list[tuple[float, float, float, float]] | None = None
        self._white: list[list[float]] | None = None  # rows of L^-1, or None (diagonal R)
        self._scalar_const = m * LOG_2PI
        if n != 3 or m > SCALAR_MAX_DIM_Z:
            return
        if np.count_nonzero(R - np.diag(np.diagonal(R))) == 0:
            r = np.diagonal(R)
            if not bool(np.all(r > 0)):
                return
            Hw = H
        else:
            L = np.linalg.cholesky(R) if bool(np.all(np.linalg.eigvalsh(R) > 0)) else None
            if L is None:
                return
            Li = np.linalg.inv(L)
            Hw, r = Li @ H, np.ones(m)
            self._white = np.tril(Li).tolist()
            self._scalar_const += 2.0 * float(np.log(np.diagonal(L)).sum())
        self._rows = [
            (h0, h1, h2, ri) for (h0, h1, h2), ri in zip(Hw.tolist(), r.tolist(), strict=True)
        ]

    def predict(self, dt: float = 1.0, Q: np.ndarray | None = None) -> None:
        """x = F x, P = F P F^T + Q; nothing when dt is not > 0."""
        if not dt > 0:
            return
        Qk = self.Q if Q is None else Q
        if self._F_is_I:
            self.P = self.P + Qk
        else:
            F = self.F
            self.x = F.dot(self.x)
            self.P = _symmetric(F.dot(self.P).dot(F.T) + Qk)

    def update(self, z: Any) -> Estimate:
        """Correct with measurement z (dim_z,); returns the posterior `Estimate`."""
        zz = np.asarray(z, dtype=float)
        if zz.shape != (self.dim_z,):
            raise ValueError(f"measurement must have shape ({self.dim_z},), got {zz.shape}")
        zl = zz.tolist()
        if not math.isfinite(sum(zl)):
            return self._rejected(math.nan, math.nan, False)
        if self._seen[0] is not self.H or self._seen[1] is not self.R:
            self._prepare()
        rows = self._rows
        if rows is not None and self.fast_path:
            e = self._scalar_update(rows, zz, zl)
            if e is not None:
                return e
        return self._matrix_update(zz)

    def _scalar_update(
        self, rows: list[tuple[float, float, float, float]], z: np.ndarray, zl: list[float]
    ) -> Estimate | None:
        """Sequential scalar updates of a 3-state prior; None when the matrix path must run.

        For each (whitened) row h with noise r: a = P h, s = h.a + r, k = a / s,
        x += k (z_i - h.x) and the Joseph form (I - k h^T) P (I - k h^T)^T + r k k^T,
        which for one scalar expands exactly to P - k a^T + d k^T with d = s k - a (the
        rounding residual of the gain; the term keeps the Joseph form's first-order
        insensitivity to it). Only the upper triangle is kept, so P stays symmetric.
        By the chain rule the joint NIS is sum y_i^2 / s_i and det S' = prod s_i.
        """
        x, P = self.x, self.P
        x0, x1, x2 = x.tolist()
        (p00, p01, p02), (_, p11, p12), (_, _, p22) = P.tolist()
        if self._white is not None:
            zl = [sum([w * v for w, v in zip(row, zl, strict=True)]) for row in self._white]
        nis, det = 0.0, 1.0
        for (h0, h1, h2, r), zi in zip(rows, zl, strict=True):
            a0 = p00 * h0 + p01 * h1 + p02 * h2
            a1 = p01 * h0 + p11 * h1 + p12 * h2
            a2 = p02 * h0 + p12 * h1 + p22 * h2
            s = h0 * a0 + h1 * a1 + h2 * a2 + r
            if not s > 0:  # P not positive semi-definite or not finite
                return None
            yi = zi - (h0 * x0 + h1 * x1 + h2 * x2)
            k0, k1, k2 = a0 / s, a1 / s, a2 / s
            x0 += k0 * yi
            x1 += k1 * yi
            x2 += k2 * yi
            nis += yi * yi / s
            det *= s
            d0, d1, d2 = s * k0 - a0, s * k1 - a1, s * k2 - a2
            p00 = p00 - k0 * a0 + d0 * k0
            p01 = p01 - k0 * a1 + d0 * k1
            p02 = p02 - k0 * a2 + d0 * k2
            p11 = p11 - k1 * a1 + d1 * k1
            p12 = p12 - k1 * a2 + d1 * k2
            p22 = p22 - k2 * a2 + d2 * k2
        if not (p00 > 0 and p11 > 0 and p22 > 0):  # lost definiteness: the reference decides
            return None
        if not 1e-300 < det < 1e300:  # log det S from one product, unless it would under/overflow
            return None
        self._pending = (z, x, P)
        loglik = -0.5 * (nis + _log(det) + self._scalar_const)
        if self.nis_gate is not None and nis > self.nis_gate:
            return self._rejected(nis, loglik, True)
        self.x = _fromiter((x0, x1, x2), float, 3)
        self.P = _fromiter((p00, p01, p02, p01, p11, p12, p02, p12, p22), float, 9).reshape(3, 3)
        return Estimate._fast(self.x, self.P, nis, loglik)

    def _matrix_update(self, z: np.ndarray) -> Estimate:
        """The general update: Joseph form in matrices (the reference for the scalar path)."""
        H, P, x = self.H, self.P, self.x
        y = z - H.dot(x)  # innovation
        PHt = P.dot(self._Ht)
        S = H.dot(PHt) + self.R  # innovation covariance
        L, fixed = _chol_fast(S, "KF innovation covariance S")
        Li = _inv(L)
        e = Li.dot(y)  # whitened innovation: nis = |e|^2
        nis = float(e.dot(e))
        self.y, self.S = y, S
        self.recoveries += fixed
        logdet = 2.0 * sum(map(_log, L.diagonal().tolist()))
        loglik = -0.5 * (nis + logdet + self._logdet_const)
        if self.nis_gate is not None and nis > self.nis_gate:
            return self._rejected(nis, loglik, True)
        K = PHt.dot(Li.T.dot(Li))  # K = P H^T S^-1
        self.x = x + K.dot(y)
        # Joseph form (I - KH) P (I - KH)^T + K R K^T, written as N diag(P, R) N^T
        N = self._E - K.dot(self._G)
        blk = self._blk
        blk[: self.dim_x, : self.dim_x] = P
        self.P = _symmetric(N.dot(blk).dot(N.T))
        return Estimate._fast(self.x, self.P, nis, loglik)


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
        self._signs = np.vstack([np.zeros(n), np.eye(n), -np.eye(n)])  # (2n+1, n)
        # Constant matrices that turn the per-step sums into single products (fewer numpy
        # calls on tiny arrays): centring C (Y - mean = C Y), weighted centring Cw = diag(Wc) C,
        # and [signs | 1] so that [signs | 1] [L^T; x] stacks the sigma points.
        N = 2 * n + 1
        self.C = np.eye(N) - np.outer(np.ones(N), self.Wm)
        self.Cw = self.Wc[:, None] * self.C
        # With Lp = chol(P), the deviations are sqrt(n + lambda) * (+-columns of Lp); the
        # factor sits in these constants so the hot path factors P itself.
        root = math.sqrt(self.scale)
        self._signs1 = np.hstack([root * self._signs, np.ones((N, 1))])
        # Pxz = sum_i Wc_i dX_i dZ_i^T = Lp (G Z), with G = root (diag(Wc) signs)^T: the mean
        # of Z cancels because the +- weights are equal.
        self.G = root * (self._signs * self.Wc[:, None]).T

    @property
    def num_sigmas(self) -> int:
        return 2 * self.n + 1

    def sqrt(self, P: np.ndarray) -> tuple[np.ndarray, bool]:
        """Lower L with L L^T = (n + lambda) P, and whether P had to be repaired first."""
        return _chol_fast(self.scale * P, "UKF state covariance P")

    def sigma_points(self, x: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Sigma points (2n+1, n) for mean x (n,) and covariance P (n, n)."""
        L, _ = self.sqrt(P)
        return x + self._signs.dot(L.T)

    def _stack(self, x: np.ndarray, Lp: np.ndarray, buf: np.ndarray) -> np.ndarray:
        # sigma points x, x +- root * Lp[:, k] (Lp = chol(P)) in one product; buf: (n+1, n)
        buf[:-1] = Lp.T
        buf[-1] = x
        return self._signs1.dot(buf)


def unscented_transform(
    Y: np.ndarray, Wm: np.ndarray, Wc: np.ndarray, noise: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 3: weighted mean and covariance (+ additive noise) of transformed points Y."""
    mean = Wm.dot(Y)
    d = Y - mean
    cov = (d.T * Wc).dot(d)
    if noise is not None:
        cov += noise
    return mean, _symmetric(cov)


class UnscentedKalmanFilter(_Filter):
    """UKF (Algorithm 4) with Van der Merwe sigma points, additive noises Q and R.

    ``fx(x, dt) -> x'`` is the motion model and ``hx(x) -> z`` the measurement model. With
    ``vectorized=True`` both are called once on all sigma points (rows of a (2n+1, n)
    array) and must return (2n+1, n) / (2n+1, dim_z); otherwise once per point.
    As filterpy >= 2.0 does, the sigma points are redrawn from the predicted mean and
    covariance before each update. On a linear model this equals `KalmanFilter`.
    """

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
        self._buf = np.empty((self.dim_x + 1, self.dim_x))

    def _map_f(self, X: np.ndarray, dt: float) -> np.ndarray:
        if self.vectorized:
            return np.asarray(self.fx(X, dt), dtype=float)
        Y = np.empty_like(X)
        for i, s in enumerate(X):
            Y[i] = self.fx(s, dt)
        return Y

    def _map_h(self, X: np.ndarray) -> np.ndarray:
        if self.vectorized:
            return np.asarray(self.hx(X), dtype=float)
        Z = np.empty((X.shape[0], self.dim_z))
        for i, s in enumerate(X):
            Z[i] = self.hx(s)
        return Z

    def predict(self, dt: float = 1.0, Q: np.ndarray | None = None) -> None:
        """Prior from sigma points through fx (eq. 24); nothing when dt is not > 0."""
        if not dt > 0:
            return
        pts = self.points
        Lp, fixed = _chol_fast(self.P, "UKF state covariance P")
        self.recoveries += fixed
        Y = self._map_f(pts._stack(self.x, Lp, self._buf), dt)  # eq. 24
        # unscented transform (Algorithm 3): mean sum Wm Y, covariance sum Wc dY dY^T + Q
        dY = pts.C.dot(Y)
        self.x = self.Wm.dot(Y)
        self.P = _symmetric(dY.T.dot(pts.Cw.dot(Y)) + (self.Q if Q is None else Q))

    def update(self, z: Any) -> Estimate:
        """Correct with measurement z (eqs. 25-28); returns the posterior `Estimate`."""
        z = self._check_z(z)
        if z is None:
            return self._rejected(math.nan, math.nan, False)
        x, P, pts = self.x, self.P, self.points
        Lp, fixed = _chol_fast(P, "UKF state covariance P")  # sigma points redrawn ...
        Z = self._map_h(pts._stack(x, Lp, self._buf))  # ... and mapped into measurement space
        zp = self.Wm.dot(Z)  # predicted measurement mu (eq. 25)
        S = pts.C.dot(Z).T.dot(pts.Cw.dot(Z)) + self.R  # P_phi = sum Wc dZ dZ^T + R (eq. 25)
        Pxz = Lp.dot(pts.G.dot(Z))  # sum Wc dX dZ^T (eq. 27)
        Ls, fixed_s = _chol_fast(S, "UKF innovation covariance S")
        Li = _inv(Ls)
        y = z - zp  # residual (eq. 26)
        e = Li.dot(y)
        nis = float(e.dot(e))
        self.y, self.S = y, S
        self.recoveries += fixed + fixed_s
        logdet = 2.0 * sum(map(_log, Ls.diagonal().tolist()))
        loglik = -0.5 * (nis + logdet + self._logdet_const)
        if self.nis_gate is not None and nis > self.nis_gate:
            return self._rejected(nis, loglik, True)
        W = Li.dot(Pxz.T)  # K = Pxz S^-1 = W^T Li
        self.x = x + W.T.dot(e)  # x + K y (eq. 28)
        self.P = _symmetric(P - W.T.dot(W))  # P - K S K^T (eq. 28)
        return Estimate._fast(self.x, self.P, nis, loglik)


# --------------------------------------------------------------------------------------
# Batch path: many recorded runs at once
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
    shared_covariance: bool  # True when the covariance sequence was computed once for all runs


def _scales(q_scale: Any, runs: int, steps: int) -> tuple[np.ndarray, bool]:
    if q_scale is None:
        return np.ones(steps), True
    s = np.asarray(q_scale, dtype=float)
    if s.shape == (steps,):
        return s, True
    if s.shape != (runs, steps):
        raise ValueError(f"q_scale must have shape ({steps},) or ({runs}, {steps}), got {s.shape}")
    if runs > 0 and np.array_equal(s, np.broadcast_to(s[:1], s.shape)):
        return s[0], True
    return s, False


def _batch_outputs(runs: int, steps: int, n: int) -> BatchEstimates:
    return BatchEstimates(
        np.empty((runs, steps, n)),
        np.empty((runs, steps, n, n)),
        np.empty((runs, steps)),
        np.empty((runs, steps)),
        np.zeros((runs, steps), dtype=bool),
        np.zeros((runs, steps), dtype=bool),
        False,
    )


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
    when None) and not at all when that scale is not > 0 (dt <= 0), then updates.
    When every run shares the scales, every z is finite and gating is off, P, S and K do not
    depend on the data: they are computed once and only the means run per run (fast path).
    Otherwise every run carries its own covariance (stacked arrays). Either way the result
    equals running `KalmanFilter` on each run (to rounding; see docs/filters.md).
    """
    zs = np.asarray(zs, dtype=float)
    if zs.ndim != 3:
        raise ValueError(f"zs must have shape (runs, steps, dim_z), got {zs.shape}")
    runs, steps, _ = zs.shape
    kf = KalmanFilter(x0, P0, F, H, Q, R)
    n = kf.dim_x
    scales, shared = _scales(q_scale, runs, steps)
    out = _batch_outputs(runs, steps, n)
    finite = np.isfinite(zs).all(axis=2)
    if shared and nis_gate is None and bool(finite.all()):
        out.shared_covariance = True
        _batch_kf_shared(kf, zs, scales, out)
        return out
    _batch_kf_stacked(kf, zs, np.broadcast_to(scales, (runs, steps)), finite, nis_gate, out)
    return out


def _batch_kf_shared(
    kf: KalmanFilter, zs: np.ndarray, scales: np.ndarray, out: BatchEstimates
) -> None:
    runs, steps, m = zs.shape
    F, H = kf.F, kf.H
    X = np.broadcast_to(kf.x, (runs, kf.dim_x)).copy()
    P = kf.P
    const = m * LOG_2PI
    for k in range(steps):
        s = float(scales[k])
        if s > 0:
            X = X @ F.T
            P = _symmetric(F @ P @ F.T + kf.Q * s)
        PHt = P @ H.T
        S = H @ PHt + kf.R
        L, _ = cholesky(S, "KF innovation covariance S")
        Li = np.linalg.inv(L)
        K = PHt @ Li.T @ Li
        Yk = zs[:, k, :] - X @ H.T  # innovations of every run
        E = Yk @ Li.T
        nis = np.einsum("ij,ij->i", E, E)
        X = X + Yk @ K.T
        A = np.eye(kf.dim_x) - K @ H
        P = _symmetric(A @ P @ A.T + K @ kf.R @ K.T)
        out.mean[:, k] = X
        out.cov[:, k] = P
        out.nis[:, k] = nis
        out.loglik[:, k] = -0.5 * (nis + 2.0 * np.log(np.diagonal(L)).sum() + const)


def _batch_kf_stacked(
    kf: KalmanFilter,
    zs: np.ndarray,
    scales: np.ndarray,
    finite: np.ndarray,
    nis_gate: float | None,
    out: BatchEstimates,
) -> None:
    runs, steps, m = zs.shape
    n = kf.dim_x
    F, H, Ht, R, Q = kf.F, kf.H, kf.H.T, kf.R, kf.Q
    X = np.broadcast_to(kf.x, (runs, n)).copy()
    P = np.broadcast_to(kf.P, (runs, n, n)).copy()
    eye = np.eye(n)
    const = m * LOG_2PI
    for k in range(steps):
        s = scales[:, k]
        moving = s > 0
        if moving.any():
            Pp = F @ P @ F.T + Q * np.where(moving, s, 0.0)[:, None, None]
            P = np.where(moving[:, None, None], _symmetric_stack(Pp), P)
            X = np.where(moving[:, None], X @ F.T, X)
        PHt = P @ Ht
        S = H @ PHt + R
        L = np.linalg.cholesky(S)
        Li = np.linalg.inv(L)
        Yk = zs[:, k, :] - X @ Ht
        ok = finite[:, k]
        Yk = np.where(ok[:, None], Yk, 0.0)
        E = np.einsum("rij,rj->ri", Li, Yk)
        nis = np.einsum("ri,ri->r", E, E)
        logdet = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
        loglik = -0.5 * (nis + logdet + const)
        accept = ok.copy()
        if nis_gate is not None:
            gated = ok & (nis > nis_gate)
            out.gated[:, k] = gated
            accept &= ~gated
        K = PHt @ np.swapaxes(Li, 1, 2) @ Li
        Xn = X + np.einsum("rij,rj->ri", K, Yk)
        A = eye - K @ H
        Pn = _symmetric_stack(A @ P @ np.swapaxes(A, 1, 2) + K @ R @ np.swapaxes(K, 1, 2))
        X = np.where(accept[:, None], Xn, X)
        P = np.where(accept[:, None, None], Pn, P)
        out.skipped[:, k] = ~ok
        out.mean[:, k] = X
        out.cov[:, k] = P
        out.nis[:, k] = np.where(ok, nis, np.nan)
        out.loglik[:, k] = np.where(ok, loglik, np.nan)


def _symmetric_stack(P: np.ndarray) -> np.ndarray:
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def batch_ukf(
    zs: np.ndarray,
    x0: Any,
    P0: Any,
    fx: Callable[[np.ndarray, np.ndarray], np.ndarray],
    hx: Callable[[np.ndarray], np.ndarray],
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
    """UKF over ``runs`` runs at once, every run with its own covariance (stacked arrays).

    ``fx(X, dt)`` and ``hx(X)`` must be vectorised: X has shape (runs, 2n+1, n) and dt
    shape (runs, 1, 1). ``dts`` (runs, steps) or (steps,) are passed to fx; ``q_scale`` as
    in `batch_kf` (default dts / 1). Same arithmetic as `UnscentedKalmanFilter` per run.
    """
    zs = np.asarray(zs, dtype=float)
    if zs.ndim != 3:
        raise ValueError(f"zs must have shape (runs, steps, dim_z), got {zs.shape}")
    runs, steps, m = zs.shape
    x = np.array(x0, dtype=float).reshape(-1)
    n = x.shape[0]
    P0m = _as_matrix(P0, (n, n), "P0")
    Qm = _as_matrix(Q, (n, n), "Q")
    Rm = _as_matrix(R, (m, m), "R")
    pts = MerweScaledSigmaPoints(n, alpha, beta, kappa)
    Wm, Wc, signs = pts.Wm, pts.Wc, pts._signs
    dt_all = np.broadcast_to(np.asarray(dts, dtype=float), (runs, steps))
    scales = np.broadcast_to(
        dt_all if q_scale is None else np.asarray(q_scale, float), (runs, steps)
    )
    finite = np.isfinite(zs).all(axis=2)
    out = _batch_outputs(runs, steps, n)
    X = np.broadcast_to(x, (runs, n)).copy()
    P = np.broadcast_to(P0m, (runs, n, n)).copy()
    const = m * LOG_2PI

    def spread(P: np.ndarray) -> np.ndarray:
        L = np.linalg.cholesky(pts.scale * P)  # (runs, n, n)
        return np.einsum("sj,rij->rsi", signs, L)  # (runs, 2n+1, n): +-columns of L

    for k in range(steps):
        s = scales[:, k]
        moving = s > 0
        if moving.any():
            Y = np.asarray(fx(X[:, None, :] + spread(P), dt_all[:, k, None, None]), dtype=float)
            Xp = np.einsum("s,rsi->ri", Wm, Y)
            D = Y - Xp[:, None, :]
            Pp = (
                np.einsum("rsi,s,rsj->rij", D, Wc, D) + Qm * np.where(moving, s, 0.0)[:, None, None]
            )
            X = np.where(moving[:, None], Xp, X)
            P = np.where(moving[:, None, None], _symmetric_stack(Pp), P)
        dX = spread(P)
        Z = np.asarray(hx(X[:, None, :] + dX), dtype=float)  # (runs, 2n+1, m)
        zp = np.einsum("s,rsi->ri", Wm, Z)
        dZ = Z - zp[:, None, :]
        dZw = dZ * Wc[None, :, None]
        S = np.einsum("rsi,rsj->rij", dZ, dZw) + Rm
        Pxz = np.einsum("rsi,rsj->rij", dX, dZw)
        Ls = np.linalg.cholesky(S)
        Li = np.linalg.inv(Ls)
        ok = finite[:, k]
        Yk = np.where(ok[:, None], zs[:, k, :] - zp, 0.0)
        E = np.einsum("rij,rj->ri", Li, Yk)
        nis = np.einsum("ri,ri->r", E, E)
        logdet = 2.0 * np.log(np.diagonal(Ls, axis1=1, axis2=2)).sum(axis=1)
        accept = ok.copy()
        if nis_gate is not None:
            gated = ok & (nis > nis_gate)
            out.gated[:, k] = gated
            accept &= ~gated
        W = Li @ np.swapaxes(Pxz, 1, 2)  # (runs, m, n)
        Xn = X + np.einsum("rji,rj->ri", W, E)
        Pn = _symmetric_stack(P - np.swapaxes(W, 1, 2) @ W)
        X = np.where(accept[:, None], Xn, X)
        P = np.where(accept[:, None, None], Pn, P)
        out.skipped[:, k] = ~ok
        out.mean[:, k] = X
        out.cov[:, k] = P
        out.nis[:, k] = np.where(ok, nis, np.nan)
        out.loglik[:, k] = np.where(ok, -0.5 * (nis + logdet + const), np.nan)
    return out
