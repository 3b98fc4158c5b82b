"""KF/UKF: agreement with each other and with filterpy 2.0, consistency (NEES/NIS), guards, batch."""

from __future__ import annotations

import math
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter as FpKF
from filterpy.kalman import MerweScaledSigmaPoints as FpPoints
from filterpy.kalman import UnscentedKalmanFilter as FpUKF
from scipy.stats import chi2, multivariate_normal

from robotd import filters
from robotd.config import GeometryConfig
from robotd.filters import (
    FilterError,
    KalmanFilter,
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,
    batch_kf,
    batch_ukf,
    cholesky,
    unscented_transform,
)
from robotd.kinematics import Kinematics

H = np.array(Kinematics.from_geometry(GeometryConfig()).H)
HT = np.ascontiguousarray(H.T)
Q = 0.5 * np.eye(3)
R = 0.5 * np.eye(4)
P0 = 5.0 * np.eye(3)


def fx_id(x: np.ndarray, dt: float) -> np.ndarray:
    return x


def hx_lin(x: np.ndarray) -> np.ndarray:
    return x.dot(HT)


def paper_kf() -> KalmanFilter:
    return KalmanFilter(np.zeros(3), P0, np.eye(3), H, Q, R)


def paper_ukf(vectorized: bool = True) -> UnscentedKalmanFilter:
    return UnscentedKalmanFilter(np.zeros(3), P0, fx_id, hx_lin, Q, R, vectorized=vectorized)


def wheel_data(steps: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return 6.54 + rng.normal(scale=0.7, size=(steps, 4))


def test_ukf_equals_kf_on_linear_model() -> None:
    kf, ukf, ukf_loop = paper_kf(), paper_ukf(), paper_ukf(vectorized=False)
    for z in wheel_data(200, 0):
        a, b, c = kf.step(z, 0.1), ukf.step(z, 0.1), ukf_loop.step(z, 0.1)
        np.testing.assert_allclose(b.mean, a.mean, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.cov, a.cov, rtol=0, atol=1e-9)
        assert abs(b.nis - a.nis) < 1e-9 and abs(b.loglik - a.loglik) < 1e-9
        np.testing.assert_allclose(c.mean, b.mean, rtol=0, atol=1e-10)


def test_kf_matches_filterpy_random_sequences() -> None:
    rng = np.random.default_rng(7)
    for trial in range(5):
        n, m = 3, 4
        F = np.eye(n) + 0.1 * rng.normal(size=(n, n))
        Hr = rng.normal(size=(m, n))
        A = rng.normal(size=(n, n))
        Qr = A @ A.T * 0.1 + 0.01 * np.eye(n)
        B = rng.normal(size=(m, m))
        Rr = B @ B.T + 0.1 * np.eye(m)
        ours = KalmanFilter(np.zeros(n), np.eye(n), F, Hr, Qr, Rr)
        ref = FpKF(n, m)
        ref.x, ref.P, ref.F, ref.H, ref.Q, ref.R = np.zeros(n), np.eye(n), F, Hr, Qr, Rr
        for z in rng.normal(size=(60, m)) * 3:
            ref.predict()
            ref.update(z)
            e = ours.step(z, 1.0)
            np.testing.assert_allclose(
                e.mean, ref.x, rtol=1e-9, atol=1e-9, err_msg=f"trial {trial}"
            )
            np.testing.assert_allclose(e.cov, ref.P, rtol=1e-9, atol=1e-9)
            assert math.isclose(e.loglik, ref.log_likelihood, rel_tol=1e-9, abs_tol=1e-9)


def test_ukf_matches_filterpy_linear_and_nonlinear() -> None:
    # the paper model
    ref = FpUKF(3, 4, 0.1, lambda x: H @ x, lambda x, dt: x, FpPoints(3, 0.1, 2.0, 0.0))
    ref.x, ref.P, ref.Q, ref.R = np.zeros(3), P0.copy(), Q.copy(), R.copy()
    ours = paper_ukf()
    for z in wheel_data(100, 3):
        ref.predict()
        ref.update(z)
        e = ours.step(z, 0.1)
        np.testing.assert_allclose(e.mean, ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(e.cov, ref.P, rtol=0, atol=1e-9)
        assert math.isclose(e.loglik, ref.log_likelihood, abs_tol=1e-9)

    # a nonlinear model: constant-turn unicycle, range-bearing to two beacons
    def f_nl(x: np.ndarray, dt: float) -> np.ndarray:
        px, py, th, v, w = x
        return np.array([px + v * np.cos(th) * dt, py + v * np.sin(th) * dt, th + w * dt, v, w])

    beacons = np.array([[5.0, 2.0], [-3.0, 4.0]])

    def h_nl(x: np.ndarray) -> np.ndarray:
        d = beacons - x[:2]
        return np.concatenate([np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0]) - x[2]])

    rng = np.random.default_rng(11)
    x0 = np.array([0.0, 0.0, 0.3, 1.0, 0.1])
    Pn = np.diag([0.5, 0.5, 0.1, 0.2, 0.05])
    Qn = np.diag([0.01, 0.01, 0.005, 0.02, 0.01])
    Rn = np.diag([0.1, 0.1, 0.01, 0.01])
    for alpha, beta, kappa in ((0.1, 2.0, 0.0), (1.0, 2.0, 1.0), (0.5, 0.0, -1.0)):
        ref = FpUKF(5, 4, 0.2, h_nl, f_nl, FpPoints(5, alpha, beta, kappa))
        ref.x, ref.P, ref.Q, ref.R = x0.copy(), Pn.copy(), Qn.copy(), Rn.copy()
        ours_nl = UnscentedKalmanFilter(x0, Pn, f_nl, h_nl, Qn, Rn, alpha, beta, kappa)
        truth = x0.copy()
        for _ in range(40):
            truth = f_nl(truth, 0.2)
            z = h_nl(truth) + rng.normal(size=4) * np.sqrt(np.diag(Rn))
            ref.predict()
            ref.update(z)
            e = ours_nl.step(z, 0.2)
            np.testing.assert_allclose(e.mean, ref.x, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(e.cov, ref.P, rtol=1e-9, atol=1e-9)
            assert math.isclose(e.loglik, ref.log_likelihood, rel_tol=1e-9, abs_tol=1e-9)


def test_sigma_points_and_unscented_transform() -> None:
    pts = MerweScaledSigmaPoints(3, 0.1, 2.0, 0.0)
    ref = FpPoints(3, 0.1, 2.0, 0.0)
    np.testing.assert_allclose(pts.Wm, ref.Wm, rtol=1e-13)
    np.testing.assert_allclose(pts.Wc, ref.Wc, rtol=1e-13)
    x, P = np.array([1.0, -2.0, 0.5]), np.array([[2, 0.3, 0.1], [0.3, 1, 0.2], [0.1, 0.2, 0.5]])
    X = pts.sigma_points(x, P)
    np.testing.assert_allclose(X, ref.sigma_points(x, P), atol=1e-13)
    mean, cov = unscented_transform(X, pts.Wm, pts.Wc)
    np.testing.assert_allclose(mean, x, atol=1e-12)
    np.testing.assert_allclose(cov, P, atol=1e-12)


def test_loglik_is_gaussian_logpdf_and_nis() -> None:
    kf = paper_kf()
    z = np.array([6.0, 7.0, 6.5, 6.2])
    kf.predict(0.1)
    x, P = kf.x.copy(), kf.P.copy()
    e = kf.update(z)
    S = H @ P @ H.T + R
    y = z - H @ x
    assert math.isclose(e.nis, float(y @ np.linalg.solve(S, y)), rel_tol=1e-10)
    assert math.isclose(e.loglik, multivariate_normal(H @ x, S).logpdf(z), rel_tol=1e-10)


@pytest.mark.parametrize("kind", ["kf", "ukf"])
def test_nees_nis_consistent_on_own_model(kind: str) -> None:
    """Data drawn from the filter's own model: average NEES/NIS inside 95 % chi-square bands."""
    rng = np.random.default_rng(2024)
    # an observable model (vy would be unobservable with the paper's H): add a vy-sensing row
    Hf = np.vstack([H, [0.0, 30.0, 0.0]])
    Rf = 0.5 * np.eye(5)
    Qf = np.diag([0.01, 0.01, 0.02])
    runs, steps = 40, 50
    nees_sum = nis_sum = 0.0
    for _ in range(runs):
        x = rng.multivariate_normal(np.zeros(3), P0)
        if kind == "kf":
            flt: KalmanFilter | UnscentedKalmanFilter = KalmanFilter(
                np.zeros(3), P0, np.eye(3), Hf, Qf, Rf
            )
        else:
            HfT = Hf.T.copy()
            flt = UnscentedKalmanFilter(
                np.zeros(3), P0, fx_id, lambda s, HfT=HfT: s.dot(HfT), Qf, Rf, vectorized=True
            )
        for _ in range(steps):
            x = x + rng.multivariate_normal(np.zeros(3), Qf)
            z = Hf @ x + rng.multivariate_normal(np.zeros(5), Rf)
            e = flt.step(z, 0.1)
            err = x - e.mean
            nees_sum += float(err @ np.linalg.solve(e.cov, err))
            nis_sum += e.nis
    N = runs * steps
    for total, dof in ((nees_sum, 3), (nis_sum, 5)):
        lo, hi = chi2.ppf([0.025, 0.975], N * dof) / N
        assert lo <= total / N <= hi, (total / N, lo, hi)


@pytest.mark.parametrize("make", [paper_kf, paper_ukf])
def test_guards_nonfinite_dt_and_gating(make) -> None:  # type: ignore[no-untyped-def]
    flt = make()
    for z in wheel_data(10, 5):
        flt.step(z, 0.1)
    x, P = flt.x.copy(), flt.P.copy()
    for bad in ([np.nan, 6, 6, 6], [np.inf, 6, 6, 6], [6, -np.inf, 6, np.inf]):
        e = flt.update(np.array(bad))
        assert e.skipped and not e.gated and math.isnan(e.nis) and math.isnan(e.loglik)
        np.testing.assert_array_equal(flt.x, x)
        np.testing.assert_array_equal(flt.P, P)
    with pytest.raises(ValueError, match="shape"):
        flt.update(np.zeros(3))
    for dt in (0.0, -0.1, math.nan):
        flt.predict(dt)
        np.testing.assert_array_equal(flt.P, P)
    flt.predict(5.0, Q=Q * 50)  # a 5 s gap
    assert np.all(np.linalg.eigvalsh(flt.P) > 0)
    e = flt.update(np.array([6.5, 6.5, 6.5, 6.5]))
    assert not e.skipped and np.all(np.isfinite(e.mean))
    # gating: an outlier is rejected and reported, the state stays at the prediction
    flt.nis_gate = 18.467
    flt.predict(0.1, Q)
    xp, Pp = flt.x.copy(), flt.P.copy()
    e = flt.update(np.array([60.0, -40.0, 6.5, 6.5]))
    assert e.gated and e.nis > 18.467 and math.isfinite(e.loglik)
    np.testing.assert_array_equal(e.mean, xp)
    np.testing.assert_array_equal(flt.P, Pp)
    assert not flt.update(np.array([6.5, 6.5, 6.5, 6.5])).gated


@pytest.mark.parametrize("make", [paper_kf, paper_ukf])
def test_long_run_tiny_r_zero_q_stays_spd(make) -> None:  # type: ignore[no-untyped-def]
    """Many steps with R ~ 1e-9 and Q = 0: P stays symmetric positive definite."""
    flt = make()
    flt.R = 1e-9 * np.eye(4)  # reassigned: the KF re-derives its constants
    Z = np.zeros((3, 3))
    z = np.full(4, 6.54)
    for _ in range(20_000):
        flt.predict(0.1, Z)
        e = flt.update(z)
        assert e.cov[0, 1] == e.cov[1, 0]
    np.testing.assert_array_equal(flt.P, flt.P.T)
    assert np.linalg.eigvalsh(flt.P).min() > 0
    np.linalg.cholesky(flt.P)


def test_cholesky_failure_recovers_or_raises() -> None:
    ukf = paper_ukf()
    ukf.P = np.diag([1.0, -1e-3, 1.0])  # indefinite by a hair: repaired, counted
    ukf.predict(0.1)
    assert ukf.recoveries >= 1 and np.all(np.isfinite(ukf.P))
    ukf.P = np.full((3, 3), np.nan)
    with pytest.raises(FilterError, match="not finite"):
        ukf.predict(0.1)
    with pytest.raises(ValueError, match="P0 must be finite"):
        KalmanFilter(np.zeros(3), np.full((3, 3), np.nan), np.eye(3), H, Q, R)
    with pytest.raises(FilterError, match="P0"):
        KalmanFilter(np.zeros(3), -np.eye(3), np.eye(3), H, Q, R)


def test_batch_kf_equals_sequential_both_paths() -> None:
    rng = np.random.default_rng(9)
    runs, steps = 6, 40
    zs = 6.54 + rng.normal(scale=0.5, size=(runs, steps, 4))
    shared = batch_kf(zs, np.zeros(3), P0, np.eye(3), H, Q, R)
    assert shared.shared_covariance
    scales = 1.0 + 0.2 * rng.normal(size=(runs, steps))
    scales[:, 5] = 0.0  # dt = 0 steps
    zs_bad = zs.copy()
    zs_bad[2, 7, 1] = np.nan
    per_run = batch_kf(zs_bad, np.zeros(3), P0, np.eye(3), H, Q, R, q_scale=scales)
    assert not per_run.shared_covariance
    for j in range(runs):
        a, b = paper_kf(), paper_kf()
        for k in range(steps):
            ea = a.step(zs[j, k], 0.1)
            np.testing.assert_allclose(shared.mean[j, k], ea.mean, rtol=0, atol=1e-9)
            np.testing.assert_allclose(shared.cov[j, k], ea.cov, rtol=0, atol=1e-9)
            assert abs(shared.loglik[j, k] - ea.loglik) < 1e-9
            b.predict(scales[j, k], Q * scales[j, k])
            eb = b.update(zs_bad[j, k])
            np.testing.assert_allclose(per_run.mean[j, k], eb.mean, rtol=0, atol=1e-9)
            np.testing.assert_allclose(per_run.cov[j, k], eb.cov, rtol=0, atol=1e-9)
            assert per_run.skipped[j, k] == eb.skipped
            np.testing.assert_allclose(per_run.nis[j, k], eb.nis, rtol=1e-9, atol=1e-9)


def test_batch_ukf_equals_sequential_with_gating() -> None:
    rng = np.random.default_rng(10)
    runs, steps = 4, 30
    zs = 6.54 + rng.normal(scale=0.5, size=(runs, steps, 4))
    zs[1, 10] = [40.0, -30.0, 6.0, 6.0]  # an outlier for the gate
    dts = 0.1 + 0.01 * rng.normal(size=(runs, steps))
    dts[0, 3] = -0.05
    scale = np.where(dts > 0, dts / 0.1, 0.0)
    b = batch_ukf(zs, np.zeros(3), P0, lambda X, dt: X, lambda X: X @ HT, Q, R,
                  dts=dts, q_scale=scale, nis_gate=18.467)  # fmt: skip
    assert b.gated[1, 10]
    for j in range(runs):
        u = paper_ukf()
        u.nis_gate = 18.467
        for k in range(steps):
            u.predict(dts[j, k], Q * scale[j, k])
            e = u.update(zs[j, k])
            np.testing.assert_allclose(b.mean[j, k], e.mean, rtol=0, atol=1e-9)
            np.testing.assert_allclose(b.cov[j, k], e.cov, rtol=0, atol=1e-9)
            assert b.gated[j, k] == e.gated


@pytest.mark.parametrize("runs", [5, 24])
@pytest.mark.parametrize("kind", ["kf", "ukf"])
def test_batch_path_equals_online_path_run_by_run(kind: str, runs: int) -> None:
    """The batch path is the online filter with a leading runs axis: run j of a batch equals
    an online filter fed run j, with jittered dt, dt <= 0, a skipped (non-finite) reading
    and a gated outlier. With 24 runs the stacked factorisations take the closed form
    (the 3 x 3 P and the joint covariance block by block), online LAPACK.

    Mean, covariance and log-likelihood agree to 1e-12. NIS = |Ls^-1 y|^2 carries the
    conditioning of S: at the first update from P0 = 5 I, cond(S) = 4e4, so two
    backward-stable factorisations agree only to about cond(S) * eps = 4e-12 of it (here
    online LAPACK and the batch's closed form are within 1.4e-12 and 1.8e-12 of the value
    in exact rational arithmetic), hence rtol 1e-11 for NIS."""
    rng = np.random.default_rng(21)
    steps = 40
    zs = 6.54 + rng.normal(scale=0.5, size=(runs, steps, 4))
    dts = 0.1 + 0.01 * rng.normal(size=(runs, steps))
    dts[0, 3], dts[2, 9] = 0.0, -0.05
    zs[1, 7, 2] = np.nan
    zs[3, 12, 0] = np.inf
    zs[4, 20] = [40.0, -30.0, 6.0, 6.0]  # an outlier for the gate
    scale = np.where(dts > 0, dts / 0.1, 0.0)
    gate = 18.467
    if kind == "kf":
        b = batch_kf(zs, np.zeros(3), P0, np.eye(3), H, Q, R, q_scale=scale, nis_gate=gate)
    else:
        b = batch_ukf(zs, np.zeros(3), P0, fx_id, hx_lin, Q, R, dts=dts, q_scale=scale,
                      nis_gate=gate)  # fmt: skip
    assert not b.shared_covariance
    assert b.skipped[1, 7] and b.skipped[3, 12] and b.gated[4, 20]
    assert b.skipped.sum() == 2 and b.gated.sum() == 1
    for j in range(runs):
        flt = paper_kf() if kind == "kf" else paper_ukf()
        flt.nis_gate = gate
        for k in range(steps):
            flt.predict(dts[j, k], Q * scale[j, k])
            e = flt.update(zs[j, k])
            np.testing.assert_allclose(b.mean[j, k], e.mean, rtol=0, atol=1e-12)
            np.testing.assert_allclose(b.cov[j, k], e.cov, rtol=0, atol=1e-12)
            np.testing.assert_allclose(b.nis[j, k], e.nis, rtol=1e-11, atol=1e-12)
            np.testing.assert_allclose(b.loglik[j, k], e.loglik, rtol=1e-12, atol=1e-12)
            assert (b.gated[j, k], b.skipped[j, k]) == (e.gated, e.skipped)


def test_batch_kf_shares_one_covariance_until_runs_differ() -> None:
    rng = np.random.default_rng(22)
    zs = 6.54 + rng.normal(scale=0.5, size=(3, 20, 4))
    shared = batch_kf(zs, np.zeros(3), P0, np.eye(3), H, Q, R)
    assert shared.shared_covariance
    np.testing.assert_array_equal(shared.cov[0], shared.cov[2])
    zs[1, 10, 0] = np.nan  # run 1 keeps its prediction at step 10: its covariance differs
    split = batch_kf(zs, np.zeros(3), P0, np.eye(3), H, Q, R)
    assert not split.shared_covariance
    np.testing.assert_allclose(split.cov[0], shared.cov[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(split.mean[0], shared.mean[0], rtol=0, atol=1e-12)
    assert np.abs(split.cov[1, 10:] - split.cov[0, 10:]).max() > 1e-3


def _random_model(rng: np.random.Generator, m: int, diagonal_r: bool) -> dict[str, np.ndarray]:
    A = rng.normal(size=(3, 3))
    B = rng.normal(size=(m, m))
    return {
        "F": 0.9 * np.eye(3) + 0.05 * rng.normal(size=(3, 3)),  # stable: x stays O(1)
        "H": rng.normal(size=(m, 3)),
        "Q": A @ A.T * 0.1 + 0.01 * np.eye(3),
        "R": np.diag(rng.uniform(0.05, 2.0, m)) if diagonal_r else B @ B.T + 0.1 * np.eye(m),
        "P0": np.diag(rng.uniform(0.5, 5.0, 3)),
    }


@pytest.mark.parametrize("m", [1, 2, 4, 8])
@pytest.mark.parametrize("diagonal_r", [True, False])
def test_kf_matches_filterpy_with_skips_no_predicts_and_q_overrides(
    m: int, diagonal_r: bool
) -> None:
    rng = np.random.default_rng(31 + 10 * m + diagonal_r)
    mdl = _random_model(rng, m, diagonal_r)
    ours = KalmanFilter(np.zeros(3), mdl["P0"], mdl["F"], mdl["H"], mdl["Q"], mdl["R"])
    fp = FpKF(3, m)
    fp.x, fp.P, fp.F, fp.H, fp.Q, fp.R = (np.zeros(3), mdl["P0"].copy(), mdl["F"], mdl["H"],
                                          mdl["Q"], mdl["R"])  # fmt: skip
    for k in range(80):
        z = mdl["H"] @ fp.x + rng.normal(size=m)
        Qk = mdl["Q"] * 2.0 if k % 4 == 1 else None
        if k % 9 != 4:  # every ninth step: dt = 0, no predict
            fp.predict(Q=Qk)
        ours.predict(0.1 if k % 9 != 4 else 0.0, Qk)
        skip = k % 13 == 6
        fp.update(None if skip else z)
        e = ours.update(np.full(m, np.nan) if skip else z)
        assert e.skipped == skip
        np.testing.assert_allclose(e.mean, fp.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(e.cov, fp.P, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(e.cov, e.cov.T)
        if not skip:
            assert math.isclose(e.loglik, fp.log_likelihood, rel_tol=1e-9, abs_tol=1e-9)
            np.testing.assert_allclose(ours.S, fp.S, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(ours.y, fp.y, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(ours.K, fp.K, rtol=1e-9, atol=1e-9)


def test_kf_loglik_with_correlated_r_is_gaussian_logpdf() -> None:
    rng = np.random.default_rng(5)
    mdl = _random_model(rng, 4, diagonal_r=False)
    kf = KalmanFilter(np.zeros(3), mdl["P0"], mdl["F"], mdl["H"], mdl["Q"], mdl["R"])
    for _ in range(5):
        kf.predict(0.1)
        x, P = kf.x.copy(), kf.P.copy()
        z = mdl["H"] @ x + rng.normal(size=4)
        e = kf.update(z)
        S = mdl["H"] @ P @ mdl["H"].T + mdl["R"]
        y = z - mdl["H"] @ x
        assert math.isclose(e.nis, float(y @ np.linalg.solve(S, y)), rel_tol=1e-10)
        assert math.isclose(e.loglik, multivariate_normal(mdl["H"] @ x, S).logpdf(z), rel_tol=1e-10)


def test_measurement_model_and_dimension_per_update() -> None:
    """A step may measure with another model: a fifth row (say a gyro on wz) in z, H, R."""
    H5 = np.vstack([H, [0.0, 0.0, 1.0]])
    R5 = np.diag([0.5, 0.5, 0.5, 0.5, 0.02])
    H5T = H5.T.copy()
    kf, kf5 = paper_kf(), KalmanFilter(np.zeros(3), P0, np.eye(3), H5, Q, R5)
    ukf = paper_ukf()
    fp = FpUKF(3, 4, 0.1, lambda x: H @ x, lambda x, dt: x, FpPoints(3, 0.1, 2.0, 0.0))
    fp.x, fp.P, fp.Q, fp.R = np.zeros(3), P0.copy(), Q.copy(), R.copy()
    rng = np.random.default_rng(6)
    for k in range(30):
        z4 = 6.54 + rng.normal(scale=0.5, size=4)
        kf.predict(0.1)
        kf5.predict(0.1)
        ukf.predict(0.1)
        fp.predict()
        if k % 3 == 0:  # gyro present
            z5 = np.append(z4, 0.1 + 0.1 * rng.normal())
            a, b = kf.update(z5, R=R5, H=H5), kf5.update(z5)
            np.testing.assert_allclose(a.mean, b.mean, rtol=0, atol=1e-12)
            np.testing.assert_allclose(a.cov, b.cov, rtol=0, atol=1e-12)
            assert math.isclose(a.loglik, b.loglik, rel_tol=1e-12)
            u = ukf.update(z5, R=R5, hx=lambda s: s.dot(H5T))
            fp.update(z5, R=R5, hx=lambda x: H5 @ x)
            assert ukf.S.shape == (5, 5) and u.mean.shape == (3,)
        else:
            a, b = kf.update(z4), kf5.update(z4, R=R, H=H)
            np.testing.assert_allclose(a.mean, b.mean, rtol=0, atol=1e-12)
            u = ukf.update(z4)
            fp.update(z4)
        np.testing.assert_allclose(u.mean, fp.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(u.cov, fp.P, rtol=0, atol=1e-9)
        np.testing.assert_allclose(u.mean, a.mean, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="shape"):
        kf.update(np.zeros(5))  # five readings with the four-row model


def test_reassigned_h_and_r_take_effect() -> None:
    kf = paper_kf()
    kf.R = 2.0 * np.eye(4) + 0.3
    kf.H = 2.0 * H
    fresh = KalmanFilter(np.zeros(3), P0, np.eye(3), 2.0 * H, Q, 2.0 * np.eye(4) + 0.3)
    z = np.array([6.0, 7.0, 6.5, 6.2])
    a, b = kf.step(z, 0.1), fresh.step(z, 0.1)
    np.testing.assert_array_equal(a.mean, b.mean)
    assert a.loglik == b.loglik
    kf.P = np.full((3, 3), np.nan)
    with pytest.raises(FilterError, match="not finite"):
        kf.update(z)


def test_importing_filters_installs_no_warnings_filter() -> None:
    code = (
        "import warnings, numpy; before = list(warnings.filters); import robotd.filters; "
        "assert warnings.filters == before, warnings.filters[: len(warnings.filters) - len(before)]"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_an_unfactorable_prior_is_repaired_in_its_own_run_only_and_counted() -> None:
    z = np.array([6.0, 7.0, 6.5, 6.2])
    bad = np.diag([1.0, -1e-3, 1.0])  # indefinite by a hair
    kf = paper_kf()
    kf.P = bad
    e = kf.update(z)
    assert kf.recoveries == 1
    assert np.all(np.isfinite(e.mean)) and np.linalg.eigvalsh(e.cov).min() >= 0
    # two runs in one filter: only the run with the bad prior is repaired
    two = paper_kf()
    two.x = np.zeros((2, 3))
    two.P = np.stack([P0, bad])
    got = two.update_runs(np.stack([z, z]))
    assert two.recoveries == 1
    ref = paper_kf().update(z)
    np.testing.assert_allclose(got.mean[0], ref.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.cov[0], ref.cov, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.mean[1], e.mean, rtol=0, atol=1e-12)
    two.P = np.stack([P0, np.full((3, 3), np.nan)])
    with pytest.raises(FilterError, match="KF covariance is not finite"):
        two.update_runs(np.stack([z, z]))


def test_one_filter_goes_from_one_run_to_many_and_back() -> None:
    """The same object online, then with a (runs, n) state sharing its covariance, then online."""
    z = np.array([6.0, 7.0, 6.5, 6.2])
    kf, ref = paper_kf(), paper_kf()
    a, b = kf.step(z, 0.1), ref.step(z, 0.1)
    kf.x = np.stack([kf.x, kf.x, kf.x])  # P stays one (3, 3) matrix for all three runs
    kf.predict(0.1)
    many = kf.update_runs(np.stack([z, z + 0.5, z - 0.5]))
    assert kf.P.shape == (3, 3) and many.mean.shape == (3, 3)
    ref.predict(0.1)
    one = ref.update(z + 0.5)
    np.testing.assert_allclose(many.mean[1], one.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(many.cov, one.cov, rtol=0, atol=1e-12)
    kf.x = kf.x[1]
    a, b = kf.step(z, 0.1), ref.step(z, 0.1)
    np.testing.assert_allclose(a.mean, b.mean, rtol=0, atol=1e-12)


@pytest.mark.parametrize("scale", [1e-100, 1e-40, 1e40, 1e100])
def test_extreme_covariance_scales_keep_exact_figures(scale: float) -> None:
    """P, Q, R of 1e-40 to 1e100 with 8 measurements: the update still gives the Gaussian
    log-likelihood and NIS of the direct formulas (at 1e+-100 the product of chol(S)'s
    pivots, sqrt det S, leaves the float range and the log-determinant is summed per
    pivot instead)."""
    rng = np.random.default_rng(8)
    Hm = rng.normal(size=(8, 3))
    kf = KalmanFilter(
        np.zeros(3), scale * np.eye(3), np.eye(3), Hm, scale * np.eye(3), scale * np.eye(8)
    )
    for _ in range(3):
        kf.predict(0.1)
        x, P = kf.x.copy(), kf.P.copy()
        z = Hm @ x + math.sqrt(scale) * rng.normal(size=8)
        e = kf.update(z)
        S = Hm @ P @ Hm.T + scale * np.eye(8)
        y = z - Hm @ x
        nis = float(y @ np.linalg.solve(S, y))
        _, logdet = np.linalg.slogdet(S)
        assert not e.skipped and kf.recoveries == 0
        assert math.isclose(e.nis, nis, rel_tol=1e-9)
        assert math.isclose(
            e.loglik, -0.5 * (nis + logdet + 8 * math.log(2 * math.pi)), rel_tol=1e-9
        )
        np.testing.assert_allclose(
            e.cov, P - P @ Hm.T @ np.linalg.solve(S, Hm @ P), rtol=1e-9, atol=1e-9 * scale
        )


def _runs_equal_online_filters(kind: str, zs: np.ndarray, Rs: np.ndarray, x0: np.ndarray) -> Any:
    """One filter over runs (`x0` (runs, 3)) against an online filter per run, each with its
    own R, step by step over `zs` (steps, runs, 4): mean, covariance, NIS and
    log-likelihood agree to rounding. Returns the batch filter."""
    flt = paper_kf() if kind == "kf" else paper_ukf()
    flt.x = x0
    singles = [paper_kf() if kind == "kf" else paper_ukf() for _ in range(x0.shape[0])]
    for z in zs:
        flt.predict(0.1)
        got = flt.update_runs(z, R=Rs)
        for j, one in enumerate(singles):
            one.predict(0.1)
            e = one.update(z[j], R=Rs[j])
            np.testing.assert_allclose(got.mean[j], e.mean, rtol=0, atol=1e-12)
            np.testing.assert_allclose(got.cov[j], e.cov, rtol=0, atol=1e-12)
            np.testing.assert_allclose(float(got.nis[j]), e.nis, rtol=1e-11, atol=1e-12)
            assert math.isclose(float(got.loglik[j]), e.loglik, rel_tol=1e-12)
    return flt


@pytest.mark.parametrize("kind", ["kf", "ukf"])
def test_update_runs_takes_one_measurement_noise_per_run(kind: str) -> None:
    """R (runs, m, m): each run is updated with its own noise, as an online filter with it."""
    rng = np.random.default_rng(12)
    Rs = np.stack([0.5 * np.eye(4), 2.0 * np.eye(4), np.diag([0.1, 0.2, 0.3, 0.4])])
    zs = 6.54 + rng.normal(scale=0.5, size=(10, 3, 4))
    flt = _runs_equal_online_filters(kind, zs, Rs, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="R must have shape"):
        flt.update_runs(zs[0], R=Rs[:2])


def test_closed_form_cholesky_of_a_stack_equals_lapack_and_keeps_the_guards() -> None:
    """Stacks of >= 16 matrices of <= 4 rows are factored in closed form: the same factor as
    LAPACK's, and the same guard (a bad matrix repaired alone and counted, NaN refused)."""
    rng = np.random.default_rng(40)
    for k in (2, 3, 4):
        A = rng.normal(size=(30, k, k))
        S = A @ A.swapaxes(-1, -2) + 0.1 * np.eye(k)
        L, repaired = cholesky(S, "S")
        assert repaired == 0
        np.testing.assert_allclose(L, np.linalg.cholesky(S), rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(L, np.tril(L))
    S = np.stack([P0] * 20)
    S[3] = np.diag([1.0, -1e-3, 1.0])  # indefinite
    S[7] = np.diag([1.0, 1.0, 0.0])  # singular: a zero last pivot, which LAPACK refuses
    L, repaired = cholesky(S, "S")
    assert repaired == 2
    np.testing.assert_allclose(L[0], np.linalg.cholesky(P0), rtol=0, atol=1e-15)
    assert np.all(np.isfinite(L)) and np.all(L.diagonal(0, -2, -1) > 0)
    S[11] = np.nan
    with pytest.raises(FilterError, match="S is not finite"):
        cholesky(S, "S")


def test_the_update_of_a_stack_equals_lapack_factors_and_repairs_only_the_bad_run() -> None:
    """The measurement update over a stack of runs (array entries): chol(S), Pxz chol(S)^-T,
    the Schur complement and its factor equal LAPACK's; a run whose prior cannot be
    factored is repaired alone and counted, and a non-finite prior is refused."""
    rng = np.random.default_rng(41)
    runs = 20
    A = rng.normal(size=(runs, 3, 3))
    P = A @ A.swapaxes(-1, -2) + 0.1 * np.eye(3)
    Pxz = P @ HT
    S0 = H @ P @ HT
    y = rng.normal(size=(runs, 4))
    x = rng.normal(size=(runs, 3))
    entries = [
        filters._entries(a, c)
        for a, c in zip((x, P, S0, R, Pxz, y), (1, 2, 2, 2, 2, 1), strict=True)
    ]
    update = filters._routine(filters._measurement_update, 3, 4)
    flat, Lp, Arows, Ls, nis, det_Ls, det_Lp = update(*entries, np.sqrt)
    S = S0 + R
    L = np.linalg.cholesky(S)
    C = P - Pxz @ np.linalg.solve(S, Pxz.swapaxes(-1, -2))
    got_Ls = filters._lower(Ls, (runs,))
    np.testing.assert_allclose(got_Ls, L, rtol=1e-12, atol=1e-12)
    got_A = filters._array([v for row in Arows for v in row], (3, 4), (runs,))
    np.testing.assert_allclose(got_A, np.linalg.solve(L, Pxz.swapaxes(-1, -2)).swapaxes(-1, -2),
                               rtol=1e-11, atol=1e-12)  # fmt: skip
    got_P = filters._array(flat[3:], (3, 3), (runs,))
    np.testing.assert_allclose(got_P, C, rtol=1e-11, atol=1e-12)
    np.testing.assert_array_equal(got_P, got_P.swapaxes(-1, -2))
    np.testing.assert_allclose(filters._lower(Lp, (runs,)), np.linalg.cholesky(C), rtol=1e-10,
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(nis, np.einsum("ri,rij,rj->r", y, np.linalg.inv(S), y), rtol=1e-11)
    np.testing.assert_allclose(det_Ls**2, np.linalg.det(S), rtol=1e-11)
    np.testing.assert_allclose(det_Lp**2, np.linalg.det(C), rtol=1e-9)
    z = np.array([6.0, 7.0, 6.5, 6.2])
    kf = paper_kf()
    kf.x = np.zeros((runs, 3))
    kf.P = np.stack([P0] * runs)
    kf.P[5] = np.diag([1.0, -1e-3, 1.0])  # indefinite by a hair
    got = kf.update_runs(np.stack([z] * runs))
    assert kf.recoveries == 1
    one, alone = paper_kf(), paper_kf()
    one.P = np.diag([1.0, -1e-3, 1.0])
    e_bad, e_good = one.update(z), alone.update(z)
    assert one.recoveries == 1
    np.testing.assert_allclose(got.mean[5], e_bad.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.cov[0], e_good.cov, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.mean[19], e_good.mean, rtol=0, atol=1e-12)
    kf.P = np.stack([P0] * runs)
    kf.P[7] = np.nan
    with pytest.raises(FilterError, match="KF covariance is not finite"):
        kf.update_runs(np.stack([z] * runs))


@pytest.mark.parametrize("kind", ["kf", "ukf"])
def test_many_runs_with_one_covariance_and_a_noise_each_equal_online_filters(kind: str) -> None:
    """20 runs sharing P but each with its own R: S per run, P and (KF) Pxz shared entries
    (floats) beside per-run ones (arrays) in one update; each run equals an online filter
    with its R, and nothing needs repair."""
    rng = np.random.default_rng(13)
    runs = 20
    Rs = np.stack([np.diag(rng.uniform(0.1, 2.0, 4)) for _ in range(runs)])
    zs = 6.54 + rng.normal(scale=0.5, size=(6, runs, 4))
    # P stays one (3, 3) until the first update
    flt = _runs_equal_online_filters(kind, zs, Rs, np.zeros((runs, 3)))
    assert flt.recoveries == 0
    assert flt.P.shape == (runs, 3, 3)


def test_the_filters_own_noise_and_model_are_read_only_and_a_bad_q_is_refused() -> None:
    """R and H are read-only (the update keeps them as rows of floats): changing one in
    place raises instead of going unseen, assigning a new one takes effect; a per-step Q
    of the wrong shape is a clear ValueError, not a silent broadcast."""
    kf = paper_kf()
    with pytest.raises(ValueError, match="read-only"):
        kf.R[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        kf.H[0, 0] = 1.0
    z = np.full(4, 6.54)
    before = paper_kf().update(z)
    kf.R = 4.0 * R
    after = kf.update(z)
    assert not np.allclose(after.mean, before.mean)
    with pytest.raises(ValueError, match=r"Q must have shape \(\.\.\., 3, 3\)"):
        kf.predict(0.1, np.zeros(3))


def test_a_nearly_singular_posterior_is_repaired_not_refused() -> None:
    """R of 1e-20 to 1e-14 against P of about 1: the block update's last pivot can be NaN
    where another factorisation of J (in another order) passes; the runs the update
    itself flagged are repaired, so no FilterError and a finite, symmetric posterior."""
    rng = np.random.default_rng(0)
    repaired = 0
    for t in range(300):
        A = rng.normal(size=(3, 3))
        Hm = rng.normal(size=(3, 3)) if t % 2 else np.eye(3)
        kf = KalmanFilter(np.zeros(3), np.eye(3), np.eye(3), Hm, 0.01 * np.eye(3), np.eye(3))
        kf.P = A @ A.T + 0.1 * np.eye(3)
        e = kf.update(rng.normal(size=3), 10.0 ** rng.uniform(-20, -14) * np.eye(3))
        assert np.isfinite(e.mean).all() and np.isfinite(e.cov).all()
        np.testing.assert_array_equal(e.cov, e.cov.T)
        assert isinstance(e.nis, float) and isinstance(e.loglik, float)
        repaired += kf.recoveries
    assert repaired > 0  # the case does occur: the repair path ran


def test_runs_on_two_leading_axes_equal_the_same_runs_flattened() -> None:
    """x (2, 3, n): a (2, 3) grid of runs equals the six runs in one row."""
    rng = np.random.default_rng(5)
    zs = 6.54 + rng.normal(scale=0.5, size=(4, 2, 3, 4))
    grid, row = paper_kf(), paper_kf()
    grid.x, row.x = np.zeros((2, 3, 3)), np.zeros((6, 3))
    for z in zs:
        grid.predict(0.1)
        row.predict(0.1)
        a, b = grid.update_runs(z), row.update_runs(z.reshape(6, 4))
        assert a.nis.shape == (2, 3) and a.mean.shape == (2, 3, 3)
        np.testing.assert_array_equal(a.mean.reshape(6, 3), b.mean)
        np.testing.assert_array_equal(a.nis.reshape(6), b.nis)


def test_a_state_that_is_not_finite_is_skipped() -> None:
    """The KF's update reads z and x; a non-finite x (set by hand, or overflowed) with a
    finite z is skipped and flagged, as a non-finite z is."""
    kf = paper_kf()
    kf.x = np.array([np.nan, 0.0, 0.0])
    e = kf.update(np.full(4, 6.54))
    assert e.skipped and not e.gated and math.isnan(e.nis)
