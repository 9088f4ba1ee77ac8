"""Compiled kernels of the baseline and sentinel detectors for scalar plants (n_x = n_y = n_u = 1).

Same algorithms as the numpy references in :mod:`detectors.baselines` and :mod:`detectors.sentinels`
(tested equal to them). One step of one run is :func:`_simple_step` (CHI2, CUSUM, INPUT, REPEAT), :func:`_mht`
or :func:`_shifted_bank` (SHIRYAEV, GLR), by the detector ``kind``; the parallel batch kernel and the
streaming kernels of that family all call it, so batch and streaming give the same numbers bit for bit.

Every run has its own clock ``t`` and a state row whose layout depends on the kind (``L = N + 1``):

=========  ==========================================================================================
kind       row
=========  ==========================================================================================
CHI2       ``[x, nis_0 ... nis_{W-1}]``: nominal estimate, ring of the last W NIS values
CUSUM      ``[x, g]``
MHT        ``[xhat ring (L), u ring (L)]``: the nominal filter's last L filtered estimates and inputs
SHIRYAEV   ``[x_0 ... x_N, u ring (L), log o_1 ... log o_N]``: per-delay filters, inputs, log odds
GLR        ``[x_0 ... x_N, u ring (L), g_1 ... g_N]``: per-delay filters, inputs, CUSUMs
INPUT      ``[y_{t-1}]``
REPEAT     ``[ring of the last W delivered y]``
=========  ==========================================================================================

Slot 0 of a filter detector's row holds ``x_0`` before a run's first step (NaN: initialise from
``y_0 / C``); the kernel initialises the rest of the row at ``t = 0``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

CHI2, CUSUM, MHT, SHIRYAEV, GLR, INPUT, REPEAT = range(7)
#: Kinds whose row starts with an initial state estimate (slot 0).
TAKES_X0 = (CHI2, CUSUM, MHT, SHIRYAEV, GLR)

# Layout of the parameter vector: the stationary filter, then per-kind parameters.
A, B, C, K, S_INV, P5, P6, P7 = range(8)
N_PARAMS = 8

#: From this many runs on, streaming updates use threads.
PARALLEL_RUNS = 256


def pack_params(a=0.0, b=0.0, c=1.0, k=0.0, s_inv=0.0, p5=0.0, p6=0.0, p7=0.0) -> np.ndarray:
    """Parameter vector: filter ``a, b, c, k, s_inv`` and the kind's ``p5, p6, p7``:
    CUSUM ``p5 = n_y + drift``; MHT ``p5 = log((1 - pi0) / (N pi0))``; SHIRYAEV ``p5 = log(rho / N)``,
    ``p6 = log(1 - rho)``; INPUT ``p5 = ref``, ``p6 = gain``, ``p7 = u_max``."""
    return np.array([a, b, c, k, s_inv, p5, p6, p7], dtype=float)


def state_width(kind: int, n: int) -> int:
    """Row length for ``kind``; ``n`` is the window W (CHI2, REPEAT) or the largest delay N."""
    if kind == CHI2:
        return 1 + n
    if kind == CUSUM:
        return 2
    if kind == MHT:
        return 2 * (n + 1)
    if kind in (SHIRYAEV, GLR):
        return 3 * n + 2
    if kind == INPUT:
        return 1
    if kind == REPEAT:
        return n
    raise ValueError(f"unknown kernel kind {kind}")


@njit(cache=True, inline="always")
def _x0(row, y, c):
    return y / c if row[0] != row[0] else row[0]


@njit(cache=True, inline="always")
def _nominal_innovation(row, u, y, par):
    """One step after t = 0 of the stationary nominal filter in ``row[0]``: its innovation of ``y``."""
    pred = par[A] * row[0] + par[B] * u
    e = y - par[C] * pred
    row[0] = pred + par[K] * e
    return e


@njit(cache=True, inline="always")
def _nominal_nis(row, t, u, y, par):
    """Stationary nominal filter in ``row[0]``; the NIS of ``y`` (0 at t = 0, where it initialises)."""
    if t == 0:
        row[0] = _x0(row, y, par[C])
        return 0.0
    e = _nominal_innovation(row, u, y, par)
    return e * e * par[S_INV]


@njit(cache=True)
def nominal_innovations(x, u_prev, y, par, out):  # pragma: no cover - compiled
    """The nominal filter's innovations of whole runs (n, T) from step 1 on into ``out``, ``x`` (n,) each
    run's estimate after step 0, updated in place (the GRU's features)."""
    row = np.empty(1)
    for r in range(y.shape[0]):
        row[0] = x[r]
        for k in range(1, y.shape[1]):
            out[r, k] = _nominal_innovation(row, u_prev[r, k], y[r, k], par)
        x[r] = row[0]


@njit(cache=True, inline="always")
def _logaddexp(a, b):
    if a > b:
        return a + np.log1p(np.exp(b - a))
    return b + np.log1p(np.exp(a - b))


@njit(cache=True, inline="always")
def _bank_tail(row, j, llr, tail, par, first, m, s, nan):
    """Fold delay d's log-likelihood ratio into its tail ``row[j]`` (SHIRYAEV: log odds, GLR: CUSUM) and the
    running statistic over the delays: SHIRYAEV the log-sum-exp ``(m, s)`` (``first``: d = 1 starts it), GLR
    the maximum ``m`` (``nan`` once a CUSUM is NaN). Returns ``(m, s, nan)``."""
    if tail == SHIRYAEV:
        v = _logaddexp(row[j], par[P5]) - par[P6] + llr
        row[j] = v
        if first:
            return v, 1.0, nan
        if v > m:
            return v, s * np.exp(m - v) + 1.0, nan
        return m, s + np.exp(v - m), nan
    g = row[j] + llr
    if g < 0.0:
        g = 0.0
    row[j] = g
    return (g if g > m else m), s, nan or g != g


@njit(cache=True, inline="always")
def _bank_statistic(tail, m, s, nan):
    """The bank's statistic from :func:`_bank_tail`'s running values."""
    if tail == SHIRYAEV:
        return np.exp(-_logaddexp(0.0, m + np.log(s)))  # 1 / (1 + sum_d o_d)
    return np.nan if nan else m


@njit(cache=True, inline="always")
def _shifted_bank(row, t, u, y, par, n, tail):
    """Advance the per-delay filters (filter d reads y_t as the measurement of x_{t-d}, input u_{t-d-1})
    and apply ``tail`` (SHIRYAEV: log odds, GLR: CUSUMs) to the log-likelihood ratios; the statistic."""
    L = n + 1
    ub, sb = L, 2 * L
    if t == 0:
        x0 = _x0(row, y, par[C])
        for d in range(L):
            row[d] = x0
        for d in range(n):
            row[sb + d] = -np.inf if tail == SHIRYAEV else 0.0
        return 1.0 if tail == SHIRYAEV else 0.0
    row[ub + (t - 1) % L] = u
    a, b, c, k, s_inv = par[A], par[B], par[C], par[K], par[S_INV]
    q0 = 0.0
    m = -np.inf  # SHIRYAEV: running log-sum-exp of the log odds (m, s); GLR: running max (m)
    s = 0.0
    nan = False
    for d in range(L):
        llr = 0.0
        if t >= d + 1:
            pred = a * row[d] + b * row[ub + (t - d - 1) % L]
            e = y - c * pred
            row[d] = pred + k * e
            q = e * e * s_inv
            if d == 0:  # always updated at t >= 1
                q0 = q
                continue
            llr = -0.5 * (q - q0)
        m, s, nan = _bank_tail(row, sb + d - 1, llr, tail, par, d == 1, m, s, nan)
    return _bank_statistic(tail, m, s, nan)


@njit(cache=True, inline="always")
def _mht(row, t, u, y, par, n):
    """Korkmaz-type test: every hypothesis restarts from the nominal filter; P(no delay) of this step."""
    L = n + 1
    ub = L
    if t == 0:
        row[0] = _x0(row, y, par[C])
        return np.exp(-_logaddexp(0.0, par[P5] + np.log(n)))  # all hypotheses neutral: pi0
    row[ub + (t - 1) % L] = u
    a, b, c, k, s_inv = par[A], par[B], par[C], par[K], par[S_INV]
    slot = (t - 1) % L
    pred0 = a * row[slot] + b * u
    e0 = y - c * pred0
    q0 = e0 * e0 * s_inv
    m = 0.0
    s = 0.0
    for d in range(1, L):
        llr = 0.0
        if t >= d + 1:
            slot = (t - d - 1) % L
            e = y - c * (a * row[slot] + b * row[ub + slot])
            llr = -0.5 * (e * e * s_inv - q0)
        if d == 1:
            m = llr
            s = 1.0
        elif llr > m:
            s = s * np.exp(m - llr) + 1.0
            m = llr
        else:
            s += np.exp(llr - m)
    row[t % L] = pred0 + k * e0  # overwrites xhat_{t-L}, read above
    return np.exp(-_logaddexp(0.0, par[P5] + m + np.log(s)))


@njit(cache=True, inline="always")
def _simple_step(kind, row, t, u, y, par, n):
    """CHI2, CUSUM, INPUT or REPEAT: one step of one run; consumes ``u = u_{t-1}`` (unused at t = 0) and
    ``y = y_t``; the statistic."""
    if kind == CHI2:
        nis = _nominal_nis(row, t, u, y, par)
        if t == 0:
            for i in range(n):
                row[1 + i] = 0.0
        row[1 + t % n] = nis
        total = 0.0
        for i in range(n):
            total += row[1 + i]
        return total
    if kind == CUSUM:
        nis = _nominal_nis(row, t, u, y, par)
        if t == 0:
            row[1] = 0.0
            return 0.0
        g = row[1] + nis - par[P5]
        if g < 0.0:
            g = 0.0
        row[1] = g
        return g
    if kind == INPUT:
        stat = 0.0
        if t > 0 and abs(u) < par[P7]:
            stat = abs(par[P5] - u / par[P6] - row[0])
        row[0] = y
        return stat
    # REPEAT
    stat = 0.0
    for i in range(min(t, n)):
        if row[i] == y:
            stat = 1.0
    row[t % n] = y
    return stat


# One batch kernel and two streaming kernels per family of kinds: a detector compiles only its own family's
# code (the shifted bank and MHT cost most of the compile time of one kernel for every kind).

@njit(cache=True, parallel=True)
def _batch_simple(kind, state, t_runs, u_prev, y, par, n, out):
    for r in prange(y.shape[0]):
        row, t0 = state[r], t_runs[r]
        for k in range(y.shape[1]):
            out[r, k] = _simple_step(kind, row, t0 + k, u_prev[r, k], y[r, k], par, n)
        t_runs[r] = t0 + y.shape[1]


@njit(cache=True)
def _stream_simple(kind, state, t_runs, u_prev, y, par, n, out):
    for r in range(y.shape[0]):
        out[r] = _simple_step(kind, state[r], t_runs[r], u_prev[r], y[r], par, n)
        t_runs[r] += 1


@njit(cache=True, parallel=True)
def _stream_parallel_simple(kind, state, t_runs, u_prev, y, par, n, out):
    for r in prange(y.shape[0]):
        out[r] = _simple_step(kind, state[r], t_runs[r], u_prev[r], y[r], par, n)
        t_runs[r] += 1


@njit(cache=True, parallel=True)
def _batch_mht(kind, state, t_runs, u_prev, y, par, n, out):
    for r in prange(y.shape[0]):
        row, t0 = state[r], t_runs[r]
        for k in range(y.shape[1]):
            out[r, k] = _mht(row, t0 + k, u_prev[r, k], y[r, k], par, n)
        t_runs[r] = t0 + y.shape[1]


@njit(cache=True)
def _stream_mht(kind, state, t_runs, u_prev, y, par, n, out):
    for r in range(y.shape[0]):
        out[r] = _mht(state[r], t_runs[r], u_prev[r], y[r], par, n)
        t_runs[r] += 1


@njit(cache=True, parallel=True)
def _stream_parallel_mht(kind, state, t_runs, u_prev, y, par, n, out):
    for r in prange(y.shape[0]):
        out[r] = _mht(state[r], t_runs[r], u_prev[r], y[r], par, n)
        t_runs[r] += 1


@njit(cache=True, parallel=True)
def _batch_bank(kind, state, t_runs, u_prev, y, par, n, out):
    for r in prange(y.shape[0]):
        row, t0 = state[r], t_runs[r]
        for k in range(y.shape[1]):
            out[r, k] = _shifted_bank(row, t0 + k, u_prev[r, k], y[r, k], par, n, kind)
        t_runs[r] = t0 + y.shape[1]


@njit(cache=True)
def _stream_bank(kind, state, t_runs, u_prev, y, par, n, out):
    for r in range(y.shape[0]):
        out[r] = _shifted_bank(state[r], t_runs[r], u_prev[r], y[r], par, n, kind)
        t_runs[r] += 1


@njit(cache=True, parallel=True)
def _stream_parallel_bank(kind, state, t_runs, u_prev, y, par, n, out):
    for r in prange(y.shape[0]):
        out[r] = _shifted_bank(state[r], t_runs[r], u_prev[r], y[r], par, n, kind)
        t_runs[r] += 1


_KERNELS = {CHI2: (_batch_simple, _stream_simple, _stream_parallel_simple),
            MHT: (_batch_mht, _stream_mht, _stream_parallel_mht),
            SHIRYAEV: (_batch_bank, _stream_bank, _stream_parallel_bank)}
_KERNELS.update({CUSUM: _KERNELS[CHI2], INPUT: _KERNELS[CHI2], REPEAT: _KERNELS[CHI2], GLR: _KERNELS[SHIRYAEV]})


def run_batch(kind, state, t_runs, u_prev, y, par, n, out) -> None:
    """Advance every run over ``y.shape[1]`` steps from its own clock ``t_runs[r]`` (advanced in place);
    ``u_prev[r, k]`` is the input applied before ``y[r, k]``. Inputs must be finite (checked by the caller)."""
    _KERNELS[kind][0](kind, state, t_runs, u_prev, y, par, n, out)


def run_stream(kind, state, t_runs, u_prev, y, par, n, out) -> None:
    """One streaming step for every run (inputs checked by the caller)."""
    _KERNELS[kind][1](kind, state, t_runs, u_prev, y, par, n, out)


def run_stream_parallel(kind, state, t_runs, u_prev, y, par, n, out) -> None:
    """:func:`run_stream` with the runs spread over threads (for many runs; same numbers)."""
    _KERNELS[kind][2](kind, state, t_runs, u_prev, y, par, n, out)
