"""The board's computation: probe the detectors, calibrate each on its family's no-attack runs, run every
scenario at the default, the calibrated and a sweep of thresholds, and turn the results into rows and curves.

Per detector:

1. calibration: every calibration scenario (no attack; per family one for the open loop and one for the
   closed loop, :func:`experiments.board.suite.calibration_scenario`) at the detector's own threshold, reduced
   to the records of the running maximum of its score (:func:`experiments.board.work.reduce`);
2. per scenario, the calibrated threshold for its own pre-onset exposure on the calibration runs of its own
   loop (:mod:`experiments.board.calibration`), and a sweep of thresholds for the ADD-vs-ARL curve;
3. every scenario at the thresholds ``(default, calibrated, *sweep)``; a ``shifted`` no-attack scenario also
   at the ``population`` family's calibrated threshold of the same scenario (what a deployment tuned on the
   population gets on loops beyond it).

Then the reference rows: the asymptotic reference (``bound``) of every attacked scenario and, on the
populations, the calibrated ``oracle`` (:mod:`experiments.board.oracle`).

A population's calibrated no-attack rows carry the deployment false alarms: the held-out PFA in thirds of
every drawn parameter's range (the worst bin with its interval, flagged when its 95 % lower bound exceeds the
budget) and the PFA of the ``shifted`` loops at this threshold.
"""

from __future__ import annotations

import numpy as np

from detectors import metrics as m
from experiments.board import calibration as cal
from experiments.board.bound import BoundTask, run_bound
from experiments.board.cache import ResultCache
from experiments.board.oracle import ORACLE_FAMILIES, calibrated_oracles
from experiments.board.report import (
    board_family,
    bound_row,
    display_name,
    failed_row,
    merge,
    metrics_row,
    oracle_row,
    outcome_metrics,
    reference_rows,
)
from experiments.board.scheduling import FailFast, Submit, execute
from experiments.board.suite import Scenario, calibration_scenario
from experiments.board.work import Task, probe_on, run_task

DetectorSpec = tuple[str, str]  # (spec, canonical JSON kwargs)


def chunks(detector: DetectorSpec, source: str, scenario: Scenario, n_runs: int, chunk_runs: int,
           thresholds) -> list[Task]:
    return [Task(*detector, scenario, first, min(chunk_runs, n_runs - first), tuple(thresholds), source)
            for first in range(0, n_runs, chunk_runs)]


def _threshold(level: float, low: bool) -> float:
    """The detector's threshold for an alarm level of its score (score = -statistic when it alarms low)."""
    return -level if low else level


def leaderboard(detectors: list[DetectorSpec], suite: list[Scenario], *, runs: int, chunk_runs: int,
                fa_budget: float, submit: Submit, cache: ResultCache | None, calibration_runs: int | None = None,
                progress: bool = True) -> tuple[list[dict], dict]:
    """The board's rows and its ADD-vs-ARL curves (``{"family/scenario": {detector: [points]}}``, the family
    as :func:`experiments.board.report.board_family` names it on its plant). Detectors are probed on every
    plant of the suite; where one cannot be built (a learned detector on another plant than its training
    one) its rows fail, naming why."""
    n_cal = calibration_runs or runs
    calibrations = [s for s in suite if s.is_calibration]
    scenarios = [s for s in suite if not s.is_calibration]
    calibration_of = {s: calibration_scenario(suite, s) for s in scenarios}
    rows: list[dict] = []
    plants = list(dict.fromkeys(s.plant_name for s in suite))
    items = [(d, plant) for d in dict.fromkeys(detectors) for plant in plants]
    fail_fast = FailFast()  # a detector that timed out or killed its worker: the rest of its tasks fail at once
    probes = execute(probe_on, items, None, submit, progress, "detectors", fail_fast)
    # detector -> plant -> its probe, in the given order, where it builds (a learned detector: its plant only)
    working: dict = {}
    for d, plant in items:
        if probes[(d, plant)]["status"] == "ok":
            working.setdefault(d, {})[plant] = probes[(d, plant)]
    for d in dict.fromkeys(detectors):
        rows += [failed_row(d, "default", s, probes[(d, s.plant_name)]["error"]) for s in scenarios
                 if s.plant_name not in working.get(d, {})]
    # phase 1: calibration runs at the default threshold
    phase1 = {(d, c): chunks(d, ps[c.plant_name]["source"], c, n_cal, chunk_runs, (ps[c.plant_name]["threshold"],))
              for d, ps in working.items() for c in calibrations if c.plant_name in ps}
    done = execute(run_task, [t for ts in phase1.values() for t in ts], cache, submit, progress, "calibration",
                   fail_fast)
    calibrated: dict = {}  # (d, scenario) -> Calibration
    # each scenario's onset law on its calibration runs, the same for every detector
    calibration_onsets = {s: s.onsets(0, n_cal, seed=c.seed) for s, c in calibration_of.items()
                          if c is not None and s.schedule is not None}
    sweeps: dict = {}  # (d, calibration scenario) -> (levels, ARL points)
    calibration_errors: dict = {}
    for (d, c), tasks in phase1.items():
        merged = merge([done[t] for t in tasks])
        if merged["status"] != "ok":
            calibration_errors[(d, c)] = merged["error"]
            continue
        records, horizon = cal.flatten(merged["pre_records"]), merged["n_steps"]
        for s in scenarios:
            if calibration_of[s] == c:
                # a learned attacker's onsets are known only by running it: calibrate on whole episodes
                onsets = calibration_onsets[s] if s.schedule is not None else horizon
                ends = np.minimum(onsets, min(horizon, s.n_steps))
                calibrated[(d, s)] = cal.calibrate(cal.window_maxima(records, ends), fa_budget)
        full = cal.window_maxima(records, horizon)
        levels = cal.sweep_levels(full, cal.calibrate(full, fa_budget).level)
        sweeps[(d, c)] = (levels, [cal.arl_at(records, level, horizon, c.plant().dt) for level in levels])
    # phase 2: every scenario at the default, the calibrated and the sweep thresholds (a shifted no-attack
    # scenario also at its population twin's calibrated threshold, last)
    phase2 = {}
    twin = {s: next((t for t in scenarios if t.family == "population" and (t.name, t.plant_name)
                     == (s.name, s.plant_name)), None) for s in scenarios if s.family == "shifted" and not s.attacked}
    for d, ps in working.items():
        for s in scenarios:
            if s.plant_name not in ps:
                continue
            p = ps[s.plant_name]
            low = p["alarm_on_low"]
            thresholds = [p["threshold"]]
            if (d, s) in calibrated:
                levels = sweeps[(d, calibration_of[s])][0]
                thresholds += [_threshold(calibrated[(d, s)].level, low), *(_threshold(v, low) for v in levels)]
                if (d, twin.get(s)) in calibrated:
                    thresholds.append(_threshold(calibrated[(d, twin[s])].level, low))
            phase2[(d, s)] = chunks(d, p["source"], s, runs, chunk_runs, thresholds)
    done = execute(run_task, [t for ts in phase2.values() for t in ts], cache, submit, progress, "scenarios",
                   fail_fast)
    curves: dict[str, dict] = {}
    reference_done = set()
    deployment: dict = {}  # (d, population scenario) -> its calibrated row
    drawn_values: dict = {}  # population scenario -> its runs' drawn loop parameters
    shifted: dict = {}  # (d, population scenario) -> the PFA fields of its shifted twin at its threshold
    for (d, s), tasks in phase2.items():
        result = merge([done[t] for t in tasks])
        dt = s.plant().dt
        if result["status"] != "ok":
            rows.append(failed_row(d, "default", s, result["error"]))
            continue
        probed = working[d][s.plant_name]
        rows.append(metrics_row(d, "default", s, result, 0, probed["threshold"], dt))
        if (d, s) not in calibrated:
            c = calibration_of[s]
            error = (f"the suite has no calibration scenario of family {s.family!r} on {s.plant_name} with "
                     f"closed_loop_from={s.closed_loop_from}" if c is None
                     else calibration_errors.get((d, c), "no calibration"))
            rows.append(failed_row(d, "calibrated", s, f"calibration failed: {error}"))
        else:
            c = calibrated[(d, s)]
            row = metrics_row(d, "calibrated", s, result, 1, _threshold(c.level, probed["alarm_on_low"]), dt)
            row["note"] = (f"calibrated on {c.runs} no-attack runs ({calibration_of[s].name}) for this scenario's "
                           "pre-onset exposure: "
                           f"{c.allowed} may alarm, 95% upper bound {c.upper:.4f}"
                           + ("" if c.feasible else f"; INFEASIBLE: {c.runs} runs cannot certify the budget"))
            rows.append(row)
            if s.population is not None and not s.attacked:
                if s not in drawn_values:  # the runs' loops, the same for every detector
                    drawn_values[s] = s.drawn_loops(0, len(result["onset"]))[1]  # type: ignore[index]
                row.update(binned_pfa(s, result, fa_budget, drawn_values[s]))
                deployment[(d, s)] = row
            if (d, twin.get(s)) in calibrated:
                pfa = outcome_metrics(np.asarray(result["tau"][-1]), np.asarray(result["onset"]), result["n_steps"], dt)
                shifted[(d, twin[s])] = {f"pfa_shifted{end}": pfa[f"pfa{end}"] for end in ("", "_low", "_high")}
            if s.attacked:
                levels, arls = sweeps[(d, calibration_of[s])]
                points = []
                for k, ((arl, arl_low, arl_high), level) in enumerate(zip(arls, levels, strict=True)):
                    point = metrics_row(d, "sweep", s, result, 2 + k, _threshold(level, probed["alarm_on_low"]), dt)
                    points.append({"threshold": point["threshold"], "arl_s": arl, "arl_low_s": arl_low,
                                   "arl_high_s": arl_high, "add_s": point["add_s"], "add_se_s": point["add_se_s"],
                                   "add_is_lower_bound": point["add_is_lower_bound"],
                                   "detection_rate": point["detection_rate"]})
                name = display_name({"detector": d[0], "detector_kwargs": d[1]})
                curves.setdefault(f"{board_family(s.family, s.plant_name)}/{s.name}", {})[name] = points
        if s not in reference_done:  # the onsets are the scenario's, whichever detector ran on it
            rows += reference_rows(s, result["onset"], result["n_steps"], dt)
            reference_done.add(s)
    for key, fields in shifted.items():
        if key in deployment:
            deployment[key].update(fields)
    tasks = [BoundTask(s, fa_budget) for s in scenarios if s.attacked and s.schedule is not None]
    bounds = execute(run_bound, tasks, cache, submit, progress, "bounds")
    rows += [bound_row(task.scenario, bounds[task]) for task in tasks]
    pairs = [(s, calibration_of[s]) for s in scenarios if s.family in ORACLE_FAMILIES and s.attacked
             and s.schedule is not None and calibration_of[s] is not None]
    oracles = calibrated_oracles(pairs, runs, n_cal, fa_budget,
                                 lambda fn, tasks: execute(fn, tasks, cache, submit, progress, "oracle"))
    rows += [oracle_row(s, oracles[s], s.plant().dt) for s, _ in pairs]
    return rows, curves


#: Bins of each drawn parameter's range in the deployment PFA (thirds).
BINS = 3


def binned_pfa(scenario: Scenario, result: dict, fa_budget: float, values: dict[str, np.ndarray]) -> dict:
    """The deployment false-alarm fields of a population's calibrated no-attack row (``result``'s threshold 1,
    ``values`` the runs' drawn parameters, :meth:`Scenario.drawn_loops`): the PFA in thirds of every drawn
    parameter's range (:func:`detectors.metrics.binned_rates`) with
    simultaneous 95 % intervals over the bins (Bonferroni: the worst of many bins is the largest of noisy
    rates, so a per-bin interval would flag a detector at the budget by chance), the worst bin and whether
    its lower bound exceeds ``fa_budget``."""
    assert scenario.population is not None
    onset = np.asarray(result["onset"])
    events = m.false_alarms(np.asarray(result["tau"][1]), onset, result["n_steps"])
    ranges = scenario.population.ranges()
    bins = m.binned_rates(events, values, ranges, bins=BINS, confidence=1 - 0.05 / (BINS * len(ranges)))
    worst = max(bins, key=lambda b: (b["rate"], -b["runs"]))
    return {"pfa_bins": bins, "pfa_worst_bin": worst["rate"], "pfa_worst_bin_low": worst["rate_low"],
            "pfa_worst_bin_high": worst["rate_high"],
            "worst_bin": f"{worst['parameter']} x{worst['low']:.3g}-{worst['high']:.3g}",
            "deployment_flag": bool(worst["rate_low"] > fa_budget)}
