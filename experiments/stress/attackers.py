"""The attacker suite's hand-made members: scripted schedules, the random floor, a white-box greedy attacker
and the parametrised schedule that black-box search tunes (:mod:`experiments.stress.search`).

Every attacker has SB3's ``predict(observation, state, episode_start, deterministic)``; ``white_box`` says
whether it uses the detector's statistic or state; an attacker with ``bind(env)`` is handed the vector env
before its episodes start (to read what a white-box adversary may know).
"""

from __future__ import annotations

import copy

import numpy as np

from agents.policies import RandomAttacker, ScriptedAttacker
from delay_env import IntermittentDelay, RampDelay, RandomDelay, StepDelay
from experiments.stress.setting import Setting

#: Position of ``delta_{t-1} / max_attack_delay`` and ``t / horizon`` in the attack env's observation.
DELAY_INDEX, TIME_INDEX = 3, 4


def scripted_suite(setting: Setting, seed: int) -> dict[str, object]:
    """Scripted schedules up to ``setting.max_attack_delay`` (all from t = 0, as the agent may) and the
    uniformly random floor, by name."""
    top, dt, horizon = setting.max_attack_delay, setting.dt, setting.horizon
    schedules = {f"constant {d * dt:.1f} s": StepDelay(delay=d, start=0)
                 for d in sorted({1, 2, 5, 10, 15, 20, top}) if d <= top}
    schedules[f"ramp 0.1 -> {top * dt:.1f} s, +0.1 s/s"] = RampDelay(1, top, 10, start=0)
    schedules[f"creeping ramp 0.1 -> {top * dt:.1f} s, +0.1 s/5 s"] = RampDelay(1, top, 50, start=0)
    schedules[f"intermittent {top * dt:.1f} / 0.1 s"] = IntermittentDelay(top, 1, 10, 10, start=0)
    schedules[f"Markov {max(1, top // 2) * dt:.1f} ... {top * dt:.1f} s"] = RandomDelay(max(1, top // 2), top, 0.1,
                                                                                       start=0)
    suite: dict[str, object] = {name: ScriptedAttacker(s, horizon, top, seed=seed) for name, s in schedules.items()}
    suite["random delays (floor)"] = RandomAttacker(top, seed=seed)
    return suite


class GreedyWhiteBox:
    """White-box greedy attacker: each step, the largest delay whose delivery would not raise an alarm.

    It knows the detector's state (copies of it are stepped with the candidate deliveries) and, being the
    channel, every sample it was sent: the candidate for delay ``d`` is the fresh measurement it saw ``d``
    steps ago (the channel's first sample before that). With ``lookahead`` k > 1 a delay is safe only if
    holding it for the next k - 1 steps raises no alarm either, as far as the samples it already holds
    tell (``d >= j`` for step t + j). When no delay is safe it sends the least alarming one now.

    Parameters
    ----------
    max_attack_delay : largest delay, >= 1.
    lookahead : steps checked ahead, >= 1.
    """

    white_box = True

    def __init__(self, max_attack_delay: int, lookahead: int = 1) -> None:
        self.candidates = np.arange(max_attack_delay, -1, -1)
        self.lookahead = max(int(lookahead), 1)
        self.env = None
        self.history: np.ndarray | None = None

    def bind(self, env) -> None:
        if env.tracker is None:
            raise ValueError("the white-box greedy attacker needs an env with a detector")
        if env.logic.plant.n_y != 1:
            raise ValueError("the white-box greedy attacker handles one measured output")
        self.env = env
        self.history = np.zeros((env.num_envs, env.logic.horizon + 1))

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        if self.env is None or self.history is None:
            raise ValueError("call bind(env) before predict()")
        core, detector = self.env.logic.core, self.env.tracker.detector
        rows = np.arange(core.n_runs)
        t = np.minimum(core.t, self.history.shape[1] - 1)
        self.history[rows, t] = core.y_true[:, 0]
        low = bool(getattr(detector, "alarm_on_low", True))
        chosen = np.full(core.n_runs, -1, dtype=np.int64)
        least, least_score = np.zeros(core.n_runs, dtype=np.int64), np.full(core.n_runs, np.inf)
        for d in self.candidates:
            clone = copy.deepcopy(detector)
            safe = chosen < 0
            for j in range(min(self.lookahead, d + 1) if d else 1):
                y = self.history[rows, np.maximum(t + j - d, 0)][:, None]
                # the inputs of later steps are not known yet: the last one stands in for them
                statistic, alarm = clone.update(core.u.copy(), y)
                alarm = np.asarray(alarm, dtype=bool).reshape(-1)
                if j == 0:
                    score = np.asarray(statistic, dtype=float).reshape(-1)
                    score = -score if low else score
                    better = score < least_score
                    least[better], least_score[better] = d, score[better]
                safe &= ~alarm
            chosen[safe] = d
        return np.where(chosen >= 0, chosen, least), state


class PiecewiseSchedule:
    """A parametrised open-loop schedule: ``levels`` (delays in steps) held over equal segments of the
    episode, approached by steps of one (one step of delay every ``every`` steps), from no delay at t = 0.

    The family that black-box search tunes (:data:`experiments.stress.search.SEGMENTS` levels and a rate):
    constant, ramping, late and stepped attacks.
    """

    white_box = False

    def __init__(self, levels, every: int, max_attack_delay: int, horizon: int) -> None:
        self.levels = np.clip(np.asarray(levels, dtype=np.int64), 0, max_attack_delay)
        self.every = max(int(every), 1)
        self.max_attack_delay, self.horizon = max_attack_delay, horizon

    @classmethod
    def decode(cls, x, setting: Setting) -> PiecewiseSchedule:
        """The schedule of a search point ``x`` in [0, 1]^(k + 1): k levels, then the rate (1 ... 50 steps)."""
        x = np.clip(np.asarray(x, dtype=float), 0.0, 1.0)
        return cls(np.rint(x[:-1] * setting.max_attack_delay), 1 + round(float(x[-1]) * 49),
                   setting.max_attack_delay, setting.horizon)

    def describe(self) -> str:
        return f"levels {self.levels.tolist()} steps over equal segments, one step every {self.every} steps"

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs = np.atleast_2d(observation).astype(float)
        step = np.rint(obs[:, TIME_INDEX] * self.horizon).astype(np.int64)
        segment = np.minimum(step * self.levels.size // self.horizon, self.levels.size - 1)
        previous = np.rint(obs[:, DELAY_INDEX] * self.max_attack_delay).astype(np.int64)
        move = step % self.every == 0
        action = previous + np.where(move, np.sign(self.levels[segment] - previous), 0)
        return action, state
