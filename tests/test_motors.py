"""Motors on real gpiozero MockFactory PWM pins; pin factory selection; `robotd stop-motors`."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest
from gpiozero.pins.mock import MockFactory, MockPWMPin
from netutil import free_port

from robotd import config
from robotd.errors import ConfigError, HardwareError
from robotd.motors import MotorSet, stop_motor_pins
from robotd.pins import make_pin_factory

ROOT = Path(__file__).resolve().parents[1]


def pin_duty(cfg: Any, factory: Any, wheel: str) -> float:
    """Pin-level duty by the convention in docs/gpio.md."""
    a, b = (factory.pin(p) for p in cfg.motors.pins[wheel])
    if cfg.motors.driver == "pwm2":
        return float(a.state) - float(b.state)
    return (1.0 if not a.state else -1.0) * float(b.state)


def test_pwm2_values_on_mock_pins(mock_factory: Any) -> None:
    cfg = config.load(None)
    with MotorSet.from_config(cfg, mock_factory) as m:
        m.set([0.5, -0.25, 1.7, math.nan])
        assert m.duties == (0.5, -0.25, 1.0, 0.0)
        fl_f, fl_b = (mock_factory.pin(p) for p in cfg.motors.pins["FL"])
        assert fl_f.state == 0.5 and fl_b.state == 0.0
        assert fl_f.frequency == 1000.0 and fl_b.frequency == 1000.0
        fr_f, fr_b = (mock_factory.pin(p) for p in cfg.motors.pins["FR"])
        assert fr_f.state == 0.0 and fr_b.state == 0.25
        assert [pin_duty(cfg, mock_factory, w) for w in cfg.geometry.wheels] == [
            0.5,
            -0.25,
            1.0,
            0.0,
        ]
        m.set([-1.0, 1.0, 0.0, -0.5])
        assert [pin_duty(cfg, mock_factory, w) for w in cfg.geometry.wheels] == [
            -1.0,
            1.0,
            0.0,
            -0.5,
        ]
        with pytest.raises(ValueError, match="expected 4 duties"):
            m.set([0.1])


def test_invert_and_frequency_from_config(mock_factory: Any) -> None:
    cfg = config.load(None, ["motors.invert.FR=true", "motors.pwm_frequency_hz=250"])
    with MotorSet.from_config(cfg, mock_factory) as m:
        m.set([0.3, 0.3, 0.3, 0.3])
        assert m.duties == (0.3, 0.3, 0.3, 0.3)
        assert pin_duty(cfg, mock_factory, "FR") == -0.3
        assert pin_duty(cfg, mock_factory, "FL") == 0.3
        assert mock_factory.pin(cfg.motors.pins["RR"][0]).frequency == 250.0


def test_phase_enable(mock_factory: Any) -> None:
    cfg = config.load(None, ["motors.driver=phase_enable"])
    with MotorSet.from_config(cfg, mock_factory) as m:
        m.set([0.4, -0.6, 0.0, -1.0])
        phase, enable = (mock_factory.pin(p) for p in cfg.motors.pins["FR"])
        assert phase.state == 1 and enable.state == 0.6
        phase, enable = (mock_factory.pin(p) for p in cfg.motors.pins["FL"])
        assert phase.state == 0 and enable.state == 0.4
        assert [pin_duty(cfg, mock_factory, w) for w in cfg.geometry.wheels] == [
            0.4,
            -0.6,
            0.0,
            -1.0,
        ]
        m.set([-0.2, 0.2, 0.0, 0.0])  # direction changes
        assert pin_duty(cfg, mock_factory, "FL") == -0.2
        assert pin_duty(cfg, mock_factory, "FR") == 0.2
        m.stop()
        assert all(pin_duty(cfg, mock_factory, w) == 0 for w in cfg.geometry.wheels)


def test_stop_any_thread_any_number_of_times(mock_factory: Any) -> None:
    cfg = config.load(None)
    m = MotorSet.from_config(cfg, mock_factory)
    m.set([0.9, -0.9, 0.9, -0.9])
    threads = [threading.Thread(target=m.stop) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert m.duties == (0.0,) * 4
    assert all(pin_duty(cfg, mock_factory, w) == 0 for w in cfg.geometry.wheels)
    m.stop()
    m.close()
    m.stop()  # after close: still safe
    m.set([0.5] * 4)  # after close: ignored
    m.close()


def test_conflicting_pins_refused(mock_factory: Any) -> None:
    with pytest.raises(ConfigError, match=r"GPIO 5 is already used by encoders\.pins\.FL"):
        config.from_dict({"motors": {"pins": {"FL": [5, 17]}}})
    cfg = config.load(None)
    bad = dataclasses.replace(
        cfg, motors=dataclasses.replace(cfg.motors, pins={**cfg.motors.pins, "RL": (25, 4)})
    )
    with pytest.raises(
        ConfigError, match=r"motors\.pins\.RL: GPIO 4 is already used by motors\.pins\.FL"
    ):
        MotorSet.from_config(bad, mock_factory)
    # nothing was left reserved: the good config opens
    MotorSet.from_config(cfg, mock_factory).close()


def test_stop_motor_pins_drives_low(mock_factory: Any) -> None:
    cfg = config.load(None)
    m = MotorSet.from_config(cfg, mock_factory)
    m.set([0.7, -0.7, 0.7, -0.7])
    pins = stop_motor_pins(cfg, mock_factory)  # as after a crash: the MotorSet is still open
    assert sorted(pins) == sorted(p for w in cfg.geometry.wheels for p in cfg.motors.pins[w])
    for p in pins:
        pin = mock_factory.pin(p)
        assert pin.function == "output" and not pin.state
    m.close()


def test_make_pin_factory_mock_and_missing_backends() -> None:
    f = make_pin_factory(config.load(None, ["hardware.pin_factory=mock"]).hardware)
    assert isinstance(f, MockFactory) and f.pin_class is MockPWMPin
    port = free_port()  # nothing listens there
    hw = config.load(None, ["hardware.pin_factory=pigpio", f"hardware.pigpio_port={port}"]).hardware
    with pytest.raises(HardwareError, match=f"pigpiod does not answer at localhost:{port}"):
        make_pin_factory(hw)
    hw = dataclasses.replace(hw, pin_factory="auto", pigpio_host="127.0.0.1")
    try:
        f = make_pin_factory(hw)
    except HardwareError as e:  # no pigpiod, no usable lgpio here: say what to install
        assert "pigpio" in str(e) and "lgpio" in str(e) and "mock" in str(e)
    else:  # pragma: no cover - only on a Pi 5 with lgpio
        assert type(f).__name__ == "LGPIOFactory"
        f.close()


def _robotd(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "robotd", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        cwd=ROOT,
    )


def test_cli_stop_motors() -> None:
    ok = _robotd("stop-motors", "--set", "hardware.pin_factory=mock")
    assert ok.returncode == 0, ok.stderr
    assert "GPIO 4, 17, 27, 22, 23, 24, 25, 12 driven low" in ok.stderr
    port = free_port()
    bad = _robotd(
        "stop-motors",
        "--set",
        "hardware.pin_factory=pigpio",
        "--set",
        f"hardware.pigpio_port={port}",
    )
    assert bad.returncode == 3
    assert "pigpiod does not answer" in bad.stderr and "Traceback" not in bad.stderr
    cfgerr = _robotd("stop-motors", "--set", "motors.pins.FL=[5, 6]")
    assert cfgerr.returncode == 2 and "already used" in cfgerr.stderr


def test_no_factory_at_import() -> None:
    code = (
        "import robotd.pins, robotd.encoders, robotd.motors, robotd.core, robotd.sampling\n"
        "from gpiozero import Device\n"
        "assert Device.pin_factory is None, Device.pin_factory\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert r.returncode == 0, r.stderr
