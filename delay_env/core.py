"""The one batched physics core: plant + controller + attacked channel for n runs, one step at a time.

:func:`delay_env.simulate.simulate` runs it over whole horizons; an environment is a view with
``n_runs = 1`` and a vector environment the same code with ``n_runs = num_envs``. Each run draws its
noise in blocks of ``NOISE_BLOCK`` steps from its own generator(s): a pair ``(process, measurement)`` of
generators (the simulator's streams), or one generator for both (an environment's ``np_random``: process
noise block, then measurement noise block). A run's numbers depend only on its generators.

Step t in two parts: :meth:`LoopCore.deliver` passes ``y_true_t`` through the channel with the delays
``delta_t`` (``y_t = y_true[t - delta_t]``); :meth:`LoopCore.move` applies ``u_t`` (from ``y_true_t`` or,
in closed loop, ``y_t``), moves to ``x_{t+1}`` and measures ``y_true_{t+1}``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from delay_env.channel import DelayChannel
from delay_env.core_numba import step_runs
from delay_env.plant import LinearPlant, ProportionalController

NOISE_BLOCK = 1024


class LoopCore:
    """State of ``n_runs`` closed loops; every run can be restarted on its own.

    Attributes ((n_runs, dim) views into one state matrix): ``y_true`` = y_true_t, ``delivered`` = y_t once
    delivered, ``u`` = the last input (u_{t-1} before :meth:`move`, u_t after), ``x`` = x_t; ``t``
    (n_runs,) the step. For scalar plants with a scalar controller, :meth:`step` runs a compiled kernel
    (``backend="auto"``); ``backend="numpy"`` keeps the readable path (the two are tested equal).
    """

    def __init__(self, plant: LinearPlant, controller: ProportionalController, n_runs: int, capacity: int,
                 backend: str = "auto") -> None:
        controller.check_plant(plant)
        if backend not in ("auto", "numpy"):
            raise ValueError(f"backend must be 'auto' or 'numpy', got {backend!r}")
        self.plant, self.controller, self.n_runs = plant, controller, n_runs
        n_x, n_y, n_u = plant.n_x, plant.n_y, plant.n_u
        self.state = np.zeros((n_runs, n_x + 2 * n_y + n_u))
        self.clock = np.zeros((n_runs, 3), dtype=np.int64)  # step, channel clock, noise position
        self.channel = DelayChannel(n_runs, n_y, capacity)
        self.rngs: list = [None] * n_runs
        # run-major noise blocks: a refill writes one contiguous row; a step reads the next column, whose
        # cache lines the previous step already brought in
        self._w = np.zeros((n_runs, NOISE_BLOCK, n_x))
        self._v = np.zeros((n_runs, NOISE_BLOCK, n_y))
        self._rows = np.arange(n_runs)
        scalar = n_x == n_y == n_u == 1 and controller.gain.ndim == 0 and controller.ref.size == 1
        self.compiled = scalar and backend == "auto"
        if self.compiled:
            clf = -1 if controller.closed_loop_from is None else controller.closed_loop_from
            self._par = np.array([plant.A[0, 0], plant.B[0, 0], plant.C[0, 0], float(controller.ref.reshape(-1)[0]),
                                  float(controller.gain), controller.u_max, clf, capacity], dtype=float)
            self._all = np.ones(n_runs, dtype=bool)
            self._k_next = np.zeros(n_runs, dtype=np.int64)
            self._no_record = np.empty((n_runs, 0))
        self._bind()

    _VIEWS = ("x", "y_true", "delivered", "u", "t", "_pos", "_ring", "_first")

    def _bind(self) -> None:
        """(Re)create the views into ``state``, ``clock`` and the channel (also after unpickling)."""
        n_x, n_y = self.plant.n_x, self.plant.n_y
        self.x = self.state[:, :n_x]
        self.y_true = self.state[:, n_x : n_x + n_y]
        self.delivered = self.state[:, n_x + n_y : n_x + 2 * n_y]
        self.u = self.state[:, n_x + 2 * n_y :]
        self.t = self.clock[:, 0]
        self._pos = self.clock[:, 2]
        self.channel.t = self.clock[:, 1]
        self._ring = self.channel.buffer[:, :, 0]
        self._first = self.channel.first[:, 0]

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()

    def reset_runs(self, runs: np.ndarray, rngs: Sequence, x0: np.ndarray) -> None:
        """Restart ``runs`` (indices) at ``x0`` (len(runs), n_x) with their generators (one Generator or a
        ``(process, measurement)`` pair per run); measures y_true_0.

        A run restarted with the generator it already has continues its noise stream (no new draw);
        a new generator (a reseed) starts a fresh block.
        """
        for r, rng in zip(runs, rngs, strict=True):
            if rng is not self.rngs[r]:
                self.rngs[r] = rng
                self._refill(r)
        self.x[runs] = x0
        self.t[runs] = 0
        self.u[runs] = 0.0
        self.channel.reset_runs(runs)
        self._measure(runs)
        self.delivered[runs] = self.y_true[runs]  # placeholder until y_0 is delivered

    def _refill(self, r: int) -> None:
        rng, p = self.rngs[r], self.plant
        rng_w, rng_v = rng if isinstance(rng, tuple) else (rng, rng)
        rng_w.standard_normal((NOISE_BLOCK, p.n_x), out=self._w[r])
        rng_v.standard_normal((NOISE_BLOCK, p.n_y), out=self._v[r])
        self._w[r] = self._w[r] @ p.Q_sqrt.T if p.n_x > 1 else self._w[r] * p.Q_sqrt[0, 0]
        self._v[r] = self._v[r] @ p.R_sqrt.T if p.n_y > 1 else self._v[r] * p.R_sqrt[0, 0]
        self._pos[r] = 0

    def _measure(self, runs) -> None:
        self.y_true[runs] = self.x[runs] @ self.plant.C.T + self._v[runs, self._pos[runs]]

    def deliver(self, delay: np.ndarray, runs: np.ndarray | None = None) -> None:
        """Pass ``y_true_t`` through the channel with integer delays (all runs, or the indices ``runs``)."""
        if runs is None:
            self.delivered[:] = self.channel.push(self.y_true, delay)
        else:
            self.delivered[runs] = self.channel.push(self.y_true[runs], delay, runs=runs)

    def move(self, active: np.ndarray | None = None) -> None:
        """Apply u_t, advance to x_{t+1}, measure y_true_{t+1}. Rows outside ``active`` (bool mask) are
        computed but draw no noise: they are about to be restarted."""
        p = self.plant
        self.u[:] = self.controller.act(self.y_true, self.delivered, self.t)
        self.x[:] = self.x @ p.A.T + self.u @ p.B.T + self._w[self._rows, self._pos]
        self.t += 1
        self._pos += 1 if active is None else active
        for r in np.flatnonzero(self._pos == NOISE_BLOCK):
            self._refill(int(r))
        self._measure(self._rows)

    def step(self, delay: np.ndarray, active: np.ndarray | None = None) -> None:
        """:meth:`deliver` with ``delay`` (all runs), then :meth:`move`; compiled when possible."""
        if not self.compiled:
            self.deliver(delay)
            self.move(active)
            return
        self._compiled_steps(np.asarray(delay, dtype=np.int64).reshape(self.n_runs, 1), active, True, None)

    def move_and_deliver(self, delay: np.ndarray, active: np.ndarray | None = None) -> None:
        """:meth:`move`, then :meth:`deliver` the new measurement with ``delay``; compiled when possible."""
        if not self.compiled:
            self.move(active)
            self.deliver(delay)
            return
        self._compiled_steps(np.asarray(delay, dtype=np.int64).reshape(self.n_runs, 1), active, False, None)

    def run(self, delay: np.ndarray) -> tuple[np.ndarray, ...]:
        """:meth:`step` with every column of ``delay`` (n_runs, n); returns the records ``x``, ``y_true``
        (before each step), ``y``, ``u`` (after it), each (n_runs, n, dim)."""
        p, n = self.plant, delay.shape[1]
        records = tuple(np.empty((self.n_runs, n, d)) for d in (p.n_x, p.n_y, p.n_y, p.n_u))
        if self.compiled:
            self._compiled_steps(np.asarray(delay, dtype=np.int64), None, True, [r[..., 0] for r in records])
            return records
        xs, ys_true, ys, us = records
        for k in range(n):
            xs[:, k], ys_true[:, k] = self.x, self.y_true
            self.step(delay[:, k])
            ys[:, k], us[:, k] = self.delivered, self.u
        return records

    def _compiled_steps(self, delay: np.ndarray, active, deliver_first: bool, records) -> None:
        xs, ys_true, ys, us = records if records is not None else (self._no_record,) * 4
        k_next = self._k_next
        k_next[:] = 0
        n = delay.shape[1]
        while True:
            result = step_runs(delay, k_next, self._all if active is None else active, self.state, self.clock,
                               self._ring, self._first, self._w[:, :, 0], self._v[:, :, 0], self._par, deliver_first,
                               xs, ys_true, ys, us)
            if result < 0:
                r = -result - 1
                self.channel.push(self.y_true[[r]], delay[[r], k_next[r]], runs=np.array([r]))  # raises, naming it
            if result == 0:
                return
            runs = np.flatnonzero(self._pos == NOISE_BLOCK)
            for r in runs:  # noise ran out: refill, measure (and deliver, after a move) those runs
                self._refill(int(r))
                self._measure([r])
            if not deliver_first:
                done = k_next[runs] - 1
                self.deliver(delay[runs, done], runs=runs)
                if records is not None:
                    ys[runs, done] = self.delivered[runs, 0]
            if (k_next >= n).all():
                return
