"""Calibration to a common operating point: per scenario, the false-alarm probability of that scenario's own
pre-onset exposure is within the budget with 95 % confidence.

A detector's score (its statistic, negated when it alarms low) is recorded on no-attack calibration runs
as the records of its running maximum (:func:`experiments.board.work.reduce`). For a scenario, each
calibration run gets an onset drawn from the scenario's onset law (:meth:`Scenario.onsets` with the
calibration seed); the run would raise a false alarm at level ``c`` iff its largest score before that
onset is ``>= c``. The calibrated level lets at most ``k`` of ``n`` runs alarm, with ``k`` the largest
count whose one-sided Clopper-Pearson upper bound is at most the budget, so that the false-alarm
probability is within the budget with the stated confidence (not merely in sample). When even ``k = 0``
cannot certify the budget (``n`` too small for it), the level is set above every run and the calibration is
flagged infeasible.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.stats

from detectors import metrics

#: One-sided confidence that the calibrated false-alarm probability is within the budget.
CONFIDENCE = 0.95
#: Exceedance probabilities (per calibration episode) of the threshold sweep behind the ADD-vs-ARL curves.
SWEEP_EXCEEDANCE = (0.5, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002)


class Records(NamedTuple):
    """Many runs' records of the running maximum (:func:`experiments.board.work.reduce`), flattened: run
    ``r``'s are ``steps[bounds[r]:bounds[r + 1]]`` (increasing) with their scores ``values`` (increasing)."""

    bounds: np.ndarray
    steps: np.ndarray
    values: np.ndarray


def flatten(records) -> Records:
    """:class:`Records` of per-run lists of ``[step, score]`` records (a :class:`Records` passes through)."""
    if isinstance(records, Records):
        return records
    counts = np.fromiter((len(run) for run in records), dtype=np.int64, count=len(records))
    pairs = np.array([pair for run in records for pair in run], dtype=float).reshape(-1, 2)
    return Records(np.concatenate([[0], np.cumsum(counts)]), pairs[:, 0].astype(np.int64), pairs[:, 1])


def window_maxima(records, ends) -> np.ndarray:
    """Largest score per run over ``[0, end)``: the last record before ``end`` (-inf for an empty window).

    ``records``: per run a list of ``[step, score]`` records of the running maximum, or their :class:`Records`."""
    r = flatten(records)
    n = r.bounds.size - 1
    ends = np.broadcast_to(np.asarray(ends, dtype=np.int64), (n,))
    if r.steps.size == 0:
        return np.full(n, -np.inf)
    span = max(int(r.steps.max()) + 1, int(ends.max()))  # (run, step) as one increasing number
    keys = np.repeat(np.arange(n, dtype=np.int64), np.diff(r.bounds)) * span + r.steps
    last = np.searchsorted(keys, np.arange(n, dtype=np.int64) * span + ends) - 1  # the last with step < end
    return np.where(last >= r.bounds[:-1], r.values[np.maximum(last, 0)], -np.inf)


def first_passages(records, level: float, horizon: int) -> np.ndarray:
    """First step at which each run's score reaches ``level`` (``horizon`` if never), from its records (a
    list per run or :class:`Records`)."""
    r = flatten(records)
    hits = np.flatnonzero(r.values >= level)
    out = np.full(r.bounds.size - 1, horizon, dtype=np.int64)
    if hits.size:
        first = hits[np.minimum(np.searchsorted(hits, r.bounds[:-1]), hits.size - 1)]  # at or after the run's start
        found = (first >= r.bounds[:-1]) & (first < r.bounds[1:])
        out[found] = r.steps[first[found]]
    return out


def clopper_pearson_upper(k: int, n: int, confidence: float = CONFIDENCE) -> float:
    """One-sided Clopper-Pearson upper confidence bound of a binomial proportion with ``k`` of ``n``."""
    return 1.0 if k >= n else float(scipy.stats.beta.ppf(confidence, k + 1, n - k))


@dataclass(frozen=True)
class Calibration:
    """A calibrated alarm level.

    Attributes
    ----------
    level : alarm when the score is ``>= level``.
    allowed : ``k``, the calibration runs allowed to alarm.
    runs : ``n``, the calibration runs.
    upper : the Clopper-Pearson upper bound of the false-alarm probability at ``k`` of ``n``.
    feasible : False when even ``k = 0`` does not certify the budget (too few runs for it).
    """

    level: float
    allowed: int
    runs: int
    upper: float
    feasible: bool


def calibrate(maxima: np.ndarray, budget: float, confidence: float = CONFIDENCE) -> Calibration:
    """The most permissive level at which the false-alarm probability is certified within ``budget``."""
    n = maxima.size
    k = -1
    while k + 1 < n and clopper_pearson_upper(k + 1, n, confidence) <= budget:
        k += 1
    feasible = k >= 0
    k = max(k, 0)
    ordered = np.sort(maxima)[::-1]  # most alarming first
    level = float(np.nextafter(ordered[k], np.inf)) if k < n else -np.inf  # strictly above the (k+1)-th
    return Calibration(level, k, n, clopper_pearson_upper(k, n, confidence), feasible)


def sweep_levels(maxima: np.ndarray, calibrated: float) -> list[float]:
    """Alarm levels of the ADD-vs-ARL threshold sweep: quantiles of the per-episode maxima at the
    exceedance probabilities :data:`SWEEP_EXCEEDANCE`, and the calibrated level (sorted, distinct)."""
    finite = maxima[np.isfinite(maxima)]
    levels = {calibrated} if np.isfinite(calibrated) else set()
    if finite.size:
        levels |= {float(np.quantile(finite, 1 - p)) for p in SWEEP_EXCEEDANCE}
    return sorted(levels)


def arl_at(records: list, level: float, horizon: int, dt: float) -> tuple[float, float, float]:
    """ARL (mean time to the first false alarm, s) at ``level`` on no-attack runs, with its interval."""
    tau = first_passages(records, level, horizon)
    return metrics.arl_exposure(tau, np.full(tau.size, horizon), horizon, dt)
