"""Leaderboard: failures stay local, the cache resumes, calibration meets its budget, pool == Dask."""

import json

import numpy as np
import pytest

from delay_env import NoAttack, StepDelay
from detectors import Detector
from experiments.board.cache import ResultCache
from experiments.board.report import calibrate, merge
from experiments.board.suite import Scenario
from experiments.board.work import Task, run_task
from experiments.leaderboard import dask_cluster, leaderboard, process_pool
from experiments.leaderboard import main as leaderboard_main

TINY = [
    Scenario("calibration", "no attack", NoAttack(), 400, 1),
    Scenario("no-attack", "no attack", NoAttack(), 400, 2),
    Scenario("step", "0.3 s step", StepDelay(3, (100, 200)), 400, 3),
    Scenario("closed-loop", "closed loop", StepDelay(3, (100, 200)), 400, 4, closed_loop_from=0),
]


class NaNDetector(Detector):
    """Always returns NaN: must be reported as failed everywhere."""

    threshold = 0.5

    def reset(self, n_runs, x0=None):
        self.n = n_runs

    def update(self, u_prev, y_t):
        return np.full(self.n, np.nan), np.zeros(self.n, dtype=bool)


class FlakyDetector(Detector):
    """Raises when the speed leaves 60 +- 20 km/h, which happens only in the closed-loop scenario."""

    threshold = 0.5
    alarm_on_low = False

    def reset(self, n_runs, x0=None):
        self.n = n_runs

    def update(self, u_prev, y_t):
        y = np.asarray(y_t, dtype=float).reshape(self.n)
        if np.any(np.abs(y - 60) > 20):
            raise RuntimeError("speed out of range")
        return np.abs(y - 60), np.abs(y - 60) >= self.threshold


def rows_by_key(rows):
    """Rows without the timing column, as JSON text (so that NaN equals NaN)."""
    return {(r["detector"], r["variant"], r["scenario"]):
            json.dumps({k: v for k, v in r.items() if k != "us_per_step"}, sort_keys=True) for r in rows}


def board(submit, cache=None, detectors=(("cusum", "{}"), ("imm", "{}")), runs=40):
    return leaderboard(list(detectors), TINY, runs=runs, chunk_runs=15, fa_budget=0.05, submit=submit, cache=cache,
                       progress=False)


def test_failing_detectors_are_reported_without_losing_the_others():
    rows, _ = board(process_pool(1), detectors=[("cusum", "{}"), ("tests.test_leaderboard:NaNDetector", "{}"),
                                               ("tests.test_leaderboard:FlakyDetector", "{}")])
    status = {(r["detector"], r["scenario"]): r["status"] for r in rows}
    nan = "tests.test_leaderboard:NaNDetector"
    flaky = "tests.test_leaderboard:FlakyDetector"
    assert all(status[(nan, s)] == "failed" for s in ("no-attack", "step", "closed-loop"))
    assert status[(flaky, "closed-loop")] == "failed" and status[(flaky, "step")] == "ok"
    assert all(status[("cusum", s)] == "ok" for s in ("no-attack", "step", "closed-loop"))
    err = next(r["error"] for r in rows if r["detector"] == nan)
    assert "non-finite statistic" in err
    assert {r["detector"] for r in rows} >= {"null (never alarms)", "oracle (alarms at onset)"}


def test_cache_resumes_after_an_interruption(tmp_path):
    cache = ResultCache(tmp_path)
    computed = []

    def interrupted(tasks):
        for k, task in enumerate(tasks):
            if k == 5:
                raise KeyboardInterrupt
            computed.append(task)
            yield task, run_task(task)

    with pytest.raises(KeyboardInterrupt):
        board(interrupted, cache)
    assert len(list(tmp_path.glob("*.json"))) == 5  # the finished chunks are on disk
    rerun = []

    def counting(tasks):
        for task in tasks:
            rerun.append(task)
            yield task, run_task(task)

    rows, _ = board(counting, cache)
    fresh, _ = board(process_pool(1))
    assert rows_by_key(rows) == rows_by_key(fresh)
    total = len(rerun) + 5
    assert not set(computed) & set(rerun) and total == len(list(tmp_path.glob("*.json")))
    again = []
    board(lambda tasks: ((again.append(t), (t, run_task(t)))[1] for t in tasks), cache)
    assert again == []  # everything cached now


def test_calibration_meets_the_false_alarm_budget_out_of_sample():
    budget, n = 0.05, 600
    cal = merge([run_task(Task("cusum", "{}", TINY[0], f, 100, (15.0,))) for f in range(0, n, 100)])
    test = merge([run_task(Task("cusum", "{}", TINY[1], f, 100, (15.0,))) for f in range(0, n, 100)])
    threshold = calibrate(cal, budget)
    in_sample = (cal["pre_extreme"] >= threshold).mean()
    out_sample = (test["pre_extreme"] >= threshold).mean()
    assert in_sample <= budget and in_sample >= budget - 1.5 / n
    # calibration and test are independent samples of the same law: their difference is binomial noise
    assert abs(out_sample - budget) < 4 * np.sqrt(2 * budget * (1 - budget) / n)


def test_process_pool_and_dask_local_cluster_give_identical_results():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            dask_rows, _ = board(dask_cluster(client))
    pool_rows, _ = board(process_pool(2))
    assert rows_by_key(dask_rows) == rows_by_key(pool_rows)


def test_command_writes_the_board(tmp_path, capsys):
    leaderboard_main(["--runs", "20", "--chunk-runs", "20", "--detector", "cusum", "--detector", "imm",
                      "--detector-kwargs", '{"threshold": 15.0}', "--out", str(tmp_path), "--no-progress",
                      "--workers", "1"])
    text = (tmp_path / "leaderboard.md").read_text()
    assert "## table1" in text and "| cusum {\"threshold\": 15.0} | calibrated" in text
    for name in ("leaderboard.csv", "leaderboard.json", "roc.png", "add_bars.png"):
        assert (tmp_path / name).stat().st_size > 100
    assert "command: python -m experiments.leaderboard" in capsys.readouterr().out
