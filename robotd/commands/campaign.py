"""``robotd campaign``: the command line of `robotd.study.campaign` (``robotd campaign``: the paper's test runs in simulation, in parallel, then the analysis)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from robotd.commands.args import add_config_args
from robotd.study.campaign import DEFAULT_RUNNER, run_campaign


def configure(p: argparse.ArgumentParser, name: str) -> None:
    p.add_argument(
        "--roads",
        default="normal,ice,sand,blocked,grid",
        help="comma-separated roads (default: all five)",
    )
    p.add_argument(
        "--runs", type=int, default=200, help="runs per road (default 200, as the paper)"
    )
    p.add_argument("--duration", type=float, default=10.0, help="seconds per run (default 10)")
    p.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--resume", action="store_true", help="keep runs already in OUT, do the rest")
    add_config_args(
        p,
        set_help="dotted.key=value override (repeatable); the runs use filter.model=paper "
        "unless the file or a --set names a model",
    )
    p.add_argument("--no-analyze", action="store_true", help="only run and write the runs")
    p.add_argument("--no-figures", action="store_true", help="analysis without figures")
    p.add_argument("--runner", default=DEFAULT_RUNNER, help=argparse.SUPPRESS)  # module:function


def study_config(path: str | None, overrides: list[str]) -> Any:
    """The campaign's config: the paper's model (``filter.model: paper``), which repeats the
    paper's study bit for bit, unless the config file or a ``--set`` names a model. The
    analysis replays ``skid_steer`` from the recorded wheels either way (docs/study.md)."""
    from robotd import config as config_mod

    named = any(o.partition("=")[0].strip() == "filter.model" for o in overrides)
    named = named or config_mod.file_sets(path, "filter.model")
    return config_mod.load(path, overrides if named else ["filter.model=paper", *overrides])


def main(args: argparse.Namespace) -> int:
    from robotd.study.analyze import format_goals, format_slip, format_table

    cfg = study_config(args.config, args.set)
    roads = [r.strip() for r in str(args.roads).split(",") if r.strip()]
    try:
        rec = run_campaign(
            cfg,
            roads=roads,
            runs=args.runs,
            duration_s=args.duration,
            seed=args.seed,
            out=args.out,
            jobs=args.jobs,
            resume=args.resume,
            analyze=not args.no_analyze,
            figures=not args.no_figures,
            runner=args.runner,
            command="robotd " + " ".join(sys.argv[1:]),
        )
    except KeyboardInterrupt:
        print(
            f"\nstopped: finished runs are kept in {args.out}; rerun with --resume to do the rest",
            file=sys.stderr,
        )
        return 130
    print(
        f"{rec['completed']} runs in {args.out} ({rec['elapsed_s']:.1f} s on {rec['jobs']} processes"
        + (f", {len(rec['failed'])} failed" if rec["failed"] else "")
        + ")"
    )
    if "summary" in rec:
        print(format_table(rec["summary"]))
        if rec["summary"].get("goals"):
            print(
                "\nskid_steer against its goals (docs/findings.md section 3; period-average truth):"
            )
            print(format_goals(rec["summary"]))
        if format_slip(rec["summary"]):
            print("\nslip, wheel level: recall/false alarms (docs/findings.md sections 5, 5b):")
            print(format_slip(rec["summary"]))
        print(f"report: {Path(args.out) / 'report.html'}")
    return 1 if rec["failed"] else 0
