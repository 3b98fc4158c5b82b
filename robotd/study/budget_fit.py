"""Fit the skid_steer mean correction and error budget on simulated seeds (docs/findings.md,
sections 4 and 4b).

``robotd fit-budget --seeds 5000-5019`` (robotd.commands.fit_budget) simulates each seed on
each road (``MEAN_ROADS`` by default: the mean correction must not hurt any road), then:

1. **the mean correction** (`fit_mean`): per step the (vx, wz) error of the wheels' least
   squares fit with chi against period-average truth, and what one unit of each gain of
   `SkidSteerModel.correction` would move it. ``soft_slip_m_s`` is the least-squares gain
   of the shared term, ``side_slip_gain_m_s`` that of the side term for each candidate
   ``side_demand_deadband``; each road's squared error counts relative to its own
   uncorrected one, so a road with small errors is not traded for a large one, and a
   candidate that worsens any road is penalised. The deadband with the smallest loss wins.
2. **the error budget** (`fit`): the runs are replayed with that correction and a zero
   budget; per step the (vx, wz) error, the filter's own covariance and the budget's
   features (traction demand D, its left-right difference dD, the slip monitor's m); the
   nine parameters that put most steps of the budget roads inside the 95% NEES band,
   with a penalty on steps above it (counted smoothly, `smooth_band`).

It prints the ``--set`` lines. Fit on seeds the study does not report: campaign seeds come
from ``--seed`` through a SeedSequence and never coincide with small integers like these.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from robotd.runs import applied_duty

#: The budget's parameters, in the order of the fitted vector.
PARAMS = (
    "slip_floor_m_s",
    "traction_gain_m_s",
    "traction_gain_sq_m_s",
    "monitor_gain",
    "yaw_floor_rad_s",
    "traction_yaw_gain_m_s",
    "traction_yaw_gain_sq_m_s",
    "monitor_yaw_gain",
    "yaw_demand_gain_m_s",
)
BOUNDS = [(0, 0.002), (0, 5), (0, 5), (0, 5), (0, 0.004), (0, 5), (0, 5), (0, 5), (0, 5)]
#: The mean correction's fitted parameters.
MEAN_PARAMS = ("soft_slip_m_s", "side_slip_gain_m_s", "side_demand_deadband")
#: Candidate deadbands of the side term (|dD|, duty units).
DEADBANDS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4)
MEAN_ROADS = ("normal", "sand", "blocked", "grid", "ice")
BUDGET_ROADS = ("normal", "sand", "blocked", "grid")


def _cfg(overrides: Sequence[str] = ()) -> Any:
    from robotd import config

    return config.load(
        overrides=["filter.model=skid_steer", "filter.kind=kf", "filter.compare=[]", *overrides]
    )


def simulate(seeds: Sequence[int], roads: Sequence[str], duration_s: float = 10.0) -> list[Any]:
    """One `RunRecord` per (road, seed), with ``meta['road']`` set."""
    from robotd.virtual import run_virtual

    cfg = _cfg()
    runs = []
    for road in roads:
        for seed in seeds:
            r = run_virtual(cfg, road=road, seed=seed, duration_s=duration_s)
            r.meta = {**(r.meta or {}), "road": road, "seed": seed}
            runs.append(r)
    return runs


def mean_features(runs: Sequence[Any]) -> dict[str, Any]:
    """Per step: the wheels' (vx, wz) error without correction, and the (vx, wz) change one
    unit of ``soft_slip_m_s`` and of ``side_slip_gain_m_s`` (per deadband) would make."""
    from robotd.skidsteer import SkidSteerModel

    zero = [f"filter.skid_steer.{p}=0" for p in ("soft_slip_m_s", "side_slip_gain_m_s")]
    base = SkidSteerModel(_cfg(zero))
    A = np.linalg.pinv(base.H_wheels[:, [0, 2]])  # (vx, wz) from the wheel speeds
    # a small shared gain: the correction is linear in it below the rim-speed cap
    unit = 1e-3
    shared = SkidSteerModel(_cfg([*zero, f"filter.skid_steer.soft_slip_m_s={unit}"]))
    side = [*zero, "filter.skid_steer.side_slip_gain_m_s=1"]
    sides = [
        SkidSteerModel(_cfg([*side, f"filter.skid_steer.side_demand_deadband={d}"]))
        for d in DEADBANDS
    ]
    e, u_vx, u_wz, road = [], [], [], []
    for r in runs:
        assert r.truth is not None
        for m in (shared, *sides):
            m.reset()
        w = np.asarray(r.speeds, dtype=float)
        e.append(w @ A.T - r.truth[:, [0, 2]])
        uv, uw, us = [], [], []
        for k, duty in enumerate(applied_duty(r)):
            cs = shared.correction(duty, w[k]) / shared._r / unit
            uv.append(A[0] @ cs)
            us.append(A[1] @ cs)
            uw.append([A[1] @ (m.correction(duty, w[k]) / m._r) for m in sides])
        u_vx.append(uv)
        u_wz.append(np.column_stack([np.array(uw), us]))
        road += [r.meta["road"]] * r.steps
    return {
        "e": np.concatenate(e),
        "u_vx": np.concatenate(u_vx),
        "u_wz": np.concatenate(u_wz),
        "road": np.array(road),
    }


def _gain(u: np.ndarray, e: np.ndarray, w: np.ndarray) -> float:
    """The gain g >= 0 minimising sum w (e + g u)^2."""
    den = float(np.sum(w * u * u))
    return max(0.0, -float(np.sum(w * u * e)) / den) if den > 0 else 0.0


def mean_rmse(p: dict[str, float], mf: dict[str, Any]) -> dict[str, tuple[float, float]]:
    """Per road: (vx, wz) RMSE of the wheels' fit with the correction `p`."""
    j = DEADBANDS.index(p["side_demand_deadband"])
    ev = mf["e"][:, 0] + p["soft_slip_m_s"] * mf["u_vx"]
    # u_wz's last column: the shared term's effect on wz (0 unless the wheels drive
    # in different directions)
    ew = mf["e"][:, 1] + p["side_slip_gain_m_s"] * mf["u_wz"][:, j]
    ew = ew + p["soft_slip_m_s"] * mf["u_wz"][:, -1]
    out = {}
    for road in dict.fromkeys(mf["road"].tolist()):
        m = mf["road"] == road
        out[road] = (float(np.sqrt(np.mean(ev[m] ** 2))), float(np.sqrt(np.mean(ew[m] ** 2))))
    return out


def fit_mean(mf: dict[str, Any]) -> dict[str, float]:
    """The correction's gains (and the side deadband) from `mean_features`."""
    roads = mf["road"]
    wv, ww = np.zeros(len(roads)), np.zeros(len(roads))
    for road in dict.fromkeys(roads.tolist()):
        m = roads == road
        # each road's errors relative to its own: every road weighs the same
        wv[m] = 1.0 / (m.sum() * max(float(np.mean(mf["e"][m, 0] ** 2)), 1e-12))
        ww[m] = 1.0 / (m.sum() * max(float(np.mean(mf["e"][m, 1] ** 2)), 1e-12))
    soft = _gain(mf["u_vx"], mf["e"][:, 0], wv)
    e_wz = mf["e"][:, 1] + soft * mf["u_wz"][:, -1]
    none = {"soft_slip_m_s": soft, "side_slip_gain_m_s": 0.0, "side_demand_deadband": DEADBANDS[0]}
    base = mean_rmse(none, mf)

    def loss(p: dict[str, float]) -> float:
        rm = mean_rmse(p, mf)
        q = [rm[r][1] / max(base[r][1], 1e-12) for r in rm]
        return sum(x * x for x in q) + 100.0 * sum(max(0.0, x - 1.0) for x in q)

    best, best_loss = none, loss(none)
    for j, d in enumerate(DEADBANDS):
        p = {**none, "side_slip_gain_m_s": _gain(mf["u_wz"][:, j], e_wz, ww),
             "side_demand_deadband": d}  # fmt: skip
        if (lo := loss(p)) < best_loss:
            best, best_loss = p, lo
    return best


def collect(
    seeds_or_runs: Sequence[Any],
    roads: Sequence[str] = BUDGET_ROADS,
    duration_s: float = 10.0,
    mean: dict[str, float] | None = None,
) -> dict[str, Any]:
    """Per-step errors, filter covariances (no budget) and features of simulated runs.

    `seeds_or_runs`: seeds to simulate on `roads`, or `RunRecord`s from `simulate` (then
    only those on `roads` are used). `mean`: the mean correction (default: the config's).
    """
    from robotd import estimator
    from robotd.skidsteer import SkidSteerModel
    from robotd.slip import SlipReading

    runs = list(seeds_or_runs)
    if runs and not hasattr(runs[0], "speeds"):
        runs = simulate([int(s) for s in runs], roads, duration_s)
    runs = [r for r in runs if r.meta["road"] in roads]
    over = [f"filter.skid_steer.{p}=0" for p in PARAMS]
    over += [f"filter.skid_steer.{k}={v}" for k, v in (mean or {}).items()]
    cfg = _cfg(over)
    sk = SkidSteerModel(cfg)
    e, P, F, road_of = [], [], [], []
    for r in runs:
        assert r.truth is not None
        out, mags, flags = estimator.replay_with_slip(cfg, r.speeds, r.dt_s, r.duty)
        for k, duty in enumerate(applied_duty(r)):
            dem = sk.traction_demand(duty, r.speeds[k])
            sl = SlipReading(mags[k], mags[k], flags[k], np.zeros(sk.n, bool))
            F.append(sk.features(dem, sl))
        e.append(out["kf"].mean - r.truth)
        P.append(out["kf"].cov)
        road_of += [r.meta["road"]] * r.steps
    return {
        "e": np.concatenate(e),
        "P": np.concatenate(P),
        "F": np.array(F),
        "road": np.array(road_of),
        "wz_per_m_s": sk._wz_per_m_s,
    }


def nees2(p: np.ndarray, data: dict[str, Any]) -> np.ndarray:
    """(vx, wz) NEES of every step with budget parameters `p` (order of `PARAMS`)."""
    a0, a1, a2, a3, b0, b1, b2, b3, b4 = np.abs(p)
    D, dD, m = data["F"][:, 0], data["F"][:, 1], data["F"][:, 2]
    sx = a0 + a1 * D + a2 * D * D + a3 * m
    sw = b0 + (b1 * dD + b2 * dD * dD + b3 * m + b4 * D) * data["wz_per_m_s"]
    C = data["P"][:, [0, 2]][:, :, [0, 2]].copy()
    C[:, 0, 0] += sx**2
    C[:, 1, 1] += sw**2
    ee = data["e"][:, [0, 2]]
    return np.asarray(np.einsum("ij,ij->i", ee, np.linalg.solve(C, ee[..., None])[..., 0]))


def band(p: np.ndarray, data: dict[str, Any]) -> dict[str, tuple[float, float]]:
    """Per road: (inside, above) of the 95% band."""
    from robotd.study.stats import chi2_band

    lo, hi = chi2_band(2)
    n = nees2(p, data)
    out = {}
    for r in dict.fromkeys(data["road"].tolist()):
        v = n[data["road"] == r]
        out[r] = (float(np.mean((v >= lo) & (v <= hi))), float(np.mean(v > hi)))
    return out


def smooth_band(
    p: np.ndarray, data: dict[str, Any], width: float = 0.25
) -> dict[str, tuple[float, float]]:
    """`band` with each step's inside/above a logistic of log NEES (`width`) at each band
    edge instead of a count: the optimiser sees a slope where a count is flat."""
    from robotd.study.stats import chi2_band

    lo, hi = chi2_band(2)
    ln = np.log(np.maximum(nees2(p, data), 1e-300))
    over_lo = 1.0 / (1.0 + np.exp(-(ln - np.log(lo)) / width))
    under_hi = 1.0 / (1.0 + np.exp(-(np.log(hi) - ln) / width))
    out = {}
    for r in dict.fromkeys(data["road"].tolist()):
        m = data["road"] == r
        out[r] = (float(np.mean(over_lo[m] * under_hi[m])), float(np.mean(1.0 - under_hi[m])))
    return out


def fit(data: dict[str, Any], starts: int = 12, seed: int = 0) -> np.ndarray:
    """The parameters maximising steps inside the band, penalising steps above it (on
    `smooth_band`; Powell within `BOUNDS` from `starts` log-uniform starts)."""
    from scipy.optimize import minimize

    def loss(p: np.ndarray) -> float:
        return sum(
            max(0.0, 0.95 - ins) + 4.0 * max(0.0, above - 0.03)
            for ins, above in smooth_band(p, data).values()
        )

    rng = np.random.default_rng(seed)
    best: Any = None
    for _ in range(starts):
        # log-uniform starts (1e-5 to each bound): a start with every sigma far too large
        # puts every step below the band, where the loss is flat
        p0 = np.array([10 ** rng.uniform(-5, np.log10(hi)) for _, hi in BOUNDS])
        res = minimize(
            loss, p0, method="Powell", bounds=BOUNDS, options={"maxiter": 3000, "xtol": 1e-4}
        )
        if best is None or res.fun < best.fun:
            best = res
    return np.abs(best.x)
