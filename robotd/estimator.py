"""The motion models on top of `robotd.filters`: the one place that builds them from a Config.

``filter.model: paper`` (the paper's, bit for bit): x = [vx, vy, wz] (body frame, m/s,
m/s, rad/s); F = I; z = the n wheel speeds (rad/s) with H from the geometry (eq. 17,
times chi in its yaw column when ``geometry.effective_track_factor`` is set); Q =
``filter.process_noise`` per nominal period, scaled by measured dt / nominal period;
R = ``filter.measurement_noise``; x0 = 0, P0 = ``filter.initial_covariance``.

``filter.model: skid_steer``: `robotd.skidsteer.SkidSteerModel` (chi in H, R from the
encoders at the measured dt, the pseudo-measurement vy = 0, an error budget added to the
reported covariance). Same filters, same kinds.

Both run the slip monitor (`robotd.slip`) every period (`Estimator.slip`). Used
identically online (the daemon), offline (`replay`, ``robotd replay``) and by campaigns
(`batch_replay`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np

from robotd.config import Config, matrix
from robotd.filters import (
    BatchEstimates,
    Estimate,
    KalmanFilter,
    UnscentedKalmanFilter,
    batch_kf,
    batch_ukf,
)
from robotd.kinematics import Kinematics, track_factor
from robotd.runs import EstimateArrays
from robotd.skidsteer import Budget, SkidSteerModel
from robotd.slip import SlipMonitor, SlipReading

__all__ = ["Estimator", "batch_replay", "replay", "replay_with_slip"]


def _model(cfg: Config) -> dict[str, Any]:
    kin = Kinematics.from_geometry(cfg.geometry)
    n = kin.n
    f = cfg.filter
    chi = track_factor(cfg)
    m: dict[str, Any] = {
        "kin": kin,
        "chi": chi,
        "x0": np.zeros(3),
        "P0": matrix(f.initial_covariance, 3),
        "Q": matrix(f.process_noise, 3),
        "R": matrix(f.measurement_noise, n),
        "H": np.array(kin.H) if chi == 1.0 else np.array(kin.skid_H(chi)),
        "gate": f.gating.nis_threshold if f.gating.enabled else None,
        "skid": None,
    }
    if f.model == "skid_steer":
        sk = SkidSteerModel(cfg, kin)
        m.update(skid=sk, Q=sk.Q, H=np.array(sk.H), R=sk.R(cfg.period_s, _NO_SLIP))
    return m


_NO_SLIP = SlipReading(np.zeros(2), np.zeros(2), np.zeros(2, dtype=bool), np.zeros(0, dtype=bool))


class Estimator:
    """Every filter kind of ``cfg.filter.kinds`` (primary first) fed the same wheel speeds."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.kinds: tuple[str, ...] = cfg.filter.kinds
        self.model: str = cfg.filter.model
        self.period_s = cfg.period_s
        m = _model(cfg)
        self.kinematics: Kinematics = m["kin"]
        #: the effective track factor in H
        self.chi: float = m["chi"]
        self.skid: SkidSteerModel | None = m["skid"]
        self._m = m
        self.monitor = (
            self.skid.monitor
            if self.skid is not None
            else SlipMonitor(
                self.kinematics,
                cfg.encoders.counts_per_rev,
                threshold_sigma=cfg.filter.skid_steer.slip_threshold_sigma,
                wheel_noise_rad_s=cfg.filter.skid_steer.wheel_noise_rad_s,
                H=m["H"],
            )
        )
        #: the gyro's per-period variance (rad/s)^2 as a function of dt, None without one
        self.gyro_var: Any = None
        if self.skid is not None and cfg.gyro.enabled:
            self.gyro_var = cfg.gyro.params().variance
        self.filters: dict[str, KalmanFilter | UnscentedKalmanFilter] = {}
        self.reset()

    def reset(self) -> None:
        """Back to x0 = 0, P0 for every kind."""
        m, sp = self._m, self.cfg.filter.sigma_points
        #: the slip monitor's reading of the last step
        self.slip: SlipReading = _NO_SLIP
        self._duty: np.ndarray | None = None
        if m["skid"] is not None:
            m["skid"].reset()
        hx = _linear_hx(m["H"])  # eq. 17 for one state (3,) or all sigma points

        def fx(x: np.ndarray, dt: float) -> np.ndarray:
            return x  # F = I: the velocity holds over one short period (section 4.3)

        self.filters = {}
        for kind in self.kinds:
            flt: KalmanFilter | UnscentedKalmanFilter
            if kind == "kf":
                flt = KalmanFilter(m["x0"], m["P0"], np.eye(3), m["H"], m["Q"], m["R"])
            else:
                flt = UnscentedKalmanFilter(
                    m["x0"], m["P0"], fx, hx, m["Q"], m["R"],
                    sp.alpha, sp.beta, sp.kappa, vectorized=True,
                )  # fmt: skip
            flt.nis_gate = m["gate"]
            self.filters[kind] = flt

    def step(
        self, speeds_rad_s: Any, dt_s: float, duty: Any = None, gyro_rad_s: float | None = None
    ) -> dict[str, Estimate]:
        """Predict over dt_s (Q scaled by dt_s / period_s; nothing when dt_s <= 0), update.

        `duty` (n,): the duty applied *after* this sample (as in the wheels message); the
        skid_steer model uses the previous step's for this period's traction demand.
        `gyro_rad_s`: the yaw rate over the period from a gyro (skid_steer with
        ``gyro.enabled``; None or NaN = none this period).
        """
        return dict(self.step_each(speeds_rad_s, dt_s, duty, gyro_rad_s))

    def step_each(
        self, speeds_rad_s: Any, dt_s: float, duty: Any = None, gyro_rad_s: float | None = None
    ) -> Iterator[tuple[str, Estimate]]:
        """`step`, one ``(kind, estimate)`` at a time in ``kinds`` order, each yielded as
        soon as that filter has run, so that it can be published before the next filter
        runs. The slip monitor (`slip`) runs first. Run the iterator to its end: a filter
        not reached has not stepped."""
        Q = self._m["Q"] * (dt_s / self.period_s) if dt_s > 0 else None
        sk = self.skid
        if sk is None:
            self.slip = self.monitor.update(np.asarray(speeds_rad_s, dtype=float), dt_s)
            for kind, flt in self.filters.items():
                flt.predict(dt_s, Q)
                yield kind, flt.update(speeds_rad_s)
            return
        g = None
        if self.gyro_var is not None and gyro_rad_s is not None and math.isfinite(gyro_rad_s):
            g = float(gyro_rad_s)
        speeds = np.asarray(speeds_rad_s, dtype=float)
        d = sk.demand(self._duty, speeds)  # this period's, once for all its uses
        z, slip = sk.observe(speeds, dt_s, g, self._duty, demand=d)
        self.slip = slip
        R = sk.R(dt_s, slip)
        budget = sk.budget(sk.magnitude(d), slip)
        self._duty = None if duty is None else np.asarray(duty, dtype=float)
        H = None
        if g is not None and self.gyro_var is not None:
            z, R, H = sk.with_gyro(z, R, g, self.gyro_var(dt_s), budget)
            budget = Budget(budget.vx_m_s, 0.0)
        B = budget.matrix
        for kind, flt in self.filters.items():
            flt.predict(dt_s, Q)
            if H is None:
                e = flt.update(z, R)
            elif isinstance(flt, KalmanFilter):
                e = flt.update(z, R, H)
            else:
                e = flt.update(z, R, _linear_hx(H))
            yield kind, e._replace(cov=e.cov + B)

    def set_applied_duty(self, duty: Any) -> None:
        """The duty (n,) applied during the next period, for a filter started mid-stream
        (`step` otherwise keeps the previous call's)."""
        self._duty = None if duty is None else np.asarray(duty, dtype=float)

    def raw(self, speeds_rad_s: Any) -> np.ndarray:
        """Eq. 16, the paper's "no filter" estimate [vx, vy, wz]."""
        return self.kinematics.body_from_wheels(speeds_rad_s)


def _linear_hx(H: np.ndarray) -> Any:
    """hx(X) = X H^T for one state (n,), its sigma points (2n+1, n) or a stack of them
    (runs, 2n+1, n) (one matrix product: numpy loops over a stack)."""
    Ht = np.ascontiguousarray(H.T)
    n, m = Ht.shape

    def hx(X: np.ndarray) -> np.ndarray:
        if X.ndim <= 2:
            return np.asarray(X.dot(Ht))
        return (X.reshape(-1, n) @ Ht).reshape(*X.shape[:-1], m)

    return hx


def _arrays(ests: list[Estimate]) -> EstimateArrays:
    return EstimateArrays(
        np.array([e.mean for e in ests]).reshape(len(ests), 3),
        np.array([e.cov for e in ests]).reshape(len(ests), 3, 3),
        np.array([e.nis for e in ests], dtype=float),
        np.array([e.loglik for e in ests], dtype=float),
    )


def _check_shapes(cfg: Config, speeds: np.ndarray, dts: np.ndarray, lead: int) -> None:
    n = cfg.n_wheels
    if speeds.ndim != lead + 2 or speeds.shape[-1] != n:
        raise ValueError(
            f"speeds must have {lead + 2} axes ending in {n} wheels, got {speeds.shape}"
        )
    if dts.shape != speeds.shape[:-1]:
        raise ValueError(f"dts must have shape {speeds.shape[:-1]}, got {dts.shape}")


def replay(
    cfg: Config, speeds: Any, dts: Any, duties: Any = None, gyro: Any = None
) -> dict[str, EstimateArrays]:
    """Offline filtering of one run, step by step through `Estimator.step` (= online).

    `duties` (steps, n): the recorded duty after each sample (skid_steer's traction demand);
    `gyro` (steps,): the recorded yaw rates (rad/s), used with ``gyro.enabled``.
    """
    return replay_with_slip(cfg, speeds, dts, duties, gyro)[0]


def replay_with_slip(
    cfg: Config, speeds: Any, dts: Any, duties: Any = None, gyro: Any = None
) -> tuple[dict[str, EstimateArrays], np.ndarray, np.ndarray]:
    """`replay` plus the slip monitor per step: magnitudes (steps, 2) m/s, flags (steps, 2)."""
    sp = np.asarray(speeds, dtype=float)
    dt = np.asarray(dts, dtype=float)
    _check_shapes(cfg, sp, dt, 0)
    du = None if duties is None else np.asarray(duties, dtype=float)
    gy = None if gyro is None else np.asarray(gyro, dtype=float)
    est = Estimator(cfg)
    per_kind: dict[str, list[Estimate]] = {k: [] for k in est.kinds}
    mags = np.empty((sp.shape[0], 2))
    flags = np.zeros((sp.shape[0], 2), dtype=bool)
    for i, (z, d) in enumerate(zip(sp, dt.tolist(), strict=True)):
        g = None if gy is None else float(gy[i])
        for kind, e in est.step(z, d, None if du is None else du[i], g).items():
            per_kind[kind].append(e)
        mags[i] = est.slip.magnitude_m_s
        flags[i] = est.slip.flags
    return {k: _arrays(v) for k, v in per_kind.items()}, mags, flags


def _to_arrays(b: BatchEstimates) -> EstimateArrays:
    return EstimateArrays(b.mean, b.cov, b.nis, b.loglik)


def batch_replay(
    cfg: Config, speeds: Any, dts: Any, duties: Any = None
) -> dict[str, EstimateArrays]:
    """Filter many runs at once: speeds (runs, steps, n), dts (runs, steps) -> arrays with a
    leading runs axis. Equals `replay` run by run to 1e-9 (see docs/filters.md). The
    skid_steer model (R and the budget change with the data) runs `replay` per run.
    """
    sp = np.asarray(speeds, dtype=float)
    dt = np.asarray(dts, dtype=float)
    _check_shapes(cfg, sp, dt, 1)
    if cfg.filter.model == "skid_steer":
        du = None if duties is None else np.asarray(duties, dtype=float)
        per_run = [
            replay(cfg, sp[i], dt[i], None if du is None else du[i]) for i in range(sp.shape[0])
        ]
        return {
            k: EstimateArrays(
                *(
                    np.stack([getattr(r[k], f) for r in per_run])
                    for f in ("mean", "cov", "nis", "loglik")
                )
            )
            for k in cfg.filter.kinds
        }
    m = _model(cfg)
    scale = np.where(dt > 0, dt / cfg.period_s, 0.0)
    hx = _linear_hx(m["H"])
    out: dict[str, EstimateArrays] = {}
    for kind in cfg.filter.kinds:
        if kind == "kf":
            b = batch_kf(sp, m["x0"], m["P0"], np.eye(3), m["H"], m["Q"], m["R"],
                         q_scale=scale, nis_gate=m["gate"])  # fmt: skip
        else:
            s = cfg.filter.sigma_points
            b = batch_ukf(
                sp, m["x0"], m["P0"], lambda X, dt_: X, hx, m["Q"], m["R"],
                dts=dt, alpha=s.alpha, beta=s.beta, kappa=s.kappa, q_scale=scale,
                nis_gate=m["gate"],
            )  # fmt: skip
        out[kind] = _to_arrays(b)
    return out
