"""The consistency baseline: the physical redundancy between the operator's input and the delivered
measurement, tested without any delay hypothesis (``docs/benchmark.md``, "The consistency baseline").

While the human drives, his input is ``u_{t-1} = k (ref - z_{t-1})`` with the perception ``z_{t-1} =
C x_{t-1-L} + b_{t-1} + e_{t-1}`` (``docs/driver_model.md``). Without attack the measurement delivered
``L`` steps earlier is ``y_{t-1-L} = C x_{t-1-L} + v_{t-1-L}``, so the residual

    r_t = ref - u_{t-1} / k - y_{t-1-L} = b_{t-1} + e_{t-1} - v_{t-1-L}

is the driver's perception error less the sensor noise, whatever the speed; a delay ``d`` adds the speed
change ``C (x_{t-1-L} - x_{t-1-L-d})``. A scalar Kalman filter follows the slow error ``b`` (AR(1),
coefficient ``rho``, stationary std ``sigma_b``) in white noise of variance ``sigma_e^2 + R``; without attack
its innovations ``eps_t`` have variance ``S_t``. The statistic is Page's CUSUM for a variance grown by the
factor ``lambda`` (``variance_ratio``):

    g_t = max(0, g_{t-1} + (1 - 1 / lambda) eps_t^2 / (2 S_t) - log(lambda) / 2),   alarm when g_t >= threshold.

A step whose input tells nothing leaves ``g`` (and the filter's update) alone: ``t <= L`` (no ``y_{t-1-L}``
yet), a saturated input, or an input equal to the cruise controller's law on the delivered ``y_{t-1}`` (the
loop is closed). How much this detector gains rests on the perception noise the driver model assumes
(``docs/driver_model.md``).
"""

from __future__ import annotations

import numba
import numpy as np

from delay_env.plant import (
    DRIVER_BIAS_STD,
    DRIVER_BIAS_TIME,
    DRIVER_GAIN,
    DRIVER_LAG,
    DRIVER_PERCEPTION_STD,
    PAPER_SPEED,
    PAPER_U_MAX,
    LinearPlant,
    cruise_control,
)
from delay_env.validation import finite_float, integer, positive_float
from detectors.base import DetectionResult, Detector, as_batch, as_step, check_n_runs, check_threshold, shift_inputs


class InputConsistencyDetector(Detector):
    """CUSUM of the variance of the input-measurement residual (no delay hypothesis); scalar plants.

    Parameters
    ----------
    plant : the nominal plant (scalar: n_x = n_y = n_u = 1; default the paper's car); its ``C`` and ``R``.
    ref, gain, lag, u_max : the operator's law ``u = clip(gain (ref - z), -u_max, u_max)`` and reaction lag
        in steps (defaults: the realistic family's driver).
    perception_std : std of the driver's white observation noise ``sigma_e``, >= 0.
    bias_std : stationary std of his slow estimation error ``sigma_b``, >= 0.
    bias_time : persistence time of that error, seconds (> 0; ``rho = exp(-dt / bias_time)``).
    cruise_gain : the cruise controller's gain (a step whose input follows it on ``y_{t-1}`` is skipped).
    variance_ratio : the variance growth ``lambda`` > 1 the CUSUM is tuned to.
    threshold : alarm level of ``g_t``, > 0.
    backend : "auto" (:meth:`run` through the compiled kernel :func:`consistency_kernel`, the same numbers) or
        "numpy" (:meth:`update` step by step, the readable reference).
    """

    alarm_on_low = False
    version = 1

    def __init__(self, plant: LinearPlant | None = None, *, ref: float = PAPER_SPEED, gain: float = DRIVER_GAIN,
                 lag: int = DRIVER_LAG, u_max: float = PAPER_U_MAX, perception_std: float = DRIVER_PERCEPTION_STD,
                 bias_std: float = DRIVER_BIAS_STD, bias_time: float = DRIVER_BIAS_TIME, cruise_gain: float = 1.0,
                 variance_ratio: float = 2.0, threshold: float = 12.0, backend: str = "auto") -> None:
        if backend not in ("auto", "numpy"):
            raise ValueError(f"backend must be 'auto' or 'numpy', got {backend!r}")
        self.backend = backend
        plant = cruise_control() if plant is None else plant
        if not isinstance(plant, LinearPlant) or not plant.n_x == plant.n_y == plant.n_u == 1:
            raise ValueError(f"InputConsistencyDetector needs a scalar LinearPlant (n_x = n_y = n_u = 1), "
                             f"got {plant!r}")
        self.plant = plant
        self.ref, self.u_max = finite_float("ref", ref), positive_float("u_max", u_max)
        self.gain = finite_float("gain", gain)
        if self.gain == 0.0:
            raise ValueError("gain must be nonzero (the input is inverted by it), got 0.0")
        self.lag = integer("lag", lag, minimum=0)
        self.cruise_gain = finite_float("cruise_gain", cruise_gain)
        stds = {"perception_std": perception_std, "bias_std": bias_std}
        for name, value in stds.items():
            if finite_float(name, value) < 0:
                raise ValueError(f"{name} must be a standard deviation >= 0, got {value}")
        self.rho = rho = float(np.exp(-plant.dt / positive_float("bias_time", bias_time)))
        self.bias_var = float(bias_std) ** 2
        self.innovation_var = self.bias_var * (1.0 - rho**2)
        self.noise_var = float(perception_std) ** 2 + float(plant.R[0, 0])
        self.variance_ratio = positive_float("variance_ratio", variance_ratio)
        if self.variance_ratio <= 1.0:
            raise ValueError(f"variance_ratio must be > 1 (a variance growth), got {variance_ratio}")
        self.threshold = check_threshold(threshold, unit_interval=False)
        self.n_runs = 0

    def run(self, u, y, x0=None) -> DetectionResult:
        """Whole horizons (n_runs, T); compiled unless ``backend="numpy"``."""
        if self.backend == "numpy":
            return super().run(u, y, x0)
        u, y = as_batch(u, y, n_u=1, n_y=1)
        self.reset(y.shape[0], x0)
        statistic = np.empty(y.shape[:2])
        consistency_kernel(shift_inputs(u[..., 0]), y[..., 0], self._parameters(), statistic)
        return DetectionResult(statistic, self.alarm_from(statistic))

    def _parameters(self) -> np.ndarray:
        return np.array([self.ref, self.gain, self.lag, self.u_max, self.cruise_gain, self.rho, self.bias_var,
                         self.innovation_var, self.noise_var, self.variance_ratio])

    def reset(self, n_runs: int, x0=None) -> None:
        n = check_n_runs(n_runs)
        self.n_runs = n
        self._t = np.zeros(n, dtype=np.int64)
        self._ys = np.zeros((n, self.lag + 1))  # y_t at slot t mod (lag + 1)
        self._mean = np.zeros(n)
        self._var = np.full(n, self.bias_var)
        self._g = np.zeros(n)

    def reset_runs(self, runs, x0=None) -> None:
        runs = np.arange(self.n_runs)[runs]
        self._t[runs] = 0
        self._mean[runs] = 0.0
        self._var[runs] = self.bias_var
        self._g[runs] = 0.0

    def update(self, u_prev, y_t) -> tuple[np.ndarray, np.ndarray]:
        n, slots = self.n_runs, self.lag + 1
        y = as_step("y_t", y_t, n, 1)[:, 0]
        t, rows = self._t, np.arange(n)
        if u_prev is not None:
            u = as_step("u_prev", u_prev, n, 1)[:, 0]
            before = self._ys[rows, (t - 1) % slots]  # y_{t-1}
            lagged = self._ys[rows, t % slots]  # y_{t-1-L}
            cruise = np.clip(self.cruise_gain * (self.ref - before), -self.u_max, self.u_max)
            informative = ((t > self.lag) & (np.abs(u) < self.u_max)
                           & (np.abs(u - cruise) > 1e-9 * (1.0 + np.abs(u))))
            # the slow error's prediction every step, its update where the input informs
            mean, var = self.rho * self._mean, self.rho**2 * self._var + self.innovation_var
            residual = self.ref - u / self.gain - lagged  # the perception z_{t-1} less y_{t-1-L}
            innovation, total = residual - mean, var + self.noise_var
            kalman = var / total
            self._mean = np.where(informative, mean + kalman * innovation, mean)
            self._var = np.where(informative, var - kalman * var, var)
            lam = self.variance_ratio
            step = (1.0 - 1.0 / lam) * innovation**2 / (2.0 * total) - 0.5 * np.log(lam)
            self._g = np.where(informative, np.maximum(0.0, self._g + step), self._g)
        self._ys[rows, t % slots] = y
        self._t = t + 1
        statistic = self._g.copy()
        return statistic, statistic >= self.threshold


@numba.njit(cache=True)
def consistency_kernel(u_prev, y, parameters, statistic):
    """:meth:`InputConsistencyDetector.update` over whole horizons, one run after the other (the same
    operations in the same order); ``u_prev[:, t]`` = u_{t-1}, ``statistic`` (n_runs, T) written in place."""
    ref, gain, lag, u_max, cruise_gain, rho = (parameters[0], parameters[1], int(parameters[2]), parameters[3],
                                               parameters[4], parameters[5])
    bias_var, innovation_var, noise_var, lam = parameters[6], parameters[7], parameters[8], parameters[9]
    drift = 0.5 * np.log(lam)
    n_runs, n_steps = y.shape
    for r in range(n_runs):
        mean, var, g = 0.0, bias_var, 0.0
        for t in range(n_steps):
            if t > 0:
                u = u_prev[r, t]
                cruise = cruise_gain * (ref - y[r, t - 1])
                cruise = min(max(cruise, -u_max), u_max)
                informative = t > lag and abs(u) < u_max and abs(u - cruise) > 1e-9 * (1.0 + abs(u))
                mean, var = rho * mean, rho**2 * var + innovation_var
                if informative:
                    innovation = (ref - u / gain - y[r, t - 1 - lag]) - mean
                    total = var + noise_var
                    kalman = var / total
                    mean = mean + kalman * innovation
                    var = var - kalman * var
                    g = max(0.0, g + ((1.0 - 1.0 / lam) * innovation**2 / (2.0 * total) - drift))
            statistic[r, t] = g
