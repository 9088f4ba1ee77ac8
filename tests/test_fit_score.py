"""The Table I fit score: hand cases of its parts, and that it ranks a near match above the literal reading."""

import math

import numpy as np
import pytest

from delay_env import paper
from experiments.fit_score import pfa_relative_se, stated_precision, table1_score, term


def test_stated_precision_is_half_the_last_printed_digit():
    assert stated_precision(92.9, 3) == pytest.approx(0.05 / 92.9)
    assert stated_precision(3.16, 3) == pytest.approx(0.005 / 3.16)
    assert stated_precision(0.0050, 2) == pytest.approx(0.00005 / 0.005)  # 0.0050, not 0.005
    with pytest.raises(ValueError, match="value"):
        stated_precision(0.0, 2)


def test_term_and_pfa_error_by_hand():
    assert term(2.0, 0.3, 1.0, 0.4) == pytest.approx((math.log(2.0) / 0.5) ** 2)
    p, se = pfa_relative_se(0.0, 100)  # no false alarm: finite
    assert p == pytest.approx(0.5 / 101) and se == pytest.approx(math.sqrt((1 - p) / (100 * p)))


def rows_like_paper(factor_add: float, pfa: float, runs: int = 5000, se: float = 0.01) -> list[dict]:
    return [{"delay_s": d, "add_s": a * factor_add, "add_se_s": se * a, "paper_add_s": a, "censored": 0,
             "pfa": pfa, "paper_pfa": f, "runs": runs} for d, (a, f) in paper.TABLE1.items()]


def test_score_is_small_for_the_paper_and_large_for_the_literal_reading():
    exact = table1_score([{**r, "pfa": r["paper_pfa"]} for r in rows_like_paper(1.0, 0.0)])
    assert exact["score"] < 1.5  # within Monte Carlo and rounding error
    literal = table1_score(rows_like_paper(1.0, 0.985))  # measured literal PFA (docs/reproduction.md)
    assert literal["score"] > 100 * exact["score"] and literal["worst"]["cell"] == "PFA"
    slow = table1_score([{**r, "pfa": r["paper_pfa"]} for r in rows_like_paper(2.0, 0.0)])
    assert slow["worst"]["cell"] == "ADD" and slow["score"] > 10


def test_search_candidates_cover_the_grid_and_run_cached(tmp_path, monkeypatch):
    from experiments import fit_score
    from experiments.board.cache import ResultCache
    from experiments.board.scheduling import execute, in_process

    assert len(fit_score.candidates(10, 0)) == math.prod(len(v) for v in fit_score.GRID.values())
    small = {"controller_measurement": ("undelayed", "delayed"), "filter_q": (1.0,)}
    grid = fit_score.candidates(5, 0, small)
    assert [c.reading().controller_measurement for c in grid] == ["undelayed", "delayed"]
    cache = ResultCache(tmp_path)
    first = execute(fit_score.run_candidate, grid, cache, in_process(), False, "search")
    assert all(r["status"] == "ok" and r["score"] > 0 and len(r["rows"]) == 12 for r in first.values())
    monkeypatch.setattr(fit_score, "run_candidate", lambda c: pytest.fail("recomputed a cached candidate"))
    again = execute(fit_score.run_candidate, grid, cache, in_process(), False, "search")
    assert again == first


def test_optimiser_points_decode_encode_and_cma_finds_a_known_optimum():
    from experiments.fit_readings import optimise
    from experiments.fit_score import CONTINUOUS, Candidate, decode, encode

    base = Candidate((("controller_measurement", "delayed"), ("filter_q", 10.0)), 5, 0)
    point = encode(base)
    assert decode(point, base, 5).fields == tuple(sorted({**dict(base.fields), "controller_gain": 1.0,
                                                            "sim_q": 1.0, "sim_r": 0.01, "filter_r": 0.01}.items()))
    assert decode([2.0, -1.0, 0.5, 0.5, 0.5], base, 5).fields[0] == ("controller_gain", 1.585)  # clipped to bounds
    target = {"controller_gain": 0.3, "sim_q": 2.0, "sim_r": 1e-3, "filter_q": 3.0, "filter_r": 1e-4}
    seen = []

    def run(batch, label):  # a known score: squared log-distance to the target (no simulation)
        seen.extend(batch)
        return {c: {"status": "ok", "score": sum(np.log10(dict(c.fields)[k] / v) ** 2 for k, v in target.items())}
                for c in batch}

    evaluated, curve = optimise(base, 12, seed=0, run=run)
    assert len(evaluated) == 96 and [g["generation"] for g in curve] == list(range(1, 13))
    best = min(evaluated, key=lambda c: evaluated[c]["score"])
    assert evaluated[best]["score"] < curve[0]["best_score"] / 10  # it converges towards the target (5.6 at the start)
    assert dict(best.fields)["controller_measurement"] == "delayed"  # the discrete readings stay fixed
    first = list(seen)
    seen.clear()
    optimise(base, 12, seed=0, run=run)
    assert seen == first  # deterministic: an interrupted search resumes from the cache
    assert set(CONTINUOUS) == set(target)
