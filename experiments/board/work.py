"""Units of leaderboard work, reduced to plain JSON-able data (cached, sent between processes).

- :func:`probe`: build a detector once, report its default threshold, alarm side and the digest of what
  decides its numbers (:func:`detector_identity`: declared versions, model files, a plug-in's module file);
- :func:`run_task`: a detector on a chunk of runs of a scenario, reduced to per-run numbers.

Neither raises for a detector's fault: a detector that cannot be imported or built, raises, or breaks the
protocol (:mod:`detectors.protocol`) yields ``status = "failed"`` with the error.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numba
import numpy as np

from delay_env import PLANTS
from delay_env.core import PHYSICS_VERSION
from delay_env.versions import file_digest, package_versions
from detectors.base import Stop, StopsEarly
from detectors.protocol import check_statistics
from detectors.registry import BUILTIN, MODEL_CLASSES, load_detector, model_file
from detectors.sb3 import CONFIG_NAME
from experiments.board.cache import digest
from experiments.board.suite import SCENARIOS_VERSION, Scenario

#: Version of a cached chunk's numbers and layout (:func:`reduce`); bump it when either changes.
BOARD_VERSION = 4


def class_identity(cls: type) -> dict:
    """What decides the numbers of a detector class at its defaults, declared: its name, ``version`` and the
    content of its ``shipped_models``."""
    return {"class": f"{cls.__module__}:{cls.__qualname__}", "version": getattr(cls, "version", None),
            "models": {Path(m).name: file_digest(m) for m in getattr(cls, "shipped_models", ())}}


@functools.cache
def detector_identity(spec: str) -> dict:
    """What decides a detector spec's numbers (with :func:`kwargs_files` for files among its arguments).

    - a built-in: :func:`class_identity` of its class;
    - a trained model ``neural:PATH``, ``neural-bank:PATH``, ``sb3:PATH``: its class's identity and the
      content of the file and the config beside it;
    - a plug-in ``package.module:Class``: the bytes of its module file (found without importing it), and the
      identities of every built-in, which a plug-in may build on.
    """
    if spec in BUILTIN:
        return class_identity(BUILTIN[spec])
    model = model_file(spec)
    if model is not None:
        cls = MODEL_CLASSES[spec.partition(":")[0]]
        return {**class_identity(cls), "model": file_digest(model, Path(model).with_name(CONFIG_NAME))}
    module = spec.partition(":")[0]
    try:
        origin = getattr(importlib.util.find_spec(module), "origin", None)
    except (ImportError, ValueError):
        origin = None
    module_file = file_digest(origin) if origin is not None and Path(origin).is_file() else f"no-file:{module}"
    return {"plugin": spec, "module_file": module_file,
            "library": {name: class_identity(cls) for name, cls in BUILTIN.items()}}


def kwargs_files(kwargs_json: str) -> dict[str, str]:
    """The content digest of every constructor argument that names an existing file (e.g. ``model=``)."""
    values = json.loads(kwargs_json).values()
    return {v: file_digest(v) for v in values if isinstance(v, str) and Path(v).is_file()}


def numbers_identity() -> dict:
    """The declared versions and packages every board number depends on, besides the detector's own."""
    return {"board": BOARD_VERSION, "suite": SCENARIOS_VERSION, "physics": PHYSICS_VERSION,
            "packages": package_versions()}


@dataclass(frozen=True)
class Task:
    """A detector (registry spec + JSON kwargs, ``source`` the digest of its :func:`detector_identity`) on runs
    ``first_run ... + n_runs`` of ``scenario``, thresholded at each of ``thresholds`` (the first is the
    detector's own)."""

    detector: str
    detector_kwargs: str
    scenario: Scenario
    first_run: int
    n_runs: int
    thresholds: tuple[float, ...]
    source: str = ""

    def key(self) -> dict:
        """Everything that changes the numbers of this task (the cache key): declared versions, never source
        bytes."""
        return {**numbers_identity(), "detector": self.detector, "source": self.source,
                "kwargs": self.detector_kwargs, "kwargs_files": kwargs_files(self.detector_kwargs),
                "scenario": self.scenario.definition(), "first_run": self.first_run, "n_runs": self.n_runs,
                "thresholds": [float(t) for t in self.thresholds]}

    @property
    def affinity(self) -> tuple:
        """The chunk of runs it simulates: the detectors of one chunk share one simulation on a worker."""
        return self.scenario, self.first_run, self.n_runs

    @property
    def label(self) -> str:
        return f"{self.detector} on {self.scenario.name}, runs {self.first_run}..{self.first_run + self.n_runs - 1}"


def probe(detector: tuple[str, str], plant: str = "car") -> dict:
    """Build the detector ``(spec, JSON kwargs)`` once for ``plant`` (a key of :data:`delay_env.PLANTS`):
    ``threshold``, ``alarm_on_low`` and ``source`` (the digest of its :func:`detector_identity`), or the
    failure."""
    spec, kwargs_json = detector
    try:
        det = load_detector(spec, plant=PLANTS[plant]().plant, **json.loads(kwargs_json))
        threshold = float(det.threshold)
        if not np.isfinite(threshold):
            raise ValueError(f"threshold must be finite, got {threshold}")
        return {"status": "ok", "error": None, "threshold": threshold,
                "alarm_on_low": bool(getattr(det, "alarm_on_low", True)), "source": digest(detector_identity(spec))}
    except Exception as err:  # noqa: BLE001 - a broken detector is reported, the others go on
        return failure(err)


def probe_on(item: tuple[tuple[str, str], str]) -> dict:
    """:func:`probe` of ``(detector, plant)`` as one argument (the task runners pass one item)."""
    detector, plant = item
    return probe(detector, plant)


def failure(err: BaseException | str) -> dict:
    """A failed result with its error text."""
    text = err if isinstance(err, str) else f"{type(err).__name__}: {err}"
    return {"status": "failed", "error": text}


#: This process's last simulated chunk, ``{(scenario definition, first run, runs): (u, y, onset, x0)}``.
_LAST_CHUNK: dict = {}


def simulated_chunk(scenario: Scenario, first_run: int, n_runs: int) -> tuple[np.ndarray, ...]:
    """``scenario.simulate(first_run, n_runs)``, kept for the next task of the same chunk (the simulation is
    deterministic); every caller gets its own copies, so a detector that writes into its input changes
    nothing for the next one."""
    key = (scenario.definition(), first_run, n_runs)
    if key not in _LAST_CHUNK:
        _LAST_CHUNK.clear()
        _LAST_CHUNK[key] = scenario.simulate(first_run, n_runs)
    return tuple(np.array(a, copy=True) for a in _LAST_CHUNK[key])


#: The library's own detector classes, the only ones handed a :class:`~detectors.base.Stop` (its ``after`` is
#: the attack's onset, which a plug-in must never see; these use it only to stop, tested).
TRUSTED_TO_STOP = frozenset({*BUILTIN.values(), *MODEL_CLASSES.values()})


def run_task(task: Task) -> dict:
    """Simulate the chunk (or reuse this process's simulation of it), run the detector, reduce. Never raises
    for a detector's fault."""
    u, y, onset, x0 = simulated_chunk(task.scenario, task.first_run, task.n_runs)
    try:
        det = load_detector(task.detector, plant=task.scenario.plant(), **json.loads(task.detector_kwargs))
        low = bool(getattr(det, "alarm_on_low", True))
        # a built-in detector that stops early ends each run where reduce() stops reading it: at the first
        # passage, after the onset, of the highest threshold (never a plug-in: the stop carries the onsets)
        stops = type(det) in TRUSTED_TO_STOP and det.stops_early and task.thresholds and not low
        stop = Stop(max(task.thresholds), onset) if stops else None
        start = time.perf_counter()
        result = det.run(u, y, x0=x0) if stop is None else cast(StopsEarly, det).run(u, y, x0=x0, stop=stop)
        seconds = time.perf_counter() - start
        statistic = check_statistics(result.statistic, y.shape[:2], detector=det)
    except Exception as err:  # noqa: BLE001 - any detector failure is reported, not raised
        return failure(err)
    computed = statistic.size if stop is None else int(stop.steps(statistic).sum())
    return {"status": "ok", "error": None, "onset": onset.tolist(), "n_steps": int(y.shape[1]),
            "alarm_on_low": low, "us_per_step": 1e6 * seconds / max(computed, 1),
            **reduce(statistic, onset, task.thresholds, low)}


def reduce(statistic: np.ndarray, onset: np.ndarray, thresholds, low: bool) -> dict:
    """Reduce a chunk's statistics to per-run numbers.

    - ``pre_records``: the records of the running maximum of the alarm score before the onset, per run a
      list of ``[step, score]`` (each a new maximum): the largest score over any pre-onset window
      ``[0, s)`` is the last record before ``s`` (what calibration needs, for any onset law);
    - per threshold: ``tau``, the first alarm step (``n_steps`` if none), and ``pre_alarms``, the number of
      alarm steps before the onset.

    The score is the statistic, negated when the detector alarms low (larger = more alarming). One compiled
    pass per run (:func:`_reduce_kernel`); :func:`reduce_reference` is the readable numpy twin (tested equal).
    """
    score = -statistic if low else statistic
    levels = np.array([-t if low else t for t in thresholds], dtype=float)
    onset = np.asarray(onset, dtype=np.int64)
    tau, pre_alarms, bounds, steps, values = _reduce_kernel(np.ascontiguousarray(score, dtype=float), onset, levels)
    tau[np.isnan(levels)] = 0  # as numpy counts it: no step's running maximum is "< NaN"
    steps_list, values_list = steps.tolist(), values.tolist()
    records = [[[t, v] for t, v in zip(steps_list[a:b], values_list[a:b], strict=True)]
               for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True)]
    n_steps = score.shape[1]
    return {"pre_records": records, "pre_steps": np.clip(onset, 0, n_steps).tolist(), "tau": tau.tolist(),
            "pre_alarms": pre_alarms.tolist()}


@numba.njit(cache=True)
def _reduce_kernel(score, onset, levels):  # pragma: no cover - compiled
    """Per run: the first step whose running maximum reaches each level (``n_steps`` if none), the steps
    before the onset whose score reaches it, and the records of the running maximum before the onset
    (``bounds`` (n + 1,) into ``steps``, ``values``). Levels are visited in increasing order: O(T log K)."""
    n, n_steps = score.shape
    k = levels.shape[0]
    order = np.argsort(levels, kind="mergesort")
    ordered = levels[order]
    tau = np.empty((k, n), dtype=np.int64)
    pre_alarms = np.zeros((k, n), dtype=np.int64)
    bounds = np.zeros(n + 1, dtype=np.int64)
    steps = np.empty(n * n_steps, dtype=np.int64)
    values = np.empty(n * n_steps)
    above = np.zeros(k + 1, dtype=np.int64)  # pre-onset steps whose score reaches exactly the j lowest levels
    m = 0
    for i in range(n):
        end = min(max(onset[i], 0), n_steps)
        passed = 0  # levels the running maximum has reached
        running = -np.inf
        above[:] = 0
        for t in range(n_steps):
            v = score[i, t]
            if t == 0 or v > running:
                running = v
                if t < end:
                    steps[m], values[m] = t, v
                    m += 1
                while passed < k and running >= ordered[passed]:
                    tau[order[passed], i] = t
                    passed += 1
            if t < end and k and v >= ordered[0]:  # most steps reach no level
                lo, hi = 1, k  # the levels reached: ordered[:lo] <= v, found by bisection
                while lo < hi:
                    mid = (lo + hi) // 2
                    if ordered[mid] <= v:
                        lo = mid + 1
                    else:
                        hi = mid
                above[lo] += 1
        for j in range(passed, k):
            tau[order[j], i] = n_steps
        count = 0
        for j in range(k - 1, -1, -1):  # steps reaching level j: those reaching it or any higher one
            count += above[j + 1]
            pre_alarms[order[j], i] = count
        bounds[i + 1] = m
    return tau, pre_alarms, bounds, steps[:m], values[:m]


def reduce_reference(statistic: np.ndarray, onset: np.ndarray, thresholds, low: bool) -> dict:
    """:func:`reduce` in numpy, the readable reference of its compiled pass."""
    score = -statistic if low else statistic
    n_runs, n_steps = statistic.shape
    before = np.arange(n_steps)[None, :] < onset[:, None]
    running = np.maximum.accumulate(score, axis=1)
    rises = np.ones_like(before)
    rises[:, 1:] = running[:, 1:] > running[:, :-1]
    rows, steps = np.nonzero(rises & before)
    bounds = np.searchsorted(rows, np.arange(n_runs + 1))
    records = [[[int(t), float(v)] for t, v in zip(steps[a:b], running[r, steps[a:b]], strict=True)]
               for r, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True))]
    out = {"pre_records": records, "pre_steps": before.sum(axis=1).tolist(), "tau": [], "pre_alarms": []}
    for threshold in thresholds:
        level = -threshold if low else threshold
        out["tau"].append((running < level).sum(axis=1).tolist())  # the running maximum is monotone
        out["pre_alarms"].append(((score >= level) & before).sum(axis=1).tolist())
    return out
