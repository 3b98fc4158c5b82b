"""The recording format: MCAP written by McapRecorder, read back by the `mcap` reader and ours."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from robotd import config, messages
from robotd.errors import InputError
from robotd.laptop.mcapio import (
    META_TRIAL,
    McapRecorder,
    read_recording,
    to_run_record,
)

ROOT = Path(__file__).resolve().parents[1]
WHEELS = ["FL", "FR", "RR", "RL"]


def wheels_msg(seq: int, setpoint: float = 6.54) -> bytes:
    return messages.Wheels(
        seq=seq,
        stamp=1.7e9 + 0.1 * seq,
        dt=0.1 + 1e-4 * (seq % 3),
        wheels=WHEELS,
        speed=[6.5 + 0.01 * i + 0.001 * seq for i in range(4)],
        counts=[198 * seq + i for i in range(4)],
        setpoint=[setpoint] * 4,
        duty=[0.5] * 4,
    ).encode()


def estimate_msg(seq: int, kind: str) -> bytes:
    v = 0.2 + 1e-3 * seq + (0.001 if kind == "kf" else 0.0)
    return messages.Estimate(
        seq=seq,
        stamp=1.7e9 + 0.1 * seq,
        filter=kind,
        mean=[v, 0.001, -0.01 * seq],
        cov=[[1e-3, 0, 0], [0, 2e-3, 0], [0, 0, 3e-3]],
        raw=[v + 0.01, 0.0, 0.02],
        nis=3.5 + seq % 2,
        loglik=-2.0 - 0.1 * seq,
        gated=False,
    ).encode()


def write_sample_file(path: Path, steps: int = 30, close: bool = True) -> McapRecorder:
    cfg = config.to_dict(config.load(None))
    rec = McapRecorder(path, label="ice", tool="test")
    rec.add_config("rover", cfg)
    for s in range(steps):
        rec.write("robotd/rover/wheels", wheels_msg(s), log_time_ns=1_000 + s)
        for kind in ("ukf", "kf"):
            rec.write(f"robotd/rover/estimate/{kind}", estimate_msg(s, kind), log_time_ns=1_000 + s)
    if close:
        rec.close()
    return rec


def test_round_trip_with_the_mcap_reader(tmp_path: Path) -> None:
    p = tmp_path / "a.mcap"
    write_sample_file(p)
    with p.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 90
        topics = {ch.topic: ch for ch in summary.channels.values()}
        assert set(topics) == {
            "robotd/rover/wheels",
            "robotd/rover/estimate/ukf",
            "robotd/rover/estimate/kf",
        }
        for ch in topics.values():
            assert ch.message_encoding == "json"
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        assert summary.schemas[topics["robotd/rover/wheels"].schema_id].name == "robotd.wheels/1"
        msgs = [
            json.loads(m.data) for _, _, m in reader.iter_messages(topics=["robotd/rover/wheels"])
        ]
        assert [m["seq"] for m in msgs] == list(range(30))
        metas = {m.name: m.metadata for m in reader.iter_metadata()}
        assert metas["robotd.recording"]["label"] == "ice"
        assert json.loads(metas["robotd.config"]["config"])["robot"]["name"] == "rover"
    rec = read_recording(p)
    assert rec.complete and rec.truncated is None and rec.label == "ice"
    assert rec.robots == ["rover"]
    assert rec.configs["rover"]["control"]["setpoint_rad_s"] == 6.54
    assert len(rec.messages("rover", "wheels")) == 30


def test_to_run_record_matches_the_messages(tmp_path: Path) -> None:
    p = tmp_path / "a.mcap"
    write_sample_file(p, steps=12)
    run = to_run_record(read_recording(p))
    assert run.steps == 12
    assert list(run.estimates) == ["ukf", "kf"]  # the primary kind first
    w = [json.loads(wheels_msg(s)) for s in range(12)]
    np.testing.assert_array_equal(run.speeds, [m["speed"] for m in w])
    np.testing.assert_array_equal(run.dt_s, [m["dt"] for m in w])
    np.testing.assert_allclose(run.t_s, [m["stamp"] - w[0]["stamp"] for m in w])
    e = json.loads(estimate_msg(7, "kf"))
    np.testing.assert_array_equal(run.estimates["kf"].mean[7], e["mean"])
    np.testing.assert_array_equal(run.estimates["kf"].cov[7], e["cov"])
    assert run.estimates["kf"].nis[7] == e["nis"]
    np.testing.assert_array_equal(run.raw[3], json.loads(estimate_msg(3, "ukf"))["raw"])
    assert run.meta["label"] == "ice" and run.meta["gaps"] == 0
    assert run.config["robot"]["name"] == "rover"


def test_trial_window_and_restart(tmp_path: Path) -> None:
    p = tmp_path / "t.mcap"
    rec = McapRecorder(p, label="sand")
    for s in [*range(5), *range(8)]:  # the daemon restarted after seq 4
        rec.write("robotd/rover/wheels", wheels_msg(s))
        rec.write("robotd/rover/estimate/ukf", estimate_msg(s, "ukf"))
    rec.add_metadata(META_TRIAL, {"robot": "rover", "first_seq": 2, "last_seq": 6})
    rec.close()
    run = to_run_record(read_recording(p))
    assert run.meta["restarts"] == 1
    assert run.meta["seqs"] == [2, 3, 4, 5, 6]
    assert np.all(np.isfinite(run.estimates["ukf"].mean))
    full = to_run_record(read_recording(p), window=False)
    assert full.meta["seqs"] == list(range(8))


def test_truncated_at_every_cut_is_readable_or_clearly_refused(tmp_path: Path) -> None:
    p = tmp_path / "a.mcap"
    rec = McapRecorder(p, label="ice", flush_interval_s=0.0)
    rec.add_config("rover", {"robot": {"name": "rover"}})
    for s in range(40):
        rec.write("robotd/rover/wheels", wheels_msg(s))
        rec.maybe_flush()
    rec.close()
    data = p.read_bytes()
    counts = []
    for cut in range(0, len(data), max(1, len(data) // 97)):
        q = tmp_path / "cut.mcap"
        q.write_bytes(data[:cut])
        try:
            r = read_recording(q)
        except InputError as e:
            assert str(e).startswith(str(q))
            counts.append(-1)
            continue
        assert not r.complete
        counts.append(len(r.messages("rover", "wheels")))
    ok = [c for c in counts if c >= 0]
    assert ok and ok == sorted(ok)  # more file, never fewer messages
    assert max(ok) >= 38  # flushed per message: at most the torn last one is lost


@pytest.mark.parametrize(
    ("content", "what"),
    [
        (None, "no such file"),
        (b"", "empty"),
        (b"t_s,vx\n0,1\n", "not an MCAP file"),
        (b"\x89MCAP0\r\n", "truncated MCAP file"),
    ],
)
def test_bad_files_give_one_clear_line(tmp_path: Path, content: bytes | None, what: str) -> None:
    p = tmp_path / "bad.mcap"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(InputError, match=what):
        read_recording(p)


def test_foreign_mcap_is_refused(tmp_path: Path) -> None:
    from mcap.writer import Writer

    p = tmp_path / "foreign.mcap"
    with p.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/imu", "json", sid)
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    with pytest.raises(InputError, match="not a robotd recording"):
        read_recording(p)


def test_json_schema_inference_is_gone() -> None:
    import robotd.laptop.mcapio as mcapio

    assert not hasattr(mcapio, "json_schema_of")  # schemas come from the message classes


def write_every_kind(path: Path) -> None:
    """Every topic a recording holds: wheels, two filters, status, alive, commands."""
    from robotd.bus import OFFLINE, ONLINE, Event
    from robotd.laptop.record import LiveRecorder

    rec = McapRecorder(path, label="all")
    for s in range(5):
        rec.write("robotd/rover/wheels", wheels_msg(s), log_time_ns=2_000_000_000 + s)
        for kind in ("ukf", "kf"):
            rec.write(f"robotd/rover/estimate/{kind}", estimate_msg(s, kind), log_time_ns=9)
    status = messages.Status(
        robot="rover", stamp=1.7e9 + 0.25, state=messages.State.FAULT, mode=messages.Mode.STOPPED,
        faults=(messages.Fault(messages.FaultKind.STALL, "FL"),), period_p50_ms=100.0,
        period_p99_ms=101.0, period_max_ms=102.0, overruns=0, wheels=tuple(WHEELS),
        illegal=(0, 0, 0, 0), uptime_s=3.0, samples=30, dropped=0, rejected=1,
        commands_enabled=True, twist_enabled=False, stop_reason=None,
    )  # fmt: skip
    rec.write("robotd/rover/status", status.encode(), log_time_ns=7)
    rec.write("robotd/rover/status", dataclasses.replace(status, stop_reason="cmd/stop").encode())
    for cmd in (messages.TrialCommand(3.0, 6.54), messages.StopCommand("x")):
        rec.write(f"robotd/rover/cmd/{cmd.kind}", cmd.encode(), log_time_ns=5, publish_time_ns=4)

    class NoBus:
        def fetch_config(self, robot: str, timeout_s: float) -> dict[str, Any]:
            raise RuntimeError("no config here")

    live = LiveRecorder(NoBus(), rec)  # type: ignore[arg-type]
    for kind in (ONLINE, OFFLINE):
        live.take(Event(kind, "robotd/rover/alive", "rover", ("alive",), b"", 6, None))
    live.wait_configs(2.0)
    rec.close()


def test_each_schema_is_registered_once_and_generated(tmp_path: Path) -> None:
    p = tmp_path / "all.mcap"
    write_every_kind(p)
    with p.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    names = [s.name for s in summary.schemas.values()]
    assert sorted(names) == sorted(set(names))  # each once
    assert set(names) == {
        "robotd.wheels/1", "robotd.estimate/1", "robotd.status/1", "robotd.alive/1",
        "robotd.cmd.trial/1", "robotd.cmd.stop/1",
    }  # fmt: skip
    generated = messages.json_schemas()
    by_topic = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    assert by_topic["robotd/rover/estimate/ukf"] is by_topic["robotd/rover/estimate/kf"]
    for s in summary.schemas.values():
        assert s.encoding == "jsonschema"
        assert json.loads(s.data) == generated[s.name]
    status = json.loads(by_topic["robotd/rover/status"].data)["properties"]
    assert status["stop_reason"]["type"] == ["string", "null"]
    assert status["faults"]["items"]["type"] == "string"
    wheels = json.loads(by_topic["robotd/rover/wheels"].data)["properties"]
    assert wheels["counts"]["items"]["type"] == "integer"


def test_every_recorded_message_validates_against_its_channel_schema(tmp_path: Path) -> None:
    import jsonschema

    p = tmp_path / "all.mcap"
    write_every_kind(p)
    seen = 0
    with p.open("rb") as fh:
        for schema, channel, msg in make_reader(fh).iter_messages():
            assert schema is not None, channel.topic
            jsonschema.validate(json.loads(msg.data), json.loads(schema.data))
            seen += 1
    assert seen == 5 * 3 + 2 + 2 + 2


def test_publish_time_is_the_robots_stamp_and_log_time_the_receipt(tmp_path: Path) -> None:
    p = tmp_path / "all.mcap"
    write_every_kind(p)
    with p.open("rb") as fh:
        for _schema, channel, msg in make_reader(fh).iter_messages():
            obj = json.loads(msg.data)
            if "stamp" in obj:
                assert msg.publish_time == round(obj["stamp"] * 1e9), channel.topic
                assert msg.log_time != msg.publish_time
            elif "/cmd/" in channel.topic:
                assert (msg.publish_time, msg.log_time) == (4, 5)  # no stamp: the Zenoh time
            else:  # alive: no stamp, no Zenoh time
                assert msg.publish_time == msg.log_time == 6
    rec = read_recording(p)
    w = rec.messages("rover", "wheels")
    assert [m.publish_time_ns for m in w] == [
        round(json.loads(wheels_msg(s))["stamp"] * 1e9) for s in range(5)
    ]
    assert [m.log_time_ns for m in w] == [2_000_000_000 + s for s in range(5)]


def test_an_unknown_schema_gets_a_plain_object_schema_under_its_name(tmp_path: Path) -> None:
    p = tmp_path / "u.mcap"
    with McapRecorder(p) as rec:
        rec.write("robotd/rover/imu", {"schema": "robotd.imu/9", "stamp": 1.0, "x": 1.0})
        rec.write("robotd/rover/imu", {"schema": "robotd.imu/9", "stamp": 2.0, "x": 2.0})
    with p.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    [schema] = summary.schemas.values()
    assert schema.name == "robotd.imu/9"
    assert json.loads(schema.data) == {"title": "robotd.imu/9", "type": "object"}


def test_an_old_recording_with_inferred_schemas_still_reads(tmp_path: Path) -> None:
    """Files written before the schemas were generated: one inferred schema per channel."""
    from mcap.writer import Writer

    p = tmp_path / "old.mcap"
    with p.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="robotd", library="robotd")
        w.add_metadata("robotd.recording", {"format": "robotd.recording/1", "label": "old"})
        sid = w.register_schema("robotd.wheels/1", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("robotd/rover/wheels", "json", sid)
        for s in range(4):
            w.add_message(cid, log_time=s, data=wheels_msg(s), publish_time=s)
        w.finish()
    run = to_run_record(read_recording(p))
    assert run.meta["seqs"] == [0, 1, 2, 3] and run.speeds.shape == (4, 4)


def test_non_json_payload_is_skipped_and_counted(tmp_path: Path) -> None:
    rec = McapRecorder(tmp_path / "a.mcap")
    assert not rec.write("robotd/rover/cmd/stop", b"\xff not json")
    assert not rec.write("robotd/rover/x", b"[1, 2]")
    assert rec.write("robotd/rover/wheels", wheels_msg(0))
    rec.close()
    assert rec.dropped == 2
    assert read_recording(tmp_path / "a.mcap").bad_messages == 0


def test_sigkilled_writer_leaves_a_readable_file(tmp_path: Path) -> None:
    """A process writing at 50 Hz is SIGKILLed; the file holds all but the last second."""
    p = tmp_path / "k.mcap"
    progress = tmp_path / "progress"
    script = textwrap.dedent(
        f"""
        import sys, time
        sys.path.insert(0, {str(ROOT)!r})
        from robotd.laptop.mcapio import McapRecorder
        from robotd import messages
        rec = McapRecorder({str(p)!r}, label="kill")
        s = 0
        while True:
            rec.write("robotd/rover/wheels", messages.Wheels(
                seq=s, stamp=time.time(), dt=0.02, wheels=["FL", "FR", "RR", "RL"],
                speed=[1.0] * 4, counts=[s] * 4, setpoint=[0.0] * 4, duty=[0.0] * 4).encode())
            rec.maybe_flush()
            with open({str(progress)!r}, "w") as fh:
                fh.write(str(s))
            s += 1
            time.sleep(0.02)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            text = progress.read_text().strip() if progress.exists() else ""
            if text.isdigit() and int(text) >= 100:
                break
            time.sleep(0.05)
        else:
            pytest.fail("the writer did not get going")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    written = int(progress.read_text())
    rec = read_recording(p)
    assert not rec.complete
    seqs = [m.data["seq"] for m in rec.messages("rover", "wheels")]
    assert seqs == list(range(len(seqs)))
    assert len(seqs) >= written + 1 - 50  # 50 Hz: at most the last second is missing


def test_a_cut_inside_the_closing_magic_is_not_complete(tmp_path: Path) -> None:
    p = tmp_path / "a.mcap"
    rec = McapRecorder(p, label="ice", flush_interval_s=0.0)
    rec.add_config("rover", {"robot": {"name": "rover"}})
    for s in range(5):
        rec.write("robotd/rover/wheels", wheels_msg(s))
    rec.close()
    data = p.read_bytes()
    assert read_recording(p).complete
    for k in range(1, 9):  # the footer is whole, the trailing magic is not
        q = tmp_path / "cut.mcap"
        q.write_bytes(data[:-k])
        r = read_recording(q)
        assert not r.complete, k
        assert len(r.messages("rover", "wheels")) == 5
