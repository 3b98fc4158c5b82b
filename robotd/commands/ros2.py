"""``robotd ros2``: publish robots' topics to ROS 2 (rmw_zenoh) and take cmd_vel (docs/ros2.md)."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from robotd.commands.args import serve_bridge


def configure(parser: argparse.ArgumentParser, name: str) -> None:
    from robotd.bus import add_network_args

    add_network_args(parser)
    parser.add_argument(
        "--domain",
        type=int,
        default=None,
        metavar="N",
        help="ROS domain id (default: $ROS_DOMAIN_ID, else 0)",
    )
    parser.add_argument(
        "--distro",
        choices=("jazzy", "humble"),
        default=None,
        help="ROS 2 distribution of the other side: jazzy (and later) carries type hashes "
        "and TwistStamped cmd_vel; humble neither (default: humble if $ROS_DISTRO is "
        "humble, else jazzy)",
    )
    parser.add_argument(
        "--namespace",
        metavar="NS",
        help="ROS namespace (default: /<robot name>; needs exactly one --robot)",
    )
    parser.add_argument(
        "--duration", type=float, metavar="S", help="exit after S seconds (default: Ctrl-C)"
    )


def _domain(args: argparse.Namespace) -> int:
    from robotd.errors import InputError

    if args.domain is not None:
        return int(args.domain)
    env = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not env:
        return 0
    try:
        return int(env)
    except ValueError:
        raise InputError(f"ROS_DOMAIN_ID must be an integer, got {env!r}") from None


def _distro(args: argparse.Namespace) -> str:
    if args.distro is not None:
        return str(args.distro)
    return "humble" if os.environ.get("ROS_DISTRO", "").strip().lower() == "humble" else "jazzy"


def main(args: argparse.Namespace) -> int:
    from robotd.ros2.bridge import Ros2Bridge
    from robotd.ros2.rmw import gid

    gid("probe")  # a clear one-line error now if xxhash is missing
    logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="robotd ros2: %(message)s")
    domain, distro = _domain(args), _distro(args)
    return serve_bridge(
        args,
        lambda session: Ros2Bridge(
            session,
            domain=domain,
            distro=distro,
            robots=tuple(args.robot or ()),
            namespace=args.namespace,
        ).start(),
    )
