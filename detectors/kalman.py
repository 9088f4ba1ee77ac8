"""Kalman filter pieces shared by the detectors, batched over leading axes (runs, modes).

States are ``(..., n_x)``, covariances ``(..., n_x, n_x)``; matrices broadcast against the batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.linalg

from delay_env.plant import LinearPlant

LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True, eq=False)
class StationaryKalman:
    """Stationary (steady-state) Kalman filter of a plant, from the discrete algebraic Riccati equation.

    Attributes
    ----------
    P_pred : (n_x, n_x) one-step predicted covariance, the DARE solution.
    P_filt : (n_x, n_x) filtered covariance ``(I - K C) P_pred``.
    S : (n_y, n_y) innovation covariance ``C P_pred C^T + R``.
    K : (n_x, n_y) gain ``P_pred C^T S^-1``.
    S_inv : (n_y, n_y) inverse of ``S``.
    log_det_2pi_S : ``log det(2 pi S)``, the constant of the Gaussian log-likelihood.
    """

    P_pred: np.ndarray
    P_filt: np.ndarray
    S: np.ndarray
    K: np.ndarray
    S_inv: np.ndarray
    log_det_2pi_S: float


def stationary_kalman(plant: LinearPlant) -> StationaryKalman:
    """Solve the DARE ``P = A P A^T - A P C^T (C P C^T + R)^-1 C P A^T + Q`` (scipy) for ``plant``."""
    try:
        P = scipy.linalg.solve_discrete_are(plant.A.T, plant.C.T, plant.Q, plant.R)
    except (ValueError, np.linalg.LinAlgError) as err:
        raise ValueError(f"no stationary Kalman filter for {plant!r}: {err}") from None
    P = 0.5 * (P + P.T)
    S = plant.C @ P @ plant.C.T + plant.R
    S_inv = np.linalg.inv(S)
    K = P @ plant.C.T @ S_inv
    P_filt = (np.eye(plant.n_x) - K @ plant.C) @ P
    sign, logdet = np.linalg.slogdet(2.0 * np.pi * S)
    return StationaryKalman(P, 0.5 * (P_filt + P_filt.T), S, K, S_inv, float(logdet))


class KernelMatrices(NamedTuple):
    """What the vector kernels need of a plant and its stationary filter, contiguous float64, in the order of
    their arguments: ``A, B, C, K, S^-1, pinv(C)``."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    K: np.ndarray
    S_inv: np.ndarray
    C_pinv: np.ndarray


def kernel_matrices(plant: LinearPlant, kalman: StationaryKalman) -> KernelMatrices:
    """The :class:`KernelMatrices` of ``plant`` with its stationary filter ``kalman``."""
    return KernelMatrices(*(np.ascontiguousarray(m, dtype=float) for m in (
        plant.A, plant.B, plant.C, kalman.K, kalman.S_inv, np.linalg.pinv(plant.C))))


def least_squares_state(plant: LinearPlant, y0: np.ndarray) -> np.ndarray:
    """Default estimate of ``x_0`` from ``y_0`` (n_runs, n_y): least squares ``pinv(C) y_0``."""
    return y0 @ np.linalg.pinv(plant.C).T


def predict(x: np.ndarray, P: np.ndarray | None, A, B, u: np.ndarray, Q) -> tuple[np.ndarray, np.ndarray | None]:
    """Time update ``x+ = A x + B u``, ``P+ = A P A^T + Q`` (``P=None`` skips the covariance)."""
    x_pred = _mv(A, x) + _mv(B, u)
    if P is None:
        return x_pred, None
    return x_pred, A @ P @ np.swapaxes(A, -1, -2) + Q


def innovation(x_pred: np.ndarray, z: np.ndarray, C) -> np.ndarray:
    """``z - C x_pred``."""
    return z - _mv(C, x_pred)


def gaussian_loglik(e: np.ndarray, S_inv: np.ndarray, log_det_2pi_S) -> np.ndarray:
    """``log N(e; 0, S)`` over the batch, given ``S^-1`` and ``log det(2 pi S)``."""
    return -0.5 * (np.einsum("...i,...ij,...j->...", e, S_inv, e) + log_det_2pi_S)


def update(x_pred: np.ndarray, P_pred: np.ndarray, z: np.ndarray, C, R):
    """Measurement update with time-varying covariance.

    Returns ``x_filt, P_filt, e, S_inv, log_det_2pi_S`` (innovation statistics for the likelihood).
    """
    e = innovation(x_pred, z, C)
    C_T = np.swapaxes(C, -1, -2)
    PCt = P_pred @ C_T
    S = C @ PCt + R
    S_inv = np.linalg.inv(S)
    K = PCt @ S_inv
    x_filt = x_pred + _mv(K, e)
    I_KC = np.eye(P_pred.shape[-1]) - K @ C
    P_filt = I_KC @ P_pred @ np.swapaxes(I_KC, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)  # Joseph form
    log_det = np.linalg.slogdet(2.0 * np.pi * S)[1]
    return x_filt, P_filt, e, S_inv, log_det


def _mv(M, v: np.ndarray) -> np.ndarray:
    """Batched matrix-vector product ``M v`` for ``M (..., m, n)`` and ``v (..., n)``."""
    return np.einsum("...ij,...j->...i", M, v)
