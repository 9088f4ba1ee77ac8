"""Search over combinations of readings of Sec. VI for the one whose numbers are closest to the paper's.

    python -m experiments.fit_readings [--runs 100] [--confirm-runs 5000] [--top 3] [--generations 20]
                                       [--optimiser-runs N] [--start READING] [--workers 2] [--seed 0]
                                       [--out results/fit_readings]

Every combination of the simulated open points of :class:`experiments.readings.Reading` in :data:`GRID`
(where the controller acts, the Markov model among delayed modes, the meaning of p1, the initial estimate,
where the sensor noise enters, the driver's gain, the filter's process noise, the simulated sensor noise,
a 10 s burn-in for "when detection starts") is run on all twelve Table I rows with ``--runs`` runs, on
Figs. 3/4's scenario at five p1 and on Sec. VI-B's attack level (50 runs each, the paper's), and scored by
:mod:`experiments.fit_score` against Table I, the claim of Figs. 3/4, Sec. VI-B's 0.20 and 0.28 and Fig. 6
(about 1 = within the errors) under every way the paper may have averaged (:data:`SCORING_GRID`: the ADD
convention, false alarms per episode or per step). Then CMA-ES (``cma``, population 8, ``--generations``)
optimises the continuous points (the driver's gain, the simulated and the filter's process and sensor noise,
log-scaled, :data:`CONTINUOUS`) from the best combination (or ``--start``), with its discrete points and
conventions fixed and common random numbers (``--optimiser-runs`` per row). The ``--top`` best combinations
and the optimiser's best are confirmed with ``--confirm-runs`` runs. Candidates run as tasks on isolated
worker processes, cached under ``<out>/cache`` (an interrupted search resumes, the optimiser included: its
steps are deterministic). Writes ``fit_readings.csv`` and ``fit_readings.json`` (strict JSON) into ``--out``.
"""

from __future__ import annotations

import time
from pathlib import Path

from delay_env.arguments import command_parser, non_negative_int, positive_int, provenance, run_command
from delay_env.results import strict_json, write_atomic
from experiments.board.cache import ResultCache
from experiments.board.scheduling import backend, execute, stop_interrupted
from experiments.common import write_csv
from experiments.fit_score import LITERAL, TARGETS
from experiments.reading_search import (
    CONTINUOUS,
    GRID,
    SCORING_GRID,
    Candidate,
    candidates,
    decode,
    encode,
    run_candidate,
    score_under,
)
from experiments.readings import READINGS, SCORING_FIELDS

FAILED_SCORE = 1e12  # what the optimiser is told for a candidate that cannot run


def optimise(base: Candidate, scoring: dict, generations: int, seed: int, run) -> tuple[dict, list[dict]]:
    """CMA-ES over the continuous readings from ``base``, scored under the conventions ``scoring``;
    ``run(candidates, label)`` returns their results. Returns every evaluated candidate's result and the best
    score per generation."""
    import cma

    es = cma.CMAEvolutionStrategy(encode(base), 0.2, {"bounds": [0.0, 1.0], "popsize": 8, "seed": seed + 1,
                                                      "verbose": -9})
    evaluated: dict = {}
    curve = []

    def score(result: dict) -> float:
        return score_under(result, scoring) if result["status"] == "ok" else FAILED_SCORE

    for generation in range(generations):
        points = es.ask()
        batch = [decode(x, base, base.runs) for x in points]
        results = run(batch, f"optimiser {generation + 1}/{generations}")
        evaluated.update(results)
        es.tell(points, [score(results[c]) for c in batch])
        curve.append({"generation": generation + 1, "best_score": min(map(score, evaluated.values()))})
    return evaluated, curve


def starting_point(name: str | None, best: Candidate, result: dict) -> tuple[Candidate, dict]:
    """The optimiser's start and scoring conventions: the reading ``name`` (its simulated points that differ
    from the literal reading, and its conventions) or, without one, the grid's ``best`` and its best
    conventions."""
    if name is None:
        return best, result["scores"][0]["conventions"]
    reading = READINGS[name]
    fields = tuple(sorted((f, getattr(reading, f)) for f in vars(LITERAL)
                          if f not in SCORING_FIELDS and getattr(reading, f) != getattr(LITERAL, f)))
    return Candidate(fields, best.runs, best.seed), {f: getattr(reading, f) for f in SCORING_GRID}


def _row(stage: str, candidate: Candidate, result: dict, columns: list[str], scoring: dict | None = None) -> dict:
    """One CSV row: the candidate's readings, its conventions (``scoring``, default its best) and scores."""
    defaults = {name: getattr(LITERAL, name) for name in columns}
    row = {"stage": stage, **{k: dict(candidate.fields).get(k, defaults[k]) for k in columns}, "runs": candidate.runs,
           "status": result["status"], "error": result["error"]}
    if result["status"] != "ok":
        return {**row, **dict.fromkeys(SCORING_GRID), "score": None,
                **{f"score_{target}": None for target in TARGETS}, "worst": None}
    fit = next(s for s in result["scores"] if scoring is None or s["conventions"] == scoring)
    worst = fit["worst"]
    where = worst.get("delay_s", worst.get("p1", ""))
    return {**row, **fit["conventions"], "score": fit["score"],
            **{f"score_{target}": value for target, value in fit["by_target"].items()},
            "worst": f"{worst['target']} {worst['cell']} {where}".strip()}


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    parser = command_parser(__doc__, prog=prog or "python -m experiments.fit_readings")
    parser.add_argument("--runs", type=positive_int, default=100, help="runs per Table I row in the search, >= 1")
    parser.add_argument("--confirm-runs", type=positive_int, default=5000, help="runs per row for the best, >= 1")
    parser.add_argument("--top", type=positive_int, default=3, help="candidates confirmed, >= 1")
    parser.add_argument("--generations", type=non_negative_int, default=20,
                        help="CMA-ES generations on the continuous points (population 8); 0: grid only")
    parser.add_argument("--optimiser-runs", type=positive_int, default=None,
                        help="runs per Table I row for the optimiser's points (default --runs; more runs, less noise "
                             "to fit)")
    parser.add_argument("--start", choices=sorted(READINGS), default=None,
                        help="start the optimiser from this reading (its points and conventions) instead of the "
                             "grid's best")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="simulation seed, >= 0")
    parser.add_argument("--workers", type=positive_int, default=2, help="local worker processes")
    parser.add_argument("--out", type=Path, default=Path("results/fit_readings"),
                        help="output folder; a rerun replaces its reports (finished candidates stay in <out>/cache)")
    parser.add_argument("--no-cache", action="store_true", help="compute everything afresh, store nothing")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    args = parser.parse_args(argv)
    command = provenance("experiments.fit_readings", argv)
    cache = None if args.no_cache else ResultCache(args.out / "cache")
    preload = ("experiments.reading_search",)
    submit, _ = backend(None, args.workers, 3600.0, preload=preload)
    start = time.perf_counter()
    try:
        grid = candidates(args.runs, args.seed)
        searched = execute(run_candidate, grid, cache, submit, not args.no_progress, "search")
        ranked = sorted((c for c in grid if searched[c]["status"] == "ok"), key=lambda c: searched[c]["score"])
        optimised, curve, scoring = {}, [], None
        if args.generations and ranked:
            base, scoring = starting_point(args.start, ranked[0], searched[ranked[0]])
            base = Candidate(base.fields, args.optimiser_runs or args.runs, args.seed)
            optimised, curve = optimise(base, scoring, args.generations, args.seed, lambda batch, label: execute(
                run_candidate, batch, cache, submit, not args.no_progress, label))
        found = sorted((c for c in optimised if optimised[c]["status"] == "ok"),
                       key=lambda c: score_under(optimised[c], scoring))
        cheap = ranked[: args.top] + found[:1]
        best = [Candidate(c.fields, args.confirm_runs, args.seed) for c in cheap]
        confirmed = execute(run_candidate, best, cache, submit, not args.no_progress, "confirmation")
    except KeyboardInterrupt:
        stop_interrupted(cache, "candidates")
    columns = [*GRID, *(name for name in CONTINUOUS if name not in GRID)]
    rows = [_row("grid", c, searched[c], columns) for c in grid]
    rows += [_row("optimiser", c, r, columns, scoring) for c, r in optimised.items()]
    rows += [_row("confirmation", c, confirmed[c], columns) for c in best]
    print(f"{len(grid)} combinations and {len(optimised)} optimiser points (Table I at {args.runs} runs per row); "
          f"the best {args.top} of the grid and the optimiser's best confirmed at {args.confirm_runs}:")
    for low, c in zip(cheap, best, strict=True):
        r = _row("", c, confirmed[c], columns)
        text = (f"score {r['score']:.3g} (worst {r['worst']}; "
                + ", ".join(f"{k[6:]} {v:.3g}" for k, v in r.items() if k.startswith("score_")) + ")"
                if r["status"] == "ok" else f"FAILED {r['error']}")
        cheap_score = (score_under(optimised[low], scoring) if low in optimised else searched[low]["score"])
        print(f"  {'optimiser' if low in optimised else 'grid'}: {c.label}: {text}; at {args.runs} runs "
              f"{cheap_score:.3g}")
    args.out.mkdir(parents=True, exist_ok=True)
    outputs = [args.out / "fit_readings.csv", args.out / "fit_readings.json"]
    write_csv(outputs[0], rows)
    meta = {"command": command, "grid": {k: list(v) for k, v in GRID.items()},
            "scoring_grid": {k: list(v) for k, v in SCORING_GRID.items()}, "optimiser_conventions": scoring,
            "continuous_log10_bounds": {k: list(v) for k, v in CONTINUOUS.items()}, "optimiser_curve": curve,
            "seconds": time.perf_counter() - start}
    write_atomic(outputs[1], strict_json({"meta": meta, "rows": rows,
                                          "confirmed": [{**dict(c.fields), **confirmed[c]} for c in best]}))
    print(f"{time.perf_counter() - start:.0f} s; wrote " + ", ".join(str(p) for p in outputs))
    print(f"command: {command}")


if __name__ == "__main__":
    run_command(main)
