"""Filter speed against filterpy 2.0, measured side by side in one process (medians of repeats).

Goals (issues 7 and 8): one UKF step of the paper model <= 0.25x filterpy's UKF
predict+update; one KF step <= 0.5x filterpy's KF step; the batch path filters
1000 runs x 100 steps at >= 1,000,000 run-steps/s. Run: ``python -m benchmarks.bench_filters``.
"""

from __future__ import annotations

import inspect
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from robotd.config import load
from robotd.estimator import Estimator, batch_replay
from robotd.filters import KalmanFilter, UnscentedKalmanFilter, batch_kf

REPEATS = 7

NOTES = """
KF step: the paper's model (3 states, 4 wheels, diagonal R) takes KalmanFilter's scalar
fast path: four sequential scalar updates on Python floats (about 4 us of float
arithmetic, the Joseph form expanded per scalar), plus about 2.5 us of numpy glue: P + Q
in predict, P.tolist() in, two np.fromiter() out, the Estimate. filterpy's step is about
20 numpy calls on 3x3/4x4 arrays (0.3-1 us each, inv and dot dominate). The matrix path
(fast_path = False) costs about 0.75-0.8x filterpy. UKF step: about 30 numpy calls on
tiny arrays (two Cholesky factors, one inverse via the raw LAPACK gufuncs, products with
constant centring matrices); call overhead, not arithmetic, dominates. Ratios are
medians of interleaved repeats in one process; on a loaded machine both sides slow down
but not equally, so they drift by a few hundredths.
"""


def _per_call_us(fn: Callable[[], Any], number: int) -> float:
    """Mean time of one call over ``number`` calls, in microseconds."""
    t0 = time.perf_counter()
    for _ in range(number):
        fn()
    return (time.perf_counter() - t0) / number * 1e6


def _paired(ours: Callable[[], Any], ref: Callable[[], Any], number: int) -> tuple[float, float]:
    """Medians of REPEATS interleaved measurements, so a busy machine slows both alike."""
    a, b = [], []
    for _ in range(REPEATS):
        a.append(_per_call_us(ours, number))
        b.append(_per_call_us(ref, number))
    return statistics.median(a), statistics.median(b)


def _paper_model() -> dict[str, Any]:
    cfg = load()
    est = Estimator(cfg)
    kf = est.filters["kf"]
    return {"cfg": cfg, "H": kf.H, "Q": kf.Q, "R": kf.R, "P0": kf.P.copy()}


def run() -> list[dict[str, Any]]:
    """Rows: name, value, unit, goal, ok."""
    from filterpy.kalman import KalmanFilter as FpKF
    from filterpy.kalman import MerweScaledSigmaPoints
    from filterpy.kalman import UnscentedKalmanFilter as FpUKF

    m = _paper_model()
    H, Q, R, P0 = m["H"], m["Q"], m["R"], m["P0"]
    Ht = np.ascontiguousarray(H.T)
    rng = np.random.default_rng(0)
    zs = 6.54 + rng.normal(scale=0.5, size=(4096, 4))
    it = {"i": 0}

    def z() -> np.ndarray:
        it["i"] = (it["i"] + 1) & 4095
        return zs[it["i"]]

    ukf = UnscentedKalmanFilter(np.zeros(3), P0, lambda x, dt: x, lambda x: x.dot(Ht), Q, R,
                                vectorized=True)  # fmt: skip
    fp_ukf = FpUKF(
        3, 4, 0.1, lambda x: H @ x, lambda x, dt: x, MerweScaledSigmaPoints(3, 0.1, 2.0, 0.0)
    )
    fp_ukf.x, fp_ukf.P, fp_ukf.Q, fp_ukf.R = np.zeros(3), P0.copy(), Q.copy(), R.copy()

    def fp_ukf_step() -> None:
        fp_ukf.predict()
        fp_ukf.update(z())

    kf = KalmanFilter(np.zeros(3), P0, np.eye(3), H, Q, R)
    fp_kf = FpKF(3, 4)
    fp_kf.x, fp_kf.P, fp_kf.F, fp_kf.H, fp_kf.Q, fp_kf.R = (
        np.zeros(3),
        P0.copy(),
        np.eye(3),
        H,
        Q,
        R,
    )

    def fp_kf_step() -> None:
        fp_kf.predict()
        fp_kf.update(z())

    u_ours, u_ref = _paired(lambda: ukf.step(z(), 0.1), fp_ukf_step, 2000)
    k_ours, k_ref = _paired(lambda: kf.step(z(), 0.1), fp_kf_step, 4000)

    # batch: 1000 runs x 100 steps of the paper model
    runs, steps = 1000, 100
    speeds = 6.54 + rng.normal(scale=0.5, size=(runs, steps, 4))
    cfg = m["cfg"]
    dts = np.full((runs, steps), cfg.period_s)
    jitter = dts + 0.002 * rng.normal(size=(runs, steps))

    def timed(fn: Callable[[], Any]) -> float:
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return runs * steps / statistics.median(ts)

    shared = timed(lambda: batch_kf(speeds, np.zeros(3), P0, np.eye(3), H, Q, R))
    per_run = timed(lambda: batch_kf(speeds, np.zeros(3), P0, np.eye(3), H, Q, R,
                                     q_scale=jitter / cfg.period_s))  # fmt: skip
    replay_both = timed(lambda: batch_replay(cfg, speeds, jitter))

    rows = [
        {"name": "UKF step (paper model)", "value": u_ours, "unit": "us", "goal": "", "ok": None},
        {"name": "filterpy 2.0 UKF predict+update", "value": u_ref, "unit": "us", "goal": "", "ok": None},
        {"name": "UKF step / filterpy", "value": u_ours / u_ref, "unit": "x", "goal": "<= 0.25",
         "ok": u_ours / u_ref <= 0.25},
        {"name": "KF step (paper model)", "value": k_ours, "unit": "us", "goal": "", "ok": None},
        {"name": "filterpy 2.0 KF predict+update", "value": k_ref, "unit": "us", "goal": "", "ok": None},
        {"name": "KF step / filterpy", "value": k_ours / k_ref, "unit": "x", "goal": "<= 0.5",
         "ok": k_ours / k_ref <= 0.5},
        {"name": "batch KF 1000x100, shared covariance", "value": shared, "unit": "run-steps/s",
         "goal": ">= 1e6", "ok": shared >= 1e6},
        {"name": "batch KF 1000x100, per-run dt (jitter)", "value": per_run, "unit": "run-steps/s",
         "goal": "", "ok": None},
        {"name": "batch_replay UKF+KF 1000x100, jittered dt", "value": replay_both,
         "unit": "run-steps/s", "goal": "", "ok": None},
    ]  # fmt: skip
    return rows


def main() -> int:
    rows = run()
    print(f"{'benchmark':46s} {'value':>14s} {'unit':12s} {'goal':9s} ok")
    for r in rows:
        v = r["value"]
        text = f"{v:14.3f}" if v < 100 else f"{v:14,.0f}"
        ok = "" if r["ok"] is None else ("yes" if r["ok"] else "NO")
        print(f"{r['name']:46s} {text} {r['unit']:12s} {r['goal']:9s} {ok}")
    print(inspect.cleandoc(NOTES))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
