"""Compiled step of :class:`delay_env.core.LoopCore` for scalar plants; tested equal to the numpy path.

Layout: ``state[:, 0:4]`` = x, y_true, delivered, u; ``clock[:, 0:4]`` = step t, channel clock, noise
position, the run's closing step (the first step on the delivered measurement; -1: never); ``ring``
(n, capacity + 1) and ``first`` (n,) the channel; ``par`` = a, b, c, ref, gain, u_max, the controller's
closed_loop_from (-1: never; unused here, each run's closing step is ``clock[r, 3]``), capacity, cruise
gain (the gain on the delivered measurement), noise after the channel (0/1), human driver (0/1), lag,
AR(1) coefficient of the driver's estimation error, its stationary std, its innovation std, the std of
his observation noise; noise ``w``, ``v`` run-major
(n, block). ``clean`` (n,) holds the noise-free output C x_t; the human driver's ``hist`` (n, lag + 1)
the last outputs, ``bias`` (n,) his estimation error b_t, ``perceived`` (n,) his perception z_t, ``pb``,
``pe`` (n, block) the standard normals of b and of the observation noise (unused for the paper's
controller). One flat loop per run (helper functions inlined by hand: numba's inlining made this loop ten
times slower).
"""

from __future__ import annotations

from numba import njit


@njit(cache=True)
def step_runs(delay, k_next, active, state, clock, ring, first, w, v, par, deliver_first, xs, ys_true, ys, us,
              clean, hist, bias, perceived, pb, pe):
    """Advance every run ``r`` through steps ``k_next[r] ... n_steps - 1`` with delays ``delay[r, k]``.

    Each step delivers then moves (``deliver_first``: the attack env and the simulator) or moves then
    delivers the new measurement (the detect env). Moving applies u_t, advances x and measures y_true --
    unless the run's noise block ran out: then the run stops there, without that measurement (nor, when
    delivering after the move, that delivery); the caller refills, measures, delivers and calls again.
    Rows outside ``active`` draw no noise. ``xs``, ``ys_true`` record x and y_true before each step, ``ys``,
    ``us`` the delivered y and the input after it ((n_runs, n_steps) arrays, or (n_runs, 0) for none).
    Runs are independent, so each is advanced through all its steps at once (cache friendly).

    ``k_next`` is updated in place (``n_steps`` for a finished run). Returns the number of runs stopped
    by their noise block, or -(r + 1) if run r's delay exceeds the channel capacity (run r then stops
    before that step).
    """
    a, b, c, ref, gain, u_max = par[0], par[1], par[2], par[3], par[4], par[5]  # par[6]: see clock[r, 3]
    capacity = int(par[7])
    cruise_gain = par[8]
    noise_after = par[9] != 0.0
    human = par[10] != 0.0
    lag = int(par[11])
    rho, innovation_std, perception_std = par[12], par[14], par[15]  # par[13]: b_0 std, drawn by the caller
    hist_slots = lag + 1
    slots = capacity + 1
    block = w.shape[1]
    n_runs, n_steps = delay.shape
    record = xs.shape[1] > 0
    stopped = 0
    for r in range(n_runs):
        k = k_next[r]
        closed_from = clock[r, 3]
        while k < n_steps:
            d = delay[r, k]
            if d < 0 or (d > capacity and clock[r, 1] - d >= 0):
                k_next[r] = k
                return -(r + 1)
            if record:
                xs[r, k] = state[r, 0]
                ys_true[r, k] = state[r, 1]
            ran_out = False
            for phase in range(2):
                if (phase == 0) == deliver_first:  # deliver y_true (or C x) through the channel
                    if ran_out:
                        continue  # not measured yet: the caller delivers after refilling
                    tc = clock[r, 1]
                    y_in = clean[r] if noise_after else state[r, 1]
                    if tc == 0:
                        first[r] = y_in
                    ring[r, tc % slots] = y_in
                    src = tc - d
                    if src < 0:
                        src = 0
                    y_out = first[r] if tc - src >= slots else ring[r, src % slots]
                    if noise_after:
                        y_out = y_out + v[r, clock[r, 2]]
                    state[r, 2] = y_out
                    clock[r, 1] = tc + 1
                else:  # move
                    t = clock[r, 0]
                    if closed_from >= 0 and t >= closed_from:
                        u = cruise_gain * (ref - state[r, 2])
                    elif human:
                        u = gain * (ref - perceived[r])
                    else:
                        u = gain * (ref - state[r, 1])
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
                        ran_out = True
                    else:
                        cx = x * c
                        clean[r] = cx
                        state[r, 1] = cx + v[r, pos]
                        if human:  # perception z_{t+1} = C x_{max(t+1-lag, 0)} + b_{t+1} + e_{t+1}
                            t1 = t + 1
                            hist[r, t1 % hist_slots] = cx
                            bias_r = rho * bias[r] + innovation_std * pb[r, pos]
                            bias[r] = bias_r
                            seen = t1 - lag
                            if seen < 0:
                                seen = 0
                            perceived[r] = hist[r, seen % hist_slots] + bias_r + perception_std * pe[r, pos]
            if record:
                ys[r, k] = state[r, 2]
                us[r, k] = state[r, 3]
            k += 1
            if ran_out:
                stopped += 1
                break
        k_next[r] = k
    return stopped
