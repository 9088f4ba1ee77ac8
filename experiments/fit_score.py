"""How far a reading's Table I is from the paper's, weighted by how precisely each number is stated and by our
Monte Carlo error (point 2 of the reading search; the other targets -- Figs. 3/4, Sec. VI-B, Fig. 6 -- are
not scored yet).

Each ADD and PFA cell gives one term, the squared log-ratio over its combined relative error::

    ((log ours - log paper) / sqrt(se_ours^2 + precision_paper^2))^2

``se_ours`` is our relative Monte Carlo standard error (ADD: its standard error over the mean; PFA: the
binomial ``sqrt((1 - p) / (n p))`` with ``p = (k + 0.5) / (n + 1)``, finite at zero alarms), and
``precision_paper`` the relative half unit of the last digit the paper prints: Table I gives ADDs to three
significant figures (92.9, 3.16) and PFAs to two (0.0055). A reading that reproduces a cell within both
errors scores about 1 there; the table's score is the mean over cells. An ADD that is a lower bound
(censored runs) is scored as it is and flagged; an ADD below half a step counts as half a step.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from delay_env.results import strict
from experiments.board.work import failure
from experiments.readings import Reading

#: Significant figures of Table I's cells.
ADD_FIGURES, PFA_FIGURES = 3, 2
#: Smallest ADD scored (s): half a step of the car, so that an ADD of 0 (every attacked run alarmed at its
#: onset or before) has a finite, large term.
ADD_FLOOR_S = 0.05


def stated_precision(value: float, figures: int) -> float:
    """Relative half unit of the last of ``figures`` significant digits of ``value`` (> 0)."""
    if not value > 0:
        raise ValueError(f"value must be > 0, got {value}")
    unit = 10.0 ** (math.floor(math.log10(value)) - (figures - 1))
    return 0.5 * unit / value


def term(ours: float, ours_relative_se: float, paper: float, precision: float) -> float:
    """One cell's squared standardised log-ratio."""
    if not (ours > 0 and paper > 0):
        raise ValueError(f"ours and paper must be > 0, got {ours} and {paper}")
    return (math.log(ours / paper) / math.hypot(ours_relative_se, precision)) ** 2


def pfa_relative_se(pfa: float, runs: int) -> tuple[float, float]:
    """``(p, relative se of p)`` with ``p = (k + 0.5) / (n + 1)`` for ``k = round(pfa n)`` false alarms."""
    k = round(pfa * runs)
    p = (k + 0.5) / (runs + 1)
    return p, math.sqrt((1 - p) / (runs * p))


def table1_score(rows: list[dict]) -> dict:
    """The fit of ``rows`` (:func:`experiments.table1.table1_rows`) to Table I: ``score`` (mean term),
    ``terms`` per cell (``{"delay_s", "cell", "term", "lower_bound"}``), and the ``worst`` cell."""
    terms = []
    for r in rows:
        add = max(r["add_s"], ADD_FLOOR_S)
        terms.append({"delay_s": r["delay_s"], "cell": "ADD", "lower_bound": r["censored"] > 0,
                      "term": term(add, r["add_se_s"] / add, r["paper_add_s"],
                                   stated_precision(r["paper_add_s"], ADD_FIGURES))})
        p, p_se = pfa_relative_se(r["pfa"], r["runs"])
        terms.append({"delay_s": r["delay_s"], "cell": "PFA", "lower_bound": False,
                      "term": term(p, p_se, r["paper_pfa"], stated_precision(r["paper_pfa"], PFA_FIGURES))})
    if not terms:
        raise ValueError("rows must hold at least one row of Table I")
    return {"score": sum(t["term"] for t in terms) / len(terms), "terms": terms,
            "worst": max(terms, key=lambda t: t["term"])}


# ---------------------------------------------------------------- the search's tasks (experiments.fit_readings)
#: The open points searched and the values tried (the literal reading's first).
GRID = {"controller_measurement": ("undelayed", "delayed"), "delayed_modes": ("uniform", "sticky"),
        "p1_meaning": ("return", "stay"), "initial_estimate": ("true", "least_squares"),
        "controller_gain": (1.0, 0.1), "filter_q": (1.0, 10.0), "sim_r": (0.01, 1e-4)}
SOURCES = ("experiments/readings.py", "experiments/table1.py", "experiments/fit_score.py", "experiments/common.py",
           "experiments/engine.py")


@functools.cache
def source_hash() -> str:
    """SHA-256 over delay_env/, detectors/ and the experiment modules a candidate's numbers come from."""
    root = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    paths = [p for package in ("delay_env", "detectors") for p in sorted((root / package).rglob("*.py"))]
    for path in [*paths, *(root / name for name in SOURCES)]:
        digest.update(path.read_bytes())
    return digest.hexdigest()


@dataclass(frozen=True)
class Candidate:
    """One combination of readings (the fields of :data:`GRID`) at ``runs`` runs per row."""

    fields: tuple[tuple[str, object], ...]
    runs: int
    seed: int

    def key(self) -> dict:
        return {"code": source_hash(), "fields": [list(f) for f in self.fields], "runs": self.runs, "seed": self.seed}

    @property
    def cache_name(self) -> str:
        return f"candidate-{self.runs}"

    @property
    def label(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.fields)

    def reading(self) -> Reading:
        return Reading(**dict(self.fields))


def run_candidate(candidate: Candidate) -> dict:
    """Table I of the candidate and its fit score, or the failure."""
    from experiments.table1 import table1_rows

    try:
        rows = table1_rows(candidate.reading(), n_runs=candidate.runs, seed=candidate.seed, progress=False)
        fit = table1_score(rows)
    except Exception as err:  # noqa: BLE001 - a reading that cannot run is reported, the others go on
        return failure(err)
    return strict({"status": "ok", "error": None, "score": fit["score"], "worst": fit["worst"], "rows": rows})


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
