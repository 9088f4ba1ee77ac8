"""Table I of the paper: ADD and PFA of the IMM detector for step delays of 0.1 ... 1.2 s.

    python -m experiments.table1 [--runs 5000] [--post-s 200] [--seed 0] [--out results]

Literal reading of Sec. VI: cruise control (A=0.99, Q=1, R=0.01), proportional controller with gain 1
on the undelayed measurement, saturation 5, x_0 = 60 km/h, the detector's initial estimate the true
state; N = 10, p1 = 0.99, pi0 = 0.9, xi = 0.4; onset uniform on [2, 302] s. The horizon after the last
possible onset (``--post-s``) is not stated in the paper; runs without an alarm are reported as censored.
Every delay row uses the same seed (common random numbers): the pre-onset data, hence the PFA, are
identical across rows. Writes ``table1.csv`` and ``table1.png`` under ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

from delay_env import ProportionalController, StepDelay, cruise_control
from detectors import IMMDelayDetector
from experiments.engine import monte_carlo

#: Table I of the paper: delay [s] -> (ADD [s], PFA).
PAPER = {0.1: (92.9, 0.0055), 0.2: (3.16, 0.0052), 0.3: (3.13, 0.0052), 0.4: (3.17, 0.0050),
         0.5: (3.15, 0.0040), 0.6: (3.21, 0.0046), 0.7: (3.15, 0.0052), 0.8: (3.15, 0.0054),
         0.9: (3.12, 0.0052), 1.0: (3.15, 0.0072), 1.1: (3.67, 0.0048), 1.2: (4.37, 0.0060)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5000, help="Monte Carlo runs per delay")
    parser.add_argument("--post-s", type=float, default=200.0, help="simulated seconds after the last onset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("results"))
    args = parser.parse_args(argv)

    plant, controller = cruise_control(), ProportionalController()
    onset_range = (20, 3020)  # [2, 302] s
    n_steps = onset_range[1] + round(args.post_s / plant.dt)
    rows = []
    start = time.perf_counter()
    print(f"Table I, literal reading; {args.runs} runs per delay, horizon {n_steps * plant.dt:g} s, seed {args.seed}")
    print(f"{'delay':>6} {'ADD paper':>10} {'ADD ours':>16} {'E[tau-t*|tau>=t*]':>18} {'cens.':>6} {'PFA paper':>10} "
          f"{'PFA ours [95% CI]':>24}")
    for steps in range(1, 13):
        delay_s = round(steps * plant.dt, 1)
        m, *_ = monte_carlo(
            plant, controller, StepDelay(delay=steps, start=onset_range),
            lambda: IMMDelayDetector(plant, max_delay=10, p1=0.99, pi0=0.9, threshold=0.4),
            n_runs=args.runs, n_steps=n_steps, seed=args.seed, description=f"{delay_s} s",
        )
        paper_add, paper_pfa = PAPER[delay_s]
        rows.append(dict(delay_s=delay_s, paper_add_s=paper_add, add_s=m.add, add_se_s=m.add_se,
                         conditional_add_s=m.conditional_add, censored=m.n_censored, paper_pfa=paper_pfa,
                         pfa=m.pfa, pfa_low=m.pfa_low, pfa_high=m.pfa_high,
                         false_alarm_rate_per_step=m.false_alarm_rate_per_step, runs=m.n_runs))
        print(f"{delay_s:6.1f} {paper_add:10.2f} {m.add:9.3f} ± {m.add_se:4.3f} {m.conditional_add:18.2f} "
              f"{m.n_censored:6d} {paper_pfa:10.4f} "
              f"{m.pfa:8.4f} [{m.pfa_low:.4f}, {m.pfa_high:.4f}]")
    elapsed = time.perf_counter() - start
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "table1.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    _plot(rows, args.out / "table1.png")
    print(f"{12 * args.runs} runs in {elapsed:.1f} s; wrote {args.out / 'table1.csv'} and table1.png")
    print("command: python -m experiments.table1 " + " ".join(argv or []))


def _plot(rows: list[dict], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plotting is an extra
        return
    delays = [r["delay_s"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax1.plot(delays, [r["paper_add_s"] for r in rows], "o--", label="paper Table I")
    ax1.errorbar(delays, [r["add_s"] for r in rows], yerr=[2 * r["add_se_s"] for r in rows], fmt="s-", label="ours")
    ax1.set(xlabel="injected delay [s]", ylabel="ADD [s]", yscale="log", title="Average detection delay")
    ax2.plot(delays, [r["paper_pfa"] for r in rows], "o--", label="paper Table I")
    ax2.errorbar(delays, [r["pfa"] for r in rows],
                 yerr=[[r["pfa"] - r["pfa_low"] for r in rows], [r["pfa_high"] - r["pfa"] for r in rows]],
                 fmt="s-", label="ours (95% Wilson)")
    ax2.set(xlabel="injected delay [s]", ylabel="PFA per episode", yscale="log", title="False-alarm probability")
    for ax in (ax1, ax2):
        ax.legend()
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
