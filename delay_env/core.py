"""The one batched physics core: plant + controller + attacked channel for n runs, one step at a time.

:func:`delay_env.simulate.simulate` runs it over whole horizons; an environment is a view with
``n_runs = 1`` and a vector environment the same code with ``n_runs = num_envs``. Each run draws its
noise in blocks of ``NOISE_BLOCK`` steps from its own generator(s): a pair ``(process, measurement)`` of
generators (the simulator's streams), or one generator for both (an environment's ``np_random``: process
noise block, then measurement noise block). A run's numbers depend only on its generators.

With a :class:`~delay_env.plant.HumanDriver` every refill also draws a perception block of
``(NOISE_BLOCK, 2 n_y)`` standard normals (columns ``:n_y`` drive the slow estimation error ``b_t``,
columns ``n_y:`` the white observation noise ``e_t``) from the measurement generator, right after its
measurement block (one generator: process, measurement, perception blocks). Step t uses row t of every
block (modulo the block), so the numbers stay independent of run batching and time chunking. The paper's
:class:`~delay_env.plant.ProportionalController` draws no perception block: its numbers are unchanged.

Step t in two parts: :meth:`LoopCore.deliver` passes the output through the channel with the delays
``delta_t``; :meth:`LoopCore.move` applies ``u_t`` (from ``y_true_t``, the human driver's perception ``z_t``
or, in closed loop, ``y_t``), moves to ``x_{t+1}`` and measures ``y_true_{t+1}``. Two channel models
(``noise_after_channel``):

- ``False`` (the paper): the channel delays the sensor reading, ``y_t = y_true[t - delta_t]`` with
  ``y_true_t = C x_t + v_t``, so a delay re-delivers earlier readings bit for bit;
- ``True`` (the realistic family): the channel delays the noise-free output and the sensor noise of the
  delivery step is added, ``y_t = C x_{t - delta_t} + v_t``; ``y_true_t = C x_t + v_t`` is what would have
  been delivered without attack (``y == y_true`` while ``delta_t = 0``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from delay_env import core_numba_nd
from delay_env.channel import DelayChannel
from delay_env.core_numba import step_runs
from delay_env.plant import HumanDriver, LinearPlant, ProportionalController
from delay_env.run_loops import RunLoops

NOISE_BLOCK = 1024
#: ``LoopCore`` backends: "auto" (the scalar kernel for scalar plants, the vector kernel for plants it fits,
#: numpy otherwise), "numpy" (the readable reference) and "nd" (the vector kernel for scalar plants too).
BACKENDS = ("auto", "numpy", "nd")
#: Version of the physics' numbers: the simulator, both loop families, every plant of the zoo and the
#: environments (:mod:`delay_env.versions`; bump it when any of their numbers changes).
PHYSICS_VERSION = 1
#: Version of the numbers of plants with n_x, n_y or n_u > 1, on top of ``PHYSICS_VERSION`` (2: every matrix
#: product summed in one fixed order, as the compiled kernel does, instead of by BLAS, whose order depends on
#: the CPU).
VECTOR_PHYSICS_VERSION = 2


def physics_versions(plant: LinearPlant) -> dict[str, int]:
    """The declared versions of the simulator's numbers on ``plant``: ``PHYSICS_VERSION``, and
    ``VECTOR_PHYSICS_VERSION`` unless n_x = n_y = n_u = 1."""
    scalar = plant.n_x == plant.n_y == plant.n_u == 1
    versions = {"physics": PHYSICS_VERSION}
    return versions if scalar else {**versions, "vector_physics": VECTOR_PHYSICS_VERSION}


def ordered_product(matrices: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """``out[r, i] = sum_j matrices[..., i, j] vectors[r, j]``, summed in the order j = 0, 1, ... from 0.0 (the
    compiled kernels' order, the same on every CPU); ``matrices`` (m, k) shared or (n, m, k) one per row."""
    return ordered_blocks(matrices, vectors[:, None])[:, 0]


def ordered_blocks(matrices: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """:func:`ordered_product` of every vector of ``blocks`` (n, B, k) with its row's matrix: ``out[r, b, i] =
    sum_j matrices[..., i, j] blocks[r, b, j]`` in that order; ``matrices`` (m, k) shared or (n, m, k)."""
    rows = matrices[None, None] if matrices.ndim == 2 else matrices[:, None]  # (n or 1, 1, m, k)
    out = np.zeros((*blocks.shape[:2], matrices.shape[-2]))
    for j in range(blocks.shape[2]):
        out += rows[..., j] * blocks[:, :, j, None]
    return out


class LoopCore:
    """State of ``n_runs`` closed loops; every run can be restarted on its own.

    Attributes ((n_runs, dim) views into one state matrix): ``y_true`` = y_true_t, ``delivered`` = y_t once
    delivered, ``u`` = the last input (u_{t-1} before :meth:`move`, u_t after), ``x`` = x_t; ``t``
    (n_runs,) the step; ``closes_at`` (n_runs,) int64 each run's closing step, the first step at which
    the controller acts on the delivered measurement (-1: never; the controller's ``closed_loop_from``
    unless :meth:`reset_runs` gave another); ``perceived`` (n_runs, n_y) the human driver's perception
    ``z_t`` (zeros for the paper's controller). With a :class:`~delay_env.plant.ProportionalController`
    or :class:`~delay_env.plant.HumanDriver` (not a subclass), :meth:`step` runs a compiled kernel
    (``backend="auto"``): :mod:`delay_env.core_numba` for scalar plants, :mod:`delay_env.core_numba_nd` for
    plants up to n_x = 6, n_y = n_u = 4, both bit for bit the readable numpy path (``backend="numpy"``), whose
    matrix products :func:`ordered_product` sums in the kernels' order. Every run can have its own loop
    (``loops`` of :meth:`reset_runs`; ``loops`` holds the per-run parameters, :mod:`delay_env.run_loops`).

    Parameters
    ----------
    plant : the plant.
    controller : a :class:`~delay_env.plant.ProportionalController` (acts on ``y_true_t``) or a
        :class:`~delay_env.plant.HumanDriver` (acts on its perception ``z_t``); both switch to ``y_t`` from
        ``closed_loop_from`` (the default of every run's ``closes_at``).
    n_runs : number of runs.
    capacity : largest delay the channel serves.
    backend : one of :data:`BACKENDS`: "auto" (compiled when possible), "numpy", or "nd" (the vector plants'
        kernel for scalar plants too; the same numbers, measured slower: ``python -m experiments.bench_simulator``).
    noise_after_channel : False: the channel delays ``y_true`` (the paper); True: it delays ``C x`` and the
        sensor noise is added at delivery (the realistic family).
    """

    def __init__(self, plant: LinearPlant, controller: ProportionalController, n_runs: int, capacity: int,
                 backend: str = "auto", *, noise_after_channel: bool = False) -> None:
        controller.check_plant(plant)
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if not isinstance(noise_after_channel, bool | np.bool_):
            raise ValueError(f"noise_after_channel must be True or False, got {noise_after_channel!r}")
        self.plant, self.controller, self.n_runs = plant, controller, n_runs
        self.noise_after_channel = bool(noise_after_channel)
        self.human = isinstance(controller, HumanDriver)
        n_x, n_y, n_u = plant.n_x, plant.n_y, plant.n_u
        self.state = np.zeros((n_runs, n_x + 2 * n_y + n_u))
        # step, channel clock, noise position, closing step (-1: never)
        self.clock = np.zeros((n_runs, 4), dtype=np.int64)
        closed_from = getattr(controller, "closed_loop_from", None)
        self._default_close = -1 if closed_from is None else int(closed_from)
        self.clock[:, 3] = self._default_close
        # the numpy path tells the controller which runs are closed (per-run closing steps); a duck-typed
        # controller without that keyword follows its own closed_loop_from
        self._mask_controller = isinstance(controller, ProportionalController)
        self.channel = DelayChannel(n_runs, n_y, capacity)
        self.rngs: list = [None] * n_runs
        # run-major noise blocks: a refill writes one contiguous row; a step reads the next column, whose
        # cache lines the previous step already brought in
        self._w = np.zeros((n_runs, NOISE_BLOCK, n_x))
        self._v = np.zeros((n_runs, NOISE_BLOCK, n_y))
        self._rows = np.arange(n_runs)
        # noise-free output C x_t (what the channel carries with noise_after_channel) and the human driver's
        # state: history of C x over the lag, slow estimation error b_t, perception z_t, perception noise
        lag = controller.lag if isinstance(controller, HumanDriver) else 0
        self._clean = np.zeros((n_runs, n_y))
        self._hist = np.zeros((n_runs, lag + 1, n_y))
        self._bias = np.zeros((n_runs, n_y))
        self.perceived = np.zeros((n_runs, n_y))
        self._p = np.zeros((n_runs, NOISE_BLOCK if self.human else 1, 2 * n_y))
        #: per-run loop parameters (:mod:`delay_env.run_loops`; None for a duck-typed controller)
        self.loops = RunLoops(n_runs, plant, controller) if isinstance(controller, ProportionalController) else None
        # the kernels implement these two controllers' act() (a subclass may override it: numpy path)
        self._known = type(controller) in (ProportionalController, HumanDriver)
        self.compiled = n_x == n_y == n_u == 1 and self._known and backend == "auto"
        #: the compiled kernel for vector plants (:mod:`delay_env.core_numba_nd`)
        self.compiled_nd = (not self.compiled and self._known and backend != "numpy"
                            and core_numba_nd.fits(n_x, n_y, n_u))
        self.capacity = int(capacity)
        self._all = np.ones(n_runs, dtype=bool)
        self._k_next = np.zeros(n_runs, dtype=np.int64)
        self._no_record = (tuple(np.empty((n_runs, 0, d)) for d in (n_x, n_y, n_y, n_u)) if self.compiled_nd
                           else (np.empty((n_runs, 0)),) * 4)
        if self.compiled or self.compiled_nd:
            self._loop_args = self._kernel_loop_args()
        self._bind()

    _VIEWS = ("x", "y_true", "delivered", "u", "t", "_pos", "closes_at", "_ring", "_first")

    def _bind(self) -> None:
        """(Re)create the views into ``state``, ``clock`` and the channel (also after unpickling)."""
        n_x, n_y = self.plant.n_x, self.plant.n_y
        self.x = self.state[:, :n_x]
        self.y_true = self.state[:, n_x : n_x + n_y]
        self.delivered = self.state[:, n_x + n_y : n_x + 2 * n_y]
        self.u = self.state[:, n_x + 2 * n_y :]
        self.t = self.clock[:, 0]
        self._pos = self.clock[:, 2]
        self.closes_at = self.clock[:, 3]
        self.channel.t = self.clock[:, 1]
        self._ring = self.channel.buffer[:, :, 0]
        self._first = self.channel.first[:, 0]

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()

    def reset_runs(self, runs: np.ndarray, rngs: Sequence, x0: np.ndarray, closes_at=None,
                   loops: Sequence | None = None) -> None:
        """Restart ``runs`` (indices) at ``x0`` (len(runs), n_x) with their generators (one Generator or a
        ``(process, measurement)`` pair per run); measures y_true_0.

        ``loops``: each run's own ``(plant, controller)`` (the true loop it runs; :mod:`delay_env.run_loops`
        says what may differ from the core's; those runs draw a fresh noise block, scaled by their own noise),
        or None: the core's plant and controller.

        ``closes_at``: each run's closing step (array-like of len(runs), integers >= -1; -1 = never), the
        first step at which the controller acts on the delivered measurement; None = the controller's own
        ``closed_loop_from``. A run restarted with the generator it already has continues its noise stream
        (no new draw); a new generator (a reseed) starts a fresh block.
        """
        closes = self._check_closes_at(runs, closes_at)
        self._set_loops(runs, loops)
        fresh = []
        for r, rng in zip(runs, rngs, strict=True):
            if rng is not self.rngs[r] or loops is not None:  # a new loop: a fresh block scaled by its noise
                self.rngs[r] = rng
                fresh.append(r)
        self._refill(np.asarray(fresh, dtype=np.int64))
        self.x[runs] = x0
        self.t[runs] = 0
        self.closes_at[runs] = closes
        self.u[runs] = 0.0
        self.channel.reset_runs(runs)
        self._measure(runs)
        self.delivered[runs] = self.y_true[runs]  # placeholder until y_0 is delivered

    def _check_closes_at(self, runs, closes_at) -> np.ndarray | int:
        if closes_at is None:
            return self._default_close
        raw = np.asarray(closes_at)
        if raw.shape != (np.size(runs),) or (raw.size and raw.dtype.kind not in "iu"):
            raise ValueError(f"closes_at must be None or {np.size(runs)} integers (one per run; -1 = never), "
                             f"got {closes_at!r}")
        if (raw < -1).any():
            raise ValueError(f"closes_at must be >= -1 (-1 = never), got {closes_at!r}")
        if not self._mask_controller and (raw != self._default_close).any():
            raise ValueError(f"closes_at other than the controller's closed_loop_from needs a "
                             f"ProportionalController or HumanDriver, got {self.controller!r}")
        return raw.astype(np.int64)

    def _kernel_loop_args(self) -> tuple:
        """The compiled kernel's loop arguments: the per-run arrays of ``loops`` (contiguous (n_runs,) copies
        for the scalar kernel) and the shared ones; rebuilt whenever a run's loop changes."""
        loops = self.loops
        assert loops is not None
        shared = (self.capacity, self.noise_after_channel, self.human)
        if self.compiled_nd:  # every array C-contiguous, so that the kernel is compiled for one signature
            c = np.ascontiguousarray
            return (c(loops.A), c(loops.B), c(self.plant.C), c(loops.gain), c(loops.cruise_gain), c(loops.ref),
                    c(loops.u_max), *shared, c(loops.lag), c(loops.rho), c(loops.innovation_std),
                    c(loops.perception_std))
        def scalar(array: np.ndarray) -> np.ndarray:
            return np.ascontiguousarray(array.reshape(self.n_runs, -1)[:, 0])
        return (scalar(loops.A), scalar(loops.B), float(self.plant.C[0, 0]), scalar(loops.ref), scalar(loops.gain),
                scalar(loops.cruise_gain), loops.u_max, *shared, loops.lag, loops.rho, scalar(loops.innovation_std),
                scalar(loops.perception_std))

    def _set_loops(self, runs, loops) -> None:
        if loops is None:
            if self.loops is not None and self.loops.own[runs].any():
                for r in runs:
                    self.loops.reset(int(r))
                if self.compiled or self.compiled_nd:
                    self._loop_args = self._kernel_loop_args()
            return
        if self.loops is None or not self._known:
            raise ValueError(f"per-run loops need a ProportionalController or HumanDriver (not a subclass), got "
                             f"{self.controller!r}")
        loops = list(loops)
        if len(loops) != np.size(runs):
            raise ValueError(f"loops must hold one (plant, controller) pair per run ({np.size(runs)}), "
                             f"got {len(loops)}")
        for r, loop in zip(runs, loops, strict=True):
            if not isinstance(loop, tuple) or len(loop) != 2:
                raise ValueError(f"loops[{r}] must be a (plant, controller) pair, got {loop!r}")
            self.loops.set(int(r), *loop, what=f"the loop of run {r}")
        width = self.loops.largest_lag + 1
        if width > self._hist.shape[1]:  # each run reads only its own first lag + 1 slots: copy, then widen
            hist = np.zeros((self.n_runs, width, self.plant.n_y))
            hist[:, : self._hist.shape[1]] = self._hist
            self._hist = hist
        if self.compiled or self.compiled_nd:
            self._loop_args = self._kernel_loop_args()

    def _refill(self, runs) -> None:
        """A fresh noise block for each of ``runs`` (indices) from its generator, scaled by its noise."""
        p = self.plant
        for r in runs:
            rng = self.rngs[r]
            rng_w, rng_v = rng if isinstance(rng, tuple) else (rng, rng)
            rng_w.standard_normal((NOISE_BLOCK, p.n_x), out=self._w[r])
            rng_v.standard_normal((NOISE_BLOCK, p.n_y), out=self._v[r])
            if self.human:  # the perception block, after the measurement block of the same generator
                rng_v.standard_normal((NOISE_BLOCK, 2 * p.n_y), out=self._p[r])
        q, s = (p.Q_sqrt, p.R_sqrt) if self.loops is None else (self.loops.Q_sqrt[runs], self.loops.R_sqrt[runs])
        self._w[runs] = ordered_blocks(q, self._w[runs])
        self._v[runs] = ordered_blocks(s, self._v[runs])
        self._pos[runs] = 0

    def _measure(self, runs) -> None:
        """y_true_t = C x_t + v_t of ``runs`` at their step t (and the human driver's perception z_t)."""
        pos = self._pos[runs]
        clean = ordered_product(self.plant.C, self.x[runs])
        self._clean[runs] = clean
        self.y_true[runs] = clean + self._v[runs, pos]
        if self.human:
            self._perceive(runs, clean, pos)

    def _perceive(self, runs, clean: np.ndarray, pos: np.ndarray) -> None:
        """z_t = C x_{max(t - lag, 0)} + b_t + e_t; b_0 is drawn from the stationary law (a restart too)."""
        loops, n_y = self.loops, self.plant.n_y
        assert loops is not None
        t, lag = self.t[runs], loops.lag[runs]
        slots = lag + 1
        self._hist[runs, t % slots] = clean
        normals = self._p[runs, pos]
        start = (t == 0)[:, None]
        bias = np.where(start, loops.bias_std[runs] * normals[:, :n_y],
                        loops.rho[runs, None] * self._bias[runs] + loops.innovation_std[runs] * normals[:, :n_y])
        self._bias[runs] = bias
        seen = self._hist[runs, np.maximum(t - lag, 0) % slots]
        self.perceived[runs] = seen + bias + loops.perception_std[runs] * normals[:, n_y:]

    def deliver(self, delay: np.ndarray, runs: np.ndarray | None = None) -> None:
        """Pass the output of step t through the channel with integer delays (all runs, or the indices
        ``runs``): ``y_true_t``, or ``C x_t`` plus the sensor noise at delivery (``noise_after_channel``)."""
        if not self.noise_after_channel:
            if runs is None:
                self.delivered[:] = self.channel.push(self.y_true, delay)
            else:
                self.delivered[runs] = self.channel.push(self.y_true[runs], delay, runs=runs)
            return
        rows = self._rows if runs is None else runs
        source = self.channel.push(self._clean[rows], delay, runs=runs)
        self.delivered[rows] = source + self._v[rows, self._pos[rows]]

    def move(self, active: np.ndarray | None = None) -> None:
        """Apply u_t, advance to x_{t+1}, measure y_true_{t+1}. Rows outside ``active`` (bool mask) are
        computed but draw no noise: they are about to be restarted."""
        p, loops = self.plant, self.loops
        seen = self.perceived if self.human else self.y_true
        closes = self.closes_at
        delayed = (closes >= 0) & (self.t >= closes)
        if self._known:  # each run's own controller: u = clip(gain (ref - z), -u_max, u_max)
            assert loops is not None
            error = loops.ref - np.where(delayed[:, None], self.delivered, seen)
            gain = np.where(delayed[:, None, None], loops.cruise_gain, loops.gain)
            u_max = loops.u_max[:, None]
            self.u[:] = np.clip(ordered_product(gain, error), -u_max, u_max)
        elif self._mask_controller:
            self.u[:] = self.controller.act(seen, self.delivered, self.t, delayed=delayed)
        else:
            self.u[:] = self.controller.act(seen, self.delivered, self.t)
        A, B = (p.A, p.B) if loops is None else (loops.A, loops.B)
        self.x[:] = ordered_product(A, self.x) + ordered_product(B, self.u) + self._w[self._rows, self._pos]
        self.t += 1
        self._pos += 1 if active is None else active
        self._refill(np.flatnonzero(self._pos == NOISE_BLOCK))
        self._measure(self._rows)

    def step(self, delay: np.ndarray, active: np.ndarray | None = None) -> None:
        """:meth:`deliver` with ``delay`` (all runs), then :meth:`move`; compiled when possible."""
        if not (self.compiled or self.compiled_nd):
            self.deliver(delay)
            self.move(active)
            return
        self._compiled_steps(np.asarray(delay, dtype=np.int64).reshape(self.n_runs, 1), active, True, None)

    def move_and_deliver(self, delay: np.ndarray, active: np.ndarray | None = None) -> None:
        """:meth:`move`, then :meth:`deliver` the new measurement with ``delay``; compiled when possible."""
        if not (self.compiled or self.compiled_nd):
            self.move(active)
            self.deliver(delay)
            return
        self._compiled_steps(np.asarray(delay, dtype=np.int64).reshape(self.n_runs, 1), active, False, None)

    def run(self, delay: np.ndarray) -> tuple[np.ndarray, ...]:
        """:meth:`step` with every column of ``delay`` (n_runs, n); returns the records ``x``, ``y_true``
        (before each step), ``y``, ``u`` (after it), each (n_runs, n, dim)."""
        p, n = self.plant, delay.shape[1]
        records = tuple(np.empty((self.n_runs, n, d)) for d in (p.n_x, p.n_y, p.n_y, p.n_u))
        if self.compiled_nd:
            self._compiled_steps(np.asarray(delay, dtype=np.int64), None, True, records)
            return records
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
        recording = records is not None
        if not recording:
            records = self._no_record
        xs, ys_true, ys, us = records
        k_next = self._k_next
        k_next[:] = 0
        n = delay.shape[1]
        while True:
            if self.compiled_nd:
                result = core_numba_nd.step_runs(
                    delay, k_next, self._all if active is None else active, self.state, self.clock,
                    self.channel.buffer, self.channel.first, self._w, self._v, *self._loop_args, deliver_first, xs,
                    ys_true, ys, us, self._clean, self._hist, self._bias, self.perceived, self._p)
            else:
                result = step_runs(
                    delay, k_next, self._all if active is None else active, self.state, self.clock, self._ring,
                    self._first, self._w[:, :, 0], self._v[:, :, 0], *self._loop_args, deliver_first, xs, ys_true,
                    ys, us, self._clean[:, 0], self._hist[:, :, 0], self._bias[:, 0], self.perceived[:, 0],
                    self._p[:, :, 0], self._p[:, :, 1])
            if result < 0:
                r = -result - 1
                self.channel.push(self.y_true[[r]], delay[[r], k_next[r]], runs=np.array([r]))  # raises, naming it
            if result == 0:
                return
            runs = np.flatnonzero(self._pos == NOISE_BLOCK)
            self._refill(runs)  # noise ran out: refill, measure (and deliver, after a move) those runs
            self._measure(runs)
            if not deliver_first:
                done = k_next[runs] - 1
                self.deliver(delay[runs, done], runs=runs)
                if recording:
                    ys[runs, done] = self.delivered[runs] if self.compiled_nd else self.delivered[runs, 0]
            if (k_next >= n).all():
                return
