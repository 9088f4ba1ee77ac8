"""The loop bank (detectors/loop_bank.py): against the exact likelihood of the loop model, compiled against
numpy, and what it is for (a d-step delay drives S_d up, clean runs do not)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from delay_env import NoAttack, StepDelay, cruise_control, simulate
from delay_env.plant import HumanDriver, LinearPlant, family_loop
from detectors.base import shift_inputs
from detectors.loop_bank import MAX_AGE, LoopBank


def _runs(schedule, n_runs=6, n_steps=300, seed=5):
    controller, noise_after_channel = family_loop("realistic")
    traj = simulate(cruise_control(), controller, schedule, n_runs, n_steps, seed,
                    noise_after_channel=noise_after_channel)
    return traj


def _bank(max_delay=3):
    return LoopBank(cruise_control(), HumanDriver(ref=60.0), max_delay)


def _exact_loglik(bank, u, y, prior_mean, prior_cov, delay):
    """log p(o_1, y_1, ..., o_K, y_K) with ``o_k = g ref - u_{k-1}``, by the joint Gaussian of the stacked
    observations (no Kalman recursion): the state ``s_k = F s_{k-1} + G u_{k-1} + w_k`` is written as a
    linear map of ``s_0`` and the noises, ``o_k`` reads ``s_{k-1}``, ``y_k`` reads ``x_{k-delay}`` of ``s_k``."""
    size, depth, driver = bank.size, bank.depth, bank.driver
    F = np.zeros((size, size))
    F[0, 0] = bank.a
    F[np.arange(1, depth), np.arange(depth - 1)] = 1.0
    F[depth, depth] = bank.rho
    noise_cov = np.zeros((size, size))
    noise_cov[0, 0] = bank.plant.Q[0, 0]
    noise_cov[depth, depth] = driver.perception_bias_innovation_std ** 2
    h_y = np.zeros(size)
    h_y[delay] = bank.c
    n_obs = 2 * len(y)
    state_map = [np.eye(size)]  # s_k = maps[0] s_0 + sum_j maps[j] w_j + offset
    offset = np.zeros(size)
    rows_s0, rows_w, means, white = [], [], [], []
    k_max = len(y)
    for k in range(1, k_max + 1):
        # o_k reads s_{k-1}
        rows_s0.append(bank.h_u @ state_map[0])
        rows_w.append([bank.h_u @ m for m in state_map[1:]] + [np.zeros(size)] * (k_max - len(state_map) + 1))
        means.append(bank.h_u @ offset)
        white.append(bank.gain ** 2 * driver.perception_std ** 2)
        state_map = [F @ m for m in state_map] + [np.eye(size)]
        offset = F @ offset + np.r_[bank.b_in * u[k - 1], np.zeros(size - 1)]
        rows_s0.append(h_y @ state_map[0])
        rows_w.append([h_y @ m for m in state_map[1:]] + [np.zeros(size)] * (k_max - len(state_map) + 1))
        means.append(h_y @ offset)
        white.append(bank.plant.R[0, 0])
    A0 = np.array(rows_s0)
    cov = A0 @ prior_cov @ A0.T + np.diag(white)
    for j in range(k_max):
        Aj = np.array([row[j] for row in rows_w])
        cov += Aj @ noise_cov @ Aj.T
    z = np.ravel(np.column_stack([bank.gain * bank.ref - u, y]))
    assert z.size == n_obs
    return multivariate_normal(A0 @ prior_mean + np.array(means), cov).logpdf(z)


@pytest.mark.parametrize("delay", [1, 3])
def test_the_bank_sums_the_exact_log_likelihood_ratio_of_the_loop_model(delay):
    traj = _runs(StepDelay(delay, (1, 2)), n_runs=1, n_steps=25)
    u, y = traj.u[0, :, 0], traj.y[0, :, 0]
    assert np.abs(u).max() < 5.0  # no saturated input: every step informative
    bank = _bank(3)
    bank.reset(1)
    bank.step(None, traj.y[:, 0], np.zeros(1, dtype=int))
    prior = bank.mean0[0].copy()
    bank.llr[:] = 1e6  # no restart: the sums from the first step on
    steps = 20
    assert steps < MAX_AGE
    for k in range(1, steps + 1):
        bank.step(traj.u[:, k - 1], traj.y[:, k], np.full(1, k))
    exact = [_exact_loglik(bank, u[:steps], y[1:steps + 1], prior, bank.nominal_covariance, d) for d in range(4)]
    expected = np.array(exact[1:]) - exact[0]
    np.testing.assert_allclose(bank.llr[0] - 1e6, expected, rtol=0, atol=1e-6)
    assert np.abs(expected).max() > 5  # the hypotheses differ: the comparison can fail


def test_compiled_bank_equals_the_numpy_reference_and_streams():
    traj = _runs(StepDelay(2, (100, 200)))
    u_prev = shift_inputs(traj.u)
    bank = _bank(4)
    bank.reset(6)
    compiled = bank.steps(u_prev, traj.y, np.zeros(6, dtype=int))
    bank.reset(6)
    reference = np.stack([bank.step(None if t == 0 else u_prev[:, t], traj.y[:, t], np.full(6, t))
                          for t in range(traj.y.shape[1])], axis=1)
    np.testing.assert_allclose(compiled, reference, rtol=1e-9, atol=1e-9)
    assert compiled.max() > 10 and (compiled >= 0).all()
    bank.reset(6)  # chunks continue one another, one run does not depend on the others
    first = bank.steps(u_prev[:, :120], traj.y[:, :120], np.zeros(6, dtype=int))
    rest = bank.steps(u_prev[:, 120:], traj.y[:, 120:], np.full(6, 120))
    assert np.array_equal(np.concatenate([first, rest], axis=1), compiled)
    bank.reset(1)
    assert np.array_equal(bank.steps(u_prev[2:3], traj.y[2:3], np.zeros(1, dtype=int)), compiled[2:3])


def test_a_delay_of_d_steps_drives_its_hypothesis_and_clean_runs_stay_low():
    bank = _bank(12)
    clean = _runs(NoAttack(), n_runs=20, n_steps=600)
    bank.reset(20)
    quiet = bank.steps(shift_inputs(clean.u), clean.y, np.zeros(20, dtype=int))
    attacked = _runs(StepDelay(8, (300, 301)), n_runs=20, n_steps=600)
    bank.reset(20)
    loud = bank.steps(shift_inputs(attacked.u), attacked.y, np.zeros(20, dtype=int))
    peaks = quiet.max(axis=(1, 2))  # 600 clean steps
    assert np.median(peaks) < 10 and peaks.max() < 20
    assert loud[:, 299].max() < 10  # before the onset
    tenth = loud[:, 309]  # ten steps into the delay
    assert (tenth[:, 7] > peaks.max() / 2).all() and np.median(tenth[:, 7]) > 2 * peaks.max()  # S_8
    assert (tenth.argmax(axis=1) == 7).all()  # the true hypothesis leads


def test_bad_banks_are_refused():
    plant = LinearPlant(A=np.eye(2), B=np.eye(2), C=np.eye(2), Q=np.eye(2), R=np.eye(2))
    with pytest.raises(ValueError, match="needs a scalar plant"):
        LoopBank(plant, HumanDriver(), 3)
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match="max_delay must be an integer >= 1"):
            LoopBank(cruise_control(), HumanDriver(), bad)


def test_the_bank_as_a_detector_streams_restarts_and_is_built_by_import_path():
    from detectors.loop_bank import LoopCUSUMDetector
    from detectors.registry import load_detector

    traj = _runs(StepDelay(6, (100, 200)))
    u, y = traj.u[..., 0], traj.y[..., 0]
    detector = load_detector("detectors.loop_bank:LoopCUSUMDetector", plant=cruise_control(), threshold=12.0)
    assert isinstance(detector, LoopCUSUMDetector) and detector.bank.max_delay == 20
    batch = detector.run(u, y)
    assert np.array_equal(batch.alarm, batch.statistic >= 12.0) and batch.alarm.any()
    detector.reset(6)
    stream = np.stack([detector.update(u[:, t - 1] if t else None, y[:, t])[0] for t in range(y.shape[1])], axis=1)
    assert np.array_equal(stream, batch.statistic)
    reference = LoopCUSUMDetector(threshold=12.0, backend="numpy").run(u, y).statistic
    np.testing.assert_allclose(reference, batch.statistic, rtol=1e-9, atol=1e-9)
    detector.reset(6)
    for t in range(40):
        detector.update(u[:, t - 1] if t else None, y[:, t])
    detector.reset_runs(np.array([1, 4]))
    again = np.stack([detector.update(u[:, t - 1] if t else u[:, 39], y[:, t])[0] for t in range(30)], axis=1)
    np.testing.assert_array_equal(again[[1, 4]], batch.statistic[[1, 4], :30])
    with pytest.raises(ValueError, match="threshold"):
        LoopCUSUMDetector(threshold=-1.0)
    with pytest.raises(ValueError, match="backend must be one of"):
        LoopCUSUMDetector(backend="cuda")
