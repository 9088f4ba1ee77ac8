"""The ecosystem's idioms with the bare ids: SB3's make_vec_env / PPO / VecNormalize / SubprocVecEnv, and
gymnasium's specs (``gym.make(env.spec)``, ``env.spec.to_json()``)."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

import delay_env
from delay_env.envs import DelayAttackEnv, DelayDetectEnv, DetectorObservation, DetectorWrapper
from detectors import ChiSquareDetector, CUSUMDetector, IMMDelayDetector


def test_make_vec_env_ppo_learn_vec_normalize_save_and_load(tmp_path):
    venv = make_vec_env("DelayAttack-v0", n_envs=4, seed=0, env_kwargs={"horizon": 100})
    assert isinstance(venv, DummyVecEnv) and venv.render_mode == "rgb_array"  # SB3 asks for rgb_array
    assert isinstance(venv.envs[0].unwrapped, DelayAttackEnv)
    venv = VecNormalize(venv)
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=1, seed=0, device="cpu")
    model.learn(4096)
    assert model.num_timesteps == 4096
    model.save(tmp_path / "ppo")
    venv.save(tmp_path / "vecnormalize.pkl")
    again = VecNormalize.load(tmp_path / "vecnormalize.pkl",
                              make_vec_env("DelayAttack-v0", n_envs=4, seed=0, env_kwargs={"horizon": 100}))
    np.testing.assert_array_equal(again.obs_rms.mean, venv.obs_rms.mean)
    assert venv.obs_rms.count > 4096  # the statistics saw every step
    loaded = PPO.load(tmp_path / "ppo", env=again, device="cpu")
    obs = venv.normalize_obs(venv.get_original_obs())
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_ppo_with_the_bare_id():
    model = PPO("MlpPolicy", "DelayAttack-v0", n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(64)
    assert model.num_timesteps == 64
    assert isinstance(model.get_env().envs[0].unwrapped, DelayAttackEnv)


@pytest.mark.slow
def test_subproc_vec_env_with_the_bare_id():
    # the child processes never import delay_env themselves: the forkserver does, as `import delay_env` asks
    venv = make_vec_env("DelayAttack-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    try:
        obs = venv.reset()
        single = [gym.make("DelayAttack-v0").reset(seed=i)[0] for i in range(2)]  # make_vec_env: seed + i
        np.testing.assert_array_equal(obs, np.stack(single))
        obs, rewards, dones, infos = venv.step(np.array([1, 2]))
        assert rewards.tolist() == pytest.approx([0.1, 0.2]) and not dones.any()
        assert [info["delay"] for info in infos] == [1, 2]
    finally:
        venv.close()


def rollout(env, actions, seed):
    out = [env.reset(seed=seed)[0]]
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(a)
        out += [obs, reward, terminated, truncated]
        if terminated or truncated:
            out.append(env.reset()[0])
    return out


def stack(env):
    names = []
    while env is not env.unwrapped:
        names.append(type(env).__name__)
        env = env.env
    return names + [type(env).__name__]


SPEC_CASES = {
    "default": (lambda: gym.make("DelayAttack-v0", horizon=80), [3] * 100),
    "cusum with kwargs": (lambda: gym.make("DelayAttack-v0", horizon=80, detector="cusum",
                                           detector_kwargs={"threshold": 4.0}, observe_statistic=True), [2] * 100),
    "imm threshold": (lambda: gym.make("DelayAttack-v0", horizon=80, detector_kwargs={"threshold": 0.6},
                                       alarm_penalty=3.0), [4] * 100),
    "wrapped by hand": (lambda: DetectorWrapper(gym.make("DelayAttack-v0", detector=None, horizon=80), "chi2",
                                                observe_statistic=True), [3] * 100),
    "detect + observation": (lambda: DetectorObservation(gym.make("DelayDetect-v0", no_attack_share=0.0), "imm",
                                                         {"threshold": 0.3}), [0] * 100),
}


@pytest.mark.parametrize("case", SPEC_CASES)
def test_gym_make_of_the_spec_and_its_json_rebuild_the_same_env(case):
    make, actions = SPEC_CASES[case]
    env = make()
    text = env.spec.to_json()
    spec = EnvSpec.from_json(text)
    assert spec == env.spec and spec.to_json() == text
    expected = rollout(env, actions, seed=7)
    for again in (gym.make(env.spec), gym.make(spec)):
        assert stack(again) == stack(env)
        got = rollout(again, actions, seed=7)
        for a, b in zip(expected, got, strict=True):
            np.testing.assert_array_equal(a, b)


def test_spec_strings_and_detector_kwargs_build_the_named_detector():
    env = gym.make(gym.make("DelayAttack-v0", detector="cusum", detector_kwargs={"threshold": 4.0}).spec)
    detector = env.get_wrapper_attr("detector")
    assert isinstance(detector, CUSUMDetector) and detector.threshold == 4.0
    imm = gym.make("DelayAttack-v0", detector_kwargs={"threshold": 0.6}).get_wrapper_attr("detector")
    assert isinstance(imm, IMMDelayDetector) and imm.threshold == 0.6 and imm.max_delay == 10  # paper's N kept
    wrapper = DetectorWrapper(DelayAttackEnv(), "chi2")
    assert isinstance(wrapper.detector, ChiSquareDetector)
    venv = gym.make_vec("DelayAttack-v0", num_envs=2, vectorization_mode="vector_entry_point",
                        detector_kwargs={"threshold": 0.3})
    assert venv.tracker.detector.threshold == 0.3


def test_a_detector_object_still_works_but_is_not_spec_serialisable():
    plant = delay_env.cruise_control()
    env = gym.make("DelayAttack-v0", detector=IMMDelayDetector(plant), horizon=30)
    env.reset(seed=0)
    assert "statistic" in env.step(1)[4]
    with pytest.raises(TypeError, match="not JSON serializable"):
        env.spec.to_json()
    hand = DetectorWrapper(DelayAttackEnv(), IMMDelayDetector(plant), 5.0)  # the old positional call
    assert hand.alarm_penalty == 5.0
    with pytest.raises(ValueError, match="detector_kwargs"):
        DetectorWrapper(DelayAttackEnv(), IMMDelayDetector(plant), detector_kwargs={"threshold": 0.5})
    for bad in ("threshold=0.5", {1: 2}):
        with pytest.raises(ValueError, match="detector_kwargs"):
            gym.make("DelayAttack-v0", detector_kwargs=bad)
    with pytest.raises(ValueError, match="detector_kwargs"):
        gym.make("DelayAttack-v0", detector=None, detector_kwargs={"threshold": 0.5})
    with pytest.raises(ValueError, match="detector_kwargs"):
        DetectorObservation(DelayDetectEnv(), IMMDelayDetector(plant), {"threshold": 0.5})
