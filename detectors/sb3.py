"""A trained stable-baselines3 policy of ``DelayDetect-v0`` behind the detector protocol.

``load_detector("sb3:path/to/model.zip")`` loads the policy (PPO or A2C with an ``MlpPolicy``; trained by
``python -m agents.train_rl_detector``) and feeds it what the environment would show: the last ``history``
pairs ``(u_{t-1}, y_t - ref)``, newest first, zeros before the start, as float32. The statistic is the
policy's probability of the alarm action; the alarm fires when it reaches the threshold (``alarm_on_low``
False), so the detector is calibrated like any other (the greedy policy is the threshold 0.5).

The policy network is evaluated in numpy (float64 copies of its layers, ``einsum``), so a run's numbers do
not depend on how many runs share the batch; the test suite checks it against the torch policy.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.special import expit

from delay_env.plant import PAPER_SPEED, LinearPlant, cruise_control
from delay_env.validation import finite_float
from detectors.base import Detector, check_n_runs, check_threshold
from detectors.buffer import step_inputs
from detectors.neural import check_training_plant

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


class SB3PolicyDetector(Detector):
    """The alarm probability of a trained ``DelayDetect-v0`` policy as a detector statistic.

    Parameters
    ----------
    model : path of the SB3 ``model.zip`` (``detector_config.json`` beside it, if present, gives the family).
    plant : the plant (default the paper's car); only its dimensions are used.
    threshold : alarm when the probability >= threshold, in (0, 1) (0.5 = the greedy policy).
    ref : the reference subtracted from ``y_t`` in the observation (default the car's 60 km/h).
    """

    version = 1
    alarm_on_low = False
    initial_statistic = 0.0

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

    def probability(self, observation: np.ndarray) -> np.ndarray:
        """The policy's probability of action 1 (alarm) for observations (n, n_obs)."""
        x = np.asarray(observation, dtype=np.float64)
        for weight, bias, activation in self.layers:
            x = np.einsum("bi,ji->bj", x, weight) + bias  # einsum, not BLAS: batch-size independent
            if activation is not None:
                x = activation(x)
        return expit(x[:, 1] - x[:, 0])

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

    version = 1
    shipped_models = (SHIPPED_POLICY.parent,)

    def __init__(self, plant: LinearPlant | None = None, threshold: float = 0.5, ref: float = PAPER_SPEED) -> None:
        super().__init__(Path(self.shipped_models[0]) / SHIPPED_POLICY.name, plant=plant, threshold=threshold, ref=ref)
