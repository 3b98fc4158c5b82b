"""The simulator's physics and roads on their own (no pins): motors, skid-steer, seeding."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from robotd import config
from robotd.errors import ConfigError
from robotd.sim.physics import PhysicsParams, make_physics, open_loop
from robotd.sim.roads import ROADS, RoadProcess, get_road

CFG = config.load()
WHEELS = CFG.geometry.wheels


def test_every_configurable_road_has_parameters_and_a_figure() -> None:
    assert set(ROADS) == set(config.ROADS)
    for name, road in ROADS.items():
        assert road.name == name
        assert road.figure.startswith("Fig.")


def test_unknown_road_is_a_config_error_with_a_hint() -> None:
    with pytest.raises(ConfigError, match="did you mean 'sand'"):
        get_road("sandy")


def test_motor_is_first_order_with_its_time_constant() -> None:
    # a lifted robot (all wheels off the ground): each wheel is the bare motor
    ph = make_physics(CFG.geometry, "normal", 0)
    ph.lifted = [True] * 4
    p = ph.params
    out = open_loop(ph, [0.5] * 4, 1.0, h_s=0.001)
    w_fl = out[:, 1]
    final = 0.5 * p.free_speed_rad_s
    assert w_fl[-1] == pytest.approx(final, rel=0.02)
    k = int(np.searchsorted(w_fl, (1 - np.exp(-1)) * final))
    assert out[k, 0] == pytest.approx(p.motor_tau_s, rel=0.1)


def test_rear_right_motor_runs_about_three_percent_fast_open_loop() -> None:
    ph = make_physics(CFG.geometry, "normal", 3)
    ph.lifted = [True] * 4
    out = open_loop(ph, [0.5] * 4, 1.0)
    w = out[-1, 1:5]
    rr, others = w[WHEELS.index("RR")], np.delete(w, WHEELS.index("RR"))
    assert rr / others.mean() == pytest.approx(1.03, abs=0.003)


def test_normal_road_open_loop_moves_straight_at_the_wheel_surface_speed() -> None:
    ph = make_physics(CFG.geometry, "normal", 1)
    out = open_loop(ph, [0.55] * 4, 5.0)
    w = out[-200:, 1:5].mean(0)
    vx = out[-200:, 5].mean()
    assert vx == pytest.approx(w.mean() * CFG.geometry.wheel_radius_m, rel=0.02)
    assert abs(out[-200:, 6]).max() < 1e-3  # no sideways sliding on a dry floor


def test_skid_steer_turns_slower_than_the_ideal_differential_drive() -> None:
    ph = make_physics(CFG.geometry, "normal", 0)
    duty = [-0.6 if w.endswith("L") else 0.6 for w in WHEELS]  # turn in place
    out = open_loop(ph, duty, 4.0)
    wz_true = out[-100:, 7].mean()
    ideal = ph.ideal_yaw_rate()
    assert ideal > 0.3
    # lateral friction resists the turn: about the 1.5-2x "effective track" seen on real robots
    assert 0.3 * ideal < wz_true < 0.9 * ideal
    assert abs(out[-100:, 5].mean()) < 0.01  # no forward motion
    # turning makes the front wheels slide sideways: lateral velocity at the contacts
    assert abs(out[-100:, 6]).max() < 0.05


def test_gain_mismatch_is_a_parameter() -> None:
    p = dataclasses.replace(PhysicsParams(), motor_gain={"FL": 0.9})
    ph = make_physics(CFG.geometry, "normal", 0, p)
    ph.lifted = [True] * 4
    out = open_loop(ph, [0.5] * 4, 1.0)
    assert out[-1, 1] / out[-1, 2] == pytest.approx(0.9, abs=0.005)


def test_road_process_same_seed_same_ground_whatever_the_lookup_pattern() -> None:
    a = RoadProcess(ROADS["ice"], WHEELS, 5, stall_torque_nm=0.12)
    b = RoadProcess(ROADS["ice"], WHEELS, 5, stall_torque_nm=0.12)
    c = RoadProcess(ROADS["ice"], WHEELS, 6, stall_torque_nm=0.12)
    late = b.at(9.5)  # b generates 10 chunks at once, a one by one
    ts = np.arange(0.0, 10.0, 0.01)
    mus_a = np.array([a.at(t).mu for t in ts])
    mus_b = np.array([b.at(t).mu for t in ts])
    assert np.array_equal(mus_a, mus_b)
    assert np.array_equal(a.at(9.5).mu, late.mu)
    assert not np.array_equal(mus_a, np.array([c.at(t).mu for t in ts]))


def test_ice_has_slip_bursts_and_yaw_kicks_in_its_window() -> None:
    seen_burst = seen_kick = False
    for seed in range(5):
        p = RoadProcess(ROADS["ice"], WHEELS, seed, stall_torque_nm=0.12)
        ts = np.arange(0.0, 10.0, 0.01)
        mu = np.array([p.at(t).mu for t in ts])
        yaw = np.array([p.at(t).yaw_nm for t in ts])
        seen_burst |= bool((mu < 0.06).any())
        assert not yaw[ts < 3.5].any()
        seen_kick |= bool(np.abs(yaw).max() > 0.05)
    assert seen_burst and seen_kick


def test_physics_is_deterministic_per_seed() -> None:
    runs = []
    for seed in (2, 2, 3):
        ph = make_physics(CFG.geometry, "sand", seed)
        runs.append(open_loop(ph, [0.8] * 4, 3.0))
    assert np.array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_simulator_needs_front_rear_left_right_wheel_names() -> None:
    geo = dataclasses.replace(CFG.geometry, wheels=("A", "B", "C", "D"))
    with pytest.raises(ConfigError, match="FL, FR, RR, RL"):
        make_physics(geo, "normal", 0)
