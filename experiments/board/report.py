"""Aggregate task results into leaderboard rows; write Markdown, CSV, JSON and plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from detectors.metrics import mean_se, wilson_interval
from experiments.common import pyplot, save_figure, write_csv

DT = 0.1


def merge(results: list[dict]) -> dict:
    """Concatenate the per-run lists of a (detector, scenario)'s chunks (in run order)."""
    failed = [r for r in results if r["status"] != "ok"]
    if failed:
        return {"status": "failed", "error": failed[0]["error"]}
    out = {"status": "ok", "n_steps": results[0]["n_steps"], "alarm_on_low": results[0]["alarm_on_low"]}
    for key in ("onset", "pre_extreme", "post_extreme", "pre_steps"):
        out[key] = np.concatenate([r[key] for r in results])
    for key in ("tau", "pre_alarms"):
        out[key] = np.concatenate([np.asarray(r[key]) for r in results], axis=1)
    seconds = sum(r["us_per_step"] * len(r["onset"]) for r in results) / sum(len(r["onset"]) for r in results)
    out["us_per_step"] = seconds
    return out


def calibrate(merged: dict, budget: float) -> float | None:
    """The threshold whose per-episode false-alarm probability on these no-attack runs is at most ``budget``."""
    if merged["status"] != "ok":
        return None
    extremes = np.sort(merged["pre_extreme"])[::-1]  # most alarming first (score = -statistic when low)
    k = int(np.floor(budget * extremes.size))  # runs allowed to alarm
    level = np.nextafter(extremes[k], np.inf) if k < extremes.size else extremes[-1]  # score needed to alarm
    return float(-level) if merged["alarm_on_low"] else float(level)




def metrics(merged: dict, index: int, clean: dict | None) -> dict:
    """Leaderboard metrics for threshold ``index`` of a merged (detector, scenario) result."""
    onset, tau, n_steps = merged["onset"], merged["tau"][index], merged["n_steps"]
    attacked = onset < n_steps
    false = tau < onset
    censored = attacked & (tau >= n_steps)
    delay = np.maximum(0, tau - onset) * DT
    add, add_se = mean_se(delay[attacked & ~censored])
    true = attacked & ~false & ~censored
    low, high = wilson_interval(int(false.sum()), onset.size)
    pre_steps = merged["pre_steps"].sum()
    row = {"ADD_s": add, "ADD_se_s": add_se, "ADD_true_detections_s": mean_se(((tau - onset) * DT)[true])[0],
           "PFA": float(false.mean()), "PFA_low": low, "PFA_high": high,
           "FA_per_step": float(merged["pre_alarms"][index].sum() / pre_steps) if pre_steps else float("nan"),
           "detection_rate": float(true.sum() / attacked.sum()) if attacked.any() else float("nan"),
           "censored": int(censored.sum()), "AUC": roc_auc(merged, clean) if clean else float("nan"),
           "us_per_step": merged["us_per_step"]}
    return row


def roc_curve(merged: dict, clean: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode PFA on the no-attack runs against detection rate on the attacked runs, over thresholds."""
    clean_scores = np.asarray(clean["pre_extreme"])
    attacked = merged["onset"] < merged["n_steps"]
    pre, post = merged["pre_extreme"][attacked], merged["post_extreme"][attacked]
    levels = np.unique(np.concatenate([clean_scores, pre, post]))[::-1]  # alarm when score >= level
    pfa = (clean_scores[None, :] >= levels[:, None]).mean(axis=1)
    detected = ((pre[None, :] < levels[:, None]) & (post[None, :] >= levels[:, None])).mean(axis=1)
    last = detected[-1] if detected.size else 0.0
    return np.concatenate([[0.0], pfa, [1.0]]), np.concatenate([[0.0], detected, [last]])


def roc_auc(merged: dict, clean: dict) -> float:
    if not (merged["onset"] < merged["n_steps"]).any():
        return float("nan")
    pfa, detected = roc_curve(merged, clean)
    return float(np.trapezoid(detected, pfa))


def reference_rows(scenario_onsets: dict[str, tuple[np.ndarray, int]]) -> list[dict]:
    """The null (never alarms) and oracle (alarms at the onset) rows, for scale."""
    rows = []
    for name, (onset, n_steps) in scenario_onsets.items():
        attacked = onset < n_steps
        for detector, detected in (("null (never alarms)", 0.0), ("oracle (alarms at onset)", 1.0)):
            rows.append({"detector": detector, "variant": "-", "scenario": name, "status": "ok",
                         "threshold": float("nan"), "ADD_s": 0.0 if detected and attacked.any() else float("nan"),
                         "ADD_se_s": 0.0 if detected else float("nan"),
                         "ADD_true_detections_s": 0.0 if detected else float("nan"), "PFA": 0.0, "PFA_low": 0.0,
                         "PFA_high": wilson_interval(0, onset.size)[1], "FA_per_step": 0.0,
                         "detection_rate": detected if attacked.any() else float("nan"),
                         "censored": 0 if detected else int(attacked.sum()),
                         "AUC": (1.0 if detected else 0.0) if attacked.any() else float("nan"), "us_per_step": 0.0})
    return rows


def _fmt(value, digits: int = 3) -> str:
    if isinstance(value, float):
        return "--" if np.isnan(value) else f"{value:.{digits}f}"
    return str(value)


def write_reports(rows: list[dict], out: Path, meta: dict) -> list[Path]:
    """Markdown + CSV + JSON + plots of the leaderboard rows."""
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "leaderboard.csv", rows)
    (out / "leaderboard.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2, default=float))
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    lines = [f"# Delay-attack detector leaderboard (suite v{meta['suite_version']})", "",
             f"{meta['runs']} runs per scenario, seeds fixed per scenario; calibrated = threshold set for a "
             f"per-episode false-alarm probability of {meta['fa_budget']:.0%} on the 'calibration' scenario. "
             f"Command: `{meta['command']}`.", ""]
    for scenario in scenarios:
        lines += [f"## {scenario}", "", f"{meta['descriptions'].get(scenario, '')}", "",
                  "| detector | variant | threshold | ADD (Def. 2) +- 95% CI [s] | delay of true detections [s] | "
                  "PFA [95% CI] | FA/step | detection | censored | AUC | us per run-step |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in (r for r in rows if r["scenario"] == scenario):
            if r["status"] != "ok":
                lines.append(f"| {r['detector']} | {r['variant']} | -- | failed: {r.get('error', '')[:80]} "
                             "| | | | | | | |")
                continue
            add = f"{_fmt(r['ADD_s'], 2)} +- {_fmt(1.96 * r['ADD_se_s'], 2)}"
            threshold = "--" if np.isnan(r["threshold"]) else f"{r['threshold']:.4g}"
            lines.append(f"| {r['detector']} | {r['variant']} | {threshold} | {add} | "
                         f"{_fmt(r['ADD_true_detections_s'], 2)} | "
                         f"{_fmt(r['PFA'])} [{_fmt(r['PFA_low'])}, {_fmt(r['PFA_high'])}] | "
                         f"{r['FA_per_step']:.2g} | {_fmt(r['detection_rate'])} | {r['censored']} | {_fmt(r['AUC'])} | "
                         f"{_fmt(r['us_per_step'], 2)} |")
        lines.append("")
    (out / "leaderboard.md").write_text("\n".join(lines))
    outputs = [out / "leaderboard.md", out / "leaderboard.csv", out / "leaderboard.json"]
    plt = pyplot()
    if plt is not None and meta.get("roc"):
        outputs += _plots(plt, rows, meta["roc"], out)
    return outputs


def _plots(plt, rows: list[dict], roc: dict, out: Path) -> list[Path]:
    attacked = [s for s in roc if roc[s]]
    n = len(attacked)
    cols = min(n, 4)
    fig, axes = plt.subplots(-(-n // cols), cols, figsize=(4 * cols, 3.4 * -(-n // cols)), squeeze=False)
    for ax, scenario in zip(axes.flat, attacked, strict=False):
        for detector, (pfa, detected) in roc[scenario].items():
            ax.plot(pfa, detected, label=detector, lw=1)
        ax.plot([0, 1], [0, 1], color="gray", lw=0.5, ls=":")
        ax.set(title=scenario, xlabel="PFA per episode (no attack)", ylabel="detection rate", xlim=(0, 1), ylim=(0, 1))
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    save_figure(plt, fig, out / "roc.png", dpi=110)
    calibrated = [r for r in rows if r["variant"].startswith("calibrated") and r["status"] == "ok"
                  and r["scenario"] in attacked]
    detectors = list(dict.fromkeys(r["detector"] for r in calibrated))
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(attacked)), 3.8))
    width = 0.8 / max(len(detectors), 1)
    for k, detector in enumerate(detectors):
        values = [next((r["ADD_true_detections_s"] for r in calibrated if r["detector"] == detector
                        and r["scenario"] == s), np.nan) for s in attacked]
        ax.bar(np.arange(len(attacked)) + k * width, values, width, label=detector)
    ax.set_xticks(np.arange(len(attacked)) + 0.4 - width / 2, attacked, rotation=20)
    ax.set(ylabel="delay of true detections [s]", yscale="log",
           title="Calibrated detectors (common false-alarm budget); see the table for detection rates")
    ax.legend(fontsize=7)
    save_figure(plt, fig, out / "add_bars.png", dpi=110)
    return [out / "roc.png", out / "add_bars.png"]
