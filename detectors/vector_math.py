"""Compiled helpers of the learned detectors' kernels, loops that the compiler vectorizes (numba).

- :func:`exp_nonpositive`: ``exp`` of many non-positive numbers. A call of ``np.exp`` inside a compiled
  loop is a scalar libm call, which keeps the whole loop scalar; a GRU's gates spent half their time there.
  It computes ``exp(x)`` for ``x <= 0`` with additions and multiplications only (Cody-Waite reduction
  ``x = k ln 2 + r``, ``|r| <= ln 2 / 2``, Taylor polynomial of degree 13, then ``2^k`` built from its bits),
  so every CPU gives the same bits and the loop runs on SIMD lanes: within 1 ulp of ``np.exp`` for results
  >= 2^-1022 (tested), 0 below -708 (where ``exp`` is subnormal or 0), NaN for NaN.
- :func:`add_products`: ``out += x @ w_t``, every output's sum in the order of the inputs (the same bits as
  one input at a time), four inputs per pass over the outputs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

LOG2E = 1.4426950408889634
#: fdlibm's split of ln 2: ``k * LN2_HI`` is exact for the |k| <= 1022 used here
LN2_HI = 6.93147180369123816490e-01
LN2_LO = 1.90821492927058770002e-10
#: 2^52 + 1023: ``k + BIASED`` holds the biased exponent of ``2^k`` in its low bits
BIASED = 4503599627370496.0 + 1023.0
#: below it the result is 0 (``exp(-708)`` = 3.3e-308, the smallest normal number is 2.2e-308)
SMALLEST = -708.0
#: 1 / n!, n = 0..13: the truncation error on |r| <= ln 2 / 2 is below 2e-17 relative
_C = tuple(1.0 / math.factorial(n) for n in range(14))


@njit(cache=True, inline="always")
def exp_nonpositive(values, scale, n):  # pragma: no cover - compiled
    """``values[:n] = exp(values[:n])`` in place, for values <= 0; ``scale`` a float64 work array (>= n)."""
    for j in range(n):
        x = values[j]
        tiny = x < SMALLEST
        x = SMALLEST if tiny else x
        k = np.floor(x * LOG2E + 0.5)
        r = (x - k * LN2_HI) - k * LN2_LO
        p = _C[13]
        for i in range(12, -1, -1):  # Horner, unrolled by the compiler
            p = p * r + _C[i]
        values[j] = 0.0 if tiny else p
        scale[j] = k + BIASED
    bits = scale.view(np.int64)
    for j in range(n):
        bits[j] = bits[j] << 52  # 2^52's exponent shifted out: the bits of 2^k
    for j in range(n):
        values[j] *= scale[j]


@njit(cache=True, inline="always")
def add_products(out, x, n, w_t):  # pragma: no cover - compiled
    """``out[j] += sum_i x[i] w_t[i, j]`` over ``i < n``, each sum in the order of ``i`` (as a loop over one
    input at a time computes it), four inputs per pass over the outputs, so each ``out[j]`` is loaded and
    stored a quarter as often. Works in the dtype of its arguments (float32 for the PPO policy)."""
    m = w_t.shape[1]
    i = 0
    while i + 4 <= n:
        x0, x1, x2, x3 = x[i], x[i + 1], x[i + 2], x[i + 3]
        for j in range(m):
            out[j] = (((out[j] + x0 * w_t[i, j]) + x1 * w_t[i + 1, j]) + x2 * w_t[i + 2, j]) + x3 * w_t[i + 3, j]
        i += 4
    for rest in range(i, n):
        xi = x[rest]
        for j in range(m):
            out[j] += xi * w_t[rest, j]
