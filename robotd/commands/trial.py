"""``robotd trial``: the command line of `robotd.laptop.trial` (``robotd trial``: the paper's experiment from the laptop)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from robotd.bus import RobotBus
from robotd.errors import InputError
from robotd.laptop.trial import check_label, prompt_next, run_one, trial_path


def configure(parser: argparse.ArgumentParser, name: str) -> None:
    from robotd.bus import add_network_args

    add_network_args(parser, many_robots=False)
    parser.add_argument("--label", required=True, help="what the run is, e.g. the road: ice")
    parser.add_argument("--duration", type=float, default=10.0, metavar="S", help="default 10")
    parser.add_argument(
        "--setpoint", type=float, metavar="RAD_S", help="wheel speed (default: the robot's)"
    )
    parser.add_argument("--out", default="runs", metavar="DIR", help="where files go (runs/)")
    parser.add_argument("--repeat", type=int, default=1, metavar="N", help="run N trials")
    parser.add_argument(
        "--yes", "-y", action="store_true", help="do not prompt between repeated trials"
    )
    parser.add_argument(
        "--timeout", type=float, default=10.0, metavar="S", help="wait this long for the robot"
    )
    parser.add_argument(
        "--reset", action="store_true", help="clear the robot's latched faults (cmd/reset) first"
    )


def main(args: argparse.Namespace) -> int:
    from robotd.bus import open_from_args

    check_label(args.label)
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise InputError(f"--duration must be > 0, got {args.duration}")
    if args.setpoint is not None and not math.isfinite(args.setpoint):
        raise InputError(f"--setpoint must be finite, got {args.setpoint}")
    if args.repeat < 1:
        raise InputError(f"--repeat must be >= 1, got {args.repeat}")
    out_dir = Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out {out_dir}: not a directory")
    with open_from_args(args) as session:
        bus = RobotBus(session, (args.robot,) if args.robot else ()).start()
        try:
            robot, _ = bus.wait_online(args.robot, args.timeout)
            bad = 0
            for i in range(args.repeat):
                if i > 0 and not args.yes:
                    prompt_next(i + 1, args.repeat, robot)
                    for _ in bus.drain():
                        pass
                path = trial_path(out_dir, robot, args.label)
                result = run_one(
                    bus,
                    robot,
                    path,
                    label=args.label,
                    duration_s=args.duration,
                    setpoint_rad_s=args.setpoint,
                    log=sys.stderr,
                    reset=args.reset,
                )
                tag = f"trial {i + 1}/{args.repeat}: " if args.repeat > 1 else ""
                print(tag + result.summary(), flush=True)
                if result.end != "done":
                    bad += 1
                    if result.end == "interrupted":
                        return 130
            return 1 if bad else 0
        finally:
            bus.close()
