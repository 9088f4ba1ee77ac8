"""Compiled kernels of the baseline detectors (chi-square, CUSUM, MHT, Shiryaev, GLR) for small vector plants
(n_x <= 6, n_y <= 4, n_u <= 4); scalar plants have their own kernels (:mod:`detectors.baselines_numba`).

Same algorithms as the numpy references in :mod:`detectors.baselines` (tested equal to them). One step of
one run is :func:`_nominal_step` (CHI2, CUSUM), :func:`_mht` or :func:`_shifted_bank` (SHIRYAEV, GLR), by the
detector ``kind`` (the constants of :mod:`detectors.baselines_numba`); the parallel batch kernel and the
streaming kernel of that family both call it, so batch and streaming give the same numbers bit for bit.

Per-run state rows (``L = N + 1``; vectors stored one after the other):

=========  ==========================================================================================
kind       row
=========  ==========================================================================================
CHI2       ``[x (n_x), nis ring (W)]``
CUSUM      ``[x (n_x), g]``
MHT        ``[xhat ring (L n_x), u ring (L n_u)]``: the nominal filter's last L filtered estimates and inputs
SHIRYAEV   ``[x_0 ... x_N (L n_x), u ring (L n_u), log o_1 ... log o_N]``
GLR        ``[x_0 ... x_N (L n_x), u ring (L n_u), g_1 ... g_N]``
=========  ==========================================================================================

The first ``n_x`` slots hold ``x_0`` before a run's first step (NaN: initialise from ``y_0``, least squares
``pinv(C) y_0``). The plant's matrices travel as arrays; the dimensions are read from them.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from detectors.baselines_numba import CHI2, CUSUM, GLR, MHT, P5, SHIRYAEV, _bank_statistic, _bank_tail, _logaddexp

#: Kinds this module serves.
KINDS = (CHI2, CUSUM, MHT, SHIRYAEV, GLR)
#: Largest dimensions the kernels serve (the scratch sizes).
MAX_X, MAX_Y, MAX_U = 6, 4, 4


def fits(n_x: int, n_y: int, n_u: int) -> bool:
    """Whether the kernels serve these dimensions."""
    return n_x <= MAX_X and n_y <= MAX_Y and n_u <= MAX_U


def state_width(kind: int, n: int, n_x: int, n_u: int) -> int:
    """Row length for ``kind``; ``n`` is the window W (CHI2) or the largest delay N."""
    L = n + 1
    if kind == CHI2:
        return n_x + n
    if kind == CUSUM:
        return n_x + 1
    if kind == MHT:
        return L * (n_x + n_u)
    if kind in (SHIRYAEV, GLR):
        return L * (n_x + n_u) + n
    raise ValueError(f"kernel kind {kind} has no vector kernel")


@njit(cache=True, inline="always")
def _init_x0(row, at, y, C_pinv):
    """Slots ``at ... at + n_x``: the given x_0, or least squares from y_0 where slot ``at`` is NaN."""
    if row[at] != row[at]:
        for a in range(C_pinv.shape[0]):
            v = 0.0
            for b in range(C_pinv.shape[1]):
                v += C_pinv[a, b] * y[b]
            row[at + a] = v


@njit(cache=True, inline="always")
def _predict(row, x_at, u_row, u_at, A, B, pred):
    """``pred = A x + B u`` for ``x = row[x_at:]`` and ``u = u_row[u_at:]``."""
    n_x, n_u = B.shape[0], B.shape[1]
    for a in range(n_x):
        v = 0.0
        for b in range(n_x):
            v += A[a, b] * row[x_at + b]
        for b in range(n_u):
            v += B[a, b] * u_row[u_at + b]
        pred[a] = v


@njit(cache=True, inline="always")
def _nis(y, pred, C, S_inv, e):
    """``e = y - C pred``; returns ``q(e) = e^T S^-1 e``."""
    n_y, n_x = C.shape[0], C.shape[1]
    for b in range(n_y):
        v = y[b]
        for a in range(n_x):
            v -= C[b, a] * pred[a]
        e[b] = v
    q = 0.0
    for b in range(n_y):
        v = 0.0
        for c in range(n_y):
            v += S_inv[b, c] * e[c]
        q += e[b] * v
    return q


@njit(cache=True, inline="always")
def _store_filtered(row, x_at, pred, e, K):
    """``row[x_at:] = pred + K e``."""
    for a in range(K.shape[0]):
        v = pred[a]
        for b in range(K.shape[1]):
            v += K[a, b] * e[b]
        row[x_at + a] = v


@njit(cache=True, inline="always")
def _nominal_nis(row, t, u, y, A, B, C, K, S_inv, C_pinv, pred, e):
    """Stationary nominal filter in ``row[:n_x]``; the NIS of ``y`` (0 at t = 0, where it initialises)."""
    if t == 0:
        _init_x0(row, 0, y, C_pinv)
        return 0.0
    _predict(row, 0, u, 0, A, B, pred)
    q = _nis(y, pred, C, S_inv, e)
    _store_filtered(row, 0, pred, e, K)
    return q


@njit(cache=True, inline="always")
def _shifted_bank(row, t, u, y, A, B, C, K, S_inv, C_pinv, par, n, tail, pred, e):
    """The per-delay filters (filter d reads y_t as the measurement of x_{t-d}, input u_{t-d-1}) and the
    ``tail`` (SHIRYAEV: log odds, GLR: CUSUMs) of their log-likelihood ratios; the statistic."""
    n_x, n_u = B.shape[0], B.shape[1]
    L = n + 1
    ub, sb = L * n_x, L * (n_x + n_u)
    if t == 0:
        _init_x0(row, 0, y, C_pinv)
        for d in range(1, L):
            for a in range(n_x):
                row[d * n_x + a] = row[a]
        for d in range(n):
            row[sb + d] = -np.inf if tail == SHIRYAEV else 0.0
        return 1.0 if tail == SHIRYAEV else 0.0
    slot_u = ub + ((t - 1) % L) * n_u
    for b in range(n_u):
        row[slot_u + b] = u[b]
    q0 = 0.0
    m = -np.inf  # SHIRYAEV: running log-sum-exp of the log odds (m, s); GLR: running max (m)
    s = 0.0
    nan = False
    for d in range(L):
        llr = 0.0
        if t >= d + 1:
            _predict(row, d * n_x, row, ub + ((t - d - 1) % L) * n_u, A, B, pred)
            q = _nis(y, pred, C, S_inv, e)
            _store_filtered(row, d * n_x, pred, e, K)
            if d == 0:  # always updated at t >= 1
                q0 = q
                continue
            llr = -0.5 * (q - q0)
        m, s, nan = _bank_tail(row, sb + d - 1, llr, tail, par, d == 1, m, s, nan)
    return _bank_statistic(tail, m, s, nan)


@njit(cache=True, inline="always")
def _mht(row, t, u, y, A, B, C, K, S_inv, C_pinv, par, n, pred, e, pred0, e0):
    """Korkmaz-type test: every hypothesis restarts from the nominal filter; P(no delay) of this step."""
    n_x, n_u = B.shape[0], B.shape[1]
    L = n + 1
    ub = L * n_x
    if t == 0:
        _init_x0(row, 0, y, C_pinv)
        return np.exp(-_logaddexp(0.0, par[P5] + np.log(n)))  # all hypotheses neutral: pi0
    slot = (t - 1) % L
    for b in range(n_u):
        row[ub + slot * n_u + b] = u[b]
    _predict(row, slot * n_x, u, 0, A, B, pred0)
    q0 = _nis(y, pred0, C, S_inv, e0)
    m = 0.0
    s = 0.0
    for d in range(1, L):
        llr = 0.0
        if t >= d + 1:
            slot = (t - d - 1) % L
            _predict(row, slot * n_x, row, ub + slot * n_u, A, B, pred)
            llr = -0.5 * (_nis(y, pred, C, S_inv, e) - q0)
        if d == 1:
            m = llr
            s = 1.0
        elif llr > m:
            s = s * np.exp(m - llr) + 1.0
            m = llr
        else:
            s += np.exp(llr - m)
    _store_filtered(row, (t % L) * n_x, pred0, e0, K)  # overwrites xhat_{t-L}, read above
    return np.exp(-_logaddexp(0.0, par[P5] + m + np.log(s)))


@njit(cache=True, inline="always")
def _nominal_step(kind, row, t, u, y, A, B, C, K, S_inv, C_pinv, par, n, pred, e):
    """CHI2 or CUSUM: one step of one run; consumes ``u = u_{t-1}`` (unused at t = 0) and ``y = y_t``."""
    n_x = B.shape[0]
    nis = _nominal_nis(row, t, u, y, A, B, C, K, S_inv, C_pinv, pred, e)
    if kind == CHI2:
        if t == 0:
            for i in range(n):
                row[n_x + i] = 0.0
        row[n_x + t % n] = nis
        total = 0.0
        for i in range(n):
            total += row[n_x + i]
        return total
    if t == 0:
        row[n_x] = 0.0
        return 0.0
    g = row[n_x] + nis - par[P5]
    if g < 0.0:
        g = 0.0
    row[n_x] = g
    return g


# One batch and one streaming kernel per family of kinds (nominal, MHT, shifted bank): a detector compiles
# only its own family's code, a third of what one kernel for every kind took (measured in docs/benchmarks.md).

@njit(cache=True, parallel=True)
def _batch_nominal(kind, state, t_runs, u_prev, y, A, B, C, K, S_inv, C_pinv, par, n, out):
    for r in prange(y.shape[0]):
        pred, e = np.empty(MAX_X), np.empty(MAX_Y)
        row, t0 = state[r], t_runs[r]
        for k in range(y.shape[1]):
            out[r, k] = _nominal_step(kind, row, t0 + k, u_prev[r, k], y[r, k], A, B, C, K, S_inv, C_pinv, par, n,
                                      pred, e)
        t_runs[r] = t0 + y.shape[1]


@njit(cache=True, parallel=True)
def _batch_mht(kind, state, t_runs, u_prev, y, A, B, C, K, S_inv, C_pinv, par, n, out):
    for r in prange(y.shape[0]):
        pred, e, pred0, e0 = np.empty(MAX_X), np.empty(MAX_Y), np.empty(MAX_X), np.empty(MAX_Y)
        row, t0 = state[r], t_runs[r]
        for k in range(y.shape[1]):
            out[r, k] = _mht(row, t0 + k, u_prev[r, k], y[r, k], A, B, C, K, S_inv, C_pinv, par, n, pred, e, pred0, e0)
        t_runs[r] = t0 + y.shape[1]


@njit(cache=True, parallel=True)
def _batch_bank(kind, state, t_runs, u_prev, y, A, B, C, K, S_inv, C_pinv, par, n, out):
    for r in prange(y.shape[0]):
        pred, e = np.empty(MAX_X), np.empty(MAX_Y)
        row, t0 = state[r], t_runs[r]
        for k in range(y.shape[1]):
            out[r, k] = _shifted_bank(row, t0 + k, u_prev[r, k], y[r, k], A, B, C, K, S_inv, C_pinv, par, n, kind,
                                      pred, e)
        t_runs[r] = t0 + y.shape[1]


@njit(cache=True)
def _stream_nominal(kind, state, t_runs, u_prev, y, A, B, C, K, S_inv, C_pinv, par, n, out):
    pred, e = np.empty(MAX_X), np.empty(MAX_Y)
    for r in range(y.shape[0]):
        out[r] = _nominal_step(kind, state[r], t_runs[r], u_prev[r], y[r], A, B, C, K, S_inv, C_pinv, par, n, pred, e)
        t_runs[r] += 1


@njit(cache=True)
def _stream_mht(kind, state, t_runs, u_prev, y, A, B, C, K, S_inv, C_pinv, par, n, out):
    pred, e, pred0, e0 = np.empty(MAX_X), np.empty(MAX_Y), np.empty(MAX_X), np.empty(MAX_Y)
    for r in range(y.shape[0]):
        out[r] = _mht(state[r], t_runs[r], u_prev[r], y[r], A, B, C, K, S_inv, C_pinv, par, n, pred, e, pred0, e0)
        t_runs[r] += 1


@njit(cache=True)
def _stream_bank(kind, state, t_runs, u_prev, y, A, B, C, K, S_inv, C_pinv, par, n, out):
    pred, e = np.empty(MAX_X), np.empty(MAX_Y)
    for r in range(y.shape[0]):
        out[r] = _shifted_bank(state[r], t_runs[r], u_prev[r], y[r], A, B, C, K, S_inv, C_pinv, par, n, kind, pred, e)
        t_runs[r] += 1


_KERNELS = {CHI2: (_batch_nominal, _stream_nominal), CUSUM: (_batch_nominal, _stream_nominal),
            MHT: (_batch_mht, _stream_mht), SHIRYAEV: (_batch_bank, _stream_bank), GLR: (_batch_bank, _stream_bank)}


def run_batch(kind, state, t_runs, u_prev, y, A, B, C, K, S_inv, C_pinv, par, n, out) -> None:
    """Advance every run over ``y.shape[1]`` steps (``u_prev``, ``y``: (n_runs, n_steps, dim)) from its own
    clock ``t_runs[r]`` (advanced in place); ``u_prev[r, k]`` is the input applied before ``y[r, k]``.
    Inputs must be finite (checked by the caller)."""
    _KERNELS[kind][0](kind, state, t_runs, u_prev, y, A, B, C, K, S_inv, C_pinv, par, n, out)


def run_stream(kind, state, t_runs, u_prev, y, A, B, C, K, S_inv, C_pinv, par, n, out) -> None:
    """One streaming step for every run (``u_prev``, ``y``: (n_runs, dim); inputs checked by the caller)."""
    _KERNELS[kind][1](kind, state, t_runs, u_prev, y, A, B, C, K, S_inv, C_pinv, par, n, out)
