"""``robotd trial``: the paper's experiment from the laptop.

Checks that the robot accepts commands, records all of its topics (plus its effective
config from the ``config`` queryable and the label) to one MCAP file, sends ``cmd/trial``,
waits for the trial to end, and prints a one-line summary: mean vx, peak |wz|, mean NIS.
``--repeat N`` runs N trials, prompting between them to reposition the robot. Ctrl-C
sends ``cmd/stop`` and keeps what was recorded.
"""

from __future__ import annotations

import math
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from robotd import messages
from robotd.bus import SAMPLE, Event, RobotBus
from robotd.errors import InputError, RobotdError
from robotd.laptop.mcapio import (
    META_TRIAL,
    McapRecorder,
    RecordingWriteError,
    read_recording,
    to_run_record,
)
from robotd.text import clean

_LABEL_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_label(label: str) -> str:
    """`label` if it can name a trial file, else InputError saying what a label may hold."""
    if not _LABEL_RE.match(label):
        raise InputError(f"--label must be 1-64 letters, digits, '_', '-', '.'; got {label!r}")
    return label


@dataclass
class TrialResult:
    path: Path
    robot: str
    label: str
    samples: int
    mean_vx_m_s: float
    peak_abs_wz_rad_s: float
    mean_nis: dict[str, float]
    end: str  # how the trial ended: "done", "fault: ...", "interrupted", "timeout"

    def summary(self) -> str:
        nis = " ".join(f"{k} {v:.2f}" for k, v in self.mean_nis.items())
        return (
            f"{self.robot} {self.label}: {self.end}, {self.samples} samples, "
            f"mean vx {self.mean_vx_m_s * 100:.1f} cm/s, peak |wz| {self.peak_abs_wz_rad_s:.3f}"
            f" rad/s, mean NIS {nis or '-'} -> {self.path}"
        )


def trial_path(out_dir: Path, robot: str, label: str, now: float | None = None) -> Path:
    """``<out>/<robot>-<label>-<YYYYmmdd-HHMMSS>[-k].mcap``, never an existing file."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    p = out_dir / f"{robot}-{label}-{stamp}.mcap"
    k = 1
    while p.exists():
        k += 1
        p = out_dir / f"{robot}-{label}-{stamp}-{k}.mcap"
    return p


def _faults_text(status: messages.Status) -> str:
    """The robot's faults as one printable line (a peer's strings: robotd.text.clean)."""
    return clean("; ".join(map(str, status.faults)) or "unknown", 200)


def _check_accepts(robot: str, status: messages.Status | None) -> None:
    if status is None:
        raise RobotdError(
            f"robot {robot!r} did not answer the status query; it may be an older robotd"
        )
    if not status.commands_enabled:
        raise RobotdError(
            f"robot {robot!r} does not accept commands (commands.enabled is false in its "
            "config); enable it on the robot, e.g. `robotd run --set commands.enabled=true`"
        )
    if status.state is messages.State.RUNNING:
        raise RobotdError(
            f"robot {robot!r} is already running ({status.mode}); wait or send a stop first"
        )
    if status.state is messages.State.FAULT:
        raise RobotdError(
            f"robot {robot!r} has latched faults ({_faults_text(status)}); check the robot, then rerun "
            "with --reset to clear them"
        )


def run_one(
    bus: RobotBus,
    robot: str,
    path: Path,
    *,
    label: str,
    duration_s: float,
    setpoint_rad_s: float | None,
    log: TextIO,
    accept_timeout_s: float = 3.0,
    reset: bool = False,
) -> TrialResult:
    """One trial: record, command, wait for the end, finish the file, summarise."""
    from robotd.laptop.record import LiveRecorder

    status = bus.fetch_status(robot)
    if reset and status is not None and status.state is messages.State.FAULT:
        print(f"clearing the faults of {robot}: {_faults_text(status)}", file=log)
        bus.send(robot, messages.ResetCommand())
        deadline = time.monotonic() + accept_timeout_s
        while status is not None and status.state is messages.State.FAULT:
            if time.monotonic() >= deadline:
                break
            time.sleep(0.1)
            status = bus.fetch_status(robot)
    _check_accepts(robot, status)
    assert status is not None
    cfg = bus.fetch_config(robot)
    setpoint = setpoint_rad_s
    if setpoint is None:
        setpoint = float(cfg.get("control", {}).get("setpoint_rad_s", 6.54))
    limit = float(cfg.get("commands", {}).get("max_trial_duration_s", math.inf))
    if duration_s > limit:
        raise InputError(f"--duration {duration_s:g} is over the robot's limit of {limit:g} s")
    recorder = McapRecorder(
        path,
        label=label,
        tool="robotd trial",
        info={"robot": robot, "duration_s": duration_s, "setpoint_rad_s": setpoint},
    )
    live = LiveRecorder(bus, recorder)
    live._asked.add(robot)  # the config is stored below, not fetched again
    recorder.add_config(robot, cfg)
    rejected0 = status.rejected
    end = "timeout"
    first_seq: int | None = None
    last_seq: int | None = None
    sent_ns = 0
    failure: RecordingWriteError | None = None
    try:
        live.pump(0.3)  # some idle samples before the start
        sent_ns = time.time_ns()
        bus.send(robot, messages.TrialCommand(duration_s=duration_s, setpoint_rad_s=setpoint))
        print(f"trial started on {robot}: {duration_s:g} s at {setpoint:g} rad/s", file=log)
        started = time.monotonic()
        running = False
        deadline = started + accept_timeout_s
        while True:
            for ev in live.pump(0.1):
                w = _wheels(ev, robot)
                if w is not None and ev.recv_ns > sent_ns:
                    active = any(abs(s) > 0 for s in w.setpoint)
                    if active and first_seq is None:
                        first_seq, running = w.seq, True
                        deadline = time.monotonic() + duration_s + 3.0
                    if active and first_seq is not None and w.seq >= first_seq:
                        last_seq = w.seq
                    if not active and running:
                        end = "done"
                st = _status(ev, robot)
                if st is not None:
                    if st.state is messages.State.FAULT:
                        end = "fault: " + _faults_text(st)
                    elif st.state is messages.State.STOPPED and running:
                        end = "stopped: " + clean(st.stop_reason or "unknown")
                    elif st.rejected > rejected0 and not running:
                        raise RobotdError(
                            f"robot {robot!r} rejected the trial command "
                            "(see its log; status.rejected went up)"
                        )
                if ev.kind == "offline" and ev.robot == robot:
                    end = "robot went offline"
            if end != "timeout":
                break
            if time.monotonic() >= deadline:
                if not running:
                    raise RobotdError(
                        f"robot {robot!r} did not start the trial within {accept_timeout_s:g} s"
                    )
                break
        live.pump(0.3)  # the last estimates after the stop
    except KeyboardInterrupt:
        end = "interrupted"
        bus.send(robot, messages.StopCommand(reason="robotd trial interrupted"))
    except RecordingWriteError as e:  # a full disk: stop the robot, keep what was written
        end = "recording failed"
        bus.send(robot, messages.StopCommand(reason="robotd trial: cannot write the recording"))
        failure = e
    finally:
        if end == "timeout" and first_seq is not None:
            bus.send(robot, messages.StopCommand(reason="robotd trial: no end seen"))
        try:
            if failure is None:
                for ev in bus.drain():
                    live.take(ev)
                if first_seq is not None:
                    recorder.add_metadata(
                        META_TRIAL,
                        {
                            "robot": robot,
                            "label": label,
                            "first_seq": first_seq,
                            "last_seq": last_seq if last_seq is not None else first_seq,
                            "end": end,
                            "duration_s": duration_s,
                            "setpoint_rad_s": setpoint,
                            "sent_ns": sent_ns,
                        },
                    )
        except RecordingWriteError as e:
            failure = e
        try:
            recorder.close()
        except RecordingWriteError as e:
            failure = failure or e
    if failure is not None:
        from robotd.laptop.record import write_failure_summary

        raise InputError(write_failure_summary(path, failure, recorder.message_count))
    return summarise(path, robot, end)


def summarise(path: Path, robot: str, end: str) -> TrialResult:
    """Read a trial file back and compute its one-line summary."""
    import numpy as np

    rec = read_recording(path)
    run = to_run_record(rec, robot)
    kinds = list(run.estimates)
    primary = kinds[0] if kinds else None
    src = run.estimates[primary].mean if primary else run.raw
    with np.errstate(all="ignore"):
        vx = float(np.nanmean(src[:, 0])) if run.steps else float("nan")
        wz = float(np.nanmax(np.abs(src[:, 2]))) if run.steps else float("nan")
        nis = {k: float(np.nanmean(e.nis)) for k, e in run.estimates.items()}
    return TrialResult(path, robot, rec.label, run.steps, vx, wz, nis, end)


def _wheels(ev: Event, robot: str) -> messages.Wheels | None:
    if ev.kind != SAMPLE or ev.robot != robot or ev.leaf != (messages.WHEELS,):
        return None
    try:
        return messages.Wheels.decode(ev.payload)
    except InputError:
        return None


def _status(ev: Event, robot: str) -> messages.Status | None:
    if ev.kind != SAMPLE or ev.robot != robot or ev.leaf != (messages.STATUS,):
        return None
    try:
        return messages.Status.decode(ev.payload)
    except InputError:
        return None


def prompt_next(n: int, total: int, robot: str) -> None:
    """Ask the operator on stderr to reposition `robot` for trial `n` of `total`; InputError
    when stdin is closed (no terminal: use --yes)."""
    print(
        f"reposition {robot} for trial {n}/{total}, then press Enter (Ctrl-C to stop) ",
        end="",
        file=sys.stderr,
        flush=True,
    )
    line = sys.stdin.readline()
    if line == "":
        raise InputError("no terminal to prompt on; use --yes to run repeated trials unattended")
