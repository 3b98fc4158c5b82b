"""The optional gyro: simulated MEMS gyro, MPU-6050 driver over a register-level fake bus,
the yaw-rate row in skid_steer, single-wheel isolation in the slip monitor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.config import load
from robotd.errors import HardwareError
from robotd.estimator import Estimator
from robotd.gyro import DEG, GyroParams, Mpu6050, SimulatedGyro
from robotd.kinematics import Kinematics
from robotd.slip import SlipMonitor
from robotd.virtual import run_virtual

GYRO = ["filter.model=skid_steer", "gyro.enabled=true"]


class FakeMpuBus:
    """An SMBus stand-in holding an MPU-6050's registers (register map rev. 4.2)."""

    def __init__(self, who: int = 0x68, rate_lsb: int = 0) -> None:
        self.regs = {0x75: who, 0x6B: 0x40}  # sleeps after power-on
        self.rate_lsb = rate_lsb
        self.fail = False
        self.closed = False

    def read_byte_data(self, addr: int, reg: int) -> int:
        assert addr == 0x68
        return self.regs.get(reg, 0)

    def write_byte_data(self, addr: int, reg: int, value: int) -> None:
        self.regs[reg] = value

    def read_i2c_block_data(self, addr: int, reg: int, length: int) -> list[int]:
        if self.fail:
            raise OSError(121, "Remote I/O error")
        assert (reg, length) == (0x47, 2)
        return list(int(self.rate_lsb).to_bytes(2, "big", signed=True))

    def close(self) -> None:
        self.closed = True


def test_mpu6050_wakes_configures_and_converts_the_z_rate() -> None:
    bus = FakeMpuBus(rate_lsb=-262)  # -2 deg/s at 131 LSB/(deg/s)
    g = Mpu6050(bus=bus)
    assert bus.regs[0x6B] == 0x01 and bus.regs[0x1A] == 5 and bus.regs[0x1B] == 0
    assert g.read_rad_s() == pytest.approx(-2.0 * DEG)
    assert Mpu6050(bus=FakeMpuBus(rate_lsb=131), invert=True).read_rad_s() == pytest.approx(-DEG)
    bus.rate_lsb = 655  # a still robot whose chip reads a bias of 5 deg/s
    assert g.calibrate(samples=10, sleep=lambda s: None) == pytest.approx(5.0 * DEG)
    assert g.read_rad_s() == pytest.approx(0.0, abs=1e-12)
    bus.fail = True
    assert math.isnan(g.read_rad_s())
    g.close()
    assert bus.closed


def test_a_bus_failure_during_calibration_is_a_one_line_hardware_error() -> None:
    bus = FakeMpuBus()
    g = Mpu6050(bus=bus)
    bus.fail = True  # the daemon calibrates in configure: a raw OSError was an internal error
    with pytest.raises(
        HardwareError, match=r"^gyro: calibration read 1 of 10 at I2C address 0x68 failed: "
    ):
        g.calibrate(samples=10, sleep=lambda s: None)


def test_a_device_that_is_not_an_mpu6050_is_a_one_line_error() -> None:
    with pytest.raises(HardwareError, match=r"WHO_AM_I = 0x70, expected 0x68"):
        Mpu6050(bus=FakeMpuBus(who=0x70))


def test_simulated_gyro_noise_follows_the_datasheet_density() -> None:
    p = GyroParams(bias_walk_rad_s_sqrt_s=0.0)
    g = SimulatedGyro(p, seed=3)
    x = np.array([g.measure(0.5, 0.1) for _ in range(20000)]) - 0.5
    assert abs(float(x.std()) - p.period_sigma(0.1)) < 0.03 * p.period_sigma(0.1)
    assert p.period_sigma(0.1) == pytest.approx(0.005 * DEG / math.sqrt(0.1))
    assert abs(float(x.mean()) - g.bias_rad_s) < 1e-5
    assert abs(g.bias_rad_s) < 5 * p.bias_sigma_rad_s


def test_with_a_gyro_the_filter_believes_it_over_wheels_that_slip() -> None:
    cfg = load(overrides=GYRO)
    kin = Kinematics.from_geometry(cfg.geometry)
    est = Estimator(cfg)
    wheels = kin.skid_H(1.735) @ np.array([0.2, 0.0, 0.3])  # the wheels say it turns ...
    duty = np.array([0.2, 0.9, 0.9, 0.2])  # ... with a large left-right traction difference
    for _ in range(20):
        out = est.step(wheels, 0.1, duty, 0.0)  # ... the gyro says it does not
    assert abs(out["ukf"].mean[2]) < 0.03
    np.testing.assert_allclose(out["ukf"].mean, out["kf"].mean, atol=1e-9)
    # without a gyro reading (NaN) the same filter follows the wheels (the mean
    # correction off: this traction difference would take the right side as held back)
    est2 = Estimator(load(overrides=[*GYRO, "filter.skid_steer.side_slip_gain_m_s=0"]))
    for _ in range(20):
        out2 = est2.step(wheels, 0.1, duty, math.nan)
    assert out2["kf"].mean[2] == pytest.approx(0.3, abs=1e-3)


def test_slip_monitor_names_the_single_wheel_with_a_gyro() -> None:
    kin = Kinematics.from_geometry(load().geometry)
    H = kin.skid_H(1.735)
    mon = SlipMonitor(kin, 1920, H=H)
    z = H @ np.array([0.2, 0.0, 0.1])
    z[kin.names.index("RL")] += 1.5  # the rear-left wheel spins up
    rd = mon.update(z, 0.1, 0.1)
    assert rd.wheel_flags.tolist() == [False, False, False, True]
    assert rd.flags.tolist() == [True, False]


def test_ice_run_with_a_gyro_gets_the_yaw_rate_right() -> None:
    run = run_virtual(load(overrides=GYRO), road="ice", seed=21, duration_s=8.0)
    assert run.gyro is not None and run.gyro.shape == (run.steps,)
    wz_err = run.estimates["kf"].mean[:, 2] - run.truth[:, 2]
    raw_err = run.raw[:, 2] - run.truth[:, 2]
    assert math.sqrt(float(np.mean(wz_err**2))) < 0.03
    assert math.sqrt(float(np.mean(raw_err**2))) > 0.05  # the wheels alone do not see it


def test_with_a_gyro_a_spinning_wheel_widens_the_vx_covariance_by_its_share() -> None:
    cfg = load(overrides=GYRO)
    H = Kinematics.from_geometry(cfg.geometry).skid_H(1.735)
    z = H @ np.array([0.2, 0.0, 0.0])
    est = Estimator(cfg)
    calm = est.step(z, 0.1, None, 0.0)["kf"]
    z[0] += 3.0  # FL spins up by 3 rad/s: 0.099 m/s at the rim
    spun = est.step(z, 0.1, None, 0.0)["kf"]
    assert est.slip.wheel_flags.tolist() == [True, False, False, False]
    assert math.sqrt(spun.cov[0, 0]) > 0.099 / 4 > 10 * math.sqrt(calm.cov[0, 0])
