"""A learned likelihood-ratio bank: per-delay CUSUMs of Gaussian predictors learned from data.

Per step the detector predicts the observation ``o_t = (y_t - ref, u_{t-1}) / scale`` from the past window
``x_t`` (the ``window`` previous outputs and inputs, exponential averages of both up to ``t - 1``, a
constant; :func:`regressors`) under every hypothesis h: "no attack" (h = 0) and "a delay of d steps
started a steps ago" (d = 1 ... D, a = 0 ... A - 1, and a = A for every older onset). A small MLP ``phi``
extends the window, ``z_t = (x_t, phi(x_t))``, and hypothesis h predicts
``o_t ~ N(W_h^T z_t, S_h)``. Page's CUSUM of each delay's log likelihood ratio to "no attack",

    ``S_d(t) = max(0, S_d(t-1) + log N(o_t; W_{d,a_d} z_t, S_{d,a_d}) - log N(o_t; W_0 z_t, S_0))``,

uses the hypothesis of the age ``a_d`` since its sum last restarted from 0 (the onset it hypothesises); the
statistic is ``max_d S_d(t)``, the alarm fires when it reaches the threshold. No plant or driver model:
every ``W_h``, ``S_h`` and ``phi`` is learned from simulated training runs (``python -m
agents.train_learned_bank``; least squares per hypothesis, then the Gaussian likelihood of all of it, kept
only if it beats least squares on held-out runs: the shipped model is the least-squares fit, ``phi``'s
weights in the heads are 0, so its predictors are linear in the window).

:meth:`LearnedBankDetector.update` is the readable numpy reference (with :func:`regressors`, the training's
features), :meth:`LearnedBankDetector.run` the compiled kernel (:func:`bank_kernel`); the tests check them
against each other. Model files are ``.npz``
(:class:`LearnedBankModel`); the shipped one is :data:`SHIPPED_MODEL`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from delay_env.plant import PAPER_SPEED, LinearPlant
from detectors.base import DetectionResult, Detector, as_batch, as_step, check_n_runs, check_threshold
from detectors.neural import check_training_plant

SHIPPED_MODEL = Path(__file__).with_name("models") / "learned_bank.npz"
ARRAY_NAMES = ("heads", "covariances", "w0", "b0", "w1", "b1", "w2", "b2")


@dataclass(frozen=True, eq=False)
class LearnedBankModel:
    """The arrays of a learned bank and its JSON ``config`` (window, taus, max_delay, ages, y_scale,
    u_scale, ref, training command, seeds, cost).

    heads : (1 + D (A + 1), F + K, 2) the predictors' weights, nominal first, then delay d, age a at
        ``1 + (d - 1)(A + 1) + a``; covariances : (same, 2, 2); w0 ... b2 : the MLP ``phi``
        (tanh, tanh, linear; K outputs).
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

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {name: getattr(self, name).astype(np.float32) for name in ARRAY_NAMES}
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
            arrays = {name: data[name].astype(np.float64) for name in ARRAY_NAMES}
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
    """``log N(obs; W_h^T z, S_h)`` for hypothesis indices ``heads`` (broadcast with z's leading axes)."""
    residual = obs - np.einsum("...f,...fo->...o", z, model.heads[heads])
    inverse = np.linalg.inv(model.covariances[heads])
    quadratic = np.einsum("...o,...op,...p->...", residual, inverse, residual)
    return -0.5 * quadratic - 0.5 * np.linalg.slogdet(model.covariances[heads])[1] - np.log(2 * np.pi)


class LearnedBankDetector(Detector):
    """The learned bank as a detector: statistic ``max_d S_d(t)`` (module docstring), alarm when it is
    ``>= threshold``.

    Parameters
    ----------
    model : path of a model file (default :data:`SHIPPED_MODEL`).
    threshold : alarm when the statistic >= threshold, > 0 (a log likelihood ratio; calibrate it).
    plant : the plant of the runs (default: the model's training plant); any other is refused, since the
        bank learned its training plant's loop.
    """

    alarm_on_low = False

    def __init__(self, model: str | Path | None = None, threshold: float = 15.0,
                 plant: LinearPlant | None = None) -> None:
        self.model_path = Path(model) if model is not None else SHIPPED_MODEL
        self.model = LearnedBankModel.load(self.model_path)
        if plant is not None:
            check_training_plant(self.model.config, plant, self.model_path)
        self.threshold = check_threshold(threshold, unit_interval=False)
        if self.threshold <= 0:
            raise ValueError(f"threshold must be > 0, got {threshold}")
        self.n_runs = 0

    def reset(self, n_runs: int, x0=None) -> None:
        self.n_runs = check_n_runs(n_runs)
        m = self.model
        self._history = np.zeros((self.n_runs, m.window, 2))  # o_{t-1} ... o_{t-window}
        self._averages = np.zeros((self.n_runs, len(m.taus), 2))
        self._sums = np.zeros((self.n_runs, m.max_delay))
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
        x = np.concatenate([self._history.reshape(self.n_runs, -1), self._averages.reshape(self.n_runs, -1),
                            np.ones((self.n_runs, 1))], axis=1)
        z = np.concatenate([x, phi(m, x)], axis=1)
        nominal = log_densities(m, z, obs, np.zeros(self.n_runs, dtype=np.int64))
        heads = 1 + np.arange(m.max_delay) * (m.ages + 1) + np.minimum(self._ages, m.ages)
        delayed = log_densities(m, z[:, None, :], obs[:, None, :], heads)
        self._sums = np.maximum(self._sums + delayed - nominal[:, None], 0.0)
        self._ages = np.where(self._sums > 0, self._ages + 1, 0)
        for i, tau in enumerate(m.taus):
            a = 1.0 - 1.0 / tau
            self._averages[:, i] = a * self._averages[:, i] + (1 - a) * obs
        self._history = np.concatenate([obs[:, None, :], self._history[:, :-1]], axis=1)
        self._started[:] = True
        statistic = self._sums.max(axis=1)
        return statistic, self.alarm_from(statistic)

    def run(self, u, y, x0=None) -> DetectionResult:
        u, y = as_batch(u, y, n_u=1, n_y=1)
        m = self.model
        obs = observations(y[..., 0], u[..., 0], m.config)
        decay = np.array([1.0 - 1.0 / tau for tau in m.taus])
        inverse = np.linalg.inv(m.covariances)
        logdet = np.linalg.slogdet(m.covariances)[1]
        statistic = bank_kernel(obs, m.window, decay, m.w0, m.b0, m.w1, m.b1, m.w2, m.b2, m.heads, inverse,
                                logdet, m.max_delay, m.ages)
        self.reset(y.shape[0])  # a later update() starts fresh runs
        return DetectionResult(statistic, self.alarm_from(statistic))

    def __repr__(self) -> str:
        return f"LearnedBankDetector(model={str(self.model_path)!r}, threshold={self.threshold})"


@numba.njit(cache=True)
def bank_kernel(obs, window, decay, w0, b0, w1, b1, w2, b2, heads, inverse, logdet, max_delay,
                ages):  # pragma: no cover - compiled
    """``max_d S_d(t)`` for scaled observations (n, T, 2): the regressors, the MLP and the bank of the module
    docstring, step by step (the same numbers as :meth:`LearnedBankDetector.update`)."""
    n, T, _ = obs.shape
    n_taus = decay.shape[0]
    n_x = 2 * window + 2 * n_taus + 1
    z = np.empty(n_x + w2.shape[0])
    out = np.empty((n, T))
    for i in range(n):
        history = np.zeros((window, 2))  # o_{t-1} ... o_{t-window}
        history[:, 0] = obs[i, 0, 0]  # y before the first step: y_0
        averages = np.zeros((n_taus, 2))
        sums = np.zeros(max_delay)
        age = np.zeros(max_delay, dtype=np.int64)
        for t in range(T):
            for k in range(window):
                z[2 * k], z[2 * k + 1] = history[k, 0], history[k, 1]
            for j in range(n_taus):
                z[2 * window + 2 * j], z[2 * window + 2 * j + 1] = averages[j, 0], averages[j, 1]
            z[n_x - 1] = 1.0
            h0 = np.tanh(w0 @ z[:n_x] + b0)
            h1 = np.tanh(w1 @ h0 + b1)
            z[n_x:] = w2 @ h1 + b2
            nominal = _log_density(z, obs[i, t], heads[0], inverse[0], logdet[0])
            best = 0.0
            for d in range(max_delay):
                h = 1 + d * (ages + 1) + min(age[d], ages)
                value = sums[d] + _log_density(z, obs[i, t], heads[h], inverse[h], logdet[h]) - nominal
                sums[d] = max(value, 0.0)
                age[d] = age[d] + 1 if sums[d] > 0 else 0
                best = max(best, sums[d])
            out[i, t] = best
            for j in range(n_taus):
                for c in range(2):
                    averages[j, c] = decay[j] * averages[j, c] + (1 - decay[j]) * obs[i, t, c]
            for k in range(window - 1, 0, -1):
                history[k, 0], history[k, 1] = history[k - 1, 0], history[k - 1, 1]
            history[0, 0], history[0, 1] = obs[i, t, 0], obs[i, t, 1]
    return out


@numba.njit(cache=True)
def _log_density(z, obs, head, inverse, logdet):  # pragma: no cover - compiled
    r0, r1 = obs[0], obs[1]
    for f in range(z.shape[0]):
        r0 -= z[f] * head[f, 0]
        r1 -= z[f] * head[f, 1]
    quadratic = r0 * r0 * inverse[0, 0] + 2 * r0 * r1 * inverse[0, 1] + r1 * r1 * inverse[1, 1]
    return -0.5 * quadratic - 0.5 * logdet - np.log(2 * np.pi)
