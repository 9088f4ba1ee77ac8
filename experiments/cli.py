"""Console script delay-attack: one subcommand per experiment; 'delay-attack COMMAND --help' lists its options.

    delay-attack table1 --runs 1000 --seed 3     # the same as: python -m experiments.table1 --runs 1000 --seed 3
"""

from __future__ import annotations

import argparse
import importlib

from delay_env.arguments import command_parser, run_command

COMMANDS = {
    "leaderboard": ("experiments.leaderboard", "detector benchmark leaderboard (the main job)"),
    "demo": ("experiments.demo", "simulate clean and attacked runs and summarise the IMM detector"),
    "publish-board": ("experiments.board.publish", "copy a finished board into docs/ (the site's board page)"),
    "oracle": ("experiments.board.oracle", "the calibrated oracle with and without the operator's input"),
    "bench-detector": ("experiments.bench_detector", "IMM detector throughput benchmark"),
    "bench-envs": ("experiments.bench_envs", "environment throughput benchmark"),
    "bench-simulator": ("experiments.bench_simulator", "simulator throughput, compiled kernels against numpy"),
    "table1": ("experiments.table1", "paper Table I under a reading of Sec. VI"),
    "p1-sweep": ("experiments.p1_sweep", "paper Figs. 3/4: ADD and PFA versus p1"),
    "roc": ("experiments.roc", "paper Fig. 5: ROC, ADD versus ARL"),
    "trajectory": ("experiments.trajectory", "paper Fig. 6: one trajectory of the nominal probability"),
    "attack-level": ("experiments.attack_level", "nominal probability after the attack, threshold interval"),
    "readings": ("experiments.readings_report", "what each reading of Sec. VI gives"),
    "fit-readings": ("experiments.fit_readings", "search over combinations of readings for Table I"),
    "fa-bound": ("experiments.fa_bound", "the IMM's per-step false-alarm bound given xi, against Monte Carlo"),
    "stress-test": ("experiments.stress_test", "adaptive attacks on every detector at the calibrated operating point"),
    "bench-training": ("experiments.bench_training", "PPO training throughput"),
    "stress-retrain": ("experiments.stress.retrain", "retrain one learned attacker of the stress test"),
    "learned-detectors": ("experiments.learned_detectors", "learned detectors vs model-based ones and the oracle"),
    "select-detector": ("experiments.select_detector", "score candidate learned detectors on selection seeds"),
    "fit-neural-bank": ("experiments.fit_neural_bank", "fit neural-bank's offsets on clean training runs"),
    "plants": ("experiments.plants", "the plant zoo's pages and figures"),
    "env-frames": ("experiments.env_frames", "one rendered episode of each environment (the docs' pictures)"),
    "train": ("agents.train", "train a stable-baselines3 attacker"),
    "evaluate": ("agents.evaluate", "evaluate a trained attacker"),
    "train-detector": ("agents.train_detector", "train the GRU delay detector"),
    "train-learned-bank": ("agents.train_learned_bank", "train the learned likelihood-ratio bank"),
    "train-rl-detector": ("agents.train_rl_detector", "train a PPO detector on DelayDetect-v0"),
}

PROG = "delay-attack"


def _main(argv: list[str] | None = None) -> None:
    parser = command_parser(__doc__, prog=PROG)
    summary = "; ".join(f"{name}: {text}" for name, (_, text) in COMMANDS.items())
    parser.add_argument("command", choices=sorted(COMMANDS), help=summary)
    parser.add_argument("args", nargs=argparse.REMAINDER, help="arguments of the subcommand")
    ns = parser.parse_args(argv)
    command = importlib.import_module(COMMANDS[ns.command][0]).main
    command(ns.args, prog=f"{PROG} {ns.command}")  # usage lines then say "delay-attack table1"


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``delay-attack``: run a subcommand; Ctrl-C ends it with one line and exit status 130."""
    run_command(_main, argv, note="rerun the same command to go on (the leaderboard resumes from its cache)")


if __name__ == "__main__":
    main()
