"""Compiled steps of :class:`delay_env.envs.core.LoopCore` for scalar plants; tested equal to the numpy path.

Layout: ``state[:, 0:4]`` = x, y_true, delivered, u; ``clock[:, 0:3]`` = step t, channel clock, noise
position; ``ring`` (n, capacity + 1) and ``first`` (n,) the channel; ``par`` = a, b, c, ref, gain, u_max,
closed_loop_from (-1: never), capacity; noise ``w``, ``v`` time-major (block, n).
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, inline="always")
def _deliver(r, d, state, clock, ring, first, slots):
    tc = clock[r, 1]
    y_true = state[r, 1]
    if tc == 0:
        first[r] = y_true
    ring[r, tc % slots] = y_true
    src = tc - d
    if src < 0:
        src = 0
    state[r, 2] = first[r] if tc - src >= slots else ring[r, src % slots]
    clock[r, 1] = tc + 1


@njit(cache=True, inline="always")
def _move(r, active, state, clock, w, v, par):
    """Returns True if the run's noise block ran out (then y_true is left for the caller to measure)."""
    a, b, c, ref, gain, u_max, closed_from = par[0], par[1], par[2], par[3], par[4], par[5], par[6]
    t = clock[r, 0]
    y_used = state[r, 2] if (closed_from >= 0 and t >= closed_from) else state[r, 1]
    u = gain * (ref - y_used)
    if u > u_max:
        u = u_max
    elif u < -u_max:
        u = -u_max
    state[r, 3] = u
    pos = clock[r, 2]
    x = state[r, 0] * a + u * b + w[pos, r]
    state[r, 0] = x
    clock[r, 0] = t + 1
    if active:
        pos += 1
        clock[r, 2] = pos
    if pos == w.shape[0]:
        return True
    state[r, 1] = x * c + v[pos, r]
    return False


@njit(cache=True)
def _check(delay, clock, capacity):
    for r in range(delay.shape[0]):
        d = delay[r]
        if d < 0 or (d > capacity and clock[r, 1] - d >= 0):
            return r
    return -1


@njit(cache=True)
def deliver_then_move(delay, active, state, clock, ring, first, w, v, par):
    """One step of every run: deliver y_true_t with ``delay``, then move (the attack env's order).

    Returns -(r + 1) if run r's delay exceeds the channel capacity (nothing changed), else the number of
    runs whose noise block ran out (the caller refills and measures them).
    """
    capacity = int(par[7])
    bad = _check(delay, clock, capacity)
    if bad >= 0:
        return -(bad + 1)
    refills = 0
    for r in range(state.shape[0]):
        _deliver(r, delay[r], state, clock, ring, first, capacity + 1)
        refills += _move(r, active[r], state, clock, w, v, par)
    return refills


@njit(cache=True)
def move_then_deliver(delay, active, state, clock, ring, first, w, v, par):
    """Move every run, then deliver its new y_true with ``delay`` (the detect env's order).

    Runs whose noise block runs out are neither measured nor delivered (count returned: the caller
    refills, measures and delivers them); -(r + 1) if run r's delay exceeds the capacity.
    """
    capacity = int(par[7])
    refills = 0
    for r in range(state.shape[0]):
        refills += _move(r, active[r], state, clock, w, v, par)
    bad = _check(delay, clock, capacity)
    if bad >= 0:
        return -(bad + 1)
    for r in range(state.shape[0]):
        if clock[r, 2] != w.shape[0]:
            _deliver(r, delay[r], state, clock, ring, first, capacity + 1)
    return refills
