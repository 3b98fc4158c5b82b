"""Zenoh session set-up shared by the daemon and the laptop tools (docs/daemon.md, docs/security.md).

`zenoh_config` turns the ``zenoh`` config section (plus ``--listen``/``--connect`` from the
command line) into a ``zenoh.Config``: the JSON5 ``config_file`` first when there is one,
then robotd's keys over it. Multicast scouting follows ``zenoh.multicast_scouting``; left
unset (null), it is on unless explicit endpoints are given, so a laptop on the same LAN
finds the robot by itself while tests and pinned deployments stay on their endpoints.
"""

from __future__ import annotations

import argparse
import json
import re
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from robotd.config import ZenohConfig, endpoint_problem
from robotd.errors import ConfigError, InputError, RobotdError, read_input
from robotd.yamlload import MAX_FILE_BYTES

if TYPE_CHECKING:
    import zenoh


#: Transmit-queue tuning robotd applies unless a ``config_file`` sets its own. Telemetry is
#: put with congestion control DROP (wheels from the control thread, estimates from the
#: estimator thread); a put waits only while the link's queue is full, at most
#: ``wait_before_drop``. Zenoh's default of 1 ms loses samples on a loaded 2-core machine,
#: so robotd waits up to 20 ms (well under ``safety.max_overrun_s``) and keeps 8 batches.
TX_TUNING: dict[str, Any] = {
    "transport/link/tx/queue/congestion_control/drop/wait_before_drop": 20000,
    "transport/link/tx/queue/size/data": 8,
}


def settings(
    zcfg: ZenohConfig, *, listen: Sequence[str] = (), connect: Sequence[str] = ()
) -> dict[str, Any]:
    """The JSON5 paths robotd sets (``"listen/endpoints"`` -> list, ...), pure.

    Endpoints from the command line come after the config's; either list replaces the
    config file's list for that direction only when non-empty.
    """
    for ep in (*listen, *connect):
        p = endpoint_problem(ep)
        if p:
            raise ConfigError([f"--listen/--connect: {p}"])
    lst = list(dict.fromkeys([*zcfg.listen, *listen]))
    con = list(dict.fromkeys([*zcfg.connect, *connect]))
    out: dict[str, Any] = {"mode": zcfg.mode}
    if lst:
        out["listen/endpoints"] = lst
    if con:
        out["connect/endpoints"] = con
    multicast = zcfg.multicast_scouting
    if multicast is None and (lst or con):
        multicast = False
    if multicast is not None:
        out["scouting/multicast/enabled"] = bool(multicast)
    return out | TX_TUNING


_LOCATION_RE = re.compile(r"-->\s*(\d+):(\d+)")
_RUST_SOURCE_RE = re.compile(r"\s+at \S+\.rs:\d+\.?$")


def zenoh_error_line(e: BaseException) -> str:
    """Zenoh's parse error as one line that never quotes the file: JSON5 errors echo the
    offending source line (which, for a wrong path run as root, may be a secret file's
    first line); only the position and what was expected are kept."""
    text = str(e)
    loc = _LOCATION_RE.search(text)
    kept = []
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped or "|" in stripped or stripped.startswith("-->"):
            continue  # the echoed source and its caret
        kept.append(stripped.removeprefix("= "))
    what = _RUST_SOURCE_RE.sub("", " ".join(kept)).strip() or "invalid configuration"
    return f"line {loc.group(1)}, column {loc.group(2)}: {what}" if loc else what


def _load_zenoh_file(source: str) -> zenoh.Config:
    """The Zenoh JSON5 file at `source` (a regular file under `MAX_FILE_BYTES`)."""
    import zenoh

    try:
        data = read_input(source, expected="a Zenoh JSON5 config", max_bytes=MAX_FILE_BYTES)
        text = data.decode("utf-8")
    except InputError as e:
        raise ConfigError([f"zenoh.config_file: {e}"]) from None
    except UnicodeDecodeError:
        raise ConfigError([f"zenoh.config_file: {source}: not UTF-8 text"]) from None
    try:
        if source.endswith((".yaml", ".yml")):
            return zenoh.Config.from_file(source)
        return zenoh.Config.from_json5(text)
    except zenoh.ZError as e:
        raise ConfigError(
            [
                f"zenoh.config_file ({source}): Zenoh rejected the configuration: {zenoh_error_line(e)}"
            ]
        ) from None


def zenoh_config(
    zcfg: ZenohConfig, *, listen: Sequence[str] = (), connect: Sequence[str] = ()
) -> zenoh.Config:
    """A ``zenoh.Config`` from the ``zenoh`` section and extra endpoints; ConfigError if Zenoh refuses."""
    import zenoh

    values = settings(zcfg, listen=listen, connect=connect)
    source = zcfg.config_file
    try:
        if source is None:
            tree: dict[str, Any] = {}
            for path, v in values.items():
                node = tree
                *parents, last = path.split("/")
                for p in parents:
                    node = node.setdefault(p, {})
                node[last] = v
            return zenoh.Config.from_json5(json.dumps(tree))
    except zenoh.ZError as e:
        raise ConfigError(
            [f"zenoh: Zenoh rejected the configuration: {zenoh_error_line(e)}"]
        ) from None
    conf = _load_zenoh_file(source)
    defaults = zenoh.Config()
    for path, v in values.items():
        if path in TX_TUNING and conf.get_json(path) != defaults.get_json(path):
            continue  # the file tunes this itself
        try:
            conf.insert_json5(path, json.dumps(v))
        except zenoh.ZError as e:
            raise ConfigError(
                [f"zenoh: cannot set {path} over {source}: {zenoh_error_line(e)}"]
            ) from None
    return conf


def _endpoint(text: str) -> str:
    p = endpoint_problem(text)
    if p:
        raise argparse.ArgumentTypeError(p)
    return text


def add_endpoint_args(parser: argparse.ArgumentParser) -> None:
    """Add repeatable ``--listen ENDPOINT`` and ``--connect ENDPOINT`` (zenoh-python style)."""
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "--listen",
        "-l",
        metavar="ENDPOINT",
        action="append",
        default=[],
        type=_endpoint,
        help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; turns multicast "
        "scouting off unless zenoh.multicast_scouting is set)",
    )
    g.add_argument(
        "--connect",
        "-e",
        metavar="ENDPOINT",
        action="append",
        default=[],
        type=_endpoint,
        help="Zenoh endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable; turns "
        "multicast scouting off unless zenoh.multicast_scouting is set)",
    )


def endpoints_from_args(args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """(listen, connect) lists from arguments added by `add_endpoint_args`."""
    return list(getattr(args, "listen", None) or []), list(getattr(args, "connect", None) or [])


def open_session(
    zcfg: ZenohConfig, *, listen: Sequence[str] = (), connect: Sequence[str] = ()
) -> zenoh.Session:
    """Open a Zenoh session (use as ``with open_session(...) as session``); RobotdError on failure."""
    import zenoh

    conf = zenoh_config(zcfg, listen=listen, connect=connect)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        eps = ", ".join([*zcfg.listen, *listen]) or "the default endpoints"
        raise RobotdError(f"zenoh: cannot open a session (listening on {eps}): {e}") from None


def wait_matching(publisher: Any, timeout_s: float, poll_s: float = 0.01) -> bool:
    """Wait until some subscriber matches `publisher` (Zenoh drops puts made before); True if one does."""
    deadline = time.monotonic() + timeout_s
    while True:
        st = publisher.matching_status
        if bool(getattr(st, "matching", st)):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


#: True once `close_within` gave up on a session: its threads may stay inside Zenoh.
_left_open = False


def close_within(session: Any, budget_s: float) -> bool:
    """Close a Zenoh session, waiting at most `budget_s`; False if it was left open.

    A peer that stopped reading (its socket full) makes Zenoh's close wait for the links
    to drain, 10 s and then an error. A caller on its way out (motors zeroed, last status
    out) then exits with the session open and the OS closes its sockets.
    """
    from robotd.logs import logger

    global _left_open
    log = logger("transport")
    done = threading.Event()

    def close() -> None:
        try:
            session.close()
        except Exception as e:  # zenoh's own timeout; nothing is left to do
            log.warning(f"zenoh session close: {e}")
        finally:
            done.set()

    threading.Thread(target=close, name="robotd-zenoh-close", daemon=True).start()
    if done.wait(budget_s):
        return True
    _left_open = True
    log.warning(
        f"zenoh session not closed within {budget_s:g} s (a peer is not reading); "
        "exiting with it open"
    )
    return False


#: The end of a zenoh-python callback thread's name: Python names a thread after its
#: target ("Thread-3 (pyo3-closure)"), and zenoh-python's target is a pyo3 closure
#: (tests/test_exit.py fails if that changes).
_ZENOH_THREAD = "(pyo3-closure)"


def settle_threads(budget_s: float) -> bool:
    """Wait up to `budget_s` for Zenoh's callback threads to end; True when none is left.

    Call it on the way out, after every session is closed. zenoh-python runs each Python
    callback (subscriber, queryable, liveliness) on a thread of its own, which ends a few
    milliseconds after its session closes; a callback declared from a daemon thread gets a
    daemon thread. A daemon thread that wakes while Python 3.11 finalizes is ended with
    ``pthread_exit``, and unwinding that through zenoh's Rust frames kills the process
    (``FATAL: exception not rethrown`` and SIGABRT, or SIGSEGV) after a clean run. Other
    threads are not waited for (one blocked on a hung pigpiod would only delay the exit).
    False at once when `close_within` left a session open: its threads never end.
    """
    if _left_open:
        return False
    deadline = time.monotonic() + budget_s
    for t in _zenoh_threads():
        t.join(max(0.0, deadline - time.monotonic()))
    return not _zenoh_threads()


def _zenoh_threads() -> list[threading.Thread]:
    """zenoh-python's callback threads still running (not this one)."""
    here = threading.current_thread()
    return [t for t in threading.enumerate() if t is not here and t.name.endswith(_ZENOH_THREAD)]
