"""``robotd analyze DIR|FILES``: one analysis for a simulated campaign or recorded trials.

Per road (``meta["road"]``, else ``meta["label"]``, else ``"recorded"``):

- one-way ANOVA of the four wheels' speeds (scipy ``f_oneway``), pooled over every step of
  every run, plus the per-run ANOVA (median F, fraction of runs with p < 0.05), and the
  per-wheel medians in rad/s;
- where ground truth exists (simulation): RMSE and bias of vx, vy, wz for "raw" (eq. 16,
  no filter), KF and UKF; NEES = (x_true - m)^T P^-1 (x_true - m) per step, as the fraction
  of steps inside the two-sided 95% chi-square band, for the full state (3 dof) and for the
  observable subspace (vx, wz; 2 dof; vy does not enter the wheel speeds, so its variance only
  grows with Q); dead-reckoning drift after the run (integrated estimate vs true pose);
- NIS statistics (dof = number of wheels) and log-likelihood trends for each filter.

Writes ``OUT/summary.json``, ``OUT/figures/*.png`` and ``OUT/report.html``.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robotd import odometry
from robotd.errors import InputError, RobotdError, file_problem
from robotd.runs import RunRecord, applied_duty, complete_steps, load_npz
from robotd.skidsteer import SkidSteerModel
from robotd.slip import SlipMonitor, traction_demand
from robotd.study.stats import (
    OBSERVABLE,
    SLIP_LABEL_M_S,
    RoadAnalysis,
    anova,
    band_stats,
    chi2_band,
    detection_scores,
    finite_or_none,
    integrate_pose,
    linear_trend,
    median_labels,
    model_labels,
    nees,
    per_run_rmse,
    reference_velocity,
    rmse,
    road_of,
    run_kinematics,
    scale_to_truth,
    scipy_stats,
    slip_labels,
)

#: Filter kinds the study compares against "raw" (eq. 16).
FILTER_KINDS = ("kf", "ukf")


# --------------------------------------------------------------------------------------
# Per-road analysis
# --------------------------------------------------------------------------------------


def fill_raw(run: RunRecord) -> RunRecord:
    """Steps without a recorded "raw" (eq. 16) estimate get it from the measured speeds."""
    raw = np.asarray(run.raw, dtype=float)
    bad = ~np.isfinite(raw).all(axis=1) if raw.shape == (run.steps, 3) else None
    if bad is None:
        raw, bad = np.full((run.steps, 3), np.nan), np.ones(run.steps, dtype=bool)
    if bad.any():
        raw = raw.copy()
        raw[bad] = run_kinematics(run).body_from_wheels(np.asarray(run.speeds, dtype=float)[bad])
        run.raw = raw
    return run


def _stack_equal(arrays: list[np.ndarray]) -> np.ndarray | None:
    """(runs, steps, ...) when every run has the same number of steps, else None."""
    if not arrays or len({a.shape for a in arrays}) != 1:
        return None
    return np.stack(arrays)


def _vec(a: np.ndarray) -> list[float | None]:
    return [finite_or_none(x) for x in np.asarray(a, dtype=float).ravel()]


#: Estimates compared with the truth: eq. 16, the paper's filters, the skid-steer model.
ALL_KINDS = ("raw", "kf", "ukf", "skid_steer")
#: Estimates that carry a covariance (NEES).
COV_KINDS = ("kf", "ukf", "skid_steer")


def _err(est: np.ndarray, truth: np.ndarray | None) -> np.ndarray:
    if truth is None:
        return np.full_like(np.asarray(est, dtype=float), np.nan)
    return np.asarray(est, dtype=float) - np.asarray(truth, dtype=float)


def _truth_stats(
    s: dict[str, Any], ra: RoadAnalysis, truth_runs: list[RunRecord], present: Sequence[str]
) -> None:
    """RMSE (period-average and end-of-period truth, pooled and per-run p50/p90), bias,
    NEES, slip detection and odometry drift of one road's simulated runs, into `s`."""
    truth = np.concatenate([np.asarray(r.truth, dtype=float) for r in truth_runs])
    kinds = ["raw", *[k for k in COV_KINDS if k in present]]

    def series(r: RunRecord, k: str) -> np.ndarray:
        return np.asarray(r.raw if k == "raw" else r.estimates[k].mean, dtype=float)

    ests = {k: np.concatenate([series(r, k) for r in truth_runs]) for k in kinds}
    s["truth"] = "period_average"
    s["rmse"] = {k: _vec(rmse(e, truth)) for k, e in ests.items()}
    s["rmse_per_run"] = {
        k: per_run_rmse([_err(series(r, k), r.truth) for r in truth_runs]) for k in kinds
    }
    if all(r.truth_end is not None for r in truth_runs):
        s["rmse_end_of_period"] = {
            k: _vec(np.sqrt(np.nanmean(np.concatenate(
                [_err(series(r, k), r.truth_end) for r in truth_runs]) ** 2, axis=0)))
            for k in kinds
        }  # fmt: skip
    s["bias"] = {k: _vec(np.nanmean(e - truth, axis=0)) for k, e in ests.items()}
    s["truth_mean"] = _vec(np.nanmean(truth, axis=0))
    # the factor that best maps each estimate onto the truth (least squares through 0):
    # 1 = right scale; for wz this is the "effective track" correction of skid-steer
    s["scale_to_truth"] = {k: _vec(scale_to_truth(e, truth)) for k, e in ests.items()}
    nees_full: dict[str, Any] = {}
    nees_obs: dict[str, Any] = {}
    t_all = np.concatenate([np.asarray(r.t_s, dtype=float) - r.t_s[0] for r in truth_runs])
    early = t_all < 1.0
    for k in kinds[1:]:
        full = np.concatenate(
            [nees(r.estimates[k].mean, r.estimates[k].cov, r.truth) for r in truth_runs]  # type: ignore[arg-type]
        )
        per_run_obs = [
            nees(r.estimates[k].mean, r.estimates[k].cov, r.truth, OBSERVABLE)  # type: ignore[arg-type]
            for r in truth_runs
        ]
        obs = np.concatenate(per_run_obs)
        nees_full[k] = band_stats(full, 3)
        nees_obs[k] = band_stats(obs, len(OBSERVABLE))
        stacked = _stack_equal(per_run_obs)
        if stacked is not None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ra.nees_mean[k] = np.nanmean(stacked, axis=0)
        # where in time the filter is overconfident: first second vs the rest
        hi = nees_obs[k]["band"][1]
        nees_obs[k]["above_first_1s"] = float(np.mean(obs[early] > hi)) if early.any() else None
        nees_obs[k]["above_after_1s"] = float(np.mean(obs[~early] > hi)) if (~early).any() else None
    s["nees_in_95"] = {k: nees_full[k]["inside"] for k in nees_full}
    s["nees_in_95_obs"] = {k: nees_obs[k]["inside"] for k in nees_obs}
    s["nees"] = {k: {"full_3dof": nees_full[k], "obs_2dof": nees_obs[k]} for k in nees_full}
    if "kf" in present and "ukf" in present:
        d = np.abs(ests["ukf"] - ests["kf"])
        s["ukf_vs_kf"] = {
            "max_abs_mean_diff": _vec(np.nanmax(d, axis=0)),
            "rmse_diff": _vec(rmse(ests["ukf"], truth) - rmse(ests["kf"], truth)),
        }
    if "skid_steer" in present:
        vy_sd = np.sqrt(
            np.concatenate([r.estimates["skid_steer"].cov[:, 1, 1] for r in truth_runs])
        )
        s["skid_steer_vy_sd_m_s"] = {
            "median": finite_or_none(np.median(vy_sd)),
            "max": finite_or_none(np.max(vy_sd)),
        }
    _slip_stats(s, truth_runs)
    _drift_stats(s, truth_runs, kinds)


def _slip_stats(s: dict[str, Any], runs: list[RunRecord]) -> None:
    """Slip monitor flags against the simulator's labels (side and wheel level)."""
    use = [r for r in runs if "wheel_slip_true" in r.sim_truth and r.slip_flags is not None]
    if not use:
        return
    side_l, wheel_l, side_f, wheel_f, med_l, mod_l, plain_f = [], [], [], [], [], [], []
    for r in use:
        mon = _monitor(r)
        sl, wl = slip_labels(r.sim_truth["wheel_slip_true"], mon.side_wheels)
        side_l.append(sl)
        wheel_l.append(wl)
        med_l.append(median_labels(r.sim_truth["wheel_slip_true"]))
        kin = run_kinematics(r)
        y = np.array([w.l_m * np.sin(w.alpha_rad) for w in kin.wheels])
        mod_l.append(model_labels(r.sim_truth["wheel_slip_true"], r.truth, y, _chi(r))[0])  # type: ignore[arg-type]
        side_f.append(np.asarray(r.slip_flags, dtype=bool))
        gy = r.gyro if r.gyro is not None else np.full(r.steps, np.nan)
        dem = _demands(r)
        wheel_f.append(
            np.array(
                [
                    mon.update(z, float(d), float(g), demand=q).wheel_flags
                    for z, d, g, q in zip(r.speeds, r.dt_s, gy, dem, strict=True)
                ]
            )
        )
        plain_f.append(
            np.array(
                [
                    mon.update(z, float(d), float(g)).wheel_flags
                    for z, d, g in zip(r.speeds, r.dt_s, gy, strict=True)
                ]
            )
        )
    sl_, wl_ = np.concatenate(side_l), np.concatenate(wheel_l)
    sf, wf = np.concatenate(side_f), np.concatenate(wheel_f)
    ml_ = np.concatenate(mod_l)
    s["slip"] = {
        "label_m_s": SLIP_LABEL_M_S,
        "side": detection_scores(sf, sl_),
        # wheel flags against the slip the skid-steer model does not expect at the true
        # motion (stats.model_labels; any number of wheels): the goals' wheel label
        "wheel": detection_scores(wf, ml_),
        # the first pass's label: off its side partner and the one farther from the
        # median (at most one wheel a side), kept beside
        "wheel_vs_partner": detection_scores(wf, wl_),
        # the monitor without the traction demand (section 5b of docs/findings.md),
        # against both labels: what the demand adds
        "wheel_without_demand": detection_scores(np.concatenate(plain_f), ml_),
        "wheel_without_demand_vs_partner": detection_scores(np.concatenate(plain_f), wl_),
        # the same wheel flags against "off the robot's median slip" (what a gyro-based
        # detector claims; the label above names at most one wheel a side)
        "wheel_vs_median": detection_scores(wf, np.concatenate(med_l)),
        "gyro": all(r.gyro is not None for r in use),
        "flagged_side_steps": float(sf.any(axis=1).mean()),
    }


def _demands(run: RunRecord) -> list[np.ndarray | None]:
    """Per step the traction demand of the period (`robotd.slip.traction_demand`): the
    duty applied over it (`runs.applied_duty`) against this sample's speeds; None for the
    first step and wherever the duty is missing."""
    ff = _run_config(run).control.feedforward
    return [
        None if d is None else traction_demand(d, np.asarray(z, dtype=float), ff)
        for d, z in zip(applied_duty(run), run.speeds, strict=True)
    ]


def _drift_stats(s: dict[str, Any], runs: list[RunRecord], kinds: Sequence[str]) -> None:
    """Odometry (robotd.odometry) from each estimate vs the true pose after the run."""
    pose_runs = [r for r in runs if r.pose is not None]
    if not pose_runs:
        return
    drift: dict[str, list[float]] = {k: [] for k in ["truth", *kinds]}
    heading: dict[str, list[float]] = {k: [] for k in ["truth", *kinds]}
    inside: list[float] = []
    dist: list[float] = []
    for r in pose_runs:
        pose = np.asarray(r.pose, dtype=float)
        dist.append(float(np.sum(np.hypot(*np.diff(pose[:, :2], axis=0).T))))
        srcs = {"truth": r.truth, "raw": r.raw, **{k: r.estimates[k].mean for k in kinds[1:]}}
        for k, v in srcs.items():
            est_pose = integrate_pose(v, r.dt_s, pose[0])  # type: ignore[arg-type]
            drift[k].append(float(np.hypot(*(est_pose[-1, :2] - pose[-1, :2]))))
            heading[k].append(abs(float(est_pose[-1, 2] - pose[-1, 2])))
        if "skid_steer" in kinds:
            e = r.estimates["skid_steer"]
            odo, cov = odometry.integrate(e.mean, e.cov, r.dt_s)
            d = (pose[-1, :2] - pose[0, :2]) - _rot(pose[0, 2]) @ odo[-1, :2]
            C = _rot(pose[0, 2]) @ cov[-1, :2, :2] @ _rot(pose[0, 2]).T
            if np.linalg.det(C) > 0:
                inside.append(float(d @ np.linalg.solve(C, d)))
    s["drift_m"] = {k: finite_or_none(np.median(v)) for k, v in drift.items()}
    s["drift_p90_m"] = {k: finite_or_none(np.percentile(v, 90)) for k, v in drift.items()}
    s["heading_error_rad"] = {k: finite_or_none(np.median(v)) for k, v in heading.items()}
    s["distance_m"] = finite_or_none(np.median(dist))
    if inside:
        lo, hi = chi2_band(2)
        v = np.asarray(inside)
        s["odom_pose_nees_2dof"] = {
            "inside": float(np.mean((v >= lo) & (v <= hi))),
            "above": float(np.mean(v > hi)),
            "median": float(np.median(v)),
        }


def _rot(theta: float) -> np.ndarray:
    c, sn = np.cos(theta), np.sin(theta)
    return np.array([[c, -sn], [sn, c]])


def analyze_road(
    road: str, runs: list[RunRecord], kinds: Sequence[str] = COV_KINDS
) -> RoadAnalysis:
    """Every statistic of one road's runs (see the module docstring)."""
    ra = RoadAnalysis(road=road, runs=runs)
    wheels = runs[0].wheels
    n = len(wheels)
    speeds = np.concatenate([np.asarray(r.speeds, dtype=float) for r in runs])
    F, p = anova([speeds[:, j] for j in range(n)])
    per_run = [anova([np.asarray(r.speeds)[:, j] for j in range(n)]) for r in runs]
    Fs = np.array([f for f, _ in per_run if f is not None])
    ps = np.array([q for _, q in per_run if q is not None])
    s: dict[str, Any] = {
        "runs": len(runs),
        "steps": int(speeds.shape[0]),
        "wheels": wheels,
        "anova": {
            "F": F,
            "p": p,
            "per_run": {
                "F_median": finite_or_none(np.median(Fs)) if Fs.size else None,
                "p_lt_0.05": float(np.mean(ps < 0.05)) if ps.size else None,
            },
        },
        "medians": {w: finite_or_none(np.nanmedian(speeds[:, j])) for j, w in enumerate(wheels)},
        "means": {w: finite_or_none(np.nanmean(speeds[:, j])) for j, w in enumerate(wheels)},
    }
    faults: dict[str, int] = {}
    for r in runs:
        for f in (r.meta or {}).get("core_faults") or []:
            kind = str(f).split(":", 1)[0]
            faults[kind] = faults.get(kind, 0) + 1
    s["faulted_runs"] = sum(1 for r in runs if (r.meta or {}).get("core_faults"))
    s["faults"] = faults
    present = [k for k in kinds if all(k in r.estimates for r in runs)]
    s["kinds"] = present

    truth_runs = [r for r in runs if r.truth is not None]
    s["with_truth"] = len(truth_runs)
    if truth_runs:
        _truth_stats(s, ra, truth_runs, present)
    else:
        s["rmse"] = None
        s["nees_in_95"] = None

    s["reference"] = _vec(np.nanmean(np.concatenate([reference_velocity(r) for r in runs]), axis=0))
    s["nis"] = {}
    s["loglik"] = {}
    ra.t_s = np.asarray(runs[0].t_s, dtype=float) - float(runs[0].t_s[0])
    for k in present:
        nis = np.concatenate([np.asarray(r.estimates[k].nis, dtype=float) for r in runs])
        s["nis"][k] = band_stats(nis, n)
        lls = [np.asarray(r.estimates[k].loglik, dtype=float) for r in runs]
        flat = np.concatenate(lls)
        t_all = np.concatenate([np.asarray(r.t_s, dtype=float) - r.t_s[0] for r in runs])
        last = t_all >= (np.nanmax(t_all) - 1.0)
        s["loglik"][k] = {
            "mean": finite_or_none(np.nanmean(flat)) if np.isfinite(flat).any() else None,
            "mean_first_1s": finite_or_none(np.nanmean(flat[t_all < 1.0]))
            if (t_all < 1.0).any()
            else None,
            "mean_last_1s": finite_or_none(np.nanmean(flat[last])) if last.any() else None,
            "slope_per_s": linear_trend(t_all, flat),
            "std_over_steps": finite_or_none(np.nanstd(flat)),
        }
        stacked = _stack_equal(lls)
        if stacked is not None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ra.loglik_mean[k] = np.nanmean(stacked, axis=0)
                ra.loglik_q[k] = (
                    np.nanpercentile(stacked, 10, axis=0),
                    np.nanpercentile(stacked, 90, axis=0),
                )
    ra.summary = s
    return ra


def group_by_road(
    runs: Iterable[RunRecord], order: Sequence[str] = ()
) -> dict[str, list[RunRecord]]:
    """Runs per road, roads in `order` first (e.g. the campaign's), then alphabetically."""
    groups: dict[str, list[RunRecord]] = {}
    for r in runs:
        groups.setdefault(road_of(r), []).append(r)
    names = [x for x in order if x in groups] + sorted(x for x in groups if x not in order)
    return {k: groups[k] for k in names}


def analyze_runs(
    runs: Sequence[RunRecord], order: Sequence[str] = (), *, progress: bool = False
) -> dict[str, RoadAnalysis]:
    """`analyze_road` for every road among `runs`; with `progress`, a line on stderr as
    each road starts (a road of 200 runs takes tens of seconds: the skid_steer replay)."""
    if not runs:
        raise InputError("no runs to analyze")
    out: dict[str, RoadAnalysis] = {}
    groups = group_by_road(runs, order)
    for i, (road, rs) in enumerate(groups.items()):
        if progress:
            print(
                f"analysing {road} ({len(rs)} runs, road {i + 1}/{len(groups)})",
                file=sys.stderr,
                flush=True,
            )
        out[road] = analyze_road(road, rs)
    return out


# --------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------


def load_recording(path: Path) -> RunRecord:
    """A recorded trial (MCAP, from the laptop tools) as a RunRecord (no truth)."""
    try:
        from robotd.laptop import mcapio
    except ImportError:
        raise InputError(f"{path}: reading MCAP recordings needs robotd.laptop.mcapio") from None
    rec = mcapio.read_recording(path)
    whole: RunRecord = mcapio.to_run_record(rec)
    run = complete_steps(whole)  # a truncated tail can keep wheels without estimates
    warning = mcapio.truncation_warning(whole, kept=run.steps)
    if warning:
        print(f"robotd: {warning}", file=sys.stderr)
    if run.steps == 0:
        raise InputError(f"{path}: no wheels sample with its estimates survived the truncation")
    run.meta.setdefault("source", str(path))
    return run


def _run_config(run: RunRecord) -> Any:
    """The run's Config (the defaults where its recorded config is unusable)."""
    from robotd import config as config_mod

    try:
        return config_mod.from_dict(run.config or {}, source="run config")
    except RobotdError:
        return config_mod.from_dict({}, source="<defaults>")


def _chi(run: RunRecord) -> float:
    """The skid_steer model's chi for the run's config."""
    from robotd import config as config_mod
    from robotd.kinematics import track_factor

    return float(track_factor(config_mod.replace(_run_config(run), ["filter.model=skid_steer"])))


def _monitor(run: RunRecord) -> SlipMonitor:
    """The skid_steer model's slip monitor with the run's settings (the daemon's)."""
    from robotd import config as config_mod

    cfg = config_mod.replace(_run_config(run), ["filter.model=skid_steer"])
    return SkidSteerModel(cfg, run_kinematics(run)).monitor


def fill_estimates(run: RunRecord, kinds: Sequence[str] = COV_KINDS) -> RunRecord:
    """Re-run the filters offline (estimator.replay) for kinds a run does not carry.

    ``kf``/``ukf`` are the paper's model, ``skid_steer`` the skid-steer model's KF. A run
    recorded with ``filter.model: skid_steer`` carries that model under its kinds' names;
    they move to ``skid_steer`` and the paper's are replayed. Slip flags missing from a
    run are computed from its wheel speeds.
    """
    if run.steps == 0:
        return run
    from robotd import config as config_mod
    from robotd import estimator

    cfg = _run_config(run)
    if (run.meta or {}).get("model") == "skid_steer" and "skid_steer" not in run.estimates:
        first = next((k for k in ("kf", "ukf") if k in run.estimates), None)
        if first is not None:
            run.estimates["skid_steer"] = run.estimates[first]
        run.estimates.pop("kf", None)
        run.estimates.pop("ukf", None)
    speeds = np.asarray(run.speeds, dtype=float)
    dts = np.asarray(run.dt_s, dtype=float)
    duty = np.asarray(run.duty, dtype=float)
    missing = [k for k in kinds if k in ("kf", "ukf") and k not in run.estimates]
    if missing:
        paper = config_mod.replace(
            cfg, ["filter.model=paper", "filter.kind=ukf", "filter.compare=[kf]"]
        )
        out = estimator.replay(paper, speeds, dts)
        for k in missing:
            run.estimates[k] = out[k]
    if "skid_steer" in kinds and "skid_steer" not in run.estimates:
        gyro = run.gyro
        skid = config_mod.replace(
            cfg,
            [
                "filter.model=skid_steer", "filter.kind=kf", "filter.compare=[]",
                f"gyro.enabled={'true' if gyro is not None else 'false'}",
            ],
        )  # fmt: skip
        out, mags, flags = estimator.replay_with_slip(skid, speeds, dts, duty, gyro)
        run.estimates["skid_steer"] = out["kf"]
        if run.slip_flags is None:
            run.slip, run.slip_flags = mags, flags
    return run


def find_inputs(paths: Sequence[str | Path]) -> list[Path]:
    """Run files (.npz) and recordings (.mcap) named by `paths` (files or directories)."""
    found: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            root = p / "runs" if (p / "runs").is_dir() else p
            files = sorted(
                f for f in root.rglob("*") if f.suffix in (".npz", ".mcap") and f.is_file()
            )
            if not files:
                raise InputError(f"{p}: no run files (.npz) or recordings (.mcap) in it")
            found += files
        elif p.is_file():
            if p.suffix not in (".npz", ".mcap"):
                raise InputError(f"{p}: expected a run file (.npz) or a recording (.mcap)")
            found.append(p)
        else:  # missing, or a device, FIFO or socket (a link to /dev/zero is not "missing")
            what = file_problem(p, expected="a run file (.npz) or a recording (.mcap)")
            raise InputError(
                f"{p}: {what if what != 'no such file' else 'no such file or directory'}"
            )
    return found


def load_inputs(files: Sequence[Path], progress: bool = True) -> list[RunRecord]:
    """Load every file; recordings without filter outputs get them by offline replay."""
    runs: list[RunRecord] = []
    for i, f in enumerate(files):
        run = load_npz(f) if f.suffix == ".npz" else load_recording(f)
        runs.append(fill_estimates(fill_raw(run)))
        if progress and sys.stderr.isatty() and (i % 25 == 0 or i + 1 == len(files)):
            print(f"\rloading runs {i + 1}/{len(files)}", end="", file=sys.stderr, flush=True)
    if progress and files:
        print("" if sys.stderr.isatty() else f"loaded {len(files)} runs", file=sys.stderr)
    return runs


# --------------------------------------------------------------------------------------
# The whole analysis
# --------------------------------------------------------------------------------------


#: Issue 15's goals for ``skid_steer`` against period-average truth: per road, (name,
#: path into the road summary, "<=" or ">=", target). "gyro" marks goals set for a robot
#: with a yaw-rate sensor. Wheel goals score against `stats.model_labels` (``slip.wheel``;
#: the first pass's partner label is ``slip.wheel_vs_partner``).
GOALS: dict[str, list[tuple[str, tuple[Any, ...], str, float]]] = {
    "normal": [
        ("vx RMSE (m/s)", ("rmse", "skid_steer", 0), "<=", 0.002),
        ("wz RMSE (rad/s)", ("rmse", "skid_steer", 2), "<=", 0.002),
        ("NEES inside", ("nees", "skid_steer", "obs_2dof", "inside"), ">=", 0.85),
        ("NEES above", ("nees", "skid_steer", "obs_2dof", "above"), "<=", 0.05),
        ("side false alarms", ("slip", "side", "false_alarms"), "<=", 0.001),
    ],
    "sand": [
        ("vx RMSE (m/s)", ("rmse", "skid_steer", 0), "<=", 0.08),
        ("wz RMSE (rad/s)", ("rmse", "skid_steer", 2), "<=", 0.085),
        ("NEES inside", ("nees", "skid_steer", "obs_2dof", "inside"), ">=", 0.85),
        ("NEES above", ("nees", "skid_steer", "obs_2dof", "above"), "<=", 0.05),
        ("side recall", ("slip", "side", "recall"), ">=", 0.85),
    ],
    "blocked": [
        ("vx RMSE (m/s)", ("rmse", "skid_steer", 0), "<=", 0.08),
        ("wz RMSE (rad/s)", ("rmse", "skid_steer", 2), "<=", 0.11),
        ("NEES inside", ("nees", "skid_steer", "obs_2dof", "inside"), ">=", 0.80),
        ("NEES above", ("nees", "skid_steer", "obs_2dof", "above"), "<=", 0.05),
        ("side recall", ("slip", "side", "recall"), ">=", 0.95),
    ],
    "grid": [
        ("vx RMSE (m/s)", ("rmse", "skid_steer", 0), "<=", 0.025),
        ("wz RMSE (rad/s)", ("rmse", "skid_steer", 2), "<=", 0.085),
        ("NEES inside", ("nees", "skid_steer", "obs_2dof", "inside"), ">=", 0.75),
        ("NEES above", ("nees", "skid_steer", "obs_2dof", "above"), "<=", 0.15),
        ("wheel recall", ("slip", "wheel", "recall"), ">=", 0.6),
        ("wheel false alarms", ("slip", "wheel", "false_alarms"), "<=", 0.04),
    ],
    "ice": [
        ("vx RMSE (m/s)", ("rmse", "skid_steer", 0), "<=", 0.018),
        ("wz RMSE (rad/s), gyro", ("rmse", "skid_steer", 2), "<=", 0.03),
        ("NEES inside", ("nees", "skid_steer", "obs_2dof", "inside"), ">=", 0.80),
        ("NEES above", ("nees", "skid_steer", "obs_2dof", "above"), "<=", 0.10),
        ("wheel recall, gyro", ("slip", "wheel", "recall"), ">=", 0.8),
    ],
}


def _lookup(doc: Any, path: tuple[Any, ...]) -> float | None:
    for part in path:
        if doc is None:
            return None
        try:
            doc = doc[part]
        except (KeyError, IndexError, TypeError):
            return None
    return None if doc is None else float(doc)


def goals_of(roads: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """Each road's goals (`GOALS`) with the measured value, met or not, and by how much."""
    out: dict[str, list[dict[str, Any]]] = {}
    for road, goals in GOALS.items():
        summ = roads.get(road)
        if summ is None or not summ.get("rmse"):
            continue
        rows = []
        for name, path, op, target in goals:
            v = _lookup(summ, path)
            met = None if v is None else (v <= target if op == "<=" else v >= target)
            miss = None if v is None or met else abs(v - target)
            rows.append(
                {"goal": name, "op": op, "target": target, "value": v, "met": met, "miss": miss}
            )
        out[road] = rows
    return out


def format_goals(doc: dict[str, Any]) -> str:
    """The goals table (plain text)."""
    lines = [f"{'road':<8} {'goal':<24} {'target':>10} {'measured':>10}  met"]
    for road, rows in (doc.get("goals") or {}).items():
        for g in rows:
            v = "-" if g["value"] is None else f"{g['value']:.4g}"
            met = "-" if g["met"] is None else ("yes" if g["met"] else f"NO (by {g['miss']:.3g})")
            lines.append(f"{road:<8} {g['goal']:<24} {g['op']}{g['target']:>8.4g} {v:>10}  {met}")
    return "\n".join(lines)


def format_slip(doc: dict[str, Any]) -> str:
    """Wheel-level slip scores per road (plain text): recall / false alarms against the
    model label (`stats.model_labels`, the goals') and the partner label, with the
    traction demand and without it (docs/findings.md sections 5 and 5b). Empty when no
    road has them."""

    def rf(d: dict[str, Any] | None) -> str:
        if not d:
            return "-"
        return f"{_fmt(d.get('recall'), '.3f')}/{_fmt(d.get('false_alarms'), '.4f')}"

    rows = [(road, s["slip"]) for road, s in (doc.get("roads") or {}).items() if s.get("slip")]
    if not rows:
        return ""
    lines = [
        f"{'road':<8} {'gyro':<5} {'wheel model label':<19} {'partner label':<19} "
        f"{'no demand: model':<19} {'no demand: partner':<19}"
    ]
    for road, sl in rows:
        lines.append(
            f"{road:<8} {'yes' if sl.get('gyro') else 'no':<5} {rf(sl.get('wheel')):<19} "
            f"{rf(sl.get('wheel_vs_partner')):<19} {rf(sl.get('wheel_without_demand')):<19} "
            f"{rf(sl.get('wheel_without_demand_vs_partner')):<19}"
        )
    return "\n".join(lines)


def summary_of(
    roads: dict[str, RoadAnalysis], elapsed_s: float, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The summary.json document."""
    doc: dict[str, Any] = {
        "roads": {k: v.summary for k, v in roads.items()},
        "elapsed_s": elapsed_s,
    }
    doc["goals"] = goals_of(doc["roads"])
    doc.update(extra or {})
    return doc


def run_analysis(
    paths: Sequence[str | Path],
    out_dir: str | Path,
    *,
    figures: bool = True,
    report: bool = True,
    order: Sequence[str] = (),
    campaign: dict[str, Any] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Load, analyze, write summary.json (+ figures/ and report.html); returns the summary."""
    t0 = time.perf_counter()
    scipy_stats()  # fail early with a clear message
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = find_inputs(paths)
    runs = load_inputs(files, progress=progress)
    if campaign and not order:
        order = campaign.get("args", {}).get("roads", ())
    roads = analyze_runs(runs, order, progress=progress)
    figs: dict[str, list[tuple[str, str]]] = {}
    if figures:
        from robotd.study import figures as figures_mod

        figs = figures_mod.draw_all(roads, out / "figures", progress=progress)
    analysis_s = time.perf_counter() - t0
    extra: dict[str, Any] = {"analysis_elapsed_s": analysis_s, "inputs": len(files)}
    elapsed = analysis_s
    if campaign:
        extra["campaign_elapsed_s"] = campaign.get("elapsed_s")
        elapsed += float(campaign.get("elapsed_s") or 0.0)
    doc = summary_of(roads, elapsed, extra)
    (out / "summary.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    if report:
        from robotd.study import report as report_mod

        report_mod.write_report(out / "report.html", doc, figs, campaign=campaign)
    return doc


# --------------------------------------------------------------------------------------
# Command
# --------------------------------------------------------------------------------------


def default_out(paths: Sequence[str]) -> Path:
    """The directory given, or ``analysis/`` next to the first file."""
    first = Path(paths[0])
    if len(paths) == 1 and first.is_dir():
        return first
    return first.parent / "analysis"


def _fmt(x: Any, spec: str = ".3f") -> str:
    return "-" if x is None else format(x, spec)


def format_table(doc: dict[str, Any]) -> str:
    """A plain-text table of the headline numbers per road (stdout).

    RMSE against period-average truth for raw (eq. 16) / KF / UKF (the paper's model) /
    skid_steer; p90 is over runs (each run's RMSE) for skid_steer; NEES is the share of
    (vx, wz) steps inside the 95% band.
    """
    ks = ("raw", "kf", "ukf", "skid_steer")
    lines = [
        f"{'road':<8} {'runs':>5} {'F':>8} {'p':>8}  "
        f"{'vx RMSE raw/kf/ukf/skid (m/s)':<30} {'wz RMSE raw/kf/ukf/skid':<28} "
        f"{'skid p90 vx/wz':<14} {'NEES in kf/ukf/skid':<19} {'slip side recall/FA':<19}"
    ]
    for road, s in doc["roads"].items():
        a = s["anova"]
        rm = s.get("rmse") or {}
        vx = "/".join(_fmt((rm.get(k) or [None])[0]) for k in ks) if rm else "-"
        wz = "/".join(_fmt((rm.get(k) or [None] * 3)[2]) for k in ks) if rm else "-"
        p90 = ((s.get("rmse_per_run") or {}).get("skid_steer") or {}).get("p90")
        p90s = f"{_fmt(p90[0])}/{_fmt(p90[2])}" if p90 else "-"
        ne = s.get("nees_in_95_obs") or {}
        nes = "/".join(_fmt(ne.get(k), ".2f") for k in ks[1:]) if ne else "-"
        side = (s.get("slip") or {}).get("side") or {}
        sl = (
            f"{_fmt(side.get('recall'), '.2f')}/{_fmt(side.get('false_alarms'), '.4f')}"
            if side
            else "-"
        )
        lines.append(
            f"{road:<8} {s['runs']:>5} {_fmt(a['F'], '.3g'):>8} {_fmt(a['p'], '.2g'):>8}  "
            f"{vx:<30} {wz:<28} {p90s:<14} {nes:<19} {sl:<19}"
        )
    return "\n".join(lines)
