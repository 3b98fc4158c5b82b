"""RobotBus.pump, the event loop both bridges (Foxglove, ROS 2) run on: real Zenoh
sessions on 127.0.0.1 (peer mode, multicast scouting off)."""

from __future__ import annotations

import itertools
import os
import threading

import zenoh
from netutil import free_port, wait_for
from support.daemon import peer_config

from robotd import messages
from robotd.bus import RobotBus


def test_pump_hands_every_event_in_order_and_stops_when_asked() -> None:
    robot = f"pump{os.getpid()}"
    ep = f"tcp/127.0.0.1:{free_port()}"
    with (
        zenoh.open(peer_config(listen=ep)) as here,
        zenoh.open(peer_config(connect=ep)) as there,
    ):
        bus = RobotBus(here, (robot,)).start()
        got: list[bytes] = []
        polls = [0]
        stop = threading.Event()

        def after_poll() -> None:
            polls[0] += 1

        t = threading.Thread(
            target=lambda: bus.pump(
                lambda ev: got.append(ev.payload), stop=stop, poll_s=0.02, after_poll=after_poll
            ),
            daemon=True,
        )
        t.start()
        key = messages.key(robot, "probe")
        wait_for(lambda: there.put(key, b"up") or got, 10, "the link (a first sample)")
        numbered = [str(i).encode() for i in range(20)]
        for p in numbered:
            there.put(key, p)
        wait_for(lambda: got[-1:] == [numbered[-1]], 10, "the numbered samples")
        stop.set()
        t.join(5)
        bus.close()
    assert not t.is_alive(), "pump did not return after stop was set"
    assert [p for p in got if p != b"up"] == numbered  # every one, in order
    assert polls[0] > 0


def test_pump_returns_after_duration_s_of_the_injected_clock() -> None:
    """No events: each round waits poll_s, then after_poll; the clock (0.1 s a call) ends
    it at 0.3 s, after two rounds."""
    with zenoh.open(peer_config()) as session:
        bus = RobotBus(session, (f"idle{os.getpid()}",)).start()
        ticks = itertools.count()
        rounds = [0]
        bus.pump(
            lambda ev: None,
            duration_s=0.3,
            poll_s=0.01,
            after_poll=lambda: rounds.__setitem__(0, rounds[0] + 1),
            clock=lambda: 0.1 * next(ticks),
        )
        bus.close()
    assert rounds[0] == 2
