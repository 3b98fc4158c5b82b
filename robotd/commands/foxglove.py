"""``robotd foxglove``: robots' topics live in Foxglove over its WebSocket protocol (docs/foxglove.md)."""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

from robotd.commands.args import serve_bridge


def configure(parser: argparse.ArgumentParser, name: str) -> None:
    from robotd.bus import add_network_args

    add_network_args(parser)
    parser.add_argument(
        "--port", type=int, default=8765, metavar="PORT", help="WebSocket port (default 8765)"
    )
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        metavar="ADDR",
        help="address to serve on (default 127.0.0.1: this machine only; the server has no "
        "authentication, see docs/foxglove.md before using 0.0.0.0)",
    )
    parser.add_argument(
        "--duration", type=float, metavar="S", help="exit after S seconds (default: Ctrl-C)"
    )


def main(args: argparse.Namespace) -> int:
    from robotd.errors import InputError
    from robotd.foxglove import FoxgloveBridge, import_foxglove

    if not 0 <= args.port <= 65535:
        raise InputError(f"--port must be in 0-65535, got {args.port}")
    import_foxglove()  # a clear one-line error now if the extra is missing
    logging.basicConfig(
        stream=sys.stderr, level=logging.INFO, format="robotd foxglove: %(message)s"
    )

    def make(session: Any) -> FoxgloveBridge:
        bridge = FoxgloveBridge(
            session, host=args.host, port=args.port, robots=tuple(args.robot or ())
        ).start()
        logging.getLogger("robotd.foxglove").info(
            "serving on ws://%s:%d (open it in Foxglove: Open connection, Foxglove WebSocket)",
            args.host,
            bridge.port,
        )
        return bridge

    return serve_bridge(args, make)
