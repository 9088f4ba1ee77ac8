"""What each reading of Sec. VI gives: Table I rows (0.1, 0.2, 1.0 s) and the post-attack nominal probability.

    python -m experiments.readings_report [--runs 500] [--seed 0] [--out results]

One line per reading of ``experiments/readings.py`` (each changes one point of the literal reading) and
delay; compare with Table I: ADD 92.9 / 3.16 / 3.15 s and PFA about 0.005 per episode, mean nominal
probability after the attack 0.20. Writes ``readings_report.csv``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from experiments.attack_level import attack_level
from experiments.common import footer, write_csv
from experiments.readings import READINGS
from experiments.table1 import table1_rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=500, help="runs per reading and delay")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("results"))
    args = parser.parse_args(argv)
    start = time.perf_counter()
    rows = []
    print(f"Readings of Sec. VI; {args.runs} runs per reading and delay, seed {args.seed}")
    print(f"{'reading':<18} {'delay':>5} {'ADD':>7} {'cond.ADD':>8} {'cens.':>5} {'PFA':>6} {'FA/step':>9} "
          f"{'pi0 after':>9}")
    for name, reading in READINGS.items():
        level = attack_level(reading, n_runs=min(args.runs, 50), seed=args.seed, progress=False)
        for r in table1_rows(reading, n_runs=args.runs, seed=args.seed, delays=(1, 2, 10), progress=False):
            rows.append(dict(reading=name, **r, mean_nominal_after_attack=level["mean_of_run_means"]))
            print(f"{name:<18} {r['delay_s']:5.1f} {r['add_s']:7.2f} {r['conditional_add_s']:8.2f} {r['censored']:5d} "
                  f"{r['pfa']:6.3f} {r['false_alarm_rate_per_step']:9.2e} {level['mean_of_run_means']:9.3f}")
    csv_path = args.out / "readings_report.csv"
    write_csv(csv_path, rows)
    print(f"{time.perf_counter() - start:.1f} s")
    footer("readings_report", argv, [csv_path])


if __name__ == "__main__":
    main()
