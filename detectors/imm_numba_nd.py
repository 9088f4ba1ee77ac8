"""Compiled IMM delay-detector kernel for small vector plants (n_x <= 6, n_y <= 4, n_u <= 4) with the
stationary Kalman gain; the scalar car has its own, faster kernel (:mod:`detectors.imm_numba`).

Same algorithm as :func:`detectors.imm_core.imm_step` with ``stationary`` set (tested against it, both
mixing paths); one step of one run is :func:`_step`, called by the parallel batch kernel and the streaming
kernel, so batch and streaming give the same numbers bit for bit.

Per-run state row (``M = L = N + 1``): the modes' filtered estimates ``x_i`` (``M n_x``), the log mode
probabilities (``M``), the same in linear scale (``M``), a ring of the last ``L`` measurements (``L n_y``)
and one of the last ``L`` inputs (``L n_u``). ``x_0[0] = NaN`` at ``t = 0`` means "initialise from ``y_0``"
(least squares, ``pinv(C) y_0``). The plant's matrices travel as arrays; the dimensions are read from them.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

#: Largest dimensions the kernel serves (the scratch sizes below).
MAX_X, MAX_Y, MAX_U = 6, 4, 4


@njit(cache=True, inline="always")
def _innovation(row, yb, slot, n_y, n_x, pred, C, e):
    """``e = y - C pred`` for the measurement in ring slot ``slot``."""
    for b in range(n_y):
        v = row[yb + slot * n_y + b]
        for a in range(n_x):
            v -= C[b, a] * pred[a]
        e[b] = v


@njit(cache=True, inline="always")
def _filtered(e, pred, K, S_inv, x_new, i, n_x, n_y):
    """Mode i's filtered estimate ``pred + K e`` into ``x_new``; returns ``e^T S^-1 e``."""
    q = 0.0
    for b in range(n_y):
        v = 0.0
        for c in range(n_y):
            v += S_inv[b, c] * e[c]
        q += e[b] * v
    for a in range(n_x):
        v = pred[a]
        for b in range(n_y):
            v += K[a, b] * e[b]
        x_new[i * n_x + a] = v
    return q


@njit(cache=True, inline="always")
def _predict(source, u, A, B, n_x, n_u, pred):
    for a in range(n_x):
        v = 0.0
        for b in range(n_x):
            v += A[a, b] * source[b]
        for b in range(n_u):
            v += B[a, b] * u[b]
        pred[a] = v


@njit(cache=True, inline="always")
def _step(row, t, u_prev, y_t, A, B, C, K, S_inv, C_pinv, p0, p1, T, structured, n_delay, loglik, x_new, mixed,
          other, pred, e):
    n_x, n_u, n_y = B.shape[0], B.shape[1], C.shape[0]
    M = n_delay + 1
    L = n_delay + 1
    lp, pl, yb, ub = M * n_x, M * n_x + M, M * n_x + 2 * M, M * n_x + 2 * M + L * n_y
    if t == 0 and row[0] != row[0]:
        for a in range(n_x):
            v = 0.0
            for b in range(n_y):
                v += C_pinv[a, b] * y_t[b]
            for i in range(M):
                row[i * n_x + a] = v
    slot_y = yb + (t % L) * n_y
    for b in range(n_y):
        row[slot_y + b] = y_t[b]
    if t >= 1:
        slot_u = ub + ((t - 1) % L) * n_u
        for b in range(n_u):
            row[slot_u + b] = u_prev[b]
    if t < n_delay + 1:
        return row[lp]
    te = t - n_delay
    u_at = ub + ((te - 1) % L) * n_u
    u = row[u_at: u_at + n_u]
    base = te % L  # ring slot of y_{te}; mode i reads slot base + i (wrapped)
    if structured:  # O(N): two mixed estimates, every delayed mode shares one prediction
        pi0 = row[pl]
        pid = 0.0
        for a in range(n_x):
            other[a] = 0.0  # sum over delayed modes of pi_j x_j
        for j in range(1, M):
            w = row[pl + j]
            pid += w
            for a in range(n_x):
                other[a] += w * row[j * n_x + a]
        c0 = (1.0 - p0) * pi0 + p1 * pid
        cd_total = p0 * pi0 + (1.0 - p1) * pid
        for a in range(n_x):
            mixed[a] = ((1.0 - p0) * pi0 * row[a] + p1 * other[a]) / c0
            other[a] = (p0 * pi0 * row[a] + (1.0 - p1) * other[a]) / cd_total if cd_total > 0.0 else row[a]
        _predict(mixed, u, A, B, n_x, n_u, pred)
        _innovation(row, yb, base, n_y, n_x, pred, C, e)
        loglik[0] = np.log(c0) - 0.5 * _filtered(e, pred, K, S_inv, x_new, 0, n_x, n_y)
        _predict(other, u, A, B, n_x, n_u, pred)
        predicted_y = mixed  # C pred of the delayed modes, computed once (mixed is free now)
        for b in range(n_y):
            v = 0.0
            for a in range(n_x):
                v += C[b, a] * pred[a]
            predicted_y[b] = v
        log_cd = np.log(cd_total / n_delay)
        for i in range(1, M):
            slot = base + i
            if slot >= L:
                slot -= L
            for b in range(n_y):
                e[b] = row[yb + slot * n_y + b] - predicted_y[b]
            loglik[i] = log_cd - 0.5 * _filtered(e, pred, K, S_inv, x_new, i, n_x, n_y)
    else:  # O(N^2): any transition matrix
        for i in range(M):
            ci = 0.0
            for a in range(n_x):
                mixed[a] = 0.0
            for j in range(M):
                w = T[j, i] * row[pl + j]
                ci += w
                for a in range(n_x):
                    mixed[a] += w * row[j * n_x + a]
            if ci > 0.0:
                for a in range(n_x):
                    mixed[a] /= ci
            else:
                for a in range(n_x):
                    mixed[a] = row[i * n_x + a]
            _predict(mixed, u, A, B, n_x, n_u, pred)
            slot = base + i
            if slot >= L:
                slot -= L
            _innovation(row, yb, slot, n_y, n_x, pred, C, e)
            loglik[i] = np.log(ci) - 0.5 * _filtered(e, pred, K, S_inv, x_new, i, n_x, n_y)
    m = loglik[0]
    for i in range(1, M):
        if loglik[i] > m:
            m = loglik[i]
    total = 0.0
    for i in range(M):
        w = np.exp(loglik[i] - m)
        row[pl + i] = w
        total += w
    lse = m + np.log(total)
    for i in range(M):
        for a in range(n_x):
            row[i * n_x + a] = x_new[i * n_x + a]
        row[lp + i] = loglik[i] - lse
        row[pl + i] /= total
    return row[lp]


@njit(cache=True, inline="always")
def _scratch(n_delay, n_x):
    """A run's scratch vectors: log likelihoods, new estimates, two mixed estimates, a prediction, an
    innovation."""
    M = n_delay + 1
    return np.empty(M), np.empty(M * n_x), np.empty(MAX_X), np.empty(MAX_X), np.empty(MAX_X), np.empty(MAX_Y)


@njit(cache=True, inline="always")
def _finite(values) -> bool:
    for v in values:
        if not np.isfinite(v):
            return False
    return True


@njit(cache=True, parallel=True)
def run_batch(state, t_runs, u_prev, y, A, B, C, K, S_inv, C_pinv, p0, p1, T, structured, n_delay, log_out, out,
              bad, check):
    """Advance every run over ``y.shape[1]`` steps (``u_prev``, ``y``: (n_runs, n_steps, dim)) from its own
    clock ``t_runs[r]`` (advanced in place). ``u_prev[r, k]`` is the input applied before ``y[r, k]``
    (unused at a run's step 0). Writes ``log pi^0`` and ``pi^0`` per step. With ``check`` (the caller
    found a non-finite input), ``bad[r]`` is set to the first step of run r with a non-finite input (the
    run stops there); it stays -1 otherwise."""
    n_runs, n_steps = y.shape[0], y.shape[1]
    for r in prange(n_runs):
        loglik, x_new, mixed, other, pred, e = _scratch(n_delay, B.shape[0])
        row = state[r]
        t0 = t_runs[r]
        for k in range(n_steps):
            if check and not (_finite(y[r, k]) and (t0 + k == 0 or _finite(u_prev[r, k]))):
                bad[r] = k
                break
            log_stat = _step(row, t0 + k, u_prev[r, k], y[r, k], A, B, C, K, S_inv, C_pinv, p0, p1, T, structured,
                             n_delay, loglik, x_new, mixed, other, pred, e)
            log_out[r, k] = log_stat
            out[r, k] = np.exp(log_stat)
        t_runs[r] = t0 + n_steps


@njit(cache=True)
def run_stream(state, t_runs, u_prev, y, A, B, C, K, S_inv, C_pinv, p0, p1, T, structured, n_delay, log_out, out):
    """One streaming step for every run (``u_prev``, ``y``: (n_runs, dim)); returns the first run with
    non-finite input (nothing is advanced then), or -1."""
    n_runs = y.shape[0]
    for r in range(n_runs):
        if not _finite(y[r]) or (t_runs[r] > 0 and not _finite(u_prev[r])):
            return r
    loglik, x_new, mixed, other, pred, e = _scratch(n_delay, B.shape[0])
    for r in range(n_runs):
        log_out[r] = _step(state[r], t_runs[r], u_prev[r], y[r], A, B, C, K, S_inv, C_pinv, p0, p1, T, structured,
                           n_delay, loglik, x_new, mixed, other, pred, e)
        out[r] = np.exp(log_out[r])
        t_runs[r] += 1
    return -1


def state_width(n_delay: int, n_x: int, n_y: int, n_u: int) -> int:
    M = n_delay + 1
    return M * n_x + 2 * M + M * n_y + M * n_u


def init_rows(state: np.ndarray, runs, n_delay: int, n_x: int, x0: np.ndarray | None, prior: np.ndarray) -> None:
    """Restart the state rows ``runs``; ``x0`` (len(runs), n_x), or None (from ``y_0``)."""
    M = n_delay + 1
    if x0 is None:
        state[runs, : M * n_x] = np.nan
    else:
        state[runs, : M * n_x] = np.tile(np.asarray(x0, dtype=float), (1, M))
    with np.errstate(divide="ignore"):
        state[runs, M * n_x : M * n_x + M] = np.log(prior)
    state[runs, M * n_x + M : M * n_x + 2 * M] = prior
    state[runs, M * n_x + 2 * M :] = 0.0


def fits(n_x: int, n_y: int, n_u: int) -> bool:
    """Whether the kernel serves these dimensions."""
    return n_x <= MAX_X and n_y <= MAX_Y and n_u <= MAX_U
