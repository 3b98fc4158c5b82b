"""Helpers shared by the network tests (not a test module): free ports and polling."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import Any

import pytest


def free_port() -> int:
    """A TCP port on 127.0.0.1 that the OS says is free now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(pred: Callable[[], Any], timeout_s: float, what: str, poll_s: float = 0.02) -> Any:
    """Poll `pred` until it returns something true and return that; fail after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


def wait_until(cond: Callable[[], bool], timeout_s: float, poll_s: float = 0.05) -> None:
    """Poll `cond` until it is true; fail the test after `timeout_s` seconds."""
    wait_for(cond, timeout_s, "the condition", poll_s)
