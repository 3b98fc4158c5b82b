"""The way out of a ``robotd`` process: threads Zenoh leaves behind end before Python finalizes.

zenoh-python runs each callback on a thread of its own; declared from a daemon thread (the
``sim --watch`` view), that thread is a daemon thread, and one that wakes while the
interpreter finalizes kills the process (SIGABRT, "FATAL: exception not rethrown") after a
clean run. `robotd.cli.run` waits for such threads (`transport.settle_threads`).
"""

from __future__ import annotations

import ctypes
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from support.daemon import peer_config

from robotd import transport
from robotd.cli import SETTLE_BUDGET_S

ROOT = Path(__file__).resolve().parents[1]

#: The scripts' Zenoh config: a peer listening on a free loopback port, no scouting.
_CONF = """import json, zenoh
conf = zenoh.Config.from_json5(json.dumps({
    "mode": "peer", "listen": {"endpoints": ["tcp/127.0.0.1:0"]}, "connect": {"endpoints": []},
    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}))
"""

#: A Zenoh subscriber declared from a daemon thread, whose handler's drop (run on Zenoh's
#: callback thread when the session closes) takes 0.3 s and then prints; then `robotd
#: check-config` through the process's entry point.
_LATE_CALLBACK = (
    _CONF
    + r"""
import sys, threading, time
from robotd.cli import run
def drop():
    time.sleep(0.3)
    print("drop ran to its end", flush=True)
def declare():
    with zenoh.open(conf) as s:
        s.declare_subscriber("a/**", zenoh.handlers.Callback(lambda sample: None, drop))
t = threading.Thread(target=declare, daemon=True)
t.start()
t.join()
sys.argv = ["robotd", "check-config", "config/robotd.yaml"]
run()
"""
)

#: A Zenoh callback thread that never ends (its session left open), then `robotd
#: check-config` through the entry point.
_STUCK_THREAD = (
    _CONF
    + r"""
import sys
from robotd import transport
from robotd.cli import run
s = zenoh.open(conf)
s.declare_subscriber("a/**", lambda sample: None)
if sys.argv[2] == "left open":
    transport._left_open = True  # what close_within records when it gives up
sys.argv = ["robotd", "check-config", sys.argv[1]]
run()
"""
)


def _python(code: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )


def test_entry_point_waits_for_zenoh_callback_threads_to_end() -> None:
    res = _python(_LATE_CALLBACK)
    assert res.returncode == 0, res.stderr
    assert "config/robotd.yaml: ok" in res.stdout
    # without the wait the interpreter finalizes under the sleeping thread: no line, and
    # at times SIGABRT or SIGSEGV
    assert "drop ran to its end" in res.stdout, res.stdout


@pytest.mark.parametrize("session", ["open", "left open"])
@pytest.mark.parametrize(("path", "code"), [("config/robotd.yaml", 0), ("missing.yaml", 2)])
def test_entry_point_with_a_zenoh_thread_that_never_ends_exits_with_mains_code_and_output(
    path: str, code: int, session: str
) -> None:
    t0 = time.monotonic()
    res = _python(_STUCK_THREAD, path, session)
    took = time.monotonic() - t0
    assert res.returncode == code, res.stderr
    # the output written before the exit without finalization is all there
    assert path in (res.stdout if code == 0 else res.stderr)
    assert "Traceback" not in res.stderr and "FATAL" not in res.stderr, res.stderr
    assert took < SETTLE_BUDGET_S + 30  # the budget, then out (generous: a loaded machine)


def _session_with_a_callback(drop: Callable[[], None]) -> None:
    """Open a loopback session from a daemon thread, declare a subscriber whose handler's
    `drop` runs on Zenoh's callback thread, and close the session."""

    def declare() -> None:
        with zenoh.open(peer_config(listen="tcp/127.0.0.1:0")) as s:
            s.declare_subscriber("a/**", zenoh.handlers.Callback(lambda _s: None, drop))

    t = threading.Thread(target=declare, daemon=True)
    t.start()
    t.join(30)


def test_settle_threads_waits_for_a_zenoh_callback_thread_that_ends_late() -> None:
    done = threading.Event()

    def drop() -> None:
        time.sleep(0.2)
        done.set()

    _session_with_a_callback(drop)
    assert transport.settle_threads(30.0)
    assert done.is_set()


def test_settle_threads_gives_up_after_its_budget() -> None:
    release = threading.Event()
    _session_with_a_callback(release.wait)  # Zenoh's callback thread stays in the drop
    try:
        t0 = time.monotonic()
        assert not transport.settle_threads(0.2)
        assert time.monotonic() - t0 >= 0.2
    finally:
        release.set()
    assert transport.settle_threads(30.0)


def test_settle_threads_does_not_wait_for_other_threads() -> None:
    """A thread blocked on the hardware (a hung pigpiod) would only delay the exit."""
    release = threading.Event()
    t = threading.Thread(target=release.wait, daemon=True)
    t.start()
    try:
        t0 = time.monotonic()
        assert transport.settle_threads(30.0)
        assert time.monotonic() - t0 < 5.0  # no wait at all (generous bound)
        assert t.is_alive()
    finally:
        release.set()
        t.join()


def test_settle_threads_is_false_at_once_when_a_session_was_left_open(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    release = threading.Event()
    _session_with_a_callback(release.wait)
    monkeypatch.setattr(transport, "_left_open", True)
    try:
        t0 = time.monotonic()
        assert not transport.settle_threads(30.0)
        assert time.monotonic() - t0 < 5.0  # no wait at all (generous bound)
    finally:
        release.set()
    monkeypatch.setattr(transport, "_left_open", False)
    assert transport.settle_threads(30.0)


def test_settle_threads_leaves_out_threads_python_did_not_start() -> None:
    """A foreign thread that ran Python code (Zenoh's, say) is a dummy thread in
    `threading.enumerate`; it cannot be joined and must not hold up the exit."""
    seen: list[bool] = []

    @ctypes.CFUNCTYPE(None)
    def foreign() -> None:  # a thread started by C, as Rust's are
        seen.append(isinstance(threading.current_thread(), threading._DummyThread))

    libc = ctypes.CDLL(None)
    tid = ctypes.c_ulong()
    assert libc.pthread_create(ctypes.byref(tid), None, foreign, None) == 0
    assert libc.pthread_join(tid, None) == 0
    assert seen == [True]
    assert transport.settle_threads(5.0)
