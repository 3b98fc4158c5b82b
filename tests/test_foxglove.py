"""`robotd foxglove` end to end: `robotd sim` and the bridge as subprocesses, a real WebSocket
client speaking foxglove.sdk.v1; every message is validated against its advertised schema."""

from __future__ import annotations

import asyncio
import json
import struct
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import foxglove  # noqa: F401  (the test extra has it; the bridge under test needs it)
import jsonschema
import pytest
import websockets.asyncio.client as ws_client
import websockets.exceptions as ws_exc
from netutil import free_port
from support.daemon import spawn_robotd, stop_robotd

ROOT = Path(__file__).resolve().parents[1]
SUBPROTOCOL = "foxglove.sdk.v1"


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    sim = spawn_robotd(
        "sim", "--idle", "--keep-running", "--listen", ep, "--set", "robot.name=foxbot"
    )
    fox = spawn_robotd("foxglove", "--connect", ep, "--port", str(port), "--duration", "240")
    url = f"ws://127.0.0.1:{port}"
    try:
        yield url
    finally:
        err = stop_robotd(fox)
        stop_robotd(sim)
        assert "Traceback" not in err, err


class Client:
    """A Foxglove WebSocket client: advertised channels, subscriptions, binary message data."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.channels: dict[int, dict[str, Any]] = {}
        self.subs: dict[int, int] = {}  # subscription id -> channel id
        self.messages: list[tuple[dict[str, Any], int, bytes]] = []  # channel, log time, data

    async def pump(self, seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while (left := t_end - time.monotonic()) > 0:
            try:
                frame = await asyncio.wait_for(self.ws.recv(), left)
            except asyncio.TimeoutError:
                return
            if isinstance(frame, str):
                m = json.loads(frame)
                if m["op"] == "advertise":
                    for c in m["channels"]:
                        self.channels[c["id"]] = c
            else:
                assert frame[0] == 1  # MessageData
                sub, log_time = struct.unpack_from("<IQ", frame, 1)
                self.messages.append((self.channels[self.subs[sub]], log_time, frame[13:]))

    async def subscribe(self, topics: set[str] | None = None) -> None:
        new = [
            c
            for c in self.channels.values()
            if c["id"] not in self.subs.values() and (topics is None or c["topic"] in topics)
        ]
        subs = []
        for c in new:
            sid = len(self.subs) + 1
            self.subs[sid] = c["id"]
            subs.append({"id": sid, "channelId": c["id"]})
        if subs:
            await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def topics(self) -> set[str]:
        return {c["topic"] for c in self.channels.values()}


async def _connect(url: str, timeout_s: float = 60.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return await ws_client.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=5)
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)


WANT = {
    "robotd/foxbot/wheels",
    "robotd/foxbot/estimate/ukf",
    "robotd/foxbot/estimate/kf",
    "robotd/foxbot/status",
    "robotd/foxbot/odom",
    "robotd/foxbot/alive",
}


async def _advertised(server: str) -> tuple[Any, Client]:
    """A connected client once every topic of WANT is advertised (or 60 s have passed)."""
    ws = await _connect(server)
    c = Client(ws)
    deadline = time.monotonic() + 60
    while not c.topics() >= WANT and time.monotonic() < deadline:
        await c.pump(0.5)
    return ws, c


def test_channels_advertised_messages_flow_and_every_message_validates(server: str) -> None:
    async def go() -> Client:
        ws, c = await _advertised(server)
        await c.subscribe()
        await c.pump(3.0)
        await ws.close()
        return c

    c = asyncio.run(go())
    assert c.topics() >= WANT, c.topics()
    by_topic: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    validators: dict[int, Any] = {}
    for ch, log_time, data in c.messages:
        assert (ch["encoding"], ch["schemaEncoding"]) == ("json", "jsonschema")
        schema = json.loads(ch["schema"])
        v = validators.get(ch["id"])
        if v is None:
            cls = jsonschema.validators.validator_for(schema)
            cls.check_schema(schema)
            v = validators[ch["id"]] = cls(schema)
        msg = json.loads(data)
        v.validate(msg)  # the generated schema accepts every message sent on its channel
        assert msg["schema"] == ch["schemaName"]
        by_topic.setdefault(ch["topic"], []).append((log_time, msg))
    topics = ("wheels", "estimate/ukf", "estimate/kf", "odom", "status")
    for topic in (f"robotd/foxbot/{t}" for t in topics):
        got = by_topic.get(topic, [])
        assert len(got) >= 2 if topic.endswith("status") else len(got) >= 10, topic
        for log_time, msg in got:
            assert log_time == round(msg["stamp"] * 1e9)  # log time is the robot's stamp
    assert by_topic["robotd/foxbot/alive"][-1][1] == {
        "schema": "robotd.alive/1", "robot": "foxbot", "alive": True,
    }  # fmt: skip


def test_schemas_are_the_definitions_not_guessed_from_a_first_message(server: str) -> None:
    async def go() -> Client:
        ws, c = await _advertised(server)
        await ws.close()
        return c

    c = asyncio.run(go())
    schemas = {ch["topic"]: json.loads(ch["schema"]) for ch in c.channels.values()}
    status = jsonschema.validators.validator_for(schemas["robotd/foxbot/status"])
    v = status(schemas["robotd/foxbot/status"])
    ok = {
        "schema": "robotd.status/1", "robot": "r", "stamp": 1.0, "state": "fault",
        "mode": "stopped", "faults": ["stall:FL"], "period_p50_ms": 1.0, "period_p99_ms": 1.0,
        "period_max_ms": 1.0, "overruns": 0, "wheels": ["FL"], "illegal": [0],
        "uptime_s": 1.0, "samples": 1, "dropped": 0, "rejected": 0,
        "commands_enabled": False, "twist_enabled": False, "stop_reason": "cmd/stop",
    }  # fmt: skip
    v.validate(ok)  # a later string stop_reason and a fault are fine (a guess said null / {})
    assert not v.is_valid({**ok, "state": "flying"})
    wheels = schemas["robotd/foxbot/wheels"]
    wv = jsonschema.validators.validator_for(wheels)(wheels)
    sample = {
        "schema": "robotd.wheels/1", "seq": 0, "stamp": 1.0, "dt": 0.1, "wheels": ["FL"],
        "speed": [0.0], "counts": [3], "setpoint": [0.0], "duty": [0.0],
    }  # fmt: skip
    wv.validate(sample)
    assert not wv.is_valid({**sample, "counts": [3.5]})  # counts are integers, not numbers
    # one registration per schema name: both filters' channels share robotd.estimate/1
    names = [ch["schemaName"] for ch in c.channels.values() if "/estimate/" in ch["topic"]]
    assert set(names) == {"robotd.estimate/1"}


def test_a_late_client_is_told_the_robot_is_alive(server: str) -> None:
    async def go() -> Client:
        first = await _connect(server)
        await Client(first).pump(3.0)  # the robot has long been online when the next one comes
        await first.close()
        ws = await _connect(server)
        c = Client(ws)
        deadline = time.monotonic() + 30
        while "robotd/foxbot/alive" not in c.topics() and time.monotonic() < deadline:
            await c.pump(0.2)
        await c.subscribe({"robotd/foxbot/alive"})
        await c.pump(2.0)
        await ws.close()
        return c

    c = asyncio.run(go())
    alive = [json.loads(d) for ch, _, d in c.messages if ch["topic"] == "robotd/foxbot/alive"]
    assert alive and alive[-1]["alive"] is True


def test_only_the_foxglove_sdk_v1_subprotocol_is_accepted(server: str) -> None:
    async def go() -> None:
        ws = await _connect(server)  # the server is up
        await ws.close()
        with pytest.raises(ws_exc.InvalidStatus, match="400"):
            await ws_client.connect(server, subprotocols=["foxglove.websocket.v1"])

    asyncio.run(go())


LAYOUT = ROOT / "docs" / "foxglove" / "robotd-layout.json"


def _paths(layout: dict[str, Any]) -> list[str]:
    return [p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])]


def test_layout_paths_name_channels_and_fields_the_schemas_have() -> None:
    from robotd import messages

    layout = json.loads(LAYOUT.read_text())
    outputs = {}
    for node in layout["userNodes"].values():
        src = node["sourceCode"]
        out = src.split('export const output = "', 1)[1].split('"', 1)[0]
        fields = src.split("type Bands = {", 1)[1].split("};", 1)[0]
        outputs[out] = {f.split(":")[0].strip() for f in fields.replace("\n", ";").split(";")}
    paths = _paths(layout)
    assert len(paths) >= 15
    for value in paths:
        topic, _, rest = value.partition(".")
        field = rest.split("[", 1)[0].split(".", 1)[0]
        if topic.startswith("/studio_script/"):
            assert field in outputs[topic], value
            continue
        robot, leaf = messages.split_key(topic)
        assert robot == "rover"
        cls = messages.class_for_key(leaf)
        assert cls is not None, value
        props = cls.json_schema()["properties"]
        assert field in props, value


def test_layout_user_scripts_compute_mean_plus_minus_two_sigma(tmp_path: Path) -> None:
    import re
    import shutil

    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed")
    layout = json.loads(LAYOUT.read_text())
    src = layout["userNodes"]["robotd-ukf-bands"]["sourceCode"]
    js = re.sub(r"^import .*$", "", src, flags=re.M)
    js = re.sub(r"type Bands = \{.*?\};", "", js, flags=re.S)
    js = js.replace("export const", "const").replace("export default function", "function")
    js = re.sub(r"\(event: Input<[^>]*>\): Bands", "(event)", js).replace(" as any", "")
    msg = {"mean": [0.2, 0.0, -0.5], "cov": [[1e-4, 0, 0], [0, 1, 0], [0, 0, 0.04]],
           "raw": [0.21, 0.0, -0.4]}  # fmt: skip
    js += f"\nconsole.log(JSON.stringify(script({{message: {json.dumps(msg)}}})));\n"
    f = tmp_path / "bands.js"
    f.write_text(js)
    out = json.loads(subprocess.run([node, str(f)], capture_output=True, text=True,
                                    timeout=30, check=True).stdout)  # fmt: skip
    assert out["vx_cm_s"] == pytest.approx(20.0)
    assert (out["vx_lo"], out["vx_hi"]) == (pytest.approx(18.0), pytest.approx(22.0))
    assert (out["wz_lo"], out["wz_hi"]) == (pytest.approx(-0.9), pytest.approx(-0.1))
    assert out["raw_vx_cm_s"] == pytest.approx(21.0) and out["raw_wz_rad_s"] == -0.4


def test_messages_that_cannot_satisfy_their_schema_are_counted_not_forwarded() -> None:
    from robotd import config, messages
    from robotd.bus import SAMPLE, Event
    from robotd.foxglove import FoxgloveBridge
    from robotd.transport import open_session

    def wheels(stamp: float) -> bytes:
        return messages.Wheels(
            seq=0, stamp=stamp, dt=0.1, wheels=("FL",), speed=(0.0,), counts=(0,),
            setpoint=(0.0,), duty=(0.0,),
        ).encode()  # fmt: skip

    with open_session(config.load().zenoh, listen=[f"tcp/127.0.0.1:{free_port()}"]) as s:
        b = FoxgloveBridge(s, port=free_port())
        try:
            for payload in (wheels(-5.0), b"{", b'{"schema": "robotd.wheels/1"}', wheels(1.7e9)):
                ev = Event(
                    SAMPLE, "robotd/r/wheels", "r", ("wheels",), payload, time.time_ns(), None
                )
                b.handle(ev)
            b.handle(Event(SAMPLE, "robotd/r/mystery", "r", ("mystery",), b"{}", 0, None))
        finally:
            b.close()
    assert (b.counters.refused, b.counters.forwarded, b.counters.channels) == (4, 1, 1)
