"""Latency from a sample's ``stamp`` to an independent Zenoh subscriber on the same machine.

`robotd sim` runs as a subprocess (a trial, so the simulator, PI loops and both filters
are busy) and connects over tcp/127.0.0.1 to a subscriber in this process; the latency of
each message is the subscriber's ``time.time()`` at arrival minus the message's
``stamp`` (read right after the period's counts, on the same wall clock). For ``wheels``
it is the control period's work after the read (safety checks, PI, motors), JSON encoding
and the Zenoh put, all on the control thread, plus Zenoh's loopback; for ``estimate/*``
also the hand-off to the estimator thread and the filters. Goals (issue 12): at 10 Hz,
wheels p50 <= 1 ms and p99 <= 3 ms, estimates p50 <= 2 ms.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
NOTES = (
    "bench_latency: robotd sim subprocess + subscriber on one 2-core machine shared with "
    "other jobs; the tail is the machine's scheduling (field notes: plain TCP p99 0.4-3.4 ms). "
    "The wheels message is put by the control thread itself, right after the period; each "
    "estimate is put as soon as its filter has run; the estimator thread runs on the CPU "
    "the control thread handed the sample over on (loops.CpuFollower), leaving the other "
    "core to Zenoh's I/O threads; Zenoh's tx thread runs SCHED_FIFO one below the control thread (loops.TxPriority). 'Zenoh alone' is stamped right before "
    "its put, the daemon's messages at the counts read (about 0.3 ms of period work "
    "earlier); both are received by the same kind of subscriber callback in this process. "
    "The 1-minute load average at the end of each run is in the table."
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def measure(duration_s: float, rate_hz: float) -> dict[str, np.ndarray]:
    """Latencies in ms per key kind ('wheels', 'ukf', 'kf') over one trial of `duration_s`."""
    import zenoh

    ep = f"tcp/127.0.0.1:{_free_port()}"
    robot = f"bench{os.getpid()}"
    conf = {
        "mode": "peer",
        "listen": {"endpoints": [ep]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    lat: dict[str, list[float]] = {"wheels": [], "ukf": [], "kf": []}
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        t = time.time()
        key = str(sample.key_expr)
        msg = json.loads(sample.payload.to_bytes())
        kind = "wheels" if key.endswith("/wheels") else key.rsplit("/", 1)[-1]
        with lock:
            lat.setdefault(kind, []).append((t - msg["stamp"]) * 1e3)

    with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))) as session:
        subs = [
            session.declare_subscriber(f"robotd/{robot}/wheels", on_sample),
            session.declare_subscriber(f"robotd/{robot}/estimate/*", on_sample),
        ]
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        cmd = [
            sys.executable, "-m", "robotd", "sim", "--connect", ep,
            "--duration", str(duration_s),
            "--set", f"robot.name={robot}", "--set", f"control.rate_hz={rate_hz}",
        ]  # fmt: skip
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, timeout=duration_s + 60)
        if proc.returncode != 0:
            raise RuntimeError(f"robotd sim failed: {proc.stderr.decode(errors='replace')[-2000:]}")
        time.sleep(0.2)
        for s in subs:
            s.undeclare()
    return {k: np.array(v) for k, v in lat.items()}


_BASELINE_PUB = """
import json, sys, time, zenoh
conf = {"mode": "peer", "connect": {"endpoints": [sys.argv[1]]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))) as s:
    pub = s.declare_publisher("bench/baseline", congestion_control=zenoh.CongestionControl.DROP,
                              express=True)
    time.sleep(1.0)
    for _ in range(int(sys.argv[2])):
        time.sleep(float(sys.argv[3]))
        pub.put(json.dumps({"stamp": time.time(), "pad": "x" * 350}))
    time.sleep(0.3)
"""


def baseline(duration_s: float, rate_hz: float) -> np.ndarray:
    """Zenoh alone, the same minute: a plain publisher process puts a wheels-sized JSON at
    `rate_hz` to a subscriber here (ms from its stamp). What the machine's scheduling and
    Zenoh's loopback cost without robotd; the daemon's figures sit on top of it."""
    import zenoh

    ep = f"tcp/127.0.0.1:{_free_port()}"
    conf = {
        "mode": "peer",
        "listen": {"endpoints": [ep]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    lat: list[float] = []

    def on_sample(sample: Any) -> None:
        t = time.time()
        lat.append((t - json.loads(sample.payload.to_bytes())["stamp"]) * 1e3)

    n = int(duration_s * rate_hz)
    with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))) as session:
        sub = session.declare_subscriber("bench/baseline", on_sample)
        cmd = [sys.executable, "-c", _BASELINE_PUB, ep, str(n), str(1.0 / rate_hz)]
        subprocess.run(cmd, capture_output=True, timeout=duration_s + 60, check=True)
        sub.undeclare()
    return np.array(lat)


def _load() -> float:
    try:
        return float(os.getloadavg()[0])
    except OSError:
        return float("nan")


def run(quick: bool = False) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for rate_hz in (10.0, 50.0):
        # 60 s at 10 Hz: 600 messages, so p99 is the 6th-largest latency, not the 2nd
        duration_s = 5.0 if quick else (60.0 if rate_hz == 10.0 else 20.0)
        lat = measure(duration_s, rate_hz)
        load = _load()
        w = lat["wheels"]
        tag = f"{rate_hz:g} Hz"
        goal = rate_hz == 10.0
        p50, p99 = (float(np.percentile(w, q)) for q in (50, 99))
        rows += [
            {"name": f"wheels latency p50 ({tag})", "value": p50, "unit": "ms", "goal": "<= 1 ms" if goal else "", "ok": p50 <= 1.0 if goal else None},
            {"name": f"wheels latency p99 ({tag})", "value": p99, "unit": "ms", "goal": "<= 3 ms" if goal else "", "ok": p99 <= 3.0 if goal else None},
            {"name": f"wheels latency max ({tag})", "value": float(w.max()), "unit": "ms", "goal": "", "ok": None},
            {"name": f"wheels messages ({tag})", "value": int(w.size), "unit": "msgs", "goal": "", "ok": None},
        ]  # fmt: skip
        for kind in ("ukf", "kf"):
            e = lat[kind]
            e50, e99 = (float(np.percentile(e, q)) for q in (50, 99))
            rows += [
                {"name": f"estimate/{kind} latency p50 ({tag})", "value": e50, "unit": "ms", "goal": "<= 2 ms" if goal else "", "ok": e50 <= 2.0 if goal else None},
                {"name": f"estimate/{kind} latency p99 ({tag})", "value": e99, "unit": "ms", "goal": "", "ok": None},
            ]  # fmt: skip
        rows.append({"name": f"load average, 1 min ({tag} run)", "value": load, "unit": "", "goal": "", "ok": None})  # fmt: skip
        if goal:
            b = baseline(duration_s, rate_hz)
            rows += [
                {"name": f"Zenoh alone, same machine: p50 ({tag})", "value": float(np.percentile(b, 50)), "unit": "ms", "goal": "", "ok": None},
                {"name": f"Zenoh alone, same machine: p99 ({tag})", "value": float(np.percentile(b, 99)), "unit": "ms", "goal": "", "ok": None},
            ]  # fmt: skip
    return rows


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        print(f"{r['name']:40s} {r['value']:10.3f} {r['unit']:5s} {r['goal']:8s} {r['ok']}")
