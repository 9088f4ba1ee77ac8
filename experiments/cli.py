"""Console script ``delay-attack``: one subcommand per experiment."""

from __future__ import annotations

import argparse
import importlib

COMMANDS = {
    "leaderboard": ("experiments.leaderboard", "detector benchmark leaderboard (the main job)"),
    "demo": ("experiments.demo", "simulate clean and attacked runs and summarise the IMM detector"),
    "bench-detector": ("experiments.bench_detector", "IMM detector throughput benchmark"),
    "bench-envs": ("experiments.bench_envs", "environment throughput benchmark"),
    "table1": ("experiments.table1", "paper Table I under a reading of Sec. VI"),
    "p1-sweep": ("experiments.p1_sweep", "paper Figs. 3/4: ADD and PFA versus p1"),
    "roc": ("experiments.roc", "paper Fig. 5: ROC, ADD versus ARL"),
    "trajectory": ("experiments.trajectory", "paper Fig. 6: one trajectory of the nominal probability"),
    "attack-level": ("experiments.attack_level", "nominal probability after the attack, threshold interval"),
    "readings": ("experiments.readings_report", "what each reading of Sec. VI gives"),
    "stress-test": ("experiments.stress_test", "learned versus scripted delay attacks"),
    "bench-training": ("experiments.bench_training", "PPO training throughput"),
    "train": ("agents.train", "train a stable-baselines3 attacker"),
    "evaluate": ("agents.evaluate", "evaluate a trained attacker"),
}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="delay-attack", description="Delay-attack testbed experiments")
    summary = "; ".join(f"{name}: {text}" for name, (_, text) in COMMANDS.items())
    parser.add_argument("command", choices=sorted(COMMANDS), help=summary)
    parser.add_argument("args", nargs=argparse.REMAINDER, help="arguments of the subcommand")
    ns = parser.parse_args(argv)
    importlib.import_module(COMMANDS[ns.command][0]).main(ns.args)


if __name__ == "__main__":
    main()
