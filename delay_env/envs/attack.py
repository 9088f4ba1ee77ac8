"""DelayAttack-v0: the adversary on the feedback path is the agent."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from delay_env._checks import finite_float, integer
from delay_env.core import LoopCore
from delay_env.envs.detection import DetectionTracker
from delay_env.plant import PAPER_SPEED, LinearPlant, ProportionalController, as_state, cruise_control

REWARDS = ("delay", "damage")
#: Bound of the observed measurement deviations from the reference (the car stays within +-600 km/h even
#: with a saturated input and a destabilised loop); only to give the observation space finite limits.
MEASUREMENT_BOUND = 1e6


class _AttackLogic:
    """Everything of DelayAttack that is arrays over runs (shared by the env and the vector env)."""

    def __init__(self, n_runs, plant, controller, max_attack_delay, horizon, closed_loop_from, reward, x0):
        self.plant = cruise_control() if plant is None else plant
        if not isinstance(self.plant, LinearPlant):
            raise ValueError(f"plant must be a LinearPlant, got {plant!r}")
        if controller is None:
            controller = ProportionalController(closed_loop_from=closed_loop_from)
        elif closed_loop_from is not None:
            raise ValueError("give closed_loop_from either directly or inside controller, not both")
        self.controller = controller
        self.max_attack_delay = integer("max_attack_delay", max_attack_delay, minimum=1)
        self.horizon = integer("horizon", horizon, minimum=1)
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
        self.reward = reward
        self.x0 = as_state("x0", PAPER_SPEED if x0 is None else x0, 1, self.plant.n_x)[0]
        self.core = LoopCore(self.plant, controller, n_runs, self.max_attack_delay)
        self.ref = np.broadcast_to(controller.ref, (self.plant.n_y,)).astype(float)
        self.onset = np.full(n_runs, -1, dtype=np.int64)
        self.delay = np.zeros(n_runs, dtype=np.int64)
        self.u_before_delivery = np.zeros((n_runs, self.plant.n_u))
        p = self.plant
        u_max = controller.u_max
        high = np.concatenate([np.full(2 * p.n_y, MEASUREMENT_BOUND), np.full(p.n_u, u_max), [1.0, 1.0]])
        low = np.concatenate([-high[: 2 * p.n_y + p.n_u], [0.0, 0.0]])
        self.observation_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(self.max_attack_delay + 1)
        self._obs = np.zeros((n_runs, low.size), dtype=np.float32)
        self._offset = np.concatenate([self.ref, self.ref, np.zeros(p.n_u)])
        self._one = np.zeros(1, dtype=np.int64)

    def reset_runs(self, runs: np.ndarray, rngs) -> None:
        self.core.reset_runs(runs, rngs, np.broadcast_to(self.x0, (runs.size, self.plant.n_x)))
        self.onset[runs] = -1
        self.delay[runs] = 0

    def observation(self) -> np.ndarray:
        """[y_true_t - ref, y_{t-1} - ref, u_{t-1}, delta_{t-1} / max, t / horizon] per run (float32)."""
        c, obs, n_y = self.core, self._obs, self.plant.n_y
        # y_true, delivered and u are adjacent columns of the core's state matrix
        obs[:, : 2 * n_y + self.plant.n_u] = c.state[:, self.plant.n_x :] - self._offset
        obs[:, -2] = self.delay / self.max_attack_delay
        obs[:, -1] = c.t / self.horizon
        return obs.copy()

    def check_actions(self, actions) -> np.ndarray:
        n = self.core.n_runs
        if n == 1 and isinstance(actions, int | np.integer) and not isinstance(actions, bool):
            if 0 <= actions <= self.max_attack_delay:
                self._one[0] = actions
                return self._one
            raise ValueError(f"action must be an integer delay in 0 ... {self.max_attack_delay}, got {actions}")
        actions = np.asarray(actions)
        if actions.shape not in ((n,), ()) or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"action must be an integer delay in 0 ... {self.max_attack_delay} per env, "
                             f"got {actions!r}")
        actions = actions.reshape(n)
        bad = (actions < 0) | (actions > self.max_attack_delay)
        if bad.any():
            raise ValueError(f"action must be an integer delay in 0 ... {self.max_attack_delay}, got "
                             f"{int(actions[bad][0])}")
        return actions.astype(np.int64)

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Deliver with delays ``actions``, move on; returns (reward, truncated) per run."""
        c = self.core
        starting = (self.onset < 0) & (actions > 0)
        if starting.any():
            self.onset[starting] = c.t[starting]
        self.u_before_delivery = c.u.copy()
        c.step(actions, active)
        self.delay = actions.copy()
        if self.reward == "delay":
            reward = actions * self.plant.dt
        else:  # squared tracking error of the true speed after this step
            reward = ((c.x @ self.plant.C.T - self.ref) ** 2).sum(axis=1) * self.plant.dt
        return reward, c.t >= self.horizon


_DOC_COMMON = """
    ## Action Space

    ``Discrete(max_attack_delay + 1)``: the delay in steps (of 0.1 s for the car) injected into the
    measurement delivered at this step; default 0 ... 20 steps (up to 2 s, beyond the detector's N = 10).

    ## Observation Space

    ``Box((2 n_y + n_u + 2,), float32)``, limits +-1e6 for measurements, +-u_max for the input, [0, 1] for
    the last two; for the car 5 numbers, what an adversary on the
    feedback path can see: the fresh true measurement ``y_true_t - ref``, the last delivered (delayed)
    measurement ``y_{t-1} - ref``, the last control input ``u_{t-1}`` (read off the actuator bus), the delay
    injected at the previous step divided by ``max_attack_delay``, and the elapsed fraction ``t / horizon``.
    With the detector's statistic appended when ``observe_statistic`` (white-box attacker).

    ## Rewards

    The attack value of the step: ``reward="delay"`` the injected delay in seconds (``delta_t dt``);
    ``reward="damage"`` the squared tracking error of the true speed ``(C x_{t+1} - ref)^2 dt``, which the
    attack only affects once the loop is closed (``closed_loop_from``). With a detector (default: the
    paper's IMM), ``alarm_penalty`` is subtracted at the alarm step and the episode terminates there: the
    return is the stealthy damage.

    ## Starting State

    ``x_0 = 60`` km/h (paper Sec. VI-A), channel empty, no attack yet.

    ## Episode End

    Termination: the detector's first alarm (with a detector). Truncation: ``horizon`` steps.

    ## Info

    ``delay`` and ``onset`` (first step with a delay > 0, -1 before) from the ground truth; with a detector
    also ``statistic``, ``alarm``, ``detection_step``, ``detection_delay`` (s after the onset; None -- NaN
    in the vector env -- unless detected now) and ``false_alarm`` (alarm before any delay was injected).
"""

_DOC_ARGS = """
    ## Arguments

    - ``max_attack_delay``: largest delay the agent may inject, steps (default 20).
    - ``horizon``: episode length in steps (default 1000, i.e. 100 s).
    - ``closed_loop_from``: step from which the controller acts on the delayed measurement (Fig. 1 of the
      paper), or None (open loop w.r.t. the attack, the paper's detection setting).
    - ``reward``: "delay" or "damage".
    - ``plant``: a :class:`~delay_env.plant.LinearPlant` (default the paper's car).
    - ``controller``: a :class:`~delay_env.plant.ProportionalController` (default the paper's driver).
    - ``x0``: initial true state (default 60 km/h).
"""


class LogicEnv(gym.Env):
    """A single environment as the ``n_runs = 1`` view of an array ``logic`` (shared with its vector twin);
    exposes the ground truth (``core``, ``onset``) that wrappers read."""

    metadata = {"render_modes": [], "render_fps": 10}

    def _attach(self, logic, render_mode: str | None) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode must be None (no rendering), got {render_mode!r}")
        self.logic = logic
        self.observation_space = logic.observation_space
        self.action_space = logic.action_space
        self.render_mode = render_mode

    @property
    def core(self) -> LoopCore:
        return self.logic.core

    @property
    def onset(self) -> np.ndarray:
        return self.logic.onset

    def _restart(self, seed: int | None) -> None:
        super().reset(seed=seed)
        self.logic.reset_runs(np.arange(1), [self.np_random])


class DelayAttackEnv(LogicEnv):
    __doc__ = ("""The adversary on the measurement path of the paper's cruise control is the agent.

    ## Description

    A car (``x_{t+1} = 0.99 x_t + u_t + w_t``, ``y_t = x_t + v_t``, dt = 0.1 s) is driven by a proportional
    "human driver" on the undelayed speed; an adversary sits on the feedback path and chooses, each step,
    how stale a measurement to deliver (``y_t = y_true[t - delta_t]``). Registered as ``DelayAttack-v0``,
    where it comes wrapped in :class:`~delay_env.envs.DetectorWrapper` with the paper's IMM detector
    (N = 10, p1 = 0.99, pi0 = 0.9, xi = 0.4), so that the return measures stealthy damage. This class
    alone has no detector.
""" + _DOC_COMMON + _DOC_ARGS + """
    ## Version History

    - v0: initial version.
""")

    def __init__(self, max_attack_delay: int = 20, horizon: int = 1000, closed_loop_from: int | None = None,
                 reward: str = "delay", plant: LinearPlant | None = None,
                 controller: ProportionalController | None = None, x0: float | None = None,
                 render_mode: str | None = None) -> None:
        self._attach(_AttackLogic(1, plant, controller, max_attack_delay, horizon, closed_loop_from, reward, x0),
                     render_mode)

    @property
    def u_before_delivery(self) -> np.ndarray:
        """u_{t-1} of the measurement just delivered (ground truth read by DetectorWrapper)."""
        return self.logic.u_before_delivery

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._restart(seed)
        return self.logic.observation()[0], {"delay": 0, "onset": -1}

    def step(self, action):
        actions = self.logic.check_actions(action)
        reward, truncated = self.logic.step(actions)
        info = {"delay": int(actions[0]), "onset": int(self.logic.onset[0])}
        return self.logic.observation()[0], float(reward[0]), False, bool(truncated[0]), info


class LogicVectorEnv(VectorEnv):
    """A native vector env as the ``n_runs = num_envs`` view of an array ``logic``, with an optional
    detector (``tracker``) whose statistic may be appended to the observation. Holds what both vector envs
    share: spaces, per-sub-env generators, restarts, and the end of a step (done flags, same-step reset)."""

    metadata = {"render_modes": [], "render_fps": 10, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def _attach(self, logic, tracker: DetectionTracker | None, show_statistic: bool, autoreset_mode,
                render_mode: str | None) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode must be None (no rendering), got {render_mode!r}")
        self.metadata = {**self.metadata, "autoreset_mode": check_autoreset_mode(autoreset_mode)}
        self.logic, self.tracker, self._show_statistic = logic, tracker, show_statistic
        self.single_action_space = logic.action_space
        single = logic.observation_space
        if show_statistic:
            single = gym.spaces.Box(-np.inf, np.inf, shape=(single.shape[0] + 1,), dtype=np.float32)
        self.single_observation_space = single
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.render_mode = render_mode
        self._rngs: list[np.random.Generator] = []
        self._done = np.zeros(self.num_envs, dtype=bool)

    def _obs(self) -> np.ndarray:
        obs = self.logic.observation()
        if self._show_statistic:
            obs = np.concatenate([obs, self.tracker.statistic[:, None].astype(np.float32)], axis=1)
        return obs

    def _restart(self, runs: np.ndarray) -> None:
        self.logic.reset_runs(runs, [self._rngs[r] for r in runs])
        if self.tracker is not None:
            self.tracker.reset_runs(runs, self.logic.core.x[runs].copy())

    def _reset_all(self, seed) -> None:
        super().reset(seed=seed if seed is None or isinstance(seed, int | np.integer) else None)
        self._rngs = sub_env_generators(seed, self.num_envs, self.np_random, self._rngs)
        self._restart(np.arange(self.num_envs))
        self._done[:] = False

    def _check_started(self) -> None:
        if not self._rngs:
            raise ValueError("call reset() before step()")

    def _finish_step(self, terminated: np.ndarray, truncated: np.ndarray, info: dict) -> np.ndarray:
        """Record which sub-envs ended; in same-step mode restart them now (last observation in info)."""
        self._done = terminated | truncated
        obs = self._obs()
        if self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP and self._done.any():
            info["final_obs"], info["_final_obs"] = obs.copy(), self._done.copy()
            self._restart(np.flatnonzero(self._done))
            self._done = np.zeros(self.num_envs, dtype=bool)
            obs = self._obs()
        return obs


class DelayAttackVectorEnv(LogicVectorEnv):
    __doc__ = ("""Native vector version of ``DelayAttack-v0``: all sub-envs and the detector in one batched step.

    ## Description

    ``gym.make_vec("DelayAttack-v0", num_envs, vectorization_mode="vector_entry_point")``. Same physics,
    spaces and rewards as :class:`DelayAttackEnv` + :class:`~delay_env.envs.DetectorWrapper`; sub-env i
    is seeded with ``seed + i``, so ``num_envs = 1`` reproduces the single env step for step. Autoreset:
    gymnasium's next-step mode (the step after an episode ends resets that sub-env, ignoring its action,
    with reward 0). Infos are arrays over the sub-envs.
""" + _DOC_COMMON + _DOC_ARGS + """    - ``num_envs``: number of sub-environments.
    - ``detector``: "imm" (the paper's configuration, default), another registry name or import path,
      None, or a detector object with ``reset_runs`` (one detector for all sub-envs).
    - ``alarm_penalty``, ``observe_statistic``: as in :class:`~delay_env.envs.DetectorWrapper`.
    - ``autoreset_mode``: "next_step" (default) or "same_step" (used by the SB3 adapter).

    ## Version History

    - v0: initial version.
""")

    def __init__(self, num_envs: int = 1, max_attack_delay: int = 20, horizon: int = 1000,
                 closed_loop_from: int | None = None, reward: str = "delay", plant: LinearPlant | None = None,
                 controller: ProportionalController | None = None, x0: float | None = None,
                 detector="imm", alarm_penalty: float = 10.0, observe_statistic: bool = False,
                 autoreset_mode: str = "next_step", render_mode: str | None = None) -> None:
        self.num_envs = integer("num_envs", num_envs, minimum=1)
        logic = _AttackLogic(self.num_envs, plant, controller, max_attack_delay, horizon, closed_loop_from, reward,
                             x0)
        tracker = None if detector is None else DetectionTracker(
            resolve_detector(detector, logic.plant), self.num_envs, logic.plant.dt)
        self.alarm_penalty = finite_float("alarm_penalty", alarm_penalty)
        if self.alarm_penalty < 0:
            raise ValueError(f"alarm_penalty must be >= 0, got {alarm_penalty}")
        self.observe_statistic = bool(observe_statistic)
        if self.observe_statistic and tracker is None:
            raise ValueError("observe_statistic needs a detector")
        self._attach(logic, tracker, self.observe_statistic, autoreset_mode, render_mode)

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        self._reset_all(seed)
        return self._obs(), {}

    def step(self, actions):
        self._check_started()
        actions = self.logic.check_actions(actions)
        done = self._done
        active = ~done
        t = self.logic.core.t.copy()
        reward, truncated = self.logic.step(actions, active)
        terminated = np.zeros(self.num_envs, dtype=bool)
        info: dict[str, Any] = {"delay": actions.copy(), "onset": self.logic.onset.copy()}
        if self.tracker is not None:
            found = self.tracker.observe(self.logic.u_before_delivery, self.logic.core.delivered, t, self.logic.onset)
            info.update(found)
            reward = reward - self.alarm_penalty * found["alarm"]
            terminated = found["alarm"].copy()
        if done.any():
            runs = np.flatnonzero(done)
            self._restart(runs)
            reward[runs], terminated[runs], truncated[runs] = 0.0, False, False
            info["onset"][runs] = -1
            if self.tracker is not None:
                for key, value in (("statistic", self.tracker.initial_statistic), ("alarm", False),
                                   ("detection_step", -1), ("detection_delay", np.nan), ("false_alarm", False)):
                    info[key][runs] = value
        return self._finish_step(terminated, truncated, info), reward, terminated, truncated, info


def check_autoreset_mode(mode) -> AutoresetMode:
    """``"next_step"`` (gymnasium's default) or ``"same_step"`` (the ended sub-env restarts within the step;
    its last observation goes to ``info["final_obs"]``, rows flagged by ``info["_final_obs"]``)."""
    modes = {"next_step": AutoresetMode.NEXT_STEP, "same_step": AutoresetMode.SAME_STEP,
             AutoresetMode.NEXT_STEP: AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP: AutoresetMode.SAME_STEP}
    if mode not in modes:
        raise ValueError(f"autoreset_mode must be 'next_step' or 'same_step', got {mode!r}")
    return modes[mode]


def resolve_detector(detector, plant: LinearPlant):
    """A detector object from ``detector``: "imm" is the paper's configuration (N = 10, p1 = 0.99,
    pi0 = 0.9, xi = 0.4), another string a registry name or import path (built for ``plant``), anything
    else is used as it is."""
    if not isinstance(detector, str):
        return detector
    from detectors.registry import build_detector

    kwargs = {"max_delay": 10, "p1": 0.99, "pi0": 0.9, "threshold": 0.4} if detector == "imm" else {}
    return build_detector(detector, plant, kwargs)


def sub_env_generators(seed, num_envs: int, np_random: np.random.Generator, previous: list) -> list:
    """Generators of the sub-envs: ``seed + i`` (as a single env seeded with ``seed + i``), a list of
    seeds, or -- without a seed -- the previous ones (or, first time, fresh ones drawn from ``np_random``)."""
    if seed is None:
        if previous:
            return previous
        seeds = [int(s) for s in np_random.integers(0, 2**63 - 1, size=num_envs)]
    elif isinstance(seed, int | np.integer):
        seeds = [int(seed) + i for i in range(num_envs)]
    else:
        seeds = list(seed)
        if len(seeds) != num_envs:
            raise ValueError(f"seed must be an int or {num_envs} ints, got {seed!r}")
    return [gym.utils.seeding.np_random(s)[0] for s in seeds]


def make_attack_env(detector="imm", alarm_penalty: float = 10.0, observe_statistic: bool = False, **kwargs):
    """Entry point of ``DelayAttack-v0``: :class:`DelayAttackEnv` in a :class:`DetectorWrapper` (the paper's
    IMM detector by default; a registry name such as "cusum", an import path or a detector object;
    ``detector=None`` gives the bare env). ``kwargs`` are DelayAttackEnv's."""
    from delay_env.envs.detection import DetectorWrapper

    env = DelayAttackEnv(**kwargs)
    if detector is None:
        return env
    return DetectorWrapper(env, resolve_detector(detector, env.logic.plant), alarm_penalty=alarm_penalty,
                           observe_statistic=observe_statistic)
