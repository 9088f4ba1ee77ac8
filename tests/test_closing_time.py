"""A per-run, per-episode closing step: the cruise controller engages at a random time the attacker does not know.

The core's per-run ``closes_at`` (compiled == numpy, == a controller closing at the same step), the envs'
``closed_loop_from=(first, last)`` draws (in range, reproducible, single env == vector sub-env, not in the
observation, independent of the actions), the "damage" reward counted from the closing step on, validation
and the environment checkers.
"""

import pickle
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import delay_env  # noqa: F401  (registers the ids)
from delay_env import HumanDriver, NoAttack, ProportionalController, cruise_control
from delay_env.core import NOISE_BLOCK, LoopCore
from delay_env.envs import DelayAttackEnv, DelayAttackVectorEnv

PLANT = cruise_control()
#: (human driver, noise after the channel): the paper's loop, the realistic one and the two mixed ones
LOOPS = [(False, False), (True, True), (True, False), (False, True)]


def controller_of(human: bool, closed_loop_from=None) -> ProportionalController:
    return (HumanDriver if human else ProportionalController)(closed_loop_from=closed_loop_from)


def no_warnings(fn, *args, **kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    messages = [str(w.message) for w in caught]
    assert not messages, messages


# --- the core -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("human, noise_after_channel", LOOPS)
def test_compiled_core_equals_numpy_core_with_per_run_closing_steps(human, noise_after_channel):
    """Per-run closing steps (never, at once, mid-block, beyond a noise block), restarts with new closing
    steps or the controller's own (None), both step orders, across a noise block: bit for bit."""
    n = 6
    cores = [LoopCore(PLANT, controller_of(human, 70), n, 12, backend=b, noise_after_channel=noise_after_channel)
             for b in ("auto", "numpy")]
    assert cores[0].compiled and not cores[1].compiled
    first = np.array([-1, 0, 5, 40, 300, NOISE_BLOCK + 100])
    for core in cores:
        assert (core.closes_at == 70).all()  # the controller's own until a reset says otherwise
        core.reset_runs(np.arange(n), [np.random.default_rng(i) for i in range(n)], np.full((n, 1), 60.0),
                        closes_at=first)
        np.testing.assert_array_equal(core.closes_at, first)
    rng = np.random.default_rng(0)
    for k in range(NOISE_BLOCK + 300):
        delay = rng.integers(0, 13, size=n)
        active = rng.random(n) > 0.02
        for core in cores:
            if k % 2:
                core.step(delay, active)
            else:
                core.move_and_deliver(delay, active)
        restart = np.flatnonzero(~active)
        closes = None if k % 3 == 0 else rng.integers(-1, 60, size=restart.size)
        for core in cores:
            core.reset_runs(restart, [core.rngs[r] for r in restart], np.full((restart.size, 1), 55.0),
                            closes_at=closes)
        for name in ("state", "clock", "perceived", "_bias", "_hist", "_clean"):
            np.testing.assert_array_equal(getattr(cores[0], name), getattr(cores[1], name), err_msg=name)
    # whole horizons (the simulator's path, with records)
    delay = np.random.default_rng(1).integers(0, 13, size=(n, NOISE_BLOCK + 200))
    records = []
    for core in cores:
        core.reset_runs(np.arange(n), [np.random.default_rng(10 + i) for i in range(n)], np.full((n, 1), 60.0),
                        closes_at=first)
        records.append(core.run(delay))
    for name, a, b in zip(("x", "y_true", "y", "u"), *records, strict=True):
        np.testing.assert_array_equal(a, b, err_msg=name)


@pytest.mark.parametrize("backend", ["auto", "numpy"])
@pytest.mark.parametrize("human, noise_after_channel", LOOPS)
def test_a_run_closing_at_k_equals_a_controller_closing_at_k(backend, human, noise_after_channel):
    closes = [0, 17, 450, -1]
    n_steps = NOISE_BLOCK + 100
    delay = np.random.default_rng(3).integers(0, 9, size=(len(closes), n_steps))
    mixed = LoopCore(PLANT, controller_of(human), len(closes), 8, backend=backend,
                     noise_after_channel=noise_after_channel)
    mixed.reset_runs(np.arange(len(closes)), [np.random.default_rng(20 + i) for i in range(len(closes))],
                     np.full((len(closes), 1), 60.0), closes_at=closes)
    runs = mixed.run(delay)
    for i, k in enumerate(closes):
        own = LoopCore(PLANT, controller_of(human, None if k < 0 else k), 1, 8, backend=backend,
                       noise_after_channel=noise_after_channel)
        own.reset_runs(np.arange(1), [np.random.default_rng(20 + i)], np.full((1, 1), 60.0))
        assert own.closes_at[0] == k
        for name, a, b in zip(("x", "y_true", "y", "u"), runs, own.run(delay[i : i + 1]), strict=True):
            np.testing.assert_array_equal(a[i : i + 1], b, err_msg=f"{name} of run {i} (closing at {k})")
    # the closing step matters: run 2 follows a never-closed run with its generator up to x_450, not after
    never = LoopCore(PLANT, controller_of(human), 1, 8, backend=backend, noise_after_channel=noise_after_channel)
    never.reset_runs(np.arange(1), [np.random.default_rng(22)], np.full((1, 1), 60.0))
    x_never = never.run(delay[2:3])[0][0, :, 0]
    np.testing.assert_array_equal(runs[0][2, :451, 0], x_never[:451])
    assert np.abs(runs[0][2, 451:, 0] - x_never[451:]).max() > 1.0


def test_core_closing_steps_survive_pickling_and_are_validated():
    core = LoopCore(PLANT, ProportionalController(), 3, 5)
    core.reset_runs(np.arange(3), [np.random.default_rng(i) for i in range(3)], np.full((3, 1), 60.0),
                    closes_at=[-1, 4, 9])
    copy = pickle.loads(pickle.dumps(core))
    np.testing.assert_array_equal(copy.closes_at, [-1, 4, 9])
    assert np.shares_memory(copy.closes_at, copy.clock)
    delay = np.full((3, 30), 5)
    for a, b in zip(core.run(delay), copy.run(delay), strict=True):
        np.testing.assert_array_equal(a, b)
    for bad in ([1, 2], [1.0, 2.0, 3.0], [-2, 0, 0], "abc", [True, False, True]):
        with pytest.raises(ValueError, match="closes_at"):
            core.reset_runs(np.arange(3), list(core.rngs), np.full((3, 1), 60.0), closes_at=bad)


def test_controllers_take_a_per_run_closed_mask():
    y_true, y_delayed = np.array([[50.0], [58.0]]), np.array([[59.0], [61.0]])
    paper = ProportionalController(closed_loop_from=100)
    np.testing.assert_array_equal(paper.act(y_true, y_delayed, np.array([3, 3]), delayed=np.array([True, False])),
                                  [[1.0], [2.0]])
    np.testing.assert_array_equal(paper.act(y_true, y_delayed, np.array([3, 3])), [[5.0], [2.0]])  # the own
    human = HumanDriver(closed_loop_from=0)
    u = human.act(y_true, y_delayed, np.array([3, 3]), delayed=np.array([False, True]))
    np.testing.assert_allclose(u, [[0.15 * 10.0], [-1.0]], rtol=1e-12)
    with pytest.raises(ValueError, match="delayed"):
        paper.act(y_true, y_delayed, 3, delayed=np.array([1, 0]))


# --- the environments -----------------------------------------------------------------------------------------

def episode_draws(env, seed: int, n_episodes: int) -> list[int]:
    draws = [env.reset(seed=seed)[1]["closes_at"]]
    draws += [env.reset()[1]["closes_at"] for _ in range(n_episodes - 1)]
    return draws


def test_draws_lie_in_the_range_differ_across_episodes_and_repeat_for_a_seed():
    env = DelayAttackEnv(closed_loop_from=(100, 500), horizon=5)
    draws = episode_draws(env, 11, 60)
    assert all(isinstance(d, int) and 100 <= d <= 500 for d in draws)
    assert len(set(draws)) > 50  # 60 draws from 401 values
    assert draws == episode_draws(env, 11, 60)
    other = episode_draws(env, 12, 60)
    assert other != draws
    narrow = episode_draws(DelayAttackEnv(closed_loop_from=[3, 5], horizon=5), 0, 60)  # a JSON list
    assert set(narrow) == {3, 4, 5}  # both ends included
    assert episode_draws(DelayAttackEnv(closed_loop_from=(7, 7), horizon=5), 0, 3) == [7, 7, 7]
    assert env.logic.closes_at.dtype == np.int64 and env.logic.closes_at[0] == other[-1]
    # None and a fixed step: the same as before, constant
    assert episode_draws(DelayAttackEnv(horizon=5), 0, 2) == [-1, -1]
    assert episode_draws(DelayAttackEnv(closed_loop_from=40, horizon=5), 0, 2) == [40, 40]


@pytest.mark.parametrize("family", ["paper", "realistic"])
def test_single_env_equals_vector_sub_env(family):
    seed, n_envs, horizon, n_episodes = 30, 3, 7, 5
    venv = DelayAttackVectorEnv(n_envs, closed_loop_from=(2, 5), horizon=horizon, detector=None, family=family)
    _, info = venv.reset(seed=seed)
    vec_draws, vec_x = [info["closes_at"].copy()], []
    for step in range(n_episodes * (horizon + 1) - 1):
        _, _, _, truncated, info = venv.step(np.full(n_envs, 2))
        assert info["closes_at"].dtype == np.int64
        np.testing.assert_array_equal(info["closes_at"], venv.logic.closes_at)
        if truncated.any():
            assert truncated.all()
            vec_x.append(venv.logic.core.x[:, 0].copy())
        if step % (horizon + 1) == horizon:  # the autoreset step: the new episodes' closing steps
            vec_draws.append(info["closes_at"].copy())
    for i in range(n_envs):
        env = DelayAttackEnv(closed_loop_from=(2, 5), horizon=horizon, family=family)
        _, info = env.reset(seed=seed + i)  # sub-env i of a vector env seeded s is seeded s + i
        draws, xs = [info["closes_at"]], []
        for episode in range(n_episodes):
            for _ in range(horizon):
                _, _, _, truncated, step_info = env.step(2)
                assert step_info["closes_at"] == draws[-1]
            assert truncated
            xs.append(env.logic.core.x[0, 0])
            if episode < n_episodes - 1:
                draws.append(env.reset()[1]["closes_at"])
        assert draws == [int(d[i]) for d in vec_draws]
        np.testing.assert_array_equal(xs, [x[i] for x in vec_x])
    assert len({int(d) for draws in vec_draws for d in draws}) > 1


@pytest.mark.parametrize("family", ["paper", "realistic"])
def test_the_noise_does_not_depend_on_the_actions(family):
    """Same seed, attacked vs zero actions: the same closing steps and, while the loop is open, the same
    true trajectory (common random numbers); after the closing step the attack changes it."""
    horizon = 300
    runs = {}
    for name in ("attacked", "clean"):
        env = DelayAttackEnv(closed_loop_from=(50, 150), horizon=horizon, family=family, max_delay=12)
        actions = np.random.default_rng(9).integers(1, 13, size=2 * horizon) if name == "attacked" else None
        closes, xs = [], []
        for episode in range(2):
            _, info = env.reset(seed=5) if episode == 0 else env.reset()
            closes.append(info["closes_at"])
            x = [env.logic.core.x[0, 0]]
            for t in range(horizon):
                env.step(0 if actions is None else int(actions[episode * horizon + t]))
                x.append(env.logic.core.x[0, 0])
            xs.append(np.array(x))
        runs[name] = closes, xs
    (closes, attacked), (clean_closes, clean) = runs["attacked"], runs["clean"]
    assert closes == clean_closes and closes[0] != closes[1]
    for k, a, c in zip(closes, attacked, clean, strict=True):
        assert 50 <= k <= 150
        np.testing.assert_array_equal(a[: k + 1], c[: k + 1])  # x_0 ... x_k: inputs u_0 ... u_{k-1} open loop
        assert np.abs(a[k + 1 :] - c[k + 1 :]).max() > 1.0


def test_the_closing_step_is_not_observed():
    """Two ranges whose draws differ, same seed: identical observations until the earlier closing step."""
    obs = []
    for closing in ((100, 100), (300, 300)):
        env = DelayAttackEnv(closed_loop_from=closing, horizon=400)
        o, info = env.reset(seed=3)
        assert info["closes_at"] == closing[0] and env.observation_space.shape == (5,)
        rows = [o]
        for _ in range(100):
            rows.append(env.step(7)[0])
        obs.append(np.array(rows))
    np.testing.assert_array_equal(obs[0], obs[1])


def test_the_realistic_driver_hands_over_at_the_drawn_step():
    env = DelayAttackEnv(family="realistic", closed_loop_from=(30, 40), horizon=100)
    _, info = env.reset(seed=4)
    k, core, driver = info["closes_at"], env.logic.core, env.logic.controller
    assert isinstance(driver, HumanDriver) and driver.closed_loop_from is None and 30 <= k <= 40
    for t in range(100):
        perceived = core.perceived[0, 0]
        env.step(6)
        if t < k:  # the driver on his perception z_t
            expected = np.clip(driver.gain * (60.0 - perceived), -5.0, 5.0)
        else:  # the cruise controller on the delivered (delayed) y_t
            expected = np.clip(driver.cruise_gain * (60.0 - core.delivered[0, 0]), -5.0, 5.0)
        assert core.u[0, 0] == pytest.approx(float(expected), rel=1e-12, abs=1e-12), t


def test_damage_reward_counts_only_once_the_loop_is_closed():
    env = DelayAttackEnv(reward="damage", closed_loop_from=(20, 60), horizon=200)
    _, info = env.reset(seed=2)
    k, logic = info["closes_at"], env.logic
    rewards, truth = [], []
    for _ in range(200):
        _, reward, _, _, _ = env.step(12)
        rewards.append(reward)
        truth.append(float(((logic.core.x @ logic.plant.C.T - logic.ref) ** 2).sum() * logic.plant.dt))
    rewards, truth = np.array(rewards), np.array(truth)
    assert 20 <= k <= 60
    assert (rewards[:k] == 0).all() and truth[:k].mean() > 0  # the driver's error does not count
    assert (rewards[k:] > 0).all()
    np.testing.assert_allclose(rewards[k:], truth[k:], rtol=1e-12, atol=0)
    # the vector env: each sub-env from its own closing step
    venv = DelayAttackVectorEnv(4, reward="damage", closed_loop_from=(20, 60), horizon=200, detector=None)
    _, info = venv.reset(seed=8)
    closes = info["closes_at"]
    assert len(set(closes.tolist())) > 1
    rewards = np.array([venv.step(np.full(4, 12))[1] for _ in range(100)])
    steps = np.arange(100)[:, None]
    assert (rewards[steps < closes] == 0).all() and (rewards[steps >= closes] > 0).all()


BAD = [-1, (5, 4), (-1, 3), 2.5, (1.0, 3), [2, 3.5], "100", (1, 2, 3), [1], (), True, (True, 3), {"a": 1}]


@pytest.mark.parametrize("value", BAD, ids=repr)
def test_bad_closing_times_raise_naming_the_field_and_the_value(value):
    message = re.escape("closed_loop_from") + ".*" + re.escape(repr(value))
    with pytest.raises(ValueError, match=message):
        DelayAttackEnv(closed_loop_from=value)
    with pytest.raises(ValueError, match=message):
        DelayAttackVectorEnv(2, closed_loop_from=value, detector=None)
    with pytest.raises(ValueError, match=message):
        gym.make("DelayAttack-v0", closed_loop_from=value)


def test_a_pair_and_an_explicit_controller_raise():
    with pytest.raises(ValueError, match="closed_loop_from"):
        DelayAttackEnv(closed_loop_from=(10, 20), controller=ProportionalController())


@pytest.mark.parametrize("family", ["paper", "realistic"])
def test_checkers_and_the_json_spec_accept_a_pair(family):
    env = gym.make("DelayAttack-v0", closed_loop_from=[100, 500], family=family)
    no_warnings(gym_check_env, env.unwrapped, skip_render_check=True)
    no_warnings(sb3_check_env, gym.make("DelayAttack-v0", closed_loop_from=(100, 500), family=family), warn=True)
    rebuilt = gym.make(EnvSpec.from_json(env.spec.to_json()))
    for e in (env, rebuilt):
        o, info = e.reset(seed=6)
        assert 100 <= info["closes_at"] <= 500
        o1, _, _, _, step_info = e.step(3)
        assert step_info["closes_at"] == info["closes_at"]
    o_a, info_a = env.reset(seed=7)
    o_b, info_b = rebuilt.reset(seed=7)
    np.testing.assert_array_equal(o_a, o_b)
    assert info_a["closes_at"] == info_b["closes_at"]


def test_detect_env_draws_a_closing_step_per_episode_and_the_cruise_controller_engages():
    from delay_env.envs import DelayDetectEnv, DelayDetectVectorEnv

    env = DelayDetectEnv(closed_loop_from=(20, 30), horizon=60, family="realistic", scenario=NoAttack())
    draws = []
    for episode in range(12):
        env.reset(seed=100 + episode)
        draws.append(int(env.logic.core.closes_at[0]))
    assert all(20 <= d <= 30 for d in draws) and len(set(draws)) > 3
    vector = DelayDetectVectorEnv(num_envs=3, closed_loop_from=(20, 30), horizon=60, family="realistic",
                                  scenario=NoAttack())
    vector.reset(seed=100)
    assert int(vector.logic.core.closes_at[0]) == draws[0]  # sub-env 0 of seed s == the single env of seed s
    env.reset(seed=5)
    closes = int(env.logic.core.closes_at[0])
    for _ in range(closes + 2):  # from the closing step on, u = clip(60 - y_t, -5, 5) on the delivered y_t
        y = float(env.logic.core.delivered[0, 0])
        t = int(env.logic.core.t[0])
        env.step(0)
        if t >= closes:
            assert env.logic.core.u[0, 0] == pytest.approx(np.clip(60.0 - y, -5, 5))
    assert np.all(DelayDetectEnv(horizon=5, scenario=NoAttack()).logic.core.closes_at == -1)  # default: never
    with pytest.raises(ValueError, match="closed_loop_from"):
        DelayDetectEnv(closed_loop_from=(10, 20), controller=ProportionalController())
    with pytest.raises(ValueError, match="closed_loop_from"):
        DelayDetectEnv(closed_loop_from=(30, 20))
    checked = gym.make("DelayDetect-v0", closed_loop_from=[20, 30], family="realistic", horizon=60,
                       scenario=NoAttack())
    no_warnings(gym_check_env, checked.unwrapped, skip_render_check=True)
