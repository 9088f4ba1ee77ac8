"""Shared plumbing of the experiment scripts: arguments, CSV output, matplotlib, the scenario runner."""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from delay_env import DelaySchedule
from experiments.engine import monte_carlo
from experiments.readings import READINGS, Reading, reading_from_name


def parser_with_common_args(doc: str, *, runs: int) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--runs", type=int, default=runs, help=f"Monte Carlo runs (default {runs})")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reading", default="literal", choices=sorted(READINGS),
                        help="interpretation of Sec. VI (experiments/readings.py)")
    parser.add_argument("--out", type=Path, default=Path("results"), help="output folder")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    return parser


def run_scenario(reading: Reading, schedule: DelaySchedule, *, n_runs: int, n_steps: int, seed: int,
                 progress: bool = True, description: str = "runs", p1: float = 0.99, threshold: float = 0.4,
                 keep_statistic: bool = False, stop_when_all_alarmed: bool = True):
    """``monte_carlo`` for the paper's detector under ``reading``."""
    plant = reading.sim_plant()
    return monte_carlo(
        plant, reading.controller(), schedule, lambda: reading.detector(p1=p1, threshold=threshold),
        n_runs=n_runs, n_steps=n_steps, seed=seed, progress=progress, description=description,
        true_initial_estimate=reading.initial_estimate == "true", keep_statistic=keep_statistic,
        stop_when_all_alarmed=stop_when_all_alarmed, ignore_alarms_before=round(reading.alarm_from_s / plant.dt),
    )


def write_csv(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def pyplot():
    """matplotlib.pyplot on the Agg backend, or None when the ``plot`` extra is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def save_figure(plt, fig, path: Path, dpi: int = 120) -> Path:
    """Lay out, write and close a matplotlib figure; returns its path."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def reading_of(args) -> Reading:
    return reading_from_name(args.reading)


def footer(name: str, argv: list[str] | None, outputs: list[Path]) -> None:
    print("wrote " + ", ".join(str(p) for p in outputs))
    print(f"command: python -m experiments.{name} " + " ".join(argv or []))
