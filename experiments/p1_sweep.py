"""Figs. 3 and 4 of the paper: ADD and PFA of the IMM detector versus p1 in [0, 0.99].

    python -m experiments.p1_sweep [--runs 50] [--reading literal] [--seed 0] [--out results]

Scenario (Sec. VI-B): 0.2 s delay always from 250 s, xi = 0.4, pi0 = 0.9, 50 runs per p1. p1 = 0 uses the
reparametrised matrix, where p0 = 0 too: a reducible chain, not the regime of Proposition 2 (which needs
p0 > 0). Writes ``p1_sweep_<reading>.csv/.png``.
"""

from __future__ import annotations

from delay_env import StepDelay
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

P1_GRID = (0.0, 0.01, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99)
ONSET_STEP = 2500  # 250 s


def p1_rows(reading, *, n_runs: int, seed: int, p1s=P1_GRID, progress: bool = True) -> list[dict]:
    """ADD and PFA of the Figs. 3/4 scenario, one dict per p1."""
    n_steps = ONSET_STEP + round(reading.post_attack_s / reading.sim_plant().dt)
    rows = []
    for p1 in p1s:
        m, *_ = run_scenario(reading, StepDelay(delay=2, start=ONSET_STEP), n_runs=n_runs, n_steps=n_steps,
                             seed=seed, p1=p1, progress=progress, description=f"p1={p1}")
        rows.append(dict(p1=p1, add_s=m.add, add_se_s=m.add_se, conditional_add_s=m.conditional_add,
                         censored=m.n_censored, pfa=m.pfa, pfa_low=m.pfa_low, pfa_high=m.pfa_high,
                         false_alarm_rate_per_step=m.false_alarm_rate_per_step, runs=m.n_runs))
    return rows


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    args = parser_with_common_args(__doc__, runs=50, module="experiments.p1_sweep",
                                   files="p1_sweep_<reading>.csv and .png", prog=prog).parse_args(argv)
    reading = reading_of(args)
    rows = p1_rows(reading, n_runs=args.runs, seed=args.seed, progress=not args.no_progress)
    print(f"ADD and PFA vs p1 (Figs. 3/4), reading '{args.reading}'; {args.runs} runs, 0.2 s delay at 250 s")
    print(f"{'p1':>5} {'ADD [s]':>15} {'E[tau-t*|tau>=t*]':>18} {'cens.':>6} {'PFA [95% CI]':>24} {'FA/step':>9}")
    for r in rows:
        print(f"{r['p1']:5.2f} {r['add_s']:8.2f} ± {r['add_se_s']:4.2f} {r['conditional_add_s']:18.2f} "
              f"{r['censored']:6d} {r['pfa']:6.3f} [{r['pfa_low']:.3f}, {r['pfa_high']:.3f}] "
              f"{r['false_alarm_rate_per_step']:9.2e}")
    csv_path = args.out / f"p1_sweep_{args.reading}.csv"
    write_csv(csv_path, rows)
    outputs = [csv_path]
    if (plt := pyplot()) is not None:
        path = args.out / f"p1_sweep_{args.reading}.png"
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
        p1s = [r["p1"] for r in rows]
        ax1.errorbar(p1s, [r["add_s"] for r in rows], yerr=[2 * r["add_se_s"] for r in rows], fmt="s-",
                     label="ADD (Def. 2)")
        ax1.plot(p1s, [r["conditional_add_s"] for r in rows], "^-", label="true detections only")
        ax1.set(xlabel="p1", ylabel="ADD [s]", title=f"Fig. 3: ADD vs p1 ({args.reading})")
        ax2.errorbar(p1s, [r["pfa"] for r in rows],
                     yerr=[[r["pfa"] - r["pfa_low"] for r in rows], [r["pfa_high"] - r["pfa"] for r in rows]],
                     fmt="s-", label="ours (95% Wilson)")
        ax2.axhline(0.005, ls="--", color="gray", label="paper: < 0.005 for all p1")
        ax2.set(xlabel="p1", ylabel="PFA per episode", title="Fig. 4: PFA vs p1")
        for ax in (ax1, ax2):
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        outputs.append(save_figure(plt, fig, path))
    footer("p1_sweep", argv, outputs)


if __name__ == "__main__":
    run_command(main, note=NOTHING_WRITTEN)
