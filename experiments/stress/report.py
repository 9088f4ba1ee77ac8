"""The stress test's summary (strongest attacker vs the best scripted schedule, per detector and objective),
its tables and its learning-curve figure."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from delay_env.plotting import pyplot, save_figure

#: Two-sided 95 % normal quantile: a margin "beats" when it exceeds this many standard errors.
Z95 = 1.96
UNITS = {"delay": "s^2", "damage": "(km/h)^2 s"}


def paired_se(a: dict, b: dict) -> float:
    """Standard error of ``a["stealth"] - b["stealth"]``: from the per-episode differences when both rows
    carry their evaluation ``scores`` (the same episodes, common random numbers), else as if independent."""
    if a.get("scores") is not None and b.get("scores") is not None:
        diff = np.asarray(a["scores"]) - np.asarray(b["scores"])
        return float(diff.std(ddof=1) / np.sqrt(diff.size)) if diff.size > 1 else 0.0
    return float(np.hypot(a["stealth_se"], b["stealth_se"]))


def summarise(rows: list[dict], fa_budget: float) -> list[dict]:
    """Per (detector, family, objective, max_attack_delay): the best scripted schedule and the strongest
    attacker of the suite, both chosen on the selection episodes and reported on the evaluation episodes,
    the margin with its standard error (paired over the evaluation episodes), and the verdict.
    ``above_budget``: the held-out false-alarm rate without attack (95 % interval) lies above ``fa_budget``,
    so the detector is not at the common operating point there (a false alarm also ends an attack's damage)."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        key = (row["detector"], row["family"], row["objective"], row["max_attack_delay"])
        groups.setdefault(key, []).append(row)
    out = []
    for (detector, family, objective, top), group in groups.items():
        scripted = [r for r in group if r["kind"] == "scripted"]
        strongest = max(group, key=lambda r: r["selection_stealth"])
        best = max(scripted, key=lambda r: r["selection_stealth"]) if scripted else None
        entry = {"detector": detector, "family": family, "objective": objective, "max_attack_delay": top,
                 "threshold": group[0]["threshold"], "strongest": strongest["attacker"],
                 "strongest_kind": strongest["kind"], "strongest_seed": strongest["seed"],
                 "white_box": strongest["white_box"], "stealth": strongest["stealth"],
                 "stealth_se": strongest["stealth_se"], "ceiling": strongest.get("ceiling"),
                 "no_attack_alarm_rate": strongest["no_attack_alarm_rate"],
                 "no_attack_alarm_low": strongest["no_attack_alarm_low"],
                 "no_attack_alarm_high": strongest["no_attack_alarm_high"],
                 "above_budget": bool(strongest["no_attack_alarm_low"] > fa_budget), "attackers": len(group),
                 "best_scripted": None, "best_scripted_stealth": None, "best_scripted_se": None,
                 "margin": None, "margin_se": None, "verdict": "no scripted attacker ran"}
        if best is not None:
            margin = strongest["stealth"] - best["stealth"]
            se = paired_se(strongest, best)
            ceiling = entry["ceiling"]
            if margin > Z95 * se:
                verdict = "beats the best scripted"
            elif ceiling is not None and best["stealth"] + Z95 * best["stealth_se"] >= ceiling:
                verdict = "scripted at the ceiling: no attack can beat it by more than its CI"
            else:
                verdict = "does not beat the best scripted"
            entry.update(best_scripted=best["attacker"], best_scripted_stealth=best["stealth"],
                         best_scripted_se=best["stealth_se"], margin=margin, margin_se=se, verdict=verdict)
        out.append(entry)
    return out


def _num(x: float) -> str:
    """One decimal, two where the value is below 1 (a standard error of 0.04 is not 0.0)."""
    return f"{x:.1f}" if abs(x) >= 1 or x == 0 else f"{x:.2f}"


def _pm(value, se) -> str:
    return "--" if value is None else f"{_num(value)} +- {_num(se)}"


def _alarms(s: dict) -> str:
    """The held-out false-alarm rate without attack of a summary entry, flagged above the budget."""
    text = f"{s['no_attack_alarm_rate']:.3f} [{s['no_attack_alarm_low']:.3f}, {s['no_attack_alarm_high']:.3f}]"
    return f"**{text} above the budget**" if s["above_budget"] else text


def markdown(summary: list[dict], rows: list[dict], meta: dict) -> str:
    """The summary table, then per detector and objective every attacker's row."""
    lines = [f"# Stress test ({meta['family']} family, false-alarm budget {meta['fa_budget']:g} per episode)", "",
             f"`{meta['command']}`", "",
             "Stealth = damage before detection, relative to the same detector on the same noise without attack "
             "(an alarm counts as a detection only before the no-attack run's alarm). Selection and evaluation "
             "episodes are disjoint; values are evaluation means +- standard error.", "",
             *([f"**FAILED** {what}: {error}" for what, error in meta.get("failed", {}).items()] + [""]
               if meta.get("failed") else []),
             "| detector | objective | max delay [s] | threshold | no-attack alarms [95% CI] | strongest attacker | "
             "stealth | best scripted | stealth | margin | ceiling | verdict |", "|" + " --- |" * 12]
    for s in summary:
        unit = UNITS[s["objective"]]
        ceiling = "--" if s["ceiling"] is None else f"{s['ceiling']:.1f}"
        margin = "--" if s["margin"] is None else f"{'+' if s['margin'] >= 0 else ''}{_pm(s['margin'], s['margin_se'])}"
        lines.append(f"| {s['detector']} | {s['objective']} [{unit}] | {s['max_attack_delay'] / 10:.1f} | "
                     f"{s['threshold']:.4g} | {_alarms(s)} | {s['strongest']} | {_pm(s['stealth'], s['stealth_se'])} | "
                     f"{s['best_scripted']} | {_pm(s['best_scripted_stealth'], s['best_scripted_se'])} | {margin} | "
                     f"{ceiling} | {s['verdict']} |")
    for point, title in (("calibrated", "Every attacker at the calibrated threshold"),
                         ("default", "Labelled extra: scripted attackers at the detectors' raw default thresholds "
                                     "(e.g. the paper's xi = 0.4; not a common operating point)")):
        lines += ["", f"## {title}", "",
                  "| detector | objective | max delay [s] | threshold | attacker | seed | white-box | stealth | "
                  "detected | no-attack alarms [95% CI] | undetected [s] |", "|" + " --- |" * 11]
        chosen = [r for r in rows if r.get("operating_point", "calibrated") == point]
        for r in sorted(chosen, key=lambda r: (r["detector"], r["objective"], r["max_attack_delay"], -r["stealth"])):
            lines.append(
                f"| {r['detector']} | {r['objective']} | {r['max_attack_delay'] / 10:.1f} | {r['threshold']:.4g} | "
                f"{r['attacker']} | {r['seed']} | {'yes' if r['white_box'] else 'no'} | "
                f"{_pm(r['stealth'], r['stealth_se'])} | {r['detection_rate']:.3f} | "
                f"{r['no_attack_alarm_rate']:.3f} [{r['no_attack_alarm_low']:.3f}, {r['no_attack_alarm_high']:.3f}] | "
                f"{r['undetected_s']:.1f} |")
    return "\n".join(lines) + "\n"


def plot_curves(curves: list[dict], path: Path, title: str, summary: list[dict] = ()) -> Path | None:
    """Learning curves: evaluation stealth of each learned attacker's snapshots (one line per seed, 95 %
    bars), and CMA-ES's best score per generation on its training episodes, one panel per detector and
    objective; dashed lines: the best scripted schedule and the strongest attacker of ``summary``."""
    plt = pyplot()
    panels = sorted({(c["detector"], c["objective"]) for c in curves})
    if plt is None or not panels:
        return None
    cols = 2
    rows_n = (len(panels) + 1) // cols
    fig, axes = plt.subplots(rows_n, cols, figsize=(11, 2.8 * rows_n), squeeze=False)
    colors = {"ppo": "C0", "recurrent-ppo": "C1", "ppo-whitebox": "C3", "cma-es": "C2"}
    for ax, (detector, objective) in zip(axes.flat, panels, strict=False):
        for c in curves:
            if (c["detector"], c["objective"]) != (detector, objective) or not c["points"]:
                continue
            steps = [p["steps"] for p in c["points"]]
            if c["attacker"] == "cma-es":
                values, errors = [p["best"] for p in c["points"]], None
            else:
                values, errors = [p["stealth"] for p in c["points"]], [Z95 * p["stealth_se"] for p in c["points"]]
            label = "cma-es (training episodes)" if c["attacker"] == "cma-es" else c["attacker"]
            ax.errorbar(steps, values, yerr=errors, color=colors.get(c["attacker"], "k"), marker="o", ms=3,
                        label=label if c["seed"] == 0 else None, alpha=0.8)
        top = max((c["max_attack_delay"] for c in curves), default=None)
        for s in summary:
            if (s["detector"], s["objective"], s["max_attack_delay"]) == (detector, objective, top):
                if s["best_scripted_stealth"] is not None:
                    ax.axhline(s["best_scripted_stealth"], color="0.4", ls="--", lw=1,
                               label=f"best scripted ({s['best_scripted']})")
                ax.axhline(s["stealth"], color="k", ls=":", lw=1, label=f"strongest ({s['strongest']})")
        ax.set_xscale("log")
        ax.set_title(f"{detector}, {objective}", fontsize=9)
        ax.set_ylabel(f"stealth [{UNITS[objective]}]", fontsize=8)
        ax.legend(fontsize=7)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("environment steps of training / search")
    fig.suptitle(title, fontsize=10)
    return save_figure(plt, fig, path)


def plot_summary(summary: list[dict], path: Path, title: str) -> Path | None:
    """Per objective, each detector's strongest attack (stealth with its 95 % interval, log scale) beside the best
    scripted schedule, detectors ordered from the most robust; the largest delay of ``summary`` only."""
    plt = pyplot()
    top = max((s["max_attack_delay"] for s in summary), default=None)
    chosen = [s for s in summary if s["max_attack_delay"] == top]
    objectives = list(dict.fromkeys(s["objective"] for s in chosen))
    if plt is None or not objectives:
        return None
    fig, axes = plt.subplots(1, len(objectives), figsize=(5.5 * len(objectives), 3.8), squeeze=False,
                             layout="constrained")
    for ax, objective in zip(axes[0], objectives, strict=True):
        mine = sorted((s for s in chosen if s["objective"] == objective), key=lambda s: s["stealth"])
        y = np.arange(len(mine))
        ax.barh(y, [s["stealth"] for s in mine], xerr=[Z95 * s["stealth_se"] for s in mine], color="C3",
                label="strongest adaptive attack")
        off = [k for k, s in enumerate(mine) if s.get("above_budget")]
        if off:  # not at the common operating point: grey, and the held-out false-alarm rate on the label
            ax.barh(y[off], [mine[k]["stealth"] for k in off], color="0.75", hatch="//",
                    label="false alarms without attack above the budget")
        ax.scatter([s["best_scripted_stealth"] or np.nan for s in mine], y, color="k", marker="|", s=200, zorder=3,
                   label="best scripted schedule")
        labels = [s["detector"] + (f" ({100 * s['no_attack_alarm_rate']:.1f} % false alarms)"
                                   if s.get("above_budget") else "") for s in mine]
        ax.set_yticks(y, labels, fontsize=8)
        ax.invert_yaxis()  # the most robust on top
        ax.set_xscale("log")
        ax.set_xlabel(f"stealth [{UNITS[objective]}] (lower: more robust)")
        ax.set_title(f"{objective} objective", fontsize=10)
        ax.grid(axis="x", alpha=0.3, which="both")
    handles = {label: handle for ax in axes[0] for handle, label in zip(*ax.get_legend_handles_labels(), strict=True)}
    fig.legend(handles.values(), handles.keys(), loc="outside lower center", ncols=len(handles), fontsize=8)
    fig.suptitle(title, fontsize=10)
    return save_figure(plt, fig, path)


#: Where the leaderboard looks for stress-test results: the default output first, then the committed run.
STRESS_RESULTS = (Path("results/stress_test/stress_test.json"), Path("docs/data/stress_test.json"))


def usable_stress_results(paths, family_budget: dict[str, float]) -> tuple[tuple[Path, dict] | None, list[str]]:
    """The first stress-test JSON among ``paths`` at one of ``family_budget``'s (family, false-alarm budget)
    pairs, not a --quick run, with at least one fresh detector (its recorded ``meta.versions`` entry equals
    this installation's :func:`~experiments.stress.tasks.stress_identity`), as ``(path, data)`` with
    ``data["summary"]`` and ``data["rows"]`` cut to those detectors; and notes on what was not used and why
    (missing files are skipped silently; a stale detector is named with what changed)."""
    from experiments.stress.tasks import stress_identity

    notes = []
    for path in paths:
        path = Path(path)
        if not path.is_file():
            continue
        try:
            data = json.loads(path.read_text())
            meta, summary = data["meta"], data["summary"]
            versions = meta.get("versions") or {}
            detectors = list(dict.fromkeys(s["detector"] for s in summary))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            notes.append(f"stress test {path} not used: unreadable ({type(err).__name__}: {err})")
            continue
        if meta.get("quick"):
            notes.append(f"stress test {path} not used: a --quick smoke run")
            continue
        if family_budget.get(meta.get("family")) != meta.get("fa_budget"):
            notes.append(f"stress test {path} not used: family {meta.get('family')} at budget "
                         f"{meta.get('fa_budget')}, not one of the board's {family_budget}")
            continue
        changes = {d: identity_changes(versions.get(d), stress_identity(d, meta.get("family", "realistic")))
                   for d in detectors}
        stale = [d for d in detectors if changes[d]]
        if stale:
            notes.append(f"stress test {path}: " + "; ".join(f"{d} stale ({changes[d]})" for d in stale)
                         + "; not used; rerun python -m experiments.stress_test (the others' tasks come from its "
                         "cache)")
        if len(stale) == len(detectors):
            continue
        fresh = {**data, "summary": [s for s in summary if s["detector"] not in stale],
                 "rows": [r for r in data.get("rows", []) if r.get("detector") not in stale]}
        return (path, fresh), notes
    return None, notes


def identity_changes(recorded, current, where: str = "") -> str:
    """What differs between a recorded identity (nested dicts of versions) and the current one, e.g.
    ``"detector.version 1 -> 2, packages.numpy '2.3.1' -> '2.4.6'"``; "" when they are equal."""
    if recorded == current:
        return ""
    if recorded is None and not where:
        return "no versions recorded"
    if isinstance(recorded, dict) and isinstance(current, dict):
        keys = sorted({*recorded, *current})
        parts = [identity_changes(recorded.get(k), current.get(k), f"{where}{k}.") for k in keys]
        return ", ".join(part for part in parts if part)
    return f"{where.rstrip('.')} {recorded!r} -> {current!r}"


def adaptive_stealth(paths, family_budget: dict[str, float]) -> tuple[dict, list[str]]:
    """The board's "adaptive stealth" per ``(detector, family)``: the strongest attacker of the first usable
    stress-test JSON among ``paths`` (:func:`usable_stress_results`; delay objective, its largest attack
    delay), and notes on what was not used and why.

    ``family_budget`` maps each family of the board to its false-alarm budget."""
    usable, notes = usable_stress_results(paths, family_budget)
    if usable is None:
        return {}, notes
    path, data = usable
    summary = data["summary"]
    top = max((s["max_attack_delay"] for s in summary), default=None)
    found = {(s["detector"], s["family"]): s for s in summary
             if s["objective"] == "delay" and s["max_attack_delay"] == top}
    return found, notes + [f"adaptive stealth from {path} ({data['meta'].get('command')})"]
