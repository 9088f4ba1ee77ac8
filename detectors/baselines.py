"""Baseline delay-attack detectors behind the same protocol as the IMM detector.

- :class:`ChiSquareDetector` -- windowed chi-square test of the nominal Kalman innovations
  (Mehra & Peschon, Automatica 7(5), 1971; Brumback & Srinath, IEEE TAC 32(6), 1987).
- :class:`CUSUMDetector` -- Page's CUSUM on the normalised innovation squared (Page, Biometrika 41, 1954;
  as an attack detector: Murguia & Ruths, "CUSUM and chi-squared attack detection of compromised
  sensors", IEEE CCA 2016).
- :class:`MultipleHypothesisDetector` -- the hypothesis test of Korkmaz et al. (2017) as the paper describes
  it (Sec. I, VI-D): every step, each delay hypothesis is scored from the nominal filter (no delay before),
  without mixing, Markov transitions or accumulation over time.
- :class:`ShiryaevDelayDetector` -- Bayesian quickest detection (Shiryaev, Theory Probab. Appl. 8(1),
  1963; Veeravalli & Banerjee, "Quickest change detection", 2014) of "no delay" -> "delay d", d uniform
  on 1 ... N, with per-delay odds.
- :class:`GLRDelayDetector` -- max-over-delays CUSUM (Lorden's GLR-CUSUM over a finite set of post-change
  hypotheses; Lorden, Ann. Math. Stat. 42(6), 1971).

All use the plant's stationary Kalman gain (scipy DARE), like the IMM detector. The bank detectors
(MHT, Shiryaev, GLR) score every delay hypothesis on the *fresh* measurement ``y_t``, not at the IMM's
lagged estimation time ``t - N`` (no structural N-step lag). Each has a readable numpy reference path for
any plant dimension (``backend="numpy"``) and a compiled path that gives the same numbers (the default):
:mod:`detectors.baselines_numba` for scalar plants, :mod:`detectors.baselines_numba_nd` for plants up to
``n_x = 6``, ``n_y = n_u = 4``; the formulas are in the
class docstrings and in ``docs/benchmark.md`` (Detectors).

Notation: ``x^0_t`` is the nominal (no-delay) stationary Kalman filter's estimate after ``y_t``,
``q(e) = e^T S^-1 e`` the normalised innovation squared, ``S`` the stationary innovation covariance.
"""

from __future__ import annotations

import numpy as np
import scipy.stats
from scipy.special import logsumexp

from delay_env.plant import LinearPlant, as_state
from delay_env.validation import check_memory, finite_float, integer, non_finite_at, positive_float, probability
from detectors import baselines_numba as nb
from detectors import baselines_numba_nd as nd
from detectors import kalman
from detectors.base import DetectionResult, Detector, as_batch, as_step, check_n_runs, check_threshold, shift_inputs
from detectors.buffer import step_inputs

BACKENDS = ("auto", "numba", "numpy")


def _check_plant(plant) -> LinearPlant:
    if not isinstance(plant, LinearPlant):
        raise ValueError(f"plant must be a LinearPlant, got {plant!r}")
    return plant


def _is_scalar(plant: LinearPlant) -> bool:
    return plant.n_x == plant.n_u == plant.n_y == 1


def _overflow_error(detector, value: float, run: int, t: int, y_scale: float) -> ValueError:
    return ValueError(f"{type(detector).__name__} statistic is {value} at run {run}, time {t} although the input "
                      f"is finite: the filter overflowed (|y_t| = {y_scale:.3g}); rescale u and y (other units)")


def _checked(detector, statistic: np.ndarray, t: np.ndarray, y_t) -> np.ndarray:
    """``statistic`` if finite; else a ValueError naming the detector, run and time (the input was finite,
    so the filter overflowed)."""
    if np.isfinite(statistic).all():
        return statistic
    run = int(np.flatnonzero(~np.isfinite(statistic))[0])
    y = np.abs(np.asarray(y_t, dtype=float).reshape(statistic.size, -1)[run]).max()
    raise _overflow_error(detector, statistic[run], run, int(t[run]), float(y))


def _checked_batch(detector, statistic: np.ndarray, t_before: np.ndarray, y: np.ndarray) -> np.ndarray:
    """:func:`_checked` for a batch (n_runs, n): names the earliest step with a non-finite statistic."""
    if non_finite_at(statistic) is None:
        return statistic
    bad = ~np.isfinite(statistic)
    k = int(np.flatnonzero(bad.any(axis=0))[0])
    run = int(np.flatnonzero(bad[:, k])[0])
    scale = float(np.abs(y[run, : k + 1]).max())
    raise _overflow_error(detector, statistic[run, k], run, int(t_before[run]) + k, scale)


def _check_bank_memory(max_delay: int, plant: LinearPlant, n_runs: int = 1) -> None:
    """Refuse a hypothesis bank that cannot fit in memory, before allocating it."""
    per_run = 8.0 * 8 * (max_delay + 1) * (plant.n_x + plant.n_y + plant.n_u + 2)  # state and step temporaries
    what = f"max_delay={max_delay}" if n_runs == 1 else f"n_runs={n_runs} with max_delay={max_delay}"
    check_memory(what, n_runs * per_run, detail="the hypothesis filters' states",
                 hint="choose a smaller max_delay" if n_runs == 1 else "split the runs into batches")


def _initial_states(plant: LinearPlant, x0: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Initial estimates of fresh runs: ``x0`` where given (not NaN), else least squares from ``y_0``."""
    x0 = x0.copy()
    missing = np.isnan(x0).any(axis=1)
    x0[missing] = kalman.least_squares_state(plant, y[missing])
    return x0


def _quadratic(e: np.ndarray, S_inv: np.ndarray) -> np.ndarray:
    """``q(e) = e^T S^-1 e`` over the leading axes."""
    return np.einsum("...i,ij,...j->...", e, S_inv, e)


def _log_ratios(q: np.ndarray, ready: np.ndarray) -> np.ndarray:
    """``l_d = log N(e_d; 0, S) - log N(e_0; 0, S) = -(q_d - q_0) / 2`` for d = 1 ... N (n_runs, N); 0 (no
    evidence) where hypothesis d cannot be scored yet."""
    return np.where(ready[:, 1:], -0.5 * (q[:, 1:] - q[:, :1]), 0.0)


# ---------------------------------------------------------------------------------------------- numpy banks
class NominalInnovations:
    """Stationary Kalman filter on the delivered measurements; yields the innovations ``e_t`` or the
    normalised innovation squared ``q(e_t)``.

    At a run's first step the filter is initialised (``x0`` or least squares from ``y_0``) and ``e`` is 0.
    """

    def __init__(self, plant: LinearPlant) -> None:
        self.plant = plant
        self.kf = kalman.stationary_kalman(plant)

    def reset(self, n_runs: int) -> None:
        self.x = np.zeros((n_runs, self.plant.n_x))
        self.x0 = np.full((n_runs, self.plant.n_x), np.nan)

    def reset_runs(self, runs: np.ndarray, x0) -> None:
        self.x0[runs] = np.nan if x0 is None else x0

    def innovation(self, u, y, t) -> np.ndarray:
        """``e_t = y_t - C (A x_{t-1} + B u_{t-1})`` (n_runs, n_y), 0 at a run's first step; updates the filter."""
        p = self.plant
        fresh = t == 0
        e = np.zeros((t.size, p.n_y))
        if u is not None:
            x_pred, _ = kalman.predict(self.x, None, p.A, p.B, u, p.Q)
            e = np.where(fresh[:, None], 0.0, kalman.innovation(x_pred, y, p.C))
            self.x = np.where(fresh[:, None], self.x, x_pred + e @ self.kf.K.T)
        if fresh.any():
            self.x[fresh] = _initial_states(p, self.x0[fresh], y[fresh])
        return e

    def nis(self, u, y, t) -> np.ndarray:
        """``q(e_t)`` (n_runs,), 0 at a run's first step."""
        return _quadratic(self.innovation(u, y, t), self.kf.S_inv)


class _ShiftedBank:
    """N + 1 stationary Kalman filters on the delivered stream; filter d reads ``y_t`` as the measurement of
    ``x_{t-d}``: prediction ``A x^d + B u_{t-d-1}``, innovation ``e_d(t) = y_t - C (A x^d + B u_{t-d-1})``.

    Filter d starts from the initial estimate and is first updated at ``t = d + 1`` (when ``u_0`` is due).
    """

    def __init__(self, plant: LinearPlant, max_delay: int) -> None:
        self.plant, self.max_delay = plant, max_delay
        self.kf = kalman.stationary_kalman(plant)

    def reset(self, n_runs: int) -> None:
        p, L = self.plant, self.max_delay + 1
        self.x = np.zeros((n_runs, L, p.n_x))  # filter d (_ShiftedBank) or x^0_k in slot k % L (_NominalHistory)
        self.u = np.zeros((n_runs, L, p.n_u))  # ring: u_k in slot k % L
        self.x0 = np.full((n_runs, p.n_x), np.nan)

    def reset_runs(self, runs: np.ndarray, x0) -> None:
        self.x0[runs] = np.nan if x0 is None else x0

    def quadratic(self, u, y, t) -> tuple[np.ndarray, np.ndarray]:
        """``q(e_d(t))`` (n_runs, N + 1) and whether hypothesis d was scored (t >= d + 1)."""
        p, L = self.plant, self.max_delay + 1
        d = np.arange(L)
        ready = t[:, None] >= d[None, :] + 1
        q = np.zeros(ready.shape)
        if u is not None:
            started = np.flatnonzero(t > 0)
            self.u[started, (t[started] - 1) % L] = u[started]
            slots = (t[:, None] - d[None, :] - 1) % L
            u_d = self.u[np.arange(t.size)[:, None], slots]  # u_{t-d-1}
            x_pred, _ = kalman.predict(self.x, None, p.A, p.B, u_d, p.Q)
            e = kalman.innovation(x_pred, y[:, None, :], p.C)
            self.x = np.where(ready[:, :, None], x_pred + e @ self.kf.K.T, self.x)
            q = np.where(ready, _quadratic(e, self.kf.S_inv), 0.0)
        fresh = t == 0
        if fresh.any():
            self.x[fresh] = _initial_states(p, self.x0[fresh], y[fresh])[:, None, :]
        return q, ready


class _NominalHistory(_ShiftedBank):
    """The nominal filter with a ring of its last N + 1 filtered estimates ``x^0_{t-1} ... x^0_{t-N-1}`` and
    inputs; hypothesis d restarts from ``x^0_{t-d-1}``: ``e_d(t) = y_t - C (A x^0_{t-d-1} + B u_{t-d-1})``
    (d = 0 is the nominal innovation). Hypothesis d can be scored from ``t = d + 1`` on. (The same state
    arrays as :class:`_ShiftedBank`, read differently.)"""

    def quadratic(self, u, y, t) -> tuple[np.ndarray, np.ndarray]:
        p, L = self.plant, self.max_delay + 1
        d = np.arange(L)
        ready = t[:, None] >= d[None, :] + 1
        q = np.zeros(ready.shape)
        if u is not None:
            started = np.flatnonzero(t > 0)
            self.u[started, (t[started] - 1) % L] = u[started]
            slots = (t[:, None] - d[None, :] - 1) % L
            rows = np.arange(t.size)[:, None]
            x_pred, _ = kalman.predict(self.x[rows, slots], None, p.A, p.B, self.u[rows, slots], p.Q)
            e = kalman.innovation(x_pred, y[:, None, :], p.C)
            q = np.where(ready, _quadratic(e, self.kf.S_inv), 0.0)
            x_new = x_pred[:, 0] + e[:, 0] @ self.kf.K.T  # nominal update; overwrites x^0_{t-L}, read above
            self.x[started, t[started] % L] = x_new[started]
        fresh = np.flatnonzero(t == 0)
        if fresh.size:
            self.x[fresh, 0] = _initial_states(p, self.x0[fresh], y[fresh])
        return q, ready


# ---------------------------------------------------------------------------------------------- base class
class _BaselineDetector(Detector):
    """Shared machinery: per-run clocks, ``reset``/``reset_runs``, and the two backends.

    The numpy path calls ``_allocate``/``_restart``/``_update``; the compiled path keeps one state row per
    run for the kernel ``_kind`` of :mod:`detectors.baselines_numba` with parameters ``_par`` and ``_n``.
    """

    backend: str = "numpy"
    _kind: int = -1
    _par: np.ndarray
    _n: int = 1
    _n_runs: int = 0
    #: False for detectors that ignore ``u_prev`` (it may then be None at any step).
    _uses_input: bool = True
    _n_x: int = 1
    _n_u: int = 1
    _n_y: int = 1
    _nd: bool = False

    def _set_backend(self, backend: str, scalar: bool, *, vector: bool = False) -> None:
        """Choose the path: compiled for scalar plants, and with ``vector`` (a detector of
        :mod:`detectors.baselines_numba_nd`) for small vector plants too; numpy otherwise."""
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        compiled_ok = scalar or (vector and nd.fits(self._n_x, self._n_y, self._n_u))
        if backend == "numba" and not compiled_ok:
            needs = (f"n_x <= {nd.MAX_X}, n_y <= {nd.MAX_Y}, n_u <= {nd.MAX_U}" if vector
                     else "a scalar plant (n_x = n_u = n_y = 1)")
            raise ValueError(f"backend='numba' needs {needs}, got n_x={self._n_x}, n_y={self._n_y}, n_u={self._n_u}")
        self.backend = "numba" if backend == "numba" or (backend == "auto" and compiled_ok) else "numpy"
        #: the vector kernels (:mod:`detectors.baselines_numba_nd`) instead of the scalar ones
        self._nd = self.backend == "numba" and not scalar

    def _check_runs_memory(self, n_runs: int) -> None:
        """Hook: refuse ``n_runs`` runs that cannot fit in memory (bank detectors)."""

    def reset(self, n_runs: int, x0=None) -> None:
        """Start ``n_runs`` runs; ``x0`` estimates ``x_0`` (default: least squares from ``y_0``)."""
        n = check_n_runs(n_runs)
        self._check_runs_memory(n)
        if self._nd:
            self._state = np.zeros((n, nd.state_width(self._kind, self._n, self._n_x, self._n_u)))
            self._out = np.empty(n)
        elif self.backend == "numba":
            self._state = np.zeros((n, nb.state_width(self._kind, self._n)))
            self._out = np.empty(n)
        else:
            self._allocate(n)
        self._time = np.zeros(n, dtype=np.int64)
        self._n_runs = n
        self.reset_runs(np.ones(n, dtype=bool), x0)

    def reset_runs(self, runs, x0=None) -> None:
        """Restart the runs selected by ``runs`` (bool mask or indices); ``x0`` one estimate per selected run."""
        if self._n_runs == 0:
            raise ValueError("call reset(n_runs) before reset_runs()")
        runs = np.asarray(runs)
        runs = np.flatnonzero(runs) if runs.dtype == bool else runs.astype(int)
        x0 = None if x0 is None else as_state("x0", x0, runs.size, self._n_x)
        self._time[runs] = 0
        if self._nd:
            self._state[runs, : self._n_x] = np.nan if x0 is None else x0
        elif self.backend == "numba":
            if self._kind in nb.TAKES_X0:
                self._state[runs, 0] = np.nan if x0 is None else x0[:, 0]
        else:
            self._restart(runs, x0)

    def _allocate(self, n_runs: int) -> None:
        raise NotImplementedError  # each detector allocates its per-run state

    def _restart(self, runs: np.ndarray, x0: np.ndarray | None) -> None:
        raise NotImplementedError  # each detector restarts the selected runs

    def _update(self, u: np.ndarray | None, y: np.ndarray, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError  # numpy reference step: validated (n_runs, n_u), (n_runs, n_y), clocks

    def update(self, u_prev, y_t) -> tuple[np.ndarray, np.ndarray]:
        """Consume ``u_{t-1}`` (ignored, may be None, at t = 0) and ``y_t``; return ``(statistic, alarm)``."""
        if self._n_runs == 0:
            raise ValueError("call reset(n_runs) before update()")
        t = self._time.copy()
        if self._uses_input:
            u, y = step_inputs(u_prev, y_t, t, self._n_u, self._n_y)
        else:
            u, y = None, as_step("y_t", y_t, self._n_runs, self._n_y)
        if self._nd:
            u2 = np.zeros((self._n_runs, self._n_u)) if u is None else np.ascontiguousarray(u, dtype=float)
            nd.run_stream(self._kind, self._state, self._time, u2, np.ascontiguousarray(y, dtype=float), *self._mats,
                          self._par, self._n, self._out)
            statistic = self._out.copy()
        elif self.backend == "numba":
            y1 = np.ascontiguousarray(y[:, 0])
            u1 = y1 if u is None else np.ascontiguousarray(u[:, 0])
            kernel = nb.run_stream_parallel if self._n_runs >= nb.PARALLEL_RUNS else nb.run_stream
            kernel(self._kind, self._state, self._time, u1, y1, self._par, self._n, self._out)
            statistic = self._out.copy()
        else:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # reported by _checked
                statistic = self._update(u, y, t)
            self._time = t + 1
        statistic = _checked(self, statistic, t, y)
        return statistic, self.alarm_from(statistic)

    def step_many(self, u_prev, y) -> np.ndarray:
        if self.backend != "numba":
            return super().step_many(u_prev, y)
        if self._n_runs == 0:
            raise ValueError("call reset(n_runs) before stepping")
        u_prev, y = self._scalar_batch(u_prev, y)
        if y.shape[0] != self._n_runs:
            raise ValueError(f"y has {y.shape[0]} runs, the detector was reset for {self._n_runs}")
        return self._compiled_batch(u_prev, y)

    def run(self, u, y, x0=None) -> DetectionResult:
        """Batch over runs and time (``u``, ``y`` shaped (n_runs, T) or (n_runs, T, dim)); the same numbers
        as streaming ``update``."""
        if self.backend != "numba":
            return super().run(u, y, x0)
        u, y = self._scalar_batch(u, y)
        self.reset(y.shape[0], x0)
        statistic = self._compiled_batch(shift_inputs(u), y)
        return DetectionResult(statistic, self.alarm_from(statistic))

    def _scalar_batch(self, u, y) -> tuple[np.ndarray, np.ndarray]:
        """The compiled kernels' batch arrays: (n_runs, T) for scalar plants, (n_runs, T, dim) otherwise."""
        u, y = as_batch(u, y, n_u=self._n_u, n_y=self._n_y)
        if self._nd:
            return np.ascontiguousarray(u, dtype=float), np.ascontiguousarray(y, dtype=float)
        return np.ascontiguousarray(u[:, :, 0]), np.ascontiguousarray(y[:, :, 0])

    def _compiled_batch(self, u_prev: np.ndarray, y: np.ndarray) -> np.ndarray:
        statistic = np.empty(y.shape[:2])
        t_before = self._time.copy()
        if y.shape[1] and self._nd:
            nd.run_batch(self._kind, self._state, self._time, u_prev, y, *self._mats, self._par, self._n, statistic)
        elif y.shape[1]:
            nb.run_batch(self._kind, self._state, self._time, u_prev, y, self._par, self._n, statistic)
        return _checked_batch(self, statistic, t_before, y)

    def _filter_params(self, plant: LinearPlant, **extra: float) -> np.ndarray:
        """The scalar kernels' parameter vector; for the vector kernels also sets their matrices ``_mats``
        (``A, B, C, K, S^-1, pinv(C)``; the vector's filter slots are then unused)."""
        kf = kalman.stationary_kalman(plant)
        if self._nd:
            self._mats = kalman.kernel_matrices(plant, kf)
            return nb.pack_params(**extra)
        return nb.pack_params(plant.A[0, 0], plant.B[0, 0], plant.C[0, 0], kf.K[0, 0], kf.S_inv[0, 0], **extra)


class _PlantDetector(_BaselineDetector):
    def _set_plant(self, plant) -> LinearPlant:
        self.plant = _check_plant(plant)
        self._n_x, self._n_u, self._n_y = self.plant.n_x, self.plant.n_u, self.plant.n_y
        return self.plant


# ---------------------------------------------------------------------------------------------- detectors
class ChiSquareDetector(_PlantDetector):
    """Windowed chi-square detector: alarm when the sum of the last ``window`` NIS values is large.

    ``s_t = sum_{k = t - W + 1}^{t} q(e_k)``, ``e_k = y_k - C (A x^0_{k-1} + B u_{k-1})`` the nominal
    innovation (``q(e_0) = 0``; terms before the start count 0). Under no attack the statistic is
    chi-square with ``W n_y`` degrees of freedom (once the window is full); a delay makes the nominal
    filter's innovations too large. Alarm when ``s_t >= threshold``.

    Parameters
    ----------
    plant : the known plant.
    window : W, number of steps summed, >= 1.
    threshold : alarm when the statistic >= threshold, > 0 (the statistic is never negative, so a threshold
        <= 0 would alarm at every step); default the chi-square quantile at ``1 - false_alarm_rate``.
    false_alarm_rate : per-step false-alarm rate that sets the default threshold, in (0, 1).
    backend : "auto" (compiled for plants up to n_x = 6, n_y = n_u = 4, else numpy), "numba" or "numpy" (the
        readable reference).
    """

    version = 1

    alarm_on_low = False

    def __init__(self, plant: LinearPlant, window: int = 10, threshold: float | None = None,
                 false_alarm_rate: float = 1e-3, backend: str = "auto") -> None:
        plant = self._set_plant(plant)
        self.window = integer("window", window, minimum=1)
        self.false_alarm_rate = probability("false_alarm_rate", false_alarm_rate, low_open=True, high_open=True)
        if threshold is None:
            threshold = float(scipy.stats.chi2.isf(self.false_alarm_rate, self.window * plant.n_y))
        self.threshold = positive_float("threshold", threshold)
        self._set_backend(backend, _is_scalar(plant), vector=True)
        self._filter = NominalInnovations(plant)
        self._kind, self._n = nb.CHI2, self.window
        if self.backend == "numba":
            self._par = self._filter_params(plant)

    def _allocate(self, n_runs):
        self._filter.reset(n_runs)
        self._history = np.zeros((n_runs, self.window))

    def _restart(self, runs, x0):
        self._filter.reset_runs(runs, x0)
        self._history[runs] = 0.0

    def _update(self, u, y, t):
        nis = self._filter.nis(u, y, t)
        self._history[np.arange(t.size), t % self.window] = nis
        return self._history.sum(axis=1)  # summed afresh: no drift


class CUSUMDetector(_PlantDetector):
    """CUSUM on the NIS: ``g_t = max(0, g_{t-1} + q(e_t) - n_y - drift)``, ``g_0 = 0``; alarm when
    ``g_t >= threshold`` (``e_t`` the nominal innovation, as in :class:`ChiSquareDetector`).

    Parameters
    ----------
    plant : the known plant.
    drift : allowance subtracted per step beyond the NIS mean ``n_y``, >= 0 (trades delay for false alarms).
    threshold : alarm level, > 0 (the statistic is never negative).
    backend : "auto" (compiled for plants up to n_x = 6, n_y = n_u = 4, else numpy), "numba" or "numpy" (the
        readable reference).
    """

    version = 1

    alarm_on_low = False

    def __init__(self, plant: LinearPlant, drift: float = 1.0, threshold: float = 15.0,
                 backend: str = "auto") -> None:
        plant = self._set_plant(plant)
        self.drift = finite_float("drift", drift)
        if self.drift < 0:
            raise ValueError(f"drift must be >= 0, got {drift}")
        self.threshold = positive_float("threshold", threshold)
        self._set_backend(backend, _is_scalar(plant), vector=True)
        self._filter = NominalInnovations(plant)
        self._kind = nb.CUSUM
        if self.backend == "numba":
            self._par = self._filter_params(plant, p5=plant.n_y + self.drift)

    def _allocate(self, n_runs):
        self._filter.reset(n_runs)
        self._g = np.zeros(n_runs)

    def _restart(self, runs, x0):
        self._filter.reset_runs(runs, x0)
        self._g[runs] = 0.0

    def _update(self, u, y, t):
        nis = self._filter.nis(u, y, t)
        self._g = np.where(t > 0, np.maximum(0.0, self._g + nis - self.plant.n_y - self.drift), 0.0)
        return self._g.copy()


class _BankDetector(_PlantDetector):
    """Shared parameters of the delay-hypothesis banks."""

    max_delay: int

    def _set_max_delay(self, max_delay) -> None:
        self.max_delay = integer("max_delay", max_delay, minimum=1)
        _check_bank_memory(self.max_delay, self.plant)  # before anything of size N is allocated
        self._n = self.max_delay

    def _check_runs_memory(self, n_runs: int) -> None:
        _check_bank_memory(self.max_delay, self.plant, n_runs)


class MultipleHypothesisDetector(_BankDetector):
    """Korkmaz et al.'s delay hypothesis test as the paper describes it; statistic P(no delay | this step).

    "It is assumed at each time step that there was no delay in the previous time step and no Markov
    transitions are used" (the paper's Sec. I; Sec. VI-D): every step, each hypothesis "y_t is the
    measurement of x_{t-d}" restarts from the nominal filter, which assumes no delay so far, and scores the
    fresh measurement; the posterior uses only that step's likelihoods and the prior (nothing accumulates
    from t = 0, so the delay does not grow with the onset time):

        e_d(t) = y_t - C (A x^0_{t-d-1} + B u_{t-d-1}),   d = 0 ... N,
        l_d(t) = log N(e_d; 0, S) - log N(e_0; 0, S) = -(q(e_d) - q(e_0)) / 2   (0 while t <= d),
        pi^0_t = pi0 N(e_0) / (pi0 N(e_0) + sum_d (1 - pi0)/N N(e_d))
               = 1 / (1 + (1 - pi0) / (N pi0) sum_d exp(l_d(t))).

    Definition choice: hypothesis d restarts from the nominal estimate of ``x_{t-d-1}`` (the step before the
    state that ``y_t`` measures under d), so all hypotheses explain the same fresh ``y_t``. These are the
    innovations that an IMM-style bank at estimation time ``t - N`` would compare across modes (mode i there
    receives ``y_{t-N+i}``), regrouped so that no N-step lag arises. As the paper notes (Sec. VI-D), the
    test sees the onset of a delay only momentarily: once the delay persists, the nominal estimates it
    restarts from are themselves built on delayed data. Computed in log space. No window or forgetting
    parameter: the statistic is memoryless.

    Parameters
    ----------
    plant : the known plant.
    max_delay : N, largest delay hypothesis, >= 1 (its filter bank must fit in memory).
    pi0 : prior probability of no delay, in (0, 1); the rest is spread uniformly over 1 ... N.
    threshold : alarm when P(no delay) <= threshold, in (0, 1).
    backend : "auto" (compiled for plants up to n_x = 6, n_y = n_u = 4, else numpy), "numba" or "numpy" (the
        readable reference).
    """

    version = 1

    alarm_on_low = True

    def __init__(self, plant: LinearPlant, max_delay: int = 10, pi0: float = 0.9, threshold: float = 0.4,
                 backend: str = "auto") -> None:
        plant = self._set_plant(plant)
        self._set_max_delay(max_delay)
        self.pi0 = probability("pi0", pi0, low_open=True, high_open=True)
        self.threshold = check_threshold(threshold, unit_interval=True)
        self.initial_statistic = self.pi0
        self._log_c = float(np.log((1.0 - self.pi0) / (self.max_delay * self.pi0)))
        self._set_backend(backend, _is_scalar(plant), vector=True)
        self._bank = _NominalHistory(plant, self.max_delay)
        self._kind = nb.MHT
        if self.backend == "numba":
            self._par = self._filter_params(plant, p5=self._log_c)

    def _allocate(self, n_runs):
        self._bank.reset(n_runs)

    def _restart(self, runs, x0):
        self._bank.reset_runs(runs, x0)

    def _update(self, u, y, t):
        q, ready = self._bank.quadratic(u, y, t)
        log_odds = self._log_c + logsumexp(_log_ratios(q, ready), axis=1)  # log P(delay) / P(no delay)
        return np.exp(-np.logaddexp(0.0, log_odds))


class ShiryaevDelayDetector(_BankDetector):
    """Shiryaev's Bayesian quickest detection of "no delay" -> "delay d"; statistic P(no change | data).

    The onset has a geometric prior with per-step hazard ``rho`` and the post-change delay d is uniform on
    1 ... N. Per delay, the odds ``o_d`` of "the delay d has started" follow the textbook recursion

        o_d(0) = 0,   o_d(t) = (o_d(t-1) + rho / N) / (1 - rho) * Lambda_d(t),
        P(no change | y_0 ... y_t) = 1 / (1 + sum_d o_d(t)),

    computed in log space (``log o_d`` stays finite: no underflow or overflow over any horizon).
    ``Lambda_d(t) = exp(l_d(t))`` is the one-step predictive likelihood ratio of "delay d" to "no delay" for
    the fresh measurement, from the bank of :class:`GLRDelayDetector`: ``l_d = -(q(e_d) - q(e_0)) / 2`` with
    ``e_d(t) = y_t - C (A x^d_{t-d-1} + B u_{t-d-1})`` the innovation of filter d, which reads the delivered
    stream as the measurements of ``x_{t-d}`` (``Lambda_d = 1`` while ``t <= d``).

    Definition choice (documented approximation): the exact post-change predictive density depends on the
    unknown onset; filter d runs on the whole delivered stream instead of restarting at each candidate
    onset. The stationary filter forgets quickly (gain ~ 1 for the car), so filter d is aligned a step
    after a delay-d onset.

    Parameters
    ----------
    plant : the known plant.
    max_delay : N, largest delay hypothesis, >= 1 (its filter bank must fit in memory).
    rho : geometric onset hazard per step, in (0, 1) (e.g. 1 / expected onset step).
    threshold : alarm when P(no change) <= threshold, in (0, 1). The default 0.02 gives roughly a 1 % chance
        of a false alarm per 300 s no-attack episode of the paper's car (0.4 would give about 35 %: the
        statistic behaves roughly like a CUSUM at ``log(N (1 - threshold) / (rho threshold))`` nats).
    backend : "auto" (compiled for plants up to n_x = 6, n_y = n_u = 4, else numpy), "numba" or "numpy" (the
        readable reference).
    """

    version = 1

    alarm_on_low = True
    initial_statistic = 1.0

    def __init__(self, plant: LinearPlant, max_delay: int = 10, rho: float = 1e-3, threshold: float = 0.02,
                 backend: str = "auto") -> None:
        plant = self._set_plant(plant)
        self._set_max_delay(max_delay)
        self.rho = probability("rho", rho, low_open=True, high_open=True)
        self.threshold = check_threshold(threshold, unit_interval=True)
        self._log_rho_n = float(np.log(self.rho / self.max_delay))
        self._log_1m_rho = float(np.log1p(-self.rho))
        self._set_backend(backend, _is_scalar(plant), vector=True)
        self._bank = _ShiftedBank(plant, self.max_delay)
        self._kind = nb.SHIRYAEV
        if self.backend == "numba":
            self._par = self._filter_params(plant, p5=self._log_rho_n, p6=self._log_1m_rho)

    def _allocate(self, n_runs):
        self._bank.reset(n_runs)
        self._log_odds = np.zeros((n_runs, self.max_delay))

    def _restart(self, runs, x0):
        self._bank.reset_runs(runs, x0)
        self._log_odds[runs] = -np.inf  # o_d(0) = 0: no change before the start

    def _update(self, u, y, t):
        q, ready = self._bank.quadratic(u, y, t)
        new = np.logaddexp(self._log_odds, self._log_rho_n) - self._log_1m_rho + _log_ratios(q, ready)
        self._log_odds = np.where((t > 0)[:, None], new, self._log_odds)
        return np.exp(-np.logaddexp(0.0, logsumexp(self._log_odds, axis=1)))  # 1 / (1 + sum_d o_d)


class GLRDelayDetector(_BankDetector):
    """Max-over-delays CUSUM (GLR over the delays 1 ... N) whose hypotheses score the fresh measurement.

    A bank of N + 1 stationary Kalman filters; filter d reads the delivered ``y_t`` as the measurement of
    ``x_{t-d}`` (it runs on the delivered stream with the inputs shifted by d steps):

        e_d(t) = y_t - C x^d_pred,   x^d_pred = A x^d + B u_{t-d-1},   x^d <- x^d_pred + K e_d(t),
        l_d(t) = log N(e_d; 0, S) - log N(e_0; 0, S) = -(q(e_d) - q(e_0)) / 2,
        g_d(t) = max(0, g_d(t-1) + l_d(t)),   g_d(0) = 0,
        statistic = max_{d = 1 ... N} g_d(t);   alarm when >= threshold.

    Filter d starts from the initial estimate and is first updated at ``t = d + 1`` (when its input
    ``u_0`` is due); until then ``l_d = 0``. Scoring the fresh ``y_t`` rather than at the IMM's estimation
    time ``t - N`` removes the N-step structural lag of a lagged bank.

    Parameters
    ----------
    plant : the known plant.
    max_delay : N, largest delay hypothesis, >= 1 (its filter bank must fit in memory).
    threshold : alarm level in nats, > 0 (the statistic is never negative). The default 12 gives roughly a
        1 % chance of a false alarm per 300 s no-attack episode of the paper's car.
    backend : "auto" (compiled for plants up to n_x = 6, n_y = n_u = 4, else numpy), "numba" or "numpy" (the
        readable reference).
    """

    version = 1

    alarm_on_low = False

    def __init__(self, plant: LinearPlant, max_delay: int = 10, threshold: float = 12.0,
                 backend: str = "auto") -> None:
        plant = self._set_plant(plant)
        self._set_max_delay(max_delay)
        self.threshold = positive_float("threshold", threshold)
        self._set_backend(backend, _is_scalar(plant), vector=True)
        self._bank = _ShiftedBank(plant, self.max_delay)
        self._kind = nb.GLR
        if self.backend == "numba":
            self._par = self._filter_params(plant)

    def _allocate(self, n_runs):
        self._bank.reset(n_runs)
        self._g = np.zeros((n_runs, self.max_delay))

    def _restart(self, runs, x0):
        self._bank.reset_runs(runs, x0)
        self._g[runs] = 0.0

    def _update(self, u, y, t):
        q, ready = self._bank.quadratic(u, y, t)
        self._g = np.where((t > 0)[:, None], np.maximum(0.0, self._g + _log_ratios(q, ready)), self._g)
        return self._g.max(axis=1)


__all__ = ["CUSUMDetector", "ChiSquareDetector", "GLRDelayDetector", "MultipleHypothesisDetector",
           "ShiryaevDelayDetector"]
