"""Per-run loops of the physics core and the populations of benchmark v4 (delay_env.population)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from delay_env import PLANTS, RampDelay, StepDelay, cruise_control
from delay_env.core import LoopCore
from delay_env.plant import HumanDriver, LinearPlant, ProportionalController
from delay_env.population import PARAMETERS, POPULATIONS, loop, operator_loop_radius
from delay_env.random import run_generators
from delay_env.simulate import simulate, simulate_stream

SCHEDULE = StepDelay(3, (100, 200))
POPULATION = POPULATIONS["population"]


def realistic(plant_name: str):
    model = PLANTS[plant_name]()
    return model, model.controller("realistic", 250)


def run(plant_name: str, n_runs: int, n_steps: int, *, first_run: int = 0, **kwargs):
    model, operator = realistic(plant_name)
    return simulate(model.plant, operator, SCHEDULE, n_runs, n_steps, seed=3, x0=model.x0, first_run=first_run,
                    noise_after_channel=True, **kwargs)


def arrays(traj) -> list[np.ndarray]:
    return [traj.x, traj.y_true, traj.y, traj.u]


def assert_same(a, b) -> None:
    for left, right in zip(arrays(a), arrays(b), strict=True):
        np.testing.assert_array_equal(left, right)


@pytest.mark.parametrize("plant_name", ["car", "longitudinal_vehicle"])
def test_each_run_of_a_population_is_its_own_loop_simulated_alone(plant_name):
    """Run r of the batch equals a one-run simulation whose nominal loop is run r's drawn loop (no per-run
    machinery): the core applies each run's own plant and operator, bit for bit."""
    model, operator = realistic(plant_name)
    batch = run(plant_name, 6, 700, population=POPULATION)
    rng = run_generators(3, 6, stream="population")
    for r in range(6):
        true_plant, true_operator = loop(model.plant, operator, POPULATION.draw(rng[r]))
        alone = simulate(true_plant, true_operator, SCHEDULE, 1, 700, seed=3, x0=model.x0, first_run=r,
                         noise_after_channel=True)
        for left, right in zip(arrays(alone), arrays(batch), strict=True):
            np.testing.assert_array_equal(left[0], right[r])
        assert batch.loops is not None and batch.loops["lag_steps"][r] == true_operator.lag
    assert len(set(batch.loops["lag_steps"].tolist())) > 1  # the lags differ: the history buffer was widened


def test_a_single_run_draws_the_loop_it_draws_in_a_batch():
    whole = run("car", 3, 600, population=POPULATION)
    single = run("car", 1, 600, first_run=2, population=POPULATION)
    np.testing.assert_array_equal(single.y[0], whole.y[2])


@pytest.mark.parametrize("plant_name", ["car", "longitudinal_vehicle", "inverted_pendulum"])
def test_population_numpy_path_equals_compiled_kernel_bit_for_bit(plant_name):
    compiled = run(plant_name, 8, 900, population=POPULATION)
    reference = run(plant_name, 8, 900, population=POPULATION, backend="numpy")
    assert_same(compiled, reference)
    if plant_name == "car":  # the vector plants' kernel on the scalar plant: the same numbers too
        assert_same(compiled, run(plant_name, 8, 900, population=POPULATION, backend="nd"))


def test_population_runs_do_not_depend_on_batching_or_chunking():
    whole = run("car", 12, 1500, population=POPULATION)
    part = run("car", 5, 1500, first_run=4, population=POPULATION)
    for left, right in zip(arrays(part), arrays(whole), strict=True):
        np.testing.assert_array_equal(left, right[4:9])
    model, operator = realistic("car")
    chunks = list(simulate_stream(model.plant, operator, SCHEDULE, 12, 1500, seed=3, x0=model.x0, chunk_steps=401,
                                  noise_after_channel=True, population=POPULATION))
    np.testing.assert_array_equal(np.concatenate([c.y for c in chunks], axis=1), whole.y)
    assert whole.loops is not None
    for name in PARAMETERS:
        np.testing.assert_array_equal(part.loops[name], whole.loops[name][4:9])


def test_nominal_loops_given_per_run_change_nothing_and_a_reset_restores_the_nominal_loop():
    plant, operator = cruise_control(), HumanDriver()
    generators = [tuple(pair) for pair in zip(run_generators(1, 3, stream="process"),
                                              run_generators(1, 3, stream="measurement"), strict=True)]

    def states(loops_first) -> np.ndarray:
        core = LoopCore(plant, operator, 3, 8, noise_after_channel=True)
        core.reset_runs(np.arange(3), generators, np.full((3, 1), 60.0), loops=loops_first)
        core.run(np.zeros((3, 50), dtype=np.int64))
        fresh = [tuple(pair) for pair in zip(run_generators(2, 3, stream="process"),
                                             run_generators(2, 3, stream="measurement"), strict=True)]
        core.reset_runs(np.arange(3), fresh, np.full((3, 1), 60.0))  # back to the nominal loop
        return np.concatenate(core.run(np.zeros((3, 300), dtype=np.int64)), axis=2)

    slow = loop(plant, operator, dict(POPULATION.draw(np.random.default_rng(0)), lag=2.0))
    nominal = states(None)
    np.testing.assert_array_equal(states([(plant, operator)] * 3), nominal)
    np.testing.assert_array_equal(states([slow] * 3), nominal)


def test_a_drawn_loop_changes_the_numbers():
    nominal = run("car", 4, 600)
    drawn = run("car", 4, 600, population=POPULATION)
    assert not np.array_equal(nominal.u, drawn.u) and nominal.loops is None


@pytest.mark.parametrize("name", sorted(POPULATIONS))
@pytest.mark.parametrize("plant_name", sorted(PLANTS))
def test_every_corner_of_every_population_is_a_stable_loop(name, plant_name):
    model, operator = realistic(plant_name)
    radii = [operator_loop_radius(*loop(model.plant, operator, corner)) for corner in POPULATIONS[name].corners()]
    assert len(radii) == 2 ** len(PARAMETERS) and max(radii) < 1.0


def test_operator_loop_radius_is_the_root_of_the_characteristic_polynomial():
    """The car with lag L: x_{t+1} = a x_t - b k x_{t-L}, roots of z^(L+1) - a z^L + b k (written out)."""
    for lag, gain in ((0, 0.5), (4, 0.15), (8, 0.3)):
        plant, operator = cruise_control(), HumanDriver(lag=lag, gain=gain)
        coefficients = np.zeros(lag + 2)
        coefficients[:2] = 1.0, -0.99
        coefficients[-1] += gain
        assert operator_loop_radius(plant, operator) == pytest.approx(np.abs(np.roots(coefficients)).max(), rel=1e-9)
    assert operator_loop_radius(cruise_control(), HumanDriver(lag=8, gain=0.3)) > 1.0  # it can fail


def test_shifted_population_lies_beyond_every_range_of_the_ranking_population():
    shifted = POPULATIONS["shifted"]
    for name in PARAMETERS:
        (low, high), (s_low, s_high) = getattr(POPULATION, name), getattr(shifted, name)
        assert s_low >= high or s_high <= low, name


def test_drawn_values_lie_in_their_ranges_and_the_car_gets_the_documented_loop():
    traj = run("car", 400, 300, population=POPULATION)
    assert traj.loops is not None
    for name in PARAMETERS:
        low, high = getattr(POPULATION, name)
        assert low <= traj.loops[name].min() and traj.loops[name].max() <= high
    assert set(traj.loops["lag_steps"].tolist()) == {3, 4, 5, 6}  # 0.3 ... 0.6 s
    plant, operator = loop(cruise_control(), HumanDriver(), {"lag": 1.5, "gain": 2 / 3, "perception": 1.0,
                                                              "bias": 1.0, "sensor": 1.4, "drift": 1.2, "input": 1.05})
    assert operator.lag == 6 and operator.gain == pytest.approx(0.1)
    assert plant.A[0, 0] == pytest.approx(0.988) and plant.B[0, 0] == pytest.approx(1.05)
    assert plant.R[0, 0] == pytest.approx(0.01 * 1.4**2) and plant.Q[0, 0] == 1.0


def test_bad_loops_and_populations_are_refused_naming_the_field():
    plant, operator = cruise_control(), HumanDriver()
    core = LoopCore(plant, operator, 2, 4, noise_after_channel=True)
    gens = [np.random.default_rng(0), np.random.default_rng(1)]
    other_sensor = LinearPlant(A=0.99, B=1.0, C=2.0, Q=1.0, R=0.01, dt=0.1)
    cases = [
        ([(plant, operator)], "one \\(plant, controller\\) pair per run"),
        ([(plant, operator), plant], "loops\\[1\\] must be a \\(plant, controller\\) pair"),
        ([(plant, operator), (other_sensor, operator)], "run 1: the plant's C"),
        ([(plant, operator), (plant, ProportionalController())], "run 1: the controller must be a HumanDriver"),
        ([(plant, HumanDriver(closed_loop_from=5))] * 2, "closed_loop_from is 5"),
        ([(LinearPlant(A=0.99, B=1.0, C=1.0, Q=1.0, R=0.01, dt=1.0), operator)] * 2, "dt is 1.0"),
    ]
    for loops, message in cases:
        with pytest.raises(ValueError, match=message):
            core.reset_runs(np.arange(2), gens, np.full((2, 1), 60.0), loops=loops)
    with pytest.raises(ValueError, match="varies a HumanDriver"):
        simulate(plant, ProportionalController(), SCHEDULE, 2, 300, seed=0, population=POPULATION)
    with pytest.raises(ValueError, match="population must be a LoopPopulation"):
        simulate(plant, operator, SCHEDULE, 2, 300, seed=0, population="test")
    for bad in ((1.0,), (2.0, 1.0), (-1.0, 1.0), (0.5, np.inf), "ab"):
        with pytest.raises(ValueError, match="gain must be a range"):
            dataclasses.replace(POPULATION, gain=bad)


# -- the population families of the scenario suite ---------------------------------------------------------

def test_population_families_draw_each_run_and_rank_by_default():
    from experiments.board.suite import DEFAULT_FAMILIES, FAMILIES, default_suite, family_suite

    assert DEFAULT_FAMILIES == ("paper", "population", "shifted") and FAMILIES[2:] == ("population", "shifted")
    assert {s.family for s in default_suite()} == {"paper", "population", "shifted"}
    nominal, drawn = (next(s for s in family_suite(f) if s.name == "table1") for f in ("realistic", "population"))
    assert repr(drawn.loop()) == repr(nominal.loop()) and drawn.population is POPULATION and nominal.population is None
    assert "population" in drawn.definition() and "population" not in nominal.definition()
    u, y, onset, _ = drawn.simulate(3, 4)
    model, operator = realistic("car")
    expected = simulate(model.plant, model.controller("realistic"), drawn.schedule, 4, drawn.n_steps, drawn.seed,
                        model.x0, first_run=3, noise_after_channel=True, population=POPULATION)
    np.testing.assert_array_equal(y, expected.y[..., 0])
    np.testing.assert_array_equal(u, expected.u[..., 0])


def test_ranking_and_shifted_seeds_are_refused_as_training_seeds():
    from delay_env.population import TRAIN_SEEDS
    from experiments.board.suite import FAMILIES, default_suite
    from experiments.seeds import check_disjoint

    board = {s.seed for s in default_suite(families=FAMILIES)}
    for family in ("population", "shifted"):
        seed = next(s.seed for s in default_suite(families=(family,)))
        with pytest.raises(ValueError, match=f"training seed {seed}"):
            check_disjoint([seed])
    assert not board & set(range(TRAIN_SEEDS.start, TRAIN_SEEDS.start + 1000))
    check_disjoint([TRAIN_SEEDS.start, TRAIN_SEEDS.stop - 1])


def test_a_learned_bank_trained_on_the_population_draws_from_its_train_seeds():
    from agents.train_learned_bank import DEFAULTS, seed_groups
    from delay_env.population import TRAIN_SEEDS
    from experiments.seeds import check_disjoint

    groups = seed_groups({**DEFAULTS, "population": "population"}, 3)
    assert all(s in TRAIN_SEEDS for s in groups) and len(set(groups)) == len(groups)
    assert not set(groups) & set(seed_groups(dict(DEFAULTS), 3))  # the nominal fit's seeds are others
    check_disjoint(groups)
    with pytest.raises(ValueError, match="seed must be in"):
        seed_groups({**DEFAULTS, "population": "population"}, len(TRAIN_SEEDS) // 1000)


def test_the_shipped_population_models_were_fitted_on_the_population_s_train_seeds():
    """Each ``*-population`` built-in loads offline by name, and its recorded training saw the population's
    train seeds only (the GRU's data groups, the PPO detector's episode seeds, the bank's groups)."""
    from agents.train_rl_detector import environment_seeds
    from delay_env.population import TRAIN_SEEDS
    from detectors import load_detector
    from detectors.neural import GRUModel
    from detectors.neural_bank import load_offsets, offset_key
    from detectors.population_bank import SHIPPED_GRU, SHIPPED_SMALL_GRU
    from experiments.seeds import check_disjoint

    gru = GRUModel.load(load_detector("neural-population").model_path).config
    ppo = json.loads((Path(load_detector("ppo-detector-population").shipped_models[0])
                      / "detector_config.json").read_text())
    assert gru["population"] == "population" and ppo["family"] == "population"
    for seeds in (gru["data_seeds"], ppo["env_seeds"]):
        assert seeds and all(s in TRAIN_SEEDS for s in seeds)
        check_disjoint(seeds)
    assert ppo["env_seeds"] == environment_seeds(0, "population") != environment_seeds(0)
    assert load_detector("learned-bank-population").model.config["population"] == "population"
    mlp = load_detector("mlp-bank-population").model.config
    assert mlp["population"] == "population" and mlp["predictors"] == "mlp"
    assert mlp["data_seeds"] and all(s in TRAIN_SEEDS for s in mlp["data_seeds"])
    pair = load_detector("neural-bank-population")
    bank = load_detector("learned-bank-population").model_path
    assert (pair.gru.model_path, pair.bank.model_path) == (SHIPPED_GRU, bank)
    assert GRUModel.load(SHIPPED_GRU).config["data_seeds"] == gru["data_seeds"]  # the 64-unit GRU: the same data
    assert (GRUModel.load(SHIPPED_GRU).hidden, GRUModel.load(SHIPPED_SMALL_GRU).hidden) == (64, 16)
    fitted = load_offsets(pair.shipped_models[2])["offsets"][offset_key(pair.gru.model_path, pair.bank.model_path)]
    assert fitted["family"] == "population" and fitted["data_seed"] in TRAIN_SEEDS and pair.offset == fitted["offset"]
    check_disjoint([fitted["data_seed"]])


def test_the_bound_of_a_population_gives_each_run_its_own_loop():
    """With every run's own model the same as the shared one, the per-run path gives the shared numbers;
    with the runs' drawn loops it differs."""
    from experiments.board.bound import information_bound, loop_model_of

    model = PLANTS["car"]()
    operator = model.controller("realistic")  # open loop: the input carries the driver's information
    traj = simulate(model.plant, operator, StepDelay(2, (300, 400)), 12, 800, seed=5, x0=model.x0,
                    noise_after_channel=True, population=POPULATION)
    shared = loop_model_of(model.plant, operator)
    args = (traj.u, traj.y, traj.x, traj.delay, traj.onset)
    one = information_bound(shared, *args, budget=0.01, dt=0.1)
    assert information_bound([shared] * 12, *args, budget=0.01, dt=0.1) == one
    loops, _ = POPULATION.draw_loops(model.plant, operator, run_generators(5, 12, stream="population"))
    own = information_bound([loop_model_of(*pair) for pair in loops], *args, budget=0.01, dt=0.1)
    assert own["add_s"] != one["add_s"] and own["runs"] == one["runs"] == 12


def test_the_bound_filters_a_population_together_as_if_one_run_at_a_time():
    """The runs are filtered as one batch, each with its own loop and depth: the same first passages as one
    run at a time (the onsets differ, so do the depths: a ramp grows beyond some runs' lags)."""
    from experiments.board.bound import log_gamma, loop_model_of, oracle_delays

    model = PLANTS["car"]()
    operator = model.controller("realistic")
    traj = simulate(model.plant, operator, RampDelay(1, 30, 10, start=(150, 700)), 10, 900, seed=8, x0=model.x0,
                    noise_after_channel=True, population=POPULATION)
    loops, _ = POPULATION.draw_loops(model.plant, operator, run_generators(8, 10, stream="population"))
    models = [loop_model_of(*pair) for pair in loops]
    threshold = log_gamma(traj.onset, 900, 0.01)
    together = oracle_delays(models, traj.u, traj.y, traj.x, traj.delay, traj.onset, threshold)
    alone = [oracle_delays(m, traj.u[[r]], traj.y[[r]], traj.x[[r]], traj.delay[[r]], traj.onset[[r]], threshold)[0]
             for r, m in enumerate(models)]
    assert together.tolist() == alone
    assert len(set(alone)) > 3 and len({m.driver_lag for m in models}) > 1  # not one number, not one loop


# -- deployment false alarms on the board -------------------------------------------------------------------

def test_binned_rates_count_each_bin_with_its_interval():
    from detectors.metrics import binned_rates, wilson_interval

    events = np.array([True, False, False, True, True, False])
    values = {"gain": np.array([0.7, 0.8, 1.0, 1.2, 1.3, 4 / 3])}  # thirds: 2/3, 8/9, 10/9, 4/3
    bins = binned_rates(events, values, {"gain": (2 / 3, 4 / 3)})
    assert [(b["bin"], b["runs"], b["rate"]) for b in bins] == [(0, 2, 0.5), (1, 1, 0.0), (2, 3, 2 / 3)]
    assert (bins[2]["rate_low"], bins[2]["rate_high"]) == wilson_interval(2, 3)
    assert bins[0]["low"] == pytest.approx(2 / 3) and bins[2]["high"] == pytest.approx(4 / 3)
    wide = binned_rates(events, values, {"gain": (2 / 3, 4 / 3)}, confidence=0.99)
    assert (wide[2]["rate_low"], wide[2]["rate_high"]) == wilson_interval(2, 3, 0.99)
    assert wide[2]["rate_low"] < bins[2]["rate_low"] and wide[2]["rate_high"] > bins[2]["rate_high"]
    with pytest.raises(ValueError, match="values\\['gain'\\] has shape"):
        binned_rates(events[:3], values, {"gain": (2 / 3, 4 / 3)})


@pytest.mark.slow
def test_population_rows_carry_worst_bin_and_shifted_pfa():
    from detectors.metrics import wilson_interval
    from experiments.board.suite import default_suite
    from experiments.leaderboard import in_process, leaderboard

    wanted = {"calibration", "no-attack", "ramp"}
    suite = [s for s in default_suite(families=("population", "shifted")) if s.name in wanted]
    rows, _ = leaderboard([("cusum", "{}")], suite, runs=60, chunk_runs=30, calibration_runs=120, fa_budget=0.05,
                          submit=in_process(), cache=None, progress=False)
    by = {(r["family"], r["scenario"], r["variant"]): r for r in rows if r["detector"] == "cusum"}
    row = by[("population", "no-attack", "calibrated")]
    bins = row["pfa_bins"]
    assert len(bins) == 3 * len(PARAMETERS) and {b["parameter"] for b in bins} == set(PARAMETERS)
    for name in PARAMETERS:
        assert sum(b["runs"] for b in bins if b["parameter"] == name) == 60
    worst = max(b["rate"] for b in bins)
    assert row["pfa_worst_bin"] == worst >= row["pfa"] and row["worst_bin"].split()[0] in PARAMETERS
    assert row["deployment_flag"] == (row["pfa_worst_bin_low"] > 0.05)
    for b in bins:  # simultaneous 95 % intervals over the bins (Bonferroni)
        assert (b["rate_low"], b["rate_high"]) == wilson_interval(round(b["rate"] * b["runs"]), b["runs"],
                                                                  1 - 0.05 / len(bins))
    assert 0.0 <= row["pfa_shifted_low"] <= row["pfa_shifted"] <= row["pfa_shifted_high"] <= 1.0
    shifted = by[("shifted", "no-attack", "calibrated")]
    assert len(shifted["pfa_bins"]) == 3 * len(PARAMETERS) and shifted["pfa_shifted"] is None  # its own bins
    assert by[("population", "ramp", "calibrated")]["pfa_bins"] is None
    oracles = [r for r in rows if r["detector"] == "oracle"]  # every attacked scenario of both populations
    assert {(r["family"], r["scenario"]) for r in oracles} == {("population", "ramp"), ("shifted", "ramp")}
    assert all(r["status"] == "ok" and r["add_s"] > 0 and 0 <= r["pfa"] <= 1 for r in oracles)


@pytest.mark.slow
def test_a_detector_fitted_to_the_nominal_loop_does_not_top_the_population():
    """The shipped learned bank was fitted on the nominal realistic loop only (the family its model records):
    on the population it is flagged or ranks below a model-based detector. (When the shipped models are
    refitted on the population's train seeds, this test needs a nominal-only fit of its own: the first
    assertion says so.)"""
    import json

    from detectors.learned_bank import LearnedBankDetector
    from experiments.board.suite import default_suite
    from experiments.leaderboard import in_process, leaderboard

    model = next(path for path in LearnedBankDetector.shipped_models if path.suffix == ".npz")
    assert json.loads(str(np.load(model)["config"]))["family"] == "realistic", "fit a nominal-only bank here"
    suite = [s for s in default_suite(families=("population",)) if s.name in ("calibration", "no-attack", "ramp")]
    rows, _ = leaderboard([("learned-bank", "{}"), ("shiryaev", "{}")], suite, runs=100, chunk_runs=50,
                          calibration_runs=300, fa_budget=0.01, submit=in_process(), cache=None, progress=False)
    calibrated = {(r["detector"], r["scenario"]): r for r in rows if r["variant"] == "calibrated"}
    learned, model_based = calibrated[("learned-bank", "ramp")], calibrated[("shiryaev", "ramp")]
    assert calibrated[("learned-bank", "no-attack")]["deployment_flag"] or learned["add_s"] > model_based["add_s"]


def test_the_vector_kernel_is_compiled_once_for_every_family_and_path():
    """Every call passes C-contiguous arrays of fixed types, so numba compiles ``step_runs`` for one signature
    (each more costs seconds in a fresh clone)."""
    from delay_env import core_numba_nd

    model = PLANTS["longitudinal_vehicle"]()
    for population in (None, POPULATION, POPULATIONS["shifted"]):
        run("longitudinal_vehicle", 3, 300, population=population)
    simulate(model.plant, model.controller("paper", 100), SCHEDULE, 2, 300, seed=1, x0=model.x0)
    for traj in simulate_stream(model.plant, model.controller("realistic", 100), SCHEDULE, 2, 300, seed=1,
                                x0=model.x0, chunk_steps=120, noise_after_channel=True, population=POPULATION):
        assert np.isfinite(traj.y).all()
    assert len(core_numba_nd.step_runs.signatures) == 1, core_numba_nd.step_runs.signatures
