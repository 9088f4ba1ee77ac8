"""The detector protocol shared by every detector (and by the envs, experiments and leaderboard).

A detector consumes ``(u_{t-1}, y_t)`` one step at a time for ``n_runs`` runs at once and returns a
statistic and an alarm per run. ``alarm_on_low`` says on which side of ``threshold`` the alarm fires
(the IMM's nominal probability alarms when low, a chi-square statistic when high), so ROC sweeps work
uniformly. Subclasses implement ``reset`` and ``update``; ``run`` is supplied (and may be overridden by a
faster batch path that gives the same numbers).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Protocol

import numba
import numpy as np

from delay_env.validation import check_finite, finite_float, integer
from detectors.protocol import check_update, detector_name


@dataclass(frozen=True, eq=False)
class DetectionResult:
    """Output of :meth:`Detector.run`.

    Attributes
    ----------
    statistic : (n_runs, T) float test statistic.
    alarm : (n_runs, T) bool, the statistic on the alarm side of the threshold.
    """

    statistic: np.ndarray
    alarm: np.ndarray


@dataclass(frozen=True, eq=False)
class Stop:
    """Where a reader of :meth:`Detector.run` stops reading: each run at its first step ``t >= after[run]``
    whose statistic reaches ``level`` (``>= level``; the detectors that stop early alarm high). A detector
    with ``stops_early`` ends the run there; its statistic after that step holds the step's value, so
    every first passage of a level up to ``level`` after ``after`` and everything before ``after`` are the
    full run's, bit for bit.

    Attributes
    ----------
    level : the highest level read (finite).
    after : (n_runs,) the first step of each run at which it may stop (the attack's onset on the board).
    """

    level: float
    after: np.ndarray

    def steps(self, statistic: np.ndarray) -> np.ndarray:
        """Steps of each run up to and including its stop (``T`` for a run that never stops)."""
        n_runs, n_steps = statistic.shape
        hit = (np.arange(n_steps)[None, :] >= np.asarray(self.after)[:, None]) & (statistic >= self.level)
        return np.where(hit.any(axis=1), hit.argmax(axis=1) + 1, n_steps)


class StopsEarly(Protocol):
    """A detector with ``stops_early``: its ``run`` takes a :class:`Stop`."""

    def run(self, u, y, x0=None, stop: Stop | None = None) -> DetectionResult: ...


@numba.njit(cache=True)
def stops_at(row, t, after, level):  # pragma: no cover - compiled
    """In a compiled kernel: whether a run whose statistic is ``row`` ends at step ``t`` (:class:`Stop`: ``t
    >= after`` and ``row[t] >= level``); if so, its later values become ``row[t]``."""
    if t >= after and row[t] >= level:
        row[t + 1:] = row[t]
        return True
    return False


def stop_arguments(stop: Stop | None, n_runs: int, n_steps: int) -> tuple[float, np.ndarray]:
    """``(level, after)`` of ``stop`` checked for ``n_runs`` runs of ``n_steps``, as the compiled kernels take
    them; no stop is an infinite level (never reached by a finite statistic)."""
    if stop is None:
        return np.inf, np.zeros(n_runs, dtype=np.int64)
    level = finite_float("stop.level", stop.level)
    after = np.asarray(stop.after)
    if after.shape != (n_runs,) or not np.issubdtype(after.dtype, np.integer):
        raise ValueError(f"stop.after must be {n_runs} integers (one per run), got {after.dtype} {after.shape}")
    if n_runs and (after.min() < 0 or after.max() > n_steps):
        raise ValueError(f"stop.after must lie in [0, {n_steps}], got {after.min()} ... {after.max()}")
    return level, after.astype(np.int64)


class Detector(ABC):
    """Base class: subclasses set ``threshold`` and ``alarm_on_low`` and implement ``reset``/``update``."""

    #: True if the alarm fires when ``statistic <= threshold``; False for ``statistic >= threshold``.
    alarm_on_low: bool = True
    threshold: float
    #: The statistic before any measurement (e.g. the prior), shown by environments at reset.
    initial_statistic: float = 0.0
    #: Version of the numbers this class computes: every built-in declares its own and bumps it when a
    #: number changes (``tests/test_golden_digests.py`` fails, naming it, when one changes without a bump).
    #: Cached and committed results are keyed by it, not by the source (:mod:`delay_env.versions`).
    version: ClassVar[int] = 0
    #: Files or folders of ``detectors/models`` the defaults read (keyed by their content).
    shipped_models: ClassVar[tuple[Path, ...]] = ()
    #: True if ``run(u, y, x0, stop=Stop(...))`` ends each run where its reader stops (:class:`Stop`,
    #: :class:`StopsEarly`).
    stops_early: bool = False

    @abstractmethod
    def reset(self, n_runs: int, x0=None) -> None:
        """Start ``n_runs`` fresh runs; ``x0`` is the estimate of ``x_0`` (default: from ``y_0``)."""

    @abstractmethod
    def update(self, u_prev, y_t) -> tuple[np.ndarray, np.ndarray]:
        """Consume ``u_{t-1}`` (None at t = 0) and ``y_t``; return fresh ``(statistic, alarm)`` arrays (n_runs,)."""

    def reset_runs(self, runs, x0=None) -> None:
        """Restart only the runs selected by ``runs`` (bool mask or indices); needed by vector environments,
        whose sub-environments reset independently. Optional for user detectors."""
        raise NotImplementedError(f"{detector_name(self)} does not implement reset_runs(), which vector "
                                  "environments need to restart single runs")

    def alarm_from(self, statistic: np.ndarray) -> np.ndarray:
        """The alarm for a statistic under this detector's threshold and side."""
        return statistic <= self.threshold if self.alarm_on_low else statistic >= self.threshold

    def step_many(self, u_prev, y) -> np.ndarray:
        """Continue the current runs over ``n`` steps and return the statistics (n_runs, n).

        ``u_prev[:, k]`` is the input applied before ``y[:, k]`` (ignored at t = 0); shapes (n_runs, n) or
        (n_runs, n, dim). The same numbers as ``n`` calls of ``update``.
        """
        u_prev, y = as_batch(u_prev, y)
        n_runs = y.shape[0]
        statistic = np.empty(y.shape[:2])
        for k in range(y.shape[1]):
            output = self.update(u_prev[:, k], y[:, k])
            statistic[:, k] = check_update(output, n_runs, detector=self, step=k)[0]
        return statistic

    def run(self, u, y, x0=None) -> DetectionResult:
        """Run over whole horizons: ``u``, ``y`` shaped (n_runs, T) or (n_runs, T, dim); T = 0 gives an
        empty result shaped (n_runs, 0)."""
        u, y = as_batch(u, y)
        self.reset(y.shape[0], x0)
        statistic = self.step_many(shift_inputs(u), y)
        return DetectionResult(statistic, self.alarm_from(statistic))


def shift_inputs(u: np.ndarray, u_before: np.ndarray | None = None) -> np.ndarray:
    """``u_prev[:, k] = u[:, k - 1]``, with ``u_before`` (zeros if None: unused at t = 0) in column 0."""
    u_prev = np.empty_like(u)
    u_prev[:, 1:] = u[:, :-1]
    if u.shape[1]:  # T = 0: nothing to shift
        u_prev[:, 0] = 0.0 if u_before is None else u_before
    return u_prev


def as_batch(u, y, *, n_u: int | None = None, n_y: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Validate batch inputs and return them as C-contiguous float arrays (n_runs, T, n_u) and (n_runs, T, n_y)
    (one layout, so each compiled kernel is compiled for one signature)."""
    u = _as_series("u", u, n_u)
    y = _as_series("y", y, n_y)
    if u.shape[:2] != y.shape[:2]:
        raise ValueError(f"u and y must share (n_runs, T), got u {u.shape[:2]} and y {y.shape[:2]}")
    check_finite("u", u)
    check_finite("y", y)
    return u, y


def _as_series(name: str, value, dim: int | None) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3:
        raise ValueError(f"{name} must be shaped (n_runs, T) or (n_runs, T, dim), got {array.shape}")
    if dim is not None and array.shape[2] != dim:
        raise ValueError(f"{name} has dimension {array.shape[2]}, the plant expects {dim}")
    return np.ascontiguousarray(array)


def as_step(name: str, value, n_runs: int, dim: int) -> np.ndarray:
    """Validate one step's input, (n_runs,) or (n_runs, dim) (or a scalar for one run), as (n_runs, dim)."""
    array = np.asarray(value, dtype=float)
    if array.size != n_runs * dim or (array.ndim >= 1 and array.shape[0] != n_runs and array.size > 1):
        raise ValueError(f"{name} must be shaped ({n_runs},) or ({n_runs}, {dim}), got {array.shape}")
    array = array.reshape(n_runs, dim)
    bad = ~np.isfinite(array)
    if bad.any():
        run = int(np.argwhere(bad)[0][0])
        raise ValueError(f"{name} contains {array[run].tolist()} at run {run}")
    return array


def check_threshold(value, *, unit_interval: bool) -> float:
    """A finite threshold, in (0, 1) for probability statistics."""
    value = finite_float("threshold", value)
    if unit_interval and not 0.0 < value < 1.0:
        raise ValueError(f"threshold must lie in (0, 1), got {value}")
    return value


def check_n_runs(n_runs) -> int:
    return integer("n_runs", n_runs, minimum=1)
