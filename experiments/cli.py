"""Console script ``delay-attack``: one subcommand per experiment."""

from __future__ import annotations

import argparse
import importlib

COMMANDS = {
    "demo": ("experiments.demo", "simulate clean and attacked runs and summarise the IMM detector"),
    "bench-detector": ("experiments.bench_detector", "IMM detector throughput benchmark"),
    "table1": ("experiments.table1", "paper Table I (literal reading of Sec. VI)"),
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
