"""The learned bank fitted on a population of loops: :class:`~detectors.learned_bank.LearnedBankDetector` on
:data:`SHIPPED_MODEL`, trained by :data:`TRAINING_COMMAND`.

The same model class, hypotheses and training as ``learned-bank``, whose shipped fit saw one loop (the
nominal realistic driver and car); every training run of this one draws its own driver and plant from the
``population`` ranges (:data:`delay_env.population.POPULATIONS`), from the population's ``train`` seeds
(:data:`delay_env.population.TRAIN_SEEDS`), so it is ranked on loops of the ranges it was fitted to but
never on its seeds.
"""

from __future__ import annotations

from pathlib import Path

from detectors.learned_bank import LearnedBankDetector

SHIPPED_MODEL = Path(__file__).with_name("models") / "learned_bank_population.npz"
TRAINING_COMMAND = ("python -m agents.train_learned_bank --population population "
                    "--out detectors/models/learned_bank_population.npz")


class PopulationBankDetector(LearnedBankDetector):
    """``learned-bank``'s detector on the population fit (module docstring); the parameters are
    :class:`~detectors.learned_bank.LearnedBankDetector`'s, ``model`` defaulting to :data:`SHIPPED_MODEL`
    (its ``shipped_models``)."""

    version = 1
    shipped_models = (SHIPPED_MODEL,)
