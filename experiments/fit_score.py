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

import itertools
import math
from dataclasses import dataclass, replace

import numpy as np

from delay_env import paper
from delay_env.results import strict
from experiments.board.work import failure
from experiments.readings import CHOICES, SCORING_FIELDS, Reading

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


def measure(reading: Reading, *, runs: int, seed: int, progress: bool = False) -> dict:
    """Everything the score needs: Table I at ``runs`` runs per row, Figs. 3/4 at :data:`CLAIM_P1` and the
    attack level, both at the paper's 50 runs."""
    from experiments.attack_level import attack_level
    from experiments.p1_sweep import p1_rows
    from experiments.table1 import table1_rows

    level = attack_level(reading, n_runs=FIGURE_RUNS, seed=seed, progress=progress)
    return {"table1": table1_rows(reading, n_runs=runs, seed=seed, progress=progress),
            "p1": p1_rows(reading, n_runs=FIGURE_RUNS, seed=seed, p1s=CLAIM_P1, progress=progress),
            "attack_level": level["per_run"].tolist()}


# ---------------------------------------------------------------- the search's tasks (experiments.fit_readings)
#: The simulated open points searched and the values tried (the literal reading's first).
GRID = {**{name: CHOICES[name] for name in ("controller_measurement", "delayed_modes", "p1_meaning",
                                            "initial_estimate", "noise_entry")},
        "controller_gain": (1.0, 0.1), "filter_q": (1.0, 10.0), "sim_r": (0.01, 1e-4), "alarm_from_s": (0.0, 10.0)}
#: How the paper's numbers may have been averaged: scored on every candidate's runs, no extra simulation.
#: Not ``paper_runs``: it only widens or narrows the paper's errors (a wider error always scores better), and
#: the PFA column itself says 5000 (:func:`pfa_cells_fitting`).
SCORING_GRID = {name: CHOICES[name] for name in SCORING_FIELDS if name != "paper_runs"}
#: Version of a candidate's numbers (the readings, Table I's and the figures' experiments and this score:
#: ``experiments/readings.py``, ``table1.py``, ``engine.py``, ``p1_sweep.py``, ``attack_level.py``, this
#: module); bump it when they change.
READINGS_VERSION = 1


def numbers_version() -> dict:
    """What a candidate's numbers depend on besides its fields, declared: :data:`READINGS_VERSION`, the
    physics', the IMM's and the metrics' versions and the installed numerical packages."""
    from delay_env.core import PHYSICS_VERSION
    from delay_env.versions import package_versions
    from detectors.imm import IMMDelayDetector
    from detectors.metrics import METRICS_VERSION

    return {"readings": READINGS_VERSION, "physics": PHYSICS_VERSION, "imm": IMMDelayDetector.version,
            "metrics": METRICS_VERSION, "packages": package_versions()}


def conventions() -> list[dict]:
    """Every combination of :data:`SCORING_GRID` (the literal reading's first)."""
    names = list(SCORING_GRID)
    return [dict(zip(names, values, strict=True)) for values in itertools.product(*SCORING_GRID.values())]


@dataclass(frozen=True)
class Candidate:
    """One combination of simulated readings (the fields of :data:`GRID`, or continuous values) at ``runs``
    runs per Table I row."""

    fields: tuple[tuple[str, object], ...]
    runs: int
    seed: int

    def key(self) -> dict:
        return {"versions": numbers_version(), "fields": [list(f) for f in self.fields], "runs": self.runs,
                "seed": self.seed}

    @property
    def cache_name(self) -> str:
        return f"candidate-{self.runs}"

    @property
    def label(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.fields)

    def reading(self, scoring: dict | None = None) -> Reading:
        return Reading(**dict(self.fields), **(scoring or {}))


def run_candidate(candidate: Candidate) -> dict:
    """The candidate's measurements and its score under every scoring convention (best first), or the
    failure."""
    try:
        reading = candidate.reading()
        measured = measure(reading, runs=candidate.runs, seed=candidate.seed)
        scores = sorted(({"conventions": c, **_summary(paper_score(measured, replace(reading, **c)))}
                         for c in conventions()), key=lambda s: s["score"])
    except Exception as err:  # noqa: BLE001 - a reading that cannot run is reported, the others go on
        return failure(err)
    return strict({"status": "ok", "error": None, "score": scores[0]["score"], "scores": scores,
                   "measured": measured})


def _summary(fit: dict) -> dict:
    return {"score": fit["score"], "by_target": fit["by_target"], "worst": fit["worst"]}


def score_under(result: dict, scoring: dict) -> float:
    """A candidate's score under the conventions ``scoring`` (from its result's ``scores``)."""
    return next(s["score"] for s in result["scores"] if s["conventions"] == scoring)


#: The continuous open points the optimiser searches (log10 bounds), starting from the best grid candidate.
CONTINUOUS = {"controller_gain": (-1.3, 0.2), "sim_q": (-1.0, 1.0), "sim_r": (-5.0, -1.0),
              "filter_q": (-1.0, 2.0), "filter_r": (-5.0, -1.0)}


def decode(x, base: Candidate, runs: int) -> Candidate:
    """The candidate of an optimiser point ``x`` in [0, 1]^5 (log-uniform on :data:`CONTINUOUS`, four
    significant figures), with ``base``'s discrete readings."""
    fields = dict(base.fields)
    for value, (name, (low, high)) in zip(x, CONTINUOUS.items(), strict=True):
        fields[name] = float(f"{10 ** (low + (high - low) * min(max(float(value), 0.0), 1.0)):.4g}")
    return Candidate(tuple(sorted(fields.items())), runs, base.seed)


def encode(candidate: Candidate) -> list[float]:
    """The optimiser point of a candidate's continuous readings (their defaults where it has none)."""
    fields = {**{name: getattr(Reading(), name) for name in CONTINUOUS}, **dict(candidate.fields)}
    return [min(max((np.log10(fields[name]) - low) / (high - low), 0.0), 1.0)
            for name, (low, high) in CONTINUOUS.items()]


def candidates(runs: int, seed: int, grid: dict = GRID) -> list[Candidate]:
    names = list(grid)
    return [Candidate(tuple(zip(names, values, strict=True)), runs, seed)
            for values in itertools.product(*(grid[n] for n in names))]
