"""Filter speed against filterpy 2.0 and the previous implementation, side by side in one process.

Goals (issue 12, item 3): one step (KF and UKF, the paper model) <= 0.5x filterpy 2.0's
predict+update; the UKF batch path filters 1000 runs x 100 steps with jittered dt at
>= 1,000,000 run-steps/s; the KF batch path is no slower than the previous
implementation's. The previous implementation is read with ``git show`` from
``PREVIOUS`` (the commit before the one-implementation rewrite) into a temporary module,
for this comparison only; its rows are left out when git or the commit is not there.
Run: ``python -m benchmarks.bench_filters [--baseline REV]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from robotd import filters
from robotd.config import load
from robotd.estimator import Estimator, batch_replay

ROOT = Path(__file__).resolve().parents[1]
#: The last commit with the previous filters.py (four KF and two UKF implementations).
PREVIOUS = "adcfa6d"
REPEATS = 7

NOTES = """
The measurement update of both filters is one routine written with loops over lists of
entries and traced once per shape into straight-line Python (robotd/unroll.py). Online
its entries are floats: the KF's update is about 330 arithmetic operations, about 3.6 us
traced (61 us running the same loops), plus a handful of numpy calls (P + Q, the inputs as rows,
the posterior back as one array) and building the Estimate (a named tuple); no
numpy.linalg call is left on the way (one costs 3.5-8 us of Python wrapper and errstate,
which kept the previous one-implementation KF step at 1.2-1.3x filterpy's). filterpy's KF
step is about 25 numpy calls with one inverse (its log-likelihood is computed only when
read). The UKF adds the sigma points, the unscented transform and a traced Cholesky of P.
In the batch rows the same routines run with one array of 1000 values per entry (about
200 elementwise operations for the UKF's update, 0.15 ms a step); where the runs share
one covariance (the KF with a shared dt) its entries stay floats and only the data part
is per run. The update's outputs are views of one entry-major block that the next step
reads without a copy, and the UKF's S0 and Pxz are written entry-major by the stacked
product itself. A UKF step over 1000 runs is then about 0.9-1 ms of CPU: the prediction
0.17 ms, the factorisation of P 0.03 ms, the redrawn sigma points with hx and the two
stacked products 0.25 ms, the update 0.15 ms in the routine and 0.08 ms around it. That
puts the UKF batch at about 1 M run-steps/s, over or under the goal from one run to the
next on this shared machine. "previous" is the implementation before issue 12 (its KF
step took a scalar path on Python floats; its batch paths were separate code), loaded
from git and measured in the same process, interleaved. Step times and the "per CPU
second" and "(CPU time)" rows are CPU time of this process; the other rates are wall
time, which on a machine shared with other jobs also counts the time they held the
cores.
"""


def previous_module(rev: str = PREVIOUS) -> ModuleType | None:
    """``robotd/filters.py`` as of ``rev``, imported from a temporary file (None if unavailable)."""
    try:
        src = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{rev}:robotd/filters.py"],
            capture_output=True, check=True, text=True, timeout=30,
        ).stdout  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    with tempfile.TemporaryDirectory(prefix="robotd-bench-") as tmp:
        path = Path(tmp) / "filters_previous.py"
        path.write_text(src)
        spec = importlib.util.spec_from_file_location("filters_previous", path)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules["filters_previous"] = mod
        spec.loader.exec_module(mod)
    return mod


def _per_call_us(fn: Callable[[], Any], number: int) -> float:
    """Mean CPU time of one call over ``number`` calls, in microseconds (this process only:
    time other processes hold the cores does not count)."""
    t0 = time.process_time()
    for _ in range(number):
        fn()
    return (time.process_time() - t0) / number * 1e6


def _interleaved(fns: list[Callable[[], Any]], number: int) -> list[float]:
    """Median per-call us of each function over REPEATS rounds, taken in turn."""
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(REPEATS):
        for t, fn in zip(times, fns, strict=True):
            t.append(_per_call_us(fn, number))
    return [statistics.median(t) for t in times]


def _rate(
    fns: list[Callable[[], Any]], run_steps: int, repeats: int = 3
) -> list[tuple[float, float]]:
    """(wall, CPU) run-steps per second of each batch function, best of ``repeats`` taken
    in turn. CPU time (this process) is what the code costs; wall time also counts the
    time other processes held the cores."""
    wall = [float("inf")] * len(fns)
    cpu = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[i] = min(wall[i], time.perf_counter() - t0)
            cpu[i] = min(cpu[i], time.process_time() - c0)
    return [(run_steps / w, run_steps / c) for w, c in zip(wall, cpu, strict=True)]


def _row(
    name: str, value: float, unit: str, goal: str = "", ok: bool | None = None
) -> dict[str, Any]:
    return {"name": name, "value": value, "unit": unit, "goal": goal, "ok": ok}


def run(quick: bool = False, baseline: str | None = PREVIOUS) -> list[dict[str, Any]]:
    """Rows: name, value, unit, goal, ok."""
    from filterpy.kalman import KalmanFilter as FpKF
    from filterpy.kalman import MerweScaledSigmaPoints
    from filterpy.kalman import UnscentedKalmanFilter as FpUKF

    prev = previous_module(baseline) if baseline else None
    cfg = load(None, ["filter.model=paper"])  # the paper model: the step filterpy can run
    kf0 = Estimator(cfg).filters["kf"]
    H, Q, R, P0 = kf0.H, kf0.Q, kf0.R, kf0.P.copy()
    Ht = np.ascontiguousarray(H.T)
    rng = np.random.default_rng(0)
    zs = 6.54 + rng.normal(scale=0.5, size=(4096, 4))
    it = {"i": 0}

    def z() -> np.ndarray:
        it["i"] = (it["i"] + 1) & 4095
        return zs[it["i"]]

    def fx(x: np.ndarray, dt: Any) -> np.ndarray:
        return x

    def hx(x: np.ndarray) -> np.ndarray:
        return x.dot(Ht)

    impls = [filters] + ([prev] if prev is not None else [])
    ukfs = [m.UnscentedKalmanFilter(np.zeros(3), P0, fx, hx, Q, R, vectorized=True) for m in impls]
    kfs = [m.KalmanFilter(np.zeros(3), P0, np.eye(3), H, Q, R) for m in impls]
    fp_ukf = FpUKF(3, 4, 0.1, lambda x: H @ x, fx, MerweScaledSigmaPoints(3, 0.1, 2.0, 0.0))
    fp_ukf.x, fp_ukf.P, fp_ukf.Q, fp_ukf.R = np.zeros(3), P0.copy(), Q.copy(), R.copy()
    fp_kf = FpKF(3, 4)
    fp_kf.x, fp_kf.P, fp_kf.F, fp_kf.H, fp_kf.Q, fp_kf.R = (
        np.zeros(3),
        P0.copy(),
        np.eye(3),
        H,
        Q,
        R,
    )

    def fp_ukf_step() -> None:
        fp_ukf.predict()
        fp_ukf.update(z())

    def fp_kf_step() -> None:
        fp_kf.predict()
        fp_kf.update(z())

    def stepper(f: Any) -> Callable[[], Any]:
        return lambda: f.step(z(), 0.1)

    n_ukf, n_kf = (500, 1000) if quick else (2000, 4000)
    u = _interleaved([fp_ukf_step] + [stepper(f) for f in ukfs], n_ukf)
    k = _interleaved([fp_kf_step] + [stepper(f) for f in kfs], n_kf)
    rows = [
        _row("UKF step (paper model)", u[1], "us"),
        _row("filterpy 2.0 UKF predict+update", u[0], "us"),
        _row("UKF step / filterpy", u[1] / u[0], "x", "<= 0.5", u[1] / u[0] <= 0.5),
        _row("KF step (paper model)", k[1], "us"),
        _row("filterpy 2.0 KF predict+update", k[0], "us"),
        _row("KF step / filterpy", k[1] / k[0], "x", "<= 0.5", k[1] / k[0] <= 0.5),
    ]
    if prev is not None:
        rows += [
            _row("previous UKF step / filterpy", u[2] / u[0], "x"),
            _row("previous KF step (scalar path) / filterpy", k[2] / k[0], "x"),
        ]

    # batch: 1000 runs x 100 steps of the paper model
    runs, steps = (200, 50) if quick else (1000, 100)
    speeds = 6.54 + rng.normal(scale=0.5, size=(runs, steps, 4))
    jitter = cfg.period_s + 0.002 * rng.normal(size=(runs, steps))
    scale = jitter / cfg.period_s
    size = f"{runs}x{steps}"

    def kf_shared(m: ModuleType) -> Callable[[], Any]:
        return lambda: m.batch_kf(speeds, np.zeros(3), P0, np.eye(3), H, Q, R)

    def kf_jitter(m: ModuleType) -> Callable[[], Any]:
        return lambda: m.batch_kf(speeds, np.zeros(3), P0, np.eye(3), H, Q, R, q_scale=scale)

    def ukf_jitter(m: ModuleType) -> Callable[[], Any]:
        return lambda: m.batch_ukf(speeds, np.zeros(3), P0, lambda X, dt: X, lambda X: X @ Ht,
                                   Q, R, dts=jitter, q_scale=scale)  # fmt: skip

    ukf_only = load(None, ["filter.model=paper", "filter.kind=ukf", "filter.compare=[]"])
    replay_ukf, replay_both = _rate(
        [lambda: batch_replay(ukf_only, speeds, jitter), lambda: batch_replay(cfg, speeds, jitter)],
        runs * steps,
    )
    ukf_b = _rate([ukf_jitter(m) for m in impls], runs * steps)
    kf_s = _rate([kf_shared(m) for m in impls], runs * steps)
    kf_j = _rate([kf_jitter(m) for m in impls], runs * steps)
    rows += [
        _row(f"batch_replay UKF {size}, jittered dt", replay_ukf[0], "run-steps/s", ">= 1e6",
             replay_ukf[0] >= 1e6),
        _row(f"batch_replay UKF {size}, jittered dt, per CPU second", replay_ukf[1],
             "run-steps/s", ">= 1e6", replay_ukf[1] >= 1e6),
        _row(f"batch_ukf {size}, jittered dt", ukf_b[0][0], "run-steps/s"),
    ]  # fmt: skip
    if prev is not None:
        rows.append(_row(f"previous batch_ukf {size}, jittered dt", ukf_b[1][0], "run-steps/s"))
    for label, r in (("shared covariance", kf_s), ("per-run dt (jitter)", kf_j)):
        rows.append(_row(f"batch KF {size}, {label}", r[0][0], "run-steps/s"))
        if prev is not None:
            rows.append(_row(f"previous batch KF {size}, {label}", r[1][0], "run-steps/s"))
            ratio = r[0][1] / r[1][1]
            rows.append(_row(f"batch KF {label} / previous (CPU time)", ratio, "x", ">= 1",
                             ratio >= 1))  # fmt: skip
    rows.append(_row(f"batch_replay UKF+KF {size}, jittered dt", replay_both[0], "run-steps/s"))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer calls, a 200x50 batch")
    ap.add_argument(
        "--baseline", default=PREVIOUS, help="git revision of the previous filters.py ('' = none)"
    )
    args = ap.parse_args(argv)
    rows = run(args.quick, args.baseline or None)
    print(f"{'benchmark':52s} {'value':>14s} {'unit':12s} {'goal':9s} ok")
    for r in rows:
        v = r["value"]
        text = f"{v:14.3f}" if v < 100 else f"{v:14,.0f}"
        ok = "" if r["ok"] is None else ("yes" if r["ok"] else "NO")
        print(f"{r['name']:52s} {text} {r['unit']:12s} {r['goal']:9s} {ok}")
    print(inspect.cleandoc(NOTES))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
