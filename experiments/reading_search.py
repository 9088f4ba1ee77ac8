"""The reading search's tasks (``python -m experiments.fit_readings``): a candidate reading's measurements --
Table I, Figs. 3/4's claim and the attack level, each from its own experiment module -- and its score under
every scoring convention (:mod:`experiments.fit_score`), cached like the board's chunks.

The score is a pure function of the measurements (:mod:`experiments.fit_score`); the experiments
(:mod:`experiments.table1`, :mod:`experiments.p1_sweep`, :mod:`experiments.attack_level`) import the score,
never this module, so the imports run one way.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

import numpy as np

from delay_env.results import strict
from experiments.attack_level import attack_level
from experiments.board.work import failure
from experiments.fit_score import CLAIM_P1, FIGURE_RUNS, paper_score
from experiments.p1_sweep import p1_rows
from experiments.readings import CHOICES, SCORING_FIELDS, Reading
from experiments.table1 import table1_rows


def measure(reading: Reading, *, runs: int, seed: int, progress: bool = False) -> dict:
    """Everything the score needs: Table I at ``runs`` runs per row, Figs. 3/4 at :data:`CLAIM_P1` and the
    attack level, both at the paper's 50 runs."""
    level = attack_level(reading, n_runs=FIGURE_RUNS, seed=seed, progress=progress)
    return {"table1": table1_rows(reading, n_runs=runs, seed=seed, progress=progress),
            "p1": p1_rows(reading, n_runs=FIGURE_RUNS, seed=seed, p1s=CLAIM_P1, progress=progress),
            "attack_level": level["per_run"].tolist()}


#: The simulated open points searched and the values tried (the literal reading's first).
GRID = {**{name: CHOICES[name] for name in ("controller_measurement", "delayed_modes", "p1_meaning",
                                            "initial_estimate", "noise_entry")},
        "controller_gain": (1.0, 0.1), "filter_q": (1.0, 10.0), "sim_r": (0.01, 1e-4), "alarm_from_s": (0.0, 10.0)}
#: How the paper's numbers may have been averaged: scored on every candidate's runs, no extra simulation.
#: Not ``paper_runs``: it only widens or narrows the paper's errors (a wider error always scores better), and
#: the PFA column itself says 5000 (:func:`pfa_cells_fitting`).
SCORING_GRID = {name: CHOICES[name] for name in SCORING_FIELDS if name != "paper_runs"}
#: Version of a candidate's numbers (the readings, Table I's and the figures' experiments, the score and this
#: module: ``experiments/readings.py``, ``table1.py``, ``engine.py``, ``p1_sweep.py``, ``attack_level.py``,
#: ``fit_score.py``, ``reading_search.py``); bump it when they change.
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
