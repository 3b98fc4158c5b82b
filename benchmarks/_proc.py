"""Helpers for the process benchmarks (real time, fleet): ports, /proc CPU, a CPU hog.

CPU time comes from ``/proc/<pid>/stat`` (utime + stime, clock ticks) for a process and
``/proc/<pid>/task/<tid>/stat`` + ``comm`` per thread; Linux only.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CLK_TCK = os.sysconf("SC_CLK_TCK")
ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (ask the OS, then close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stat_cpu_s(path: Path) -> float | None:
    """utime + stime in seconds from a ``stat`` file; None if it is gone."""
    try:
        text = path.read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # after "pid (comm) "
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15 of stat(5)


def process_cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system) used so far by process `pid` (all its threads)."""
    return _stat_cpu_s(Path(f"/proc/{pid}/stat"))


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds per thread name (``comm``) of process `pid`; same-named threads summed."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            name = (task / "comm").read_text().strip()
        except OSError:
            continue
        cpu = _stat_cpu_s(task / "stat")
        if cpu is not None:
            out[name] = out.get(name, 0.0) + cpu
    return out


@dataclass
class CpuSample:
    """One reading of a process's CPU: monotonic wall `t_s`, total and per-thread seconds."""

    t_s: float
    total_s: float
    threads: dict[str, float] = field(default_factory=dict)


def sample_cpu(pid: int, *, threads: bool = False) -> CpuSample | None:
    total = process_cpu_s(pid)
    if total is None:
        return None
    return CpuSample(time.monotonic(), total, thread_cpu_s(pid) if threads else {})


def percent_of_core(a: CpuSample, b: CpuSample) -> float:
    """CPU between two samples as a percentage of one core."""
    return 100.0 * (b.total_s - a.total_s) / max(1e-9, b.t_s - a.t_s)


@contextlib.contextmanager
def cpu_hog() -> Iterator[subprocess.Popen[bytes]]:
    """A subprocess spinning on one core for the duration of the block (then killed)."""
    p = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield p
    finally:
        p.kill()
        p.wait(timeout=5)


def stop(p: subprocess.Popen[bytes], timeout_s: float = 5.0) -> None:
    """SIGTERM, then SIGKILL after `timeout_s`; waits for the process."""
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=timeout_s)


def env() -> dict[str, str]:
    """The environment for robotd subprocesses: this checkout first on PYTHONPATH."""
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [e.get("PYTHONPATH")])])
    e.setdefault("PYTHONUNBUFFERED", "1")
    return e


def percentiles(values: list[float], qs: tuple[float, ...] = (50, 99)) -> list[float]:
    if not values:
        return [float("nan")] * len(qs)
    return [float(v) for v in np.percentile(np.asarray(values, dtype=float), qs)]


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


def steal_s() -> float:
    """CPU time the hypervisor took from this VM's vCPUs so far, summed (s; 0 on bare metal)."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
    except OSError:
        return 0.0
    return int(fields[8]) / CLK_TCK if len(fields) > 8 else 0.0
