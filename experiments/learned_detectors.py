"""Learned detectors against the model-based detectors and the references: the tables of
docs/learned_detectors.md.

    python -m experiments.learned_detectors [--family population] [--runs 1000] [--out results/learned_detectors]

``--family population`` (the default, suite v4): runs the leaderboard (``experiments.leaderboard``, cached) on
the ranking population and the shifted one with the learned detectors refitted on the population's train
seeds (:data:`LEARNED_POPULATION`) and the model-based detectors; writes ``learned_detectors_population.md``,
``.json`` and ``.png`` into ``--out``: per scenario the calibrated ADD (Def. 2) with its standard error and
detection rate, the ratio to the calibrated oracle (with its interval) and the difference to the best
model-based detector, the same on ``shifted``, and what a deployment gets: the held-out false-alarm
probability, its worst parameter bin (flagged above the budget) and the false alarms on ``shifted`` at the
population's threshold.

``--family realistic`` (the suite-v3 study on the nominal loop): the shipped neural detector, the same network
trained with the replay family held out, the shipped PPO detector, the banks and the baselines. Writes
``learned_detectors.md`` and ``.json`` (ratio to the asymptotic reference and to the best baseline, the
generalisation check on the held-out family, training and inference cost, the neural detector's onset
response) and ``learned_detectors.png``, ``onset_response.png``.

Both add the stress test's adaptive attacks per detector when they find a stress-test JSON of that family
computed by this code (``python -m experiments.stress_test``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from delay_env.arguments import command_parser, positive_int, provenance, run_command
from delay_env.plotting import pyplot, save_figure
from detectors.learned_bank import SHIPPED_MODEL as LEARNED_BANK_MODEL
from detectors.learned_bank import LearnedBankModel
from detectors.mlp_bank import SHIPPED_MODEL as MLP_BANK_MODEL
from detectors.neural import SHIPPED_MODEL, GRUModel
from detectors.neural_bank import load_offsets, offset_key
from detectors.sb3 import CONFIG_NAME, SHIPPED_POLICY
from experiments.seeds import check_disjoint
from experiments.select_detector import SELECTION_SEED, run_delays, simulate_scenario
from experiments.stress.report import STRESS_RESULTS, Z95, usable_stress_results

MODELS = SHIPPED_MODEL.parent
HOLDOUT_FAMILY = "replay"
HOLDOUT_MODEL = Path(__file__).with_name("models") / f"neural_gru_without_{HOLDOUT_FAMILY}.npz"
def _relative(path: Path) -> str:
    """``path`` relative to the working directory when inside it (machine-independent rows), else absolute."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


#: Learned detectors: label -> registry spec.
LEARNED = {"neural": "neural", f"neural ({HOLDOUT_FAMILY} held out)": f"neural:{_relative(HOLDOUT_MODEL)}",
           "PPO detector": "ppo-detector", "learned bank": "learned-bank", "neural + bank": "neural-bank",
           f"neural + bank ({HOLDOUT_FAMILY} held out)": f"neural-bank:{_relative(HOLDOUT_MODEL)}",
           "MLP bank": "mlp-bank"}
#: The detectors measured against the issue's goals (each with its twin trained without HOLDOUT_FAMILY, or
#: trained on step attacks only).
GOAL_DETECTORS = ("neural", "neural + bank", "MLP bank")
#: Learned detectors trained on step attacks of delays 1 ... 20 steps only, open and closed loop, and the
#: board's scenarios with attacks outside that training (every one is held out for them; beyond-N's steps of
#: 15 and 20 steps are inside it).
STEP_TRAINED = ("learned bank", "MLP bank")
UNSEEN_BY_STEP_TRAINED = ("ramp", "random", "intermittent", "replay")
#: Model-based detectors: label -> registry spec. ``loop-cusum`` (:mod:`detectors.loop_bank`, not a board default)
#: also knows the driver model: what a model of the human is worth.
BASELINES = {"glr": "glr", "shiryaev": "shiryaev", "cusum": "cusum", "chi2": "chi2", "imm": "imm", "mht": "mht",
             "loop-cusum": "detectors.loop_bank:LoopCUSUMDetector"}
GOAL_RATIO = 1.5  # the neural detector's target: ADD within 1.5x of the bound on table1

#: Suite v4: the learned detectors refitted on the population's train seeds (label -> registry spec; the
#: default board's learned rows) and the model-based detectors of the default board.
LEARNED_POPULATION = {"neural": "neural-population", "learned bank": "learned-bank-population",
                      "PPO detector": "ppo-detector-population"}
MODEL_BASED = ("glr", "shiryaev", "cusum", "chi2", "imm", "mht", "consistency")
POPULATION_FAMILIES = ("population", "shifted")


def shipped_configs() -> dict[str, dict]:
    """The training config stored with each shipped learned model that exists, by label."""
    configs = {label: GRUModel.load(path).config for label, path in
               (("neural", SHIPPED_MODEL), (f"neural ({HOLDOUT_FAMILY} held out)", HOLDOUT_MODEL)) if path.is_file()}
    for label, path in (("learned bank", LEARNED_BANK_MODEL), ("MLP bank", MLP_BANK_MODEL)):
        if path.is_file():
            configs[label] = LearnedBankModel.load(path).config
    offsets = load_offsets()["offsets"]
    for gru in ("neural", f"neural ({HOLDOUT_FAMILY} held out)"):
        path = SHIPPED_MODEL if gru == "neural" else HOLDOUT_MODEL
        fitted = offsets.get(offset_key(path, LEARNED_BANK_MODEL)) if path.is_file() else None
        if fitted is not None and gru in configs and "learned bank" in configs:
            parts = (configs[gru], configs["learned bank"], fitted)  # train both, then fit the offset
            configs[gru.replace("neural", "neural + bank", 1)] = {
                "command": "; ".join(c["command"] for c in parts),
                "training_seconds": sum(c["training_seconds"] for c in parts),
                "data_seeds": [*parts[0]["data_seeds"], *parts[1]["data_seeds"], fitted["data_seed"]]}
    policy_config = SHIPPED_POLICY.with_name(CONFIG_NAME)
    if policy_config.is_file():
        configs["PPO detector"] = json.loads(policy_config.read_text())
    return configs


def training_seeds_of_shipped_models() -> dict[str, list[int]]:
    """The seeds each shipped learned model was trained on (from the configs stored with them)."""
    return {label: c.get("data_seeds", c.get("env_seeds")) for label, c in shipped_configs().items()}


def board(runs: int, out: Path, progress: bool) -> dict:
    """The leaderboard JSON of the learned detectors and the baselines (realistic family)."""
    from experiments import leaderboard

    argv = ["--family", "realistic", "--runs", str(runs), "--out", str(out)]
    for spec in (*LEARNED.values(), *BASELINES.values()):
        argv += ["--detector", spec]
    leaderboard.main(argv + ([] if progress else ["--no-progress"]))
    return json.loads((out / "leaderboard.json").read_text())


def _rows(data: dict) -> dict[tuple[str, str], dict]:
    return {(r["detector"], r["scenario"]): r for r in data["rows"]
            if r["family"] == "realistic" and r["variant"] in ("calibrated", "reference")}


def compare(data: dict) -> dict:
    """Per attacked scenario: every detector's calibrated ADD (with SE, detection rate, held-out PFA), the
    bound, the best baseline, and the learned detectors' ratios to both."""
    rows = _rows(data)
    scenarios = [s for s in dict.fromkeys(sc for _, sc in rows) if (("bound", s) in rows)]
    table = {}
    for scenario in scenarios:
        bound = rows[("bound", scenario)]["add_s"]
        cells = {}
        for label, spec in (*LEARNED.items(), *BASELINES.items()):
            r = rows.get((spec, scenario))
            cells[label] = None if r is None or r["status"] != "ok" else {
                "add_s": r["add_s"], "add_se_s": r["add_se_s"], "detection_rate": r["detection_rate"],
                "pfa": r["pfa"], "pfa_high": r["pfa_high"], "censored": r["censored"],
                "us_per_step": r["us_per_step"]}
        ok = {b: cells[b] for b in BASELINES if cells[b] is not None}
        best = min(ok, key=lambda b: ok[b]["add_s"]) if ok else None
        entry = {"bound_s": bound, "best_baseline": best, "detectors": cells}
        for label in LEARNED:
            c = cells[label]
            if c is None:
                continue
            c["to_bound"] = c["add_s"] / bound if bound else None
            if best is not None:
                b = ok[best]
                c["minus_best_s"] = c["add_s"] - b["add_s"]
                c["minus_best_se_s"] = math.hypot(c["add_se_s"] or 0.0, b["add_se_s"] or 0.0)
        table[scenario] = entry
    return table


def goals(table: dict, label: str = "neural") -> dict:
    """The issue's two goals, measured for ``label`` (a key of :data:`LEARNED`): within 1.5x of the bound on
    table1; its held-out twin no worse than the best baseline on the held-out family (within 1.96 SE)."""
    neural = table.get("table1", {}).get("detectors", {}).get(label)
    held = table.get(HOLDOUT_FAMILY, {}).get("detectors", {}).get(f"{label} ({HOLDOUT_FAMILY} held out)")
    goal = {
        "table1_ratio_to_bound": None if neural is None else neural["to_bound"],
        "table1_goal_met": None if neural is None else neural["to_bound"] <= GOAL_RATIO,
        "holdout_minus_best_s": None if held is None else held["minus_best_s"],
        "holdout_minus_best_se_s": None if held is None else held["minus_best_se_s"],
        "holdout_goal_met": None if held is None else held["minus_best_s"] <= Z95 * held["minus_best_se_s"],
    }
    if label in STEP_TRAINED:  # every scenario outside its training is held out
        cells = {s: table.get(s, {}).get("detectors", {}).get(label) for s in UNSEEN_BY_STEP_TRAINED}
        goal["unseen_minus_best_s"] = {s: None if c is None else [c["minus_best_s"], c["minus_best_se_s"]]
                                       for s, c in cells.items()}
        goal["unseen_goal_met"] = None if None in cells.values() else all(
            c["minus_best_s"] <= Z95 * c["minus_best_se_s"] for c in cells.values())
    return goal


#: Runs of the per-delay bound (the board's bound row uses experiments.board.bound.BOUND_RUNS for all delays).
PER_DELAY_BOUND_RUNS = 400


def _table1():
    from experiments.board.suite import family_suite

    return next(s for s in family_suite("realistic") if s.name == "table1")


def _table1_threshold(data: dict, spec: str) -> float:
    """The threshold the board calibrated for ``spec`` on realistic/table1."""
    return next(r["threshold"] for r in data["rows"] if r["detector"] == spec and r["scenario"] == "table1"
                and r["family"] == "realistic" and r["variant"] == "calibrated")


#: Detectors whose per-delay ADD the report shows beside the neural detector's (the best baselines of table1,
#: and the GRU with the learned bank).
PER_DELAY_BASELINES = ("glr", "shiryaev", "loop-cusum", "neural-bank")


def per_delay(data: dict, runs: int, detector: str = "neural",
              others: tuple[str, ...] = PER_DELAY_BASELINES) -> list[dict]:
    """Table I's scenario split by delay: the calibrated ADD of ``detector`` (default the shipped neural
    detector; the board's runs and threshold) and of each of ``others`` (labels of :data:`BASELINES` or specs;
    ``"others"``: mean and SE) beside
    the information bound of each delay (its own :data:`PER_DELAY_BOUND_RUNS` runs)."""
    from detectors.metrics import mean_se
    from detectors.registry import load_detector
    from experiments.board.bound import BOUND_SEED_OFFSET, information_bound, loop_model

    scenario = _table1()
    plant = scenario.loop().plant

    def runs_of(n: int, seed: int):
        traj = simulate_scenario(scenario, n, seed)
        delay = traj.delay[np.arange(n), np.minimum(traj.onset, scenario.n_steps - 1)]
        return traj, delay

    traj, delay = runs_of(runs, scenario.seed)  # the board's runs (Scenario.simulate)

    def add_of(spec: str) -> np.ndarray:
        detector = load_detector(spec, plant=plant, threshold=_table1_threshold(data, spec))
        return run_delays(detector.run(traj.u[..., 0], traj.y[..., 0]).alarm, traj.onset, plant.dt)

    add, other_adds = add_of(detector), {label: add_of(BASELINES.get(label, label)) for label in others}
    bound_traj, bound_delay = runs_of(PER_DELAY_BOUND_RUNS, scenario.seed + BOUND_SEED_OFFSET)
    model = loop_model(scenario)
    out = []
    for steps in np.unique(delay):
        mine, theirs = delay == steps, bound_delay == steps
        mean, se = mean_se(add[mine])
        bound = information_bound(model, bound_traj.u[theirs], bound_traj.y[theirs], bound_traj.x[theirs],
                                  bound_traj.delay[theirs], bound_traj.onset[theirs], budget=data["meta"]["fa_budget"],
                                  dt=plant.dt)
        out.append({"delay_s": round(float(steps) * plant.dt, 1), "runs": int(mine.sum()), "add_s": mean,
                    "add_se_s": se, "bound_s": bound["add_s"], "bound_runs": int(theirs.sum()),
                    "others": {spec: mean_se(a[mine]) for spec, a in other_adds.items()}})
    return out


#: Onset response: step delays shown, runs per delay, the onset step, steps shown around it, seed offset
#: (from the selection seeds of experiments.select_detector, disjoint from the board's).
RESPONSE_DELAYS = (1, 4, 12)
RESPONSE_RUNS = 200
RESPONSE_ONSET = 600
RESPONSE_STEPS = (-5, 40)
RESPONSE_SEED_OFFSET = 100


def onset_response(data: dict, runs: int = RESPONSE_RUNS) -> dict:
    """How the shipped neural detector's logit answers a step delay: per delay of :data:`RESPONSE_DELAYS`
    (onset at :data:`RESPONSE_ONSET`, realistic table1 loop, selection seeds), the median logit per step
    relative to the onset and the median steps to the board's calibrated table1 threshold."""
    from delay_env import StepDelay, simulate
    from detectors.registry import load_detector

    scenario = _table1()
    threshold = _table1_threshold(data, "neural")
    plant, controller, noise_after_channel = scenario.loop()
    detector = load_detector("neural", plant=plant)
    first, last = RESPONSE_STEPS
    out = {"threshold": threshold, "threshold_logit": math.log(threshold / (1 - threshold)),
           "steps": list(range(first, last + 1)), "delays": {}}
    for delay in RESPONSE_DELAYS:
        schedule = StepDelay(delay, (RESPONSE_ONSET, RESPONSE_ONSET + 1))
        traj = simulate(plant, controller, schedule, runs, RESPONSE_ONSET + last + 1,
                        SELECTION_SEED + RESPONSE_SEED_OFFSET + delay, scenario.model().x0,
                        noise_after_channel=noise_after_channel)
        p = detector.run(traj.u[..., 0], traj.y[..., 0]).statistic[:, RESPONSE_ONSET + first:]
        above = p[:, -first:] >= threshold
        steps_to = np.where(above.any(axis=1), above.argmax(axis=1), above.shape[1])
        out["delays"][f"{delay * plant.dt:.1f}"] = {
            "median_logit": np.median(np.log(p) - np.log1p(-p), axis=0).round(3).tolist(),
            "median_steps_to_threshold": float(np.median(steps_to)), "censored": int((~above.any(axis=1)).sum())}
    return out


def plot_response(response: dict, path: Path, command: str) -> Path | None:
    plt = pyplot()
    if plt is None:
        return None
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for delay, r in response["delays"].items():
        ax.plot(response["steps"], r["median_logit"], label=f"{delay} s delay "
                f"(median {r['median_steps_to_threshold']:.0f} steps to the threshold)")
    ax.axhline(response["threshold_logit"], color="black", lw=0.8, ls="--", label="calibrated threshold (table1)")
    ax.axvline(0, color="grey", lw=0.6)
    ax.set_xlabel("steps after the onset (0.1 s)")
    ax.set_ylabel("median logit of the neural detector")
    ax.set_title("Onset response of the shipped GRU (realistic loop, 200 runs per delay)", fontsize=10)
    ax.legend(fontsize=7)
    fig.text(0.01, 0.01, command, fontsize=7, color="grey")
    return save_figure(plt, fig, path)


def training_costs() -> dict:
    """Training cost and provenance of each shipped learned model (from the configs stored with them)."""
    keys = ("command", "training_seconds", "simulation_seconds", "episodes", "steps", "iterations", "hidden",
            "hold_out", "timesteps", "history")
    return {label: {k: c[k] for k in keys if k in c} for label, c in shipped_configs().items()}


def adaptive(stress_paths=STRESS_RESULTS) -> tuple[list[dict], str]:
    """The stress test's summary rows (both objectives, the largest attack delay) of the learned detectors
    and the baselines, from the first stress JSON computed by this code, and a note saying which (or why none)."""
    usable, notes = usable_stress_results(stress_paths, {"realistic": 0.01})
    if usable is None:
        return [], "; ".join(notes) or "no stress-test results (run python -m experiments.stress_test)"
    path, data = usable
    summary = data["summary"]
    top = max(s["max_attack_delay"] for s in summary)
    wanted = set(LEARNED.values()) | set(BASELINES.values())
    rows = [s for s in summary if s["detector"] in wanted and s["max_attack_delay"] == top]
    return rows, f"from {path} ({data['meta'].get('command')}), attack delays up to {top} steps"


def markdown(table: dict, goal: dict, costs: dict, stress: list[dict], stress_note: str, command: str,
             delays: list[dict] = ()) -> str:
    labels = [*LEARNED, *BASELINES]
    lines = [f"Command: `{command}`", "",
             "Calibrated ADD (Def. 2) in s, standard error, detection rate; realistic family. Bound: the "
             "information bound of the scenario (an oracle that knows the attack). Best baseline among "
             f"{', '.join(BASELINES)}.", "",
             "| scenario | bound | " + " | ".join(labels) + " | best baseline |",
             "| --- | ---: | " + " | ".join("---:" for _ in labels) + " | --- |"]
    for scenario, entry in table.items():
        cells = []
        for label in labels:
            c = entry["detectors"][label]
            cells.append("failed" if c is None else
                         f"{c['add_s']:.2f} ± {c['add_se_s']:.2f} ({c['detection_rate']:.3f})")
        lines.append(f"| {scenario} | {entry['bound_s']:.2f} | " + " | ".join(cells) + f" | {entry['best_baseline']} |")
    lines += ["", "Ratios: learned ADD / bound, and learned minus best baseline (± SE, independent):", "",
              "| scenario | " + " | ".join(f"{label} / bound | {label} − best" for label in LEARNED) + " |",
              "| --- | " + " | ".join("---: | ---:" for _ in LEARNED) + " |"]
    for scenario, entry in table.items():
        cells = []
        for label in LEARNED:
            c = entry["detectors"][label]
            cells += ["–", "–"] if c is None else [f"{c['to_bound']:.2f}",
                                                    f"{c['minus_best_s']:+.2f} ± {c['minus_best_se_s']:.2f}"]
        lines.append(f"| {scenario} | " + " | ".join(cells) + " |")
    pfa = {label: max((e["detectors"][label]["pfa_high"] for e in table.values() if e["detectors"][label]),
                      default=None) for label in labels}
    lines += ["", "Largest upper 95 % bound of the held-out PFA over the attacked scenarios: " +
              ", ".join(f"{k} {v:.3f}" for k, v in pfa.items() if v is not None) + ".", "",
              "Goals:", "", *(f"- {label}: " + _goal_text(g, label) for label, g in goal.items()), ""]
    if delays:
        others = list(delays[0].get("others", {}))
        lines += ["Table I per delay: the neural detector's calibrated ADD (the board's runs and threshold), the "
                  "bound of each delay and the ADD of " + ", ".join(others) + ":", "",
                  "| delay [s] | runs | neural [s] | bound [s] | ratio | " + " | ".join(f"{o} [s]" for o in others)
                  + " |", "| ---: | ---: | ---: | ---: | ---: |" + " ---: |" * len(others)]
        lines += [f"| {d['delay_s']:.1f} | {d['runs']} | {d['add_s']:.2f} ± {d['add_se_s']:.2f} | {d['bound_s']:.2f} | "
                  f"{d['add_s'] / d['bound_s']:.1f} | " + " | ".join(f"{m:.2f} ± {se:.2f}" for m, se in
                                                                     d.get("others", {}).values()) + " |"
                  for d in delays]
        lines.append("")
    lines += ["Training cost (shipped models):", ""]
    for label, c in costs.items():
        lines.append(f"- {label}: {c['training_seconds']:.0f} s on the 2-core machine (`{c['command']}`)")
    us = {label: [e["detectors"][label]["us_per_step"] for e in table.values() if e["detectors"][label]]
          for label in labels}
    lines += ["", "Inference, µs per run-step (mean over the scenarios, the board's timing): " +
              ", ".join(f"{k} {sum(v) / len(v):.2f}" for k, v in us.items() if v and all(x is not None for x in v)) +
              ".", "", f"Adaptive attacks: {stress_note}", ""]
    if stress:
        lines += ["| detector | objective | best scripted | strongest adaptive | attacker | margin |",
                  "| --- | --- | ---: | ---: | --- | ---: |"]
        for s in sorted(stress, key=lambda s: (s["objective"], s["stealth"])):
            lines.append(f"| {s['detector']} | {s['objective']} | {_num(s['best_scripted_stealth'])} | "
                         f"{_num(s['stealth'])} ± {_num(s['stealth_se'])} | {s['strongest']} | "
                         f"{_num(s['margin'])} ± {_num(s['margin_se'])} |")
    return "\n".join(lines) + "\n"


def _num(value) -> str:
    return "–" if value is None else f"{value:.1f}"


def _goal_text(goal: dict, label: str = "neural") -> str:
    ratio = goal["table1_ratio_to_bound"]
    held = goal["holdout_minus_best_s"]
    parts = [f"table1: {label} / bound = " + ("not measured" if ratio is None else
                                               f"{ratio:.2f} (goal <= {GOAL_RATIO}: "
                                               f"{'met' if goal['table1_goal_met'] else 'not met'})")]
    if "unseen_goal_met" in goal:
        unseen = goal["unseen_minus_best_s"]
        parts.append("trained on step attacks only, minus best baseline on the scenarios it never saw: " + (
            "not measured" if goal["unseen_goal_met"] is None else
            ", ".join(f"{s} {d:+.2f} ± {se:.2f} s" for s, (d, se) in unseen.items())
            + f" (goal: no worse, within 1.96 SE: {'met' if goal['unseen_goal_met'] else 'not met'})"))
    else:
        parts.append(f"{HOLDOUT_FAMILY} held out: {label} minus best baseline = " + (
            "not measured" if held is None else f"{held:+.2f} ± {goal['holdout_minus_best_se_s']:.2f} s (goal: no "
            f"worse, within 1.96 SE: {'met' if goal['holdout_goal_met'] else 'not met'})"))
    return "; ".join(parts) + "."


def plot(table: dict, path: Path, command: str) -> Path | None:
    plt = pyplot()
    if plt is None:
        return None
    labels = [*LEARNED, "loop-cusum", "glr", "shiryaev"]
    scenarios = list(table)
    fig, ax = plt.subplots(figsize=(10, 4.8))
    width = 0.8 / (len(labels) + 1)
    for i, label in enumerate(["bound", *labels]):
        values = [table[s]["bound_s"] if label == "bound" else
                  (table[s]["detectors"][label] or {}).get("add_s", float("nan")) for s in scenarios]
        ax.bar([k + i * width for k in range(len(scenarios))], values, width, label=label,
               color="black" if label == "bound" else None)
    ax.set_xticks([k + 0.4 for k in range(len(scenarios))], scenarios)
    ax.set_yscale("log")
    ax.set_ylabel("ADD (Def. 2) [s], calibrated")
    ax.set_title("Learned detectors vs baselines vs the bound (realistic family, common false-alarm budget)",
                 fontsize=10)
    ax.legend(fontsize=7, ncol=6, loc="upper center", bbox_to_anchor=(0.5, -0.08))
    fig.text(0.01, 0.01, command, fontsize=7, color="grey")
    return save_figure(plt, fig, path)


def population_board(runs: int, out: Path, progress: bool) -> dict:
    """The leaderboard JSON of :data:`LEARNED_POPULATION` and :data:`MODEL_BASED` on the population families."""
    from experiments import leaderboard

    argv = ["--runs", str(runs), "--out", str(out), "--task-timeout", "1800"]
    for family in POPULATION_FAMILIES:
        argv += ["--family", family]
    for spec in (*LEARNED_POPULATION.values(), *MODEL_BASED):
        argv += ["--detector", spec]
    try:
        leaderboard.main(argv + ([] if progress else ["--no-progress"]))
    except SystemExit as stop:  # a FAILED row: the report shows it
        if stop.code not in (0, 1, None):
            raise
    return json.loads((out / "leaderboard.json").read_text())


def _cell(row: dict | None) -> dict | None:
    if row is None or row["status"] != "ok":
        return None
    return {k: row[k] for k in ("add_s", "add_se_s", "add_is_lower_bound", "detection_rate", "pfa", "pfa_high",
                                "censored", "us_per_step")}


def compare_population(data: dict) -> dict:
    """Per family and attacked scenario: each detector's calibrated ADD, the calibrated oracle's, the ratio to
    it (with the board's interval where the detector is the best) and the difference to the best model-based
    detector; per detector the deployment false alarms of the family's no-attack scenario."""
    rows = {(r["family"], r["detector"], r["scenario"]): r for r in data["rows"]
            if r["variant"] in ("calibrated", "reference") and r.get("plant") in (None, "car")}
    intervals = {(o["family"], o["scenario"], o["detector"]): o for o in data["meta"].get("oracle_ratios", [])}
    specs = {**LEARNED_POPULATION, **{d: d for d in MODEL_BASED}}
    out: dict = {}
    for family in POPULATION_FAMILIES:
        scenarios = [sc for f, d, sc in rows if f == family and d == "oracle"]
        table = {}
        for scenario in scenarios:
            oracle = rows[(family, "oracle", scenario)]
            cells = {label: _cell(rows.get((family, spec, scenario))) for label, spec in specs.items()}
            model_based = {d: cells[d] for d in MODEL_BASED if cells[d] is not None}
            best = min(model_based, key=lambda d: model_based[d]["add_s"]) if model_based else None
            for label, c in cells.items():
                if c is None:
                    continue
                c["to_oracle"] = c["add_s"] / oracle["add_s"] if oracle["add_s"] else None
                interval = intervals.get((family, scenario, specs[label]))
                if interval is not None:
                    c["to_oracle_interval"] = [interval["ratio_low"], interval["ratio_high"]]
                if best is not None and label in LEARNED_POPULATION:
                    b = model_based[best]
                    c["minus_best_s"] = c["add_s"] - b["add_s"]
                    c["minus_best_se_s"] = math.hypot(c["add_se_s"] or 0.0, b["add_se_s"] or 0.0)
            table[scenario] = {"oracle_s": oracle["add_s"], "oracle_pfa": oracle["pfa"], "best_model_based": best,
                               "detectors": cells}
        deployment = {}
        for label, spec in specs.items():
            r = rows.get((family, spec, "no-attack"))
            if r is not None and r["status"] == "ok":
                deployment[label] = {k: r[k] for k in ("pfa", "pfa_low", "pfa_high", "pfa_worst_bin",
                                                       "pfa_worst_bin_low", "pfa_worst_bin_high", "worst_bin",
                                                       "deployment_flag", "pfa_shifted", "pfa_shifted_low",
                                                       "pfa_shifted_high")}
        out[family] = {"scenarios": table, "deployment": deployment}
    return out


def _add_text(c: dict | None) -> str:
    if c is None:
        return "failed"
    bound = ">= " if c["add_is_lower_bound"] else ""
    return f"{bound}{c['add_s']:.2f} ± {c['add_se_s']:.2f} ({c['detection_rate']:.3f})"


def _percent(value, low=None, high=None) -> str:
    if value is None:
        return "–"
    return f"{100 * value:.1f} %" + ("" if low is None else f" [{100 * low:.1f}, {100 * high:.1f}]")


def markdown_population(table: dict, stress: list[dict], stress_note: str, command: str, budget: float) -> str:
    labels = [*LEARNED_POPULATION, *MODEL_BASED]
    lines = [f"Command: `{command}`", "",
             "Learned detectors: " + ", ".join(f"{k} = `{v}`" for k, v in LEARNED_POPULATION.items()) +
             " (each refitted on the population's train seeds). Calibrated ADD (Def. 2) in s ± standard error "
             "(detection rate); `>=`: runs without an alarm count at the horizon. Oracle: the calibrated GLR over "
             "candidate onsets of the exact log-likelihood ratio, knowing each run's loop and the attack's delay "
             "path.", ""]
    for family, entry in table.items():
        lines += [f"### {family}", "", "| scenario | oracle | " + " | ".join(labels) + " | best model-based |",
                  "| --- | ---: | " + " | ".join("---:" for _ in labels) + " | --- |"]
        for scenario, e in entry["scenarios"].items():
            lines.append(f"| {scenario} | {e['oracle_s']:.2f} | " + " | ".join(
                _add_text(e["detectors"][label]) for label in labels) + f" | {e['best_model_based']} |")
        lines += ["", "Learned ADD / oracle (the board's 95 % interval where the detector is the scenario's best) "
                  "and learned minus the best model-based detector (± SE):", "",
                  "| scenario | " + " | ".join(f"{k} / oracle | {k} − best" for k in LEARNED_POPULATION) + " |",
                  "| --- | " + " | ".join("---: | ---:" for _ in LEARNED_POPULATION) + " |"]
        for scenario, e in entry["scenarios"].items():
            cells = []
            for label in LEARNED_POPULATION:
                c = e["detectors"][label]
                if c is None or c.get("to_oracle") is None:
                    cells += ["–", "–"]
                    continue
                ratio = f"{'>= ' if c['add_is_lower_bound'] else ''}{c['to_oracle']:.2f}"
                if "to_oracle_interval" in c:
                    ratio += " [{:.2f}, {:.2f}]".format(*c["to_oracle_interval"])
                cells += [ratio, "–" if "minus_best_s" not in c else
                          f"{c['minus_best_s']:+.2f} ± {c['minus_best_se_s']:.2f}"]
            lines.append(f"| {scenario} | " + " | ".join(cells) + " |")
        lines += ["", f"Deployment false alarms ({family}, no-attack scenario, budget {budget:.0%}): held-out PFA, "
                  "the worst bin of a drawn parameter (FLAGGED: its lower bound above the budget)"
                  + (", the PFA on `shifted` at this threshold" if family == "population" else "") + ":", "",
                  "| detector | PFA | worst bin | PFA in it |" + (" shifted PFA |" if family == "population" else ""),
                  "| --- | ---: | --- | ---: |" + (" ---: |" if family == "population" else "")]
        for label, d in entry["deployment"].items():
            flag = " FLAGGED" if d["deployment_flag"] else ""
            line = (f"| {label} | {_percent(d['pfa'], d['pfa_low'], d['pfa_high'])} | {d['worst_bin'] or '–'} | "
                    f"{_percent(d['pfa_worst_bin'], d['pfa_worst_bin_low'], d['pfa_worst_bin_high'])}{flag} |")
            if family == "population":
                line += f" {_percent(d['pfa_shifted'], d['pfa_shifted_low'], d['pfa_shifted_high'])} |"
            lines.append(line)
        lines.append("")
    us = {label: [e["detectors"][label]["us_per_step"] for e in table["population"]["scenarios"].values()
                  if e["detectors"][label] and e["detectors"][label]["us_per_step"] is not None] for label in labels}
    lines += ["Inference, µs per run-step (mean over the population's scenarios, the board's timing): " +
              ", ".join(f"{k} {sum(v) / len(v):.2f}" for k, v in us.items() if v) + ".", "",
              f"Adaptive attacks: {stress_note}", ""]
    if stress:
        lines += ["| detector | objective | best scripted | strongest adaptive | attacker |",
                  "| --- | --- | ---: | ---: | --- |"]
        for s in sorted(stress, key=lambda s: (s["objective"], s["stealth"])):
            lines.append(f"| {s['detector']} | {s['objective']} | {_num(s['best_scripted_stealth'])} | "
                         f"{_num(s['stealth'])} ± {_num(s['stealth_se'])} | {s['strongest']} |")
    return "\n".join(lines) + "\n"


def plot_population(table: dict, path: Path, command: str) -> Path | None:
    """Calibrated ADD per scenario on both families: the oracle, the learned detectors and the two best
    model-based detectors."""
    plt = pyplot()
    if plt is None:
        return None
    labels = ["oracle", *LEARNED_POPULATION, "shiryaev", "glr"]
    fig, axes = plt.subplots(1, len(table), figsize=(13, 4.6), sharey=True)
    for ax, (family, entry) in zip(axes, table.items(), strict=True):
        scenarios = list(entry["scenarios"])
        width = 0.8 / len(labels)
        for i, label in enumerate(labels):
            values = [entry["scenarios"][s]["oracle_s"] if label == "oracle" else
                      (entry["scenarios"][s]["detectors"][label] or {}).get("add_s", float("nan")) for s in scenarios]
            ax.bar([k + i * width for k in range(len(scenarios))], values, width, label=label,
                   color="black" if label == "oracle" else None)
        ax.set_xticks([k + 0.4 for k in range(len(scenarios))], scenarios, rotation=30, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.set_title(f"{family} (learned detectors fitted on population train seeds)", fontsize=9)
    axes[0].set_ylabel("ADD (Def. 2) [s], calibrated")
    axes[0].legend(fontsize=7)
    fig.text(0.01, 0.01, command, fontsize=7, color="grey")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    return save_figure(plt, fig, path)


def adaptive_population(budget: float, stress_paths=STRESS_RESULTS) -> tuple[list[dict], str]:
    """The population stress test's summary rows (largest attack delay) of the detectors of this report, at
    false-alarm ``budget``."""
    usable, notes = usable_stress_results(stress_paths, {"population": budget})
    if usable is None:
        return [], "; ".join(notes) or "no population stress-test results (run python -m experiments.stress_test)"
    path, data = usable
    top = max(s["max_attack_delay"] for s in data["summary"])
    wanted = {*LEARNED_POPULATION.values(), *MODEL_BASED}
    rows = [s for s in data["summary"] if s["detector"] in wanted and s["max_attack_delay"] == top]
    return rows, f"from {path} ({data['meta'].get('command')}), attack delays up to {top} steps"


def population_main(parser, args, command: str) -> None:
    if args.board is None:
        data = population_board(args.runs, args.out / "board_population", not args.no_progress)
    else:
        data = json.loads(args.board.read_text())
        have = {(r["family"], r["detector"]) for r in data["rows"]}
        missing = [f"{d} ({f})" for f in POPULATION_FAMILIES for d in (*LEARNED_POPULATION.values(), *MODEL_BASED)
                   if (f, d) not in have]
        if missing:
            parser.error(f"--board: {args.board} has no rows for {', '.join(missing)}")
    table = compare_population(data)
    budget = data["meta"]["fa_budget"]
    stress, note = adaptive_population(budget)
    result = {"command": command, "board_command": data["meta"]["command"], "runs": args.runs, "fa_budget": budget,
              "learned": LEARNED_POPULATION, "families": table, "adaptive": stress, "adaptive_note": note}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "learned_detectors_population.json").write_text(json.dumps(result, indent=1, allow_nan=False) + "\n")
    text = markdown_population(table, stress, note, command, budget)
    (args.out / "learned_detectors_population.md").write_text(text)
    figure = plot_population(table, args.out / "learned_detectors_population.png", command)
    print(text)
    print(f"wrote {args.out / 'learned_detectors_population.md'}, .json" + (f", {figure}" if figure else ""))


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    parser = command_parser(__doc__, prog=prog or "python -m experiments.learned_detectors")
    parser.add_argument("--runs", type=positive_int, default=1000, help="runs per scenario (the board's default)")
    parser.add_argument("--out", type=Path, default=Path("results/learned_detectors"), help="output folder")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    parser.add_argument("--family", choices=("population", "realistic"), default="population",
                        help="population: suite v4 (refits on the population, both population families); "
                             "realistic: the suite-v3 study on the nominal loop")
    parser.add_argument("--board", type=Path, default=None,
                        help="population: read this leaderboard JSON instead of running the board (e.g. "
                             "docs/data/leaderboard.json, the default board, which holds every row needed)")
    args = parser.parse_args(argv)
    command = provenance("experiments.learned_detectors", argv)
    if args.family == "population":
        population_main(parser, args, command)
        return
    for path in (SHIPPED_MODEL, HOLDOUT_MODEL, SHIPPED_POLICY):
        if not path.is_file():
            parser.error(f"model {path} is missing (see the README: retraining the learned detectors)")
    for label, seeds in training_seeds_of_shipped_models().items():
        try:
            check_disjoint(seeds)
        except ValueError as err:
            parser.error(f"the {label} model cannot be ranked: {err}")
    data = board(args.runs, args.out / "board", not args.no_progress)
    table = compare(data)
    goal = {label: goals(table, label) for label in GOAL_DETECTORS}
    delays = per_delay(data, args.runs)
    response = onset_response(data)
    stress, note = adaptive()
    result = {"command": command, "board_command": data["meta"]["command"], "runs": args.runs,
              "fa_budget": data["meta"]["fa_budget"], "scenarios": table, "goals": goal, "table1_per_delay": delays,
              "onset_response": response, "training": training_costs(), "adaptive": stress, "adaptive_note": note}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "learned_detectors.json").write_text(json.dumps(result, indent=1, allow_nan=False) + "\n")
    text = markdown(table, goal, result["training"], stress, note, command, delays)
    (args.out / "learned_detectors.md").write_text(text)
    figures = [plot(table, args.out / "learned_detectors.png", command),
               plot_response(response, args.out / "onset_response.png", command)]
    print(text)
    print(f"wrote {args.out / 'learned_detectors.md'}, .json" + "".join(f", {f}" for f in figures if f))


if __name__ == "__main__":
    run_command(main)
