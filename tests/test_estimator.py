"""The paper's model from a Config: online step == replay == batch_replay; Q scaling; gating."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.config import from_dict, load
from robotd.estimator import Estimator, batch_replay, replay
from robotd.filters import KalmanFilter
from robotd.kinematics import Kinematics


def data(runs: int, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    speeds = 6.54 + rng.normal(scale=0.6, size=(runs, steps, 4))
    dts = 0.1 + 0.005 * rng.normal(size=(runs, steps))
    return speeds, dts


def test_estimator_builds_the_paper_model() -> None:
    cfg = load(None, ["filter.model=paper"])
    est = Estimator(cfg)
    assert est.kinds == ("ukf", "kf")
    kf = est.filters["kf"]
    assert isinstance(kf, KalmanFilter)
    np.testing.assert_allclose(kf.H, Kinematics.from_geometry(cfg.geometry).H)
    np.testing.assert_allclose(kf.P, 5.0 * np.eye(3))
    np.testing.assert_allclose(kf.R, 0.5 * np.eye(4))
    np.testing.assert_array_equal(kf.x, 0.0)
    np.testing.assert_allclose(est.raw([6.54] * 4), [0.033 * 6.54, 0, 0], atol=1e-15)


def test_q_scales_with_measured_dt_and_no_predict_when_dt_not_positive() -> None:
    cfg = from_dict(
        {
            "filter": {
                "model": "paper",
                "kind": "kf",
                "compare": [],
                "process_noise": [0.1, 0.2, 0.3],
            }
        }
    )
    est = Estimator(cfg)
    assert est.kinds == ("kf",)
    H = Kinematics.from_geometry(cfg.geometry).H
    ref = KalmanFilter(np.zeros(3), 5.0 * np.eye(3), np.eye(3), H, np.eye(3), 0.5 * np.eye(4))
    rng = np.random.default_rng(4)
    for dt in (0.1, 0.25, 0.0, -0.1, 0.05, 5.0):
        z = 6.54 + rng.normal(size=4)
        got = est.step(z, dt)["kf"]
        if dt > 0:
            ref.predict(dt, np.diag([0.1, 0.2, 0.3]) * (dt / cfg.period_s))
        want = ref.update(z)
        np.testing.assert_array_equal(got.mean, want.mean)
        np.testing.assert_array_equal(got.cov, want.cov)


def test_replay_reproduces_online_exactly() -> None:
    cfg = load()
    speeds, dts = data(1, 80)
    online = Estimator(cfg)
    means = {k: [] for k in online.kinds}  # type: dict[str, list[np.ndarray]]
    for z, dt in zip(speeds[0], dts[0], strict=True):
        for k, e in online.step(z, float(dt)).items():
            means[k].append(e.mean)
    off = replay(cfg, speeds[0], dts[0])
    for k in online.kinds:
        np.testing.assert_allclose(off[k].mean, np.array(means[k]), rtol=0, atol=1e-9)
        assert off[k].cov.shape == (80, 3, 3) and off[k].nis.shape == (80,)
    # the UKF equals the KF on this linear model
    np.testing.assert_allclose(off["ukf"].mean, off["kf"].mean, atol=1e-9)


@pytest.mark.parametrize("shared", [True, False])
def test_batch_replay_equals_replay(shared: bool) -> None:
    cfg = load()
    speeds, dts = data(5, 50, seed=3)
    if shared:
        dts = np.full_like(dts, cfg.period_s)
    else:
        dts[2, 10] = 0.0
        dts[3, 20] = 5.0  # a gap
        speeds[1, 15, 2] = np.nan  # a bad reading
    b = batch_replay(cfg, speeds, dts)
    for j in range(5):
        r = replay(cfg, speeds[j], dts[j])
        for k in cfg.filter.kinds:
            np.testing.assert_allclose(b[k].mean[j], r[k].mean, rtol=0, atol=1e-9)
            np.testing.assert_allclose(b[k].cov[j], r[k].cov, rtol=0, atol=1e-9)
            np.testing.assert_allclose(b[k].loglik[j], r[k].loglik, rtol=1e-9, atol=1e-9)
    if not shared:
        assert math.isnan(b["kf"].nis[1, 15]) and math.isnan(b["ukf"].nis[1, 15])


def test_gating_from_config() -> None:
    cfg = from_dict({"filter": {"gating": {"enabled": True, "nis_threshold": 10.0}}})
    est = Estimator(cfg)
    z = np.full(4, 6.54)
    for _ in range(20):
        est.step(z, 0.1)
    out = est.step(np.array([30.0, -10.0, 6.5, 6.5]), 0.1)
    assert out["ukf"].gated and out["kf"].gated
    est.reset()
    np.testing.assert_array_equal(est.filters["kf"].x, 0.0)


def test_shape_errors() -> None:
    cfg = load()
    with pytest.raises(ValueError, match="4 wheels"):
        replay(cfg, np.zeros((10, 3)), np.zeros(10))
    with pytest.raises(ValueError, match="dts"):
        batch_replay(cfg, np.zeros((2, 10, 4)), np.zeros(10))


@pytest.mark.parametrize("model", ["paper", "skid_steer"])
def test_step_each_yields_each_filter_in_kinds_order_before_the_next_runs(model: str) -> None:
    """The daemon publishes each estimate as soon as its filter has run: `step_each` yields
    (kind, estimate) in ``kinds`` order, the later filters not yet stepped at each yield,
    and the estimates equal `step`'s."""
    cfg = from_dict({"filter": {"model": model}})
    speeds, dts = data(1, 6, seed=3)
    a, b = Estimator(cfg), Estimator(cfg)
    duty = [0.4] * 4
    for z, dt in zip(speeds[0], dts[0], strict=True):
        whole = a.step(z, float(dt), duty)
        seen = []
        for kind, e in b.step_each(z, float(dt), duty):
            later = b.kinds[len(seen) + 1 :]
            seen.append(kind)
            np.testing.assert_array_equal(e.mean, whole[kind].mean)
            np.testing.assert_array_equal(e.cov, whole[kind].cov)
            for k in later:  # not stepped yet: its state is not this step's posterior
                assert not np.array_equal(b.filters[k].x, whole[k].mean)
        assert tuple(seen) == b.kinds == ("ukf", "kf")
