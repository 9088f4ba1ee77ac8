"""The learned bank with neural predictors: :class:`~detectors.learned_bank.LearnedBankDetector` on
:data:`SHIPPED_MODEL`, trained by :data:`TRAINING_COMMAND`.

The same hypotheses (a delay of d steps started a steps ago), onset ages and two CUSUMs per delay as
``learned-bank``; but every open-loop predictor's mean is a linear readout, one per hypothesis, of the
features of one MLP of the window, trained from random weights by the Gaussian likelihood (no least-squares
fit; the window's own weights are 0). The closed-loop predictors are least squares, as in ``learned-bank``.
Its MLP runs every step, so it costs about three times ``learned-bank``'s inference.
"""

from __future__ import annotations

from pathlib import Path

from detectors.learned_bank import LearnedBankDetector

SHIPPED_MODEL = Path(__file__).with_name("models") / "mlp_bank.npz"
TRAINING_COMMAND = ("python -m agents.train_learned_bank --predictors mlp --hidden 128 --features 32 "
                    "--iterations 30000 --lr 3e-3 --out detectors/models/mlp_bank.npz")


class MLPBankDetector(LearnedBankDetector):
    """``learned-bank``'s detector on the shipped MLP-predictor model (module docstring); the parameters are
    :class:`~detectors.learned_bank.LearnedBankDetector`'s, ``model`` defaulting to :data:`SHIPPED_MODEL`
    (its ``shipped_models``)."""

    version = 2  # 2: the bank's step without BLAS (LearnedBankDetector's version 2)
    shipped_models = (SHIPPED_MODEL,)
