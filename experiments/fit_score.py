"""How far a reading's numbers are from the paper's, weighted by how precisely each is stated, by the paper's
Monte Carlo error and by ours (point 2 of the reading search).

Four targets, each a set of terms on the scale of a chi-square with one degree of freedom (a reading that
reproduces a number within the errors scores about 1 there; the score is the mean over all terms):

* **Table I** (24 terms): each ADD and PFA cell's squared log-ratio over the combined relative error::

      ((log ours - log paper) / sqrt(se_ours^2 + se_paper^2 + precision_paper^2))^2

  ``se_ours`` is our relative Monte Carlo error, ``se_paper`` the paper's at ``paper_runs`` runs (the text's
  5000 or the caption's 500; for a PFA the binomial error at the paper's value, for an ADD our runs'
  coefficient of variation), ``precision_paper`` the relative half unit of the last printed digit (ADD
  three significant figures, PFA two). The reading's ``add_convention`` and ``pfa_convention`` say which of
  our numbers is compared (Def. 2 or the delay of true detections; false alarms per episode or per step).
  An ADD that is a lower bound (censored runs) is scored as it is and flagged; an ADD below half a step
  counts as half a step.
* **Figs. 3/4** (one term per p1 of :data:`CLAIM_P1`): "PFA is less than 0.5 % for all p1" from 50 runs per
  p1, i.e. no false alarm in the paper's 50 runs; the term is the likelihood-ratio (G) statistic of our k
  false alarms in n runs against the paper's 0 in 50 (equal proportions).
* **Sec. VI-B** (2 terms): the mean 0.20 and the 99th percentile 0.28 of the per-run mean of pi^0 after the
  onset (50 runs, :func:`experiments.attack_level.attack_level`), squared log-ratios over the combined error
  (ours, the paper's at the same 50 runs, and the half unit of the second decimal).
* **Fig. 6** (1 term): a trajectory without a false alarm in the 200 s before its onset; the term is
  ``-2 log S``, ``S`` our Kaplan-Meier probability of no false alarm before 200 s (from Table I's runs).
"""

from __future__ import annotations

import math

import numpy as np

from delay_env import paper
from experiments.readings import Reading

LITERAL = Reading()
#: Significant figures of Table I's cells.
ADD_FIGURES, PFA_FIGURES = 3, 2
#: Smallest ADD scored (s): half a step of the car, so that an ADD of 0 (every attacked run alarmed at its
#: onset or before) has a finite, large term.
ADD_FLOOR_S = 0.05
#: The p1 values at which Figs. 3/4's claim is scored, and the paper's runs per p1 (and per attack level).
CLAIM_P1 = (0.0, 0.1, 0.5, 0.9, 0.99)
FIGURE_RUNS = 50
#: Onset step of Fig. 6's trajectory (200 s).
FIG6_ONSET = 2000
#: Resamples of the bootstrap error of the 99th percentile.
BOOTSTRAP = 400
#: The targets of the score (the ``target`` of its terms).
TARGETS = ("table1", "figs3-4", "sec6b", "fig6")


def stated_precision(value: float, figures: int) -> float:
    """Relative half unit of the last of ``figures`` significant digits of ``value`` (> 0)."""
    if not value > 0:
        raise ValueError(f"value must be > 0, got {value}")
    unit = 10.0 ** (math.floor(math.log10(value)) - (figures - 1))
    return 0.5 * unit / value


def term(ours: float, ours_relative_se: float, paper: float, precision: float, paper_relative_se: float = 0.0) -> float:
    """One number's squared standardised log-ratio."""
    if not (ours > 0 and paper > 0):
        raise ValueError(f"ours and paper must be > 0, got {ours} and {paper}")
    error = math.sqrt(ours_relative_se ** 2 + paper_relative_se ** 2 + precision ** 2)
    return (math.log(ours / paper) / error) ** 2


def pfa_relative_se(pfa: float, runs: int) -> tuple[float, float]:
    """``(p, relative se of p)`` with ``p = (k + 0.5) / (n + 1)`` for ``k = round(pfa n)`` false alarms."""
    k = round(pfa * runs)
    p = (k + 0.5) / (runs + 1)
    return p, math.sqrt((1 - p) / (runs * p))


def g_statistic(k: int, n: int, k_paper: int, n_paper: int) -> float:
    """Likelihood-ratio statistic of ``k`` of ``n`` against ``k_paper`` of ``n_paper`` (equal proportions)."""
    pooled = (k + k_paper) / (n + n_paper)

    def part(hits: int, total: int) -> float:
        out = 0.0
        for count, expected in ((hits, total * pooled), (total - hits, total * (1 - pooled))):
            if count > 0:
                out += count * math.log(count / expected)
        return out

    return 2.0 * (part(k, n) + part(k_paper, n_paper))


def false_alarm_free(tau: np.ndarray, onset: np.ndarray, step: int) -> float:
    """Kaplan-Meier probability of no false alarm before ``step``: first alarms ``tau`` before the onsets
    ``onset`` are events, a run's onset censors it."""
    tau, onset = np.asarray(tau), np.asarray(onset)
    time = np.minimum(tau, onset)
    event = tau < onset
    survival = 1.0
    for t in np.unique(time[event & (time < step)]):
        at_risk = int((time >= t).sum())
        survival *= 1.0 - int(((time == t) & event).sum()) / at_risk
    return float(survival)


def pfa_cells_fitting(runs: int) -> list[float]:
    """Table I's delays (s) whose printed PFA is ``k / runs`` for some integer ``k`` (rounded to the two
    significant figures printed): which number of runs the column can come from."""
    fitting = []
    for delay_s, (_, pfa) in paper.TABLE1.items():
        half = 0.5 * 10.0 ** (math.floor(math.log10(pfa)) - (PFA_FIGURES - 1))
        k = round(pfa * runs)
        if abs(k / runs - pfa) <= half * (1 + 1e-9):
            fitting.append(delay_s)
    return fitting


def table1_terms(rows: list[dict], reading: Reading = LITERAL) -> list[dict]:
    """The 24 Table I terms of ``rows`` (:func:`experiments.table1.table1_rows`) under ``reading``'s
    scoring conventions."""
    n_paper = reading.paper_runs
    terms = []
    for r in rows:
        if reading.add_convention == "def2":
            add, add_se = r["add_s"], r["add_se_s"]
        else:
            add, add_se = r["conditional_add_s"], r["conditional_add_se_s"]
        if not math.isfinite(add):  # no true detection at all
            add, add_se = ADD_FLOOR_S, 0.0
        add = max(add, ADD_FLOOR_S)
        relative = add_se / add
        terms.append({"target": "table1", "delay_s": r["delay_s"], "cell": "ADD", "lower_bound": r["censored"] > 0,
                      "term": term(add, relative, r["paper_add_s"], stated_precision(r["paper_add_s"], ADD_FIGURES),
                                   relative * math.sqrt(r["runs"] / n_paper))})
        paper_pfa = r["paper_pfa"]
        if reading.pfa_convention == "episode":
            p, p_se = pfa_relative_se(r["pfa"], r["runs"])
            paper_se = math.sqrt((1 - paper_pfa) / (n_paper * paper_pfa))
        else:  # a per-step rate: Poisson errors on the alarm steps (alarms cluster: a lower bound of the error)
            steps = max(r["pre_onset_steps"], 1)
            p = (r["false_alarm_rate_per_step"] * steps + 0.5) / steps
            p_se = 1.0 / math.sqrt(p * steps)
            paper_se = 1.0 / math.sqrt(paper_pfa * n_paper * steps / r["runs"])
        terms.append({"target": "table1", "delay_s": r["delay_s"], "cell": "PFA", "lower_bound": False,
                      "term": term(p, p_se, paper_pfa, stated_precision(paper_pfa, PFA_FIGURES), paper_se)})
    if not terms:
        raise ValueError("rows must hold at least one row of Table I")
    return terms


def table1_score(rows: list[dict], reading: Reading = LITERAL) -> dict:
    """The fit of ``rows`` to Table I alone: ``score`` (mean term), ``terms``, the ``worst`` cell."""
    terms = table1_terms(rows, reading)
    return {"score": sum(t["term"] for t in terms) / len(terms), "terms": terms,
            "worst": max(terms, key=lambda t: t["term"])}


def claim_terms(p1_rows: list[dict]) -> list[dict]:
    """Figs. 3/4: our false alarms at each p1 against the paper's none in :data:`FIGURE_RUNS` runs."""
    return [{"target": "figs3-4", "p1": r["p1"], "cell": "PFA", "lower_bound": False,
             "term": g_statistic(round(r["pfa"] * r["runs"]), r["runs"], 0, FIGURE_RUNS)} for r in p1_rows]


def attack_level_terms(per_run: np.ndarray, seed: int = 0) -> list[dict]:
    """Sec. VI-B: the mean and the 99th percentile of the per-run means of pi^0 after the onset."""
    per_run = np.asarray(per_run, dtype=float)
    n = per_run.size
    boot = np.random.default_rng(seed).choice(per_run, size=(BOOTSTRAP, n))
    out = []
    for cell, ours, se, stated in (
            ("mean", per_run.mean(), per_run.std(ddof=1) / math.sqrt(n), paper.ATTACK_LEVEL_MEAN),
            ("q99", np.quantile(per_run, 0.99), np.quantile(boot, 0.99, axis=1).std(ddof=1), paper.ATTACK_LEVEL_Q99)):
        relative = se / max(ours, 1e-9)
        out.append({"target": "sec6b", "cell": cell, "ours": float(ours), "lower_bound": False,
                    "term": term(max(float(ours), 1e-9), relative, stated, 0.005 / stated,
                                 relative * math.sqrt(n / FIGURE_RUNS))})
    return out


def fig6_term(rows: list[dict]) -> dict:
    """Fig. 6: ``-2 log`` of our probability of no false alarm before 200 s (at least half a run's worth)."""
    survival = max(rows[0]["no_false_alarm_200s"], 0.5 / rows[0]["runs"])
    return {"target": "fig6", "cell": "no false alarm before 200 s", "ours": rows[0]["no_false_alarm_200s"],
            "lower_bound": False, "term": -2.0 * math.log(survival)}


def paper_score(measured: dict, reading: Reading = LITERAL) -> dict:
    """The fit of a reading's measurements (:func:`measure`) to every target: ``score`` (mean term over the
    32 terms), ``by_target`` (mean term per target), ``terms`` and the ``worst`` term."""
    terms = [*table1_terms(measured["table1"], reading), *claim_terms(measured["p1"]),
             *attack_level_terms(measured["attack_level"]), fig6_term(measured["table1"])]
    by_target = {}
    for t in terms:
        by_target.setdefault(t["target"], []).append(t["term"])
    return {"score": sum(t["term"] for t in terms) / len(terms),
            "by_target": {k: sum(v) / len(v) for k, v in by_target.items()}, "terms": terms,
            "worst": max(terms, key=lambda t: t["term"])}
