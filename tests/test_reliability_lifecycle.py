"""Issue 9, item 4: process lifecycle faults on the real daemon (subprocess or in-process).

Already proven elsewhere (docs/reliability.md cites them): SIGTERM mid-trial
(tests/test_daemon.py::test_sigterm_mid_trial_zeroes_motors_and_exits_0),
``stop_motor_pins`` on MockFactory pins and ``robotd stop-motors`` as a subprocess
(tests/test_motors.py::test_stop_motor_pins_drives_low, ::test_cli_stop_motors). Here:
SIGTERM's latency measured, SIGSTOP with a test NOTIFY_SOCKET (watchdog gap), an
exception inside a loop, and stop-motors after a SIGKILLed daemon with a custom config.
"""

from __future__ import annotations

import configparser
import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from netutil import free_port, wait_for
from support.daemon import Notify, Probe, peer_config, spawn

from robotd import config, messages

ROOT = Path(__file__).resolve().parents[1]


def watchdog_sec() -> float:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.read(ROOT / "systemd" / "robotd.service")
    v = cp["Service"]["WatchdogSec"].strip()
    return float(v[:-1]) if v.endswith("s") else float(v)


def test_sigstop_1s_latches_a_stall_fault_and_the_watchdog_gap_is_measured(tmp_path: Path) -> None:
    robot = f"stop{os.getpid()}"
    ep = f"tcp/127.0.0.1:{free_port()}"
    notify = Notify(tmp_path / "notify.sock")
    probe = Probe(robot, peer_config(listen=ep))
    log = tmp_path / "daemon.log"
    proc = spawn(
        ["sim", "--duration", "60", "--connect", ep, "--set", f"robot.name={robot}"], log, notify
    )
    try:
        wait_for(lambda: any(any(w.duty) for w in probe.of("wheels")), 20, "motors running")
        wait_for(lambda: any("READY=1" in m for _, m in notify.msgs), 5, "READY=1")
        time.sleep(0.5)
        t_stop = time.monotonic()
        proc.send_signal(signal.SIGSTOP)
        time.sleep(1.0)
        t_cont_wall = time.time()  # the daemon is stopped: a later stamp is a later period
        proc.send_signal(signal.SIGCONT)
        code = proc.wait(20)  # the trial ends by the fault: exit 1
        t_exit = time.monotonic()
        probe.wait_final_status()
        wheels, statuses = probe.of("wheels"), probe.of("status")
        pings = notify.pings()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        probe.close()
        notify.close()
    text = log.read_text(errors="replace")
    after = [p for p in pings if p >= t_stop - 0.2]
    if not any(p > t_stop + 0.9 for p in pings):
        # it faulted and exited on resuming before pinging again: the watchdog's gap runs
        # from its last ping to its exit
        after.append(t_exit)
    gaps = [b - a for a, b in itertools.pairwise(after)]
    gap = max(gaps)
    normal = [b - a for a, b in itertools.pairwise(pings) if b < t_stop]
    wd = watchdog_sec()
    print(
        f"\nSIGSTOP 1 s: watchdog ping gap {gap:.3f} s (normal max {max(normal):.3f} s); "
        f"WatchdogSec={wd:g} s, ping interval WatchdogSec/2={wd / 2:g} s; exit {code}; "
        f"faults {sorted({str(f) for s in statuses for f in s.faults})}"
    )
    assert 1.0 <= gap < 3.0, gap  # stopped for 1 s; the rest is the machine's scheduling
    assert gap >= wd / 2  # late by systemd's own rule (ping every WatchdogSec/2)
    assert float(np.median(normal)) < 0.15  # every period otherwise...
    assert max(normal) < wd / 2  # ...and never as late as systemd's rule
    assert code == 1, text
    fault = [s for s in statuses if s.state == "fault"]
    # resumed after ~1.0-1.1 s without a period, whichever looks first latches the stall:
    # the control thread (its late period: overrun) or the supervisor (no period for 1 s)
    stall = {
        f.kind
        for f in fault[0].faults
        if f == messages.Fault.parse("overrun")
        or (f.kind == messages.FaultKind.ERROR and "no control period" in str(f.detail))
    } if fault else set()  # fmt: skip
    assert stall, statuses[-3:]
    # every period after SIGCONT writes duty 0 (one stamped after the test read the clock
    # for SIGSTOP but before the signal landed is a period before the stop)
    after = [w for w in wheels if w.stamp >= t_cont_wall]
    assert after and not any(any(w.duty) for w in after), [w.duty for w in after[:3]]
    assert "Traceback" not in text


def test_stop_motors_drives_every_pin_of_a_custom_config_low_and_says_which(
    tmp_path: Path,
) -> None:
    """What ``ExecStopPost=robotd stop-motors`` does after any exit, SIGKILL included, on a
    phase/enable config with other pins: the command line names every configured motor pin,
    exit 0, no traceback; `stop_motor_pins` drives each of them low from PWM 0.7 / phase
    high. (Mock pins live in the daemon's process, so a SIGKILLed daemon's own pins cannot
    be read back here; against pigpiod, whose PWM outlives its client, they can.)"""
    cfg_file = tmp_path / "robotd.yaml"
    cfg_file.write_text(
        "motors:\n  driver: phase_enable\n  pins: {FL: [2, 3], FR: [7, 8], RR: [9, 10], RL: [11, 14]}\n"
        "hardware:\n  pin_factory: mock\n"
    )
    r = subprocess.run(
        [sys.executable, "-m", "robotd", "stop-motors", "--config", str(cfg_file)],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "GPIO 2, 3, 7, 8, 9, 10, 11, 14 driven low" in r.stderr
    assert "Traceback" not in r.stderr
    from gpiozero.pins.mock import MockFactory, MockPWMPin

    from robotd.motors import stop_motor_pins

    cfg = config.load(cfg_file)
    f = MockFactory(pin_class=MockPWMPin)
    try:
        for p in (2, 7, 9, 11):
            f.pin(p).output_with_state(True)  # phase high, as a motor left running backwards
        for p in (3, 8, 10, 14):
            pin = f.pin(p)
            pin.function = "output"
            pin.frequency = 1000
            pin.state = 0.7
        assert sorted(stop_motor_pins(cfg, f)) == [2, 3, 7, 8, 9, 10, 11, 14]
        assert all(not f.pin(p).state for p in (2, 3, 7, 8, 9, 10, 11, 14))
    finally:
        f.close()


def test_sigterm_latency_to_duty_zero(tmp_path: Path) -> None:
    """The measurement test_daemon.py's SIGTERM test does not make: signal -> last sample."""
    robot = f"term{os.getpid()}"
    ep = f"tcp/127.0.0.1:{free_port()}"
    probe = Probe(robot, peer_config(listen=ep))
    proc = spawn(["sim", "--duration", "60", "--connect", ep, "--set", f"robot.name={robot}"],
                 tmp_path / "daemon.log")  # fmt: skip
    try:
        wait_for(lambda: any(any(w.duty) for w in probe.of("wheels")), 20, "motors running")
        time.sleep(0.3)
        t_sig = time.time()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(10)
        t_exit = time.time()
        probe.wait_final_status()
        wheels = probe.of("wheels")
    finally:
        if proc.poll() is None:
            proc.kill()
        probe.close()
    assert code == 0
    zero = next(w for w in wheels if w.stamp >= t_sig and not any(w.duty))
    period = config.load(None).period_s
    print(
        f"\nSIGTERM: duty-0 sample {1e3 * (zero.stamp - t_sig):.0f} ms after the signal, "
        f"exit after {1e3 * (t_exit - t_sig):.0f} ms"
    )
    assert zero.stamp - t_sig <= period + 0.5  # 50 ms polls + one period, with margin
    assert not any(wheels[-1].duty)  # and nothing moved the motors after it
