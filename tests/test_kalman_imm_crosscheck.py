"""Cross-checks of the Kalman and IMM cores against filterpy (independent code)."""

import numpy as np
import pytest
import scipy.linalg
from filterpy.kalman import IMMEstimator, KalmanFilter

from delay_env import PLANTS, LinearPlant, NoAttack, cruise_control, simulate
from delay_env.plants import plant_model
from detectors import kalman
from detectors.imm_core import ModeModels, imm_step
from detectors.markov import parsimonious_transition_matrix

PLANT_2D = LinearPlant(A=[[1.0, 0.1], [0.0, 0.95]], B=[[0.0], [0.1]], C=[[1.0, 0.0]],
                       Q=[[0.02, 0.0], [0.0, 0.1]], R=[[0.3]])


def _filterpy_kf(F, B, H, Q, R, x0, P0):
    kf = KalmanFilter(dim_x=F.shape[0], dim_z=H.shape[0], dim_u=B.shape[1])
    kf.F, kf.B, kf.H, kf.Q, kf.R = F.copy(), B.copy(), H.copy(), Q.copy(), R.copy()
    kf.x, kf.P = x0.reshape(-1, 1).copy(), P0.copy()
    return kf


def test_kalman_core_matches_filterpy():
    rng = np.random.default_rng(1)
    p = PLANT_2D
    x, P = np.array([[0.5, -1.0]]), np.eye(2)[None] * 2.0
    kf = _filterpy_kf(p.A, p.B, p.C, p.Q, p.R, x[0], P[0])
    for _ in range(50):
        u, z = rng.standard_normal((1, 1)), rng.standard_normal((1, 1)) * 2
        x_pred, P_pred = kalman.predict(x, P, p.A, p.B, u, p.Q)
        x, P, e, S_inv, log_det = kalman.update(x_pred, P_pred, z, p.C, p.R)
        kf.predict(u=u.T)
        kf.update(z.T)
        np.testing.assert_allclose(x[0], kf.x[:, 0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(P[0], kf.P, rtol=0, atol=1e-12)
        np.testing.assert_allclose(kalman.gaussian_loglik(e, S_inv, log_det)[0], kf.log_likelihood, atol=1e-10)


@pytest.mark.parametrize("plant", [cruise_control(), PLANT_2D], ids=["car", "2d"])
def test_stationary_gain_is_the_dare_fixed_point(plant):
    st = kalman.stationary_kalman(plant)
    kf = _filterpy_kf(plant.A, plant.B, plant.C, plant.Q, plant.R, np.zeros(plant.n_x), np.eye(plant.n_x) * 10)
    for _ in range(2000):
        kf.predict(u=np.zeros((plant.n_u, 1)))
        kf.update(np.zeros((plant.n_y, 1)))
    np.testing.assert_allclose(st.K, kf.K, rtol=1e-9)
    np.testing.assert_allclose(st.P_filt, kf.P, rtol=1e-9)
    np.testing.assert_allclose(st.P_pred, kf.P_prior, rtol=1e-9)
    A, C, Q, R, P = plant.A, plant.C, plant.Q, plant.R, st.P_pred
    residual = A @ P @ A.T - A @ P @ C.T @ np.linalg.solve(C @ P @ C.T + R, C @ P @ A.T) + Q - P
    assert np.abs(residual).max() < 1e-10
    assert np.allclose(P, scipy.linalg.solve_discrete_are(A.T, C.T, Q, R))


def test_car_stationary_gain_value():
    # scalar DARE by hand: P = a^2 P R / (P + R) + q
    a, q, r = 0.99, 1.0, 0.01
    b = r - a * a * r - q
    P = (-b + np.sqrt(b * b + 4 * q * r)) / 2
    st = kalman.stationary_kalman(cruise_control())
    assert st.P_pred[0, 0] == pytest.approx(P, rel=1e-12)
    assert st.K[0, 0] == pytest.approx(P / (P + r), rel=1e-12)


def test_imm_core_matches_filterpy_imm_estimator():
    """Every mode gets the same measurement but its own model (the standard IMM special case)."""
    rng = np.random.default_rng(7)
    A = np.stack([np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[1.0, 0.1], [0.0, 0.8]]), np.eye(2) * 0.9])
    Q = np.stack([np.eye(2) * 0.01, np.eye(2) * 0.5, np.diag([0.1, 0.02])])
    B, C, R = PLANT_2D.B, PLANT_2D.C, PLANT_2D.R
    T = np.array([[0.90, 0.07, 0.03], [0.20, 0.75, 0.05], [0.10, 0.30, 0.60]])  # asymmetric: orientation matters
    mu0 = np.array([0.5, 0.3, 0.2])
    x0, P0 = np.array([1.0, 0.0]), np.eye(2)
    filters = [_filterpy_kf(A[i], B, C, Q[i], R, x0, P0) for i in range(3)]
    imm = IMMEstimator(filters, mu0, T)  # filterpy's code reads M[i, j] as i -> j, our T[j, i] as j -> i
    x = np.broadcast_to(x0, (1, 3, 2)).copy()
    P = np.broadcast_to(P0, (1, 3, 2, 2)).copy()
    log_pi = np.log(mu0)[None, :]
    models = ModeModels(A, B, C, Q, R)
    for _ in range(60):
        u = rng.standard_normal((1, 1))
        z = rng.standard_normal((1, 1)) * 3
        x, P, log_pi, _ = imm_step(x, P, log_pi, np.repeat(z[:, None, :], 3, axis=1), u, models, T=T,
                                   spread_of_means=True)
        imm.predict(u=u.T)
        imm.update(z.T)
        np.testing.assert_allclose(np.exp(log_pi[0]), imm.mu, rtol=0, atol=1e-9)
        for i, f in enumerate(imm.filters):
            np.testing.assert_allclose(x[0, i], f.x[:, 0], rtol=0, atol=1e-9)
            np.testing.assert_allclose(P[0, i], f.P, rtol=0, atol=1e-9)
    assert imm.mu.min() < 0.2 < imm.mu.max()  # the modes were really discriminated


@pytest.mark.parametrize("name", sorted(PLANTS))
def test_imm_core_matches_filterpys_imm_estimator_on_every_plant(name):
    """Three modes of the plant with process noise scaled 1, 4 and 1/4 on the plant's own simulated data."""
    model = plant_model(name)
    p = model.plant
    traj = simulate(p, model.controller("paper"), NoAttack(), 1, 80, 4, x0=model.x0)
    scales = (1.0, 4.0, 0.25)
    A = np.stack([p.A] * 3)
    Q = np.stack([p.Q * s + 1e-9 * np.eye(p.n_x) for s in scales])
    T = parsimonious_transition_matrix(2, 0.8, 0.9)
    mu0 = np.array([0.8, 0.1, 0.1])
    P0 = np.eye(p.n_x)
    filters = [_filterpy_kf(A[i], p.B, p.C, Q[i], p.R, model.x0, P0) for i in range(3)]
    imm = IMMEstimator(filters, mu0, T)
    x = np.broadcast_to(model.x0, (1, 3, p.n_x)).copy()
    P = np.broadcast_to(P0, (1, 3, p.n_x, p.n_x)).copy()
    log_pi = np.log(mu0)[None, :]
    models = ModeModels(A, p.B, p.C, Q, p.R)
    for k in range(1, traj.n_steps):
        u, z = traj.u[:, k - 1], traj.y[:, k]
        x, P, log_pi, _ = imm_step(x, P, log_pi, np.repeat(z[:, None, :], 3, axis=1), u, models, T=T,
                                   spread_of_means=True)
        imm.predict(u=u.T)
        imm.update(z.T)
        np.testing.assert_allclose(np.exp(log_pi[0]), imm.mu, rtol=0, atol=1e-8)
        for i, f in enumerate(imm.filters):
            np.testing.assert_allclose(x[0, i], f.x[:, 0], rtol=1e-8, atol=1e-8)
    assert np.ptp(imm.mu) > 0.05  # the modes were discriminated, not all equal
