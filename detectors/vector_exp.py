"""``exp`` of many non-positive numbers in one loop that the compiler vectorizes (numba).

A call of ``np.exp`` inside a compiled loop is a scalar libm call, which keeps the whole loop scalar; a GRU's
gates spend half their time there. :func:`exp_nonpositive` computes ``exp(x)`` for ``x <= 0`` with additions
and multiplications only (Cody-Waite reduction ``x = k ln 2 + r``, ``|r| <= ln 2 / 2``, Taylor polynomial of
degree 13, then ``2^k`` built from its bits), so every CPU gives the same bits and the loop runs on SIMD
lanes: within 1 ulp of ``np.exp`` for results >= 2^-1022 (tested), 0 below -708 (where ``exp`` is subnormal
or 0), NaN for NaN.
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
