"""Compiled open-loop rollout for scalar plants (the paper's car); tested equal to the numpy loop."""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True)
def open_loop_scalar(x0, w, v, a, b, c, ref, gain, u_max, xs, ys_true, us):
    """``x+ = a x + b u + w``, ``y = c x + v``, ``u = clip(gain (ref - y), +-u_max)`` on the undelayed ``y``.

    Arrays are run-major (n_runs, n); returns the state after the last step per run.
    """
    n_runs, n = w.shape
    x_end = np.empty(n_runs)
    for r in prange(n_runs):
        x = x0[r]
        for k in range(n):
            xs[r, k] = x
            y = x * c + v[r, k]
            ys_true[r, k] = y
            u = gain * (ref - y)
            if u > u_max:
                u = u_max
            elif u < -u_max:
                u = -u_max
            us[r, k] = u
            x = x * a + u * b + w[r, k]
        x_end[r] = x
    return x_end
