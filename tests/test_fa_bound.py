"""The IMM false-alarm bound: the formula by hand, and Monte Carlo under it in the paper's regime (while the
bound with the naive premise pi0_pred >= p1 is violated there: the check can fail)."""

import pytest

from experiments.fa_bound import measure, per_step_bound


def test_bound_by_hand():
    # p1 = 0.99, pi0 = 0.9: p0 = 0.11, m = min(0.89, 0.99) = 0.89; xi = 0.4 -> 0.11 / 0.89 * 0.4 / 0.6
    assert per_step_bound(0.4, 0.99, 0.9) == pytest.approx(0.11 / 0.89 * 0.4 / 0.6)
    assert per_step_bound(0.4, 0.5, 0.9) == pytest.approx(0.5 / 0.5 * 0.4 / 0.6)  # m = p1 = 0.5 here
    assert per_step_bound(0.99, 0.5, 0.5) == 1.0  # capped


def test_monte_carlo_rate_is_under_the_bound_in_the_papers_regime():
    rows = measure("paper", 60, 3, 0.99, 0.9)
    assert all(r["holds"] for r in rows)
    at = {r["xi"]: r for r in rows}
    assert at[0.4]["per_step_rate"] > 5 * at[0.4]["per_step_rate_se"]  # a measured rate, not zero
    naive = (1 - 0.99) / 0.99 * 0.4 / 0.6  # premise pi0_pred >= p1: false, since 1 - p0 = 0.89 < p1
    assert at[0.4]["per_step_rate"] > naive
