"""Search over combinations of readings of Sec. VI for the one whose Table I is closest to the paper's.

    python -m experiments.fit_readings [--runs 100] [--confirm-runs 5000] [--top 3] [--workers 2]
                                       [--seed 0] [--out results/fit_readings]

Every combination of the discrete open points of :class:`experiments.readings.Reading` in :data:`GRID`
(where the controller acts, the Markov model among delayed modes, the meaning of p1, the initial estimate,
the driver's gain, the filter's process noise, the simulated sensor noise) is run on all twelve Table I
rows with ``--runs`` runs, scored by :mod:`experiments.fit_score` (about 1 = within Monte Carlo and rounding
error), and the ``--top`` best are confirmed with ``--confirm-runs`` runs. Candidates run as tasks on
isolated worker processes, cached under ``<out>/cache`` (an interrupted search resumes). Writes
``fit_readings.csv`` and ``fit_readings.json`` (strict JSON) into ``--out``. A grid only: the continuous
points (gains, noise scales) are sampled at two values each, not optimised.
"""

from __future__ import annotations

import time
from pathlib import Path

from delay_env.arguments import command_parser, non_negative_int, positive_int, provenance, run_command
from delay_env.results import strict_json, write_atomic
from experiments.board.cache import ResultCache
from experiments.board.scheduling import backend, execute, stop_interrupted
from experiments.common import write_csv
from experiments.fit_score import GRID, Candidate, candidates, run_candidate


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    parser = command_parser(__doc__, prog=prog or "python -m experiments.fit_readings")
    parser.add_argument("--runs", type=positive_int, default=100, help="runs per Table I row in the search, >= 1")
    parser.add_argument("--confirm-runs", type=positive_int, default=5000, help="runs per row for the best, >= 1")
    parser.add_argument("--top", type=positive_int, default=3, help="candidates confirmed, >= 1")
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
        best = [Candidate(c.fields, args.confirm_runs, args.seed) for c in ranked[: args.top]]
        confirmed = execute(run_candidate, best, cache, submit, not args.no_progress, "confirmation")
    except KeyboardInterrupt:
        stop_interrupted(cache, "candidates")
    rows = [{**dict(c.fields), "runs": c.runs, "status": r["status"], "error": r["error"],
             "score": r.get("score"), "worst_cell": f"{r['worst']['cell']} {r['worst']['delay_s']} s"
             if r["status"] == "ok" else None}
            for results in (searched, confirmed) for c, r in results.items()]
    print(f"{len(grid)} combinations x 12 rows x {args.runs} runs; best {args.top} confirmed at {args.confirm_runs}:")
    for cheap, c in zip(ranked, best, strict=False):
        r = confirmed[c]
        text = (f"score {r['score']:.3g} (worst {r['worst']['cell']} at {r['worst']['delay_s']} s)"
                if r["status"] == "ok" else f"FAILED {r['error']}")
        print(f"  {c.label}: {text}; at {args.runs} runs {searched[cheap]['score']:.3g}")
    args.out.mkdir(parents=True, exist_ok=True)
    outputs = [args.out / "fit_readings.csv", args.out / "fit_readings.json"]
    write_csv(outputs[0], rows)
    write_atomic(outputs[1], strict_json({"meta": {"command": command, "grid": {k: list(v) for k, v in GRID.items()},
                                                   "seconds": time.perf_counter() - start},
                                          "rows": rows, "confirmed": [{**dict(c.fields), **confirmed[c]}
                                                                      for c in best]}))
    print(f"{time.perf_counter() - start:.0f} s; wrote " + ", ".join(str(p) for p in outputs))
    print(f"command: {command}")


if __name__ == "__main__":
    run_command(main)
