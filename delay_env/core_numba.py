"""Compiled step of :class:`delay_env.core.LoopCore` for scalar plants; tested bit for bit equal to the numpy
path.

Layout: ``state[:, 0:4]`` = x, y_true, delivered, u; ``clock[:, 0:4]`` = step t, channel clock, noise
position, the run's closing step (the first step on the delivered measurement; -1: never); ``ring`` (n,
capacity + 1) and ``first`` (n,) the channel; each run's loop (:mod:`delay_env.run_loops`, (n,) arrays) =
``a``, ``b``, ``ref``, ``gain``, the ``cruise_gain`` on the delivered measurement, ``u_max``, the driver's
``lag``, the AR(1) coefficient ``rho`` of his estimation error, its innovation std and the std of his
observation noise; ``c``, ``capacity``, ``noise_after`` (the sensor noise is drawn after the channel) and
``human`` are shared; noise ``w``, ``v`` run-major (n, block). ``clean`` (n,) holds the noise-free output C
x_t; the human driver's ``hist`` (n, largest lag + 1) the last outputs, ``bias`` (n,) his estimation error
b_t, ``perceived`` (n,) his perception z_t, ``pb``, ``pe`` (n, block) the standard normals of b and of the
observation noise (unused for the paper's controller). One flat loop per run (helper functions inlined by
hand: numba's inlining made this loop ten times slower).
"""

from __future__ import annotations

from numba import njit


@njit(cache=True)
def step_runs(delay, k_next, active, state, clock, ring, first, w, v, a_run, b_run, c, ref_run, gain_run, cruise_run,
              u_max_run, capacity, noise_after, human, lag_run, rho_run, innovation_run, perception_run, deliver_first,
              xs, ys_true, ys, us, clean, hist, bias, perceived, pb, pe):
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
    slots = capacity + 1
    block = w.shape[1]
    n_runs, n_steps = delay.shape
    record = xs.shape[1] > 0
    stopped = 0
    for r in range(n_runs):
        k = k_next[r]
        closed_from = clock[r, 3]
        a, b, ref, gain, cruise_gain, u_max = a_run[r], b_run[r], ref_run[r], gain_run[r], cruise_run[r], u_max_run[r]
        lag, rho, innovation_std, perception_std = lag_run[r], rho_run[r], innovation_run[r], perception_run[r]
        hist_slots = lag + 1  # b_0 (its stationary std) is drawn by the caller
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
