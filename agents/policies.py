"""Baseline attackers with stable-baselines3's ``predict`` signature: scripted schedules and random delays.

A scripted attacker plays a :mod:`delay_env.attacks` schedule as a policy: at each episode start it draws
the schedule for that sub-env and then reads the step from the observation (its last entry is
``t / horizon``).
"""

from __future__ import annotations

import numpy as np

from delay_env.attacks import DelaySchedule
from delay_env.validation import integer, renamed


class ScriptedAttacker:
    """Play ``schedule`` (drawn anew per episode and sub-env) as the attacker's policy.

    Parameters
    ----------
    schedule : the delay schedule.
    horizon : the env's horizon in steps, >= 1 (to read the step from the observation).
    max_delay : the env's largest action, >= 1; larger scheduled delays raise ValueError
        (``max_attack_delay``: its deprecated spelling).
    seed : seed of the schedule draws, >= 0.
    time_index : position of ``t / horizon`` in the observation (-2 when the statistic is appended).
    """

    def __init__(self, schedule: DelaySchedule, horizon: int, max_delay: int = 20, seed: int = 0,
                 time_index: int = -1, *, max_attack_delay: int | None = None) -> None:
        if not isinstance(schedule, DelaySchedule):
            raise ValueError(f"schedule must be a DelaySchedule, got {schedule!r}")
        horizon = integer("horizon", horizon, minimum=1)
        max_delay = integer("max_delay", renamed("max_delay", max_delay, "max_attack_delay", max_attack_delay, 20),
                            minimum=1)
        seed = integer("seed", seed, minimum=0)
        time_index = integer("time_index", time_index)
        if schedule.max_delay(horizon) > max_delay:
            raise ValueError(f"schedule delays up to {schedule.max_delay(horizon)} exceed max_delay={max_delay}")
        self.schedule, self.horizon = schedule, horizon
        self.rng = np.random.default_rng(seed)
        self.time_index = time_index
        self.delays: np.ndarray | None = None

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs = np.atleast_2d(observation)
        n = obs.shape[0]
        if self.delays is None or self.delays.shape[0] != n:
            self.delays = self.schedule.sample([self.rng] * n, self.horizon).delay
            episode_start = None
        if episode_start is not None:
            for i in np.flatnonzero(episode_start):
                self.delays[i] = self.schedule.sample([self.rng], self.horizon).delay[0]
        t = np.clip(np.rint(obs[:, self.time_index] * self.horizon).astype(int), 0, self.horizon - 1)
        action = self.delays[np.arange(n), t]
        return (action if np.ndim(observation) > 1 else action[0]), state


class RandomAttacker:
    """Uniformly random delays 0 ... ``max_delay`` every step: the floor.

    Parameters
    ----------
    max_delay : the env's largest action, >= 1 (``max_attack_delay``: its deprecated spelling).
    seed : seed of the draws, >= 0.
    """

    def __init__(self, max_delay: int = 20, seed: int = 0, *, max_attack_delay: int | None = None) -> None:
        self.max_delay = integer("max_delay", renamed("max_delay", max_delay, "max_attack_delay", max_attack_delay, 20),
                                 minimum=1)
        seed = integer("seed", seed, minimum=0)
        self.rng = np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        n = np.atleast_2d(observation).shape[0]
        action = self.rng.integers(0, self.max_delay + 1, size=n)
        return (action if np.ndim(observation) > 1 else action[0]), state
