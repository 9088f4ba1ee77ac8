"""Sentinel detectors: CHEATS that exploit artefacts of a simulation, never real detectors.

A benchmark number must measure the detector, not the simulation (``docs/design.md``, benchmark
validity). These two "detectors" use no dynamics at all; each reads the answer off a property of the
paper's literal simulation that no real deployment offers:

- :class:`InputInversionSentinel`: the paper's driver is ``u_t = clip(ref - y_true_t, +-u_max)`` with gain
  1 and no noise, so ``ref - u_{t-1} / gain`` *is* the undelayed measurement of the previous step whenever
  ``u`` is not saturated; comparing it with what was delivered one step earlier exposes any delay.
- :class:`ExactRepeatSentinel`: a delay re-sends earlier samples bit for bit (the measurement noise is drawn
  before the channel), so a delivered value equal to one of the recent deliveries reveals the onset.

On a family with these artefacts (``delay_env.simulate`` with the :class:`~delay_env.ProportionalController`
and any step delay) they detect every attack within 0.1 s without false alarms; on a family without them
they must lose. They are reference rows of the leaderboard, labelled as cheats.
"""

from __future__ import annotations

import numpy as np

from delay_env.plant import PAPER_SPEED, PAPER_U_MAX, LinearPlant
from delay_env.validation import finite_float, integer, positive_float
from detectors import baselines_numba as nb
from detectors.baselines import _BaselineDetector, _check_plant


class _Sentinel(_BaselineDetector):
    """Sentinels need no plant model; ``plant`` (optional) only sets the dimensions (default scalar)."""

    alarm_on_low = False

    def _set_dims(self, plant, backend: str) -> None:
        self.plant = None if plant is None else _check_plant(plant)
        if self.plant is not None:
            self._n_x, self._n_u, self._n_y = self.plant.n_x, self.plant.n_u, self.plant.n_y
        self._set_backend(backend, self._n_u == self._n_y == 1)

    def _restart(self, runs, x0):
        pass  # x0 is validated and ignored: sentinels keep no state estimate


class InputInversionSentinel(_Sentinel):
    """CHEAT: recovers the undelayed measurement by inverting the paper's driver; not a real detector.

    With ``u_{t-1} = clip(gain (ref - y_true_{t-1}), -u_max, u_max)``, an unsaturated input gives
    ``ref - u_{t-1} / gain = y_true_{t-1}`` exactly; the statistic compares it with the measurement
    delivered one step earlier:

        s_t = max_i |ref - u_{t-1,i} / gain - y_{t-1,i}|   over the components with |u_{t-1,i}| < u_max,

    ``s_t = 0`` at ``t = 0`` and where every component is saturated (a saturated input carries no
    information). Alarm when ``s_t >= threshold``. Without attack ``s_t`` is 0 up to rounding (exactly 0
    for the paper's car); a delay d >= 1 from step ``t*`` makes ``s_{t*+1} = |y_true_{t*} - y_true_{t*-d}|``,
    of the order of the process noise. A driver with perception noise or a reaction lag breaks it.

    Parameters
    ----------
    plant : optional; only sets the dimensions (needs ``n_u == n_y``); default a scalar plant.
    ref : the driver's reference (paper: 60 km/h).
    gain : the driver's proportional gain, nonzero (paper: 1).
    u_max : the driver's saturation level, > 0 (paper: 5).
    threshold : alarm level, > 0, absolute in units of y (default 1e-6: far above rounding, far below noise).
    backend : "auto" (compiled for scalar signals, else numpy), "numba" or "numpy" (the readable reference).
    """

    version = 1

    def __init__(self, plant: LinearPlant | None = None, ref: float = PAPER_SPEED, gain: float = 1.0,
                 u_max: float = PAPER_U_MAX, threshold: float = 1e-6, backend: str = "auto") -> None:
        self._set_dims(plant, backend)
        if self._n_u != self._n_y:
            raise ValueError(f"plant must have n_u == n_y to invert the driver, got n_u={self._n_u}, n_y={self._n_y}")
        self.ref = finite_float("ref", ref)
        self.gain = finite_float("gain", gain)
        if self.gain == 0.0:
            raise ValueError("gain must be nonzero, got 0.0")
        self.u_max = positive_float("u_max", u_max)
        self.threshold = positive_float("threshold", threshold)
        self._kind = nb.INPUT
        self._par = nb.pack_params(p5=self.ref, p6=self.gain, p7=self.u_max)

    def _allocate(self, n_runs):
        self._y_prev = np.zeros((n_runs, self._n_y))

    def _update(self, u, y, t):
        statistic = np.zeros(t.size)
        if u is not None:
            informative = np.abs(u) < self.u_max
            gap = np.where(informative, np.abs(self.ref - u / self.gain - self._y_prev), 0.0)
            statistic = np.where(t > 0, gap.max(axis=1), 0.0)
        self._y_prev = y.copy()
        return statistic


class ExactRepeatSentinel(_Sentinel):
    """CHEAT: alarms on a delivered value equal to a recent delivery (a re-sent sample); not a real detector.

        s_t = 1 if y_t == y_{t-k} (every component) for some k = 1 ... min(t, window), else 0.

    Alarm when ``s_t >= threshold``. Continuous noise never repeats a value bit for bit, so without attack
    ``s_t = 0``; a delay d <= window from step ``t*`` re-delivers ``y_{t*} = y_{t*-d}``: ``s_{t*} = 1``.
    Measurement noise drawn after the channel breaks it. Ignores ``u_prev`` (it may be None).

    Parameters
    ----------
    plant : optional; only sets the dimensions; default a scalar plant.
    window : number of earlier deliveries compared, >= 1 (default 30: beyond the suite's largest delay,
        20 steps).
    threshold : alarm level, > 0 (default 0.5: alarm on any repeat).
    backend : "auto" (compiled for scalar signals, else numpy), "numba" or "numpy" (the readable reference).
    """

    version = 1

    _uses_input = False

    def __init__(self, plant: LinearPlant | None = None, window: int = 30, threshold: float = 0.5,
                 backend: str = "auto") -> None:
        self._set_dims(plant, backend)
        self.window = integer("window", window, minimum=1)
        self.threshold = positive_float("threshold", threshold)
        self._kind, self._n = nb.REPEAT, self.window
        self._par = nb.pack_params()

    def _allocate(self, n_runs):
        self._ring = np.zeros((n_runs, self.window, self._n_y))

    def _update(self, u, y, t):
        valid = np.arange(self.window)[None, :] < t[:, None]  # slots written since the run's start
        repeat = (self._ring == y[:, None, :]).all(axis=2) & valid
        self._ring[np.arange(t.size), t % self.window] = y
        return repeat.any(axis=1).astype(float)


__all__ = ["ExactRepeatSentinel", "InputInversionSentinel"]
