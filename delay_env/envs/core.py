"""The environments' physics: plant + controller + attacked channel for n runs, one step at a time.

The same numerical pieces as :func:`delay_env.simulate.simulate` (plant matrices, controller, channel),
held as state so that an env is a view with ``n_runs = 1`` and a vector env the same code with
``n_runs = num_envs``. Each run draws its noise from its own ``numpy.random.Generator`` in blocks of
``NOISE_BLOCK`` steps (process noise, then measurement noise), so its numbers depend only on its generator.

Step t in two parts: :meth:`LoopCore.deliver` passes ``y_true_t`` through the channel with the delays
``delta_t`` (``y_t = y_true[t - delta_t]``); :meth:`LoopCore.move` applies ``u_t`` (from ``y_true_t`` or,
in closed loop, ``y_t``), moves to ``x_{t+1}`` and measures ``y_true_{t+1}``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from delay_env.channel import DelayChannel
from delay_env.plant import LinearPlant, ProportionalController

NOISE_BLOCK = 256


class LoopCore:
    """State of ``n_runs`` closed loops; every run can be restarted on its own.

    Attributes ((n_runs, dim) arrays): ``y_true`` = y_true_t, ``delivered`` = y_t once delivered, ``u`` =
    the last input (u_{t-1} before :meth:`move`, u_t after), ``x`` = x_t; ``t`` (n_runs,) the step.
    """

    def __init__(self, plant: LinearPlant, controller: ProportionalController, n_runs: int, capacity: int) -> None:
        controller.check_plant(plant)
        self.plant, self.controller, self.n_runs = plant, controller, n_runs
        self.channel = DelayChannel(n_runs, plant.n_y, capacity)
        self.x = np.zeros((n_runs, plant.n_x))
        self.y_true = np.zeros((n_runs, plant.n_y))
        self.delivered = np.zeros((n_runs, plant.n_y))
        self.u = np.zeros((n_runs, plant.n_u))
        self.t = np.zeros(n_runs, dtype=np.int64)
        self.rngs: list[np.random.Generator | None] = [None] * n_runs
        self._w = np.zeros((n_runs, NOISE_BLOCK, plant.n_x))
        self._v = np.zeros((n_runs, NOISE_BLOCK, plant.n_y))
        self._pos = np.zeros(n_runs, dtype=np.int64)
        self._rows = np.arange(n_runs)

    def reset_runs(self, runs: np.ndarray, rngs: Sequence[np.random.Generator], x0: np.ndarray) -> None:
        """Restart ``runs`` (indices) at ``x0`` (len(runs), n_x) with their generators; measures y_true_0."""
        for r, rng in zip(runs, rngs, strict=True):
            self.rngs[r] = rng
            self._refill(r)
        self.x[runs] = x0
        self.t[runs] = 0
        self.u[runs] = 0.0
        self.channel.reset_runs(runs)
        self.y_true[runs] = self.x[runs] @ self.plant.C.T + self._v[runs, 0]
        self.delivered[runs] = self.y_true[runs]  # placeholder until y_0 is delivered

    def _refill(self, r: int) -> None:
        rng = self.rngs[r]
        self._w[r] = rng.standard_normal((NOISE_BLOCK, self.plant.n_x)) @ self.plant.Q_sqrt.T
        self._v[r] = rng.standard_normal((NOISE_BLOCK, self.plant.n_y)) @ self.plant.R_sqrt.T
        self._pos[r] = 0

    def deliver(self, delay: np.ndarray, runs: np.ndarray | None = None) -> None:
        """Pass ``y_true_t`` through the channel with integer delays (all runs, or the indices ``runs``)."""
        if runs is None:
            self.delivered = self.channel.push(self.y_true, delay)
        else:
            self.delivered[runs] = self.channel.push(self.y_true[runs], delay, runs=runs)

    def move(self, active: np.ndarray | None = None) -> None:
        """Apply u_t, advance to x_{t+1}, measure y_true_{t+1}. Rows outside ``active`` (bool mask) are
        computed but draw no noise: they are about to be restarted."""
        p = self.plant
        self.u = self.controller.act(self.y_true, self.delivered, self.t)
        self.x = self.x @ p.A.T + self.u @ p.B.T + self._w[self._rows, self._pos]
        self.t = self.t + 1
        self._pos = self._pos + (1 if active is None else active)
        for r in np.flatnonzero(self._pos == NOISE_BLOCK):
            self._refill(int(r))
        self.y_true = self.x @ p.C.T + self._v[self._rows, self._pos]
