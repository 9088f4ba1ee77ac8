"""A learned likelihood-ratio bank: per-delay CUSUMs of Gaussian predictors learned from data.

Per step the detector predicts the observation ``o_t = (y_t - ref, u_{t-1}) / scale`` from the past window
``x_t`` (the ``window`` previous outputs and inputs, exponential averages of both up to ``t - 1``, a
constant; :func:`regressors`) under every hypothesis h: "no attack" (h = 0) and "a delay of d steps
started a steps ago" (d = 1 ... D, a = 0 ... A - 1, and a = A for every older onset). A small MLP ``phi``
extends the window, ``z_t = (x_t, phi(x_t))``, and hypothesis h predicts
``o_t ~ N(W_h^T z_t, S_h)``. Page's CUSUM of each delay's log likelihood ratio to "no attack",

    ``S_d(t) = max(0, S_d(t-1) + log N(o_t; W_{d,a_d} z_t, S_{d,a_d}) - log N(o_t; W_0 z_t, S_0))``,

uses the hypothesis of the age ``a_d`` since its sum last restarted from 0 (the onset it hypothesises). A
second CUSUM per delay, ``S'_d``, uses the older-onset hypothesis ``a = A`` at every step: a delay under way
before the sum could start (from the first step, or held while the evidence comes in bursts) matches it but
none of the young ages, which expect an onset, so ``S_d`` alone would restart from 0 forever (measured: the
stress test's white-box greedy attacker hid a 2 s delay from t = 0 that way). The statistic is
``max_d max(S_d(t), S'_d(t))``, the alarm fires when it reaches the threshold. No plant or driver model:
every ``W_h``, ``S_h`` and ``phi`` is learned from simulated training runs (``python -m
agents.train_learned_bank``; least squares per hypothesis, then the Gaussian likelihood of all of it, kept
only if it beats least squares on held-out runs: the shipped model is the least-squares fit, ``phi``'s
weights in the heads are 0, so its predictors are linear in the window).

**Two loop modes.** Before the cruise controller engages, ``u`` is the human driver's, who sees the true
speed; after, it is the controller's, a function of the delivered (delayed) measurement. A model with a
closed-loop part (``closed_heads`` ...) gives each hypothesis a second, closed-loop predictor and scores the
step by the mixture ``(1 - w) N_open,h(o_t) + w p_closed,h(o_t)`` (``w``: ``config["closed_weight"]``).
In the closed loop the controller sees what the detector sees whatever the delay, so its input has one
predictor for every hypothesis, ``u_{t-1} ~ N(clip(c^T x_t, u_lo, u_hi), s)`` (the input saturates; its
range is learned from the training runs), and only ``y_t`` given ``(x_t, u_{t-1})``,
``N(a_h^T x_t + b_h u_{t-1}, sigma_h^2)``, tells the hypotheses apart. No loop-mode input: the mixture finds
the mode per step.

:func:`reference_statistic` is the readable numpy reference (with :func:`regressors`, the training's
features); :meth:`LearnedBankDetector.update` and :meth:`LearnedBankDetector.run` share one compiled step
(:func:`bank_update`, :func:`bank_kernel`); the tests check them against each other and the reference.
Model files are ``.npz`` (:class:`LearnedBankModel`); the shipped one is :data:`SHIPPED_MODEL`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numba
import numpy as np

from delay_env.plant import PAPER_SPEED, LinearPlant
from detectors.base import (
    DetectionResult,
    Detector,
    Stop,
    as_batch,
    as_step,
    check_n_runs,
    check_threshold,
    stop_arguments,
    stops_at,
)
from detectors.neural import check_training_plant
from detectors.vector_math import add_products

SHIPPED_MODEL = Path(__file__).with_name("models") / "learned_bank.npz"
ARRAY_NAMES = ("heads", "covariances", "w0", "b0", "w1", "b1", "w2", "b2")
#: The closed-loop part (optional: a model without it has the open-loop predictors only).
CLOSED_ARRAY_NAMES = ("closed_heads", "closed_variances", "input_head", "input_variance", "input_bounds")
#: Prior weight of the closed-loop predictors per step when the config names none.
CLOSED_WEIGHT = 0.5


class ClosedLoopPart(NamedTuple):
    """The closed-loop predictors of a model (:meth:`LearnedBankModel.closed_part`)."""

    heads: np.ndarray  # (H, F + 1): a_h, b_h
    variances: np.ndarray  # (H,): sigma_h^2
    input_head: np.ndarray  # (F,): c
    input_variance: float  # s
    input_bounds: np.ndarray  # (2,): u_lo, u_hi


@dataclass(frozen=True, eq=False)
class LearnedBankModel:
    """The arrays of a learned bank and its JSON ``config`` (window, taus, max_delay, ages, y_scale,
    u_scale, ref, training command, seeds, cost).

    heads : (1 + D (A + 1), F + K, 2) the predictors' weights, nominal first, then delay d, age a at
        ``1 + (d - 1)(A + 1) + a``; covariances : (same, 2, 2); w0 ... b2 : the MLP ``phi``
        (tanh, tanh, linear; K outputs).
    closed_heads : (1 + D (A + 1), F + 1) the closed loop's ``(a_h, b_h)`` of ``y_t`` given ``(x_t, u_{t-1})``;
        closed_variances : (same,) its ``sigma_h^2``; input_head : (F,) the closed loop's input predictor
        ``c``; input_variance : (1,) its ``s``; input_bounds : (2,) ``(u_lo, u_hi)``. All five or none (open
        loop only).
    """

    heads: np.ndarray
    covariances: np.ndarray
    w0: np.ndarray
    b0: np.ndarray
    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray
    config: dict
    closed_heads: np.ndarray | None = None
    closed_variances: np.ndarray | None = None
    input_head: np.ndarray | None = None
    input_variance: np.ndarray | None = None
    input_bounds: np.ndarray | None = None

    @property
    def window(self) -> int:
        return int(self.config["window"])

    @property
    def taus(self) -> tuple[int, ...]:
        return tuple(int(t) for t in self.config["taus"])

    @property
    def max_delay(self) -> int:
        return int(self.config["max_delay"])

    @property
    def ages(self) -> int:
        return int(self.config["ages"])

    @property
    def n_regressors(self) -> int:
        return 2 * self.window + 2 * len(self.taus) + 1

    def __post_init__(self) -> None:
        hypotheses = 1 + self.max_delay * (self.ages + 1)
        width = self.n_regressors + self.w2.shape[0]
        if self.heads.shape != (hypotheses, width, 2):
            raise ValueError(f"heads must have shape {(hypotheses, width, 2)}, got {self.heads.shape}")
        if self.covariances.shape != (hypotheses, 2, 2):
            raise ValueError(f"covariances must have shape {(hypotheses, 2, 2)}, got {self.covariances.shape}")
        if self.w0.shape[1] != self.n_regressors:
            raise ValueError(f"w0 must read {self.n_regressors} regressors, got shape {self.w0.shape}")
        for name in ARRAY_NAMES:
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"model array {name} has non-finite entries")
        if np.any(np.linalg.eigvalsh(self.covariances) <= 0):
            raise ValueError("every covariance must be positive definite")
        closed = [getattr(self, name) is not None for name in CLOSED_ARRAY_NAMES]
        if any(closed) and not all(closed):
            raise ValueError(f"give all of {', '.join(CLOSED_ARRAY_NAMES)} or none")
        if not any(closed) and "closed_weight" in self.config:
            raise ValueError("config names a closed_weight but the model has no closed-loop part")
        for name in CLOSED_ARRAY_NAMES if all(closed) else ():
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float))
        if self.has_closed_loop:
            shapes = {"closed_heads": (hypotheses, self.n_regressors + 1), "closed_variances": (hypotheses,),
                      "input_head": (self.n_regressors,), "input_variance": (1,), "input_bounds": (2,)}
            for name, shape in shapes.items():
                value = getattr(self, name)
                if value.shape != shape:
                    raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
                if not np.all(np.isfinite(value)):
                    raise ValueError(f"model array {name} has non-finite entries")
            part = self.closed_part()
            if np.any(part.variances <= 0) or part.input_variance <= 0:
                raise ValueError("closed_variances and input_variance must be > 0")
            if not part.input_bounds[0] < part.input_bounds[1]:
                raise ValueError(f"input_bounds must be increasing, got {part.input_bounds}")
            if not 0.0 < self.closed_weight < 1.0:
                raise ValueError(f"config closed_weight must lie in (0, 1), got {self.closed_weight}")

    @property
    def has_closed_loop(self) -> bool:
        return self.closed_heads is not None

    def closed_part(self) -> ClosedLoopPart:
        """The closed-loop predictors (a ValueError without them)."""
        if (self.closed_heads is None or self.closed_variances is None or self.input_head is None
                or self.input_variance is None or self.input_bounds is None):
            raise ValueError("this model has no closed-loop part")
        return ClosedLoopPart(self.closed_heads, self.closed_variances, self.input_head,
                              float(self.input_variance[0]), self.input_bounds)

    @property
    def closed_weight(self) -> float:
        """Prior weight ``w`` of the closed-loop predictors per step (0 without a closed-loop part)."""
        return float(self.config.get("closed_weight", CLOSED_WEIGHT)) if self.has_closed_loop else 0.0

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        names = ARRAY_NAMES + (CLOSED_ARRAY_NAMES if self.has_closed_loop else ())
        arrays = {name: getattr(self, name).astype(np.float32) for name in names}
        np.savez_compressed(path, config=json.dumps(self.config), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> LearnedBankModel:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no learned-bank model at {path}")
        with np.load(path) as data:
            missing = [name for name in (*ARRAY_NAMES, "config") if name not in data]
            if missing:
                raise ValueError(f"{path} is not a learned-bank model: missing {missing}")
            arrays = {name: data[name].astype(np.float64) for name in ARRAY_NAMES + CLOSED_ARRAY_NAMES
                      if name in data}
            config = json.loads(str(data["config"]))
        return cls(**arrays, config=config)


def _ema_prev(x: np.ndarray, tau: int) -> np.ndarray:
    a = 1.0 - 1.0 / tau
    out = np.empty_like(x)
    acc = np.zeros(x.shape[0])
    for t in range(x.shape[1]):
        out[:, t] = acc
        acc = a * acc + (1 - a) * x[:, t]
    return out


def observations(y: np.ndarray, u: np.ndarray, config: dict) -> np.ndarray:
    """(n, T) outputs and inputs -> (n, T, 2) scaled observations ``(y_t - ref, u_{t-1})`` (u_{-1} = 0)."""
    yc = (y - float(config.get("ref", PAPER_SPEED))) / float(config["y_scale"])
    up = np.concatenate([np.zeros((y.shape[0], 1)), u[:, :-1] / float(config["u_scale"])], axis=1)
    return np.stack([yc, up], axis=2)


def regressors(obs: np.ndarray, config: dict) -> np.ndarray:
    """(n, T, 2) observations -> (n, T, F) past windows: for k = 1 ... window the pair ``o_{t-k}`` (before
    the first step: ``y_0`` and input 0), exponential averages of both up to t - 1 per tau, and 1."""
    n, T, _ = obs.shape
    yc, up = obs[..., 0], obs[..., 1]
    cols = []
    for k in range(1, int(config["window"]) + 1):
        cols.append(np.concatenate([np.repeat(yc[:, :1], min(k, T), axis=1), yc[:, :max(T - k, 0)]], axis=1))
        cols.append(np.concatenate([np.zeros((n, min(k, T))), up[:, :max(T - k, 0)]], axis=1))
    for tau in config["taus"]:
        cols += [_ema_prev(yc, int(tau)), _ema_prev(up, int(tau))]
    cols.append(np.ones((n, T)))
    return np.stack(cols, axis=2)


def phi(model: LearnedBankModel, x: np.ndarray) -> np.ndarray:
    """The MLP's features of regressors ``x`` (..., F) -> (..., K)."""
    h = np.tanh(x @ model.w0.T + model.b0)
    h = np.tanh(h @ model.w1.T + model.b1)
    return h @ model.w2.T + model.b2


def log_densities(model: LearnedBankModel, z: np.ndarray, obs: np.ndarray, heads: np.ndarray) -> np.ndarray:
    """``log N(obs; W_h^T z, S_h)`` for hypothesis indices ``heads`` (broadcast with z's leading axes): the
    open-loop predictors."""
    residual = obs - np.einsum("...f,...fo->...o", z, model.heads[heads])
    inverse = np.linalg.inv(model.covariances[heads])
    quadratic = np.einsum("...o,...op,...p->...", residual, inverse, residual)
    return -0.5 * quadratic - 0.5 * np.linalg.slogdet(model.covariances[heads])[1] - np.log(2 * np.pi)


def _normal_log_density(residual, variance):
    return -0.5 * residual ** 2 / variance - 0.5 * np.log(2 * np.pi * variance)


def closed_log_densities(model: LearnedBankModel, z: np.ndarray, obs: np.ndarray, heads: np.ndarray) -> np.ndarray:
    """``log p_closed,h(obs)``: the closed loop's input density (one for every hypothesis) plus that of ``y``
    given the input, per hypothesis index in ``heads``."""
    part = model.closed_part()
    x = z[..., :model.n_regressors]
    predicted = np.clip(x @ part.input_head, *part.input_bounds)
    u_part = _normal_log_density(obs[..., 1] - predicted, part.input_variance)
    heads_h = part.heads[heads]
    mean = np.einsum("...f,...f->...", x, heads_h[..., :-1]) + heads_h[..., -1] * obs[..., 1]
    return u_part + _normal_log_density(obs[..., 0] - mean, part.variances[heads])


def mixture_log_densities(model: LearnedBankModel, z: np.ndarray, obs: np.ndarray, heads: np.ndarray) -> np.ndarray:
    """``log((1 - w) N_open,h(obs) + w p_closed,h(obs))`` (the open-loop density alone without a closed-loop
    part)."""
    open_loop = log_densities(model, z, obs, heads)
    if not model.has_closed_loop:
        return open_loop
    w = model.closed_weight
    return np.logaddexp(np.log1p(-w) + open_loop, np.log(w) + closed_log_densities(model, z, obs, heads))


def reference_statistic(model: LearnedBankModel, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``max_d max(S_d(t), S'_d(t))`` (n, T) for outputs and inputs (n, T), in numpy: the regressors of the
    training, every hypothesis' mixture density, Page's recursions with the ages and on the older onset. The
    readable reference of the compiled :func:`bank_kernel`."""
    obs = observations(y, u, model.config)
    x = regressors(obs, model.config)
    z = np.concatenate([x, phi(model, x)], axis=2)
    n, T, _ = obs.shape
    sums, ages = np.zeros((n, model.max_delay)), np.zeros((n, model.max_delay), dtype=np.int64)
    older = np.zeros((n, model.max_delay))
    first_heads = 1 + np.arange(model.max_delay) * (model.ages + 1)
    out = np.empty((n, T))
    for t in range(T):
        nominal = mixture_log_densities(model, z[:, t], obs[:, t], np.zeros(n, dtype=np.int64))[:, None]
        delayed = mixture_log_densities(model, z[:, t, None, :], obs[:, t, None, :],
                                        first_heads + np.minimum(ages, model.ages))
        old_onset = mixture_log_densities(model, z[:, t, None, :], obs[:, t, None, :], first_heads + model.ages)
        sums = np.maximum(sums + delayed - nominal, 0.0)
        older = np.maximum(older + old_onset - nominal, 0.0)
        ages = np.where(sums > 0, ages + 1, 0)
        out[:, t] = np.maximum(sums, older).max(axis=1)
    return out


class LearnedBankDetector(Detector):
    """The learned bank as a detector: statistic ``max_d max(S_d(t), S'_d(t))`` (module docstring), alarm when
    it is ``>= threshold``.

    Parameters
    ----------
    model : path of a model file (default the class's shipped model, :data:`SHIPPED_MODEL` here).
    threshold : alarm when the statistic >= threshold, > 0 (a log likelihood ratio; calibrate it).
    plant : the plant of the runs (default: the model's training plant); any other is refused, since the
        bank learned its training plant's loop.
    """

    version = 2  # 2: no BLAS in the compiled step (the same numbers on every CPU)
    shipped_models = (SHIPPED_MODEL,)

    alarm_on_low = False
    stops_early = True

    def __init__(self, model: str | Path | None = None, threshold: float = 15.0,
                 plant: LinearPlant | None = None) -> None:
        self.model_path = Path(model) if model is not None else self.shipped_models[0]
        self.model = LearnedBankModel.load(self.model_path)
        if plant is not None:
            check_training_plant(self.model.config, plant, self.model_path)
        self.threshold = check_threshold(threshold, unit_interval=False)
        if self.threshold <= 0:
            raise ValueError(f"threshold must be > 0, got {threshold}")
        self._kernel_arguments = kernel_arguments(self.model)
        self.n_runs = 0

    def reset(self, n_runs: int, x0=None) -> None:
        self.n_runs = check_n_runs(n_runs)
        m = self.model
        self._history = np.zeros((self.n_runs, m.window, 2))  # o_{t-1} ... o_{t-window}
        self._averages = np.zeros((self.n_runs, len(m.taus), 2))
        self._sums = np.zeros((self.n_runs, 2 * m.max_delay))  # S_d, then S'_d
        self._ages = np.zeros((self.n_runs, m.max_delay), dtype=np.int64)
        self._started = np.zeros(self.n_runs, dtype=bool)

    def reset_runs(self, runs, x0=None) -> None:
        runs = np.asarray(runs)
        for state in (self._history, self._averages, self._sums, self._ages):
            state[runs] = 0
        self._started[runs] = False

    def update(self, u_prev, y_t) -> tuple[np.ndarray, np.ndarray]:
        m = self.model
        y_t = as_step("y_t", y_t, self.n_runs, 1)[:, 0]
        u_prev = np.zeros(self.n_runs) if u_prev is None else as_step("u_prev", u_prev, self.n_runs, 1)[:, 0]
        u_prev = np.where(self._started, u_prev, 0.0)  # u_{-1} = 0
        obs = np.stack([(y_t - float(m.config.get("ref", PAPER_SPEED))) / float(m.config["y_scale"]),
                        u_prev / float(m.config["u_scale"])], axis=1)
        fresh = ~self._started
        self._history[fresh, :, 0] = obs[fresh, None, 0]  # y_{-k} = y_0
        statistic = bank_update(obs, self._history, self._averages, self._sums, self._ages,
                                *self._kernel_arguments)
        self._started[:] = True
        return statistic, self.alarm_from(statistic)

    def run(self, u, y, x0=None, stop: Stop | None = None) -> DetectionResult:
        """Whole runs in the compiled kernel; with ``stop``, each run ends where its reader stops."""
        u, y = as_batch(u, y, n_u=1, n_y=1)
        obs = observations(y[..., 0], u[..., 0], self.model.config)
        statistic = bank_kernel(obs, *stop_arguments(stop, *y.shape[:2]), *self._kernel_arguments)
        self.reset(y.shape[0])  # a later update() starts fresh runs
        return DetectionResult(statistic, self.alarm_from(statistic))

    def __repr__(self) -> str:
        return f"LearnedBankDetector(model={str(self.model_path)!r}, threshold={self.threshold})"


def kernel_arguments(model: LearnedBankModel) -> tuple:
    """The model as the compiled step reads it: decay factors, the MLP (weights transposed) and whether the
    heads use it, the open-loop heads with inverse covariances and log determinants, the closed-loop part
    (zeros without one) with its ``0.5 log(2 pi variance)`` terms, the log weights of the two modes (closed:
    -inf without that part)."""
    decay = np.array([1.0 - 1.0 / tau for tau in model.taus])
    n_h = model.heads.shape[0]
    uses_phi = bool(np.any(model.heads[:, model.n_regressors:] != 0))
    if model.has_closed_loop:
        part, w = model.closed_part(), model.closed_weight
        closed = (part.heads, part.variances, part.input_head, part.input_variance, float(part.input_bounds[0]),
                  float(part.input_bounds[1]), float(np.log1p(-w)), float(np.log(w)))
    else:
        closed = (np.zeros((n_h, model.n_regressors + 1)), np.ones(n_h), np.zeros(model.n_regressors), 1.0, -1.0,
                  1.0, 0.0, -np.inf)
    half_logs = _half_log_2pi(np.append(closed[1], closed[3]))  # the variances' terms, then the input's
    w0, w1, w2 = (np.ascontiguousarray(w.T) for w in (model.w0, model.w1, model.w2))  # :func:`_affine`'s layout
    return (decay, uses_phi, w0, model.b0, w1, model.b1, w2, model.b2, model.heads,
            np.linalg.inv(model.covariances), np.linalg.slogdet(model.covariances)[1], *closed, half_logs,
            model.max_delay, model.ages)


@numba.njit(cache=True)
def _half_log_2pi(variances):  # pragma: no cover - compiled
    """``0.5 log(2 pi v)`` per variance, rounded as the compiled step would compute it."""
    out = np.empty_like(variances)
    for i in range(variances.shape[0]):
        out[i] = 0.5 * np.log(2 * np.pi * variances[i])
    return out


@numba.njit(cache=True)
def bank_update(obs, history, averages, sums, age, decay, uses_phi, w0, b0, w1, b1, w2, b2, heads, inverse, logdet,
                closed_heads, closed_variances, input_head, input_variance, input_lo, input_hi, log_open, log_closed,
                half_logs, max_delay, ages):  # pragma: no cover - compiled
    """One step of every run: scaled observations (n, 2) and the runs' state (history (n, window, 2),
    averages (n, taus, 2), sums (n, 2 D): S_d then S'_d, ages (n, D)), updated in place; returns the statistic
    (n,)."""
    n = obs.shape[0]
    z, scratch, hypotheses, slots = _scratch(heads.shape[1], max_delay)
    out = np.empty(n)
    for i in range(n):
        out[i] = _bank_step(obs[i], history[i], averages[i], sums[i], age[i], z, scratch, hypotheses, slots, decay,
                            uses_phi, w0, b0, w1, b1, w2, b2, heads, inverse, logdet, closed_heads, closed_variances,
                            input_head, input_variance, input_lo, input_hi, log_open, log_closed, half_logs,
                            max_delay, ages)
    return out


@numba.njit(cache=True)
def bank_kernel(obs, stop_level, stop_after, decay, uses_phi, w0, b0, w1, b1, w2, b2, heads, inverse, logdet,
                closed_heads, closed_variances, input_head, input_variance, input_lo, input_hi, log_open, log_closed,
                half_logs, max_delay, ages):  # pragma: no cover - compiled
    """The statistic (n, T) for scaled observations (n, T, 2), run by run (the step of :func:`bank_update`);
    run ``i`` ends at its first step ``t >= stop_after[i]`` whose statistic reaches ``stop_level``, the
    later values that one (:class:`detectors.base.Stop`)."""
    n, T, _ = obs.shape
    window = (w0.shape[0] - 2 * decay.shape[0] - 1) // 2  # w0 transposed: (regressors, hidden)
    z, scratch, hypotheses, slots = _scratch(heads.shape[1], max_delay)
    out = np.empty((n, T))
    for i in range(n):
        history = np.zeros((window, 2))
        history[:, 0] = obs[i, 0, 0]  # y before the first step: y_0
        averages = np.zeros((decay.shape[0], 2))
        sums = np.zeros(2 * max_delay)
        age = np.zeros(max_delay, dtype=np.int64)
        for t in range(T):
            out[i, t] = _bank_step(obs[i, t], history, averages, sums, age, z, scratch, hypotheses, slots, decay,
                                   uses_phi, w0, b0, w1, b1, w2, b2, heads, inverse, logdet, closed_heads,
                                   closed_variances, input_head, input_variance, input_lo, input_hi, log_open,
                                   log_closed, half_logs, max_delay, ages)
            if stops_at(out[i], t, stop_after[i], stop_level):
                break
    return out


@numba.njit(cache=True)
def _scratch(n_features, max_delay):  # pragma: no cover - compiled
    """The step's work arrays: features, per listed hypothesis the residuals and closed-loop mean (3, 1 + 2 D),
    the hypotheses' indices, and per delay the entry of its current-age hypothesis."""
    n = 1 + 2 * max_delay
    return (np.empty(n_features), np.empty((3, n)), np.empty(n, dtype=np.int64),
            np.empty(max_delay, dtype=np.int64))


@numba.njit(cache=True)
def _residuals(o, z, n_features, heads, hypotheses, m, r0, r1):  # pragma: no cover - compiled
    """``r_c[j] = o_c - sum_f z_f heads[h_j, f, c]``, each sum in the order of the features (as the reference);
    four hypotheses at a time, their eight sums in registers."""
    j = 0
    while j + 4 <= m:
        h0, h1, h2, h3 = hypotheses[j], hypotheses[j + 1], hypotheses[j + 2], hypotheses[j + 3]
        a0 = b0 = c0 = d0 = o[0]
        a1 = b1 = c1 = d1 = o[1]
        for f in range(n_features):
            zf = z[f]
            a0 -= zf * heads[h0, f, 0]
            a1 -= zf * heads[h0, f, 1]
            b0 -= zf * heads[h1, f, 0]
            b1 -= zf * heads[h1, f, 1]
            c0 -= zf * heads[h2, f, 0]
            c1 -= zf * heads[h2, f, 1]
            d0 -= zf * heads[h3, f, 0]
            d1 -= zf * heads[h3, f, 1]
        r0[j], r1[j], r0[j + 1], r1[j + 1] = a0, a1, b0, b1
        r0[j + 2], r1[j + 2], r0[j + 3], r1[j + 3] = c0, c1, d0, d1
        j += 4
    for k in range(j, m):
        h, a0, a1 = hypotheses[k], o[0], o[1]
        for f in range(n_features):
            a0 -= z[f] * heads[h, f, 0]
            a1 -= z[f] * heads[h, f, 1]
        r0[k], r1[k] = a0, a1


@numba.njit(cache=True)
def _closed_means(o, z, n_x, closed_heads, hypotheses, m, mean):  # pragma: no cover - compiled
    """The closed loop's mean per hypothesis, ``heads[h_j, n_x] o_1 + sum_f z_f heads[h_j, f]`` in the
    reference's order; eight hypotheses at a time."""
    j = 0
    while j + 8 <= m:
        h = hypotheses[j:j + 8]
        s0, s1, s2, s3 = (closed_heads[h[0], n_x] * o[1], closed_heads[h[1], n_x] * o[1],
                          closed_heads[h[2], n_x] * o[1], closed_heads[h[3], n_x] * o[1])
        s4, s5, s6, s7 = (closed_heads[h[4], n_x] * o[1], closed_heads[h[5], n_x] * o[1],
                          closed_heads[h[6], n_x] * o[1], closed_heads[h[7], n_x] * o[1])
        for f in range(n_x):
            zf = z[f]
            s0 += zf * closed_heads[h[0], f]
            s1 += zf * closed_heads[h[1], f]
            s2 += zf * closed_heads[h[2], f]
            s3 += zf * closed_heads[h[3], f]
            s4 += zf * closed_heads[h[4], f]
            s5 += zf * closed_heads[h[5], f]
            s6 += zf * closed_heads[h[6], f]
            s7 += zf * closed_heads[h[7], f]
        mean[j], mean[j + 1], mean[j + 2], mean[j + 3] = s0, s1, s2, s3
        mean[j + 4], mean[j + 5], mean[j + 6], mean[j + 7] = s4, s5, s6, s7
        j += 8
    for k in range(j, m):
        h0 = hypotheses[k]
        s0 = closed_heads[h0, n_x] * o[1]
        for f in range(n_x):
            s0 += z[f] * closed_heads[h0, f]
        mean[k] = s0


@numba.njit(cache=True)
def _dot(a, x, n):  # pragma: no cover - compiled
    """``a[:n] @ x[:n]`` summed in order: a plain loop, not numba's ``@`` (a BLAS call, whose summation order
    is the CPU kernel's), so the numbers are the same on every machine."""
    total = 0.0
    for f in range(n):
        total += a[f] * x[f]
    return total


@numba.njit(cache=True)
def _affine(w_t, x, b):  # pragma: no cover - compiled
    """``x[:n] @ w_t + b`` for transposed weights ``w_t`` (n, m): every output's sum in the order of ``x``, as
    :func:`_dot` would sum it, the outputs side by side (a loop the compiler vectorises)."""
    out = np.zeros(w_t.shape[1])
    add_products(out, x, w_t.shape[0], w_t)  # detectors.vector_math: four inputs per pass, each sum in order
    for j in range(out.shape[0]):
        out[j] += b[j]
    return out


@numba.njit(cache=True)
def _log_one_plus_exp(x):  # pragma: no cover - compiled
    """``log(1 + exp(x))`` for ``x <= 0``: exactly 0 below -40, where ``exp(x) < 2^-57`` vanishes beside 1 and
    the log of 1 is 0 (the bits of computing it, without the two calls; the mixture's modes mostly differ
    that much)."""
    return 0.0 if x < -40.0 else np.log(1.0 + np.exp(x))


@numba.njit(cache=True)
def _bank_step(o, history, averages, sums, age, z, scratch, hypotheses, slots, decay, uses_phi, w0, b0, w1, b1, w2,
               b2, heads, inverse, logdet, closed_heads, closed_variances, input_head, input_variance, input_lo,
               input_hi, log_open, log_closed, half_logs, max_delay, ages):  # pragma: no cover - compiled
    """One run's step: the regressors, the MLP (if the heads use it), the mixture densities of the hypotheses
    in use (no attack; per delay the older onset and, while younger, its current age) and Page's recursions.
    Every hypothesis' sums run over the features in the reference's order (:func:`_residuals`,
    :func:`_closed_means`), a few hypotheses at a time so that their sums proceed together."""
    window, n_taus = history.shape[0], decay.shape[0]
    n_x = 2 * window + 2 * n_taus + 1
    for k in range(window):
        z[2 * k], z[2 * k + 1] = history[k, 0], history[k, 1]
    for j in range(n_taus):
        z[2 * window + 2 * j], z[2 * window + 2 * j + 1] = averages[j, 0], averages[j, 1]
    z[n_x - 1] = 1.0
    n_features = n_x
    if uses_phi:
        h0 = np.tanh(_affine(w0, z, b0))
        h1 = np.tanh(_affine(w1, h0, b1))
        z[n_x:] = _affine(w2, h1, b2)
        n_features = z.shape[0]
    m = 1
    hypotheses[0] = 0
    for d in range(max_delay):
        old = 1 + d * (ages + 1) + ages  # the older-onset hypothesis of delay d
        hypotheses[m] = old
        slots[d] = m
        m += 1
        if age[d] < ages:
            hypotheses[m] = old - ages + age[d]
            slots[d] = m
            m += 1
    r0, r1, mean = scratch[0], scratch[1], scratch[2]
    closed = log_closed != -np.inf
    _residuals(o, z, n_features, heads, hypotheses, m, r0, r1)
    if closed:
        _closed_means(o, z, n_x, closed_heads, hypotheses, m, mean)
    closed_input = 0.0  # the closed loop's input density, one for every hypothesis
    if closed:
        predicted = min(max(_dot(input_head, z, n_x), input_lo), input_hi)
        residual = o[1] - predicted
        closed_input = log_closed + (-0.5 * residual * residual / input_variance - half_logs[-1])
    for j in range(m):  # r0 now holds the hypothesis' log density
        h, e0, e1 = hypotheses[j], r0[j], r1[j]
        quadratic = e0 * e0 * inverse[h, 0, 0] + 2 * e0 * e1 * inverse[h, 0, 1] + e1 * e1 * inverse[h, 1, 1]
        open_loop = log_open + (-0.5 * quadratic - 0.5 * logdet[h] - np.log(2 * np.pi))
        if closed:
            residual = o[0] - mean[j]
            closed_loop = closed_input + (-0.5 * residual * residual / closed_variances[h] - half_logs[h])
            if closed_loop > open_loop:  # log(exp(a) + exp(b)) with one exp: exp(0) = 1
                open_loop = closed_loop + _log_one_plus_exp(open_loop - closed_loop)
            else:
                open_loop = open_loop + _log_one_plus_exp(closed_loop - open_loop)
        r0[j] = open_loop
    nominal = r0[0]
    best = 0.0
    for d in range(max_delay):
        older = r0[slots[d] if age[d] >= ages else slots[d] - 1] - nominal
        current = r0[slots[d]] - nominal
        sums[d] = max(sums[d] + current, 0.0)
        sums[max_delay + d] = max(sums[max_delay + d] + older, 0.0)
        age[d] = age[d] + 1 if sums[d] > 0 else 0
        best = max(best, sums[d], sums[max_delay + d])
    for j in range(n_taus):
        for c in range(2):
            averages[j, c] = decay[j] * averages[j, c] + (1 - decay[j]) * o[c]
    for k in range(window - 1, 0, -1):
        history[k, 0], history[k, 1] = history[k - 1, 0], history[k - 1, 1]
    history[0, 0], history[0, 1] = o[0], o[1]
    return best
