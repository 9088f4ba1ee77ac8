"""A learned delay-attack detector: a small GRU on what every detector receives.

The network reads, per step, the features ``f_t = [e_t, y_t - ref, u_{t-1}]`` (``e_t`` the nominal stationary
Kalman innovation, as the chi-square and CUSUM baselines use it; ``u_{-1} = 0``) and, if the model config's
``"lag_differences"`` D is > 0, the lag differences ``|y_t - y_{t-d}|``, d = 1 ... D
(:func:`lag_differences`), and if ``"loop_bank"`` D' is > 0, ``log(1 + S_d(t))``, d = 1 ... D', the per-delay
CUSUMs of :mod:`detectors.loop_bank` (a model of the realistic family's driver), all standardised with the
training set's mean and standard deviation. Per step the GRU reads the standardised ``f`` of the last
``window`` steps (the config's ``"window"``, default 1; :func:`stack_window`, zeros before the first step), so
that comparing ``y_t`` with the inputs of the delays in question is one linear map, then the current lag
differences and bank statistics (:func:`gru_inputs`), and returns the logit of "the attack has started". The
statistic is that probability, ``sigmoid(logit)``; the alarm fires when it reaches the threshold (``alarm_on_low`` is
False), so the detector is calibrated like any other.

Training (torch) is ``python -m agents.train_detector``; inference needs no torch: a compiled GRU
(:mod:`detectors.neural_numba`, the default) or the readable numpy reference (:func:`gru_step`). Streaming
:meth:`update` and batched :meth:`run` give the same numbers, and a run's numbers do not depend on the
other runs of the batch.

Model files are ``.npz``: the GRU's arrays in torch's layout (``weight_ih`` (3H, window Fw + F - Fw), ``weight_hh``
(3H, H), ``bias_ih``, ``bias_hh``, gates ordered reset, update, new), the head ``head_weight`` (H,),
``head_bias`` (), the standardisation of the F features per step ``feature_mean``, ``feature_std`` (F,), and
``config``, a JSON string (window, ``windowed_features`` (the first features, those the window stacks;
default all), ``lag_differences``, ``loop_bank``, training command, seeds, attack families, cost). The shipped
model is :data:`SHIPPED_MODEL`.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.special import expit

from delay_env.plant import PAPER_SPEED, HumanDriver, LinearPlant, cruise_control
from delay_env.validation import finite_float
from detectors.base import DetectionResult, Stop, as_batch, check_threshold, shift_inputs, stop_arguments
from detectors.baselines import BACKENDS, NominalInnovations, _PlantDetector
from detectors.baselines_numba import nominal_innovations, pack_params
from detectors.loop_bank import LoopBank
from detectors.neural_numba import gru_steps

#: The trained model that ships with the package (``load_detector("neural")``).
SHIPPED_MODEL = Path(__file__).with_name("models") / "neural_gru.npz"
WEIGHT_NAMES = ("weight_ih", "weight_hh", "bias_ih", "bias_hh", "head_weight", "head_bias",
                "feature_mean", "feature_std")


@dataclass(frozen=True, eq=False)
class GRUModel:
    """The arrays of a trained detector network (see the module docstring) and its JSON ``config``."""

    weight_ih: np.ndarray
    weight_hh: np.ndarray
    bias_ih: np.ndarray
    bias_hh: np.ndarray
    head_weight: np.ndarray
    head_bias: np.ndarray
    feature_mean: np.ndarray
    feature_std: np.ndarray
    config: dict

    @property
    def hidden(self) -> int:
        return self.weight_hh.shape[1]

    @property
    def n_features(self) -> int:
        """Features per step (before the window stacks the last :attr:`window` steps' features)."""
        return self.feature_mean.shape[0]

    @property
    def window(self) -> int:
        """Steps of standardised features the GRU reads per step (config ``"window"``, default 1)."""
        return self.config.get("window", 1)

    @property
    def windowed(self) -> int:
        """The first features, those the window stacks (config ``"windowed_features"``, default all); the
        others (the lag differences) are read at the current step only."""
        return self.config.get("windowed_features", self.n_features)

    @property
    def lag_differences(self) -> int:
        """``D`` of the lag-difference features ``|y_t - y_{t-d}|``, d = 1 ... D (config, default 0: none)."""
        return self.config.get("lag_differences", 0)

    @property
    def loop_bank(self) -> int:
        """The largest delay of the loop-bank features ``log(1 + S_d(t))``, d = 1 ... (config ``"loop_bank"``,
        default 0: none; :mod:`detectors.loop_bank`)."""
        return self.config.get("loop_bank", 0)

    def __post_init__(self) -> None:
        features = self.feature_mean.shape[0] if self.feature_mean.ndim == 1 else -1
        window = _config_int(self.config, "window", 1, 1)
        windowed = _config_int(self.config, "windowed_features", features, 1)
        _config_int(self.config, "lag_differences", 0, 0)
        _config_int(self.config, "loop_bank", 0, 0)
        if windowed > features:
            raise ValueError(f"model config windowed_features must be <= {features} features, got {windowed}")
        hidden, inputs = self.weight_hh.shape[1], windowed * window + features - windowed
        expected = {"weight_ih": (3 * hidden, inputs), "weight_hh": (3 * hidden, hidden),
                    "bias_ih": (3 * hidden,),
                    "bias_hh": (3 * hidden,), "head_weight": (hidden,), "head_bias": (),
                    "feature_mean": (features,), "feature_std": (features,)}
        for name, shape in expected.items():
            value = getattr(self, name)
            if value.shape != shape:
                raise ValueError(f"model array {name} has shape {value.shape}, expected {shape}")
            if not np.isfinite(value).all():
                raise ValueError(f"model array {name} is not finite")
        if not (self.feature_std > 0).all():
            raise ValueError(f"model array feature_std must be > 0, got {self.feature_std.tolist()}")

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {name: np.asarray(getattr(self, name), dtype=np.float64) for name in WEIGHT_NAMES}
        with path.open("wb") as file:  # np.savez would append ".npz" to a name without it
            np.savez_compressed(file, config=np.array(json.dumps(self.config, sort_keys=True)),
                                **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as allow_pickle
        return path

    @classmethod
    def load(cls, path: str | Path) -> GRUModel:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"model file {str(path)!r} does not exist (train one with python -m "
                             "agents.train_detector)")
        try:
            with np.load(path, allow_pickle=False) as data:
                stored = {name: data[name] for name in data.files}
        except (OSError, EOFError, ValueError, zipfile.BadZipFile) as err:
            raise ValueError(f"cannot read model file {str(path)!r}: {err}") from None
        missing = [name for name in (*WEIGHT_NAMES, "config") if name not in stored]
        if missing:
            raise ValueError(f"model file {str(path)!r} lacks {missing}")
        try:
            config = json.loads(str(stored["config"]))
        except json.JSONDecodeError as err:
            raise ValueError(f"model file {str(path)!r} has no JSON config: {err}") from None
        arrays = {name: np.asarray(stored[name], dtype=np.float64) for name in WEIGHT_NAMES}
        return cls(**arrays, config=config)


def _config_int(config: dict, name: str, default: int, minimum: int) -> int:
    value = config.get(name, default)
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"model config {name} must be an integer >= {minimum}, got {value!r}")
    return value


def gru_step(model: GRUModel, h: np.ndarray, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One GRU step (torch's equations) on the step's input (n, window Fw + F - Fw; :func:`gru_inputs`):
    returns ``(h', logit)``."""
    n_hidden = model.hidden
    # einsum, not BLAS: a run's numbers must not depend on how many runs share the batch
    gi = np.einsum("bi,ji->bj", features, model.weight_ih) + model.bias_ih
    gh = np.einsum("bi,ji->bj", h, model.weight_hh) + model.bias_hh
    reset = expit(gi[:, :n_hidden] + gh[:, :n_hidden])
    update = expit(gi[:, n_hidden:2 * n_hidden] + gh[:, n_hidden:2 * n_hidden])
    new = np.tanh(gi[:, 2 * n_hidden:] + reset * gh[:, 2 * n_hidden:])
    h = (1.0 - update) * new + update * h
    return h, np.einsum("bi,i->b", h, model.head_weight) + model.head_bias


class NeuralDelayDetector(_PlantDetector):
    """GRU delay-attack detector trained on simulated attacks (``python -m agents.train_detector``).

    Statistic: the network's probability that the attack has started, in (0, 1); alarm when it is
    ``>= threshold``. The features are ``[e_t, y_t - ref, u_{t-1}]`` over the model's window, the lag
    differences ``|y_t - y_{t-d}|`` and the loop bank's ``log(1 + S_d)`` (module docstring); the model must
    have been trained for this plant (``2 n_y + n_u`` windowed features, ``n_y`` per lag difference, one per
    bank delay).

    Parameters
    ----------
    plant : the known plant (default the paper's car); its stationary Kalman filter gives ``e_t``.
    model : path of an ``.npz`` model file (default the class's shipped model: :data:`SHIPPED_MODEL` here,
        trained on the realistic family).
    threshold : alarm when the probability >= threshold, in (0, 1).
    ref : the operating point subtracted from ``y_t`` (default the model's, the car's 60 km/h).
    backend : "auto" or "numba" (the compiled GRU, :mod:`detectors.neural_numba`) or "numpy" (the readable
        reference, :func:`gru_step`).
    """

    version = 2  # 2: the compiled gates' exp vectorized (detectors.vector_math; ~1e-15 apart)
    shipped_models = (SHIPPED_MODEL,)

    alarm_on_low = False
    initial_statistic = 0.0

    def __init__(self, plant: LinearPlant | None = None, model: str | Path | None = None, threshold: float = 0.5,
                 ref: float | None = None, backend: str = "auto") -> None:
        plant = self._set_plant(cruise_control() if plant is None else plant)
        self.model_path = Path(self.shipped_models[0] if model is None else model)
        self.model = GRUModel.load(self.model_path)
        base = 2 * plant.n_y + plant.n_u
        expected = base + self.model.lag_differences * plant.n_y + self.model.loop_bank
        if (self.model.n_features, self.model.windowed) != (expected, base):
            raise ValueError(f"model {str(self.model_path)!r} takes {self.model.n_features} features "
                             f"({self.model.windowed} windowed), the plant gives {expected} ({base}): 2 n_y + n_u "
                             "windowed, then n_y per lag difference and one per loop-bank delay")
        check_training_plant(self.model.config, plant, self.model_path)
        #: "cusum" models give per-step evidence (a log likelihood ratio), summed by Page's CUSUM
        self.cusum = self.model.config.get("statistic", "posterior") == "cusum"
        #: the compiled GRU stops on the probability, which is the statistic of a posterior model only
        self.stops_early = backend != "numpy" and not self.cusum
        self.threshold = check_threshold(threshold, unit_interval=not self.cusum)
        self.ref = finite_float("ref", self.model.config.get("ref", PAPER_SPEED) if ref is None else ref)
        self._bank = loop_bank(plant, self.ref, self.model.loop_bank)
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.gru_backend = "numpy" if backend == "numpy" else "numba"
        self._set_backend("numpy", False)  # the filter and the clocks: the base class's numpy path
        self._filter = NominalInnovations(plant)
        m = self.model
        self._kernel_weights = (np.ascontiguousarray(m.weight_ih.T), np.ascontiguousarray(m.weight_hh.T),
                                m.bias_ih, m.bias_hh, m.head_weight, float(m.head_bias))

    def _allocate(self, n_runs):
        m = self.model
        self._filter.reset(n_runs)
        self._h = np.zeros((n_runs, m.hidden))
        self._sum = np.zeros(n_runs)
        self._recent = np.zeros((n_runs, m.window - 1, m.windowed))  # standardised windowed features, oldest first
        self._y_recent = np.zeros((n_runs, m.lag_differences, self.plant.n_y))  # y of the last D steps, newest first
        if self._bank is not None:
            self._bank.reset(n_runs)

    def _restart(self, runs, x0):
        self._filter.reset_runs(runs, x0)
        self._h[runs] = 0.0
        self._sum[runs] = 0.0
        self._recent[runs] = 0.0  # self._y_recent is refilled at the run's first step

    def _standardised(self, features: np.ndarray) -> np.ndarray:
        return (features - self.model.feature_mean) / self.model.feature_std

    def _update(self, u, y, t):
        m = self.model
        raw = _step_features(self._filter, u, y, t, self.ref)
        if m.lag_differences:
            self._y_recent[t == 0] = y[t == 0][:, None]  # y_{t-d} = y_0 before the first step
            differences = np.abs(y[:, None] - self._y_recent).reshape(y.shape[0], -1)
            self._y_recent = np.concatenate([y[:, None], self._y_recent[:, :-1]], axis=1)
            raw = np.concatenate([raw, differences], axis=1)
        if self._bank is not None:
            bank_step = self._bank.step if self.gru_backend == "numpy" else self._bank.step_compiled
            raw = np.concatenate([raw, np.log1p(bank_step(u, y, t))], axis=1)
        step = self._standardised(raw)
        history = np.concatenate([self._recent, step[:, None, :m.windowed]], axis=1)  # the window, oldest first
        self._recent = history[:, 1:]
        if self.gru_backend == "numpy":
            inputs = np.concatenate([history[:, ::-1].reshape(y.shape[0], -1), step[:, m.windowed:]], axis=1)
            self._h, logit = gru_step(m, self._h, inputs)
            return self._accumulate(expit(logit)[:, None])[:, 0]
        return self._accumulate(self._compiled(history, step[:, None, m.windowed:]))[:, 0]

    def _accumulate(self, probability: np.ndarray) -> np.ndarray:
        """The statistic of steps (n, T): the probability, or for a "cusum" model Page's CUSUM of the logits."""
        if not self.cusum:
            return probability
        evidence = np.log(probability) - np.log1p(-probability)
        statistic = np.empty_like(evidence)
        total = self._sum
        for k in range(evidence.shape[1]):
            total = np.maximum(total + evidence[:, k], 0.0)
            statistic[:, k] = total
        self._sum = total
        return statistic

    def _compiled(self, lagged: np.ndarray, current: np.ndarray, stop: Stop | None = None) -> np.ndarray:
        probability = np.empty(current.shape[:2])
        gru_steps(self._h, np.ascontiguousarray(lagged), np.ascontiguousarray(current), *self._kernel_weights,
                  probability, *stop_arguments(stop, *current.shape[:2]))
        return probability

    def run(self, u, y, x0=None, stop: Stop | None = None) -> DetectionResult:
        """Whole horizons at once (the compiled GRU runs over all steps in one call); the same numbers as
        streaming :meth:`update`. With ``stop`` (a posterior model), each run ends where its reader stops (its
        state then stays at the stop: call ``reset`` before streaming on)."""
        if not self.stops_early:
            stop = None
        if self.gru_backend == "numpy":
            return super().run(u, y, x0)
        m = self.model
        u, y = as_batch(u, y, n_u=self.plant.n_u, n_y=self.plant.n_y)
        self.reset(y.shape[0], x0)
        features = self._standardised(_raw_features(self._filter, u, y, self.ref, m.lag_differences, self._bank))
        lagged = np.concatenate([self._recent, features[:, :, :m.windowed]], axis=1)
        self._recent = lagged[:, lagged.shape[1] - (m.window - 1):].copy()
        before = _y_before(y, m.lag_differences)
        self._y_recent = before[:, before.shape[1] - m.lag_differences:][:, ::-1].copy()
        self._time = self._time + y.shape[1]
        statistic = self._accumulate(self._compiled(lagged, features[:, :, m.windowed:], stop))
        return DetectionResult(statistic, self.alarm_from(statistic))

    def __repr__(self) -> str:
        return f"NeuralDelayDetector(model={str(self.model_path)!r}, threshold={self.threshold})"


def stack_window(features: np.ndarray, window: int) -> np.ndarray:
    """Each step's features followed by those of the ``window - 1`` steps before it (zeros before the first
    step): (n, T, F) -> (n, T, F window), newest first."""
    n_runs, n_steps, n_features = features.shape
    stacked = np.zeros((n_runs, n_steps, n_features * window), dtype=features.dtype)
    for lag in range(min(window, n_steps)):
        stacked[:, lag:, lag * n_features:(lag + 1) * n_features] = features[:, :n_steps - lag]
    return stacked


def gru_inputs(features: np.ndarray, window: int, windowed: int) -> np.ndarray:
    """The GRU's input per step from standardised features (n, T, F): the first ``windowed`` features over
    the window (:func:`stack_window`), then the others of the current step."""
    return np.concatenate([stack_window(features[:, :, :windowed], window), features[:, :, windowed:]], axis=2)


def _y_before(y: np.ndarray, lags: int) -> np.ndarray:
    """``y`` (n, T, n_y) preceded by ``lags`` copies of ``y_0``."""
    return np.concatenate([np.repeat(y[:, :1], lags, axis=1), y], axis=1)


def lag_differences(y: np.ndarray, lags: int) -> np.ndarray:
    """``|y_t - y_{t-d}|`` for d = 1 ... ``lags`` (``y_{t-d} = y_0`` before the first step):
    (n, T, n_y) -> (n, T, n_y lags), d-major. Under a delay of d steps from the onset on, ``y_t`` repeats the
    state of ``y_{t-d}`` (fresh noise), so the d-th difference falls to the noise level."""
    n_runs, n_steps, n_y = y.shape
    before = _y_before(y, lags)
    differences = np.empty((n_runs, n_steps, n_y * lags))
    for d in range(1, lags + 1):
        differences[:, :, (d - 1) * n_y:d * n_y] = np.abs(y - before[:, lags - d:lags - d + n_steps])
    return differences


def check_training_plant(config: dict, plant: LinearPlant, model_path: Path) -> None:
    """Raise unless ``plant`` is the one the model was trained on: its config's ``"plant"`` (the repr of a
    :class:`~delay_env.plant.LinearPlant`) or, when the config names none, the paper's car (what the
    training commands simulate)."""
    trained = config.get("plant", repr(cruise_control()))
    if repr(plant) != trained:
        where = "the plant its config names" if "plant" in config else "the paper's car"
        raise ValueError(f"model {str(model_path)!r} was trained on {where}, not on this plant (n_x={plant.n_x}, "
                         f"n_y={plant.n_y}, n_u={plant.n_u}, dt={plant.dt}): a learned detector knows only its "
                         "training plant; retrain it on this one")


def _step_features(innovations: NominalInnovations, u, y, t, ref: float) -> np.ndarray:
    """The raw features ``[e_t, y_t - ref, u_{t-1}]`` of one step (n_runs, 2 n_y + n_u); advances the filter."""
    e = innovations.innovation(u, y, t)
    u_prev = np.zeros((t.size, innovations.plant.n_u)) if u is None else np.where((t > 0)[:, None], u, 0.0)
    return np.concatenate([e, y - ref, u_prev], axis=1)


def _features_over(innovations: NominalInnovations, u: np.ndarray, y: np.ndarray, ref: float) -> np.ndarray:
    """The raw features of whole runs ``u``, ``y`` (n_runs, T, dim) from a freshly reset filter."""
    u_prev = shift_inputs(u)
    n_runs, n_steps = y.shape[:2]
    features = np.empty((n_runs, n_steps, 2 * y.shape[2] + u.shape[2]))
    p = innovations.plant
    if (p.n_x, p.n_y, p.n_u) != (1, 1, 1) or n_steps == 0:
        for k in range(n_steps):
            features[:, k] = _step_features(innovations, u_prev[:, k] if k else None, y[:, k], np.full(n_runs, k),
                                            ref)
        return features
    # a scalar plant: step 0 here, the filter's recursion compiled (the same operations, the same numbers)
    features[:, 0] = _step_features(innovations, None, y[:, 0], np.zeros(n_runs, dtype=np.int64), ref)
    e = np.zeros((n_runs, n_steps))
    par = pack_params(a=float(p.A[0, 0]), b=float(p.B[0, 0]), c=float(p.C[0, 0]), k=float(innovations.kf.K[0, 0]))
    nominal_innovations(innovations.x[:, 0], u_prev[:, :, 0], y[:, :, 0], par, e)
    features[:, 1:, 0] = e[:, 1:]
    features[:, 1:, 1] = y[:, 1:, 0] - ref
    features[:, 1:, 2] = u_prev[:, 1:, 0]
    return features


def loop_bank(plant: LinearPlant, ref: float, max_delay: int) -> LoopBank | None:
    """The loop bank of the realistic family's driver (:class:`~delay_env.plant.HumanDriver` with its
    defaults, reference ``ref``) with delays 1 ... ``max_delay``; None for 0."""
    return LoopBank(plant, HumanDriver(ref=ref), max_delay) if max_delay else None


def _raw_features(innovations: NominalInnovations, u: np.ndarray, y: np.ndarray, ref: float, lags: int,
                  bank: LoopBank | None = None) -> np.ndarray:
    """:func:`_features_over`, then the ``lags`` lag differences and the loop bank's ``log(1 + S_d)``
    (the bank reset to ``y.shape[0]`` fresh runs)."""
    features = [_features_over(innovations, u, y, ref)]
    if lags:
        features.append(lag_differences(y, lags))
    if bank is not None:
        bank.reset(y.shape[0])
        features.append(np.log1p(bank.steps(shift_inputs(u), y, np.zeros(y.shape[0], dtype=np.int64))))
    return np.concatenate(features, axis=2) if len(features) > 1 else features[0]


def detector_features(plant: LinearPlant, u: np.ndarray, y: np.ndarray, ref: float = PAPER_SPEED,
                      lags: int = 0, bank: int = 0) -> np.ndarray:
    """The raw (unstandardised) features of runs ``u``, ``y`` (n_runs, T[, dim]): (n_runs, T, 2 n_y + n_u
    + lags n_y + bank), ``[e_t, y_t - ref, u_{t-1}]``, the ``lags`` lag differences (:func:`lag_differences`)
    and the ``log(1 + S_d)`` of a loop bank with delays 1 ... ``bank`` (:func:`loop_bank`), exactly those
    :class:`NeuralDelayDetector` computes step by step (used for training)."""
    u, y = as_batch(u, y, n_u=plant.n_u, n_y=plant.n_y)
    innovations = NominalInnovations(plant)
    innovations.reset(y.shape[0])
    innovations.reset_runs(np.arange(y.shape[0]), None)
    return _raw_features(innovations, u, y, ref, lags, loop_bank(plant, ref, bank))
