"""DelayAttack-v0: the adversary on the feedback path is the agent."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from delay_env.core import LoopCore
from delay_env.envs.detection import DetectionTracker, boolean, detector_kwargs_of, detector_name
from delay_env.envs.rendering import RENDER_MODES, EpisodePlot, StepLog, check_render_mode
from delay_env.plant import PAPER_SPEED, LinearPlant, ProportionalController, as_state
from delay_env.plants import PlantModel, env_loop, episode_loops, loop_info
from delay_env.validation import finite_float, integer, renamed
from detectors.registry import load_detector

REWARDS = ("delay", "damage")
#: Bound of the observed measurement deviations from the reference (the car stays within +-600 km/h even
#: with a saturated input and a destabilised loop); only to give the observation space finite limits.
MEASUREMENT_BOUND = 1e6


def initial_state(x0, plant: LinearPlant, ref: np.ndarray) -> np.ndarray:
    """``x0`` (default 60 km/h) as an ``(n_x,)`` state whose measurement lies within the observation bounds."""
    if isinstance(x0, str | bytes | bool):
        raise ValueError(f"x0 must be a number or an array of numbers, got {x0!r}")
    x = as_state("x0", PAPER_SPEED if x0 is None else x0, 1, plant.n_x)[0]
    deviation = plant.C @ x - ref
    if not np.all(np.abs(deviation) < MEASUREMENT_BOUND):
        raise ValueError(f"x0 must keep the measurement within +-{MEASUREMENT_BOUND:g} of the reference "
                         f"(MEASUREMENT_BOUND, the observation space's limits), got x0={x0!r}")
    return x


def closing_time(value) -> int | tuple[int, int] | None:
    """The envs' ``closed_loop_from``: None (never closed), an int >= 0 (the closing step), or a pair
    ``(first, last)`` of ints, ``0 <= first <= last`` (a list from JSON too): each episode draws its closing
    step uniformly from ``first ... last`` inclusive. Returns None, the int, or the pair as a tuple."""
    def is_int(v) -> bool:
        return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)

    if value is None:
        return None
    if is_int(value):
        if value < 0:
            raise ValueError(f"closed_loop_from must be >= 0 (a step), got {value!r}")
        return int(value)
    if isinstance(value, tuple | list | np.ndarray) and len(value) == 2 and all(is_int(v) for v in value):
        first, last = int(value[0]), int(value[1])
        if 0 <= first <= last:
            return first, last
    raise ValueError(f"closed_loop_from must be None, an integer step >= 0 or a pair (first, last) of integer "
                     f"steps with 0 <= first <= last (a closing step drawn uniformly per episode), got {value!r}")


class _AttackLogic:
    """Everything of DelayAttack that is arrays over runs (shared by the env and the vector env)."""

    def __init__(self, n_runs, plant, controller, max_delay, horizon, closed_loop_from, reward, x0,
                 family="paper"):
        closed_loop_from = closing_time(closed_loop_from)
        #: (first, last): each episode draws its closing step from first ... last; None: the controller's own
        self.closing_range = closed_loop_from if isinstance(closed_loop_from, tuple) else None
        if self.closing_range is not None and controller is not None:
            raise ValueError(f"give closed_loop_from either directly or inside controller, not both; got "
                             f"closed_loop_from={self.closing_range!r} and controller={controller!r}")
        fixed = None if self.closing_range is not None else closed_loop_from
        self.plant, controller, noise_after_channel, model = env_loop(plant, family, controller, fixed)
        self.controller, self.family = controller, family
        #: each run's drawn loop values, (n_runs,) arrays by name (population families; None otherwise)
        self.loop_values: dict | None = None
        self.max_delay = integer("max_delay", max_delay, minimum=1)
        self.horizon = integer("horizon", horizon, minimum=1)
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
        self.reward = reward
        self.ref = np.broadcast_to(controller.ref, (self.plant.n_y,)).astype(float)
        self.x0 = initial_state(model.x0 if x0 is None and model is not None else x0, self.plant, self.ref)
        self.model = model
        self.core = LoopCore(self.plant, controller, n_runs, self.max_delay,
                             noise_after_channel=noise_after_channel)
        self.onset = np.full(n_runs, -1, dtype=np.int64)
        self.delay = np.zeros(n_runs, dtype=np.int64)
        self.u_before_delivery = np.zeros((n_runs, self.plant.n_u))
        p = self.plant
        u_max = controller.u_max
        high = np.concatenate([np.full(2 * p.n_y, MEASUREMENT_BOUND), np.full(p.n_u, u_max), [1.0, 1.0]])
        low = np.concatenate([-high[: 2 * p.n_y + p.n_u], [0.0, 0.0]])
        self.observation_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(self.max_delay + 1)
        self._obs = np.zeros((n_runs, low.size), dtype=np.float32)
        self._offset = np.concatenate([self.ref, self.ref, np.zeros(p.n_u)])
        self._one = np.zeros(1, dtype=np.int64)

    @property
    def closes_at(self) -> np.ndarray:
        """(n_runs,) int64: each run's closing step this episode (-1: never), ground truth for evaluators."""
        return self.core.closes_at

    def reset_runs(self, runs: np.ndarray, rngs) -> None:
        """Restart ``runs`` with their generators; with a ``closing_range``, each then draws its closing
        step (after the core's noise block of a reseed, so the first block is that of a fixed closing step)."""
        loops, self.loop_values = episode_loops(self.family, self.plant, self.controller, runs, rngs,
                                                self.loop_values, self.core.n_runs)
        self.core.reset_runs(runs, rngs, np.broadcast_to(self.x0, (runs.size, self.plant.n_x)), loops=loops)
        if self.closing_range is not None:
            first, last = self.closing_range
            self.core.closes_at[runs] = [int(rng.integers(first, last + 1)) for rng in rngs]
        self.onset[runs] = -1
        self.delay[runs] = 0

    def observation(self) -> np.ndarray:
        """[y_true_t - ref, y_{t-1} - ref, u_{t-1}, delta_{t-1} / max, t / horizon] per run (float32)."""
        c, obs, n_y = self.core, self._obs, self.plant.n_y
        # y_true, delivered and u are adjacent columns of the core's state matrix
        obs[:, : 2 * n_y + self.plant.n_u] = c.state[:, self.plant.n_x :] - self._offset
        obs[:, -2] = self.delay / self.max_delay
        obs[:, -1] = c.t / self.horizon
        return obs.copy()

    def check_actions(self, actions) -> np.ndarray:
        n = self.core.n_runs
        if n == 1 and isinstance(actions, int | np.integer) and not isinstance(actions, bool):
            if 0 <= actions <= self.max_delay:
                self._one[0] = actions
                return self._one
            raise ValueError(f"action must be an integer delay in 0 ... {self.max_delay}, got {actions}")
        actions = np.asarray(actions)
        check_action_shape(actions, n, f"an integer delay in 0 ... {self.max_delay}")
        if not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"action must be an integer delay in 0 ... {self.max_delay} per env, "
                             f"got {actions!r}")
        actions = actions.reshape(n)
        bad = (actions < 0) | (actions > self.max_delay)
        if bad.any():
            raise ValueError(f"action must be an integer delay in 0 ... {self.max_delay}, got "
                             f"{int(actions[bad][0])}")
        return actions.astype(np.int64)

    def failed(self) -> np.ndarray:
        """(n_runs,) bool: the runs whose plant has failed (:meth:`delay_env.plants.PlantModel.failed`)."""
        return np.zeros(self.core.n_runs, dtype=bool) if self.model is None else self.model.failed(self.core.x)

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Deliver with delays ``actions``, move on; returns (reward, truncated) per run."""
        c = self.core
        starting = (self.onset < 0) & (actions > 0)
        if starting.any():
            self.onset[starting] = c.t[starting]
        self.u_before_delivery = c.u.copy()
        if self.reward == "damage":
            closed = (c.closes_at >= 0) & (c.t >= c.closes_at)  # step t acts on the delivered measurement
        c.step(actions, active)
        self.delay = actions.copy()
        if self.reward == "delay":
            reward = actions * self.plant.dt
        else:  # squared tracking error of the true speed after this step, once the loop is closed
            error = ((c.x @ self.plant.C.T - self.ref) ** 2).sum(axis=1) * self.plant.dt
            reward = np.where(closed, error, 0.0)
        return reward, c.t >= self.horizon


_DOC_COMMON = """
    ## Action Space

    ``Discrete(max_delay + 1)``: the delay in steps (of 0.1 s for the car) injected into the
    measurement delivered at this step; default 0 ... 20 steps (up to 2 s, beyond the detector's N = 10).

    ## Observation Space

    ``Box((2 n_y + n_u + 2,), float32)``, limits +-1e6 for measurements, +-u_max for the input, [0, 1] for
    the last two; for the car 5 numbers, what an adversary on the
    feedback path can see: the fresh true measurement ``y_true_t - ref``, the last delivered (delayed)
    measurement ``y_{t-1} - ref``, the last control input ``u_{t-1}`` (read off the actuator bus), the delay
    injected at the previous step divided by ``max_delay``, and the elapsed fraction ``t / horizon``.
    With the detector's statistic appended when ``observe_statistic`` (white-box attacker).

    ## Rewards

    The attack value of the step: ``reward="delay"`` the injected delay in seconds (``delta_t dt``);
    ``reward="damage"`` the squared tracking error of the true speed ``(C x_{t+1} - ref)^2 dt`` once the
    loop is closed (steps ``t >= closes_at``; 0 before, and 0 in every step when the loop never closes): only
    then does the attack affect it, before that the error is the driver's. With a detector (default: the
    paper's IMM), ``alarm_penalty`` is subtracted at the alarm step and the episode terminates there: the
    return is the stealthy damage.

    ## Starting State

    ``x_0 = 60`` km/h (paper Sec. VI-A), channel empty, no attack yet. With ``closed_loop_from=(first,
    last)`` the episode's closing step is drawn uniformly from ``first ... last`` with the env's generator
    (the same seed gives the same step); the agent does not observe it.

    ## Episode End

    Termination: the detector's first alarm (with a detector). Truncation: ``horizon`` steps.

    ## Info

    ``delay``, ``onset`` (first step with a delay > 0, -1 before) and ``closes_at`` (the episode's closing
    step, -1: never) from the ground truth; with a detector
    also ``statistic``, ``alarm``, ``detection_step``, ``detection_delay`` (s after the onset; None -- NaN
    in the vector env -- unless detected now) and ``false_alarm`` (alarm before any delay was injected).
"""

_DOC_ARGS = """
    ## Arguments

    - ``max_delay``: largest delay the agent may inject, steps (default 20; the detectors' parameter of the
      same name is their largest delay hypothesis). ``max_attack_delay`` is its deprecated spelling.
    - ``horizon``: episode length in steps (default 1000, i.e. 100 s).
    - ``closed_loop_from``: step from which the controller acts on the delayed measurement (Fig. 1 of the
      paper: the cruise controller engages; with family "realistic" the human driver hands over to it), or
      None (open loop w.r.t. the attack, the paper's detection setting), or a pair ``(first, last)``
      (``0 <= first <= last``; a JSON list too): each episode draws its closing step uniformly from
      ``first ... last`` inclusive, unknown to the attacker (``info["closes_at"]`` has it); not together with
      an explicit ``controller`` (which then carries its own ``closed_loop_from``).
    - ``reward``: "delay" or "damage" (counted from the closing step on).
    - ``plant``: a name of the plant zoo (``delay_env.PLANTS``: "car", "longitudinal_vehicle", "dc_motor",
      "quadruple_tank", "inverted_pendulum"), a :class:`~delay_env.plants.PlantModel`, or a
      :class:`~delay_env.plant.LinearPlant` (default the paper's car). A zoo plant brings its controller for
      the family, its operating point (the default ``x0``) and its failure region: the episode terminates
      when the plant fails (``info["failed"]``; the pendulum falls).
    - ``controller``: a :class:`~delay_env.plant.ProportionalController` (default the paper's driver).
    - ``x0``: initial true state (default 60 km/h); its measurement must lie within +-1e6 of the reference.
    - ``render_mode``: None (default), "rgb_array" or "human" (see Rendering).
    - ``family``: "paper" (default: the paper's driver on the undelayed measurement, sensor noise before
      the channel, so a delay re-sends earlier samples exactly) or "realistic" (a
      :class:`~delay_env.plant.HumanDriver` with reaction lag and noisy perception, sensor noise added after
      the channel: the leaderboard's ranking family, ``docs/driver_model.md``); an explicit ``controller``
      replaces the family's driver.
"""

#: The Rendering section of the env docstrings (the vector envs add their convention).
DOC_RENDER = """
    ## Rendering

    ``render_mode="rgb_array"``: ``render()`` returns a (480, 640, 3) uint8 frame of the episode so far --
    the undelayed and the delivered measurement, the injected delay (and its onset), and, where a detector
    runs (``DetectorWrapper``, ``DetectorObservation``, a vector env's detector), its statistic, threshold
    and alarms -- drawn off screen with matplotlib (Agg), e.g. for :class:`gymnasium.wrappers.RecordVideo`
    (``pip install 'delay-attack-testbed[video]'``). ``"human"``: the same in a matplotlib window, updated
    after every reset and step at ``metadata["render_fps"]`` (needs a display; without one, as on a server or
    in CI, the first frame warns once and nothing is drawn, so gymnasium's ``check_env`` passes headless).
    ``render_mode=None`` (default) keeps no history: as fast as without rendering.
"""


def check_action_shape(actions: np.ndarray, n: int, what: str) -> None:
    """Actions of ``n`` runs: shape ``(n,)`` (a scalar only for a single run)."""
    if actions.shape == (n,) or (n == 1 and actions.ndim == 0):
        return
    if n == 1:
        raise ValueError(f"action must be {what}, got {actions!r}")
    raise ValueError(f"actions must have shape (num_envs,) = ({n},), {what} per sub-env; got shape "
                     f"{actions.shape}: {actions!r}")


class LogicEnv(gym.Env):
    """A single environment as the ``n_runs = 1`` view of an array ``logic`` (shared with its vector twin);
    exposes the ground truth (``core``, ``onset``) that wrappers read.

    With a render mode, every step appends a row of ``LOG_FIELDS`` to ``step_log``; a wrapper that runs a
    detector registers itself as ``render_overlay`` (its ``overlay()`` gives the statistic rows) and, in
    human mode, draws the window after its own update.
    """

    metadata = {"render_modes": RENDER_MODES, "render_fps": 10}
    #: Figure title.
    TITLE = ""
    LOG_FIELDS: tuple[str, ...] = ("t", "y_true", "delivered", "delay")

    def _attach(self, logic, render_mode: str | None) -> None:
        self.render_mode = check_render_mode(render_mode)
        self.logic = logic
        self.observation_space = logic.observation_space
        self.action_space = logic.action_space
        self.step_log = None if render_mode is None else StepLog(self.LOG_FIELDS)
        self.render_overlay = None
        self._plot = None if render_mode is None else EpisodePlot(
            render_mode, self.TITLE, logic.plant.dt, logic.horizon, fps=self.metadata["render_fps"])

    @property
    def core(self) -> LoopCore:
        return self.logic.core

    @property
    def onset(self) -> np.ndarray:
        return self.logic.onset

    def _restart(self, seed: int | None) -> None:
        super().reset(seed=seed)
        self.logic.reset_runs(np.arange(1), [self.np_random])
        if self.step_log is not None:
            self.step_log.reset_runs()

    def _shown(self) -> None:
        """After a reset or step in human mode: update the window (unless a detector wrapper will)."""
        if self.render_mode == "human" and self.render_overlay is None:
            self.render()

    def render(self):
        """The frame of the episode so far ("rgb_array"), or draw it in the window ("human"); see Rendering."""
        if self.render_mode is None:
            gym.logger.warn(f"render() called without a render mode; build the env with render_mode="
                            f"'rgb_array' or 'human' ({RENDER_MODES})")
            return None
        steps = self.step_log.series()
        extra: dict[str, Any] = {}
        if self.render_overlay is not None:
            rows, extra = self.render_overlay.overlay()
            n = min(len(steps["t"]), len(next(iter(rows.values()))))
            steps = {key: value[:n] for key, value in {**steps, **rows}.items()}
        return self._plot.draw(steps, onset=int(self.logic.onset[0]), **extra)

    def close(self) -> None:
        if self._plot is not None:
            self._plot.close()
        super().close()


class DelayAttackEnv(LogicEnv):
    __doc__ = ("""The adversary on the measurement path of the paper's cruise control is the agent.

    ## Description

    A car (``x_{t+1} = 0.99 x_t + u_t + w_t``, ``y_t = x_t + v_t``, dt = 0.1 s) is driven by a proportional
    "human driver" on the undelayed speed; an adversary sits on the feedback path and chooses, each step,
    how stale a measurement to deliver (``y_t = y_true[t - delta_t]``). Registered as ``DelayAttack-v0``,
    where it comes wrapped in :class:`~delay_env.envs.DetectorWrapper` with the paper's IMM detector
    (N = 10, p1 = 0.99, pi0 = 0.9, xi = 0.4), so that the return measures stealthy damage. This class
    alone has no detector.
""" + _DOC_COMMON + DOC_RENDER + _DOC_ARGS + """
    ``gym.make("DelayAttack-v0", ...)`` (:func:`make_attack_env`) also takes the detector's arguments:

    - ``detector``: "imm" (the paper's configuration, default), another registry name ("cusum", "chi2",
      "mht", "shiryaev") or import path ``package.module:Class``, None (no detector: this class alone), or
      a detector object (programmatic use only: such a spec is not JSON-serialisable, and
      ``gym.make(env.spec)`` cannot rebuild it).
    - ``detector_kwargs``: JSON-able constructor arguments of a detector given by name (for "imm" they
      override the paper's values), e.g. ``{"threshold": 0.5}``.
    - ``alarm_penalty``, ``observe_statistic``: as in :class:`~delay_env.envs.DetectorWrapper`.

    With detectors named by strings, ``env.spec.to_json()`` works and ``gym.make(env.spec)`` rebuilds the
    same wrapper stack (same observations for the same seed). In a ``SubprocVecEnv`` whose child processes
    do not import ``delay_env`` (spawn start method; SB3's default forkserver imports it since
    ``import delay_env`` asks it to), use the id ``"delay_env:DelayAttack-v0"``.

    ## Version History

    - v0: initial version (render modes "rgb_array" and "human", detectors given by registry strings plus
      ``detector_kwargs``, and ``family`` (default "paper") added without changing the default dynamics,
      spaces or rewards; later a random closing time per episode, ``closed_loop_from=(first, last)``, with
      ``info["closes_at"]``, and the "damage" reward counting only once the loop is closed).
""")

    TITLE = "DelayAttack-v0"

    def __init__(self, max_delay: int = 20, horizon: int = 1000,
                 closed_loop_from: int | tuple[int, int] | None = None, reward: str = "delay",
                 plant: str | PlantModel | LinearPlant | None = None,
                 controller: ProportionalController | None = None,
                 x0: float | None = None,
                 render_mode: str | None = None, family: str = "paper", *,
                 max_attack_delay: int | None = None) -> None:
        max_delay = renamed("max_delay", max_delay, "max_attack_delay", max_attack_delay, 20)
        self._attach(_AttackLogic(1, plant, controller, max_delay, horizon, closed_loop_from, reward, x0,
                                  family), render_mode)

    @property
    def u_before_delivery(self) -> np.ndarray:
        """u_{t-1} of the measurement just delivered (ground truth read by DetectorWrapper)."""
        return self.logic.u_before_delivery

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._restart(seed)
        obs = self.logic.observation()[0]
        self._shown()
        return obs, {"delay": 0, "onset": -1, "closes_at": int(self.logic.closes_at[0]),
                     **loop_info(self.logic.loop_values)}

    def step(self, action):
        actions = self.logic.check_actions(action)
        core, log = self.logic.core, self.step_log
        if log is not None:
            row = (int(core.t[0]), float(core.y_true[0, 0]))
        reward, truncated = self.logic.step(actions)
        failed = bool(self.logic.failed()[0])
        info = {"delay": int(actions[0]), "onset": int(self.logic.onset[0]),
                "closes_at": int(self.logic.closes_at[0]), "failed": failed}
        obs = self.logic.observation()[0]
        if log is not None:
            log.append((*row, float(core.delivered[0, 0]), float(actions[0])))
            self._shown()
        return obs, float(reward[0]), failed, bool(truncated[0]), info


class LogicVectorEnv(VectorEnv):
    """A native vector env as the ``n_runs = num_envs`` view of an array ``logic``, with an optional
    detector (``tracker``) whose statistic may be appended to the observation. Holds what both vector envs
    share: spaces, per-sub-env generators, restarts, the end of a step (done flags, same-step reset) and
    rendering (one ``step_log`` over the sub-envs, one figure drawn for each)."""

    metadata = {"render_modes": RENDER_MODES, "render_fps": 10, "autoreset_mode": AutoresetMode.NEXT_STEP}
    TITLE = ""
    LOG_FIELDS: tuple[str, ...] = ("t", "y_true", "delivered", "delay")

    def _attach(self, logic, tracker: DetectionTracker | None, show_statistic: bool, autoreset_mode,
                render_mode: str | None, detector_name: str | None = None) -> None:
        self.render_mode = check_render_mode(render_mode)
        self.metadata = {**self.metadata, "autoreset_mode": check_autoreset_mode(autoreset_mode)}
        self.logic, self.tracker, self._show_statistic = logic, tracker, show_statistic
        self.single_action_space = logic.action_space
        single = logic.observation_space
        if show_statistic:
            single = gym.spaces.Box(-np.inf, np.inf, shape=(single.shape[0] + 1,), dtype=np.float32)
        self.single_observation_space = single
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._rngs: list[np.random.Generator] = []
        self._done = np.zeros(self.num_envs, dtype=bool)
        fields = self.LOG_FIELDS + (() if tracker is None else ("statistic", "alarm"))
        self.step_log = None if render_mode is None else StepLog(fields, n_runs=self.num_envs, vector=True)
        self._plot = None if render_mode is None else EpisodePlot(
            render_mode, self.TITLE, logic.plant.dt, logic.horizon, fps=self.metadata["render_fps"])
        self._detector_name = detector_name

    def _obs(self) -> np.ndarray:
        obs = self.logic.observation()
        if self._show_statistic:
            obs = np.concatenate([obs, self.tracker.statistic[:, None].astype(np.float32)], axis=1)
        return obs

    def _restart(self, runs: np.ndarray) -> None:
        self.logic.reset_runs(runs, [self._rngs[r] for r in runs])
        if self.tracker is not None:
            self.tracker.reset_runs(runs, self.logic.core.x[runs].copy())
        if self.step_log is not None:
            self.step_log.reset_runs(runs)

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
        if self.render_mode == "human":
            self.render()
        return obs

    def _frame(self, run: int, series: list[dict[str, np.ndarray]] | None = None):
        """The frame of sub-env ``run``; with ``series`` (every sub-env's), on the scale they share."""
        extra: dict[str, Any] = {}
        if self.tracker is not None:
            extra = {"threshold": float(self.tracker.detector.threshold), "detector": self._detector_name}
        self._plot.title = f"{self.TITLE} [{run}]"
        steps = self.step_log.series(run) if series is None else series[run]
        return self._plot.draw(steps, onset=int(self.logic.onset[run]), scale_with=series or (), **extra)

    def render(self) -> tuple[np.ndarray, ...] | None:
        """A tuple with the frame of every sub-env ("rgb_array", gymnasium's VectorEnv convention), or sub-env
        0 drawn in the window ("human"); see Rendering."""
        if self.render_mode is None:
            gym.logger.warn(f"render() called without a render mode; build the env with render_mode="
                            f"'rgb_array' or 'human' ({RENDER_MODES})")
            return None
        if self.render_mode == "human":
            return self._frame(0)
        series = [self.step_log.series(run) for run in range(self.num_envs)]
        return tuple(self._frame(run, series) for run in range(self.num_envs))

    def close_extras(self, **kwargs: Any) -> None:
        if self._plot is not None:
            self._plot.close()


_DOC_VECTOR_RENDER = """
    The vector env's ``render()`` returns a tuple with one frame per sub-env (gymnasium's ``VectorEnv``
    convention, which ``gymnasium.wrappers.vector.RecordVideo`` tiles), all on one scale; each frame costs
    ~10 ms and the history ``num_envs`` rows per step, so render small vector envs. ``"human"`` shows
    sub-env 0.
"""


class DelayAttackVectorEnv(LogicVectorEnv):
    __doc__ = ("""Native vector version of ``DelayAttack-v0``: all sub-envs and the detector in one batched step.

    ## Description

    ``gym.make_vec("DelayAttack-v0", num_envs, vectorization_mode="vector_entry_point")``. Same physics,
    spaces and rewards as :class:`DelayAttackEnv` + :class:`~delay_env.envs.DetectorWrapper`; sub-env i
    is seeded with ``seed + i``, so ``num_envs = 1`` reproduces the single env step for step. Autoreset:
    gymnasium's next-step mode (the step after an episode ends resets that sub-env, ignoring its action,
    with reward 0). Infos are arrays over the sub-envs. Actions: an integer array shaped ``(num_envs,)``.
""" + _DOC_COMMON + DOC_RENDER + _DOC_VECTOR_RENDER + _DOC_ARGS + """    - ``num_envs``: number of sub-environments.
    - ``detector``: "imm" (the paper's configuration, default), another registry name or import path,
      None, or a detector object with ``reset_runs`` (one detector for all sub-envs).
    - ``detector_kwargs``: constructor arguments of a detector given by name (for "imm": overrides of the
      paper's values), e.g. ``{"threshold": 0.5}``.
    - ``alarm_penalty``, ``observe_statistic``: as in :class:`~delay_env.envs.DetectorWrapper`.
    - ``autoreset_mode``: "next_step" (default) or "same_step" (used by the SB3 adapter).

    ## Version History

    - v0: initial version (render modes, ``detector_kwargs`` and ``family`` added without changing the
      default dynamics; later a random closing time per episode, ``closed_loop_from=(first, last)``, with
      ``info["closes_at"]``, and the "damage" reward counting only once the loop is closed).
""")

    TITLE = "DelayAttack-v0"

    def __init__(self, num_envs: int = 1, max_delay: int = 20, horizon: int = 1000,
                 closed_loop_from: int | tuple[int, int] | None = None, reward: str = "delay",
                 plant: str | PlantModel | LinearPlant | None = None,
                 controller: ProportionalController | None = None,
                 x0: float | None = None,
                 detector="imm", alarm_penalty: float = 10.0, observe_statistic: bool = False,
                 autoreset_mode: str = "next_step", render_mode: str | None = None,
                 detector_kwargs: dict[str, Any] | None = None, family: str = "paper", *,
                 max_attack_delay: int | None = None) -> None:
        self.num_envs = integer("num_envs", num_envs, minimum=1)
        max_delay = renamed("max_delay", max_delay, "max_attack_delay", max_attack_delay, 20)
        logic = _AttackLogic(self.num_envs, plant, controller, max_delay, horizon, closed_loop_from, reward,
                             x0, family)
        if detector is None and detector_kwargs:
            raise ValueError(f"detector_kwargs need a detector, got detector=None and {detector_kwargs!r}")
        kwargs = detector_kwargs_of(detector, detector_kwargs)
        det = load_detector(detector, plant=logic.plant, **kwargs) if isinstance(detector, str) else detector
        tracker = None if det is None else DetectionTracker(det, self.num_envs, logic.plant.dt)
        self.alarm_penalty = finite_float("alarm_penalty", alarm_penalty)
        if self.alarm_penalty < 0:
            raise ValueError(f"alarm_penalty must be >= 0, got {alarm_penalty}")
        self.observe_statistic = boolean("observe_statistic", observe_statistic)
        if self.observe_statistic and tracker is None:
            raise ValueError("observe_statistic needs a detector")
        self._attach(logic, tracker, self.observe_statistic, autoreset_mode, render_mode, detector_name(detector))

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        self._reset_all(seed)
        if self.render_mode == "human":
            self.render()
        return self._obs(), {"closes_at": self.logic.closes_at.copy()}

    def step(self, actions):
        self._check_started()
        actions = self.logic.check_actions(actions)
        done = self._done
        active = ~done
        core = self.logic.core
        t = core.t.copy()
        if self.step_log is not None:
            y_true = core.y_true[:, 0].copy()
        reward, truncated = self.logic.step(actions, active)
        failed = self.logic.failed()
        terminated = failed.copy()
        info: dict[str, Any] = {"delay": actions.copy(), "onset": self.logic.onset.copy(), "failed": failed}
        if self.tracker is not None:
            found = self.tracker.observe(self.logic.u_before_delivery, core.delivered, t, self.logic.onset)
            info.update(found)
            reward = reward - self.alarm_penalty * found["alarm"]
            terminated |= found["alarm"]
        if self.step_log is not None:  # the rows of the sub-envs that stepped (not those restarting now)
            row = {"t": t, "y_true": y_true, "delivered": core.delivered[:, 0], "delay": actions}
            if self.tracker is not None:
                row.update(statistic=self.tracker.statistic, alarm=self.tracker.alarm)
            self.step_log.append_runs(np.flatnonzero(active), row)
        if done.any():
            runs = np.flatnonzero(done)
            self._restart(runs)
            reward[runs], terminated[runs], truncated[runs] = 0.0, False, False
            info["onset"][runs], info["failed"][runs] = -1, False
            if self.tracker is not None:
                for key, value in (("statistic", self.tracker.initial_statistic), ("alarm", False),
                                   ("detection_step", -1), ("detection_delay", np.nan), ("false_alarm", False)):
                    info[key][runs] = value
        info["closes_at"] = self.logic.closes_at.copy()  # of the episodes restarted here: their new one
        return self._finish_step(terminated, truncated, info), reward, terminated, truncated, info


def check_autoreset_mode(mode) -> AutoresetMode:
    """``"next_step"`` (gymnasium's default) or ``"same_step"`` (the ended sub-env restarts within the step;
    its last observation goes to ``info["final_obs"]``, rows flagged by ``info["_final_obs"]``)."""
    modes = {"next_step": AutoresetMode.NEXT_STEP, "same_step": AutoresetMode.SAME_STEP,
             AutoresetMode.NEXT_STEP: AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP: AutoresetMode.SAME_STEP}
    if mode not in modes:
        raise ValueError(f"autoreset_mode must be 'next_step' or 'same_step', got {mode!r}")
    return modes[mode]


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


def make_attack_env(detector="imm", detector_kwargs: dict[str, Any] | None = None, alarm_penalty: float = 10.0,
                    observe_statistic: bool = False, max_delay: int = 20, horizon: int = 1000,
                    closed_loop_from: int | tuple[int, int] | None = None, reward: str = "delay",
                    plant: str | PlantModel | LinearPlant | None = None,
                    controller: ProportionalController | None = None,
                    x0: float | None = None,
                    render_mode: str | None = None, family: str = "paper", *,
                    max_attack_delay: int | None = None) -> gym.Env:
    """Entry point of ``DelayAttack-v0``: :class:`DelayAttackEnv` in a :class:`DetectorWrapper` running
    ``detector`` (the paper's IMM by default; a registry name such as "cusum" or an import path, with
    ``detector_kwargs``; a detector object; ``detector=None`` gives the bare env). The other arguments are
    DelayAttackEnv's and DetectorWrapper's. Detectors named by strings keep ``env.spec`` JSON-serialisable
    and let ``gym.make(env.spec)`` rebuild the same stack."""
    from delay_env.envs.detection import DetectorWrapper

    max_delay = renamed("max_delay", max_delay, "max_attack_delay", max_attack_delay, 20)
    env = DelayAttackEnv(max_delay=max_delay, horizon=horizon, closed_loop_from=closed_loop_from,
                         reward=reward, plant=plant, controller=controller, x0=x0, render_mode=render_mode,
                         family=family)
    if detector is None:
        if detector_kwargs:
            raise ValueError(f"detector_kwargs need a detector, got detector=None and {detector_kwargs!r}")
        boolean("observe_statistic", observe_statistic)
        if observe_statistic:
            raise ValueError("observe_statistic needs a detector")
        return env
    return DetectorWrapper(env, detector, alarm_penalty=alarm_penalty, observe_statistic=observe_statistic,
                           detector_kwargs=detector_kwargs)


# gym.make reads the render modes of an entry point from its ``metadata`` (to add RenderCollection for
# "rgb_array_list", HumanRendering where needed): the function declares the env's
make_attack_env.metadata = DelayAttackEnv.metadata
