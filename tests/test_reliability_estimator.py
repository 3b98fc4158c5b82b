"""Issue 9, item 2: estimator numerics through `robotd.estimator.Estimator` (the daemon's model).

tests/test_filters.py already proves the guards on the bare filters (non-finite z,
dt <= 0 and NaN, a 5 s gap, gating, 20,000 steps with R = 1e-9 and Q = 0); here the same
faults go through the estimator the daemon runs, both kinds side by side. The 10^6-step
run is ``python -m benchmarks.soak spd`` (figures in docs/reliability.md).
"""

from __future__ import annotations

import math

import numpy as np

from robotd import config
from robotd.estimator import Estimator

Z = np.full(4, 6.54)  # every wheel at the trial setpoint, rad/s


def est(*overrides: str) -> Estimator:
    return Estimator(config.load(None, list(overrides)))


def spd(P: np.ndarray) -> bool:
    return bool(np.array_equal(P, P.T) and np.linalg.eigvalsh(P).min() > 0)


def test_non_finite_speeds_are_skipped_flagged_and_the_state_stays_finite() -> None:
    e = est()
    for _ in range(20):
        e.step(Z, 0.1)
    before = {k: f.x.copy() for k, f in e.filters.items()}
    for bad in (np.nan, np.inf, -np.inf):
        z = Z.copy()
        z[1] = bad
        out = e.step(z, 0.1)
        for kind, r in out.items():
            assert r.skipped and not r.gated, kind
            assert np.all(np.isfinite(r.mean)) and np.all(np.isfinite(r.cov)), kind
            # F = I: the predict keeps x (the UKF's sigma points to round-off)
            np.testing.assert_allclose(r.mean, before[kind], rtol=0, atol=1e-12)
            assert spd(r.cov)
    out = e.step(Z, 0.1)
    assert all(not r.skipped for r in out.values())


def test_ten_sigma_outliers_are_gated_when_gating_is_on() -> None:
    rng = np.random.default_rng(3)
    sigma = math.sqrt(0.5)  # filter.measurement_noise = 0.5 per wheel
    for gating in (True, False):
        e = est(f"filter.gating.enabled={str(gating).lower()}")
        for _ in range(50):
            e.step(Z + rng.normal(0, sigma, 4), 0.1)
        x_before = {k: f.x.copy() for k, f in e.filters.items()}
        z = Z.copy()
        z[2] += 10 * sigma
        out = e.step(z, 0.1)
        for kind, r in out.items():
            assert r.gated is gating, (kind, gating, r.nis)
            assert r.nis > 18.467
            moved = float(np.abs(r.mean - x_before[kind]).max())
            assert (moved < 1e-12) if gating else (moved > 0.01), (kind, moved)


def test_dt_jitter_zero_negative_and_a_5_s_gap_stay_bounded() -> None:
    rng = np.random.default_rng(4)
    e = est()
    for _ in range(300):  # dt 100 +- 50 ms
        out = e.step(Z + rng.normal(0, 0.7, 4), float(rng.uniform(0.05, 0.15)))
    for r in out.values():
        assert np.all(np.isfinite(r.mean)) and spd(r.cov)
        assert abs(r.mean[0] - 6.54 * 0.033) < 0.05  # vx = r * omega
    for dt in (0.0, -0.1, math.nan):  # no predict: P does not grow
        P_before = {k: f.P.copy() for k, f in e.filters.items()}
        for f in e.filters.values():
            f.predict(dt, None)
        for k, f in e.filters.items():
            np.testing.assert_array_equal(f.P, P_before[k])
        out = e.step(Z, dt)
        for r in out.values():
            assert np.all(np.isfinite(r.mean)) and spd(r.cov)
    trace_before = {k: float(np.trace(f.P)) for k, f in e.filters.items()}
    out = e.step(Z, 5.0)  # a 5 s gap: Q scaled by 50, then one update
    for k, r in out.items():
        assert np.all(np.isfinite(r.mean)) and spd(r.cov)
        assert float(np.trace(r.cov)) < 10 * trace_before[k] + 1.0  # bounded after one update
        assert abs(r.mean[0] - 6.54 * 0.033) < 0.05
