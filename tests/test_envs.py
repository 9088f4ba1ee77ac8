import pickle
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import delay_env  # noqa: F401  (registers the ids)
from agents.policies import RandomAttacker
from delay_env import MixtureSchedule, NoAttack, StepDelay
from delay_env.envs import (
    DelayAttackEnv,
    DelayAttackVectorEnv,
    DelayDetectEnv,
    DelayDetectVectorEnv,
    DetectorObservation,
    DetectorWrapper,
    ThresholdPolicy,
)
from detectors import (
    ChiSquareDetector,
    CUSUMDetector,
    IMMDelayDetector,
    MultipleHypothesisDetector,
    ShiryaevDelayDetector,
)

PLANT = delay_env.cruise_control()


def no_warnings(fn, *args, **kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    messages = [str(w.message) for w in caught]
    assert not messages, messages


def rollout(env, actions, seed):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated, truncated))
        if terminated or truncated:
            out.append(env.reset()[0])
    return out


def test_ids_are_registered_on_import_and_by_module_prefix():
    assert isinstance(gym.make("DelayAttack-v0").unwrapped, DelayAttackEnv)
    assert isinstance(gym.make("DelayDetect-v0").unwrapped, DelayDetectEnv)
    code = "import gymnasium as gym; e = gym.make('delay_env:DelayAttack-v0'); print(type(e.unwrapped).__name__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "DelayAttackEnv"


@pytest.mark.parametrize("env_id", ["DelayAttack-v0", "DelayDetect-v0"])
def test_gymnasium_and_sb3_check_env_pass_cleanly(env_id):
    no_warnings(gym_check_env, gym.make(env_id).unwrapped, skip_render_check=True)
    no_warnings(sb3_check_env, gym.make(env_id), warn=True)
    no_warnings(sb3_check_env, DetectorWrapper(DelayAttackEnv(), IMMDelayDetector(PLANT), observe_statistic=True))
    no_warnings(sb3_check_env, DetectorObservation(DelayDetectEnv()), warn=True)


@pytest.mark.parametrize("make", [lambda: gym.make("DelayAttack-v0"), lambda: gym.make("DelayDetect-v0")])
def test_flags_are_python_bools_and_observations_fresh(make):
    env = make()
    obs, _ = env.reset(seed=1)
    obs[:] = 1e6  # mutating a returned observation must not reach the env
    obs2, reward, terminated, truncated, _ = env.step(0)
    assert type(terminated) is bool and type(truncated) is bool and isinstance(reward, float)
    assert np.all(np.abs(obs2) < 1e5) and obs2.dtype == np.float32
    obs3 = env.step(0)[0]
    assert obs3 is not obs2 and not np.shares_memory(obs3, obs2)
    assert env.observation_space.contains(obs3)


@pytest.mark.parametrize("env_id", ["DelayAttack-v0", "DelayDetect-v0"])
def test_seeding_determinism(env_id):
    actions = [2] * 50 if env_id == "DelayAttack-v0" else [0] * 50
    a = rollout(gym.make(env_id), actions, seed=3)
    b = rollout(gym.make(env_id), actions, seed=3)
    c = rollout(gym.make(env_id), actions, seed=4)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal([s[0] for s in a[1:] if isinstance(s, tuple)],
                                  [s[0] for s in b[1:] if isinstance(s, tuple)])
    assert not np.array_equal(a[0], c[0])


def scalar_attack(**kw):
    return DetectorWrapper(DelayAttackEnv(horizon=60, **kw), IMMDelayDetector(PLANT), observe_statistic=True)


def compare_vector_with_scalars(venv, make_scalar, policy, n_steps, seed):
    """Every sub-env i of the vector env equals a single env seeded with seed + i, autoresets included."""
    n = venv.num_envs
    scalars = [make_scalar() for _ in range(n)]
    obs, _ = venv.reset(seed=seed)
    single = [env.reset(seed=seed + i)[0] for i, env in enumerate(scalars)]
    np.testing.assert_array_equal(obs, np.stack(single))
    pending_reset = [False] * n
    episodes = 0
    for k in range(n_steps):
        actions = np.array([policy(k, i) for i in range(n)])
        obs, reward, terminated, truncated, _ = venv.step(actions)
        for i, env in enumerate(scalars):
            if pending_reset[i]:  # next-step autoreset: the vector env resets, the action is ignored
                o, r, te, tr = env.reset()[0], 0.0, False, False
                pending_reset[i] = False
            else:
                o, r, te, tr, _ = env.step(int(actions[i]))
                if te or tr:
                    pending_reset[i] = True
                    episodes += 1
            np.testing.assert_array_equal(obs[i], o)
            assert reward[i] == pytest.approx(r, abs=1e-12) and terminated[i] == te and truncated[i] == tr
    return episodes


def test_attack_vector_env_matches_single_envs_step_for_step():
    venv = DelayAttackVectorEnv(num_envs=3, horizon=60, observe_statistic=True)
    episodes = compare_vector_with_scalars(venv, scalar_attack, lambda k, i: (k * (i + 1)) % 4, 300, seed=10)
    assert episodes >= 6  # alarms and truncations both happened
    one = gym.make_vec("DelayAttack-v0", num_envs=1, vectorization_mode="vector_entry_point", horizon=60,
                       observe_statistic=True)
    compare_vector_with_scalars(one, scalar_attack, lambda k, i: 3, 150, seed=0)


def test_detect_vector_env_matches_single_envs_step_for_step():
    scenario = MixtureSchedule(components=(NoAttack(), StepDelay(delay=3, start=(20, 300))), weights=(0.3, 0.7))

    def scalar():
        return DetectorObservation(DelayDetectEnv(scenario=scenario, horizon=400), "imm")

    venv = DelayDetectVectorEnv(num_envs=3, scenario=scenario, horizon=400, detector_observation="imm")
    episodes = compare_vector_with_scalars(venv, scalar, lambda k, i: int((k + i) % 97 == 0), 900, seed=5)
    assert episodes >= 3
    plain = DelayDetectVectorEnv(num_envs=2, scenario=scenario, horizon=320)
    compare_vector_with_scalars(plain, lambda: DelayDetectEnv(scenario=scenario, horizon=320), lambda k, i: 0, 700,
                                seed=2)


def test_same_step_autoreset_gives_the_same_episodes():
    def stream(mode, calls):
        venv = DelayAttackVectorEnv(num_envs=1, horizon=30, autoreset_mode=mode)
        out = [venv.reset(seed=1)[0][0]]
        for _ in range(calls):
            obs, reward, terminated, truncated, info = venv.step(np.array([2]))
            if mode == "same_step" and (terminated | truncated)[0]:
                out += [info["final_obs"][0], obs[0]]  # final observation, then the reset one
            else:
                out.append(obs[0])
        return out

    same = stream("same_step", 100)
    nxt = stream("next_step", 130)[: len(same)]  # next-step spends one extra call per reset
    np.testing.assert_array_equal(np.stack(same), np.stack(nxt))


def test_attack_rewards_alarm_and_info():
    env = gym.make("DelayAttack-v0", horizon=400, alarm_penalty=7.0)
    env.reset(seed=0)
    total, steps = 0.0, 0
    while True:
        obs, reward, terminated, truncated, info = env.step(5)
        total += reward
        steps += 1
        if terminated or truncated:
            break
    assert terminated and info["alarm"] and not info["false_alarm"] and info["onset"] == 0
    assert info["detection_step"] == steps - 1
    assert info["detection_delay"] == pytest.approx((steps - 1) * 0.1)
    assert total == pytest.approx(steps * 0.5 - 7.0)  # 0.5 s of delay per step, minus the alarm penalty
    # the detector saw exactly the delivered data: rerun it in batch on the episode
    bare = DelayAttackEnv(horizon=400)
    bare.reset(seed=0)
    ys, us = [], []
    for _ in range(steps):
        us.append(bare.core.u[0, 0])
        bare.step(5)
        ys.append(bare.core.delivered[0, 0])
    stat = IMMDelayDetector(PLANT).run(np.array([us[1:] + [0.0]]), np.array([ys]), x0=[60.0]).statistic[0]
    assert stat[-1] == pytest.approx(info["statistic"], abs=1e-12) and (stat[:-1] > 0.4).all()


def test_false_alarm_flag_before_any_delay():
    env = gym.make("DelayAttack-v0", horizon=3000)
    env.reset(seed=0)
    for _ in range(3000):
        obs, reward, terminated, truncated, info = env.step(0)
        if terminated:
            break
    assert terminated and info["false_alarm"] and info["onset"] == -1  # the paper's detector false-alarms


def test_detect_rewards_follow_add_and_pfa():
    env = DelayDetectEnv(horizon=4000, no_attack_share=0.0, false_alarm_cost=50.0)
    obs, info = env.reset(seed=3)
    onset = info["onset"]
    rewards = [env.step(0)[1] for _ in range(onset + 25)]
    assert all(r == 0.0 for r in rewards[:onset]) and all(r == pytest.approx(-0.1) for r in rewards[onset:])
    _, r, terminated, _, info = env.step(1)
    assert terminated and r == 0.0 and info["detection_delay"] == pytest.approx(2.5) and not info["false_alarm"]
    env.reset(seed=3)
    _, r, terminated, _, info = env.step(1)
    assert terminated and r == -50.0 and info["false_alarm"]


@pytest.mark.parametrize("make", [lambda: IMMDelayDetector(PLANT), lambda: ChiSquareDetector(PLANT),
                                  lambda: CUSUMDetector(PLANT), lambda: MultipleHypothesisDetector(PLANT),
                                  lambda: ShiryaevDelayDetector(PLANT)])
def test_detector_wrapper_and_vector_env_work_with_every_detector(make):
    env = DetectorWrapper(DelayAttackEnv(horizon=200), make(), observe_statistic=True)
    env.reset(seed=0)
    us, ys, stats = [], [], []
    for _ in range(200):
        us.append(env.unwrapped.core.u[0, 0])  # u_{t-1}, what the detector gets with y_t
        obs, _, terminated, truncated, info = env.step(4)
        ys.append(env.unwrapped.core.delivered[0, 0])
        stats.append(info["statistic"])
        if terminated or truncated:
            break
    k = len(stats)  # steps taken
    # the episode ended for the reason it reports, when it reports it
    if terminated:
        assert info["alarm"] and not truncated and info["detection_step"] == k - 1
        assert info["detection_delay"] == pytest.approx((k - 1) * 0.1)  # delayed from step 0 on
    else:
        assert truncated and k == 200 and not info["alarm"] and info["detection_step"] == -1
    assert obs[-1] == np.float32(info["statistic"])
    # the wrapper streamed exactly the delivered data: the batch run gives the same statistics and alarms
    result = make().run(np.array([us[1:] + [0.0]]), np.array([ys]), x0=[60.0])
    np.testing.assert_allclose(result.statistic[0], stats, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(result.alarm[0], [False] * (k - 1) + [terminated])
    # the vector env (one detector for all sub-envs, restarted per sub-env) equals the wrapped single envs
    venv = DelayAttackVectorEnv(num_envs=3, horizon=50, detector=make(), observe_statistic=True)
    episodes = compare_vector_with_scalars(
        venv, lambda: DetectorWrapper(DelayAttackEnv(horizon=50), make(), observe_statistic=True),
        lambda k, i: 2 * i, 120, seed=0)
    assert episodes >= 6


def test_threshold_policy_return_equals_the_imm_detectors_outcome():
    scenario = MixtureSchedule(components=(NoAttack(), StepDelay(delay=4, start=(50, 300))), weights=(0.3, 0.7))
    env = DetectorObservation(DelayDetectEnv(scenario=scenario, horizon=400, false_alarm_cost=50.0), "imm")
    policy = ThresholdPolicy(0.4)
    for seed in range(6):
        obs, info = env.reset(seed=seed)
        onset = info["onset"]
        core = env.unwrapped.core
        us, ys, ret, t = [0.0], [core.delivered[0, 0]], 0.0, 0
        while True:
            obs, reward, terminated, truncated, _ = env.step(int(policy(obs)))
            ret += reward
            if terminated or truncated:
                break
            us.append(core.u[0, 0])
            ys.append(core.delivered[0, 0])
            t += 1
        alarm = IMMDelayDetector(PLANT).run(np.array([us[1:] + [0.0]]), np.array([ys]), x0=[60.0]).alarm[0]
        tau = int(np.argmax(alarm)) if alarm.any() else None
        assert terminated == (tau is not None) and (tau is None or tau == t)
        end = 400 if tau is None else tau  # decisions 0 ... end - 1 waited
        expected = -50.0 if tau is not None and tau < onset else -0.1 * max(0, end - onset)
        assert ret == pytest.approx(expected)


@pytest.mark.slow
def test_pickle_round_trip_and_subprocess_vec_env():
    env = gym.make("DelayAttack-v0")
    env.reset(seed=0)
    env.step(1)
    clone = pickle.loads(pickle.dumps(env))
    for a in (2, 3, 0):
        np.testing.assert_array_equal(env.step(a)[0], clone.step(a)[0])
    from stable_baselines3.common.vec_env import SubprocVecEnv

    # spawned children import neither delay_env nor this module's main: the module prefix registers the id
    venv = SubprocVecEnv([lambda: gym.make("delay_env:DelayAttack-v0") for _ in range(2)], start_method="spawn")
    venv.seed(0)
    obs = venv.reset()
    obs, rewards, dones, infos = venv.step(np.array([1, 2]))
    assert obs.shape == (2, 5) and rewards.tolist() == pytest.approx([0.1, 0.2])
    venv.close()


@pytest.mark.parametrize("bad", [-1, 21, 2.0, np.array([1, 2])])
def test_invalid_actions_raise(bad):
    env = gym.make("DelayAttack-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)
    venv = DelayAttackVectorEnv(num_envs=2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        venv.step(np.array([bad, 0]) if np.ndim(bad) == 0 else np.array([1, 2, 3]))
    detect = DelayDetectEnv()
    detect.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        detect.step(2)


@pytest.mark.parametrize("make", [
    lambda: gym.make("DelayAttack-v0", observe_statistic="yes"),
    lambda: DetectorWrapper(DelayAttackEnv(), "imm", observe_statistic="yes"),
    lambda: DetectorWrapper(DelayAttackEnv(), "imm", terminate_on_alarm=1),
    lambda: DelayAttackVectorEnv(num_envs=2, observe_statistic="yes"),
    lambda: gym.make("DelayAttack-v0", detector=None, observe_statistic="no"),
])
def test_flags_must_be_bools(make):
    with pytest.raises(ValueError, match=r"(observe_statistic|terminate_on_alarm) must be a bool, got"):
        make()


@pytest.mark.parametrize("make", [lambda **kw: DelayAttackEnv(**kw), lambda **kw: DelayDetectEnv(**kw),
                                  lambda **kw: DelayAttackVectorEnv(num_envs=2, **kw),
                                  lambda **kw: DelayDetectVectorEnv(num_envs=2, **kw),
                                  lambda **kw: gym.make("DelayAttack-v0", **kw)])
def test_initial_state_must_fit_the_observation_bounds(make):
    for x0 in (1e308, -2e6, [1e7]):
        with pytest.raises(ValueError, match=r"x0 must keep the measurement within \+-1e\+06.*MEASUREMENT_BOUND"):
            make(x0=x0)
    for x0 in ("60", np.inf, [60.0, 61.0]):
        with pytest.raises(ValueError, match="x0"):
            make(x0=x0)
    env = make(x0=60.0 + 9e5)  # inside the bounds: accepted, and observed as given
    obs = env.reset(seed=0)[0]
    assert np.abs(obs).max() == pytest.approx(9e5, abs=5.0)  # the measurement deviation, noise included


@pytest.mark.parametrize("make", [DelayAttackVectorEnv, DelayDetectVectorEnv])
def test_vector_actions_must_be_shaped_num_envs(make):
    venv = make(num_envs=4)
    venv.reset(seed=0)
    for bad in (3, np.int64(1), [1, 0], np.zeros((4, 1), dtype=int)):
        with pytest.raises(ValueError, match=r"actions must have shape \(num_envs,\) = \(4,\).*got shape"):
            venv.step(bad)
    obs = venv.step([1, 0, 1, 0])[0]  # a list of num_envs actions is fine
    assert obs.shape[0] == 4


def test_the_largest_delay_has_the_detectors_name_and_the_old_one_is_deprecated():
    assert gym.make("DelayAttack-v0", max_delay=5).action_space.n == 6
    assert DelayAttackVectorEnv(num_envs=2, max_delay=5).single_action_space.n == 6
    with pytest.warns(DeprecationWarning, match="max_attack_delay is deprecated; use max_delay"):
        env = gym.make("DelayAttack-v0", max_attack_delay=7)
    assert env.action_space.n == 8
    with pytest.warns(DeprecationWarning, match="use max_delay"):
        assert RandomAttacker(max_attack_delay=3).max_delay == 3
    with pytest.raises(TypeError, match="deprecated spelling of max_delay; give max_delay only"):
        DelayAttackEnv(max_delay=5, max_attack_delay=7)


def test_bad_env_parameters_raise():
    for make, field in [(lambda: DelayAttackEnv(max_delay=0), "max_delay"),
                        (lambda: DelayAttackEnv(reward="fun"), "reward"),
                        (lambda: DelayAttackEnv(horizon=0), "horizon"),
                        (lambda: DelayDetectEnv(false_alarm_cost=-1.0), "false_alarm_cost"),
                        (lambda: DelayDetectEnv(no_attack_share=1.0), "no_attack_share"),
                        (lambda: DelayDetectEnv(horizon=100), "horizon"),
                        (lambda: DelayAttackVectorEnv(num_envs=0), "num_envs"),
                        (lambda: DelayAttackVectorEnv(autoreset_mode="never"), "autoreset_mode"),
                        (lambda: DetectorWrapper(DelayAttackEnv(), IMMDelayDetector(PLANT), alarm_penalty=-1),
                         "alarm_penalty")]:
        with pytest.raises(ValueError, match=field):
            make()


def test_class_docstrings_have_the_classic_control_sections():
    sections = ["## Description", "## Action Space", "## Observation Space", "## Rewards", "## Starting State",
                "## Episode End", "## Rendering", "## Arguments", "## Version History"]
    for cls in (DelayAttackEnv, DelayAttackVectorEnv, DelayDetectEnv, DelayDetectVectorEnv):
        missing = [s for s in sections if s not in cls.__doc__]
        assert not missing, (cls.__name__, missing)


def test_sb3_adapter_trains_on_the_native_vector_env():
    from stable_baselines3 import PPO

    from delay_env.envs.sb3 import SB3VecEnv

    venv = SB3VecEnv(DelayAttackVectorEnv(num_envs=4, horizon=40, autoreset_mode="same_step"))
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (4, 5)
    dones_seen = 0
    for _ in range(60):
        obs, rewards, dones, infos = venv.step(np.full(4, 1))
        for i in np.flatnonzero(dones):
            assert infos[i]["terminal_observation"].shape == (5,)
            dones_seen += 1
    assert dones_seen >= 4
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    with pytest.raises(ValueError, match="same_step"):
        SB3VecEnv(DelayAttackVectorEnv(num_envs=2))


def test_vector_env_accepts_a_list_of_seeds():
    venv = DelayAttackVectorEnv(num_envs=2)
    obs_list, _ = venv.reset(seed=[7, 3])
    single = [DelayAttackEnv().reset(seed=s)[0] for s in (7, 3)]
    np.testing.assert_array_equal(obs_list, np.stack(single))
    with pytest.raises(ValueError, match="seed"):
        venv.reset(seed=[1, 2, 3])


def test_detectors_by_registry_name():
    env = gym.make("DelayAttack-v0", detector="cusum")
    assert isinstance(env.unwrapped, DelayAttackEnv) and isinstance(env.get_wrapper_attr("detector"), CUSUMDetector)
    venv = DelayAttackVectorEnv(num_envs=2, detector="chi2")
    assert isinstance(venv.tracker.detector, ChiSquareDetector)
    with pytest.raises(ValueError, match="unknown detector"):
        gym.make("DelayAttack-v0", detector="nope")
