"""Per-run restarts (vector environments): a restarted run equals a fresh run, the others are untouched."""

import numpy as np
import pytest

from delay_env import ProportionalController, StepDelay, cruise_control, simulate
from detectors import (
    ChiSquareDetector,
    CUSUMDetector,
    IMMDelayDetector,
    MultipleHypothesisDetector,
    ShiryaevDelayDetector,
)

PLANT = cruise_control()
FACTORIES = {
    "imm-numba": lambda: IMMDelayDetector(PLANT),
    "imm-numpy": lambda: IMMDelayDetector(PLANT, backend="numpy"),
    "imm-time-varying": lambda: IMMDelayDetector(PLANT, covariance="time_varying"),
    "chi2": lambda: ChiSquareDetector(PLANT),
    "cusum": lambda: CUSUMDetector(PLANT),
    "mht": lambda: MultipleHypothesisDetector(PLANT),
    "shiryaev": lambda: ShiryaevDelayDetector(PLANT),
}


@pytest.mark.parametrize("name", FACTORIES)
def test_restarted_run_equals_a_fresh_run(name):
    traj = simulate(PLANT, ProportionalController(), StepDelay(delay=3, start=120), 3, 300, seed=8)
    u, y = traj.u[..., 0], traj.y[..., 0]
    k = 137  # run 1 restarts at step k with run 2's data from its start
    det = FACTORIES[name]()
    det.reset(2)
    stats = []
    for t in range(300):
        if t == k:
            det.reset_runs(np.array([False, True]), x0=[y[2, 0]])
        src = 1 if t < k else 2
        tt = t if t < k else t - k
        u_prev = np.array([u[0, t - 1] if t else 0.0, u[src, tt - 1] if tt else 0.0])
        stats.append(det.update(u_prev, np.array([y[0, t], y[src, tt]]))[0])
    stats = np.stack(stats, axis=1)
    whole = FACTORIES[name]().run(u, y).statistic
    fresh = FACTORIES[name]().run(u[2:3], y[2:3], x0=[y[2, 0]]).statistic
    np.testing.assert_allclose(stats[0], whole[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(stats[1, :k], whole[1, :k], rtol=0, atol=1e-12)
    np.testing.assert_allclose(stats[1, k:], fresh[0, : 300 - k], rtol=0, atol=1e-12)
