"""Detection metrics of Sec. II-B: detection time, ADD (Def. 2), PFA (Def. 3), with Monte Carlo errors.

Conventions: ``tau`` is the first alarm step of a run; a run without alarm in the horizon is *censored*
(``tau = n_steps``, flagged, counted and reported -- never dropped). ``onset`` is ``t*`` per run
(``n_steps`` if never attacked). Times in seconds are steps times ``dt``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import scipy.stats

from delay_env.validation import integer, positive_float, probability

#: Version of the metrics' numbers (keys the cached results that hold metrics; bump it when one changes).
METRICS_VERSION = 1
#: ADD is flagged as a lower bound when more than this share of the attacked runs is censored.
CENSORED_FLAG = 0.05


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (``(nan, nan)`` when ``n == 0``)."""
    confidence = probability("confidence", confidence, low_open=True, high_open=True)
    if n == 0:
        return float("nan"), float("nan")
    z = float(scipy.stats.norm.isf((1 - confidence) / 2))
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact end points (no rounding residue)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return float(low), float(high)


def first_alarm(alarm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(tau, censored)`` per run from a (n_runs, n_steps) bool alarm array."""
    alarm = np.asarray(alarm)
    if alarm.ndim != 2 or alarm.dtype != bool:
        raise ValueError(f"alarm must be a (n_runs, n_steps) bool array, got {alarm.dtype} {alarm.shape}")
    fired = np.asarray(alarm.any(axis=1))
    tau = np.where(fired, alarm.argmax(axis=1), alarm.shape[1])
    return tau, ~fired


def mean_se(values) -> tuple[float, float]:
    """Mean and its standard error (NaN when undefined)."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return float("nan"), float("nan")
    se = float(values.std(ddof=1) / np.sqrt(values.size)) if values.size > 1 else float("nan")
    return float(values.mean()), se


@dataclass(frozen=True)
class DetectionMetrics:
    """Summary of one detector on one scenario (all times in seconds).

    Attributes
    ----------
    n_runs, n_attacked : runs, and runs with an onset inside the horizon.
    pfa, pfa_low, pfa_high : Def. 3 per episode, ``P(tau < t*)``, with its Wilson 95 % interval.
    add, add_se : Def. 2, ``E[max(0, tau - t*)]`` over the attacked runs (false alarms count 0), a censored
        run counted at the horizon: the restricted mean, a lower bound of the true ADD when runs are censored.
    add_is_lower_bound : more than 5 % of the attacked runs are censored (read ``add`` as ``>=``).
    conditional_add, conditional_add_se : ``E[tau - t* | tau >= t*]``, the delay of true detections.
    n_censored : attacked runs with no alarm in the horizon (counted at the horizon in ADD, reported here).
    detection_rate : share of attacked runs with an alarm at or after the onset within the horizon.
    false_alarm_rate_per_step : share of pre-onset steps whose alarm is on (every alarm step counts).
    arl_per_step : ``dt / false_alarm_rate_per_step``, mean time between false alarms (the per-step
        reading of the paper's ``ARL = 1/PFA * steps/s``).
    arl_per_episode : ``dt / pfa``, the literal formula with the per-episode PFA.
    arl, arl_low, arl_high : mean time to the first false alarm, ``exposure / false alarms``
        (:func:`arl_exposure`), with its exact 95 % interval.
    """

    n_runs: int
    n_attacked: int
    pfa: float
    pfa_low: float
    pfa_high: float
    add: float
    add_se: float
    add_is_lower_bound: bool
    conditional_add: float
    conditional_add_se: float
    n_censored: int
    detection_rate: float
    false_alarm_rate_per_step: float
    arl_per_step: float
    arl_per_episode: float
    arl: float
    arl_low: float
    arl_high: float

    def as_dict(self) -> dict:
        return asdict(self)


def evaluate(alarm: np.ndarray, onset: np.ndarray, dt: float, *, horizon: int | None = None,
             observed: np.ndarray | None = None, counted_from: int = 0) -> DetectionMetrics:
    """Metrics of an alarm array (n_runs, n_steps) against the onsets (n_runs,), steps of ``dt`` seconds.

    ``horizon`` is the simulated horizon (default ``n_steps``; an onset at or beyond it means "not
    attacked"). ``observed`` (n_runs,) is how many steps of each run were simulated when a run was stopped
    early after its first alarm; unobserved steps count neither as alarms nor in the per-step rate.
    ``counted_from`` is a burn-in: alarms before this step are ignored and those steps are left out of the
    per-step rate.
    """
    dt = positive_float("dt", dt)
    alarm = np.asarray(alarm)
    if counted_from > 0:
        alarm = alarm & (np.arange(alarm.shape[1]) >= counted_from)[None, :]
    tau, censored = first_alarm(alarm)
    n_runs, n_steps = alarm.shape
    horizon = n_steps if horizon is None else horizon
    observed = np.full(n_runs, n_steps) if observed is None else np.asarray(observed)
    if np.any(censored & (observed < horizon)):
        raise ValueError("a run without alarm must be observed over the whole horizon")
    tau = np.where(censored, horizon, tau)
    onset = np.asarray(onset)
    if onset.shape != (n_runs,) or not np.issubdtype(onset.dtype, np.integer) or onset.min(initial=0) < 0:
        raise ValueError(f"onset must be ({n_runs},) non-negative integers, got {onset.dtype} {onset.shape}")
    false = false_alarms(tau, onset, horizon)
    attacked = onset < horizon
    add, add_se = restricted_add(tau, onset, horizon, dt)
    n_censored = int(censored_runs(tau, onset, horizon).sum())
    cond, cond_se = true_detection_delay(tau, onset, horizon, dt)
    steps = np.arange(n_steps)[None, :]
    before = (steps < np.minimum(onset, observed)[:, None]) & (steps >= counted_from)
    pre_steps = int(before.sum())
    rate = float(alarm[before].sum() / pre_steps) if pre_steps else float("nan")
    pfa = float(false.mean())
    low, high = wilson_interval(int(false.sum()), n_runs)
    n_attacked = int(attacked.sum())
    arl, arl_low, arl_high = arl_exposure(tau, onset, horizon, dt, start=counted_from)
    return DetectionMetrics(
        n_runs=n_runs,
        n_attacked=n_attacked,
        pfa=pfa,
        pfa_low=low,
        pfa_high=high,
        add=add,
        add_se=add_se,
        add_is_lower_bound=bool(n_censored > CENSORED_FLAG * n_attacked),
        conditional_add=cond,
        conditional_add_se=cond_se,
        n_censored=n_censored,
        detection_rate=float(detections(tau, onset, horizon).sum() / n_attacked) if n_attacked else float("nan"),
        false_alarm_rate_per_step=rate,
        arl_per_step=dt / rate if rate > 0 else float("inf"),
        arl_per_episode=dt / pfa if pfa > 0 else float("inf"),
        arl=arl,
        arl_low=arl_low,
        arl_high=arl_high,
    )


# ---------------------------------------------------------------------------------------------------------
# Pure functions of first alarms, onsets and the horizon (the leaderboard's metrics). ``tau`` is the first
# alarm step per run (``>= horizon``: no alarm within the horizon), ``onset`` the attack onset (``>= horizon``:
# not attacked within the horizon). Alarms at or after the horizon count as no alarm.

def false_alarms(tau: np.ndarray, onset: np.ndarray, horizon: int) -> np.ndarray:
    """Runs whose first alarm came before the onset and within the horizon (Def. 3's event)."""
    return np.asarray(tau) < np.minimum(onset, horizon)


def detections(tau: np.ndarray, onset: np.ndarray, horizon: int) -> np.ndarray:
    """Attacked runs whose first alarm came at or after the onset and within the horizon."""
    tau, onset = np.asarray(tau), np.asarray(onset)
    return (onset < horizon) & (tau >= onset) & (tau < horizon)


def censored_runs(tau: np.ndarray, onset: np.ndarray, horizon: int) -> np.ndarray:
    """Attacked runs without any alarm within the horizon."""
    return (np.asarray(onset) < horizon) & (np.asarray(tau) >= horizon)


def restricted_add(tau: np.ndarray, onset: np.ndarray, horizon: int, dt: float) -> tuple[float, float]:
    """ADD (Def. 2, ``E[max(0, tau - t*)]``) over the attacked runs, a censored run counted at the horizon:
    the restricted mean, a lower bound of the true ADD when runs are censored. Returns ``(mean, se)`` in s."""
    tau, onset = np.asarray(tau), np.asarray(onset)
    attacked = onset < horizon
    delay = np.maximum(0, np.minimum(tau, horizon) - onset)[attacked] * dt
    return mean_se(delay)


def true_detection_delay(tau: np.ndarray, onset: np.ndarray, horizon: int, dt: float) -> tuple[float, float]:
    """``E[tau - t* | detected]``, the delay of true detections only, ``(mean, se)`` in s."""
    hit = detections(tau, onset, horizon)
    return mean_se((np.asarray(tau) - np.asarray(onset))[hit] * dt)


def arl_exposure(tau: np.ndarray, onset: np.ndarray, horizon: int, dt: float,
                 confidence: float = 0.95, start: int = 0) -> tuple[float, float, float]:
    """Mean time to the first false alarm, ``exposure / first false alarms``, with an exact interval.

    Exposure is the monitored time before the onset up to the first alarm, ``sum min(tau, t*, horizon)``
    (from step ``start`` on, a burn-in whose alarms are ignored);
    under a constant false-alarm hazard this is the maximum-likelihood mean and the interval is the
    chi-square one of an exponential mean (upper end inf without false alarms). Returns ``(arl, low, high)``
    in seconds (NaN when there is no exposure).
    """
    tau, onset = np.asarray(tau), np.asarray(onset)
    exposure = float(np.maximum(np.minimum(np.minimum(tau, onset), horizon) - start, 0).sum()) * dt
    k = int(false_alarms(tau, onset, horizon).sum())
    if exposure <= 0:
        return float("nan"), float("nan"), float("nan")
    alpha = 1 - confidence
    low = 2 * exposure / float(scipy.stats.chi2.ppf(1 - alpha / 2, 2 * k + 2))
    high = 2 * exposure / float(scipy.stats.chi2.ppf(alpha / 2, 2 * k)) if k else float("inf")
    return (exposure / k if k else float("inf")), low, high


def binned_rates(events: np.ndarray, values: dict[str, np.ndarray], ranges: dict[str, tuple[float, float]],
                 bins: int = 3, confidence: float = 0.95) -> list[dict]:
    """The rate of ``events`` (bool per run, e.g. :func:`false_alarms`) in equal-width bins of each drawn
    parameter's range: per parameter and bin ``{"parameter", "bin", "low", "high", "runs", "rate", "rate_low",
    "rate_high"}`` (Wilson interval at ``confidence`` per bin; empty bins are left out). With values drawn
    uniformly from ``ranges`` the equal-width bins are terciles for ``bins = 3``; the top bin includes its
    upper end."""
    events = np.asarray(events, dtype=bool)
    integer("bins", bins, minimum=1)
    out = []
    for name, (low, high) in ranges.items():
        value = np.asarray(values[name], dtype=float)
        if value.shape != events.shape:
            raise ValueError(f"values[{name!r}] has shape {value.shape}, the events {events.shape}")
        edges = np.linspace(low, high, bins + 1)
        which = np.clip(np.searchsorted(edges, value, side="right") - 1, 0, bins - 1)
        for k in range(bins):
            inside = which == k
            n, hits = int(inside.sum()), int(events[inside].sum())
            if n:
                rate_low, rate_high = wilson_interval(hits, n, confidence)
                out.append({"parameter": name, "bin": k, "low": float(edges[k]), "high": float(edges[k + 1]),
                            "runs": n, "rate": hits / n, "rate_low": rate_low, "rate_high": rate_high})
    return out
