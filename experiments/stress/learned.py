"""Learned attackers of the stress test: PPO and recurrent PPO (sb3-contrib), black-box, and PPO with the
detector's statistic in its observation (white-box), trained on the setting at the detector's calibrated
threshold, with snapshots of the policy along the way for the learning curves.

The white-box observation carries the statistic as a signed log-distance to the threshold
(:func:`statistic_margin`), so that a probability near 1e-7 (the IMM) is as readable as a CUSUM sum. For
the damage objective the training reward is the squared tracking error minus its no-attack mean once the
loop is closed (:func:`no_attack_error`): without that, the error the loop makes anyway would reward mere
survival, and the agent would learn not to attack. The damage objective's agents also decide once every
:data:`ACTION_REPEAT` steps (1 s): its reward arrives only after the loop closes, 10 ... 90 s in, beyond
the horizon that per-step decisions discounted at 0.99 see (measured: per-step PPO learned to attack less).
"""

from __future__ import annotations

import copy
import time

import numpy as np

from experiments.stress.setting import Setting

LEARNED = ("ppo", "recurrent-ppo", "ppo-whitebox")
#: The SB3 algorithm of each learned attacker; its hyperparameters are the ``stress-test`` entry of
#: ``agents/hyperparams/<algorithm>.yml`` (rl-zoo-like defaults for a 21-action, 5-number observation task).
ALGORITHM = {"ppo": "ppo", "recurrent-ppo": "recurrent-ppo", "ppo-whitebox": "ppo"}
HYPERPARAMS_ENTRY = "stress-test"
#: Sub-environments of the training vector env (32: twice to 2.5 times faster than 8 per step of training
#: on this machine, at the same rollout size and the same learned stealth).
TRAIN_ENVS = 32
#: Steps each decision of a learned attacker is held, per objective.
ACTION_REPEAT = {"delay": 1, "damage": 10}


def statistic_margin(statistic: np.ndarray, threshold: float, alarm_on_low: bool) -> np.ndarray:
    """``symlog(score) - symlog(level)`` with the scale ``1e-3 |threshold|``: negative below the alarm level,
    0 at it (score = -statistic when the detector alarms low)."""
    scale = max(abs(float(threshold)) * 1e-3, 1e-300)

    def symlog(x):
        return np.sign(x) * np.log1p(np.abs(x) / scale)

    if alarm_on_low:
        return symlog(threshold) - symlog(statistic)
    return symlog(statistic) - symlog(threshold)


class MarginObservation:
    """A policy adapter (SB3 ``predict``) that feeds ``policy`` the white-box observation: the attack env's
    observation with the statistic (its last entry) as :func:`statistic_margin`."""

    white_box = True

    def __init__(self, policy, threshold: float, alarm_on_low: bool) -> None:
        self.policy, self.threshold, self.alarm_on_low = policy, threshold, alarm_on_low

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs = np.array(observation, dtype=np.float32)
        obs[..., -1] = statistic_margin(obs[..., -1].astype(float), self.threshold, self.alarm_on_low)
        return self.policy.predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)


class Repeated:
    """A policy adapter (SB3 ``predict``) for a batch of episodes started together (as
    :func:`experiments.stress.stealth.rollout` runs them): ``policy`` decides at every ``repeat``-th call,
    counted from the call whose ``episode_start`` is all true, and its action is held in between."""

    def __init__(self, policy, repeat: int) -> None:
        self.policy, self.repeat = policy, repeat
        self.white_box = getattr(policy, "white_box", False)
        self.action: np.ndarray | None = None
        self.state = None
        self.calls = 0

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        if episode_start is not None and np.all(episode_start):
            self.calls, self.state = 0, None
        if self.calls % self.repeat == 0 or self.action is None:
            self.action, self.state = self.policy.predict(observation, state=self.state, episode_start=episode_start,
                                                          deterministic=deterministic)
        self.calls += 1
        return self.action, state


def _repeat_vec_env(venv, repeat: int):
    """Hold each action for ``repeat`` steps; rewards summed until an episode ends (its final step's info)."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class ActionRepeat(VecEnvWrapper):
        def reset(self):
            return self.venv.reset()

        def step_async(self, actions):
            self._actions = actions

        def step_wait(self):
            n = self.num_envs
            total, ended, final = np.zeros(n, dtype=np.float32), np.zeros(n, dtype=bool), [None] * n
            for _ in range(repeat):
                self.venv.step_async(self._actions)
                obs, reward, done, infos = self.venv.step_wait()
                total += reward * ~ended
                for i in np.flatnonzero(done & ~ended):
                    final[i] = infos[i]
                ended |= done
            return obs, total, ended, [final[i] if ended[i] else infos[i] for i in range(n)]

    return ActionRepeat(venv)


def _margin_vec_env(venv, threshold: float, alarm_on_low: bool):
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class MarginVecEnv(VecEnvWrapper):
        def reset(self):
            return self._map(self.venv.reset())

        def step_wait(self):
            obs, reward, done, infos = self.venv.step_wait()
            for info in infos:
                if "terminal_observation" in info:
                    info["terminal_observation"] = self._map(info["terminal_observation"])
            return self._map(obs), reward, done, infos

        def _map(self, obs):
            obs = np.array(obs, dtype=np.float32)
            obs[..., -1] = statistic_margin(obs[..., -1].astype(float), threshold, alarm_on_low)
            return obs

    import gymnasium as gym

    space = venv.observation_space
    low, high = space.low.copy(), space.high.copy()
    low[-1], high[-1] = -np.inf, np.inf
    return MarginVecEnv(venv, observation_space=gym.spaces.Box(low, high, dtype=np.float32))


#: First seed of the episodes that estimate the no-attack tracking error (disjoint from every other set).
BASELINE_SEED, BASELINE_EPISODES = 40_000_000, 32


def no_attack_error(setting: Setting, detector: str, threshold: float) -> float:
    """Mean squared tracking error per closed-loop step without attack (the damage reward's baseline)."""
    from experiments.stress.stealth import NoAttack, rollout

    clean = rollout(NoAttack(), setting, detector, threshold, range(BASELINE_SEED, BASELINE_SEED + BASELINE_EPISODES))
    steps = np.arange(setting.horizon)[None, :]
    closed = (clean.closes_at[:, None] >= 0) & (steps >= clean.closes_at[:, None]) & (steps < clean.alarm[:, None])
    return float(clean.error[closed].mean()) if closed.any() else 0.0


def _excess_damage_vec_env(venv, native, baseline: float):
    """Subtract ``baseline dt`` from the reward of every closed-loop step (the native env's clock)."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class ExcessDamage(VecEnvWrapper):
        def reset(self):
            return self.venv.reset()

        def step_async(self, actions):
            logic = native.logic
            self._closed = (logic.closes_at >= 0) & (logic.core.t >= logic.closes_at)
            self.venv.step_async(actions)

        def step_wait(self):
            obs, reward, done, infos = self.venv.step_wait()
            return obs, reward - np.float32(baseline * native.logic.plant.dt) * self._closed, done, infos

    return ExcessDamage(venv)


def train_attacker(kind: str, setting: Setting, detector: str, threshold: float, alarm_on_low: bool, *,
                   timesteps: int, seed: int, snapshots: int = 4) -> tuple[list[tuple[int, object]], list[dict], float]:
    """Train a ``kind`` attacker (one of :data:`LEARNED`) for ``timesteps`` steps with ``seed`` (model and
    training envs, seeded ``1000 (seed + 1) + i``).

    ``timesteps`` counts the agent's decisions (an agent that holds each for ``ACTION_REPEAT`` steps sees
    that many times more environment steps; snapshot and curve steps count environment steps). Returns the
    policy snapshots ``[(steps, policy)]`` after ``timesteps * k / snapshots`` decisions for ``k = 1 ...
    snapshots`` (each with SB3's ``predict``; the last is the trained attacker; a snapshot is taken when the
    count is reached while a rollout is collected, so before that rollout's update), the training
    curve (mean episode return of the last 20 training episodes per rollout) and the training seconds.
    """
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from agents.config import load_hyperparams
    from agents.train import make_model
    from delay_env.envs.sb3 import SB3VecEnv

    if kind not in LEARNED:
        raise ValueError(f"kind must be one of {LEARNED}, got {kind!r}")
    torch.set_num_threads(1)
    white_box = kind == "ppo-whitebox"
    native = setting.make_env(detector, threshold, TRAIN_ENVS, observe_statistic=white_box,
                              autoreset_mode="same_step")
    venv = SB3VecEnv(native)
    venv.seed(1000 * (seed + 1))
    if setting.objective == "damage":
        venv = _excess_damage_vec_env(venv, native, no_attack_error(setting, detector, threshold))
    repeat = ACTION_REPEAT[setting.objective]
    if repeat > 1:
        venv = _repeat_vec_env(venv, repeat)
    if white_box:
        venv = _margin_vec_env(venv, threshold, alarm_on_low)
    # rewards normalised for the value function only: the policy sees the raw observation
    hyperparams = load_hyperparams(ALGORITHM[kind], entry=HYPERPARAMS_ENTRY)
    venv = VecNormalize(VecMonitor(venv), norm_obs=False, norm_reward=True, gamma=hyperparams["gamma"])
    model = make_model(ALGORITHM[kind], venv, hyperparams, seed=seed)
    decisions = timesteps
    marks = [decisions * k // snapshots for k in range(1, snapshots + 1)]
    taken: list[tuple[int, object]] = []
    curve: list[dict] = []

    class Record(BaseCallback):
        def _on_step(self) -> bool:
            if len(taken) < len(marks) and self.num_timesteps >= marks[len(taken)]:
                taken.append((int(self.num_timesteps) * repeat, copy.deepcopy(self.model.policy)))
            return True

        def _on_rollout_end(self) -> None:
            returns = [info["r"] for info in self.model.ep_info_buffer]
            if returns:
                curve.append({"steps": int(self.num_timesteps) * repeat,
                              "mean_return": float(np.mean(returns[-20:]))})

    start = time.perf_counter()
    model.learn(total_timesteps=decisions, callback=Record())
    seconds = time.perf_counter() - start
    if len(taken) < len(marks):
        taken.append((int(model.num_timesteps) * repeat, copy.deepcopy(model.policy)))
    venv.close()
    policies = [(steps, MarginObservation(p, threshold, alarm_on_low) if white_box else p) for steps, p in taken]
    if repeat > 1:
        policies = [(steps, Repeated(p, repeat)) for steps, p in policies]
    return policies, curve, seconds
