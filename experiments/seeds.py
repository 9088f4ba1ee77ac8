"""Seed discipline: a learned or tuned detector never meets, in training or selection, a seed it is ranked or
stress-tested on.

:func:`check_disjoint` is the one check; the training commands (``agents.train_detector``,
``agents.train_rl_detector``, ``agents.train_learned_bank``), the selection (``experiments.select_detector``),
the neural bank's offsets (``experiments.fit_neural_bank``) and the learned-detectors report call it, and the
tests call it on every shipped model's recorded seeds.
"""

from __future__ import annotations


def check_disjoint(seeds) -> None:
    """Raise ValueError if a training seed is one of the leaderboard's scenario seeds (every family, the
    populations' ``test`` and ``shifted`` seeds included) or falls in a stress test seed range: a learned
    detector must never see the episodes it is ranked on."""
    from experiments.board.suite import FAMILIES, default_suite
    from experiments.stress.learned import BASELINE_SEED
    from experiments.stress.tasks import EVAL_SEED, SEARCH_SEED, SELECTION_SEED

    board = {s.seed for s in default_suite(learned_model=None, families=FAMILIES)}
    stress = [(first, first + 10_000_000) for first in (EVAL_SEED, SELECTION_SEED, SEARCH_SEED, BASELINE_SEED)]
    for seed in seeds:
        if seed in board or any(low <= seed < high for low, high in stress):
            raise ValueError(f"training seed {seed} is used by the leaderboard or the stress test")
