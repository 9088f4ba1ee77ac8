"""The two scenario families: ``paper`` (the literal model, numbers frozen) and ``realistic`` (human driver,
measurement noise after the channel; docs/driver_model.md)."""

import hashlib

import numpy as np
import pytest

from delay_env import (
    HumanDriver,
    NoAttack,
    ProportionalController,
    RandomDelay,
    ReplayAttack,
    StepDelay,
    Trajectories,
    cruise_control,
    simulate,
    simulate_stream,
)
from delay_env.core import NOISE_BLOCK, LoopCore
from delay_env.random import run_generators


def _digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


# sha256 prefixes of the paper family's numbers, computed on the code before the realistic family existed
PAPER_CASES = {
    "step-open": (StepDelay(delay=3, start=(50, 900)), None, 11, "07ef83763978fbe4"),
    "random-open": (RandomDelay(1, 10, 0.05, (100, 800)), None, 12, "92f398f2fb7f31ba"),
    "replay-closed": (ReplayAttack(50, (100, 800)), 0, 13, "1902ba6157eff169"),
    "none-closed": (NoAttack(), 300, 14, "07f065e2ff21fa79"),
}
PAPER_SUITE = {
    "calibration": "c40e15cfd5c9ddc5", "no-attack": "be11b347a078e510", "table1": "a97f3b08b1e06a3d",
    "ramp": "9463e349511ae9e0", "random": "8f797775c6d9b0b1", "intermittent": "8407acc7b555500e",
    "replay": "2c9f2ce912e41d03", "beyond-N": "941aa670c979a970", "closed-loop": "1affe2c32cf58f90",
    "calibration-closed-loop": None,  # new in suite v3: checked against the open loop below
}
PAPER_CORE = "8772e4296344a7fa"


@pytest.mark.parametrize("backend", ["auto", "numpy"])
@pytest.mark.parametrize("case", sorted(PAPER_CASES))
def test_paper_simulation_is_bit_identical_to_before(case, backend):
    schedule, closed_loop_from, seed, expected = PAPER_CASES[case]
    traj = simulate(cruise_control(), ProportionalController(closed_loop_from=closed_loop_from), schedule, 4, 1500,
                    seed, backend=backend)
    assert _digest(traj.x, traj.y_true, traj.y, traj.u, traj.delay, traj.onset) == expected


def test_paper_suite_is_bit_identical_to_before():
    from experiments.board.suite import default_suite

    paper = [s for s in default_suite() if s.family == "paper" and s.learned_model is None]
    assert sorted(s.name for s in paper) == sorted(PAPER_SUITE)
    for scenario in paper:
        if PAPER_SUITE[scenario.name] is not None:
            u, y, onset, x0 = scenario.simulate(2, 3)
            assert _digest(u, y, onset, x0) == PAPER_SUITE[scenario.name], scenario.name


def test_closed_loop_calibration_runs_the_closed_loop_without_attack():
    """Paper family: without attack the delivered measurement is the undelayed one, so closing the loop changes
    nothing (bit for bit); realistic family: the cruise controller replaces the driver at the closing step."""
    import dataclasses

    from experiments.board.suite import CLOSED_CALIBRATION, calibration_scenario, default_suite

    suite = default_suite(families=("paper", "realistic"))
    for family in ("paper", "realistic"):
        closed = next(s for s in suite if s.family == family and s.name == "closed-loop")
        calibration = calibration_scenario(suite, closed)
        assert calibration.name == CLOSED_CALIBRATION and not calibration.attacked
        assert calibration.closed_loop_from == closed.closed_loop_from and calibration.n_steps >= closed.n_steps
        open_loop = dataclasses.replace(calibration, closed_loop_from=None)
        u, y, _, _ = calibration.simulate(0, 3)
        u_open, y_open, _, _ = open_loop.simulate(0, 3)
        if family == "paper":
            np.testing.assert_array_equal(u, u_open)
            np.testing.assert_array_equal(y, y_open)
        else:
            start = closed.closed_loop_from
            np.testing.assert_array_equal(u[:, :start], u_open[:, :start])
            assert not np.allclose(u[:, start:], u_open[:, start:])
        for scenario in suite:
            if scenario.family == family and not scenario.is_calibration and scenario.name != "closed-loop":
                assert calibration_scenario(suite, scenario).name == "calibration"


def test_paper_core_with_one_generator_per_run_is_bit_identical_to_before():
    """The environments' use of the core: one generator per run, both step orders, restarts."""
    n = 4
    core = LoopCore(cruise_control(), ProportionalController(closed_loop_from=100), n, 12)
    core.reset_runs(np.arange(n), [np.random.default_rng(i) for i in range(n)], np.full((n, 1), 60.0))
    rng = np.random.default_rng(5)
    record = []
    for k in range(NOISE_BLOCK + 200):
        delay = rng.integers(0, 13, size=n)
        active = rng.random(n) > 0.01
        (core.step if k % 2 else core.move_and_deliver)(delay, active)
        restart = np.flatnonzero(~active)
        core.reset_runs(restart, [core.rngs[r] for r in restart], np.full((restart.size, 1), 55.0))
        record.append(core.state.copy())
    assert _digest(np.array(record)) == PAPER_CORE


# --------------------------------------------------------------------------------------------- realistic family
def _realistic(schedule, n_runs, n_steps, seed, *, closed_loop_from=None, **kwargs):
    return simulate(cruise_control(), HumanDriver(closed_loop_from=closed_loop_from), schedule, n_runs, n_steps,
                    seed, noise_after_channel=True, **kwargs)


def test_human_driver_rollout_equals_hand_computed_recursion():
    """The documented model and block layout: w from the process stream; v, then the perception normals
    (b's column, then e's) from the measurement stream; y_t = x_{t - delta_t} + v_t."""
    driver = HumanDriver()
    n_steps, delay, onset = 300, 3, 120
    traj = _realistic(StepDelay(delay=delay, start=onset), 2, n_steps, 9, x0=58.0)
    rho, lag = driver.perception_bias_corr, driver.lag
    for run, (rw, rv) in enumerate(zip(run_generators(9, 2, stream="process"),
                                       run_generators(9, 2, stream="measurement"), strict=True)):
        w = rw.standard_normal((NOISE_BLOCK, 1))[:, 0]
        v = rv.standard_normal((NOISE_BLOCK, 1))[:, 0] * 0.1
        normals = rv.standard_normal((NOISE_BLOCK, 2))
        xs, b = [58.0], 0.0
        for t in range(n_steps):
            x = xs[t]
            b = driver.perception_bias_std * normals[t, 0] if t == 0 else (
                rho * b + driver.perception_bias_innovation_std * normals[t, 0])
            z = xs[max(t - lag, 0)] + b + driver.perception_std * normals[t, 1]
            u = min(max(0.15 * (60.0 - z), -5.0), 5.0)
            source = t - delay if t >= onset else t
            assert traj.x[run, t, 0] == pytest.approx(x, abs=1e-9)
            assert traj.y_true[run, t, 0] == pytest.approx(x + v[t], abs=1e-9)
            assert traj.y[run, t, 0] == pytest.approx(xs[source] + v[t], abs=1e-9)
            assert traj.u[run, t, 0] == pytest.approx(u, abs=1e-9)
            xs.append(0.99 * x + u + w[t])


def test_realistic_never_redelivers_a_sample_bit_for_bit():
    from experiments.board.suite import default_suite

    for scenario in default_suite(families=("realistic",)):
        if not scenario.attacked:
            continue
        u, y, onset, _ = scenario.simulate(0, 20)
        assert (onset < scenario.n_steps).all()
        for run in range(20):
            assert np.unique(y[run]).size == y.shape[1], (scenario.name, run)
    # the paper family does (the artefact the realistic family removes)
    paper = next(s for s in default_suite(families=("paper",)) if s.name == "table1")
    _, y, _, _ = paper.simulate(0, 20)
    assert all(np.unique(y[run]).size < y.shape[1] for run in range(20))


def test_realistic_input_does_not_reveal_the_undelayed_measurement():
    driver = HumanDriver()
    traj = _realistic(StepDelay(delay=2, start=(200, 1200)), 20, 2000, 4)
    inverted = driver.ref - traj.u[:, :, 0] / driver.gain  # 60 - u_{t-1} / gain, against y_true_{t-1}
    error = inverted - traj.y_true[:, :, 0]
    assert not np.any(error == 0.0)
    assert np.abs(traj.u).max() < driver.u_max  # no saturation: the inversion is the driver's perception
    # what it reveals is the speed 0.4 s ago plus the perception error (std about 2.1 km/h)
    perceived_error = inverted[:, driver.lag :] - traj.x[:, : -driver.lag, 0]
    total = np.hypot(driver.perception_std, driver.perception_bias_std)
    assert abs(perceived_error.std() / total - 1) < 0.1
    # in the paper family it is exactly the undelayed measurement while unsaturated
    paper = simulate(cruise_control(), ProportionalController(), StepDelay(delay=2, start=(200, 1200)), 20, 2000, 4)
    free = np.abs(paper.u[:, :, 0]) < 5.0
    np.testing.assert_allclose((60.0 - paper.u[:, :, 0])[free], paper.y_true[:, :, 0][free], rtol=0, atol=1e-12)


@pytest.mark.parametrize("closed_loop_from", [None, 700])
def test_realistic_compiled_equals_numpy_and_is_seed_invariant(closed_loop_from):
    schedule = RandomDelay(1, 10, 0.05, (100, 1500))
    reference = _realistic(schedule, 6, 2500, 21, closed_loop_from=closed_loop_from, backend="numpy")
    fields = ("x", "y_true", "y", "u", "delay", "onset")
    compiled = _realistic(schedule, 6, 2500, 21, closed_loop_from=closed_loop_from)
    for name in fields:
        np.testing.assert_array_equal(getattr(compiled, name), getattr(reference, name), err_msg=name)
    batch = _realistic(schedule, 3, 2500, 21, closed_loop_from=closed_loop_from, first_run=2)
    stream = Trajectories.concatenate(list(simulate_stream(
        cruise_control(), HumanDriver(closed_loop_from=closed_loop_from), schedule, 6, 2500, 21,
        noise_after_channel=True, chunk_steps=377)))
    for name in fields:
        np.testing.assert_array_equal(getattr(batch, name), getattr(reference, name)[2:5], err_msg=name)
        np.testing.assert_array_equal(getattr(stream, name), getattr(reference, name), err_msg=name)


def test_realistic_delivers_the_undelayed_sample_before_the_onset():
    traj = _realistic(StepDelay(delay=5, start=(300, 900)), 8, 1200, 2)
    for run in range(8):
        t_star = traj.onset[run]
        np.testing.assert_array_equal(traj.y[run, :t_star], traj.y_true[run, :t_star])
        assert not np.any(traj.y[run, t_star:] == traj.y_true[run, t_star:])


@pytest.mark.parametrize("closed_loop_from", [None, 100])
def test_human_driven_loop_is_stable_without_attack(closed_loop_from):
    traj = _realistic(NoAttack(), 100, 3000, 31, closed_loop_from=closed_loop_from)  # 300 s
    assert np.abs(traj.x - 60.0).max() < 20.0
    # the human holds the speed within about 3 km/h (std), the engaged cruise controller within about 1
    assert traj.x[:, 100:].std() == pytest.approx(3.0 if closed_loop_from is None else 1.0, rel=0.1)


def test_noise_after_channel_is_validated():
    with pytest.raises(ValueError, match="noise_after_channel"):
        simulate(cruise_control(), HumanDriver(), NoAttack(), 2, 10, 0, noise_after_channel=1)
    with pytest.raises(ValueError, match="controller"):
        simulate(cruise_control(), object(), NoAttack(), 2, 10, 0)


# --------------------------------------------------------------------------------------------- the suite
def test_suite_has_both_families_with_the_same_scenarios():
    from experiments.board.suite import DEFAULT_FAMILIES as FAMILIES
    from experiments.board.suite import SUITE_VERSION, Scenario, default_suite

    assert SUITE_VERSION == "4" and FAMILIES == ("paper", "population", "shifted")
    suite = default_suite(families=("paper", "realistic"))
    names = {family: [s.name for s in suite if s.family == family] for family in ("paper", "realistic")}
    assert names["paper"] == names["realistic"]
    assert names["paper"][0] == "calibration" and "closed-loop" in names["paper"] and len(names["paper"]) == 10
    assert names["paper"][-1] == "calibration-closed-loop"
    seeds = [s.seed for s in suite]
    assert len(set(seeds)) == len(seeds)
    assert len({s.definition() for s in suite}) == len(suite)
    for scenario in suite:
        plant, controller, noise_after_channel = scenario.loop()
        realistic = scenario.family == "realistic"
        assert isinstance(controller, HumanDriver) == realistic and noise_after_channel == realistic
        assert controller.closed_loop_from == scenario.closed_loop_from
    closed = {s.family: s for s in suite if s.name == "closed-loop"}
    assert closed["paper"].closed_loop_from == 0 and 0 < closed["realistic"].closed_loop_from < 200
    assert [s.family for s in default_suite(families=("realistic",))] == ["realistic"] * 10
    learned = default_suite("model.zip")
    assert learned[-1].name == "learned" and learned[-1].family == "paper"
    for bad in ((), ("paper", "paper"), ("lab",), "paper"):
        with pytest.raises(ValueError, match="families"):
            default_suite(families=bad)
    with pytest.raises(ValueError, match="paper family on the car only"):
        default_suite("model.zip", families=("realistic",))
    with pytest.raises(ValueError, match="family"):
        Scenario("x", "x", NoAttack(), 10, 1, family="lab")


def test_onsets_equal_the_simulated_onsets_without_simulating():
    from experiments.board.suite import default_suite

    for scenario in default_suite():
        _, _, onset, _ = scenario.simulate(5, 4)
        np.testing.assert_array_equal(scenario.onsets(5, 4), onset, err_msg=f"{scenario.family}/{scenario.name}")
        assert scenario.onsets(5, 4).dtype == np.int64
        other = scenario.onsets(5, 200, seed=12345)
        assert other.shape == (200,)
        if scenario.attacked:
            assert ((other >= 20) & (other < scenario.n_steps)).all()
            assert not np.array_equal(other[:4], onset)
        else:
            assert (other == scenario.n_steps).all()


def test_human_driver_on_a_vector_plant_is_chunk_invariant():
    from delay_env import LinearPlant

    plant = LinearPlant(A=np.eye(2) * 0.95, B=np.eye(2), C=np.eye(2), Q=np.eye(2) * 0.1, R=np.eye(2) * 0.01)
    driver = HumanDriver(ref=np.array([1.0, -1.0]), gain=np.eye(2) * 0.2, lag=2, cruise_gain=np.eye(2) * 0.5,
                         closed_loop_from=150)
    one = simulate(plant, driver, StepDelay(2, (50, 100)), 3, 300, 5, x0=0.0, noise_after_channel=True)
    chunks = Trajectories.concatenate(list(simulate_stream(plant, driver, StepDelay(2, (50, 100)), 3, 300, 5, x0=0.0,
                                                           noise_after_channel=True, chunk_steps=64)))
    for name in ("x", "y_true", "y", "u"):
        np.testing.assert_array_equal(getattr(one, name), getattr(chunks, name))
    assert np.isfinite(one.x).all() and np.abs(one.x).max() < 10
