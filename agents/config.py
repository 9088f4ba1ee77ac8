"""Training configuration: rl-zoo-style YAML hyperparameters and the attacked environment they train on."""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from delay_env import cruise_control
from delay_env.envs import DelayAttackVectorEnv
from detectors.registry import load_detector

HYPERPARAMS = Path(__file__).parent / "hyperparams"
#: Algorithms of ``python -m agents.train``.
ALGOS = ("ppo", "a2c", "dqn")
#: Algorithms with a hyperparameters file (recurrent PPO: the stress test's, from sb3-contrib).
HYPERPARAMS_ALGOS = (*ALGOS, "recurrent-ppo")
ENV_ID = "DelayAttack-v0"


def load_hyperparams(algo: str, path: Path | None = None, *, entry: str = ENV_ID) -> dict[str, Any]:
    """The YAML entry ``entry`` of ``algo`` (``agents/hyperparams/<algo>.yml`` by default): ``DelayAttack-v0``
    for ``agents.train``, ``stress-test`` for the stress test's attackers, ``DelayDetect-v0`` for the RL
    detector."""
    if algo not in HYPERPARAMS_ALGOS:
        raise ValueError(f"algo must be one of {HYPERPARAMS_ALGOS}, got {algo!r}")
    path = HYPERPARAMS / f"{algo}.yml" if path is None else Path(path)
    with open(path) as f:
        entries = yaml.safe_load(f)
    if entry not in entries:
        raise ValueError(f"{path} has no entry {entry!r} (it has {sorted(entries)})")
    params = copy.deepcopy(entries[entry])
    if isinstance(params.get("policy_kwargs"), str):  # rl-zoo writes "dict(net_arch=[64, 64])"
        params["policy_kwargs"] = eval(params["policy_kwargs"], {"__builtins__": {}}, {"dict": dict})  # noqa: S307
    return params


@dataclass
class TrainConfig:
    """Everything a training run depends on; saved beside the model as ``config.yml``.

    Parameters
    ----------
    algo : "ppo", "a2c" or "dqn".
    detector : detector name of :mod:`detectors.registry` (e.g. "imm", "cusum") or an import path.
    detector_kwargs : keyword arguments of the detector (besides ``plant``).
    timesteps : total environment steps.
    seed : seed of the model and of the environments.
    hyperparams : the algorithm's arguments (from the YAML file), ``n_envs`` and ``env_kwargs``.
    """

    algo: str = "ppo"
    detector: str = "imm"
    detector_kwargs: dict[str, Any] = field(default_factory=dict)
    timesteps: int = 100_000
    seed: int = 0
    hyperparams: dict[str, Any] = field(default_factory=dict)

    def to_yaml(self, path: Path) -> None:
        with open(path, "w") as f:
            yaml.safe_dump(asdict(self), f, sort_keys=False)

    @staticmethod
    def from_yaml(path: Path) -> TrainConfig:
        with open(path) as f:
            return TrainConfig(**yaml.safe_load(f))


def make_vector_env(config: TrainConfig, *, n_envs: int | None = None,
                    autoreset_mode: str = "same_step") -> DelayAttackVectorEnv:
    """The native DelayAttack vector env of a config, with its detector; seeded at the first reset."""
    env_kwargs = dict(config.hyperparams.get("env_kwargs", {}))
    return DelayAttackVectorEnv(num_envs=n_envs or int(config.hyperparams.get("n_envs", 8)),
                                detector=load_detector(config.detector, plant=cruise_control(),
                                                       **config.detector_kwargs),
                                autoreset_mode=autoreset_mode, **env_kwargs)
