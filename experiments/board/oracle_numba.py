"""The compiled kernel of the calibrated oracle (:func:`experiments.board.oracle.oracle_statistic`).

Every run's filters are Kalman filters of one time-invariant loop, and their covariances do not depend on the
data but through the operator channel's variance ``r_u`` (the input informs while ``|u_t| < u_max`` and the
loop is open). Once the nominal filter's gains stop moving (a step changes none by more than
:data:`FREEZE_TOLERANCE` of the largest, nor the innovation's covariance by more than that fraction, ``r_u``
unchanged), its prior covariance is frozen, and so are its gains: the nominal filter then costs its mean's
update. A candidate onset started while the nominal filter is frozen starts from the same covariance as every
other such candidate and reads the same delays at the same age (the attack's path is relative to its onset),
so their covariances at each age are one table, built once per run as the oldest of them ages: such a
candidate too costs its mean's update. A change of ``r_u`` thaws the nominal filter and gives each tabled
candidate its own covariance again (its table row), exactly where the explicit filter would have it but for
the frozen prior. Covariances are kept in the shifted layout (lag ``l`` at entry ``l``, the bias at
``depth``) in the table and as a ring in the explicit filters (:func:`_filter_step`).
"""

from __future__ import annotations

import numba
import numpy as np

from experiments.board.bound import NO_INFORMATION

#: A nominal filter whose step moves no gain by more than this fraction of the largest gain (and no entry of the
#: innovation's covariance by more than this fraction of itself) is frozen: the loop's Riccati recursion has
#: converged (the population's open-loop runs within 150-200 steps). Against never freezing, on 60 runs of each
#: attacked population scenario (``bench_detector --oracle 60``): the statistic moves by 8.8e-13 relative at most.
FREEZE_TOLERANCE = 1e-14
#: The candidates' covariance table holds at most this many floats (64 MB); older tabled candidates go on with
#: their own covariance.
TABLE_FLOATS = 1 << 23


def table_rows(depth: int, horizon: int) -> int:
    """The table's ages (rows) for filters of ``depth`` lags on runs of ``horizon`` steps: every age the runs
    reach, or as many as :data:`TABLE_FLOATS` hold (at least 2)."""
    size = depth + 1
    return max(2, min(horizon + 1, TABLE_FLOATS // (size * (size + 3))))


@numba.njit(cache=True)
def _filter_step(m, P, head, d, L, u_t, y_t, o_t, r_u, a, b, c, q, r, k, rho, q_bias, depth, ph1, ph2):
    """One filter's update with ``y_t`` read at delay ``d`` and the operator's channel, then its prediction,
    in place; returns the step's log predictive density. The lags are a ring: ``x_{t-l}`` sits at entry
    ``(head - l) % depth`` (the bias at ``depth``), so the prediction writes the newest lag over the oldest
    instead of shifting the whole covariance; every number is the shifted layout's. The formulas of
    :func:`_gains` written in (calling it and reading the gains back made this step 20-40 % slower)."""
    size, bias = depth + 1, depth
    at_d, at_lag = (head - d) % depth, (head - L) % depth
    for j in range(size):
        ph1[j] = c * P[j, at_d]
        ph2[j] = k * (c * P[j, at_lag] + P[j, bias])
    s11 = c * ph1[at_d] + r
    s12 = k * (c * ph1[at_lag] + ph1[bias])
    s22 = k * (c * ph2[at_lag] + ph2[bias]) + r_u
    e1 = y_t - c * m[at_d]
    e2 = o_t - k * (c * m[at_lag] + m[bias])
    det = s11 * s22 - s12**2
    loglik = -0.5 * ((s22 * e1**2 - 2 * s12 * e1 * e2 + s11 * e2**2) / det + np.log((2 * np.pi) ** 2 * det))
    for j in range(size):
        k1 = (ph1[j] * s22 - ph2[j] * s12) / det
        k2 = (ph2[j] * s11 - ph1[j] * s12) / det
        m[j] += k1 * e1 + k2 * e2
        for col in range(size):
            P[j, col] -= k1 * ph1[col] + k2 * ph2[col]
    # predict: x_{t+1} = a x_t + b u_t + w into the oldest lag's entry, b decays
    new = (head + 1) % depth
    m[new] = a * m[head] + b * u_t
    m[bias] = rho * m[bias]
    corner = rho * a * P[bias, head]
    for col in range(depth):
        if col != new:
            P[new, col] = a * P[head, col]
            P[col, new] = P[new, col]
            P[bias, col] = rho * P[bias, col]
            P[col, bias] = P[bias, col]
    P[new, new] = a**2 * P[head, head] + q
    P[bias, new], P[new, bias] = corner, corner
    P[bias, bias] = rho**2 * P[bias, bias] + q_bias
    return loglik


@numba.njit(cache=True)
def _gains(P, at_d, at_lag, r_u, c, r, k, bias, g1, g2, ph1, ph2, consts):
    """The update's gains ``g1, g2`` (by entry of ``P``) of prior ``P`` whose entry ``at_d`` is the lag ``y``
    reads, ``at_lag`` the operator's and ``bias`` the bias, and ``consts = [s11, s12, s22, det, log((2 pi)^2
    det)]``; ``ph1, ph2`` keep ``P H'`` for :func:`_next_prior`. The formulas of :func:`_filter_step`."""
    size = bias + 1
    for j in range(size):
        ph1[j] = c * P[j, at_d]
        ph2[j] = k * (c * P[j, at_lag] + P[j, bias])
    s11 = c * ph1[at_d] + r
    s12 = k * (c * ph1[at_lag] + ph1[bias])
    s22 = k * (c * ph2[at_lag] + ph2[bias]) + r_u
    det = s11 * s22 - s12**2
    for j in range(size):
        g1[j] = (ph1[j] * s22 - ph2[j] * s12) / det
        g2[j] = (ph2[j] * s11 - ph1[j] * s12) / det
    consts[0], consts[1], consts[2], consts[3] = s11, s12, s22, det
    consts[4] = np.log((2 * np.pi) ** 2 * det)


@numba.njit(cache=True)
def _next_prior(P, g1, g2, ph1, ph2, a, q, rho, q_bias, depth, out):
    """The next step's prior (shifted layout) after the update with gains ``g1, g2``: ``out``."""
    size, bias = depth + 1, depth
    for j in range(size):
        for col in range(size):
            out[j, col] = P[j, col] - (g1[j] * ph1[col] + g2[j] * ph2[col])
    # the shift, from the last lag down so that every entry reads its updated value
    for j in range(depth - 1, 0, -1):
        for col in range(depth - 1, 0, -1):
            out[j, col] = out[j - 1, col - 1]
    for col in range(depth - 1, 0, -1):
        out[0, col] = a * out[0, col - 1]
        out[col, 0] = out[0, col]
        out[bias, col] = rho * out[bias, col - 1]
        out[col, bias] = out[bias, col]
    out[bias, 0] = rho * a * out[bias, 0]
    out[0, bias] = out[bias, 0]
    out[0, 0] = a**2 * out[0, 0] + q
    out[bias, bias] = rho**2 * out[bias, bias] + q_bias


@numba.njit(cache=True)
def _mean_step(m, head, d, L, u_t, y_t, o_t, a, b, c, k, rho, depth, g1, g2, consts):
    """:func:`_filter_step` with frozen gains (shifted layout) on a ring mean: the mean's update and prediction
    only; returns the step's log predictive density."""
    bias = depth
    s11, s12, s22, det, log_term = consts[0], consts[1], consts[2], consts[3], consts[4]
    at_d = head - d if head >= d else head - d + depth  # (head - d) % depth, as d, L < depth
    at_lag = head - L if head >= L else head - L + depth
    e1 = y_t - c * m[at_d]
    e2 = o_t - k * (c * m[at_lag] + m[bias])
    loglik = -0.5 * ((s22 * e1**2 - 2 * s12 * e1 * e2 + s11 * e2**2) / det + log_term)
    at = head
    for lag in range(depth):
        m[at] += g1[lag] * e1 + g2[lag] * e2
        at = at - 1 if at > 0 else depth - 1
    m[bias] += g1[bias] * e1 + g2[bias] * e2
    new = head + 1 if head + 1 < depth else 0
    m[new] = a * m[head] + b * u_t
    m[bias] = rho * m[bias]
    return loglik


@numba.njit(cache=True)
def _ring_gains(P, head, L, r_u, c, r, k, depth, out, g1, g2, ph1, ph2):
    """:func:`_gains` of the nominal filter (``d = 0``) from its ring covariance ``P`` (lag 0 at entry ``head``)
    into ``out`` (3, size): ``g1`` and ``g2`` by lag, then the five constants."""
    _gains(P, head, (head - L) % depth, r_u, c, r, k, depth, g1, g2, ph1, ph2, out[2])
    at = head
    for lag in range(depth):
        out[0, lag], out[1, lag] = g1[at], g2[at]
        at = at - 1 if at > 0 else depth - 1
    out[0, depth], out[1, depth] = g1[depth], g2[depth]


@numba.njit(cache=True)
def _converged(now, before, size, tolerance):
    """Whether the gains ``now`` (3, size) moved from ``before`` by at most ``tolerance`` of the largest gain
    and each constant by at most ``tolerance`` of itself."""
    moved, largest = 0.0, 0.0
    for row in range(2):
        for j in range(size):
            moved = max(moved, abs(now[row, j] - before[row, j]))
            largest = max(largest, abs(now[row, j]))
    if not moved <= tolerance * largest:
        return False
    for j in range(5):
        if not abs(now[2, j] - before[2, j]) <= tolerance * abs(now[2, j]):
            return False
    return True


@numba.njit(cache=True)
def _ring_to_shifted(P, head, depth, out):
    """``out`` (shifted layout) of the ring covariance ``P`` whose lag 0 sits at entry ``head``."""
    for lag in range(depth + 1):
        at = (head - lag) % depth if lag < depth else depth
        for col in range(depth + 1):
            out[lag, col] = P[at, (head - col) % depth if col < depth else depth]


@numba.njit(cache=True)
def _shifted_to_ring(S, head, depth, out):
    """The ring covariance ``out`` whose lag 0 sits at entry ``head`` of ``S`` (shifted layout)."""
    for lag in range(depth + 1):
        at = (head - lag) % depth if lag < depth else depth
        for col in range(depth + 1):
            out[at, (head - col) % depth if col < depth else depth] = S[lag, col]


@numba.njit(cache=True)
def oracle_kernel(u, y, x0, path, a, b, c, q, r, k, lag, se2, sb2, rho, ref, u_max, closed, depth, candidates,
                  every, stop, level, freeze_tolerance, rows, statistic):  # pragma: no cover - compiled
    """:func:`~experiments.board.oracle.oracle_statistic` one run after the other (the same formulas, in plain
    loops; empty slots are skipped), with the frozen covariances of the module's docstring (none if
    ``freeze_tolerance < 0``), the table ``rows`` ages long (:func:`table_rows`). Each run's filters keep only
    the lags that run reads (its own depth, at most ``depth``): no entry of the state or covariance is a sum
    over other entries, so the lags it never reads change none of its numbers, and a run with short delays
    costs a fraction of the longest one. A run ends at its ``stop`` or its first value ``>= level``, the rest
    filled as ``truncated`` says."""
    n, horizon = y.shape
    size = depth + 1
    means = np.empty((1 + candidates, size))
    covs = np.empty((1 + candidates, size, size))
    llr = np.empty(candidates)
    since = np.zeros(candidates, dtype=np.int64)
    tabled = np.zeros(candidates, dtype=np.bool_)
    ph1, ph2 = np.empty(size), np.empty(size)
    table = np.empty((rows, size, size))  # a tabled candidate's prior covariance at each age
    table_g1, table_g2, table_consts = np.empty((rows, size)), np.empty((rows, size)), np.empty((rows, 5))
    nominal_g1, nominal_g2, nominal_consts = np.empty(size), np.empty(size), np.empty(5)
    width = max(size, 5)  # g1, g2 by lag and the five consts
    gains, last_gains = np.empty((3, width)), np.empty((3, width))
    for i in range(n):
        steps = stop[i]
        run_depth = lag[i]
        for t in range(steps):  # the delays read before the run ends
            run_depth = max(run_depth, path[i, t])
        run_depth += 1
        bias, run_size = run_depth, run_depth + 1
        q_bias = sb2[i] * (1.0 - rho[i] ** 2)
        means[0, :run_depth] = x0[i]
        means[0, bias] = 0.0
        covs[0, :run_size, :run_size] = 0.0
        covs[0, bias, bias] = sb2[i]
        llr[:] = -np.inf
        tabled[:] = False
        frozen, frozen_r_u, last_r_u, built = False, 0.0, -1.0, 0  # built: table rows with their gains
        rest, end = 0.0, steps
        for t in range(steps):
            if t % every == 0:  # a candidate onset nu = t from the nominal prediction
                slot = 0
                for j in range(1, candidates):
                    if llr[j] < llr[slot]:
                        slot = j
                if llr[slot] < 0.0:
                    means[1 + slot, :run_size] = means[0, :run_size]
                    tabled[slot] = frozen
                    if not frozen:
                        covs[1 + slot, :run_size, :run_size] = covs[0, :run_size, :run_size]
                    llr[slot], since[slot] = 0.0, 0
            u_t = u[i, t]
            informative = abs(u_t) < u_max[i] and t < closed[i]
            r_u = k[i] ** 2 * se2[i] if informative else NO_INFORMATION
            o_t = k[i] * ref[i] - u_t
            head = t % run_depth  # the ring entry of x_t, the same in every filter
            if frozen and r_u != frozen_r_u:  # thaw: every filter its own covariance again
                _shifted_to_ring(table[0], head, run_depth, covs[0])
                for j in range(candidates):
                    if tabled[j] and llr[j] != -np.inf:
                        _shifted_to_ring(table[since[j]], head, run_depth, covs[1 + j])
                tabled[:] = False
                frozen, built = False, 0
            if frozen:
                nominal = _mean_step(means[0], head, 0, lag[i], u_t, y[i, t], o_t, a[i], b[i], c[i], k[i], rho[i],
                                     run_depth, nominal_g1, nominal_g2, nominal_consts)
            else:
                nominal = _filter_step(means[0], covs[0], head, 0, lag[i], u_t, y[i, t], o_t, r_u, a[i], b[i], c[i],
                                       q[i], r[i], k[i], rho[i], q_bias, run_depth, ph1, ph2)
                if freeze_tolerance >= 0.0:  # the next step's gains, were its r_u the same
                    _ring_gains(covs[0], (head + 1) % run_depth, lag[i], r_u, c[i], r[i], k[i], run_depth, gains,
                                nominal_g1, nominal_g2, ph1, ph2)
                    if r_u == last_r_u and _converged(gains, last_gains, run_size, freeze_tolerance):
                        frozen, frozen_r_u, built = True, r_u, 0
                        _ring_to_shifted(covs[0], (head + 1) % run_depth, run_depth, table[0])
                        _gains(table[0], 0, lag[i], r_u, c[i], r[i], k[i], run_depth, nominal_g1, nominal_g2,
                               ph1, ph2, nominal_consts)  # the shifted layout: lag l at entry l
                    gains, last_gains = last_gains, gains
            last_r_u = r_u
            best = 0.0
            for j in range(candidates):
                if llr[j] == -np.inf:
                    continue
                age = since[j]
                d = path[i, min(age, horizon - 1)]
                if tabled[j] and age + 1 >= rows:  # past the table: its own covariance from here on
                    _shifted_to_ring(table[age], head, run_depth, covs[1 + j])
                    tabled[j] = False
                if tabled[j]:
                    while built <= age:  # the table's next row: the gains of its age and the next prior
                        _gains(table[built], path[i, min(built, horizon - 1)], lag[i], frozen_r_u, c[i], r[i],
                               k[i], run_depth, table_g1[built], table_g2[built], ph1, ph2, table_consts[built])
                        _next_prior(table[built], table_g1[built], table_g2[built], ph1, ph2, a[i], q[i], rho[i],
                                    q_bias, run_depth, table[built + 1])
                        built += 1
                    alternative = _mean_step(means[1 + j], head, d, lag[i], u_t, y[i, t], o_t, a[i], b[i], c[i],
                                             k[i], rho[i], run_depth, table_g1[age], table_g2[age], table_consts[age])
                else:
                    alternative = _filter_step(means[1 + j], covs[1 + j], head, d, lag[i], u_t, y[i, t], o_t, r_u,
                                               a[i], b[i], c[i], q[i], r[i], k[i], rho[i], q_bias, run_depth, ph1,
                                               ph2)
                llr[j] += alternative - nominal
                since[j] += 1
                best = max(best, llr[j])
            statistic[i, t] = best
            if best >= level:
                rest, end = best, t + 1
                break
        statistic[i, end:] = rest
