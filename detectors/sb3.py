"""A trained stable-baselines3 policy of ``DelayDetect-v0`` behind the detector protocol.

``load_detector("sb3:path/to/model.zip")`` loads the policy (PPO or A2C with an ``MlpPolicy``; trained by
``python -m agents.train_rl_detector``) and feeds it what the environment would show: the last ``history``
pairs ``(u_{t-1}, y_t - ref)``, newest first, zeros before the start, as float32. The statistic is the
policy's probability of the alarm action; the alarm fires when it reaches the threshold (``alarm_on_low``
False), so the detector is calibrated like any other (the greedy policy is the threshold 0.5).

The policy network is evaluated by a compiled kernel in float32, the precision torch trained and evaluates it
in (every unit's sum over its inputs in order, :func:`policy_probabilities`), so a run's numbers do not depend
on how many runs share the batch or on the BLAS; the test suite checks it against
:func:`reference_probabilities` (numpy, float64) and the torch policy.
"""

from __future__ import annotations

import json
from pathlib import Path

import numba
import numpy as np
from scipy.special import expit

from delay_env.plant import PAPER_SPEED, LinearPlant, cruise_control
from delay_env.validation import finite_float
from detectors.base import (
    DetectionResult,
    Detector,
    Stop,
    as_batch,
    check_n_runs,
    check_threshold,
    shift_inputs,
    stop_arguments,
    stops_at,
)
from detectors.buffer import step_inputs
from detectors.neural import check_training_plant
from detectors.vector_math import add_products

#: The PPO detector that ships with the package (``load_detector("ppo-detector")``).
SHIPPED_POLICY = Path(__file__).with_name("models") / "ppo_detector" / "model.zip"
ACTIVATIONS = {"Tanh": np.tanh, "ReLU": lambda x: np.maximum(x, 0.0)}
#: The file beside the model that says how it was trained (written by ``agents.train_rl_detector``).
CONFIG_NAME = "detector_config.json"


def load_policy(path: Path):
    """``(layers, config)``: the policy's layers as ``[(weight, bias, activation), ...]`` (float64) ending with
    the action logits, and the training config (``{}`` if the file beside the model is missing)."""
    if not path.is_file():
        raise ValueError(f"SB3 model {str(path)!r} does not exist (train one with python -m agents.train_rl_detector)")
    try:
        from stable_baselines3.common.save_util import load_from_zip_file
    except ImportError:
        raise ValueError("an sb3: detector needs stable-baselines3: pip install 'delay-attack-testbed[rl]'") from None
    data, params, _ = load_from_zip_file(path, device="cpu")
    config_file = path.with_name(CONFIG_NAME)
    config = json.loads(config_file.read_text()) if config_file.is_file() else {}
    policy: dict | None = params.get("policy") if params else None  # type: ignore[assignment]
    if policy is None or "action_net.weight" not in policy:
        raise ValueError(f"SB3 model {str(path)!r} has no actor-critic policy with an action_net (use PPO or A2C "
                         "with MlpPolicy; recurrent and value-based policies are not supported)")
    kwargs = (data or {}).get("policy_kwargs", {}) or {}
    activation = getattr(kwargs.get("activation_fn"), "__name__", "Tanh")
    if activation not in ACTIVATIONS:
        raise ValueError(f"SB3 model {str(path)!r} uses activation {activation}; supported: {sorted(ACTIVATIONS)}")
    hidden = sorted({int(k.split(".")[2]) for k in policy if k.startswith("mlp_extractor.policy_net.")
                     and k.endswith(".weight")})
    layers = [(policy[f"mlp_extractor.policy_net.{i}.weight"].double().numpy(),
               policy[f"mlp_extractor.policy_net.{i}.bias"].double().numpy(), ACTIVATIONS[activation]) for i in hidden]
    layers.append((policy["action_net.weight"].double().numpy(), policy["action_net.bias"].double().numpy(), None))
    if layers[-1][0].shape[0] != 2:
        raise ValueError(f"SB3 model {str(path)!r} has {layers[-1][0].shape[0]} actions; DelayDetect-v0 has 2")
    return layers, config


def reference_probabilities(layers, observation: np.ndarray) -> np.ndarray:
    """The policy's probability of action 1 (alarm) for observations (n, n_obs), in numpy: the readable
    reference of :func:`policy_probabilities`."""
    x = np.asarray(observation, dtype=np.float64)
    for weight, bias, activation in layers:
        x = np.einsum("bi,ji->bj", x, weight) + bias
        if activation is not None:
            x = activation(x)
    return expit(x[:, 1] - x[:, 0])


def kernel_layers(layers) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...], bool]:
    """:func:`policy_probabilities`' arguments: the weights transposed (inputs x units, contiguous) and the
    biases, float32 as the policy's, and whether the hidden activation is ReLU (else tanh)."""
    activations = {activation for _, _, activation in layers[:-1]}
    if len(activations) > 1:
        raise ValueError(f"the policy's hidden layers mix activations {activations}")
    relu = bool(activations) and activations.pop() is ACTIVATIONS["ReLU"]
    return (tuple(np.ascontiguousarray(w.T, dtype=np.float32) for w, _, _ in layers),
            tuple(np.array(b, dtype=np.float32) for _, b, _ in layers), relu)


@numba.njit(cache=True)
def _tanh(v):  # pragma: no cover - compiled
    """``tanh(v)`` of a float32 from one exponential, ``(1 - e) / (1 + e)`` with ``e = exp(-2 |v|)``, the
    sign of ``v``, in float32 (within 2.4e-7 of float64's tanh)."""
    e = np.exp(np.float32(-2.0) * abs(v))
    t = (np.float32(1.0) - e) / (np.float32(1.0) + e)
    return t if v >= 0 else -t


@numba.njit(cache=True)
def _probability(obs, weights, biases, relu, x, h):  # pragma: no cover - compiled
    """One observation's alarm probability: each unit's input sum in the order of its inputs, then its bias
    and activation (hidden layers: tanh, or ReLU), all in float32; the last layer's logits give
    ``1 / (1 + exp(l0 - l1))`` (the difference in float32, the rest in float64). ``x``, ``h``: float32 work
    arrays as long as the widest layer."""
    n_in = obs.shape[0]
    x[:n_in] = obs
    last = len(weights) - 1
    for k, w in enumerate(weights):
        n_out = w.shape[1]
        h[:n_out] = 0
        add_products(h, x, n_in, w)
        b = biases[k]
        for j in range(n_out):
            v = h[j] + b[j]
            if k < last:
                v = (v if v > 0 else np.float32(0.0)) if relu else _tanh(v)
            x[j] = v
        n_in = n_out
    return 1.0 / (1.0 + np.exp(np.float64(x[0] - x[1])))


@numba.njit(cache=True)
def _widest(n_obs, weights):  # pragma: no cover - compiled
    width = n_obs
    for w in weights:
        width = max(width, w.shape[1])
    return width


@numba.njit(cache=True)
def policy_probabilities(observation, weights, biases, relu):  # pragma: no cover - compiled
    """The alarm probability for observations (n, n_obs) float32, row by row (:func:`_probability`)."""
    width = _widest(observation.shape[1], weights)
    x, h = np.empty(width, dtype=np.float32), np.empty(width, dtype=np.float32)
    out = np.empty(observation.shape[0])
    for r in range(observation.shape[0]):
        out[r] = _probability(observation[r], weights, biases, relu, x, h)
    return out


@numba.njit(cache=True)
def policy_run(u_prev, y, ref, window, stop_level, stop_after, weights, biases, relu):  # pragma: no cover - compiled
    """The statistic (n, T) of whole runs, ``u_prev`` (n, T, n_u) the inputs before each ``y`` (n, T, n_y),
    each run's observation window (n, history, n_u + n_y) float32 updated in place as ``update`` does: the
    newest pair ``(u_{t-1}, y_t - ref)`` first, the input 0 at t = 0. Run ``r`` ends at its first step
    ``t >= stop_after[r]`` whose statistic reaches ``stop_level``, the later values that one
    (:class:`detectors.base.Stop`)."""
    n, T, n_u = u_prev.shape
    history, width = window.shape[1], window.shape[2]
    obs = np.empty(history * width, dtype=np.float32)
    size = _widest(obs.shape[0], weights)
    x, h = np.empty(size, dtype=np.float32), np.empty(size, dtype=np.float32)
    out = np.empty((n, T))
    for r in range(n):
        win = window[r]
        for t in range(T):
            for k in range(history - 1, 0, -1):
                win[k] = win[k - 1]
            for c in range(n_u):
                win[0, c] = u_prev[r, t, c] if t > 0 else 0.0
            for c in range(width - n_u):
                win[0, n_u + c] = y[r, t, c] - ref
            for k in range(history):
                for c in range(width):
                    obs[k * width + c] = win[k, c]
            out[r, t] = _probability(obs, weights, biases, relu, x, h)
            if stops_at(out[r], t, stop_after[r], stop_level):
                break
    return out


class SB3PolicyDetector(Detector):
    """The alarm probability of a trained ``DelayDetect-v0`` policy as a detector statistic.

    Parameters
    ----------
    model : path of the SB3 ``model.zip`` (``detector_config.json`` beside it, if present, gives the family).
    plant : the plant (default the paper's car); only its dimensions are used.
    threshold : alarm when the probability >= threshold, in (0, 1) (0.5 = the greedy policy).
    ref : the reference subtracted from ``y_t`` in the observation (default the car's 60 km/h).
    """

    #: 3: the policy in float32, its training precision (2: a float64 kernel, 1: numpy einsum layers).
    version = 3
    alarm_on_low = False
    initial_statistic = 0.0
    stops_early = True

    def __init__(self, model: str | Path, plant: LinearPlant | None = None, threshold: float = 0.5,
                 ref: float = PAPER_SPEED) -> None:
        self.plant = cruise_control() if plant is None else plant
        self.model_path = Path(model)
        self.layers, self.config = load_policy(self.model_path)
        check_training_plant(self.config, self.plant, self.model_path)
        width = self.plant.n_u + self.plant.n_y
        n_obs = self.layers[0][0].shape[1]
        if n_obs % width:
            raise ValueError(f"SB3 model {str(self.model_path)!r} observes {n_obs} values, not a multiple of the "
                             f"plant's n_u + n_y = {width}")
        self.history = n_obs // width
        self._kernel_layers = kernel_layers(self.layers)
        self.threshold = check_threshold(threshold, unit_interval=True)
        self.ref = finite_float("ref", ref)
        self._n_runs = 0

    def reset(self, n_runs: int, x0=None) -> None:
        self._n_runs = check_n_runs(n_runs)
        self._window = np.zeros((self._n_runs, self.history, self.plant.n_u + self.plant.n_y), dtype=np.float32)
        self._time = np.zeros(self._n_runs, dtype=np.int64)

    def reset_runs(self, runs, x0=None) -> None:
        if self._n_runs == 0:
            raise ValueError("call reset(n_runs) before reset_runs()")
        self._window[runs] = 0.0
        self._time[runs] = 0

    def update(self, u_prev, y_t) -> tuple[np.ndarray, np.ndarray]:
        if self._n_runs == 0:
            raise ValueError("call reset(n_runs) before update()")
        t = self._time
        u, y = step_inputs(u_prev, y_t, t, self.plant.n_u, self.plant.n_y)
        u = np.zeros((self._n_runs, self.plant.n_u)) if u is None else np.where((t > 0)[:, None], u, 0.0)
        self._window[:, 1:] = self._window[:, :-1]
        self._window[:, 0] = np.concatenate([u, y - self.ref], axis=1)
        self._time = t + 1
        statistic = self.probability(self._window.reshape(self._n_runs, -1))
        return statistic, self.alarm_from(statistic)

    def run(self, u, y, x0=None, stop: Stop | None = None) -> DetectionResult:
        """Whole runs in the compiled kernel; with ``stop``, each run ends where its reader stops (its window
        then stays at the stop: call ``reset`` before streaming on)."""
        u, y = as_batch(u, y, n_u=self.plant.n_u, n_y=self.plant.n_y)
        self.reset(y.shape[0], x0)
        statistic = policy_run(shift_inputs(u), y, self.ref, self._window, *stop_arguments(stop, *y.shape[:2]),
                               *self._kernel_layers)
        self._time[:] = y.shape[1]
        return DetectionResult(statistic, self.alarm_from(statistic))

    def probability(self, observation: np.ndarray) -> np.ndarray:
        """The policy's probability of action 1 (alarm) for observations (n, n_obs), read as float32 (the
        policy's input, as the environment gives it)."""
        return policy_probabilities(np.asarray(observation, dtype=np.float32), *self._kernel_layers)

    def __repr__(self) -> str:
        return f"SB3PolicyDetector(model={str(self.model_path)!r}, threshold={self.threshold})"


class ShippedPPODetector(SB3PolicyDetector):
    """The shipped PPO detector (:data:`SHIPPED_POLICY`, ``python -m agents.train_rl_detector --out
    detectors/models/ppo_detector``) as a built-in: ``load_detector("ppo-detector")``.

    Parameters
    ----------
    plant : the plant (default the paper's car).
    threshold : alarm when the policy's alarm probability >= threshold, in (0, 1).
    ref : the reference subtracted from ``y_t`` (default 60 km/h).
    """

    version = 3  # 3: the policy in float32 (SB3PolicyDetector's version 3)
    shipped_models = (SHIPPED_POLICY.parent,)

    def __init__(self, plant: LinearPlant | None = None, threshold: float = 0.5, ref: float = PAPER_SPEED) -> None:
        super().__init__(Path(self.shipped_models[0]) / SHIPPED_POLICY.name, plant=plant, threshold=threshold, ref=ref)
