"""The ``skid_steer`` motion model (``filter.model: skid_steer``, docs/filters.md).

State x = [vx, vy, wz] (body frame; m/s, m/s, rad/s), F = I, like the paper's. What
differs, each for a reason a user can check on their robot:

- **H with chi** (`robotd.kinematics.Kinematics.skid_H`): a skid-steer body turns slower
  than its wheels' speed difference over the track says (docs/kinematics.md).
- **R from the encoders**: each wheel speed is a count difference over the measured dt,
  so its noise is the quantisation of two readings, (2 pi / cpr / dt)^2 / 6, plus
  ``wheel_noise_rad_s``^2. No hand-set R.
- **vy = 0 as a pseudo-measurement** (the non-holonomic constraint of wheels that do not
  slide sideways), with a sigma that grows with the slip monitor's magnitude: vy stays
  bounded instead of growing with Q forever, and says so when the wheels slip.
- **An error budget for slip no wheel shows**: the mean follows the wheels, and the
  reported covariance adds ``B = diag(s_vx^2, 0, s_wz^2)`` for the slip the encoders
  cannot see (shared by all wheels: sand, a pushed brick). The sigmas are a floor plus
  gains on two physical signals: the traction demand (duty beyond what the free-running
  motor needs at the measured speed, ``duty - control.feedforward * w``: the torque the
  ground must take) and the slip monitor's side magnitudes. The gains are fitted on
  seeds the study does not report (docs/findings.md).
- **A mean correction from the traction demand** (`SkidSteerModel.correction`): when
  every wheel has had to push well beyond its free-running need for a few periods (soft
  ground, a load), the rim speeds are taken a calibrated amount faster than the ground;
  when one side needs much more than the other beyond what a skid turn explains, that
  side is taken as held back (a wheel climbing out of a hole) and its ground as faster
  than its wheels. Both gains are fitted
  on seeds the study does not report; 0 turns them off.

Start-up: x0 = 0 with P0 = ``filter.initial_covariance``; the first update with the
precise wheel speeds sets the state (no lag), and Q sized for accelerations keeps it
following them.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from robotd.config import Config, matrix
from robotd.kinematics import Kinematics, track_factor
from robotd.slip import (
    SlipMonitor,
    SlipReading,
    drive_sense,
    quantisation_variance,
    traction_demand,
)


@dataclass(frozen=True)
class Budget:
    """One period's error budget (one sigma, m/s and rad/s) for slip no wheel shows."""

    vx_m_s: float
    wz_rad_s: float

    @property
    def matrix(self) -> np.ndarray:
        return np.diag([self.vx_m_s**2, 0.0, self.wz_rad_s**2])


class SkidSteerModel:
    """H, R, the vy pseudo-measurement and the error budget of ``skid_steer`` for `cfg`."""

    def __init__(self, cfg: Config, kin: Kinematics | None = None) -> None:
        self.cfg = cfg
        ss = cfg.filter.skid_steer
        self.settings = ss
        self.kin = kin or Kinematics.from_geometry(cfg.geometry)
        self.n = self.kin.n
        self.chi = track_factor(cfg)
        self.H_wheels = self.kin.skid_H(self.chi)
        #: measurement matrix: the n wheels, then the pseudo-measurement vy = 0
        self.H = np.vstack([self.H_wheels, [0.0, 1.0, 0.0]])
        #: with a gyro reading: H and the row [0, 0, 1] (built once)
        self.H_gyro = np.vstack([self.H, [0.0, 0.0, 1.0]])
        self.Q = matrix(ss.process_noise, 3)
        self.counts_per_rev = cfg.encoders.counts_per_rev
        self.period_s = cfg.period_s
        self.feedforward = cfg.control.feedforward
        self.monitor = SlipMonitor(
            self.kin,
            self.counts_per_rev,
            threshold_sigma=ss.slip_threshold_sigma,
            wheel_noise_rad_s=ss.wheel_noise_rad_s,
            H=self.H_wheels,
            gyro_variance=cfg.gyro.params().variance,
            pair_demand=ss.slip_pair_demand,
            low_grip_demand=ss.slip_low_grip_demand,
        )
        self.r_m = float(np.mean([w.r_m for w in self.kin.wheels]))
        y = np.array([w.l_m * math.sin(w.alpha_rad) for w in self.kin.wheels])
        self._left = y > 1e-9
        self._right = y < -1e-9
        # wz per unit of (right - left) rim speed difference under chi: 1 / (chi * track)
        half_track = float(np.mean(np.abs(y[self._left | self._right]))) if np.any(y) else 1.0
        self._wz_per_m_s = 1.0 / (2.0 * self.chi * half_track)
        self._r = np.array([w.r_m for w in self.kin.wheels])
        #: the smallest signed demand of each of the last soft_demand_periods periods
        self._demand_min: deque[float] = deque(maxlen=ss.soft_demand_periods)

    def reset(self) -> None:
        """Forget the demand history (a new run starts)."""
        self._demand_min.clear()

    def wheel_variance(self, dt_s: float) -> float:
        """Variance (rad/s)^2 of one wheel speed over dt_s: quantisation + wheel noise."""
        dt = dt_s if dt_s > 0 else self.period_s
        return quantisation_variance(self.counts_per_rev, dt) + self.settings.wheel_noise_rad_s**2

    def vy_sigma(self, slip: SlipReading) -> float:
        """Sigma (m/s) of the pseudo-measurement vy = 0 this period."""
        ss = self.settings
        return ss.vy_sigma_m_s + ss.vy_slip_gain * slip.largest_m_s

    def R(self, dt_s: float, slip: SlipReading) -> np.ndarray:
        """Measurement noise of [wheels..., vy pseudo] this period ((n+1) x (n+1))."""
        d = np.full(self.n + 1, self.wheel_variance(dt_s))
        d[-1] = self.vy_sigma(slip) ** 2
        return np.diag(d)

    def demand(self, duty: np.ndarray | None, speeds_rad_s: np.ndarray) -> np.ndarray:
        """Per wheel the period's signed traction demand (`robotd.slip.traction_demand`:
        duty - feedforward * w in the direction the motor drives; positive, the ground
        resists the motor; negative, the ground drives the wheel), nan where unknown."""
        d = traction_demand(duty, np.asarray(speeds_rad_s, dtype=float), self.feedforward)
        return np.full(self.n, np.nan) if d is None else d

    def traction_demand(self, duty: np.ndarray | None, speeds_rad_s: np.ndarray) -> np.ndarray:
        """Per wheel |`demand`|, 0 where unknown: the error budget's D (duty units)."""
        return self.magnitude(self.demand(duty, speeds_rad_s))

    def magnitude(self, demand: np.ndarray) -> np.ndarray:
        """|`demand`| per wheel, all 0 when it is unknown (nan)."""
        return np.abs(demand) if np.isfinite(demand).all() else np.zeros(self.n)

    def correction(
        self,
        duty: np.ndarray | None,
        speeds_rad_s: np.ndarray,
        *,
        demand: np.ndarray | None = None,
    ) -> np.ndarray:
        """Per wheel (m/s, rim-speed sign): the ground speed minus the rim speed this
        period as the traction demand predicts it; `observe` adds it to the rim speeds.

        Call once per period, in order: it keeps the smallest demand of each of the last
        ``soft_demand_periods`` periods. `duty`: the duty applied during the period
        (None: unknown, no correction); `demand`: `demand(duty, speeds_rad_s)` if the
        caller has it already.
        """
        ss = self.settings
        w = np.asarray(speeds_rad_s, dtype=float)
        d = self.demand(duty, w) if demand is None else demand
        known = bool(np.isfinite(d).all()) and bool(np.isfinite(w).all())
        self._demand_min.append(float(np.min(d)) if known else -math.inf)
        out = np.zeros(self.n)
        if not known or duty is None:
            return out
        sense = drive_sense(duty, w)
        # every wheel driving the same way (not a spin in place, where the demand is the
        # ground resisting the turn)
        alike = bool((sense == sense[0]).all())
        if ss.soft_slip_m_s > 0 and alike and len(self._demand_min) == self._demand_min.maxlen:
            p = min(self._demand_min)
            ramp = min(1.0, max(0.0, (p - ss.soft_demand_onset) / ss.soft_demand_width))
            # the same for every wheel (slip shared by all four moves vx, not wz), and
            # never more than the wheels' mean rim speed (the ground does not run backwards)
            v = w * sense * self._r
            rim = float(v.sum() / v.size)  # the arithmetic of np.mean
            out -= min(ss.soft_slip_m_s * ramp, max(0.0, rim))
        if ss.side_slip_gain_m_s > 0 and self._left.any() and self._right.any():
            d_left, d_right = self._side_mean(d, self._left), self._side_mean(d, self._right)
            hi, lo = max(d_left, d_right), min(d_left, d_right)
            # a skid turn: one side pushes as hard as the ground drives the other, so the
            # part of the difference that is antisymmetric is the turn, not a side held back
            turn = max(0.0, min(hi, -lo))
            excess = (hi - lo) - 2.0 * turn
            held = math.copysign(max(0.0, excess - ss.side_demand_deadband), d_left - d_right)
            half = 0.5 * ss.side_slip_gain_m_s * held
            out[self._left] += half
            out[self._right] -= half
        return out * sense

    @staticmethod
    def _side_mean(d: np.ndarray, side: np.ndarray) -> float:
        """The mean of `d` over the wheels of `side` (a mask), as np.mean computes it."""
        v = d[side]
        return float(v.sum() / v.size)

    def budget(self, demand: np.ndarray, slip: SlipReading) -> Budget:
        """The error budget (one sigma) from the traction demand and the slip monitor."""
        ss = self.settings
        m = _finite_sum(slip.magnitude_m_s)
        D = float(demand.sum() / demand.size)  # the arithmetic of np.mean
        vx = (
            ss.slip_floor_m_s
            + ss.traction_gain_m_s * D
            + ss.traction_gain_sq_m_s * D * D
            + ss.monitor_gain * m
        )
        if slip.wheel_dev_m_s is not None:
            # with a gyro: a wheel off the others by d moves the wheels' mean by d / n
            vx += float(np.sum(slip.wheel_flags * slip.wheel_dev_m_s)) / self.n
        # yaw: slip that differs between the sides turns the body unseen; each side's
        # traction demand bounds how much it can slip, and where every wheel pushes (D)
        # the two sides' large slips need not be equal
        side = 0.0
        if self._left.any() and self._right.any():
            side = abs(self._side_mean(demand, self._left) - self._side_mean(demand, self._right))
        dv = (
            ss.traction_yaw_gain_m_s * side
            + ss.traction_yaw_gain_sq_m_s * side * side
            + ss.monitor_yaw_gain * m
            + ss.yaw_demand_gain_m_s * D
        )
        return Budget(vx, ss.yaw_floor_rad_s + dv * self._wz_per_m_s)

    def features(self, demand: np.ndarray, slip: SlipReading) -> np.ndarray:
        """[D, |D_left - D_right|, m_left + m_right] of one period (for fitting the budget)."""
        side = abs(float(np.mean(demand[self._left]) - np.mean(demand[self._right])))
        return np.array(
            [float(np.mean(demand)), side, float(np.nan_to_num(slip.magnitude_m_s).sum())]
        )

    def observe(
        self,
        speeds_rad_s: np.ndarray,
        dt_s: float,
        gyro_rad_s: float | None = None,
        duty: np.ndarray | None = None,
        *,
        demand: np.ndarray | None = None,
    ) -> tuple[np.ndarray, SlipReading]:
        """The measurement vector [wheels..., 0] and this period's slip reading (with a
        gyro reading the monitor can name single wheels).

        `duty`: the duty applied during the period; the wheel speeds in z are then
        corrected by `correction` (its m/s over each wheel's radius). The slip monitor
        sees the measured speeds. `demand`: `demand(duty, speeds_rad_s)` if the caller
        has it already.
        """
        w = np.asarray(speeds_rad_s, dtype=float)
        d = self.demand(duty, w) if demand is None else demand
        slip = self.monitor.update(w, dt_s, gyro_rad_s, demand=d)
        return np.append(w + self.correction(duty, w, demand=d) / self._r, 0.0), slip

    def with_gyro(
        self, z: np.ndarray, R: np.ndarray, gyro_rad_s: float, gyro_var: float, budget: Budget
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """z, R, H with the gyro row [0, 0, 1] appended.

        With a gyro the yaw part of the budget moves from the reported covariance into
        the wheels' R, as noise shared along H's yaw column: the wheels' yaw information
        then counts for what the budget says it is worth, and the gyro carries wz.
        """
        n = self.n
        hw = self.H_wheels[:, 2]
        R2 = np.zeros((n + 2, n + 2))
        R2[: n + 1, : n + 1] = R
        R2[:n, :n] += budget.wz_rad_s**2 * np.outer(hw, hw)
        R2[n + 1, n + 1] = gyro_var
        return np.append(z, gyro_rad_s), R2, self.H_gyro


def _finite_sum(a: np.ndarray) -> float:
    """The sum of the finite entries of `a` (a side without a reading counts 0)."""
    return float(a[np.isfinite(a)].sum())
