"""The envs in the realistic family: the human driver and the sensor noise after the channel remove the
paper model's two leaks from what an agent sees; the default stays the paper's loop."""

import gymnasium as gym
import numpy as np
import pytest

import delay_env  # noqa: F401 - registers the ids
from delay_env.plant import HumanDriver, ProportionalController, family_loop


def detect_episode(family: str, seed: int, steps: int = 600):
    """(u_{t-1}, delivered y_t) that a DelayDetect agent sees, under a 0.5 s delay from step 100."""
    from delay_env.attacks import StepDelay

    env = gym.make("DelayDetect-v0", family=family, scenario=StepDelay(delay=5, start=100), horizon=steps)
    obs, _ = env.reset(seed=seed)
    seen = [obs]
    for _ in range(steps - 1):
        obs, *_ = env.step(0)
        seen.append(obs)
    seen = np.array(seen, dtype=np.float64)
    return seen[:, 0], seen[:, 1] + 60.0  # u_{t-1}, y_t (the observation is y - ref)


def test_default_family_is_the_paper_loop_and_realistic_is_the_human_driver():
    env = gym.make("DelayDetect-v0")
    assert type(env.unwrapped.logic.controller) is ProportionalController
    assert not env.unwrapped.logic.core.noise_after_channel
    env = gym.make("DelayAttack-v0", family="realistic")
    assert type(env.unwrapped.logic.controller) is HumanDriver and env.unwrapped.logic.core.noise_after_channel
    with pytest.raises(ValueError, match="family must be one of"):
        gym.make("DelayDetect-v0", family="lab")
    with pytest.raises(ValueError, match="closed_loop_from"):
        family_loop("realistic", ProportionalController(), closed_loop_from=3)


@pytest.mark.parametrize("family", ["paper", "realistic"])
def test_leaks_exist_in_the_paper_family_only(family):
    u_prev, y = detect_episode(family, seed=3)
    # leak 1: 60 - u_{t-1} is the undelayed measurement of the previous step, i.e. y_{t-1} before the onset
    inverted = np.abs((60.0 - u_prev[1:100]) - y[:99])
    # leak 2: the first 5 deliveries after the onset repeat deliveries made before it, bit for bit
    repeats = sum(y[t] in set(y[t - 30:t]) for t in range(100, 300))
    if family == "paper":
        assert inverted.max() < 1e-9 and repeats == 5
    else:
        assert inverted.min() > 1e-6 and repeats == 0


@pytest.mark.parametrize("env_id", ["DelayAttack-v0", "DelayDetect-v0"])
def test_realistic_family_spec_round_trip_and_vector_twin(env_id):
    env = gym.make(env_id, family="realistic")
    obs, _ = env.reset(seed=5)
    same = gym.make(gym.envs.registration.EnvSpec.from_json(env.spec.to_json()))
    np.testing.assert_array_equal(same.reset(seed=5)[0], obs)
    venv = gym.make_vec(env_id, num_envs=1, vectorization_mode="vector_entry_point", family="realistic")
    vobs, _ = venv.reset(seed=5)
    np.testing.assert_array_equal(vobs[0], obs)
    for _ in range(50):
        action = 1 if env_id == "DelayAttack-v0" else 0
        obs, *_ = env.step(action)
        vobs, *_ = venv.step(np.array([action]))
        np.testing.assert_array_equal(vobs[0], obs)


def test_realistic_envs_pass_the_checkers():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    for env_id in ("DelayAttack-v0", "DelayDetect-v0"):
        env = gym.make(env_id, family="realistic")
        check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(env, warn=False)


# -- population families: every episode its own driver and plant ---------------------------------------------

@pytest.mark.parametrize("env_id", ["DelayAttack-v0", "DelayDetect-v0"])
@pytest.mark.parametrize("family", ["population", "shifted"])
def test_population_envs_draw_each_episode_its_own_loop_from_the_ranges(env_id, family):
    from delay_env.population import PARAMETERS, POPULATIONS

    env = gym.make(env_id, family=family)
    loops = [env.reset(seed=seed)[1]["loop"] for seed in (0, 1, 0)]
    assert loops[0] == loops[2] and loops[0] != loops[1]  # a seed's loop, another seed's another
    again = env.reset()[1]["loop"]  # the next episode of the same stream: a new draw
    assert again != loops[0]
    for name in PARAMETERS:
        low, high = getattr(POPULATIONS[family], name)
        assert all(low <= loop[name] <= high for loop in (*loops, again)), name
    core = env.unwrapped.logic.core  # the drawn loop is the one that runs, the detectors see the nominal plant
    assert repr(env.unwrapped.logic.plant) == repr(gym.make(env_id, family="realistic").unwrapped.logic.plant)
    assert core.loops.own.all() and not np.allclose(core.loops.gain, core.loops.nominal["gain"])


def test_population_vector_env_matches_single_envs_step_for_step():
    from delay_env.envs import DelayAttackEnv, DelayAttackVectorEnv
    from delay_env.envs.detection import DetectorWrapper
    from tests.test_envs import compare_vector_with_scalars

    venv = DelayAttackVectorEnv(num_envs=3, horizon=60, family="population", observe_statistic=True)

    def scalar():
        return DetectorWrapper(DelayAttackEnv(horizon=60, family="population"), "imm", observe_statistic=True)

    episodes = compare_vector_with_scalars(venv, scalar, lambda k, i: (k * (i + 1)) % 4, 240, seed=4)
    assert episodes >= 3
    assert venv.logic.loop_values["gain"].shape == (3,)


@pytest.mark.parametrize("env_id", ["DelayAttack-v0", "DelayDetect-v0"])
def test_population_envs_pass_the_checkers(env_id):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    check_env(gym.make(env_id, family="population").unwrapped, skip_render_check=True)
    sb3_check_env(gym.make(env_id, family="shifted"), warn=True)
