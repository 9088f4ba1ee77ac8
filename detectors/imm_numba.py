"""Compiled IMM delay-detector kernel for scalar plants with the stationary Kalman gain (the paper's car).

Same algorithm as :func:`detectors.imm_core.imm_step` (tested against it); one step of one run is
:func:`_step`, called by both the parallel batch kernel and the streaming kernel, so batch and streaming
give the same numbers bit for bit.

Per-run state row (length ``5 (N + 1)``): filtered estimates ``x_i``, log mode probabilities, the same
probabilities in linear scale (saves an ``exp`` per mode and step), a ring buffer of the last ``N + 1``
measurements and one of the last ``N + 1`` inputs. ``x_0 = NaN`` at ``t = 0``
means "initialise from ``y_0``" (least squares, ``y_0 / C``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

# Layout of the parameter vector.
A, B, C, K, S_INV, P0, P1 = range(7)
N_PARAMS = 7


@njit(cache=True, inline="always")
def _step(row, t, u_prev, y_t, par, T, structured, n_delay, scratch):
    M = n_delay + 1
    L = n_delay + 1
    pb, lb, yb, ub = M, 2 * M, 3 * M, 3 * M + L
    if t == 0 and row[0] != row[0]:
        for i in range(M):
            row[i] = y_t / par[C]
    row[yb + t % L] = y_t
    if t >= 1:
        row[ub + (t - 1) % L] = u_prev
    if t < n_delay + 1:
        return row[pb]
    # estimation time te = t - N; mode i receives y_{te + i}; input u_{te - 1}
    te = t - n_delay
    u = row[ub + (te - 1) % L]
    base = te % L  # ring slot of y_{te}; mode i reads slot base + i (wrapped)
    a, b, c, k, s_inv = par[A], par[B], par[C], par[K], par[S_INV]
    loglik = scratch[:M]
    x_new = scratch[M:]
    if structured:
        p0, p1 = par[P0], par[P1]
        pi0 = row[lb]
        pid = 0.0
        xd_sum = 0.0
        for j in range(1, M):
            w = row[lb + j]
            pid += w
            xd_sum += w * row[j]
        c0 = (1.0 - p0) * pi0 + p1 * pid
        cd_total = p0 * pi0 + (1.0 - p1) * pid
        xt0 = ((1.0 - p0) * pi0 * row[0] + p1 * xd_sum) / c0
        if cd_total > 0.0:
            xtd = (p0 * pi0 * row[0] + (1.0 - p1) * xd_sum) / cd_total
        else:
            xtd = row[0]
        pred0 = a * xt0 + b * u
        predd = a * xtd + b * u
        log_c0 = np.log(c0)
        log_cd = np.log(cd_total / n_delay)
        for i in range(M):
            pred = pred0 if i == 0 else predd
            slot = base + i
            if slot >= L:
                slot -= L
            e = row[yb + slot] - c * pred
            x_new[i] = pred + k * e
            loglik[i] = (log_c0 if i == 0 else log_cd) - 0.5 * e * e * s_inv
    else:
        for i in range(M):
            ci = 0.0
            xi = 0.0
            for j in range(M):
                w = T[j, i] * row[lb + j]
                ci += w
                xi += w * row[j]
            xt = xi / ci if ci > 0.0 else row[i]
            pred = a * xt + b * u
            slot = base + i
            if slot >= L:
                slot -= L
            e = row[yb + slot] - c * pred
            x_new[i] = pred + k * e
            loglik[i] = np.log(ci) - 0.5 * e * e * s_inv
    m = loglik[0]
    for i in range(1, M):
        if loglik[i] > m:
            m = loglik[i]
    total = 0.0
    for i in range(M):
        w = np.exp(loglik[i] - m)
        row[lb + i] = w
        total += w
    lse = m + np.log(total)
    for i in range(M):
        row[i] = x_new[i]
        row[pb + i] = loglik[i] - lse
        row[lb + i] /= total
    return row[pb]


@njit(cache=True, parallel=True)
def run_batch(state, t_runs, u_prev, y, par, T, structured, n_delay, log_out, out, bad):
    """Advance every run over ``y.shape[1]`` steps from its own clock ``t_runs[r]`` (advanced in place).

    ``u_prev[r, k]`` is the input applied before ``y[r, k]`` (unused at a run's step 0). Writes ``log pi^0``
    and ``pi^0`` per step; ``bad[r]`` is set to the first step of run r with a non-finite input (the run
    stops there), and stays -1 otherwise.
    """
    n_runs, n_steps = y.shape
    for r in prange(n_runs):
        scratch = np.empty(2 * (n_delay + 1))
        row = state[r]
        t0 = t_runs[r]
        for k in range(n_steps):
            u = u_prev[r, k]
            if not (np.isfinite(y[r, k]) and (np.isfinite(u) or t0 + k == 0)):
                bad[r] = k
                break
            log_stat = _step(row, t0 + k, u, y[r, k], par, T, structured, n_delay, scratch)
            log_out[r, k] = log_stat
            out[r, k] = np.exp(log_stat)
        t_runs[r] = t0 + n_steps


@njit(cache=True)
def run_stream(state, t_runs, u_prev, y, par, T, structured, n_delay, scratch, log_out, out):
    """One streaming step for every run; returns the first run with non-finite input (nothing is
    advanced then), or -1."""
    n_runs = y.shape[0]
    for r in range(n_runs):
        if not np.isfinite(y[r]) or (t_runs[r] > 0 and not np.isfinite(u_prev[r])):
            return r
    for r in range(n_runs):
        log_out[r] = _step(state[r], t_runs[r], u_prev[r], y[r], par, T, structured, n_delay, scratch)
        out[r] = np.exp(log_out[r])
        t_runs[r] += 1
    return -1


@njit(cache=True, parallel=True)
def run_stream_parallel(state, t_runs, u_prev, y, par, T, structured, n_delay, scratch, log_out, out):
    """:func:`run_stream` with the runs spread over threads (for many runs; same numbers)."""
    n_runs = y.shape[0]
    for r in range(n_runs):
        if not np.isfinite(y[r]) or (t_runs[r] > 0 and not np.isfinite(u_prev[r])):
            return r
    for r in prange(n_runs):
        row_scratch = np.empty(scratch.shape[0])
        log_out[r] = _step(state[r], t_runs[r], u_prev[r], y[r], par, T, structured, n_delay, row_scratch)
        out[r] = np.exp(log_out[r])
        t_runs[r] += 1
    return -1


#: From this many runs on, streaming updates use threads.
PARALLEL_RUNS = 256


def pack_params(a, b, c, k, s_inv, p0, p1) -> np.ndarray:
    par = np.empty(N_PARAMS)
    par[[A, B, C, K, S_INV, P0, P1]] = a, b, c, k, s_inv, p0, p1
    return par


def state_width(n_delay: int) -> int:
    return 5 * (n_delay + 1)


def init_rows(state: np.ndarray, runs, n_delay: int, x0: np.ndarray | None, prior: np.ndarray) -> None:
    """Restart the state rows ``runs``; ``x0`` one value per selected run, or None (from ``y_0``)."""
    M = n_delay + 1
    state[runs, :M] = np.nan if x0 is None else np.asarray(x0, dtype=float).reshape(-1, 1)
    with np.errstate(divide="ignore"):
        state[runs, M : 2 * M] = np.log(prior)
    state[runs, 2 * M : 3 * M] = prior
