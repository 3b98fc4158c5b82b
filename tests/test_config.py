"""Config loading: defaults are the paper's robot; every bad-input class gives one clear line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from robotd import config
from robotd.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def problems_of(tmp_path: Path, text: str) -> list[str]:
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as info:
        config.load(p)
    return info.value.problems


def test_defaults_are_the_papers_robot() -> None:
    cfg = config.load()
    assert cfg.robot.name == "rover"
    assert cfg.geometry.wheel_radius_m == 0.033
    assert cfg.geometry.track_m == 0.175
    assert cfg.geometry.wheelbase_m == 0.15
    assert cfg.geometry.wheels == ("FL", "FR", "RR", "RL")
    assert cfg.encoders.counts_per_rev == 1920
    assert cfg.control.rate_hz == 10 and cfg.control.setpoint_rad_s == 6.54
    assert cfg.filter.kind == "ukf" and cfg.filter.compare == ("kf",)
    assert cfg.filter.kinds == ("ukf", "kf")
    assert (cfg.filter.sigma_points.alpha, cfg.filter.sigma_points.beta) == (0.1, 2.0)
    assert cfg.filter.sigma_points.kappa == 0.0
    np.testing.assert_array_equal(config.matrix(cfg.filter.initial_covariance, 3), 5 * np.eye(3))
    np.testing.assert_array_equal(config.matrix(cfg.filter.process_noise, 3), 0.5 * np.eye(3))
    np.testing.assert_array_equal(config.matrix(cfg.filter.measurement_noise, 4), 0.5 * np.eye(4))
    assert cfg.hardware.pin_factory == "auto"
    assert cfg.commands.enabled is False


def test_shipped_file_equals_defaults() -> None:
    assert config.to_dict(config.load(REPO / "config" / "robotd.yaml")) == config.to_dict(
        config.load()
    )


def test_matrix_forms(tmp_path: Path) -> None:
    p = tmp_path / "ok.yaml"
    p.write_text(
        "filter:\n  process_noise: [0.1, 0.2, 0.3]\n"
        "  measurement_noise: [[2, 0.5, 0, 0], [0.5, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 2]]\n"
    )
    cfg = config.load(p)
    np.testing.assert_array_equal(
        config.matrix(cfg.filter.process_noise, 3), np.diag([0.1, 0.2, 0.3])
    )
    r = config.matrix(cfg.filter.measurement_noise, 4)
    assert r.shape == (4, 4) and r[0, 1] == 0.5


def test_round_trip_through_dict() -> None:
    cfg = config.load(overrides=["filter.process_noise=[0.1, 0.2, 0.3]", "robot.name=r2"])
    again = config.from_dict(config.to_dict(cfg), source="<recorded>")
    assert again == cfg


def test_override_one_wheel_keeps_the_others() -> None:
    cfg = config.load(overrides=["motors.pins.FL=[2, 3]"])
    assert cfg.motors.pins["FL"] == (2, 3)
    assert cfg.motors.pins["RL"] == (25, 12)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            "geometry:\n  wheel_radius_m: -0.033\n",
            "geometry.wheel_radius_m: must be > 0, got -0.033",
        ),
        ("geometry:\n  track_m: wide\n", "geometry.track_m: must be a number, got 'wide'"),
        ("control:\n  rate_hz: 0\n", "control.rate_hz: must be > 0, got 0.0"),
        (
            "encoders:\n  counts_per_rev: 19.5\n",
            "encoders.counts_per_rev: must be an integer, got 19.5",
        ),
        ("encoders:\n  counts_per_rev: -1920\n", "encoders.counts_per_rev: must be > 0, got -1920"),
        ("control:\n  setpoint_rad_s: .nan\n", "control.setpoint_rad_s: must be finite, got nan"),
        ("control:\n  rate_hz: .inf\n", "control.rate_hz: must be finite, got inf"),
        ("filter:\n  process_noise: -0.5\n", "filter.process_noise: must be > 0, got -0.5"),
        (
            "filter:\n  measurement_noise: [0.5, 0.5, 0.5]\n",
            "filter.measurement_noise: diagonal must have 4 entries",
        ),
        (
            "filter:\n  process_noise: [[1, 2, 0], [0, 1, 0], [0, 0, 1]]\n",
            "filter.process_noise: matrix must be symmetric",
        ),
        (
            "filter:\n  process_noise: [[1, 2, 0], [2, 1, 0], [0, 0, 1]]\n",
            "filter.process_noise: matrix must be positive definite",
        ),
        (
            "filter:\n  initial_covariance: [.nan, 1, 1]\n",
            "filter.initial_covariance: must be finite",
        ),
        (
            "filter:\n  kind: ekf\n",
            "filter.kind: must be one of ukf, kf; got 'ekf' (did you mean 'kf'?)",
        ),
        ("filter:\n  compare: [kf, pf]\n", "filter.compare: unknown filter kind 'pf'"),
        ("zenoh:\n  connect: [tcp/1.2.3.4]\n", "zenoh.connect: 'tcp/1.2.3.4' needs host:port"),
        (
            "zenoh:\n  listen: ['192.168.1.2:7447']\n",
            "zenoh.listen: '192.168.1.2:7447' is not a Zenoh endpoint",
        ),
        ("zenoh:\n  connect: ['tcp/host:99999']\n", "expected 0-65535"),
        (
            "geometry:\n  wheel_radus_m: 0.03\n",
            "geometry.wheel_radus_m: unknown key (did you mean geometry.wheel_radius_m?)",
        ),
        ("filtre:\n  kind: kf\n", "filtre: unknown key (did you mean filter?)"),
        (
            "motors:\n  pins: {FL: [5, 17]}\n",
            "motors.pins.FL: GPIO 5 is already used by encoders.pins.FL",
        ),
        (
            "hardware:\n  pin_factory: rpigpio\n",
            "hardware.pin_factory: must be one of auto, pigpio, lgpio, mock",
        ),
        ("commands:\n  enabled: yes please\n", "commands.enabled: must be true or false"),
        ("geometry: 3\n", "geometry: must be a mapping of keys, got 3"),
    ],
)
def test_bad_values_name_file_and_key(tmp_path: Path, text: str, expected: str) -> None:
    problems = problems_of(tmp_path, text)
    assert any(expected in p for p in problems), problems
    assert all(p.startswith(str(tmp_path / "bad.yaml") + ": ") for p in problems)


def test_every_problem_is_reported_at_once(tmp_path: Path) -> None:
    problems = problems_of(
        tmp_path, "geometry:\n  wheel_radius_m: -1\n  track_m: 0\ncontrol:\n  rate_hz: -10\n"
    )
    assert len(problems) == 3


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("geometry:\n  wheel_radius_m: [0.03\n", "YAML syntax error: line"),
        ("", "the file is empty"),
        ("   \n\n", "the file is empty"),
        ("# only a comment\n", "the file has no settings"),
        ("- a\n- b\n", "expected a YAML mapping of sections, got list"),
    ],
)
def test_unreadable_files(tmp_path: Path, text: str, expected: str) -> None:
    problems = problems_of(tmp_path, text)
    assert len(problems) == 1 and expected in problems[0], problems


def test_missing_file() -> None:
    with pytest.raises(ConfigError, match="no such file"):
        config.load("/nonexistent/robotd.yaml")


def test_bad_override() -> None:
    with pytest.raises(ConfigError, match=r"--set: 'filter\.kind': expected dotted\.key=value"):
        config.load(overrides=["filter.kind"])
    with pytest.raises(ConfigError, match=r"control\.rate_hz: must be > 0"):
        config.load(overrides=["control.rate_hz=-1"])


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robotd", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )


def test_check_config_cli_lists_problems_and_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("geometry:\n  wheel_radius_m: -0.033\nfilter:\n  kind: ekf\n")
    res = run_cli("check-config", str(bad))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert f"robotd: {bad}: geometry.wheel_radius_m: must be > 0, got -0.033" in lines
    assert any("filter.kind" in line for line in lines)
    assert "Traceback" not in res.stderr + res.stdout
    assert len(lines) == 2


def test_check_config_cli_ok() -> None:
    res = run_cli("check-config", "config/robotd.yaml")
    assert res.returncode == 0, res.stderr
    assert "ok" in res.stdout


def _leaf_keys(d: dict[str, object], prefix: str = "") -> list[str]:
    out: list[str] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        is_section = isinstance(v, dict) and k not in ("pins", "invert")
        out += _leaf_keys(v, key + ".") if is_section else [key]  # type: ignore[arg-type]
    return out


def test_every_key_is_documented() -> None:
    doc = (REPO / "docs" / "config.md").read_text()
    keys = _leaf_keys(config.to_dict(config.load()))
    missing = []
    for key in keys:
        section, _, leaf = key.rpartition(".")
        # a row may name several keys of one section: `a.b`, `.c`
        if f"`{key}`" not in doc and not (section and f"`.{leaf}`" in doc and section in doc):
            missing.append(key)
    assert not missing, f"docs/config.md does not describe: {missing}"


@pytest.mark.parametrize("command", ["run", "sim"])
def test_daemon_refuses_a_bad_config_like_check_config(tmp_path: Path, command: str) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("geometry:\n  wheel_radius_m: -0.033\nzenoh:\n  connect: [tcp/1.2.3.4]\n")
    checked = run_cli("check-config", str(bad))
    res = run_cli(command, "--config", str(bad))
    assert res.returncode == 2
    assert res.stderr == checked.stderr  # the same lines, and nothing started
    assert "running at" not in res.stderr and "Traceback" not in res.stderr + res.stdout
