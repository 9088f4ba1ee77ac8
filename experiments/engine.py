"""Monte Carlo engine: any detector of the protocol on any schedule, many runs, chunked over runs.

Run ``r`` of seed ``s`` draws its noise and attack from its own streams, so the metrics do not depend on
``chunk_runs``. Memory is bounded by ``chunk_runs x n_steps``. A progress bar shows the chunks.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tqdm.auto import tqdm

from delay_env import DelaySchedule, LinearPlant, ProportionalController, simulate
from delay_env._checks import integer
from detectors.base import Detector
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
    true_initial_estimate: bool = True,
    progress: bool = True,
    description: str = "runs",
) -> tuple[DetectionMetrics, np.ndarray, np.ndarray]:
    """Simulate, detect and evaluate.

    Parameters
    ----------
    plant, controller, schedule : the scenario.
    make_detector : builds a fresh detector (called once).
    n_runs, n_steps, seed : Monte Carlo size, horizon in steps, experiment seed.
    chunk_runs : runs simulated and detected at once (bounds memory; does not change the numbers).
    true_initial_estimate : give the detector the true ``x_0`` (the paper: "the initial estimates are the
        true state"); otherwise it uses its default (least squares from ``y_0``).
    progress : show a progress bar.

    Returns
    -------
    metrics, first alarm step per run (``n_steps`` if none), onset per run.
    """
    n_runs = integer("n_runs", n_runs, minimum=1)
    chunk_runs = integer("chunk_runs", chunk_runs, minimum=1)
    detector = make_detector()
    alarms, onsets = [], []
    starts = range(0, n_runs, chunk_runs)
    for first in tqdm(starts, desc=description, disable=not progress, unit="chunk", leave=False):
        n = min(chunk_runs, n_runs - first)
        traj = simulate(plant, controller, schedule, n, n_steps, seed, first_run=first)
        x0 = traj.x[:, 0] if true_initial_estimate else None
        alarms.append(detector.run(traj.u, traj.y, x0=x0).alarm)
        onsets.append(traj.onset)
    alarm = np.concatenate(alarms)
    onset = np.concatenate(onsets)
    tau = np.where(alarm.any(axis=1), alarm.argmax(axis=1), n_steps)
    return evaluate(alarm, onset, plant.dt), tau, onset
