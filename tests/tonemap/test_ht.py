"""The HT statistics shared by the global and local operators (hdrsff.tonemap._ht)."""
import math

import numpy as np
import pytest

from hdrsff.tonemap import _ht
from hdrsff.tonemap import global_ops as g
from hdrsff.tonemap import local_ops as lo


def test_one_implementation_serves_both_operator_modules():
    assert g.log_mean is lo.log_mean is _ht.log_mean
    assert g.ht_quantile is lo.max_quart is _ht.max_quart
    assert g.reinhard_alpha is lo._reinhard_alpha is _ht.reinhard_alpha
    assert g.reinhard_white_point is lo._reinhard_white is _ht.reinhard_white_point


def test_log_mean_is_accumulated_in_double_precision():
    # float32 input with 7 decades of range: the float64 result of HT's formula, to double precision
    rng = np.random.default_rng(3)
    v = (10.0 ** rng.uniform(-4, 3, 200_000)).astype(np.float32)
    ref = math.exp(float(np.mean(np.log(v.astype(np.float64) + 1e-6))))
    assert _ht.log_mean(v) == pytest.approx(ref, rel=1e-12)
    assert _ht.log_mean(np.array([-1.0, 4.0])) == pytest.approx(math.sqrt(1e-6 * (4 + 1e-6)), rel=1e-12)  # < 0 counts as 0


def test_max_quart_clamps_p_and_rejects_empty_or_nan():
    v = np.array([5.0, 1.0, 4.0, 2.0, 3.0])
    assert _ht.max_quart(v, -0.5) == 1.0 and _ht.max_quart(v, 1.5) == 5.0
    with pytest.raises(ValueError):
        _ht.max_quart(np.array([]), 0.5)
    with pytest.raises(ValueError):
        _ht.max_quart(v, float("nan"))


def test_stat_values_selects_the_mask_and_checks_it():
    a = np.arange(12.0).reshape(3, 4)
    m = a % 2 == 0
    np.testing.assert_array_equal(_ht.stat_values(a, m), a[m])
    np.testing.assert_array_equal(_ht.stat_values(a, None), a.ravel())
    with pytest.raises(ValueError):
        _ht.stat_values(a, np.ones((4, 3), bool))
    with pytest.raises(ValueError):
        _ht.stat_values(a, np.zeros((3, 4), bool))
