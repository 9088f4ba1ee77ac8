import numpy as np
import pytest

from detectors import (
    likelihood_weighted_stationary,
    parsimonious_prior,
    parsimonious_transition_matrix,
    stationary_distribution,
    threshold_interval,
)


def test_parsimonious_matrix_follows_the_design_convention():
    T = parsimonious_transition_matrix(10, p1=0.99, pi0=0.9)
    p0 = 0.99 * 0.1 / 0.9
    assert T.shape == (11, 11)
    assert T[0, 0] == pytest.approx(1 - p0) and np.allclose(T[0, 1:], p0 / 10)
    assert np.allclose(T[1:, 0], 0.99) and np.allclose(T[1:, 1:], 0.01 / 10)
    np.testing.assert_allclose(T.sum(axis=1), 1.0, atol=1e-15)
    assert p0 == pytest.approx(0.11, abs=1e-3)  # eq. (transition_parameters): p0 ~ 0.11 p1


@pytest.mark.parametrize("p1, pi0", [(0.99, 0.9), (0.3, 0.6), (1.0, 0.5)])
def test_stationary_distribution_is_the_prior(p1, pi0):
    T = parsimonious_transition_matrix(7, p1, pi0)
    pi = stationary_distribution(T)
    np.testing.assert_allclose(pi, parsimonious_prior(7, pi0), atol=1e-12)
    np.testing.assert_allclose(pi @ T, pi, atol=1e-12)


def test_proposition_2_p1_zero_gives_stationary_nominal_zero():
    T = parsimonious_transition_matrix(5, p1=0.0, pi0=0.9)
    assert T[0, 0] == 1.0  # p0 = p1 (1 - pi0) / pi0 = 0 under the reparametrisation ...
    # ... so Proposition 2 is about the raw two-state model with p0 > 0 and p1 = 0:
    p0 = 0.2
    two_state = np.array([[1 - p0, p0], [0.0, 1.0]])
    assert stationary_distribution(two_state)[0] == pytest.approx(0.0, abs=1e-12)
    N = 4
    full = np.zeros((N + 1, N + 1))
    full[0, 0], full[0, 1:] = 1 - p0, p0 / N
    full[1:, 1:] = 1.0 / N
    assert stationary_distribution(full)[0] == pytest.approx(0.0, abs=1e-12)


def test_threshold_interval_reproduces_the_papers_reading():
    T = parsimonious_transition_matrix(10, 0.99, 0.9)
    lower, upper = threshold_interval(T, attack_level=0.28, level_kind="posterior")
    assert (lower, upper) == (pytest.approx(0.28), pytest.approx(0.9))
    # the likelihood reading: equal likelihoods give back pi0; the weaker the nominal mode's likelihood,
    # the lower the stationary nominal probability under attack
    levels = [0.05, 0.2, 0.5, 0.9]
    lowers = [threshold_interval(T, attack_level=lv, level_kind="likelihood")[0] for lv in levels]
    assert all(a < b for a, b in zip(lowers, lowers[1:], strict=False)) and lowers[-1] < 0.9
    assert likelihood_weighted_stationary(T, np.ones(11))[0] == pytest.approx(0.9)
    # fixed point check of the filter recursion for one level
    L = np.ones(11)
    L[0] = 0.2
    pi = likelihood_weighted_stationary(T, L)
    step = L * (pi @ T)
    np.testing.assert_allclose(step / step.sum(), pi, atol=1e-12)


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda: parsimonious_transition_matrix(0, 0.9, 0.9), "max_delay"),
        (lambda: parsimonious_transition_matrix(3, 1.5, 0.9), "p1"),
        (lambda: parsimonious_transition_matrix(3, 0.9, 1.0), "pi0"),
        (lambda: stationary_distribution([[0.5, 0.6], [0.5, 0.5]]), "rows must sum"),
        (lambda: stationary_distribution(np.ones((2, 3)) / 3), "square"),
        (lambda: threshold_interval(np.eye(2) * 0 + 0.5, attack_level=0.95), "lower bound"),
        (lambda: threshold_interval(np.full((2, 2), 0.5), attack_level=0.2, level_kind="x"), "level_kind"),
        (lambda: threshold_interval(np.full((2, 2), 0.5), attack_level=-1.0, level_kind="likelihood"), "attack_level"),
    ],
)
def test_markov_bad_input(call, field):
    with pytest.raises(ValueError, match=field):
        call()
