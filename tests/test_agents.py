"""Attackers: a tiny training run beats the random floor on an easy configuration; save/load; evaluation."""

import json
import tempfile

import numpy as np
import pytest

from agents.config import TrainConfig, load_hyperparams, make_vector_env
from agents.evaluate import load_model
from agents.evaluate import main as evaluate_main
from agents.policies import RandomAttacker, ScriptedAttacker
from agents.rollout import evaluate_attacker
from agents.train import train
from delay_env import StepDelay

# Easy: the IMM detector with a threshold so low it never alarms, so the largest delay is always safe and
# the best return is 2.0 delay-seconds per step (20 steps of 0.1 s).
EASY = dict(detector="imm", detector_kwargs={"threshold": 1e-12})


def easy_config(timesteps: int, seed: int = 0) -> TrainConfig:
    hp = load_hyperparams("ppo")
    hp.update(n_envs=8, n_steps=64, batch_size=128, n_epochs=8, learning_rate=3e-3, ent_coef=0.0,
              env_kwargs={"horizon": 50, "alarm_penalty": 10.0})
    return TrainConfig(algo="ppo", timesteps=timesteps, seed=seed, hyperparams=hp, **EASY)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A model of a short training (its files and commands, not its skill, are what the tests below use)."""
    out = tmp_path_factory.mktemp("run")
    path = train(easy_config(1024), out, progress_bar=False, eval_freq=512, eval_episodes=2)
    return path, out


@pytest.mark.slow
def test_tiny_training_improves_over_the_random_policy(tmp_path):
    path = train(easy_config(6000), tmp_path, progress_bar=False, eval_freq=3000, eval_episodes=4)
    model, config = load_model(path)
    venv = make_vector_env(config, n_envs=8, autoreset_mode="next_step")
    learned, _ = evaluate_attacker(model, venv, episodes=40, seed=123)
    random, _ = evaluate_attacker(RandomAttacker(seed=1), make_vector_env(config, n_envs=8, autoreset_mode="next_step"),
                                  episodes=40, seed=123)
    # random averages 10 steps of delay (1.0 delay-s per step, 50 per episode)
    assert random.mean_return == pytest.approx(50.0, abs=4 * random.return_se + 1)
    assert learned.mean_return > random.mean_return + 4 * np.hypot(learned.return_se, random.return_se)
    assert learned.mean_delay_steps > 14


def test_save_load_round_trip_gives_the_same_actions(trained):
    path, out = trained
    model, config = load_model(path)
    assert config.timesteps == 1024 and config.detector_kwargs == {"threshold": 1e-12}
    assert (out / "config.yml").exists() and (out / "best" / "best_model.zip").exists()
    obs = np.random.default_rng(0).normal(size=(16, 5)).astype(np.float32)
    again, _ = load_model(path)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], again.predict(obs, deterministic=True)[0])


def test_evaluation_command_writes_its_report(trained, capsys):
    path, out = trained
    evaluate_main([str(path), "--episodes", "8", "--n-envs", "4"])
    printed = capsys.readouterr().out
    assert "stealthy damage" in printed and "command: python -m agents.evaluate" in printed
    report = json.loads((out / "evaluation.json").read_text())
    assert report["episodes"] == 8 and 0 <= report["detection_rate"] <= 1
    assert (out / "schedule.png").stat().st_size > 1000


def test_scripted_attacker_plays_its_schedule():
    config = easy_config(1)
    venv = make_vector_env(config, n_envs=3, autoreset_mode="next_step")
    attacker = ScriptedAttacker(StepDelay(delay=7, start=10), horizon=50)
    report, traces = evaluate_attacker(attacker, venv, episodes=6, seed=0, record=1)
    np.testing.assert_array_equal(traces[0]["delay"], [0] * 10 + [7] * 40)
    assert report.stealthy_damage == pytest.approx(40 * 0.7)
    with pytest.raises(ValueError, match="max_delay"):
        ScriptedAttacker(StepDelay(delay=30, start=0), horizon=50)


def test_bad_training_arguments(capsys):
    with pytest.raises(ValueError, match="algo"):
        load_hyperparams("sac")
    with pytest.raises(ValueError, match="no entry 'CartPole-v1'"):
        load_hyperparams("ppo", entry="CartPole-v1")
    from agents.train import main as train_main

    with pytest.raises(SystemExit) as exit_info:  # a usage error, not a traceback
        train_main(["--timesteps", "0"])
    assert exit_info.value.code == 2 and "argument --timesteps: must be >= 1, got 0" in capsys.readouterr().err


def test_a_learned_attack_is_a_leaderboard_scenario(trained):
    from experiments.board.suite import Scenario
    from experiments.board.work import Task, run_task

    path, _ = trained
    scenario = Scenario("learned", "tiny", None, 120, 5, learned_model=str(path))
    u, y, onset, x0 = scenario.simulate(0, 3)
    assert u.shape == y.shape == (3, 120) and np.all(onset == 0)  # it delays from the first step
    again = scenario.simulate(1, 2)
    np.testing.assert_array_equal(again[1], y[1:])  # run r is the same whatever the chunking
    result = run_task(Task("cusum", "{}", scenario, 0, 3, (15.0,)))
    assert result["status"] == "ok" and len(result["tau"][0]) == 3
    # on the board: calibrated on whole episodes (its onsets are known only by running it), no bound row
    from delay_env import NoAttack
    from experiments.leaderboard import in_process, leaderboard

    calibration = Scenario("calibration", "no attack", NoAttack(), 400, 1)
    rows, _ = leaderboard([("cusum", "{}")], [calibration, scenario], runs=4, chunk_runs=4, calibration_runs=20,
                          fa_budget=0.05, submit=in_process(), cache=None, progress=False)
    assert {(r["detector"], r["variant"], r["status"]) for r in rows} == {
        ("cusum", "default", "ok"), ("cusum", "calibrated", "ok"), ("null", "reference", "ok"),
        ("perfect", "reference", "ok")}


def test_training_is_deterministic_for_a_seed(tmp_path):
    import torch

    params = []
    for k in range(2):
        path = train(easy_config(512, seed=3), tmp_path / str(k), progress_bar=False, eval_freq=10_000,
                     eval_episodes=1)
        model, _ = load_model(path)
        params.append(torch.cat([p.detach().flatten() for p in model.policy.parameters()]))
    assert torch.equal(params[0], params[1])


def test_every_ppo_user_builds_its_model_from_a_hyperparameters_file():
    """agents.train, the stress test's attackers and the RL detector share one model builder and one set of
    YAML files: each entry loads and builds its algorithm (the RecurrentPPO entry included)."""
    from stable_baselines3.common.vec_env import VecMonitor

    from agents.train import make_model
    from delay_env.envs.sb3 import SB3VecEnv

    venv = VecMonitor(SB3VecEnv(make_vector_env(easy_config(64), n_envs=4)))
    for algo, entry in (("ppo", "DelayAttack-v0"), ("ppo", "stress-test"), ("recurrent-ppo", "stress-test"),
                        ("ppo", "DelayDetect-v0")):
        hp = load_hyperparams(algo, entry=entry)
        model = make_model(algo, venv, hp, seed=0)
        assert model.n_steps == hp["n_steps"] and model.learning_rate == hp["learning_rate"], (algo, entry)
    assert type(make_model("recurrent-ppo", venv, load_hyperparams("recurrent-ppo", entry="stress-test"),
                           seed=0)).__name__ == "RecurrentPPO"


def test_a_library_model_leaves_no_log_folder_in_the_temporary_directory(tmp_path, monkeypatch):
    from stable_baselines3 import PPO

    from agents.train import build_model

    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    build_model(easy_config(64)).learn(64)
    assert list(tmp_path.glob("SB3-*")) == []
    # SB3's default logger does make one (what the library's model avoids)
    PPO("MlpPolicy", build_model(easy_config(64)).get_env(), n_steps=64, batch_size=64, device="cpu").learn(64)
    assert len(list(tmp_path.glob("SB3-*"))) == 1
