"""``robotd`` with CPU accounting for the real-time benchmark: ``python -m benchmarks._simrun sim ...``.

It is ``robotd.cli.main`` unchanged, plus two measurements that do not alter what runs:

- every Python thread's OS name is set to its ``threading`` name (prctl PR_SET_NAME, first
  15 bytes), so ``/proc/<pid>/task/*/comm`` tells ``robotd-control`` from
  ``robotd-estimat...`` and from Zenoh's own threads (Python 3.11 does not do this);
- ``SimulatedRobot.advance_to`` (physics, edge generation, and the encoder callbacks that
  the edges trigger) is timed with ``time.thread_time`` in whichever thread calls it.

At exit it writes a JSON report to the path in ``$ROBOTD_BENCH_REPORT``: ``sim_cpu_s``,
``sim_calls``, ``sim_first_s`` / ``sim_last_s`` (monotonic), ``edges``, ``process_cpu_s``.
"""

from __future__ import annotations

import atexit
import ctypes
import json
import os
import sys
import threading
import time
from typing import Any

_PR_SET_NAME = 15
_report: dict[str, Any] = {"sim_cpu_s": 0.0, "sim_calls": 0, "edges": 0}


def _name_threads() -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return
    original = threading.Thread.run

    def run(self: threading.Thread) -> None:
        libc.prctl(_PR_SET_NAME, self.name.encode()[:15], 0, 0, 0)
        original(self)

    threading.Thread.run = run  # type: ignore[method-assign]


def _time_simulator() -> None:
    from robotd.sim.backend import SimulatedRobot

    original = SimulatedRobot.advance_to

    def advance_to(self: SimulatedRobot, t: float) -> int:
        c0 = time.thread_time()
        n = original(self, t)
        _report["sim_cpu_s"] += time.thread_time() - c0
        _report["sim_calls"] += 1
        _report["edges"] += n
        now = time.monotonic()
        _report.setdefault("sim_first_s", now)
        _report["sim_last_s"] = now
        return n

    SimulatedRobot.advance_to = advance_to  # type: ignore[method-assign]


def _write() -> None:
    path = os.environ.get("ROBOTD_BENCH_REPORT")
    if path:
        _report["process_cpu_s"] = time.process_time()
        with open(path, "w", encoding="utf-8") as f:
            json.dump(_report, f)


def main() -> int:
    _name_threads()
    _time_simulator()
    atexit.register(_write)
    from robotd.cli import main as robotd_main

    return robotd_main(sys.argv[1:])


if __name__ == "__main__":
    raise SystemExit(main())
