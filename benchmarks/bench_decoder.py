"""Quadrature decoding speed: edges through QuadratureEncoder on gpiozero MockFactory pins.

Goal (issue 3): >= 100,000 edges/s with zero lost counts, over ten times the four
wheels' nominal rate (4 wheels x 2000 edges/s at 6.54 rad/s = 8,000 edges/s).
Run alone: ``python -m benchmarks.bench_decoder``.
"""

from __future__ import annotations

import time
from typing import Any

from gpiozero.pins.mock import MockFactory, MockPWMPin

from robotd.encoders import FORWARD_LEVELS, DecoderState, QuadratureEncoder, decode_batch

NOTES = """
Edges are driven from Python through gpiozero's MockPin (drive_high/drive_low), which
calls the encoder's when_changed callback synchronously; the "mock pins only" row is
the same loop with no encoder attached, so the encoder's own share is the difference.
The callback-only row calls the encoder's edge handler directly (decoder cost per edge).
On a real Pi the limit is the backend's callback delivery, not this decoder (see
docs/gpio.md). The glitch-filter row uses a 1 us filter: edges here come about 5 us
apart (a channel pulse about 10 us), and a filter longer than a pulse removes real
edges by definition (as pigpio's native filter does); the cost per edge does not depend
on the filter time.
"""

NOMINAL_EDGES_PER_S = 4 * 200 * 10  # four wheels, 200 counts per 0.1 s


def _drive(factory: Any, a: int, b: int, edges: int) -> float:
    pa, pb = factory.pin(a), factory.pin(b)
    seq = FORWARD_LEVELS
    t0 = time.perf_counter()
    for k in range(edges):
        lv = seq[(k + 1) & 3]
        if k & 1:
            (pb.drive_high if lv & 1 else pb.drive_low)()
        else:
            (pa.drive_high if lv & 2 else pa.drive_low)()
        if (k & 0xFFFF) == 0:  # MockPin keeps a state history; keep memory flat
            pa.clear_states()
            pb.clear_states()
    return time.perf_counter() - t0


def run(quick: bool = False) -> list[dict[str, Any]]:
    edges = 100_000 if quick else 400_000
    rows: list[dict[str, Any]] = []

    f = MockFactory(pin_class=MockPWMPin)
    for p in (5, 6):
        f.pin(p).function = "input"
    base_s = _drive(f, 5, 6, edges)
    f.close()

    for glitch_us in (0, 1):
        f = MockFactory(pin_class=MockPWMPin)
        enc = QuadratureEncoder(5, 6, glitch_filter_us=glitch_us, pin_factory=f)
        dt = _drive(f, 5, 6, edges)
        snap = enc.snapshot()
        lost = edges - snap.count
        rate = edges / dt
        label = "edges/s on MockFactory pins" + (
            f" (software glitch filter {glitch_us} us)" if glitch_us else ""
        )
        rows.append(
            {
                "name": label,
                "value": rate,
                "unit": "edges/s",
                "goal": ">= 100,000, zero lost",
                "ok": rate >= 100_000 and lost == 0 and snap.illegal == 0,
            }
        )
        rows.append(
            {
                "name": "lost counts" + (f" (glitch filter {glitch_us} us)" if glitch_us else ""),
                "value": lost,
                "unit": f"of {edges}",
                "goal": "0",
                "ok": lost == 0,
            }
        )
        enc.close()
        f.close()

    rows.append(
        {
            "name": "mock pins only (no encoder attached)",
            "value": edges / base_s,
            "unit": "edges/s",
            "goal": "-",
            "ok": None,
        }
    )

    f = MockFactory(pin_class=MockPWMPin)
    enc = QuadratureEncoder(5, 6, pin_factory=f)
    on_a, on_b = enc._on_a, enc._on_b
    t0 = time.perf_counter()
    for k in range(edges):
        lv = FORWARD_LEVELS[(k + 1) & 3]
        if k & 1:
            on_b(k, lv & 1)
        else:
            on_a(k, lv & 2)
    dt = time.perf_counter() - t0
    ok = enc.count == edges
    rows.append(
        {
            "name": "edge callback alone",
            "value": edges / dt,
            "unit": "edges/s",
            "goal": "-",
            "ok": ok if not ok else None,
        }
    )
    enc.close()
    f.close()

    levels = [FORWARD_LEVELS[k & 3] for k in range(1, edges + 1)]
    ticks = range(edges)
    t0 = time.perf_counter()
    st = decode_batch(levels, ticks, DecoderState())
    dt = time.perf_counter() - t0
    rows.append(
        {
            "name": "decode_batch (pure, bulk records)",
            "value": edges / dt,
            "unit": "records/s",
            "goal": "-",
            "ok": False if st.count != edges else None,
        }
    )
    rows.append(
        {
            "name": "margin over the four wheels' nominal rate",
            "value": rows[0]["value"] / NOMINAL_EDGES_PER_S,
            "unit": "x",
            "goal": ">= 10",
            "ok": rows[0]["value"] / NOMINAL_EDGES_PER_S >= 10,
        }
    )
    return rows


if __name__ == "__main__":
    for r in run():
        print(
            f"{r['name']:55s} {r['value']:>14,.1f} {r['unit']:10s} goal {r['goal']}  ok={r['ok']}"
        )
