"""Per-delay CUSUM statistics on the loop model with the human driver (features of the neural detector).

The realistic family's driver acts on his own lagged, noisy perception of the true speed
(:class:`delay_env.plant.HumanDriver`), so his input ``u_{t-1}`` is a second sensor:
``o_t = K ref - u_{t-1} = K (C x_{t-1-L} + b_{t-1} + e_{t-1})``, one that the attacker does not delay. This
bank runs Kalman filters on the loop as a linear-Gaussian model (state ``x_t ... x_{t-depth+1}`` and the
driver's slow estimation error ``b_t``, as the board's information bound does): a nominal filter that reads
``y_t`` as ``C x_t``, and for every delay d = 1 ... ``max_delay`` a filter that reads it as ``C x_{t-d}``.
Each hypothesis keeps Page's CUSUM of its log-likelihood ratio to the nominal, restarting its filter from the
nominal one whenever the sum falls to 0 (so it starts where an attack would have started):

    ``S_d(t) = max(0, S_d(t-1) + log p_d(o_t, y_t | past) - log p_0(o_t, y_t | past))``.

Under a d-step delay ``y_t`` repeats the state that ``y_{t-d}`` measured and no longer matches the driver's
reaction, and ``S_d`` climbs at about the information rate of the board's bound. The filters' covariances do
not depend on the data, so they are computed once per age since the restart (:data:`MAX_AGE` ages, then the
last one). A saturated input carries no exact information: that step's input is skipped by every filter.
Once a cruise controller drives (``u = clip(60 - y)``), the input is no driver's and the model is wrong.

:meth:`LoopBank.step` is the readable numpy reference; :meth:`LoopBank.steps` runs the compiled kernel
(:func:`bank_steps`); the tests check both against each other and the sums against the exact likelihood of
the loop model (the joint Gaussian of the stacked observations). Scalar loops only (``n_x = n_y = n_u = 1``,
the car).

:class:`LoopCUSUMDetector` is the bank as a detector (``max_d S_d``): a reference for what a model of the
driver is worth, by import path (``load_detector("detectors.loop_bank:LoopCUSUMDetector")``), not a board
default. The neural detector can read the bank's statistics as features (model config ``"loop_bank"``).
"""

from __future__ import annotations

import numba
import numpy as np

from delay_env.plant import PAPER_SPEED, HumanDriver, LinearPlant, cruise_control
from delay_env.validation import positive_float
from detectors.base import DetectionResult, as_batch, shift_inputs
from detectors.baselines import BACKENDS, _PlantDetector

#: Ages since a hypothesis' restart with their own covariances; older ones use the last (converged).
MAX_AGE = 100
#: Riccati iterations for the nominal filter's stationary covariance.
_RICCATI_STEPS = 5000


class LoopBank:
    """Per-delay CUSUM statistics ``S_d(t)``, d = 1 ... ``max_delay`` (module docstring), for many runs.

    Parameters
    ----------
    plant : the known plant, scalar (``n_x = n_y = n_u = 1``).
    driver : the driver model (the realistic family's :class:`~delay_env.plant.HumanDriver`).
    max_delay : the largest delay hypothesis, >= 1.
    """

    def __init__(self, plant: LinearPlant, driver: HumanDriver, max_delay: int) -> None:
        if (plant.n_x, plant.n_y, plant.n_u) != (1, 1, 1):
            raise ValueError(f"the loop bank needs a scalar plant (n_x = n_y = n_u = 1), got n_x={plant.n_x}, "
                             f"n_y={plant.n_y}, n_u={plant.n_u}")
        if isinstance(max_delay, bool) or not isinstance(max_delay, int) or max_delay < 1:
            raise ValueError(f"max_delay must be an integer >= 1, got {max_delay!r}")
        self.plant, self.driver, self.max_delay = plant, driver, max_delay
        self.depth = max(max_delay, driver.lag) + 1
        self.size = self.depth + 1  # x_t ... x_{t-depth+1}, b_t
        g = float(np.asarray(driver.gain))
        self.gain, self.ref, self.u_max = g, float(np.asarray(driver.ref)), float(driver.u_max)
        self.a, self.b_in, self.rho = float(plant.A[0, 0]), float(plant.B[0, 0]), float(driver.perception_bias_corr)
        F = np.zeros((self.size, self.size))
        F[0, 0] = self.a
        F[np.arange(1, self.depth), np.arange(self.depth - 1)] = 1.0
        F[self.depth, self.depth] = self.rho
        Q = np.zeros_like(F)
        Q[0, 0] = plant.Q[0, 0]
        Q[self.depth, self.depth] = float(np.asarray(driver.perception_bias_innovation_std)) ** 2
        c = float(plant.C[0, 0])
        self.c = c
        h_u = np.zeros(self.size)
        h_u[driver.lag], h_u[self.depth] = g * c, g
        r_u = g ** 2 * float(np.asarray(driver.perception_std)) ** 2
        r_y = float(plant.R[0, 0])
        self.h_u = h_u

        def h_y(d: int) -> np.ndarray:
            h = np.zeros(self.size)
            h[d] = c
            return h

        def cycle(P: np.ndarray, h: np.ndarray) -> tuple[float, np.ndarray, float, np.ndarray, np.ndarray]:
            """One step from the covariance after a y update: input update, prediction, y update."""
            s_u = float(h_u @ P @ h_u) + r_u
            k_u = P @ h_u / s_u
            P = P - np.outer(k_u, h_u @ P)
            P = F @ P @ F.T + Q
            s_y = float(h @ P @ h) + r_y
            k_y = P @ h / s_y
            return s_u, k_u, s_y, k_y, P - np.outer(k_y, h @ P)

        P = np.eye(self.size) * 10.0
        for _ in range(_RICCATI_STEPS):
            s_u0, k_u0, s_y0, k_y0, P = cycle(P, h_y(0))
        self.nominal = (s_u0, k_u0, s_y0, k_y0)
        #: The nominal filter's stationary covariance after a y update (where every hypothesis restarts).
        self.nominal_covariance = P
        self.s_u = np.empty((max_delay, MAX_AGE))
        self.k_u = np.empty((max_delay, MAX_AGE, self.size))
        self.s_y = np.empty((max_delay, MAX_AGE))
        self.k_y = np.empty((max_delay, MAX_AGE, self.size))
        for d in range(1, max_delay + 1):
            P_d = P.copy()
            for age in range(MAX_AGE):
                self.s_u[d - 1, age], self.k_u[d - 1, age], self.s_y[d - 1, age], self.k_y[d - 1, age], P_d = \
                    cycle(P_d, h_y(d))

    def reset(self, n_runs: int) -> None:
        self.mean0 = np.zeros((n_runs, self.size))
        self.means = np.zeros((n_runs, self.max_delay, self.size))
        self.llr = np.zeros((n_runs, self.max_delay))
        self.age = np.zeros((n_runs, self.max_delay), dtype=np.int64)

    def _start(self, runs: np.ndarray, y0: np.ndarray) -> None:
        """A run's first step: every filter at the state ``y_0 / C`` (its history too), no bias."""
        self.mean0[runs] = 0.0
        self.mean0[runs, :self.depth] = y0[:, None] / self.c
        self.means[runs] = self.mean0[runs][:, None]
        self.llr[runs] = 0.0
        self.age[runs] = 0

    def _predict(self, mean: np.ndarray, u: np.ndarray) -> np.ndarray:
        out = np.empty_like(mean)
        out[..., 0] = self.a * mean[..., 0] + self.b_in * u
        out[..., 1:self.depth] = mean[..., :self.depth - 1]
        out[..., self.depth] = self.rho * mean[..., self.depth]
        return out

    def step(self, u_prev: np.ndarray | None, y: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Consume ``u_{t-1}`` (n_runs, 1; None at t = 0) and ``y_t`` (n_runs, 1) at each run's step ``t``;
        return ``S_d(t)`` (n_runs, max_delay), 0 at a run's first step (numpy reference)."""
        y = y[:, 0]
        fresh = t == 0
        statistic = np.zeros((y.size, self.max_delay))
        if u_prev is not None:
            u = u_prev[:, 0]
            d = np.arange(1, self.max_delay + 1)
            restart = self.llr <= 0.0
            self.means = np.where(restart[..., None], self.mean0[:, None], self.means)
            self.llr = np.where(restart, 0.0, self.llr)
            self.age = np.where(restart, 0, self.age)
            age = np.minimum(self.age, MAX_AGE - 1)
            s_u0, k_u0, s_y0, k_y0 = self.nominal
            informative = np.abs(u) < self.u_max
            o = self.gain * self.ref - u
            e0 = o - np.einsum("ri,i->r", self.mean0, self.h_u)  # not BLAS: independent of the batch
            e = o[:, None] - np.einsum("rdi,i->rd", self.means, self.h_u)
            s_u = self.s_u[d - 1, age]
            llr_u = np.where(informative[:, None], _loglik(e, s_u) - _loglik(e0, s_u0)[:, None], 0.0)
            mean0 = self.mean0 + np.where(informative, e0, 0.0)[:, None] * k_u0
            means = self.means + np.where(informative[:, None], e, 0.0)[..., None] * self.k_u[d - 1, age]
            mean0, means = self._predict(mean0, u), self._predict(means, u[:, None])
            e0 = y - mean0[:, 0] * self.c
            e = y[:, None] - means[:, np.arange(self.max_delay), d] * self.c
            s_y = self.s_y[d - 1, age]
            llr = self.llr + llr_u + _loglik(e, s_y) - _loglik(e0, s_y0)[:, None]
            mean0 = mean0 + e0[:, None] * k_y0
            means = means + e[..., None] * self.k_y[d - 1, age]
            keep = ~fresh
            self.mean0 = np.where(keep[:, None], mean0, self.mean0)
            self.means = np.where(keep[:, None, None], means, self.means)
            self.llr = np.where(keep[:, None], llr, self.llr)
            self.age = np.where(keep[:, None], self.age + 1, self.age)
            statistic = np.where(keep[:, None], np.maximum(self.llr, 0.0), 0.0)
        if fresh.any():
            self._start(np.flatnonzero(fresh), y[fresh])
        return statistic

    def step_compiled(self, u_prev: np.ndarray | None, y: np.ndarray, t: np.ndarray) -> np.ndarray:
        """:meth:`step` by the compiled kernel (the numbers of :meth:`steps`, one step at a time)."""
        u = np.zeros_like(y) if u_prev is None else u_prev
        return self.steps(u[:, None], y[:, None], t)[:, 0]

    def steps(self, u_prev: np.ndarray, y: np.ndarray, t0: np.ndarray) -> np.ndarray:
        """Continue every run over T steps (compiled): ``u_prev`` (n_runs, T, 1), ``y`` (n_runs, T, 1), each
        run's step at the first of them ``t0`` (n_runs,); returns ``S_d`` (n_runs, T, max_delay), the numbers of
        T calls of :meth:`step`."""
        out = np.empty((y.shape[0], y.shape[1], self.max_delay))
        s_u0, k_u0, s_y0, k_y0 = self.nominal
        bank_steps(self.mean0, self.means, self.llr, self.age, np.ascontiguousarray(u_prev[:, :, 0], dtype=float),
                   np.ascontiguousarray(y[:, :, 0], dtype=float), np.asarray(t0, dtype=np.int64), self.depth,
                   self.a, self.b_in, self.rho, self.c, self.gain * self.ref, self.u_max, self.h_u, s_u0, k_u0,
                   s_y0, k_y0, self.s_u, self.k_u, self.s_y, self.k_y, out)
        return out


class LoopCUSUMDetector(_PlantDetector):
    """The loop bank as a detector: statistic ``max_d S_d(t)`` (:class:`LoopBank`), alarm when it is
    ``>= threshold``. It knows the driver model (the realistic family's); no board default.

    Parameters
    ----------
    plant : the known plant, scalar (default the paper's car).
    threshold : alarm when the statistic >= threshold, > 0 (log-likelihood ratio; calibrate it).
    max_delay : the largest delay hypothesis (default 20 steps).
    driver : the driver model (default the realistic family's :class:`~delay_env.plant.HumanDriver` at the
        paper's 60 km/h).
    backend : "auto" or "numba" (the compiled bank) or "numpy" (the reference).
    """

    alarm_on_low = False
    initial_statistic = 0.0

    def __init__(self, plant: LinearPlant | None = None, threshold: float = 15.0, max_delay: int = 20,
                 driver: HumanDriver | None = None, backend: str = "auto") -> None:
        plant = self._set_plant(cruise_control() if plant is None else plant)
        self.threshold = positive_float("threshold", threshold)
        self.bank = LoopBank(plant, HumanDriver(ref=PAPER_SPEED) if driver is None else driver, max_delay)
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.bank_backend = "numpy" if backend == "numpy" else "numba"
        self._set_backend("numpy", False)  # clocks and restarts: the base class's numpy path

    def _allocate(self, n_runs):
        self.bank.reset(n_runs)

    def _restart(self, runs, x0):
        pass  # a restarted run's clock is 0: the bank starts it afresh from y_0

    def _update(self, u, y, t):
        step = self.bank.step if self.bank_backend == "numpy" else self.bank.step_compiled
        return step(u, y, t).max(axis=1)

    def run(self, u, y, x0=None) -> DetectionResult:
        """Whole horizons at once (compiled); the same numbers as streaming :meth:`update`."""
        if self.bank_backend == "numpy":
            return super().run(u, y, x0)
        u, y = as_batch(u, y, n_u=1, n_y=1)
        self.reset(y.shape[0], x0)
        statistic = self.bank.steps(shift_inputs(u), y, self._time).max(axis=2)
        self._time = self._time + y.shape[1]
        return DetectionResult(statistic, self.alarm_from(statistic))

    def __repr__(self) -> str:
        return f"LoopCUSUMDetector(max_delay={self.bank.max_delay}, threshold={self.threshold})"


def _loglik(e: np.ndarray, s: np.ndarray | float) -> np.ndarray:
    return -0.5 * (e * e / s + np.log(2.0 * np.pi * s))


@numba.njit(cache=True)
def _nb_loglik(e, s):
    return -0.5 * (e * e / s + np.log(2.0 * np.pi * s))


@numba.njit(cache=True)
def _nb_predict(mean, u, depth, a, b_in, rho):
    x0 = a * mean[0] + b_in * u
    for i in range(depth - 1, 0, -1):
        mean[i] = mean[i - 1]
    mean[0] = x0
    mean[depth] = rho * mean[depth]


@numba.njit(cache=True)
def bank_steps(mean0, means, llr, age, u_prev, y, t0, depth, a, b_in, rho, c, o_ref, u_max, h_u, s_u0, k_u0,
               s_y0, k_y0, s_u, k_u, s_y, k_y, out):
    """:meth:`LoopBank.step` over T steps per run, in place on the bank's state (one run at a time, so a run's
    numbers do not depend on the batch)."""
    n_runs, n_steps = y.shape
    n_delays, max_age = s_u.shape
    size = mean0.shape[1]
    for r in range(n_runs):
        m0 = mean0[r]
        for k in range(n_steps):
            yt = y[r, k]
            if t0[r] + k == 0:
                m0[:] = 0.0
                m0[:depth] = yt / c
                for d in range(n_delays):
                    means[r, d, :] = m0
                    llr[r, d] = 0.0
                    age[r, d] = 0
                    out[r, k, d] = 0.0
                continue
            u = u_prev[r, k]
            informative = abs(u) < u_max
            o = o_ref - u
            e0u = o
            for i in range(size):
                e0u -= h_u[i] * m0[i]
            ll0 = 0.0
            if informative:
                ll0 = _nb_loglik(e0u, s_u0)
            for d in range(n_delays):
                if llr[r, d] <= 0.0:
                    means[r, d, :] = m0
                    llr[r, d] = 0.0
                    age[r, d] = 0
            if informative:
                for i in range(size):
                    m0[i] += k_u0[i] * e0u
            _nb_predict(m0, u, depth, a, b_in, rho)
            e0y = yt - c * m0[0]
            ll0 += _nb_loglik(e0y, s_y0)
            for i in range(size):
                m0[i] += k_y0[i] * e0y
            for d in range(n_delays):
                j = min(age[r, d], max_age - 1)
                mu = means[r, d]
                inc = 0.0
                if informative:
                    eu = o
                    for i in range(size):
                        eu -= h_u[i] * mu[i]
                    inc += _nb_loglik(eu, s_u[d, j])
                    for i in range(size):
                        mu[i] += k_u[d, j, i] * eu
                _nb_predict(mu, u, depth, a, b_in, rho)
                ey = yt - c * mu[d + 1]
                inc += _nb_loglik(ey, s_y[d, j])
                for i in range(size):
                    mu[i] += k_y[d, j, i] * ey
                llr[r, d] += inc - ll0
                age[r, d] += 1
                out[r, k, d] = max(llr[r, d], 0.0)
