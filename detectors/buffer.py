"""Measurement routing of delay-hypothesis filters (Sec. III): estimation lags N steps behind.

At step t, with estimation time ``t~ = t - N``, hypothesis i ("the delay is i") receives ``y_{t~ + i}``,
which under that hypothesis is the undelayed measurement of ``x_{t~}``; the input is ``u_{t~ - 1}``.
Every run keeps its own clock, so runs can be restarted independently (vector environments).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from detectors.base import as_step


class Routed(NamedTuple):
    """One step's routing: ``z[:, i] = y_{t~ + i}`` (n_runs, N + 1, n_y), ``u = u_{t~ - 1}`` (n_runs, n_u),
    ``ready`` (t >= N + 1: the filters update), ``fresh`` (t = 0: initialise from ``y``), ``y`` = y_t."""

    z: np.ndarray
    u: np.ndarray
    ready: np.ndarray
    fresh: np.ndarray
    y: np.ndarray


def step_inputs(u_prev, y_t, t: np.ndarray, n_u: int, n_y: int) -> tuple[np.ndarray | None, np.ndarray]:
    """Validate one step: ``y_t`` for every run, ``u_prev`` for runs past their first step (t > 0)."""
    n_runs = t.shape[0]
    y = as_step("y_t", y_t, n_runs, n_y)
    started = t > 0
    if not started.any():
        return None, y
    if u_prev is None:
        raise ValueError(f"u_prev is required at t={int(t[started][0])} > 0 (run {int(np.argmax(started))})")
    u = np.asarray(u_prev, dtype=float)
    if u.size != n_runs * n_u:
        raise ValueError(f"u_prev must be shaped ({n_runs},) or ({n_runs}, {n_u}), got {u.shape}")
    u = u.reshape(n_runs, n_u)
    bad = started & ~np.isfinite(u).all(axis=1)
    if bad.any():
        run = int(np.argmax(bad))
        raise ValueError(f"u_prev contains {u[run].tolist()} at run {run}")
    return u, y


class DelayBuffer:
    """Ring buffers of the last N + 1 measurements and inputs, one clock per run."""

    def __init__(self, n_runs: int, max_delay: int, n_u: int, n_y: int) -> None:
        self.n_runs, self.max_delay, self.n_u, self.n_y = n_runs, max_delay, n_u, n_y
        self.slots = max_delay + 1
        self.y = np.zeros((n_runs, self.slots, n_y))
        self.u = np.zeros((n_runs, self.slots, n_u))
        self.t = np.zeros(n_runs, dtype=np.int64)
        self._rows = np.arange(n_runs)

    def reset_runs(self, runs: np.ndarray) -> None:
        self.t[runs] = 0

    def push(self, u_prev, y_t) -> Routed:
        u, y = step_inputs(u_prev, y_t, self.t, self.n_u, self.n_y)
        t, rows = self.t, self._rows
        fresh = t == 0
        if u is not None:
            started = ~fresh
            self.u[rows[started], (t[started] - 1) % self.slots] = u[started]
        self.y[rows, t % self.slots] = y
        te = t - self.max_delay
        z = self.y[rows[:, None], (te[:, None] + np.arange(self.slots)) % self.slots]
        routed = Routed(z, self.u[rows, (te - 1) % self.slots], t >= self.slots, fresh, y)
        self.t = t + 1
        return routed
