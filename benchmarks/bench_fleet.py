"""Fleet: 10 ``robotd sim`` processes with distinct names and one ``robotd watch --json``.

Two layouts, each its own run on 127.0.0.1:

- peer: the watcher listens, every robot connects to it (one network segment);
- router: a router-mode Zenoh session in its own process (benchmarks/_router.py, the same
  Rust core as zenohd) listens; every robot and the watcher are clients of it.

Lost messages are counted by ``seq`` per robot per topic (``wheels``, ``estimate/ukf``,
``estimate/kf``) in the watcher's JSON lines, against the seqs each robot published
(0 .. its final status's ``samples``). CPU comes from /proc (utime + stime) while every
robot runs. Run alone: ``python -m benchmarks.bench_fleet [--quick]``.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import IO, Any

from benchmarks import _proc

NOTES = """
Method: 10 `robotd sim --duration 60` processes (15 s with --quick, peer layout only),
named fleet00..fleet09, each publishing `wheels` and `estimate/{ukf,kf}` at 10 Hz and a
status at 1 Hz, and one `robotd watch --json` printing every message as a JSON line
into a pipe this benchmark reads. Two layouts, one after the other: peer (the watcher
listens, the robots connect to it) and router (a router-mode session from
config/zenohd-fleet.json5 in its own process; robots and watcher are clients). Loss is
counted per robot per topic from `seq` against what each robot says it published (its
final status's `samples`): gaps inside the received range plus anything missing at
either end. "Before the route was up" counts samples a robot put before the watcher's
subscription reached it (Zenoh drops those silently); they are listed apart, not
hidden. CPU is utime+stime from /proc while all ten robots run, as % of one core.

Loss: robotd publishes with congestion control DROP and `express` (one batch per
message). With Zenoh's defaults (2 data batches per link, 1 ms wait before dropping) a
router in front of the watcher lost 10-26 of 4,560 messages in 15 s runs while
developing, on this machine loaded by other work (load average 5-8 on 2 cores): all
ten robots' traffic shares the one router-to-watcher link, so two batches hold under
10 ms of it and any scheduling stall longer than that drops. config/zenohd-fleet.json5
raises that link to 16 batches (Zenoh's maximum) and a 50 ms wait, which gave no loss
in the same conditions; the robots' own links use robotd's transport tuning (8 data
batches, 20 ms wait; robotd/transport.py). A stall longer than that budget would still
drop, by design: stale telemetry is not queued without bound.

CPU: the subscriber's cost is Python per message: the Zenoh callback, `messages.decode`
(JSON parsing and validation) and `json.dumps` of the printed line, about 300 messages
per second from ten robots. The robots' CPU is mostly the simulator in each control
thread (see the real-time figures).
"""

TOPICS = ("wheels", "estimate/ukf", "estimate/kf")


def _wait_port(port: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


class WatchReader:
    """Reads ``watch --json`` lines from a pipe: seqs per (robot, topic), statuses."""

    def __init__(self, stream: IO[bytes]) -> None:
        self.seqs: dict[tuple[str, str], list[int]] = defaultdict(list)
        self.status: dict[str, list[dict[str, Any]]] = defaultdict(list)
        self.events: list[tuple[str, str]] = []
        self.lines = 0
        self.bad = 0
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: IO[bytes]) -> None:
        for raw in stream:
            self.lines += 1
            try:
                obj = json.loads(raw)
            except ValueError:
                self.bad += 1
                continue
            robot = obj.get("robot", "?")
            if "event" in obj:
                self.events.append((robot, obj["event"]))
                continue
            key: str = obj.get("key", "")
            leaf = key.split("/", 2)[2] if key.count("/") >= 2 else key
            msg = obj.get("message", {})
            if leaf == "status":
                self.status[robot].append(msg)
            elif "seq" in msg:
                self.seqs[(robot, leaf)].append(int(msg["seq"]))

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)


def losses(seqs: list[int], last: int) -> tuple[int, int, int]:
    """(before the first received, gaps inside, missing after) for published seqs 0..last."""
    if not seqs:
        return last + 1, 0, 0
    got = sorted(set(seqs))
    inside = (got[-1] - got[0] + 1) - len(got)
    return got[0], inside, max(0, last - got[-1])


def measure(
    duration_s: float,
    n_robots: int = 10,
    *,
    layout: str = "peer",
    stagger_s: float = 0.15,
    robot_sets: tuple[str, ...] = (),
) -> dict[str, Any]:
    """One fleet run; the raw figures as a dict (see `run` for the rows)."""
    if layout not in ("peer", "router"):
        raise ValueError(f"layout must be peer or router, got {layout!r}")
    port = _proc.free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = _proc.env()
    names = [f"fleet{i:02d}" for i in range(n_robots)]
    procs: list[subprocess.Popen[bytes]] = []
    router: subprocess.Popen[bytes] | None = None
    watch: subprocess.Popen[bytes] | None = None
    cpu_watch: list[_proc.CpuSample] = []
    cpu_robots: list[list[_proc.CpuSample]] = [[] for _ in names]
    with tempfile.TemporaryDirectory(prefix="robotd-fleet-") as tmp:
        client_yaml = Path(tmp) / "client.yaml"
        client_yaml.write_text("zenoh:\n  mode: client\n")
        robot_mode: list[str] = []
        watch_cmd = [sys.executable, "-m", "robotd", "watch", "--json"]
        watch_cmd += ["--duration", f"{duration_s + 30 + n_robots * stagger_s:g}"]
        try:
            if layout == "router":
                router = subprocess.Popen(
                    [sys.executable, "-m", "benchmarks._router", ep],
                    cwd=_proc.ROOT,
                    env=env,
                    stderr=subprocess.DEVNULL,
                )
                if not _wait_port(port, 20):
                    raise RuntimeError("the Zenoh router did not start listening")
                robot_mode = ["--set", "zenoh.mode=client"]
                watch_cmd += ["--config", str(client_yaml), "--connect", ep]
            else:
                watch_cmd += ["--listen", ep]
            watch = subprocess.Popen(
                watch_cmd,
                cwd=_proc.ROOT,
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
            )
            assert watch.stdout is not None
            reader = WatchReader(watch.stdout)
            if layout == "peer" and not _wait_port(port, 20):
                raise RuntimeError("robotd watch did not start listening")
            time.sleep(0.5)
            load = _proc.loadavg()
            for name in names:
                cmd = [sys.executable, "-m", "robotd", "sim", "--duration", f"{duration_s:g}"]
                cmd += ["--connect", ep, "--set", f"robot.name={name}", *robot_mode]
                for item in robot_sets:
                    cmd += ["--set", item]
                with open(Path(tmp) / f"{name}.log", "wb") as log:
                    procs.append(
                        subprocess.Popen(
                            cmd, cwd=_proc.ROOT, env=env, stdout=subprocess.DEVNULL, stderr=log
                        )
                    )
                time.sleep(stagger_s)
            t0 = time.monotonic()
            deadline = t0 + duration_s + 60
            while time.monotonic() < deadline and any(p.poll() is None for p in procs):
                # CPU while every robot publishes, until the first one ends
                started = len({r for (r, _t) in list(reader.seqs)}) == n_robots
                if started and all(p.poll() is None for p in procs):
                    s = _proc.sample_cpu(watch.pid)
                    if s is not None:
                        cpu_watch.append(s)
                    for i, p in enumerate(procs):
                        rs = _proc.sample_cpu(p.pid)
                        if rs is not None:
                            cpu_robots[i].append(rs)
                time.sleep(0.5)
            for p in procs:
                try:
                    p.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    _proc.stop(p)
            time.sleep(1.0)  # the last samples and statuses reach the watcher
        finally:
            for p in procs:
                _proc.stop(p)
            if watch is not None:
                _proc.stop(watch)
            if router is not None:
                _proc.stop(router)
        reader.join(5)
        codes = [p.returncode for p in procs]
        failed = {}
        for name, code in zip(names, codes, strict=True):
            if code != 0:
                text = (Path(tmp) / f"{name}.log").read_text(errors="replace").strip()
                failed[name] = f"exit {code}: " + " | ".join(text.splitlines()[-3:])
    lost_inside = lost_after = before_route = 0
    per_topic: dict[str, int] = defaultdict(int)
    delivered = expected = dropped = 0
    missing_final: list[str] = []
    detail: list[str] = []
    for name in names:
        finals = [s for s in reader.status.get(name, []) if s.get("state") == "stopped"]
        if not finals:
            missing_final.append(name)
            statuses = reader.status.get(name, [])
            if not statuses:
                continue
            last_status = statuses[-1]
        else:
            last_status = finals[-1]
        dropped += int(last_status.get("dropped", 0))
        last_seq = int(last_status["samples"])  # seqs 0..samples (the final sample included)
        for topic in TOPICS:
            seqs = reader.seqs.get((name, topic), [])
            b, i, a = losses(seqs, last_seq)
            if i or a:
                have = set(seqs)
                gone = [q for q in range(min(have, default=0), last_seq + 1) if q not in have]
                detail.append(f"{name}/{topic}: {gone[:10]}")
            before_route += b
            lost_inside += i
            lost_after += a
            per_topic[topic] += i + a
            delivered += len(set(seqs))
            expected += last_seq + 1
    if len(cpu_watch) < 2:
        raise RuntimeError(
            f"{layout}: the robots were never all running together "
            f"({reader.lines} lines from watch; failed: {failed})"
        )
    robot_pcts = [_proc.percent_of_core(c[0], c[-1]) for c in cpu_robots if len(c) >= 2]
    return {
        "layout": layout,
        "robots": n_robots,
        "duration_s": duration_s,
        "load_before": load,
        "exit_codes": codes,
        "failed": failed,
        "lines": reader.lines,
        "bad_lines": reader.bad,
        "expected": expected,
        "delivered": delivered,
        "lost": lost_inside + lost_after,
        "lost_inside": lost_inside,
        "lost_after": lost_after,
        "before_route": before_route,
        "per_topic": dict(per_topic),
        "dropped_in_daemons": dropped,
        "missing_final_status": missing_final,
        "lost_detail": detail[:20],
        "watch_cpu_pct": _proc.percent_of_core(cpu_watch[0], cpu_watch[-1]),
        "watch_cpu_span_s": cpu_watch[-1].t_s - cpu_watch[0].t_s,
        "robot_cpu_pct_mean": sum(robot_pcts) / len(robot_pcts) if robot_pcts else float("nan"),
        "robot_cpu_pct_max": max(robot_pcts) if robot_pcts else float("nan"),
    }


def _row(
    name: str, value: Any, unit: str, goal: str = "-", ok: bool | None = None
) -> dict[str, Any]:
    return {"name": name, "value": value, "unit": unit, "goal": goal, "ok": ok}


def _rows(m: dict[str, Any]) -> list[dict[str, Any]]:
    tag = f"{m['layout']}, {m['robots']} robots, {m['duration_s']:g} s"
    failed = m["failed"]
    why = ""
    if failed:
        first = next(iter(failed.items()))
        why = f"; {first[0]}: {first[1][:90]}"
    return [
        _row(
            f"robots that ended early or failed ({m['layout']}{why})",
            len(failed),
            f"of {m['robots']}",
            "0",
            not failed,
        ),
        _row(
            f"messages lost ({tag}; of {m['expected']:,})",
            m["lost"],
            "messages",
            "0",
            m["lost"] == 0 and not m["missing_final_status"],
        ),
        _row(
            f"not delivered before the route was up ({m['layout']})",
            m["before_route"],
            "messages",
        ),
        _row(
            f"dropped inside the daemons ({m['layout']})",
            m["dropped_in_daemons"],
            "messages",
            "0",
            m["dropped_in_daemons"] == 0,
        ),
        _row(
            f"subscriber CPU, robotd watch --json ({m['layout']})",
            m["watch_cpu_pct"],
            "% of a core",
        ),
        _row(
            f"robot CPU mean / max ({m['layout']})",
            f"{m['robot_cpu_pct_mean']:.1f} / {m['robot_cpu_pct_max']:.1f}",
            "% of a core",
        ),
    ]


def run(quick: bool = False) -> list[dict[str, Any]]:
    if quick:
        return _rows(measure(15.0, layout="peer"))
    rows = _rows(measure(60.0, layout="peer"))
    rows += _rows(measure(60.0, layout="router"))
    return rows


if __name__ == "__main__":
    args = sys.argv[1:]
    quick = "--quick" in args
    layout = "router" if "--router" in args else "peer"
    if "--raw" in args:
        print(json.dumps(measure(15.0 if quick else 60.0, layout=layout), indent=1))
    else:
        for r in run(quick=quick):
            print(
                f"{r['name']:64s} {r['value']!s:>14} {r['unit']:12s} goal {r['goal']}  ok={r['ok']}"
            )
