"""The consistency baseline (detectors/consistency.py): its formula written out, its behaviour on the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from delay_env import NoAttack, StepDelay, cruise_control
from delay_env.plant import HumanDriver, LinearPlant
from delay_env.simulate import simulate
from detectors import InputConsistencyDetector
from detectors.registry import load_detector


def written_out(u, y, *, ref=60.0, k=0.15, lag=4, u_max=5.0, sigma_e=1.5, sigma_b=1.5, tau=20.0, dt=0.1,
                r=0.01, lam=2.0, cruise=1.0) -> list[float]:
    """One run, plain floats: the residual, the scalar Kalman filter of the slow error, Page's CUSUM."""
    rho = math.exp(-dt / tau)
    mean, var, g, out = 0.0, sigma_b**2, 0.0, []
    for t in range(len(y)):
        if t > 0:
            mean, var = rho * mean, rho * rho * var + sigma_b**2 * (1 - rho * rho)
            u_prev = u[t - 1]
            closed = abs(u_prev - max(-u_max, min(u_max, cruise * (ref - y[t - 1])))) <= 1e-9 * (1 + abs(u_prev))
            if t > lag and abs(u_prev) < u_max and not closed:
                e = (ref - u_prev / k - y[t - 1 - lag]) - mean
                s = var + sigma_e**2 + r
                mean, var = mean + var / s * e, var - var / s * var
                g = max(0.0, g + (1 - 1 / lam) * e * e / (2 * s) - 0.5 * math.log(lam))
        out.append(g)
    return out


def loop(schedule, n_runs=30, n_steps=1500, closed_loop_from=None, seed=3):
    return simulate(cruise_control(), HumanDriver(closed_loop_from=closed_loop_from), schedule, n_runs, n_steps,
                    seed=seed, noise_after_channel=True)


def test_statistic_is_the_written_out_formula():
    traj = loop(StepDelay(3, (400, 600)), n_runs=3, n_steps=900, closed_loop_from=700)
    statistic = load_detector("consistency").run(traj.u, traj.y).statistic
    for run in range(3):
        np.testing.assert_allclose(statistic[run], written_out(traj.u[run, :, 0], traj.y[run, :, 0]), rtol=1e-12,
                                   atol=1e-12)


def test_compiled_run_equals_the_numpy_update_bit_for_bit():
    traj = loop(StepDelay(5, (300, 500)), n_runs=6, n_steps=1200, closed_loop_from=900)
    compiled = InputConsistencyDetector().run(traj.u, traj.y)
    reference = InputConsistencyDetector(backend="numpy").run(traj.u, traj.y)
    np.testing.assert_array_equal(compiled.statistic, reference.statistic)
    np.testing.assert_array_equal(compiled.alarm, reference.alarm)
    assert np.ptp(compiled.statistic) > 0


def test_a_delay_raises_it_and_clean_runs_stay_below_the_default_threshold():
    detector = InputConsistencyDetector()
    clean = detector.run(*(lambda t: (t.u, t.y))(loop(NoAttack())))
    attacked = detector.run(*(lambda t: (t.u, t.y))(loop(StepDelay(4, (500, 501)))))
    assert not clean.alarm.any()
    assert attacked.alarm[:, 500:].any(axis=1).all() and not attacked.alarm[:, :500].any()
    first = attacked.alarm[:, 500:].argmax(axis=1)
    assert np.median(first) < 100  # 10 s


def test_the_cruise_controllers_steps_tell_nothing():
    """Once the cruise controller drives, u is a function of y_{t-1}: the statistic stops moving."""
    traj = loop(StepDelay(2, (600, 700)), n_runs=5, n_steps=1000, closed_loop_from=300)
    statistic = InputConsistencyDetector().run(traj.u, traj.y).statistic
    assert (statistic[:, 302:] == statistic[:, [301]]).all() and np.ptp(statistic[:, :300]) > 0


def test_reset_runs_restarts_only_those_runs():
    traj = loop(StepDelay(3, (400, 500)), n_runs=4, n_steps=800)
    u, y = traj.u[..., 0], traj.y[..., 0]
    streamed = InputConsistencyDetector()
    streamed.reset(4)
    rows = []
    for t in range(800):
        if t == 300:
            streamed.reset_runs(np.array([1, 3]))
        rows.append(streamed.update(u[:, t - 1] if t else None, y[:, t])[0])
    statistic = np.array(rows).T
    whole = InputConsistencyDetector().run(u, y).statistic
    np.testing.assert_array_equal(statistic[[0, 2]], whole[[0, 2]])
    fresh = InputConsistencyDetector().run(u[[1, 3], 300:], y[[1, 3], 300:]).statistic
    np.testing.assert_allclose(statistic[[1, 3], 300:], fresh, rtol=1e-12, atol=1e-12)


def test_bad_parameters_and_inputs_are_refused_naming_them():
    two_state = LinearPlant(A=np.eye(2) * 0.9, B=[[0.0], [1.0]], C=np.eye(2), Q=np.eye(2), R=np.eye(2))
    for kwargs, message in [({"plant": two_state}, "scalar LinearPlant"), ({"gain": 0.0}, "gain must be nonzero"),
                            ({"variance_ratio": 1.0}, "variance_ratio must be > 1"), ({"lag": -1}, "lag"),
                            ({"perception_std": -1.0}, "perception_std"), ({"bias_time": 0.0}, "bias_time"),
                            ({"threshold": float("nan")}, "threshold"), ({"backend": "cuda"}, "backend")]:
        with pytest.raises(ValueError, match=message):
            InputConsistencyDetector(**kwargs)
    detector = InputConsistencyDetector()
    detector.reset(2)
    with pytest.raises(ValueError, match="y_t"):
        detector.update(None, [1.0, float("nan")])
