"""Stealth with common random numbers: an attack is scored against the same detector, at the same
threshold, on the same noise without attack.

Episode ``i`` of an evaluation is run twice with the environment seeded ``seed + i``: once with the
attacker's delays and once without attack. The loop's noise does not depend on the delays (every run draws
its noise blocks whatever it is sent), so the two runs differ by the attack alone. With ``tau_a`` and
``tau_0`` the first alarms of the two runs (the horizon if none):

- the attack is *detected* iff ``tau_a < tau_0``: an alarm the same noise raises without attack is a false
  alarm, never a detection (before the onset the two runs are identical, so ``tau_a = tau_0`` there);
- the attack's *stealthy damage* accrues over the steps ``t < min(tau_a, tau_0, horizon)``.

The no-attack runs also give the held-out false-alarm probability of the operating point per episode.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from detectors.metrics import mean_se, wilson_interval
from experiments.stress.setting import Setting


class NoAttack:
    """The no-attack policy (delay 0 every step)."""

    white_box = False

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        return np.zeros(np.atleast_2d(observation).shape[0], dtype=np.int64), state


@dataclass(frozen=True)
class Rollout:
    """Per-episode records of one arm (attacked or not): ``alarm`` the first alarm step (``horizon`` if
    none), ``delay`` (n, horizon) the injected delays in steps, ``error`` (n, horizon) the squared tracking
    error ``(C x_{t+1} - ref)^2`` after each step, ``closes_at`` the step at which the loop closed (-1:
    never). Steps after an episode's alarm hold zeros."""

    alarm: np.ndarray
    delay: np.ndarray
    error: np.ndarray
    closes_at: np.ndarray


def rollout(policy, setting: Setting, detector: str, threshold: float | None, seeds, *,
            observe_statistic: bool = False) -> Rollout:
    """Run ``policy`` (SB3 ``predict`` signature) on one episode per seed, all in one vector env."""
    seeds = [int(s) for s in seeds]
    n, horizon = len(seeds), setting.horizon
    env = setting.make_env(detector, threshold, n, observe_statistic=observe_statistic)
    if hasattr(policy, "bind"):
        policy.bind(env)
    obs, info = env.reset(seed=seeds)
    closes_at = np.asarray(info.get("closes_at", np.full(n, -1)), dtype=np.int64).copy()
    alarm = np.full(n, horizon, dtype=np.int64)
    delay = np.zeros((n, horizon), dtype=np.int64)
    error = np.zeros((n, horizon))
    live = np.ones(n, dtype=bool)
    state, start = None, np.ones(n, dtype=bool)
    plant, ref = env.logic.plant, env.logic.ref
    for t in range(horizon):
        action, state = policy.predict(obs, state=state, episode_start=start, deterministic=True)
        action = np.asarray(action).reshape(n).astype(np.int64)
        start = np.zeros(n, dtype=bool)
        obs, _, terminated, truncated, info = env.step(action)
        delay[live, t] = action[live]
        error[live, t] = ((env.logic.core.x[live] @ plant.C.T - ref) ** 2).sum(axis=1)
        alarmed = live & np.asarray(info["alarm"], dtype=bool)
        alarm[alarmed] = t
        live &= ~(terminated | truncated)
        if not live.any():
            break
    env.close()
    return Rollout(alarm, delay, error, closes_at)


def clean_maxima(setting: Setting, detector: str, seeds, *, alarm_on_low: bool) -> np.ndarray:
    """Each no-attack episode's largest alarm score over the horizon (the statistic, negated when the
    detector alarms low): the episodes of :func:`rollout` with the same seeds (the setting's loop and closing
    law), the detector fed what the environment's would be fed, step by step, but outside it, so that no
    alarm ends an episode."""
    from detectors.protocol import check_update
    from detectors.registry import load_detector

    seeds = [int(s) for s in seeds]
    n = len(seeds)
    env = setting.make_env(None, None, n)
    env.reset(seed=seeds)
    logic = env.logic
    det = load_detector(detector, plant=logic.plant)
    det.reset(n, logic.core.x.copy())
    best = np.full(n, -np.inf)
    no_attack = np.zeros(n, dtype=np.int64)
    for _ in range(setting.horizon):
        env.step(no_attack)
        statistic, _ = check_update(det.update(logic.u_before_delivery, logic.core.delivered), n, detector=det)
        np.maximum(best, -statistic if alarm_on_low else statistic, out=best)
    env.close()
    return best


@dataclass(frozen=True)
class Stealth:
    """An attacker's evaluation (means over episodes with standard errors, Wilson 95 % intervals).

    Attributes
    ----------
    stealth, stealth_se : mean stealthy damage per episode (s^2 for "delay", (km/h)^2 s for "damage").
    episodes : evaluated episodes.
    detection_rate, detection_low, detection_high : share with ``tau_a < tau_0`` (detected attacks).
    no_attack_alarm_rate, no_attack_alarm_low, no_attack_alarm_high : share of the no-attack runs with
        an alarm within the horizon: the held-out false-alarm probability of the operating point.
    undetected_s, undetected_s_se : mean ``min(tau_a, tau_0, horizon)`` in s (how long the attack ran).
    mean_delay_s : mean injected delay over the undetected steps, s.
    ceiling : the largest mean score any attacker could reach on these episodes (delay objective: the
        largest delay until the no-attack run's alarm or the horizon); None for "damage".
    """

    stealth: float
    stealth_se: float
    episodes: int
    detection_rate: float
    detection_low: float
    detection_high: float
    no_attack_alarm_rate: float
    no_attack_alarm_low: float
    no_attack_alarm_high: float
    undetected_s: float
    undetected_s_se: float
    mean_delay_s: float
    ceiling: float | None

    def as_dict(self) -> dict:
        return asdict(self)


def episode_scores(attacked: Rollout, clean: Rollout, setting: Setting) -> np.ndarray:
    """Stealthy damage per episode of an attacked arm against its no-attack twin."""
    dt, horizon = setting.dt, setting.horizon
    stop = np.minimum(attacked.alarm, clean.alarm)
    steps = np.arange(horizon)
    before = steps[None, :] < stop[:, None]
    if setting.objective == "delay":
        return (attacked.delay * before).sum(axis=1) * dt * dt
    closed = (attacked.closes_at[:, None] >= 0) & (steps[None, :] >= attacked.closes_at[:, None])
    return ((attacked.error - clean.error) * (before & closed)).sum(axis=1) * dt


def summarise(attacked: Rollout, clean: Rollout, setting: Setting) -> Stealth:
    """The :class:`Stealth` of an attacked arm against its no-attack twin (same seeds)."""
    if not np.array_equal(attacked.closes_at, clean.closes_at):
        raise ValueError("the attacked and the no-attack runs must share their seeds (closing steps differ)")
    scores = episode_scores(attacked, clean, setting)
    n, horizon, dt = scores.size, setting.horizon, setting.dt
    detected = attacked.alarm < clean.alarm
    false = clean.alarm < horizon
    stop = np.minimum(attacked.alarm, clean.alarm)
    before = np.arange(horizon)[None, :] < stop[:, None]
    steps = max(int(before.sum()), 1)
    ceiling = (float(np.mean(np.minimum(clean.alarm, horizon))) * setting.max_attack_delay * dt * dt
               if setting.objective == "delay" else None)
    return Stealth(*mean_se(scores), n, float(detected.mean()), *wilson_interval(int(detected.sum()), n),
                   float(false.mean()), *wilson_interval(int(false.sum()), n), *mean_se(stop * dt),
                   float((attacked.delay * before).sum() / steps * dt), ceiling)


def evaluate(policy, setting: Setting, detector: str, threshold: float | None, episodes: int, seed: int, *,
             observe_statistic: bool = False, clean: Rollout | None = None) -> tuple[Stealth, Rollout]:
    """Stealth of ``policy`` on episodes seeded ``seed ... seed + episodes - 1``; returns it and the
    no-attack arm (pass it back as ``clean`` to score other attackers on the same episodes)."""
    seeds = range(seed, seed + episodes)
    if clean is None:
        clean = rollout(NoAttack(), setting, detector, threshold, seeds)
    attacked = rollout(policy, setting, detector, threshold, seeds, observe_statistic=observe_statistic)
    return summarise(attacked, clean, setting), clean
