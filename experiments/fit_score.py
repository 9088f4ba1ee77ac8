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
(censored runs) is scored as it is and flagged.
"""

from __future__ import annotations

import math

#: Significant figures of Table I's cells.
ADD_FIGURES, PFA_FIGURES = 3, 2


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
        add_se = r["add_se_s"] / r["add_s"] if r["add_s"] > 0 else math.inf
        terms.append({"delay_s": r["delay_s"], "cell": "ADD", "lower_bound": r["censored"] > 0,
                      "term": term(r["add_s"], add_se, r["paper_add_s"], stated_precision(r["paper_add_s"],
                                                                                           ADD_FIGURES))})
        p, p_se = pfa_relative_se(r["pfa"], r["runs"])
        terms.append({"delay_s": r["delay_s"], "cell": "PFA", "lower_bound": False,
                      "term": term(p, p_se, r["paper_pfa"], stated_precision(r["paper_pfa"], PFA_FIGURES))})
    if not terms:
        raise ValueError("rows must hold at least one row of Table I")
    return {"score": sum(t["term"] for t in terms) / len(terms), "terms": terms,
            "worst": max(terms, key=lambda t: t["term"])}
