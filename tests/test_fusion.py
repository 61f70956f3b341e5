"""All-in-focus fusion: sharper than any slice, no halo at depth steps, range and colour handling."""
from __future__ import annotations

import numpy as np
import pytest

from _synth import modified_laplacian_volume, synth_stack
from hdrsff.focus.depth import DepthResult, estimate_depth
from hdrsff.fusion import all_in_focus


def _rmse(a, b, c=9):
    e = (np.asarray(a, np.float64) - b)[c:-c, c:-c]
    return float(np.sqrt(np.mean(e * e)))


def _truth_result(s, vol):
    """A DepthResult holding the true depth (to test the fusion alone)."""
    h = s.height
    return DepthResult(depth=h, index=np.rint(s.height_index).astype(np.int32), subslice=s.height_index,
                       reliability=np.full(h.shape, 30, np.float32), reliable=np.ones(h.shape, bool),
                       peak=vol.max(0), sigma=np.ones(h.shape, np.float32), z=s.z)


@pytest.fixture(scope="module")
def cone():
    s = synth_stack((96, 96), 15, surface="cone", blur=1.0, noise=0.005, quantize=True, seed=2)
    vol = modified_laplacian_volume(s.stack)
    return s, vol, estimate_depth(vol, s.z)


def test_all_in_focus_closer_to_sharp_texture_than_any_slice(cone):
    s, vol, r = cone
    best_slice = min(_rmse(sl, s.texture) for sl in s.stack)
    for method in ("gauss", "fstack"):
        aif = all_in_focus(s.stack, vol, r, method=method)
        assert aif.shape == s.texture.shape and aif.dtype == np.float32
        assert _rmse(aif, s.texture) < 0.5 * best_slice, method
    # the Gaussian weights are as good as a hard pick of the nearest slice (within 10 %)
    soft = _rmse(all_in_focus(s.stack, vol, r), s.texture)
    pick = np.rint(r.filled_index()).astype(int)
    nearest = _rmse(np.take_along_axis(s.stack, pick[None], 0)[0], s.texture)
    assert soft < 1.1 * nearest


def test_no_halo_at_depth_step():
    s = synth_stack((96, 128), 15, surface="step", blur=1.0, quantize=True, seed=8)  # step at x = 64
    vol = modified_laplacian_volume(s.stack)
    cols_near = slice(56, 72)
    cols_far = slice(10, 40)
    # with the true depth the error next to the step is that of a flat region
    aif = all_in_focus(s.stack, vol, _truth_result(s, vol))
    e = (aif - s.texture) ** 2
    near, far = np.sqrt(e[:, cols_near].mean()), np.sqrt(e[:, cols_far].mean())
    assert near < 1.5 * far + 1e-3
    # with the estimated depth: wherever that depth is right, still no halo next to the step
    r = estimate_depth(vol, s.z)
    aif = all_in_focus(s.stack, vol, r)
    e = (aif - s.texture) ** 2
    ok = np.abs(r.depth - s.height) < 0.3
    band = np.zeros_like(ok)
    band[:, cols_near] = True
    far_m = np.zeros_like(ok)
    far_m[:, cols_far] = True
    assert (ok & band).sum() > 0.5 * band.sum()
    assert np.sqrt(e[ok & band].mean()) < 1.5 * np.sqrt(e[ok & far_m].mean()) + 1e-3
    # a box blur of the fused image across the step would smear: compare with the slices there
    assert np.sqrt(e[ok & band].mean()) < 0.1 * min(_rmse(sl, s.texture) for sl in s.stack)


def test_range_colour_and_exact_slice():
    s = synth_stack((48, 48), 9, surface="plane", blur=1.0, seed=4)
    vol = modified_laplacian_volume(s.stack)
    r = estimate_depth(vol, s.z)
    grey = all_in_focus(s.stack, vol, r)
    assert (grey >= s.stack.min(0) - 1e-6).all() and (grey <= s.stack.max(0) + 1e-6).all()
    rgb = np.stack([s.stack, 0.5 * s.stack, 1 - s.stack], axis=-1)
    col = all_in_focus(rgb, vol, r)
    assert col.shape == (48, 48, 3)
    np.testing.assert_allclose(col[..., 0], grey, atol=1e-6)
    np.testing.assert_allclose(col[..., 1], 0.5 * grey, atol=1e-6)
    np.testing.assert_allclose(col[..., 2], 1 - grey, atol=1e-6)
    # integer depth, no softness: exactly that slice
    k = np.full((48, 48), 3, np.int32)
    flat = DepthResult(depth=np.full((48, 48), s.z[3], np.float32), index=k, subslice=k.astype(np.float32),
                       reliability=np.zeros((48, 48), np.float32), reliable=np.zeros((48, 48), bool),
                       peak=vol.max(0), sigma=np.ones((48, 48), np.float32), z=s.z)
    np.testing.assert_array_equal(all_in_focus(s.stack, vol, flat, softness=0), s.stack[3])
    np.testing.assert_allclose(all_in_focus(s.stack, None, flat, softness=0.01), s.stack[3], atol=1e-6)
    # uint8 input is accepted and stays in its range
    u8 = np.round(s.stack * 255).astype(np.uint8)
    out = all_in_focus(u8, vol, r)
    assert out.dtype == np.float32 and out.max() <= 255 and out.min() >= 0


def test_bad_arguments(cone):
    s, vol, r = cone
    with pytest.raises(ValueError):
        all_in_focus(s.stack[:, :50], vol, r)
    with pytest.raises(ValueError):
        all_in_focus(s.stack, None, r, method="fstack")
    with pytest.raises(ValueError):
        all_in_focus(s.stack, vol, r, method="laplacian-pyramid")
    with pytest.raises(ValueError):
        all_in_focus(s.stack, vol, r, softness=-1)


def test_all_in_focus_on_row_blocks_equals_one_pass(monkeypatch):
    """The Gaussian blend evaluated on image row blocks in threads gives the one-pass values, for grey
    float and colour 8-bit slices."""
    from hdrsff import _threads
    from hdrsff.focus.depth import DepthResult
    from hdrsff.fusion import all_in_focus

    rng = np.random.default_rng(2)
    p, h, w = 7, 200, 90
    sub = (rng.random((h, w)) * (p - 1)).astype(np.float32)
    res = DepthResult(depth=sub * 3, index=np.rint(sub).astype(np.int32), subslice=sub,
                      reliability=np.full((h, w), 20, np.float32), reliable=rng.random((h, w)) > 0.3,
                      peak=np.ones((h, w), np.float32), sigma=(1 + rng.random((h, w))).astype(np.float32),
                      z=np.arange(p, dtype=np.float32) * 3, threshold_db=6.0)
    stacks = [rng.random((p, h, w), dtype=np.float32), (rng.random((p, h, w, 3)) * 255).astype(np.uint8)]
    threaded = [all_in_focus(s, None, res) for s in stacks]
    monkeypatch.setattr(_threads, "workers", lambda: 1)
    for s, t in zip(stacks, threaded):
        assert np.array_equal(all_in_focus(s, None, res), t)
