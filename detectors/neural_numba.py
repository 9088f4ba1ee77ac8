"""Compiled GRU steps of :class:`detectors.neural.NeuralDelayDetector` (numba).

Each run is computed on its own, in the same order of operations whatever the batch, so a run's numbers
do not depend on the other runs; :func:`detectors.neural.gru_step` is the readable numpy reference (the
test suite checks both against each other and against torch).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def _sigmoid(x):
    if x >= 0.0:
        return 1.0 / (1.0 + np.exp(-x))
    z = np.exp(x)
    return z / (1.0 + z)


@numba.njit(cache=True)
def gru_steps(h, features, weight_ih_t, weight_hh_t, bias_ih, bias_hh, head_weight, head_bias, probability):
    """Advance every run over ``features`` (n_runs, T, F) from its hidden state ``h`` (n_runs, H), in place;
    write ``sigmoid(logit)`` to ``probability`` (n_runs, T). Weights transposed: (F, 3H) and (H, 3H)."""
    n_runs, n_steps, n_features = features.shape
    n_hidden = h.shape[1]
    gi = np.empty(3 * n_hidden)
    gh = np.empty(3 * n_hidden)
    for r in range(n_runs):
        for t in range(n_steps):
            gi[:] = bias_ih
            for k in range(n_features):
                xk = features[r, t, k]
                for j in range(3 * n_hidden):
                    gi[j] += weight_ih_t[k, j] * xk
            gh[:] = bias_hh
            for k in range(n_hidden):
                hk = h[r, k]
                for j in range(3 * n_hidden):
                    gh[j] += weight_hh_t[k, j] * hk
            logit = head_bias
            for j in range(n_hidden):
                reset = _sigmoid(gi[j] + gh[j])
                update = _sigmoid(gi[n_hidden + j] + gh[n_hidden + j])
                new = np.tanh(gi[2 * n_hidden + j] + reset * gh[2 * n_hidden + j])
                h[r, j] = (1.0 - update) * new + update * h[r, j]
                logit += head_weight[j] * h[r, j]
            probability[r, t] = _sigmoid(logit)
