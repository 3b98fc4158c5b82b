"""``robotd sim --watch``: the watch view of this robot in the daemon's own terminal.

The daemon listens on a loopback port (one is picked when no ``--listen`` is given)
and a second Zenoh session connects to it, so the screen shows exactly what a laptop's
``robotd watch`` would receive. The daemon's log lines are drawn under the view.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import socket
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from robotd.logs import Lines


class LocalWatch:
    """The live view over loopback; `start`, `close`; the daemon's log lines in its footer."""

    def __init__(self, cfg: Any, listen: Sequence[str]) -> None:
        self.cfg = cfg
        if listen:
            self.listen = tuple(listen)
        else:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            self.listen = (f"tcp/127.0.0.1:{port}",)
        self.connect = self.listen[0].replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")
        self._lines: collections.deque[str] = collections.deque(maxlen=6)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._handler = Lines(self._lines.append, prefix=f"robotd[{cfg.robot.name}]: ")
        self._saved: list[logging.Handler] = []

    def footer(self) -> str:
        return "".join(f"{line}\n" for line in self._lines)

    def start(self) -> None:
        """Draw the view; the daemon's log lines go under it instead of to stderr."""
        root = logging.getLogger("robotd")
        self._saved = list(root.handlers)
        for h in self._saved:
            root.removeHandler(h)
        root.addHandler(self._handler)
        self._thread = threading.Thread(target=self._run, name="robotd-watch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from robotd.bus import RobotBus
        from robotd.laptop import watch
        from robotd.transport import open_session

        zcfg = dataclasses.replace(self.cfg.zenoh, listen=(), connect=(), mode="peer")
        try:
            with open_session(zcfg, connect=(self.connect,)) as session:
                bus = RobotBus(session, (self.cfg.robot.name,)).start()
                try:
                    watch.run(
                        bus,
                        out=sys.stdout,
                        as_json=False,
                        count=None,
                        duration_s=None,
                        robots=(self.cfg.robot.name,),
                        stop=self._stop,
                        footer=self.footer,
                    )
                finally:
                    bus.close()
        except Exception as e:  # the view is a convenience; the daemon goes on
            print(f"robotd: live view stopped: {e}", file=sys.stderr)
        finally:
            self._restore()

    def _restore(self) -> None:
        """Log lines go back to where they went before the view."""
        root = logging.getLogger("robotd")
        root.removeHandler(self._handler)
        for h in self._saved:
            if h not in root.handlers:
                root.addHandler(h)
        self._saved = []

    def close(self) -> None:
        time.sleep(0.3)  # let the last status reach the view
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._restore()
