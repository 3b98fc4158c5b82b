"""robotd.study.campaign: seeds, the parallel driver, resume, the CLI, and a real small campaign."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robotd import config
from robotd.cli import main as cli_main
from robotd.errors import InputError
from robotd.runs import EstimateArrays, RunRecord, load_npz
from robotd.study import campaign

ROOT = Path(__file__).resolve().parents[1]


def fake_run(
    cfg: config.Config,
    *,
    road: str | None = None,
    seed: int | None = None,
    duration_s: float | None = None,
    trial: bool = True,
) -> RunRecord:
    """A placeholder runner (module level, so spawn workers can import it): truth + noise."""
    rng = np.random.default_rng(seed)
    steps = round((duration_s or 10.0) * cfg.control.rate_hz)
    t = cfg.period_s * np.arange(1, steps + 1)
    truth = np.zeros((steps, 3))
    truth[:, 0] = 0.2 if road != "ice" else 0.1
    speeds = np.full((steps, 4), 6.5) + 0.1 * rng.standard_normal((steps, 4))
    raw = truth + 0.02 * rng.standard_normal((steps, 3))
    cov = np.tile(np.diag([1e-4, 1.0, 4e-4]), (steps, 1, 1))
    est = {
        k: EstimateArrays(
            truth + 0.01 * rng.standard_normal((steps, 3)),
            cov,
            rng.chisquare(4, steps),
            np.full(steps, -3.0),
        )
        for k in ("kf", "ukf")
    }
    return RunRecord(
        t_s=t,
        dt_s=np.full(steps, cfg.period_s),
        speeds=speeds,
        counts=np.zeros((steps, 4)),
        setpoint=np.full((steps, 4), cfg.control.setpoint_rad_s),
        duty=np.zeros((steps, 4)),
        raw=raw,
        estimates=est,
        truth=truth,
        pose=np.zeros((steps, 3)),
        config=config.to_dict(cfg),
        meta={"source": "fake"},
    )


def failing_run(cfg: config.Config, **kw: Any) -> RunRecord:
    if kw["seed"] % 2:
        raise RuntimeError("boom")
    return fake_run(cfg, **kw)


def test_seeds_are_deterministic_distinct_and_independent_of_the_road_list() -> None:
    a = campaign.run_seed(7, "sand", 3)
    assert a == campaign.run_seed(7, "sand", 3)
    seeds = {campaign.run_seed(7, r, i) for r in config.ROADS for i in range(50)}
    assert len(seeds) == 250
    assert campaign.run_seed(8, "sand", 3) != a
    assert all(0 <= s < 2**63 for s in seeds)


def test_progress_bar_text() -> None:
    buf = io.StringIO()
    bar = campaign.Progress(10, stream=buf)
    bar.t0 -= 5.0
    bar.update(5)
    line = buf.getvalue()
    assert "5/10 runs" in line and "ETA 0:0" in line and "#" * 15 in line


def test_campaign_in_parallel_writes_runs_record_and_analysis(tmp_path: Path) -> None:
    out = tmp_path / "c"
    err = io.StringIO()
    rec = campaign.run_campaign(
        config.load(),
        roads=["normal", "ice"],
        runs=3,
        duration_s=2.0,
        seed=5,
        out=out,
        jobs=2,
        runner=fake_run,
        figures=False,
        stream=err,
    )
    assert rec["status"] == "done" and rec["completed"] == 6 and not rec["failed"]
    files = sorted(p.relative_to(out).as_posix() for p in (out / "runs").rglob("*.npz"))
    assert files == [f"runs/{r}/{r}-{i:04d}.npz" for r in ("ice", "normal") for i in range(3)]
    run = load_npz(out / "runs" / "ice" / "ice-0002.npz")
    assert run.meta["seed"] == campaign.run_seed(5, "ice", 2) and run.meta["index"] == 2
    assert run.meta["road"] == "ice" and run.steps == 20 and run.truth is not None
    cj = json.loads((out / "campaign.json").read_text())
    assert cj["seeds"]["normal"] == [campaign.run_seed(5, "normal", i) for i in range(3)]
    assert cj["args"]["runs"] == 3 and cj["versions"]["numpy"] == np.__version__
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["roads"]) == ["normal", "ice"]
    assert summary["roads"]["ice"]["runs"] == 3
    assert summary["roads"]["ice"]["rmse"]["raw"][0] == pytest.approx(0.02, rel=0.4)
    assert (out / "report.html").is_file()
    assert "6/6 runs" in err.getvalue()
    # the same seed gives the same runs
    again = campaign.run_campaign(
        config.load(),
        roads=["ice"],
        runs=1,
        duration_s=2.0,
        seed=5,
        out=tmp_path / "d",
        jobs=1,
        runner=fake_run,
        analyze=False,
        progress=False,
    )
    assert again["completed"] == 1
    a = load_npz(out / "runs" / "ice" / "ice-0000.npz")
    b = load_npz(tmp_path / "d" / "runs" / "ice" / "ice-0000.npz")
    assert np.array_equal(a.speeds, b.speeds)


def test_resume_skips_finished_runs_and_refuses_to_overwrite(tmp_path: Path) -> None:
    kw: dict[str, Any] = dict(
        roads=["sand"],
        runs=4,
        duration_s=1.0,
        seed=1,
        out=tmp_path,
        jobs=1,
        runner=fake_run,
        analyze=False,
        progress=False,
    )
    campaign.run_campaign(config.load(), **kw)
    with pytest.raises(InputError, match="already holds a campaign"):
        campaign.run_campaign(config.load(), **kw)
    (tmp_path / "runs" / "sand" / "sand-0001.npz").unlink()
    rec = campaign.run_campaign(config.load(), **kw, resume=True)
    assert rec["skipped_existing"] == 3 and rec["completed"] == 4
    assert (tmp_path / "runs" / "sand" / "sand-0001.npz").is_file()


def test_failed_runs_are_reported_and_the_rest_kept(tmp_path: Path) -> None:
    rec = campaign.run_campaign(
        config.load(),
        roads=["grid"],
        runs=6,
        duration_s=1.0,
        seed=2,
        out=tmp_path,
        jobs=1,
        runner=failing_run,
        analyze=False,
        progress=False,
    )
    n_bad = sum(1 for s in rec["seeds"]["grid"] if s % 2)
    assert len(rec["failed"]) == n_bad and "boom" in rec["failed"][0]["error"]
    assert rec["completed"] == 6 - n_bad
    assert len(list((tmp_path / "runs").rglob("*.npz"))) == 6 - n_bad


def test_bad_arguments_are_clear(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(InputError, match="unknown road"):
        campaign.run_campaign(
            config.load(),
            roads=["mud"],
            runs=1,
            duration_s=1,
            seed=0,
            out=tmp_path,
            runner=fake_run,
        )
    with pytest.raises(InputError, match="not available"):
        campaign.run_campaign(
            config.load(),
            roads=["ice"],
            runs=1,
            duration_s=1,
            seed=0,
            out=tmp_path,
            runner="robotd.nothing:here",
        )
    assert cli_main(["campaign", "--roads", "normal,snow", "--out", str(tmp_path / "x")]) == 2
    assert "snow" in capsys.readouterr().err
    assert cli_main(["campaign", "--runs", "0", "--out", str(tmp_path / "y")]) == 2
    assert "--runs" in capsys.readouterr().err


def test_real_small_campaign_end_to_end_through_the_cli(tmp_path: Path) -> None:
    """The simulated robot through the decoder, PI loop and filters; the CLI as a subprocess."""
    out = tmp_path / "camp"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "robotd",
            "campaign",
            "--roads",
            "normal,ice",
            "--runs",
            "2",
            "--duration",
            "2",
            "--seed",
            "3",
            "--jobs",
            "2",
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr
    assert "4/4 runs" in proc.stderr
    # the wheel-level slip table, one row a road with the simulator's labels
    table = proc.stdout.split("slip, wheel level")[1].splitlines()
    assert [r.split()[0] for r in table[2:4]] == ["normal", "ice"]
    summary = json.loads((out / "summary.json").read_text())
    for road in ("normal", "ice"):
        s = summary["roads"][road]
        assert s["runs"] == 2
        assert s["anova"]["F"] is not None
        assert all(np.isfinite(s["rmse"][k]).all() for k in ("raw", "kf", "ukf"))
        assert s["nees_in_95"]["kf"] is not None
    run = load_npz(out / "runs" / "ice" / "ice-0001.npz")
    assert run.truth is not None and run.pose is not None and run.steps == 20
    assert set(run.estimates) >= {"kf", "ukf"}
    assert (out / "report.html").is_file() and (out / "figures" / "estimates_normal.png").is_file()


def slow_run(cfg: config.Config, **kw: Any) -> RunRecord:
    import time

    time.sleep(0.15)
    return fake_run(cfg, **kw)


def test_ctrl_c_keeps_finished_runs_and_resume_finishes(tmp_path: Path) -> None:
    import os
    import signal
    import time

    out = tmp_path / "c"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(Path(__file__).parent)])}
    cmd = [
        sys.executable,
        "-m",
        "robotd",
        "campaign",
        "--roads",
        "sand",
        "--runs",
        "40",
        "--duration",
        "1",
        "--jobs",
        "2",
        "--out",
        str(out),
        "--no-figures",
        "--runner",
        f"{__name__}:slow_run",
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list(out.glob("runs/sand/*.npz"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "--resume" in err and "Traceback" not in err
    cj = json.loads((out / "campaign.json").read_text())
    assert cj["status"] == "interrupted"
    kept = sorted(out.glob("runs/sand/*.npz"))
    assert 3 <= len(kept) < 40
    for f in kept:
        assert load_npz(f).meta["road"] == "sand"  # every kept file is whole
    proc2 = subprocess.run(
        [*cmd, "--resume"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert proc2.returncode == 0, proc2.stderr
    cj = json.loads((out / "campaign.json").read_text())
    assert cj["status"] == "done" and cj["skipped_existing"] == len(kept)
    assert len(list(out.glob("runs/sand/*.npz"))) == 40
    assert json.loads((out / "summary.json").read_text())["roads"]["sand"]["runs"] == 40


@pytest.mark.parametrize("bad", ["nan", "inf", "0", "-2"])
def test_cli_refuses_a_duration_that_is_not_finite_and_positive(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "c"
    rc = cli_main(["campaign", "--runs", "1", "--duration", bad, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "--duration must be a finite number > 0" in err
    assert not out.exists()


def test_resume_refuses_another_duration_or_config(tmp_path: Path) -> None:
    kw: dict[str, Any] = dict(
        roads=["sand"], runs=2, seed=1, out=tmp_path, jobs=1, runner=fake_run,
        analyze=False, progress=False,
    )  # fmt: skip
    campaign.run_campaign(config.load(), duration_s=1.0, **kw)
    (tmp_path / "runs" / "sand" / "sand-0001.npz").unlink()
    with pytest.raises(InputError, match="different --duration"):
        campaign.run_campaign(config.load(), duration_s=2.0, resume=True, **kw)
    other = config.load(overrides=["filter.process_noise=0.01"])
    with pytest.raises(InputError, match=r"different config \(--config/--set\)"):
        campaign.run_campaign(other, duration_s=1.0, resume=True, **kw)
    assert not (tmp_path / "runs" / "sand" / "sand-0001.npz").exists()  # nothing was run
    rec = campaign.run_campaign(config.load(), duration_s=1.0, resume=True, **kw)
    assert (
        rec["skipped_existing"] == 1 and load_npz(tmp_path / "runs/sand/sand-0001.npz").steps == 10
    )


def test_campaigns_record_the_paper_model_unless_one_is_named(tmp_path: Path) -> None:
    """The daemon defaults to skid_steer; a campaign repeats the paper's study unless the
    config file or a --set names a model."""
    from robotd.commands.campaign import study_config

    assert config.load().filter.model == "skid_steer"
    assert study_config(None, []).filter.model == "paper"
    assert study_config(None, ["gyro.enabled=true"]).filter.model == "paper"
    assert study_config(None, ["filter.model=skid_steer"]).filter.model == "skid_steer"
    named = tmp_path / "named.yaml"
    named.write_text("filter:\n  model: skid_steer\n")
    assert study_config(str(named), []).filter.model == "skid_steer"
    other = tmp_path / "other.yaml"
    other.write_text("filter:\n  kind: kf\n")
    cfg = study_config(str(other), [])
    assert cfg.filter.model == "paper" and cfg.filter.kind == "kf"
