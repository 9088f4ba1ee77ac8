"""Compiled step of :class:`delay_env.core.LoopCore` for scalar plants; tested equal to the numpy path.

Layout: ``state[:, 0:4]`` = x, y_true, delivered, u; ``clock[:, 0:3]`` = step t, channel clock, noise
position; ``ring`` (n, capacity + 1) and ``first`` (n,) the channel; ``par`` = a, b, c, ref, gain, u_max,
closed_loop_from (-1: never), capacity; noise ``w``, ``v`` run-major (n, block). One flat loop per run
(helper functions inlined by hand: numba's inlining made this loop ten times slower).
"""

from __future__ import annotations

from numba import njit


@njit(cache=True)
def step_runs(delay, active, state, clock, ring, first, w, v, par, deliver_first):
    """One step of every run: deliver then move (``deliver_first``, the attack env and the simulator) or
    move then deliver the new measurement (the detect env).

    Moving applies u_t, advances x and measures y_true (unless the run's noise block ran out: then neither
    the measurement nor, when delivering after the move, the delivery happens -- the caller refills,
    measures and delivers). Rows outside ``active`` draw no noise. Returns -(r + 1) if run r's delay
    exceeds the channel capacity (checked before anything changes), else the number of runs to refill.
    """
    a, b, c, ref, gain, u_max, closed_from = par[0], par[1], par[2], par[3], par[4], par[5], par[6]
    capacity = int(par[7])
    slots = capacity + 1
    block = w.shape[1]
    n_runs = state.shape[0]
    for r in range(n_runs):
        d = delay[r]
        if d < 0 or (d > capacity and clock[r, 1] - d >= 0):
            return -(r + 1)
    refills = 0
    for r in range(n_runs):
        for phase in range(2):
            if (phase == 0) == deliver_first:  # deliver y_true through the channel
                if not deliver_first and clock[r, 2] == block:
                    continue  # not measured yet: the caller delivers after refilling
                tc = clock[r, 1]
                y_true = state[r, 1]
                if tc == 0:
                    first[r] = y_true
                ring[r, tc % slots] = y_true
                src = tc - delay[r]
                if src < 0:
                    src = 0
                state[r, 2] = first[r] if tc - src >= slots else ring[r, src % slots]
                clock[r, 1] = tc + 1
            else:  # move
                t = clock[r, 0]
                y_used = state[r, 2] if (closed_from >= 0 and t >= closed_from) else state[r, 1]
                u = gain * (ref - y_used)
                if u > u_max:
                    u = u_max
                elif u < -u_max:
                    u = -u_max
                state[r, 3] = u
                pos = clock[r, 2]
                x = state[r, 0] * a + u * b + w[r, pos]
                state[r, 0] = x
                clock[r, 0] = t + 1
                if active[r]:
                    pos += 1
                    clock[r, 2] = pos
                if pos == block:
                    refills += 1
                else:
                    state[r, 1] = x * c + v[r, pos]
    return refills
