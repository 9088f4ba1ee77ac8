"""DelayDetect-v0: the detector is the agent; a hidden adversary draws a delay schedule every episode."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from delay_env import paper
from delay_env.attacks import DelaySchedule, MixtureSchedule, NoAttack, StepDelay
from delay_env.core import LoopCore
from delay_env.envs.attack import (
    _DOC_VECTOR_RENDER,
    DOC_RENDER,
    MEASUREMENT_BOUND,
    LogicEnv,
    LogicVectorEnv,
    check_action_shape,
    check_autoreset_mode,
    closing_time,
    initial_state,
)
from delay_env.envs.detection import DetectionTracker, detector_kwargs_of, detector_name
from delay_env.plant import LinearPlant, ProportionalController
from delay_env.plants import PlantModel, env_loop, episode_loops, loop_info
from delay_env.validation import finite_float, integer, probability
from detectors.registry import load_detector


def paper_scenario(no_attack_share: float = 0.2) -> MixtureSchedule:
    """Table I's attacks: a step delay uniform on 1 ... 12 steps (0.1 ... 1.2 s) from an onset uniform on
    [2, 302] s, and a share ``no_attack_share`` of clean episodes."""
    share = probability("no_attack_share", no_attack_share, high_open=True)
    attacks = tuple(StepDelay(delay=d, start=paper.TABLE1_ONSETS) for d in paper.TABLE1_DELAYS)
    weights = (share, *[(1 - share) / len(attacks)] * len(attacks))
    return MixtureSchedule(components=(NoAttack(), *attacks), weights=weights)


class _DetectLogic:
    """Everything of DelayDetect that is arrays over runs (shared by the env and the vector env)."""

    def __init__(self, n_runs, plant, controller, scenario, no_attack_share, horizon, false_alarm_cost, history, x0,
                 family="paper", closed_loop_from=None):
        closed_loop_from = closing_time(closed_loop_from)
        #: (first, last): each episode draws its closing step from first ... last; None: the controller's own
        self.closing_range = closed_loop_from if isinstance(closed_loop_from, tuple) else None
        if closed_loop_from is not None and controller is not None:
            raise ValueError(f"give closed_loop_from either directly or inside controller, not both; got "
                             f"closed_loop_from={closed_loop_from!r} and controller={controller!r}")
        fixed = None if self.closing_range is not None else closed_loop_from
        self.plant, self.controller, noise_after_channel, self.model = env_loop(plant, family, controller, fixed)
        self.family = family
        #: each run's drawn loop values, (n_runs,) arrays by name (population families; None otherwise)
        self.loop_values: dict | None = None
        self.scenario = paper_scenario(no_attack_share) if scenario is None else scenario
        if not isinstance(self.scenario, DelaySchedule):
            raise ValueError(f"scenario must be a DelaySchedule, got {scenario!r}")
        self.horizon = integer("horizon", horizon, minimum=1)
        self.false_alarm_cost = finite_float("false_alarm_cost", false_alarm_cost)
        if self.false_alarm_cost < 0:
            raise ValueError(f"false_alarm_cost must be >= 0, got {false_alarm_cost}")
        self.history = integer("history", history, minimum=1)
        try:  # fail now, not at the first reset, if the scenario does not fit the horizon
            self.scenario.check_horizon(self.horizon + 1)
        except ValueError as err:
            raise ValueError(f"scenario does not fit horizon={self.horizon}: {err}") from None
        self.ref = np.broadcast_to(self.controller.ref, (self.plant.n_y,)).astype(float)
        self.x0 = initial_state(self.model.x0 if x0 is None and self.model is not None else x0, self.plant,
                                self.ref)
        capacity = min(self.scenario.max_delay(self.horizon + 1), self.horizon + 1)
        self.core = LoopCore(self.plant, self.controller, n_runs, capacity, noise_after_channel=noise_after_channel)
        self.delays = np.zeros((n_runs, self.horizon + 1), dtype=np.int64)
        self.onset = np.zeros(n_runs, dtype=np.int64)
        width = self.plant.n_u + self.plant.n_y
        self.window = np.zeros((n_runs, self.history, width), dtype=np.float32)
        high = np.tile(np.concatenate([np.full(self.plant.n_u, self.controller.u_max),
                                       np.full(self.plant.n_y, MEASUREMENT_BOUND)]), self.history)
        self.observation_space = gym.spaces.Box(-high.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self._rows = np.arange(n_runs)

    def reset_runs(self, runs: np.ndarray, rngs) -> None:
        for r, rng in zip(runs, rngs, strict=True):
            process = self.scenario.process([rng], self.horizon + 1)
            self.delays[r] = process.take(self.horizon + 1)[0]
            self.onset[r] = process.onset[0]
        loops, self.loop_values = episode_loops(self.family, self.plant, self.controller, runs, rngs,
                                                self.loop_values, self.core.n_runs)
        self.core.reset_runs(runs, rngs, np.broadcast_to(self.x0, (runs.size, self.plant.n_x)), loops=loops)
        if self.closing_range is not None:  # drawn after the noise block, as in DelayAttack
            first, last = self.closing_range
            self.core.closes_at[runs] = [int(rng.integers(first, last + 1)) for rng in rngs]
        self.core.deliver(self.delays[runs, 0], runs=runs)
        self.window[runs] = 0.0
        self._record(runs)

    def _record(self, runs) -> None:
        """Shift the observation window of ``runs`` and append (u_{t-1}, y_t - ref)."""
        c = self.core
        self.window[runs, 1:] = self.window[runs, :-1]
        self.window[runs, 0] = np.concatenate([c.u[runs], c.delivered[runs] - self.ref], axis=1)

    def observation(self) -> np.ndarray:
        return self.window.reshape(self.core.n_runs, -1).copy()

    def check_actions(self, actions) -> np.ndarray:
        actions = np.asarray(actions)
        n = self.core.n_runs
        check_action_shape(actions, n, "0 (no alarm) or 1 (alarm)")
        if not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"action must be 0 (no alarm) or 1 (alarm) per env, got {actions!r}")
        actions = actions.reshape(n)
        bad = (actions != 0) & (actions != 1)
        if bad.any():
            raise ValueError(f"action must be 0 (no alarm) or 1 (alarm), got {int(actions[bad][0])}")
        return actions

    def step(self, actions: np.ndarray, active: np.ndarray | None = None):
        """Score the decisions on y_t, move to t + 1; returns reward, terminated, truncated, info."""
        c = self.core
        t = c.t.copy()
        alarm = actions == 1
        attacked = t >= self.onset
        dt = self.plant.dt
        reward = np.where(alarm, np.where(attacked, 0.0, -self.false_alarm_cost), np.where(attacked, -dt, 0.0))
        info = {"onset": self.onset.copy(), "attacked": attacked, "false_alarm": alarm & ~attacked,
                "detection_delay": np.where(alarm & attacked, (t - self.onset) * dt, np.nan),
                "delay": self.delays[self._rows, t].copy()}
        c.move_and_deliver(self.delays[self._rows, np.minimum(c.t + 1, self.horizon)], active)
        self._record(self._rows)
        info["failed"] = np.zeros(c.n_runs, dtype=bool) if self.model is None else self.model.failed(c.x)
        return reward, alarm | info["failed"], c.t >= self.horizon, info


_DOC_COMMON = """
    ## Action Space

    ``Discrete(2)``: 1 raises the alarm (ending the episode), 0 waits.

    ## Observation Space

    ``Box((history (n_u + n_y),), float32)`` (limits +-u_max and +-1e6): what a detector sees, the last
    ``history`` pairs ``(u_{t-1}, y_t - ref)``, newest first (zeros before the start). The IMM detector can add its
    statistic (``DetectorObservation``; ``detector_observation`` in the vector env).

    ## Rewards

    From ADD and PFA: ``-dt`` for every step the attack runs undetected, ``-false_alarm_cost`` for an alarm
    before the onset, 0 otherwise. The return is ``-(detection delay in s) - false_alarm_cost * [false alarm]``.

    ## Starting State

    ``x_0 = 60`` km/h; a hidden adversary draws its delay schedule from ``scenario`` (default: Table I's
    step attacks, delay uniform on 0.1 ... 1.2 s, onset uniform on [2, 302] s, plus ``no_attack_share``
    clean episodes).

    ## Episode End

    Termination: the alarm. Truncation: ``horizon`` decisions (default 3520 steps, 352 s).

    ## Info

    Ground truth of the step just scored: ``onset`` (the horizon + 1 if no attack), ``attacked``,
    ``false_alarm``, ``detection_delay`` (s; None -- NaN in the vector env -- unless an alarm after the
    onset), ``delay``.
"""


_DOC_ARGS = """
    ## Arguments

    - ``scenario``: a :class:`~delay_env.attacks.DelaySchedule` (default :func:`paper_scenario`).
    - ``no_attack_share``: share of clean episodes of the default scenario (default 0.2).
    - ``horizon``: decisions per episode (default 3520).
    - ``false_alarm_cost``: cost of a false alarm in seconds of undetected attack (default 50).
    - ``history``: number of (u, y) pairs observed (default 1).
    - ``plant``, ``controller``, ``x0``: the loop (default the paper's car and driver, 60 km/h; the
      measurement of ``x0`` must lie within +-1e6 of the reference). ``plant`` may name a plant of the zoo
      (``delay_env.PLANTS``) or be a :class:`~delay_env.plants.PlantModel`: it brings its controller for the
      family, its operating point (the default ``x0``) and its failure region (the episode terminates
      when the plant fails, ``info["failed"]``).
    - ``family``: "paper" (default: the paper's driver on the undelayed measurement, sensor noise before
      the channel, so a delay re-sends earlier samples exactly) or "realistic" (a
      :class:`~delay_env.plant.HumanDriver` with reaction lag and noisy perception, sensor noise added after
      the channel: the leaderboard's ranking family, ``docs/driver_model.md``); an explicit ``controller``
      replaces the family's driver. With "paper" the
      observed ``u_{t-1}`` inverts to the undelayed measurement (a leak a learned detector will find).
    - ``closed_loop_from``: step from which the family's controller acts on the delayed measurement (the
      cruise controller engages; None, the default: never), or a pair ``(first, last)``: each episode draws
      its closing step uniformly from ``first ... last``; not together with an explicit ``controller``.
    - ``render_mode``: None (default), "rgb_array" or "human" (see Rendering; the frames also mark the
      agent's alarm, and the hidden adversary's delay and onset).
"""


class DelayDetectEnv(LogicEnv):
    __doc__ = ("""The detector is the agent; the adversary is hidden in the environment.

    ## Description

    The paper's cruise control runs in open loop with respect to the attack; each episode a hidden
    adversary draws a delay schedule and delays the measurements the agent sees. The agent decides each
    step whether to raise the alarm. Registered as ``DelayDetect-v0``.
""" + _DOC_COMMON + DOC_RENDER + _DOC_ARGS + """
    ## Version History

    - v0: initial version (render modes, ``family`` (default "paper") and ``closed_loop_from`` (default None)
      added without changing the default dynamics, spaces or rewards).
""")

    TITLE = "DelayDetect-v0"
    LOG_FIELDS = ("t", "y_true", "delivered", "delay", "agent_alarm")

    def __init__(self, scenario: DelaySchedule | None = None, no_attack_share: float = 0.2, horizon: int = 3520,
                 false_alarm_cost: float = 50.0, history: int = 1,
                 plant: str | PlantModel | LinearPlant | None = None,
                 controller: ProportionalController | None = None, x0: float | None = None,
                 render_mode: str | None = None, family: str = "paper",
                 closed_loop_from: int | tuple[int, int] | None = None) -> None:
        self._attach(_DetectLogic(1, plant, controller, scenario, no_attack_share, horizon, false_alarm_cost,
                                  history, x0, family, closed_loop_from), render_mode)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._restart(seed)
        obs = self.logic.observation()[0]
        self._shown()
        return obs, {"onset": int(self.logic.onset[0]), **loop_info(self.logic.loop_values)}

    def step(self, action):
        actions = self.logic.check_actions(action)
        core, log = self.logic.core, self.step_log
        if log is not None:  # the decision on y_t: what the agent saw, before the move to t + 1
            row = (int(core.t[0]), float(core.y_true[0, 0]), float(core.delivered[0, 0]))
        reward, terminated, truncated, info = self.logic.step(actions)
        info = {k: (v[0].item() if isinstance(v, np.ndarray) else v) for k, v in info.items()}
        if np.isnan(info["detection_delay"]):
            info["detection_delay"] = None  # NaN in the vector env's arrays
        obs = self.logic.observation()[0]
        if log is not None:
            log.append((*row, float(info["delay"]), float(actions[0])))
            self._shown()
        return obs, float(reward[0]), bool(terminated[0]), bool(truncated[0]), info


class DetectorObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Append a detector's statistic (e.g. the IMM's pi^0_t) to DelayDetect's observation.

    The detector reads the unwrapped env's delivered measurement and input (ground truth), so its statistic
    matches :meth:`detectors.Detector.run` on the episode's data. With a render mode, the unwrapped env's
    frames show the statistic the agent saw at each decision, the threshold and the detector's alarms.
    A detector given by name keeps ``env.spec`` JSON-serialisable (``gym.make(env.spec)`` re-applies this
    wrapper); a detector object does not.

    Parameters
    ----------
    env : a :class:`DelayDetectEnv`.
    detector : any detector of the protocol, a registry name or import path; "imm" for the paper's
        configuration.
    detector_kwargs : constructor arguments of a detector given by name (for "imm": overrides of the
        paper's values), e.g. ``{"threshold": 0.5}``.
    """

    def __init__(self, env: gym.Env, detector="imm", detector_kwargs: dict[str, Any] | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, detector=detector, detector_kwargs=detector_kwargs)
        gym.ObservationWrapper.__init__(self, env)
        base = env.unwrapped
        if not isinstance(base, DelayDetectEnv):
            raise ValueError(f"DetectorObservation needs a DelayDetectEnv, got {base!r}")
        kwargs = detector_kwargs_of(detector, detector_kwargs)
        self.detector = (load_detector(detector, plant=base.logic.plant, **kwargs) if isinstance(detector, str)
                         else detector)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(env.observation_space.shape[0] + 1,),
                                                dtype=np.float32)
        self._statistic, self._alarm = 0.0, False
        self._name = detector_name(detector)
        self._rows: list[tuple[float, float]] | None = None
        if base.render_mode is not None:  # show the statistic in the unwrapped env's frames
            self._rows = []
            base.render_overlay = self

    def overlay(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """The statistic seen at each decision so far, the detector's alarms and its threshold."""
        table = np.array(self._rows, dtype=float).reshape(-1, 2)
        return ({"statistic": table[:, 0], "alarm": table[:, 1]},
                {"threshold": float(self.detector.threshold), "detector": self._name})

    def _update(self, u, y) -> None:
        statistic, alarm = self.detector.update(u, y)
        self._statistic, self._alarm = float(statistic[0]), bool(alarm[0])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        core = self.env.unwrapped.core
        self.detector.reset(1, core.x.copy())
        self._update(None, core.delivered)
        if self._rows is not None:
            self._rows.clear()
            if self.render_mode == "human":
                self.env.unwrapped.render()
        return self.observation(obs), info

    def step(self, action):
        if self._rows is not None:  # the statistic the agent decides on
            self._rows.append((self._statistic, float(self._alarm)))
        obs, reward, terminated, truncated, info = self.env.step(action)
        core = self.env.unwrapped.core
        self._update(core.u, core.delivered)
        info["statistic"] = self._statistic
        if self._rows is not None and self.render_mode == "human":
            self.env.unwrapped.render()
        return self.observation(obs), reward, terminated, truncated, info

    def observation(self, observation):
        return np.append(observation, np.float32(self._statistic)).astype(np.float32)


class ThresholdPolicy:
    """A detector's threshold rule as a policy on observations whose last entry is its statistic.

    ``policy(obs)`` -> action(s); ``predict`` has stable-baselines3's signature, so the IMM detector's
    episode return is evaluated exactly like a learned detector's (``evaluate_policy``).

    Parameters
    ----------
    threshold : the alarm threshold (paper: 0.4).
    alarm_on_low : alarm when the statistic <= threshold (True, the IMM) or >= threshold.
    """

    def __init__(self, threshold: float = 0.4, alarm_on_low: bool = True) -> None:
        self.threshold = finite_float("threshold", threshold)
        self.alarm_on_low = bool(alarm_on_low)

    def __call__(self, observation) -> np.ndarray:
        stat = np.asarray(observation)[..., -1]
        alarm = stat <= self.threshold if self.alarm_on_low else stat >= self.threshold
        return alarm.astype(np.int64)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        return self(observation), state


class DelayDetectVectorEnv(LogicVectorEnv):
    __doc__ = ("""Native vector version of ``DelayDetect-v0``: all sub-envs (and the optional detector) in one step.

    ## Description

    ``gym.make_vec("DelayDetect-v0", num_envs, vectorization_mode="vector_entry_point")``. Sub-env i is
    seeded with ``seed + i``, so ``num_envs = 1`` reproduces the single env step for step.
    Autoreset: gymnasium's next-step mode. Infos are arrays over the sub-envs. Actions: an integer array
    shaped ``(num_envs,)``.
""" + _DOC_COMMON + DOC_RENDER + _DOC_VECTOR_RENDER + _DOC_ARGS + """    - ``num_envs``: number of sub-environments.
    - ``detector_observation``: None, "imm" (the paper's configuration), another registry name or import
      path, or a detector with ``reset_runs`` whose statistic is appended to the observation (like
      :class:`DetectorObservation`).
    - ``detector_kwargs``: constructor arguments of a ``detector_observation`` given by name.
    - ``autoreset_mode``: "next_step" (default) or "same_step" (used by the SB3 adapter; not with
      ``detector_observation``).

    ## Version History

    - v0: initial version (render modes, ``detector_kwargs``, ``family`` and ``closed_loop_from`` added
      without changing the default dynamics).
""")

    TITLE = "DelayDetect-v0"
    LOG_FIELDS = DelayDetectEnv.LOG_FIELDS

    def __init__(self, num_envs: int = 1, scenario: DelaySchedule | None = None, no_attack_share: float = 0.2,
                 horizon: int = 3520, false_alarm_cost: float = 50.0, history: int = 1,
                 plant: str | PlantModel | LinearPlant | None = None,
                 controller: ProportionalController | None = None,
                 x0: float | None = None, detector_observation=None, autoreset_mode: str = "next_step",
                 render_mode: str | None = None, detector_kwargs: dict[str, Any] | None = None,
                 family: str = "paper", closed_loop_from: int | tuple[int, int] | None = None) -> None:
        if detector_observation is not None and check_autoreset_mode(autoreset_mode) == AutoresetMode.SAME_STEP:
            raise ValueError("autoreset_mode='same_step' is not available with detector_observation: a restarted "
                             "sub-env's first measurement would have to reach the detector alone")
        self.num_envs = integer("num_envs", num_envs, minimum=1)
        logic = _DetectLogic(self.num_envs, plant, controller, scenario, no_attack_share, horizon, false_alarm_cost,
                             history, x0, family, closed_loop_from)
        det = detector_observation
        if det is None and detector_kwargs:
            raise ValueError(f"detector_kwargs need a detector_observation, got None and {detector_kwargs!r}")
        kwargs = detector_kwargs_of(det, detector_kwargs)
        if isinstance(det, str):
            det = load_detector(det, plant=logic.plant, **kwargs)
        tracker = None if det is None else DetectionTracker(det, self.num_envs, logic.plant.dt)
        self._attach(logic, tracker, tracker is not None, autoreset_mode, render_mode, detector_name(det))

    def _observe(self) -> dict[str, np.ndarray]:
        """Feed every run's (u_{t-1}, y_t) to the detector (restarted runs: their y_0)."""
        core = self.logic.core
        return self.tracker.observe(core.u, core.delivered, core.t, self.logic.onset)

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        self._reset_all(seed)
        if self.tracker is not None:
            self._observe()
        if self.render_mode == "human":
            self.render()
        return self._obs(), {"onset": self.logic.onset.copy()}

    def step(self, actions):
        self._check_started()
        actions = self.logic.check_actions(actions)
        done = self._done
        if self.step_log is not None:  # the decisions on y_t: what the agents saw, before the move
            core = self.logic.core
            row = {"t": core.t.copy(), "y_true": core.y_true[:, 0].copy(), "delivered": core.delivered[:, 0].copy(),
                   "agent_alarm": actions}
            if self.tracker is not None:
                row.update(statistic=self.tracker.statistic.copy(), alarm=self.tracker.alarm.copy())
        reward, terminated, truncated, info = self.logic.step(actions, ~done)
        if self.step_log is not None:
            self.step_log.append_runs(np.flatnonzero(~done), {**row, "delay": info["delay"]})
        if done.any():
            runs = np.flatnonzero(done)
            self._restart(runs)
            reward[runs], terminated[runs], truncated[runs] = 0.0, False, False
            for key, value in (("attacked", False), ("false_alarm", False), ("detection_delay", np.nan),
                               ("failed", False)):
                info[key][runs] = value
            info["onset"][runs] = self.logic.onset[runs]
        if self.tracker is not None:
            info["statistic"] = self._observe()["statistic"]
        return self._finish_step(terminated, truncated, info), reward, terminated, truncated, info
