"""The error-budget fit (robotd.study.budget_fit) on a small simulated sample."""

from __future__ import annotations

import numpy as np

from robotd import config
from robotd.study import budget_fit


def test_fit_moves_nees_into_the_band_and_the_shipped_defaults_are_in_it() -> None:
    data = budget_fit.collect([7001, 7002], ["normal", "sand"], duration_s=5.0)
    zero = budget_fit.band(np.zeros(len(budget_fit.PARAMS)), data)
    assert zero["sand"][1] > 0.9  # no budget: sand is overconfident on almost every step
    p = budget_fit.fit(data, starts=1)
    fitted = budget_fit.band(p, data)
    assert fitted["sand"][0] > 0.7 and fitted["sand"][1] < 0.2
    ss = config.load().filter.skid_steer
    shipped = np.array([getattr(ss, name) for name in budget_fit.PARAMS])
    ins, above = budget_fit.band(shipped, data)["sand"]
    assert ins > 0.8 and above < 0.1


def test_mean_fit_takes_the_shared_slip_off_sand_and_leaves_normal_alone() -> None:
    runs = budget_fit.simulate([7001], ["normal", "sand", "grid"], duration_s=3.0)
    mf = budget_fit.mean_features(runs)
    p = budget_fit.fit_mean(mf)
    assert set(p) == set(budget_fit.MEAN_PARAMS)
    before = budget_fit.mean_rmse({**p, "soft_slip_m_s": 0.0, "side_slip_gain_m_s": 0.0}, mf)
    after = budget_fit.mean_rmse(p, mf)
    assert before["sand"][0] > 0.06  # every wheel about 0.08 m/s faster than the body
    assert p["soft_slip_m_s"] > 0.03 and after["sand"][0] < 0.5 * before["sand"][0]
    assert after["normal"] == before["normal"]  # no wheel pushes on firm ground
    # the fit penalises any road it worsens: no road's wz is worse than without it
    assert all(after[r][1] <= before[r][1] * (1 + 1e-3) for r in after)
