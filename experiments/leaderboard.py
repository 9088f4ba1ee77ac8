"""Detector benchmark leaderboard: every detector on every scenario of the suite, at its defaults and
calibrated to a common false-alarm budget.

    python -m experiments.leaderboard [--runs 200] [--detector SPEC ...] [--workers 2]
                                      [--scheduler tcp://HOST:PORT] [--learned MODEL.zip] [--out results/leaderboard]

Columns: ADD (Def. 2, s) with its standard error, per-episode PFA with a Wilson 95 % interval, per-step
false-alarm rate, detection rate within the horizon, ROC AUC (per-episode PFA on the no-attack scenario
against detection rate), microseconds per run-step; a null (never alarms) and an oracle (alarms at the
onset) row for scale. The work is split into chunks of runs (``--chunk-runs``), run on a local process pool
or, with ``--scheduler``, on a Dask distributed cluster; finished chunks are cached under ``<out>/cache``
(atomic writes), so a rerun or a resumed run only computes what is missing. Writes ``leaderboard.md``,
``.csv``, ``.json``, ``roc.png`` and ``add_bars.png``.

Put your detector on the board: any class with ``reset(n_runs, x0=None)``, ``update(u_prev, y_t)`` and a
``threshold`` (see ``detectors/base.py``), e.g. ``--detector mypackage.mymodule:MyDetector
--detector-kwargs '{"threshold": 0.5}'``. A ``plant`` argument, if the constructor has one, gets the car.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from detectors.registry import BUILTIN
from experiments.board.cache import ResultCache
from experiments.board.report import calibrate, merge, metrics, reference_rows, roc_curve, write_reports
from experiments.board.suite import SUITE_VERSION, Scenario, default_suite
from experiments.board.work import Task, detector_of, run_task

DEFAULT_DETECTORS = tuple(BUILTIN)


def chunks(detector: str, kwargs: str, scenario: Scenario, n_runs: int, chunk_runs: int, thresholds) -> list[Task]:
    return [Task(detector, kwargs, scenario, first, min(chunk_runs, n_runs - first), tuple(thresholds))
            for first in range(0, n_runs, chunk_runs)]


def execute(tasks: list[Task], cache: ResultCache | None, submit: Callable[[Iterable[Task]], Iterable],
            progress: bool, description: str) -> dict[Task, dict]:
    """Results of ``tasks``: from the cache, or computed by ``submit`` (and cached as each one finishes)."""
    results = {}
    todo = []
    for task in tasks:
        hit = cache.get(task) if cache is not None else None
        if hit is None:
            todo.append(task)
        else:
            results[task] = hit
    bar = tqdm(total=len(tasks), initial=len(results), desc=description, unit="chunk", disable=not progress)
    for task, result in submit(todo):
        if cache is not None:
            cache.put(task, result)
        results[task] = result
        bar.update()
    bar.close()
    return results


def process_pool(workers: int):
    """``submit`` running tasks on a local process pool (in-process when ``workers == 1``)."""
    def submit(tasks):
        tasks = list(tasks)
        if workers == 1 or len(tasks) <= 1:
            for task in tasks:
                yield task, run_task(task)
            return
        # forkserver: forking a process whose numba kernels started OpenMP threads is unsafe
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("forkserver")) as pool:
            futures = {pool.submit(run_task, task): task for task in tasks}
            for future in as_completed(futures):
                yield futures[future], future.result()
    return submit


def dask_cluster(client):
    """``submit`` running tasks on a Dask distributed client."""
    from distributed import as_completed as dask_completed

    def submit(tasks):
        tasks = list(tasks)
        futures = {client.submit(run_task, task, pure=False): task for task in tasks}
        for future in dask_completed(list(futures)):
            yield futures[future], future.result()
    return submit


def leaderboard(detectors: list[tuple[str, str]], suite: list[Scenario], *, runs: int, chunk_runs: int,
                fa_budget: float, submit, cache: ResultCache | None, progress: bool = True) -> tuple[list[dict], dict]:
    """Compute the board rows (and the ROC curves) for ``detectors`` = [(spec, json kwargs)]."""
    calibration = next(s for s in suite if s.name == "calibration")
    clean_name = "no-attack"
    defaults, failed_build = {}, {}
    for spec, kwargs in detectors:
        probe = Task(spec, kwargs, calibration, 0, 1, ())
        try:
            det = detector_of(probe)
            defaults[(spec, kwargs)] = float(det.threshold)
        except Exception as err:  # noqa: BLE001 - a broken detector is reported, the others go on
            failed_build[(spec, kwargs)] = f"{type(err).__name__}: {err}"
    # phase 1: calibration runs at the default threshold
    phase1 = {d: chunks(*d, calibration, runs, chunk_runs, (t,)) for d, t in defaults.items()}
    done = execute([t for ts in phase1.values() for t in ts], cache, submit, progress, "calibration")
    calibrated = {d: calibrate(merge([done[t] for t in ts]), fa_budget) for d, ts in phase1.items()}
    # phase 2: every scenario at the default and the calibrated threshold
    scenarios = [s for s in suite if s.name != "calibration"]
    phase2 = {}
    for d, t in defaults.items():
        thresholds = (t,) if calibrated[d] is None else (t, calibrated[d])
        for scenario in scenarios:
            phase2[(d, scenario.name)] = chunks(*d, scenario, runs, chunk_runs, thresholds)
    done = execute([t for ts in phase2.values() for t in ts], cache, submit, progress, "scenarios")
    merged = {k: merge([done[t] for t in ts]) for k, ts in phase2.items()}
    rows, roc = [], {s.name: {} for s in scenarios if s.attacked}
    for (spec, kwargs), error in failed_build.items():
        for scenario in scenarios:
            rows.append({"detector": _label(spec, kwargs), "variant": "default", "scenario": scenario.name,
                         "status": "failed", "error": error})
    for d in defaults:
        clean = merged[(d, clean_name)]
        for scenario in scenarios:
            m = merged[(d, scenario.name)]
            if m["status"] != "ok":
                rows.append({"detector": _label(*d), "variant": "default", "scenario": scenario.name,
                             "status": "failed", "error": m["error"]})
                continue
            ok_clean = clean if clean["status"] == "ok" else None
            variants = [("default", defaults[d])]
            if calibrated[d] is not None:
                variants.append((f"calibrated (PFA {fa_budget:.0%})", calibrated[d]))
            for index, (variant, threshold) in enumerate(variants):
                rows.append({"detector": _label(*d), "variant": variant, "scenario": scenario.name, "status": "ok",
                             "threshold": threshold, **metrics(m, index, ok_clean)})
            if scenario.attacked and ok_clean is not None:
                pfa, detected = roc_curve(m, ok_clean)
                roc[scenario.name][_label(*d)] = (pfa.tolist(), detected.tolist())
    onsets = {}
    for scenario in scenarios:  # the onsets are the scenario's, whichever detector ran on it
        ok = [merged[(d, scenario.name)] for d in defaults if merged[(d, scenario.name)]["status"] == "ok"]
        if ok:
            onsets[scenario.name] = (ok[0]["onset"], ok[0]["n_steps"])
    rows += reference_rows(onsets)
    return rows, roc


def _label(spec: str, kwargs: str) -> str:
    return spec if kwargs in ("{}", "") else f"{spec} {kwargs}"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200, help="runs per scenario (default 200)")
    parser.add_argument("--chunk-runs", type=int, default=100, help="runs per work chunk")
    parser.add_argument("--detector", action="append", default=None,
                        help="detector spec (repeatable; default: all built-ins)")
    parser.add_argument("--detector-kwargs", action="append", default=None,
                        help="JSON kwargs of the --detector at the same position")
    parser.add_argument("--fa-budget", type=float, default=0.01, help="per-episode PFA of the calibrated variant")
    parser.add_argument("--workers", type=int, default=2, help="local worker processes")
    parser.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://127.0.0.1:8786")
    parser.add_argument("--learned", default=None, help="path of a trained agents model: adds a 'learned' scenario")
    parser.add_argument("--out", type=Path, default=Path("results/leaderboard"))
    parser.add_argument("--no-cache", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    for name in ("runs", "chunk_runs", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not 0 < args.fa_budget < 1:
        raise ValueError(f"--fa-budget must lie in (0, 1), got {args.fa_budget}")
    specs = args.detector or list(DEFAULT_DETECTORS)
    kwargs = args.detector_kwargs or []
    if len(kwargs) > len(specs):
        raise ValueError("more --detector-kwargs than --detector")
    kwargs = [json.dumps(json.loads(k), sort_keys=True) for k in kwargs] + ["{}"] * (len(specs) - len(kwargs))
    cache = None if args.no_cache else ResultCache(args.out / "cache" / f"suite-v{SUITE_VERSION}")
    client = None
    if args.scheduler:
        from distributed import Client

        client = Client(args.scheduler)
        submit = dask_cluster(client)
    else:
        submit = process_pool(args.workers)
    start = time.perf_counter()
    suite = default_suite(args.learned)
    rows, roc = leaderboard(list(zip(specs, kwargs, strict=True)), suite, runs=args.runs,
                            chunk_runs=args.chunk_runs, fa_budget=args.fa_budget, submit=submit, cache=cache,
                            progress=not args.no_progress)
    if client is not None:
        client.close()
    command = "python -m experiments.leaderboard " + " ".join(argv if argv is not None else sys.argv[1:])
    meta = {"suite_version": SUITE_VERSION, "runs": args.runs, "fa_budget": args.fa_budget, "command": command,
            "descriptions": {s.name: s.description for s in suite}, "roc": roc,
            "seconds": time.perf_counter() - start}
    outputs = write_reports(rows, args.out, meta)
    _print_summary(rows)
    print(f"{meta['seconds']:.0f} s; wrote " + ", ".join(str(p) for p in outputs))
    print(f"command: {command}")


def _print_summary(rows: list[dict]) -> None:
    """The calibrated detectors' mean true-detection delay per scenario (the headline of the board)."""
    board = [r for r in rows if r["variant"].startswith("calibrated") and r["status"] == "ok"]
    scenarios = list(dict.fromkeys(r["scenario"] for r in board))
    detectors = list(dict.fromkeys(r["detector"] for r in board))
    print("detection delay of true detections [s] / detection rate, calibrated detectors:")
    print(f"{'detector':<12}" + "".join(f"{s[:13]:>15}" for s in scenarios))
    for d in detectors:
        cells = []
        for s in scenarios:
            r = next(r for r in board if r["detector"] == d and r["scenario"] == s)
            add = r["ADD_true_detections_s"]
            cells.append(f"{'--' if np.isnan(add) else f'{add:.1f}'}/{r['detection_rate']:.2f}"
                         if not np.isnan(r["detection_rate"]) else f"PFA {r['PFA']:.3f}")
        print(f"{d[:12]:<12}" + "".join(f"{c:>15}" for c in cells))
    failed = [r for r in rows if r["status"] != "ok"]
    for r in failed:
        print(f"FAILED {r['detector']} on {r['scenario']}: {r['error']}")


if __name__ == "__main__":
    main()
