"""Learned detectors fitted on a population of loops: the learned bank
(:class:`~detectors.learned_bank.LearnedBankDetector` on :data:`SHIPPED_MODEL`, trained by
:data:`TRAINING_COMMAND`), the GRU (:class:`~detectors.neural.NeuralDelayDetector` on :data:`SHIPPED_SMALL_GRU`,
16 units, trained by :data:`SMALL_GRU_TRAINING_COMMAND`), the bank with the 64-unit GRU :data:`SHIPPED_GRU`
(:data:`GRU_TRAINING_COMMAND`) together (:class:`~detectors.neural_bank.NeuralBankDetector` with the offset of
:data:`OFFSET_COMMAND`), the bank with MLP predictors trained from scratch
(:data:`SHIPPED_MLP_BANK`, :data:`MLP_BANK_TRAINING_COMMAND`) and the PPO policy
(:class:`~detectors.sb3.ShippedPPODetector` on :data:`SHIPPED_PPO`, trained by :data:`PPO_TRAINING_COMMAND`).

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
from detectors.neural_bank import NeuralBankDetector
from detectors.sb3 import ShippedPPODetector

SHIPPED_MODEL = Path(__file__).with_name("models") / "learned_bank_population.npz"
TRAINING_COMMAND = ("python -m agents.train_learned_bank --population population "
                    "--out detectors/models/learned_bank_population.npz")
SHIPPED_GRU = Path(__file__).with_name("models") / "neural_gru_population.npz"
GRU_TRAINING_COMMAND = ("python -m agents.train_detector --population population "
                        "--out detectors/models/neural_gru_population.npz")
#: ``neural-population``'s GRU: 16 units, a quarter of the 64-unit one's cost per step (1.7 against 6.6 us)
SHIPPED_SMALL_GRU = Path(__file__).with_name("models") / "neural_gru16_population.npz"
SMALL_GRU_TRAINING_COMMAND = ("python -m agents.train_detector --population population --hidden 16 "
                              "--out detectors/models/neural_gru16_population.npz")
SHIPPED_OFFSETS = Path(__file__).with_name("models") / "neural_bank_population.npz"
OFFSET_COMMAND = "python -m experiments.fit_neural_bank --population population"
SHIPPED_MLP_BANK = Path(__file__).with_name("models") / "mlp_bank_population.npz"
MLP_BANK_TRAINING_COMMAND = ("python -m agents.train_learned_bank --predictors mlp --hidden 128 --features 32 "
                             "--iterations 30000 --lr 3e-3 --population population "
                             "--out detectors/models/mlp_bank_population.npz")
SHIPPED_PPO = Path(__file__).with_name("models") / "ppo_detector_population"
PPO_TRAINING_COMMAND = ("python -m agents.train_rl_detector --population population "
                        "--out detectors/models/ppo_detector_population")


class PopulationBankDetector(LearnedBankDetector):
    """``learned-bank``'s detector on the population fit (module docstring); the parameters are
    :class:`~detectors.learned_bank.LearnedBankDetector`'s, ``model`` defaulting to :data:`SHIPPED_MODEL`
    (its ``shipped_models``)."""

    version = 2  # 2: the bank's step without BLAS (LearnedBankDetector's version 2)
    shipped_models = (SHIPPED_MODEL,)


class PopulationNeuralDetector(NeuralDelayDetector):
    """``neural``'s detector on the population fit (module docstring); the parameters are
    :class:`~detectors.neural.NeuralDelayDetector`'s, ``model`` defaulting to :data:`SHIPPED_SMALL_GRU` (its
    ``shipped_models``)."""

    version = 3  # 3: the gates vectorized (NeuralDelayDetector's 2); 2: the 16-unit GRU (1: 64 units)
    shipped_models = (SHIPPED_SMALL_GRU,)


class PopulationPPODetector(ShippedPPODetector):
    """``ppo-detector``'s policy trained on the population (module docstring); the parameters are
    :class:`~detectors.sb3.ShippedPPODetector`'s, the policy :data:`SHIPPED_PPO` (its ``shipped_models``)."""

    version = 3  # 3: the policy in float32 (SB3PolicyDetector's version 3)
    shipped_models = (SHIPPED_PPO,)


class PopulationNeuralBankDetector(NeuralBankDetector):
    """``neural-bank`` on the population fits: the GRU :data:`SHIPPED_GRU` and the bank :data:`SHIPPED_MODEL`,
    with their offset fitted on clean runs of the population's train seeds (:data:`OFFSET_COMMAND`, in its own
    file :data:`SHIPPED_OFFSETS`, so that ``neural-bank``'s shipped files stay as they were); the parameters
    are :class:`~detectors.neural_bank.NeuralBankDetector`'s."""

    version = 3  # 3: the GRU's gates vectorized (NeuralDelayDetector's 2); 2: the bank without BLAS
    shipped_models = (SHIPPED_GRU, SHIPPED_MODEL, SHIPPED_OFFSETS)

    def __init__(self, plant=None, neural_model=None, bank_model=None, offset: float | None = None,
                 threshold: float = 15.0) -> None:
        super().__init__(plant, neural_model or SHIPPED_GRU, bank_model or SHIPPED_MODEL, offset, threshold)


class PopulationMLPBankDetector(LearnedBankDetector):
    """``mlp-bank``'s detector on its population fit (:data:`SHIPPED_MLP_BANK`); the parameters are
    :class:`~detectors.learned_bank.LearnedBankDetector`'s."""

    version = 2  # 2: the bank's step without BLAS (LearnedBankDetector's version 2)
    shipped_models = (SHIPPED_MLP_BANK,)
