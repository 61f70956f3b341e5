"""focus_map: one slice's focus map, the one the batch's volume and the stream's slices are made of."""
from __future__ import annotations

import numpy as np
import pytest

from hdrsff.focus import focus_volume
from hdrsff.focus.aggregate import edge_aware_volume, focus_map
from hdrsff.stages import focus_volume_of


def _stack(seed=0, p=4, h=40, w=56):
    rng = np.random.default_rng(seed)
    base = rng.random((h, w)).astype(np.float32)
    return np.stack([np.clip(base * (0.5 + 0.1 * k) + 0.05 * rng.standard_normal((h, w)), 0, 1)
                     for k in range(p)]).astype(np.float32)


@pytest.mark.parametrize("op", ["SML", "TENG", "GLVA", "LAPV"])
def test_edge_map_is_the_slice_of_the_edge_aware_volume(op):
    st = _stack()
    vol = edge_aware_volume(st, op, 9)
    for k in range(len(st)):
        np.testing.assert_array_equal(focus_map(st[k], op, 9, "edge"), vol[k])
    np.testing.assert_array_equal(focus_volume_of(st, op, 9, "edge"), vol)


@pytest.mark.parametrize("op", ["SML", "GLVA"])
def test_box_map_is_the_operator_as_defined(op):
    st = _stack(1)
    vol = focus_volume(st, op, 7)
    for k in range(len(st)):
        np.testing.assert_array_equal(focus_map(st[k], op, 7, "box"), vol[k])
    np.testing.assert_array_equal(focus_volume_of(st, op, 7, "box"), vol)


def test_stack_operators_have_no_map_of_one_slice():
    st = _stack(2)
    with pytest.raises(ValueError, match="stack operator"):
        focus_map(st[0], "LAP3", 9)
    np.testing.assert_array_equal(focus_volume_of(st, "LAP3", 9), focus_volume(st, "LAP3", 9))
    with pytest.raises(ValueError, match="aggregation"):
        focus_map(st[0], "SML", 9, "gauss")
