"""Detector benchmark leaderboard: every detector on every scenario of the default families (or those asked for), at
its defaults and calibrated to a common false-alarm budget, beside sentinel cheats and null, perfect, asymptotic
(``bound``) and, on the populations, calibrated-oracle reference rows.

    python -m experiments.leaderboard [--runs 1000] [--calibration-runs 2000] [--detector SPEC ...]
                                      [--family realistic] [--plant NAME | --all-plants] [--scenario NAME]
                                      [--workers 2] [--task-timeout 600]
                                      [--scheduler tcp://HOST:PORT] [--learned MODEL.zip] [--out results/leaderboard]

Families (suite v4): ``population`` (the ranking family: every run draws its own human driver, with reaction lag
and noisy perception, and its own true plant from ranges around the nominal loop, ``delay_env.population``; the
detectors are given the nominal plant), ``shifted`` (loops beyond those ranges, reported beside it: what a
deployment meets) and ``paper`` (the literal model of the paper, kept for reproduction; its artefacts let the
sentinel detectors win); ``--family realistic`` adds the nominal loop alone (suite v3's ranking family).
Calibrated = per scenario, the threshold whose false-alarm probability over the scenario's own pre-onset exposure
is within ``--fa-budget`` with 95 % confidence (Clopper-Pearson, from ``--calibration-runs`` no-attack runs); the
held-out PFA is measured on the scenario's own runs. Columns: ADD (Def. 2; censored runs counted at the horizon,
marked ">=" when more than 5 % are censored), the delay of true detections, detection rate, per-episode PFA with
a Wilson 95 % interval, ARL (mean time to the first false alarm, exposure / false alarms, with an exact
interval), per-step false-alarm rate, censored runs, microseconds per run-step. The work is split into chunks of
runs (``--chunk-runs``), run on isolated local worker processes or, with ``--scheduler``, on a Dask cluster. A
detector that cannot be imported or built, raises, hangs past ``--task-timeout``, kills its process or breaks the
detector protocol (NaN/inf, wrong shapes) becomes a FAILED row; the others go on. After a detector's first
timeout or worker death its remaining tasks fail at once with the same cause. A board with any FAILED row exits
with status 1 once its report is written (usage errors: 2). Finished chunks are cached under ``<out>/cache``
(content-addressed: the key holds the declared versions of the detector, physics, scenarios and board, the
installed numerical packages, a plug-in's module file, the scenario and every parameter), so a rerun or an
interrupted run (Ctrl-C) only computes what is missing. Writes ``leaderboard.md``, ``.csv``, ``.json``, ``.html``
(one self-contained page: figures embedded, sortable tables, a section per family that opens with its ranking
across scenarios), ``add_vs_arl_<family>.png`` and ``add_bars_<family>.png`` into ``--out``, replacing the
previous board there (use one ``--out`` per configuration to keep several).

Plants: the car by default; ``--plant NAME`` (repeatable) or ``--all-plants`` (the full board) runs the same
scenarios, in steps of each plant's sampling time, on other plants of the zoo (``delay_env.PLANTS``; each
family calibrated on its own plant, with its own bound row); with several plants the report ranks the
detectors across them (mean rank by calibrated ADD over plants x scenarios of the realistic family, with a
bootstrap interval). Rows carry ``plant``; families on other plants are named ``plant/family``.

Put your detector on the board: any class with ``reset(n_runs, x0=None)``, ``update(u_prev, y_t)`` and a
``threshold`` (see ``detectors/protocol.py``), e.g. ``--detector mypackage.mymodule:MyDetector
--detector-kwargs '{"threshold": 0.5}'``. A ``plant`` argument, if the constructor has one, gets the
scenario's plant (the car by default).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from delay_env import PLANTS
from delay_env.arguments import (
    command_parser,
    json_object,
    open_unit_float,
    positive_float,
    positive_int,
    provenance,
    run_command,
)
from detectors.registry import BUILTIN, DEFAULT, OPT_IN
from experiments.board.bound import BOUND_VERSION
from experiments.board.cache import ResultCache
from experiments.board.calibration import CONFIDENCE
from experiments.board.compute import leaderboard
from experiments.board.report import (
    attach_adaptive,
    board_family,
    display_name,
    family_rankings,
    group_of,
    oracle_lines,
    oracle_ratios,
    plant_ranking,
    ranking_lines,
    write_reports,
)
from experiments.board.scheduling import (
    DEFAULT_TASK_TIMEOUT_S,
    backend,
    dask_cluster,
    in_process,
    process_pool,
    stop_interrupted,
)
from experiments.board.suite import (
    DEFAULT_FAMILIES,
    FAMILIES,
    FAMILY_VERSIONS,
    SUITE_VERSION,
    calibration_scenario,
    default_suite,
)
from experiments.board.work import detector_identity, numbers_identity
from experiments.stress.report import STRESS_RESULTS, adaptive_stealth

__all__ = ["dask_cluster", "in_process", "leaderboard", "main", "process_pool"]

#: The family whose scenarios rank the detectors (``meta.ranking``, across plants with several).
RANKING_FAMILY = "population"

def versions(detectors: list[tuple[str, str]]) -> dict:
    """The declared versions and packages behind the board's numbers (its ``meta.versions``)."""
    return {**numbers_identity(), "families": dict(FAMILY_VERSIONS), "bound": BOUND_VERSION,
            "detectors": {spec: detector_identity(spec) for spec, _ in detectors}}


def summary(rows: list[dict]) -> str:
    """Per family, the calibrated detectors' ADD / detection rate per scenario (PFA on the clean one), the
    bound; one FAILED line per failure."""
    lines = []
    board = [r for r in rows if r["variant"] == "calibrated" and r["status"] == "ok"]
    for family in dict.fromkeys(group_of(r) for r in board):
        mine = [r for r in board if group_of(r) == family]
        scenarios = list(dict.fromkeys(r["scenario"] for r in mine))
        names = list(dict.fromkeys(display_name(r) for r in mine))
        width = max([len(n) for n in names] + [8])
        lines.append(f"{family}: calibrated detectors, ADD (Def. 2) [s] / detection rate (PFA without attack):")
        lines.append(f"{'detector':<{width}}" + "".join(f"{s:>15}" for s in scenarios))
        references = {name: {r["scenario"]: r["add_s"] for r in rows if group_of(r) == family
                             and r["detector"] == name and r["status"] == "ok"} for name in ("oracle", "bound")}
        for name in names:
            cells = []
            for s in scenarios:
                r = next((r for r in mine if display_name(r) == name and r["scenario"] == s), None)
                if r is None:
                    cells.append("FAILED")
                elif r["add_s"] is None:
                    cells.append(f"PFA {r['pfa']:.3f}")
                else:
                    cells.append(f"{'>=' if r['add_is_lower_bound'] else ''}{r['add_s']:.2f}/{r['detection_rate']:.2f}")
            lines.append(f"{name:<{width}}" + "".join(f"{c:>15}" for c in cells))
        for reference, adds in references.items():
            if adds:
                lines.append(f"{reference:<{width}}" + "".join(
                    f"{'--' if adds.get(s) is None else f'{adds[s]:.2f}':>15}" for s in scenarios))
    failures: dict[tuple[str, str], list[str]] = {}
    for r in rows:
        if r["status"] != "ok":
            failures.setdefault((display_name(r), r["error"]), []).append(
                f"{group_of(r)}/{r['scenario']} ({r['variant']})")
    for (name, error), where in failures.items():
        lines.append(f"FAILED {name} on {', '.join(where)}: {error}")
    if not board:
        lines.append("no detector produced a calibrated result (see the FAILED lines)")
    return "\n".join(lines)


def parse_args(argv: list[str] | None, prog: str | None = None) -> argparse.Namespace:
    parser = command_parser(__doc__, prog=prog or "python -m experiments.leaderboard")
    parser.add_argument("--runs", type=positive_int, default=1000, help="runs per scenario")
    parser.add_argument("--calibration-runs", type=positive_int, default=2000,
                        help="no-attack runs per family that set the calibrated thresholds (>= 299 to certify a "
                             "1 %% budget at all)")
    parser.add_argument("--chunk-runs", type=positive_int, default=100, help="runs per work chunk (task)")
    parser.add_argument("--detector", action="append", default=None,
                        help=f"detector spec: a built-in name ({', '.join(BUILTIN)}) or package.module:Class; "
                             f"repeatable (default: all built-ins but {', '.join(OPT_IN)})")
    parser.add_argument("--detector-kwargs", action="append", type=json_object, default=None,
                        help="JSON object of constructor arguments of the --detector at the same position")
    parser.add_argument("--fa-budget", type=open_unit_float, default=0.01,
                        help="false-alarm budget of the calibrated variant: per scenario, the probability of a "
                             "false alarm over its pre-onset exposure, certified with 95 %% confidence")
    parser.add_argument("--workers", type=positive_int, default=2, help="local worker processes")
    parser.add_argument("--task-timeout", type=positive_float, default=DEFAULT_TASK_TIMEOUT_S,
                        help="seconds one task (a detector on one chunk) may run before it fails")
    parser.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://127.0.0.1:8786 "
                                                          "(default: local worker processes)")
    parser.add_argument("--family", action="append", default=None, choices=FAMILIES,
                        help="scenario family, repeatable (default: paper, population and shifted; 'population' "
                             "is the ranking family, whose runs each draw their loop from ranges around the "
                             "realistic one, 'shifted' loops beyond those ranges, 'paper' the literal model of the "
                             "paper, kept for reproduction, 'realistic' the nominal loop alone)")
    parser.add_argument("--plant", action="append", default=None, choices=list(PLANTS),
                        help="plant of the zoo, repeatable (default: the car; delay_env.PLANTS)")
    parser.add_argument("--all-plants", action="store_true",
                        help="the full board: every plant of the zoo (ranked across plants in the report)")
    parser.add_argument("--scenario", action="append", default=None,
                        help="run only this scenario (repeatable; its calibration scenario always runs); one of: "
                             + ", ".join(dict.fromkeys(s.name for s in default_suite() if not s.is_calibration)))
    parser.add_argument("--learned", type=Path, default=None,
                        help="path of a trained agents model.zip: adds a 'learned' attack scenario")
    parser.add_argument("--out", type=Path, default=Path("results/leaderboard"),
                        help="output folder (its previous board is replaced; the cache is kept)")
    parser.add_argument("--stress-test", type=Path, default=None,
                        help="stress-test JSON whose strongest attacks fill the adaptive-stealth column (default: "
                             + " or ".join(str(p) for p in STRESS_RESULTS) + ", the first that exists and was "
                             "computed by this code at this budget)")
    parser.add_argument("--no-cache", action="store_true", help="compute everything afresh, store nothing")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    args = parser.parse_args(argv)
    if args.all_plants and args.plant:
        parser.error("--all-plants: give it or --plant, not both")
    args.plants = tuple(PLANTS) if args.all_plants else tuple(dict.fromkeys(args.plant or ["car"]))
    if args.learned is not None and "car" not in args.plants:
        parser.error("--learned: a learned attacker runs on the car; add --plant car")
    kwargs = args.detector_kwargs or []
    specs = args.detector or list(DEFAULT)
    if len(kwargs) > len(specs):
        parser.error(f"--detector-kwargs: given {len(kwargs)} times for {len(specs)} --detector")
    if args.learned is not None and not args.learned.is_file():
        parser.error(f"--learned: {args.learned} is not a file")
    names = list(dict.fromkeys(s.name for s in default_suite(families=FAMILIES) if not s.is_calibration)) + ["learned"]
    for name in args.scenario or []:
        if name not in names:
            parser.error(f"--scenario: unknown scenario {name!r}; choose from {', '.join(names)}")
    for spec in specs:
        if ":" not in spec and spec not in BUILTIN:
            parser.error(f"--detector: unknown detector {spec!r}; built-ins: {', '.join(BUILTIN)}, or give "
                         "package.module:Class")
    kwargs = [json.dumps(k, sort_keys=True) for k in kwargs] + ["{}"] * (len(specs) - len(kwargs))
    args.detectors = list(zip(specs, kwargs, strict=True))
    return args


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    args = parse_args(argv, prog)
    command = provenance("experiments.leaderboard", argv)
    cache = None if args.no_cache else ResultCache(args.out / "cache")
    submit, client = backend(args.scheduler, args.workers, args.task_timeout)
    start = time.perf_counter()
    families = tuple(dict.fromkeys(args.family or DEFAULT_FAMILIES))
    suite = default_suite(None if args.learned is None else str(args.learned), families=families, plants=args.plants)
    if args.scenario:
        chosen = [s for s in suite if s.name in args.scenario]
        suite = [s for s in suite if s in chosen or any(calibration_scenario(suite, c) == s for c in chosen)]
    try:
        rows, curves = leaderboard(args.detectors, suite, runs=args.runs, calibration_runs=args.calibration_runs,
                                chunk_runs=args.chunk_runs, fa_budget=args.fa_budget, submit=submit, cache=cache,
                                progress=not args.no_progress)
    except KeyboardInterrupt:
        stop_interrupted(cache, "chunks")
    finally:
        if client is not None:
            client.close()
    found, stress_notes = adaptive_stealth([args.stress_test] if args.stress_test else STRESS_RESULTS,
                                           {f: args.fa_budget for f in families})
    attach_adaptive(rows, found)
    failed = sorted({display_name(r) for r in rows if r["status"] != "ok"})
    ranking_family = RANKING_FAMILY if RANKING_FAMILY in families else "realistic"
    meta = {"suite_version": SUITE_VERSION, "runs": args.runs, "calibration_runs": args.calibration_runs,
            "fa_budget": args.fa_budget, "families": sorted({s.family for s in suite}),
            "plants": list(args.plants), "command": command,
            "task_timeout_s": args.task_timeout, "versions": versions(args.detectors),
            "succeeded": len({display_name(r) for r in rows if r["status"] == "ok" and r["variant"] != "reference"}),
            "failed": failed, "curves": curves, "ranking": plant_ranking(rows, ranking_family),
            "rankings": family_rankings(rows), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "oracle_ratios": oracle_ratios(rows),
            "descriptions": {f"{board_family(s.family, s.plant_name)}/{s.name}": s.description for s in suite},
            "stress_test": stress_notes, "seconds": time.perf_counter() - start}
    outputs = write_reports(rows, args.out, meta)
    print(summary(rows))
    for ranking in meta["rankings"].values():
        print("\n".join(ranking_lines(ranking, min_plants=1)))
    if meta["oracle_ratios"]:
        print("\n".join(oracle_lines(meta["oracle_ratios"])))
    if any("INFEASIBLE" in (r["note"] or "") for r in rows):
        needed = math.ceil(math.log(1 - CONFIDENCE) / math.log(1 - args.fa_budget))
        print(f"WARNING: {args.calibration_runs} calibration runs cannot certify a false-alarm budget of "
              f"{args.fa_budget:g} with {CONFIDENCE:.0%} confidence (even with no false alarm); the calibrated "
              f"thresholds lie above every calibration run. Use --calibration-runs >= {needed}.")
    print(f"{meta['seconds']:.0f} s; wrote " + ", ".join(str(p) for p in outputs))
    print(f"command: {command}")
    if failed:
        print(f"FAILED rows for {len(failed)} detector(s): {', '.join(failed)} (exit status 1)")
        raise SystemExit(1)


if __name__ == "__main__":
    run_command(main)
