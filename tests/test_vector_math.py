"""The compiled vector helpers of the learned detectors (detectors.vector_math) against numpy."""

import numpy as np
import pytest

from detectors.vector_math import SMALLEST, add_products, exp_nonpositive


def exp_of(x: np.ndarray) -> np.ndarray:
    values = np.array(x, dtype=float)
    exp_nonpositive(values, np.empty(values.size), values.size)
    return values


def test_within_one_ulp_of_numpy_on_the_whole_normal_range():
    rng = np.random.default_rng(0)
    x = -np.concatenate([rng.uniform(0, 708, 200_000), rng.uniform(0, 1, 100_000), rng.uniform(0, 1e-6, 10_000),
                         np.arange(0, 708) * np.log(2) / 2])  # the reduction's boundaries, k ln2 / 2
    got, expected = exp_of(x), np.exp(x)
    ulps = np.abs(got - expected) / np.spacing(expected)
    assert ulps.max() <= 1.0 and np.mean(got == expected) > 0.85


def test_edges_zero_below_the_normal_range_and_nan():
    got = exp_of(np.array([0.0, -0.0, -5e-324, SMALLEST, np.nextafter(SMALLEST, -np.inf), -745.2, -np.inf, np.nan]))
    assert got[:3].tolist() == [1.0, 1.0, 1.0]
    assert abs(got[3] - np.exp(SMALLEST)) <= np.spacing(np.exp(SMALLEST))
    assert got[4:7].tolist() == [0.0, 0.0, 0.0] and np.isnan(got[7])


def test_textbook_values():
    np.testing.assert_allclose(exp_of(np.array([-1.0, -10.0, -100.0])),
                               [0.36787944117144233, 4.5399929762484854e-05, 3.720075976020836e-44], rtol=2.3e-16)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_add_products_sums_each_output_in_input_order_bit_for_bit(dtype):
    rng = np.random.default_rng(1)
    for n in range(10):  # below, at and past the four-input passes
        x, w = rng.normal(size=n).astype(dtype), rng.normal(size=(n, 7)).astype(dtype)
        start = rng.normal(size=7).astype(dtype)
        expected = start.copy()
        for i in range(n):  # one input at a time, each product and sum rounded to the dtype
            expected = (expected + x[i] * w[i]).astype(dtype)
        out = start.copy()
        add_products(out, x, n, w)
        assert out.dtype == dtype
        np.testing.assert_array_equal(out, expected)
