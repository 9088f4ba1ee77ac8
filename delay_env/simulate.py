"""Batched simulation of plant + controller + attacked channel, vectorised over runs.

Per step ``t``: ``y_true_t = C x_t + v_t``; ``y_t = y_true[t - delta_t]`` (channel; with
``noise_after_channel``, ``y_t = C x_{t - delta_t} + v_t``); ``u_t`` from the controller (the paper's
:class:`~delay_env.plant.ProportionalController` or a :class:`~delay_env.plant.HumanDriver`);
``x_{t+1} = A x_t + B u_t + w_t`` -- the steps of :class:`delay_env.core.LoopCore`, which the environments
use too. Run ``r`` of seed ``s`` draws its noise and attack from its own streams, so results do not depend
on how runs are batched (``first_run``) or how time is chunked (:func:`simulate_stream`).

The two scenario families of the benchmark are two settings of the same call: ``paper`` =
``ProportionalController()``, ``noise_after_channel=False`` (the literal model of the paper's Sec. VI);
``realistic`` = ``HumanDriver()``, ``noise_after_channel=True`` (``docs/driver_model.md``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from delay_env.attacks import DelaySchedule
from delay_env.core import BACKENDS, LoopCore
from delay_env.plant import PAPER_SPEED, LinearPlant, ProportionalController, as_state
from delay_env.population import LoopPopulation
from delay_env.random import run_generators
from delay_env.validation import integer, non_finite_at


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
    loops : each run's drawn loop parameters ((n_runs,) arrays: the factors of
        :data:`delay_env.population.PARAMETERS` and ``lag_steps``), or None when every run has the nominal loop.
    """

    x: np.ndarray
    y_true: np.ndarray
    y: np.ndarray
    u: np.ndarray
    delay: np.ndarray
    onset: np.ndarray
    t0: int = 0
    dt: float = 1.0
    loops: dict[str, np.ndarray] | None = None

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
        return Trajectories(**join, onset=first.onset, t0=first.t0, dt=first.dt, loops=first.loops)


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
    noise_after_channel: bool = False,
    population: LoopPopulation | None = None,
) -> Iterator[Trajectories]:
    """Yield the simulation in time chunks of ``chunk_steps``; memory stays bounded for long horizons.

    Parameters are those of :func:`simulate`, plus ``chunk_steps`` (> 0), the length of each chunk. The
    channel keeps only ``schedule.max_delay(n_steps) + 1`` samples per run.

    Raises ValueError naming the run and the step as soon as a chunk holds a non-finite state or
    measurement (an unstable loop diverged; checked once per chunk).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    n_runs = integer("n_runs", n_runs, minimum=1)
    n_steps = integer("n_steps", n_steps, minimum=1)
    chunk_steps = integer("chunk_steps", chunk_steps, minimum=1)
    if not isinstance(plant, LinearPlant):
        raise ValueError(f"plant must be a LinearPlant, got {plant!r}")
    if not isinstance(schedule, DelaySchedule):
        raise ValueError(f"schedule must be a DelaySchedule, got {schedule!r}")
    if not all(callable(getattr(controller, name, None)) for name in ("act", "check_plant", "uses_delayed")):
        raise ValueError(f"controller must have act(), check_plant() and uses_delayed() (e.g. a "
                         f"ProportionalController or HumanDriver), got {controller!r}")
    if not isinstance(noise_after_channel, bool | np.bool_):
        raise ValueError(f"noise_after_channel must be True or False, got {noise_after_channel!r}")
    if population is not None and not isinstance(population, LoopPopulation):
        raise ValueError(f"population must be a LoopPopulation or None, got {population!r}")
    controller.check_plant(plant)
    x0 = as_state("x0", PAPER_SPEED if x0 is None else x0, n_runs, plant.n_x)
    process = schedule.process(run_generators(seed, n_runs, first_run=first_run, stream="attack"), n_steps)
    streams = zip(run_generators(seed, n_runs, first_run=first_run, stream="process"),
                  run_generators(seed, n_runs, first_run=first_run, stream="measurement"), strict=True)
    core = LoopCore(plant, controller, n_runs, min(schedule.max_delay(n_steps), n_steps), backend=backend,
                    noise_after_channel=bool(noise_after_channel))
    loops, drawn = None, None
    if population is not None:  # draw_loops names a controller that is not a HumanDriver
        loops, drawn = population.draw_loops(plant, controller,  # type: ignore[arg-type]
                                             run_generators(seed, n_runs, first_run=first_run, stream="population"))
    core.reset_runs(np.arange(n_runs), list(streams), x0, loops=loops)
    for t0 in range(0, n_steps, chunk_steps):
        n = min(chunk_steps, n_steps - t0)
        delay = process.take(n)
        with np.errstate(over="ignore", invalid="ignore"):  # a divergence is reported just below
            xs, ys_true, ys, us = core.run(delay)
        _check_diverged(plant, xs, ys_true, seed=seed, first_run=first_run, t0=t0)
        yield Trajectories(xs, ys_true, ys, us, delay, process.onset, t0=t0, dt=plant.dt, loops=drawn)


def _check_diverged(plant: LinearPlant, xs: np.ndarray, ys_true: np.ndarray, *, seed: int, first_run: int,
                    t0: int) -> None:
    """Raise if a run of the chunk reached a non-finite state or measurement (one sum per array when all
    are finite)."""
    for name, array in (("state x", xs), ("measurement y_true", ys_true)):
        where = non_finite_at(array)
        if where is not None:
            r, k = where[0], where[1]
            raise ValueError(f"run {first_run + r} (seed {seed}) diverged: its {name} is {array[where]} at step "
                             f"{t0 + k}; the loop is unstable (plant A = {plant.A.tolist()}), so the simulation "
                             "stops instead of returning inf/NaN")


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
    noise_after_channel: bool = False,
    population: LoopPopulation | None = None,
) -> Trajectories:
    """Simulate ``n_runs`` attacked runs of ``n_steps`` steps.

    Parameters
    ----------
    plant : the plant, e.g. :func:`delay_env.plant.cruise_control`.
    controller : the paper's :class:`~delay_env.plant.ProportionalController` (acts on the undelayed
        measurement) or a :class:`~delay_env.plant.HumanDriver` (acts on his lagged, noisy perception of the
        true output; his perception noise comes from the measurement stream, after each block of sensor
        noise); open loop w.r.t. the attack unless ``closed_loop_from`` is set.
    schedule : the adversary's delay schedule (:mod:`delay_env.attacks`).
    n_runs : number of runs, >= 1.
    n_steps : horizon in steps, >= 1.
    seed : experiment seed (non-negative integer).
    x0 : true initial state: scalar, (n_x,), (n_runs,) if n_x = 1, or (n_runs, n_x); default 60 (km/h).
    first_run : global index of the first run, to split a large experiment into batches.
    backend : "auto" (the core's compiled step for plants up to n_x = 6, n_y = n_u = 4, numpy otherwise),
        "numpy" (the readable reference) or "nd" (the vector plants' kernel, scalar plants too); the same
        numbers, bit for bit.
    noise_after_channel : False (the paper): the channel delays the sensor reading, ``y_t = y_true[t -
        delta_t]``, so a delay re-sends earlier readings bit for bit; True (the realistic family): the
        channel delays the noise-free output and fresh sensor noise is added at delivery, ``y_t = C x_{t -
        delta_t} + v_t`` (``y_true_t = C x_t + v_t`` is then what would have been delivered without attack).
    population : None (every run is the loop of ``plant`` and ``controller``) or a
        :class:`~delay_env.population.LoopPopulation` around them (``controller`` a
        :class:`~delay_env.plant.HumanDriver`): each run draws its own true plant and operator from the
        ``"population"`` stream; ``Trajectories.loops`` holds the drawn values.
    """
    stream = simulate_stream(plant, controller, schedule, n_runs, n_steps, seed, x0, first_run=first_run,
                             chunk_steps=n_steps, backend=backend, noise_after_channel=noise_after_channel,
                             population=population)
    return next(stream)  # a single chunk
