"""robotd.runs: .npz run files round-trip, and a damaged or foreign file is a one-line InputError."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from robotd.cli import main as cli_main
from robotd.errors import InputError
from robotd.runs import EstimateArrays, RunRecord, load_npz, save_npz


def small_run(steps: int = 6) -> RunRecord:
    rng = np.random.default_rng(3)
    return RunRecord(
        t_s=0.1 * np.arange(1, steps + 1),
        dt_s=np.full(steps, 0.1),
        speeds=rng.normal(6.5, 0.1, (steps, 4)),
        counts=np.cumsum(np.full((steps, 4), 200.0), axis=0),
        setpoint=np.full((steps, 4), 6.54),
        duty=np.full((steps, 4), 0.5),
        raw=rng.normal(size=(steps, 3)),
        estimates={
            "kf": EstimateArrays(
                rng.normal(size=(steps, 3)),
                np.tile(np.eye(3), (steps, 1, 1)),
                np.ones(steps),
                -np.ones(steps),
            )
        },
        truth=np.zeros((steps, 3)),
        pose=np.zeros((steps, 3)),
        config={"geometry": {"wheels": ["FL", "FR", "RR", "RL"]}},
        meta={"road": "normal"},
    )


def test_round_trip(tmp_path: Path) -> None:
    run = small_run()
    back = load_npz(save_npz(run, tmp_path / "r.npz"))
    assert back.steps == 6 and back.meta == run.meta and back.config == run.config
    np.testing.assert_array_equal(back.speeds, run.speeds)
    np.testing.assert_array_equal(back.estimates["kf"].cov, run.estimates["kf"].cov)
    assert not (tmp_path / "r.npz.part").exists()


@pytest.mark.parametrize(
    ("damage", "what"),
    [
        (lambda r: setattr(r, "speeds", r.speeds[:4]), "speeds has shape (4, 4), expected (6, 4)"),
        (lambda r: setattr(r, "raw", r.raw[:, :2]), "raw has shape (6, 2), expected (6, 3)"),
        (lambda r: setattr(r, "truth", r.truth[:5]), "truth has shape (5, 3)"),
        (lambda r: setattr(r.estimates["kf"], "cov", r.estimates["kf"].cov[:, :2]), "est.kf.cov"),
        (lambda r: setattr(r, "config", {"geometry": {"wheels": ["L", "R"]}}), "(6, 2)"),
    ],
)
def test_arrays_that_do_not_fit_are_named(tmp_path: Path, damage, what: str) -> None:  # type: ignore[no-untyped-def]
    run = small_run()
    damage(run)
    p = save_npz(run, tmp_path / "bad.npz")
    with pytest.raises(InputError, match="array ") as e:
        load_npz(p)
    assert what in str(e.value) and str(p) in str(e.value)


def test_a_header_that_is_not_an_object(tmp_path: Path) -> None:
    p = tmp_path / "h.npz"
    np.savez(p, header=np.frombuffer(json.dumps([1, 2]).encode(), dtype=np.uint8))
    with pytest.raises(InputError, match="header is not a JSON object"):
        load_npz(p)


def test_analyze_and_plot_say_what_is_wrong(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = small_run()
    run.speeds = run.speeds[:, :2]
    p = save_npz(run, tmp_path / "narrow.npz")
    for argv in (["analyze", str(p), "--no-figures"], ["plot", str(p)]):
        rc = cli_main([*argv, "--out", str(tmp_path / argv[0])])
        err = capsys.readouterr().err
        assert rc == 2 and "array speeds has shape (6, 2), expected (6, 4)" in err, err
        assert "internal error" not in err
