"""Closed-loop runs in virtual time on every road, against the simulator's ground truth.

Everything the daemon runs is real here (QuadratureEncoder on mock pins, WheelSampler,
MotorSet, ControlCore with the PI loop, Estimator); the behaviours of each road are
measured on the run's arrays, over several seeds.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from robotd import config
from robotd.runs import load_npz, save_npz
from robotd.sim.faults import Fault
from robotd.sim.roads import ROADS
from robotd.sim.virtual import run_virtual

CFG = config.load()
SP = CFG.control.setpoint_rad_s
WHEELS = list(CFG.geometry.wheels)
LEFT = [i for i, w in enumerate(WHEELS) if w.endswith("L")]
SEEDS = (0, 1, 2, 3)
IDEAL_VX = SP * CFG.geometry.wheel_radius_m  # 21.6 cm/s


@functools.cache
def run(road: str, seed: int):  # type: ignore[no-untyped-def]
    return run_virtual(CFG, road=road, seed=seed)


def after(r, t_s: float) -> np.ndarray:  # type: ignore[no-untyped-def]
    return r.t_s > t_s + 1e-9


@pytest.mark.parametrize("seed", SEEDS)
def test_normal_road_default_gains_hold_the_setpoint_and_track_21_6_cm_s(seed: int) -> None:
    r = run("normal", seed)
    late = after(r, 1.0)
    err = np.abs(r.speeds[late] - SP) / SP
    assert err.max() < 0.02  # issue 3: within 2% after 1 s, every wheel
    vx = r.truth[late, 0].mean()
    assert vx == pytest.approx(IDEAL_VX, rel=0.05)
    assert r.estimates["ukf"].mean[late, 0].mean() == pytest.approx(vx, rel=0.05)
    assert np.abs(r.truth[:, 1]).max() < 0.005
    assert r.meta["core_faults"] == []
    assert r.meta["edges"] > 75_000  # 10 s of four wheels at 2000 counts/s through the pins


def test_same_seed_same_run_bit_for_bit_and_seeds_differ() -> None:
    a = run_virtual(CFG, road="ice", seed=11, duration_s=3.0)
    b = run_virtual(CFG, road="ice", seed=11, duration_s=3.0)
    c = run_virtual(CFG, road="ice", seed=12, duration_s=3.0)
    for name in ("speeds", "counts", "duty", "truth", "pose", "raw"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(a.estimates["ukf"].cov, b.estimates["ukf"].cov)
    assert not np.array_equal(a.speeds, c.speeds)


def test_ice_scatters_wheel_speeds_and_kicks_the_yaw_during_its_window() -> None:
    normal_std = np.mean([run("normal", s).speeds[10:].std() for s in SEEDS])
    peaks = []
    for s in SEEDS:
        r = run("ice", s)
        assert r.speeds[10:].std() > 3 * normal_std
        wz = r.truth[:, 2]
        assert np.abs(wz[r.t_s < 3.5]).max() < 0.15  # calm before the window of Fig. 12
        peaks.append(np.abs(wz).max())
        # a yaw kick makes the true rotation differ from what the wheels say (eq. 16)
        assert np.abs(wz - r.raw[:, 2]).max() > 0.2
    assert min(peaks) > 0.3
    assert max(peaks) > 0.5  # about 0.6 rad/s at the peak, as in the paper


def test_sand_slows_the_robot_and_left_wheels_roll_back_in_the_first_half() -> None:
    for s in SEEDS:
        r = run("sand", s)
        vx = r.truth[:, 0]
        assert vx[after(r, 1.0)].mean() < 0.7 * IDEAL_VX
        assert vx.max() < 0.2  # Fig. 15: about 16 cm/s at most
        first = r.t_s <= 5.0
        assert r.speeds[first][:, LEFT].min() < 0.0  # a left wheel turned backwards
        assert np.abs(r.truth[:, 1]).max() < 0.01


def test_blocked_robot_is_held_turns_ccw_then_cw_and_its_wheels_bounce_back() -> None:
    for s in SEEDS:
        r = run("blocked", s)
        held = (r.t_s > 0.5) & (r.t_s < 3.9)
        assert r.truth[held, 0].max() < 0.15
        assert r.speeds[held].mean() < 0.6 * SP  # the wheels slow down at once
        assert r.truth[(r.t_s > 0.3) & (r.t_s < 3.0), 2].mean() > 0.05  # CCW about the brick
        late = after(r, 4.0)
        assert r.truth[late, 2].min() < -0.02  # then CW
        assert r.speeds[late].max() > 0.9 * SP  # and the wheels come back


def test_grid_holes_catch_two_wheels_of_one_side_intermittently() -> None:
    for s in SEEDS:
        r = run("grid", s)
        assert np.all(r.speeds[(r.t_s > 0.3) & (r.t_s < 0.8)] > 0.8 * SP)  # starts on the floor
        late = after(r, 1.0)
        low = (r.speeds[late] < 0.8 * SP).sum(axis=0)
        stuck = [WHEELS[i] for i in np.flatnonzero(low >= 3)]
        assert len(stuck) == 2 and stuck[0][-1] == stuck[1][-1], (s, low)
        free = [i for i in range(len(WHEELS)) if WHEELS[i] not in stuck]
        assert low[free].max() <= 2
        # intermittent, not stuck for good
        assert (r.speeds[late][:, np.isin(WHEELS, stuck)] > 0.95 * SP).any()


def test_every_road_runs_open_loop_through_the_pins() -> None:
    for name in ROADS:
        r = run_virtual(CFG, road=name, seed=1, duration_s=2.0, open_loop_duty=0.6)
        assert r.meta["mode"] == "open_loop"
        assert np.all(r.duty == 0.6)
        assert r.counts[-1].max() > 0
        if name == "normal":
            rr = WHEELS.index("RR")
            # on the floor the body drags the 3%-fast motor's wheel along: it spins only a
            # little faster (the full 3% shows on a lifted wheel, test_sim_physics)
            others = np.delete(r.speeds[-10:], rr, axis=1).mean()
            assert 1.0 < r.speeds[-10:, rr].mean() / others < 1.03


def test_unplugged_encoder_in_closed_loop_latches_a_stall_fault() -> None:
    r = run_virtual(
        CFG, road="normal", seed=0, duration_s=3.0, faults=[Fault("unplugged", "FR", 1.0)]
    )
    assert "stall:FR" in r.meta["core_faults"]
    stopped = r.t_s > 1.7
    assert np.all(r.duty[stopped] == 0.0)
    assert abs(r.truth[-1, 0]) < 0.02  # the robot stopped


def test_shorted_encoder_in_closed_loop_latches_an_encoder_fault() -> None:
    r = run_virtual(
        CFG, road="normal", seed=0, duration_s=2.0, faults=[Fault("shorted", "RL", 0.5)]
    )
    assert "encoder:RL" in r.meta["core_faults"]


def test_run_record_round_trips_through_npz(tmp_path) -> None:  # type: ignore[no-untyped-def]
    r = run_virtual(CFG, road="grid", seed=2, duration_s=1.0)
    back = load_npz(save_npz(r, tmp_path / "run.npz"))
    assert np.array_equal(back.truth, r.truth) and np.array_equal(back.pose, r.pose)
    assert back.meta["road"] == "grid" and back.meta["seed"] == 2 and back.meta["source"] == "sim"
    assert back.config["sim"]["substeps"] == CFG.sim.substeps
