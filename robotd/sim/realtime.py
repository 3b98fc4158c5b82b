"""Real-time mode: a thread that keeps the simulated robot at the factory clock's now.

The daemon's own threads and clock run unchanged (``robotd sim``, the laptop demo);
this driver calls `SimulatedRobot.advance_to(factory.ticks())` every ``period_s``
(1 ms by default), so edges reach the encoders within about a millisecond of their
simulated instant. The factory must use the real clock (``SimFactory("real")``).
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from robotd.sim.backend import SimulatedRobot


class RealtimeDriver:
    """Owns the simulator thread: `start`, `stop` (idempotent), `running`, `error`."""

    def __init__(self, robot: SimulatedRobot, *, period_s: float = 0.001) -> None:
        if robot.factory.is_virtual:
            raise ValueError("the real-time driver needs a SimFactory with clock='real'")
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.robot = robot
        self.period_s = float(period_s)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: The exception that ended the thread, if any (the daemon should stop the motors).
        self.error: BaseException | None = None
        self.steps = 0

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        if self.running:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="robotd-sim", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        robot = self.robot
        ticks = robot.factory.ticks
        try:
            while not self._stop.wait(self.period_s):
                robot.advance_to(ticks())
                self.steps += 1
        except BaseException as e:
            self.error = e

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and wait for it (at most `timeout_s`)."""
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout_s)
        self._thread = None

    def __enter__(self) -> RealtimeDriver:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
