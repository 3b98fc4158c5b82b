"""The slip monitor (robotd.slip): residual on H's left null space, per side."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd import config
from robotd.kinematics import Kinematics
from robotd.slip import SlipMonitor, quantisation_variance, traction_demand


@pytest.fixture
def kin() -> Kinematics:
    return Kinematics.from_geometry(config.load().geometry)


def test_no_body_motion_reaches_the_residual_whatever_chi(kin: Kinematics) -> None:
    rng = np.random.default_rng(1)
    for chi in (1.0, 1.735):
        mon = SlipMonitor(kin, 1920, H=kin.skid_H(chi))
        for _ in range(50):
            xi = rng.normal(0, [0.3, 0.3, 1.0])
            rd = mon.update(kin.skid_H(chi) @ xi, 0.1)
            assert np.all(rd.magnitude_m_s < 1e-12)
            assert not rd.flags.any()


def test_one_spinning_wheel_flags_its_side_and_names_it(kin: Kinematics) -> None:
    mon = SlipMonitor(kin, 1920, threshold_sigma=5.0)
    z = kin.H @ np.array([0.2, 0.0, 0.05])
    z[kin.names.index("FL")] += 2.0  # FL spins 2 rad/s faster than its rear partner
    rd = mon.update(z, 0.1)
    assert rd.flags.tolist() == [True, False]
    assert rd.magnitude_m_s[0] == pytest.approx(kin.wheels[0].r_m * 2.0)
    assert rd.wheel_flags.tolist() == [True, False, False, False]


def test_quantisation_alone_rarely_flags(kin: Kinematics) -> None:
    """Real count quantisation: speeds from floored angles 0.1 s apart, no slip."""
    mon = SlipMonitor(kin, 1920, threshold_sigma=5.0)
    rng = np.random.default_rng(2)
    k = 1920 / (2 * math.pi)
    flagged = 0
    angle = rng.uniform(0, 1, 4)
    for _ in range(5000):
        w = kin.H @ np.array([0.2, 0.0, rng.normal(0, 0.02)])
        new = angle + w * 0.1
        z = (np.floor(new * k) - np.floor(angle * k)) / k / 0.1
        angle = new
        flagged += int(mon.update(z, 0.1).flags.any())
    assert flagged == 0  # a 5-sigma threshold on a bounded (uniform) error
    assert quantisation_variance(1920, 0.1) == pytest.approx((2 * math.pi / 192) ** 2 / 6)


def test_non_finite_speeds_give_no_flags_and_nan_magnitudes(kin: Kinematics) -> None:
    rd = SlipMonitor(kin, 1920).update(np.array([1.0, math.nan, 1.0, 1.0]), 0.1)
    assert np.isnan(rd.magnitude_m_s).all() and not rd.flags.any()
    assert SlipMonitor(kin, 1920).update(np.ones(4), 0.0).flags.tolist() == [False, False]


def _gyro_monitor(kin: Kinematics) -> SlipMonitor:
    cfg = config.load()
    return SlipMonitor(
        kin, 1920, threshold_sigma=5.0, wheel_noise_rad_s=0.005, H=kin.skid_H(1.735),
        gyro_variance=cfg.gyro.params().variance,
    )  # fmt: skip


def test_with_a_gyro_one_slipping_wheel_is_named_alone(kin: Kinematics) -> None:
    """The wheel off what the gyro and the other three imply is named; its side partner,
    whose residual moves by a third as much, is not."""
    mon = _gyro_monitor(kin)
    H = kin.skid_H(1.735)
    x = np.array([0.2, 0.0, 0.1])
    for name in kin.names:
        z = H @ x
        z[kin.names.index(name)] -= 0.9  # dragged: 30 mm/s slower than the body needs
        rd = mon.update(z, 0.1, 0.1)
        assert rd.wheel_flags.tolist() == [n == name for n in kin.names], name
        assert rd.wheel_dev_m_s is not None
        assert rd.wheel_dev_m_s[kin.names.index(name)] == pytest.approx(0.9 * 0.033, rel=0.05)


def test_with_a_gyro_two_wheels_on_opposite_sides_are_both_named(kin: Kinematics) -> None:
    mon = _gyro_monitor(kin)
    z = kin.skid_H(1.735) @ np.array([0.2, 0.0, -0.05])
    z[kin.names.index("FL")] += 1.5  # spins up
    z[kin.names.index("RR")] -= 0.6  # dragged
    rd = mon.update(z, 0.1, -0.05)
    assert rd.wheel_flags.tolist() == [n in ("FL", "RR") for n in kin.names]


def _named_in_quantised_turns(mon: SlipMonitor, kin: Kinematics, seed: int, demand: bool) -> int:
    """Periods (of 5000, no slip, random turns) in which `mon` names a wheel: real count
    quantisation and the gyro's noise, and with `demand` a small random traction demand."""
    params = config.load().gyro.params()
    H = kin.skid_H(1.735)
    rng = np.random.default_rng(seed)
    k = 1920 / (2 * math.pi)
    angle = rng.uniform(0, 1, 4)
    named = 0
    for _ in range(5000):
        wz = rng.normal(0, 0.3)
        new = angle + H @ np.array([0.2, 0.0, wz]) * 0.1
        z = (np.floor(new * k) - np.floor(angle * k)) / k / 0.1
        angle = new
        g = wz + rng.normal(0, math.sqrt(params.variance(0.1)))
        d = rng.normal(0, 0.03, 4) if demand else None
        named += int(mon.update(z, 0.1, g, demand=d).wheel_flags.any())
    return named


def test_with_a_gyro_quantisation_alone_never_names_a_wheel(kin: Kinematics) -> None:
    """Real count quantisation and the gyro's noise, no slip, turning: 5000 periods."""
    assert _named_in_quantised_turns(_gyro_monitor(kin), kin, seed=3, demand=False) == 0


# --------------------------------------------------------------------------------------
# Traction demand: which wheel of a flagged pair, and low grip with a gyro
# --------------------------------------------------------------------------------------


def _demand_monitor(kin: Kinematics, *, gyro: bool) -> SlipMonitor:
    cfg = config.load()
    ss = cfg.filter.skid_steer
    return SlipMonitor(
        kin, 1920, threshold_sigma=5.0, wheel_noise_rad_s=0.005, H=kin.skid_H(1.735),
        gyro_variance=cfg.gyro.params().variance if gyro else None,
        pair_demand=ss.slip_pair_demand, low_grip_demand=ss.slip_low_grip_demand,
    )  # fmt: skip


def test_traction_demand_is_the_duty_beyond_the_free_running_need() -> None:
    d = traction_demand(np.array([0.6, 0.5, 0.4, 0.52974]), np.full(4, 6.54), 0.081)
    assert d == pytest.approx([0.6 - 0.081 * 6.54, 0.5 - 0.081 * 6.54, -0.12974, 0.0])
    # driving backwards: the same torque against the ground has the same sign
    back = traction_demand(np.array([-0.6, -0.5, -0.4, -0.52974]), np.full(4, -6.54), 0.081)
    assert back == pytest.approx(d)
    assert traction_demand(np.array([0.1, -0.1, 0, 0]), np.zeros(4), 0.081) == pytest.approx(
        [0.1, 0.1, 0, 0]
    )
    assert traction_demand(None, np.ones(4), 0.081) is None
    assert traction_demand(np.array([0.5, math.nan, 0.5, 0.5]), np.ones(4), 0.081) is None


def test_without_a_gyro_a_flagged_side_that_demands_more_is_named_whole(kin: Kinematics) -> None:
    """A wheel in a hole climbing its edge (slow, much duty) with its partner pushing: the
    side's wheels demand far more than the other side's, and both are named."""
    mon = _demand_monitor(kin, gyro=False)
    z = kin.skid_H(1.735) @ np.array([0.2, 0.0, 0.05])
    z[kin.names.index("FR")] -= 1.5
    right = [n in ("FR", "RR") for n in kin.names]
    held = np.where(right, 0.45, -0.08)
    rd = mon.update(z, 0.1, demand=held)
    assert rd.flags.tolist() == [False, True]
    assert rd.wheel_flags.tolist() == right
    # the same speeds with a demand the sides share, or none: only the wheel off the median
    for demand in (np.full(4, 0.3), None):
        rd = mon.update(z, 0.1, demand=demand)
        assert rd.wheel_flags.tolist() == [n == "FR" for n in kin.names]


def test_with_a_gyro_a_yaw_slide_on_low_grip_is_named_on_all_four(kin: Kinematics) -> None:
    """Ice: the body yaws less than the wheels say, every wheel off by 30 mm/s (left slow,
    right fast). Little demand anywhere: the median test names all four; with a wheel
    taking real torque (or no duty known) the isolation names one pair, as before."""
    mon = _demand_monitor(kin, gyro=True)
    wz = 0.05
    z = kin.skid_H(1.735) @ np.array([0.2, 0.0, wz])
    left = np.array([n in ("FL", "RL") for n in kin.names])
    z += np.where(left, -0.9, 0.9)
    rd = mon.update(z, 0.1, wz, demand=np.array([-0.03, 0.04, 0.05, -0.02]))
    assert rd.wheel_flags.all()
    assert rd.wheel_dev_m_s == pytest.approx(np.full(4, 0.9 * 0.033), rel=1e-6)
    for demand in (np.array([-0.03, 0.35, 0.3, -0.02]), None):
        assert mon.update(z, 0.1, wz, demand=demand).wheel_flags.sum() == 2


def test_with_a_gyro_on_low_grip_quantisation_alone_never_names_a_wheel(kin: Kinematics) -> None:
    """The median test on real count quantisation and gyro noise, no slip: 5000 periods."""
    mon = _demand_monitor(kin, gyro=True)
    assert _named_in_quantised_turns(mon, kin, seed=4, demand=True) == 0


def _slip_of(road: str, overrides: list[str]) -> dict:
    from robotd.study import analyze
    from robotd.virtual import run_virtual

    cfg = config.load(overrides=["filter.model=skid_steer", *overrides])
    runs = [
        analyze.fill_estimates(analyze.fill_raw(run_virtual(cfg, road=road, seed=s, duration_s=10)))
        for s in (101, 102, 103)
    ]
    return dict(analyze.analyze_road(road, runs).summary["slip"])


def test_simulated_grid_runs_without_a_gyro_name_both_wheels_of_a_held_side() -> None:
    """Three 10 s grid runs, wheel flags scored against stats.model_labels: the demand
    lifts recall well past the one-wheel-a-side monitor's, false alarms stay low."""
    sl = _slip_of("grid", [])
    assert sl["gyro"] is False
    assert sl["wheel"]["recall"] > sl["wheel_without_demand"]["recall"] + 0.2
    assert sl["wheel"]["false_alarms"] < 0.05


def test_simulated_ice_runs_with_a_gyro_name_the_wheels_of_a_yaw_slide() -> None:
    sl = _slip_of("ice", ["gyro.enabled=true"])
    assert sl["gyro"] is True
    assert sl["wheel"]["recall"] > sl["wheel_without_demand"]["recall"] + 0.1
    assert sl["wheel"]["false_alarms"] <= sl["wheel_without_demand"]["false_alarms"] + 0.01


def test_simulated_normal_runs_with_a_gyro_name_no_wheel() -> None:
    """Low demand on the normal road puts the median test in charge: it names nothing."""
    sl = _slip_of("normal", ["gyro.enabled=true"])
    assert sl["wheel"]["false_alarms"] == 0.0 and sl["side"]["false_alarms"] == 0.0
