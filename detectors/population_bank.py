"""Learned detectors fitted on a population of loops: the learned bank
(:class:`~detectors.learned_bank.LearnedBankDetector` on :data:`SHIPPED_MODEL`, trained by
:data:`TRAINING_COMMAND`), the GRU (:class:`~detectors.neural.NeuralDelayDetector` on :data:`SHIPPED_GRU`,
trained by :data:`GRU_TRAINING_COMMAND`) and the PPO policy (:class:`~detectors.sb3.ShippedPPODetector` on
:data:`SHIPPED_PPO`, trained by :data:`PPO_TRAINING_COMMAND`).

The same model classes and training as ``learned-bank``, ``neural`` and ``ppo-detector``, whose shipped fits saw
one loop (the nominal realistic driver and car); every training run of these draws its own driver and plant from
the ``population`` ranges (:data:`delay_env.population.POPULATIONS`), from the population's ``train`` seeds
(:data:`delay_env.population.TRAIN_SEEDS`), so they are ranked on loops of the ranges they were fitted to but
never on their seeds.
"""

from __future__ import annotations

from pathlib import Path

from detectors.learned_bank import LearnedBankDetector
from detectors.neural import NeuralDelayDetector
from detectors.sb3 import ShippedPPODetector

SHIPPED_MODEL = Path(__file__).with_name("models") / "learned_bank_population.npz"
TRAINING_COMMAND = ("python -m agents.train_learned_bank --population population "
                    "--out detectors/models/learned_bank_population.npz")
SHIPPED_GRU = Path(__file__).with_name("models") / "neural_gru_population.npz"
GRU_TRAINING_COMMAND = ("python -m agents.train_detector --population population "
                        "--out detectors/models/neural_gru_population.npz")
SHIPPED_PPO = Path(__file__).with_name("models") / "ppo_detector_population"
PPO_TRAINING_COMMAND = ("python -m agents.train_rl_detector --population population "
                        "--out detectors/models/ppo_detector_population")


class PopulationBankDetector(LearnedBankDetector):
    """``learned-bank``'s detector on the population fit (module docstring); the parameters are
    :class:`~detectors.learned_bank.LearnedBankDetector`'s, ``model`` defaulting to :data:`SHIPPED_MODEL`
    (its ``shipped_models``)."""

    version = 1
    shipped_models = (SHIPPED_MODEL,)


class PopulationNeuralDetector(NeuralDelayDetector):
    """``neural``'s detector on the population fit (module docstring); the parameters are
    :class:`~detectors.neural.NeuralDelayDetector`'s, ``model`` defaulting to :data:`SHIPPED_GRU` (its
    ``shipped_models``)."""

    version = 1
    shipped_models = (SHIPPED_GRU,)


class PopulationPPODetector(ShippedPPODetector):
    """``ppo-detector``'s policy trained on the population (module docstring); the parameters are
    :class:`~detectors.sb3.ShippedPPODetector`'s, the policy :data:`SHIPPED_PPO` (its ``shipped_models``)."""

    version = 1
    shipped_models = (SHIPPED_PPO,)
