"""Throughput of the simulator's kernels on the car (a scalar plant), per loop family.

    python -m experiments.bench_simulator [--runs 1000] [--steps 3000] [--repeats 3]

Prints run-steps per second of :func:`delay_env.simulate` with each ``LoopCore`` backend: the scalar
kernel (``auto``), the vector plants' kernel on the same scalar plant (``nd``) and the numpy reference
(on a tenth of the runs), for the paper's loop, the nominal driver (``realistic``) and the ranking
population; and whether the three give the same numbers bit for bit. The question it answers: can one
kernel serve scalar and vector plants without a loss (the scalar one is kept while ``nd`` is slower).
"""

from __future__ import annotations

import time

import numpy as np

from delay_env import RandomDelay, cruise_control, simulate
from delay_env.arguments import command_parser, positive_int, run_command
from delay_env.plant import HumanDriver, ProportionalController
from delay_env.population import POPULATIONS
from experiments.common import footer

BACKENDS = ("auto", "nd", "numpy")


def loops() -> dict[str, dict]:
    """The families' simulate() arguments (the operator hands over to the cruise controller at 100 s)."""
    return {
        "paper": {"controller": ProportionalController(closed_loop_from=1000)},
        "realistic": {"controller": HumanDriver(closed_loop_from=1000), "noise_after_channel": True},
        "population": {"controller": HumanDriver(closed_loop_from=1000), "noise_after_channel": True,
                       "population": POPULATIONS["population"]},
    }


def rate(runs: int, steps: int, repeats: int, backend: str, kwargs: dict) -> tuple[float, tuple]:
    """Best run-steps per second of ``repeats`` simulations, and the last one's records."""
    schedule = RandomDelay(low=1, high=10, start=200)
    simulate(cruise_control(), schedule=schedule, n_runs=2, n_steps=300, seed=0, backend=backend, **kwargs)
    best, traj = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        traj = simulate(cruise_control(), schedule=schedule, n_runs=runs, n_steps=steps, seed=0, backend=backend,
                        **kwargs)
        best = min(best, time.perf_counter() - start)
    assert traj is not None
    return runs * steps / best, (traj.x, traj.y, traj.u)


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    parser = command_parser(__doc__, prog=prog or "python -m experiments.bench_simulator")
    parser.add_argument("--runs", type=positive_int, default=1000, help="runs per simulation (numpy: a tenth)")
    parser.add_argument("--steps", type=positive_int, default=3000, help="steps per run")
    parser.add_argument("--repeats", type=positive_int, default=3, help="timings per backend (best kept)")
    args = parser.parse_args(argv)
    print(f"simulate(): {args.runs} runs x {args.steps} steps, M run-steps/s (best of {args.repeats})")
    print(f"{'family':12s}" + "".join(f"{b:>10s}" for b in BACKENDS) + "  nd/auto  same numbers", flush=True)
    for family, kwargs in loops().items():
        rates, records = {}, {}
        for backend in BACKENDS:
            runs = max(args.runs // 10, 1) if backend == "numpy" else args.runs
            rates[backend], records[backend] = rate(runs, args.steps, args.repeats, backend, kwargs)
        n = max(args.runs // 10, 1)
        same = all(np.array_equal(a[:n], b[:n]) for other in ("nd", "numpy")
                   for a, b in zip(records["auto"], records[other], strict=True))
        print(f"{family:12s}" + "".join(f"{rates[b] / 1e6:10.2f}" for b in BACKENDS)
              + f"  {rates['nd'] / rates['auto']:7.2f}  {same}")
    footer("bench_simulator", argv, [])


if __name__ == "__main__":
    run_command(main)
