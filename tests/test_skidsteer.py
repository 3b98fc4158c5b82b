"""The skid_steer model (robotd.skidsteer through robotd.estimator) and chi in H."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.config import load
from robotd.estimator import Estimator, replay, replay_with_slip
from robotd.kinematics import Kinematics, track_factor
from robotd.skidsteer import SkidSteerModel
from robotd.slip import quantisation_variance
from robotd.virtual import run_virtual

SKID = ["filter.model=skid_steer"]
PAPER = ["filter.model=paper"]


def test_chi_defaults_per_model_and_an_explicit_one_wins() -> None:
    assert load().filter.model == "skid_steer"  # the daemon's default (issue 15)
    assert track_factor(load(overrides=PAPER)) == 1.0
    assert track_factor(load(overrides=SKID)) == pytest.approx(1 + (0.075 / 0.0875) ** 2)
    cfg = load(overrides=[*SKID, "geometry.effective_track_factor=1.5"])
    assert track_factor(cfg) == 1.5
    kin = Kinematics.from_geometry(cfg.geometry)
    H = Estimator(cfg).filters["kf"].H
    np.testing.assert_allclose(H[:4], kin.H * [1, 1, 1.5])
    np.testing.assert_array_equal(H[4], [0.0, 1.0, 0.0])  # the vy = 0 pseudo-measurement
    # chi = 1 with the paper model is eq. 17 itself
    np.testing.assert_array_equal(
        Estimator(load(overrides=[*PAPER, "geometry.effective_track_factor=1.0"])).filters["kf"].H,
        kin.H,
    )


def test_r_is_encoder_quantisation_at_the_measured_dt() -> None:
    cfg = load(overrides=[*SKID, "filter.skid_steer.wheel_noise_rad_s=0"])
    sk = SkidSteerModel(cfg)
    assert sk.wheel_variance(0.1) == pytest.approx((2 * math.pi / 1920 / 0.1) ** 2 / 6)
    assert sk.wheel_variance(0.2) == pytest.approx(quantisation_variance(1920, 0.1) / 4)
    est = Estimator(cfg)
    got = est.step([6.54] * 4, 0.12)["kf"]
    assert est.skid is not None
    R = est.skid.R(0.12, est.slip)
    np.testing.assert_allclose(np.diagonal(R)[:4], quantisation_variance(1920, 0.12))
    assert R[4, 4] == pytest.approx(cfg.filter.skid_steer.vy_sigma_m_s**2)
    # the update used that R: the same step by hand (x0 = 0, P0 + Q, Joseph-free form)
    H = est.filters["kf"].H
    P = 5.0 * np.eye(3) + est.skid.Q * (0.12 / cfg.period_s)
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    z = np.append([6.54] * 4, 0.0)
    np.testing.assert_allclose(got.mean, K @ z, atol=1e-9)


def test_the_budget_widens_the_reported_covariance_not_the_mean() -> None:
    speeds = np.tile([6.5, 6.6, 6.6, 6.5], (30, 1))
    dts = np.full(30, 0.1)
    duty = np.full((30, 4), 0.9)  # a heavy traction demand
    zero = [*SKID] + [
        f"filter.skid_steer.{k}=0"
        for k in ("slip_floor_m_s", "traction_gain_m_s", "traction_gain_sq_m_s", "monitor_gain",
                  "yaw_floor_rad_s", "traction_yaw_gain_m_s", "traction_yaw_gain_sq_m_s",
                  "monitor_yaw_gain", "yaw_demand_gain_m_s")
    ]  # fmt: skip
    bare = replay(load(overrides=zero), speeds, dts, duty)["kf"]
    full = replay(load(overrides=SKID), speeds, dts, duty)["kf"]
    np.testing.assert_array_equal(bare.mean, full.mean)
    assert np.all(full.cov[1:, 0, 0] > 10 * bare.cov[1:, 0, 0])
    np.testing.assert_allclose(full.cov[:, 1, 1], bare.cov[:, 1, 1])  # vy: no budget


def test_vy_stays_bounded_where_the_paper_model_lets_it_grow() -> None:
    speeds = np.tile([6.54] * 4, (200, 1))
    dts = np.full(200, 0.1)
    skid = replay(load(overrides=SKID), speeds, dts)["kf"]
    paper = replay(load(overrides=PAPER), speeds, dts)["kf"]
    assert math.sqrt(skid.cov[-1, 1, 1]) < 0.01
    assert math.sqrt(paper.cov[-1, 1, 1]) > 5.0  # 5 + 0.5 per step, unbounded


def test_start_up_has_no_lag_on_the_simulated_normal_road() -> None:
    cfg = load(overrides=SKID)
    run = run_virtual(cfg, road="normal", seed=11, duration_s=2.0)
    est = run.estimates["kf"].mean
    assert run.meta["model"] == "skid_steer"
    # from the first sample on, within 0.01 m/s of the period-average truth
    assert np.max(np.abs(est[:, 0] - run.truth[:, 0])) < 0.01
    assert run.slip_flags is not None and run.slip_flags.shape == (run.steps, 2)


def test_slip_is_reported_per_step_in_replay() -> None:
    cfg = load(overrides=SKID)
    speeds = np.tile([6.54] * 4, (5, 1))
    speeds[2, 0] = 9.0  # FL spins up for one period
    _, mags, flags = replay_with_slip(cfg, speeds, np.full(5, 0.1))
    assert flags[:, 0].tolist() == [False, False, True, False, False]
    assert not flags[:, 1].any()
    assert mags[2, 0] == pytest.approx(0.033 * (9.0 - 6.54))


# --- the mean correction from the traction demand (docs/filters.md, "The mean") ---

SOFT = ["filter.skid_steer.soft_slip_m_s=0.078"]  # the fitted default, whatever a test changes
NO_MEAN = [*SKID, "filter.skid_steer.soft_slip_m_s=0", "filter.skid_steer.side_slip_gain_m_s=0"]


def _rims(sk: SkidSteerModel, duty: np.ndarray, speeds: np.ndarray, steps: int) -> np.ndarray:
    """The corrected rim speeds (m/s) of `steps` identical periods."""
    sk.reset()
    for _ in range(steps):
        z, _ = sk.observe(speeds, 0.1, None, duty)
    return np.asarray(z[:-1] * sk._r)


def test_shared_slip_is_taken_off_only_after_every_wheel_pushed_for_three_periods() -> None:
    cfg = load(overrides=[*SKID, *SOFT, "filter.skid_steer.side_slip_gain_m_s=0"])
    ss = cfg.filter.skid_steer
    sk = SkidSteerModel(cfg)
    w = np.full(4, 6.0)
    rim = 6.0 * 0.033
    heavy = np.full(4, 0.081 * 6.0 + ss.soft_demand_onset + ss.soft_demand_width)  # full ramp
    # two periods of demand are not enough (a start-up), the third is
    np.testing.assert_allclose(_rims(sk, heavy, w, 2), rim)
    np.testing.assert_allclose(_rims(sk, heavy, w, 3), rim - ss.soft_slip_m_s)
    # one wheel free-running: not every wheel pushes, no correction
    one_free = heavy.copy()
    one_free[2] = 0.081 * 6.0
    np.testing.assert_allclose(_rims(sk, one_free, w, 5), rim)
    # halfway up the ramp: half the slip; unknown duty: nothing
    half = np.full(4, 0.081 * 6.0 + ss.soft_demand_onset + ss.soft_demand_width / 2)
    np.testing.assert_allclose(_rims(sk, half, w, 3), rim - ss.soft_slip_m_s / 2)
    sk.reset()
    z, _ = sk.observe(w, 0.1, None, None)
    np.testing.assert_array_equal(z[:-1], w)
    # driving backwards: the same slip, towards zero speed; never past a standstill
    np.testing.assert_allclose(_rims(sk, -heavy, -w, 3), -(rim - ss.soft_slip_m_s))
    slow = np.full(4, 0.5)
    np.testing.assert_allclose(_rims(sk, np.full(4, 0.9), slow, 3), 0.0, atol=1e-15)


def test_the_side_that_needs_more_torque_is_taken_as_held_back() -> None:
    cfg = load(overrides=[*SKID, "filter.skid_steer.soft_slip_m_s=0"])
    ss = cfg.filter.skid_steer
    sk = SkidSteerModel(cfg)
    w = np.full(4, 6.0)
    free = 0.081 * 6.0
    # FL (left) climbs out of a hole: the left side needs 0.55 more than the right, whose
    # wheels the ground drives a little (-0.05); that much of the difference is a turn's
    duty = np.array([free + 0.7, free - 0.05, free - 0.05, free + 0.3])  # FL, FR, RR, RL
    rims = _rims(sk, duty, w, 1)
    excess = 0.5 - (-0.05) - 2 * 0.05
    half = 0.5 * ss.side_slip_gain_m_s * (excess - ss.side_demand_deadband)
    np.testing.assert_allclose(rims, 0.198 + np.array([half, -half, -half, half]))
    # so the estimate turns less to the left than the raw wheels say (wz > 0 is left)
    wz = np.linalg.pinv(sk.H_wheels[:, [0, 2]])[1] @ (rims / sk._r)
    assert wz < 0 and wz == pytest.approx(-2 * half * sk._wz_per_m_s)
    # inside the deadband nothing moves
    small = np.array([free + 0.1, free, free, free + 0.1])
    np.testing.assert_allclose(_rims(sk, small, w, 1), 0.198)
    # a deliberate skid turn to the right: the left (outer) side pushes as hard as the
    # ground drives the right (inner) one; that is the turn H with chi describes, no slip
    turn = np.array([free + 0.3, free - 0.3, free - 0.3, free + 0.3])
    np.testing.assert_allclose(_rims(sk, turn, w, 1), 0.198)


def test_a_spin_in_place_takes_no_shared_slip_off() -> None:
    cfg = load(overrides=[*SKID, *SOFT, "filter.skid_steer.side_slip_gain_m_s=0"])
    sk = SkidSteerModel(cfg)
    w = np.array([-2.0, 2.0, 2.0, -2.0])  # left back, right forward: every wheel pushes
    duty = np.array([-0.6, 0.6, 0.6, -0.6])  # ... against the ground's turning resistance
    np.testing.assert_allclose(_rims(sk, duty, w, 5), w * 0.033)


def test_the_mean_correction_leaves_the_normal_road_alone_and_fixes_sand_and_grid() -> None:
    # a small real campaign: 2 runs a road on seeds nothing is fitted or reported on
    on, off = load(overrides=[*SKID, *SOFT]), load(overrides=NO_MEAN)
    rmse: dict[str, dict[str, np.ndarray]] = {}
    for road in ("normal", "sand", "grid"):
        for name, cfg in (("on", on), ("off", off)):
            err = []
            for seed in (9101, 9102):
                run = run_virtual(cfg, road=road, seed=seed, duration_s=4.0)
                assert run.truth is not None
                err.append(run.estimates["kf"].mean - run.truth)
            rmse.setdefault(road, {})[name] = np.sqrt(np.mean(np.concatenate(err) ** 2, axis=0))
    # normal: every wheel runs free, the correction is exactly zero
    np.testing.assert_array_equal(rmse["normal"]["on"], rmse["normal"]["off"])
    assert rmse["sand"]["off"][0] > 0.06 and rmse["sand"]["on"][0] < 0.5 * rmse["sand"]["off"][0]
    assert rmse["grid"]["on"][2] < 0.8 * rmse["grid"]["off"][2]
    assert rmse["grid"]["on"][0] <= rmse["grid"]["off"][0] + 1e-4


def test_the_paper_model_ignores_the_mean_correction() -> None:
    """Inputs that move skid_steer through both terms (every wheel pushing; the left side
    pushing much harder than the right) leave the paper model as it is without them."""
    speeds = np.tile([6.0, 6.1, 6.1, 6.0], (10, 1))
    duty = np.tile([0.95, 0.6, 0.6, 0.95], (10, 1))  # FL, FR, RR, RL: left held back
    dts = np.full(10, 0.1)
    off = ["filter.skid_steer.soft_slip_m_s=0", "filter.skid_steer.side_slip_gain_m_s=0"]
    on_skid = replay(load(overrides=SKID), speeds, dts, duty)["kf"]
    off_skid = replay(load(overrides=[*SKID, *off]), speeds, dts, duty)["kf"]
    moved = np.abs(on_skid.mean - off_skid.mean).max(axis=0)
    assert moved[0] > 1e-3 and moved[2] > 1e-3  # the shared term moves vx, the side term wz
    a = replay(load(overrides=PAPER), speeds, dts, duty)["kf"]
    b = replay(load(overrides=[*PAPER, *off]), speeds, dts, duty)["kf"]
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)


def test_the_yaw_budget_grows_with_the_demand_every_wheel_has() -> None:
    from robotd.slip import SlipReading
    from robotd.study.budget_fit import PARAMS

    zero = [f"filter.skid_steer.{k}=0" for k in PARAMS]
    sk = SkidSteerModel(
        load(overrides=[*SKID, *zero, "filter.skid_steer.yaw_demand_gain_m_s=0.03"])
    )
    calm = SlipReading(np.zeros(2), np.zeros(2), np.zeros(2, dtype=bool), np.zeros(0, dtype=bool))
    # every wheel pushes alike: no left-right difference, no monitor, yet yaw is uncertain
    b = sk.budget(np.full(4, 0.4), calm)
    assert b.vx_m_s == 0.0
    assert b.wz_rad_s == pytest.approx(0.03 * 0.4 / (2 * sk.chi * 0.0875))
    assert sk.budget(np.zeros(4), calm).wz_rad_s == 0.0


def test_reset_forgets_the_demand_history_of_the_run_before() -> None:
    """After Estimator.reset a run starts as a fresh estimator would: no correction from
    the previous run's pushing wheels, no duty carried over."""
    cfg = load(overrides=SKID)
    speeds, duty = np.full(4, 6.0), np.full(4, 0.95)  # every wheel pushing hard
    used = Estimator(cfg)
    for _ in range(6):
        used.step(speeds, 0.1, duty)
    used.reset()
    fresh = Estimator(cfg)
    for est in (used, fresh):
        est.set_applied_duty(duty)  # the demand is known from the first step on
    for _ in range(3):
        a, b = used.step(speeds, 0.1, duty)["kf"], fresh.step(speeds, 0.1, duty)["kf"]
        np.testing.assert_array_equal(a.mean, b.mean)
        np.testing.assert_array_equal(a.cov, b.cov)
