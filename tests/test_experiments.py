"""Smoke tests of the experiment commands at tiny sizes: they run, print and write their files."""

import csv

import numpy as np
import pytest

from experiments import attack_level, cli, p1_sweep, readings_report, roc, trajectory
from experiments.readings import READINGS, Reading


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_p1_sweep_roc_trajectory_attack_level(tmp_path, capsys):
    out = ["--out", str(tmp_path), "--no-progress", "--runs", "3"]
    p1_sweep.main(out)
    assert [float(r["p1"]) for r in rows(tmp_path / "p1_sweep_literal.csv")] == list(p1_sweep.P1_GRID)
    roc.main(out)
    roc_rows = rows(tmp_path / "roc_literal.csv")
    rates = [float(r["false_alarm_rate_per_step"]) for r in roc_rows]
    assert rates == sorted(rates)  # a higher threshold alarms more often
    trajectory.main(["--out", str(tmp_path), "--seed", "1"])
    assert len(rows(tmp_path / "trajectory_literal.csv")) == 4000
    attack_level.main(out)
    level = rows(tmp_path / "attack_level_literal.csv")[0]
    assert 0 < float(level["mean_of_run_means"]) < 1
    for name in ("p1_sweep", "roc", "trajectory", "attack_level"):
        assert (tmp_path / f"{name}_literal.png").stat().st_size > 1000
    assert "command: python -m experiments." in capsys.readouterr().out


def test_readings_report_and_cli(tmp_path, capsys):
    readings_report.main(["--runs", "2", "--out", str(tmp_path)])
    report = rows(tmp_path / "readings_report.csv")
    assert {r["reading"] for r in report} == set(READINGS) and len(report) == 3 * len(READINGS)
    cli.main(["trajectory", "--out", str(tmp_path), "--reading", "closed-loop"])
    assert (tmp_path / "trajectory_closed-loop.csv").exists()


def test_readings_change_what_they_say():
    lit, sticky, stay = READINGS["literal"], READINGS["sticky-delays"], READINGS["p1-stay"]
    T = sticky.transition(10, 0.99, 0.9)
    np.testing.assert_allclose(T[1:, 1:], np.eye(10) * 0.01)  # a delayed mode stays itself or returns to 0
    np.testing.assert_allclose(T.sum(axis=1), 1.0)
    np.testing.assert_allclose(stay.transition(10, 0.99, 0.9), lit.transition(10, 0.01, 0.9))
    assert READINGS["closed-loop"].controller().closed_loop_from == 0
    assert READINGS["r-as-std"].sim_plant().R[0, 0] == 1e-4
    with pytest.raises(ValueError, match="delayed_modes"):
        Reading(delayed_modes="sometimes")


def test_env_frames_renders_one_episode_of_each_environment(tmp_path, capsys):
    from experiments import env_frames

    env_frames.main(["--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "DelayAttack-v0 (the drawn loop's factors" in out and "DelayDetect-v0 with the IMM rule" in out
    for name in ("delay_attack.png", "delay_detect.png"):
        assert (tmp_path / name).stat().st_size > 10_000
