"""A Zenoh router in a Python process, for benchmarks where zenohd is not installed.

``python -m benchmarks._router ENDPOINT [CONFIG.json5]`` opens a session in ``router``
mode from the JSON5 file (default: config/zenohd-fleet.json5, the file docs/deploy.md
gives zenohd), listening on ENDPOINT only, and routes until SIGTERM/SIGINT. It is the same
Rust routing core as zenohd; deployments run zenohd itself.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from pathlib import Path
from typing import Any

FLEET_CONFIG = Path(__file__).resolve().parents[1] / "config" / "zenohd-fleet.json5"


def router_config(listen: str, path: str | Path = FLEET_CONFIG) -> Any:
    """The ``zenoh.Config`` of `path` (a router config), listening on `listen` only."""
    import zenoh

    conf = zenoh.Config.from_file(str(path))
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps([listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def main(argv: list[str]) -> int:
    import zenoh

    if len(argv) not in (1, 2):
        print("usage: python -m benchmarks._router ENDPOINT [CONFIG.json5]", file=sys.stderr)
        return 2
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    with zenoh.open(router_config(*argv)):
        print(f"router listening on {argv[0]}", file=sys.stderr, flush=True)
        while not done.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
