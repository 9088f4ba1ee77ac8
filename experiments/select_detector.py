"""Compare trained neural detectors on selection seeds, before one is shipped or put on the board.

    python -m experiments.select_detector MODEL.npz [MODEL.npz | SPEC ...] [--runs 500] [--calibration-runs 1000]

Choosing among training recipes by their leaderboard numbers would tune the network to the board's own
seeds. This command scores candidates on the board's realistic scenarios (the same schedules, horizons and
loops) re-seeded from :data:`SELECTION_SEED` on, below every training seed and far from the board's and the
stress test's (checked by ``experiments.seeds.check_disjoint``): the threshold is set so that at
most ``--fa-budget`` of the clean calibration runs raise a false alarm (empirical, no confidence bound: a
proxy of the board's calibration), then each attacked scenario's ADD (Def. 2: a false alarm counts 0, no
alarm the horizon) with its standard error, its difference from the first model's on the same runs (paired
standard error), and Table I's ADD per delay. Prints a table per model and the
run-steps per second of inference; ``--json PATH`` also writes the scores (after every model). A candidate
is a model file or any detector spec of ``load_detector`` whose alarm fires on a high statistic (e.g.
``detectors.loop_bank:LoopCUSUMDetector``, as a reference).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from agents.train_detector import TRAIN_SEED
from delay_env.arguments import command_parser, open_unit_float, positive_int, provenance, run_command

#: First selection seed: scenario ``i`` of the suite is re-seeded with ``SELECTION_SEED + i``.
SELECTION_SEED = TRAIN_SEED - 1000
SCENARIOS = ("table1", "ramp", "random", "intermittent", "replay", "beyond-N")
#: Quantiles of the clean calibration runs' peak statistic that are reported (the threshold is the 1 - budget one).
PEAK_QUANTILES = (0.5, 0.9, 0.99)
#: Training options a model's config records, reported with its scores (a command line depends on the defaults
#: of the day, the config does not).
RECIPE_KEYS = ("episodes", "steps", "iterations", "hidden", "batch", "learning_rate", "window", "lag_differences",
               "loop_bank", "onset_weight", "onset_steps", "hold_out", "seed")


def selection_suite() -> dict:
    """The realistic family's calibration scenario and open-loop attacked scenarios, re-seeded."""
    from experiments.board.suite import CALIBRATION, family_suite

    suite = {s.name: s for s in family_suite("realistic")}
    names = (CALIBRATION, *SCENARIOS)
    return {name: dataclasses.replace(suite[name], seed=SELECTION_SEED + i) for i, name in enumerate(names)}


def simulate_scenario(scenario, runs: int, seed: int | None = None):
    """The trajectory of runs ``0 ... runs - 1`` of ``scenario`` (its seed unless ``seed``): what
    ``scenario.simulate(0, runs)`` returns, with the delay paths."""
    from delay_env import simulate

    plant, controller, noise_after_channel = scenario.loop()
    return simulate(plant, controller, scenario.schedule, runs, scenario.n_steps,
                    scenario.seed if seed is None else seed, scenario.model().x0,
                    noise_after_channel=noise_after_channel, population=scenario.population)


def run_delays(alarm: np.ndarray, onset: np.ndarray, dt: float) -> np.ndarray:
    """Def. 2's delay of every run, ``max(0, tau - t*)`` in s (a false alarm counts 0, no alarm the horizon),
    of attacked runs' alarms (n_runs, n_steps)."""
    from detectors.metrics import first_alarm

    return np.maximum(first_alarm(alarm)[0] - onset, 0) * dt


def candidate(model: str | Path):
    """The detector of a candidate: a ``.npz`` model file (``neural:`` implied) or a ``load_detector`` spec."""
    from detectors.registry import load_detector, model_file

    spec = str(model)
    if Path(spec).suffix == ".npz" and model_file(spec) is None:
        spec = f"neural:{spec}"
    return load_detector(spec)


def score(model: str | Path, *, runs: int = 500, calibration_runs: int = 1000,
          fa_budget: float = 0.01) -> tuple[dict, dict[str, np.ndarray]]:
    """One candidate's selection scores (threshold, ADD [s] and its SE per scenario, Table I's ADD per delay)
    and the ADD of every run per scenario (the same runs for every candidate: compare them pairwise)."""
    from detectors.metrics import mean_se

    suite = selection_suite()
    detector = candidate(model)
    dt = suite["calibration"].loop()[0].dt
    start, steps = time.perf_counter(), 0
    clean = simulate_scenario(suite["calibration"], calibration_runs)
    peaks = detector.run(clean.u, clean.y).statistic.max(axis=1)
    steps += clean.y.size
    threshold = float(np.nextafter(np.quantile(peaks, 1.0 - fa_budget, method="higher"), np.inf))
    config = detector.model.config if hasattr(detector, "model") else {}
    recipe = {key: config[key] for key in RECIPE_KEYS if key in config}
    result: dict = {"model": str(model), "training_command": config.get("command"), "recipe": recipe,
                    "validation_loss": config["loss_curve"][-1][2] if config.get("loss_curve") else None,
                    "threshold": threshold,
                    "clean_peak_quantiles": dict(zip(PEAK_QUANTILES, np.quantile(peaks, PEAK_QUANTILES).tolist(),
                                                     strict=True)),
                    "scenarios": {}, "table1_per_delay": {}}
    adds = {}
    for name in SCENARIOS:
        scenario = suite[name]
        traj = simulate_scenario(scenario, runs)
        steps += traj.y.size
        add = run_delays(detector.run(traj.u, traj.y).statistic >= threshold, traj.onset, dt)
        result["scenarios"][name] = mean_se(add)
        adds[name] = add
        if name == "table1":
            delay = traj.delay[np.arange(runs), np.minimum(traj.onset, scenario.n_steps - 1)]
            result["table1_per_delay"] = {round(float(d) * dt, 1): mean_se(add[delay == d])[0]
                                          for d in np.unique(delay)}
    result["run_steps_per_s"] = steps / (time.perf_counter() - start)
    return result, adds


def main(argv: Sequence[str] | None = None, *, prog: str | None = None) -> None:
    parser = command_parser(__doc__, prog=prog or "python -m experiments.select_detector")
    parser.add_argument("models", nargs="+", help="model files (.npz) or detector specs")
    parser.add_argument("--runs", type=positive_int, default=500, help="runs per attacked scenario")
    parser.add_argument("--calibration-runs", type=positive_int, default=1000, help="clean runs for the threshold")
    parser.add_argument("--fa-budget", type=open_unit_float, default=0.01, help="false-alarm budget per run")
    parser.add_argument("--json", type=Path, default=None, help="also write the scores to this JSON file")
    args = parser.parse_args(argv)
    from detectors.metrics import mean_se
    from experiments.seeds import check_disjoint

    check_disjoint([s.seed for s in selection_suite().values()])
    for model in args.models:
        try:
            candidate(model)
        except ValueError as err:
            parser.error(f"models: {err}")
    results, first = [], None
    for model in args.models:
        r, adds = score(model, runs=args.runs, calibration_runs=args.calibration_runs, fa_budget=args.fa_budget)
        first = adds if first is None else first
        r["minus_first"] = {name: mean_se(adds[name] - first[name]) for name in SCENARIOS}
        results.append(r)
        cells = "  ".join(f"{name} {m:.2f}±{se:.2f}" for name, (m, se) in r["scenarios"].items())
        paired = "  ".join(f"{name} {m:+.2f}±{se:.2f}" for name, (m, se) in r["minus_first"].items())
        delays = " ".join(f"{d}:{m:.2f}" for d, m in r["table1_per_delay"].items())
        peaks = ", ".join(f"{q:g}: {v:.7g}" for q, v in r["clean_peak_quantiles"].items())
        print(f"{model}: threshold {r['threshold']:.7g} (clean peak quantiles {peaks}); ADD [s] {cells}"
              f"\n  minus the first model (paired) {paired}"
              f"\n  table1 per delay [s] {delays}\n  {r['run_steps_per_s']:,.0f} run-steps/s")
        if args.json is not None:  # after every model: an interrupted run keeps the finished ones
            args.json.parent.mkdir(parents=True, exist_ok=True)
            command = provenance("experiments.select_detector", argv)
            args.json.write_text(json.dumps({"command": command, "results": results}, indent=1))
    if args.json is not None:
        print(f"wrote {args.json}")


if __name__ == "__main__":
    run_command(main, note="the --json file holds the models scored so far; a rerun scores every model again")
