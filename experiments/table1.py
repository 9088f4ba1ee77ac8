"""Table I of the paper: ADD and PFA of the IMM detector for step delays of 0.1 ... 1.2 s.

    python -m experiments.table1 [--runs 5000] [--reading literal] [--seed 0] [--out results]

Scenario (Sec. VI-C): onset uniform on [2, 302] s, N = 10, p1 = 0.99, pi0 = 0.9, xi = 0.4, under the
chosen reading of the text (``experiments/readings.py``; the horizon after the last possible onset is the
reading's ``post_attack_s``). Runs without an alarm are reported as censored. Every delay row uses the same
seed (common random numbers): the pre-onset data, hence the PFA, are identical across rows.
Writes ``table1_<reading>.csv`` and ``.png`` under ``--out``.
"""

from __future__ import annotations

import time

import numpy as np

from delay_env import StepDelay, paper
from delay_env.arguments import run_command
from delay_env.plotting import pyplot, save_figure
from experiments.common import (
    NOTHING_WRITTEN,
    footer,
    parser_with_common_args,
    reading_of,
    run_scenario,
    write_csv,
)
from experiments.fit_score import FIG6_ONSET, false_alarm_free, table1_score

#: First step at which the IMM statistic can alarm (t = N + 1, ``docs/design.md``).
FIRST_UPDATE = paper.MAX_DELAY + 1


def table1_rows(reading, *, n_runs: int, seed: int, delays=paper.TABLE1_DELAYS, progress: bool = True) -> list[dict]:
    """One dict per delay (steps): the paper's values beside ours."""
    dt = reading.sim_plant().dt
    n_steps = paper.TABLE1_ONSETS[1] + round(reading.post_attack_s / dt)
    rows = []
    for steps in delays:
        delay_s = round(steps * dt, 1)
        m, tau, onset, _ = run_scenario(reading, StepDelay(delay=steps, start=paper.TABLE1_ONSETS), n_runs=n_runs,
                                        n_steps=n_steps, seed=seed, progress=progress, description=f"{delay_s} s")
        paper_add, paper_pfa = paper.TABLE1[delay_s]
        rows.append(dict(delay_s=delay_s, paper_add_s=paper_add, add_s=m.add, add_se_s=m.add_se,
                         conditional_add_s=m.conditional_add, conditional_add_se_s=m.conditional_add_se,
                         censored=m.n_censored, paper_pfa=paper_pfa, pfa=m.pfa, pfa_low=m.pfa_low,
                         pfa_high=m.pfa_high, false_alarm_rate_per_step=m.false_alarm_rate_per_step,
                         pre_onset_steps=int(np.maximum(onset - FIRST_UPDATE, 0).sum()),
                         no_false_alarm_200s=false_alarm_free(tau, onset, FIG6_ONSET), runs=m.n_runs))
    return rows


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    args = parser_with_common_args(__doc__, runs=5000, module="experiments.table1",
                                   files="table1_<reading>.csv and .png", prog=prog).parse_args(argv)
    reading = reading_of(args)
    start = time.perf_counter()
    rows = table1_rows(reading, n_runs=args.runs, seed=args.seed, progress=not args.no_progress)
    elapsed = time.perf_counter() - start
    print(f"Table I, reading '{args.reading}'; {args.runs} runs per delay, seed {args.seed}")
    print(f"{'delay':>6} {'ADD paper':>10} {'ADD ours (Def. 2)':>18} {'E[tau-t*|tau>=t*]':>18} {'cens.':>6} "
          f"{'PFA paper':>10} {'PFA ours [95% CI]':>26} {'FA/step':>9}")
    for r in rows:
        print(f"{r['delay_s']:6.1f} {r['paper_add_s']:10.2f} {r['add_s']:10.3f} ± {r['add_se_s']:5.3f} "
              f"{r['conditional_add_s']:18.2f} {r['censored']:6d} {r['paper_pfa']:10.4f} "
              f"{r['pfa']:8.4f} [{r['pfa_low']:.4f}, {r['pfa_high']:.4f}] {r['false_alarm_rate_per_step']:9.2e}")
    csv_path = args.out / f"table1_{args.reading}.csv"
    write_csv(csv_path, rows)
    outputs = [csv_path]
    if (plt := pyplot()) is not None:
        outputs.append(_plot(plt, rows, args.out / f"table1_{args.reading}.png", args.reading))
    fit = table1_score(rows, reading)
    worst = fit["worst"]
    print(f"distance to Table I (experiments/fit_score.py; ~1 = within Monte Carlo and rounding error): "
          f"{fit['score']:.3g}, worst cell {worst['cell']} at {worst['delay_s']:.1f} s ({worst['term']:.3g})")
    print(f"{len(rows) * args.runs} runs in {elapsed:.1f} s")
    footer("table1", argv, outputs)


def _plot(plt, rows, path, reading):
    delays = [r["delay_s"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax1.plot(delays, [r["paper_add_s"] for r in rows], "o--", label="paper Table I")
    ax1.errorbar(delays, [r["add_s"] for r in rows], yerr=[2 * r["add_se_s"] for r in rows], fmt="s-",
                 label="ours, Def. 2")
    ax1.plot(delays, [r["conditional_add_s"] for r in rows], "^-", label="ours, true detections only")
    ax1.set(xlabel="injected delay [s]", ylabel="ADD [s]", yscale="log", title=f"Detection delay ({reading})")
    ax2.plot(delays, [r["paper_pfa"] for r in rows], "o--", label="paper Table I")
    ax2.errorbar(delays, [r["pfa"] for r in rows],
                 yerr=[[r["pfa"] - r["pfa_low"] for r in rows], [r["pfa_high"] - r["pfa"] for r in rows]],
                 fmt="s-", label="ours (95% Wilson)")
    ax2.set(xlabel="injected delay [s]", ylabel="PFA per episode", yscale="log", title="False-alarm probability")
    for ax in (ax1, ax2):
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    return save_figure(plt, fig, path)


if __name__ == "__main__":
    run_command(main, note=NOTHING_WRITTEN)
