"""A small fleet through a Zenoh router: 3 `robotd sim` clients, one `robotd watch --json` client.

The router is a router-mode session in this test, loaded from config/zenohd-fleet.json5 (the
file docs/deploy.md gives zenohd), listening on 127.0.0.1 only. Clients talk to nobody but
the router, so every message the watcher prints went through it.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import zenoh

ROOT = Path(__file__).resolve().parents[1]
FLEET_CONFIG = ROOT / "config" / "zenohd-fleet.json5"
ROBOTS = ("rtr-a", "rtr-b", "rtr-c")
TOPICS = ("wheels", "estimate/ukf", "estimate/kf")
DURATION_S = 4.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def router_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config.from_file(str(FLEET_CONFIG))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    return conf


def test_fleet_config_file_is_a_router_without_multicast() -> None:
    conf = zenoh.Config.from_file(str(FLEET_CONFIG))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    queue = json.loads(conf.get_json("transport/link/tx/queue"))
    assert queue["size"]["data"] > 2  # more than Zenoh's default
    assert queue["congestion_control"]["drop"]["wait_before_drop"] > 1000


def test_fleet_through_a_router(tmp_path: Path) -> None:
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    client_yaml = tmp_path / "client.yaml"
    client_yaml.write_text("zenoh:\n  mode: client\n")
    lines: list[dict[str, Any]] = []
    procs: list[subprocess.Popen[bytes]] = []
    with zenoh.open(router_config(ep)):
        watch_cmd = [sys.executable, "-m", "robotd", "watch", "--json", "--duration", "25"]
        watch = subprocess.Popen(
            [*watch_cmd, "--config", str(client_yaml), "--connect", ep],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )

        def read() -> None:
            assert watch.stdout is not None
            for raw in watch.stdout:
                lines.append(json.loads(raw))

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            time.sleep(1.5)  # the watcher's subscriptions reach the router
            sim_cmd = [sys.executable, "-m", "robotd", "sim", "--duration", f"{DURATION_S:g}"]
            sim_cmd += ["--set", "zenoh.mode=client", "--connect", ep]
            for name in ROBOTS:
                procs.append(
                    subprocess.Popen(
                        [*sim_cmd, "--set", f"robot.name={name}"],
                        cwd=ROOT,
                        env=env,
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.PIPE,
                    )
                )
            errors = [p.communicate(timeout=40)[1].decode() for p in procs]
            time.sleep(1.0)  # the last messages and liveliness changes reach the watcher
        finally:
            for p in (*procs, watch):
                if p.poll() is None:
                    p.terminate()
                    p.wait(timeout=10)
            reader.join(timeout=5)
    assert [p.returncode for p in procs] == [0, 0, 0], errors

    seqs: dict[tuple[str, str], list[int]] = defaultdict(list)
    finals: dict[str, dict[str, Any]] = {}
    events: dict[str, list[str]] = defaultdict(list)
    for obj in lines:
        robot = obj["robot"]
        if "event" in obj:
            events[robot].append(obj["event"])
            continue
        leaf = obj["key"].split("/", 2)[2]
        msg = obj["message"]
        if leaf == "status":
            if msg["state"] == "stopped":
                finals[robot] = msg
        else:
            seqs[(robot, leaf)].append(msg["seq"])
    assert set(finals) == set(ROBOTS), f"final status missing: {sorted(set(ROBOTS) - set(finals))}"
    for name in ROBOTS:
        assert events[name][:1] == ["online"] and events[name][-1] == "offline", events[name]
        last = finals[name]["samples"]  # the robot published seqs 0..samples
        assert last >= 0.8 * DURATION_S * 10, finals[name]
        for topic in TOPICS:
            got = seqs[(name, topic)]
            assert got == sorted(got), f"{name}/{topic}: out of order"
            assert got[-1] == last, f"{name}/{topic}: last seq {got[-1]} of {last}"
            missing = sorted(set(range(got[0], last + 1)) - set(got))
            assert missing == [], f"{name}/{topic}: lost {missing}"
            assert got[0] <= 10, f"{name}/{topic}: first seq {got[0]} (route up late)"
