"""Arguments and config loading shared by the ``robotd`` subcommands."""

from __future__ import annotations

import argparse
import signal
import threading
from collections.abc import Callable
from typing import Any


def add_config_args(
    parser: argparse.ArgumentParser,
    *,
    config_file: bool = True,
    set_help: str = "dotted.key=value override, validated like the file (repeatable)",
) -> None:
    """The shared ``--config PATH`` and repeatable ``--set dotted.key=value`` options."""
    if config_file:
        parser.add_argument("--config", metavar="PATH", help="YAML config file (default: built-in)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)


def seed_list(text: str) -> list[int]:
    """The seeds of a ``--seeds`` argument: ``1000-1004,1010`` (ranges include both ends);
    argparse's one-line error for anything else, an empty or a backwards range."""
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part.strip()[1:]:
                a, b = (int(x) for x in part.strip().split("-", 1))
                if b < a:
                    raise argparse.ArgumentTypeError(f"seed range {part.strip()!r} runs backwards")
                out += list(range(a, b + 1))
            elif part.strip():
                out.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"seeds must look like 1000-1004,1010, got {text!r}"
        ) from None
    if not out:
        raise argparse.ArgumentTypeError("no seeds given")
    return out


def serve_bridge(args: argparse.Namespace, make: Callable[[Any], Any]) -> int:
    """The run of ``robotd ros2`` and ``robotd foxglove``: open the session of the network
    arguments, ``make(session)`` a started bridge (``.run(stop=, duration_s=)``, ``.close()``)
    and run it until SIGTERM, Ctrl-C or ``--duration`` seconds; the bridge is closed on
    every path. InputError for a ``--duration`` that is not > 0."""
    from robotd.bus import open_from_args
    from robotd.errors import InputError

    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration must be > 0, got {args.duration}")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_from_args(args) as session:
        bridge = make(session)
        try:
            return int(bridge.run(stop=stop, duration_s=args.duration))
        except KeyboardInterrupt:
            return 0
        finally:
            bridge.close()
