"""Leaderboard rows (one fixed schema for every row, ok or failed) and the Markdown/CSV/JSON/HTML/plot reports.

Metrics come from :mod:`detectors.metrics` (pure functions of first alarms, onsets and the horizon), times
in seconds of the plant's ``dt``. Every file is written atomically (temporary file + rename) and the JSON is
strict (missing or non-finite values are ``null``).
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from delay_env.plotting import pyplot
from delay_env.results import strict, strict_json, write_atomic
from detectors import metrics as m

#: Every row has exactly these fields, in this order (the JSON/CSV contract; ``docs/`` describes them).
ROW_FIELDS = ("detector", "detector_kwargs", "variant", "family", "plant", "scenario", "status", "error", "threshold",
              "add_s", "add_se_s", "add_is_lower_bound", "delay_true_detections_s", "detection_rate", "pfa",
              "pfa_low", "pfa_high", "arl_s", "arl_low_s", "arl_high_s", "fa_per_step", "censored", "runs",
              "attacked_runs", "us_per_step", "note", "adaptive_stealth_s2", "adaptive_stealth_se_s2",
              "adaptive_attacker", "pfa_worst_bin", "pfa_worst_bin_low", "pfa_worst_bin_high", "worst_bin",
              "deployment_flag", "pfa_shifted", "pfa_shifted_low", "pfa_shifted_high", "pfa_bins")


def row(**fields) -> dict:
    """A row with every field of :data:`ROW_FIELDS` (missing ones None); unknown fields are an error."""
    unknown = set(fields) - set(ROW_FIELDS)
    if unknown:
        raise ValueError(f"unknown leaderboard fields {sorted(unknown)}")
    return {name: fields.get(name) for name in ROW_FIELDS}


def board_family(family: str, plant: str | None) -> str:
    """The board's name of a scenario family on a plant: the family on the car, ``plant/family`` otherwise."""
    return family if plant in (None, "car") else f"{plant}/{family}"


def _where(scenario) -> dict:
    return {"family": scenario.family, "plant": scenario.plant_name, "scenario": scenario.name}


def failed_row(detector: tuple[str, str], variant: str, scenario, error: str) -> dict:
    return row(detector=detector[0], detector_kwargs=detector[1], variant=variant, **_where(scenario),
               status="failed", error=error)


def merge(results: list[dict]) -> dict:
    """Concatenate the per-run lists of a (detector, scenario)'s chunks (in run order); the first failure
    of any chunk fails the whole."""
    failed = [r for r in results if r["status"] != "ok"]
    if failed:
        return {"status": "failed", "error": failed[0]["error"]}
    out = {"status": "ok", "n_steps": results[0]["n_steps"], "alarm_on_low": results[0]["alarm_on_low"]}
    out["onset"] = np.concatenate([r["onset"] for r in results]).astype(np.int64)
    out["pre_steps"] = np.concatenate([r["pre_steps"] for r in results])
    out["pre_records"] = [run for r in results for run in r["pre_records"]]
    for key in ("tau", "pre_alarms"):
        out[key] = np.concatenate([np.asarray(r[key]) for r in results], axis=1)
    n = out["onset"].size
    out["us_per_step"] = sum(r["us_per_step"] * len(r["onset"]) for r in results) / n
    return out


def metrics_row(detector: tuple[str, str], variant: str, scenario, merged: dict, index: int, threshold: float,
                dt: float) -> dict:
    """The row of threshold ``index`` of a merged (detector, scenario) result; ``detector`` = (spec, kwargs)."""
    tau = merged["tau"][index]
    pre_steps = int(merged["pre_steps"].sum())
    return row(detector=detector[0], detector_kwargs=detector[1], variant=variant, **_where(scenario),
               status="ok", threshold=threshold, us_per_step=merged["us_per_step"],
               fa_per_step=float(merged["pre_alarms"][index].sum() / pre_steps) if pre_steps else None,
               **outcome_metrics(tau, merged["onset"], merged["n_steps"], dt))


def outcome_metrics(tau: np.ndarray, onset: np.ndarray, horizon: int, dt: float) -> dict:
    """The metric fields of a row from first alarms and onsets."""
    attacked = int((onset < horizon).sum())
    censored = int(m.censored_runs(tau, onset, horizon).sum())
    false = m.false_alarms(tau, onset, horizon)
    low, high = m.wilson_interval(int(false.sum()), onset.size)
    arl, arl_low, arl_high = m.arl_exposure(tau, onset, horizon, dt)
    fields = {"pfa": float(false.mean()), "pfa_low": low, "pfa_high": high, "arl_s": arl, "arl_low_s": arl_low,
              "arl_high_s": arl_high, "runs": int(onset.size), "attacked_runs": attacked, "censored": censored}
    if attacked:
        add, add_se = m.restricted_add(tau, onset, horizon, dt)
        fields.update(add_s=add, add_se_s=add_se, add_is_lower_bound=censored > m.CENSORED_FLAG * attacked,
                      delay_true_detections_s=m.true_detection_delay(tau, onset, horizon, dt)[0],
                      detection_rate=float(m.detections(tau, onset, horizon).sum() / attacked))
    return fields


def reference_rows(scenario, onset: np.ndarray, horizon: int, dt: float) -> list[dict]:
    """The null (never alarms) and perfect (alarms at the onset, unattainable) rows of a scenario."""
    never = np.full(onset.size, horizon)
    at_onset = np.where(onset < horizon, onset, horizon)
    return [row(detector=name, variant="reference", **_where(scenario), status="ok", note=note,
                **outcome_metrics(tau, onset, horizon, dt))
            for name, tau, note in (("null", never, "never alarms: the floor"),
                                    ("perfect", at_onset, "alarms exactly at the onset: unattainable"))]


def oracle_row(scenario, result: dict, dt: float) -> dict:
    """The calibrated oracle's reference row of a scenario (:mod:`experiments.board.oracle`)."""
    if result["status"] != "ok":
        return row(detector="oracle", variant="reference", **_where(scenario), status="failed", error=result["error"])
    tau, onset = np.asarray(result["tau"]), np.asarray(result["onset"])
    note = (f"calibrated oracle: GLR over candidate onsets of the exact log-likelihood ratio with each run's true "
            f"loop and the attack's delay path from its onset, not the onset; calibrated on "
            f"{result['calibration_runs']} no-attack runs to the budget (95% upper bound {result['upper']:.4f})"
            + ("" if result["feasible"] else "; INFEASIBLE: too few calibration runs for the budget"))
    return row(detector="oracle", variant="reference", **_where(scenario), status="ok", error=None,
               threshold=result["threshold"], note=note, **outcome_metrics(tau, onset, result["n_steps"], dt))


def bound_row(scenario, result: dict) -> dict:
    """The information-bound reference row of a scenario (:mod:`experiments.board.bound`)."""
    if result["status"] != "ok":
        return row(detector="bound", variant="reference", **_where(scenario), status="failed",
                   error=result["error"])
    if result.get("degenerate"):
        note = ("asymptotic reference: degenerate (0) in this family, whose exact repeats and input inversion "
                "give infinite information; the sentinels come close to it")
    else:
        note = (f"asymptotic reference log(gamma)/I (log gamma = {result['log_gamma']:.1f}): the mean first "
                f"passage of the log-likelihood ratio of an oracle that knows the onset and the attack path, over "
                f"{result['runs']} simulated runs; Lorden's and Lai's first-order asymptotic, which "
                "finite-threshold detectors can beat (not a lower bound at this budget)")
    return row(detector="bound", variant="reference", **_where(scenario), status="ok", add_s=result["add_s"],
               add_se_s=result["add_se_s"], note=note, attacked_runs=result.get("runs"))


def _cell(value, digits: int = 3) -> str:
    if value is None:
        return "--"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "inf" if value > 0 else "--"
        if abs(value) >= 1e4:
            return f"{value:.3g}"  # 2.02e+04, whatever the digits of the column
        if value != 0 and abs(value) < 1e-3:
            return f"{value:.{max(digits, 2)}g}"
        return f"{value:.{digits}f}"
    return str(value)


COLUMNS = (("detector", "detector"), ("variant", "variant"), ("threshold", "threshold"),
           ("add", "ADD (Def. 2) +- 95% [s]"), ("delay_true_detections_s", "delay of true detections [s]"),
           ("detection_rate", "detection rate"), ("pfa", "PFA [95% CI]"), ("arl", "ARL (s) [95% CI]"),
           ("fa_per_step", "FA/step"), ("censored", "censored"), ("us_per_step", "us per run-step"),
           ("adaptive", "adaptive stealth [s^2] (attacker)"),
           ("deployment", "deployment PFA: worst bin, shifted loops [95% CI]"))


def display_name(r: dict) -> str:
    """The detector's spec, with its keyword arguments when it has any (never truncated)."""
    kwargs = r.get("detector_kwargs")
    return r["detector"] if kwargs in (None, "", "{}") else f"{r['detector']} {kwargs}"


def deployment_cell(r: dict) -> str:
    """A population's calibrated no-attack row: the worst bin's PFA (FLAGGED when significantly above the
    budget) and the shifted loops' PFA at the same threshold; "--" elsewhere."""
    parts = []
    if r.get("pfa_worst_bin") is not None:
        parts.append(f"{'FLAGGED ' if r['deployment_flag'] else ''}{r['worst_bin']}: {_cell(r['pfa_worst_bin'])} "
                     f"[{_cell(r['pfa_worst_bin_low'])}, {_cell(r['pfa_worst_bin_high'])}]")
    if r.get("pfa_shifted") is not None:
        parts.append(f"shifted {_cell(r['pfa_shifted'])} [{_cell(r['pfa_shifted_low'])}, "
                     f"{_cell(r['pfa_shifted_high'])}]")
    return "; ".join(parts) or "--"


def table_cells(r: dict) -> list[str]:
    """The human-readable cells of a row (failed rows carry their error)."""
    if r["status"] != "ok":
        return [display_name(r), r["variant"], "FAILED", f"{r['error']}"] + [""] * (len(COLUMNS) - 4)
    spread = _times(r["add_se_s"], 1.96)
    spread = 0.0 if spread is not None and abs(spread) < 1e-9 else spread  # rounding residue of a zero spread
    add = "--" if r["add_s"] is None else (
        f"{'>= ' if r['add_is_lower_bound'] else ''}{_cell(r['add_s'], 2)} +- {_cell(spread, 2)}")
    cells = {"detector": display_name(r), "variant": r["variant"], "threshold": _cell(r["threshold"], 4),
             "add": add, "delay_true_detections_s": _cell(r["delay_true_detections_s"], 2),
             "detection_rate": _cell(r["detection_rate"]),
             "pfa": f"{_cell(r['pfa'])} [{_cell(r['pfa_low'])}, {_cell(r['pfa_high'])}]",
             "arl": f"{_cell(r['arl_s'], 0)} [{_cell(r['arl_low_s'], 0)}, {_cell(r['arl_high_s'], 0)}]",
             "fa_per_step": _cell(r["fa_per_step"], 2),
             "censored": "--" if r["censored"] is None else f"{r['censored']} / {r['attacked_runs']}",
             "us_per_step": _cell(r["us_per_step"], 2),
             "adaptive": "--" if r.get("adaptive_stealth_s2") is None else
             f"{r['adaptive_stealth_s2']:.1f} +- {r['adaptive_stealth_se_s2']:.1f} ({r['adaptive_attacker']})",
             "deployment": deployment_cell(r)}
    if r["note"] and r["variant"] == "reference":
        cells["detector"] = f"{display_name(r)} ({r['note']})"
    elif is_sentinel(r):
        cells["detector"] = f"{display_name(r)} (sentinel: a cheat that exploits the paper model's artefacts)"
    if r["note"] and "INFEASIBLE" in r["note"]:
        cells["variant"] = "calibrated (INFEASIBLE: too few calibration runs for the budget)"
    return [cells[key] for key, _ in COLUMNS]


def _times(value, factor):
    return None if value is None or not math.isfinite(value) else value * factor


def is_sentinel(r: dict) -> bool:
    """Sentinel detectors exploit artefacts of the simulation: shown, never ranked."""
    return r["detector"].startswith("sentinel-")


def ranked(rows: list[dict]) -> list[dict]:
    """A scenario's rows in board order: calibrated detectors by ADD (then by PFA on clean scenarios),
    sentinels, default thresholds, failures, reference rows."""
    def key(r):
        group = (0 if r["variant"] == "calibrated" and not is_sentinel(r) else 1 if r["variant"] == "calibrated"
                 else 2 if r["variant"] == "default" else 4 if r["variant"] == "reference" else 3)
        if r["status"] != "ok" and r["variant"] != "reference":
            group = 3
        value = r["add_s"] if r["add_s"] is not None else (r["pfa"] if r["pfa"] is not None else np.inf)
        return group, value
    return sorted(rows, key=key)


#: Bootstrap resamples of the cross-plant ranking's intervals, and their seed.
RANK_RESAMPLES, RANK_SEED = 2000, 0


def plant_ranking(rows: list[dict], family: str = "realistic") -> dict:
    """Detectors ranked across plants: per cell (plant, attacked scenario) of ``family``, the calibrated
    detectors' ranks by ADD (1 = fastest; ties share the mean rank); per detector the mean rank over the
    cells with a 95 % bootstrap interval over the cells (resampling plants x scenarios, not Monte Carlo
    noise). Only detectors with a calibrated result in every cell are ranked; the others are listed with
    the number of cells they miss (a learned detector knows only its training plant). Sentinels are not
    ranked. Returns ``{"family", "plants", "cells", "ranked": [{detector, mean_rank, low, high}],
    "excluded": [{detector, missing}]}``."""
    import scipy.stats

    board = [r for r in rows if r["family"] == family and r["variant"] == "calibrated" and not is_sentinel(r)
             and r["status"] == "ok" and r["add_s"] is not None]
    cells = list(dict.fromkeys((r["plant"], r["scenario"]) for r in rows if r["family"] == family
                               and r["variant"] == "calibrated" and r["attacked_runs"]))
    names = list(dict.fromkeys(display_name(r) for r in rows if r["family"] == family
                               and r["variant"] == "calibrated" and not is_sentinel(r)))
    add = {(display_name(r), r["plant"], r["scenario"]): r["add_s"] for r in board}
    complete = [n for n in names if all((n, *c) in add for c in cells)]
    excluded = [{"detector": n, "missing": sum((n, *c) not in add for c in cells)} for n in names if n not in complete]
    result = {"family": family, "plants": list(dict.fromkeys(p for p, _ in cells)), "cells": len(cells),
              "ranked": [], "excluded": excluded}
    if not complete or not cells:
        return result
    ranks = np.array([scipy.stats.rankdata([add[(n, *c)] for n in complete]) for c in cells])  # (cells, detectors)
    rng = np.random.default_rng(RANK_SEED)
    boot = ranks[rng.integers(0, len(cells), size=(RANK_RESAMPLES, len(cells)))].mean(axis=1)
    low, high = np.quantile(boot, [0.025, 0.975], axis=0)
    order = np.argsort(ranks.mean(axis=0), kind="stable")
    result["ranked"] = [{"detector": complete[k], "mean_rank": float(ranks[:, k].mean()), "low": float(low[k]),
                         "high": float(high[k])} for k in order]
    return result


#: The order of the families in the reports (the ranking family first) and a line on how to read each.
FAMILY_NOTES = {
    "population": "The ranking family: every run draws its own driver and plant from the documented ranges "
                  "(the population's test seeds); the detectors are given the nominal plant.",
    "shifted": "Loops beyond the population's ranges: what a deployment meets. Read it beside the ranking; the "
               "population's no-attack rows also give the PFA of these loops at the population's thresholds.",
    "realistic": "The nominal loop alone (suite v3's ranking family): one driver and plant, a reference.",
    "paper": "The paper's literal model, kept for reproduction, not a ranking: its input inverts to the undelayed "
             "measurement, so detectors that read the input (the sentinels, consistency, the learned bank's "
             "closed-loop predictors) exploit an artefact here.",
}


def family_order(families) -> list[str]:
    """``families`` in report order: those of :data:`FAMILY_NOTES` first, in its order."""
    order = list(FAMILY_NOTES)
    return sorted(dict.fromkeys(families), key=lambda f: order.index(f) if f in order else len(order))


def family_rankings(rows: list[dict]) -> dict[str, dict]:
    """:func:`plant_ranking` of every family of the board (across its plants and attacked scenarios)."""
    return {family: plant_ranking(rows, family) for family in family_order(r["family"] for r in rows)}


def ranking_lines(ranking: dict, *, min_plants: int = 2) -> list[str]:
    """A family's ranking as a Markdown table (empty with fewer than ``min_plants`` plants or two cells)."""
    if len(ranking.get("plants", [])) < min_plants or ranking.get("cells", 0) < 2 or not ranking["ranked"]:
        return []
    across = "plants" if len(ranking["plants"]) > 1 else "scenarios"
    lines = [f"## Across {across} ({ranking['family']} family)", "",
             f"Mean rank by calibrated ADD over {ranking['cells']} cells (plants {', '.join(ranking['plants'])} x "
             "attacked scenarios; 1 = fastest), with a 95 % bootstrap interval over the cells.", "",
             "| detector | mean rank [95% interval] |", "| --- | --- |"]
    lines += [f"| {r['detector']} | {r['mean_rank']:.2f} [{r['low']:.2f}, {r['high']:.2f}] |"
              for r in ranking["ranked"]]
    if ranking["excluded"]:
        lines += ["", "Not ranked (no calibrated result in every cell): " + ", ".join(
            f"{r['detector']} (misses {r['missing']} of {ranking['cells']})" for r in ranking["excluded"]) + "."]
    return lines + [""]


def oracle_ratios(rows: list[dict]) -> list[dict]:
    """Per scenario with an ``oracle`` row: the fastest ranked detector's ADD over the calibrated oracle's,
    with a 95 % interval (delta method on the log ratio, the two means taken as independent: conservative,
    since they share the runs), and the oracle's own interval half-width relative to its ADD."""
    out = []
    for o in rows:
        if o["detector"] != "oracle" or o["status"] != "ok" or not o.get("add_s"):
            continue
        where = (o["family"], o["plant"], o["scenario"])
        rivals = [r for r in rows if (r["family"], r["plant"], r["scenario"]) == where
                  and r["variant"] == "calibrated" and not is_sentinel(r) and r["status"] == "ok"
                  and r["add_s"] is not None]
        if not rivals:
            continue
        best = min(rivals, key=lambda r: r["add_s"])
        ratio = best["add_s"] / o["add_s"]
        spread = 1.96 * math.hypot((best["add_se_s"] or 0.0) / best["add_s"], (o["add_se_s"] or 0.0) / o["add_s"])
        out.append({"family": o["family"], "plant": o["plant"], "scenario": o["scenario"],
                    "detector": display_name(best), "add_s": best["add_s"], "oracle_add_s": o["add_s"],
                    "ratio": ratio, "ratio_low": ratio * math.exp(-spread), "ratio_high": ratio * math.exp(spread),
                    "ratio_is_lower_bound": bool(best["add_is_lower_bound"]),
                    "oracle_half_width": 1.96 * (o["add_se_s"] or 0.0) / o["add_s"]})
    return out


def oracle_lines(ratios: list[dict]) -> list[str]:
    """The oracle ratios as a Markdown table (empty without oracle rows)."""
    if not ratios:
        return []
    lines = ["## Against the calibrated oracle", "",
             "The fastest ranked detector per scenario, its ADD over the calibrated oracle's (a detector that knows "
             "each run's loop and the attack's delay path, not its onset), with a 95 % interval; the oracle's own "
             "interval half-width beside it.", "",
             "| family / scenario | fastest detector | ADD [s] | oracle ADD [s] | ratio [95% interval] | oracle +- |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in ratios:
        bound = ">= " if r["ratio_is_lower_bound"] else ""
        lines.append(f"| {board_family(r['family'], r['plant'])} / {r['scenario']} | {r['detector']} | "
                     f"{bound}{r['add_s']:.2f} | {r['oracle_add_s']:.2f} | {bound}{r['ratio']:.2f} "
                     f"[{r['ratio_low']:.2f}, {r['ratio_high']:.2f}] | {r['oracle_half_width']:.1%} |")
    return lines + [""]


def write_reports(rows: list[dict], out: Path, meta: dict) -> list[Path]:
    """Markdown + CSV + JSON + HTML (+ plots when matplotlib is there) of the leaderboard rows."""
    from experiments.board.page import html_page  # it imports this module

    out.mkdir(parents=True, exist_ok=True)
    plt = pyplot()
    pictures = figures(plt, rows, meta.get("curves", {})) if plt is not None else {}
    return [write_atomic(out / "leaderboard.json", strict_json({"meta": meta, "rows": rows})),
            write_atomic(out / "leaderboard.csv", _csv(rows)),
            write_atomic(out / "leaderboard.md", markdown_page(rows, meta, pictures)),
            write_atomic(out / "leaderboard.html", html_page(rows, meta, pictures)),
            *(write_atomic(out / name, data) for name, data in pictures.items())]


def group_of(r: dict) -> str:
    """The board family of a row (:func:`board_family`)."""
    return board_family(r["family"], r.get("plant"))


def _csv(rows: list[dict]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(ROW_FIELDS), lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: "" if v is None else json.dumps(v) if isinstance(v, list) else v
                      for k, v in strict(r).items()} for r in rows)
    return buffer.getvalue()


def attach_adaptive(rows: list[dict], found: dict) -> None:
    """Fill the adaptive-stealth fields of every ok calibrated row whose (detector, family) the stress test
    covered (``found`` from :func:`experiments.stress.report.adaptive_stealth`; default kwargs only; the
    stress test attacks the car)."""
    for r in rows:
        s = found.get((r["detector"], r["family"])) if r.get("plant") in (None, "car") else None  # the car's
        default_kwargs = r["detector_kwargs"] in ("{}", None)
        if s is not None and r["status"] == "ok" and r["variant"] == "calibrated" and default_kwargs:
            attacker = s["strongest"]
            if s.get("above_budget"):  # its false alarms ended attacks: not at the common operating point
                attacker += f"; {100 * s['no_attack_alarm_rate']:.1f} % false alarms without attack, above the budget"
            r.update(adaptive_stealth_s2=s["stealth"], adaptive_stealth_se_s2=s["stealth_se"],
                     adaptive_attacker=attacker)


def summary_lines(meta: dict) -> list[str]:
    lines = [f"{meta['runs']} runs per scenario, {meta['calibration_runs']} no-attack calibration runs per family; "
             f"seeds fixed per scenario. calibrated = per scenario, the threshold whose false-alarm probability "
             f"over that scenario's own pre-onset exposure is at most {meta['fa_budget']:.2%} with 95 % "
             "confidence (Clopper-Pearson); the held-out PFA beside it is measured on the scenario's own runs. "
             "Calibrated detectors are ranked by ADD; sentinels (cheats that exploit artefacts of the "
             "simulation) and reference rows are not ranked.",
             f"Command: `{meta['command']}`.",
             "Adaptive stealth: the strongest attack of the stress test (`python -m experiments.stress_test`) on the "
             "detector calibrated to the same budget for its 100 s episodes (its own threshold), time integral of "
             "the injected delay before detection relative to the same noise without attack (s^2; ceiling 200), "
             "with the attacker that reached it; "
             + "; ".join(meta.get("stress_test", []) or ["no stress-test results found"]) + "."]
    if meta.get("failed"):
        lines.append(f"**{len(meta['failed'])} detector(s) failed somewhere; see the FAILED rows.**")
    if not meta.get("succeeded"):
        lines.append("**No detector produced a result: every row below is a failure (or a reference).**")
    return lines


def markdown_page(rows: list[dict], meta: dict, figure_names, figure_dir: str = "") -> str:
    """The board as Markdown: how to read it, the rankings across scenarios, the oracle's ratios, the figures
    (``figure_dir`` + name), one table per scenario, provenance last."""
    summary = summary_lines(meta)
    lines = [f"# Delay-attack detector leaderboard (suite v{meta['suite_version']})", "", summary[0], "",
             *(line + "\n" for line in summary[1:] if line.startswith("**"))]
    for family, ranking in meta.get("rankings", {}).items():
        table = ranking_lines(ranking, min_plants=1)
        lines += table[:2] + [FAMILY_NOTES.get(family, ""), ""] + table[2:] if table else []
    lines += oracle_lines(meta.get("oracle_ratios", []))
    families = family_order(r["family"] for r in rows)

    def family_of(name: str) -> int:  # a figure's family in report order (another plant's after the car's)
        stem = name.removesuffix(".png")
        return next((k for k, f in enumerate(families) if stem.endswith(f"_{f}")), len(families))

    lines += [f"![{name.removesuffix('.png')}]({figure_dir}{name})\n" for name in sorted(figure_names, key=family_of)]
    scenarios = sorted(dict.fromkeys((group_of(r), r["scenario"]) for r in rows),
                       key=lambda gs: families.index(next(r["family"] for r in rows if group_of(r) == gs[0])))
    for family, scenario in scenarios:
        lines += [f"## {family} / {scenario}", "", meta["descriptions"].get(f"{family}/{scenario}", ""), "",
                  "| " + " | ".join(title for _, title in COLUMNS) + " |", "|" + " --- |" * len(COLUMNS)]
        for r in ranked([r for r in rows if (group_of(r), r["scenario"]) == (family, scenario)]):
            lines.append("| " + " | ".join(c.replace("|", "\\|") for c in table_cells(r)) + " |")
        lines.append("")
    lines += ["## Provenance", "", *(line + "\n" for line in summary[1:] if not line.startswith("**")),
              f"Suite v{meta['suite_version']}; {meta.get('date', '')}; this run {meta.get('seconds', 0):.0f} s "
              "(a rerun serves finished chunks from its cache); packages: "
              + ", ".join(f"{k} {v}" for k, v in (meta.get("versions", {}).get("packages") or {}).items()) + "."]
    return "\n".join(lines) + "\n"


def figure_name(kind: str, family: str) -> str:
    """File name of a board figure: ``add_vs_arl_<family>.png`` or ``add_bars_<family>.png``."""
    return f"{kind}_{family.replace('/', '-')}.png"


def figures(plt, rows: list[dict], curves: dict) -> dict[str, bytes]:
    """Per board family: the ADD-vs-ARL curves of every detector on every attacked scenario and the calibrated
    ADDs as bars, as PNG bytes by :func:`figure_name` (legends beside the axes, never over the data)."""
    out = {}
    for family in dict.fromkeys(group_of(r) for r in rows):
        panels = [key for key in curves if key.rsplit("/", 1)[0] == family and curves[key]]
        if panels:
            out[figure_name("add_vs_arl", family)] = _curves_figure(plt, family, panels, curves)
        calibrated = [r for r in rows if group_of(r) == family and r["variant"] == "calibrated"
                      and r["status"] == "ok" and r["add_s"] is not None]
        if calibrated:
            out[figure_name("add_bars", family)] = _bars_figure(plt, family, rows, calibrated)
    return out


def _label(name: str, width: int = 40) -> str:
    """A legend label of at most ``width`` characters (a long plug-in path keeps its end)."""
    return name if len(name) <= width else "..." + name[-(width - 3):]


def _curves_figure(plt, family: str, panels: list[str], curves: dict) -> bytes:
    from matplotlib.ticker import NullFormatter

    cols = min(len(panels), 4)
    n_rows = -(-len(panels) // cols)
    height = max(3.0 * n_rows + 0.5, 0.17 * len({n for key in panels for n in curves[key]}) + 1.0)
    fig, axes = plt.subplots(n_rows, cols, figsize=(3.6 * cols + 2.2, height), squeeze=False, layout="constrained")
    handles = {}
    for ax, key in zip(axes.flat, panels, strict=False):
        for k, (name, points) in enumerate(curves[key].items()):
            good = [p for p in points if p["add_s"] is not None and p["arl_s"] is not None]
            if not good:
                continue
            arl = np.array([p["arl_s"] for p in good], dtype=float)
            add = np.array([p["add_s"] for p in good], dtype=float)
            err = 1.96 * np.array([p["add_se_s"] or 0.0 for p in good], dtype=float)
            drawn = ax.errorbar(arl, add, yerr=err, marker="o", ms=3, lw=1, capsize=2, color=f"C{k % 10}",
                                ls="--" if name.startswith("sentinel-") else "-")
            handles.setdefault(name, drawn)
        ax.set(title=key.rsplit("/", 1)[1], xscale="log", yscale="log", xlabel="ARL to false alarm [s]",
               ylabel="ADD [s]")
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_minor_formatter(NullFormatter())  # decades only: minor labels overlap
        ax.grid(alpha=0.3, which="both")
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.suptitle(f"{family}: detection delay against false-alarm rate (95 % intervals)")
    fig.legend(handles.values(), [_label(n) for n in handles], loc="outside right upper", fontsize=7)
    return _png(fig, plt)


def _bars_figure(plt, family: str, rows: list[dict], calibrated: list[dict]) -> bytes:
    attacked = list(dict.fromkeys(r["scenario"] for r in calibrated))
    names = list(dict.fromkeys(display_name(r) for r in calibrated))
    height = max(4.0, 0.2 * len(names) + 1.5)  # room for the legend beside the axes
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(attacked)) + 2.5, height), layout="constrained")
    width = 0.8 / len(names)
    for k, name in enumerate(names):
        values = [next((r["add_s"] for r in calibrated if display_name(r) == name and r["scenario"] == s), np.nan)
                  for s in attacked]
        ax.bar(np.arange(len(attacked)) + k * width, values, width, label=_label(name),
               hatch="//" if name.startswith("sentinel-") else None)
    for detector, style, label in (("oracle", "k-", "calibrated oracle"), ("bound", "k:", "asymptotic reference")):
        for k, s in enumerate(attacked):
            value = next((r["add_s"] for r in rows if group_of(r) == family and r["scenario"] == s
                          and r["detector"] == detector and r["status"] == "ok"), None)
            if value is not None and value > 0:
                ax.plot([k - width / 2, k + 0.8 - width / 2], [value, value], style, lw=1.5, label=label)
                label = None  # once in the legend
    ax.set_xticks(np.arange(len(attacked)) + 0.4 - width / 2, attacked, rotation=20)
    ax.set(ylabel="ADD [s] (log scale)", yscale="log")
    sentinels = "\n(hatched: sentinels, never ranked)" if any(n.startswith("sentinel-") for n in names) else ""
    ax.set_title(f"{family}: calibrated detectors at one false-alarm budget{sentinels}", fontsize=10)
    fig.legend(loc="outside right upper", fontsize=7)
    return _png(fig, plt)


def _png(fig, plt) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    return buffer.getvalue()
