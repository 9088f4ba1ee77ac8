"""The leaderboard as one self-contained HTML page: figures embedded, a section per family that opens with its
ranking across scenarios and its figures, then per scenario a sortable table of the ranked rows, the reference
rows set apart and the default-threshold rows behind a toggle; provenance in a box at the end."""

from __future__ import annotations

import base64
import html
import math

from delay_env.plants import PLANTS
from experiments.board.report import (
    COLUMNS,
    FAMILY_NOTES,
    family_order,
    figure_name,
    group_of,
    is_sentinel,
    ranked,
    summary_lines,
    table_cells,
)

ZOO_ORDER = {name: k for k, name in enumerate(PLANTS)}
#: The number each column sorts by (``data-v``); the other columns sort by their text.
SORT_FIELDS = {"threshold": "threshold", "add": "add_s", "delay_true_detections_s": "delay_true_detections_s",
               "detection_rate": "detection_rate", "pfa": "pfa", "arl": "arl_s", "fa_per_step": "fa_per_step",
               "censored": "censored", "us_per_step": "us_per_step", "adaptive": "adaptive_stealth_s2",
               "deployment": "pfa_worst_bin"}

STYLE = """
body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1400px;padding:0 1em;color:#222}
h1{font-size:1.6em}h2{border-bottom:2px solid #ccc;padding-bottom:.2em;margin-top:2em}h3{margin-top:1.6em}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}td,th{border:1px solid #ddd;padding:3px 7px;
text-align:left;vertical-align:top}th{background:#f3f3f3}table.sortable th{cursor:pointer}
table.sortable th:after{content:" \\2195";color:#aaa}tr.failed td{background:#fdd}tr.sentinel td{color:#777}
tbody.reference td{background:#f6f6fb;color:#555;font-style:italic}img{max-width:100%;height:auto}
figure{margin:1em 0}.box{background:#f7f7f7;border:1px solid #ddd;padding:.6em 1em;font-size:.85em}
nav a{margin-right:1em}details{margin:.4em 0 1em}summary{cursor:pointer;color:#335}
"""

#: Click a header to sort its table's first body (the ranked rows) by that column; missing values last.
SCRIPT = """
document.querySelectorAll("table.sortable th").forEach((th, i) => th.addEventListener("click", () => {
  const body = th.closest("table").tBodies[0], up = th.dataset.dir !== "up";
  th.dataset.dir = up ? "up" : "down";
  const key = td => td.dataset.v === undefined ? td.textContent : parseFloat(td.dataset.v);
  [...body.rows].sort((a, b) => {
    const x = key(a.cells[i]), y = key(b.cells[i]);
    if (Number.isNaN(x) || Number.isNaN(y)) return Number.isNaN(x) - Number.isNaN(y);
    const c = typeof x === "number" ? x - y : String(x).localeCompare(String(y));
    return up ? c : -c;
  }).forEach(r => body.appendChild(r));
}));
"""


def _e(text) -> str:
    return html.escape(str(text))


def _sort_value(r: dict, key: str) -> str | None:
    field = SORT_FIELDS.get(key)
    if field is None:
        return None
    value = r.get(field)
    return "" if value is None or (isinstance(value, float) and not math.isfinite(value)) else repr(float(value))


def _row(r: dict) -> str:
    cls = "failed" if r["status"] != "ok" else "sentinel" if is_sentinel(r) else r["variant"]
    cells = []
    for (key, _), text in zip(COLUMNS, table_cells(r), strict=True):
        value = _sort_value(r, key)
        cells.append(f"<td>{_e(text)}</td>" if value is None else f"<td data-v='{value}'>{_e(text)}</td>")
    return f"<tr class='{cls}'>{''.join(cells)}</tr>"


def _table(rows: list[dict], references: list[dict] = (), *, sortable: bool = True) -> str:
    head = "".join(f"<th>{_e(title)}</th>" for _, title in COLUMNS)
    parts = [f"<table class='{'sortable' if sortable else 'plain'}'><thead><tr>{head}</tr></thead>",
             "<tbody>" + "".join(_row(r) for r in rows) + "</tbody>"]
    if references:
        parts.append("<tbody class='reference'>" + "".join(_row(r) for r in references) + "</tbody>")
    return "".join(parts) + "</table>"


def _ranking(ranking: dict) -> str:
    if not ranking or ranking.get("cells", 0) < 2 or not ranking.get("ranked"):
        return ""
    across = "plants and scenarios" if len(ranking["plants"]) > 1 else "scenarios"
    body = "".join(f"<tr><td>{_e(r['detector'])}</td><td data-v='{r['mean_rank']!r}'>{r['mean_rank']:.2f} "
                   f"[{r['low']:.2f}, {r['high']:.2f}]</td></tr>" for r in ranking["ranked"])
    text = (f"<h3>Ranking across {across}</h3><p>Mean rank by calibrated ADD over {ranking['cells']} attacked "
            f"scenarios (1 = fastest), with a 95 % bootstrap interval over the scenarios.</p>"
            f"<table class='sortable'><thead><tr><th>detector</th><th>mean rank [95% interval]</th></tr></thead>"
            f"<tbody>{body}</tbody></table>")
    if ranking["excluded"]:
        text += "<p>Not ranked (no calibrated result in every scenario): " + _e(", ".join(
            f"{r['detector']} (misses {r['missing']} of {ranking['cells']})" for r in ranking["excluded"])) + ".</p>"
    return text


def _oracle(ratios: list[dict]) -> str:
    if not ratios:
        return ""
    body = "".join(
        f"<tr><td>{_e(r['scenario'])}</td><td>{_e(r['detector'])}</td><td>{r['add_s']:.2f}</td>"
        f"<td>{r['oracle_add_s']:.2f}</td><td data-v='{r['ratio']!r}'>{'&ge; ' if r['ratio_is_lower_bound'] else ''}"
        f"{r['ratio']:.2f} [{r['ratio_low']:.2f}, {r['ratio_high']:.2f}]</td>"
        f"<td>{r['oracle_half_width']:.1%}</td></tr>" for r in ratios)
    return ("<h3>Against the calibrated oracle</h3><p>The fastest ranked detector per scenario, its ADD over the "
            "calibrated oracle's (knows each run's loop and the attack's delay path, not its onset), with a 95 % "
            "interval.</p><table class='sortable'><thead><tr><th>scenario</th><th>fastest detector</th>"
            "<th>ADD [s]</th><th>oracle ADD [s]</th><th>ratio [95% interval]</th><th>oracle &plusmn;</th></tr>"
            f"</thead><tbody>{body}</tbody></table>")


def _figure(pictures: dict[str, bytes], name: str, caption: str) -> str:
    if name not in pictures:
        return ""
    data = base64.b64encode(pictures[name]).decode("ascii")
    return (f"<figure><img alt='{_e(caption)}' src='data:image/png;base64,{data}'>"
            f"<figcaption>{_e(caption)}</figcaption></figure>")


def _scenario(meta: dict, group: str, scenario: str, rows: list[dict]) -> str:
    mine = ranked(rows)
    main = [r for r in mine if r["variant"] == "calibrated" or (r["status"] != "ok" and r["variant"] != "reference")]
    references = [r for r in mine if r["variant"] == "reference"]
    defaults = [r for r in mine if r["variant"] == "default" and r["status"] == "ok"]
    parts = [f"<h3 id='{_e(group)}/{_e(scenario)}'>{_e(group)} / {_e(scenario)}</h3>",
             f"<p>{_e(meta.get('descriptions', {}).get(f'{group}/{scenario}', ''))}</p>", _table(main, references)]
    if defaults:
        parts.append(f"<details><summary>Default thresholds ({len(defaults)} rows; each at its own false-alarm rate, "
                     f"so not comparable with each other)</summary>{_table(defaults, sortable=False)}</details>")
    return "".join(parts)


def html_page(rows: list[dict], meta: dict, pictures: dict[str, bytes]) -> str:
    """The whole page (a string); ``pictures`` from :func:`experiments.board.report.figures`."""
    families = family_order(r["family"] for r in rows)
    parts = ["<!doctype html><html lang='en'><head><meta charset='utf-8'>",
             "<meta name='viewport' content='width=device-width, initial-scale=1'>",
             f"<title>Delay-attack detector leaderboard (suite v{_e(meta['suite_version'])})</title>",
             f"<style>{STYLE}</style></head><body>",
             f"<h1>Delay-attack detector leaderboard (suite v{_e(meta['suite_version'])})</h1>",
             "<nav>" + "".join(f"<a href='#{_e(f)}'>{_e(f)}</a>" for f in families) + "</nav>"]
    summary = summary_lines(meta)
    parts += [f"<p><strong>{_e(line.strip('*'))}</strong></p>" if line.startswith("**") else "" for line in summary]
    parts.append(f"<p>{_e(summary[0])}</p>")
    for family in families:
        parts.append(f"<section id='{_e(family)}'><h2>{_e(family)}</h2><p>{_e(FAMILY_NOTES.get(family, ''))}</p>")
        parts.append(_ranking(meta.get("rankings", {}).get(family, {})))
        parts.append(_oracle([r for r in meta.get("oracle_ratios", []) if r["family"] == family]))
        groups = sorted(dict.fromkeys(group_of(r) for r in rows if r["family"] == family),
                        key=lambda g: ZOO_ORDER.get(next(r["plant"] for r in rows if group_of(r) == g), 0))
        for group in groups:
            parts.append(_figure(pictures, figure_name("add_bars", group),
                                 f"{group}: calibrated ADD per scenario (log scale)"))
            parts.append(_figure(pictures, figure_name("add_vs_arl", group),
                                 f"{group}: ADD against the ARL to false alarm, threshold by threshold"))
        for group in groups:
            scenarios = list(dict.fromkeys(r["scenario"] for r in rows if group_of(r) == group))
            for scenario in scenarios:
                parts.append(_scenario(meta, group, scenario,
                                       [r for r in rows if group_of(r) == group and r["scenario"] == scenario]))
        parts.append("</section>")
    versions = "; ".join(f"{_e(k)} {_e(v)}" for k, v in (meta.get("versions", {}).get("packages") or {}).items())
    parts.append("<h2>Provenance</h2><div class='box'>"
                 + "".join(f"<p>{_e(line)}</p>" for line in summary[1:] if not line.startswith("**"))
                 + f"<p>Suite v{_e(meta['suite_version'])}; families {_e(', '.join(families))}; "
                 f"{_e(meta.get('date', ''))}; this run {meta.get('seconds', 0):.0f} s (a rerun serves finished chunks "
                 "from its cache).</p>"
                 + (f"<p>Packages: {versions}.</p>" if versions else "") + "</div>")
    parts.append(f"<script>{SCRIPT}</script></body></html>")
    return "\n".join(p for p in parts if p) + "\n"

