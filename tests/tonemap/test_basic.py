"""Stack-global statistics of hdrsff.tonemap.basic."""
import numpy as np
import pytest

from hdrsff.tonemap.basic import quantiles, relative_epsilon, stack_quantiles


@pytest.mark.parametrize("case", ["lognormal", "ties", "zeros", "constant", "nan", "inf", "small", "float64"])
def test_quantiles_equal_numpy_bit_for_bit(case):
    rng = np.random.default_rng(hash(case) % 2**32)
    n = 300 if case == "small" else 1_000_003
    v = rng.lognormal(0.0, 2.0, n).astype(np.float64 if case == "float64" else np.float32)
    if case == "ties":
        v = np.round(v, 1)
    elif case == "zeros":
        v[: n // 2] = 0
    elif case == "constant":
        v[:] = 0.25
    elif case == "nan":
        v[12345] = np.nan
    elif case == "inf":
        v[7] = np.inf
    qs = [0.0, 1e-6, 0.001, 0.01, 0.25, 0.5, 0.9, 0.999, 1.0]
    got = quantiles(v, qs)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, np.quantile(v, np.asarray(qs)))
    np.testing.assert_array_equal(quantiles(v, qs[3:4]), np.quantile(v, np.asarray(qs[3:4])))


def test_stack_quantiles_and_epsilon_use_the_mask_and_the_whole_stack():
    rng = np.random.default_rng(1)
    stack = rng.lognormal(0.0, 1.5, (6, 200, 300)).astype(np.float32)
    mask = rng.random((200, 300)) > 0.3
    np.testing.assert_array_equal(stack_quantiles(stack, (0.01, 0.99), mask),
                                  np.quantile(stack[:, mask], (0.01, 0.99)))
    assert relative_epsilon(stack) == 1e-6 * float(np.quantile(stack, np.array([0.999]))[0])
    assert relative_epsilon(np.zeros((2, 3, 3), np.float32)) == float(np.finfo(np.float32).tiny)
