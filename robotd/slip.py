"""Slip monitor: what the wheel speeds say beyond the body velocity (docs/filters.md).

With n wheels and a body velocity that shows in them through H (n x 3, eq. 17, vy column
zero, rank 2), the wheel speeds carry n - 2 redundant dimensions: the left null space of H,
the directions u with u^T H = 0, which no body motion can produce. For the paper's four
wheels it is spanned by front minus rear on each side (wheels on one side share y, so they
must turn equally whatever vx and wz are). A residual there is slip seen by the encoders.

Per side (left = body y > 0, right = y < 0) the monitor projects the measured speeds onto
that side's part of the null space and reports the **rim speed difference** (m/s): for two
wheels, ``r * |w_front - w_rear|``. A side is flagged when it exceeds
``threshold_sigma`` times its standard deviation under no slip, from the encoders'
quantisation at the measured dt and ``wheel_noise_rad_s``.

What it cannot see (by construction, not tuning):

- slip shared by the wheels of one side, or by all four (the body moves slower or faster
  than every wheel says: sand, a pushed brick in steady motion);
- which wheel of a flagged pair slips (the residual is the same for the front wheel
  spinning up and the rear wheel slowing down); ``wheel_flags`` names the wheel of the
  flagged side farther from the median of all wheels, a guess the figures score.
  With a gyro's yaw rate (``update(..., wz_rad_s=)``) the residual has a third
  redundant dimension and single wheels can be isolated (`isolate`): each wheel is
  tested against the body velocity (vx, wz) that the gyro and the *other* wheels imply
  (weighted least squares; the test statistic is the wheel's leave-one-out residual over
  its no-slip standard deviation, from the quantisation at the measured dt, the wheel
  noise and the gyro's variance). The worst wheel beyond ``threshold_sigma`` is named and
  left out, and the rest are tested again, until they agree or one is left. What it
  cannot do: split a disagreement of two wheels against two (a whole side dragged, or
  the front pair spinning up): the data are the same for "these two slip" and "the other
  two slip the other way" (the slip shared by all four is not observable), so it names
  one pair, the one whose first wheel fits worse;
- a body rotation the wheels do not make (ice: the robot yaws while its wheels agree).
  Only a yaw-rate sensor sees that.

**Traction demand** (`traction_demand`, ``update(..., demand=)``): per wheel the duty
applied over the period minus what the free-running motor needs at the measured speed
(``duty - control.feedforward * w`` in the direction the motor drives, duty units): the
torque the ground takes.
Two uses, each off unless its threshold is set (``filter.skid_steer.slip_pair_demand``,
``slip_low_grip_demand``; fitted on development seeds, docs/findings.md section 5b):

- without a gyro, a flagged side whose wheels demand more than the other side's by over
  ``pair_demand`` is held back as a whole (a wheel in a grid hole climbing its edge while
  its partner pushes the robot round it): both its wheels are named, not just one;
- with a gyro, when no wheel demands more than ``low_grip_demand`` in size the ground
  grips little, every wheel can slip and the slip shared by all four is likely: each wheel
  is tested against the median of the four wheels' forward speeds (`median_test`) instead
  of against the consensus of the others (`isolate`), which assumes few wheels slip.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from robotd.kinematics import Kinematics

#: Side names in the order of every (2,) array here.
SIDES = ("left", "right")


@dataclass(frozen=True)
class SlipReading:
    """One period of the slip monitor.

    ``magnitude_m_s`` (2,): per side [left, right], rim speed difference (m/s; NaN when
    the side has fewer than two wheels or a speed is not finite); ``sigma_m_s`` (2,) its
    no-slip standard deviation; ``flags`` (2,) bool; ``wheel_flags`` (n,) bool.
    """

    magnitude_m_s: np.ndarray
    sigma_m_s: np.ndarray
    flags: np.ndarray
    wheel_flags: np.ndarray
    #: with a gyro: per wheel, |its speed - what the gyro and the other wheels imply|,
    #: as a rim speed (m/s; `SlipMonitor.isolate`)
    wheel_dev_m_s: np.ndarray | None = None

    @property
    def largest_m_s(self) -> float:
        """The larger side magnitude (0 when neither is finite)."""
        m = self.magnitude_m_s[np.isfinite(self.magnitude_m_s)]
        return float(m.max()) if m.size else 0.0


def drive_sense(duty: np.ndarray, speeds_rad_s: np.ndarray) -> np.ndarray:
    """Per wheel +1 or -1: the direction its motor drives (the duty's sign; the speed's
    while the duty is 0, forward while both are)."""
    u = np.asarray(duty, dtype=float)
    w = np.asarray(speeds_rad_s, dtype=float)
    # comparisons with nan are false: an unknown duty falls back to the speed, an unknown
    # speed to forward
    return np.where(u > 0, 1.0, np.where(u < 0, -1.0, np.where(w < 0, -1.0, 1.0)))


def traction_demand(
    duty: np.ndarray | None, speeds_rad_s: np.ndarray, feedforward: float
) -> np.ndarray | None:
    """Per wheel, the duty applied over the period beyond the free-running need at the
    measured speed, ``duty - feedforward * w``, taken in the direction the motor drives
    (`drive_sense`): positive, the ground resists the motor; negative, the ground drives
    the wheel along (duty units; `feedforward` in duty per rad/s, ``control.feedforward``).
    A wheel forced backwards against a full forward duty demands more than the duty, not
    less. None when the duty is unknown or not finite."""
    if duty is None:
        return None
    u = np.asarray(duty, dtype=float)
    w = np.asarray(speeds_rad_s, dtype=float)
    if u.shape != w.shape or not (np.isfinite(u).all() and np.isfinite(w).all()):
        return None
    return np.asarray((u - float(feedforward) * w) * drive_sense(u, w))


def quantisation_variance(counts_per_rev: int, dt_s: float) -> float:
    """Variance (rad/s)^2 of a speed from two quantised count readings dt_s apart.

    Each reading truncates the angle to a count, an error uniform over one count
    (variance 1/12 count^2); the difference of two independent ones has 1/6 count^2.
    """
    step = 2.0 * math.pi / counts_per_rev / dt_s
    return step * step / 6.0


class SlipMonitor:
    """Per-side slip from the residual on H's left null space (see the module docstring).

    `kin` is the robot's `Kinematics`; `H` (default ``kin.H``) the measurement matrix in
    use (the null space of same-side wheels does not depend on chi).
    """

    def __init__(
        self,
        kin: Kinematics,
        counts_per_rev: int,
        *,
        threshold_sigma: float = 5.0,
        wheel_noise_rad_s: float = 0.0,
        H: np.ndarray | None = None,
        gyro_variance: Callable[[float], float] | None = None,
        pair_demand: float | None = None,
        low_grip_demand: float | None = None,
    ) -> None:
        #: (rad/s)^2 of one gyro reading over dt (`robotd.gyro.GyroParams.variance`);
        #: None: the gyro row is taken as exact next to the wheels
        self.gyro_variance = gyro_variance
        #: traction demand (duty units) by which a flagged side's wheels must exceed the
        #: others' to be named together (no gyro); None: off
        self.pair_demand = None if pair_demand is None else float(pair_demand)
        #: with a gyro: below this largest |traction demand| the median test replaces
        #: the isolation; None: off
        self.low_grip_demand = None if low_grip_demand is None else float(low_grip_demand)
        self.n = kin.n
        self.r_m = np.array([w.r_m for w in kin.wheels])
        self.counts_per_rev = int(counts_per_rev)
        self.threshold_sigma = float(threshold_sigma)
        self.wheel_noise_rad_s = float(wheel_noise_rad_s)
        Hm = np.asarray(kin.H if H is None else H, dtype=float)
        self._H = Hm
        y = np.array([w.l_m * math.sin(w.alpha_rad) for w in kin.wheels])
        self.side_wheels: list[np.ndarray] = [np.flatnonzero(y > 1e-9), np.flatnonzero(y < -1e-9)]
        #: the wheels not on each side
        self._others = [np.setdiff1d(np.arange(self.n), i) for i in self.side_wheels]
        #: each side's mean wheel radius (m)
        self._side_r = [float(np.mean(self.r_m[i])) if i.size else 0.0 for i in self.side_wheels]
        # per side: an orthonormal basis (k x d) of the null space of that side's H rows
        self._null: list[np.ndarray | None] = []
        for idx in self.side_wheels:
            if idx.size < 2:
                self._null.append(None)
                continue
            Hs = Hm[idx]
            u, sv, _ = np.linalg.svd(Hs, full_matrices=True)
            rank = int(np.sum(sv > 1e-9 * max(float(sv.max()), 1.0)))
            basis = u[:, rank:]
            self._null.append(basis if basis.shape[1] else None)

    def update(
        self,
        speeds_rad_s: np.ndarray,
        dt_s: float,
        wz_rad_s: float | None = None,
        *,
        demand: np.ndarray | None = None,
    ) -> SlipReading:
        """The slip reading for one period's wheel speeds (rad/s) over dt_s seconds; a
        measured yaw rate `wz_rad_s` (a gyro) lets it name single wheels, and the
        period's traction demand (`traction_demand`, (n,)) which of them (module
        docstring). The side flags and magnitudes depend on the speeds and dt alone."""
        z = np.asarray(speeds_rad_s, dtype=float)
        mags = np.full(2, np.nan)
        sig = np.full(2, np.nan)
        flags = np.zeros(2, dtype=bool)
        wflags = np.zeros(self.n, dtype=bool)
        if z.shape != (self.n,) or not np.isfinite(z).all() or not dt_s > 0:
            return SlipReading(mags, sig, flags, wflags)
        var = quantisation_variance(self.counts_per_rev, dt_s) + self.wheel_noise_rad_s**2
        med: float | None = None  # the robot's median rim speed, when a side needs it
        dem = None if demand is None else np.asarray(demand, dtype=float)
        if dem is not None and (dem.shape != (self.n,) or not np.isfinite(dem).all()):
            dem = None
        gyro = wz_rad_s is not None and math.isfinite(wz_rad_s)
        for s, (idx, basis) in enumerate(zip(self.side_wheels, self._null, strict=True)):
            if basis is None:
                continue
            r = self._side_r[s]
            proj = basis.T @ z[idx]
            # sqrt(2) r |proj|: for two wheels exactly r |w_front - w_rear| (m/s)
            mags[s] = math.sqrt(2.0) * r * math.sqrt(float(proj.dot(proj)))
            sig[s] = math.sqrt(2.0 * basis.shape[1] * var) * r
            if mags[s] > self.threshold_sigma * sig[s]:
                flags[s] = True
                if not gyro:
                    if med is None:
                        med = float(np.median(z * self.r_m))
                    dev = np.abs(z[idx] * self.r_m[idx] - med)
                    wflags[idx[int(np.argmax(dev))]] = True
                    if self._held_back(s, dem):
                        wflags[idx] = True
        if gyro:
            g_var = self.gyro_variance(dt_s) if self.gyro_variance is not None else 0.0
            low_grip = (
                dem is not None
                and self.low_grip_demand is not None
                and float(np.max(np.abs(dem))) < self.low_grip_demand
            )
            test = self.median_test if low_grip else self.isolate
            wflags, dev = test(z, float(wz_rad_s), var, g_var)  # type: ignore[arg-type]
            return SlipReading(mags, sig, flags, wflags, dev)
        return SlipReading(mags, sig, flags, wflags)

    def _held_back(self, side: int, demand: np.ndarray | None) -> bool:
        """Whether side `side` (0 left, 1 right) demands more than the other wheels by
        over `pair_demand`."""
        idx, others = self.side_wheels[side], self._others[side]
        if demand is None or self.pair_demand is None or others.size == 0:
            return False
        mine = float(demand[idx].sum() / idx.size)  # the arithmetic of np.mean
        rest = float(demand[others].sum() / others.size)
        return mine - rest > self.pair_demand

    def median_test(
        self, z: np.ndarray, wz_rad_s: float, wheel_var: float, gyro_var: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """With a gyro on low-grip ground: (flags (n,) bool, |v_i - median(v)| (n,), m/s).

        Each wheel's forward speed given the gyro, v_i = (z_i - H_i,wz wz) / H_i,vx
        (m/s), against the median of the n; named beyond `threshold_sigma` times that
        speed's no-slip sigma (the wheel's variance `wheel_var` and the gyro's
        `gyro_var`, (rad/s)^2, through the same row). Unlike `isolate` it names every
        wheel off the middle, so slip on both sides at once (a yaw slide) is named whole.
        """
        hv, hw = self._H[:, 0], self._H[:, 2]
        v = (z - hw * wz_rad_s) / hv
        dev = np.abs(v - np.median(v))
        sd = np.sqrt(wheel_var + hw * hw * gyro_var) / np.abs(hv)
        return np.asarray(dev > self.threshold_sigma * sd), dev

    def isolate(
        self, z: np.ndarray, wz_rad_s: float, wheel_var: float, gyro_var: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Single-wheel isolation with a gyro (module docstring): (flags (n,) bool, each
        wheel's first leave-one-out residual as a rim speed, m/s (n,)).

        `z` wheel speeds (rad/s), `wz_rad_s` the gyro, `wheel_var` and `gyro_var` their
        no-slip variances ((rad/s)^2). Measurements y = [z, wz] = G [vx, wz] with G the vx
        and wz columns of H and the row [0, 1]; for wheel i in the active set A, the fit
        of A - {i} and the gyro predicts z_i, and t_i = |z_i - G_i x_-i| / sd_i.
        """
        n = self.n
        G = np.vstack([self._H[:, [0, 2]], [0.0, 1.0]])
        y = np.append(z, wz_rad_s)
        w = np.append(np.full(n, 1.0 / wheel_var), 1.0 / max(gyro_var, 1e-12 * wheel_var))
        active = list(range(n))
        flags = np.zeros(n, dtype=bool)
        dev = np.zeros(n)
        first = True
        while len(active) >= 2:
            t = np.zeros(n)
            for i in active:
                use = [j for j in active if j != i] + [n]
                Gu, wu = G[use], w[use]
                P = np.linalg.inv(Gu.T @ (Gu * wu[:, None]))
                resid = z[i] - float(G[i] @ (P @ (Gu.T @ (wu * y[use]))))
                t[i] = abs(resid) / math.sqrt(wheel_var + float(G[i] @ P @ G[i]))
                if first:
                    dev[i] = abs(resid) * self.r_m[i]
            first = False
            worst = int(np.argmax(t))
            if t[worst] <= self.threshold_sigma:
                break
            flags[worst] = True
            active.remove(worst)
        return flags, dev
