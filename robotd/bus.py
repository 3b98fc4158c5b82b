"""The subscriber's side of the wire contract: one Zenoh session, robots' topics and liveliness.

Used by the laptop tools (watch, record, trial) and by the bridges that may run inside the
daemon (ROS 2, Foxglove), so it sits beside them rather than in ``robotd.laptop``.

`RobotBus` subscribes to ``robotd/<robot>/**`` (every robot, or the chosen ones) and to the
liveliness tokens ``robotd/<robot>/alive`` (with history, so robots already up are seen,
and later ones come and go). Zenoh callbacks only put an `Event` on a queue (they never
block); the tool's own thread takes them with `next_event(timeout_s)`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from robotd import messages
from robotd.errors import InputError, RobotdError

ONLINE = "online"
OFFLINE = "offline"
SAMPLE = "sample"


@dataclass(frozen=True)
class Event:
    """A sample on a robot's key, or a robot coming online / going offline (liveliness)."""

    kind: str  # SAMPLE, ONLINE or OFFLINE
    key: str
    robot: str
    leaf: tuple[str, ...]  # key chunks after robotd/<robot>/
    payload: bytes
    recv_ns: int  # laptop wall clock at receipt, ns since the Unix epoch
    zenoh_ns: int | None  # the sample's Zenoh timestamp, when it has one


def add_network_args(parser: argparse.ArgumentParser, *, many_robots: bool = True) -> None:
    """``--robot`` plus the shared ``--connect/--listen`` and ``--zenoh-config`` options."""
    from robotd.transport import add_endpoint_args

    if many_robots:
        parser.add_argument(
            "--robot",
            "-r",
            metavar="NAME",
            action="append",
            default=[],
            help="only this robot (repeatable; default: every robot found)",
        )
    else:
        parser.add_argument(
            "--robot", "-r", metavar="NAME", help="the robot (default: the only one found)"
        )
    parser.add_argument(
        "--config",
        "-c",
        metavar="YAML",
        help="a robotd config file whose zenoh section to use (TLS, auth, mode)",
    )
    add_endpoint_args(parser)


def open_from_args(args: argparse.Namespace) -> Any:
    """A Zenoh session from ``--config``'s zenoh section and ``--connect/--listen``."""
    from robotd import config
    from robotd.transport import endpoints_from_args, open_session

    cfg = config.load(getattr(args, "config", None))
    listen, connect = endpoints_from_args(args)
    return open_session(cfg.zenoh, listen=listen, connect=connect)


def _zenoh_ns(sample: Any) -> int | None:
    ts = getattr(sample, "timestamp", None)
    if ts is None:
        return None
    try:
        return int(ts.get_time_as_ntp64().as_nanos())
    except Exception:  # an older binding without NTP64 helpers
        return None


class RobotBus:
    """Subscriptions to robots' topics and liveliness; events on a queue."""

    def __init__(self, session: Any, robots: Sequence[str] = (), *, topics: bool = True) -> None:
        self.session = session
        self.robots = tuple(robots)
        for r in self.robots:
            messages.key(r)  # InputError for a bad name
        self._queue: queue.SimpleQueue[Event] = queue.SimpleQueue()
        self._subs: list[Any] = []
        self._topics = topics

    def start(self) -> RobotBus:
        patterns = [messages.key(r) for r in self.robots] or [messages.key("*")]
        for p in patterns:
            self._subs.append(
                self.session.liveliness().declare_subscriber(
                    f"{p}/{messages.ALIVE}", self._on_liveliness, history=True
                )
            )
            if self._topics:
                self._subs.append(self.session.declare_subscriber(f"{p}/**", self._on_sample))
        return self

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self._subs.clear()

    # callbacks: never block, never raise
    def _on_sample(self, sample: Any) -> None:
        self._put(SAMPLE, sample)

    def _on_liveliness(self, sample: Any) -> None:
        import zenoh

        self._put(ONLINE if sample.kind == zenoh.SampleKind.PUT else OFFLINE, sample)

    def _put(self, kind: str, sample: Any) -> None:
        try:
            key = str(sample.key_expr)
            robot, leaf = messages.split_key(key)
            payload = b"" if kind != SAMPLE else bytes(sample.payload.to_bytes())
            self._queue.put(
                Event(kind, key, robot, leaf, payload, time.time_ns(), _zenoh_ns(sample))
            )
        except Exception:  # a key outside robotd/ or a torn sample: ignore it
            return

    def next_event(self, timeout_s: float) -> Event | None:
        """The next event, or None after `timeout_s` seconds."""
        try:
            return self._queue.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None

    def pump(
        self,
        handle: Callable[[Event], object],
        *,
        stop: threading.Event | None = None,
        duration_s: float | None = None,
        poll_s: float = 0.1,
        after_poll: Callable[[], object] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """A bridge's event loop: every event to `handle` (in arrival order, on the calling
        thread) until `stop` is set or `duration_s` seconds of `clock` pass. Each round waits
        up to `poll_s` s for an event, hands over everything queued, then `after_poll()`."""
        t_end = None if duration_s is None else clock() + duration_s
        while not (stop is not None and stop.is_set()):
            if t_end is not None and clock() >= t_end:
                return
            ev = self.next_event(poll_s)
            while ev is not None:
                handle(ev)
                ev = self.next_event(0.0)
            if after_poll is not None:
                after_poll()

    def drain(self) -> Iterator[Event]:
        """Every event queued now, without waiting."""
        while True:
            try:
                yield self._queue.get_nowait()
            except queue.Empty:
                return

    # -- queries and commands -------------------------------------------------------

    def query(self, robot: str, *parts: str, timeout_s: float = 2.0) -> list[bytes]:
        """Payloads of the OK replies to a get on ``robotd/<robot>/<parts>``."""
        out: list[bytes] = []
        for reply in self.session.get(messages.key(robot, *parts), timeout=timeout_s):
            ok = getattr(reply, "ok", None)
            if ok is not None:
                out.append(bytes(ok.payload.to_bytes()))
        return out

    def fetch_config(self, robot: str, timeout_s: float = 2.0) -> dict[str, Any]:
        """The robot's effective config from its ``config`` queryable; RobotdError if none."""
        replies = self.query(robot, messages.CONFIG, timeout_s=timeout_s)
        if not replies:
            raise RobotdError(
                f"robot {robot!r} did not answer the config query within {timeout_s:g} s"
            )
        try:
            obj = json.loads(replies[0])
        except ValueError:
            raise InputError(f"robot {robot!r}: its config reply is not JSON") from None
        if not isinstance(obj, dict):
            raise InputError(f"robot {robot!r}: its config reply is not a JSON object")
        inner = obj.get("config")
        return inner if isinstance(inner, dict) and "schema" in obj else obj

    def fetch_status(self, robot: str, timeout_s: float = 2.0) -> messages.Status | None:
        """The robot's status from its ``status`` queryable, or None when it does not answer."""
        for payload in self.query(robot, messages.STATUS, timeout_s=timeout_s):
            try:
                return messages.Status.decode(payload)
            except InputError:
                continue
        return None

    def send(self, robot: str, command: messages.Command) -> None:
        """Put a command on ``robotd/<robot>/cmd/<kind>``."""
        self.session.put(
            messages.key(robot, messages.CMD, command.kind),
            command.encode(),
            encoding=messages.ENCODING,
        )

    def wait_online(self, robot: str | None, timeout_s: float) -> tuple[str, list[Event]]:
        """Wait for `robot` (or any robot when None) to be online; (name, events seen meanwhile).

        RobotdError naming what was found when it does not appear in time.
        """
        deadline = time.monotonic() + timeout_s
        seen: list[Event] = []
        online: set[str] = set()
        while True:
            ev = self.next_event(min(0.05, max(0.0, deadline - time.monotonic())))
            if ev is not None:
                seen.append(ev)
                if ev.kind == ONLINE:
                    online.add(ev.robot)
                elif ev.kind == OFFLINE:
                    online.discard(ev.robot)
            if robot is not None and robot in online:
                return robot, seen
            if robot is None and online and time.monotonic() >= min(deadline, _settle(seen)):
                if len(online) > 1:
                    raise InputError(
                        f"several robots are online ({', '.join(sorted(online))}); "
                        "choose one with --robot"
                    )
                return next(iter(online)), seen
            if time.monotonic() >= deadline:
                what = f"robot {robot!r}" if robot else "no robot"
                found = f" (online: {', '.join(sorted(online))})" if online else ""
                raise RobotdError(
                    f"{what} found on the network within {timeout_s:g} s{found}; "
                    "is robotd running? use --connect tcp/<robot-ip>:7447 when multicast "
                    "scouting cannot reach it"
                )


def _settle(seen: list[Event]) -> float:
    """When the first robot came online plus 0.3 s (others up at the same time show too)."""
    first = next((e for e in seen if e.kind == ONLINE), None)
    if first is None:
        return float("inf")
    return time.monotonic() - (time.time_ns() - first.recv_ns) / 1e9 + 0.3
