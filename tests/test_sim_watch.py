"""``robotd sim --watch`` (what ``make run`` shows): the live view over loopback Zenoh."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_sim_watch_shows_live_estimates_and_exits_0() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "robotd", "sim", "--watch", "--duration", "2"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    out = res.stdout
    assert "== rover: ONLINE" in out
    assert "state running  mode trial" in out
    for row in ("ukf", "kf", "none"):
        assert f"     {row}" in out
    # the wheels reached the set point in the frames the view drew
    assert "6.54" in out
    assert "model: skid_steer" in out  # which motion model runs (the default)
    assert "slip (front-rear, cm/s): left" in out
    assert "last stop: trial finished" in out
    assert "Traceback" not in res.stderr
