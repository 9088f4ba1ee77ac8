"""Fig. 6 of the paper: one trajectory of the nominal probability, 0.2 s delay from 200 s.

    python -m experiments.trajectory [--reading literal] [--seed 0] [--out results]

Plots pi^0_t with the threshold xi = 0.4 and the paper's threshold band (0.28, 0.9). Writes
``trajectory_<reading>.csv/.png``.
"""

from __future__ import annotations

import numpy as np

from delay_env import StepDelay, paper, simulate
from delay_env.arguments import run_command
from delay_env.plotting import pyplot, save_figure
from experiments.common import (
    NOTHING_WRITTEN,
    footer,
    parser_with_common_args,
    reading_of,
    write_csv,
)

ONSET_STEP = 2000  # 200 s


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    args = parser_with_common_args(__doc__, runs=None, module="experiments.trajectory",
                                   files="trajectory_<reading>.csv and .png", progress=False,
                                   prog=prog).parse_args(argv)
    reading = reading_of(args)
    plant = reading.sim_plant()
    n_steps = ONSET_STEP + round(reading.post_attack_s / plant.dt)
    traj = simulate(plant, reading.controller(), StepDelay(delay=2, start=ONSET_STEP), 1, n_steps, args.seed,
                    noise_after_channel=reading.noise_after_channel)
    det = reading.detector()
    xi = det.threshold
    stat = det.run(traj.u, traj.y, x0=traj.x[:, 0] if reading.initial_estimate == "true" else None).statistic[0]
    t = np.arange(n_steps) * plant.dt
    before, after = stat[11:ONSET_STEP], stat[ONSET_STEP:]
    print(f"Single trajectory (Fig. 6), reading '{args.reading}', seed {args.seed}")
    print(f"  mean pi0 before the attack {before.mean():.3f}, after {after.mean():.3f}")
    print(f"  alarms (pi0 <= {xi}): {int((before <= xi).sum())} steps before the onset, "
          f"{int((after <= xi).sum())} after; first at {t[np.argmax(stat <= xi)]:.1f} s")
    csv_path = args.out / f"trajectory_{args.reading}.csv"
    write_csv(csv_path, [dict(t_s=float(a), nominal_probability=float(b), delay_steps=int(c))
                         for a, b, c in zip(t, stat, traj.delay[0], strict=True)])
    outputs = [csv_path]
    if (plt := pyplot()) is not None:
        path = args.out / f"trajectory_{args.reading}.png"
        fig, ax = plt.subplots(figsize=(9, 3.5))
        ax.plot(t, stat, lw=0.6, label=r"$\pi^0_t$")
        for level, style in zip(paper.THRESHOLD_BAND, ("--", "--"), strict=True):
            ax.axhline(level, ls=style, color="gray")
        ax.axhline(xi, color="red", lw=0.8, label=rf"threshold $\xi = {xi:g}$")
        ax.axvline(ONSET_STEP * plant.dt, color="k", lw=0.8, label="attack onset")
        ax.set(xlabel="time [s]", ylabel="nominal probability", ylim=(0, 1),
               title=f"Fig. 6: single trajectory, 0.2 s delay from 200 s ({args.reading}); band {paper.THRESHOLD_BAND}")
        ax.legend(fontsize=8, loc="lower left")
        outputs.append(save_figure(plt, fig, path))
    footer("trajectory", argv, outputs)


if __name__ == "__main__":
    run_command(main, note=NOTHING_WRITTEN)
