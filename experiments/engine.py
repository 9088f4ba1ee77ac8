"""Monte Carlo engine: any detector of the protocol on any schedule, many runs, chunked.

Runs are processed in chunks of ``chunk_runs`` (bounding memory) and time in chunks of ``chunk_steps``;
a run chunk stops early once every run in it has alarmed (its metrics are then complete). Run ``r`` of
seed ``s`` draws its noise and attack from its own streams, so the results do not depend on the chunk
sizes. A progress bar shows the run chunks.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tqdm.auto import tqdm

from delay_env import DelaySchedule, LinearPlant, ProportionalController, simulate_stream
from delay_env.arguments import progress_disabled
from delay_env.plant import PAPER_SPEED, as_state
from delay_env.validation import integer
from detectors.base import Detector, shift_inputs
from detectors.metrics import DetectionMetrics, evaluate


def monte_carlo(
    plant: LinearPlant,
    controller: ProportionalController,
    schedule: DelaySchedule,
    make_detector: Callable[[], Detector],
    *,
    n_runs: int,
    n_steps: int,
    seed: int,
    chunk_runs: int = 1000,
    chunk_steps: int = 500,
    stop_when_all_alarmed: bool = True,
    true_initial_estimate: bool = True,
    keep_statistic: bool = False,
    ignore_alarms_before: int = 0,
    noise_after_channel: bool = False,
    progress: bool = True,
    description: str = "runs",
) -> tuple[DetectionMetrics, np.ndarray, np.ndarray, np.ndarray | None]:
    """Simulate, detect and evaluate.

    Parameters
    ----------
    plant, controller, schedule : the scenario.
    make_detector : builds a fresh detector (called once).
    n_runs, n_steps, seed : Monte Carlo size, horizon in steps, experiment seed.
    chunk_runs, chunk_steps : chunk sizes (bound memory; they do not change the numbers).
    stop_when_all_alarmed : stop a run chunk once all its runs have alarmed.
    true_initial_estimate : give the detector the true ``x_0`` (the paper: "the initial estimates are the
        true state"); otherwise it uses its default (least squares from ``y_0``).
    keep_statistic : also return the statistic (n_runs, n_steps), NaN where not simulated.
    ignore_alarms_before : burn-in: alarms before this step are ignored and those steps are left out of
        the per-step false-alarm rate.
    noise_after_channel : the sensor noise is added after the delay channel (``delay_env.simulate``).
    progress : show a progress bar.

    Returns
    -------
    metrics, first alarm step per run (``n_steps`` if none), onset per run, statistic or None.
    """
    n_runs = integer("n_runs", n_runs, minimum=1)
    n_steps = integer("n_steps", n_steps, minimum=1)
    chunk_runs = integer("chunk_runs", chunk_runs, minimum=1)
    detector = make_detector()
    alarm = np.zeros((n_runs, n_steps), dtype=bool)
    statistic = np.full((n_runs, n_steps), np.nan) if keep_statistic else None
    onset = np.empty(n_runs, dtype=np.int64)
    observed = np.empty(n_runs, dtype=np.int64)
    for first in tqdm(range(0, n_runs, chunk_runs), desc=description, disable=progress_disabled(progress), unit="chunk",
                      leave=False):
        runs = slice(first, min(first + chunk_runs, n_runs))
        n = runs.stop - runs.start
        x0 = as_state("x0", PAPER_SPEED, n, plant.n_x)
        detector.reset(n, x0 if true_initial_estimate else None)
        u_before = None
        done = 0
        for chunk in simulate_stream(plant, controller, schedule, n, n_steps, seed, x0, first_run=first,
                                     chunk_steps=chunk_steps, noise_after_channel=noise_after_channel):
            stat = detector.step_many(shift_inputs(chunk.u, u_before), chunk.y)
            u_before = chunk.u[:, -1]
            steps = slice(chunk.t0, chunk.t0 + chunk.n_steps)
            alarm[runs, steps] = detector.alarm_from(stat)
            if statistic is not None:
                statistic[runs, steps] = stat
            onset[runs] = chunk.onset
            done = steps.stop
            # stop once every run has alarmed and every pre-onset window is complete (so the per-step
            # false-alarm rate does not depend on the chunking)
            if (stop_when_all_alarmed and done >= chunk.onset.max()
                    and alarm[runs, ignore_alarms_before:done].any(axis=1).all()):
                break
        observed[runs] = done
    metrics = evaluate(alarm, onset, plant.dt, horizon=n_steps, observed=observed, counted_from=ignore_alarms_before)
    alarm[:, :ignore_alarms_before] = False
    tau = np.where(alarm.any(axis=1), alarm.argmax(axis=1), n_steps)
    return metrics, tau, onset, statistic
