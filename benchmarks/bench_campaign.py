"""Campaign wall time: simulated 10 s runs through the real decoder, PI loop and filters.

Full mode runs the paper-sized campaign (5 roads x 200 runs = 1000 runs of 10 s) on every core
and then its analysis (no figures), timed separately. Quick mode runs 20 runs (4 per road),
which is itself a goal ("20 runs of 10 s in under a minute"), and extrapolates the 1000-run
time linearly from it; that row says "extrapolated" in its name.

Run alone: ``python -m benchmarks.bench_campaign [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

NOTES = """
Each run is `robotd.virtual.run_virtual` (simulated robot in virtual time, quadrature edges
decoded, PI loop, KF and UKF) in a spawn worker; the campaign uses every core. The per-run time
of the simulator dominates; worker start-up (importing numpy and robotd in each spawned
process) adds about a second per worker, which makes the quick-mode extrapolation pessimistic.
The machine is shared: wall times include other processes' load, so the CPU-time rows
(RUSAGE_CHILDREN of the spawn workers) give the figure for idle cores alongside.
The analysis figure is loading every .npz plus ANOVA/RMSE/NEES/NIS (scipy), without figures.
"""

ROADS = ("normal", "ice", "sand", "blocked", "grid")
GOAL_1000_S = 300.0
GOAL_20_S = 60.0


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and its finished children."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime


def _campaign(runs_per_road: int, out: Path, analyze: bool) -> tuple[float, float, int, float]:
    """(runs wall s, analysis wall s, runs done, CPU s of the runs incl. worker start-up)."""
    from robotd import config
    from robotd.study.analyze import run_analysis
    from robotd.study.campaign import run_campaign

    c0 = _cpu_s()
    t0 = time.perf_counter()
    rec = run_campaign(
        config.load(None, ["filter.model=paper"]),  # what `robotd campaign` records
        roads=ROADS,
        runs=runs_per_road,
        duration_s=10.0,
        seed=12345,
        out=out,
        analyze=False,
        progress=sys.stderr.isatty(),
    )
    t_runs = time.perf_counter() - t0
    cpu = _cpu_s() - c0
    if rec["failed"]:
        raise RuntimeError(f"{len(rec['failed'])} runs failed, first: {rec['failed'][0]['error']}")
    t_an = 0.0
    if analyze:
        t1 = time.perf_counter()
        run_analysis([out], out, figures=False, report=False, order=ROADS, progress=False)
        t_an = time.perf_counter() - t1
    return t_runs, t_an, int(rec["completed"]), cpu


def run(quick: bool = False) -> list[dict[str, Any]]:
    """Rows name/value/unit/goal/ok for the harness (benchmarks/__main__.py)."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    cores = os.cpu_count() or 1
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as tmp:
        if quick:
            t_runs, t_an, n, cpu = _campaign(4, Path(tmp) / "c20", analyze=True)
            rows.append(
                {
                    "name": f"{n} runs of 10 s, wall ({cores} cores)",
                    "value": t_runs,
                    "unit": "s",
                    "goal": f"< {GOAL_20_S:.0f} s",
                    "ok": t_runs < GOAL_20_S,
                }
            )
            est = t_runs * 1000 / n
            rows.append(
                {
                    "name": f"1000 runs of 10 s, wall, EXTRAPOLATED from {n} runs",
                    "value": est,
                    "unit": "s",
                    "goal": f"<= {GOAL_1000_S:.0f} s (minutes)",
                    "ok": est <= GOAL_1000_S,
                }
            )
            rows.append(
                {
                    "name": f"analysis of {n} runs (no figures)",
                    "value": t_an,
                    "unit": "s",
                    "goal": "-",
                    "ok": None,
                }
            )
        else:
            t_runs, t_an, n, cpu = _campaign(200, Path(tmp) / "c1000", analyze=True)
            rows.append(
                {
                    "name": f"{n} runs of 10 s, wall ({cores} cores), measured",
                    "value": t_runs,
                    "unit": "s",
                    "goal": f"<= {GOAL_1000_S:.0f} s (minutes)",
                    "ok": t_runs <= GOAL_1000_S,
                }
            )
            rows.append(
                {
                    "name": f"analysis of {n} runs (no figures)",
                    "value": t_an,
                    "unit": "s",
                    "goal": "<= 60 s",
                    "ok": t_an <= 60.0,
                }
            )
            t20, _, n20, _ = _campaign(4, Path(tmp) / "c20", analyze=False)
            rows.append(
                {
                    "name": f"{n20} runs of 10 s, wall ({cores} cores)",
                    "value": t20,
                    "unit": "s",
                    "goal": f"< {GOAL_20_S:.0f} s",
                    "ok": t20 < GOAL_20_S,
                }
            )
        per_run = cpu / n
        rows.append(
            {
                "name": "CPU seconds per 10 s run (workers incl. start-up)",
                "value": per_run,
                "unit": "s",
                "goal": "<= 0.5 s",
                "ok": per_run <= 0.5,
            }
        )
        idle = per_run * 1000 / cores
        rows.append(
            {
                "name": f"1000 runs on {cores} idle cores, from CPU time (derived)",
                "value": idle,
                "unit": "s",
                "goal": f"<= {GOAL_1000_S:.0f} s (minutes)",
                "ok": idle <= GOAL_1000_S,
            }
        )
        rows.append(
            {
                "name": "simulated seconds per wall second (campaign)",
                "value": 10.0 * n / t_runs,
                "unit": "x",
                "goal": "-",
                "ok": None,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="20 runs, 1000-run time extrapolated")
    args = ap.parse_args(argv)
    for r in run(quick=args.quick):
        ok = {True: "yes", False: "NO", None: "-"}[r["ok"]]
        print(f"{r['name']:<55} {r['value']:>10.2f} {r['unit']:<3} goal {r['goal']:<22} {ok}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
