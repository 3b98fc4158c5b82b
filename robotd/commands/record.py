"""``robotd record``: the command line of `robotd.laptop.record` (``robotd record OUT.mcap``: record every topic of the chosen robots to an MCAP file)."""

from __future__ import annotations

import argparse
import sys
import time

from robotd.bus import RobotBus
from robotd.errors import InputError
from robotd.laptop.mcapio import McapRecorder, RecordingWriteError
from robotd.laptop.record import LiveRecorder, StopSignals, check_out_path, write_failure_summary


def configure(parser: argparse.ArgumentParser, name: str) -> None:
    from robotd.bus import add_network_args

    parser.add_argument("out", metavar="OUT.mcap", help="the MCAP file to write")
    add_network_args(parser)
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--label", default="", help="a label stored in the file (e.g. the road)")
    parser.add_argument(
        "--force", "-f", action="store_true", help="overwrite OUT.mcap if it exists"
    )


def main(args: argparse.Namespace) -> int:
    from robotd.bus import open_from_args

    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration must be > 0, got {args.duration}")
    out = check_out_path(args.out, args.force)
    robots = tuple(args.robot or ())
    with open_from_args(args) as session, StopSignals() as stop:
        bus = RobotBus(session, robots).start()
        recorder = McapRecorder(out, label=args.label, tool="robotd record")
        live = LiveRecorder(bus, recorder)
        until = f"for {args.duration:g} s" if args.duration else "Ctrl-C to stop"
        print(
            f"recording {', '.join(robots) or 'every robot'} to {out} ({until})",
            file=sys.stderr,
        )
        start = time.monotonic()
        last_note = start
        failure: RecordingWriteError | None = None
        try:
            while not stop.requested:
                if args.duration is not None and time.monotonic() - start >= args.duration:
                    break
                live.pump(0.2)
                if time.monotonic() - last_note >= 5.0:
                    last_note = time.monotonic()
                    print(
                        f"  {recorder.message_count} messages from "
                        f"{', '.join(sorted(live.online)) or 'no robot online'}",
                        file=sys.stderr,
                    )
        except KeyboardInterrupt:
            pass
        except RecordingWriteError as e:
            failure = e
        finally:
            bus.close()
            live.wait_configs(1.0)
            try:
                if failure is None:
                    for ev in bus.drain():
                        live.take(ev)
                recorder.close()
            except RecordingWriteError as e:
                failure = e
    if failure is not None:
        raise InputError(write_failure_summary(out, failure, recorder.message_count))
    counts = recorder.topic_counts
    print(
        f"wrote {out}: {recorder.message_count} messages on {len(counts)} topics"
        + (f"; {recorder.dropped} non-JSON payloads skipped" if recorder.dropped else ""),
        file=sys.stderr,
    )
    for robot, err in sorted(live.config_errors.items()):
        if robot not in live.configs:
            print(f"robotd: warning: no config stored for {robot}: {err}", file=sys.stderr)
    if not counts:
        print("robotd: warning: no robot published anything while recording", file=sys.stderr)
    return 0
