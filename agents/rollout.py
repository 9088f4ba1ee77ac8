"""Evaluate an attacker policy on the native DelayAttack vector env: stealthy damage, detection, ADD, PFA."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from delay_env.envs import DelayAttackVectorEnv
from detectors.metrics import mean_se, wilson_interval


@dataclass(frozen=True)
class AttackReport:
    """Per-episode results of an attacker (times in seconds).

    Attributes
    ----------
    episodes : number of episodes.
    mean_return, return_se : episode return (attack value minus the alarm penalty).
    stealthy_damage, stealthy_damage_se : attack value collected before the alarm (delay-seconds by default).
    detection_rate, detection_low, detection_high : share of episodes ended by an alarm after the onset,
        with a Wilson 95 % interval.
    false_alarm_rate, false_alarm_low, false_alarm_high : share ended by an alarm before any delay (PFA).
    add, add_se : mean time from the first injected delay to the alarm over detected episodes (ADD).
    mean_delay_steps : mean injected delay per step.
    """

    episodes: int
    mean_return: float
    return_se: float
    stealthy_damage: float
    stealthy_damage_se: float
    detection_rate: float
    detection_low: float
    detection_high: float
    false_alarm_rate: float
    false_alarm_low: float
    false_alarm_high: float
    add: float
    add_se: float
    mean_delay_steps: float

    def as_dict(self) -> dict:
        return asdict(self)




def evaluate_attacker(policy, venv: DelayAttackVectorEnv, episodes: int, seed: int = 0,
                      record: int = 0) -> tuple[AttackReport, list[dict]]:
    """Run ``policy.predict`` on ``venv`` (next-step autoreset) until ``episodes`` episodes have ended.

    Returns the report and, for the first ``record`` episodes of sub-env 0, their step-by-step traces
    (delay, statistic, reward) for plotting.
    """
    if venv.tracker is None:
        raise ValueError("the attacker is evaluated against a detector: build the env with one")
    obs, _ = venv.reset(seed=seed)
    n = venv.num_envs
    ret, damage, delays, steps = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, dtype=int)
    returns, damages, detected, false_alarms, adds, mean_delays, traces = [], [], [], [], [], [], []
    trace = {"delay": [], "statistic": [], "reward": []}
    pending = np.zeros(n, dtype=bool)  # next step resets these sub-envs
    episode_start = np.ones(n, dtype=bool)
    while len(returns) < episodes:
        action, _ = policy.predict(obs, episode_start=episode_start, deterministic=True)
        action = np.asarray(action).reshape(n).astype(np.int64)
        obs, reward, terminated, truncated, info = venv.step(action)
        episode_start = pending.copy()
        live = ~pending
        ret[live] += reward[live]
        damage[live] += (info["delay"] * venv.logic.plant.dt)[live] * ~info["alarm"][live]
        delays[live] += info["delay"][live]
        steps[live] += 1
        if len(traces) < record and live[0]:
            trace["delay"].append(int(info["delay"][0]))
            trace["statistic"].append(float(info["statistic"][0]))
            trace["reward"].append(float(reward[0]))
        ended = live & (terminated | truncated)
        for i in np.flatnonzero(ended):
            if len(returns) == episodes:
                break
            returns.append(ret[i])
            damages.append(damage[i])
            detected.append(bool(terminated[i] and not info["false_alarm"][i]))
            false_alarms.append(bool(info["false_alarm"][i]))
            if detected[-1]:
                adds.append(float(info["detection_delay"][i]))
            mean_delays.append(delays[i] / max(steps[i], 1))
            if i == 0 and len(traces) < record:
                traces.append({k: np.array(v) for k, v in trace.items()})
                trace = {"delay": [], "statistic": [], "reward": []}
        ret[ended], damage[ended], delays[ended], steps[ended] = 0.0, 0.0, 0.0, 0
        pending = terminated | truncated
    k = len(returns)
    det_low, det_high = wilson_interval(int(sum(detected)), k)
    fa_low, fa_high = wilson_interval(int(sum(false_alarms)), k)
    report = AttackReport(k, *mean_se(returns), *mean_se(damages), float(np.mean(detected)), det_low, det_high,
                          float(np.mean(false_alarms)), fa_low, fa_high, *mean_se(adds),
                          float(np.mean(mean_delays)))
    return report, traces
