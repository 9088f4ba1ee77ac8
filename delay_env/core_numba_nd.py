"""Compiled step of :class:`delay_env.core.LoopCore` for small vector plants (n_x <= 6, n_y <= 4, n_u <= 4);
tested bit for bit equal to the numpy path. Scalar plants have their own kernel (:mod:`delay_env.core_numba`), whose
layout and step order this one follows with vectors:

``state[r]`` = ``[x (n_x), y_true (n_y), delivered (n_y), u (n_u)]``; ``clock[r]`` = step t, channel clock,
noise position, the run's closing step (-1: never); ``ring`` (n, capacity + 1, n_y) and ``first`` (n, n_y)
the channel; ``w`` (n, block, n_x), ``v`` (n, block, n_y) the scaled noises; ``clean`` (n, n_y) the noise-free
output C x_t; the human driver's ``hist`` (n, largest lag + 1, n_y), ``bias`` (n, n_y), ``perceived`` (n, n_y) and
``normals`` (n, block, 2 n_y), the standard normals of his estimation error (the first n_y) and observation
noise (the last n_y).
Each run's loop (:mod:`delay_env.run_loops`): ``A``, ``B``, ``gain``, ``cruise_gain``, ``ref``, ``u_max``,
``lag``, ``rho``, ``innovation_std``, ``perception_std`` are (n, ...) arrays, ``C`` is shared.
Controller: ``u = clip(gain (ref - z), -u_max, u_max)`` with ``z`` the undelayed measurement (the paper's
controller) or the driver's perception (``human``), and ``cruise_gain (ref - y)`` on the delivered
measurement from the run's closing step on; ``gain`` and ``cruise_gain`` are (n_u, n_y) matrices.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Largest dimensions the kernel serves.
MAX_X, MAX_Y, MAX_U = 6, 4, 4


def fits(n_x: int, n_y: int, n_u: int) -> bool:
    """Whether the kernel serves these dimensions."""
    return n_x <= MAX_X and n_y <= MAX_Y and n_u <= MAX_U


@njit(cache=True)
def step_runs(delay, k_next, active, state, clock, ring, first, w, v, A, B, C, gain, cruise_gain, ref, u_max,
              capacity, noise_after, human, lag, rho, innovation_std, perception_std, deliver_first, xs, ys_true, ys,
              us, clean, hist, bias, perceived, normals):
    """Advance every run ``r`` through steps ``k_next[r] ... n_steps - 1`` with delays ``delay[r, k]``: the
    contract of :func:`delay_env.core_numba.step_runs` (records ``xs``, ``ys_true``, ``ys``, ``us`` are
    (n_runs, n_steps, dim), or (n_runs, 0, dim) for none). Returns the number of runs stopped by their noise
    block, or -(r + 1) if run r's delay exceeds the channel capacity."""
    n_x, n_u, n_y = B.shape[1], B.shape[2], C.shape[0]
    yt, yd, uo = n_x, n_x + n_y, n_x + 2 * n_y  # offsets of y_true, delivered, u in a state row
    slots = capacity + 1
    block = w.shape[1]
    n_runs, n_steps = delay.shape
    record = xs.shape[1] > 0
    stopped = 0
    x_new = np.empty(MAX_X)
    for r in range(n_runs):
        k = k_next[r]
        closed_from = clock[r, 3]
        A_r, B_r, gain_r, cruise_r, ref_r, u_max_r = A[r], B[r], gain[r], cruise_gain[r], ref[r], u_max[r]
        lag_r, rho_r, innovation_r, perception_r = lag[r], rho[r], innovation_std[r], perception_std[r]
        hist_slots = lag_r + 1
        while k < n_steps:
            d = delay[r, k]
            if d < 0 or (d > capacity and clock[r, 1] - d >= 0):
                k_next[r] = k
                return -(r + 1)
            if record:
                for a in range(n_x):
                    xs[r, k, a] = state[r, a]
                for b in range(n_y):
                    ys_true[r, k, b] = state[r, yt + b]
            ran_out = False
            for phase in range(2):
                if (phase == 0) == deliver_first:  # deliver y_true (or C x) through the channel
                    if ran_out:
                        continue  # not measured yet: the caller delivers after refilling
                    tc = clock[r, 1]
                    src = tc - d
                    if src < 0:
                        src = 0
                    for b in range(n_y):
                        y_in = clean[r, b] if noise_after else state[r, yt + b]
                        if tc == 0:
                            first[r, b] = y_in
                        ring[r, tc % slots, b] = y_in
                    for b in range(n_y):
                        y_out = first[r, b] if tc - src >= slots else ring[r, src % slots, b]
                        if noise_after:
                            y_out = y_out + v[r, clock[r, 2], b]
                        state[r, yd + b] = y_out
                    clock[r, 1] = tc + 1
                else:  # move
                    t = clock[r, 0]
                    closed = closed_from >= 0 and t >= closed_from
                    for a in range(n_u):
                        u = 0.0
                        for b in range(n_y):
                            if closed:
                                u += cruise_r[a, b] * (ref_r[b] - state[r, yd + b])
                            elif human:
                                u += gain_r[a, b] * (ref_r[b] - perceived[r, b])
                            else:
                                u += gain_r[a, b] * (ref_r[b] - state[r, yt + b])
                        if u > u_max_r:
                            u = u_max_r
                        elif u < -u_max_r:
                            u = -u_max_r
                        state[r, uo + a] = u
                    pos = clock[r, 2]
                    for a in range(n_x):  # (A x) + (B u) + w, the numpy path's order
                        ax = 0.0
                        for b in range(n_x):
                            ax += A_r[a, b] * state[r, b]
                        bu = 0.0
                        for b in range(n_u):
                            bu += B_r[a, b] * state[r, uo + b]
                        x_new[a] = ax + bu + w[r, pos, a]
                    for a in range(n_x):
                        state[r, a] = x_new[a]
                    clock[r, 0] = t + 1
                    if active[r]:
                        pos += 1
                        clock[r, 2] = pos
                    if pos == block:
                        ran_out = True
                    else:  # measure y_true_{t+1} (and the driver's perception z_{t+1})
                        t1 = t + 1
                        seen = t1 - lag_r
                        if seen < 0:
                            seen = 0
                        for b in range(n_y):
                            cx = 0.0
                            for a in range(n_x):
                                cx += C[b, a] * state[r, a]
                            clean[r, b] = cx
                            state[r, yt + b] = cx + v[r, pos, b]
                            if human:
                                hist[r, t1 % hist_slots, b] = cx
                                bias_b = rho_r * bias[r, b] + innovation_r[b] * normals[r, pos, b]
                                bias[r, b] = bias_b
                                perceived[r, b] = (hist[r, seen % hist_slots, b] + bias_b
                                                   + perception_r[b] * normals[r, pos, n_y + b])
            if record:
                for b in range(n_y):
                    ys[r, k, b] = state[r, yd + b]
                for a in range(n_u):
                    us[r, k, a] = state[r, uo + a]
            k += 1
            if ran_out:
                stopped += 1
                break
        k_next[r] = k
    return stopped
