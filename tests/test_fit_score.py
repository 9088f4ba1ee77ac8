"""The fit score: hand cases of its parts (G statistic against scipy, Kaplan-Meier by hand), that it ranks a
near match above the literal reading, and the search's caching and optimiser."""

import math

import numpy as np
import pytest

from delay_env import paper
from experiments.fit_score import (
    attack_level_terms,
    claim_terms,
    false_alarm_free,
    g_statistic,
    pfa_cells_fitting,
    pfa_relative_se,
    stated_precision,
    table1_score,
    term,
)
from experiments.readings import Reading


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
             "conditional_add_s": a * factor_add, "conditional_add_se_s": se * a, "pfa": pfa, "paper_pfa": f,
             "false_alarm_rate_per_step": pfa, "pre_onset_steps": 1500 * runs, "runs": runs}
            for d, (a, f) in paper.TABLE1.items()]


def test_score_is_small_for_the_paper_and_large_for_the_literal_reading():
    exact = table1_score([{**r, "pfa": r["paper_pfa"]} for r in rows_like_paper(1.0, 0.0)])
    assert exact["score"] < 1.5  # within Monte Carlo and rounding error
    literal = table1_score(rows_like_paper(1.0, 0.985))  # measured literal PFA (docs/reproduction.md)
    assert literal["score"] > 100 * exact["score"] and literal["worst"]["cell"] == "PFA"
    slow = table1_score([{**r, "pfa": r["paper_pfa"]} for r in rows_like_paper(2.0, 0.0)])
    assert slow["worst"]["cell"] == "ADD" and slow["score"] > 10


def test_paper_runs_and_conventions_change_the_comparison_not_the_numbers():
    rows = rows_like_paper(1.0, 0.008)  # paper-fit's PFA, 1.5 times the paper's
    text, caption = (table1_score(rows, Reading(paper_runs=n))["score"] for n in (5000, 500))
    assert caption < text  # the caption's 500 runs: the paper's own PFA is less precise
    per_step = table1_score(rows, Reading(pfa_convention="step"))  # the same numbers read as per-step rates
    assert per_step["score"] != pytest.approx(text)
    true_detections = [{**r, "add_s": 0.0, "pfa": r["paper_pfa"]}  # Def. 2 at 0, the true detections exact
                       for r in rows_like_paper(1.0, 0.0)]
    assert (table1_score(true_detections, Reading(add_convention="true_detections"))["score"]
            < table1_score(true_detections)["score"] / 10)


def test_pfa_column_comes_from_5000_runs_not_500():
    assert pfa_cells_fitting(5000) == [d for d in paper.TABLE1 if d != 0.1]  # 0.0055 = 27.5 / 5000
    assert pfa_cells_fitting(500) == [0.5, 1.2]  # 0.0040 = 2 / 500, 0.0060 = 3 / 500


def test_g_statistic_matches_scipy_and_is_zero_for_equal_counts():
    from scipy.stats import chi2_contingency

    for k, n, kp, n_paper in ((3, 50, 0, 50), (40, 100, 0, 50), (7, 5000, 26, 5000), (0, 50, 0, 50)):
        table = np.array([[k, n - k], [kp, n_paper - kp]])
        expected = 0.0 if k == kp == 0 else chi2_contingency(table, correction=False, lambda_="log-likelihood")[0]
        assert g_statistic(k, n, kp, n_paper) == pytest.approx(expected, abs=1e-12)
    terms = claim_terms([{"p1": 0.5, "pfa": 0.0, "runs": 50}, {"p1": 0.99, "pfa": 1.0, "runs": 50}])
    assert terms[0]["term"] == 0.0 and terms[1]["term"] > 100  # none vs none; all vs none


def test_kaplan_meier_survival_by_hand():
    # run 0: false alarm at 5; run 1: onset at 8 (censored); run 2: false alarm at 12; run 3: clean to 30
    tau, onset = np.array([5, 40, 12, 40]), np.array([20, 8, 30, 30])
    assert false_alarm_free(tau, onset, 10) == pytest.approx(3 / 4)
    assert false_alarm_free(tau, onset, 20) == pytest.approx(3 / 4 * (1 - 1 / 2))  # 2 at risk at 12
    assert false_alarm_free(tau, onset, 4) == 1.0


def test_attack_level_terms_small_at_the_paper_values():
    rng = np.random.default_rng(0)
    near = np.clip(rng.normal(0.20, 0.035, 50), 0, 1)  # mean 0.20 and 99th percentile near 0.28
    far = np.clip(rng.normal(0.79, 0.005, 50), 0, 1)  # the literal reading (docs/reproduction.md)
    assert max(t["term"] for t in attack_level_terms(near)) < 5
    assert min(t["term"] for t in attack_level_terms(far)) > 1000


def test_search_candidates_cover_the_grid_and_run_cached(tmp_path, monkeypatch):
    from experiments import reading_search
    from experiments.board.cache import ResultCache
    from experiments.board.scheduling import execute, in_process

    assert len(reading_search.candidates(10, 0)) == math.prod(len(v) for v in reading_search.GRID.values())
    small = {"controller_measurement": ("undelayed", "delayed"), "filter_q": (1.0,)}
    grid = reading_search.candidates(5, 0, small)
    assert [c.reading().controller_measurement for c in grid] == ["undelayed", "delayed"]
    cache = ResultCache(tmp_path)
    first = execute(reading_search.run_candidate, grid, cache, in_process(), False, "search")
    assert all(r["status"] == "ok" and r["score"] > 0 and len(r["measured"]["table1"]) == 12
               and len(r["scores"]) == 4 and r["score"] == min(s["score"] for s in r["scores"])
               for r in first.values())
    monkeypatch.setattr(reading_search, "run_candidate", lambda c: pytest.fail("recomputed a cached candidate"))
    again = execute(reading_search.run_candidate, grid, cache, in_process(), False, "search")
    assert again == first


def test_optimiser_points_decode_encode_and_cma_finds_a_known_optimum():
    from experiments.fit_readings import optimise
    from experiments.reading_search import CONTINUOUS, Candidate, decode, encode

    base = Candidate((("controller_measurement", "delayed"), ("filter_q", 10.0)), 5, 0)
    point = encode(base)
    assert decode(point, base, 5).fields == tuple(sorted({**dict(base.fields), "controller_gain": 1.0,
                                                            "sim_q": 1.0, "sim_r": 0.01, "filter_r": 0.01}.items()))
    assert decode([2.0, -1.0, 0.5, 0.5, 0.5], base, 5).fields[0] == ("controller_gain", 1.585)  # clipped to bounds
    target = {"controller_gain": 0.3, "sim_q": 2.0, "sim_r": 1e-3, "filter_q": 3.0, "filter_r": 1e-4}
    seen = []

    def run(batch, label):  # a known score: squared log-distance to the target (no simulation)
        seen.extend(batch)
        distance = {c: sum(np.log10(dict(c.fields)[k] / v) ** 2 for k, v in target.items()) for c in batch}
        return {c: {"status": "ok", "scores": [{"conventions": {"paper_runs": 500}, "score": 1e9},
                                               {"conventions": scoring, "score": distance[c]}]} for c in batch}

    scoring = {"paper_runs": 5000}
    evaluated, curve = optimise(base, scoring, 12, seed=0, run=run)
    assert len(evaluated) == 96 and [g["generation"] for g in curve] == list(range(1, 13))
    best = min(evaluated, key=lambda c: evaluated[c]["scores"][1]["score"])
    # it converges towards the target (5.6 at the start)
    assert evaluated[best]["scores"][1]["score"] < curve[0]["best_score"] / 10
    assert dict(best.fields)["controller_measurement"] == "delayed"  # the discrete readings stay fixed
    first = list(seen)
    seen.clear()
    optimise(base, scoring, 12, seed=0, run=run)
    assert seen == first  # deterministic: an interrupted search resumes from the cache
    assert set(CONTINUOUS) == set(target)


def test_optimiser_starts_from_a_named_reading_or_the_grid_best():
    from experiments.fit_readings import starting_point
    from experiments.reading_search import Candidate
    from experiments.readings import READINGS

    grid_best = Candidate((("controller_measurement", "delayed"),), 100, 0)
    result = {"scores": [{"conventions": {"add_convention": "true_detections", "pfa_convention": "episode"}}]}
    assert starting_point(None, grid_best, result) == (grid_best, result["scores"][0]["conventions"])
    base, scoring = starting_point("paper-fit", grid_best, result)
    assert base.reading(scoring) == READINGS["paper-fit"]  # the reading rebuilt from the start's points
    fields = dict(base.fields)
    assert fields["controller_measurement"] == "delayed" and fields["delayed_modes"] == "sticky"
    assert "p1_meaning" not in fields  # only the points where the reading differs from the literal one
    assert scoring == {"add_convention": "def2", "pfa_convention": "episode"} and base.runs == 100


def test_report_rows_of_failed_and_scored_candidates_have_the_same_columns():
    from experiments.fit_readings import _row
    from experiments.reading_search import Candidate

    scored = {"status": "ok", "error": None, "scores": [
        {"conventions": {"add_convention": "def2", "pfa_convention": "episode"}, "score": 1.0,
         "by_target": {"table1": 1.0, "figs3-4": 0.0, "sec6b": 2.0, "fig6": 0.0},
         "worst": {"target": "sec6b", "cell": "q99"}}]}
    failed = {"status": "failed", "error": "ValueError: x"}
    good, bad = (_row("grid", Candidate((), 5, 0), r, ["controller_gain"]) for r in (scored, failed))
    assert list(good) == list(bad)  # one CSV, whichever row comes first
    assert good["worst"] == "sec6b q99" and bad["score"] is None and bad["error"] == "ValueError: x"
