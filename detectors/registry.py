"""Detector registry: built-ins by name, trained models by ``neural:PATH`` / ``sb3:PATH``, any user detector
by import path ``package.module:Class``.

A detector is any object with ``reset(n_runs, x0=None)``, ``update(u_prev, y_t) -> (statistic, alarm)``
and a ``threshold`` attribute. Objects that do not derive from :class:`detectors.Detector` are wrapped so
that they get ``run()`` (and ``alarm_on_low``, default True) from the base class.
"""

from __future__ import annotations

import functools
import importlib
import inspect

from detectors.base import Detector
from detectors.baselines import (
    ChiSquareDetector,
    CUSUMDetector,
    GLRDelayDetector,
    MultipleHypothesisDetector,
    ShiryaevDelayDetector,
)
from detectors.consistency import InputConsistencyDetector
from detectors.imm import IMMDelayDetector
from detectors.learned_bank import LearnedBankDetector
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
from detectors.sb3 import SB3PolicyDetector, ShippedPPODetector
from detectors.sentinels import ExactRepeatSentinel, InputInversionSentinel

BUILTIN = {
    "imm": IMMDelayDetector,
    "chi2": ChiSquareDetector,
    "cusum": CUSUMDetector,
    "mht": MultipleHypothesisDetector,
    "shiryaev": ShiryaevDelayDetector,
    "glr": GLRDelayDetector,
    # no delay hypothesis: the redundancy between the operator's input and the delivered measurement
    "consistency": InputConsistencyDetector,
    # learned: the shipped GRU (detectors/models/neural_gru.npz), PPO policy (needs stable-baselines3),
    # likelihood-ratio bank (detectors/models/learned_bank.npz), the GRU and bank together, the bank with
    # MLP predictors trained from scratch (detectors/models/mlp_bank.npz)
    "neural": NeuralDelayDetector,
    "ppo-detector": ShippedPPODetector,
    "learned-bank": LearnedBankDetector,
    "neural-bank": NeuralBankDetector,
    "mlp-bank": MLPBankDetector,
    # the learned bank, the GRU, the two together and the PPO policy fitted on the population's train seeds
    # (models/*_population*)
    "learned-bank-population": PopulationBankDetector,
    "neural-population": PopulationNeuralDetector,
    "neural-bank-population": PopulationNeuralBankDetector,
    "mlp-bank-population": PopulationMLPBankDetector,
    "ppo-detector-population": PopulationPPODetector,
    # cheats that exploit artefacts of the simulation (reference rows, never real detectors)
    "sentinel-input": InputInversionSentinel,
    "sentinel-repeat": ExactRepeatSentinel,
}
#: Built-ins that are not default rows of the board and the stress test, since each costs more inference than
#: the board's time budget has room for: ``learned-bank``, ``neural`` and ``ppo-detector`` (fitted to the
#: nominal loop only; the default rows are their fits on the population's train seeds, ``*-population``),
#: ``neural-bank`` and ``neural-bank-population`` (the GRU and the learned bank together), ``mlp-bank`` and
#: ``mlp-bank-population`` (an MLP every step).
OPT_IN = ("learned-bank", "neural", "ppo-detector", "neural-bank", "neural-bank-population", "mlp-bank",
          "mlp-bank-population")
#: The board's default detectors (the sentinels included, as reference rows).
DEFAULT = tuple(name for name in BUILTIN if name not in OPT_IN)


class ProtocolAdapter(Detector):
    """Gives a duck-typed detector the base class's ``run`` and ``alarm_from``; forwards everything of the
    protocol it has (``reset``, ``update``, ``threshold``, ``alarm_on_low``, ``initial_statistic``,
    ``reset_runs``)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.alarm_on_low = bool(getattr(inner, "alarm_on_low", True))
        self.initial_statistic = float(getattr(inner, "initial_statistic", 0.0))

    @property
    def threshold(self) -> float:  # type: ignore[override]  # read-only view of the inner detector's
        return self.inner.threshold

    def reset(self, n_runs: int, x0=None) -> None:
        self.inner.reset(n_runs, x0)

    def update(self, u_prev, y_t):
        return self.inner.update(u_prev, y_t)

    def reset_runs(self, runs, x0=None) -> None:
        if not hasattr(self.inner, "reset_runs"):
            super().reset_runs(runs, x0)  # raises, naming the class
        self.inner.reset_runs(runs, x0)

    def __repr__(self) -> str:
        return f"ProtocolAdapter({self.inner!r})"


#: Spec prefixes of trained models: ``neural:PATH`` (an ``.npz`` of ``agents.train_detector``),
#: ``neural-bank:PATH`` (that GRU with the shipped learned bank) and ``sb3:PATH`` (a ``model.zip`` of
#: ``agents.train_rl_detector``).
MODEL_PREFIXES = ("neural", "neural-bank", "sb3")
#: The class each model prefix builds (its ``version`` keys the model's results with the file's content).
MODEL_CLASSES: dict[str, type[Detector]] = {"neural": NeuralDelayDetector, "neural-bank": NeuralBankDetector,
                                            "sb3": SB3PolicyDetector}


def model_file(spec: str) -> str | None:
    """The model path of a ``neural:PATH``, ``neural-bank:PATH`` or ``sb3:PATH`` spec, else None."""
    prefix, sep, path = spec.partition(":")
    return path if sep and prefix in MODEL_PREFIXES else None


def _factory(spec: str):
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"spec must be a detector name or 'package.module:Class', got {spec!r}")
    if spec in BUILTIN:
        return BUILTIN[spec]
    path = model_file(spec)
    if path is not None:
        if not path:
            raise ValueError(f"detector spec {spec!r} names no model file (give {spec}path/to/model)")
        if spec.startswith("sb3:"):
            return functools.partial(SB3PolicyDetector, model=path)
        if spec.startswith("neural-bank:"):
            return functools.partial(NeuralBankDetector, neural_model=path)
        return functools.partial(NeuralDelayDetector, model=path)
    if ":" not in spec:
        raise ValueError(f"unknown detector {spec!r}; built-ins: {sorted(BUILTIN)}, or give 'package.module:Class'")
    module_name, _, attr = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"cannot import module {module_name!r} of detector spec {spec!r}: {err}") from None
    factory = getattr(module, attr, None)
    if factory is None:
        raise ValueError(f"module {module_name!r} has no attribute {attr!r} (detector spec {spec!r})")
    return factory


def _takes_plant(factory) -> bool:
    try:
        parameters = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):  # no introspectable signature: give it the plant, as it was asked
        return True
    return any(p.name == "plant" or p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters)


def load_detector(spec: str, *, plant=None, **kwargs) -> Detector:
    """The detector factory: every detector of the project is built here.

    Parameters
    ----------
    spec : a built-in name (``imm``, ``chi2``, ``cusum``, ``mht``, ``shiryaev``, ``glr``, the shipped learned
        detectors ``neural``, ``ppo-detector``, ``learned-bank`` and ``neural-bank``, the cheats
        ``sentinel-input`` and ``sentinel-repeat``), a trained model ``neural:path/model.npz``,
        ``neural-bank:path/model.npz`` (that GRU with the learned bank) or ``sb3:path/model.zip``, or an import
        path ``package.module:Class`` (any callable; e.g. ``detectors.learned_bank:LearnedBankDetector`` with
        ``model=path``).
    plant : the plant (:class:`delay_env.plant.LinearPlant`); passed to the constructor only if it takes a
        ``plant`` argument (or ``**kwargs``), so a plant-free plugin may be built with the same call.
    **kwargs : the constructor's other arguments (e.g. ``threshold=``). ``"imm"`` without arguments is the
        paper's configuration (:data:`delay_env.paper.IMM`: N = 10, p1 = 0.99, pi0 = 0.9, xi = 0.4).

    Returns
    -------
    A :class:`detectors.Detector`; an object that only has the protocol is wrapped in a
    :class:`ProtocolAdapter`. Raises ValueError for an unknown spec or an object lacking the protocol.
    """
    factory = _factory(spec)
    if plant is not None and _takes_plant(factory):
        kwargs["plant"] = plant
    detector = factory(**kwargs)
    missing = [name for name in ("reset", "update", "threshold") if not hasattr(detector, name)]
    if missing:
        raise ValueError(f"detector {spec!r} lacks {missing} of the detector protocol")
    return detector if isinstance(detector, Detector) else ProtocolAdapter(detector)
