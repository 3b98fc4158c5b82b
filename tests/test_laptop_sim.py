"""End to end against `robotd sim` (a real subprocess) over real Zenoh on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from mcap.reader import make_reader
from netutil import free_port, wait_until

from robotd import messages
from robotd.laptop.mcapio import read_recording, to_run_record

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


class Sim:
    def __init__(self, name: str, port: int, road: str = "ice") -> None:
        self.name, self.endpoint = name, f"tcp/127.0.0.1:{port}"
        self.road = road
        self.proc: subprocess.Popen[str] | None = None

    def start(self) -> Sim:
        self.proc = subprocess.Popen(
            [
                sys.executable, "-m", "robotd", "sim", "--idle", "--keep-running",
                "--road", self.road, "--seed", "3", "--listen", self.endpoint,
                "--set", f"robot.name={self.name}",
            ],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT,
        )  # fmt: skip
        return self

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self.proc = None


@pytest.fixture(scope="module")
def sim() -> Iterator[Sim]:
    s = Sim("simbot", free_port()).start()
    yield s
    s.stop()


def cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robotd", *args],
        capture_output=True, text=True, timeout=timeout, env=ENV, cwd=ROOT,
    )  # fmt: skip


def test_watch_json(sim: Sim) -> None:
    r = cli("watch", "--json", "--count", "8", "--connect", sim.endpoint, "--duration", "40")
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    est = [x["message"] for x in lines if x.get("key", "").startswith("robotd/simbot/estimate/")]
    assert len(est) == 8
    assert {e["filter"] for e in est} == {"ukf", "kf"}
    assert all(len(e["mean"]) == 3 and e["schema"] == "robotd.estimate/1" for e in est)
    assert any(x.get("event") == "online" and x["robot"] == "simbot" for x in lines)


def test_trial_record_replay_plot(sim: Sim, tmp_path: Path) -> None:
    from robotd.laptop.replay import differences, replay_recording

    r = cli(
        "trial", "--label", "ice", "--duration", "2", "--out", str(tmp_path),
        "--connect", sim.endpoint,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "simbot ice: done" in r.stdout and "mean vx" in r.stdout
    (path,) = tmp_path.glob("simbot-ice-*.mcap")
    with path.open("rb") as fh:  # the mcap package's own (seeking, indexed) reader
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic for c in summary.channels.values()}
        assert {
            "robotd/simbot/wheels",
            "robotd/simbot/estimate/ukf",
            "robotd/simbot/status",
        } <= topics
        n = sum(1 for _ in reader.iter_messages(topics=["robotd/simbot/wheels"]))
        assert n >= 20
        # a file a real daemon filled: each schema once, every message valid against its
        # channel's generated schema, publish time the robot's stamp
        names = [s.name for s in summary.schemas.values()]
        assert len(names) == len(set(names)), names
        generated = messages.json_schemas()
        checked = 0
        for schema, channel, msg in reader.iter_messages():
            obj = json.loads(msg.data)
            assert schema is not None and schema.name in generated, channel.topic
            assert json.loads(schema.data) == generated[schema.name]
            jsonschema.validate(obj, generated[schema.name])
            if "stamp" in obj:
                assert msg.publish_time == round(obj["stamp"] * 1e9), channel.topic
                checked += 1
        assert checked >= 3 * n
    rec = read_recording(path)
    assert rec.complete and rec.label == "ice"
    assert rec.configs["simbot"]["sim"]["road"] == "ice"
    run = to_run_record(rec)
    assert 18 <= run.steps <= 22  # 2 s at 10 Hz
    assert (run.setpoint != 0).all()

    rep = replay_recording(path)
    d = differences(rep)
    for kind in ("ukf", "kf"):
        if not rep.seeded:  # recorded from the daemon's first sample: the same arithmetic
            for part in ("mean", "cov", "nis", "loglik"):
                assert d[kind][part] <= 1e-9, (kind, part, d[kind][part])
        else:  # skid_steer's published covariance holds the error budget (docs/laptop.md)
            assert d[kind]["mean"] <= 1e-7 and d[kind]["cov"] <= 1e-9, (kind, d[kind])

    out = tmp_path / "figs"
    p = cli("plot", str(path), "--out", str(out))
    assert p.returncode == 0, p.stderr
    pngs = sorted(out.glob("*.png"))
    # wheels, estimates, likelihood, and slip (every estimate carries the slip monitor)
    assert len(pngs) == 4 and all(f.stat().st_size > 10_000 for f in pngs)


def test_sigkilled_recorder(sim: Sim, tmp_path: Path) -> None:
    out = tmp_path / "k.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "robotd", "record", str(out), "--connect", sim.endpoint],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV, cwd=ROOT,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while not (out.exists() and out.stat().st_size > 3000):
            assert time.monotonic() < deadline, "the recorder wrote nothing"
            time.sleep(0.1)
        time.sleep(2.0)
        t_kill = time.time()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    rec = read_recording(out)
    assert not rec.complete
    wheels = rec.messages("simbot", "wheels")
    assert len(wheels) >= 15
    assert wheels[-1].data["stamp"] >= t_kill - 1.5  # at most about the last second missing
    assert "simbot" in rec.configs


def test_watch_sees_a_restart(tmp_path: Path) -> None:
    s = Sim("phoenix", free_port(), road="normal").start()
    proc = subprocess.Popen(
        [sys.executable, "-m", "robotd", "watch", "--json", "--connect", s.endpoint,
         "--duration", "50"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=ENV, cwd=ROOT,
    )  # fmt: skip
    events: list[str] = []
    seqs: list[int] = []
    stamps: list[float] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            obj: dict[str, Any] = json.loads(line)
            if "event" in obj:
                events.append(obj["event"])
            elif obj["key"] == "robotd/phoenix/wheels":
                seqs.append(obj["message"]["seq"])
                stamps.append(obj["message"]["stamp"])

    threading.Thread(target=read, daemon=True).start()
    try:
        wait_until(lambda: events[:1] == ["online"] and len(seqs) >= 3 and seqs[-1] >= 10, 30)
        s.stop()
        wait_until(lambda: events[-1:] == ["offline"], 15)
        n_before = len(seqs)
        restarted_s = time.time()
        s.start()
        wait_until(lambda: events[-1:] == ["online"] and len(seqs) > n_before + 3, 30)
        # A new daemon's seq starts over at 0: it cannot exceed the periods (10 Hz) since the
        # restart, however long the link took to come up; a seq carried on from the first
        # daemon (>= 10) would.
        periods_since_restart = (stamps[n_before] - restarted_s) * 10.0
        assert seqs[n_before] <= periods_since_restart + 1.0, (
            seqs[n_before],
            periods_since_restart,
        )
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=10)
        s.stop()
