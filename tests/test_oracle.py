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
from experiments.board.oracle import oracle_statistic, relative_paths


def full_matrix_cusum(model, u, y, x0, path) -> np.ndarray:
    """One run, written out with explicit matrices: state [x_t .. x_{t-D+1}, b_t], F, Q, H, R; two Kalman filters
    (delay 0 and the path since the last restart), S_t = max(0, S_{t-1} + log p_alt - log p_nom)."""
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
    start_mean = np.r_[np.full(depth, x0), 0.0]
    start_cov = np.zeros((size, size))
    start_cov[depth, depth] = model.perception_bias_std[0] ** 2
    filters = [[start_mean.copy(), start_cov.copy()], [start_mean.copy(), start_cov.copy()]]
    total, since, out = 0.0, 0, []
    for t in range(len(y)):
        informative = abs(u[t]) < model.u_max and (model.closed_loop_from is None or t < model.closed_loop_from)
        R = np.diag([model.R[0, 0], k**2 * model.perception_std[0] ** 2 if informative else NO_INFORMATION])
        obs = np.array([y[t], k * model.ref[0] - u[t]])
        logliks = []
        for f, d in zip(filters, (0, int(path[min(since, len(y) - 1)])), strict=True):
            H = np.zeros((2, size))
            H[0, d] = c
            H[1, lag] += k * c
            H[1, depth] += k
            m, P = f
            S = H @ P @ H.T + R
            e = obs - H @ m
            logliks.append(-0.5 * (e @ np.linalg.solve(S, e) + np.log(np.linalg.det(2 * np.pi * S))))
            K = P @ H.T @ np.linalg.inv(S)
            m, P = m + K @ e, P - K @ H @ P
            f[0], f[1] = F @ m + G * u[t], F @ P @ F.T + Q
        total = max(0.0, total + logliks[1] - logliks[0])
        out.append(total)
        since += 1
        if total == 0.0:
            filters[1] = [filters[0][0].copy(), filters[0][1].copy()]
            since = 0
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


def test_oracle_equals_the_written_out_full_matrix_filters():
    models, u, y, x0, path = population_runs()
    compiled = oracle_statistic(models, u, y, x0, path)
    reference = oracle_statistic(models, u, y, x0, path, backend="numpy")
    for r, model in enumerate(models):
        written = full_matrix_cusum(model, u[r], y[r], x0[r], path[r])
        np.testing.assert_allclose(compiled[r], written, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(reference[r], written, rtol=1e-8, atol=1e-8)
    assert (compiled[:, 150:300].max(axis=1) > 20).all()  # the 0.4 s delay from 15-20 s is seen at once


def test_an_alternative_without_delay_is_the_nominal_law_and_never_moves():
    models, u, y, x0, path = population_runs()
    assert (oracle_statistic(models, u, y, x0, np.zeros_like(path)) == 0.0).all()


def test_relative_paths_start_at_each_onset_and_repeat_the_last_delay():
    delay = np.array([[0, 0, 3, 4, 5], [0, 1, 2, 2, 2]])
    np.testing.assert_array_equal(relative_paths(delay, np.array([2, 1]), 5), [[3, 4, 5, 5, 5], [1, 2, 2, 2, 2]])


def test_bad_inputs_are_refused():
    models, u, y, x0, path = population_runs(n_runs=2, n_steps=300)
    with pytest.raises(ValueError, match="one model per run"):
        oracle_statistic(models[:1], u, y, x0, path)
    with pytest.raises(ValueError, match="backend"):
        oracle_statistic(models, u, y, x0, path, backend="gpu")
    from delay_env import PLANTS

    vehicle = PLANTS["longitudinal_vehicle"]()
    with pytest.raises(ValueError, match="scalar plants"):
        oracle_statistic([loop_model_of(vehicle.plant, vehicle.controller("realistic"))] * 2, u, y, x0, path)
