"""The laptop tools on typed messages: watch's view and JSON lines, trial's checks of a status.

Events carry payloads the message classes encoded, as the daemon's telemetry puts them;
the tools decode them into the classes and read attributes.
"""

from __future__ import annotations

import dataclasses
import json

import pytest

from robotd import messages
from robotd.bus import ONLINE, SAMPLE, Event
from robotd.errors import RobotdError
from robotd.laptop.trial import _check_accepts
from robotd.laptop.watch import WatchState, json_line
from robotd.messages import Fault, FaultKind, Mode, State

WHEELS = ("FL", "FR", "RR", "RL")


def status(**over: object) -> messages.Status:
    kw: dict[str, object] = dict(
        robot="rover", stamp=1.7e9, state=State.RUNNING, mode=Mode.TRIAL, faults=(),
        period_p50_ms=100.0, period_p99_ms=101.5, period_max_ms=103.0, overruns=2,
        wheels=WHEELS, illegal=(0, 0, 0, 0), uptime_s=42.0, samples=420, dropped=3,
        rejected=1, commands_enabled=True, twist_enabled=False, stop_reason=None,
    )  # fmt: skip
    kw.update(over)
    return messages.Status(**kw)  # type: ignore[arg-type]


def event(leaf: tuple[str, ...], msg: messages.Message | bytes, t_ns: int = 5) -> Event:
    payload = msg if isinstance(msg, bytes) else msg.encode()
    return Event(SAMPLE, messages.key("rover", *leaf), "rover", leaf, payload, t_ns, None)


def test_watch_shows_what_the_typed_messages_say() -> None:
    w = messages.Wheels(
        seq=17, stamp=1.7e9, dt=0.1013, wheels=WHEELS, speed=(6.5, 6.4, 6.3, 6.2),
        counts=(1, 2, 3, 4), setpoint=(6.54,) * 4, duty=(0.51, 0.52, 0.53, 0.54),
    )  # fmt: skip
    e = messages.Estimate(
        seq=17, stamp=1.7e9, filter="ukf", mean=(0.2, 0.01, -0.3),
        cov=((1e-4, 0, 0), (0, 4e-4, 0), (0, 0, 1e-2)), raw=(0.21, 0.0, -0.31),
        nis=3.25, loglik=-2.0, gated=True, model="skid_steer", slip=(0.05, None),
        slip_flags=(True, False),
    )  # fmt: skip
    st = status(faults=(Fault(FaultKind.STALL, "FL"),), stop_reason="fault: stall:FL")
    view = WatchState()
    view.apply(Event(ONLINE, "robotd/rover/alive", "rover", ("alive",), b"", 1, None))
    got = [view.apply(event(("wheels",), w)), view.apply(event(("estimate", "ukf"), e))]
    got.append(view.apply(event(("status",), st)))
    assert got == [w, e, st]  # decoded into the classes, equal to what was sent
    text = view.render(10**9)
    assert "state running  mode trial  faults: stall:FL" in text
    assert "last stop: fault: stall:FL" in text
    assert "overruns 2  dropped 3  rejected 1" in text
    assert "wheels (seq 17, dt 101.3 ms)" in text
    assert "FL           6.500      6.540   0.51" in text
    assert "GATED" in text and "3.25" in text
    assert "model: skid_steer" in text and "left 5.00 SLIP, right - ok" in text


def test_watch_counts_a_bad_message_and_names_the_field() -> None:
    view = WatchState()
    bad = json.loads(status().encode())
    bad["state"] = "dancing"
    assert view.apply(event(("status",), json.dumps(bad).encode())) is None
    v = view.robots["rover"]
    assert v.bad == 1 and "'state' must be one of idle, running" in v.last_error
    assert view.apply(event(("cmd", "trial"), b'{"duration_s": 3}')) is None  # not the robot's


def test_watch_json_line_is_the_wire_object() -> None:
    st = status()
    ev = event(("status",), st)
    line = json.loads(json_line(ev, WatchState().apply(ev)) or "")
    assert line["message"] == json.loads(st.encode())
    assert line["key"] == "robotd/rover/status" and line["t_ns"] == 5


@pytest.mark.parametrize(
    ("over", "match"),
    [
        (dict(commands_enabled=False), "does not accept commands"),
        (dict(state=State.RUNNING), r"already running \(trial\)"),
        (dict(state=State.FAULT, faults=(Fault(FaultKind.ENCODER, "RR"),)), "encoder:RR"),
    ],
)
def test_trial_refuses_from_the_status_attributes(over: dict[str, object], match: str) -> None:
    with pytest.raises(RobotdError, match=match):
        _check_accepts("rover", status(**over))


def test_trial_accepts_an_idle_robot_with_commands_on() -> None:
    _check_accepts("rover", dataclasses.replace(status(), state=State.IDLE, mode=Mode.IDLE))
