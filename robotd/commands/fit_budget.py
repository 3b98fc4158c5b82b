"""``robotd fit-budget``: fit the skid_steer mean correction and error budget on simulated
seeds (`robotd.study.budget_fit`)."""

from __future__ import annotations

import argparse
import math

from robotd.commands.args import seed_list
from robotd.errors import InputError
from robotd.study.budget_fit import (
    BUDGET_ROADS,
    MEAN_PARAMS,
    MEAN_ROADS,
    PARAMS,
    band,
    collect,
    fit,
    fit_mean,
    mean_features,
    mean_rmse,
    simulate,
)


def configure(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument(
        "--seeds", type=seed_list, default=seed_list("5000-5019"), help="seeds A-B to fit on"
    )
    parser.add_argument(
        "--roads", default=",".join(BUDGET_ROADS), help="roads the budget is fitted on"
    )
    parser.add_argument(
        "--mean-roads",
        default=",".join(MEAN_ROADS),
        help="roads the mean correction is fitted on (it must not hurt any of them)",
    )
    parser.add_argument(
        "--no-mean",
        action="store_true",
        help="keep the config's mean correction, fit only the budget",
    )
    parser.add_argument("--starts", type=int, default=12, help="optimiser starts")


def _short(v: float) -> float:
    return float(f"{v:.2g}") if v > 0 and math.isfinite(v) else 0.0


def main(args: argparse.Namespace) -> int:
    if args.starts < 1:
        raise InputError(f"--starts must be >= 1, got {args.starts}")
    roads = [r for r in args.roads.split(",") if r]
    mean_roads = [] if args.no_mean else [r for r in args.mean_roads.split(",") if r]
    runs = simulate(args.seeds, list(dict.fromkeys(roads + mean_roads)))
    mean = None
    if mean_roads:
        mf = mean_features([r for r in runs if r.meta["road"] in mean_roads])
        mean = {k: _short(v) for k, v in fit_mean(mf).items()}
        before = mean_rmse({**mean, "soft_slip_m_s": 0.0, "side_slip_gain_m_s": 0.0}, mf)
        for road, (vx, wz) in mean_rmse(mean, mf).items():
            b = before[road]
            print(
                f"{road:8s} wheels' RMSE vx {b[0]:.4f} -> {vx:.4f} m/s, wz {b[1]:.4f} -> {wz:.4f} rad/s"
            )
    data = collect(runs, roads, mean=mean)
    p = fit(data, args.starts)
    for road, (ins, above) in band(p, data).items():
        print(f"{road:8s} inside {ins:.3f} above {above:.3f}")
    for name in MEAN_PARAMS if mean else ():
        print(f"--set filter.skid_steer.{name}={mean[name]:g}")  # type: ignore[index]
    for name, v in zip(PARAMS, p, strict=True):
        print(f"--set filter.skid_steer.{name}={_short(v):g}")
    return 0
