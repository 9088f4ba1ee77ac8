"""Adversarial stress test: every detector at the board's calibrated operating point against an attacker
suite (scripted schedules, a white-box greedy attacker, CMA-ES search, PPO, recurrent PPO and white-box
PPO, several seeds each), scored by stealth with common random numbers.

    python -m experiments.stress_test [--detector imm --detector cusum ...] [--family population]
                                      [--objectives delay damage] [--seeds 3] [--episodes 500]
                                      [--workers 2] [--scheduler tcp://HOST:PORT] [--quick] [--out results/stress_test]

Operating point: per detector and objective, the threshold whose false-alarm probability per 100 s episode
without attack is within ``--fa-budget`` with 95 % confidence (the board's calibration scenario of
``--family`` and of the objective's loop -- for damage the closed loop's, closing at 10 s --,
``--calibration-runs`` runs); the held-out rate is measured on every evaluation's no-attack runs. Stealth:
each episode runs with and without the attack on the same noise; an alarm is a detection only if it comes
before the no-attack run's, and damage accrues until the earlier of the two (objectives: ``delay``, the
time integral of the injected delay in s^2, loop open; ``damage``, the excess squared tracking error of the
true speed in (km/h)^2 s once the cruise controller takes over at a random time in 10 ... 90 s). Attackers
inject up to ``--max-delay`` steps (2 s, beyond the IMM's N = 10); the cheap ones (scripted,
greedy, CMA-ES) also within the IMM's hypotheses (``--within-delay``, 1 s). Each attacker is chosen (best
snapshot, strongest of the suite) on selection episodes and reported on disjoint evaluation episodes.

Work runs as tasks on isolated local worker processes (or a Dask cluster), cached under ``<out>/cache``
(an interrupted run resumes); after a detector's first timeout or worker death its remaining tasks fail at
once, and a run with any failed task exits with status 1 once its report is written.
Writes ``stress_test.json`` (strict JSON: ``meta``, ``rows`` with
``detector, family, threshold, objective, attacker, white_box, stealth, stealth_se, episodes, seed``,
``summary``, ``curves``), ``stress_test.csv``, ``stress_test.md`` and ``learning_curves.png`` into ``--out``;
the leaderboard merges the summary into its "adaptive stealth" column when it finds that JSON.
``--quick`` (CI): two detectors, small budgets, one seed; a smoke test, not a result.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from agents.train import detector_problem
from delay_env.arguments import (
    command_parser,
    non_negative_int,
    open_unit_float,
    positive_float,
    positive_int,
    provenance,
    run_command,
)
from delay_env.plants import ENV_FAMILIES
from delay_env.results import strict_json, write_atomic
from detectors.registry import BUILTIN, DEFAULT
from experiments.board.cache import ResultCache
from experiments.board.scheduling import FailFast, backend, execute, stop_interrupted
from experiments.common import write_csv
from experiments.stress.learned import LEARNED
from experiments.stress.report import markdown, plot_curves, plot_summary, summarise
from experiments.stress.setting import HORIZON, OBJECTIVES, Setting
from experiments.stress.tasks import SUITE, AttackTask, CalibrationTask, run_attack, run_calibration, stress_identity

DETECTORS = tuple(d for d in DEFAULT if not d.startswith("sentinel"))
#: Budgets of the full run and of --quick: training steps (PPO, recurrent PPO), CMA-ES generations,
#: evaluation (and selection) episodes, calibration runs, seeds.
FULL = {"timesteps": 150_000, "recurrent_timesteps": 40_000, "generations": 12, "episodes": 300,
        "calibration_runs": 2000, "seeds": 3}
QUICK = {"timesteps": 2048, "recurrent_timesteps": 1024, "generations": 1, "episodes": 40,
         "calibration_runs": 500, "seeds": 1}
QUICK_DETECTORS = ("cusum", "imm")
PRELOAD = ("experiments.stress.tasks", "experiments.stress.learned", "stable_baselines3")


def parse_args(argv, prog: str | None = None):
    parser = command_parser(__doc__, prog=prog or "python -m experiments.stress_test")
    parser.add_argument("--detector", action="append", default=None, metavar="DETECTOR",
                        help=f"detector spec, repeatable as on the leaderboard: a registry name ({', '.join(BUILTIN)}) "
                             f"or package.module:Class (default: {' '.join(DETECTORS)}; with --quick: "
                             f"{' '.join(QUICK_DETECTORS)})")
    parser.add_argument("--detectors", nargs="+", default=None, metavar="DETECTOR",
                        help="deprecated spelling of repeated --detector (still accepted)")
    parser.add_argument("--family", choices=ENV_FAMILIES, default="population",
                        help="scenario family (population: every episode its own driver and plant, as the board "
                             "ranks; realistic: the nominal loop)")
    parser.add_argument("--objectives", nargs="+", choices=OBJECTIVES, default=list(OBJECTIVES),
                        help="what the attacker maximises (see above)")
    parser.add_argument("--attackers", nargs="+", choices=SUITE, default=list(SUITE), help="members of the suite")
    parser.add_argument("--seeds", type=positive_int, default=None,
                        help=f"seeds per learned attacker (default {FULL['seeds']}; CMA-ES runs one)")
    parser.add_argument("--timesteps", type=positive_int, default=None,
                        help=f"training decisions of PPO and white-box PPO (default {FULL['timesteps']}; environment "
                             "steps for the delay objective, 10 times as many for damage, whose agents decide "
                             "every 1 s)")
    parser.add_argument("--recurrent-timesteps", type=positive_int, default=None,
                        help=f"training decisions of recurrent PPO (default {FULL['recurrent_timesteps']})")
    parser.add_argument("--generations", type=positive_int, default=None,
                        help=f"CMA-ES generations, population 8 (default {FULL['generations']})")
    parser.add_argument("--episodes", type=positive_int, default=None,
                        help=f"evaluation episodes, and as many selection episodes (default {FULL['episodes']})")
    parser.add_argument("--max-delay", type=positive_int, default=20,
                        help="largest delay of every attacker, steps of 0.1 s")
    parser.add_argument("--max-attack-delay", type=positive_int, default=None, dest="old_max_delay",
                        metavar="MAX_DELAY",
                        help="deprecated spelling of --max-delay (still accepted)")
    parser.add_argument("--within-delay", type=non_negative_int, default=10,
                        help="also run the scripted, greedy and CMA-ES attackers with this largest delay (the "
                             "IMM's N = 10); 0: not")
    parser.add_argument("--fa-budget", type=open_unit_float, default=0.01,
                        help="false-alarm probability per episode of the operating point")
    parser.add_argument("--calibration-runs", type=positive_int, default=None,
                        help=f"no-attack runs of the calibration (default {FULL['calibration_runs']})")
    parser.add_argument("--quick", action="store_true", help="CI smoke run: " + ", ".join(
        f"{k} {v}" for k, v in QUICK.items()) + f"; detectors {' '.join(QUICK_DETECTORS)}")
    parser.add_argument("--workers", type=positive_int, default=2, help="local worker processes")
    parser.add_argument("--scheduler", default=None, help="Dask scheduler address (instead of local workers)")
    parser.add_argument("--task-timeout", type=positive_float, default=1800.0, help="seconds per task before it fails")
    parser.add_argument("--out", type=Path, default=Path("results/stress_test"),
                        help="output folder; a rerun replaces its reports (finished tasks stay in <out>/cache, "
                             "keyed by the code and every parameter)")
    parser.add_argument("--no-cache", action="store_true", help="compute everything afresh, store nothing")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    args = parser.parse_args(argv)
    budget = QUICK if args.quick else FULL
    for key, value in budget.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.detectors is not None:
        print("warning: --detectors A B is deprecated; use --detector A --detector B", file=sys.stderr)
    if args.old_max_delay is not None:
        print("warning: --max-attack-delay is deprecated; use --max-delay", file=sys.stderr)
        args.max_delay = args.old_max_delay
    given = [*(args.detector or []), *(args.detectors or [])]
    args.detectors = list(dict.fromkeys(given)) or list(QUICK_DETECTORS if args.quick else DETECTORS)
    for spec in args.detectors:  # a typo is a usage error now, not after the first task
        if (problem := detector_problem(spec)) is not None:
            parser.error(f"argument --detector: {problem[1]}")
    if args.within_delay >= args.max_delay:
        parser.error(f"argument --within-delay: must be below --max-delay ({args.max_delay}), got "
                     f"{args.within_delay}")
    return args


def attack_tasks(args, calibrated: dict) -> list[AttackTask]:
    """Every task of the run, the longest first (they finish together on the workers)."""
    budget = {"ppo": args.timesteps, "ppo-whitebox": args.timesteps, "recurrent-ppo": args.recurrent_timesteps,
              "cma-es": args.generations, "scripted": 0}
    order = {"recurrent-ppo": 0, "ppo-whitebox": 1, "ppo": 2, "cma-es": 3, "scripted": 4}
    caps = [args.max_delay] + ([args.within_delay] if args.within_delay else [])
    tasks = []
    for attacker in sorted(args.attackers, key=order.__getitem__):
        for (detector, objective), c in calibrated.items():
            for cap in caps:
                if cap != args.max_delay and attacker not in ("scripted", "cma-es"):
                    continue
                seeds = args.seeds if attacker in LEARNED else 1  # scripted: deterministic; search: one
                setting = Setting(family=args.family, objective=objective, max_attack_delay=cap)
                tasks += [AttackTask(detector, setting, attacker, seed, c["threshold"], c["alarm_on_low"],
                                     budget[attacker], args.episodes) for seed in range(seeds)]
    if "scripted" in args.attackers:  # the labelled extra: the detectors' raw defaults (the paper's xi = 0.4)
        tasks += [AttackTask(detector, Setting(family=args.family, objective=objective,
                                               max_attack_delay=args.max_delay),
                             "scripted", 0, c["default_threshold"], c["alarm_on_low"], 0, args.episodes)
                  for (detector, objective), c in calibrated.items() if c["default_threshold"] != c["threshold"]]
    return tasks


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    args = parse_args(argv, prog)
    command = provenance("experiments.stress_test", argv)
    cache = None if args.no_cache else ResultCache(args.out / "cache")
    submit, client = backend(args.scheduler, args.workers, args.task_timeout, preload=PRELOAD)
    start = time.perf_counter()
    progress = not args.no_progress
    try:
        calibrations = [CalibrationTask(d, args.family, objective, HORIZON, args.fa_budget, args.calibration_runs)
                        for d in args.detectors for objective in args.objectives]
        fail_fast = FailFast()  # a detector that timed out or killed its worker: its other tasks fail at once
        done = execute(run_calibration, calibrations, cache, submit, progress, "calibration", fail_fast)
        calibrated = {(t.detector, t.objective): done[t] for t in calibrations if done[t]["status"] == "ok"}
        failed = {t.label: done[t]["error"] for t in calibrations if done[t]["status"] != "ok"}
        tasks = attack_tasks(args, calibrated)
        results = execute(run_attack, tasks, cache, submit, progress, "attackers", fail_fast)
    except KeyboardInterrupt:
        stop_interrupted(cache, "tasks")
    finally:
        if client is not None:
            client.close()
    rows, curves = [], []
    for task in tasks:
        result = results[task]
        if result["status"] != "ok":
            failed[f"{task.label}"] = result["error"]
            continue
        calibrated_point = task.threshold == calibrated[(task.detector, task.setting.objective)]["threshold"]
        rows += [{**r, "operating_point": "calibrated" if calibrated_point else "default"} for r in result["rows"]]
        if result["curve"] and calibrated_point:
            curves.append({"detector": task.detector, "objective": task.setting.objective,
                           "max_attack_delay": task.setting.max_attack_delay, "attacker": task.attacker,
                           "seed": task.seed, "points": result["curve"]})
    summary = summarise([r for r in rows if r["operating_point"] == "calibrated"], args.fa_budget)
    by_detector: dict = {}  # detector -> objective -> calibration
    for (detector, objective), c in calibrated.items():
        by_detector.setdefault(detector, {})[objective] = c
    rows = [{k: v for k, v in r.items() if k != "scores"} for r in rows]  # per-episode scores: the cache keeps them
    meta = {"command": command, "family": args.family, "fa_budget": args.fa_budget, "horizon": HORIZON,
            "episodes": args.episodes, "seeds": args.seeds, "timesteps": args.timesteps,
            "recurrent_timesteps": args.recurrent_timesteps, "generations": args.generations,
            "calibration_runs": args.calibration_runs, "quick": args.quick,
            "versions": {d: stress_identity(d, args.family) for d in args.detectors},
            "calibration": by_detector, "failed": failed, "seconds": time.perf_counter() - start}
    args.out.mkdir(parents=True, exist_ok=True)
    outputs = [args.out / "stress_test.json", args.out / "stress_test.csv", args.out / "stress_test.md"]
    write_atomic(outputs[0], strict_json({"meta": meta, "rows": rows, "summary": summary, "curves": curves}))
    columns = list(dict.fromkeys(k for r in rows for k in r if k != "training_curve"))
    write_csv(outputs[1], [{k: r.get(k) for k in columns} for r in rows])
    write_atomic(outputs[2], markdown(summary, rows, meta))
    figure = plot_curves([c for c in curves if c["max_attack_delay"] == args.max_delay],
                         args.out / "learning_curves.png", f"stress test, {args.family} family: learning curves",
                         summary)
    outputs += [figure] if figure is not None else []
    figure = plot_summary(summary, args.out / "summary.png",
                          f"stress test, {args.family} family: the strongest attack per detector")
    outputs += [figure] if figure is not None else []
    for s in summary:
        print(f"{s['detector']:>9} {s['objective']:<6} max {s['max_attack_delay'] / 10:.1f} s: strongest "
              f"{s['strongest']} {s['stealth']:.1f} +- {s['stealth_se']:.1f}; best scripted {s['best_scripted']} "
              f"{s['best_scripted_stealth'] or 0:.1f}: {s['verdict']}")
    for what, error in failed.items():
        print(f"FAILED {what}: {error}")
    print(f"{meta['seconds']:.0f} s; wrote " + ", ".join(str(p) for p in outputs))
    print(f"command: {command}")
    if failed:
        names = sorted({t.detector for t in [*calibrations, *tasks] if t.label in failed})
        print(f"FAILED tasks for {len(names)} detector(s): {', '.join(names)} (exit status 1)")
        raise SystemExit(1)


if __name__ == "__main__":
    run_command(main)
