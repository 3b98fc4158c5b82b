"""``robotd record OUT.mcap``: record every topic of the chosen robots to an MCAP file.

Runs until Ctrl-C (or SIGTERM) or ``--duration``. Each robot's effective config is fetched
from its ``config`` queryable when it is first seen (again after it restarts) and stored in
the file; liveliness changes are recorded on ``robotd/<robot>/alive``. The file is flushed
at least twice a second, so a recorder killed with SIGKILL leaves a readable file.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

from robotd import messages
from robotd.bus import OFFLINE, ONLINE, Event, RobotBus
from robotd.errors import InputError
from robotd.laptop.mcapio import McapRecorder, RecordingWriteError


class LiveRecorder:
    """Moves a `RobotBus`'s events into a `McapRecorder`; fetches configs off the event thread."""

    def __init__(self, bus: RobotBus, recorder: McapRecorder, *, config_timeout_s: float = 2.0):
        self.bus = bus
        self.recorder = recorder
        self.config_timeout_s = config_timeout_s
        self.configs: dict[str, dict[str, Any]] = {}
        self.config_errors: dict[str, str] = {}
        self.online: set[str] = set()
        self._asked: set[str] = set()
        self._threads: list[threading.Thread] = []

    def take(self, ev: Event) -> None:
        """Record one event (from the tool's own thread)."""
        if ev.kind in (ONLINE, OFFLINE):
            alive = ev.kind == ONLINE
            if alive:
                self.online.add(ev.robot)
                self._asked.discard(ev.robot)  # a restarted robot may have a new config
            else:
                self.online.discard(ev.robot)
            self.recorder.write(
                ev.key, messages.Alive(robot=ev.robot, alive=alive).encode(), log_time_ns=ev.recv_ns
            )
        else:
            self.recorder.write(
                ev.key, ev.payload, log_time_ns=ev.recv_ns, publish_time_ns=ev.zenoh_ns
            )
        if ev.robot not in self._asked and (ev.kind != OFFLINE):
            self._asked.add(ev.robot)
            t = threading.Thread(target=self._fetch, args=(ev.robot,), daemon=True)
            t.start()
            self._threads.append(t)

    def _fetch(self, robot: str) -> None:
        try:
            cfg = self.bus.fetch_config(robot, timeout_s=self.config_timeout_s)
        except Exception as e:
            self.config_errors[robot] = str(e)
            return
        self.configs[robot] = cfg
        self.config_errors.pop(robot, None)
        # closed meanwhile, or the disk is full (the main loop reports that)
        with contextlib.suppress(RuntimeError, RecordingWriteError):
            self.recorder.add_config(robot, cfg)

    def pump(self, timeout_s: float) -> list[Event]:
        """Record the events of the next `timeout_s` seconds (at least one wait); flush as due."""
        deadline = time.monotonic() + timeout_s
        got: list[Event] = []
        while True:
            ev = self.bus.next_event(min(0.1, max(0.0, deadline - time.monotonic())))
            if ev is not None:
                self.take(ev)
                got.append(ev)
            self.recorder.maybe_flush()
            if time.monotonic() >= deadline:
                return got

    def wait_configs(self, timeout_s: float) -> None:
        for t in self._threads:
            t.join(timeout=timeout_s)


class StopSignals:
    """SIGTERM/SIGINT -> a flag the loop polls (the file is then finished cleanly)."""

    def __init__(self) -> None:
        self.requested = False
        self._old: list[tuple[int, Any]] = []

    def __enter__(self) -> StopSignals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):  # not the main thread
                self._old.append((sig, signal.signal(sig, self._handle)))
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.requested = True

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old:
            signal.signal(sig, old)


def check_out_path(out: str | Path, force: bool) -> Path:
    p = Path(out)
    if p.is_dir():
        raise InputError(f"{p}: is a directory; give a file name such as {p / 'run.mcap'}")
    if p.exists() and not force:
        raise InputError(f"{p}: already exists; use --force to overwrite it")
    if p.suffix != ".mcap":
        raise InputError(f"{p}: the recording's name must end in .mcap")
    return p


def write_failure_summary(out: Path, failure: RecordingWriteError, attempted: int) -> str:
    """One line: why writing stopped, and how much of the recording is readable in the file."""
    from robotd.laptop.mcapio import read_recording

    size = out.stat().st_size if out.exists() else 0
    try:
        rec = read_recording(out)
    except Exception:  # nothing readable at all (e.g. the disk was full from the start)
        return (
            f"{out}: {failure.strerror}; stopped after {attempted} messages, and no "
            f"readable recording was written ({size} bytes on disk)"
        )
    kept = sum(len(v) for v in rec.topics.values())
    wheels = [m for topic, msgs in rec.topics.items() if topic.endswith("/wheels") for m in msgs]
    span = (wheels[-1].log_time_ns - wheels[0].log_time_ns) / 1e9 if len(wheels) > 1 else 0.0
    return (
        f"{out}: {failure.strerror}; stopped after {attempted} messages, of which the "
        f"first {kept} ({span:.1f} s of wheels, {size} bytes) are readable as an "
        "incomplete recording (replay, plot and analyze accept it)"
    )
