"""Delay-attack detectors behind one protocol: the paper's IMM detector, baselines, learned detectors, Markov
analysis."""

from delay_env._version import __version__  # one version for the whole distribution
from detectors.base import DetectionResult, Detector
from detectors.baselines import (
    ChiSquareDetector,
    CUSUMDetector,
    GLRDelayDetector,
    MultipleHypothesisDetector,
    ShiryaevDelayDetector,
)
from detectors.imm import IMMDelayDetector, IMMResult
from detectors.markov import (
    likelihood_weighted_stationary,
    parsimonious_prior,
    parsimonious_transition_matrix,
    stationary_distribution,
    threshold_interval,
)
from detectors.neural import NeuralDelayDetector
from detectors.sb3 import SB3PolicyDetector
from detectors.sentinels import ExactRepeatSentinel, InputInversionSentinel

__all__ = [
    "__version__",
    "CUSUMDetector",
    "ChiSquareDetector",
    "ExactRepeatSentinel",
    "GLRDelayDetector",
    "InputInversionSentinel",
    "MultipleHypothesisDetector",
    "NeuralDelayDetector",
    "SB3PolicyDetector",
    "ShiryaevDelayDetector",
    "DetectionResult",
    "Detector",
    "IMMDelayDetector",
    "IMMResult",
    "likelihood_weighted_stationary",
    "parsimonious_prior",
    "parsimonious_transition_matrix",
    "stationary_distribution",
    "threshold_interval",
]
