"""The paper's detector: an IMM filter whose modes are delay hypotheses (Algorithm 1, Sec. III-V).

Time convention (``docs/design.md``): estimation is delayed by N = ``max_delay`` steps. At step t the
filter estimates ``x_{t~}``, ``t~ = t - N``, and mode i's Kalman filter receives ``y_{t~ + i}`` and
``u_{t~ - 1}``. The first IMM update is at ``t = N + 1``; until then the statistic is the prior ``pi0``.
The statistic is ``pi^0_t``, the posterior probability of "no delay"; the alarm fires when it is
``<= threshold``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from delay_env import paper
from delay_env.plant import LinearPlant, as_state
from delay_env.validation import check_memory, integer, non_finite_at
from detectors import imm_numba, imm_numba_nd, kalman
from detectors.base import DetectionResult, Detector, as_batch, as_step, check_n_runs, check_threshold, shift_inputs
from detectors.buffer import DelayBuffer
from detectors.imm_core import ModeModels, ParsimoniousMixing, imm_step
from detectors.kalman import least_squares_state
from detectors.markov import (
    check_p1_pi0,
    check_transition_matrix,
    p0_from_p1,
    parsimonious_prior,
    parsimonious_transition_matrix,
)

COVARIANCES = ("stationary", "time_varying")
MIXINGS = ("auto", "structured", "general")
BACKENDS = ("auto", "numba", "numpy")


@dataclass(frozen=True, eq=False)
class IMMResult(DetectionResult):
    """:class:`DetectionResult` plus ``log_statistic`` (n_runs, T), ``log pi^0_t`` (never underflows)."""

    log_statistic: np.ndarray | None = None


class IMMDelayDetector(Detector):
    """IMM delay detector of Eriksson et al. (Algorithm 1) with the parsimonious Markov model.

    Parameters
    ----------
    plant : the known plant (any dimensions).
    max_delay : N, the largest delay hypothesis in steps (modes 0 ... N); >= 1. Paper: 10. A value whose
        (N+1) x (N+1) transition matrix or per-run state does not fit in this machine's memory raises
        ValueError before anything is allocated.
    p1 : P(no delay | some delay) of the parsimonious model, in (0, 1]. Paper: 0.99.
    pi0 : prior and stationary probability of the nominal mode, in (0, 1). Paper: 0.9.
    threshold : xi, alarm when ``pi^0_t <= xi``; in (0, 1). Paper: 0.4.
    transition : optional (N+1, N+1) row-stochastic matrix replacing the parsimonious one
        (``T[j, i] = P(i | j)``); then ``p1`` is unused and mixing costs O(N^2) per step.
    prior : optional prior over the N + 1 modes; default ``[pi0, (1 - pi0)/N, ...]``.
    covariance : "stationary" (the paper: stationary gain from the DARE, shared by all modes) or
        "time_varying" (per-mode covariances propagated and mixed as in Step 2).
    spread_of_means : add the spread-of-means term to the covariance mixing (standard IMM; the paper's
        Step 2 omits it). Only matters for ``covariance="time_varying"``.
    P0 : covariance of ``x0`` for "time_varying"; default the stationary filtered covariance.
    mixing : "auto" (structured O(N) mixing for the parsimonious matrix, general otherwise),
        "structured" or "general" (O(N^2), any matrix).
    backend : "auto" (compiled kernel with stationary covariance for plants up to n_x = 6, n_y = n_u = 4 --
        :mod:`detectors.imm_numba` for scalar ones, :mod:`detectors.imm_numba_nd` otherwise --, numpy otherwise),
        "numba" or "numpy" (readable reference).
    """

    version = 1

    alarm_on_low = True

    def __init__(
        self,
        plant: LinearPlant,
        max_delay: int = paper.MAX_DELAY,
        p1: float = paper.P1,
        pi0: float = paper.PI0,
        threshold: float = paper.THRESHOLD,
        *,
        transition=None,
        prior=None,
        covariance: str = "stationary",
        spread_of_means: bool = False,
        P0=None,
        mixing: str = "auto",
        backend: str = "auto",
    ) -> None:
        if not isinstance(plant, LinearPlant):
            raise ValueError(f"plant must be a LinearPlant, got {plant!r}")
        self.plant = plant
        self.max_delay = integer("max_delay", max_delay, minimum=1)
        self.n_modes = self.max_delay + 1
        # the transition matrix alone is (N+1)^2 floats: refuse before allocating it
        check_memory(f"max_delay={self.max_delay}", 8.0 * self.n_modes**2,
                     detail=f"its {self.n_modes} x {self.n_modes} transition matrix", hint="choose a smaller max_delay")
        self.threshold = check_threshold(threshold, unit_interval=True)
        self.p1, self.pi0 = check_p1_pi0(p1, pi0)
        self.p0 = p0_from_p1(self.p1, self.pi0)
        for name, value, allowed in (("covariance", covariance, COVARIANCES), ("mixing", mixing, MIXINGS),
                                     ("backend", backend, BACKENDS)):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        if transition is None:
            self.transition = parsimonious_transition_matrix(self.max_delay, self.p1, self.pi0)
        else:
            self.transition = check_transition_matrix(transition, self.n_modes)
        if mixing == "structured" and transition is not None:
            raise ValueError("mixing='structured' needs the parsimonious matrix (transition=None)")
        self.structured = transition is None and mixing != "general"
        if prior is None:
            self.prior = parsimonious_prior(self.max_delay, self.pi0)
        else:
            self.prior = np.array(prior, dtype=float)
            if (self.prior.shape != (self.n_modes,) or not np.all(np.isfinite(self.prior))
                    or np.any(self.prior < 0) or not np.isclose(self.prior.sum(), 1.0, rtol=0, atol=1e-9)):
                raise ValueError(f"prior must be {self.n_modes} non-negative probabilities summing to 1, got {prior!r}")
        self.initial_statistic = float(self.prior[0])
        self.covariance = covariance
        self.spread_of_means = bool(spread_of_means)
        self.kalman = kalman.stationary_kalman(plant)
        if P0 is None:
            self.P0 = self.kalman.P_filt
        else:
            self.P0 = np.array(P0, dtype=float)
            if self.P0.shape != (plant.n_x, plant.n_x) or not np.all(np.isfinite(self.P0)):
                raise ValueError(f"P0 must be a finite {plant.n_x}x{plant.n_x} matrix, got {P0!r}")
        scalar = plant.n_x == plant.n_u == plant.n_y == 1
        compiled_ok = covariance == "stationary" and (scalar or imm_numba_nd.fits(plant.n_x, plant.n_y, plant.n_u))
        if backend == "numba" and not compiled_ok:
            raise ValueError(f"backend='numba' needs covariance='stationary' and n_x <= {imm_numba_nd.MAX_X}, n_y <= "
                             f"{imm_numba_nd.MAX_Y}, n_u <= {imm_numba_nd.MAX_U}; got covariance={covariance!r}, "
                             f"n_x={plant.n_x}, n_y={plant.n_y}, n_u={plant.n_u}")
        self.backend = "numba" if (backend == "numba" or (backend == "auto" and compiled_ok)) else "numpy"
        #: the compiled kernel for vector plants (:mod:`detectors.imm_numba_nd`) instead of the scalar one
        self._nd = self.backend == "numba" and not scalar
        self._models = ModeModels(plant.A, plant.B, plant.C, plant.Q, plant.R)
        self._structure = ParsimoniousMixing(self.p0, self.p1, self.max_delay) if self.structured else None
        if self._nd:
            self._mats = kalman.kernel_matrices(plant, self.kalman)
        elif self.backend == "numba":
            k = self.kalman
            self._par = imm_numba.pack_params(plant.A[0, 0], plant.B[0, 0], plant.C[0, 0], k.K[0, 0],
                                              k.S_inv[0, 0], self.p0, self.p1)
        check_memory(f"max_delay={self.max_delay}", self._bytes_per_run(),
                     detail="the state of a single run", hint="choose a smaller max_delay")
        self._n_runs = 0

    def _bytes_per_run(self) -> float:
        """Memory of one run's state and step temporaries, in bytes (an upper estimate)."""
        M, p = self.n_modes, self.plant
        if self._nd:
            return 8.0 * (imm_numba_nd.state_width(self.max_delay, p.n_x, p.n_y, p.n_u) + M * (1 + p.n_x) + 24)
        if self.backend == "numba":
            return 8.0 * (imm_numba.state_width(self.max_delay) + 2 * M + 4)
        per_mode = p.n_y + p.n_u + p.n_x + p.n_x**2 + 1
        general = 0 if self.structured else M * (3 + (2 * p.n_x**2 if self.spread_of_means else 0))
        return 8.0 * 8 * M * (per_mode + general)  # state plus up to ~8 step temporaries of its size

    def __repr__(self) -> str:
        return (f"IMMDelayDetector(max_delay={self.max_delay}, p1={self.p1}, pi0={self.pi0}, "
                f"threshold={self.threshold}, covariance={self.covariance!r}, backend={self.backend!r})")

    # ------------------------------------------------------------------------------------------ streaming
    def reset(self, n_runs: int, x0=None) -> None:
        """Start ``n_runs`` runs; ``x0`` estimates ``x_0`` (default: least squares from ``y_0``)."""
        n = check_n_runs(n_runs)
        check_memory(f"n_runs={n} with max_delay={self.max_delay}", n * self._bytes_per_run(),
                     detail="the runs' filter states", hint="split the runs into batches")
        self._n_runs = n
        self._time = np.zeros(n, dtype=np.int64)
        if self._nd:
            p = self.plant
            self._state = np.zeros((n, imm_numba_nd.state_width(self.max_delay, p.n_x, p.n_y, p.n_u)))
            self._out = np.empty(n)
            self._log_out = np.empty(n)
        elif self.backend == "numba":
            self._state = np.zeros((n, imm_numba.state_width(self.max_delay)))
            self._scratch = np.empty(2 * self.n_modes)
            self._out = np.empty(n)
            self._log_out = np.empty(n)
        else:
            n_x = self.plant.n_x
            self._buffer = DelayBuffer(n, self.max_delay, self.plant.n_u, self.plant.n_y)
            self._x0 = np.full((n, n_x), np.nan)
            self._x = np.zeros((n, self.n_modes, n_x))
            self._P = None if self.covariance == "stationary" else np.zeros((n, self.n_modes, n_x, n_x))
            self._log_pi = np.zeros((n, self.n_modes))
        self.reset_runs(np.ones(n, dtype=bool), x0)

    def reset_runs(self, runs, x0=None) -> None:
        """Restart the runs selected by ``runs`` (bool mask or indices); ``x0`` one estimate per selected run."""
        if self._n_runs == 0:
            raise ValueError("call reset(n_runs) before reset_runs()")
        runs = np.flatnonzero(np.asarray(runs)) if np.asarray(runs).dtype == bool else np.asarray(runs, dtype=int)
        x0 = None if x0 is None else as_state("x0", x0, runs.size, self.plant.n_x)
        self._time[runs] = 0
        if self._nd:
            imm_numba_nd.init_rows(self._state, runs, self.max_delay, self.plant.n_x, x0, self.prior)
            return
        if self.backend == "numba":
            imm_numba.init_rows(self._state, runs, self.max_delay, x0, self.prior)
            return
        self._buffer.reset_runs(runs)
        self._x0[runs] = np.nan if x0 is None else x0
        with np.errstate(divide="ignore"):
            self._log_pi[runs] = np.log(self.prior)
        if self._P is not None:
            self._P[runs] = self.P0

    def update(self, u_prev, y_t) -> tuple[np.ndarray, np.ndarray]:
        """Consume ``u_{t-1}`` (ignored, may be None, at t = 0) and ``y_t``; return ``(pi^0_t, alarm)``."""
        if self._n_runs == 0:
            raise ValueError("call reset(n_runs) before update()")
        if self._nd:
            statistic = self._nd_update(u_prev, y_t)
            bad = not np.isfinite(statistic).all()
        elif self.backend == "numba":
            statistic = self._numba_update(u_prev, y_t)
            # one run: a scalar test (the streaming step costs a few microseconds)
            bad = not math.isfinite(statistic[0]) if statistic.size == 1 else not np.isfinite(statistic).all()
        else:
            with np.errstate(invalid="ignore", over="ignore"):  # reported below, naming run and time
                statistic = np.exp(self._numpy_update(u_prev, y_t))
            bad = not np.isfinite(statistic).all()
        if bad:
            run = int(np.flatnonzero(~np.isfinite(statistic))[0])
            y = np.asarray(y_t, dtype=float).reshape(self._n_runs, -1)[run]
            raise _overflow_error(statistic[run], run, int(self._time[run]) - 1, float(np.abs(y).max()))
        return statistic, statistic <= self.threshold

    def _numba_update(self, u_prev, y_t) -> np.ndarray:
        n = self._n_runs
        y = _run_vector("y_t", y_t, n)
        if u_prev is None:
            if self._time.any():
                raise ValueError(f"u_prev is required at t={int(self._time.max())} > 0")
            u = y
        else:
            u = _run_vector("u_prev", u_prev, n)
        kernel = imm_numba.run_stream_parallel if n >= imm_numba.PARALLEL_RUNS else imm_numba.run_stream
        bad = kernel(self._state, self._time, u, y, self._par, self.transition, self.structured, self.max_delay,
                     self._scratch, self._log_out, self._out)
        if bad >= 0:
            name, value = ("y_t", y[bad]) if not np.isfinite(y[bad]) else ("u_prev", u[bad])
            raise ValueError(f"{name} contains {value} at run {bad}, time {self._time[bad]}")
        return self._out.copy()

    def _nd_update(self, u_prev, y_t) -> np.ndarray:
        n, p = self._n_runs, self.plant
        y = np.ascontiguousarray(as_step("y_t", y_t, n, p.n_y), dtype=float)
        if u_prev is None:
            if self._time.any():
                raise ValueError(f"u_prev is required at t={int(self._time.max())} > 0")
            u = np.zeros((n, p.n_u))
        else:
            u = np.ascontiguousarray(as_step("u_prev", u_prev, n, p.n_u), dtype=float)
        bad = imm_numba_nd.run_stream(self._state, self._time, u, y, *self._mats, self.p0, self.p1, self.transition,
                                      self.structured, self.max_delay, self._log_out, self._out)
        if bad >= 0:
            name, value = ("y_t", y[bad]) if not np.isfinite(y[bad]).all() else ("u_prev", u[bad])
            raise ValueError(f"{name} contains {value.tolist()} at run {bad}, time {self._time[bad]}")
        return self._out.copy()

    def _numpy_update(self, u_prev, y_t) -> np.ndarray:
        routed = self._buffer.push(u_prev, y_t)
        self._time = self._buffer.t
        if routed.fresh.any():
            fresh = routed.fresh
            x0 = self._x0[fresh]
            missing = np.isnan(x0).any(axis=1)
            x0[missing] = least_squares_state(self.plant, routed.y[fresh][missing])
            self._x[fresh] = x0[:, None, :]
        if routed.ready.any():
            x, P, log_pi, _ = imm_step(
                self._x, self._P, self._log_pi, routed.z, routed.u, self._models, T=self.transition,
                structure=self._structure, stationary=self.kalman if self.covariance == "stationary" else None,
                spread_of_means=self.spread_of_means,
            )
            ready = routed.ready
            if ready.all():
                self._x, self._P, self._log_pi = x, P, log_pi
            else:
                self._x[ready], self._log_pi[ready] = x[ready], log_pi[ready]
                if P is not None and self._P is not None:
                    self._P[ready] = P[ready]
        return self._log_pi[:, 0].copy()

    @property
    def mode_probabilities(self) -> np.ndarray:
        """Current posterior over modes, (n_runs, N + 1)."""
        if self._nd:
            start = self.n_modes * self.plant.n_x
            return np.exp(self._state[:, start : start + self.n_modes])
        if self.backend == "numba":
            return np.exp(self._state[:, self.n_modes : 2 * self.n_modes])
        return np.exp(self._log_pi)

    # ------------------------------------------------------------------------------------------ batch
    def run(self, u, y, x0=None) -> IMMResult:
        """Batch over runs and time; the same numbers as streaming ``update``.

        ``u``, ``y`` are (n_runs, T) for a scalar plant or (n_runs, T, dim); NaN/inf raise ValueError
        naming the run and time index, and so does finite input so large that the filter overflows (e.g.
        ``y * 1e155``: squared innovations beyond 1.8e308). T = 0 gives an empty result shaped (n_runs, 0).
        """
        if self.backend == "numba" and not self._nd:
            u, y = _as_scalar_series("u", u), _as_scalar_series("y", y)
        else:
            u, y = as_batch(u, y, n_u=self.plant.n_u, n_y=self.plant.n_y)
        if u.shape[:2] != y.shape[:2]:
            raise ValueError(f"u and y must share (n_runs, T), got u {u.shape} and y {y.shape}")
        self.reset(y.shape[0], x0)
        log_stat, statistic = self._step_many(shift_inputs(u), y)
        return IMMResult(statistic, statistic <= self.threshold, log_stat)

    def step_many(self, u_prev, y) -> np.ndarray:
        return self._step_many(u_prev, y)[1]

    def _step_many(self, u_prev, y) -> tuple[np.ndarray, np.ndarray]:
        """``(log pi^0, pi^0)`` over the next steps."""
        if self._n_runs == 0:
            raise ValueError("call reset(n_runs) before stepping")
        if self._nd:
            return self._nd_step_many(u_prev, y)
        if self.backend != "numba":
            u_prev, y = as_batch(u_prev, y, n_u=self.plant.n_u, n_y=self.plant.n_y)
            if y.shape[0] != self._n_runs:
                raise ValueError(f"y has {y.shape[0]} runs, the detector was reset for {self._n_runs}")
            log_stat = np.empty(y.shape[:2])
            t_before = self._time.copy()
            with np.errstate(invalid="ignore", over="ignore"):  # reported below, naming run and time
                for k in range(y.shape[1]):
                    log_stat[:, k] = self._numpy_update(u_prev[:, k], y[:, k])
                statistic = np.exp(log_stat)
            _check_statistic(statistic, t_before, y)
            return log_stat, statistic
        u_prev, y = _as_scalar_series("u", u_prev), _as_scalar_series("y", y)
        if u_prev.shape != y.shape or y.shape[0] != self._n_runs:
            raise ValueError(f"u and y must be ({self._n_runs}, n), got u {u_prev.shape} and y {y.shape}")
        n_runs, n_steps = y.shape
        log_stat = np.empty((n_runs, n_steps))
        statistic = np.empty((n_runs, n_steps))
        bad = np.full(n_runs, -1, dtype=np.int64)
        t_before = self._time.copy()
        imm_numba.run_batch(self._state, self._time, u_prev, y, self._par, self.transition, self.structured,
                            self.max_delay, log_stat, statistic, bad)
        if (bad >= 0).any():
            run = int(np.flatnonzero(bad >= 0)[0])
            k = int(bad[run])
            name, value = ("y", y[run, k]) if not np.isfinite(y[run, k]) else ("u", u_prev[run, k])
            t = int(t_before[run]) + k
            raise ValueError(f"{name} contains {value} at run {run}, time {t if name == 'y' else t - 1}")
        _check_statistic(statistic, t_before, y)
        return log_stat, statistic


    def _nd_step_many(self, u_prev, y) -> tuple[np.ndarray, np.ndarray]:
        u_prev, y = as_batch(u_prev, y, n_u=self.plant.n_u, n_y=self.plant.n_y)
        if y.shape[0] != self._n_runs:
            raise ValueError(f"y has {y.shape[0]} runs, the detector was reset for {self._n_runs}")
        u_prev, y = np.ascontiguousarray(u_prev, dtype=float), np.ascontiguousarray(y, dtype=float)
        n_runs, n_steps = y.shape[:2]
        log_stat = np.empty((n_runs, n_steps))
        statistic = np.empty((n_runs, n_steps))
        bad = np.full(n_runs, -1, dtype=np.int64)
        t_before = self._time.copy()
        finite = bool(np.isfinite(y).all() and np.isfinite(u_prev[:, 1:] if (t_before == 0).all() else u_prev).all())
        imm_numba_nd.run_batch(self._state, self._time, u_prev, y, *self._mats, self.p0, self.p1, self.transition,
                               self.structured, self.max_delay, log_stat, statistic, bad, not finite)
        if (bad >= 0).any():
            run = int(np.flatnonzero(bad >= 0)[0])
            k = int(bad[run])
            name, value = ("y", y[run, k]) if not np.isfinite(y[run, k]).all() else ("u", u_prev[run, k])
            t = int(t_before[run]) + k
            raise ValueError(f"{name} contains {value.tolist()} at run {run}, time {t if name == 'y' else t - 1}")
        _check_statistic(statistic, t_before, y)
        return log_stat, statistic


def _overflow_error(value: float, run: int, t: int, y_scale: float) -> ValueError:
    return ValueError(f"IMMDelayDetector statistic is {value} at run {run}, time {t} although the input is finite: "
                      f"the filter overflowed (|y| up to {y_scale:.3g}; squared innovations exceed 1.8e308); "
                      "rescale u and y (other units)")


def _check_statistic(statistic: np.ndarray, t_before: np.ndarray, y: np.ndarray) -> None:
    """Raise naming run and time if a batch of statistics (n_runs, n) holds NaN/inf (one sum if not)."""
    where = non_finite_at(statistic)
    if where is not None:
        run, k = where
        scale = float(np.abs(y[run, : k + 1]).max())
        raise _overflow_error(statistic[run, k], run, int(t_before[run]) + k, scale)


def _run_vector(name: str, value, n: int) -> np.ndarray:
    """One value per run as a contiguous float64 (n,) array (one layout: one compiled streaming kernel); the
    common case (already such an array) costs nothing."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.size == n and value.ndim <= 2:
        return np.ascontiguousarray(value.reshape(n))
    if np.size(value) == n:
        return np.ascontiguousarray(np.asarray(value, dtype=float).reshape(n))
    return np.ascontiguousarray(as_step(name, value, n, 1)[:, 0])


def _as_scalar_series(name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim != 2:
        raise ValueError(f"{name} must be shaped (n_runs, T) or (n_runs, T, 1), got {array.shape}")
    return np.ascontiguousarray(array)


__all__ = ["IMMDelayDetector", "IMMResult"]
