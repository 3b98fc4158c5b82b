"""robotd.study.analyze: ANOVA against scipy, RMSE/NEES with known answers, the whole analysis."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from support.runs import make_run

from robotd import config
from robotd.cli import main as cli_main
from robotd.runs import RunRecord, save_npz
from robotd.study import analyze
from robotd.study import stats as study_stats

# ------------------------------------------------------------------ ANOVA


def test_anova_matches_scipy_and_the_textbook_formula() -> None:
    rng = np.random.default_rng(7)
    groups = [rng.normal(mu, 0.4, size=n) for mu, n in ((6.5, 80), (6.5, 75), (6.9, 90), (6.4, 60))]
    F, p = study_stats.anova(groups)
    ref = stats.f_oneway(*groups)
    assert ref.statistic == pytest.approx(F, rel=1e-12)
    assert p == pytest.approx(ref.pvalue, rel=1e-9)
    # by hand: between-group over within-group mean squares
    allv = np.concatenate(groups)
    k, N = len(groups), allv.size
    ssb = sum(g.size * (g.mean() - allv.mean()) ** 2 for g in groups)
    ssw = sum(((g - g.mean()) ** 2).sum() for g in groups)
    assert (ssb / (k - 1)) / (ssw / (N - k)) == pytest.approx(F, rel=1e-10)
    assert p < 1e-6  # one wheel is clearly faster


def test_anova_equal_groups_is_not_significant_and_degenerate_is_none() -> None:
    rng = np.random.default_rng(3)
    F, p = study_stats.anova([rng.normal(6.5, 0.3, 2000) for _ in range(4)])
    assert F is not None and p is not None and p > 0.001
    assert study_stats.anova([np.ones(5), np.ones(5)]) == (None, None)  # zero variance
    assert study_stats.anova([np.ones(1), np.ones(3)]) == (None, None)


def test_road_anova_pools_every_step_of_every_run() -> None:
    runs = [make_run("normal", i) for i in range(3)]
    ra = analyze.analyze_road("normal", runs)
    pooled = np.concatenate([r.speeds for r in runs])
    ref = stats.f_oneway(*pooled.T)
    assert ra.summary["anova"]["F"] == pytest.approx(ref.statistic)
    assert ra.summary["anova"]["per_run"]["p_lt_0.05"] == 1.0
    med = ra.summary["medians"]
    assert med["RR"] == pytest.approx(np.median(pooled[:, 2]))
    assert med["RR"] > med["FR"] + 0.2


# ------------------------------------------------------------------ RMSE / NEES


def test_rmse_known_answers() -> None:
    truth = np.zeros((10, 3))
    est = truth + np.array([0.1, 0.0, -0.2])
    assert study_stats.rmse(est, truth) == pytest.approx([0.1, 0.0, 0.2])
    alt = truth.copy()
    alt[:, 1] = 0.05 * np.where(np.arange(10) % 2 == 0, 1, -1)
    assert study_stats.rmse(alt, truth) == pytest.approx([0.0, 0.05, 0.0])


def test_nees_known_answers_full_and_observable() -> None:
    sd = np.array([0.01, 2.0, 0.02])
    cov = np.tile(np.diag(sd**2), (5, 1, 1))
    truth = np.zeros((5, 3))
    mean = truth + sd * np.array([1.0, 1.0, 1.0])  # one sigma off on every axis
    assert study_stats.nees(mean, cov, truth) == pytest.approx(np.full(5, 3.0))
    assert study_stats.nees(mean, cov, truth, study_stats.OBSERVABLE) == pytest.approx(
        np.full(5, 2.0)
    )
    # correlated covariance: NEES = e^T P^-1 e
    P = np.array([[2.0, 0.5, 0.1], [0.5, 1.0, 0.2], [0.1, 0.2, 0.5]])
    e = np.array([0.3, -0.4, 0.2])
    got = study_stats.nees(e[None], P[None], np.zeros((1, 3)))
    assert got[0] == pytest.approx(e @ np.linalg.inv(P) @ e)


def test_nees_band_consistent_vs_overconfident() -> None:
    rng = np.random.default_rng(11)
    n = 20000
    P = np.diag([0.01**2, 1.0, 0.03**2])
    err = rng.multivariate_normal(np.zeros(3), P, size=n)
    truth = np.zeros((n, 3))
    cov = np.tile(P, (n, 1, 1))
    honest = study_stats.band_stats(study_stats.nees(err, cov, truth), 3)
    assert honest["inside"] == pytest.approx(0.95, abs=0.01)
    assert honest["mean"] == pytest.approx(3.0, rel=0.03)
    over = study_stats.band_stats(
        study_stats.nees(err, cov / 10, truth), 3
    )  # reports 10x too small
    assert over["above"] > 0.5 and over["inside"] < 0.5
    lo, hi = study_stats.chi2_band(2)
    assert (lo, hi) == pytest.approx((stats.chi2.ppf(0.025, 2), stats.chi2.ppf(0.975, 2)))


def test_integrate_pose_follows_an_arc() -> None:
    n, dt, v, w = 101, 0.1, 0.2, 0.5
    vel = np.tile([v, 0.0, w], (n, 1))
    pose = study_stats.integrate_pose(vel, np.full(n, dt), np.zeros(3))
    T = (n - 1) * dt
    assert pose[-1, 2] == pytest.approx(w * T)
    assert pose[-1, 0] == pytest.approx(v / w * np.sin(w * T), abs=1e-3)
    assert pose[-1, 1] == pytest.approx(v / w * (1 - np.cos(w * T)), abs=1e-3)


def test_analyze_road_known_rmse_and_nees() -> None:
    runs = [make_run("ice", i) for i in range(4)]
    s = analyze.analyze_road("ice", runs).summary
    assert s["runs"] == 4 and s["with_truth"] == 4
    assert s["rmse"]["raw"] == pytest.approx([0.03, 0.0, 0.0], abs=1e-12)
    assert s["rmse"]["kf"] == pytest.approx([0.01, 0.0, 0.02], abs=1e-12)
    # kf: errors of one sigma on vx and wz -> NEES 2 everywhere, inside both bands
    assert s["nees_in_95"]["kf"] == 1.0 and s["nees_in_95_obs"]["kf"] == 1.0
    assert s["nees"]["kf"]["obs_2dof"]["mean"] == pytest.approx(2.0)
    # ukf reports 10x smaller standard deviations for the same errors -> NEES 200: overconfident
    assert s["nees_in_95_obs"]["ukf"] == 0.0
    assert s["nees"]["ukf"]["obs_2dof"]["above"] == 1.0
    assert s["ukf_vs_kf"]["max_abs_mean_diff"] == pytest.approx([0, 0, 0], abs=1e-12)
    assert s["reference"][0] == pytest.approx(6.54 * 0.033)
    assert s["loglik"]["kf"]["slope_per_s"] == pytest.approx(-0.01)
    # dead reckoning from truth reproduces the pose; kf's constant vx offset drifts about 0.01*9.9 m
    assert s["drift_m"]["truth"] == pytest.approx(0.0, abs=1e-9)
    assert 0.05 < s["drift_m"]["kf"] < 0.3


def test_runs_without_truth_get_wheel_statistics_only() -> None:
    runs = [make_run("trial-1", i, truth=False) for i in range(2)]
    s = analyze.analyze_road("trial-1", runs).summary
    assert s["rmse"] is None and s["nees_in_95"] is None
    assert s["anova"]["F"] is not None
    assert set(s["nis"]) == {"kf", "ukf"}


# ------------------------------------------------------------------ whole analysis


def _write_runs(d: Path) -> None:
    for road in ("normal", "ice"):
        for i in range(3):
            p = d / "runs" / road / f"{road}-{i:04d}.npz"
            p.parent.mkdir(parents=True, exist_ok=True)
            save_npz(make_run(road, i), p)


def test_run_analysis_writes_summary_figures_and_report(tmp_path: Path) -> None:
    _write_runs(tmp_path)
    doc = analyze.run_analysis([tmp_path], tmp_path, order=["normal", "ice"], progress=False)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["roads"].keys() == {"normal", "ice"}
    assert list(on_disk["roads"]) == ["normal", "ice"]
    for s in on_disk["roads"].values():
        assert s["runs"] == 3
        assert set(s["anova"]) >= {"F", "p"}
        assert set(s["rmse"]) == {"raw", "kf", "ukf", "skid_steer"} and len(s["rmse"]["kf"]) == 3
        assert set(s["nees_in_95"]) == {"kf", "ukf", "skid_steer"}
        assert s["truth"] == "period_average" and "p90" in s["rmse_per_run"]["skid_steer"]
    assert isinstance(on_disk["elapsed_s"], float)
    assert doc["inputs"] == 6
    figs = sorted(p.name for p in (tmp_path / "figures").glob("*.png"))
    for name in (
        "wheels_normal.png",
        "strip_ice.png",
        "estimates_ice.png",
        "belief_vx_normal.png",
        "ellipsoids_ice.png",
        "loglik.png",
        "nees.png",
        "rmse.png",
    ):
        assert name in figs
    for f in (tmp_path / "figures").glob("*.png"):
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 5000
    html = (tmp_path / "report.html").read_text()
    assert "figures/estimates_normal.png" in html and "ANOVA" in html
    assert "overconfident" in html


def test_cli_analyze_files_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_runs(tmp_path)
    files = [str(p) for p in sorted((tmp_path / "runs" / "ice").glob("*.npz"))]
    out = tmp_path / "out"
    assert cli_main(["analyze", *files, "--out", str(out), "--no-figures"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert list(s["roads"]) == ["ice"] and s["roads"]["ice"]["runs"] == 3
    assert "ice" in capsys.readouterr().out
    assert cli_main(["analyze", str(tmp_path / "nope")]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli_main(["analyze", str(tmp_path / "empty")]) == 2
    assert "no run files" in capsys.readouterr().err
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    assert cli_main(["analyze", str(bad), "--out", str(out)]) == 2
    assert "bad.npz" in capsys.readouterr().err


# ------------------------------------------------------------------ recorded trials (MCAP)


def _write_recording(path: Path, run: RunRecord, *, estimates: bool = True) -> None:
    """The run as the laptop tools record it: robotd.wheels/1 and robotd.estimate/1 on MCAP."""
    from robotd import messages
    from robotd.laptop.mcapio import McapRecorder

    with McapRecorder(path, label="ice", tool="robotd trial") as rec:
        rec.add_config("rover", run.config)
        for k in range(run.steps):
            stamp = 100.0 + float(run.t_s[k])
            rec.write(
                "robotd/rover/wheels",
                messages.Wheels(
                    seq=k,
                    stamp=stamp,
                    dt=float(run.dt_s[k]),
                    wheels=run.wheels,
                    speed=run.speeds[k],
                    counts=[int(c) for c in run.counts[k]],
                    setpoint=run.setpoint[k],
                    duty=run.duty[k],
                ).encode(),
            )
            if not estimates:
                continue
            for kind, e in run.estimates.items():
                rec.write(
                    f"robotd/rover/estimate/{kind}",
                    messages.Estimate(
                        seq=k,
                        stamp=stamp,
                        filter=kind,
                        mean=e.mean[k],
                        cov=e.cov[k],
                        raw=run.raw[k],
                        nis=float(e.nis[k]),
                        loglik=float(e.loglik[k]),
                        gated=False,
                    ).encode(),
                )


def test_recorded_trial_gets_the_same_analysis(tmp_path: Path) -> None:
    run = make_run("ice", 0)
    mcap = tmp_path / "trial-ice.mcap"
    _write_recording(mcap, run)
    out = tmp_path / "an"
    assert cli_main(["analyze", str(mcap), "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())["roads"]["ice"]
    direct = analyze.analyze_road("ice", [run]).summary
    assert s["runs"] == 1 and s["steps"] == run.steps
    assert s["anova"]["F"] == pytest.approx(direct["anova"]["F"])
    assert s["medians"] == pytest.approx(direct["medians"])
    assert s["rmse"] is None and s["nees_in_95"] is None  # no ground truth on a real road
    assert s["nis"]["kf"]["mean"] == pytest.approx(direct["nis"]["kf"]["mean"])
    assert s["loglik"]["ukf"]["slope_per_s"] == pytest.approx(-0.01)
    assert (out / "figures" / "estimates_ice.png").is_file()
    assert "ice" in (out / "report.html").read_text()


def test_recording_without_estimates_is_refiltered_offline(tmp_path: Path) -> None:
    run = make_run("ice", 1)
    mcap = tmp_path / "wheels-only.mcap"
    _write_recording(mcap, run, estimates=False)
    loaded = analyze.load_inputs([mcap], progress=False)[0]
    # raw (eq. 16) comes from the measured speeds when the recording has none
    from robotd.kinematics import Kinematics

    kin = Kinematics.from_geometry(config.load().geometry)
    assert loaded.raw == pytest.approx(kin.body_from_wheels(run.speeds))
    assert set(loaded.estimates) >= {"kf", "ukf"}
    assert np.isfinite(loaded.estimates["ukf"].mean).all()
    s = analyze.analyze_road("ice", [loaded]).summary
    assert s["kinds"] == ["kf", "ukf", "skid_steer"] and s["nis"]["ukf"]["n"] == run.steps


def test_scale_to_truth_finds_a_known_yaw_factor() -> None:
    run = make_run("grid", 0)
    run.raw = run.truth * np.array([1.0, 0.0, 0.5])  # eq. 16 reporting half the yaw rate
    s = analyze.analyze_road("grid", [run]).summary
    assert s["scale_to_truth"]["raw"][0] == pytest.approx(1.0)
    assert s["scale_to_truth"]["raw"][1] is None  # vy estimate identically zero
    assert s["scale_to_truth"]["raw"][2] == pytest.approx(2.0)


def test_slip_labels_name_the_differing_wheel_and_scores_count_it() -> None:
    sides = [np.array([0, 3]), np.array([1, 2])]  # FL, RL left; FR, RR right
    st = np.array(
        [
            [0.0, 0.0, 0.0, 0.0],  # no slip
            [0.02, 0.0, 0.0, 0.0],  # FL slips alone
            [0.05, 0.05, 0.05, 0.05],  # shared by all four: no label anywhere
        ]
    )
    side, wheel = study_stats.slip_labels(st, sides, 0.003)
    assert side.tolist() == [[False, False], [True, False], [False, False]]
    assert wheel.tolist() == [[False] * 4, [True, False, False, False], [False] * 4]
    flags = np.array([[False, False], [True, False], [True, False]])
    sc = study_stats.detection_scores(flags, side)
    assert sc["recall"] == 1.0 and sc["false_alarms"] == pytest.approx(1 / 5)


def test_model_labels_name_what_the_skid_steer_model_does_not_expect() -> None:
    """A turn the chi model predicts is no slip; a dragged side is two slipping wheels."""
    y = np.array([0.1, -0.1, -0.1, 0.1])  # FL, FR, RR, RL (left +)
    chi, wz = 1.7, 0.5
    turning = -(chi - 1.0) * y * wz  # each wheel's skid in the model's own turn
    st = np.vstack([turning, turning + np.array([-0.027, 0.0, 0.0, -0.027]), 0.05 + turning])
    truth = np.array([[0.2, 0.0, wz]] * 3)
    labels, e = study_stats.model_labels(st, truth, y, chi, 0.003)
    np.testing.assert_allclose(e[0], 0.0, atol=1e-15)
    assert labels.tolist() == [[False] * 4, [True, False, False, True], [True] * 4]
    # the partner label sees neither the turn's skid nor the dragged pair
    _, partner = study_stats.slip_labels(st, [np.array([0, 3]), np.array([1, 2])], 0.003)
    assert not partner[:2].any()


def test_goals_report_met_and_missed_by_how_much() -> None:
    roads = {
        "normal": {
            "rmse": {"skid_steer": [0.001, 0.0, 0.003]},
            "nees": {"skid_steer": {"obs_2dof": {"inside": 0.9, "above": 0.01}}},
            "slip": {"side": {"false_alarms": 0.0}},
        }
    }
    rows = {g["goal"]: g for g in analyze.goals_of(roads)["normal"]}
    assert rows["vx RMSE (m/s)"]["met"] is True
    assert rows["wz RMSE (rad/s)"]["met"] is False
    assert rows["wz RMSE (rad/s)"]["miss"] == pytest.approx(0.001)
    assert "NO (by 0.001)" in analyze.format_goals({"goals": analyze.goals_of(roads)})


def test_slip_table_prints_both_labels_with_and_without_the_demand() -> None:
    def sc(recall: float, fa: float) -> dict[str, float]:
        return {"recall": recall, "false_alarms": fa}

    roads = {
        "grid": {
            "slip": {
                "gyro": False,
                "wheel": sc(0.713, 0.0329),
                "wheel_vs_partner": sc(0.952, 0.19),
                "wheel_without_demand": sc(0.404, 0.0159),
                "wheel_without_demand_vs_partner": sc(0.866, 0.0269),
            }
        },
        "trial-1": {"rmse": {}},
    }
    lines = analyze.format_slip({"roads": roads}).splitlines()
    assert len(lines) == 2 and "trial-1" not in lines[1]
    assert lines[1].split() == [
        "grid", "no", "0.713/0.0329", "0.952/0.1900", "0.404/0.0159", "0.866/0.0269"
    ]  # fmt: skip
    assert analyze.format_slip({"roads": {"trial-1": {}}}) == ""
