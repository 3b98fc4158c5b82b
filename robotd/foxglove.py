"""Foxglove live view (docs/foxglove.md): robots' topics on foxglove-sdk's WebSocket server.

Every robotd topic a robot publishes becomes one Foxglove channel named by its Zenoh key
(``robotd/rover/estimate/ukf``), message encoding ``json``, schema encoding
``jsonschema``, with the JSON Schema generated from the one message definition
(`robotd.messages`, ``Message.json_schema()``) and named by the message's schema
(``robotd.estimate/1``). A payload that its class does not decode is not forwarded (it
could not satisfy the schema); it is counted and logged.

Log time is the robot's ``stamp`` (ns since the epoch); messages without a stamp
(commands) take the bridge's receipt time. Liveliness goes out as ``robotd.alive/1`` on
``robotd/<robot>/alive``; a client that subscribes to that channel later is sent the
current state at once. Zenoh and server callbacks only queue; `FoxgloveBridge.run`'s
thread does the rest. Needs the ``foxglove`` extra: ``pip install 'robotd[foxglove]'``.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from dataclasses import dataclass
from typing import Any

from robotd import messages
from robotd.bus import OFFLINE, ONLINE, SAMPLE, Event, RobotBus
from robotd.errors import InputError, RobotdError

_log = logging.getLogger("robotd.foxglove")

DEFAULT_PORT = 8765
SCHEMA_ENCODING = "jsonschema"


def import_foxglove() -> Any:
    """The foxglove-sdk module, or a one-line RobotdError naming the extra to install."""
    try:
        import foxglove
    except ImportError:
        raise RobotdError(
            "robotd foxglove needs foxglove-sdk: pip install 'robotd[foxglove]'"
        ) from None
    return foxglove


@dataclass
class Counters:
    forwarded: int = 0
    refused: int = 0
    channels: int = 0


class _Listener:
    """foxglove-sdk's server callbacks: only queue (they run on the server's threads)."""

    def __init__(self, subscribed: queue.SimpleQueue[int]) -> None:
        self._subscribed = subscribed

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._subscribed.put(int(channel.id))

    def __getattr__(self, name: str) -> Any:  # every other ServerListener callback: no-op
        if name.startswith("on_"):
            return lambda *a, **k: None
        raise AttributeError(name)


class FoxgloveBridge:
    """Robots' Zenoh topics -> Foxglove channels on a WebSocket server (127.0.0.1 by default)."""

    def __init__(
        self,
        session: Any,
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        robots: tuple[str, ...] = (),
    ) -> None:
        fg = import_foxglove()
        self._fg = fg
        self.bus = RobotBus(session, robots)
        self.context = fg.Context()
        self._subscribed: queue.SimpleQueue[int] = queue.SimpleQueue()
        try:
            self.server = fg.start_server(
                name="robotd",
                host=host,
                port=port,
                context=self.context,
                server_listener=_Listener(self._subscribed),
            )
        except Exception as e:  # foxglove-sdk raises its own error types
            raise RobotdError(f"foxglove: cannot listen on {host}:{port}: {e}") from None
        self.channels: dict[str, Any] = {}  # Zenoh key -> foxglove Channel
        self.alive: dict[str, tuple[bytes, int]] = {}  # robot -> last robotd.alive/1, log time
        self._alive_ids: dict[int, str] = {}  # channel id -> robot
        self.counters = Counters()

    @property
    def port(self) -> int:
        return int(self.server.port)

    def start(self) -> FoxgloveBridge:
        self.bus.start()
        return self

    def close(self) -> None:
        self.bus.close()
        self.server.stop()

    def run(self, *, stop: threading.Event | None = None, duration_s: float | None = None) -> int:
        """Forward until `stop` is set or `duration_s` passes (`RobotBus.pump`); 0."""
        self.bus.pump(
            self.handle, stop=stop, duration_s=duration_s, poll_s=0.05,
            after_poll=self._resend_alive,
        )  # fmt: skip
        return 0

    def handle(self, ev: Event) -> None:
        """One bus event -> at most one Foxglove message."""
        if ev.kind in (ONLINE, OFFLINE):
            payload = messages.Alive(robot=ev.robot, alive=ev.kind == ONLINE).encode()
            key = messages.key(ev.robot, messages.ALIVE)
            ch = self._channel(key, messages.Alive)
            self.alive[ev.robot] = (payload, ev.recv_ns)
            self._alive_ids[int(ch.id())] = ev.robot
            ch.log(payload, log_time=ev.recv_ns)
            self.counters.forwarded += 1
            return
        if ev.kind != SAMPLE:
            return
        if not ev.leaf or ev.leaf[0] == messages.CMD:
            return  # commands are other tools' messages to the robot, not its topics
        cls = messages.class_for_key(ev.leaf)
        if cls is None:
            return self._refuse(ev.key, "no message definition for this key")
        try:
            msg = cls.decode(ev.payload)
        except (InputError, ValueError, TypeError) as e:
            return self._refuse(ev.key, str(e))
        stamp = getattr(msg, "stamp", None)  # every robot topic has one; else the receipt
        stamp_ns = ev.recv_ns if stamp is None else round(float(stamp) * 1e9)
        if not 0 <= stamp_ns < 2**63:
            return self._refuse(ev.key, f"stamp {stamp!r} is not a time since the epoch")
        self._channel(ev.key, cls).log(json.dumps(msg.to_json()).encode(), log_time=stamp_ns)
        self.counters.forwarded += 1

    def _channel(self, key: str, cls: Any) -> Any:
        ch = self.channels.get(key)
        if ch is None:
            schema = self._fg.Schema(
                name=str(cls.SCHEMA),
                encoding=SCHEMA_ENCODING,
                data=json.dumps(cls.json_schema()).encode(),
            )
            ch = self._fg.Channel(key, schema=schema, message_encoding="json", context=self.context)
            self.channels[key] = ch
            self.counters.channels += 1
        return ch

    def _resend_alive(self) -> None:
        """Give a client that just subscribed to an alive channel the current state."""
        while True:
            try:
                cid = self._subscribed.get_nowait()
            except queue.Empty:
                return
            robot = self._alive_ids.get(cid)
            if robot is not None:
                payload, log_ns = self.alive[robot]  # the state, as of when it began
                self.channels[messages.key(robot, messages.ALIVE)].log(payload, log_time=log_ns)

    def _refuse(self, key: str, why: str) -> None:
        self.counters.refused += 1
        n = self.counters.refused
        if n <= 3 or n % 100 == 0:
            _log.warning("%s: not forwarded (%d so far): %s", key, n, why[:200])
