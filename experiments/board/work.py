"""One unit of leaderboard work: a detector on a chunk of runs of a scenario, reduced to per-run numbers.

:func:`run_task` returns plain JSON-able data (cached, sent between processes); a detector that raises or
returns a non-finite statistic yields ``status = "failed"`` with the error, never an exception.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np

from delay_env import cruise_control
from detectors.registry import build_detector
from experiments.board.suite import SUITE_VERSION, Scenario


@dataclass(frozen=True)
class Task:
    """A detector (registry spec + JSON kwargs) on runs ``first_run ... + n_runs`` of ``scenario``,
    thresholded at each of ``thresholds`` (the first is the detector's own)."""

    detector: str
    detector_kwargs: str
    scenario: Scenario
    first_run: int
    n_runs: int
    thresholds: tuple[float, ...]

    def key(self) -> dict:
        return {"suite": SUITE_VERSION, "detector": self.detector, "kwargs": self.detector_kwargs,
                "scenario": self.scenario.name, "learned": self.scenario.learned_model, "first_run": self.first_run,
                "n_runs": self.n_runs, "thresholds": [float(t) for t in self.thresholds]}


def detector_of(task: Task):
    return build_detector(task.detector, cruise_control(), json.loads(task.detector_kwargs))


def run_task(task: Task) -> dict:
    """Simulate the chunk, run the detector, reduce. Never raises for a detector's fault."""
    u, y, onset, x0 = task.scenario.simulate(task.first_run, task.n_runs)
    result = {"status": "ok", "error": "", "onset": onset.tolist(), "n_steps": int(y.shape[1])}
    try:
        det = detector_of(task)
        start = time.perf_counter()
        statistic = np.asarray(det.run(u, y, x0=x0).statistic, dtype=float)
        seconds = time.perf_counter() - start
        if statistic.shape != y.shape:
            raise ValueError(f"statistic has shape {statistic.shape}, expected {y.shape}")
        bad = ~np.isfinite(statistic)
        if bad.any():
            r, t = (int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"non-finite statistic {statistic[r, t]} at run {task.first_run + r}, time {t}")
        low = bool(getattr(det, "alarm_on_low", True))
    except Exception as err:  # noqa: BLE001 - any detector failure is reported, not raised
        result.update(status="failed", error=f"{type(err).__name__}: {err}")
        return result
    result.update(reduce(statistic, onset, task.thresholds, low), alarm_on_low=low,
                  us_per_step=1e6 * seconds / statistic.size)
    return result


def reduce(statistic: np.ndarray, onset: np.ndarray, thresholds, low: bool) -> dict:
    """Per run: extremes before/after the onset, and per threshold the first alarm and pre-onset alarms."""
    score = -statistic if low else statistic  # larger = more alarming
    n_runs, n_steps = statistic.shape
    before = np.arange(n_steps)[None, :] < onset[:, None]
    pre = np.where(before, score, -np.inf).max(axis=1)
    post = np.where(~before, score, -np.inf).max(axis=1)
    out = {"pre_extreme": pre.tolist(), "post_extreme": post.tolist(), "pre_steps": before.sum(axis=1).tolist(),
           "tau": [], "pre_alarms": []}
    for threshold in thresholds:
        alarm = score >= (-threshold if low else threshold)
        out["tau"].append(np.where(alarm.any(axis=1), alarm.argmax(axis=1), n_steps).tolist())
        out["pre_alarms"].append((alarm & before).sum(axis=1).tolist())
    return out
