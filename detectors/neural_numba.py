"""Compiled GRU steps of :class:`detectors.neural.NeuralDelayDetector` (numba).

Each run is computed on its own, in the same order of operations whatever the batch, so a run's numbers
do not depend on the other runs; :func:`detectors.neural.gru_step` is the readable numpy reference (the
test suite checks both against each other and against torch).
"""

from __future__ import annotations

import numba
import numpy as np

from detectors.base import stops_at


@numba.njit(cache=True)
def _sigmoid(x):
    if x >= 0.0:
        return 1.0 / (1.0 + np.exp(-x))
    z = np.exp(x)
    return z / (1.0 + z)


@numba.njit(cache=True)
def gru_steps(h, lagged, current, weight_ih_t, weight_hh_t, bias_ih, bias_hh, head_weight, head_bias, probability,
              stop_level, stop_after):
    """Advance every run over T steps from its hidden state ``h`` (n_runs, H), in place; write
    ``sigmoid(logit)`` to ``probability`` (n_runs, T). Run ``r`` ends at its first step ``t >= stop_after[r]``
    whose probability reaches ``stop_level``, the later values that one (:class:`detectors.base.Stop`).

    The input of step t is the window of ``lagged`` (n_runs, T + window - 1, Fw) ending at step t, newest
    first, then ``current[:, t]`` (n_runs, T, Fc): :func:`detectors.neural.gru_inputs`' order, read in place
    instead of stacked. Weights transposed: (window Fw + Fc, 3H) and (H, 3H)."""
    n_runs, n_steps, n_current = current.shape
    n_windowed = lagged.shape[2]
    window = lagged.shape[1] - n_steps + 1
    n_hidden = h.shape[1]
    n_gates = 3 * n_hidden
    gi = np.empty(n_gates)
    gh = np.empty(n_gates)
    for r in range(n_runs):
        for t in range(n_steps):
            gi[:] = bias_ih
            for lag in range(window):
                for f in range(n_windowed):
                    xk = lagged[r, t + window - 1 - lag, f]
                    w = weight_ih_t[lag * n_windowed + f]
                    for j in range(n_gates):
                        gi[j] += w[j] * xk
            for f in range(n_current):
                xk = current[r, t, f]
                w = weight_ih_t[window * n_windowed + f]
                for j in range(n_gates):
                    gi[j] += w[j] * xk
            gh[:] = bias_hh
            for k in range(n_hidden):
                hk = h[r, k]
                w = weight_hh_t[k]
                for j in range(n_gates):
                    gh[j] += w[j] * hk
            logit = head_bias
            for j in range(n_hidden):
                reset = _sigmoid(gi[j] + gh[j])
                update = _sigmoid(gi[n_hidden + j] + gh[n_hidden + j])
                new = np.tanh(gi[2 * n_hidden + j] + reset * gh[2 * n_hidden + j])
                h[r, j] = (1.0 - update) * new + update * h[r, j]
                logit += head_weight[j] * h[r, j]
            probability[r, t] = _sigmoid(logit)
            if stops_at(probability[r], t, stop_after[r], stop_level):
                break

