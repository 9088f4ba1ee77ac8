import numpy as np
import pytest

from delay_env import LinearPlant, NoAttack, ProportionalController, StepDelay, cruise_control, simulate
from delay_env.random import run_generators


def test_cruise_control_matches_paper():
    plant = cruise_control()
    for name, value in dict(A=0.99, B=1.0, C=1.0, Q=1.0, R=0.01).items():
        matrix = getattr(plant, name)
        assert matrix.shape == (1, 1) and matrix[0, 0] == value
    assert plant.dt == 0.1
    with pytest.raises(ValueError):
        plant.A[0, 0] = 2.0  # read-only


def test_rollout_equals_hand_computed_scalar_recursion():
    plant = cruise_control()
    ctrl = ProportionalController(ref=60.0, gain=1.0, u_max=5.0)
    n_steps = 200
    traj = simulate(plant, ctrl, NoAttack(), n_runs=3, n_steps=n_steps, seed=7, x0=55.0)
    for run, (rw, rv) in enumerate(zip(run_generators(7, 3, stream="process"),
                                       run_generators(7, 3, stream="measurement"), strict=True)):
        w = rw.standard_normal(n_steps) * 1.0
        v = rv.standard_normal(n_steps) * 0.1
        x = 55.0
        for t in range(n_steps):
            y = x + v[t]
            u = min(max(60.0 - y, -5.0), 5.0)
            assert traj.x[run, t, 0] == pytest.approx(x, abs=1e-12)
            assert traj.y[run, t, 0] == pytest.approx(y, abs=1e-12)
            assert traj.u[run, t, 0] == pytest.approx(u, abs=1e-12)
            x = 0.99 * x + u + w[t]


def test_saturation_and_open_loop_controller_ignores_attack():
    plant = cruise_control()
    ctrl = ProportionalController()
    clean = simulate(plant, ctrl, NoAttack(), 4, 400, seed=3, x0=20.0)
    attacked = simulate(plant, ctrl, StepDelay(delay=5, start=100), 4, 400, seed=3, x0=20.0)
    assert np.abs(clean.u).max() == 5.0  # far from the reference: saturated
    np.testing.assert_array_equal(clean.x, attacked.x)  # open loop: the attack does not touch the states
    np.testing.assert_array_equal(clean.y_true, attacked.y_true)
    assert not np.array_equal(clean.y, attacked.y)


def test_closed_loop_switch_uses_delayed_measurement():
    plant = cruise_control()
    sched = StepDelay(delay=10, start=100)
    open_loop = simulate(plant, ProportionalController(), sched, 2, 300, seed=1)
    closed = simulate(plant, ProportionalController(closed_loop_from=150), sched, 2, 300, seed=1)
    np.testing.assert_array_equal(open_loop.x[:, :151], closed.x[:, :151])
    expected = np.clip(60.0 - closed.y[:, 150:, 0], -5, 5)
    np.testing.assert_allclose(closed.u[:, 150:, 0], expected)
    # a 1 s delay with gain 1 destabilises the loop: the speed oscillates far more than in open loop
    assert closed.x[:, 200:].std() > 3 * open_loop.x[:, 200:].std()


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(A=[[np.nan]]), "A"),
        (dict(A=[[1.0, 0.0]]), "A"),
        (dict(B=[[1.0], [1.0]]), "B"),
        (dict(Q=[[-1.0]]), "Q"),
        (dict(R=[[0.0]]), "R"),
        (dict(C=[[np.inf]]), "C"),
        (dict(dt=0.0), "dt"),
    ],
)
def test_plant_rejects_bad_input(kwargs, field):
    args = dict(A=[[0.99]], B=[[1.0]], C=[[1.0]], Q=[[1.0]], R=[[0.01]])
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        LinearPlant(**args)


def test_plant_any_dimension_and_asymmetric_q():
    plant = LinearPlant(A=np.eye(2) * 0.9, B=[[1.0], [0.5]], C=[[1.0, 0.0]], Q=np.eye(2), R=[[0.1]])
    assert (plant.n_x, plant.n_u, plant.n_y) == (2, 1, 1)
    with pytest.raises(ValueError, match="Q must be symmetric"):
        LinearPlant(A=np.eye(2), B=[[1.0], [0.0]], C=[[1.0, 0.0]], Q=[[1.0, 0.5], [0.0, 1.0]], R=[[0.1]])


@pytest.mark.parametrize(
    "kwargs, field",
    [(dict(u_max=0.0), "u_max"), (dict(u_max=-1.0), "u_max"), (dict(gain=np.nan), "gain"),
     (dict(ref=np.inf), "ref"), (dict(closed_loop_from=-1), "closed_loop_from")],
)
def test_controller_rejects_bad_input(kwargs, field):
    with pytest.raises(ValueError, match=field):
        ProportionalController(**kwargs)


def test_simulate_rejects_bad_input():
    plant, ctrl = cruise_control(), ProportionalController()
    with pytest.raises(ValueError, match="x0"):
        simulate(plant, ctrl, NoAttack(), 2, 10, seed=0, x0=[np.nan, 1.0])
    with pytest.raises(ValueError, match="x0"):
        simulate(plant, ctrl, NoAttack(), 2, 10, seed=0, x0=np.ones((3, 1)))
    with pytest.raises(ValueError, match="n_steps"):
        simulate(plant, ctrl, NoAttack(), 2, 0, seed=0)
    with pytest.raises(ValueError, match="seed"):
        simulate(plant, ctrl, NoAttack(), 2, 10, seed=-1)
    with pytest.raises(ValueError, match="beyond the horizon"):
        simulate(plant, ctrl, StepDelay(delay=1, start=(5, 20)), 2, 10, seed=0)
    with pytest.raises(ValueError, match="gain"):
        simulate(LinearPlant(A=np.eye(2), B=np.eye(2), C=[[1.0, 0.0]], Q=np.eye(2), R=[[1.0]]),
                 ctrl, NoAttack(), 2, 10, seed=0)


@pytest.mark.parametrize(
    "kwargs, field",
    [(dict(lag=-1), "lag"), (dict(lag=1.5), "lag"), (dict(perception_std=-0.1), "perception_std"),
     (dict(perception_bias_std=np.nan), "perception_bias_std"),
     (dict(perception_bias_corr=1.0), "perception_bias_corr"),
     (dict(perception_bias_corr=-0.1), "perception_bias_corr"), (dict(cruise_gain=np.inf), "cruise_gain"),
     (dict(gain=np.nan), "gain"), (dict(u_max=0.0), "u_max"), (dict(closed_loop_from=-1), "closed_loop_from")],
)
def test_human_driver_rejects_bad_input(kwargs, field):
    from delay_env import HumanDriver

    with pytest.raises(ValueError, match=field):
        HumanDriver(**kwargs)


def test_human_driver_defaults_and_shapes():
    from delay_env import HumanDriver
    from delay_env.plant import DRIVER_BIAS_TIME

    driver = HumanDriver()
    assert (float(driver.gain), driver.lag, driver.perception_std, driver.perception_bias_std) == (0.15, 4, 1.5, 1.5)
    assert driver.perception_bias_corr == pytest.approx(np.exp(-0.1 / DRIVER_BIAS_TIME))
    assert driver.perception_bias_innovation_std == pytest.approx(1.5 * np.sqrt(1 - driver.perception_bias_corr**2))
    assert float(driver.cruise_gain) == 1.0 and driver.u_max == 5.0 and float(driver.ref) == 60.0
    # the linear loop x+ = 0.99 x + gain (60 - x_{t - lag}) is stable
    poly = np.zeros(driver.lag + 2)
    poly[:2], poly[-1] = (1.0, -0.99), float(driver.gain)
    assert np.abs(np.roots(poly)).max() < 0.9
    two = LinearPlant(A=np.eye(2), B=np.eye(2), C=np.eye(2), Q=np.eye(2), R=np.eye(2))
    with pytest.raises(ValueError, match="cruise_gain"):
        HumanDriver(gain=np.eye(2), cruise_gain=np.ones((1, 2))).check_plant(two)
    u = HumanDriver(closed_loop_from=5).act(np.array([[50.0], [70.0]]), np.array([[59.0], [61.0]]), np.array([4, 5]))
    np.testing.assert_allclose(u, [[1.5], [-1.0]])  # run 0: the driver on his perception; run 1: the cruise


def test_a_scalar_covariance_s_root_is_eigh_s_bit_for_bit_and_checked_alike():
    """The 1 x 1 fast path of the noise roots gives numpy's eigh root, bit for bit, and refuses what it
    refuses (every run of a population builds its own scalar plant)."""
    from delay_env.plant import _psd_sqrt

    rng = np.random.default_rng(0)
    for value in [0.0, 1e-13, 1.0, *rng.uniform(0, 10, 500), *(10 ** rng.uniform(-12, 8, 500))]:
        matrix = np.array([[value]])
        eigval, eigvec = np.linalg.eigh(matrix)
        assert _psd_sqrt("Q", matrix, definite=False).tobytes() == (eigvec * np.sqrt(eigval)).tobytes()
    with pytest.raises(ValueError, match="R must be positive definite, got eigenvalues \\[0.0\\]"):
        _psd_sqrt("R", np.array([[0.0]]), definite=True)
    with pytest.raises(ValueError, match="Q must be positive semi-definite"):
        _psd_sqrt("Q", np.array([[-1.0]]), definite=False)
