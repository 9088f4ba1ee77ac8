"""Throughput of the IMM delay detector (paper configuration: N = 10) on a plant of the zoo (default the
paper's scalar car), and of every built-in detector's batch path.

    python -m experiments.bench_detector [--plant car] [--runs 2000] [--steps 5000] [--repeats 5] [--all]
                                         [--oracle RUNS]

Prints batched run-steps per second for the compiled kernel and for the numpy reference (and their
ratio), and the streaming single-run ``update`` cost in microseconds per step. Best of ``--repeats``
timings. Targets: >= 15 M run-steps/s on the car; on the two-state vehicle (``--plant
longitudinal_vehicle``) >= 5 M run-steps/s and >= 10x the numpy reference. With ``--all``, also
microseconds per run-step of every built-in detector of the registry (compiled batch path and numpy
reference, the cost that the leaderboard's ``us per run-step`` column shows, and streaming ``update`` on
:data:`STREAM_RUNS` runs at once, the cost an environment or the stress test pays). With ``--oracle RUNS``,
also microseconds per run-step of the calibrated oracle's compiled kernel (the board's reference row, one of
its largest costs) on RUNS runs of each attacked scenario of the ranking population.
"""

from __future__ import annotations

import inspect
import time
from functools import partial

import numpy as np

from delay_env import PLANTS, StepDelay, paper, simulate
from delay_env.arguments import command_parser, positive_int, run_command
from detectors import IMMDelayDetector
from detectors.registry import BUILTIN, load_detector
from experiments.common import footer

#: Runs updated together in the streaming column of ``--all`` (a vector environment's batch).
STREAM_RUNS = 16
STREAM_STEPS = 500


def best_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def stream_updates(detector, u: np.ndarray, y: np.ndarray, runs: int, steps: int) -> None:
    """``steps`` streaming updates of the first ``runs`` runs (after a first step)."""
    detector.reset(runs)
    detector.update(None, y[:runs, 0])
    for t in range(1, steps + 1):
        detector.update(u[:runs, t - 1], y[:runs, t])


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    parser = command_parser(__doc__, prog=prog or "python -m experiments.bench_detector")
    parser.add_argument("--plant", default="car", choices=list(PLANTS), help="plant of the zoo (delay_env.PLANTS)")
    parser.add_argument("--runs", type=positive_int, default=2000, help="runs of the batched benchmark, >= 1")
    parser.add_argument("--steps", type=positive_int, default=5000, help="steps per run, >= 2")
    parser.add_argument("--repeats", type=positive_int, default=5, help="timings of the batched kernel (best kept)")
    parser.add_argument("--stream-steps", type=positive_int, default=50_000,
                        help="streaming updates timed (at most --steps - 1)")
    parser.add_argument("--all", action="store_true",
                        help="also time every built-in detector of the registry (compiled and numpy batch paths)")
    parser.add_argument("--oracle", type=positive_int, default=None, metavar="RUNS",
                        help="also time the calibrated oracle on RUNS runs of each attacked population scenario")
    args = parser.parse_args(argv)
    if args.steps < 2:
        parser.error(f"argument --steps: must be >= 2 (the streaming benchmark needs a step after the first), "
                     f"got {args.steps}")

    model = PLANTS[args.plant]()
    plant = model.plant
    # Real data: attacked runs, tiled to the requested batch (the kernel's cost does not depend on values).
    traj = simulate(plant, model.controller("paper"), StepDelay(delay=2, start=args.steps // 2), 100, args.steps,
                    seed=0, x0=model.x0)
    reps = -(-args.runs // 100)
    u, y = (np.tile(series, (reps, 1, 1))[: args.runs] for series in (traj.u, traj.y))
    if plant.n_u == plant.n_y == 1:
        u, y = u[..., 0], y[..., 0]
    u, y = np.ascontiguousarray(u), np.ascontiguousarray(y)
    work = args.runs * args.steps

    fast = IMMDelayDetector(plant, **paper.IMM)
    fast.run(u[:2, :50], y[:2, :50])  # compile / load cache
    t_fast = best_time(lambda: fast.run(u, y), args.repeats)
    ref = IMMDelayDetector(plant, backend="numpy")
    ref_runs = min(args.runs, 1000)
    ref_steps = min(args.steps, 500)
    t_ref = best_time(lambda: ref.run(u[:ref_runs, :ref_steps], y[:ref_runs, :ref_steps]), 1)

    stream = IMMDelayDetector(plant)
    stream.reset(1)
    stream.update(None, y[0, :1])
    u_row, y_row = u[0], y[0]
    n = min(args.stream_steps, args.steps - 1)
    start = time.perf_counter()
    for t in range(1, n + 1):
        stream.update(u_row[t - 1 : t], y_row[t : t + 1])
    t_stream = (time.perf_counter() - start) / n

    fast_rate, ref_rate = work / t_fast, ref_runs * ref_steps / t_ref
    target = {"car": " (target >= 15)", "longitudinal_vehicle": " (target >= 5)"}.get(args.plant, "")
    print(f"IMM detector, N=10, plant {args.plant} (n_x {plant.n_x}, n_y {plant.n_y}, n_u {plant.n_u}), "
          f"{args.runs} runs x {args.steps} steps")
    print(f"  batched, {fast.backend} kernel   : {fast_rate / 1e6:8.2f} M run-steps/s{target}")
    print(f"  batched, numpy reference : {ref_rate / 1e6:8.2f} M run-steps/s ({ref_runs} runs x {ref_steps} steps)")
    print(f"  ratio                    : {fast_rate / ref_rate:8.1f} x"
          + (" (target >= 10)" if args.plant == "longitudinal_vehicle" else ""))
    print(f"  streaming update, 1 run  : {t_stream * 1e6:8.2f} us/step"
          + ("  (target <= 5)" if args.plant == "car" else ""))
    if args.all:
        print(f"every built-in detector, us per run-step: batch path ({args.runs} runs x {args.steps} steps; "
              f"numpy on {ref_runs} x {ref_steps}), streaming update ({STREAM_RUNS} runs at once):")
        stream_runs, stream_steps = min(STREAM_RUNS, args.runs), min(STREAM_STEPS, args.steps - 1)
        for name in BUILTIN:
            try:
                compiled = load_detector(name, plant=plant)
            except ValueError as err:  # a learned detector on another plant than its training one
                print(f"  {name:<16} n/a: {str(err)[:100]}")
                continue
            compiled.run(u[:2, :50], y[:2, :50])  # compile / load cache
            t_c = best_time(lambda det=compiled: det.run(u, y), args.repeats)
            has_backends = "backend" in inspect.signature(BUILTIN[name]).parameters  # learned: numpy only
            numpy_ref = load_detector(name, plant=plant, backend="numpy") if has_backends else compiled
            t_n = best_time(lambda det=numpy_ref: det.run(u[:ref_runs, :ref_steps], y[:ref_runs, :ref_steps]), 1)
            stream_updates(compiled, u, y, stream_runs, 2)  # compile / load cache
            t_s = best_time(lambda det=compiled: stream_updates(det, u, y, stream_runs, stream_steps), args.repeats)
            print(f"  {name:<16} compiled {1e6 * t_c / work:7.3f}   numpy {1e6 * t_n / (ref_runs * ref_steps):7.3f}"
                  f"   streaming {1e6 * t_s / (stream_runs * stream_steps):7.3f}")
    if args.oracle:
        bench_oracle(args.oracle, args.repeats)
    footer("bench_detector", argv, [])


def bench_oracle(runs: int, repeats: int) -> None:
    """Print the oracle kernel's microseconds per run-step on ``runs`` runs of each attacked scenario of the
    ranking population (each run with its own loop and its attack's delay path), with its converged
    covariances frozen (the default) and never frozen (every filter's own covariance, ``ORACLE_VERSION`` 3's
    numbers), and the largest relative difference of the two statistics. Best of ``repeats``."""
    from experiments.board.oracle import oracle_inputs, oracle_statistic
    from experiments.board.suite import default_suite

    print(f"calibrated oracle, compiled kernel, {runs} runs per scenario of the population, us per run-step:")
    print(f"  {'scenario':<20} {'frozen':>7} {'never':>7}  largest relative difference")
    totals = np.zeros(3)
    for scenario in default_suite(families=("population",)):
        if not scenario.attacked or scenario.schedule is None:
            continue
        models, u, y, x0, path, _ = oracle_inputs(scenario, 0, runs)
        inputs = (models, u, y, x0, path)
        seconds, statistics = [], []
        for tolerance in (None, -1.0):
            oracle_statistic(models[:1], u[:1, :20], y[:1, :20], x0[:1], path[:1, :20],
                             freeze_tolerance=tolerance)  # compile / load cache
            seconds.append(best_time(partial(oracle_statistic, *inputs, freeze_tolerance=tolerance), repeats))
            statistics.append(oracle_statistic(*inputs, freeze_tolerance=tolerance))
        frozen, never = statistics
        moved = float(np.max(np.abs(frozen - never) / np.maximum(np.abs(never), 1.0)))
        totals += (*seconds, y.size)
        print(f"  {scenario.name:<20} {1e6 * seconds[0] / y.size:7.3f} {1e6 * seconds[1] / y.size:7.3f}  {moved:.1e}")
    print(f"  {'all':<20} {1e6 * totals[0] / totals[2]:7.3f} {1e6 * totals[1] / totals[2]:7.3f}")


if __name__ == "__main__":
    run_command(main, note="nothing to keep (benchmarks write no files)")
