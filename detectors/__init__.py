"""Delay-attack detectors behind one protocol: the paper's IMM detector, baselines, learned detectors, Markov
analysis, and the factory that builds any of them by name (:func:`load_detector`)."""

from delay_env._version import __version__  # one version for the whole distribution
from detectors.base import DetectionResult, Detector
from detectors.baselines import (
    ChiSquareDetector,
    CUSUMDetector,
    GLRDelayDetector,
    MultipleHypothesisDetector,
    ShiryaevDelayDetector,
)
from detectors.consistency import InputConsistencyDetector
from detectors.imm import IMMDelayDetector, IMMResult
from detectors.learned_bank import LearnedBankDetector
from detectors.markov import (
    likelihood_weighted_stationary,
    parsimonious_prior,
    parsimonious_transition_matrix,
    stationary_distribution,
    threshold_interval,
)
from detectors.mlp_bank import MLPBankDetector
from detectors.neural import NeuralDelayDetector
from detectors.neural_bank import NeuralBankDetector
from detectors.population_bank import (
    PopulationBankDetector,
    PopulationMLPBankDetector,
    PopulationNeuralBankDetector,
    PopulationNeuralDetector,
    PopulationPPODetector,
)
from detectors.registry import BUILTIN, load_detector
from detectors.sb3 import SB3PolicyDetector, ShippedPPODetector
from detectors.sentinels import ExactRepeatSentinel, InputInversionSentinel

__all__ = [
    "__version__",
    "BUILTIN",
    "CUSUMDetector",
    "ChiSquareDetector",
    "ExactRepeatSentinel",
    "GLRDelayDetector",
    "InputInversionSentinel",
    "LearnedBankDetector",
    "MLPBankDetector",
    "MultipleHypothesisDetector",
    "NeuralBankDetector",
    "NeuralDelayDetector",
    "PopulationBankDetector",
    "PopulationMLPBankDetector",
    "PopulationNeuralBankDetector",
    "PopulationNeuralDetector",
    "PopulationPPODetector",
    "SB3PolicyDetector",
    "ShippedPPODetector",
    "ShiryaevDelayDetector",
    "DetectionResult",
    "Detector",
    "IMMDelayDetector",
    "IMMResult",
    "InputConsistencyDetector",
    "likelihood_weighted_stationary",
    "load_detector",
    "parsimonious_prior",
    "parsimonious_transition_matrix",
    "stationary_distribution",
    "threshold_interval",
]
