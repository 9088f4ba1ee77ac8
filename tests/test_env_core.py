"""The environments' compiled physics equals the readable numpy path, resets and closed loop included."""

import numpy as np
import pytest

from delay_env import ProportionalController, cruise_control
from delay_env.core import NOISE_BLOCK, LoopCore


@pytest.mark.parametrize("closed_loop_from", [None, 40])
def test_compiled_core_equals_numpy_core(closed_loop_from):
    n = 5
    cores = [LoopCore(cruise_control(), ProportionalController(closed_loop_from=closed_loop_from), n, 12,
                      backend=b) for b in ("auto", "numpy")]
    assert cores[0].compiled and not cores[1].compiled
    for core in cores:
        core.reset_runs(np.arange(n), [np.random.default_rng(i) for i in range(n)], np.full((n, 1), 60.0))
    rng = np.random.default_rng(0)
    for k in range(NOISE_BLOCK + 300):  # crosses a noise block
        delay = rng.integers(0, 13, size=n)
        active = rng.random(n) > 0.02
        for core in cores:
            if k % 2:
                core.step(delay, active)
            else:
                core.move_and_deliver(delay, active)
        restart = np.flatnonzero(~active)
        for core in cores:
            core.reset_runs(restart, [core.rngs[r] for r in restart], np.full((restart.size, 1), 55.0))
        np.testing.assert_array_equal(cores[0].state, cores[1].state)
        np.testing.assert_array_equal(cores[0].clock, cores[1].clock)


def test_core_rejects_delays_beyond_capacity():
    core = LoopCore(cruise_control(), ProportionalController(), 2, 3)
    core.reset_runs(np.arange(2), [np.random.default_rng(0), np.random.default_rng(1)], np.full((2, 1), 60.0))
    for _ in range(5):
        core.step(np.array([1, 1]))
    with pytest.raises(ValueError, match="capacity"):
        core.step(np.array([1, 4]))
