"""The learned detectors: the GRU (detectors/neural.py) and the SB3 policy (detectors/sb3.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents.train_detector import TRAIN_SEED, build_network, torch_window, train, training_seeds
from delay_env import StepDelay, cruise_control, simulate
from delay_env.plant import LinearPlant, family_loop
from detectors.neural import (
    SHIPPED_MODEL,
    WEIGHT_NAMES,
    GRUModel,
    NeuralDelayDetector,
    detector_features,
    gru_inputs,
    lag_differences,
    stack_window,
)
from detectors.registry import load_detector
from experiments.learned_detectors import training_seeds_of_shipped_models
from experiments.seeds import check_disjoint

torch = pytest.importorskip("torch")


def _runs(n_runs=9, n_steps=150, seed=3):
    controller, noise_after_channel = family_loop("realistic")
    traj = simulate(cruise_control(), controller, StepDelay(4, (40, 100)), n_runs, n_steps, seed,
                    noise_after_channel=noise_after_channel)
    return traj.u[..., 0], traj.y[..., 0]


def _random_model(path, hidden=5, seed=0, window=1, lags=0, bank=0, statistic="posterior"):
    rng = np.random.default_rng(seed)
    current = lags + bank
    arrays = {"weight_ih": rng.normal(size=(3 * hidden, 3 * window + current)) / np.sqrt(window + current),
              "weight_hh": rng.normal(size=(3 * hidden, hidden)),
              "bias_ih": rng.normal(size=3 * hidden), "bias_hh": rng.normal(size=3 * hidden),
              "head_weight": rng.normal(size=hidden), "head_bias": np.asarray(0.3),
              "feature_mean": np.array([0.0, -3.0, 0.5, *[0.2] * lags, *[1.0] * bank]),
              "feature_std": np.array([1.0, 3.0, 0.4, *[0.3] * lags, *[0.8] * bank])}
    config = {"ref": 60.0, **({"window": window} if window > 1 else {}),
              **({"lag_differences": lags, "windowed_features": 3} if lags else {}),
              **({"loop_bank": bank, "windowed_features": 3} if bank else {}),
              **({"statistic": statistic} if statistic != "posterior" else {})}
    return GRUModel(**arrays, config=config).save(path)


def test_lag_differences_by_hand():
    y = np.array([[[1.0], [4.0], [2.0], [7.0]]])
    expected = np.array([[0, 0], [3, 3], [2, 1], [5, 3]], dtype=float)  # |y_t - y_{t-1}|, |y_t - y_{t-2}|
    np.testing.assert_array_equal(lag_differences(y, 2)[0], expected)  # y_{t-d} = y_0 before the first step
    assert lag_differences(y, 0).shape == (1, 4, 0)
    two = np.concatenate([y, 10 * y], axis=2)  # n_y = 2: d-major
    np.testing.assert_array_equal(lag_differences(two, 2)[0, 3], [5, 50, 3, 30])


def test_window_stacking_in_torch_equals_numpy():
    x = np.random.default_rng(0).normal(size=(3, 40, 3))
    for window in (1, 2, 16, 50):
        stacked = stack_window(x, window)
        assert stacked.shape == (3, 40, 3 * window)
        assert np.array_equal(torch_window(torch.from_numpy(x), window).numpy(), stacked)
    assert np.array_equal(stack_window(x, 3)[:, 5, 3:6], x[:, 4])  # lag 1 follows lag 0
    assert not stack_window(x, 3)[:, 0, 3:].any()  # zeros before the first step
    features = np.random.default_rng(1).normal(size=(2, 30, 5)).astype(np.float32)
    network = build_network(5, 4, window=3, windowed=3)
    inputs = gru_inputs(features, 3, 3)
    assert inputs.shape == (2, 30, 11) and np.array_equal(inputs[..., 9:], features[..., 3:])
    gru, head = network.gru, network.head
    with torch.no_grad():  # the network's forward pass reads exactly gru_inputs
        expected = head(gru(torch.from_numpy(inputs))[0])[..., 0]
        assert torch.equal(network(torch.from_numpy(features)), expected)


@pytest.mark.parametrize(("window", "lags", "bank"), [(1, 0, 0), (4, 0, 0), (4, 3, 0), (4, 2, 5)])
def test_numpy_gru_equals_torch_gru(tmp_path, window, lags, bank):
    """The detector's numpy inference against torch's own GRU (float64) on the same features."""
    path = _random_model(tmp_path / "m.npz", window=window, lags=lags, bank=bank)
    model = GRUModel.load(path)
    assert (model.window, model.lag_differences, model.loop_bank) == (window, lags, bank)
    u, y = _runs()
    statistic = NeuralDelayDetector(model=path).run(u, y).statistic
    gru = torch.nn.GRU(3 * window + lags + bank, model.hidden, batch_first=True).double()
    with torch.no_grad():
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            getattr(gru, f"{name}_l0").copy_(torch.from_numpy(getattr(model, name)))
        x = (detector_features(cruise_control(), u, y, 60.0, lags, bank) - model.feature_mean) / model.feature_std
        x = torch.from_numpy(x)
        hidden = gru(torch.cat([torch_window(x[..., :3], window), x[..., 3:]], dim=-1))[0].numpy()
    expected = 1.0 / (1.0 + np.exp(-(hidden @ model.head_weight + model.head_bias)))
    np.testing.assert_allclose(statistic, expected, rtol=0, atol=1e-12)
    assert statistic.std() > 0.01  # not a constant: the comparison can fail


@pytest.mark.parametrize(("window", "lags", "bank"), [(1, 0, 0), (4, 0, 0), (4, 3, 0), (4, 2, 5)])
def test_compiled_gru_equals_the_numpy_reference(tmp_path, window, lags, bank):
    path = _random_model(tmp_path / "m.npz", hidden=7, window=window, lags=lags, bank=bank)
    u, y = _runs()
    compiled = NeuralDelayDetector(model=path).run(u, y).statistic
    reference = NeuralDelayDetector(model=path, backend="numpy").run(u, y).statistic
    np.testing.assert_allclose(compiled, reference, rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="backend must be one of"):
        NeuralDelayDetector(model=path, backend="cuda")


@pytest.mark.parametrize(("backend", "window", "lags", "bank"),
                         [("numba", 1, 0, 0), ("numpy", 1, 0, 0), ("numba", 4, 0, 0), ("numpy", 4, 0, 0),
                          ("numba", 4, 3, 0), ("numpy", 4, 3, 0), ("numba", 4, 2, 5), ("numpy", 4, 2, 5)])
def test_streaming_equals_batch_and_batch_size_does_not_matter(tmp_path, backend, window, lags, bank):
    detector = NeuralDelayDetector(model=_random_model(tmp_path / "m.npz", window=window, lags=lags, bank=bank),
                                   threshold=0.7, backend=backend)
    u, y = _runs()
    batch = detector.run(u, y)
    detector.reset(u.shape[0])
    stream = np.stack([detector.update(u[:, t - 1] if t else None, y[:, t])[0] for t in range(y.shape[1])], axis=1)
    assert np.array_equal(stream, batch.statistic)
    detector.run(u[:, :100], y[:, :100])  # streaming goes on where a batch run stopped
    rest = np.stack([detector.update(u[:, t - 1], y[:, t])[0] for t in range(100, y.shape[1])], axis=1)
    assert np.array_equal(rest, batch.statistic[:, 100:])
    assert np.array_equal(batch.alarm, batch.statistic >= 0.7)
    for rows in (slice(0, 1), slice(2, 3), slice(4, 9)):
        assert np.array_equal(detector.run(u[rows], y[rows]).statistic, batch.statistic[rows])


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_cusum_model_sums_its_logits_with_page_s_recursion(tmp_path, backend):
    posterior = NeuralDelayDetector(model=_random_model(tmp_path / "p.npz", window=4), backend=backend)
    cusum = NeuralDelayDetector(model=_random_model(tmp_path / "c.npz", window=4, statistic="cusum"),
                                threshold=3.0, backend=backend)
    u, y = _runs()
    p = posterior.run(u, y).statistic
    logit = np.log(p / (1.0 - p))
    expected, total = np.empty_like(logit), np.zeros(logit.shape[0])
    for t in range(logit.shape[1]):  # Page: S_t = max(0, S_{t-1} + l_t), S_{-1} = 0
        total = np.maximum(total + logit[:, t], 0.0)
        expected[:, t] = total
    result = cusum.run(u, y)
    np.testing.assert_allclose(result.statistic, expected, rtol=1e-9, atol=1e-9)
    assert (expected == 0).any() and expected.max() > 3.0  # restarts and alarms both happen: the check can fail
    assert np.array_equal(result.alarm, result.statistic >= 3.0)
    cusum.reset(u.shape[0])
    stream = np.stack([cusum.update(u[:, t - 1] if t else None, y[:, t])[0] for t in range(y.shape[1])], axis=1)
    assert np.array_equal(stream, result.statistic)
    for rows in (slice(0, 1), slice(4, 9)):
        assert np.array_equal(cusum.run(u[rows], y[rows]).statistic, result.statistic[rows])


def test_segment_loss_sums_the_evidence_of_each_segment():
    from agents.train_detector import segment_loss

    label = torch.tensor([[0, 0, 0, 1, 1, 1], [0, 0, 0, 0, 0, 0]], dtype=torch.float32)
    logit = torch.tensor([[-1.0, -2.0, -3.0, 4.0, 5.0, 6.0], [-1.0] * 6])
    for seed in range(5):
        loss = segment_loss(logit, label, torch.Generator().manual_seed(seed), max_length=1, per_run=3)
        # one-step segments: the attacked one is step 3 (4.0); the clean ones any step before the onset
        attacked = torch.nn.functional.softplus(torch.tensor(-4.0))
        clean = torch.nn.functional.softplus(torch.tensor([-1.0, -2.0, -3.0]))
        assert clean.min() + attacked - 1e-6 <= loss <= clean.max() + attacked + 1e-6
    long = segment_loss(logit, label, torch.Generator().manual_seed(0), max_length=100, per_run=2)
    # segments cut at the horizon: the attacked sum is 15; clean ones lie in [0, 3) of run 0, [0, 6) of run 1
    assert long < torch.nn.functional.softplus(torch.tensor(-15.0)) + torch.nn.functional.softplus(torch.tensor(-1.0))
    wrong = segment_loss(-logit, label, torch.Generator().manual_seed(0), max_length=100, per_run=2)
    assert wrong > 10  # evidence of the wrong sign is punished


def test_reset_runs_restarts_only_the_selected_runs(tmp_path):
    detector = NeuralDelayDetector(model=_random_model(tmp_path / "m.npz", window=4, lags=3, bank=4))
    u, y = _runs(n_runs=4)
    fresh = detector.run(u, y).statistic
    detector.reset(4)
    for t in range(30):
        detector.update(u[:, t - 1] if t else None, y[:, t])
    detector.reset_runs(np.array([1, 3]))
    restarted = np.stack([detector.update(u[:, t - 1] if t else u[:, 29], y[:, t])[0] for t in range(20)], axis=1)
    np.testing.assert_array_equal(restarted[[1, 3]], fresh[[1, 3], :20])
    assert not np.array_equal(restarted[0], fresh[0, :20])


def test_training_is_deterministic_for_a_seed():
    kwargs = dict(episodes=24, n_steps=80, iterations=4, hidden=4, batch=6, progress=False)
    first, again, other = train(seed=1, **kwargs), train(seed=1, **kwargs), train(seed=2, **kwargs)
    for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh", "head_weight", "head_bias", "feature_mean"):
        assert np.array_equal(getattr(first, name), getattr(again, name)), name
    assert not np.array_equal(first.weight_hh, other.weight_hh)
    assert first.config["data_seeds"] == training_seeds(1, 21)
    assert (first.lag_differences, first.windowed, first.window) == (0, 3, 16)  # the shipped recipe
    lagged = train(seed=1, lags=2, loop_bank=2, onset_weight=5.0, **kwargs)
    assert (lagged.lag_differences, lagged.loop_bank, lagged.windowed, lagged.n_features) == (2, 2, 3, 7)
    assert lagged.config["features"][3:] == ["|y - y(t-1)|", "|y - y(t-2)|", "log(1 + S_1)", "log(1 + S_2)"]
    assert lagged.config["onset_weight"] == 5.0
    with pytest.raises(ValueError, match="onset_weight must be a finite number > 0, got 0"):
        train(seed=1, onset_weight=0.0, **kwargs)
    with pytest.raises(ValueError, match="the distill objective would ignore it"):
        train(seed=1, onset_weight=5.0, objective="distill", **kwargs)


def test_distill_objective_targets_the_learned_bank_statistic_clipped_around_its_threshold():
    """``--objective distill``: the label of every step is the learned bank's statistic on the same run, minus
    :data:`DISTILL_CENTRE` and clipped to :data:`DISTILL_RANGE`; the model is a posterior one."""
    from agents.train_detector import DISTILL_CENTRE, DISTILL_RANGE, simulate_data, training_mixture
    from delay_env import cruise_control, simulate
    from delay_env.plant import family_loop
    from detectors.learned_bank import LearnedBankDetector

    data = simulate_data([TRAIN_SEED + 7], 6, 300, closed_loop_share=0.0, distill=True)
    controller, noise_after_channel = family_loop("realistic")
    traj = simulate(cruise_control(), controller, training_mixture(300), 6, 300, TRAIN_SEED + 7,
                    noise_after_channel=noise_after_channel)
    expected = np.clip(LearnedBankDetector().run(traj.u, traj.y).statistic - DISTILL_CENTRE, *DISTILL_RANGE)
    np.testing.assert_array_equal(data.label, expected.astype(np.float32))
    assert len(np.unique(data.label)) > 10  # not the 0/1 label
    model = train(seed=1, episodes=12, n_steps=80, iterations=2, hidden=4, batch=4, objective="distill",
                  progress=False)
    assert (model.config["statistic"], model.config["objective"]) == ("posterior", "distill")


def test_training_seeds_never_meet_the_board_or_the_stress_test():
    from agents.train_rl_detector import environment_seeds
    from experiments.board.suite import default_suite
    from experiments.stress.tasks import EVAL_SEED

    for seed in range(10):
        check_disjoint(training_seeds(seed, 21))
        check_disjoint(environment_seeds(seed))
    board = sorted({s.seed for s in default_suite(learned_model=None)})
    for used in (board[0], board[-1], EVAL_SEED + 7):  # the check can fail
        with pytest.raises(ValueError, match=f"training seed {used}"):
            check_disjoint([TRAIN_SEED, used])


def test_a_step_trained_detector_must_be_no_worse_than_the_best_baseline_on_every_unseen_scenario():
    from experiments.learned_detectors import UNSEEN_BY_STEP_TRAINED, goals

    def table(minus_best):  # the MLP bank's ADD minus the best baseline's (SE 0.1 s) per unseen scenario
        cells = {s: {"detectors": {"MLP bank": {"minus_best_s": minus_best.get(s, 0.0), "minus_best_se_s": 0.1}}}
                 for s in UNSEEN_BY_STEP_TRAINED}
        return {"table1": {"detectors": {"MLP bank": {"to_bound": 1.04}}}, **cells}

    met = goals(table({"replay": 0.19}), "MLP bank")  # within 1.96 SE
    assert met["table1_goal_met"] and met["unseen_goal_met"] and met["unseen_minus_best_s"]["replay"] == [0.19, 0.1]
    assert goals(table({"ramp": 0.2}), "MLP bank")["unseen_goal_met"] is False  # worse on one: not met
    missing = table({})
    del missing["replay"]
    assert goals(missing, "MLP bank")["unseen_goal_met"] is None  # not measured is not met
    assert "unseen_goal_met" not in goals(table({}), "neural")  # the GRU is judged on its held-out twin


def test_shipped_model_loads_offline_and_says_how_it_was_trained():
    assert SHIPPED_MODEL.stat().st_size < 500_000
    detector = load_detector("neural")
    assert isinstance(detector, NeuralDelayDetector) and detector.model_path == SHIPPED_MODEL
    config = detector.model.config
    assert config["family"] == "realistic" and config["hold_out"] == []
    assert config["command"].startswith("python -m agents.train_detector")
    for seeds in training_seeds_of_shipped_models().values():  # every shipped model
        check_disjoint(seeds)
    u, y = _runs(n_runs=2)
    statistic = detector.run(u, y).statistic
    assert ((statistic > 0) & (statistic < 1)).all()


def test_bad_models_and_plants_are_refused(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_detector("neural:" + str(tmp_path / "missing.npz"))
    with pytest.raises(ValueError, match="names no model file"):
        load_detector("sb3:")
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot read model file"):
        NeuralDelayDetector(model=tmp_path / "broken.npz")
    plant = LinearPlant(A=np.eye(2), B=np.eye(2), C=np.eye(2), Q=np.eye(2), R=np.eye(2))
    with pytest.raises(ValueError, match=r"takes 3 features \(3 windowed\), the plant gives 6 \(6\)"):
        NeuralDelayDetector(plant=plant, model=_random_model(tmp_path / "m.npz"))
    with pytest.raises(ValueError, match=r"takes 5 features \(3 windowed\), the plant gives 10 \(6\)"):
        NeuralDelayDetector(plant=plant, model=_random_model(tmp_path / "m.npz", lags=2))
    for window in (0, 2.5):
        bad = GRUModel.load(_random_model(tmp_path / "m.npz"))
        with pytest.raises(ValueError, match=f"window must be an integer >= 1, got {window}"):
            GRUModel(**{n: getattr(bad, n) for n in WEIGHT_NAMES}, config={"window": window})
    with pytest.raises(ValueError, match=r"weight_ih has shape \(15, 3\), expected \(15, 6\)"):
        GRUModel(**{n: getattr(bad, n) for n in WEIGHT_NAMES}, config={"window": 2})
    for config, message in [({"lag_differences": -1}, "lag_differences must be an integer >= 0, got -1"),
                            ({"loop_bank": 1.5}, "loop_bank must be an integer >= 0, got 1.5"),
                            ({"windowed_features": 4}, "windowed_features must be <= 3 features, got 4"),
                            ({"windowed_features": "2"}, "windowed_features must be an integer >= 1, got '2'")]:
        with pytest.raises(ValueError, match=message):
            GRUModel(**{n: getattr(bad, n) for n in WEIGHT_NAMES}, config=config)
    with pytest.raises(ValueError, match="threshold must lie in"):
        NeuralDelayDetector(model=_random_model(tmp_path / "m.npz"), threshold=1.5)
    # a learned detector knows only its training plant (the car): another plant of the same shape is refused
    from delay_env.plants import dc_motor

    for name in ("neural", "ppo-detector", "learned-bank"):
        with pytest.raises(ValueError, match="was trained on .* retrain it"):
            load_detector(name, plant=dc_motor().plant)


# ------------------------------------------------------------------------------------------- SB3 detector
@pytest.fixture(scope="module")
def sb3_model(tmp_path_factory):
    pytest.importorskip("stable_baselines3")
    from agents.train_rl_detector import train as train_rl
    from detectors.sb3 import CONFIG_NAME

    folder = tmp_path_factory.mktemp("rl")
    model, config = train_rl(seed=0, timesteps=512, history=3, horizon=80, progress=False)
    model.save(folder / "model.zip")
    (folder / CONFIG_NAME).write_text(json.dumps(config))
    return model, folder / "model.zip"


def test_sb3_detector_sees_the_env_observation_and_gives_the_policy_probability(sb3_model):
    from agents.train_detector import training_mixture
    from delay_env.envs import DelayDetectVectorEnv

    model, path = sb3_model
    detector = load_detector(f"sb3:{path}")
    assert detector.history == 3 and detector.config["timesteps"] == 512
    env = DelayDetectVectorEnv(num_envs=5, history=3, horizon=60, family="realistic", scenario=training_mixture(61))
    obs, _ = env.reset(seed=11)
    detector.reset(5)
    u_prev = None
    for _ in range(40):
        newest = obs.reshape(5, 3, 2)[:, 0].astype(np.float64)
        statistic, alarm = detector.update(u_prev, newest[:, 1] + 60.0)
        assert np.array_equal(detector._window.reshape(5, -1), obs)  # the policy's input is the env's
        with torch.no_grad():
            probs = model.policy.get_distribution(torch.as_tensor(obs)).distribution.probs[:, 1].numpy()
        np.testing.assert_allclose(statistic, probs, rtol=0, atol=1e-6)
        assert np.array_equal(alarm, statistic >= 0.5)
        obs, *_ = env.step(np.zeros(5, dtype=np.int64))
        u_prev = obs.reshape(5, 3, 2)[:, 0, 0].astype(np.float64)
    rows = detector.run(np.zeros((6, 30)), np.full((6, 30), 58.0)).statistic
    assert np.array_equal(detector.run(np.zeros((1, 30)), np.full((1, 30), 58.0)).statistic, rows[:1])


@pytest.mark.parametrize("spec", ["sb3", "ppo-detector-population"])
def test_the_compiled_policy_is_its_numpy_reference_and_run_is_update(spec, sb3_model):
    from detectors.base import Detector
    from detectors.sb3 import ACTIVATIONS, kernel_layers, policy_probabilities, reference_probabilities

    detector = load_detector(f"sb3:{sb3_model[1]}" if spec == "sb3" else spec)
    rng = np.random.default_rng(3)
    obs = rng.normal(scale=3.0, size=(50, detector.layers[0][0].shape[1]))
    obs = obs.astype(np.float32)  # the policy's input precision
    expected = reference_probabilities(detector.layers, obs)  # float64
    np.testing.assert_allclose(detector.probability(obs), expected, rtol=0, atol=2e-6)  # the kernel: float32
    assert 0.01 < expected.std()  # not a saturated policy
    relu = [(w, b, ACTIVATIONS["ReLU"] if a is not None else None) for w, b, a in detector.layers]
    np.testing.assert_allclose(policy_probabilities(obs, *kernel_layers(relu)), reference_probabilities(relu, obs),
                               rtol=0, atol=2e-6)
    u, y = rng.normal(size=(4, 80)), 60 + 3 * rng.normal(size=(4, 80))
    batch = detector.run(u, y).statistic
    assert np.array_equal(batch, Detector.run(detector, u, y).statistic)  # the update path, step by step
    detector.run(u[:, :50], y[:, :50])  # the runs go on where run() left them
    assert np.array_equal(detector.step_many(u[:, 49:79], y[:, 50:80]), batch[:, 50:80])


def test_sb3_detector_refuses_a_value_based_model(tmp_path):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import DQN

    from delay_env.envs import DelayDetectEnv

    env = DelayDetectEnv(horizon=50, scenario=StepDelay(2, 10))
    DQN("MlpPolicy", env, learning_starts=0, buffer_size=100).save(tmp_path / "dqn.zip")
    with pytest.raises(ValueError, match="no actor-critic policy"):
        load_detector(f"sb3:{tmp_path / 'dqn.zip'}")


@pytest.mark.slow
def test_the_board_runs_the_learned_detectors_and_keys_the_cache_by_the_model_file(sb3_model, tmp_path):
    import shutil

    from experiments.board.work import detector_identity
    from experiments.leaderboard import main as leaderboard_main

    _, path = sb3_model
    mine = tmp_path / "mine"
    shutil.copytree(path.parent, mine)
    neural = tmp_path / "n.npz"
    _random_model(neural)
    specs = ["neural", f"neural:{neural}", f"sb3:{mine / 'model.zip'}"]
    argv = ["--runs", "20", "--calibration-runs", "300", "--chunk-runs", "20", "--family", "realistic",
            "--scenario", "table1", "--workers", "1", "--no-progress", "--out", str(tmp_path / "board")]
    for spec in specs:
        argv += ["--detector", spec]
    leaderboard_main(argv)
    rows = json.loads((tmp_path / "board" / "leaderboard.json").read_text())["rows"]
    calibrated = {r["detector"]: r for r in rows if r["variant"] == "calibrated" and r["scenario"] == "table1"}
    assert set(calibrated) == set(specs) and all(r["status"] == "ok" for r in calibrated.values())
    before = detector_identity(f"neural:{neural}")
    detector_identity.cache_clear()
    _random_model(neural, seed=1)  # retrained: another model file, another cache key
    assert detector_identity(f"neural:{neural}")["model"] != before["model"]
    assert "neural_gru.npz" in detector_identity("neural")["models"]  # the shipped model is part of its key


def test_rl_detector_training_is_deterministic_for_a_seed(sb3_model):
    from agents.train_rl_detector import train as train_rl

    model, _ = sb3_model
    again, config = train_rl(seed=0, timesteps=512, history=3, horizon=80, progress=False)
    first, second = model.policy.state_dict(), again.policy.state_dict()
    assert all(torch.equal(first[k], second[k]) for k in first)
    assert config["env_seeds"][0] == TRAIN_SEED + 500


@pytest.mark.slow
def test_selection_scores_candidates_on_seeds_of_their_own(tmp_path):
    from experiments.select_detector import SCENARIOS, score, selection_suite

    suite = selection_suite()
    seeds = [s.seed for s in suite.values()]
    check_disjoint(seeds)  # not the board's nor the stress test's ...
    assert len(set(seeds)) == len(seeds) and max(seeds) < TRAIN_SEED  # ... nor any training seed's
    result, adds = score(_random_model(tmp_path / "m.npz", window=4, lags=3), runs=24, calibration_runs=20)
    assert [adds[name].mean() for name in SCENARIOS] == [result["scenarios"][name][0] for name in SCENARIOS]
    assert 0 < result["threshold"] <= 1 and list(result["scenarios"]) == list(SCENARIOS)
    for name, (add, se) in result["scenarios"].items():
        assert 0 <= add <= suite[name].n_steps * 0.1 and se >= 0
    assert set(result["table1_per_delay"]) <= {round(0.1 * d, 1) for d in range(1, 13)}
    quantiles = list(result["clean_peak_quantiles"].values())
    assert quantiles == sorted(quantiles) and result["threshold"] > quantiles[-1]  # 99 % of 20 runs: the highest
    # any spec is a candidate, e.g. the loop bank (a log-likelihood ratio: its threshold is not a probability)
    reference, _ = score("detectors.loop_bank:LoopCUSUMDetector", runs=24, calibration_runs=20)
    assert reference["threshold"] > 1 and reference["recipe"] == {} and reference["validation_loss"] is None


def test_selection_command_refuses_a_missing_model(tmp_path, capsys):
    from experiments.select_detector import main

    with pytest.raises(SystemExit) as stop:
        main([str(tmp_path / "missing.npz")])
    assert stop.value.code == 2 and "missing.npz' does not exist" in capsys.readouterr().err


def test_selection_command_keeps_the_scored_models_when_interrupted(tmp_path, monkeypatch):
    import experiments.select_detector as select

    calls = []

    def fake_score(model, **kwargs):
        if calls:
            raise KeyboardInterrupt
        calls.append(model)
        return {"model": str(model), "scenarios": {}, "table1_per_delay": {}, "threshold": 0.5,
                "clean_peak_quantiles": {}, "run_steps_per_s": 1.0}, {name: np.zeros(3) for name in select.SCENARIOS}

    monkeypatch.setattr(select, "score", fake_score)
    out = tmp_path / "scores.json"
    with pytest.raises(KeyboardInterrupt):
        select.main([str(SHIPPED_MODEL), str(SHIPPED_MODEL), "--json", str(out)])
    assert [r["model"] for r in json.loads(out.read_text())["results"]] == [str(SHIPPED_MODEL)]


def test_the_population_report_reads_the_published_board():
    """``--family population --board docs/data/leaderboard.json``: every ratio is the row's ADD over the
    oracle's, the best model-based detector is the fastest of them, and a flagged deployment is shown."""
    from experiments.learned_detectors import (
        LEARNED_POPULATION,
        MODEL_BASED,
        compare_population,
        markdown_population,
    )

    board = json.loads((Path(__file__).parents[1] / "docs" / "data" / "leaderboard.json").read_text())
    rows = {(r["family"], r["detector"], r["scenario"]): r for r in board["rows"]
            if r["variant"] in ("calibrated", "reference") and r.get("plant") in (None, "car")}
    table = compare_population(board)
    assert set(table) == {"population", "shifted"}
    for family, entry in table.items():
        assert "table1" in entry["scenarios"] and "no-attack" not in entry["scenarios"]
        for scenario, e in entry["scenarios"].items():
            oracle = rows[(family, "oracle", scenario)]["add_s"]
            adds = {d: rows[(family, d, scenario)]["add_s"] for d in MODEL_BASED}
            assert e["best_model_based"] == min(adds, key=adds.get)
            for label, spec in LEARNED_POPULATION.items():
                c = e["detectors"][label]
                assert c["to_oracle"] == pytest.approx(rows[(family, spec, scenario)]["add_s"] / oracle)
                assert c["minus_best_s"] == pytest.approx(c["add_s"] - adds[e["best_model_based"]])
    flagged = [label for entry in table.values() for label, d in entry["deployment"].items() if d["deployment_flag"]]
    text = markdown_population(table, [], "none", "cmd", board["meta"]["fa_budget"])
    assert text.count("FLAGGED |") == len(flagged)
