"""Shared plumbing of the experiment scripts: arguments, CSV output, matplotlib, the scenario runner."""

from __future__ import annotations

import argparse
import csv
import os
from pathlib import Path

from delay_env import DelaySchedule, paper
from delay_env.arguments import command_parser, non_negative_int, positive_int, provenance
from experiments.engine import monte_carlo
from experiments.readings import READINGS, Reading, reading_from_name

#: Ctrl-C note of the experiment commands: they write their files at the end.
NOTHING_WRITTEN = "no output file was written; rerun the command"

#: How the ``--out`` help of a command ends: which arguments the file names leave out.
OVERWRITE_NOTE = ("a rerun with other values of {others} replaces them (the CSV and the printed 'command:' line "
                  "record the values used)")


def out_help(files: str, others: str) -> str:
    """Help of an ``--out`` option: the files written there and which arguments their names leave out."""
    return f"output folder; writes {files} there; " + OVERWRITE_NOTE.format(others=others)


def parser_with_common_args(doc: str, *, runs: int | None, module: str, files: str,
                            reading: bool = True, progress: bool = True, prog: str | None = None,
                            runs_help: str = "Monte Carlo runs, >= 1") -> argparse.ArgumentParser:
    """The parser of an experiment command, with its shared options.

    Parameters
    ----------
    doc : the command's module docstring (its first paragraph is the description).
    runs : default of ``--runs`` (Monte Carlo runs); None = no ``--runs`` option.
    module : the command's module, e.g. ``"experiments.table1"`` (for the usage line).
    files : the files written under ``--out``, e.g. ``"table1_<reading>.csv and .png"``.
    reading : add ``--reading``.
    progress : add ``--no-progress``.
    prog : program name in usage and error lines; default ``python -m <module>``.
    runs_help : help text of ``--runs``.
    """
    parser = command_parser(doc, prog=prog or f"python -m {module}")
    if runs is not None:
        parser.add_argument("--runs", type=positive_int, default=runs, help=runs_help)
    parser.add_argument("--seed", type=non_negative_int, default=0,
                        help="experiment seed, >= 0 (run r of seed s draws the same numbers at any --runs)")
    if reading:
        parser.add_argument("--reading", default="literal", choices=sorted(READINGS),
                            help="interpretation of Sec. VI (experiments/readings.py)")
    others = " or ".join(f"--{name}" for name, on in (("runs", runs is not None), ("seed", True)) if on)
    parser.add_argument("--out", type=Path, default=Path("results"), help=out_help(files, others))
    if progress:
        parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    return parser


def run_scenario(reading: Reading, schedule: DelaySchedule, *, n_runs: int, n_steps: int, seed: int,
                 progress: bool = True, description: str = "runs", p1: float = paper.P1,
                 threshold: float = paper.THRESHOLD, keep_statistic: bool = False, stop_when_all_alarmed: bool = True):
    """``monte_carlo`` for the paper's detector under ``reading``."""
    plant = reading.sim_plant()
    return monte_carlo(
        plant, reading.controller(), schedule, lambda: reading.detector(p1=p1, threshold=threshold),
        n_runs=n_runs, n_steps=n_steps, seed=seed, progress=progress, description=description,
        true_initial_estimate=reading.initial_estimate == "true", keep_statistic=keep_statistic,
        stop_when_all_alarmed=stop_when_all_alarmed, ignore_alarms_before=round(reading.alarm_from_s / plant.dt),
        noise_after_channel=reading.noise_after_channel,
    )


def write_csv(path: Path, rows: list[dict]) -> None:
    """Write ``rows`` (dicts with the keys of the first) to ``path`` atomically: a Ctrl-C or crash leaves the
    previous file or the new one, never a truncated one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(partial, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def reading_of(args) -> Reading:
    return reading_from_name(args.reading)


def footer(name: str, argv: list[str] | None, outputs: list[Path]) -> None:
    """Print the files written (if any) and the full command that produced them.

    Parameters
    ----------
    name : the module under ``experiments`` (``"table1"``) or a dotted module path (``"agents.evaluate"``).
    argv : the arguments given to ``main`` (None: those of the shell, ``sys.argv[1:]``).
    outputs : the files written.
    """
    if outputs:
        print("wrote " + ", ".join(str(p) for p in outputs))
    module = name if "." in name else f"experiments.{name}"
    print("command: " + provenance(module, argv))
