"""Road series: bounded memory in long runs, identical values with or without dropping."""

from __future__ import annotations

import numpy as np
import pytest

from robotd.sim import roads
from robotd.sim.roads import ROADS, RoadProcess


def process(name: str, seed: int = 3) -> RoadProcess:
    return RoadProcess(ROADS[name], ("FL", "FR", "RR", "RL"), seed, stall_torque_nm=0.5)


@pytest.mark.parametrize("name", ["ice", "sand"])
def test_long_run_keeps_a_bounded_series_with_the_same_values(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    times = np.arange(0.0, 300.0, 0.05)
    long = process(name)
    got = [long.at(t) for t in times]
    # every series stays within the retained window plus what is generated ahead
    limit = roads._RETAIN_KNOTS + 4 * roads._KNOTS_PER_CHUNK
    for series in (long._mu, long._mu_factor, long._sink, long._yaw_add):
        assert series.shape[0] <= limit
    with pytest.raises(ValueError, match="was dropped"):
        long.at(1.0)
    # a process that never drops gives the same ground at every time
    monkeypatch.setattr(roads, "_RETAIN_KNOTS", 10**9)
    ref = process(name)
    for t, g in zip(times, got, strict=True):
        r = ref.at(t)
        np.testing.assert_array_equal(g.mu, r.mu)
        np.testing.assert_array_equal(g.torque_nm, r.torque_nm)
        assert g.yaw_nm == r.yaw_nm
        np.testing.assert_array_equal(g.sink_rad_s, r.sink_rad_s)
