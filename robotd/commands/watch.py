"""``robotd watch``: the command line of `robotd.laptop.watch` (``robotd watch``: a live terminal view of the robots on the network)."""

from __future__ import annotations

import argparse
import sys

from robotd.errors import InputError
from robotd.laptop.watch import run


def configure(parser: argparse.ArgumentParser, name: str) -> None:
    from robotd.bus import add_network_args

    add_network_args(parser)
    parser.add_argument("--json", action="store_true", help="print the messages as JSON lines")
    parser.add_argument(
        "--count", type=int, metavar="N", help="exit after N estimate messages (any filter)"
    )
    parser.add_argument(
        "--duration", type=float, metavar="S", help="exit after S seconds (default: Ctrl-C)"
    )


def main(args: argparse.Namespace) -> int:
    from robotd.bus import RobotBus, open_from_args

    if args.count is not None and args.count < 1:
        raise InputError(f"--count must be >= 1, got {args.count}")
    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration must be > 0, got {args.duration}")
    robots = tuple(args.robot or ())
    with open_from_args(args) as session:
        bus = RobotBus(session, robots).start()
        try:
            return run(
                bus,
                out=sys.stdout,
                as_json=args.json,
                count=args.count,
                duration_s=args.duration,
                robots=robots,
            )
        except KeyboardInterrupt:
            return 0
        finally:
            bus.close()
