"""Train a stable-baselines3 attacker on DelayAttack-v0 against a detector.

    python -m agents.train --algo ppo --detector imm --timesteps 200000 --seed 0 [--out runs] [--tensorboard]

Trains on the native vector env through :class:`delay_env.envs.sb3.SB3VecEnv`, with the rl-zoo-style
hyperparameters of ``agents/hyperparams/<algo>.yml`` (``--hyperparams`` for another file,
``--detector-kwargs`` as JSON, e.g. ``'{"threshold": 0.2}'``), a progress bar, an EvalCallback (best
model), checkpoints, and optional tensorboard logs. Writes ``model.zip`` and the exact ``config.yml``
under ``<out>/<algo>_<detector>_seed<seed>/`` and prints env-steps per second.
"""

from __future__ import annotations

import time
from pathlib import Path

from agents.config import ALGOS, TrainConfig, load_hyperparams, make_vector_env
from delay_env import cruise_control
from delay_env.arguments import (
    command_parser,
    json_object,
    non_negative_int,
    positive_int,
    progress_on_terminal,
    provenance,
    run_command,
)
from detectors.registry import BUILTIN, load_detector

ALGORITHM_KEYS = ("n_envs", "env_kwargs", "policy")


def algorithm_class(algo: str):
    """The SB3 class of ``algo`` (one of :data:`agents.config.HYPERPARAMS_ALGOS`)."""
    from stable_baselines3 import A2C, DQN, PPO

    if algo == "recurrent-ppo":
        from sb3_contrib import RecurrentPPO

        return RecurrentPPO
    return {"ppo": PPO, "a2c": A2C, "dqn": DQN}[algo]


def make_model(algo: str, venv, hyperparams: dict, *, seed: int, tensorboard_log: str | None = None):
    """The SB3 model of ``algo`` on ``venv`` with the arguments of a hyperparameters entry
    (:func:`agents.config.load_hyperparams`; ``n_envs`` and ``env_kwargs`` describe the env and are not
    passed): the one place where every attacker and the RL detector get their model."""
    kwargs = {k: v for k, v in hyperparams.items() if k not in ALGORITHM_KEYS}
    model = algorithm_class(algo)(hyperparams.get("policy", "MlpPolicy"), venv, seed=seed, device="cpu",
                                  tensorboard_log=tensorboard_log, verbose=0, **kwargs)
    if tensorboard_log is None:  # SB3's default logger leaves an empty folder in /tmp at every learn()
        from stable_baselines3.common.logger import Logger

        model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def build_model(config: TrainConfig, *, tensorboard_log: str | None = None):
    """The SB3 model on the native vector env of ``config`` (seeded)."""
    from stable_baselines3.common.vec_env import VecMonitor

    from delay_env.envs.sb3 import SB3VecEnv

    venv = VecMonitor(SB3VecEnv(make_vector_env(config)))
    return make_model(config.algo, venv, config.hyperparams, seed=config.seed, tensorboard_log=tensorboard_log)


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
    model.learn(total_timesteps=config.timesteps, callback=callbacks, progress_bar=progress_on_terminal(progress_bar))
    elapsed = time.perf_counter() - start
    path = out / "model.zip"
    model.save(path)
    print(f"{config.algo} vs {config.detector}: {config.timesteps} steps in {elapsed:.1f} s "
          f"({config.timesteps / elapsed:,.0f} env-steps/s); saved {path}")
    return path


def detector_problem(spec: str, kwargs: dict | None = None) -> tuple[str, str] | None:
    """Why ``spec`` with ``kwargs`` gives no detector, as ``(flag, message)`` for a usage error; None if it does.

    The flag is ``--detector-kwargs`` when the detector builds without the arguments, ``--detector`` when no
    arguments were given, and ``--detector/--detector-kwargs`` when it cannot tell.
    """
    try:
        load_detector(spec, plant=cruise_control(), **(kwargs or {}))
        return None
    except (ValueError, TypeError) as err:
        message = " ".join(str(err).split())
    if not kwargs:
        return "--detector", message
    try:
        load_detector(spec, plant=cruise_control())
    except (ValueError, TypeError):
        return "--detector/--detector-kwargs", message
    return "--detector-kwargs", message


def run_folder(out: Path, algo: str, detector: str, seed: int) -> Path:
    """Where :func:`main` saves a run: ``<out>/<algo>_<detector>_seed<seed>`` (``:`` of a spec becomes ``_``)."""
    return out / f"{algo}_{detector.replace(':', '_')}_seed{seed}"


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    parser = command_parser(__doc__, prog=prog or "python -m agents.train")
    parser.add_argument("--algo", choices=ALGOS, default="ppo", help="stable-baselines3 algorithm")
    parser.add_argument("--detector", default="imm",
                        help=f"detector attacked: registry name ({', '.join(BUILTIN)}) or package.module:Class")
    parser.add_argument("--detector-kwargs", type=json_object, default={},
                        help='detector arguments as a JSON object, e.g. \'{"threshold": 0.2}\'')
    parser.add_argument("--timesteps", type=positive_int, default=100_000, help="total environment steps, >= 1")
    parser.add_argument("--seed", type=non_negative_int, default=0,
                        help="seed of the model and the environments, >= 0 (evaluation envs use seed + 10000)")
    parser.add_argument("--hyperparams", type=Path, default=None,
                        help="YAML file of hyperparameters (None: agents/hyperparams/<algo>.yml)")
    parser.add_argument("--out", type=Path, default=Path("runs"),
                        help="output folder; the run is saved in <out>/<algo>_<detector>_seed<seed>/ (model.zip, "
                             "config.yml, best/, checkpoints/, eval/); a rerun with other --timesteps, "
                             "--detector-kwargs or --hyperparams replaces it (config.yml records the values used)")
    parser.add_argument("--tensorboard", action="store_true",
                        help="write tensorboard logs to <run folder>/tensorboard (needs the tensorboard package)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--eval-freq", type=positive_int, default=10_000,
                        help="environment steps between evaluations of the EvalCallback (best model), >= 1")
    args = parser.parse_args(argv)
    # user mistakes found after parsing are usage errors too, before any training starts
    import yaml

    try:
        hyperparams = load_hyperparams(args.algo, args.hyperparams)
    except (OSError, ValueError, TypeError, yaml.YAMLError) as err:
        parser.error(f"argument --hyperparams: cannot use {args.hyperparams}: {' '.join(str(err).split())}")
    if (problem := detector_problem(args.detector, args.detector_kwargs)) is not None:
        parser.error("argument {}: {}".format(*problem))
    if args.tensorboard:
        try:
            import tensorboard as _  # noqa: F401
        except ImportError:
            parser.error("argument --tensorboard: needs the tensorboard package (pip install tensorboard)")
    config = TrainConfig(algo=args.algo, detector=args.detector, detector_kwargs=args.detector_kwargs,
                         timesteps=args.timesteps, seed=args.seed, hyperparams=hyperparams)
    train(config, run_folder(args.out, args.algo, args.detector, args.seed), progress_bar=not args.no_progress,
          tensorboard=args.tensorboard, eval_freq=args.eval_freq)
    print("command: " + provenance("agents.train", argv))


if __name__ == "__main__":
    run_command(main, note="checkpoints saved so far are kept under <run folder>/checkpoints; rerun to train again")
