"""Train an RL detector: PPO on DelayDetect-v0 (the agent raises the alarm) in the realistic family, or with
``--population population`` on the population of loops (every episode its own driver and plant).

    python -m agents.train_rl_detector [--out results/rl_detector] [--timesteps 2000000] [--seed 0]
                                       [--population population]

The hidden adversary draws from the training mixture of the neural detector (``agents.train_detector``:
every attack family of the leaderboard and the stress test's strongest ramps, a quarter of the episodes
clean), with episode seeds that never meet the leaderboard's or the stress test's (checked by
``experiments.seeds.check_disjoint`` in the tests and before the report ranks a model). The
policy sees the last ``--history`` pairs ``(u_{t-1}, y_t - ref)`` (2 s by default); the cruise controller
engages at a random step in a share of the episodes (:data:`CLOSING_RANGE`); reward ``-dt`` per undetected
attacked step and ``-false_alarm_cost`` (10) for a false alarm. Writes ``model.zip`` and
``detector_config.json`` (command, seeds, cost) under ``--out`` and prints env-steps per second;
``load_detector("sb3:<out>/model.zip")`` is the detector.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from agents.train_detector import TRAIN_SEED, training_mixture
from delay_env.arguments import (
    command_parser,
    non_negative_int,
    positive_int,
    progress_on_terminal,
    provenance,
    run_command,
)
from delay_env.plant import PAPER_SPEED
from delay_env.population import POPULATIONS, train_seeds
from delay_env.validation import integer
from detectors.sb3 import CONFIG_NAME

#: Offset of the RL detector's episode seeds within a training seed's block of ``agents.train_detector``.
SEED_OFFSET = 500
N_ENVS = 16
#: Closing steps of the cruise controller, drawn per episode; beyond the horizon the loop stays open, so with
#: the default 1000-step episodes about 18 % of them close (as in the neural detector's closed-loop share).
CLOSING_RANGE = (100, 5000)
#: The ``agents/hyperparams/ppo.yml`` entry of the RL detector.
HYPERPARAMS_ENTRY = "DelayDetect-v0"


def environment_seeds(seed: int, population: str | None = None) -> list[int]:
    """The first-reset seeds of the ``N_ENVS`` sub-environments for training seed ``seed`` (with ``population``
    from the population's train seeds, :func:`delay_env.population.train_seeds`)."""
    integer("seed", seed, minimum=0)
    if population is not None:
        return train_seeds(seed, SEED_OFFSET + N_ENVS)[SEED_OFFSET:]
    return [TRAIN_SEED + 1000 * seed + SEED_OFFSET + i for i in range(N_ENVS)]


def train(*, seed: int = 0, timesteps: int = 2_000_000, history: int = 20, horizon: int = 1000,
          false_alarm_cost: float = 10.0, command: str = "", progress: bool = True, population: str | None = None):
    """Train PPO on the native DelayDetect vector env (every episode the nominal realistic loop, or with
    ``population`` its own loop drawn from that population's ranges); returns ``(model, config)``."""
    import torch
    from stable_baselines3.common.vec_env import VecMonitor

    from agents.config import load_hyperparams
    from agents.train import make_model
    from delay_env.envs import DelayDetectVectorEnv
    from delay_env.envs.sb3 import SB3VecEnv

    integer("timesteps", timesteps, minimum=1)
    if population is not None and population not in POPULATIONS:
        raise ValueError(f"population must be one of {sorted(POPULATIONS)}, got {population!r}")
    seeds = environment_seeds(seed, population)
    hyperparams = load_hyperparams("ppo", entry=HYPERPARAMS_ENTRY)
    family = population or "realistic"
    venv = DelayDetectVectorEnv(num_envs=N_ENVS, scenario=training_mixture(horizon + 1), horizon=horizon,
                                history=history, false_alarm_cost=false_alarm_cost, family=family,
                                closed_loop_from=CLOSING_RANGE, autoreset_mode="same_step")
    env = VecMonitor(SB3VecEnv(venv))
    env.seed(seeds[0])  # sub-env i gets seeds[0] + i = seeds[i]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the same policy on every machine
    try:
        model = make_model("ppo", env, hyperparams, seed=seed)
        start = time.perf_counter()
        model.learn(total_timesteps=timesteps, progress_bar=progress_on_terminal(progress))
        seconds = time.perf_counter() - start
    finally:
        torch.set_num_threads(threads)
    config = {"command": command, "algo": "ppo", "seed": seed, "env_seeds": seeds, "timesteps": timesteps,
              "history": history, "horizon": horizon, "false_alarm_cost": false_alarm_cost, "family": family,
              "closed_loop_from": list(CLOSING_RANGE), "ref": PAPER_SPEED, "n_envs": N_ENVS, "hyperparams": hyperparams,
              "training_seconds": round(seconds, 1)}
    return model, config


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    parser = command_parser(__doc__, prog=prog or "python -m agents.train_rl_detector")
    parser.add_argument("--out", type=Path, default=Path("results/rl_detector"), help="output folder")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="training seed (policy and episodes)")
    parser.add_argument("--timesteps", type=positive_int, default=2_000_000, help="environment steps")
    parser.add_argument("--history", type=positive_int, default=20, help="(u, y) pairs the policy observes")
    parser.add_argument("--horizon", type=positive_int, default=1000, help="decisions per training episode (>= 60)")
    parser.add_argument("--population", choices=("population",),
                        help="every training episode draws its own loop from this population (its train seeds, "
                             "delay_env.population.TRAIN_SEEDS); default: the nominal realistic loop")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.horizon < 60:
        parser.error(f"--horizon: must be >= 60 (onsets start at step 50), got {args.horizon}")
    model, config = train(seed=args.seed, timesteps=args.timesteps, history=args.history, horizon=args.horizon,
                          command=provenance("agents.train_rl_detector", argv), progress=not args.no_progress,
                          population=args.population)
    args.out.mkdir(parents=True, exist_ok=True)
    model.save(args.out / "model.zip")
    (args.out / CONFIG_NAME).write_text(json.dumps(config, indent=1) + "\n")
    print(f"PPO detector: {args.timesteps} steps in {config['training_seconds']} s "
          f"({args.timesteps / config['training_seconds']:,.0f} env-steps/s); saved {args.out / 'model.zip'}")


if __name__ == "__main__":
    run_command(main, note="nothing was saved")
