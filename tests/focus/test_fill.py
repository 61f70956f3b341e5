"""Textureless regions: reliability says they have no support, and the fill comes smoothly from their boundary.

A dark, textureless patch on a textured surface has a flat focus curve but for noise and the quantisation-level
leaks of its defocused surroundings; such a curve can show a clean, confident-looking peak at a wrong slice. Within
the patch no connected area of wrong depth may be marked reliable, and the dense depth there must come from the
patch's boundary (for a smooth surface: close to the truth), not from a blob of one wrong neighbour.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from _synth import synth_stack
from hdrsff.focus.depth import estimate_depth, z_to_index
from hdrsff.fusion import sharpest_slice_image
from hdrsff.pipeline import focus_volume_of

PATCH = (36, 40, 92, 104)  # y0, x0, y1, x1


@pytest.fixture(scope="module", params=["plane", "sphere"])
def patch_stack(request):
    st = synth_stack((128, 144), 15, surface=request.param, textureless=[PATCH], noise=0.003, quantize=False,
                     seed=3)
    imgs = st.stack.copy()
    y0, x0, y1, x1 = PATCH
    imgs[:, y0:y1, x0:x1] *= np.float32(0.08)  # dark as well as textureless
    imgs = np.round(np.clip(imgs, 0, 1) * 255) / 255  # 8 bits: the leaks of the surround are quantised
    vol = focus_volume_of(imgs.astype(np.float32), "SML", 9)
    res = estimate_depth(vol, st.z, window=9, guide=sharpest_slice_image(imgs, vol), images=imgs)
    true_index = z_to_index(st.height, st.z)
    inner = np.zeros(st.height.shape, bool)
    inner[y0 + 6:y1 - 6, x0 + 6:x1 - 6] = True
    return request.param, res, true_index, inner


def test_no_wrong_depth_is_marked_reliable_in_a_connected_area(patch_stack):
    name, res, true_index, inner = patch_stack
    wrong = res.reliable & (np.abs(res.subslice - true_index) > 1)
    lab, n = ndimage.label(wrong)
    largest = int(np.bincount(lab.ravel())[1:].max()) if n else 0
    assert largest <= 4, f"{name}: a connected area of {largest} px with wrong depth is marked reliable"
    assert res.reliable[inner].mean() < 0.2, f"{name}: the patch has no support, reliability must say so"


def test_the_fill_comes_smoothly_from_the_boundary(patch_stack):
    name, res, true_index, inner = patch_stack
    f = res.filled_index()
    y0, x0, y1, x1 = PATCH
    ring = np.zeros(f.shape, bool)
    ring[y0 - 8:y1 + 8, x0 - 8:x1 + 8] = True
    ring[y0:y1, x0:x1] = False
    ring &= res.reliable
    lo, hi = np.percentile(f[ring], [1, 99])
    # the maximum principle of a fill from the boundary: nothing inside beyond what surrounds it (a blob of a
    # far, wrong value breaks it)
    assert f[inner].min() >= lo - 0.25 and f[inner].max() <= hi + 0.25, (name, f[inner].min(), f[inner].max(), lo, hi)
    if name == "plane":  # and a plane is predicted by its boundary
        e = f - true_index
        assert np.sqrt(np.mean(e[inner] ** 2)) < 0.5
