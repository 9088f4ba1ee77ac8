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


@pytest.mark.parametrize("human, noise_after_channel", [(True, True), (True, False), (False, True)])
@pytest.mark.parametrize("closed_loop_from", [None, 40])
def test_compiled_core_equals_numpy_core_realistic(human, noise_after_channel, closed_loop_from):
    """The realistic family's options (human driver, noise after the channel): one generator per run (the
    environments' layout), both step orders, restarts, across a noise block."""
    from delay_env import HumanDriver

    n = 5
    controller = (HumanDriver(closed_loop_from=closed_loop_from) if human
                  else ProportionalController(closed_loop_from=closed_loop_from))
    cores = [LoopCore(cruise_control(), controller, n, 12, backend=b, noise_after_channel=noise_after_channel)
             for b in ("auto", "numpy")]
    assert cores[0].compiled and not cores[1].compiled
    for core in cores:
        core.reset_runs(np.arange(n), [np.random.default_rng(i) for i in range(n)], np.full((n, 1), 60.0))
    rng = np.random.default_rng(0)
    for k in range(NOISE_BLOCK + 300):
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
        for name in ("state", "clock", "perceived", "_bias", "_hist", "_clean"):
            np.testing.assert_array_equal(getattr(cores[0], name), getattr(cores[1], name), err_msg=name)
    if human:
        assert np.abs(cores[0].perceived - cores[0].y_true).max() > 0.1  # the driver does not see the sensor


def test_core_rejects_a_non_boolean_noise_option():
    with pytest.raises(ValueError, match="noise_after_channel"):
        LoopCore(cruise_control(), ProportionalController(), 2, 3, noise_after_channel="yes")


@pytest.mark.parametrize("name", ["longitudinal_vehicle", "dc_motor", "quadruple_tank", "inverted_pendulum"])
@pytest.mark.parametrize("family", ["paper", "realistic"])
def test_vector_kernel_equals_numpy_core(name, family):
    """Vector plants (delay_env/core_numba_nd.py): both step orders, restarts, across a noise block; bit for bit
    (both sum every matrix product in the same order, on every CPU)."""
    from delay_env import PLANTS

    model = PLANTS[name]()
    n = 5
    cores = [LoopCore(model.plant, model.controller(family, 40), n, 12, backend=b,
                      noise_after_channel=family == "realistic") for b in ("auto", "numpy")]
    assert cores[0].compiled_nd and not cores[1].compiled_nd and not cores[1].compiled
    for core in cores:
        core.reset_runs(np.arange(n), [np.random.default_rng(i) for i in range(n)], np.tile(model.x0, (n, 1)))
    rng = np.random.default_rng(0)
    for k in range(NOISE_BLOCK + 300):
        delay = rng.integers(0, 4, size=n)  # below every plant's destabilising delay
        active = rng.random(n) > 0.02
        for core in cores:
            if k % 2:
                core.step(delay, active)
            else:
                core.move_and_deliver(delay, active)
        restart = np.flatnonzero(~active)
        for core in cores:
            core.reset_runs(restart, [core.rngs[r] for r in restart], np.tile(model.x0, (restart.size, 1)))
        np.testing.assert_array_equal(cores[0].clock, cores[1].clock)
        for attribute in ("state", "perceived", "_bias", "_clean"):
            np.testing.assert_array_equal(getattr(cores[0], attribute), getattr(cores[1], attribute),
                                          err_msg=attribute)
    assert np.isfinite(cores[0].state).all() and np.ptp(cores[0].state[:, : model.plant.n_x]) > 0
    # the records of run() too
    for core in cores:
        core.reset_runs(np.arange(n), [np.random.default_rng(10 + i) for i in range(n)], np.tile(model.x0, (n, 1)))
    delays = rng.integers(0, 3, size=(n, 1)).repeat(400, axis=1)
    records = [core.run(delays) for core in cores]
    for compiled, reference in zip(*records, strict=True):
        np.testing.assert_array_equal(compiled, reference)


def test_a_subclass_that_overrides_act_runs_on_the_numpy_path():
    class Bang(ProportionalController):
        def act(self, y_true, y_delayed, t, *, delayed=None):
            return np.full((y_true.shape[0], 1), 1.0)

    core = LoopCore(cruise_control(), Bang(), 2, 3)
    assert not core.compiled
    core.reset_runs(np.arange(2), [np.random.default_rng(0), np.random.default_rng(1)], np.full((2, 1), 60.0))
    core.step(np.array([0, 0]))
    np.testing.assert_array_equal(core.u, 1.0)
