"""The calibrated oracle: a GLR of the exact log-likelihood ratio that knows each run's true loop and the
attack's delay path relative to its onset, but not the onset (the board's ``oracle`` reference row).

Per run Kalman filters of the loop as a linear-Gaussian model (:class:`experiments.board.bound.LoopModel`,
scalar plants): the state ``s_t = [x_t, x_{t-1}, ..., x_{t-D+1}, b_t]`` holds the lagged speeds and the
driver's slow estimation error; the measurements are ``y_t = c x_{t-d} + v_t`` and, while the operator drives
and ``|u_t| < u_max``, ``k ref - u_t = k (c x_{t-L} + b_t + e_t)``. The nominal filter has ``d = 0``; the
filter of a candidate onset ``nu`` reads ``y_t`` with ``d = path[t - nu]``, the attack's delay ``t - nu`` steps
after ``nu``, and starts from the nominal filter's prediction at ``nu``. With ``l_t(nu)`` the log-likelihood
ratio of the two one-step predictive densities of step t, the candidate's exact log-likelihood ratio of
"onset nu" against "no attack" is ``L_t(nu) = sum_{s = nu}^{t} l_s(nu)``, and the statistic is the GLR over
the candidates kept,

    S_t = max(0, max_nu L_t(nu)).

A candidate onset starts every :data:`CANDIDATE_EVERY` steps; at most :data:`CANDIDATES` are kept, a new one
replacing the candidate of lowest ``L_t`` if that is negative (a pruned, window-free variant of Lai's (1998)
window-limited GLR: the candidates with the most evidence survive, so the true onset, once its evidence grows,
is not dropped; the CUSUM recursion with restarts, one candidate, lost it: 1.6-3.1 s where this takes
0.9 s). Like every detector it is calibrated
on the scenario's clean calibration runs to the board's budget (each calibration run gets the path the
scenario's schedule draws for it), so its ADD is attainable by a detector that knows the loop and the attack
law: a reference, not a bound.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments.board import oracle_numba
from experiments.board.bound import DEPTH_CAP, NO_INFORMATION, LoopModel, StackedLoops

#: Candidate onsets kept at most per run, and the steps between two candidate onsets. Measured on population
#: table1 / closed-loop (300 runs, 600 calibration runs): ADD 0.90 / 0.85 s with 4, 8, 16 or 32 candidates
#: started every step, 1.6 / 0.85 s with 2, 1.6 / 3.1 s with 1 (the CUSUM restart), 2.1 / 1.05 s with 16
#: started every 5 steps (a delay's evidence comes at its onset, which a grid misses).
CANDIDATES = 8
CANDIDATE_EVERY = 1


def _stack(models: list[LoopModel]) -> dict[str, np.ndarray]:
    """Per-run parameters (n,) of scalar loop models."""
    for m in models:
        if m.A.shape != (1, 1) or m.C.shape != (1, 1) or m.B.shape != (1, 1):
            raise ValueError(f"the oracle takes scalar plants (n_x = n_y = n_u = 1), got A {m.A.shape}, "
                             f"B {m.B.shape}, C {m.C.shape}")
        if m.driver_gain is None:
            raise ValueError("the oracle needs the operator's gain (a loop whose input carries information)")

    loops = StackedLoops.stack(models)  # the asymptotic reference's stacking: (n, ...) arrays, here 1 x 1 per run
    return {"a": loops.A[:, 0, 0], "b": loops.B[:, 0, 0], "c": loops.C[:, 0, 0], "q": loops.Q[:, 0, 0],
            "r": loops.R[:, 0, 0], "k": loops.gain[:, 0, 0], "lag": loops.lag, "se2": loops.perception_std[:, 0] ** 2,
            "sb2": loops.bias_std[:, 0] ** 2, "rho": loops.bias_corr, "ref": loops.ref[:, 0], "u_max": loops.u_max,
            "closed": loops.closed_from}  # never closing: a step past every horizon


def oracle_statistic(models: list[LoopModel], u: np.ndarray, y: np.ndarray, x0: np.ndarray,
                     path: np.ndarray, backend: str = "auto", candidates: int = CANDIDATES,
                     every: int = CANDIDATE_EVERY, operator_channel: bool = True, stop=None,
                     level: float = np.inf, freeze_tolerance: float | None = None) -> np.ndarray:
    """``S_t`` (n, T) of every run: ``models`` one per run, ``u``, ``y`` (n, T), ``x0`` (n,) the known start,
    ``path`` (n, T) integers: the delay of the attack ``k`` steps after its onset (capped at
    :data:`~experiments.board.bound.DEPTH_CAP`); ``candidates`` onsets kept at most, one started every ``every``
    steps. ``operator_channel=False`` never reads ``k ref - u_t`` (an oracle of the sensor path alone, ``u``
    an exogenous input). ``backend``: "auto" (the compiled kernel, :mod:`experiments.board.oracle_numba`) or
    "numpy" (the readable reference, batched over runs and candidates, every covariance its own). The kernel
    freezes a covariance that has converged to ``freeze_tolerance`` (relative; negative: never; None:
    :data:`experiments.board.oracle_numba.FREEZE_TOLERANCE`), which moves the statistic by about 1e-13
    relative; with ``freeze_tolerance=-1`` it equals the reference to rounding.

    Only what a caller reads need be computed (:func:`truncated`): ``stop`` (n,) steps per run (a
    calibration run's window ends at its onset), after which ``S_t`` reads 0, and ``level``: from a run's
    first ``S_t >= level`` on (its first alarm), ``S_t`` keeps that value. The steps before are the same
    numbers."""
    if backend not in ("auto", "numpy"):
        raise ValueError(f"backend must be 'auto' or 'numpy', got {backend!r}")
    if int(candidates) < 1 or int(every) < 1:
        raise ValueError(f"candidates and every must be >= 1, got candidates={candidates}, every={every}")
    p = _stack(models)
    if not operator_channel:
        p["closed"] = np.zeros_like(p["closed"])  # "closed from step 0": the input never informs
    n, horizon = y.shape
    u, y = np.ascontiguousarray(u, dtype=float), np.ascontiguousarray(y, dtype=float)
    if u.shape != y.shape or np.shape(x0) != (n,) or np.shape(path) != (n, horizon) or len(models) != n:
        raise ValueError(f"u, y, path must be (n, T), x0 (n,) and one model per run, got u {u.shape}, y {y.shape}, "
                         f"x0 {np.shape(x0)}, path {np.shape(path)}, {len(models)} models")
    for name, values in (("u", u), ("y", y), ("x0", np.asarray(x0, dtype=float))):
        if not np.isfinite(values).all():  # a NaN would vanish in the maximum over the candidates
            run, *step = np.argwhere(~np.isfinite(values))[0]
            where = f"run {run}" + (f", step {step[0]}" if step else "")
            raise ValueError(f"{name} must be finite, got {values[tuple([run, *step])]} at {where}")
    path = np.ascontiguousarray(np.minimum(np.asarray(path, dtype=np.int64), DEPTH_CAP))
    depth = int(max(path.max(initial=0), p["lag"].max(initial=0))) + 1
    x0 = np.ascontiguousarray(x0, dtype=float)  # one layout: one compiled kernel
    stop = np.full(n, horizon, dtype=np.int64) if stop is None else np.asarray(stop, dtype=np.int64)
    if stop.shape != (n,) or ((stop < 0) | (stop > horizon)).any():
        raise ValueError(f"stop must be (n,) = ({n},) steps in [0, {horizon}], got {stop.tolist()}")
    level = float(level)
    if np.isnan(level):
        raise ValueError("level must not be NaN")
    freeze_tolerance = oracle_numba.FREEZE_TOLERANCE if freeze_tolerance is None else float(freeze_tolerance)
    if not np.isfinite(freeze_tolerance) or freeze_tolerance >= 1e-6:
        raise ValueError(f"freeze_tolerance must be finite and below 1e-6 (negative: never freeze), got "
                         f"{freeze_tolerance!r}")
    statistic = np.empty((n, horizon))
    if backend == "auto":
        oracle_numba.oracle_kernel(u, y, x0, path, p["a"], p["b"], p["c"], p["q"], p["r"], p["k"], p["lag"],
                                   p["se2"], p["sb2"], p["rho"], p["ref"], p["u_max"], p["closed"], depth,
                                   int(candidates), int(every), stop, level, freeze_tolerance,
                                   oracle_numba.table_rows(depth, horizon), statistic)
        return statistic
    # the reference: filter rows (run, slot), slot 0 the nominal filter, slots 1 ... K the candidates
    n_f = 1 + int(candidates)
    q = {name: np.repeat(value, n_f) for name, value in p.items()}
    size, bias, rows = depth + 1, depth, np.arange(n * n_f)
    a, b, c, k, rho, lag = q["a"], q["b"], q["c"], q["k"], q["rho"], q["lag"]
    q_bias = q["sb2"] * (1.0 - rho**2)
    mean = np.zeros((n * n_f, size))
    mean[:, :depth] = np.repeat(x0, n_f)[:, None]
    cov = np.zeros((n * n_f, size, size))
    cov[:, bias, bias] = q["sb2"]
    llr = np.full((n, n_f - 1), -np.inf)  # L_t(nu) of each slot, -inf while empty
    since = np.zeros((n, n_f - 1), dtype=np.int64)
    for t in range(horizon):
        if t % every == 0:  # a candidate onset nu = t from the nominal prediction
            slot = np.argmin(llr, axis=1)
            take = np.flatnonzero(llr[np.arange(n), slot] < 0.0)
            into = take * n_f + 1 + slot[take]
            mean[into], cov[into] = mean[take * n_f], cov[take * n_f]
            llr[take, slot[take]], since[take, slot[take]] = 0.0, 0
        u_t, y_t = np.repeat(u[:, t], n_f), np.repeat(y[:, t], n_f)
        d = np.concatenate([np.zeros((n, 1), dtype=np.int64), path[np.arange(n)[:, None],
                                                                   np.minimum(since, horizon - 1)]], axis=1).ravel()
        informative = (np.abs(u_t) < q["u_max"]) & (t < q["closed"])
        r_u = np.where(informative, k**2 * q["se2"], NO_INFORMATION)
        o_t = k * q["ref"] - u_t
        ph1 = c[:, None] * cov[rows, :, d]
        ph2 = k[:, None] * (c[:, None] * cov[rows, :, lag] + cov[:, :, bias])
        s11 = c * ph1[rows, d] + q["r"]
        s12 = k * (c * ph1[rows, lag] + ph1[:, bias])
        s22 = k * (c * ph2[rows, lag] + ph2[:, bias]) + r_u
        e1 = y_t - c * mean[rows, d]
        e2 = o_t - k * (c * mean[rows, lag] + mean[:, bias])
        det = s11 * s22 - s12**2
        loglik = (-0.5 * ((s22 * e1**2 - 2 * s12 * e1 * e2 + s11 * e2**2) / det
                          + np.log((2 * np.pi) ** 2 * det))).reshape(n, n_f)
        k1 = (ph1 * s22[:, None] - ph2 * s12[:, None]) / det[:, None]
        k2 = (ph2 * s11[:, None] - ph1 * s12[:, None]) / det[:, None]
        mean = mean + k1 * e1[:, None] + k2 * e2[:, None]
        cov = cov - k1[:, :, None] * ph1[:, None, :] - k2[:, :, None] * ph2[:, None, :]
        mean, cov = _predict(mean, cov, u_t, a, b, q["q"], rho, q_bias, depth)
        llr = llr + (loglik[:, 1:] - loglik[:, :1])
        statistic[:, t] = np.maximum(0.0, llr.max(axis=1))
        since += 1
    return truncated(statistic, stop, level)


def truncated(statistic: np.ndarray, stop: np.ndarray, level: float) -> np.ndarray:
    """``statistic`` (n, T) as :func:`oracle_statistic` gives it with ``stop`` and ``level``: 0 from each
    run's ``stop`` on, and from its first value ``>= level`` on that value (in place)."""
    for i, end in enumerate(stop):
        statistic[i, end:] = 0.0
        passed = np.flatnonzero(statistic[i, :end] >= level)
        if passed.size:
            statistic[i, passed[0]:] = statistic[i, passed[0]]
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


#: Version of the oracle's numbers (:func:`oracle_statistic`, :func:`calibrated_oracles`); bump it when they change.
ORACLE_VERSION = 4
#: The oracle's ADD interval the board aims at (95 %, relative to its ADD): its runs double, from the board's
#: runs per scenario on, until the interval is this narrow or :data:`MAX_RUNS_FACTOR` times the board's runs
#: are spent (``population/table1``: 9.2 % at 1000 runs, 4.6 % at 4000; ``shifted/random``: 5.3 % at 8000).
HALF_WIDTH = 0.05
MAX_RUNS_FACTOR = 16
#: The families whose attacked scenarios get an oracle row (scalar plants whose runs each know their loop).
ORACLE_FAMILIES: tuple[str, ...] = ("population", "shifted")


def relative_paths(delay: np.ndarray, onset: np.ndarray, length: int) -> np.ndarray:
    """Each run's delay path from its onset on, ``path[r, k] = delay[r, onset_r + k]`` (n, length), the last
    delay repeated past the end of ``delay``."""
    n, horizon = delay.shape
    steps = np.minimum(np.minimum(onset, horizon - 1)[:, None] + np.arange(length)[None, :], horizon - 1)
    return np.take_along_axis(delay, steps, axis=1)


@dataclass(frozen=True)
class OracleCalibration:
    """The oracle's thresholds for the attacked ``scenarios``: each calibrated on the same ``calibration_runs``
    runs of ``calibration`` to ``budget``, each run with the path that scenario's schedule draws for it (one
    simulation for all of them; cached like the board's tasks). ``operator_channel=False``: the oracle of the
    sensor path alone (:func:`oracle_statistic`)."""

    scenarios: tuple
    calibration: object
    calibration_runs: int
    budget: float
    operator_channel: bool = True

    @property
    def cache_name(self) -> str:
        """The cache file's prefix (:class:`~experiments.board.cache.ResultCache`): the calibration's name."""
        return f"oracle-{self.calibration.name}"

    def key(self) -> dict:
        return _key("oracle-calibration", *self.scenarios, budget=self.budget,
                    calibration_runs=self.calibration_runs, operator_channel=self.operator_channel,
                    calibration=self.calibration.definition())


@dataclass(frozen=True)
class OracleRuns:
    """The oracle at threshold ``level`` on runs ``first_run ... first_run + n_runs - 1`` of ``scenario``, each
    with its own loop and attack path (one chunk of the oracle's runs; cached)."""

    scenario: object
    level: float
    first_run: int
    n_runs: int
    operator_channel: bool = True

    def key(self) -> dict:
        return _key("oracle-runs", self.scenario, level=self.level, first_run=self.first_run, n_runs=self.n_runs,
                    operator_channel=self.operator_channel)


def _key(kind: str, *scenarios, **fields) -> dict:
    """A cache key of the oracle's tasks: what its numbers depend on, declared."""
    from experiments.board.work import numbers_identity

    return {**numbers_identity(), "kind": kind, "oracle": ORACLE_VERSION, **fields,
            "scenarios": [s.definition() for s in scenarios]}


def _models(scenario, first_run: int, n_runs: int) -> list[LoopModel]:
    """Each run's true loop as a :class:`LoopModel` (the population's draw, or the scenario's loop)."""
    from experiments.board.bound import loop_model_of

    drawn = scenario.drawn_loops(first_run, n_runs)
    if drawn is None:
        plant, controller, _ = scenario.loop()
        return [loop_model_of(plant, controller)] * n_runs
    return [loop_model_of(*pair) for pair in drawn[0]]


def run_calibration(task: OracleCalibration) -> dict:
    """The oracle's calibrated level on the clean runs for each of the task's scenarios, ``levels`` in their
    order (JSON-able, never raises: a failure is that scenario's, or every one's; the task's status is
    "failed", so not cached, if any one failed)."""
    from delay_env import run_generators
    from experiments.board import calibration as cal
    from experiments.board.work import reduce

    def failed(err: Exception) -> dict:
        return {"status": "failed", "error": f"{type(err).__name__}: {err}"}

    c, n = task.calibration, task.calibration_runs
    try:
        u, y, _, x0 = c.simulate(0, n)
        models = _models(c, 0, n)
    except Exception as err:  # noqa: BLE001 - a failed oracle is reported as a failed row
        return {**failed(err), "levels": [failed(err)] * len(task.scenarios)}
    levels = []
    horizon = y.shape[1]
    for s in task.scenarios:
        try:
            process = s.schedule.process(run_generators(c.seed, n, stream="attack"), s.n_steps)
            path = relative_paths(process.take(s.n_steps), np.asarray(process.onset), horizon)
            ends = np.minimum(s.onsets(0, n, seed=c.seed), min(horizon, s.n_steps))
            clean = oracle_statistic(models, u, y, x0, path, operator_channel=task.operator_channel,
                                     stop=ends)  # a run's window: [0, end)
            records = reduce(clean, np.full(n, horizon), (), False)["pre_records"]
            level = cal.calibrate(cal.window_maxima(records, ends), task.budget)
        except Exception as err:  # noqa: BLE001
            levels.append(failed(err))
            continue
        levels.append({"status": "ok", "error": None, "threshold": float(level.level),
                       "calibration_runs": level.runs, "feasible": bool(level.feasible),
                       "upper": float(level.upper)})
    bad = next((level for level in levels if level["status"] != "ok"), None)
    return {"status": "ok", "error": None, "levels": levels} if bad is None else {**bad, "levels": levels}


def oracle_inputs(scenario, first_run: int, n_runs: int) -> tuple:
    """``(models, u, y, x0, path, onset)`` of runs ``first_run ... first_run + n_runs - 1`` of an attacked
    scenario: what :func:`oracle_statistic` reads, each run with its loop and its attack's delay path."""
    from delay_env import run_generators

    u, y, onset, x0 = scenario.simulate(first_run, n_runs)
    process = scenario.schedule.process(run_generators(scenario.seed, n_runs, first_run=first_run, stream="attack"),
                                        scenario.n_steps)
    path = relative_paths(process.take(scenario.n_steps), np.asarray(onset), scenario.n_steps)
    return _models(scenario, first_run, n_runs), u, y, x0, path, onset


def run_runs(task: OracleRuns) -> dict:
    """First alarms and onsets of one chunk of the oracle's runs (JSON-able, never raises)."""
    try:
        models, u, y, x0, path, onset = oracle_inputs(task.scenario, task.first_run, task.n_runs)
        statistic = oracle_statistic(models, u, y, x0, path, operator_channel=task.operator_channel,
                                     level=task.level)  # a run ends at its first alarm
    except Exception as err:  # noqa: BLE001
        return {"status": "failed", "error": f"{type(err).__name__}: {err}"}
    tau = (np.maximum.accumulate(statistic, axis=1) < task.level).sum(axis=1)
    return {"status": "ok", "error": None, "tau": tau.tolist(), "onset": np.asarray(onset).tolist()}


def _relative_half_width(tau: list, onset: list, horizon: int) -> float:
    """The ADD's 95 % interval half-width over the ADD (inf when undefined)."""
    from detectors import metrics

    add, se = metrics.restricted_add(np.asarray(tau), np.asarray(onset), horizon, 1.0)
    return 1.96 * se / add if np.isfinite(add) and add > 0 and np.isfinite(se) else np.inf


def calibrated_oracles(pairs: list[tuple], runs: int, calibration_runs: int, budget: float, run_tasks, *,
                       operator_channel: bool = True, half_width: float = HALF_WIDTH,
                       max_runs_factor: int = MAX_RUNS_FACTOR) -> dict:
    """The calibrated oracle of every ``(scenario, calibration)`` pair: calibrated, then run on chunks of
    ``runs`` runs, doubling its runs until its ADD's 95 % interval is within ``half_width`` or
    ``max_runs_factor`` times ``runs`` are spent. ``run_tasks(fn, tasks) -> {task: result}`` runs a batch
    (the board's cached, isolated :func:`~experiments.board.scheduling.execute`, or in process). Returns per
    scenario the first alarms and onsets with the calibration (JSON-able; failed with the cause)."""
    sharing: dict = {}  # the scenarios calibrated on each calibration scenario's runs: one simulation
    for s, c in pairs:
        sharing.setdefault(c, []).append(s)
    calibrations = [OracleCalibration(tuple(scenarios), c, calibration_runs, budget, operator_channel)
                    for c, scenarios in sharing.items()]
    levels = run_tasks(run_calibration, calibrations)
    out = {}
    for task in calibrations:  # a task that timed out or lost its worker has no levels: its error is each one's
        result = levels[task]
        found = result.get("levels") or [{"status": "failed", "error": result["error"]}] * len(task.scenarios)
        out.update({s: dict(level) for s, level in zip(task.scenarios, found, strict=True)})
    for result in out.values():
        if result["status"] == "ok":
            result.update(tau=[], onset=[])
    wanted = {s: runs for s, result in out.items() if result["status"] == "ok"}
    while wanted:
        chunks = {s: [OracleRuns(s, out[s]["threshold"], first, runs, operator_channel)
                      for first in range(len(out[s]["tau"]), len(out[s]["tau"]) + n, runs)]
                  for s, n in wanted.items()}
        done = run_tasks(run_runs, [task for tasks in chunks.values() for task in tasks])
        for s, tasks in chunks.items():
            failed = next((done[t] for t in tasks if done[t]["status"] != "ok"), None)
            if failed is not None:
                out[s] = {"status": "failed", "error": failed["error"]}
                continue
            for t in tasks:
                out[s]["tau"] += done[t]["tau"]
                out[s]["onset"] += done[t]["onset"]
        wanted = {}
        for s, result in out.items():
            have = len(result.get("tau", []))
            if (result["status"] == "ok" and have < runs * max_runs_factor
                    and _relative_half_width(result["tau"], result["onset"], s.n_steps) > half_width):
                wanted[s] = min(have, runs * max_runs_factor - have)
    for s, result in out.items():
        if result["status"] == "ok":
            result["n_steps"] = int(s.n_steps)
    return out


def main(argv: list[str] | None = None, *, prog: str | None = None) -> int:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    import sys
    import time

    from delay_env.arguments import command_parser, open_unit_float, positive_int
    from experiments.board.report import oracle_row
    from experiments.board.scheduling import execute, process_pool
    from experiments.board.suite import POPULATIONS, calibration_scenario, default_suite

    parser = command_parser("The calibrated oracle's ADD on attacked scenarios of a population, with and without "
                            "the operator channel: how much of its lead the operator's input carries.",
                            prog=prog or "python -m experiments.board.oracle")
    parser.add_argument("--family", choices=sorted(POPULATIONS), default="population", help="population family")
    parser.add_argument("--scenario", action="append", help="attacked scenario, repeatable (default: table1)")
    parser.add_argument("--runs", type=positive_int, default=1000, help="runs per scenario")
    parser.add_argument("--calibration-runs", type=positive_int, default=2000, help="no-attack calibration runs")
    parser.add_argument("--fa-budget", type=open_unit_float, default=0.01, help="false-alarm budget")
    parser.add_argument("--plot", type=Path, default=None, help="also draw the ADDs as bars into this PNG")
    parser.add_argument("--workers", type=positive_int, default=2, help="local worker processes")
    args = parser.parse_args(argv)
    suite = default_suite(families=(args.family,))
    names = args.scenario or ["table1"]
    unknown = sorted(set(names) - {s.name for s in suite if s.attacked})
    if unknown:
        parser.error(f"unknown attacked scenario(s) {unknown}; one of {[s.name for s in suite if s.attacked]}")
    start = time.perf_counter()
    submit = process_pool(args.workers, timeout=None)

    def run_tasks(fn, tasks: list) -> dict:
        return execute(fn, tasks, None, submit, False, "oracle")

    found: dict[tuple[str, bool], dict] = {}
    scenarios = [s for s in suite if s.name in names]
    print(f"{'scenario':<20} {'channel':<12} ADD [s] +- 95%   runs   detected   PFA")
    for channel in (True, False):
        results = calibrated_oracles([(s, calibration_scenario(suite, s)) for s in scenarios], args.runs,
                                     args.calibration_runs, args.fa_budget, run_tasks, operator_channel=channel)
        for s in scenarios:
            r = found[s.name, channel] = oracle_row(s, results[s], s.plant().dt)
            if r["status"] != "ok":
                print(f"{s.name:<20} FAILED: {r['error']}")
                continue
            print(f"{s.name:<20} {'input+sensor' if channel else 'sensor only':<12} "
                  f"{'>=' if r['add_is_lower_bound'] else ''}{r['add_s']:.3f} +- {1.96 * r['add_se_s']:.3f}"
                  f"   {r['runs']:>5}   {r['detection_rate']:.3f}   {r['pfa']:.3f}", flush=True)
    argv_text = " ".join(sys.argv[1:] if argv is None else argv)
    if args.plot is not None:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        plot_channels(found, names, f"{args.family}, {args.runs}+ runs, budget {args.fa_budget:g}").savefig(
            args.plot, dpi=110)
        print(f"wrote {args.plot}")
    print(f"{time.perf_counter() - start:.0f} s; command: {parser.prog} {argv_text}".rstrip())
    return 0


def plot_channels(found: dict[tuple[str, bool], dict], names: list[str], title: str):
    """Bars of the oracle's ADD (95 % interval) per scenario, with the operator's input and without it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6), layout="constrained")
    width = 0.38
    for offset, channel, label in ((-width / 2, True, "input + sensor"), (width / 2, False, "sensor only")):
        rows = [found.get((name, channel), {}) for name in names]
        add = [r.get("add_s") or np.nan for r in rows]
        err = [1.96 * (r.get("add_se_s") or 0.0) for r in rows]
        ax.bar(np.arange(len(names)) + offset, add, width, yerr=err, capsize=3, label=label)
    ax.set_xticks(np.arange(len(names)), names)
    ax.set_ylabel("oracle ADD [s]")
    ax.set_title(f"What the operator's input tells the calibrated oracle ({title})", fontsize=9)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    return fig


if __name__ == "__main__":
    raise SystemExit(main())
