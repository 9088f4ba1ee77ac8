"""Measurement routing of delay-hypothesis filters (Sec. III): estimation lags N steps behind.

At step t, with estimation time ``t~ = t - N``, hypothesis i ("the delay is i") receives ``y_{t~ + i}``,
which under that hypothesis is the undelayed measurement of ``x_{t~}``; the input is ``u_{t~ - 1}``.
"""

from __future__ import annotations

import numpy as np

from detectors.base import as_step


class DelayBuffer:
    """Ring buffers of the last N + 1 measurements and inputs for ``n_runs`` runs.

    ``push(u_prev, y_t)`` stores step t and returns ``(z, u)`` -- ``z`` (n_runs, N + 1, n_y) with
    ``z[:, i] = y_{t~ + i}`` and ``u`` (n_runs, n_u) ``= u_{t~ - 1}`` -- once ``t >= N + 1``, else None.
    The first call (t = 0) also returns ``y_0`` through :attr:`first_y` for initialising estimates.
    """

    def __init__(self, n_runs: int, max_delay: int, n_u: int, n_y: int) -> None:
        self.n_runs, self.max_delay, self.n_u, self.n_y = n_runs, max_delay, n_u, n_y
        self.slots = max_delay + 1
        self.y = np.zeros((n_runs, self.slots, n_y))
        self.u = np.zeros((n_runs, self.slots, n_u))
        self.t = 0
        self.first_y: np.ndarray | None = None

    def push(self, u_prev, y_t) -> tuple[np.ndarray, np.ndarray] | None:
        y = as_step("y_t", y_t, self.n_runs, self.n_y)
        if self.t == 0:
            self.first_y = y
        else:
            if u_prev is None:
                raise ValueError(f"u_prev is required at t={self.t} > 0")
            self.u[:, (self.t - 1) % self.slots] = as_step("u_prev", u_prev, self.n_runs, self.n_u)
        self.y[:, self.t % self.slots] = y
        t = self.t
        self.t += 1
        if t < self.slots:
            return None
        te = t - self.max_delay
        z = self.y[:, (te + np.arange(self.slots)) % self.slots]
        return z, self.u[:, (te - 1) % self.slots]
