"""Shared pytest fixtures (keep small and general)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest


@pytest.fixture
def mock_factory() -> Iterator[Any]:
    """gpiozero's MockFactory with PWM-capable pins, as ``Device.pin_factory`` for one test."""
    from gpiozero import Device
    from gpiozero.pins.mock import MockFactory, MockPWMPin

    saved = Device.pin_factory
    factory = MockFactory(pin_class=MockPWMPin)
    Device.pin_factory = factory
    try:
        yield factory
    finally:
        factory.reset()
        Device.pin_factory = saved


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Zenoh's callback threads of in-process sessions end before the interpreter
    finalizes (a daemon one that wakes then kills the process: tests/test_exit.py)."""
    from robotd.transport import settle_threads

    settle_threads(5.0)
