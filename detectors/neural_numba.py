"""Compiled GRU steps of :class:`detectors.neural.NeuralDelayDetector` (numba).

Each run is computed on its own, in the same order of operations whatever the batch, so a run's numbers
do not depend on the other runs. The gates' sigmoids and tanh come from ``exp(-|x|)`` computed by
:func:`detectors.vector_math.exp_nonpositive` (vectorized, within 1 ulp of ``np.exp``), so
:func:`detectors.neural.gru_step`, the readable numpy reference, agrees to ~1e-15 (the test suite checks both
against each other and against torch).
"""

from __future__ import annotations

import numba
import numpy as np

from detectors.base import stops_at
from detectors.vector_math import add_products, exp_nonpositive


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
    first, then ``current[:, t]`` (n_runs, T, Fc): :func:`detectors.neural.gru_inputs`' order, gathered
    step by step into one input vector. Weights transposed: (window Fw + Fc, 3H) and (H, 3H)."""
    n_runs, n_steps, n_current = current.shape
    n_windowed = lagged.shape[2]
    window = lagged.shape[1] - n_steps + 1
    n_hidden = h.shape[1]
    n_gates = 3 * n_hidden
    n_inputs = window * n_windowed + n_current
    inputs, gi, gh = np.empty(n_inputs), np.empty(n_gates), np.empty(n_gates)
    two = 2 * n_hidden  # the reset and update gates
    pre, e, scale, gate = np.empty(two), np.empty(two), np.empty(two), np.empty(two)
    for r in range(n_runs):
        for t in range(n_steps):
            for lag in range(window):  # the input, newest window step first, then the current features
                for f in range(n_windowed):
                    inputs[lag * n_windowed + f] = lagged[r, t + window - 1 - lag, f]
            for f in range(n_current):
                inputs[window * n_windowed + f] = current[r, t, f]
            gi[:] = bias_ih
            add_products(gi, inputs, n_inputs, weight_ih_t)
            gh[:] = bias_hh
            add_products(gh, h[r], n_hidden, weight_hh_t)
            # the gates, each nonlinearity from exp(-|x|) in one vectorized loop (detectors.vector_math)
            for j in range(two):
                pre[j] = gi[j] + gh[j]
                e[j] = -abs(pre[j])
            exp_nonpositive(e, scale, two)
            for j in range(two):  # sigmoid: 1 / (1 + e^-x) for x >= 0, e^x / (1 + e^x) below
                gate[j] = (1.0 if pre[j] >= 0 else e[j]) / (1.0 + e[j])
            for j in range(n_hidden):
                pre[j] = gi[two + j] + gate[j] * gh[two + j]
                e[j] = -2.0 * abs(pre[j])
            exp_nonpositive(e, scale, n_hidden)
            for j in range(n_hidden):  # tanh(x) = sign(x) (1 - e^-2|x|) / (1 + e^-2|x|)
                new = (1.0 - e[j]) / (1.0 + e[j])
                new = new if pre[j] >= 0 else -new
                update = gate[n_hidden + j]
                h[r, j] = (1.0 - update) * new + update * h[r, j]
            logit = head_bias
            for j in range(n_hidden):
                logit += head_weight[j] * h[r, j]
            probability[r, t] = _sigmoid(logit)
            if stops_at(probability[r], t, stop_after[r], stop_level):
                break

