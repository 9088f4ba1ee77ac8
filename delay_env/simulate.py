"""Batched simulation of plant + controller + attacked channel, vectorised over runs.

Per step ``t``: ``y_true_t = C x_t + v_t``; ``y_t = y_true[t - delta_t]`` (channel); ``u_t`` from the
controller; ``x_{t+1} = A x_t + B u_t + w_t``. Run ``r`` of seed ``s`` draws its noise and attack from
its own streams, so results do not depend on how runs are batched (``first_run``) or how time is chunked
(:func:`simulate_stream`); :func:`simulate` is the concatenation of the stream's chunks.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from delay_env._checks import integer
from delay_env.attacks import DelaySchedule
from delay_env.channel import DelayChannel
from delay_env.plant import PAPER_SPEED, LinearPlant, ProportionalController, as_state
from delay_env.random import run_generators, stacked
from delay_env.simulate_numba import open_loop_scalar


@dataclass(frozen=True, eq=False)
class Trajectories:
    """Simulated runs; time is axis 1 and covers steps ``t0 .. t0 + n_steps - 1``.

    Attributes
    ----------
    x : (n_runs, n_steps, n_x) true states.
    y_true : (n_runs, n_steps, n_y) undelayed measurements.
    y : (n_runs, n_steps, n_y) measurements after the attacked channel (what a detector sees).
    u : (n_runs, n_steps, n_u) inputs, ``u[:, t]`` applied after ``y[:, t]``.
    delay : (n_runs, n_steps) injected delays in steps.
    onset : (n_runs,) attack onset step per run (the horizon length if never attacked).
    t0 : global index of the first step.
    dt : seconds per step.
    """

    x: np.ndarray
    y_true: np.ndarray
    y: np.ndarray
    u: np.ndarray
    delay: np.ndarray
    onset: np.ndarray
    t0: int = 0
    dt: float = 1.0

    @property
    def n_runs(self) -> int:
        return self.x.shape[0]

    @property
    def n_steps(self) -> int:
        return self.x.shape[1]

    @staticmethod
    def concatenate(chunks: list[Trajectories]) -> Trajectories:
        """Join consecutive time chunks of the same runs."""
        first = chunks[0]
        join = {k: np.concatenate([getattr(c, k) for c in chunks], axis=1) for k in ("x", "y_true", "y", "u", "delay")}
        return Trajectories(**join, onset=first.onset, t0=first.t0, dt=first.dt)


def simulate_stream(
    plant: LinearPlant,
    controller: ProportionalController,
    schedule: DelaySchedule,
    n_runs: int,
    n_steps: int,
    seed: int,
    x0=None,
    *,
    first_run: int = 0,
    chunk_steps: int = 10_000,
    backend: str = "auto",
) -> Iterator[Trajectories]:
    """Yield the simulation in time chunks of ``chunk_steps``; memory stays bounded for long horizons.

    Parameters are those of :func:`simulate`, plus ``chunk_steps`` (> 0), the length of each chunk. The
    channel keeps only ``schedule.max_delay(n_steps) + 1`` samples per run.
    """
    if backend not in ("auto", "numpy"):
        raise ValueError(f"backend must be 'auto' or 'numpy', got {backend!r}")
    n_runs = integer("n_runs", n_runs, minimum=1)
    n_steps = integer("n_steps", n_steps, minimum=1)
    chunk_steps = integer("chunk_steps", chunk_steps, minimum=1)
    if not isinstance(plant, LinearPlant):
        raise ValueError(f"plant must be a LinearPlant, got {plant!r}")
    if not isinstance(schedule, DelaySchedule):
        raise ValueError(f"schedule must be a DelaySchedule, got {schedule!r}")
    controller.check_plant(plant)
    x = as_state("x0", PAPER_SPEED if x0 is None else x0, n_runs, plant.n_x)
    process = schedule.process(run_generators(seed, n_runs, first_run=first_run, stream="attack"), n_steps)
    rng_w = run_generators(seed, n_runs, first_run=first_run, stream="process")
    rng_v = run_generators(seed, n_runs, first_run=first_run, stream="measurement")
    channel = DelayChannel(n_runs, plant.n_y, min(schedule.max_delay(n_steps), n_steps))
    A_T, B_T, C_T = plant.A.T, plant.B.T, plant.C.T
    scalar_controller = controller.gain.ndim == 0 and controller.ref.size == 1
    fast = backend != "numpy" and plant.n_x == plant.n_u == plant.n_y == 1 and scalar_controller
    if fast:
        scalar = (plant.A[0, 0], plant.B[0, 0], plant.C[0, 0], float(controller.ref.reshape(-1)[0]),
                  float(controller.gain), controller.u_max)

    for t0 in range(0, n_steps, chunk_steps):
        n = min(chunk_steps, n_steps - t0)
        delay = process.take(n)
        w = stacked(rng_w, "standard_normal", (n, plant.n_x)) @ plant.Q_sqrt.T
        v = stacked(rng_v, "standard_normal", (n, plant.n_y)) @ plant.R_sqrt.T
        if fast and not controller.uses_delayed(t0 + n - 1):
            xs, ys_true, us = (np.empty((n_runs, n, 1)) for _ in range(3))
            x = open_loop_scalar(x[:, 0], w[..., 0], v[..., 0], *scalar, xs[..., 0], ys_true[..., 0], us[..., 0])
            x = x[:, None]
            yield Trajectories(xs, ys_true, channel.push_many(ys_true, delay), us, delay, process.onset, t0=t0,
                               dt=plant.dt)
            continue
        # reference loop, time-major: each step reads and writes contiguous (n_runs, dim) slices
        w, v = np.swapaxes(w, 0, 1), np.swapaxes(v, 0, 1)
        xs = np.empty((n, n_runs, plant.n_x))
        ys_true = np.empty((n, n_runs, plant.n_y))
        ys = np.empty((n, n_runs, plant.n_y))
        us = np.empty((n, n_runs, plant.n_u))
        pending = 0  # first step of this chunk not yet passed through the channel
        for k in range(n):
            xs[k] = x
            ys_true[k] = x @ C_T + v[k]
            if controller.uses_delayed(t0 + k):
                ys[pending : k + 1] = np.swapaxes(
                    channel.push_many(np.swapaxes(ys_true[pending : k + 1], 0, 1), delay[:, pending : k + 1]), 0, 1)
                pending = k + 1
            us[k] = controller.act(ys_true[k], ys[k], t0 + k)
            x = xs[k] @ A_T + us[k] @ B_T + w[k]
        ys[pending:] = np.swapaxes(channel.push_many(np.swapaxes(ys_true[pending:], 0, 1), delay[:, pending:]), 0, 1)
        yield Trajectories(*(np.ascontiguousarray(np.swapaxes(a, 0, 1)) for a in (xs, ys_true, ys, us)),
                           delay, process.onset, t0=t0, dt=plant.dt)


def simulate(
    plant: LinearPlant,
    controller: ProportionalController,
    schedule: DelaySchedule,
    n_runs: int,
    n_steps: int,
    seed: int,
    x0=None,
    *,
    first_run: int = 0,
    backend: str = "auto",
) -> Trajectories:
    """Simulate ``n_runs`` attacked runs of ``n_steps`` steps.

    Parameters
    ----------
    plant : the plant, e.g. :func:`delay_env.plant.cruise_control`.
    controller : the controller; open loop w.r.t. the attack unless ``closed_loop_from`` is set.
    schedule : the adversary's delay schedule (:mod:`delay_env.attacks`).
    n_runs : number of runs, >= 1.
    n_steps : horizon in steps, >= 1.
    seed : experiment seed (non-negative integer).
    x0 : true initial state: scalar, (n_x,), (n_runs,) if n_x = 1, or (n_runs, n_x); default 60 (km/h).
    first_run : global index of the first run, to split a large experiment into batches.
    backend : "auto" (compiled open-loop rollout for scalar plants, numpy otherwise) or "numpy" (the
        readable reference loop); both give the same numbers.
    """
    stream = simulate_stream(plant, controller, schedule, n_runs, n_steps, seed, x0, first_run=first_run,
                             chunk_steps=n_steps, backend=backend)
    return next(stream)  # a single chunk
