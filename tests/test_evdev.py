"""The evdev count source on real ``struct input_event`` records written through a FIFO.

No uinput or rotary-encoder device exists on these machines, so the kernel's side is a
writer of the records its evdev handler emits (packed here with `struct`, independently
of robotd's numpy layout) into a FIFO that the source reads like an input device.
"""

from __future__ import annotations

import os
import struct
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from netutil import wait_for

from robotd import config
from robotd.countsource import CountSource
from robotd.errors import ConfigError, HardwareError
from robotd.evdevsource import (
    EVENT_SIZE,
    EvdevEncoder,
    EvdevReader,
    decode_events,
    default_device,
    evdev_sources_from_config,
    open_input_device,
)
from robotd.sampling import WheelSampler

RECORD = "@llHHi"  # struct input_event: struct timeval, __u16 type, __u16 code, __s32 value
EV_SYN, EV_REL, EV_MSC = 0, 2, 4
SYN_REPORT, SYN_DROPPED = 0, 3
REL_X, REL_Y = 0, 1


def rec(type_: int, code: int, value: int, t_s: float = 0.0) -> bytes:
    sec = int(t_s)
    return struct.pack(RECORD, sec, round((t_s - sec) * 1e6), type_, code, value)


def steps(n: int, *, forward: bool = True, t0_s: float = 100.0, dt_s: float = 1e-4) -> bytes:
    """n steps as the rotary-encoder driver reports them: REL_X then SYN_REPORT each.

    The driver counts down while A leads B (robotd's forward), so forward is -1.
    """
    v = -1 if forward else +1
    return b"".join(
        rec(EV_REL, REL_X, v, t0_s + i * dt_s) + rec(EV_SYN, SYN_REPORT, 0, t0_s + i * dt_s)
        for i in range(n)
    )


class Fifo:
    """A FIFO whose write end stands in for the kernel; the read end is a device's fd."""

    def __init__(self, path: Path) -> None:
        os.mkfifo(path)
        self.path = path
        self.w: int | None = os.open(path, os.O_RDWR)  # holds the FIFO open, never blocks
        self.r = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        self.writer = os.open(path, os.O_WRONLY)
        os.close(self.w)  # from now on only `writer` writes: closing it is a hang-up
        self.w = None

    def write(self, data: bytes) -> None:
        assert self.writer is not None
        view = memoryview(data)
        while view:
            view = view[os.write(self.writer, view) :]

    def hang_up(self) -> None:
        if self.writer is not None:
            os.close(self.writer)
            self.writer = None


@pytest.fixture
def fifos(tmp_path: Path) -> Iterator[Callable[[str], Fifo]]:
    made: list[Fifo] = []

    def make(name: str) -> Fifo:
        f = Fifo(tmp_path / name)
        made.append(f)
        return f

    yield make
    for f in made:
        f.hang_up()


@pytest.fixture
def closing() -> Iterator[list[EvdevEncoder]]:
    encs: list[EvdevEncoder] = []
    yield encs
    for e in encs:
        e.close()


def start(
    fifo: Fifo, closing: list[EvdevEncoder], batch_s: float = 0.005, **kw: object
) -> tuple[EvdevEncoder, EvdevReader]:
    enc = EvdevEncoder(fifo.r, wheel="FL", label=str(fifo.path), **kw)  # type: ignore[arg-type]
    closing.append(enc)
    reader = EvdevReader([enc], batch_s).start()
    return enc, reader


def test_record_layout_is_this_platforms_struct_input_event() -> None:
    assert struct.calcsize(RECORD) == EVENT_SIZE
    if struct.calcsize("l") == 8:  # arm64, x86-64: timeval 16 bytes
        assert EVENT_SIZE == 24
    batch = decode_events(
        rec(EV_REL, REL_X, 7, 12.5) + rec(EV_REL, REL_Y, 100) + rec(EV_SYN, SYN_DROPPED, 0)
    )
    assert (batch.steps, batch.events, batch.dropped) == (7, 3, 1)
    assert batch.last_step_s == pytest.approx(12.5)


def test_counts_are_exact_forward_and_back_and_other_events_are_ignored(
    fifos: Callable[[str], Fifo], closing: list[EvdevEncoder]
) -> None:
    fifo = fifos("fl")
    enc, _ = start(fifo, closing)
    assert isinstance(enc, CountSource)
    noise = rec(EV_MSC, 4, 99) + rec(EV_REL, REL_Y, 5) + rec(EV_SYN, SYN_REPORT, 0)
    data = steps(1234) + noise + steps(234, forward=False, t0_s=200.0) + noise
    # written in uneven chunks, so records arrive split across reads
    for i in range(0, len(data), 1000):
        fifo.write(data[i : i + 1000])
    n_records = len(data) // EVENT_SIZE
    wait_for(lambda: enc.events == n_records, 10.0, "the reader")
    snap = enc.snapshot()
    assert snap.count == 1234 - 234
    assert snap.illegal == 0
    assert snap.integrity_error is None
    assert snap.tick == pytest.approx(200.0 + 233 * 1e-4)


def test_invert_negates_the_count(
    fifos: Callable[[str], Fifo], closing: list[EvdevEncoder]
) -> None:
    fifo = fifos("fr")
    enc, _ = start(fifo, closing, invert=True)
    fifo.write(steps(40))
    wait_for(lambda: enc.events == 80, 10.0, "the reader")
    assert enc.snapshot().count == -40


def test_one_pass_reads_a_whole_batch(
    fifos: Callable[[str], Fifo], closing: list[EvdevEncoder]
) -> None:
    fifo = fifos("rr")
    fifo.write(steps(1000))  # 2000 records queued before the reader starts
    enc, reader = start(fifo, closing, batch_s=0.2)
    wait_for(lambda: enc.events == 2000, 10.0, "the reader")
    assert enc.snapshot().count == 1000
    assert reader.passes <= 2  # one read() per batch, not one per event


def test_syn_dropped_latches_an_integrity_error(
    fifos: Callable[[str], Fifo], closing: list[EvdevEncoder]
) -> None:
    fifo = fifos("rl")
    enc, _ = start(fifo, closing)
    fifo.write(steps(10))
    wait_for(lambda: enc.events == 20, 10.0, "the reader")
    assert enc.snapshot().integrity_error is None
    fifo.write(rec(EV_SYN, SYN_DROPPED, 0) + rec(EV_REL, REL_X, -1) + rec(EV_SYN, SYN_REPORT, 0))
    wait_for(lambda: enc.snapshot().integrity_error is not None, 10.0, "the reader")
    err = enc.snapshot().integrity_error
    assert err is not None and "SYN_DROPPED" in err and str(fifo.path) in err
    fifo.write(steps(5))
    wait_for(lambda: enc.events == 33, 10.0, "the reader")
    snap = enc.snapshot()
    assert snap.integrity_error == err  # latched
    assert snap.count == 16


def test_a_device_that_goes_away_is_an_integrity_error_not_a_hang(
    fifos: Callable[[str], Fifo], closing: list[EvdevEncoder]
) -> None:
    gone, stays = fifos("gone"), fifos("stays")
    a = EvdevEncoder(gone.r, wheel="FL", label="FL-device")
    b = EvdevEncoder(stays.r, wheel="FR", label="FR-device")
    closing += [a, b]
    EvdevReader([a, b], 0.005).start()
    gone.write(steps(3))
    gone.hang_up()
    wait_for(lambda: a.snapshot().integrity_error is not None, 10.0, "the reader")
    t0 = time.monotonic()
    snap = a.snapshot()
    assert time.monotonic() - t0 < 0.5  # snapshot never waits for the reader
    assert snap.count == 3
    assert "FL-device" in (snap.integrity_error or "")
    stays.write(steps(7))  # the other wheel keeps counting
    wait_for(lambda: b.events == 14, 10.0, "the reader")
    assert (b.snapshot().count, b.snapshot().integrity_error) == (7, None)


def test_a_stalled_reader_is_reported(
    fifos: Callable[[str], Fifo], closing: list[EvdevEncoder]
) -> None:
    fifo = fifos("stall")
    now = [1000.0]
    enc = EvdevEncoder(fifo.r, wheel="FL", label="x")
    closing.append(enc)
    reader = EvdevReader([enc], 10.0, clock=lambda: now[0]).start()  # sleeps 10 s per pass
    wait_for(lambda: reader.passes >= 1, 10.0, "the reader")
    assert enc.snapshot().integrity_error is None
    now[0] += 30.0  # no pass for 30 s on the reader's clock
    err = enc.snapshot().integrity_error
    assert err is not None and "stalled" in err


def test_sampler_turns_evdev_counts_into_wheel_speeds(
    fifos: Callable[[str], Fifo], closing: list[EvdevEncoder]
) -> None:
    cfg = config.load()
    pipes = {w: fifos(w) for w in cfg.geometry.wheels}
    cfg = config.from_dict(
        {"encoders": {"evdev": {"devices": {w: str(f.path) for w, f in pipes.items()}}}}
    )
    opened: list[str] = []

    def open_fifo(spec: str, wheel: str) -> tuple[int, str]:
        opened.append(spec)
        return pipes[wheel].r, f"fifo {wheel}"

    sources = evdev_sources_from_config(cfg, open_device=open_fifo)
    closing += sources
    assert opened == [str(pipes[w].path) for w in cfg.geometry.wheels]
    sampler = WheelSampler(sources, cfg.encoders.counts_per_rev, cfg.period_s)
    sampler.sample(0.0)
    for i, w in enumerate(cfg.geometry.wheels):
        pipes[w].write(steps(100 * (i + 1)))
    wait_for(lambda: [s.events for s in sources] == [200, 400, 600, 800], 10.0, "the reader")
    reading = sampler.sample(0.1)
    assert reading.delta_counts == (100, 200, 300, 400)
    assert reading.speeds_rad_s[0] == pytest.approx(100 / 1920 * 2 * 3.141592653589793 / 0.1)


def test_default_device_is_the_overlays_udev_link() -> None:
    cfg = config.load()
    assert (
        default_device(cfg.encoders.pins["FR"][0]) == "/dev/input/by-path/platform-rotary@d-event"
    )


def test_one_error_names_every_wheel_that_cannot_open_and_nothing_stays_open(
    fifos: Callable[[str], Fifo],
) -> None:
    cfg = config.load()
    ok = fifos("ok")

    def open_some(spec: str, wheel: str) -> tuple[int, str]:
        if wheel == "FL":
            return os.dup(ok.r), "fl"
        raise HardwareError(f"encoders.evdev.devices.{wheel}: no input device {spec}")

    with pytest.raises(HardwareError) as e:
        evdev_sources_from_config(cfg, open_device=open_some)
    text = str(e.value)
    assert "\n" not in text
    for w in ("FR", "RR", "RL"):
        assert f"encoders.evdev.devices.{w}" in text
    assert "platform-rotary@1a-event" in text  # RR's pin A is GPIO 26


def test_missing_python_evdev_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "evdev", None)  # `import evdev` now raises ImportError
    with pytest.raises(HardwareError, match=r"robotd\[evdev\]"):
        open_input_device("/dev/input/event0", "FL")


def test_python_evdev_refuses_what_is_not_an_input_device(
    fifos: Callable[[str], Fifo], tmp_path: Path
) -> None:
    fifo = fifos("notinput")
    with pytest.raises(HardwareError, match=r"FL: .* is not an input event device"):
        open_input_device(str(fifo.path), "FL")
    with pytest.raises(HardwareError, match=r"RR: no input device /"):
        open_input_device(str(tmp_path / "absent"), "RR")
    with pytest.raises(HardwareError, match="no input device named 'rotary@5'"):
        open_input_device("rotary@5", "FL")


@pytest.mark.parametrize(
    ("evdev", "expected"),
    [
        ({"devices": {"XX": "/dev/input/event3"}}, "encoders.evdev.devices.XX: not a wheel"),
        ({"devices": {"FL": 3}}, "encoders.evdev.devices.FL: must be a non-empty string"),
        ({"batch_s": 0.05}, "encoders.evdev.batch_s: 0.05 s is 229 steps"),
        ({"batch_s": 0}, "encoders.evdev.batch_s: must be > 0"),
    ],
)
def test_config_keys_are_validated(evdev: dict[str, object], expected: str) -> None:
    with pytest.raises(ConfigError) as e:
        config.from_dict({"encoders": {"evdev": evdev}})
    assert any(expected in p for p in e.value.problems), e.value.problems


def test_a_wheel_whose_device_goes_away_faults_the_core_and_zeroes_the_motors(
    fifos: Callable[[str], Fifo], closing: list[EvdevEncoder], mock_factory: Any
) -> None:
    from robotd.core import ControlCore
    from robotd.motors import MotorSet

    cfg = config.load(None, ["commands.enabled=true"])
    pipes = {w: fifos(w) for w in cfg.geometry.wheels}
    sources = evdev_sources_from_config(
        cfg, open_device=lambda spec, wheel: (pipes[wheel].r, f"fifo-{wheel}")
    )
    closing += sources
    motors = MotorSet.from_config(cfg, mock_factory)
    try:
        core = ControlCore(cfg, WheelSampler(sources, 1920, cfg.period_s), motors)
        core.start_trial(5.0, 6.54, 0.0)
        t = 0.0
        for i in range(1, 4):  # every wheel turns: 200 counts a period, no fault
            for f in pipes.values():
                f.write(steps(200))
            n = 400 * i
            wait_for(lambda: all(s.events == n for s in sources), 10.0, "the reader")  # noqa: B023
            t += 0.1
            sample = core.tick(t)
            assert not sample.faults and max(abs(d) for d in sample.wheels.duty) > 0
            assert sample.wheels.counts == (200 * i,) * 4
        pipes["RR"].hang_up()
        wait_for(lambda: sources[2].snapshot().integrity_error, 10.0, "the hang-up")
        sample = core.tick(t + 0.1)
        assert core.state == "fault"
        assert tuple(map(str, sample.faults)) == ("count_integrity:RR",)
        assert "fifo-RR closed" in (core.stop_reason or ""), core.stop_reason
        assert list(motors.duties) == [0.0] * 4
    finally:
        motors.close()


_HIDE_EVDEV = "import sys; sys.modules['evdev'] = None; from robotd.cli import run; run()"


@pytest.mark.parametrize("evdev_hidden", [False, True], ids=["as-installed", "evdev-missing"])
def test_robotd_run_without_the_devices_is_one_line_and_exit_3(evdev_hidden: bool) -> None:
    """The daemon as a subprocess with ``encoders.source: evdev`` on a machine without the
    overlays: one line naming every wheel (or the missing python-evdev once), no traceback."""
    import subprocess

    entry = ["-c", _HIDE_EVDEV] if evdev_hidden else ["-m", "robotd"]
    args = ["run", "--set", "hardware.pin_factory=mock", "--set", "encoders.source=evdev"]
    res = subprocess.run(
        [sys.executable, *entry, *args],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
    )
    assert res.returncode == 3, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("robotd: "), res.stderr
    try:
        import evdev  # noqa: F401

        missing = evdev_hidden
    except ImportError:
        missing = True
    if missing:
        assert lines[0].count("robotd[evdev]") == 1, lines[0]
    else:
        for w, dev in (("FL", "5"), ("FR", "d"), ("RR", "1a"), ("RL", "14")):
            assert f"encoders.evdev.devices.{w}: no input device " in lines[0]
            assert f"/dev/input/by-path/platform-rotary@{dev}-event" in lines[0]
        assert lines[0].count("robotd overlays") == 1
