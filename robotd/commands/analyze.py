"""``robotd analyze``: the command line of `robotd.study.analyze` (``robotd analyze DIR|FILES``: one analysis for a simulated campaign or recorded trials)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from robotd.errors import InputError
from robotd.study.analyze import (
    default_out,
    format_goals,
    format_slip,
    format_table,
    run_analysis,
)


def configure(p: argparse.ArgumentParser, name: str) -> None:
    p.add_argument(
        "paths",
        nargs="+",
        metavar="DIR|FILE",
        help="a campaign directory, run files (.npz) or recorded trials (.mcap)",
    )
    p.add_argument(
        "--out",
        default=None,
        help="where summary.json, figures/ and report.html go "
        "(default: the directory given, or <first file's dir>/analysis)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-report", action="store_true", help="skip report.html")


def main(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else default_out(args.paths)
    campaign = None
    if len(args.paths) == 1 and (Path(args.paths[0]) / "campaign.json").is_file():
        try:
            campaign = json.loads((Path(args.paths[0]) / "campaign.json").read_text())
        except (OSError, ValueError) as e:
            raise InputError(f"{args.paths[0]}/campaign.json: unreadable ({e})") from None
    doc = run_analysis(
        args.paths, out, figures=not args.no_figures, report=not args.no_report, campaign=campaign
    )
    print(format_table(doc))
    if doc.get("goals"):
        print()
        print("skid_steer against its goals (docs/findings.md section 3; period-average truth):")
        print(format_goals(doc))
    if format_slip(doc):
        print("\nslip, wheel level: recall/false alarms (docs/findings.md sections 5, 5b):")
        print(format_slip(doc))
    print(f"wrote {out / 'summary.json'}" + ("" if args.no_report else f", {out / 'report.html'}"))
    return 0
