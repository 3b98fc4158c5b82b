"""``robotd watch``: a live terminal view of the robots on the network.

Robots are found by multicast scouting or ``--connect ENDPOINT``. Each robot shows as
online/offline (its liveliness token), its state and faults, per-wheel speed / setpoint /
duty, each filter's estimate (vx, vy in cm/s, wz in rad/s, with +-2 sigma) and NIS, and the
control loop's timing. A robot that goes away and comes back is shown as such.
``--json`` prints every message as one JSON line instead.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

from robotd import messages
from robotd.bus import OFFLINE, ONLINE, SAMPLE, Event
from robotd.errors import InputError
from robotd.text import clean_lines

_CLEAR = "\x1b[H\x1b[2J"  # cursor home, clear screen (plain ANSI, no curses)
#: Longest line of the view; longer peer strings are cut (robotd.text.clean).
MAX_LINE = 240


@dataclass
class RobotView:
    """What watch knows about one robot."""

    name: str
    online: bool = False
    comings: int = 0  # times it came online while watched
    goings: int = 0  # times it went offline while watched
    last_change_ns: int = 0
    status: messages.Status | None = None
    wheels: messages.Wheels | None = None
    estimates: dict[str, messages.Estimate] = field(default_factory=dict)
    last_msg_ns: int = 0
    bad: int = 0
    last_error: str = ""
    restarts: int = 0  # seen through liveliness or the daemon's uptime going back


class WatchState:
    """Pure: events in, robot views and text out (time as an argument)."""

    def __init__(self) -> None:
        self.robots: dict[str, RobotView] = {}
        self.estimates = 0

    def view(self, robot: str) -> RobotView:
        v = self.robots.get(robot)
        if v is None:
            v = self.robots[robot] = RobotView(robot)
        return v

    def apply(self, ev: Event) -> messages.Message | None:
        """Take one event; the decoded message (or None for liveliness / bad payloads)."""
        v = self.view(ev.robot)
        if ev.kind == ONLINE:
            if not v.online:
                if v.goings:
                    v.restarts += 1
                v.comings += 1
                v.online = True
                v.last_change_ns = ev.recv_ns
            return None
        if ev.kind == OFFLINE:
            if v.online:
                v.goings += 1
                v.online = False
                v.last_change_ns = ev.recv_ns
            return None
        if ev.leaf and ev.leaf[0] == messages.CMD:
            return None  # commands from some tool, not the robot's own messages
        try:
            msg = messages.decode(ev.payload)
        except InputError as e:
            v.bad += 1
            v.last_error = f"{ev.key}: {e}"
            return None
        v.last_msg_ns = ev.recv_ns
        if isinstance(msg, messages.Wheels):
            v.wheels = msg
        elif isinstance(msg, messages.Estimate):
            v.estimates[msg.filter] = msg
            self.estimates += 1
        elif isinstance(msg, messages.Status):
            old = v.status
            if old is not None and msg.uptime_s + 0.5 < old.uptime_s and not v.goings:
                v.restarts += 1  # restarted faster than liveliness could tell
            v.status = msg
        return msg

    # -- rendering --------------------------------------------------------------------

    def render(self, now_ns: int, filters: tuple[str, ...] = ()) -> str:
        if not self.robots:
            return "robotd watch: looking for robots... (Ctrl-C to quit)\n"
        out: list[str] = []
        for name in sorted(self.robots):
            if filters and name not in filters:
                continue
            out += _render_robot(self.robots[name], now_ns)
            out.append("")
        return "\n".join(out) + "\n"


def _ago(now_ns: int, then_ns: int) -> str:
    return f"{max(0.0, (now_ns - then_ns) / 1e9):.1f} s ago" if then_ns else "never"


def _render_robot(v: RobotView, now_ns: int) -> list[str]:
    lines: list[str] = []
    if v.online:
        state = "ONLINE"
        if v.restarts:
            state += f" (back after going away; restarts seen: {v.restarts})"
    else:
        state = "OFFLINE" + (f" since {_ago(now_ns, v.last_change_ns)}" if v.last_change_ns else "")
    lines.append(f"== {v.name}: {state}; last message {_ago(now_ns, v.last_msg_ns)}")
    st = v.status
    if st is not None:
        faults = ", ".join(map(str, st.faults)) or "none"
        cmds = "on" if st.commands_enabled else "off"
        lines.append(
            f"   state {st.state}  mode {st.mode}  faults: {faults}  commands {cmds}"
            f"  uptime {st.uptime_s:.0f} s"
        )
        if st.stop_reason:
            lines.append(f"   last stop: {st.stop_reason}")
        lines.append(
            f"   loop p50 {st.period_p50_ms:.1f} ms  p99 {st.period_p99_ms:.1f} ms"
            f"  max {st.period_max_ms:.1f} ms  overruns {st.overruns}"
            f"  dropped {st.dropped}  rejected {st.rejected}"
        )
    w = v.wheels
    if w is not None:
        lines.append(f"   wheels (seq {w.seq}, dt {w.dt * 1e3:.1f} ms):")
        lines.append("     wheel   speed rad/s   setpoint   duty")
        for name, speed, setpoint, duty in zip(w.wheels, w.speed, w.setpoint, w.duty, strict=True):
            lines.append(f"     {name:<6} {speed:>11.3f} {setpoint:>10.3f} {duty:>6.2f}")
    if v.estimates:
        lines.append("     filter  vx cm/s (+-2s)     vy cm/s (+-2s)     wz rad/s (+-2s)     NIS")
        for kind in sorted(v.estimates):
            e = v.estimates[kind]
            m, c = e.mean, e.cov
            sd = [2.0 * math.sqrt(max(0.0, c[i][i])) for i in range(3)]
            nis = "-" if e.nis is None else f"{e.nis:.2f}"
            gated = "  GATED" if e.gated else ""
            lines.append(
                f"     {kind:<6} {m[0] * 100:>7.2f} +-{sd[0] * 100:<7.2f}"
                f" {m[1] * 100:>7.2f} +-{sd[1] * 100:<7.2f}"
                f" {m[2]:>8.3f} +-{sd[2]:<7.3f} {nis:>7}{gated}"
            )
        first = next(iter(v.estimates.values()))
        raw = first.raw
        lines.append(
            f"     none   {raw[0] * 100:>7.2f}            {raw[1] * 100:>7.2f}"
            f"            {raw[2]:>8.3f}"
        )
        lines.append(f"     model: {first.model or 'paper (not reported by this daemon)'}")
        if first.slip is not None:
            mags = ["-" if x is None else f"{x * 100:.2f}" for x in first.slip]
            flags = first.slip_flags or (False, False)
            marks = ["SLIP" if f else "ok" for f in flags]
            lines.append(
                f"     slip (front-rear, cm/s): left {mags[0]} {marks[0]}, right {mags[1]} {marks[1]}"
            )
    if v.bad:
        lines.append(f"   {v.bad} bad message(s); last: {v.last_error[:160]}")
    return lines


def json_line(ev: Event, msg: messages.Message | None) -> str | None:
    """The ``--json`` line for an event (None for events that print nothing)."""
    if ev.kind in (ONLINE, OFFLINE):
        return json.dumps({"key": ev.key, "robot": ev.robot, "event": ev.kind, "t_ns": ev.recv_ns})
    if ev.kind == SAMPLE and msg is not None:
        return json.dumps(
            {"key": ev.key, "robot": ev.robot, "t_ns": ev.recv_ns, "message": msg.to_json()},
            separators=(",", ":"),
        )
    return None


def run(
    bus: Any,
    *,
    out: TextIO,
    as_json: bool,
    count: int | None,
    duration_s: float | None,
    robots: tuple[str, ...] = (),
    redraw_s: float = 0.1,
    stop: threading.Event | None = None,
    footer: Callable[[], str] | None = None,
) -> int:
    """Watch until `count` estimates, `duration_s`, `stop` is set, or Ctrl-C.

    `footer` (if given) is drawn under the robots, e.g. the local daemon's log lines.
    """
    state = WatchState()
    start = time.monotonic()
    last_draw = 0.0
    dirty = True
    tty = out.isatty()
    while True:
        now = time.monotonic()
        if duration_s is not None and now - start >= duration_s:
            break
        if stop is not None and stop.is_set():
            break
        ev = bus.next_event(0.05)
        while ev is not None:
            msg = state.apply(ev)
            dirty = True
            if as_json:
                line = json_line(ev, msg)
                if line is not None:
                    out.write(line + "\n")
                    out.flush()
            if count is not None and state.estimates >= count:
                if not as_json:
                    _draw(out, state, robots, tty, footer)
                return 0
            ev = bus.next_event(0.0)
        now = time.monotonic()
        if not as_json and ((dirty and now - last_draw >= redraw_s) or now - last_draw >= 1.0):
            _draw(out, state, robots, tty, footer)
            last_draw, dirty = now, False
    if not as_json:
        _draw(out, state, robots, tty, footer)
    return 0


def _draw(
    out: TextIO,
    state: WatchState,
    robots: tuple[str, ...],
    tty: bool,
    footer: Callable[[], str] | None = None,
) -> None:
    text = state.render(time.time_ns(), robots)
    if footer is not None:
        text += footer()
    # every string in the view may come from a peer: never print a control character
    out.write((_CLEAR if tty else "") + clean_lines(text, MAX_LINE))
    out.flush()
