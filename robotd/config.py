"""Configuration: YAML into frozen, typed dataclasses whose defaults are the paper's robot.

Every problem in a file is collected and reported as one line
``<source>: <dotted.key>: <what is wrong>``; nothing starts on a bad config.

Units are in the key names (``_m``, ``_s``, ``_hz``, ``_rad_s``). Wheel order is
``geometry.wheels`` everywhere (default FL, FR, RR, RL).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import numpy as np
import yaml

from robotd.errors import ConfigError, InputError, file_problem, read_input
from robotd.yamlload import (
    MAX_FILE_BYTES,
    YAMLLimitError,
    parse_yaml,
    yaml_problem,
)

#: A noise or covariance setting: scalar (times identity), list (diagonal) or full matrix.
MatrixSpec = float | tuple[float, ...] | tuple[tuple[float, ...], ...]

FILTER_KINDS = ("ukf", "kf")
#: Motion models (docs/filters.md): the paper's eqs. 16-17 as published, or skid-steer.
FILTER_MODELS = ("paper", "skid_steer")
PIN_FACTORIES = ("auto", "pigpio", "lgpio", "mock")
MOTOR_DRIVERS = ("pwm2", "phase_enable")
ZENOH_MODES = ("peer", "client", "router")
ROADS = ("normal", "ice", "sand", "blocked", "grid")
COUNT_SOURCES = ("auto", "callbacks", "pigpio", "evdev")
#: Steps one reader of a rotary-encoder input device can fall behind before the kernel
#: drops its queue (SYN_DROPPED): evdev.c sizes a client's queue as roundup_pow_of_two(
#: max(8 x 9 events per packet, 64)) = 128 events, and every step is REL_X + SYN_REPORT.
EVDEV_QUEUE_STEPS = 64

_ENDPOINT_RE = re.compile(
    r"^(?P<proto>tcp|udp|tls|quic|ws|unixsock-stream|unixpipe|serial|vsock)/(?P<addr>[^#?]+)"
    r"(?P<rest>[?#].*)?$"
)
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")


def _check(fn: Callable[[Any], str | None]) -> dict[str, Any]:
    return {"check": fn}


def positive(v: Any) -> str | None:
    return None if v > 0 else f"must be > 0, got {v!r}"


def non_negative(v: Any) -> str | None:
    return None if v >= 0 else f"must be >= 0, got {v!r}"


#: control.rate_hz bounds. Below 1 Hz a period is longer than every default timeout; above
#: 100 Hz a period (10 ms) holds 20 counts at the paper's 6.54 rad/s (5% speed steps) and
#: a Python loop's jitter is a large part of it.
RATE_MIN_HZ = 1.0
RATE_MAX_HZ = 100.0


def control_rate(v: Any) -> str | None:
    if v <= 0:
        return f"must be > 0, got {v!r}"
    if not RATE_MIN_HZ <= v <= RATE_MAX_HZ:
        return f"must be between {RATE_MIN_HZ:g} and {RATE_MAX_HZ:g} Hz, got {v!r}"
    return None


def unit_interval(v: Any) -> str | None:
    return None if 0 <= v <= 1 else f"must be in [0, 1], got {v!r}"


def rt_priority(v: Any) -> str | None:
    ok = isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 99
    return None if ok else f"must be 0 (off) or a SCHED_FIFO priority 1-99, got {v!r}"


def one_of(options: tuple[str, ...]) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        if v in options:
            return None
        hint = difflib.get_close_matches(str(v), options, n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        return f"must be one of {', '.join(options)}; got {v!r}{extra}"

    return check


def endpoint_problem(ep: str) -> str | None:
    """Why `ep` is not a Zenoh endpoint such as ``tcp/127.0.0.1:7447``, or None."""
    m = _ENDPOINT_RE.match(ep)
    if not m:
        return f"{ep!r} is not a Zenoh endpoint; expected <protocol>/<address>, e.g. tcp/192.168.1.10:7447"
    proto, addr = m.group("proto"), m.group("addr")
    if proto in ("tcp", "udp", "tls", "quic", "ws"):
        host, sep, port = addr.rpartition(":")
        if not sep or not host:
            return f"{ep!r} needs host:port after {proto}/"
        if host.startswith("[") != host.endswith("]"):
            return f"{ep!r} has an unbalanced [ipv6] host"
        if not port.isdigit() or not 0 <= int(port) <= 65535:
            return f"{ep!r} has port {port!r}; expected 0-65535"
    return None


def endpoints(v: tuple[str, ...]) -> str | None:
    for ep in v:
        p = endpoint_problem(ep)
        if p:
            return p
    return None


def robot_name(v: str) -> str | None:
    if _NAME_RE.match(v) and "/" not in v and "*" not in v and "$" not in v:
        return None
    return f"must be 1-64 characters of letters, digits, '_', '-', '.'; got {v!r}"


# --------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RobotConfig:
    """Identity; ``name`` is the Zenoh key chunk ``robotd/<name>/...``."""

    name: str = field(default="rover", metadata=_check(robot_name))


@dataclass(frozen=True)
class GeometryConfig:
    """Wheel layout of the paper's robot (section 5): four fixed standard wheels at (+-a, +-b)."""

    wheel_radius_m: float = field(default=0.033, metadata=_check(positive))
    track_m: float = field(default=0.175, metadata=_check(positive))
    wheelbase_m: float = field(default=0.15, metadata=_check(positive))
    wheels: tuple[str, ...] = ("FL", "FR", "RR", "RL")
    #: Effective track factor chi (docs/kinematics.md): the yaw column of H is scaled by
    #: chi, i.e. the wheels see a track chi times the geometric one. 1.0 = eq. 17 exactly.
    #: null = the model's own: 1.0 for ``filter.model: paper``, 1 + (a/b)^2 (eq. 16's
    #: implied factor, from the geometry alone) for ``skid_steer``. Measure it with
    #: ``robotd calibrate-track``.
    effective_track_factor: float | None = field(default=None, metadata=_check(positive))


@dataclass(frozen=True)
class EvdevConfig:
    """Count source ``evdev``: the kernel's rotary-encoder driver, one input device per wheel.

    ``devices`` maps a wheel to its input device: a path (``/dev/input/...``) or the
    device's name as the kernel reports it. A wheel not listed uses
    ``/dev/input/by-path/platform-rotary@<pin A in hex>-event``, the link udev makes for
    the overlay that `robotd overlays` prints for it.
    """

    devices: dict[str, str] = field(default_factory=dict)
    #: The reader sleeps this long between batches (the kernel queues 64 steps a device).
    batch_s: float = field(default=0.005, metadata=_check(positive))


def in_range(lo: float, hi: float) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        return None if lo <= v <= hi else f"must be in [{lo:g}, {hi:g}], got {v!r}"

    return check


@dataclass(frozen=True)
class PigpioSourceConfig:
    """The ``pigpio`` count source: one bulk reader of pigpiod's notification stream."""

    #: How often the reader thread drains the notification socket (ms).
    read_interval_ms: float = field(default=20.0, metadata=_check(in_range(10, 50)))
    #: Counts further behind pigpiod than this are a count-integrity fault (ms).
    max_lag_ms: float = field(default=50.0, metadata=_check(positive))
    #: SO_RCVBUF of the notification socket (bytes; at least 1 MiB).
    rcvbuf_bytes: int = field(default=1 << 20, metadata=_check(in_range(1 << 20, 1 << 30)))
    #: pigpio watchdog on the first wheel's A pin: a report at least this often (ms).
    heartbeat_ms: int = field(default=10, metadata=_check(in_range(1, 60000)))


@dataclass(frozen=True)
class EncodersConfig:
    """Quadrature encoders, one per wheel; ``pins`` are BCM numbers (A, B)."""

    counts_per_rev: int = field(default=1920, metadata=_check(positive))
    pins: dict[str, tuple[int, ...]] = field(
        default_factory=lambda: {"FL": (5, 6), "FR": (13, 19), "RR": (26, 16), "RL": (20, 21)}
    )
    invert: dict[str, bool] = field(
        default_factory=lambda: {"FL": False, "FR": False, "RR": False, "RL": False}
    )
    #: A pulse on one channel shorter than this is ignored (0 = off; pigpio: native filter).
    glitch_filter_us: int = field(default=0, metadata=_check(non_negative))
    #: What counts the edges: auto (pigpio on the pigpio pin factory, else callbacks),
    #: callbacks (per-edge pin callbacks), pigpio (bulk notification reader), evdev.
    source: str = field(default="auto", metadata=_check(one_of(COUNT_SOURCES)))
    pigpio: PigpioSourceConfig = field(default_factory=PigpioSourceConfig)
    evdev: EvdevConfig = field(default_factory=EvdevConfig)


@dataclass(frozen=True)
class MotorsConfig:
    """Motor drivers: ``pwm2`` = (forward, backward) PWM pins; ``phase_enable`` = (phase, enable)."""

    driver: str = field(default="pwm2", metadata=_check(one_of(MOTOR_DRIVERS)))
    pins: dict[str, tuple[int, ...]] = field(
        default_factory=lambda: {"FL": (4, 17), "FR": (27, 22), "RR": (23, 24), "RL": (25, 12)}
    )
    invert: dict[str, bool] = field(
        default_factory=lambda: {"FL": False, "FR": False, "RR": False, "RL": False}
    )
    pwm_frequency_hz: float = field(default=1000.0, metadata=_check(positive))


@dataclass(frozen=True)
class ControlConfig:
    """The per-wheel PI speed loop (duty = ff*setpoint + kp*e + ki*integral(e))."""

    rate_hz: float = field(default=10.0, metadata=_check(control_rate))
    setpoint_rad_s: float = 6.54
    #: Defaults tuned on the simulated robot (docs/simulator.md): 6.54 rad/s within 2% after 1 s.
    kp: float = field(default=0.02, metadata=_check(non_negative))
    ki: float = field(default=0.45, metadata=_check(non_negative))
    #: Feedforward in duty per rad/s (about 1 / no-load speed at full duty).
    feedforward: float = field(default=0.081, metadata=_check(non_negative))
    duty_limit: float = field(default=1.0, metadata=_check(unit_interval))
    #: SCHED_FIFO priority of the daemon's control thread; its other Python threads run one
    #: below, so none holding the GIL waits behind ordinary processes (docs/performance.md).
    #: 1-99; 0 = ordinary scheduling. If the OS refuses, one log line and ordinary priority.
    realtime_priority: int = field(default=10, metadata=_check(rt_priority))


@dataclass(frozen=True)
class SigmaPointsConfig:
    """Van der Merwe scaled sigma points (section 4.4.1)."""

    alpha: float = field(default=0.1, metadata=_check(positive))
    beta: float = field(default=2.0, metadata=_check(non_negative))
    kappa: float = 0.0


@dataclass(frozen=True)
class GatingConfig:
    """Chi-square gating of outliers on the innovation (NIS); off by default."""

    enabled: bool = False
    #: NIS above this is rejected (default: chi-square 4 dof, 99.9%).
    nis_threshold: float = field(default=18.467, metadata=_check(positive))


@dataclass(frozen=True)
class SkidSteerConfig:
    """The ``skid_steer`` model's settings (docs/filters.md, "The skid-steer model")."""

    #: Q per nominal period for [vx, vy, wz] (random walk; (m/s)^2, (m/s)^2, (rad/s)^2).
    process_noise: MatrixSpec = (0.0025, 0.0001, 0.04)
    #: Wheel speed noise beyond encoder quantisation (rad/s, one sigma per wheel).
    wheel_noise_rad_s: float = field(default=0.005, metadata=_check(non_negative))
    #: Side slip allowed by the non-holonomic pseudo-measurement vy = 0 (m/s, one sigma) ...
    vy_sigma_m_s: float = field(default=0.005, metadata=_check(positive))
    #: ... plus this many times the slip monitor's largest side magnitude.
    vy_slip_gain: float = field(default=0.5, metadata=_check(non_negative))
    #: Error budget for slip no wheel shows, one sigma (docs/filters.md), added to the
    #: reported covariance (the mean is unchanged). With D the traction demand (mean over
    #: the wheels of |duty - control.feedforward * w|), dD its left-right difference and
    #: m the slip monitor's m_left + m_right (m/s):
    #:   vx: slip_floor_m_s + traction_gain_m_s D + traction_gain_sq_m_s D^2 + monitor_gain m
    #:   wz: yaw_floor_rad_s + (traction_yaw_gain_m_s dD + traction_yaw_gain_sq_m_s dD^2
    #:       + monitor_yaw_gain m + yaw_demand_gain_m_s D) / (chi * track)
    #: Defaults fitted on simulated seeds 5000-5019 (docs/findings.md), never the reported ones.
    slip_floor_m_s: float = field(default=3.6e-5, metadata=_check(non_negative))
    traction_gain_m_s: float = field(default=4.5e-5, metadata=_check(non_negative))
    traction_gain_sq_m_s: float = field(default=0.15, metadata=_check(non_negative))
    monitor_gain: float = field(default=0.19, metadata=_check(non_negative))
    yaw_floor_rad_s: float = field(default=5.2e-5, metadata=_check(non_negative))
    traction_yaw_gain_m_s: float = field(default=0.023, metadata=_check(non_negative))
    traction_yaw_gain_sq_m_s: float = field(default=0.096, metadata=_check(non_negative))
    monitor_yaw_gain: float = field(default=0.073, metadata=_check(non_negative))
    yaw_demand_gain_m_s: float = field(default=0.032, metadata=_check(non_negative))
    #: Slip monitor: flag a side when |front - rear rim speed| exceeds this many sigmas.
    slip_threshold_sigma: float = field(default=5.0, metadata=_check(positive))
    #: Mean correction from the traction demand (docs/filters.md, "The mean"). With d_i
    #: the signed demand of wheel i in its direction of rotation (duty - feedforward * w)
    #: and P the smallest d_i over the last ``soft_demand_periods`` periods (every wheel
    #: has had to push that long: soft ground or a load), every rim speed is taken
    #: ``soft_slip_m_s`` * clip((P - soft_demand_onset) / soft_demand_width, 0, 1) faster
    #: than its ground (only while every wheel drives the same way). With d_hi, d_lo the
    #: larger and smaller side means, e = d_hi - d_lo - 2 max(0, min(d_hi, -d_lo)) is the
    #: difference a skid turn (+k, -k) does not explain; beyond ``side_demand_deadband``
    #: the side with d_hi is taken as held back: its ground faster than its wheels by
    #: ``side_slip_gain_m_s`` (e - deadband) / 2, the other side's slower by as much.
    #: 0 gains = no correction. Gains fitted on simulated seeds 5000-5019 (``robotd
    #: fit-budget``), never the reported ones; onset, width and periods chosen before it.
    soft_slip_m_s: float = field(default=0.078, metadata=_check(non_negative))
    soft_demand_onset: float = field(default=0.1, metadata=_check(non_negative))
    soft_demand_width: float = field(default=0.1, metadata=_check(positive))
    soft_demand_periods: int = field(default=3, metadata=_check(positive))
    side_slip_gain_m_s: float = field(default=0.095, metadata=_check(non_negative))
    side_demand_deadband: float = field(default=0.15, metadata=_check(non_negative))
    #: Slip monitor's wheel naming from the traction demand (duty - control.feedforward * w
    #: per wheel, duty units; robotd/slip.py). Without a gyro: a flagged side whose wheels
    #: demand more than the other side's by over this has both wheels named. null: off.
    slip_pair_demand: float | None = field(default=0.4, metadata=_check(non_negative))
    #: With a gyro: while no wheel's |traction demand| reaches this (low grip), wheels are
    #: tested against the median of the four instead of the others' consensus. 0: never.
    #: Both fitted on campaign seed 77 (docs/findings.md, section 5b).
    slip_low_grip_demand: float = field(default=0.2, metadata=_check(non_negative))


@dataclass(frozen=True)
class FilterConfig:
    """The paper's Bayes filters (sections 4.3-4.4): x = [vx, vy, wz], F = I, H from geometry."""

    kind: str = field(default="ukf", metadata=_check(one_of(FILTER_KINDS)))
    compare: tuple[str, ...] = ("kf",)
    #: ``paper`` (eqs. 16-17, Q/R/P0 below: repeats the paper's study bit for bit) or
    #: ``skid_steer`` (chi in H, R from the encoders, vy pseudo-measurement, slip budget).
    model: str = field(default="skid_steer", metadata=_check(one_of(FILTER_MODELS)))
    skid_steer: SkidSteerConfig = field(default_factory=SkidSteerConfig)
    initial_covariance: MatrixSpec = 5.0
    #: Q per step at the nominal rate; the daemon scales it by measured dt / nominal dt.
    process_noise: MatrixSpec = 0.5
    measurement_noise: MatrixSpec = 0.5
    sigma_points: SigmaPointsConfig = field(default_factory=SigmaPointsConfig)
    gating: GatingConfig = field(default_factory=GatingConfig)

    @property
    def kinds(self) -> tuple[str, ...]:
        """The primary kind first, then every compared kind, without repeats."""
        out = [self.kind]
        out += [k for k in self.compare if k not in out]
        return tuple(out)


@dataclass(frozen=True)
class ZenohConfig:
    """Transport. ``config_file`` (JSON5) is loaded first; the keys here are applied over it."""

    mode: str = field(default="peer", metadata=_check(one_of(ZENOH_MODES)))
    listen: tuple[str, ...] = field(default=(), metadata=_check(endpoints))
    connect: tuple[str, ...] = field(default=(), metadata=_check(endpoints))
    #: null = on unless explicit endpoints are given (config or --listen/--connect).
    multicast_scouting: bool | None = None
    config_file: str | None = None


@dataclass(frozen=True)
class HardwareConfig:
    """GPIO backend: auto picks pigpio when pigpiod answers, else lgpio."""

    pin_factory: str = field(default="auto", metadata=_check(one_of(PIN_FACTORIES)))
    pigpio_host: str = "localhost"
    pigpio_port: int = field(default=8888, metadata=_check(positive))


@dataclass(frozen=True)
class TwistConfig:
    """``cmd/twist`` {vx, wz} through the inverse kinematics; zeroed after ``timeout_s``."""

    enabled: bool = False
    timeout_s: float = field(default=0.5, metadata=_check(positive))
    #: Largest |vx| and |wz| accepted; null = the most the wheels reach alone within
    #: ``commands.max_setpoint_rad_s`` (derived at load time: 0.495 m/s and 5.657 rad/s for
    #: the default robot). A value the wheels cannot reach is a config error.
    max_vx_m_s: float | None = field(default=None, metadata=_check(positive))
    max_wz_rad_s: float | None = field(default=None, metadata=_check(positive))
    #: Rate limits on the driven twist (robotd.limiter); null = no limit.
    max_accel_vx_m_s2: float | None = field(default=1.0, metadata=_check(positive))
    max_accel_wz_rad_s2: float | None = field(default=6.0, metadata=_check(positive))
    max_jerk_vx_m_s3: float | None = field(default=None, metadata=_check(positive))
    max_jerk_wz_rad_s3: float | None = field(default=None, metadata=_check(positive))


@dataclass(frozen=True)
class CommandsConfig:
    """Commands that move motors (trial, twist) are off by default; ``cmd/stop`` always works."""

    enabled: bool = False
    twist: TwistConfig = field(default_factory=TwistConfig)
    max_payload_bytes: int = field(default=4096, metadata=_check(positive))
    max_trial_duration_s: float = field(default=600.0, metadata=_check(positive))
    max_setpoint_rad_s: float = field(default=15.0, metadata=_check(positive))


@dataclass(frozen=True)
class SafetyConfig:
    """Conditions that zero every motor within one control period."""

    #: Duty above this with no counts for ``stall_timeout_s`` latches a stall fault.
    stall_duty: float = field(default=0.2, metadata=_check(unit_interval))
    stall_timeout_s: float = field(default=0.5, metadata=_check(positive))
    #: A control period later than this beyond its deadline stops the motors.
    max_overrun_s: float = field(default=0.25, metadata=_check(positive))
    #: Illegal quadrature transitions per second per wheel above this latch a fault.
    max_illegal_per_s: float = field(default=20.0, metadata=_check(positive))
    #: Measured speed opposite to the commanded duty for this long latches a sign fault.
    sign_mismatch_timeout_s: float = field(default=0.5, metadata=_check(positive))
    #: ... but only while |speed| >= this x |duty| / control.feedforward (what the duty
    #: would give): a reversed encoder reads about that, with the wrong sign; a wheel the
    #: ground drags backwards (sand) reads far less. 0 = any wrong-sign speed counts.
    sign_mismatch_speed_ratio: float = field(default=0.5, metadata=_check(unit_interval))


@dataclass(frozen=True)
class SimConfig:
    """The simulated robot behind MockFactory pins (``robotd sim``, campaigns)."""

    road: str = field(default="normal", metadata=_check(one_of(ROADS)))
    seed: int = 0
    duration_s: float = field(default=10.0, metadata=_check(positive))
    #: Physics sub-steps per control period (edges are timed within each).
    substeps: int = field(default=20, metadata=_check(positive))


GYRO_DRIVERS = ("mpu6050",)


@dataclass(frozen=True)
class GyroConfig:
    """The optional yaw-rate gyro (robotd/gyro.py); used by ``filter.model: skid_steer``.

    The noise figures are the simulator's gyro and the filter's R; defaults are the
    MPU-6050's datasheet figures after a start-up bias calibration (docs/filters.md).
    """

    enabled: bool = False
    driver: str = field(default="mpu6050", metadata=_check(one_of(GYRO_DRIVERS)))
    i2c_bus: int = field(default=1, metadata=_check(non_negative))
    address: int = field(default=0x68, metadata=_check(non_negative))
    invert: bool = False
    noise_density_deg_s_sqrt_hz: float = field(default=0.005, metadata=_check(positive))
    bias_sigma_deg_s: float = field(default=0.0035, metadata=_check(non_negative))
    bias_walk_deg_s_sqrt_s: float = field(default=0.0001, metadata=_check(non_negative))

    def params(self) -> Any:
        """`robotd.gyro.GyroParams` in rad/s."""
        from robotd.gyro import DEG, GyroParams

        return GyroParams(
            self.noise_density_deg_s_sqrt_hz * DEG,
            self.bias_sigma_deg_s * DEG,
            self.bias_walk_deg_s_sqrt_s * DEG,
        )


def ros_domain(v: Any) -> str | None:
    return None if 0 <= v <= 232 else f"must be a ROS domain id in 0-232, got {v!r}"


def ros_namespace(v: Any) -> str | None:
    if v.startswith("/") and "//" not in v and re.fullmatch(r"[A-Za-z0-9_/]+", v):
        return None
    return f"must be a ROS namespace such as /rover (letters, digits, '_', '/'), got {v!r}"


@dataclass(frozen=True)
class Ros2Config:
    """ROS 2 over rmw_zenoh inside the daemon's process (docs/ros2.md); off by default."""

    enabled: bool = False
    domain: int = field(default=0, metadata=_check(ros_domain))
    distro: str = field(default="jazzy", metadata=_check(one_of(("jazzy", "humble"))))
    #: null = ``/<robot.name>``.
    namespace: str | None = field(default=None, metadata=_check(ros_namespace))


@dataclass(frozen=True)
class Config:
    """The whole effective configuration of one robotd process."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    encoders: EncodersConfig = field(default_factory=EncodersConfig)
    motors: MotorsConfig = field(default_factory=MotorsConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    hardware: HardwareConfig = field(default_factory=HardwareConfig)
    commands: CommandsConfig = field(default_factory=CommandsConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    ros2: Ros2Config = field(default_factory=Ros2Config)
    gyro: GyroConfig = field(default_factory=GyroConfig)

    @property
    def period_s(self) -> float:
        """Nominal control period in seconds."""
        return 1.0 / self.control.rate_hz

    @property
    def n_wheels(self) -> int:
        return len(self.geometry.wheels)


# --------------------------------------------------------------------------------------
# Matrices
# --------------------------------------------------------------------------------------


def matrix(spec: MatrixSpec, n: int) -> np.ndarray:
    """The n x n matrix a noise setting stands for (scalar*I, diag(list) or the full matrix)."""
    if isinstance(spec, (int, float)):
        return float(spec) * np.eye(n)
    arr = np.asarray(spec, dtype=float)
    if arr.ndim == 1:
        return np.diag(arr)
    return arr.copy()


def _matrix_problem(spec: Any, n: int) -> str | None:
    if isinstance(spec, bool):
        return f"must be a number, a list of {n} numbers or a {n}x{n} matrix, got {spec!r}"
    if isinstance(spec, (int, float)):
        if not math.isfinite(spec):
            return f"must be finite, got {spec!r}"
        return None if spec > 0 else f"must be > 0, got {spec!r}"
    if not isinstance(spec, (list, tuple)) or not spec:
        return f"must be a number, a list of {n} numbers or a {n}x{n} matrix, got {spec!r}"
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in spec):
        if len(spec) != n:
            return f"diagonal must have {n} entries, got {len(spec)}"
        if not all(math.isfinite(v) for v in spec):
            return f"must be finite, got {list(spec)!r}"
        if min(spec) <= 0:
            return f"diagonal entries must be > 0, got {list(spec)!r}"
        return None
    rows = spec
    if not all(
        isinstance(r, (list, tuple))
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in r)
        for r in rows
    ):
        return f"must be a number, a list of {n} numbers or a {n}x{n} matrix, got {spec!r}"
    if len(rows) != n or any(len(r) != n for r in rows):
        return f"matrix must be {n}x{n}"
    arr = np.asarray(rows, dtype=float)
    if not np.all(np.isfinite(arr)):
        return "matrix entries must be finite"
    if not np.allclose(arr, arr.T, rtol=0, atol=1e-12 * max(1.0, float(np.abs(arr).max()))):
        return "matrix must be symmetric"
    if float(np.linalg.eigvalsh(arr).min()) <= 0:
        return "matrix must be positive definite"
    return None


# --------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------


class _Loader:
    def __init__(self, source: str) -> None:
        self.source = source
        self.problems: list[str] = []

    def problem(self, key: str, what: str) -> None:
        self.problems.append(f"{self.source}: {key}: {what}" if key else f"{self.source}: {what}")

    def scalar(self, key: str, tp: Any, v: Any) -> tuple[bool, Any]:
        if tp is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                self.problem(key, f"must be a number, got {v!r}")
                return False, None
            if not math.isfinite(v):
                self.problem(key, f"must be finite, got {v!r}")
                return False, None
            return True, float(v)
        if tp is int:
            if isinstance(v, bool) or not isinstance(v, int):
                if isinstance(v, float) and v.is_integer():
                    return True, int(v)
                self.problem(key, f"must be an integer, got {v!r}")
                return False, None
            return True, v
        if tp is bool:
            if not isinstance(v, bool):
                self.problem(key, f"must be true or false, got {v!r}")
                return False, None
            return True, v
        if tp is str:
            if not isinstance(v, str) or not v:
                self.problem(key, f"must be a non-empty string, got {v!r}")
                return False, None
            return True, v
        raise TypeError(tp)  # pragma: no cover - a programming error in a section

    def value(self, key: str, tp: Any, v: Any) -> tuple[bool, Any]:
        origin = typing.get_origin(tp)
        args = typing.get_args(tp)
        if tp is MatrixSpec or (origin is Union and float in args and len(args) == 3):
            return True, v  # checked with the right size in _cross_checks
        if dataclasses.is_dataclass(tp):
            if not isinstance(v, Mapping):
                self.problem(key, f"must be a mapping of keys, got {v!r}")
                return False, None
            return True, self.section(key, tp, v)
        if origin in (Union, types.UnionType) and type(None) in args:
            if v is None:
                return True, None
            inner = next(a for a in args if a is not type(None))
            return self.value(key, inner, v)
        if origin is tuple:
            if not isinstance(v, (list, tuple)):
                self.problem(key, f"must be a list, got {v!r}")
                return False, None
            inner = args[0]
            out = []
            ok = True
            for i, item in enumerate(v):
                good, conv = self.scalar(f"{key}[{i}]", inner, item)
                ok &= good
                out.append(conv)
            return ok, tuple(out)
        if origin is dict:
            if not isinstance(v, Mapping):
                self.problem(key, f"must be a mapping of wheel names, got {v!r}")
                return False, None
            inner = args[1]
            out_d: dict[str, Any] = {}
            ok = True
            for k, item in v.items():
                good, conv = self.value(f"{key}.{k}", inner, item)
                ok &= good
                out_d[str(k)] = conv
            return ok, out_d
        return self.scalar(key, tp, v)

    def section(self, prefix: str, cls: Any, raw: Mapping[str, Any]) -> Any:
        fields = {f.name: f for f in dataclasses.fields(cls)}
        hints = typing.get_type_hints(cls)
        kwargs: dict[str, Any] = {}
        for k in raw:
            if k not in fields:
                key = f"{prefix}.{k}" if prefix else str(k)
                hint = difflib.get_close_matches(str(k), list(fields), n=1)
                extra = (
                    f" (did you mean {prefix + '.' if prefix else ''}{hint[0]}?)" if hint else ""
                )
                self.problem(key, f"unknown key{extra}")
        for name, f in fields.items():
            if name not in raw:
                continue
            key = f"{prefix}.{name}" if prefix else name
            given = raw[name]
            if (
                typing.get_origin(hints[name]) is dict
                and isinstance(given, Mapping)
                and f.default_factory is not dataclasses.MISSING
            ):
                default = f.default_factory()
                if set(given) <= set(default):  # one wheel changed: keep the others
                    given = {**default, **given}
            ok, conv = self.value(key, hints[name], given)
            if not ok:
                continue
            check = f.metadata.get("check")
            if check is not None and conv is not None:
                what = check(conv)
                if what:
                    self.problem(key, what)
                    continue
            kwargs[name] = conv
        return cls(**kwargs)


def _cross_checks(cfg: Config, ld: _Loader) -> None:
    wheels = cfg.geometry.wheels
    n = len(wheels)
    if n < 2:
        ld.problem("geometry.wheels", f"needs at least 2 wheels, got {list(wheels)!r}")
    if len(set(wheels)) != n:
        ld.problem("geometry.wheels", f"wheel names must be unique, got {list(wheels)!r}")
    pin_maps: dict[str, dict[str, tuple[int, ...]]] = {
        "encoders.pins": cfg.encoders.pins,
        "motors.pins": cfg.motors.pins,
    }
    flag_maps: dict[str, dict[str, bool]] = {
        "encoders.invert": cfg.encoders.invert,
        "motors.invert": cfg.motors.invert,
    }
    wheel_keys = {k: list(v) for k, v in pin_maps.items()} | {
        k: list(v) for k, v in flag_maps.items()
    }
    for sect, keys in wheel_keys.items():
        missing = [w for w in wheels if w not in keys]
        if missing:
            ld.problem(sect, f"missing wheel(s) {', '.join(missing)}")
        for w in keys:
            if w not in wheels:
                hint = difflib.get_close_matches(w, wheels, n=1)
                extra = f" (did you mean {hint[0]}?)" if hint else ""
                ld.problem(f"{sect}.{w}", f"not a wheel of geometry.wheels{extra}")
    for sect, pmap in pin_maps.items():
        for w, pins in pmap.items():
            if len(pins) != 2:
                ld.problem(f"{sect}.{w}", f"must list 2 BCM pins, got {list(pins)!r}")
            for p in pins:
                if not 0 <= p <= 27:
                    ld.problem(f"{sect}.{w}", f"BCM pin {p} out of range 0-27")
    used: dict[int, str] = {}
    for sect, mapping in (("encoders.pins", cfg.encoders.pins), ("motors.pins", cfg.motors.pins)):
        for w, pins in mapping.items():
            for p in pins:
                here = f"{sect}.{w}"
                if p in used:
                    ld.problem(here, f"GPIO {p} is already used by {used[p]}")
                else:
                    used[p] = here
    _evdev_checks(cfg, ld)
    for k in cfg.filter.compare:
        if k not in FILTER_KINDS:
            hint = difflib.get_close_matches(k, FILTER_KINDS, n=1)
            ld.problem(
                "filter.compare",
                f"unknown filter kind {k!r}; known: {', '.join(FILTER_KINDS)}"
                + (f" (did you mean {hint[0]!r}?)" if hint else ""),
            )
    for name, size in (("initial_covariance", 3), ("process_noise", 3), ("measurement_noise", n)):
        what = _matrix_problem(getattr(cfg.filter, name), size)
        if what:
            ld.problem(f"filter.{name}", what)
    if cfg.encoders.source == "pigpio" and cfg.hardware.pin_factory in ("lgpio", "mock"):
        ld.problem(
            "encoders.source",
            f"pigpio needs hardware.pin_factory pigpio or auto, not {cfg.hardware.pin_factory}",
        )
    pg = cfg.encoders.pigpio
    if pg.heartbeat_ms >= pg.max_lag_ms:
        ld.problem(
            "encoders.pigpio.heartbeat_ms",
            f"must be below encoders.pigpio.max_lag_ms ({pg.max_lag_ms:g}), got {pg.heartbeat_ms}",
        )
    if pg.read_interval_ms >= pg.max_lag_ms:
        ld.problem(
            "encoders.pigpio.read_interval_ms",
            f"must be below encoders.pigpio.max_lag_ms ({pg.max_lag_ms:g}), got {pg.read_interval_ms:g}",
        )
    what = _matrix_problem(cfg.filter.skid_steer.process_noise, 3)
    if what:
        ld.problem("filter.skid_steer.process_noise", what)
    if not math.isfinite(cfg.control.setpoint_rad_s):
        ld.problem("control.setpoint_rad_s", "must be finite")
    if cfg.zenoh.config_file is not None:
        what = file_problem(cfg.zenoh.config_file, expected="a Zenoh JSON5 config")
        if what:
            ld.problem("zenoh.config_file", f"{cfg.zenoh.config_file!r}: {what}")
    _period_checks(cfg, ld)


#: A timeout the control loop acts on must span at least this many control periods, so
#: that it is decided by the timeout and not by when the next period happens to come.
MIN_PERIODS_PER_TIMEOUT = 3
#: Timeouts counted in control periods (`MIN_PERIODS_PER_TIMEOUT`).
PERIOD_TIMEOUTS = (
    "commands.twist.timeout_s",
    "safety.stall_timeout_s",
    "safety.sign_mismatch_timeout_s",
)


def _period_checks(cfg: Config, ld: _Loader) -> None:
    """Every timeout in `PERIOD_TIMEOUTS` comfortably longer than the control period."""
    if not RATE_MIN_HZ <= cfg.control.rate_hz <= RATE_MAX_HZ:
        return  # reported by the rate's own check; the default period would mislead here
    period = cfg.period_s
    need = MIN_PERIODS_PER_TIMEOUT * period
    for dotted in PERIOD_TIMEOUTS:
        node: Any = cfg
        for part in dotted.split("."):
            node = getattr(node, part)
        if node < need - 1e-12:
            ld.problem(
                dotted,
                f"{node:g} s is shorter than {MIN_PERIODS_PER_TIMEOUT} control periods "
                f"({need:g} s at control.rate_hz = {cfg.control.rate_hz:g}); raise it or the rate",
            )


def _evdev_checks(cfg: Config, ld: _Loader) -> None:
    ev = cfg.encoders.evdev
    wheels = cfg.geometry.wheels
    for w in ev.devices:
        if w not in wheels:
            hint = difflib.get_close_matches(w, wheels, n=1)
            extra = f" (did you mean {hint[0]}?)" if hint else ""
            ld.problem(f"encoders.evdev.devices.{w}", f"not a wheel of geometry.wheels{extra}")
    steps_per_s = cfg.commands.max_setpoint_rad_s / (2 * math.pi) * cfg.encoders.counts_per_rev
    if ev.batch_s * steps_per_s > EVDEV_QUEUE_STEPS / 2:
        limit = EVDEV_QUEUE_STEPS / 2 / steps_per_s
        ld.problem(
            "encoders.evdev.batch_s",
            f"{ev.batch_s:g} s is {ev.batch_s * steps_per_s:.0f} steps at "
            f"commands.max_setpoint_rad_s, over half the kernel's {EVDEV_QUEUE_STEPS}-step "
            f"queue per input device; use at most {limit:.4f} s",
        )


def _freeze_matrices(raw: dict[str, Any]) -> None:
    filt = raw.get("filter")
    if not isinstance(filt, dict):
        return
    ss = filt.get("skid_steer")
    if isinstance(ss, dict) and isinstance(ss.get("process_noise"), list):
        ss["process_noise"] = tuple(
            tuple(r) if isinstance(r, list) else r for r in ss["process_noise"]
        )
    for name in ("initial_covariance", "process_noise", "measurement_noise"):
        v = filt.get(name)
        if isinstance(v, list):
            filt[name] = tuple(tuple(r) if isinstance(r, list) else r for r in v)


def apply_overrides(raw: dict[str, Any], overrides: list[str], source: str = "--set") -> None:
    """Apply ``dotted.key=value`` strings (values parsed as YAML) onto a raw config dict."""
    problems = []
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            problems.append(f"{source}: {item!r}: expected dotted.key=value")
            continue
        try:
            value = parse_yaml(text) if text.strip() else ""
        except YAMLLimitError as e:
            problems.append(f"{source}: {key}: {e}")
            continue
        except yaml.YAMLError:
            value = text
        node = raw
        parts = key.split(".")
        for part in parts[:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                problems.append(f"{source}: {key}: {part!r} is not a section")
                break
            node = child
        else:
            node[parts[-1]] = value
    if problems:
        raise ConfigError(problems)


def from_dict(
    raw: Mapping[str, Any] | None, *, source: str = "<config>", overrides: list[str] | None = None
) -> Config:
    """Validate a raw mapping (YAML or JSON shaped) into a Config, or raise ConfigError."""
    data: dict[str, Any] = _deepcopy(dict(raw or {}))
    if overrides:
        apply_overrides(data, overrides)
    _freeze_matrices(data)
    ld = _Loader(source)
    cfg = ld.section("", Config, data)
    _cross_checks(cfg, ld)  # keys that failed above kept their defaults
    cfg = _derive_twist_limits(typing.cast(Config, cfg), ld)
    if ld.problems:
        raise ConfigError(ld.problems)
    return cfg


def _derive_twist_limits(cfg: Config, ld: _Loader) -> Config:
    """Fill a null ``commands.twist.max_vx_m_s``/``max_wz_rad_s`` from what the wheels reach;
    report a given one the wheels cannot reach within ``commands.max_setpoint_rad_s``."""
    from robotd.kinematics import Kinematics
    from robotd.limiter import max_twist_problems, reachable_twist

    try:
        H = Kinematics.from_geometry(cfg.geometry).H
    except ConfigError as e:
        for p in e.problems:
            ld.problem("", p)
        return cfg
    cmds = cfg.commands
    for key, what in max_twist_problems(
        H, cfg.geometry.wheels, cmds.twist, cmds.max_setpoint_rad_s
    ):
        ld.problem(key, what)
    vx, wz = (math.floor(v * 1e6) / 1e6 for v in reachable_twist(H, cmds.max_setpoint_rad_s))
    tw = cmds.twist
    filled = dataclasses.replace(
        tw,
        max_vx_m_s=tw.max_vx_m_s if tw.max_vx_m_s is not None else vx,
        max_wz_rad_s=tw.max_wz_rad_s if tw.max_wz_rad_s is not None else wz,
    )
    return dataclasses.replace(cfg, commands=dataclasses.replace(cmds, twist=filled))


def _deepcopy(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {k: _deepcopy(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_deepcopy(x) for x in v]
    return v


def read_raw(path: str | Path) -> dict[str, Any]:
    """The YAML mapping in a config file, read within the loader's bounds; ConfigError otherwise.

    Only a regular file of at most `MAX_FILE_BYTES` is read (devices, FIFOs and
    directories are refused before anything is read).
    """
    p = Path(path)
    source = str(p)
    try:
        data = read_input(p, expected="a YAML config", max_bytes=MAX_FILE_BYTES)
    except InputError as e:
        raise ConfigError([str(e)]) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(
            [f"{source}: cannot read: not UTF-8 text ({e.reason} at byte {e.start})"]
        ) from None
    if not text.strip():
        raise ConfigError([f"{source}: the file is empty; expected a YAML mapping of sections"])
    try:
        raw = parse_yaml(text)
    except (yaml.YAMLError, YAMLLimitError) as e:
        raise ConfigError([f"{source}: {yaml_problem(e)}"]) from None
    if raw is None:
        raise ConfigError([f"{source}: the file has no settings; expected a YAML mapping"])
    if not isinstance(raw, dict):
        raise ConfigError(
            [f"{source}: expected a YAML mapping of sections, got {type(raw).__name__}"]
        )
    return raw


def file_sets(path: str | Path | None, dotted: str) -> bool:
    """Whether the config file at `path` sets `dotted` itself (False if it cannot be read:
    `load` then reports why)."""
    if path is None:
        return False
    try:
        node: Any = read_raw(path)
    except ConfigError:
        return False
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def load(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Load a YAML file (None = the built-in defaults) and apply ``--set`` overrides."""
    if path is None:
        return from_dict({}, source="<defaults>", overrides=overrides)
    raw = read_raw(path)
    return from_dict(raw, source=str(Path(path)), overrides=overrides)


def to_dict(cfg: Any) -> Any:
    """The config as plain JSON-able data (tuples as lists), defaults filled in."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    return cfg


def replace(cfg: Config, overrides: list[str], source: str = "--set") -> Config:
    """A new Config with ``dotted.key=value`` overrides applied and validated."""
    return from_dict(to_dict(cfg), source=source, overrides=overrides)
