import numpy as np
import pytest

from delay_env import PLANTS, LinearPlant, NoAttack, ProportionalController, StepDelay, cruise_control, simulate
from detectors import IMMDelayDetector, parsimonious_transition_matrix

PLANT = cruise_control()


@pytest.fixture(scope="module")
def attacked():
    traj = simulate(PLANT, ProportionalController(), StepDelay(delay=3, start=(300, 500)), 6, 800, seed=3)
    return traj.u[..., 0], traj.y[..., 0], traj


def test_contract_shapes_and_prior_held_until_buffer_full(attacked):
    u, y, _ = attacked
    det = IMMDelayDetector(PLANT, max_delay=10, p1=0.99, pi0=0.9, threshold=0.4)
    res = det.run(u, y)
    assert res.statistic.shape == res.alarm.shape == y.shape
    assert res.alarm.dtype == bool
    np.testing.assert_array_equal(res.statistic[:, :11], 0.9)  # t <= N: the prior
    assert np.all(res.statistic[:, 11] != 0.9)  # first update at t = N + 1
    np.testing.assert_array_equal(res.alarm, res.statistic <= 0.4)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_streaming_equals_batch_bit_for_bit(attacked, backend):
    u, y, traj = attacked
    det = IMMDelayDetector(PLANT, backend=backend)
    batch = det.run(u, y, x0=traj.x[:, 0, 0])
    det.reset(u.shape[0], x0=traj.x[:, 0, 0])
    stream = np.stack([det.update(None if t == 0 else u[:, t - 1], y[:, t])[0] for t in range(y.shape[1])], axis=1)
    np.testing.assert_array_equal(stream, batch.statistic)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_structured_O_N_path_equals_general_O_N2_path(attacked, backend):
    u, y, _ = attacked
    fast = IMMDelayDetector(PLANT, backend=backend, mixing="structured").run(u, y)
    general = IMMDelayDetector(PLANT, backend=backend, mixing="general").run(u, y)
    np.testing.assert_allclose(fast.log_statistic, general.log_statistic, rtol=0, atol=1e-10)
    user = IMMDelayDetector(PLANT, backend=backend, transition=parsimonious_transition_matrix(10, 0.99, 0.9))
    np.testing.assert_allclose(user.run(u, y).log_statistic, general.log_statistic, rtol=0, atol=1e-12)


def test_compiled_kernel_equals_numpy_reference(attacked):
    u, y, _ = attacked
    for mixing in ("structured", "general"):
        numba = IMMDelayDetector(PLANT, p1=0.7, pi0=0.8, backend="numba", mixing=mixing).run(u, y)
        ref = IMMDelayDetector(PLANT, p1=0.7, pi0=0.8, backend="numpy", mixing=mixing).run(u, y)
        np.testing.assert_allclose(numba.log_statistic, ref.log_statistic, rtol=0, atol=1e-10)


def test_probabilities_sum_to_one_and_the_attack_lowers_the_statistic(attacked):
    u, y, traj = attacked
    det = IMMDelayDetector(PLANT, p1=0.1, backend="numpy")
    det.reset(u.shape[0])
    stats = []
    for t in range(y.shape[1]):
        stat, alarm = det.update(None if t == 0 else u[:, t - 1], y[:, t])
        probs = det.mode_probabilities
        np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-12)
        np.testing.assert_array_equal(probs[:, 0], stat)
        np.testing.assert_array_equal(alarm, stat <= 0.4)
        stats.append(stat)
    stats = np.stack(stats, axis=1)
    t = np.arange(y.shape[1])[None, :]
    before = (t > 20) & (t < traj.onset[:, None])
    after = t >= traj.onset[:, None] + 10 + 30
    assert stats[before].mean() > 0.85 and stats[after].mean() < 0.5
    # the paper's p1 = 0.99 forgets fast; still, alarms are far more frequent under attack
    alarm = IMMDelayDetector(PLANT).run(u, y).alarm
    assert alarm[after].mean() > 2 * alarm[before].mean()


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_uninformative_observations_converge_to_pi0(backend):
    # constant measurements and zero input: every mode sees the same data, all likelihoods are equal, so
    # pi^0 follows the lumped chain pi' = p1 + (1 - p0 - p1) pi towards its stationary value pi0.
    p1, pi0 = 0.3, 0.9
    p0 = p1 * (1 - pi0) / pi0
    plant = LinearPlant(A=[[1.0]], B=[[1.0]], C=[[1.0]], Q=[[1.0]], R=[[0.01]])
    prior = np.concatenate([[0.05], np.full(10, 0.095)])
    det = IMMDelayDetector(plant, p1=p1, pi0=pi0, prior=prior, backend=backend)
    n_steps = 80
    res = det.run(np.zeros((2, n_steps)), np.full((2, n_steps), 5.0), x0=5.0)
    k = np.arange(n_steps - 10)  # number of IMM updates done at step t = 10 + k
    expected = pi0 + (1 - p0 - p1) ** k * (0.05 - pi0)
    np.testing.assert_allclose(res.statistic[0, 10:], expected, rtol=0, atol=1e-12)
    assert abs(res.statistic[0, -1] - pi0) < 1e-6


def test_time_varying_covariance_converges_to_stationary_filter(attacked):
    u, y, traj = attacked
    stationary = IMMDelayDetector(PLANT, backend="numpy").run(u, y, x0=traj.x[:, 0, 0])
    varying = IMMDelayDetector(PLANT, covariance="time_varying", P0=[[5.0]]).run(u, y, x0=traj.x[:, 0, 0])
    # P0 far from stationary: early statistics differ, later the covariances have converged
    assert np.abs(varying.statistic[:, 11:20] - stationary.statistic[:, 11:20]).max() > 1e-3
    late = slice(150, 300)
    np.testing.assert_allclose(varying.statistic[:, late], stationary.statistic[:, late], atol=1e-3)


def test_multidimensional_plant_with_a_decoupled_state_equals_the_scalar_detector(attacked):
    # the car plus an independent, unobserved second state: innovations, and so pi^0, are unchanged
    u, y, traj = attacked
    plant = LinearPlant(A=np.diag([0.99, 0.5]), B=[[1.0], [0.0]], C=[[1.0, 0.0]], Q=np.diag([1.0, 0.3]), R=[[0.01]])
    x0 = np.stack([traj.x[:, 0, 0], np.zeros(u.shape[0])], axis=1)
    for covariance in ("stationary", "time_varying"):
        det = IMMDelayDetector(plant, covariance=covariance, P0=np.diag([0.01, 1.0]))
        assert det.backend == ("numba" if covariance == "stationary" else "numpy")
        two_d = det.run(u[..., None], y[..., None], x0=x0)
        scalar = IMMDelayDetector(PLANT, covariance=covariance, P0=[[0.01]], backend="numpy").run(
            u, y, x0=traj.x[:, 0, 0])
        np.testing.assert_allclose(two_d.log_statistic, scalar.log_statistic, rtol=0, atol=1e-10)


@pytest.mark.slow
def test_ten_million_steps_never_underflow_or_nan():
    rng = np.random.default_rng(0)
    n = 10_000_000
    # wildly inconsistent data: likelihood ratios of thousands of nats per step
    y = np.cumsum(rng.standard_normal(n)) + rng.choice([-300.0, 300.0], size=n)
    u = rng.standard_normal(n)
    res = IMMDelayDetector(PLANT).run(u[None], y[None])
    assert np.all(np.isfinite(res.log_statistic)) and np.all(np.isfinite(res.statistic))
    assert res.log_statistic.min() < -745  # beyond float64 exp range: log space was needed
    ref = IMMDelayDetector(PLANT, backend="numpy").run(u[None, :5000], y[None, :5000])
    assert np.all(np.isfinite(ref.log_statistic))
    np.testing.assert_allclose(ref.log_statistic, res.log_statistic[:, :5000], rtol=1e-9, atol=1e-9)


def test_no_attack_statistic_stays_mostly_high():
    traj = simulate(PLANT, ProportionalController(), NoAttack(), 4, 1000, seed=9)
    res = IMMDelayDetector(PLANT).run(traj.u, traj.y)
    assert np.median(res.statistic) > 0.85


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(p1=0.0), "p1"), (dict(p1=1.2), "p1"), (dict(p1=np.nan), "p1"),
        (dict(pi0=0.0), "pi0"), (dict(pi0=1.0), "pi0"),
        (dict(threshold=0.0), "threshold"), (dict(threshold=1.0), "threshold"), (dict(threshold=np.inf), "threshold"),
        (dict(max_delay=0), "max_delay"), (dict(max_delay=2.5), "max_delay"),
        (dict(transition=np.full((11, 11), 0.2)), "rows must sum to 1"),
        (dict(transition=np.eye(3)), "11x11"),
        (dict(transition=-np.eye(11) + 2 / 11), "non-negative"),
        (dict(prior=np.ones(11)), "prior"),
        (dict(covariance="adaptive"), "covariance"),
        (dict(backend="numba", covariance="time_varying"), "numba"),
        (dict(mixing="structured", transition=np.full((11, 11), 1 / 11)), "structured"),
    ],
)
def test_bad_parameters_raise(kwargs, field):
    with pytest.raises(ValueError, match=field):
        IMMDelayDetector(PLANT, **kwargs)


def test_pi0_below_half_warns_and_constrains_p1():
    with pytest.warns(UserWarning, match="p1"):
        IMMDelayDetector(PLANT, p1=0.3, pi0=0.4)
    with pytest.raises(ValueError, match="p0"), pytest.warns(UserWarning):
        IMMDelayDetector(PLANT, p1=0.99, pi0=0.4)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_bad_inputs_name_run_and_time(backend):
    det = IMMDelayDetector(PLANT, backend=backend)
    u, y = np.zeros((3, 50)), np.full((3, 50), 60.0)
    y[2, 17] = np.nan
    with pytest.raises(ValueError, match="y .*run 2, time 17"):
        det.run(u, y)
    y[2, 17] = 60.0
    u[1, 20] = np.inf
    with pytest.raises(ValueError, match="u .*run 1, time 20"):
        det.run(u, y)
    with pytest.raises(ValueError, match="shape|share"):
        det.run(np.zeros((3, 49)), np.zeros((3, 50)))
    with pytest.raises(ValueError, match="u_prev"):
        det.reset(3)
        det.update(None, np.zeros(3))
        det.update(None, np.zeros(3))
    det.reset(3)
    det.update(None, np.zeros(3))
    with pytest.raises(ValueError, match="u_prev"):
        det.update(np.array([0.0, np.nan, 0.0]), np.zeros(3))
    with pytest.raises(ValueError, match="y_t"):
        det.update(np.zeros(3), np.zeros(4))


def test_inputs_that_do_not_match_the_plant_raise():
    plant_2u = LinearPlant(A=np.eye(2), B=np.eye(2), C=np.eye(2), Q=np.eye(2), R=np.eye(2))
    with pytest.raises(ValueError, match="y has dimension 1, the plant expects 2"):
        IMMDelayDetector(plant_2u).run(np.zeros((2, 30, 2)), np.zeros((2, 30, 1)))
    with pytest.raises(ValueError, match="u must be shaped"):
        IMMDelayDetector(PLANT).run(np.zeros((2, 30, 2)), np.zeros((2, 30, 2)))
    with pytest.raises(ValueError, match="x0"):
        IMMDelayDetector(PLANT).run(np.zeros((2, 30)), np.zeros((2, 30)), x0=np.zeros(3))


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_step_many_in_chunks_equals_run(attacked, backend):
    from detectors.base import shift_inputs

    u, y, traj = attacked
    det = IMMDelayDetector(PLANT, backend=backend)
    full = det.run(u, y, x0=traj.x[:, 0, 0]).statistic
    det.reset(u.shape[0], x0=traj.x[:, 0, 0])
    u_prev = shift_inputs(u)
    bounds = [0, 5, 11, 12, 400, 800]
    parts = [det.step_many(u_prev[:, a:b], y[:, a:b]) for a, b in zip(bounds, bounds[1:], strict=False)]
    np.testing.assert_array_equal(np.concatenate(parts, axis=1), full)


def test_parallel_streaming_kernel_equals_the_serial_one():
    from detectors import imm_numba

    traj = simulate(PLANT, ProportionalController(), StepDelay(delay=4, start=(50, 150)), 300, 200, seed=12)
    assert traj.n_runs >= imm_numba.PARALLEL_RUNS
    u, y = traj.u[..., 0], traj.y[..., 0]
    det = IMMDelayDetector(PLANT)
    det.reset(300)
    parallel = np.stack([det.update(None if t == 0 else u[:, t - 1], y[:, t])[0] for t in range(200)], axis=1)
    np.testing.assert_array_equal(parallel, det.run(u, y).statistic)


# ------------------------------------------------------------------- the compiled kernel for vector plants
VECTOR_PLANTS = [name for name in PLANTS if name != "car"]


@pytest.fixture(scope="module")
def zoo_runs():
    runs = {}
    for name in VECTOR_PLANTS:
        model = PLANTS[name]()
        traj = simulate(model.plant, model.controller("realistic"), StepDelay(3, (100, 300)), 12, 400, 3, x0=model.x0,
                        noise_after_channel=True)
        runs[name] = (model.plant, traj.u, traj.y)
    return runs


@pytest.mark.parametrize("name", VECTOR_PLANTS)
@pytest.mark.parametrize("mixing", ["structured", "general"])
def test_vector_kernel_equals_the_numpy_reference_and_streams_bit_for_bit(zoo_runs, name, mixing):
    plant, u, y = zoo_runs[name]
    compiled = IMMDelayDetector(plant, p1=0.9, pi0=0.85, mixing=mixing)
    assert compiled.backend == "numba" and compiled._nd
    batch = compiled.run(u, y)
    reference = IMMDelayDetector(plant, p1=0.9, pi0=0.85, mixing=mixing, backend="numpy").run(u, y)
    np.testing.assert_allclose(batch.log_statistic, reference.log_statistic, rtol=0, atol=1e-10)
    assert batch.statistic.min() < 0.1 < 0.8 < batch.statistic.max()  # the attack was seen: not a vacuous check
    compiled.reset(u.shape[0])
    streamed = [compiled.update(None if t == 0 else u[:, t - 1], y[:, t])[0] for t in range(y.shape[1])]
    np.testing.assert_array_equal(np.stack(streamed, axis=1), batch.statistic)
    np.testing.assert_array_equal(IMMDelayDetector(plant, p1=0.9, pi0=0.85, mixing=mixing).run(u[3:7], y[3:7])
                                  .statistic, batch.statistic[3:7])
    np.testing.assert_allclose(compiled.mode_probabilities.sum(axis=1), 1.0, rtol=0, atol=1e-12)


def test_vector_kernel_in_chunks_equals_run_and_names_bad_inputs(zoo_runs):
    plant, u, y = zoo_runs["quadruple_tank"]
    det = IMMDelayDetector(plant)
    whole = det.run(u, y).log_statistic
    det.reset(u.shape[0])
    u_prev = np.concatenate([np.zeros_like(u[:, :1]), u[:, :-1]], axis=1)
    chunks = [det._step_many(u_prev[:, k:k + 70], y[:, k:k + 70])[0] for k in range(0, y.shape[1], 70)]
    np.testing.assert_array_equal(np.concatenate(chunks, axis=1), whole)
    bad = y.copy()
    bad[2, 17, 1] = np.nan
    with pytest.raises(ValueError, match=r"y contains .*nan.* at run 2, time 17"):
        det.run(u, bad)
    bad_u = u.copy()
    bad_u[1, 20, 0] = np.inf
    with pytest.raises(ValueError, match=r"u contains .*inf.* at run 1, time 20"):
        det.run(bad_u, y)
    det.reset(2)
    det.update(None, y[:2, 0])
    with pytest.raises(ValueError, match="u_prev contains"):
        det.update(np.array([[0.0, np.nan], [0.0, 0.0]]), y[:2, 1])


def test_compiled_backend_names_the_dimensions_it_serves():
    big = LinearPlant(A=np.eye(7) * 0.9, B=np.ones((7, 1)), C=np.eye(7)[:2], Q=np.eye(7), R=np.eye(2))
    assert IMMDelayDetector(big).backend == "numpy"
    with pytest.raises(ValueError, match="n_x <= 6, n_y <= 4, n_u <= 4; .*n_x=7"):
        IMMDelayDetector(big, backend="numba")
