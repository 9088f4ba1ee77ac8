"""The compiled kernels of the baselines and sentinels (detectors/baselines_numba.py) give the numbers of
their numpy references: random data, simulated attacks, chunked batches, streaming, restarts, errors."""

import numpy as np
import pytest

from delay_env import PLANTS, ProportionalController, RampDelay, StepDelay, cruise_control, simulate
from detectors import (
    ChiSquareDetector,
    CUSUMDetector,
    ExactRepeatSentinel,
    GLRDelayDetector,
    InputInversionSentinel,
    MultipleHypothesisDetector,
    ShiryaevDelayDetector,
)
from detectors import baselines_numba as nb

PLANT = cruise_control()
FACTORIES = {
    "chi2": lambda **kw: ChiSquareDetector(PLANT, window=7, **kw),
    "cusum": lambda **kw: CUSUMDetector(PLANT, drift=0.3, **kw),
    "mht": lambda **kw: MultipleHypothesisDetector(PLANT, max_delay=6, pi0=0.7, **kw),
    "shiryaev": lambda **kw: ShiryaevDelayDetector(PLANT, max_delay=5, rho=0.02, **kw),
    "glr": lambda **kw: GLRDelayDetector(PLANT, max_delay=4, **kw),
    "sentinel-input": lambda **kw: InputInversionSentinel(PLANT, **kw),
    "sentinel-repeat": lambda **kw: ExactRepeatSentinel(PLANT, window=5, **kw),
}


def close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


@pytest.fixture(scope="module")
def simulated():
    step = simulate(PLANT, ProportionalController(), StepDelay(delay=3, start=(30, 250)), 8, 400, seed=9)
    ramp = simulate(PLANT, ProportionalController(), RampDelay(initial=1, final=8, steps_per_increment=20,
                                                               start=(30, 150)), 8, 400, seed=10)
    return [(t.u[..., 0], t.y[..., 0], t.x[:, 0, 0]) for t in (step, ramp)]


@pytest.mark.parametrize("name", FACTORIES)
def test_compiled_equals_numpy_on_random_and_simulated_data(name, simulated):
    rng = np.random.default_rng(0)
    u = rng.normal(0.0, 2.0, (5, 150))
    y = 60.0 + rng.normal(0.0, 1.5, (5, 150))
    y[:, 40:45] = y[:, 30:35]  # some repeats
    u[:, 60:70] = np.clip(60.0 - y[:, 60:70], -5, 5)  # stretches where the driver inverts
    data = [(u, y, None), (u, y, 61.0 + rng.normal(size=5))] + [(a, b, x0) for a, b, x0 in simulated]
    data += [(a, b, None) for a, b, _ in simulated]
    for u_, y_, x0 in data:
        compiled = FACTORIES[name]()
        assert compiled.backend == "numba"
        reference = FACTORIES[name](backend="numpy")
        got, want = compiled.run(u_, y_, x0=x0), reference.run(u_, y_, x0=x0)
        close(got.statistic, want.statistic)
        np.testing.assert_array_equal(got.alarm, compiled.alarm_from(got.statistic))


@pytest.mark.parametrize("name", FACTORIES)
def test_compiled_batch_stream_chunks_and_restarts_agree(name, simulated):
    u, y, x0 = simulated[0]
    det = FACTORIES[name]()
    whole = det.run(u, y, x0=x0).statistic
    det.reset(8, x0=x0)  # chunked step_many: the same numbers bit for bit
    parts = [det.step_many(np.concatenate([[[0.0]] * 8, u[:, :-1]], axis=1)[:, a:b], y[:, a:b])
             for a, b in ((0, 1), (1, 170), (170, 400))]
    np.testing.assert_array_equal(np.concatenate(parts, axis=1), whole)
    for n_runs in (8, nb.PARALLEL_RUNS + 4):  # serial and threaded streaming kernels
        reps = -(-n_runs // 8)
        uu, yy, xx = np.tile(u, (reps, 1))[:n_runs], np.tile(y, (reps, 1))[:n_runs], np.tile(x0, reps)[:n_runs]
        det.reset(n_runs, x0=xx)
        stream = np.stack([det.update(uu[:, t - 1] if t else None, yy[:, t])[0] for t in range(60)], axis=1)
        np.testing.assert_array_equal(stream, np.tile(whole[:, :60], (reps, 1))[:n_runs])
    # run 1 restarts at step 137 with run 2's data from its start; the other runs are untouched
    k = 137
    for backend in ("numba", "numpy"):
        det = FACTORIES[name](backend=backend)
        det.reset(2, x0=x0[:2])
        stats = []
        for t in range(300):
            if t == k:
                det.reset_runs(np.array([False, True]), x0=[x0[2]])
            src, tt = (1, t) if t < k else (2, t - k)
            u_prev = np.array([u[0, t - 1] if t else 0.0, u[src, tt - 1] if tt else 0.0])
            stats.append(det.update(u_prev, np.array([y[0, t], y[src, tt]]))[0])
        stats = np.stack(stats, axis=1)
        close(stats[0], whole[0, :300])
        close(stats[1, :k], whole[1, :k])
        close(stats[1, k:], FACTORIES[name]().run(u[2:3], y[2:3], x0=x0[2:3]).statistic[0, : 300 - k])


@pytest.mark.parametrize("name", ["chi2", "cusum", "mht", "shiryaev", "glr"])
def test_compiled_and_numpy_report_the_same_overflow(name, simulated):
    u, y, _ = simulated[0]
    messages = []
    for backend in ("numba", "numpy"):
        with pytest.raises(ValueError, match=r"statistic is (nan|inf) at run 0, time \d+ although") as info:
            FACTORIES[name](backend=backend).run(u[:3, :40], y[:3, :40] * 1e155)
        messages.append(str(info.value).split(" although")[0])
    assert messages[0] == messages[1]


@pytest.mark.parametrize("name", FACTORIES)
def test_compiled_edge_cases(name):
    det = FACTORIES[name]()
    result = det.run(np.zeros((3, 0)), np.zeros((3, 0)))
    assert result.statistic.shape == result.alarm.shape == (3, 0)
    with pytest.raises(ValueError, match="call reset"):
        FACTORIES[name]().update(None, np.zeros(2))
    with pytest.raises(ValueError, match="call reset"):
        FACTORIES[name]().reset_runs([0])
    det.reset(2)
    with pytest.raises(ValueError, match="y has 3 runs"):
        det.step_many(np.zeros((3, 4)), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="x0"):
        det.reset(2, x0=[1.0, np.nan])
    stat, alarm = det.update(None, np.array([60.0, 61.0]))
    assert stat.shape == alarm.shape == (2,) and stat.dtype == float and alarm.dtype == bool
    assert np.allclose(stat, det.initial_statistic)


# --------------------------------------------------------------------- vector plants (baselines_numba_nd)
BASELINES = {"chi2": lambda plant, **kw: ChiSquareDetector(plant, window=7, **kw),
             "cusum": lambda plant, **kw: CUSUMDetector(plant, drift=0.3, **kw),
             "mht": lambda plant, **kw: MultipleHypothesisDetector(plant, max_delay=6, pi0=0.7, **kw),
             "shiryaev": lambda plant, **kw: ShiryaevDelayDetector(plant, max_delay=5, rho=0.02, **kw),
             "glr": lambda plant, **kw: GLRDelayDetector(plant, max_delay=4, **kw)}
VECTOR_PLANTS = [name for name in PLANTS if name != "car"]


@pytest.fixture(scope="module")
def zoo():
    runs = {}
    for name in VECTOR_PLANTS:
        model = PLANTS[name]()
        traj = simulate(model.plant, model.controller("realistic"), StepDelay(3, (60, 250)), 6, 400, 4, x0=model.x0,
                        noise_after_channel=True)
        runs[name] = (model.plant, traj.u, traj.y, traj.x[:, 0])
    return runs


@pytest.mark.parametrize("plant_name", VECTOR_PLANTS)
@pytest.mark.parametrize("name", BASELINES)
def test_vector_kernels_equal_numpy_and_agree_in_every_mode(zoo, plant_name, name):
    plant, u, y, x0 = zoo[plant_name]
    det = BASELINES[name](plant)
    assert det.backend == "numba" and det._nd
    for start in (None, x0):
        compiled = det.run(u, y, x0=start).statistic
        reference = BASELINES[name](plant, backend="numpy").run(u, y, x0=start).statistic
        np.testing.assert_allclose(compiled, reference, rtol=1e-10, atol=1e-10)
    assert np.ptp(compiled) > 0.1  # the statistic moved: not a vacuous comparison
    det.reset(6, x0=x0)
    stream = np.stack([det.update(u[:, t - 1] if t else None, y[:, t])[0] for t in range(y.shape[1])], axis=1)
    np.testing.assert_array_equal(stream, compiled)
    det.reset(6, x0=x0)
    u_prev = np.concatenate([np.zeros_like(u[:, :1]), u[:, :-1]], axis=1)
    parts = [det.step_many(u_prev[:, a:b], y[:, a:b]) for a, b in ((0, 1), (1, 170), (170, 400))]
    np.testing.assert_array_equal(np.concatenate(parts, axis=1), compiled)
    np.testing.assert_array_equal(BASELINES[name](plant).run(u[2:4], y[2:4], x0=x0[2:4]).statistic, compiled[2:4])
    # run 1 restarts at step 137 with run 2's data from its start; run 0 is untouched
    k = 137
    det.reset(2, x0=x0[:2])
    stats = []
    for t in range(300):
        if t == k:
            det.reset_runs(np.array([False, True]), x0=x0[2:3])
        src, tt = (1, t) if t < k else (2, t - k)
        previous = np.stack([u[0, t - 1] if t else np.zeros(plant.n_u), u[src, tt - 1] if tt else np.zeros(plant.n_u)])
        stats.append(det.update(previous, np.stack([y[0, t], y[src, tt]]))[0])
    stats = np.stack(stats, axis=1)
    np.testing.assert_array_equal(stats[0], compiled[0, :300])
    np.testing.assert_array_equal(stats[1, k:], compiled[2, : 300 - k])


def test_vector_kernels_name_the_dimensions_they_serve():
    from delay_env import LinearPlant

    big = LinearPlant(A=np.eye(7) * 0.9, B=np.ones((7, 1)), C=np.eye(7)[:2], Q=np.eye(7), R=np.eye(2))
    assert GLRDelayDetector(big).backend == "numpy"
    with pytest.raises(ValueError, match="needs n_x <= 6, n_y <= 4, n_u <= 4, got n_x=7"):
        CUSUMDetector(big, backend="numba")
    with pytest.raises(ValueError, match="needs a scalar plant"):
        ExactRepeatSentinel(PLANTS["quadruple_tank"]().plant, backend="numba")
