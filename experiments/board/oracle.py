"""The calibrated oracle: a CUSUM of the exact log-likelihood ratio that knows each run's true loop and the
attack's delay path relative to its onset, but not the onset (the board's ``oracle`` reference row).

Per run two Kalman filters of the loop as a linear-Gaussian model (:class:`experiments.board.bound.LoopModel`,
scalar plants): the state ``s_t = [x_t, x_{t-1}, ..., x_{t-D+1}, b_t]`` holds the lagged speeds and the
driver's slow estimation error; the measurements are ``y_t = c x_{t-d} + v_t`` and, while the operator drives
and ``|u_t| < u_max``, ``k ref - u_t = k (c x_{t-L} + b_t + e_t)``. The nominal filter has ``d = 0``; the
alternative reads ``y_t`` with ``d = path[t - nu]``, the attack's delay ``t - nu`` steps after a candidate
onset ``nu``. With ``l_t`` the log-likelihood ratio of the two one-step predictive densities of step t,

    S_t = max(0, S_{t-1} + l_t),    S_{-1} = 0,

and whenever ``S_t = 0`` the alternative restarts from the nominal filter's posterior with ``nu = t + 1``
(before an onset both models are the same law, so ``S_t`` is the exact log-likelihood ratio of onset ``nu``
against no attack: the CUSUM's recursion with the onset at its last reset). Like every detector it is
calibrated on the scenario's clean calibration runs to the board's budget (each calibration run gets the path
the scenario's schedule draws for it), so its ADD is attainable by a detector that knows the loop and the
attack law: a reference, not a bound.

Not on the board yet (:data:`ORACLE_FAMILIES` is empty): restarting at the last zero loses the true onset
when the statistic returns to 0 just after it, so detectors beat it (see :data:`ORACLE_FAMILIES`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from experiments.board.bound import DEPTH_CAP, NO_INFORMATION, LoopModel


def _stack(models: list[LoopModel]) -> dict[str, np.ndarray]:
    """Per-run parameters (n,) of scalar loop models."""
    for m in models:
        if m.A.shape != (1, 1) or m.C.shape != (1, 1) or m.B.shape != (1, 1):
            raise ValueError(f"the oracle takes scalar plants (n_x = n_y = n_u = 1), got A {m.A.shape}, "
                             f"B {m.B.shape}, C {m.C.shape}")
        if m.driver_gain is None:
            raise ValueError("the oracle needs the operator's gain (a loop whose input carries information)")

    def column(get) -> np.ndarray:
        return np.array([float(get(m)) for m in models])

    closed = np.array([-1 if m.closed_loop_from is None else m.closed_loop_from for m in models], dtype=np.int64)
    return {"a": column(lambda m: m.A[0, 0]), "b": column(lambda m: m.B[0, 0]), "c": column(lambda m: m.C[0, 0]),
            "q": column(lambda m: m.Q[0, 0]), "r": column(lambda m: m.R[0, 0]),
            "k": column(lambda m: m.driver_gain[0, 0]), "lag": np.array([m.driver_lag for m in models]),
            "se2": column(lambda m: m.perception_std[0] ** 2), "sb2": column(lambda m: m.perception_bias_std[0] ** 2),
            "rho": column(lambda m: m.perception_bias_corr), "ref": column(lambda m: m.ref[0]),
            "u_max": column(lambda m: m.u_max), "closed": closed}


def oracle_statistic(models: list[LoopModel], u: np.ndarray, y: np.ndarray, x0: np.ndarray,
                     path: np.ndarray, backend: str = "auto") -> np.ndarray:
    """``S_t`` (n, T) of every run: ``models`` one per run, ``u``, ``y`` (n, T), ``x0`` (n,) the known start,
    ``path`` (n, T) integers: the delay of the attack ``k`` steps after its onset (capped at
    :data:`~experiments.board.bound.DEPTH_CAP`). ``backend``: "auto" (the compiled kernel) or "numpy" (the
    readable reference, batched over runs; equal to rounding)."""
    if backend not in ("auto", "numpy"):
        raise ValueError(f"backend must be 'auto' or 'numpy', got {backend!r}")
    p = _stack(models)
    n, horizon = y.shape
    u, y = np.ascontiguousarray(u, dtype=float), np.ascontiguousarray(y, dtype=float)
    if u.shape != y.shape or np.shape(x0) != (n,) or np.shape(path) != (n, horizon) or len(models) != n:
        raise ValueError(f"u, y, path must be (n, T), x0 (n,) and one model per run, got u {u.shape}, y {y.shape}, "
                         f"x0 {np.shape(x0)}, path {np.shape(path)}, {len(models)} models")
    path = np.ascontiguousarray(np.minimum(np.asarray(path, dtype=np.int64), DEPTH_CAP))
    depth = int(max(path.max(initial=0), p["lag"].max(initial=0))) + 1
    if backend == "auto":
        statistic = np.empty((n, horizon))
        _oracle_kernel(u, y, np.asarray(x0, dtype=float), path, p["a"], p["b"], p["c"], p["q"], p["r"], p["k"],
                       p["lag"], p["se2"], p["sb2"], p["rho"], p["ref"], p["u_max"], p["closed"], depth, statistic)
        return statistic
    size, bias, rows = depth + 1, depth, np.arange(n)
    a, b, c, k, rho = p["a"], p["b"], p["c"], p["k"], p["rho"]
    q_bias = p["sb2"] * (1.0 - rho**2)
    mean = np.zeros((n, size))
    mean[:, :depth] = np.asarray(x0, dtype=float)[:, None]
    cov = np.zeros((n, size, size))
    cov[:, bias, bias] = p["sb2"]
    filters = [[mean, cov], [mean.copy(), cov.copy()]]  # [nominal, alternative]
    since = np.zeros(n, dtype=np.int64)
    statistic = np.empty((n, horizon))
    total = np.zeros(n)
    for t in range(horizon):
        u_t, y_t = u[:, t], y[:, t]
        informative = (np.abs(u_t) < p["u_max"]) & ((p["closed"] < 0) | (t < p["closed"]))
        r_u = np.where(informative, k**2 * p["se2"], NO_INFORMATION)
        o_t = k * p["ref"] - u_t
        loglik = []
        for f, d in zip(filters, (np.zeros(n, dtype=np.int64), path[rows, np.minimum(since, horizon - 1)]),
                        strict=True):
            m, P = f
            ph1 = c[:, None] * P[rows, :, d]
            ph2 = k[:, None] * (c[:, None] * P[rows, :, p["lag"]] + P[:, :, bias])
            s11 = c * ph1[rows, d] + p["r"]
            s12 = k * (c * ph1[rows, p["lag"]] + ph1[:, bias])
            s22 = k * (c * ph2[rows, p["lag"]] + ph2[:, bias]) + r_u
            e1 = y_t - c * m[rows, d]
            e2 = o_t - k * (c * m[rows, p["lag"]] + m[:, bias])
            det = s11 * s22 - s12**2
            loglik.append(-0.5 * ((s22 * e1**2 - 2 * s12 * e1 * e2 + s11 * e2**2) / det
                                  + np.log((2 * np.pi) ** 2 * det)))
            k1 = (ph1 * s22[:, None] - ph2 * s12[:, None]) / det[:, None]
            k2 = (ph2 * s11[:, None] - ph1 * s12[:, None]) / det[:, None]
            m = m + k1 * e1[:, None] + k2 * e2[:, None]
            P = P - k1[:, :, None] * ph1[:, None, :] - k2[:, :, None] * ph2[:, None, :]
            f[0], f[1] = _predict(m, P, u_t, a, b, p["q"], rho, q_bias, depth)
        total = np.maximum(0.0, total + loglik[1] - loglik[0])
        statistic[:, t] = total
        since += 1
        restart = total == 0.0  # the alternative starts again from the nominal posterior, onset t + 1
        if restart.any():
            filters[1][0] = np.where(restart[:, None], filters[0][0], filters[1][0])
            filters[1][1] = np.where(restart[:, None, None], filters[0][1], filters[1][1])
            since[restart] = 0
    return statistic


def _predict(mean, cov, u, a, b, q, rho, q_bias, depth):
    """``s_{t+1}``'s mean and covariance: ``x_{t+1} = a x_t + b u_t + w``, the lags shift, ``b`` decays."""
    bias = depth
    new_mean = np.empty_like(mean)
    new_mean[:, 0] = a * mean[:, 0] + b * u
    new_mean[:, 1:depth] = mean[:, : depth - 1]
    new_mean[:, bias] = rho * mean[:, bias]
    new = np.zeros_like(cov)
    new[:, 1:depth, 1:depth] = cov[:, : depth - 1, : depth - 1]
    top = a[:, None] * cov[:, 0, : depth - 1]
    new[:, 0, 1:depth], new[:, 1:depth, 0] = top, top
    new[:, 0, 0] = a**2 * cov[:, 0, 0] + q
    side = rho[:, None] * cov[:, bias, : depth - 1]
    new[:, bias, 1:depth], new[:, 1:depth, bias] = side, side
    corner = rho * a * cov[:, bias, 0]
    new[:, bias, 0], new[:, 0, bias] = corner, corner
    new[:, bias, bias] = rho**2 * cov[:, bias, bias] + q_bias
    return new_mean, new


@numba.njit(cache=True)
def _oracle_kernel(u, y, x0, path, a, b, c, q, r, k, lag, se2, sb2, rho, ref, u_max, closed, depth, statistic):
    """:func:`oracle_statistic` one run after the other (the same formulas, in plain loops)."""
    n, horizon = y.shape
    size, bias = depth + 1, depth
    means = np.empty((2, size))
    covs = np.empty((2, size, size))
    ph1 = np.empty(size)
    ph2 = np.empty(size)
    fresh = np.empty(size)
    for i in range(n):
        q_bias = sb2[i] * (1.0 - rho[i] ** 2)
        for f in range(2):
            means[f, :depth] = x0[i]
            means[f, bias] = 0.0
            covs[f] = 0.0
            covs[f, bias, bias] = sb2[i]
        since, total, L = 0, 0.0, lag[i]
        for t in range(horizon):
            u_t = u[i, t]
            informative = abs(u_t) < u_max[i] and (closed[i] < 0 or t < closed[i])
            r_u = k[i] ** 2 * se2[i] if informative else NO_INFORMATION
            o_t = k[i] * ref[i] - u_t
            step = 0.0
            for f in range(2):
                d = 0 if f == 0 else path[i, min(since, horizon - 1)]
                m, P = means[f], covs[f]
                for j in range(size):
                    ph1[j] = c[i] * P[j, d]
                    ph2[j] = k[i] * (c[i] * P[j, L] + P[j, bias])
                s11 = c[i] * ph1[d] + r[i]
                s12 = k[i] * (c[i] * ph1[L] + ph1[bias])
                s22 = k[i] * (c[i] * ph2[L] + ph2[bias]) + r_u
                e1 = y[i, t] - c[i] * m[d]
                e2 = o_t - k[i] * (c[i] * m[L] + m[bias])
                det = s11 * s22 - s12**2
                loglik = -0.5 * ((s22 * e1**2 - 2 * s12 * e1 * e2 + s11 * e2**2) / det
                                 + np.log((2 * np.pi) ** 2 * det))
                step += loglik if f == 1 else -loglik
                for j in range(size):
                    k1 = (ph1[j] * s22 - ph2[j] * s12) / det
                    k2 = (ph2[j] * s11 - ph1[j] * s12) / det
                    m[j] += k1 * e1 + k2 * e2
                    for col in range(size):
                        P[j, col] -= k1 * ph1[col] + k2 * ph2[col]
                # predict: x_{t+1} = a x_t + b u_t + w, the lags shift, b decays
                x_next = a[i] * m[0] + b[i] * u_t
                for j in range(depth - 1, 0, -1):
                    m[j] = m[j - 1]
                m[0] = x_next
                m[bias] = rho[i] * m[bias]
                for j in range(depth - 1, 0, -1):  # the lagged block shifts down and right
                    for col in range(depth - 1, 0, -1):
                        P[j, col] = P[j - 1, col - 1]
                for col in range(depth - 1, 0, -1):
                    fresh[col] = a[i] * P[0, col - 1]
                corner = rho[i] * a[i] * P[bias, 0]
                for col in range(depth - 1, 0, -1):
                    P[bias, col] = rho[i] * P[bias, col - 1]
                    P[col, bias] = P[bias, col]
                P[0, 0] = a[i] ** 2 * P[0, 0] + q[i]
                for col in range(1, depth):
                    P[0, col] = fresh[col]
                    P[col, 0] = fresh[col]
                P[bias, 0], P[0, bias] = corner, corner
                P[bias, bias] = rho[i] ** 2 * P[bias, bias] + q_bias
            total = max(0.0, total + step)
            statistic[i, t] = total
            since += 1
            if total == 0.0:
                means[1] = means[0]
                covs[1] = covs[0]
                since = 0


#: Version of the oracle's numbers (:func:`oracle_statistic`, :func:`run_oracle`); bump it when they change.
ORACLE_VERSION = 1
#: The families whose attacked scenarios get an oracle row: none yet. Measured on the default population board
#: (1000 runs): the recursion loses the true onset when ``S_t`` returns to 0 just after it (a later candidate
#: starts from the nominal posterior, whose lagged states are already wrong, and never recovers): on
#: population/closed-loop it is 3.6 s against 0.87 s for ``shiryaev``, on table1 its ADD interval is +-47 %.
#: It needs the window-limited GLR over candidate onsets (Lai 1998) before it is a reference.
ORACLE_FAMILIES: tuple[str, ...] = ()


def relative_paths(delay: np.ndarray, onset: np.ndarray, length: int) -> np.ndarray:
    """Each run's delay path from its onset on, ``path[r, k] = delay[r, onset_r + k]`` (n, length), the last
    delay repeated past the end of ``delay``."""
    n, horizon = delay.shape
    steps = np.minimum(np.minimum(onset, horizon - 1)[:, None] + np.arange(length)[None, :], horizon - 1)
    return np.take_along_axis(delay, steps, axis=1)


@dataclass(frozen=True)
class OracleTask:
    """The calibrated oracle of ``scenario`` (attacked, a schedule) on ``runs`` runs, calibrated on
    ``calibration_runs`` runs of ``calibration`` to ``budget`` (cached like the board's tasks)."""

    scenario: object
    calibration: object
    runs: int
    calibration_runs: int
    budget: float

    def key(self) -> dict:
        from experiments.board.work import numbers_identity

        return {**numbers_identity(), "kind": "oracle", "oracle": ORACLE_VERSION, "budget": self.budget,
                "runs": self.runs, "calibration_runs": self.calibration_runs,
                "scenario": self.scenario.definition(), "calibration": self.calibration.definition()}


def _models(scenario, first_run: int, n_runs: int) -> list[LoopModel]:
    """Each run's true loop as a :class:`LoopModel` (the population's draw, or the scenario's loop)."""
    from experiments.board.bound import loop_model_of

    drawn = scenario.drawn_loops(first_run, n_runs)
    if drawn is None:
        plant, controller, _ = scenario.loop()
        return [loop_model_of(plant, controller)] * n_runs
    return [loop_model_of(*pair) for pair in drawn[0]]


def run_oracle(task: OracleTask) -> dict:
    """Calibrate the oracle on the clean runs, then run it on the scenario's runs: the first alarms and
    onsets (JSON-able, never raises)."""
    from delay_env import run_generators
    from experiments.board import calibration as cal
    from experiments.board.work import reduce

    s, c = task.scenario, task.calibration
    try:
        # calibration: clean runs, each with the path the scenario's schedule draws for it
        u, y, _, x0 = c.simulate(0, task.calibration_runs)
        process = s.schedule.process(run_generators(c.seed, task.calibration_runs, stream="attack"), s.n_steps)
        path = relative_paths(process.take(s.n_steps), np.asarray(process.onset), y.shape[1])
        clean = oracle_statistic(_models(c, 0, task.calibration_runs), u, y, x0, path)
        horizon = clean.shape[1]
        records = reduce(clean, np.full(task.calibration_runs, horizon), (), False)["pre_records"]
        ends = np.minimum(s.onsets(0, task.calibration_runs, seed=c.seed), min(horizon, s.n_steps))
        level = cal.calibrate(cal.window_maxima(records, ends), task.budget)
        # the scenario's own runs, each with its own attack path
        u, y, onset, x0 = s.simulate(0, task.runs)
        process = s.schedule.process(run_generators(s.seed, task.runs, stream="attack"), s.n_steps)
        path = relative_paths(process.take(s.n_steps), np.asarray(onset), s.n_steps)
        statistic = oracle_statistic(_models(s, 0, task.runs), u, y, x0, path)
    except Exception as err:  # noqa: BLE001 - a failed oracle is reported as a failed row
        return {"status": "failed", "error": f"{type(err).__name__}: {err}"}
    tau = (np.maximum.accumulate(statistic, axis=1) < level.level).sum(axis=1)
    return {"status": "ok", "error": None, "onset": np.asarray(onset).tolist(), "n_steps": int(s.n_steps),
            "tau": tau.tolist(), "threshold": float(level.level), "calibration_runs": level.runs,
            "feasible": bool(level.feasible), "upper": float(level.upper)}
