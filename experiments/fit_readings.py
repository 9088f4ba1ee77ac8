"""Search over combinations of readings of Sec. VI for the one whose Table I is closest to the paper's.

    python -m experiments.fit_readings [--runs 100] [--confirm-runs 5000] [--top 3] [--generations 20]
                                       [--workers 2] [--seed 0] [--out results/fit_readings]

Every combination of the discrete open points of :class:`experiments.readings.Reading` in :data:`GRID`
(where the controller acts, the Markov model among delayed modes, the meaning of p1, the initial estimate,
the driver's gain, the filter's process noise, the simulated sensor noise) is run on all twelve Table I
rows with ``--runs`` runs, scored by :mod:`experiments.fit_score` (about 1 = within Monte Carlo and rounding
error). Then CMA-ES (``cma``, population 8, ``--generations``) optimises the continuous points (the driver's
gain, the simulated and the filter's process and sensor noise, log-scaled, :data:`CONTINUOUS`) from the
best combination, with its discrete points fixed and the same runs (common random numbers). The ``--top``
best of the grid and the optimiser's best are confirmed with ``--confirm-runs`` runs. Candidates run as
tasks on isolated worker processes, cached under ``<out>/cache`` (an interrupted search resumes, the
optimiser included: its steps are deterministic). Writes ``fit_readings.csv`` and ``fit_readings.json``
(strict JSON) into ``--out``.
"""

from __future__ import annotations

import time
from pathlib import Path

from delay_env.arguments import command_parser, non_negative_int, positive_int, provenance, run_command
from delay_env.results import strict_json, write_atomic
from experiments.board.cache import ResultCache
from experiments.board.scheduling import backend, execute, stop_interrupted
from experiments.common import write_csv
from experiments.fit_score import CONTINUOUS, GRID, Candidate, candidates, decode, encode, run_candidate
from experiments.readings import Reading

FAILED_SCORE = 1e12  # what the optimiser is told for a candidate that cannot run


def optimise(base: Candidate, generations: int, seed: int, run) -> tuple[dict, list[dict]]:
    """CMA-ES over the continuous readings from ``base``; ``run(candidates, label)`` returns their results.
    Returns every evaluated candidate's result and the best score per generation."""
    import cma

    es = cma.CMAEvolutionStrategy(encode(base), 0.2, {"bounds": [0.0, 1.0], "popsize": 8, "seed": seed + 1,
                                                      "verbose": -9})
    evaluated: dict = {}
    curve = []
    for generation in range(generations):
        points = es.ask()
        batch = [decode(x, base, base.runs) for x in points]
        results = run(batch, f"optimiser {generation + 1}/{generations}")
        evaluated.update(results)
        es.tell(points, [results[c]["score"] if results[c]["status"] == "ok" else FAILED_SCORE for c in batch])
        ok = [r["score"] for r in evaluated.values() if r["status"] == "ok"]
        curve.append({"generation": generation + 1, "best_score": min(ok) if ok else None})
    return evaluated, curve


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    parser = command_parser(__doc__, prog=prog or "python -m experiments.fit_readings")
    parser.add_argument("--runs", type=positive_int, default=100, help="runs per Table I row in the search, >= 1")
    parser.add_argument("--confirm-runs", type=positive_int, default=5000, help="runs per row for the best, >= 1")
    parser.add_argument("--top", type=positive_int, default=3, help="candidates confirmed, >= 1")
    parser.add_argument("--generations", type=non_negative_int, default=20,
                        help="CMA-ES generations on the continuous points (population 8); 0: grid only")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="simulation seed, >= 0")
    parser.add_argument("--workers", type=positive_int, default=2, help="local worker processes")
    parser.add_argument("--out", type=Path, default=Path("results/fit_readings"),
                        help="output folder; a rerun replaces its reports (finished candidates stay in <out>/cache)")
    parser.add_argument("--no-cache", action="store_true", help="compute everything afresh, store nothing")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    args = parser.parse_args(argv)
    command = provenance("experiments.fit_readings", argv)
    cache = None if args.no_cache else ResultCache(args.out / "cache")
    submit, _ = backend(None, args.workers, 3600.0, preload=("experiments.fit_score", "experiments.table1"))
    start = time.perf_counter()
    try:
        grid = candidates(args.runs, args.seed)
        searched = execute(run_candidate, grid, cache, submit, not args.no_progress, "search")
        ranked = sorted((c for c in grid if searched[c]["status"] == "ok"), key=lambda c: searched[c]["score"])
        optimised, curve = {}, []
        if args.generations and ranked:
            optimised, curve = optimise(ranked[0], args.generations, args.seed, lambda batch, label: execute(
                run_candidate, batch, cache, submit, not args.no_progress, label))
        found = sorted((c for c in optimised if optimised[c]["status"] == "ok"), key=lambda c: optimised[c]["score"])
        cheap = ranked[: args.top] + found[:1]
        best = [Candidate(c.fields, args.confirm_runs, args.seed) for c in cheap]
        confirmed = execute(run_candidate, best, cache, submit, not args.no_progress, "confirmation")
    except KeyboardInterrupt:
        stop_interrupted(cache, "candidates")
    columns = [*GRID, *(name for name in CONTINUOUS if name not in GRID)]
    defaults = {name: getattr(Reading(), name) for name in columns}
    rows = [{"stage": stage, **{k: dict(c.fields).get(k, defaults[k]) for k in columns}, "runs": c.runs,
             "status": r["status"], "error": r["error"], "score": r.get("score"),
             "worst_cell": f"{r['worst']['cell']} {r['worst']['delay_s']} s" if r["status"] == "ok" else None}
            for stage, results in (("grid", {c: searched[c] for c in grid}), ("optimiser", optimised),
                                   ("confirmation", confirmed)) for c, r in results.items()]
    print(f"{len(grid)} combinations and {len(optimised)} optimiser points x 12 rows x {args.runs} runs; the best "
          f"{args.top} of the grid and the optimiser's best confirmed at {args.confirm_runs}:")
    for low, c in zip(cheap, best, strict=True):
        r = confirmed[c]
        text = (f"score {r['score']:.3g} (worst {r['worst']['cell']} at {r['worst']['delay_s']} s)"
                if r["status"] == "ok" else f"FAILED {r['error']}")
        print(f"  {'optimiser' if low in optimised else 'grid'}: {c.label}: {text}; at {args.runs} runs "
              f"{(optimised if low in optimised else searched)[low]['score']:.3g}")
    args.out.mkdir(parents=True, exist_ok=True)
    outputs = [args.out / "fit_readings.csv", args.out / "fit_readings.json"]
    write_csv(outputs[0], rows)
    write_atomic(outputs[1], strict_json({"meta": {"command": command, "grid": {k: list(v) for k, v in GRID.items()},
                                                   "continuous_log10_bounds": {k: list(v) for k, v in
                                                                               CONTINUOUS.items()},
                                                   "optimiser_curve": curve, "seconds": time.perf_counter() - start},
                                          "rows": rows, "confirmed": [{**dict(c.fields), **confirmed[c]}
                                                                      for c in best]}))
    print(f"{time.perf_counter() - start:.0f} s; wrote " + ", ".join(str(p) for p in outputs))
    print(f"command: {command}")


if __name__ == "__main__":
    run_command(main)
