"""The neural detector and the learned bank together: an alarm when either of them raises one.

The learned bank (:mod:`detectors.learned_bank`) explains delays by explicit hypotheses and is fast on them;
the GRU (:mod:`detectors.neural`) also learned attacks that no delay hypothesis describes (replays). The
statistic is

    ``max(S_bank(t), logit p(t) + offset)``,

the bank's CUSUM and the GRU's log odds of "attack started", moved onto the bank's scale by ``offset``: the
difference of the two statistics' peak quantiles at the same false-alarm rate on clean runs from training
seeds (``python -m experiments.fit_neural_bank``), so that at a common threshold each part alone would raise
about as many false alarms. Calibrate the threshold as for any detector.

The fitted offsets are in :data:`SHIPPED_OFFSETS`, keyed by the SHA-256 of the GRU and bank model files and by
the declared versions of the two statistics (:func:`statistics_version`), so that neither a retrained model nor
a changed statistic is ever paired with a stale offset (an edit that changes no number keeps them).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from delay_env.plant import LinearPlant
from delay_env.validation import finite_float
from delay_env.versions import file_digest
from detectors.base import DetectionResult, Detector, check_threshold
from detectors.learned_bank import SHIPPED_MODEL as SHIPPED_BANK
from detectors.learned_bank import LearnedBankDetector
from detectors.neural import SHIPPED_MODEL as SHIPPED_GRU
from detectors.neural import NeuralDelayDetector

SHIPPED_OFFSETS = Path(__file__).with_name("models") / "neural_bank.npz"
FIT_COMMAND = "python -m experiments.fit_neural_bank"


def statistics_version() -> str:
    """The declared versions of the GRU's and the bank's statistics, the last part of every offset's key."""
    return f"neural-v{NeuralDelayDetector.version}+bank-v{LearnedBankDetector.version}"


def offset_key(neural_model: str | Path, bank_model: str | Path) -> str:
    """The key of a (GRU, bank) pair in the offsets file: both files' SHA-256, then :func:`statistics_version`."""
    return f"{file_digest(neural_model)}+{file_digest(bank_model)}+{statistics_version()}"


def load_offsets(path: str | Path = SHIPPED_OFFSETS) -> dict:
    """The offsets file's table ``{"offsets": {key: {"offset": ..., ...}}, ...}`` (empty if it does not exist)."""
    path = Path(path)
    if not path.is_file():
        return {"offsets": {}}
    with np.load(path) as data:
        return json.loads(str(data["config"]))


def log_odds(probability: np.ndarray) -> np.ndarray:
    """``logit p`` with p kept in [1e-12, 1 - 1e-12], so that a saturated GRU gives a finite statistic."""
    p = np.clip(probability, 1e-12, 1.0 - 1e-12)
    return np.log(p) - np.log1p(-p)


class NeuralBankDetector(Detector):
    """The GRU and the learned bank: statistic ``max(S_bank, logit p + offset)`` (module docstring), alarm
    when it is ``>= threshold``.

    Parameters
    ----------
    plant : the plant of the runs (default the car); both models refuse any other than their training plant.
    neural_model : the GRU's model file (default :data:`detectors.neural.SHIPPED_MODEL`).
    bank_model : the bank's model file (default :data:`detectors.learned_bank.SHIPPED_MODEL`).
    offset : the GRU's shift onto the bank's scale (default: fitted for this pair of files, from
        :data:`SHIPPED_OFFSETS`; a pair without a fitted offset is refused).
    threshold : alarm when the statistic >= threshold (a log likelihood ratio's scale; calibrate it).
    """

    version = 3  # 3: the GRU's gates vectorized (NeuralDelayDetector's version 2); 2: the bank without BLAS
    shipped_models = (SHIPPED_GRU, SHIPPED_BANK, SHIPPED_OFFSETS)

    alarm_on_low = False

    def __init__(self, plant: LinearPlant | None = None, neural_model: str | Path | None = None,
                 bank_model: str | Path | None = None, offset: float | None = None,
                 threshold: float = 15.0) -> None:
        self.gru = NeuralDelayDetector(plant=plant, model=neural_model)
        if self.gru.cusum:
            raise ValueError(f"neural_model {str(self.gru.model_path)!r} gives CUSUM evidence, not a "
                             "probability: its log odds are not defined")
        self.bank = LearnedBankDetector(model=bank_model, plant=plant)
        if offset is None:
            offsets = self.shipped_models[2]  # each class reads the offsets file it ships
            fitted = load_offsets(offsets)["offsets"].get(offset_key(self.gru.model_path, self.bank.model_path))
            if fitted is None:
                raise ValueError(f"no fitted offset for neural_model {str(self.gru.model_path)!r} with bank_model "
                                 f"{str(self.bank.model_path)!r} in {offsets}: run `{FIT_COMMAND} "
                                 "--neural-model PATH` or pass offset=")
            offset = fitted["offset"]
        self.offset = finite_float("offset", offset)
        self.threshold = check_threshold(threshold, unit_interval=False)

    def _combine(self, bank: np.ndarray, probability: np.ndarray) -> np.ndarray:
        return np.maximum(bank, log_odds(probability) + self.offset)

    def reset(self, n_runs: int, x0=None) -> None:
        self.gru.reset(n_runs, x0)
        self.bank.reset(n_runs, x0)

    def reset_runs(self, runs, x0=None) -> None:
        self.gru.reset_runs(runs, x0)
        self.bank.reset_runs(runs, x0)

    def update(self, u_prev, y_t) -> tuple[np.ndarray, np.ndarray]:
        probability, _ = self.gru.update(u_prev, y_t)
        bank, _ = self.bank.update(u_prev, y_t)
        statistic = self._combine(bank, probability)
        return statistic, self.alarm_from(statistic)

    def run(self, u, y, x0=None) -> DetectionResult:
        """Whole horizons at once (both compiled paths); the same numbers as streaming :meth:`update`. A later
        :meth:`update` starts fresh runs, as the bank's :meth:`~LearnedBankDetector.run` does."""
        statistic = self._combine(self.bank.run(u, y, x0).statistic, self.gru.run(u, y, x0).statistic)
        self.reset(statistic.shape[0], x0)
        return DetectionResult(statistic, self.alarm_from(statistic))

    def __repr__(self) -> str:
        return (f"NeuralBankDetector(neural_model={str(self.gru.model_path)!r}, "
                f"bank_model={str(self.bank.model_path)!r}, offset={self.offset:.4g}, threshold={self.threshold})")


__all__ = ["NeuralBankDetector", "SHIPPED_BANK", "SHIPPED_GRU", "SHIPPED_OFFSETS", "offset_key"]
