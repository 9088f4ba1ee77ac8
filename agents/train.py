"""Train a stable-baselines3 attacker on DelayAttack-v0 against a detector.

    python -m agents.train --algo ppo --detector imm --timesteps 200000 --seed 0 [--out runs] [--tensorboard]

Trains on the native vector env through :class:`delay_env.envs.sb3.SB3VecEnv`, with the rl-zoo-style
hyperparameters of ``agents/hyperparams/<algo>.yml`` (``--hyperparams`` for another file,
``--detector-kwargs`` as JSON, e.g. ``'{"threshold": 0.2}'``), a progress bar, an EvalCallback (best
model), checkpoints, and optional tensorboard logs. Writes ``model.zip`` and the exact ``config.yml``
under ``<out>/<algo>_<detector>_seed<seed>/`` and prints env-steps per second.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from agents.config import ALGOS, TrainConfig, load_hyperparams, make_vector_env

ALGORITHM_KEYS = ("n_envs", "env_kwargs", "policy")


def algorithm_class(algo: str):
    from stable_baselines3 import A2C, DQN, PPO

    return {"ppo": PPO, "a2c": A2C, "dqn": DQN}[algo]


def build_model(config: TrainConfig, *, tensorboard_log: str | None = None):
    """The SB3 model on the native vector env of ``config`` (seeded)."""
    from stable_baselines3.common.vec_env import VecMonitor

    from delay_env.envs.sb3 import SB3VecEnv

    venv = VecMonitor(SB3VecEnv(make_vector_env(config)))
    kwargs = {k: v for k, v in config.hyperparams.items() if k not in ALGORITHM_KEYS}
    return algorithm_class(config.algo)(config.hyperparams.get("policy", "MlpPolicy"), venv, seed=config.seed,
                                        device="cpu", tensorboard_log=tensorboard_log, verbose=0, **kwargs)


def train(config: TrainConfig, out: Path, *, progress_bar: bool = True, tensorboard: bool = False,
          eval_freq: int = 10_000, eval_episodes: int = 20, checkpoint_freq: int = 50_000) -> Path:
    """Train, save ``model.zip`` and ``config.yml`` under ``out``; returns the model path."""
    from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
    from stable_baselines3.common.vec_env import VecMonitor

    from delay_env.envs.sb3 import SB3VecEnv

    if tensorboard:
        try:
            import tensorboard as _  # noqa: F401
        except ImportError:
            raise ValueError("--tensorboard needs the tensorboard package: pip install tensorboard") from None
    out.mkdir(parents=True, exist_ok=True)
    config.to_yaml(out / "config.yml")
    model = build_model(config, tensorboard_log=str(out / "tensorboard") if tensorboard else None)
    n_envs = model.get_env().num_envs
    eval_env = VecMonitor(SB3VecEnv(make_vector_env(config, n_envs=4)))
    eval_env.seed(config.seed + 10_000)
    callbacks = [
        EvalCallback(eval_env, n_eval_episodes=eval_episodes, eval_freq=max(eval_freq // n_envs, 1),
                     best_model_save_path=str(out / "best"), log_path=str(out / "eval"), verbose=0),
        CheckpointCallback(save_freq=max(checkpoint_freq // n_envs, 1), save_path=str(out / "checkpoints"),
                           name_prefix="model"),
    ]
    start = time.perf_counter()
    model.learn(total_timesteps=config.timesteps, callback=callbacks, progress_bar=progress_bar)
    elapsed = time.perf_counter() - start
    path = out / "model.zip"
    model.save(path)
    print(f"{config.algo} vs {config.detector}: {config.timesteps} steps in {elapsed:.1f} s "
          f"({config.timesteps / elapsed:,.0f} env-steps/s); saved {path}")
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=ALGOS, default="ppo")
    parser.add_argument("--detector", default="imm", help="registry name (imm, chi2, cusum, mht, shiryaev) or "
                                                           "package.module:Class")
    parser.add_argument("--detector-kwargs", type=json.loads, default={}, help="JSON dict of detector arguments")
    parser.add_argument("--timesteps", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hyperparams", type=Path, default=None, help="YAML file (default agents/hyperparams)")
    parser.add_argument("--out", type=Path, default=Path("runs"))
    parser.add_argument("--tensorboard", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--eval-freq", type=int, default=10_000)
    args = parser.parse_args(argv)
    if args.timesteps < 1:
        raise ValueError(f"--timesteps must be >= 1, got {args.timesteps}")
    config = TrainConfig(algo=args.algo, detector=args.detector, detector_kwargs=args.detector_kwargs,
                         timesteps=args.timesteps, seed=args.seed,
                         hyperparams=load_hyperparams(args.algo, args.hyperparams))
    train(config, args.out / f"{args.algo}_{args.detector.replace(':', '_')}_seed{args.seed}",
          progress_bar=not args.no_progress, tensorboard=args.tensorboard, eval_freq=args.eval_freq)


if __name__ == "__main__":
    main()
