"""Start-up on a slow CPU: one slow first period is not an overrun, a hung loop still faults.

The daemon runs for real (its threads, a Zenoh session on 127.0.0.1, the simulated robot
on gpiozero mock pins); the slow or hung period is a ``before_sample`` that sleeps in the
control thread, where the simulated robot's physics run.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import pytest
from netutil import free_port

from robotd import config
from robotd.daemon import Daemon
from robotd.sim.backend import SimFactory, SimulatedRobot


def make(
    name: str, slow_calls: dict[int, float], trial_s: float = 1.0
) -> tuple[Daemon, list[tuple[str, float]]]:
    """A daemon whose control thread's n-th ``before_sample`` call sleeps slow_calls[n] s."""
    cfg = config.load(
        None, [f"robot.name={name}", "hardware.pin_factory=mock", "commands.enabled=true"]
    )
    factory = SimFactory(clock="real")
    robot = SimulatedRobot(cfg, factory)
    calls: list[tuple[str, float]] = []

    def before_sample(t: float) -> None:
        who = threading.current_thread().name
        calls.append((who, t))
        if who == "robotd-control":
            n = sum(1 for w, _ in calls if w == who)
            time.sleep(slow_calls.get(n, 0.0))
        robot.advance_to(t)

    d = Daemon(
        cfg,
        pin_factory=factory,
        before_sample=before_sample,
        listen=[f"tcp/127.0.0.1:{free_port()}"],
        start_trial=True,
        trial_duration_s=trial_s,
        exit_after_trial=True,
    )
    return d, calls


def run_bounded(d: Daemon, limit_s: float = 30.0) -> int:
    box: list[int] = []
    t = threading.Thread(target=lambda: box.append(d.run()), daemon=True)
    t.start()
    t.join(limit_s)
    assert not t.is_alive(), "the daemon did not stop by itself"
    return box[0]


def messages_of(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records]


def test_a_slow_first_period_does_not_fault_the_trial(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="robotd")
    # 0.45 s in the first period: the next tick is about 0.35 s late, over max_overrun_s
    d, _ = make("slowstart", {1: 0.45})
    assert d.cfg.safety.max_overrun_s == 0.25
    code = run_bounded(d)
    msgs = messages_of(caplog)
    assert code == 0, msgs
    assert d.core.faults == [], msgs
    assert d.health.stop_reason == "trial finished"
    assert any(m.startswith("first control period ran") for m in msgs), msgs
    assert d.stats.snapshot()["overruns"] >= 1  # still counted as an overrun in the stats


def test_a_slow_period_after_the_first_still_faults_overrun(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger="robotd")
    d, _ = make("slowlater", {1: 0.45, 5: 0.45}, trial_s=3.0)
    code = run_bounded(d)
    msgs = messages_of(caplog)
    assert code == 1, msgs
    assert "overrun" in map(str, d.core.faults), msgs
    assert all(v == 0 for v in d.motors.duties)


def test_a_hung_first_period_is_still_caught(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="robotd")
    d, _ = make("hung", {1: 3.0}, trial_s=5.0)
    t0 = time.monotonic()
    code = run_bounded(d)
    msgs = messages_of(caplog)
    assert code == 1, msgs
    assert time.monotonic() - t0 < 20.0
    assert any("no control period for 1 s" in m for m in msgs), msgs
    assert all(v == 0 for v in d.motors.duties)


def test_warm_up_brings_the_simulated_robot_to_now_before_the_first_period() -> None:
    d, calls = make("warm", {})
    first_deadline: list[float] = []
    orig: Callable[[], None] = d._warm_up

    def warm_up() -> None:
        orig()
        first_deadline.append(time.monotonic())  # the control thread starts after this

    d._warm_up = warm_up  # type: ignore[method-assign]
    assert run_bounded(d) == 0
    assert calls[0][0] != "robotd-control"  # the warm-up, before any control period
    control = [t for who, t in calls if who == "robotd-control"]
    # the robot was brought to the warm-up's instant before the control thread started,
    # so the first period integrates from there, not from the robot's creation
    assert control and first_deadline and calls[0][1] <= first_deadline[0] <= control[0]


@pytest.mark.parametrize(("model", "warned"), [("paper", True), ("skid_steer", False)])
def test_the_start_line_names_the_model_and_warns_of_a_gyro_it_does_not_use(
    model: str, warned: bool
) -> None:
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    r = subprocess.run(
        [sys.executable, "-m", "robotd", "sim", "--duration", "0.5", "--listen",
         f"tcp/127.0.0.1:{free_port()}", "--set", "gyro.enabled=true",
         "--set", f"filter.model={model}"],
        cwd=root, capture_output=True, text=True, timeout=120,
        env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert f"filters ukf, kf (model {model}); commands enabled" in r.stderr, r.stderr
    warning = f"gyro.enabled: the yaw rate is recorded but filter.model {model} does not use it"
    assert (warning in r.stderr) is warned, r.stderr


def test_a_real_robot_with_the_simulator_fitted_correction_is_warned_at_start(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """skid_steer's traction-demand gains come from simulation: on real pins the start-up
    says so; in the simulator, with the gains off, or with the paper model it does not."""
    from robotd.daemon import _log_start

    def warned(overrides: list[str]) -> bool:
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="robotd"):
            _log_start(config.load(None, overrides))
        return any("traction-demand correction" in r.getMessage() for r in caplog.records)

    assert warned(["hardware.pin_factory=pigpio"])
    assert warned([])  # auto: whatever the Pi has
    assert not warned(["hardware.pin_factory=mock"])
    assert not warned(["filter.model=paper"])
    off = ["filter.skid_steer.soft_slip_m_s=0", "filter.skid_steer.side_slip_gain_m_s=0"]
    assert not warned(off)
    assert not warned(["filter.skid_steer.soft_slip_m_s=0.05"])  # measured and set by the user
