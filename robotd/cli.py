"""The ``robotd`` command line: one entry point, a subcommand per job.

Each subcommand lives in its own module exposing ``configure(parser)`` (arguments only,
no heavy imports) and ``main(args) -> int``. Errors reach the user as one line each:
``robotd: <what is wrong>``; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from robotd import __version__
from robotd.commands.args import add_config_args
from robotd.errors import ConfigError, RobotdError
from robotd.text import clean, clean_lines

__all__ = ["COMMANDS", "add_config_args", "build_parser", "main", "run"]

#: Longest wait on the way out for Zenoh's callback threads to end, s.
SETTLE_BUDGET_S = 1.0

#: (name, module, one-line help), in the order ``robotd --help`` lists them.
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("run", "robotd.commands.run", "run the daemon on the robot's GPIO (the systemd service)"),
    ("sim", "robotd.commands.run", "run the daemon on the simulated robot (laptop demo)"),
    (
        "check-config",
        "robotd.commands.check_config",
        "validate a config file; exit 2 listing every problem",
    ),
    ("stop-motors", "robotd.commands.stop_motors", "zero every motor pin (systemd ExecStopPost)"),
    (
        "overlays",
        "robotd.commands.overlays",
        "print the config.txt lines of the kernel's encoder overlays (count source evdev)",
    ),
    ("watch", "robotd.commands.watch", "live view of robots on the network"),
    ("trial", "robotd.commands.trial", "run the paper's 10 s trial on a robot and record it"),
    ("record", "robotd.commands.record", "record a robot's topics to an MCAP file"),
    ("replay", "robotd.commands.replay", "re-run KF and UKF offline on a recording"),
    ("plot", "robotd.commands.plot", "draw the paper's figures for a recording"),
    ("ros2", "robotd.commands.ros2", "publish robots to ROS 2 over rmw_zenoh; take cmd_vel"),
    ("foxglove", "robotd.commands.foxglove", "serve robots' topics live to Foxglove (WebSocket)"),
    ("campaign", "robotd.commands.campaign", "run many simulated trials over the five roads"),
    ("analyze", "robotd.commands.analyze", "ANOVA, RMSE, NEES and figures for runs"),
    ("calibrate-track", "robotd.commands.calibrate", "measure the effective track factor chi"),
    (
        "fit-budget",
        "robotd.commands.fit_budget",
        "fit the skid_steer error budget on simulated seeds",
    ),
)


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser; only the `selected` subcommand's module is imported (fast start-up)."""
    parser = argparse.ArgumentParser(
        prog="robotd",
        description="On-robot body-velocity estimation (KF/UKF) from four wheel encoders.",
    )
    parser.add_argument("--version", action="version", version=f"robotd {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module, help_ in COMMANDS:
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module, _command=name)
        if name == selected:
            mod = importlib.import_module(module)
            mod.configure(p, name)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    names = {c[0] for c in COMMANDS}
    selected = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(selected if selected in names else None)
    args = parser.parse_args(argv)
    if not getattr(args, "_module", None):
        parser.print_help()
        return 2
    debug = bool(args.debug)
    try:
        mod = importlib.import_module(args._module)
        return int(mod.main(args) or 0)
    except ConfigError as e:
        for line in e.problems:
            print(f"robotd: {clean(line, None)}", file=sys.stderr)
        return e.exit_code
    except RobotdError as e:
        if debug:
            raise
        # an error may quote a peer's or a file's string: no control character reaches the terminal
        print(f"robotd: {clean_lines(str(e))}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    except Exception as e:  # last line of defence: no traceback reaches a user
        if debug:
            raise
        print(
            f"robotd: internal error: {type(e).__name__}: {clean(str(e), 300)} "
            "(rerun with --debug for details)",
            file=sys.stderr,
        )
        return 1


def run() -> NoReturn:
    """The process's entry point (``robotd``, ``python -m robotd``): `main`, then exit.

    The callback threads Zenoh leaves behind get up to `SETTLE_BUDGET_S` to end (see
    `robotd.transport.settle_threads`). If one is still running (a session the daemon left
    open for a peer that stopped reading), the process exits without finalizing the
    interpreter, after flushing its output, with the same exit code.
    """
    from robotd.transport import settle_threads

    code = main()
    if settle_threads(SETTLE_BUDGET_S):
        raise SystemExit(code)
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed pipe: nothing reaches it
            stream.flush()
    os._exit(code)
