"""False-alarm probability of the IMM detector given its threshold (the paper's future work): a bound from the
one-step memory of the mode chain, checked against Monte Carlo over xi, p1 and pi0.

    python -m experiments.fa_bound [--runs 400] [--family paper] [--seed 0] [--out results]

Per step, ``P(pi0_t <= xi) <= (1 - m) / m * xi / (1 - xi)`` with ``m = min(1 - p0, p1)`` and ``p0 = p1 (1 -
pi0) / pi0`` (derivation in ``docs/reproduction.md``); per episode of n steps at most ``min(1, n x that)``.
Without attack, after a burn-in of 20 s, the command measures the per-step alarm rate (mean over runs with
its standard error: runs are independent, steps are not) and the probability of an alarm within 100 s,
for every (p1, pi0, xi) of the grid, beside the bounds. Writes ``fa_bound_<family>.csv`` and ``.png``.
"""

from __future__ import annotations

from pathlib import Path

from delay_env import NoAttack, cruise_control, simulate
from delay_env.arguments import command_parser, non_negative_int, positive_int, run_command
from delay_env.plant import FAMILIES, family_loop
from delay_env.plotting import pyplot, save_figure
from detectors.markov import check_p1_pi0, p0_from_p1
from detectors.metrics import mean_se, wilson_interval
from detectors.registry import load_detector
from experiments.common import NOTHING_WRITTEN, footer, out_help, write_csv

P1_GRID = (0.5, 0.9, 0.99, 0.999)
PI0_GRID = (0.5, 0.9, 0.99)
XI_GRID = (0.01, 0.05, 0.1, 0.2, 0.4, 0.6)
BURN_IN, EPISODE = 200, 1000  # steps: 20 s, then 100 s episodes


def per_step_bound(xi: float, p1: float, pi0: float) -> float:
    """Upper bound of ``P(pi0_t <= xi)`` at one step: ``(1 - m) / m * xi / (1 - xi)``, ``m = min(1 - p0, p1)``.

    The predicted nominal probability is a convex combination ``(1 - p0) pi0_{t-1} + p1 (1 - pi0_{t-1}) >= m``;
    an alarm needs the likelihood ratio of the delayed modes to the nominal one to reach ``m / (1 - m) (1 - xi)
    / xi``, and that ratio has mean 1 under the nominal model (Markov's inequality)."""
    p1, pi0 = check_p1_pi0(p1, pi0)
    m = min(1.0 - p0_from_p1(p1, pi0), p1)
    return float(min(1.0, (1.0 - m) / m * xi / (1.0 - xi)))


def measure(family: str, runs: int, seed: int, p1: float, pi0: float) -> list[dict]:
    """Monte Carlo per-step and per-episode false-alarm rates of the IMM without attack, for every xi."""
    plant = cruise_control()
    controller, after = family_loop(family)
    traj = simulate(plant, controller, NoAttack(), runs, BURN_IN + EPISODE, seed, noise_after_channel=after)
    det = load_detector("imm", plant=plant, p1=p1, pi0=pi0, threshold=0.5)
    statistic = det.run(traj.u[..., 0], traj.y[..., 0], x0=traj.x[:, 0, 0]).statistic[:, BURN_IN:]
    rows = []
    for xi in XI_GRID:
        alarm = statistic <= xi
        rate, rate_se = mean_se(alarm.mean(axis=1))
        episodes = int(alarm.any(axis=1).sum())
        low, high = wilson_interval(episodes, runs)
        bound = per_step_bound(xi, p1, pi0)
        rows.append({"family": family, "p1": p1, "pi0": pi0, "xi": xi, "per_step_rate": rate,
                     "per_step_rate_se": rate_se, "per_step_bound": bound, "holds": rate <= bound,
                     "tightness": rate / bound if bound > 0 else None, "episode_probability": episodes / runs,
                     "episode_low": low, "episode_high": high, "episode_bound": min(1.0, EPISODE * bound)})
    return rows


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    parser = command_parser(__doc__, prog=prog or "python -m experiments.fa_bound")
    parser.add_argument("--runs", type=positive_int, default=400, help="no-attack runs per (p1, pi0), >= 1")
    parser.add_argument("--family", choices=FAMILIES, default="paper", help="scenario family of the loop")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="simulation seed, >= 0")
    parser.add_argument("--out", type=Path, default=Path("results"),
                        help=out_help("fa_bound_<family>.csv and .png", "--runs or --seed"))
    args = parser.parse_args(argv)
    out = args.out
    rows = [row for p1 in P1_GRID for pi0 in PI0_GRID for row in measure(args.family, args.runs, args.seed, p1, pi0)]
    print(f"{'p1':>6} {'pi0':>5} {'xi':>5} | {'per-step MC':>18} {'bound':>9} {'MC/bound':>8} | "
          f"{'P(alarm in 100 s)':>17} {'bound':>6}")
    for r in rows:
        print(f"{r['p1']:6.3f} {r['pi0']:5.2f} {r['xi']:5.2f} | {r['per_step_rate']:9.2e} +- "
              f"{r['per_step_rate_se']:.1e} {r['per_step_bound']:9.2e} {r['tightness']:8.2f} | "
              f"{r['episode_probability']:17.3f} {r['episode_bound']:6.3f}{'' if r['holds'] else '  BOUND VIOLATED'}")
    held = sum(r["holds"] for r in rows)
    print(f"the per-step bound holds in {held} of {len(rows)} configurations")
    out.mkdir(parents=True, exist_ok=True)
    csv = out / f"fa_bound_{args.family}.csv"
    write_csv(csv, rows)
    outputs = [csv]
    plt = pyplot()
    if plt is not None:
        fig, axes = plt.subplots(1, len(PI0_GRID), figsize=(12, 3.6), sharey=True)
        for ax, pi0 in zip(axes, PI0_GRID, strict=True):
            for k, p1 in enumerate(P1_GRID):
                sel = [r for r in rows if r["p1"] == p1 and r["pi0"] == pi0]
                xs = [r["xi"] for r in sel]
                ax.errorbar(xs, [r["per_step_rate"] for r in sel], yerr=[1.96 * r["per_step_rate_se"] for r in sel],
                            color=f"C{k}", marker="o", ms=3, label=f"MC, p1 = {p1}")
                ax.plot(xs, [r["per_step_bound"] for r in sel], color=f"C{k}", ls="--", lw=1)
            ax.set(xscale="log", yscale="log", xlabel="threshold xi", title=f"pi0 = {pi0} (dashed: bound)")
        axes[0].set_ylabel("per-step false-alarm probability")
        axes[0].legend(fontsize=7)
        fig.suptitle(f"IMM false alarms without attack vs the bound ({args.family} family, {args.runs} runs)")
        outputs.append(save_figure(plt, fig, out / f"fa_bound_{args.family}.png"))
    footer("fa_bound", argv, outputs)


if __name__ == "__main__":
    run_command(main, note=NOTHING_WRITTEN)
