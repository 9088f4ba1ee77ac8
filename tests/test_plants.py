"""The plant zoo: discretisation against independent integrals, each plant's model against its source, the
simulator's seeding and chunking invariance and the envs' checkers (the IMM core against filterpy on every
plant: tests/test_kalman_imm_crosscheck.py)."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import delay_env
from delay_env import HumanDriver, ProportionalController, StepDelay, simulate, simulate_stream
from delay_env.plants import PLANTS, PlantModel, discretize, inverted_pendulum, plant_model, quadruple_tank

NAMES = sorted(PLANTS)


def _expm_series(M: np.ndarray, terms: int = 60) -> np.ndarray:
    """exp(M) by scaling and squaring of a Taylor series (independent of scipy's Pade approximant)."""
    squarings = max(0, int(np.ceil(np.log2(max(np.abs(M).sum(axis=1).max(), 1e-300)))) + 1)
    scaled = M / 2**squarings
    term, total = np.eye(M.shape[0]), np.eye(M.shape[0])
    for k in range(1, terms):
        term = term @ scaled / k
        total = total + term
    for _ in range(squarings):
        total = total @ total
    return total


def test_discretisation_matches_the_integrals_computed_independently():
    rng = np.random.default_rng(3)
    A_c = rng.standard_normal((3, 3)) - 2 * np.eye(3)
    B_c = rng.standard_normal((3, 2))
    G = rng.standard_normal((3, 3))
    Q_c = G @ G.T
    dt = 0.3
    A, B, Q = discretize(A_c, B_c, Q_c, dt)
    np.testing.assert_allclose(A, _expm_series(A_c * dt), rtol=1e-12, atol=1e-13)
    B_ref = scipy.integrate.quad_vec(lambda s: _expm_series(A_c * s) @ B_c, 0, dt, epsabs=1e-14)[0]
    Q_ref = scipy.integrate.quad_vec(lambda s: _expm_series(A_c * s) @ Q_c @ _expm_series(A_c * s).T, 0, dt,
                                     epsabs=1e-14)[0]
    np.testing.assert_allclose(B, B_ref, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(Q, Q_ref, rtol=1e-10, atol=1e-13)
    # a double integrator by hand: A = [[1, dt], [0, 1]], B = [dt^2/2, dt], Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]
    A, B, Q = discretize([[0, 1], [0, 0]], [[0], [1]], [[0, 0], [0, 2.0]], dt)
    np.testing.assert_allclose(A, [[1, dt], [0, 1]], atol=1e-15)
    np.testing.assert_allclose(B, [[dt**2 / 2], [dt]], atol=1e-15)
    np.testing.assert_allclose(Q, 2.0 * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]), atol=1e-15)
    with pytest.raises(ValueError, match="dt"):
        discretize(A_c, B_c, Q_c, 0.0)
    with pytest.raises(ValueError, match="A_c must be square"):
        discretize(np.ones((2, 3)), B_c, Q_c, dt)


def _spectral_radius_with_delay(model: PlantModel, gain: np.ndarray, delay: int) -> float:
    """Spectral radius of x+ = A x + B gain (ref - C x_{t - delay}) (noise-free, unsaturated)."""
    p = model.plant
    n = p.n_x
    M = np.zeros((n * (delay + 1), n * (delay + 1)))
    M[:n, :n] = p.A
    M[:n, delay * n:] += -p.B @ gain @ p.C
    for k in range(1, delay + 1):
        M[k * n:(k + 1) * n, (k - 1) * n:k * n] = np.eye(n)
    return float(np.abs(np.linalg.eigvals(M)).max())


@pytest.mark.parametrize("name", NAMES)
def test_every_plant_is_documented_and_its_loops_are_stable(name):
    model = plant_model(name)
    assert isinstance(model, PlantModel) and model.name == name and model.source and model.description
    p = model.plant
    assert len(model.state_names) == p.n_x and len(model.output_names) == p.n_y and len(model.input_names) == p.n_u
    assert all("[" in label for label in model.state_names + model.output_names + model.input_names)  # units
    assert p.n_x <= 6 and p.n_y <= 4
    assert _spectral_radius_with_delay(model, model.gain, 0) < 1
    assert _spectral_radius_with_delay(model, model.operator_gain, model.operator_lag) < 1
    if name != "car":  # x0 is the noise-free closed loop's fixed point (the car starts at the paper's 60 km/h)
        x0 = model.x0
        np.testing.assert_allclose(p.A @ x0 + p.B @ model.gain @ (model.ref - p.C @ x0), x0, atol=1e-12)
    paper, realistic = model.controller("paper", 50), model.controller("realistic", 50)
    assert type(paper) is ProportionalController and type(realistic) is HumanDriver
    assert paper.closed_loop_from == realistic.closed_loop_from == 50
    paper.check_plant(p)
    realistic.check_plant(p)
    with pytest.raises(ValueError, match="family"):
        model.controller("lab")


def test_car_is_the_papers_car_with_the_papers_controllers():
    model = plant_model("car")
    assert repr(model.plant) == repr(delay_env.cruise_control())
    assert repr(model.controller("paper")) == repr(ProportionalController())
    assert repr(model.controller("realistic", 100)) == repr(HumanDriver(closed_loop_from=100))


def test_quadruple_tank_matches_johansson():
    model = quadruple_tank()
    # Johansson (2000), Sec. III: the time constants at P- are (62, 90, 23, 30) s
    c = delay_env.plants.QUADRUPLE_TANK
    T = np.array(c["areas"]) / np.array(c["outlets"]) * np.sqrt(2 * np.array(c["levels"]) / c["g"])
    np.testing.assert_allclose(T, [62, 90, 23, 30], atol=1.0)
    # minimum phase: the continuous model's transmission zeros lie in the left half-plane (the discrete
    # model's inside the unit circle), from the Rosenbrock pencil [[A - z I, B], [C, 0]]
    p = model.plant
    n, m = p.n_x, p.n_u
    pencil_a = np.block([[p.A, p.B], [p.C, np.zeros((m, m))]])
    pencil_b = np.block([[np.eye(n), np.zeros((n, m))], [np.zeros((m, n + m))]])
    zeros = scipy.linalg.eigvals(pencil_a, pencil_b)
    zeros = zeros[np.isfinite(zeros)]
    assert zeros.size == 2 and (np.abs(zeros) < 1).all()
    # with the valves swapped to Johansson's non-minimum-phase P+ split (0.43, 0.34), a zero leaves
    gamma = (0.43, 0.34)
    k1, k2 = c["pump_gains"]
    area = np.array(c["areas"])
    B_c = np.array([[gamma[0] * k1 / area[0], 0], [0, gamma[1] * k2 / area[1]], [0, (1 - gamma[1]) * k2 / area[2]],
                    [(1 - gamma[0]) * k1 / area[3], 0]])
    A_c = scipy.linalg.logm(p.A).real / p.dt
    A_plus, B_plus, _ = discretize(A_c, B_c, np.eye(4), p.dt)
    zeros = scipy.linalg.eigvals(np.block([[A_plus, B_plus], [p.C, np.zeros((m, m))]]), pencil_b)
    assert (np.abs(zeros[np.isfinite(zeros)]) > 1).any()


def test_inverted_pendulum_is_unstable_and_a_small_delay_destabilises_its_loop():
    model = inverted_pendulum()
    p = model.plant
    assert np.abs(np.linalg.eigvals(p.A)).max() > 1.05  # open loop: the pendulum falls
    # the gain is the DARE's: iterate the Riccati recursion to its fixed point, independently of scipy
    weight_x, weight_u = np.diag([5000.0, 0.0, 100.0, 0.0]), np.eye(1)
    P = weight_x.copy()
    for _ in range(20_000):
        K = np.linalg.solve(weight_u + p.B.T @ P @ p.B, p.B.T @ P @ p.A)
        P = weight_x + p.A.T @ P @ (p.A - p.B @ K)
    np.testing.assert_allclose(model.gain, K, rtol=1e-6)
    assert _spectral_radius_with_delay(model, model.gain, 3) < 1 < _spectral_radius_with_delay(model, model.gain, 4)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("family", ["paper", "realistic"])
def test_simulation_does_not_depend_on_batching_or_chunking(name, family):
    model = plant_model(name)
    controller = model.controller(family, closed_loop_from=150)
    schedule = StepDelay(2, (50, 250))
    kwargs = {"x0": model.x0, "noise_after_channel": family == "realistic"}
    whole = simulate(model.plant, controller, schedule, 6, 400, 11, **kwargs)
    part = simulate(model.plant, controller, schedule, 3, 400, 11, first_run=3, **kwargs)
    chunks = list(simulate_stream(model.plant, controller, schedule, 6, 400, 11, chunk_steps=70, **kwargs))
    joined = delay_env.Trajectories.concatenate(chunks)
    for key in ("x", "y_true", "y", "u", "delay"):
        np.testing.assert_array_equal(getattr(part, key), getattr(whole, key)[3:], err_msg=key)
        np.testing.assert_array_equal(getattr(joined, key), getattr(whole, key), err_msg=key)
    assert whole.y.shape == (6, 400, model.plant.n_y) and whole.u.shape == (6, 400, model.plant.n_u)
    other = simulate(model.plant, controller, schedule, 6, 400, 12, **kwargs)
    assert not np.array_equal(other.y, whole.y)


@pytest.mark.parametrize("name", NAMES)
def test_envs_pass_gymnasiums_and_sb3s_checkers(name):
    for family in ("paper", "realistic"):
        for env_id, extra in (("DelayAttack-v0", {}), ("DelayDetect-v0", {})):
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                env = gym.make(env_id, plant=name, family=family, **extra)
                check_env(env.unwrapped, skip_render_check=True)
                sb3_check_env(env.unwrapped)
            p = plant_model(name).plant
            width = 2 * p.n_y + p.n_u + 2 if env_id == "DelayAttack-v0" else p.n_y + p.n_u
            assert env.observation_space.shape[0] >= width
            env.close()


def test_vector_twin_equals_the_single_env_on_a_multi_state_plant():
    single = gym.make("DelayAttack-v0", plant="quadruple_tank", family="realistic", detector="imm")
    vector = gym.make_vec("DelayAttack-v0", num_envs=2, vectorization_mode="vector_entry_point",
                          plant="quadruple_tank", family="realistic", detector="imm")
    obs, _ = single.reset(seed=5)
    obs_v, _ = vector.reset(seed=[5, 6])
    np.testing.assert_array_equal(obs, obs_v[0])
    for t in range(200):
        action = 3 if t >= 100 else 0
        obs, reward, terminated, truncated, _ = single.step(action)
        obs_v, reward_v, terminated_v, _, _ = vector.step(np.array([action, 0]))
        np.testing.assert_array_equal(obs, obs_v[0])
        assert reward == reward_v[0] and terminated == terminated_v[0]
        if terminated:
            break
    vector.close()


def test_the_pendulum_falls_under_a_closed_loop_delay_and_the_episode_terminates():
    env = gym.make("DelayAttack-v0", plant="inverted_pendulum", closed_loop_from=0, detector=None)
    env.reset(seed=0)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(8)  # 0.08 s, twice the delay that destabilises the loop
        steps += 1
    assert terminated and info["failed"] and steps < 500
    env.reset(seed=0)
    for _ in range(300):  # no delay: the LQR loop holds it up
        _, _, terminated, _, info = env.step(0)
        assert not terminated and not info["failed"]
    vector = gym.make_vec("DelayDetect-v0", num_envs=2, vectorization_mode="vector_entry_point",
                          plant="inverted_pendulum", closed_loop_from=0, scenario=StepDelay(8, (10, 20)))
    vector.reset(seed=1)
    fell = np.zeros(2, dtype=bool)
    for _ in range(500):
        _, _, terminated, _, info = vector.step(np.zeros(2, dtype=np.int64))
        np.testing.assert_array_equal(terminated, info["failed"])  # the agent never alarms
        fell |= info["failed"]
    assert fell.all()


def test_bad_plant_names_and_values_are_refused():
    with pytest.raises(ValueError, match="plant must be one of car, .*quadruple_tank"):
        gym.make("DelayAttack-v0", plant="quadruple-tank")
    with pytest.raises(ValueError, match="plant must be a name of delay_env.PLANTS"):
        gym.make("DelayDetect-v0", plant=3.0)
    model = plant_model("dc_motor")
    with pytest.raises(ValueError, match="x0 must be 2 finite numbers"):
        PlantModel(**{**model.__dict__, "x0": [1.0]})
    with pytest.raises(ValueError, match="failure_bound must be 1 numbers > 0"):
        PlantModel(**{**model.__dict__, "failure_bound": [0.0]})
    with pytest.raises(ValueError, match="perception_std must be a standard deviation >= 0"):
        HumanDriver(perception_std=[-1.0])
    with pytest.raises(ValueError, match=r"perception_std has shape \(3,\), expected a scalar or \(1,\)"):
        HumanDriver(perception_std=[1.0, 1.0, 1.0]).check_plant(model.plant)


@pytest.mark.slow
def test_plant_pages_state_the_destabilising_delay(tmp_path):
    from experiments.plants import main

    main(["--out", str(tmp_path)])
    index = (tmp_path / "plants" / "index.md").read_text()
    for name in NAMES:
        model = plant_model(name)
        critical = next(d for d in range(200) if _spectral_radius_with_delay(model, model.gain, d) >= 1)
        assert _spectral_radius_with_delay(model, model.gain, critical - 1) < 1
        page = (tmp_path / "plants" / f"{name}.md").read_text()
        assert f"**{critical} steps ({critical * model.dt:g} s)**" in page and model.source in page
        assert f"[`{name}`]({name}.md)" in index
        assert (tmp_path / "figures" / "plants" / f"{name}.png").stat().st_size > 10_000


def test_every_plant_has_the_board_suite_with_its_own_seeds_and_loops():
    from experiments.board.suite import FAMILIES, Scenario, calibration_scenario, default_suite, family_suite
    from experiments.board.work import Task, probe, run_task

    car = [s.name for s in family_suite("realistic")]
    suite = default_suite(plants=tuple(PLANTS), families=FAMILIES)
    assert len({s.seed for s in suite}) == len(suite)  # every scenario of every plant and family has its own seed
    assert [s for s in suite if s.plant_name == "car"] == default_suite(families=FAMILIES)  # the default: the car
    for name in NAMES:
        model = plant_model(name)
        for family in ("paper", "realistic"):
            scenarios = family_suite(family, name)
            assert [s.name for s in scenarios] == car
            closed = next(s for s in scenarios if s.name == "closed-loop")
            assert calibration_scenario(suite, closed).plant_name == name
            plant, controller, noise_after_channel = closed.loop()
            assert plant is not None and repr(plant) == repr(model.plant)
            assert noise_after_channel == (family == "realistic") and controller.closed_loop_from is not None
        u, y, onset, x0 = next(s for s in family_suite("realistic", name) if s.name == "ramp").simulate(0, 3)
        p = model.plant
        scalar = p.n_x == p.n_y == p.n_u == 1
        assert y.shape == ((3, 2000) if scalar else (3, 2000, p.n_y)) and x0.shape == ((3,) if scalar else (3, p.n_x))
    scenario = next(s for s in family_suite("realistic", "quadruple_tank") if s.name == "ramp")
    probed = probe(("glr", "{}"), "quadruple_tank")
    result = run_task(Task("glr", "{}", scenario, 0, 4, (probed["threshold"],), probed["source"]))
    assert result["status"] == "ok" and result["n_steps"] == 2000
    failed = run_task(Task("neural", "{}", scenario, 0, 2, (0.5,), probe(("neural", "{}"))["source"]))
    assert failed["status"] == "failed" and "features" in failed["error"]  # learned on the car only: named
    with pytest.raises(ValueError, match="plants must hold names"):
        default_suite(plants=("tank",))
    with pytest.raises(ValueError, match="plant_name must be one of"):
        Scenario("x", "x", delay_env.NoAttack(), 10, 1, plant_name="tank")
