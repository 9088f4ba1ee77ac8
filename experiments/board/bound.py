"""The asymptotic reference of a scenario (the board's ``bound`` row): the first-order approximation of how
fast a detector with the board's false-alarm budget can detect its attacks, computed from the scenario's model.

It is not a lower bound at the board's budget: finite-threshold detectors beat it (Shiryaev at 0.88 times it
on inverted_pendulum/realistic/ramp; for an i.i.d. Gaussian shift at the board's gamma the optimal CUSUM sits
at 0.65-0.87 times it), and its 200 runs give it a standard error of about 9 %. Lorden's and Lai's result
behind it: a detector whose mean time to a false alarm is at least ``gamma`` steps has an average detection
delay of at least ``log(gamma) / I`` steps as ``gamma`` grows, with ``I`` the Kullback-Leibler information per
step between the attacked and the nominal law of *everything the detector receives* (here the delivered
measurements ``y_t`` and the inputs ``u_t``, which through the driver's reaction carry information about the
true speed). For attacks whose information changes over time (ramps, bursts, replays) the same idea gives the
first time at which the expected log-likelihood ratio of the known attack path reaches ``log(gamma)``.

Estimate (documented approximation, see docs/benchmark.md): simulate attacked runs of the scenario; run two
exact Kalman filters on the loop as a linear-Gaussian model (state ``x_t ... x_{t-M}`` and the driver's slow
estimation error ``b_t``; measurements ``y_t = C x_{t - delta_t} + v_t`` and, while the operator drives,
``K ref - u_t = K (C x_{t-L} + b_t + e_t)`` with his gain K; any plant dimensions): one that knows the true
delay path from the onset on, one that assumes no delay. Their log-likelihood ratio accumulated from the
onset is that of an oracle that knows when and how the attack happens; its first passage of ``log(gamma)``
(``gamma`` = the mean pre-onset window divided by the false-alarm budget, the ARL that spends the budget)
averaged over runs is the reference. It is fast because the oracle knows the onset and the path, but it
compares with ``log(gamma)`` instead of a threshold calibrated to the budget, so a real detector can still
be faster. A population's runs each get the oracle of their own loop.

The paper family is degenerate: its measurement noise is drawn before the channel (a delayed sample is an
exact repeat) and its driver's input is an exact function of the undelayed measurement, so the information
is infinite and the bound is 0 (the sentinel detectors attain it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detectors.metrics import mean_se

#: Steps before the onset over which both filters run together (identical there) to forget their start.
BURN_IN = 60
#: Steps after the onset that the oracle is followed at most (a run not detected by then counts as
#: detected then, which lowers the reference) and the largest delay its state holds (a run whose
#: attack path needs more, e.g. a growing replay, stops there the same way).
WINDOW = 300
DEPTH_CAP = 64
#: Variance given to a measurement that carries no information at a step (the input while saturated or
#: while the cruise controller, not the human, drives): both filters use it, so it cancels in the ratio.
NO_INFORMATION = 1e12


@dataclass(frozen=True, eq=False)
class LoopModel:
    """The loop as a linear-Gaussian model (what the bound needs); any plant dimensions.

    Parameters
    ----------
    A, B, C, Q, R : the plant ``x+ = A x + B u + w``, ``y = C x + v``, ``w ~ N(0, Q)``, ``v ~ N(0, R)``.
    ref : (n_y,) the operator's reference.
    driver_gain : (n_u, n_y) K in ``u = clip(K (ref - perceived))``; None when the input carries no
        information.
    driver_lag : L, the reaction lag in steps (perceived output ``C x_{t-L} + b_t + e_t``).
    perception_std : (n_y,) standard deviations of the white observation noise ``e_t``.
    u_max : input saturation (a saturated input tells nothing exact about the perception).
    perception_bias_std, perception_bias_corr : the slowly varying estimation error ``b_t``, a stationary
        AR(1) per output with these standard deviations (n_y,) and this coefficient (a state of the model).
    closed_loop_from : from this step the controller acts on the delivered measurement (its input is a
        function of what the detector already sees: no information); None: never.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    ref: np.ndarray
    driver_gain: np.ndarray | None
    driver_lag: int
    perception_std: np.ndarray
    u_max: float
    perception_bias_std: np.ndarray
    perception_bias_corr: float = 0.0
    closed_loop_from: int | None = None


def log_gamma(onset: np.ndarray, horizon: int, budget: float) -> float:
    """``log`` of the ARL (steps) that spends ``budget`` over the mean pre-onset window."""
    window = float(np.minimum(onset, horizon).mean())
    return float(np.log(max(window, 1.0) / budget))


@dataclass(frozen=True, eq=False)
class StackedLoops:
    """The runs' loops stacked along a first axis (one :class:`LoopModel` per run; ``gain`` None when the
    input carries no information in any run, ``closed_from`` a step past every horizon for never)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    ref: np.ndarray
    gain: np.ndarray | None
    lag: np.ndarray
    perception_std: np.ndarray
    u_max: np.ndarray
    bias_std: np.ndarray
    bias_corr: np.ndarray
    closed_from: np.ndarray

    @classmethod
    def stack(cls, models: list[LoopModel]) -> StackedLoops:
        informative = {m.driver_gain is not None for m in models}
        if len(informative) > 1:
            raise ValueError("the runs' loops must all have a driver gain or none")
        never = np.iinfo(np.int64).max

        def rows(name: str) -> np.ndarray:
            return np.stack([np.asarray(getattr(m, name), dtype=float) for m in models])

        return cls(A=rows("A"), B=rows("B"), C=rows("C"), Q=rows("Q"), R=rows("R"), ref=rows("ref"),
                   gain=rows("driver_gain") if informative == {True} else None,
                   lag=np.array([m.driver_lag for m in models], dtype=np.int64),
                   perception_std=rows("perception_std"), u_max=rows("u_max"),
                   bias_std=rows("perception_bias_std"), bias_corr=rows("perception_bias_corr"),
                   closed_from=np.array([never if m.closed_loop_from is None else m.closed_loop_from
                                         for m in models], dtype=np.int64))

    def take(self, runs: np.ndarray) -> StackedLoops:
        return StackedLoops(**{name: None if value is None else value[runs] for name, value in vars(self).items()})


class _AugmentedModel:
    """The loop's state ``s_t = [x_t, x_{t-1}, ..., x_{t-depth+1}, b_t]`` (``depth n_x + n_y``) with its
    block-shift dynamics, for a stack of runs' loops; the prediction step exploits the shift (O(size^2) per
    run instead of size^3)."""

    def __init__(self, loops: StackedLoops, depth: int) -> None:
        self.loops, self.depth = loops, depth
        n_x, n_y = loops.A.shape[1], loops.C.shape[1]
        self.n_x, self.n_y = n_x, n_y
        self.size = depth * n_x + n_y
        self.bias = slice(depth * n_x, self.size)
        rho = loops.bias_corr
        self.Q_bias = (loops.bias_std ** 2 * (1 - rho[:, None] ** 2))[:, :, None] * np.eye(n_y)

    def block(self, lag: np.ndarray | int) -> np.ndarray:
        """Column indices of ``x_{t-lag}`` per run: (m, n_x)."""
        return np.asarray(lag)[..., None] * self.n_x + np.arange(self.n_x)

    def predict(self, mean: np.ndarray, cov: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next state's mean (m, size) and covariance (m, size, size) after input ``u`` (m, n_u)."""
        m, n_x, k = self.loops, self.n_x, (self.depth - 1) * self.n_x
        rho, bias = m.bias_corr, self.bias
        new_mean = np.empty_like(mean)
        new_mean[:, :n_x] = np.einsum("rij,rj->ri", m.A, mean[:, :n_x]) + np.einsum("rij,rj->ri", m.B, u)
        new_mean[:, n_x: n_x + k] = mean[:, :k]
        new_mean[:, bias] = rho[:, None] * mean[:, bias]
        # s' = F s + noise with F: x_t -> A x_t, x_{t-j} -> x_{t-j-1} (j < depth - 1), b -> rho b
        keep = np.r_[np.arange(k), np.arange(self.depth * n_x, self.size)]  # old coordinates that survive
        moved = np.r_[np.arange(n_x, n_x + k), np.arange(self.depth * n_x, self.size)]  # their new places
        scale = np.concatenate([np.ones((len(rho), k)), np.repeat(rho[:, None], self.n_y, axis=1)], axis=1)
        new_cov = np.zeros_like(cov)
        new_cov[:, moved[:, None], moved[None, :]] = (cov[:, keep[:, None], keep[None, :]]
                                                      * scale[:, :, None] * scale[:, None, :])
        top = np.einsum("rij,rjk->rik", m.A, cov[:, :n_x, keep]) * scale[:, None, :]  # cov(A x_t, survivors)
        new_cov[:, :n_x, moved] = top
        new_cov[:, moved, :n_x] = np.swapaxes(top, 1, 2)
        new_cov[:, :n_x, :n_x] = m.A @ cov[:, :n_x, :n_x] @ np.swapaxes(m.A, 1, 2) + m.Q
        new_cov[:, bias, bias] += self.Q_bias
        return new_mean, new_cov


def oracle_delays(model: LoopModel | list[LoopModel], u: np.ndarray, y: np.ndarray, x: np.ndarray,
                  delay: np.ndarray, onset: np.ndarray, threshold: float) -> np.ndarray:
    """Steps from the onset until the known-path log-likelihood ratio first reaches ``threshold``, per run
    (the horizon minus the onset when it never does within the horizon). ``model``: the loop of every run,
    or a list of each run's own loop; ``u`` (n, T, n_u), ``y`` (n, T, n_y), ``x`` (n, T, n_x); ``delay``:
    (n, T) injected delays; ``onset``: (n,). The runs are filtered together, each with its own loop and
    state depth (a run's numbers do not depend on the runs beside it, up to rounding)."""
    n, horizon = y.shape[:2]
    attacked = onset < horizon
    out = np.where(attacked, horizon - onset, 0).astype(np.int64)
    runs = np.flatnonzero(attacked)
    if runs.size == 0:
        return out
    loops = StackedLoops.stack([model] * n if isinstance(model, LoopModel) else list(model)).take(runs)
    window_end = np.minimum(onset[runs] + WINDOW, horizon)
    in_window = (np.arange(horizon)[None, :] >= onset[runs, None]) & (np.arange(horizon)[None, :] < window_end[:, None])
    largest = np.where(in_window, delay[runs], 0).max(axis=1)
    depth = np.minimum(np.maximum(loops.lag, largest), DEPTH_CAP) + 1  # a run's states x_t ... x_{t-depth+1}
    aug = _AugmentedModel(loops, int(depth.max()))  # then b_t; a run reads only its own depth
    n_x, n_y, n_u, size = aug.n_x, aug.n_y, loops.B.shape[2], aug.size
    start = np.maximum(onset[runs] - BURN_IN, depth)
    m = len(runs)
    rows = np.arange(m)
    # both filters start from the true lagged states with a loose covariance (the bias from its stationary
    # law), BURN_IN steps before the onset; they are identical until the onset
    mean = np.zeros((m, size))
    lagged = np.maximum(start[:, None] - np.arange(aug.depth)[None, :], 0)  # lags beyond a run's depth: unread
    mean[:, : aug.depth * n_x] = x[runs[:, None], lagged].reshape(m, aug.depth * n_x)
    cov = np.zeros((m, size, size))
    cov[:, : aug.depth * n_x, : aug.depth * n_x] = np.eye(aug.depth * n_x) * 10.0
    cov[:, aug.bias, aug.bias] = np.maximum(loops.bias_std ** 2, 1e-12)[:, :, None] * np.eye(n_y)
    filters = [(mean.copy(), cov.copy()), (mean, cov)]  # [nominal, known path]
    gain = loops.gain
    # the input's information: o_t = K ref - u_t = K (C x_{t-L} + b_t) + K e_t while the operator drives
    n_obs = n_y + (n_u if gain is not None else 0)
    H_u = R_u = None
    if gain is not None:
        R_u = np.einsum("rij,rj,rkj->rik", gain, loops.perception_std ** 2, gain)
        H_u = np.zeros((m, n_u, size))
        H_u[rows[:, None, None], np.arange(n_u)[None, :, None], aug.block(loops.lag)[:, None, :]] = gain @ loops.C
        H_u[:, :, aug.bias] = gain
        driver_obs = np.einsum("rij,rj->ri", gain, loops.ref)  # K ref
    llr = np.zeros(m)
    crossed = np.full(m, -1, dtype=np.int64)
    t = start.copy()
    stopped = np.full(m, -1, dtype=np.int64)  # steps after the onset at which the oracle was left
    while True:
        tt = np.minimum(t, horizon - 1)
        d_path = np.where(t >= onset[runs], delay[runs, tt], 0)
        leaving = (crossed < 0) & (stopped < 0) & ((t >= window_end) | (d_path >= depth))
        stopped[leaving] = t[leaving] - onset[runs][leaving]
        live = (t < horizon) & (crossed < 0) & (stopped < 0)
        if not live.any():
            break
        d_path = np.minimum(d_path, depth - 1)
        u_t = u[runs, tt]
        obs = y[runs, tt]
        R = np.zeros((m, n_obs, n_obs))
        R[:, :n_y, :n_y] = loops.R
        if gain is not None:
            informative = (tt < loops.closed_from) & (np.abs(u_t) < loops.u_max[:, None]).all(axis=1)
            obs = np.concatenate([obs, driver_obs - u_t], axis=1)
            R[:, n_y:, n_y:] = np.where(informative[:, None, None], R_u, NO_INFORMATION * np.eye(n_u))
        loglik = []
        for k, d in enumerate((np.zeros(m, dtype=np.int64), d_path)):
            mu, P = filters[k]
            H = np.zeros((m, n_obs, size))
            H[rows[:, None, None], np.arange(n_y)[None, :, None], aug.block(d)[:, None, :]] = loops.C
            if H_u is not None:
                H[:, n_y:] = H_u
            e = obs - np.einsum("rij,rj->ri", H, mu)
            HP = H @ P
            S = HP @ np.swapaxes(H, 1, 2) + R
            S_inv = np.linalg.inv(S)
            K = np.swapaxes(HP, 1, 2) @ S_inv
            loglik.append(-0.5 * (np.einsum("ri,rij,rj->r", e, S_inv, e) + np.linalg.slogdet(2 * np.pi * S)[1]))
            mu = mu + np.einsum("rij,rj->ri", K, e)
            P = P - K @ HP
            mu, P = aug.predict(mu, P, u_t)  # the input applied after this measurement
            filters[k] = (np.where(live[:, None], mu, filters[k][0]),
                          np.where(live[:, None, None], P, filters[k][1]))
        after = live & (t >= onset[runs])
        llr = np.where(after, llr + loglik[1] - loglik[0], llr)
        newly = after & (llr >= threshold) & (crossed < 0)
        crossed[newly] = t[newly] - onset[runs][newly]
        t = np.where(live, t + 1, t)
    found = crossed >= 0
    out[runs[found]] = crossed[found]
    left = ~found & (stopped >= 0)
    out[runs[left]] = stopped[left]
    return out


def information_bound(model: LoopModel | list[LoopModel], u: np.ndarray, y: np.ndarray, x: np.ndarray,
                      delay: np.ndarray, onset: np.ndarray, *, budget: float, dt: float) -> dict:
    """The bound row's numbers: ``add_s`` (mean oracle delay, s) and its standard error, ``log_gamma``;
    ``model`` is the loop of every run, or a list of each run's own loop (a population)."""
    threshold = log_gamma(onset, y.shape[1], budget)
    delays = oracle_delays(model, u, y, x, delay, onset, threshold)
    attacked = onset < y.shape[1]
    add, se = mean_se(delays[attacked] * dt)
    return {"add_s": add, "add_se_s": se, "log_gamma": threshold, "runs": int(attacked.sum())}


#: Attacked runs simulated per scenario for the bound.
#: Version of the bound's numbers (:func:`information_bound`, :func:`run_bound`); bump it when they change.
BOUND_VERSION = 1
BOUND_RUNS = 200
#: Offset of the bound's simulation seed from the scenario's (its runs are not the board's runs).
BOUND_SEED_OFFSET = 7919


def loop_model(scenario) -> LoopModel | None:
    """The scenario's (nominal) loop as a :class:`LoopModel`, or None for the paper family (degenerate)."""
    plant, controller, noise_after_channel = scenario.loop()
    return loop_model_of(plant, controller) if noise_after_channel else None


def loop_model_of(plant, controller) -> LoopModel:
    """The loop of ``plant`` and a :class:`~delay_env.plant.HumanDriver` (sensor noise after the channel)."""

    def matrix(gain) -> np.ndarray:
        gain = np.asarray(gain, dtype=float)
        return gain if gain.ndim == 2 else gain * np.eye(plant.n_u, plant.n_y)

    def per_output(value) -> np.ndarray:
        return np.broadcast_to(np.asarray(value, dtype=float), (plant.n_y,)).copy()

    return LoopModel(A=plant.A, B=plant.B, C=plant.C, Q=plant.Q, R=plant.R, ref=per_output(controller.ref),
                     driver_gain=matrix(controller.gain), driver_lag=int(controller.lag),
                     perception_std=per_output(controller.perception_std), u_max=float(controller.u_max),
                     perception_bias_std=per_output(controller.perception_bias_std),
                     perception_bias_corr=float(controller.perception_bias_corr),
                     closed_loop_from=controller.closed_loop_from)


@dataclass(frozen=True)
class BoundTask:
    """The bound of ``scenario`` at false-alarm ``budget`` (cached like the board's tasks)."""

    scenario: object
    budget: float
    runs: int = BOUND_RUNS

    def key(self) -> dict:
        from experiments.board.work import numbers_identity

        return {**numbers_identity(), "kind": "bound", "bound": BOUND_VERSION, "budget": self.budget,
                "runs": self.runs, "scenario": self.scenario.definition()}


def run_bound(task: BoundTask) -> dict:
    """Simulate the scenario's attacked runs and compute its bound (JSON-able, never raises)."""
    from delay_env import simulate

    scenario = task.scenario
    model = loop_model(scenario)
    if model is None:
        return {"status": "ok", "error": None, "add_s": 0.0, "add_se_s": 0.0, "degenerate": True}
    try:
        plant, controller, noise_after_channel = scenario.loop()
        seed, population = scenario.seed + BOUND_SEED_OFFSET, scenario.population
        traj = simulate(plant, controller, scenario.schedule, task.runs, scenario.n_steps, seed, scenario.model().x0,
                        noise_after_channel=noise_after_channel, population=population)
        models: LoopModel | list[LoopModel] = model
        drawn = scenario.drawn_loops(0, task.runs, seed=seed)
        if drawn is not None:  # the runs' own loops, drawn again from their streams
            models = [loop_model_of(*run_loop) for run_loop in drawn[0]]
        found = information_bound(models, traj.u, traj.y, traj.x, traj.delay, traj.onset, budget=task.budget,
                                  dt=plant.dt)
    except Exception as err:  # noqa: BLE001 - a failed bound is reported as a failed row
        return {"status": "failed", "error": f"{type(err).__name__}: {err}"}
    return {"status": "ok", "error": None, "degenerate": False, **found}
