"""Leaderboard: failures stay local, the cache resumes and is verified, calibration meets its budget,
pool == Dask, and the command survives misbehaving detectors end to end."""

import functools
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from delay_env import NoAttack, RampDelay, StepDelay
from detectors import Detector
from experiments.board import calibration
from experiments.board.cache import CacheWarning, ResultCache, canonical, checksum
from experiments.board.report import ROW_FIELDS, merge
from experiments.board.suite import Scenario
from experiments.board.work import Task, probe_on, run_task
from experiments.leaderboard import dask_cluster, in_process, leaderboard, process_pool
from experiments.leaderboard import main as leaderboard_main

ROOT = Path(__file__).resolve().parents[1]
PLUGINS = "tests.misbehaving_detectors"
TINY = [
    Scenario("calibration", "no attack", NoAttack(), 400, 1),
    Scenario("no-attack", "no attack", NoAttack(), 400, 2),
    Scenario("step", "0.3 s step", StepDelay(3, (100, 200)), 400, 3),
    Scenario("closed-loop", "closed loop", StepDelay(3, (100, 200)), 400, 4, closed_loop_from=0),
    Scenario("calibration-closed-loop", "no attack, closed loop", NoAttack(), 400, 5, closed_loop_from=0),
]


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


class WritesIntoItsInput(FlakyDetector):
    """Overwrites the measurements and inputs it was given (a plug-in bug the board must contain)."""

    def update(self, u_prev, y_t):
        return np.zeros(self.n), np.zeros(self.n, dtype=bool)

    def run(self, u, y, x0=None):
        result = super().run(u, y, x0=x0)
        u[...], y[...] = 0.0, 0.0
        return result


def rows_by_key(rows):
    """Rows without the timing column, as JSON text (so that NaN equals NaN)."""
    return {(r["detector"], r["detector_kwargs"], r["variant"], r["scenario"]):
            json.dumps({k: v for k, v in r.items() if k != "us_per_step"}, sort_keys=True) for r in rows}


def board(submit, cache=None, detectors=(("cusum", "{}"), ("imm", "{}")), runs=40):
    return leaderboard(list(detectors), TINY, runs=runs, chunk_runs=15, fa_budget=0.05, submit=submit, cache=cache,
                       progress=False)


def strict_json(path: Path):
    """Parse as a strict parser (a browser's JSON.parse, jq) would: NaN/Infinity tokens are errors."""
    def reject(token):
        raise ValueError(f"non-standard JSON token {token}")
    return json.loads(path.read_text(), parse_constant=reject)


def test_failing_detectors_are_reported_without_losing_the_others():
    rows, _ = board(in_process(), detectors=[("cusum", "{}"), (f"{PLUGINS}:ReturnsNaN", "{}"),
                                             ("tests.test_leaderboard:FlakyDetector", "{}")])
    assert all(tuple(r) == ROW_FIELDS for r in rows)  # one schema for ok and failed rows
    status = {(r["detector"], r["variant"], r["scenario"]): r["status"] for r in rows}
    nan, flaky = f"{PLUGINS}:ReturnsNaN", "tests.test_leaderboard:FlakyDetector"
    assert all(status[(nan, "default", s)] == "failed" for s in ("no-attack", "step", "closed-loop"))
    assert status[(flaky, "default", "closed-loop")] == "failed" and status[(flaky, "calibrated", "step")] == "ok"
    assert all(status[("cusum", v, s)] == "ok" for s in ("no-attack", "step", "closed-loop")
               for v in ("default", "calibrated"))
    err = next(r["error"] for r in rows if r["detector"] == nan)
    assert "ReturnsNaN.update() at step 0 returned a non-finite statistic nan" in err
    assert {r["detector"] for r in rows if r["variant"] == "reference"} == {"null", "perfect", "bound"}


def test_each_scenario_is_calibrated_on_runs_of_its_own_loop():
    rows, _ = board(in_process(), detectors=[("cusum", "{}")])
    notes = {r["scenario"]: r["note"] for r in rows if r["variant"] == "calibrated"}
    assert "(calibration-closed-loop)" in notes["closed-loop"]
    assert all("(calibration)" in notes[s] for s in ("no-attack", "step"))
    assert not any(r["scenario"].startswith("calibration") for r in rows)
    # without a calibration of the closed loop its calibrated row fails, naming why; the others stand
    rows, _ = leaderboard([("cusum", "{}")], TINY[:-1], runs=20, chunk_runs=20, fa_budget=0.05, submit=in_process(),
                          cache=None, progress=False)
    closed = next(r for r in rows if r["variant"] == "calibrated" and r["scenario"] == "closed-loop")
    assert closed["status"] == "failed" and "no calibration scenario" in closed["error"]
    assert "closed_loop_from=0" in closed["error"]
    assert all(r["status"] == "ok" for r in rows if r["variant"] == "calibrated" and r["scenario"] != "closed-loop")


def test_cache_resumes_after_an_interruption(tmp_path):
    cache = ResultCache(tmp_path)
    computed = []

    def interrupted(fn, tasks, skip=None):
        for k, task in enumerate(tasks):
            if fn is run_task and k == 5:
                raise KeyboardInterrupt
            if fn is not probe_on:  # probes are never cached
                computed.append(task)
            yield task, fn(task)

    with pytest.raises(KeyboardInterrupt):
        board(interrupted, cache)
    assert len(list(tmp_path.glob("*.json"))) == 5  # the finished chunks are on disk
    rerun = []

    def counting(fn, tasks, skip=None):
        for task in tasks:
            if fn is not probe_on:
                rerun.append(task)
            yield task, fn(task)

    rows, _ = board(counting, cache)
    fresh, _ = board(in_process())
    assert rows_by_key(rows) == rows_by_key(fresh)
    assert not set(computed) & set(rerun) and len(rerun) + 5 == len(list(tmp_path.glob("*.json")))
    rerun.clear()
    board(counting, cache)
    assert rerun == []  # everything cached now


def test_cache_rejects_corrupt_edited_and_foreign_entries(tmp_path):
    cache = ResultCache(tmp_path)
    task = Task("cusum", "{}", TINY[2], 0, 5, (15.0,), "builtin")
    other = Task("cusum", "{}", TINY[2], 5, 5, (15.0,), "builtin")
    result = run_task(task)
    cache.put(task, result)
    assert cache.get(task) == result
    path = cache.path(task)
    text = path.read_text()
    assert text == canonical({"key": task.key(), "result": result, "checksum": checksum(task.key(), result)})
    path.write_text(text[: len(text) // 2])  # truncated
    with pytest.warns(CacheWarning, match=str(path.name)):
        assert cache.get(task) is None
    stored = json.loads(text)
    stored["result"]["tau"][0][0] += 1  # a hand edit that keeps the file valid JSON
    path.write_text(json.dumps(stored))
    with pytest.warns(CacheWarning, match="checksum"):
        assert cache.get(task) is None
    path.write_text(text.replace('"status":"ok"', '"status":"OK"'))  # an edit in the layout put writes
    with pytest.warns(CacheWarning, match="checksum"):
        assert cache.get(task) is None
    path.write_text(json.dumps(json.loads(text), indent=1))  # the same entry in another layout
    assert cache.get(task) == result
    cache.put(other, run_task(other))
    cache.path(other).replace(path)  # a valid entry under the wrong name
    with pytest.warns(CacheWarning, match="another task"):
        assert cache.get(task) is None
    path.unlink()
    cache.put(task, {"status": "failed", "error": "transient"})
    assert not path.exists()  # failures are never cached


def test_window_maxima_and_first_passages_read_the_records_as_defined():
    """The vectorised readers against their definitions written out: the last record before a window's end,
    the first record at or above a level; runs without records, windows of length 0 and beyond the end."""
    rng = np.random.default_rng(7)
    records = []
    for _ in range(300):
        steps = np.sort(rng.choice(500, size=rng.integers(0, 12), replace=False))
        records.append([[int(t), float(v)] for t, v in zip(steps, np.sort(rng.normal(size=steps.size)), strict=True)])

    def last_before(run, end):
        return max((v for t, v in run if t < end), default=-np.inf)

    def first_at(run, level, horizon):
        return next((t for t, v in run if v >= level), horizon)

    ends = rng.integers(0, 600, len(records))
    expected = [last_before(r, e) for r, e in zip(records, ends, strict=True)]
    assert np.array_equal(calibration.window_maxima(records, ends), expected)
    assert np.array_equal(calibration.window_maxima(records, 0), np.full(len(records), -np.inf))
    flat = calibration.flatten(records)
    for level in (-3.0, 0.0, 0.5, 9.0):
        expected = [first_at(r, level, 500) for r in records]
        assert np.array_equal(calibration.first_passages(records, level, 500), expected)
        assert np.array_equal(calibration.first_passages(flat, level, 500), expected)
    assert sum(not r for r in records) > 10 and (calibration.first_passages(records, 0.0, 500) < 500).sum() > 100


def test_calibration_certifies_the_budget_out_of_sample():
    budget, n = 0.05, 600
    cal = merge([run_task(Task("cusum", "{}", TINY[0], f, 100, (15.0,))) for f in range(0, n, 100)])
    test = merge([run_task(Task("cusum", "{}", TINY[1], f, 100, (15.0,))) for f in range(0, n, 100)])
    result = calibration.calibrate(calibration.window_maxima(cal["pre_records"], cal["n_steps"]), budget)
    k = result.allowed
    assert result.feasible and calibration.clopper_pearson_upper(k, n) <= budget
    assert calibration.clopper_pearson_upper(k + 1, n) > budget  # the most permissive certified count
    in_sample = (calibration.window_maxima(cal["pre_records"], cal["n_steps"]) >= result.level).sum()
    held_out = (calibration.window_maxima(test["pre_records"], test["n_steps"]) >= result.level).mean()
    assert in_sample <= k
    # certified: the held-out PFA is below the budget up to binomial noise, and not trivially zero
    assert 0.01 < held_out <= budget + 3 * np.sqrt(budget * (1 - budget) / n)


def test_calibration_helpers_against_hand_values():
    records = [[[0, 1.0], [4, 3.0], [9, 5.0]], [], [[2, -1.0]]]
    np.testing.assert_array_equal(calibration.window_maxima(records, [5, 5, 5]), [3.0, -np.inf, -1.0])
    np.testing.assert_array_equal(calibration.window_maxima(records, [4, 0, 3]), [1.0, -np.inf, -1.0])
    np.testing.assert_array_equal(calibration.first_passages(records, 2.0, 20), [4, 20, 20])
    assert calibration.clopper_pearson_upper(0, 100) == pytest.approx(1 - 0.05 ** (1 / 100))
    assert calibration.clopper_pearson_upper(5, 5) == 1.0
    result = calibration.calibrate(np.array([5.0, 4.0, 3.0, 2.0, 1.0] * 20), budget=0.5)
    assert result.feasible and result.level > [5.0, 4.0, 3.0, 2.0, 1.0][result.allowed // 20]
    infeasible = calibration.calibrate(np.arange(10.0), budget=0.01)  # 10 runs cannot certify 1 %
    assert not infeasible.feasible and infeasible.allowed == 0 and infeasible.level > 9.0


def test_the_detectors_of_a_chunk_share_one_simulation_that_none_of_them_can_change(monkeypatch):
    simulated = []
    simulate = Scenario.simulate

    def counted(self, first_run, n_runs):
        simulated.append((self.name, first_run, n_runs))
        return simulate(self, first_run, n_runs)

    alone, _ = board(in_process(), detectors=[("cusum", "{}")])
    monkeypatch.setattr(Scenario, "simulate", counted)
    writer = "tests.test_leaderboard:WritesIntoItsInput"
    shared, _ = board(in_process(), detectors=[(writer, "{}"), ("cusum", "{}"), ("imm", "{}")])
    assert len(simulated) == len(set(simulated)) == len(TINY) * 3  # 40 runs in chunks of 15: once each
    def cusum(rows):
        return {k: v for k, v in rows_by_key(rows).items() if k[0] == "cusum"}

    assert cusum(shared) == cusum(alone) and len(cusum(alone)) == 6  # the writer ran first on each chunk


def test_a_free_worker_takes_its_last_chunk_s_tasks_then_a_chunk_no_other_worker_holds():
    from types import SimpleNamespace

    from experiments.board.pool import _Queue

    tasks = [SimpleNamespace(affinity=key, n=n) for n, key in enumerate("abacbd")] + [SimpleNamespace(n=6)]
    queue = _Queue(tasks)
    first, second = queue.take(None, set()), queue.take(None, {"a"})
    assert (first.n, second.n) == (0, 1)  # the second worker starts on another chunk
    assert queue.take("a", {"b"}).n == 2  # the first one stays on its chunk
    assert queue.take("a", {"b"}).n == 3  # chunk a is done: the first chunk nobody holds (c)
    assert queue.take("b", {"c"}).n == 4
    assert [queue.take(None, set()).n for _ in range(2)] == [5, 6] and queue.take(None, set()) is None


def numba_threads(_task) -> int:
    import numba

    return numba.get_num_threads()


def test_pool_workers_share_the_cores_among_their_parallel_kernels():
    import os

    from experiments.board.pool import IsolatedPool

    cores = os.cpu_count() or 1
    for workers in (1, 2):
        found = [threads for _, threads in IsolatedPool(workers, timeout=60).map_unordered(numba_threads, range(3))]
        assert found == [max(1, cores // min(workers, 3))] * 3


def started_at(_task) -> float:
    import time

    return time.monotonic()


def test_a_pool_worker_gets_its_next_task_before_the_consumer_stores_its_result():
    """A worker does not wait while the board writes the result it just returned to the cache."""
    import time

    from experiments.board.pool import IsolatedPool

    results = IsolatedPool(1, timeout=60).map_unordered(started_at, range(2))
    _, first = next(results)
    time.sleep(1.0)  # the consumer storing the first result
    resumed = time.monotonic()
    _, second = next(results)
    assert first < second < resumed - 0.5  # the second task started while the consumer was busy


@pytest.mark.slow
def test_process_pool_and_dask_local_cluster_give_identical_results():
    distributed = pytest.importorskip("distributed")
    import dask

    one_retry = dask.config.set({"distributed.scheduler.allowed-failures": 1})  # a dying task fails sooner
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    errors = {}
    with one_retry, cluster, distributed.Client(cluster) as client:
        dask_rows, _ = board(dask_cluster(client))
        for name, timeout in (("Sleeps", 2), ("Exits", 60)):  # a long timeout: worker restarts take a while
            broken, _ = leaderboard([(f"{PLUGINS}:{name}", "{}")], TINY[:2], runs=10, chunk_runs=10, fa_budget=0.05,
                                    submit=dask_cluster(client, timeout=timeout), cache=None, progress=False)
            errors[name] = broken[0]["error"]
    pool_rows, _ = board(process_pool(2))
    assert rows_by_key(dask_rows) == rows_by_key(pool_rows)
    assert "timed out after 2 s" in errors["Sleeps"]
    assert "KilledWorker" in errors["Exits"] or "no Dask worker ran it" in errors["Exits"]


@pytest.mark.slow
def test_command_writes_the_board(tmp_path, capsys):
    leaderboard_main(["--runs", "20", "--calibration-runs", "20", "--chunk-runs", "20", "--detector", "cusum",
                      "--detector", "imm",
                      "--detector-kwargs", '{"threshold": 15.0}', "--out", str(tmp_path), "--no-progress",
                      "--workers", "1", "--scenario", "table1", "--scenario", "no-attack"])
    text = (tmp_path / "leaderboard.md").read_text()
    assert "## paper / table1" in text and "| cusum {\"threshold\": 15.0} | calibrated" in text
    for name in ("leaderboard.csv", "leaderboard.json", "leaderboard.html", "add_vs_arl_paper.png",
                 "add_bars_population.png"):
        assert (tmp_path / name).stat().st_size > 100
    pictures = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pictures == [f"{kind}_{family}.png" for kind in ("add_bars", "add_vs_arl")
                        for family in ("paper", "population", "shifted")]
    assert all(f"]({name})" in text for name in pictures)  # the Markdown shows them
    page = (tmp_path / "leaderboard.html").read_text()
    assert page.count("src='data:image/png;base64,") == len(pictures)  # self-contained
    for section in ("<section id='paper'>", "<section id='population'>", "<tbody class='reference'>",
                    "<details><summary>Default thresholds", "<table class='sortable'>", "<h2>Provenance</h2>"):
        assert section in page, section
    # the ranking family first, the paper's model (reproduction) last
    assert page.index("<section id='population'>") < page.index("<section id='shifted'>") < page.index(
        "<section id='paper'>") < page.index("paper / table1")
    assert "<td data-v='" in page and "perfect (alarms exactly at the onset" in page
    board_json = strict_json(tmp_path / "leaderboard.json")
    assert {"suite_version", "runs", "calibration_runs", "fa_budget", "families", "command"} <= set(board_json["meta"])
    assert set(board_json["meta"]["rankings"]) == {"paper", "population", "shifted"}
    from experiments.board.publish import publish

    docs = tmp_path / "docs"
    publish(tmp_path, docs)  # the site's board page: every figure it shows is there, the rows are the board's
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", (docs / "leaderboard.md").read_text())
    assert len(links) == len(pictures) and all((docs / link).is_file() for link in links)
    assert json.loads((docs / "data" / "leaderboard.json").read_text())["rows"] == board_json["rows"]
    assert all(set(r) == set(ROW_FIELDS) for r in board_json["rows"])
    out = capsys.readouterr().out
    assert "command: python -m experiments.leaderboard --runs 20 --calibration-runs 20 --chunk-runs 20" in out
    assert "WARNING: 20 calibration runs cannot certify" in out and "--calibration-runs >= 299" in out


@pytest.mark.parametrize("argv, flag", [(["--runs", "0"], "--runs"), (["--runs", "-5"], "--runs"),
                                        (["--workers", "0"], "--workers"), (["--fa-budget", "0"], "--fa-budget"),
                                        (["--detector-kwargs", "{bad json"], "--detector-kwargs"),
                                        (["--task-timeout", "0"], "--task-timeout"),
                                        (["--scenario", "nope"], "--scenario"),
                                        (["--detector", "nope"], "--detector")])
def test_bad_arguments_are_usage_errors(argv, flag, capsys):
    with pytest.raises(SystemExit) as exit_info:
        leaderboard_main(argv)
    assert exit_info.value.code == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert error.startswith("python -m experiments.leaderboard: error:") and flag in error


def cli(*args, pythonpath=(), **kwargs) -> subprocess.CompletedProcess:
    """The leaderboard as a user runs it: a fresh interpreter in the repository root."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([*map(str, pythonpath), str(ROOT)])}
    return subprocess.run([sys.executable, "-m", "experiments.leaderboard", "--no-progress", *args], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=240, **kwargs)


@pytest.mark.slow
def test_misbehaving_detectors_become_failed_rows_through_the_command(tmp_path):
    expected = {"RaisesInInit": "RuntimeError: cannot build me", "RaisesInUpdate": "RuntimeError: update exploded",
                "ReturnsNaN": "non-finite statistic nan", "ReturnsInf": "non-finite statistic inf",
                "ReturnsScalar": "statistic of shape (), expected (20,)", "Sleeps": "timed out after 2 s",
                "Exits": "worker process died (exit code 3)", "Missing": "has no attribute 'Missing'"}
    args = ["--runs", "20", "--calibration-runs", "20", "--chunk-runs", "20", "--family", "paper", "--scenario",
            "table1", "--task-timeout", "2", "--out",
            str(tmp_path), "--detector", "cusum"]
    for name in expected:
        args += ["--detector", f"{PLUGINS}:{name}"]
    args += ["--detector", "no.such.module:Detector"]
    done = cli(*args)
    assert done.returncode == 1, done.stderr  # after writing the whole report
    failed = sorted([f"{PLUGINS}:{name}" for name in expected] + ["no.such.module:Detector"])
    assert f"FAILED rows for {len(failed)} detector(s): {', '.join(failed)} (exit status 1)" in done.stdout
    rows = strict_json(tmp_path / "leaderboard.json")["rows"]
    for name, error in expected.items():
        mine = [r for r in rows if r["detector"] == f"{PLUGINS}:{name}"]
        assert mine and all(r["status"] == "failed" and error in r["error"] for r in mine), (name, mine)
        assert f"FAILED {PLUGINS}:{name} on" in done.stdout
    assert any("cannot import module 'no.such.module'" in (r["error"] or "") for r in rows)
    for name in ("Sleeps", "Exits"):  # fail fast: one timeout (worker death) per detector, its other tasks not run
        assert done.stderr.count(f"FAILED {PLUGINS}:{name}:") == 1, done.stderr
        assert any("its other tasks were not run" in r["error"] for r in rows if r["detector"] == f"{PLUGINS}:{name}")
    cusum = [r for r in rows if r["detector"] == "cusum"]
    assert len(cusum) == 2 and all(r["status"] == "ok" for r in cusum)  # default and calibrated on table1
    assert "FAILED" in (tmp_path / "leaderboard.md").read_text()
    assert "FAILED" in (tmp_path / "leaderboard.html").read_text()
    assert "failed" in (tmp_path / "leaderboard.csv").read_text()


@pytest.mark.slow
def test_a_board_where_every_detector_fails_still_writes_a_report(tmp_path):
    done = cli("--runs", "10", "--calibration-runs", "10", "--family", "paper", "--scenario", "table1", "--out",
               str(tmp_path), "--detector", "nope.nope:Nope",
               "--detector", "cusum", "--detector-kwargs", "{}", "--detector-kwargs", '{"bogus": 1}')
    assert done.returncode == 1, done.stderr  # a plug-in author's CI goes red
    text = (tmp_path / "leaderboard.md").read_text()
    assert "No detector produced a result" in text and "cannot import module 'nope.nope'" in text
    assert "bogus" in text
    assert "no detector produced a calibrated result" in done.stdout


PLUGIN_SOURCE = '''
import numpy as np

SCALE = {scale}


class Plugin:
    threshold = 1.0
    alarm_on_low = False

    def reset(self, n_runs, x0=None):
        self.n = n_runs

    def update(self, u_prev, y_t):
        {body}
        stat = SCALE * np.abs(np.asarray(y_t, dtype=float).reshape(self.n) - 60.0)
        return stat, stat >= self.threshold
'''


@pytest.mark.slow
def test_editing_a_detector_recomputes_and_failures_are_not_cached(tmp_path):
    plugin = tmp_path / "plugin_det.py"
    out = tmp_path / "board"
    args = ["--runs", "20", "--calibration-runs", "20", "--chunk-runs", "10", "--family", "paper", "--scenario",
            "no-attack", "--out", str(out),
            "--detector", "plugin_det:Plugin"]

    def run(scale, body="pass"):
        plugin.write_text(PLUGIN_SOURCE.format(scale=scale, body=body))
        done = cli(*args, pythonpath=[tmp_path])
        assert done.returncode == (1 if "raise" in body else 0), done.stderr
        rows = strict_json(out / "leaderboard.json")["rows"]
        return next(r for r in rows if r["detector"] == "plugin_det:Plugin" and r["variant"] == "default")

    assert run(1e-3, body="raise RuntimeError('transient')")["status"] == "failed"
    assert not list((out / "cache").glob("*.json"))  # the failure was not cached
    small = run(1e-3)
    assert small["status"] == "ok" and small["pfa"] == 0.0
    entries = sorted(p.name for p in (out / "cache").glob("*.json"))
    assert run(1e-3) == small and sorted(p.name for p in (out / "cache").glob("*.json")) == entries
    large = run(1e3)  # same spec, same arguments, new source: new numbers, not the cached ones
    assert large["pfa"] == 1.0


@pytest.mark.slow
def test_ctrl_c_stops_quickly_and_the_rerun_resumes(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    args = [sys.executable, "-m", "experiments.leaderboard", "--no-progress", "--runs", "40", "--calibration-runs",
            "40", "--chunk-runs", "10", "--family", "paper", "--scenario", "table1", "--out", str(tmp_path),
            "--detector", "cusum", "--detector", f"{PLUGINS}:Sleeps"]
    process = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               # a shell's background job ignores SIGINT, and its children would inherit that
                               preexec_fn=functools.partial(signal.signal, signal.SIGINT, signal.SIG_DFL))
    cache = tmp_path / "cache"
    deadline = time.monotonic() + 120
    while not (cache.exists() and len(list(cache.glob("*.json"))) >= 2) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert process.poll() is None, process.communicate()
    started = time.monotonic()
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=30)
    assert time.monotonic() - started < 10.0  # the sleeper's update takes SLEEP_S = 60 s; 2.3 s seen on a busy machine
    assert process.returncode == 130
    assert err.strip().splitlines()[-1].startswith("interrupted:") and "Traceback" not in err
    kept = {p.name: p.stat().st_mtime_ns for p in cache.glob("*.json")}
    done = cli(*args[4:-2])  # the same board without the sleeper
    assert done.returncode == 0, done.stderr
    after = {p.name: p.stat().st_mtime_ns for p in cache.glob("*.json")}
    assert all(after[name] == mtime for name, mtime in kept.items())  # finished chunks were reused
    assert len(after) == 9  # cusum's 4 calibration and 4 table1 chunks, table1's bound; none of the sleeper's


@pytest.mark.slow
def test_two_boards_on_one_folder_do_not_corrupt_each_other(tmp_path):
    args = ["--runs", "30", "--calibration-runs", "30", "--chunk-runs", "10", "--family", "paper", "--scenario",
            "table1", "--out", str(tmp_path),
            "--detector", "cusum", "--workers", "1"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    command = [sys.executable, "-m", "experiments.leaderboard", "--no-progress", *args]
    first, second = (subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True) for _ in range(2))
    for process in (first, second):
        _, err = process.communicate(timeout=240)
        assert process.returncode == 0, err
    done = cli(*args)
    assert done.returncode == 0 and "not used" not in done.stderr  # every entry verifies
    strict_json(tmp_path / "leaderboard.json")


@pytest.mark.slow
def test_sentinels_win_on_the_paper_family_and_lose_on_the_ranking_one():
    from experiments.board.suite import default_suite

    suite = [s for s in default_suite(families=("paper", "population")) if s.name in ("calibration", "table1")]
    detectors = [("sentinel-input", "{}"), ("sentinel-repeat", "{}"), ("cusum", "{}"), ("glr", "{}")]
    rows, _ = leaderboard(detectors, suite, runs=200, chunk_runs=100, calibration_runs=600, fa_budget=0.01,
                          submit=process_pool(2), cache=None, progress=False)
    for family in ("paper", "population"):
        board = {r["detector"]: r["add_s"] for r in rows if r["family"] == family and r["variant"] == "calibrated"}
        assert all(r["status"] == "ok" for r in rows if r["family"] == family)
        honest = min(board["cusum"], board["glr"])
        sentinel = min(board["sentinel-input"], board["sentinel-repeat"])
        if family == "paper":
            assert sentinel < honest and sentinel <= 0.2  # the artefacts give the attack away at once
        else:
            assert sentinel > honest  # without the artefacts the cheats know nothing


def _plant_suite(plant: str, seed: int) -> list[Scenario]:
    return [Scenario("calibration", "no attack", NoAttack(), 300, seed, family="realistic", plant_name=plant),
            Scenario("step", "0.3 s step", StepDelay(3, (100, 200)), 300, seed + 1, family="realistic",
                     plant_name=plant),
            Scenario("ramp", "ramp", RampDelay(1, 6, 10, (100, 150)), 300, seed + 2, family="realistic",
                     plant_name=plant)]


@pytest.mark.slow
def test_a_board_on_several_plants_calibrates_each_and_ranks_across_them():
    from experiments.board.report import plant_ranking, ranking_lines

    suite = _plant_suite("car", 40) + _plant_suite("quadruple_tank", 50)
    rows, curves = leaderboard([("cusum", "{}"), ("glr", "{}"), ("neural", "{}")], suite, runs=30, chunk_runs=15,
                               fa_budget=0.05, submit=in_process(), cache=None, progress=False)
    assert all(tuple(r) == ROW_FIELDS for r in rows)
    calibrated = {(r["detector"], r["plant"], r["scenario"]): r for r in rows if r["variant"] == "calibrated"}
    assert all(calibrated[(d, p, s)]["status"] == "ok" for d in ("cusum", "glr") for p in ("car", "quadruple_tank")
               for s in ("step", "ramp"))
    assert calibrated[("neural", "car", "step")]["status"] == "ok"
    failed = [r for r in rows if r["detector"] == "neural" and r["plant"] == "quadruple_tank"]
    assert failed and all(r["status"] == "failed" and "features" in r["error"] for r in failed)
    bounds = {(r["plant"], r["scenario"]): r for r in rows if r["detector"] == "bound"}
    assert all(bounds[(p, s)]["status"] == "ok" and bounds[(p, s)]["add_s"] > 0 for p in ("car", "quadruple_tank")
               for s in ("step", "ramp"))
    assert {"realistic/step", "quadruple_tank/realistic/step"} <= set(curves)
    ranking = plant_ranking(rows)
    assert ranking["plants"] == ["car", "quadruple_tank"] and ranking["cells"] == 4
    assert [r["detector"] for r in ranking["excluded"]] == ["neural"] and ranking["excluded"][0]["missing"] == 2
    ranked = {r["detector"]: r for r in ranking["ranked"]}
    assert set(ranked) == {"cusum", "glr"}
    assert ranked["cusum"]["mean_rank"] + ranked["glr"]["mean_rank"] == pytest.approx(3.0)  # ranks 1 and 2 per cell
    assert all(1.0 <= r["low"] <= r["mean_rank"] <= r["high"] <= 2.0 for r in ranked.values())
    assert "## Across plants (realistic family)" in "\n".join(ranking_lines(ranking))
    from experiments.board.page import html_page

    html = html_page(rows, {"suite_version": "4", "runs": 30, "calibration_runs": 30, "fa_budget": 0.05,
                            "command": "c", "rankings": {"realistic": ranking}, "succeeded": 3}, {})
    assert "<h3>Ranking across plants and scenarios</h3>" in html and "misses 2 of 4" in html
    assert html.index("Ranking across") < html.index("<h3 id='realistic/step'>") < html.index(
        "<h3 id='quadruple_tank/realistic/step'>")  # the zoo's order
    from experiments.plants import board_page

    meta = {"command": "c", "runs": 30, "calibration_runs": 30, "fa_budget": 0.05, "suite_version": "3",
            "ranking": ranking}
    page = board_page({"meta": meta, "rows": rows}, Path("board.json"))
    assert page.index("## realistic") < page.index("## quadruple_tank/realistic")  # the zoo's order
    assert "| cusum | " in page and "| bound | -- | " in page and "best / bound" in page
    assert "neural: ValueError: model" in page  # where a detector fails, the page says why
    assert page.index("**Finding.**") < page.index("## realistic") < page.index('!!! info "Provenance"')


@pytest.mark.slow
def test_the_command_runs_on_a_plant_of_the_zoo(tmp_path):
    command = [sys.executable, "-m", "experiments.leaderboard", "--plant", "quadruple_tank", "--scenario", "ramp",
               "--family", "realistic", "--runs", "20", "--calibration-runs", "300", "--detector", "glr",
               "--detector", "cusum", "--out", str(tmp_path), "--no-progress", "--workers", "1"]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    board = strict_json(tmp_path / "leaderboard.json")
    assert board["meta"]["plants"] == ["quadruple_tank"]
    rows = [r for r in board["rows"] if r["variant"] == "calibrated"]
    assert {r["plant"] for r in board["rows"]} == {"quadruple_tank"} and rows
    assert all(r["status"] == "ok" and r["scenario"] == "ramp" for r in rows)
    assert "quadruple_tank/realistic" in done.stdout and (tmp_path / "add_bars_quadruple_tank-realistic.png").is_file()


@pytest.mark.parametrize("spec", ["learned-bank-population", "neural-population", "ppo-detector-population"])
def test_a_detector_that_stops_early_gives_the_board_the_numbers_of_its_full_runs(spec):
    """Each run ends at the first passage of the highest threshold after the onset: what ``reduce`` reads
    is the full run's, bit for bit, everything before the stop too, and the later steps were not computed."""
    from detectors.base import Stop
    from detectors.registry import load_detector
    from experiments.board.suite import default_suite
    from experiments.board.work import reduce

    s = next(s for s in default_suite(families=("population",)) if s.name == "ramp")
    u, y, onset, x0 = s.simulate(0, 24)
    u, y = u[:, :900], y[:, :900]
    onset = np.minimum(onset, 900)
    det = load_detector(spec, plant=s.plant())
    assert det.stops_early
    full = det.run(u, y, x0=x0).statistic
    thresholds = (det.threshold, *np.quantile(full[:, 600:], [0.2, 0.5]))
    stop = Stop(max(thresholds), onset)
    stopped = det.run(u, y, x0=x0, stop=stop).statistic
    assert reduce(stopped, onset, thresholds, False) == reduce(full, onset, thresholds, False)
    steps = stop.steps(stopped)
    assert steps.sum() < 0.95 * full.size  # not vacuous: runs did stop
    for run, n in enumerate(steps):
        np.testing.assert_array_equal(stopped[run, :n], full[run, :n])
        assert (stopped[run, n:] == full[run, n - 1]).all()


def test_a_bad_stop_is_refused_naming_the_field():
    from detectors.base import Stop
    from detectors.registry import load_detector

    det = load_detector("ppo-detector-population")
    u, y = np.zeros((2, 10)), np.full((2, 10), 60.0)
    for stop, field in [(Stop(np.nan, np.zeros(2, dtype=int)), "stop.level"),
                        (Stop(0.5, np.zeros(3, dtype=int)), "stop.after"),
                        (Stop(0.5, np.array([0.0, 1.0])), "stop.after"),
                        (Stop(0.5, np.array([0, 11])), "stop.after")]:
        with pytest.raises(ValueError, match=field):
            det.run(u, y, stop=stop)


def test_a_board_task_is_the_same_whether_its_detector_stops_early_or_not(monkeypatch):
    from detectors.sb3 import SB3PolicyDetector
    from experiments.board.suite import default_suite

    s = next(s for s in default_suite(families=("population",)) if s.name == "ramp")
    task = Task("ppo-detector-population", "{}", s, 0, 8, (0.5, 0.3, 0.9))
    stopped = run_task(task)
    monkeypatch.setattr(SB3PolicyDetector, "stops_early", False)
    full = run_task(task)
    assert stopped.pop("us_per_step") > 0 and full.pop("us_per_step") > 0
    assert stopped == full
    assert min(full["tau"][2]) < full["n_steps"]  # some runs pass the highest level: they end early


def test_a_plug_in_that_declares_stops_early_is_never_handed_the_onsets(monkeypatch):
    """The board's stop carries each run's attack onset; a plug-in claiming to stop early would alarm there."""
    from experiments.board import work
    from experiments.board.suite import default_suite
    from tests.misbehaving_detectors import PeeksAtTheOnset

    s = next(s for s in default_suite(families=("population",)) if s.name == "ramp")
    task = Task(f"{PLUGINS}:PeeksAtTheOnset", "{}", s, 0, 8, (0.5,))
    result = run_task(task)
    assert result["status"] == "ok"
    assert result["tau"][0] == [result["n_steps"]] * 8  # never alarmed: it got no onsets
    monkeypatch.setattr(work, "TRUSTED_TO_STOP", work.TRUSTED_TO_STOP | {PeeksAtTheOnset})  # were it trusted
    assert run_task(task)["tau"][0] == result["onset"]  # it would alarm at every onset


@pytest.mark.parametrize("low", [False, True])
def test_the_compiled_reduce_equals_its_numpy_reference(low):
    """Ties, plateaus and steps of the running maximum, onsets at 0, inside and past the horizon, unsorted,
    repeated and infinite levels, both alarm sides: the compiled pass gives the reference's lists exactly."""
    from experiments.board.work import reduce, reduce_reference

    rng = np.random.default_rng(3)
    statistic = np.round(rng.normal(size=(40, 300)).cumsum(axis=1), 1)  # rounded: many ties
    statistic[5] = 2.0  # a plateau: one record
    statistic[6, 100:] = statistic[6, 99]
    onset = rng.integers(0, 300, size=40)
    onset[:3] = (0, 300, 1000)
    levels = [3.0, -1.0, 3.0, np.inf, -np.inf, 0.5, float(statistic[7, 50])]
    got, want = reduce(statistic, onset, levels, low), reduce_reference(statistic, onset, levels, low)
    assert got == want
    assert any(len(r) > 5 for r in want["pre_records"]) and want["pre_records"][1] != []  # not vacuous
    assert reduce(statistic, onset, [], low) == reduce_reference(statistic, onset, [], low)
    assert reduce(statistic, onset, [np.nan], low)["tau"] == reduce_reference(statistic, onset, [np.nan], low)["tau"]
