"""The paper's motion model on top of `robotd.filters`: the one place that builds it from a Config.

x = [vx, vy, wz] (body frame, m/s, m/s, rad/s); F = I; z = the n wheel speeds (rad/s) with
H from the geometry (eq. 17); Q = ``filter.process_noise`` per nominal period, scaled by
measured dt / nominal period; R = ``filter.measurement_noise``; x0 = 0,
P0 = ``filter.initial_covariance``. Used identically online (the daemon), offline
(`replay`, ``robotd replay``) and by campaigns (`batch_replay`).
"""

from __future__ import annotations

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
from robotd.kinematics import Kinematics
from robotd.runs import EstimateArrays

__all__ = ["Estimator", "batch_replay", "replay"]


def _model(cfg: Config) -> dict[str, Any]:
    kin = Kinematics.from_geometry(cfg.geometry)
    n = kin.n
    f = cfg.filter
    return {
        "kin": kin,
        "x0": np.zeros(3),
        "P0": matrix(f.initial_covariance, 3),
        "Q": matrix(f.process_noise, 3),
        "R": matrix(f.measurement_noise, n),
        "H": np.array(kin.H),
        "gate": f.gating.nis_threshold if f.gating.enabled else None,
    }


class Estimator:
    """Every filter kind of ``cfg.filter.kinds`` (primary first) fed the same wheel speeds."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.kinds: tuple[str, ...] = cfg.filter.kinds
        self.period_s = cfg.period_s
        m = _model(cfg)
        self.kinematics: Kinematics = m["kin"]
        self._m = m
        self.filters: dict[str, KalmanFilter | UnscentedKalmanFilter] = {}
        self.reset()

    def reset(self) -> None:
        """Back to x0 = 0, P0 for every kind."""
        m, sp = self._m, self.cfg.filter.sigma_points
        Ht = np.ascontiguousarray(m["H"].T)

        def fx(x: np.ndarray, dt: float) -> np.ndarray:
            return x  # F = I: the velocity holds over one short period (section 4.3)

        def hx(x: np.ndarray) -> np.ndarray:
            return x.dot(Ht)  # eq. 17 for one state (3,) or all sigma points (2n+1, 3)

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

    def step(self, speeds_rad_s: Any, dt_s: float) -> dict[str, Estimate]:
        """Predict over dt_s (Q scaled by dt_s / period_s; nothing when dt_s <= 0), update."""
        Q = self._m["Q"] * (dt_s / self.period_s) if dt_s > 0 else None
        out = {}
        for kind, flt in self.filters.items():
            flt.predict(dt_s, Q)
            out[kind] = flt.update(speeds_rad_s)
        return out

    def raw(self, speeds_rad_s: Any) -> np.ndarray:
        """Eq. 16, the paper's "no filter" estimate [vx, vy, wz]."""
        return self.kinematics.body_from_wheels(speeds_rad_s)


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


def replay(cfg: Config, speeds: Any, dts: Any) -> dict[str, EstimateArrays]:
    """Offline filtering of one run, step by step through `Estimator.step` (= online)."""
    sp = np.asarray(speeds, dtype=float)
    dt = np.asarray(dts, dtype=float)
    _check_shapes(cfg, sp, dt, 0)
    est = Estimator(cfg)
    per_kind: dict[str, list[Estimate]] = {k: [] for k in est.kinds}
    for z, d in zip(sp, dt.tolist(), strict=True):
        for kind, e in est.step(z, d).items():
            per_kind[kind].append(e)
    return {k: _arrays(v) for k, v in per_kind.items()}


def _to_arrays(b: BatchEstimates) -> EstimateArrays:
    return EstimateArrays(b.mean, b.cov, b.nis, b.loglik)


def batch_replay(cfg: Config, speeds: Any, dts: Any) -> dict[str, EstimateArrays]:
    """Filter many runs at once: speeds (runs, steps, n), dts (runs, steps) -> arrays with a
    leading runs axis. Equals `replay` run by run to 1e-9 (see docs/filters.md).
    """
    sp = np.asarray(speeds, dtype=float)
    dt = np.asarray(dts, dtype=float)
    _check_shapes(cfg, sp, dt, 1)
    m = _model(cfg)
    scale = np.where(dt > 0, dt / cfg.period_s, 0.0)
    Ht = np.ascontiguousarray(m["H"].T)
    out: dict[str, EstimateArrays] = {}
    for kind in cfg.filter.kinds:
        if kind == "kf":
            b = batch_kf(sp, m["x0"], m["P0"], np.eye(3), m["H"], m["Q"], m["R"],
                         q_scale=scale, nis_gate=m["gate"])  # fmt: skip
        else:
            s = cfg.filter.sigma_points
            b = batch_ukf(
                sp, m["x0"], m["P0"], lambda X, dt_: X, lambda X: X @ Ht, m["Q"], m["R"],
                dts=dt, alpha=s.alpha, beta=s.beta, kappa=s.kappa, q_scale=scale,
                nis_gate=m["gate"],
            )  # fmt: skip
        out[kind] = _to_arrays(b)
    return out
