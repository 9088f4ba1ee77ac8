"""The calibrated oracle (experiments/board/oracle.py) against an independent full-matrix implementation."""

from __future__ import annotations

import numpy as np
import pytest

from delay_env import StepDelay, cruise_control
from delay_env.plant import HumanDriver
from delay_env.population import POPULATIONS
from delay_env.random import run_generators
from delay_env.simulate import simulate
from experiments.board.bound import NO_INFORMATION, loop_model_of
from experiments.board.oracle import oracle_statistic, relative_paths, truncated


def full_matrix_glr(model, u, y, x0, path, candidates, every) -> np.ndarray:
    """One run, written out with explicit matrices: state [x_t .. x_{t-D+1}, b_t], F, Q, H, R; a nominal Kalman
    filter and one per candidate onset nu (started every ``every`` steps from the nominal prediction, at most
    ``candidates``, the lowest negative L(nu) replaced), S_t = max(0, max_nu L_t(nu))."""
    a, b, c, k = model.A[0, 0], model.B[0, 0], model.C[0, 0], model.driver_gain[0, 0]
    lag, rho = model.driver_lag, model.perception_bias_corr
    depth = max(int(path.max()), lag) + 1
    size = depth + 1
    F = np.zeros((size, size))
    F[0, 0] = a
    F[1:depth, : depth - 1] = np.eye(depth - 1)
    F[depth, depth] = rho
    Q = np.zeros((size, size))
    Q[0, 0] = model.Q[0, 0]
    Q[depth, depth] = model.perception_bias_std[0] ** 2 * (1 - rho**2)
    G = np.zeros(size)
    G[0] = b
    nominal = {"m": np.r_[np.full(depth, x0), 0.0], "P": np.zeros((size, size))}
    nominal["P"][depth, depth] = model.perception_bias_std[0] ** 2
    kept: list[dict] = []  # candidates: onset nu, filter, L(nu)
    out = []
    for t in range(len(y)):
        if t % every == 0:
            fresh = {"nu": t, "m": nominal["m"].copy(), "P": nominal["P"].copy(), "L": 0.0}
            if len(kept) < candidates:
                kept.append(fresh)
            else:
                lowest = min(range(len(kept)), key=lambda j: kept[j]["L"])
                if kept[lowest]["L"] < 0:
                    kept[lowest] = fresh
        informative = abs(u[t]) < model.u_max and (model.closed_loop_from is None or t < model.closed_loop_from)
        R = np.diag([model.R[0, 0], k**2 * model.perception_std[0] ** 2 if informative else NO_INFORMATION])
        obs = np.array([y[t], k * model.ref[0] - u[t]])

        def step(f, d, R=R, obs=obs, u_t=u[t]):
            H = np.zeros((2, size))
            H[0, d] = c
            H[1, lag] += k * c
            H[1, depth] += k
            S = H @ f["P"] @ H.T + R
            e = obs - H @ f["m"]
            K = f["P"] @ H.T @ np.linalg.inv(S)
            m, P = f["m"] + K @ e, f["P"] - K @ H @ f["P"]
            f["m"], f["P"] = F @ m + G * u_t, F @ P @ F.T + Q
            return -0.5 * (e @ np.linalg.solve(S, e) + np.log(np.linalg.det(2 * np.pi * S)))

        nominal_loglik = step(nominal, 0)
        for f in kept:
            f["L"] += step(f, int(path[min(t - f["nu"], len(y) - 1)])) - nominal_loglik
        out.append(max(0.0, *(f["L"] for f in kept)))
    return np.array(out)


def population_runs(n_runs=3, n_steps=400, closed_loop_from=300):
    plant, operator = cruise_control(), HumanDriver(closed_loop_from=closed_loop_from)
    population = POPULATIONS["population"]
    traj = simulate(plant, operator, StepDelay(4, (150, 200)), n_runs, n_steps, seed=9, noise_after_channel=True,
                    population=population)
    loops, _ = population.draw_loops(plant, operator, run_generators(9, n_runs, stream="population"))
    models = [loop_model_of(*pair) for pair in loops]
    path = relative_paths(traj.delay, traj.onset, n_steps)
    return models, traj.u[..., 0], traj.y[..., 0], traj.x[:, 0, 0], path


@pytest.mark.parametrize(("candidates", "every"), [(8, 1), (3, 2)])  # the default, and one that prunes often
def test_oracle_equals_the_written_out_full_matrix_filters(candidates, every):
    models, u, y, x0, path = population_runs()
    compiled = oracle_statistic(models, u, y, x0, path, candidates=candidates, every=every)
    reference = oracle_statistic(models, u, y, x0, path, backend="numpy", candidates=candidates, every=every)
    for r, model in enumerate(models):
        written = full_matrix_glr(model, u[r], y[r], x0[r], path[r], candidates, every)
        np.testing.assert_allclose(compiled[r], written, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(reference[r], written, rtol=1e-8, atol=1e-8)
    assert (compiled[:, 150:300].max(axis=1) > 20).all()  # the 0.4 s delay from 15-20 s is seen at once


def test_a_run_that_ends_early_keeps_its_numbers_and_reads_as_the_truncated_full_run():
    models, u, y, x0, path = population_runs(n_runs=4)
    full = oracle_statistic(models, u, y, x0, path)
    stop = np.array([400, 170, 0, 260])
    level = float(np.median(full.max(axis=1)))  # half the runs pass it
    for kwargs in ({"stop": stop}, {"level": level}, {"stop": stop, "level": level}):
        early = oracle_statistic(models, u, y, x0, path, **kwargs)
        expected = truncated(full.copy(), kwargs.get("stop", np.full(4, 400)), kwargs.get("level", np.inf))
        np.testing.assert_array_equal(early, expected)  # bit for bit: the steps before the end are the same
        reference = oracle_statistic(models, u, y, x0, path, backend="numpy", **kwargs)
        np.testing.assert_allclose(reference, early, rtol=1e-8, atol=1e-8)
    passed = oracle_statistic(models, u, y, x0, path, level=level)
    first = (np.maximum.accumulate(full, axis=1) < level).sum(axis=1)
    assert 0 < (first < 400).sum() < 4  # the level splits the runs
    np.testing.assert_array_equal((np.maximum.accumulate(passed, axis=1) < level).sum(axis=1), first)
    stopped = oracle_statistic(models, u, y, x0, path, stop=stop)
    assert (stopped[1, 170:] == 0).all() and (stopped[2] == 0).all() and (full[1, 170:] > 0).any()
    with pytest.raises(ValueError, match="stop must be"):
        oracle_statistic(models, u, y, x0, path, stop=np.array([401, 0, 0, 0]))


def test_an_alternative_without_delay_is_the_nominal_law_and_never_moves():
    models, u, y, x0, path = population_runs()
    assert (oracle_statistic(models, u, y, x0, np.zeros_like(path), freeze_tolerance=-1) == 0.0).all()
    # frozen, the nominal prior is the converged one and the candidates' table steps on from it: rounding
    assert np.abs(oracle_statistic(models, u, y, x0, np.zeros_like(path))).max() < 1e-9


def test_frozen_covariances_change_the_statistic_by_rounding_only_through_thaws_and_a_short_table(monkeypatch):
    """The kernel freezes converged covariances (experiments/board/oracle_numba.py); never freezing is the
    explicit filters. The runs close their loop at step 300: the operator channel's variance changes there, the
    frozen filters thaw. A two-row table makes every tabled candidate take its own covariance at age 1: the
    same numbers bit for bit, as the table's rows are the explicit filter's arithmetic."""
    from experiments.board import oracle_numba

    models, u, y, x0, path = population_runs()
    exact = oracle_statistic(models, u, y, x0, path, freeze_tolerance=-1)
    frozen = oracle_statistic(models, u, y, x0, path)
    assert not np.array_equal(frozen[:, :300], exact[:, :300])  # frozen before the loop closes, so thawed at 300
    np.testing.assert_allclose(frozen, exact, rtol=1e-11, atol=1e-9)
    monkeypatch.setattr(oracle_numba, "TABLE_FLOATS", 1)
    np.testing.assert_array_equal(oracle_statistic(models, u, y, x0, path), frozen)


def test_frozen_covariances_follow_a_saturating_operator():
    """An operator whose input saturates now and then (its channel switching off and on before the loop
    closes): thaws and refreezes, the same statistic to rounding as never freezing and as the written-out
    filters."""
    models, u, y, x0, path = population_runs()
    u = u.copy()
    u[:, 230:300:7] = models[0].u_max  # every 7th step of 230-300 saturated: the channel's variance toggles
    exact = oracle_statistic(models, u, y, x0, path, freeze_tolerance=-1)
    frozen = oracle_statistic(models, u, y, x0, path)
    assert not np.array_equal(frozen[:, :230], exact[:, :230])  # frozen before the first saturation
    np.testing.assert_allclose(frozen, exact, rtol=1e-11, atol=1e-9)
    for r, model in enumerate(models):
        np.testing.assert_allclose(frozen[r], full_matrix_glr(model, u[r], y[r], x0[r], path[r], 8, 1),
                                   rtol=1e-8, atol=1e-8)


def test_a_loop_of_one_lag_has_the_reference_numbers():
    """A driver without reaction lag and an attack path of 0 and 1 step: filters of two lags and the bias, the
    smallest the kernel builds."""
    import dataclasses

    models, u, y, x0, path = population_runs()
    models = [dataclasses.replace(m, driver_lag=0) for m in models]
    path = np.minimum(path, 1)
    compiled = oracle_statistic(models, u, y, x0, path)
    np.testing.assert_allclose(compiled, oracle_statistic(models, u, y, x0, path, backend="numpy"), rtol=1e-9,
                               atol=1e-9)
    assert compiled.max() > 20


def test_relative_paths_start_at_each_onset_and_repeat_the_last_delay():
    delay = np.array([[0, 0, 3, 4, 5], [0, 1, 2, 2, 2]])
    np.testing.assert_array_equal(relative_paths(delay, np.array([2, 1]), 5), [[3, 4, 5, 5, 5], [1, 2, 2, 2, 2]])


def test_bad_inputs_are_refused():
    models, u, y, x0, path = population_runs(n_runs=2, n_steps=300)
    with pytest.raises(ValueError, match="one model per run"):
        oracle_statistic(models[:1], u, y, x0, path)
    with pytest.raises(ValueError, match="backend"):
        oracle_statistic(models, u, y, x0, path, backend="gpu")
    with pytest.raises(ValueError, match="freeze_tolerance must be finite"):
        oracle_statistic(models, u, y, x0, path, freeze_tolerance=float("nan"))
    broken = y.copy()
    broken[1, 50] = np.nan
    with pytest.raises(ValueError, match="y must be finite, got nan at run 1, step 50"):
        oracle_statistic(models, u, broken, x0, path)
    with pytest.raises(ValueError, match="x0 must be finite, got inf at run 0"):
        oracle_statistic(models, u, y, np.array([np.inf, 0.0]), path)
    from delay_env import PLANTS

    vehicle = PLANTS["longitudinal_vehicle"]()
    with pytest.raises(ValueError, match="scalar plants"):
        oracle_statistic([loop_model_of(vehicle.plant, vehicle.controller("realistic"))] * 2, u, y, x0, path)


def test_oracle_ratio_takes_the_fastest_ranked_detector_with_a_delta_method_interval():
    from experiments.board.report import oracle_lines, oracle_ratios, row

    where = {"family": "population", "plant": "car", "scenario": "table1", "status": "ok"}
    rows = [row(detector="oracle", variant="reference", add_s=1.0, add_se_s=0.02, **where),
            row(detector="glr", variant="calibrated", add_s=3.0, add_se_s=0.09, add_is_lower_bound=False, **where),
            row(detector="cusum", variant="calibrated", add_s=4.0, add_se_s=0.01, add_is_lower_bound=False, **where),
            row(detector="sentinel-repeat", variant="calibrated", add_s=0.1, add_se_s=0.0, **where),
            row(detector="cusum", variant="default", add_s=0.5, add_se_s=0.0, **where),
            row(detector="glr", variant="calibrated", add_s=0.2, add_se_s=0.0, add_is_lower_bound=False,
                **{**where, "scenario": "ramp"})]  # another scenario, no oracle row there
    (ratio,) = oracle_ratios(rows)
    spread = 1.96 * np.hypot(0.09 / 3.0, 0.02 / 1.0)
    assert ratio["detector"] == "glr" and ratio["ratio"] == pytest.approx(3.0)
    assert ratio["ratio_low"] == pytest.approx(3.0 * np.exp(-spread))
    assert ratio["ratio_high"] == pytest.approx(3.0 * np.exp(spread))
    assert ratio["oracle_half_width"] == pytest.approx(0.0392)
    assert "| population / table1 | glr | 3.00 | 1.00 | 3.00 [" in "\n".join(oracle_lines([ratio]))
    assert oracle_ratios([r for r in rows if r["detector"] != "oracle"]) == []


def test_the_oracle_adds_runs_in_chunks_that_equal_one_batch_until_its_interval_is_narrow():
    from experiments.board.oracle import calibrated_oracles
    from experiments.board.suite import calibration_scenario, family_suite

    suite = family_suite("population")
    scenario = next(s for s in suite if s.name == "table1")
    pairs = [(scenario, calibration_scenario(suite, scenario))]
    batches = []

    def in_process(fn, tasks):
        batches.append([getattr(t, "n_runs", None) for t in tasks])
        return {t: fn(t) for t in tasks}

    def oracle(runs, half_width, factor):
        result = calibrated_oracles(pairs, runs, 40, 0.2, in_process, half_width=half_width,
                                    max_runs_factor=factor)[scenario]
        assert result["status"] == "ok", result["error"]
        return result

    doubled = oracle(6, 0.0, 4)  # never narrow enough: 6 runs, 6 more, then 12 more in two chunks of 6
    assert batches == [[None], [6], [6], [6, 6]]
    one_batch = oracle(24, 1e9, 1)  # wide enough at once
    assert len(doubled["tau"]) == len(one_batch["tau"]) == 24
    assert doubled["tau"] == one_batch["tau"] and doubled["onset"] == one_batch["onset"]
    assert doubled["threshold"] == one_batch["threshold"]
    assert len(oracle(6, 1e9, 3)["tau"]) == 6


def test_scenarios_sharing_a_calibration_scenario_are_calibrated_on_one_simulation_each_as_alone(tmp_path):
    """One calibration task per calibration scenario, every scenario's threshold the same as calibrated alone;
    a scenario that fails fails its row only, and a task with a failure is not cached (status failed)."""
    import dataclasses

    from experiments.board.cache import ResultCache
    from experiments.board.oracle import OracleCalibration, calibrated_oracles, run_calibration
    from experiments.board.scheduling import execute
    from experiments.board.scheduling import in_process as submit
    from experiments.board.suite import calibration_scenario, family_suite

    suite = family_suite("population")
    attacked = [s for s in suite if s.name in ("table1", "ramp", "closed-loop-stable")]
    pairs = [(s, calibration_scenario(suite, s)) for s in attacked]
    batches = []

    def in_process(fn, tasks):
        batches.append([len(t.scenarios) for t in tasks if isinstance(t, OracleCalibration)])
        return {t: fn(t) for t in tasks}

    together = calibrated_oracles(pairs, 4, 40, 0.2, in_process, half_width=1e9)
    assert batches[0] == [2, 1]  # table1 and ramp share the open-loop calibration scenario
    cache = ResultCache(tmp_path)  # the board's cached execution: computed, then every task served again
    for _ in range(2):
        cached = calibrated_oracles(pairs, 4, 40, 0.2, lambda fn, tasks: execute(fn, tasks, cache, submit(), False,
                                                                                 "oracle"), half_width=1e9)
        assert cached == together
    assert len(list(tmp_path.glob("oracle-calibration*.json"))) == 2  # one file per calibration scenario
    for s, c in pairs:
        alone = calibrated_oracles([(s, c)], 4, 40, 0.2, in_process, half_width=1e9)[s]
        assert together[s]["status"] == "ok" and together[s]["threshold"] == alone["threshold"]
    broken = dataclasses.replace(attacked[1], schedule=None)  # ramp without its attack schedule
    result = run_calibration(OracleCalibration((attacked[0], broken), pairs[0][1], 40, 0.2))
    assert result["status"] == "failed" and "AttributeError" in result["error"]
    assert [level["status"] for level in result["levels"]] == ["ok", "failed"]
    assert result["levels"][0]["threshold"] == together[attacked[0]]["threshold"]


def test_a_run_s_statistic_does_not_depend_on_the_depth_of_the_runs_beside_it():
    """The compiled kernel gives each run its own depth (the lags that run reads): a run batched with a run of
    longer delays gets the same numbers, bit for bit, as alone."""
    models, u, y, x0, path = population_runs(n_runs=2)
    path = path.copy()
    path[1] = np.where(path[1] > 0, 12, 0)  # the second run: a longer delay, a deeper state
    together = oracle_statistic(models, u, y, x0, path)
    for r in range(2):
        alone = oracle_statistic(models[r:r + 1], u[r:r + 1], y[r:r + 1], x0[r:r + 1], path[r:r + 1])
        np.testing.assert_array_equal(together[r], alone[0])
    assert not np.array_equal(together[0], together[1])
