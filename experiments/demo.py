"""Demo: simulate clean and attacked cruise-control runs, run the paper's IMM detector, print a summary.

    python -m experiments.demo [--runs 200] [--delay 2] [--onset-s 100] [--horizon-s 200] [--seed 0]
"""

from __future__ import annotations

import time

import numpy as np

from delay_env import NoAttack, ProportionalController, StepDelay, cruise_control, paper, simulate
from delay_env.arguments import (
    command_parser,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    run_command,
)
from detectors.metrics import evaluate
from detectors.registry import load_detector
from experiments.common import footer

#: The table's header: the names of :class:`detectors.metrics.DetectionMetrics` (Def. 2 ADD, Def. 3 PFA).
HEADER = (f"{'scenario':<9} {'runs':>5} {'PFA (Def. 3)':>13} {'alarms/step':>13} {'detected':>9} "
          f"{'ADD (Def. 2)':>13} {'delay of true':>14} {'censored':>9}\n"
          f"{'':<9} {'':>5} {'per episode':>13} {'before onset':>13} {'':>9} {'[s]':>13} {'detections [s]':>14} "
          f"{'':>9}")


#: What the columns mean, printed under the table (tau: a run's first alarm, t*: its onset; Sec. II-B).
LEGEND = """\
columns: PFA = share of runs whose first alarm comes before the onset (a false alarm; Def. 3, with a 95 % interval in
  the leaderboard); alarms/step = share of pre-onset steps with the alarm on; detected = share of attacked runs
  whose first alarm is at or after the onset; ADD = mean of max(0, tau - t*) over the attacked runs, a false
  alarm counting 0 (Def. 2); delay of true detections = mean of tau - t* over the detected runs; censored = the
  number of attacked runs with no alarm at all (counted at the horizon in ADD)."""


def summarise(name: str, alarm: np.ndarray, onset: np.ndarray, dt: float) -> str:
    """One table row of :func:`detectors.metrics.evaluate` on ``alarm`` (n_runs, n_steps) and the onsets
    (n_runs,; ``>= n_steps``: not attacked), steps of ``dt`` seconds; "n/a" where a metric is undefined."""
    m = evaluate(alarm, onset, dt)

    def cell(value: float, width: int, digits: int) -> str:
        return f"{value:{width}.{digits}f}" if np.isfinite(value) else f"{'n/a':>{width}}"

    return (f"{name:<9} {m.n_runs:5d} {m.pfa:13.3f} {cell(m.false_alarm_rate_per_step, 13, 4)} "
            f"{cell(m.detection_rate, 9, 3)} {cell(m.add, 13, 2)} {cell(m.conditional_add, 14, 2)} "
            f"{m.n_censored:9d}")


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    parser = command_parser(__doc__, prog=prog or "python -m experiments.demo")
    parser.add_argument("--runs", type=positive_int, default=200, help="runs per scenario, >= 1")
    parser.add_argument("--delay", type=positive_int, default=2, help="injected delay in steps of 0.1 s, >= 1")
    parser.add_argument("--onset-s", type=non_negative_float, default=100.0,
                        help="attack onset in seconds, >= 0 and before the end of --horizon-s")
    parser.add_argument("--horizon-s", type=positive_float, default=200.0,
                        help="simulated time in seconds, at least one step (0.1 s)")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="experiment seed, >= 0")
    args = parser.parse_args(argv)

    plant, controller = cruise_control(), ProportionalController()
    n_steps = round(args.horizon_s / plant.dt)
    onset = round(args.onset_s / plant.dt)
    if n_steps < 1:
        parser.error(f"argument --horizon-s: must be at least one step ({plant.dt} s), got {args.horizon_s}")
    if onset >= n_steps:
        parser.error(f"argument --onset-s: must lie before the end of the horizon (--horizon-s {args.horizon_s:g}), "
                     f"got {args.onset_s:g}")
    detector = load_detector("imm", plant=plant, **paper.IMM)
    print(f"Cruise control (paper Sec. VI-A), IMM detector N={paper.MAX_DELAY}, p1={paper.P1}, pi0={paper.PI0}, "
          f"xi={paper.THRESHOLD}; "
          f"{args.runs} runs x {args.horizon_s:g} s per scenario, seed {args.seed}")
    print(HEADER)
    start = time.perf_counter()
    steps = 0
    for name, schedule in [("clean", NoAttack()), ("attacked", StepDelay(delay=args.delay, start=onset))]:
        traj = simulate(plant, controller, schedule, args.runs, n_steps, seed=args.seed)
        res = detector.run(traj.u, traj.y, x0=traj.x[:, 0])
        print(summarise(name, res.alarm, traj.onset, plant.dt))
        steps += traj.n_runs * traj.n_steps
    print(LEGEND)
    attacked = evaluate(res.alarm, traj.onset, plant.dt)
    if attacked.pfa == 1.0:
        print(f"Here every attacked run raised a false alarm before the onset at {args.onset_s:g} s, so none counts "
              "as detected and ADD is 0 by Def. 2: the detector alarms, but not because of the attack.")
    print(f"{steps / (time.perf_counter() - start):,.0f} simulated+detected run-steps/s")
    print("Note: the per-episode false-alarm probability is far above the paper's Table I (about 0.005); "
          "see docs/design.md 'Reproduction caution'.")
    footer("demo", argv, [])


if __name__ == "__main__":
    run_command(main, note="nothing to keep (the demo writes no files)")
