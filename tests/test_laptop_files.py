"""replay and plot on recordings: the filters re-run offline equal the online ones; figures;
bad files give one clear line and exit 2 with no traceback."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from robotd import config, messages
from robotd.laptop.mcapio import McapRecorder, read_recording, to_run_record

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robotd", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=ENV,
        cwd=ROOT,
    )


def make_recording(path: Path, *, steps: int = 60, first_seq: int = 0, seed: int = 1) -> None:
    """A recording made the way the daemon publishes: Estimator.step per sample, from seq 0;
    only the samples from `first_seq` on are written (a recorder started late)."""
    from robotd.estimator import Estimator

    cfg = config.load(None, ["robot.name=rover"])
    est = Estimator(cfg)
    rng = np.random.default_rng(seed)
    rec = McapRecorder(path, label="sand", tool="test", flush_interval_s=0.0)
    rec.add_config("rover", config.to_dict(cfg))
    wheels = list(cfg.geometry.wheels)
    for seq in range(steps):
        speeds = 6.54 + rng.normal(0, 0.4, 4) + np.array([0, 0, 0.3, 0])
        dt = 0.1 + rng.normal(0, 0.004)
        out = est.step(speeds, dt, [0.5] * 4)  # the duty the wheels message carries
        raw = est.raw(speeds)
        if seq < first_seq:
            continue
        stamp = 1.7e9 + 0.1 * seq
        rec.write(
            "robotd/rover/wheels",
            messages.Wheels(
                seq=seq, stamp=stamp, dt=dt, wheels=wheels, speed=speeds,
                counts=[seq * 200] * 4, setpoint=[6.54] * 4, duty=[0.5] * 4,
            ).encode(),
        )  # fmt: skip
        for kind, e in out.items():
            rec.write(
                f"robotd/rover/estimate/{kind}",
                messages.Estimate(
                    seq=seq, stamp=stamp, filter=kind, mean=e.mean, cov=e.cov, raw=raw,
                    nis=e.nis, loglik=e.loglik, gated=e.gated,
                ).encode(),
            )  # fmt: skip
        rec.maybe_flush()
    rec.close()


@pytest.mark.parametrize("first_seq", [0, 17])
def test_replay_equals_online(tmp_path: Path, first_seq: int) -> None:
    from robotd.laptop.replay import differences, replay_recording

    p = tmp_path / "r.mcap"
    make_recording(p, first_seq=first_seq)
    rep = replay_recording(p)
    assert rep.seeded == (first_seq != 0)
    assert set(rep.estimates) == {"ukf", "kf"}
    d = differences(rep)
    for kind in ("ukf", "kf"):
        if first_seq == 0:  # from the prior: the same arithmetic, step for step
            for part in ("mean", "cov", "nis", "loglik"):
                assert d[kind][part] <= 1e-9, (kind, part, d[kind][part])
        else:  # skid_steer's published covariance holds the error budget (docs/laptop.md)
            assert d[kind]["mean"] <= 1e-7 and d[kind]["cov"] <= 1e-9, (kind, d[kind])
    # other noise values give other estimates
    other = replay_recording(p, overrides=["filter.skid_steer.wheel_noise_rad_s=0.05"])
    assert differences(other)["kf"]["mean"] > 1e-4
    paper = replay_recording(p, overrides=["filter.model=paper"])
    assert differences(paper)["kf"]["mean"] > 1e-4


def test_replay_cli_writes_csv(tmp_path: Path) -> None:
    p = tmp_path / "r.mcap"
    make_recording(p, steps=30)
    out = tmp_path / "est.csv"
    r = cli("replay", str(p), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "max |offline - online|" in r.stderr
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 30 and rows[0]["seq"] == "0"
    run = to_run_record(read_recording(p))
    for i in (0, 29):
        assert float(rows[i]["ukf_vx"]) == pytest.approx(run.estimates["ukf"].mean[i, 0], abs=1e-12)
        assert float(rows[i]["kf_cov_wz_wz"]) == pytest.approx(
            run.estimates["kf"].cov[i, 2, 2], abs=1e-12
        )
        assert float(rows[i]["speed_RR"]) == run.speeds[i, 2]
    r = cli("replay", str(p), "--out", str(out), "--set", "filter.nope=1")
    assert r.returncode == 2 and "filter.nope" in r.stderr and "Traceback" not in r.stderr


def test_plot_writes_three_figures(tmp_path: Path) -> None:
    p = tmp_path / "r.mcap"
    make_recording(p, steps=40)
    r = cli("plot", str(p), "--out", str(tmp_path / "figs"))
    assert r.returncode == 0, r.stderr
    for name in ("wheels", "estimates", "likelihood"):
        f = tmp_path / "figs" / f"r-{name}.png"
        assert f.stat().st_size > 10_000
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_without_matplotlib_says_how_to_install(tmp_path: Path) -> None:
    p = tmp_path / "r.mcap"
    p.write_bytes(b"")
    shadow = tmp_path / "shadow"
    (shadow / "matplotlib").mkdir(parents=True)
    (shadow / "matplotlib" / "__init__.py").write_text("raise ImportError('hidden for the test')\n")
    env = {**ENV, "PYTHONPATH": f"{shadow}{os.pathsep}{ROOT}"}
    r = subprocess.run(
        [sys.executable, "-m", "robotd", "plot", str(p)],
        capture_output=True, text=True, timeout=60, env=env, cwd=ROOT,
    )  # fmt: skip
    assert r.returncode == 2
    assert "pip install 'robotd[plot]'" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("command", ["replay", "plot"])
@pytest.mark.parametrize(
    ("content", "what"),
    [
        (None, "no such file"),
        (b"", "empty"),
        (b"\x89PNG\r\n\x1a\n not a recording", "not an MCAP file"),
        (b"\x89MCAP0\r\n\x01\x02", "truncated MCAP file"),
    ],
)
def test_bad_files(tmp_path: Path, command: str, content: bytes | None, what: str) -> None:
    p = tmp_path / "bad.mcap"
    if content is not None:
        p.write_bytes(content)
    r = cli(command, str(p), "--out", str(tmp_path / ("o.csv" if command == "replay" else "o")))
    assert r.returncode == 2, r.stderr
    assert what in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_truncated_recording_still_replays(tmp_path: Path) -> None:
    from robotd.laptop.replay import differences, replay_recording

    p = tmp_path / "r.mcap"
    make_recording(p, steps=50)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])  # the summary and last chunk gone
    rep = replay_recording(cut)
    assert 0 < rep.run.steps <= 50
    assert differences(rep)["ukf"]["mean"] <= 1e-9
