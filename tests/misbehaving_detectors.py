"""Detectors that break the protocol in every way the leaderboard must survive (used by the CLI tests).

Each is a plugin as a user would write it (``tests.misbehaving_detectors:Name``). ``SLEEP_S`` and the exit
code are fixed so that the tests can set a short ``--task-timeout``.
"""

from __future__ import annotations

import os
import time

import numpy as np

from detectors.base import DetectionResult, Detector

SLEEP_S = 60.0


class _Base:
    threshold = 0.5
    alarm_on_low = False

    def reset(self, n_runs, x0=None):
        self.n = n_runs

    def update(self, u_prev, y_t):
        stat = np.zeros(self.n)
        return stat, stat >= self.threshold


class RaisesInInit(_Base):
    def __init__(self):
        raise RuntimeError("cannot build me")


class RaisesInUpdate(_Base):
    def update(self, u_prev, y_t):
        raise RuntimeError("update exploded")


class ReturnsNaN(_Base):
    def update(self, u_prev, y_t):
        stat = np.full(self.n, np.nan)
        return stat, np.zeros(self.n, dtype=bool)


class ReturnsInf(_Base):
    def update(self, u_prev, y_t):
        stat = np.full(self.n, np.inf)
        return stat, np.ones(self.n, dtype=bool)


class ReturnsScalar(_Base):
    """One number for all runs: must not be broadcast and scored."""

    def update(self, u_prev, y_t):
        return 0.0, False


class Sleeps(_Base):
    def update(self, u_prev, y_t):
        time.sleep(SLEEP_S)
        return super().update(u_prev, y_t)


class Exits(_Base):
    def update(self, u_prev, y_t):
        os._exit(3)


class PeeksAtTheOnset(_Base, Detector):
    """A :class:`detectors.Detector` that declares ``stops_early`` to be handed a :class:`detectors.base.Stop`,
    whose ``after`` on the board is each run's attack onset, and alarms exactly there: it must never get one."""

    stops_early = True

    def run(self, u, y, x0=None, stop=None):
        n_runs, n_steps = np.shape(y)[:2]
        statistic = np.zeros((n_runs, n_steps))
        if stop is not None:
            statistic[np.arange(n_steps)[None, :] >= np.asarray(stop.after)[:, None]] = 1.0
        return DetectionResult(statistic, statistic >= self.threshold)
