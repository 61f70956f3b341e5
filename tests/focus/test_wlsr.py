"""Depth accuracy on the WLSR generated stacks with reference depth (Cou & Guennebaud 2023).

``shared/data/wlsr_synthetic_gt/stack4`` (cross-shaped groove) and ``stack6`` (smooth bumps):
41 grey 400 x 400 JPEG slices; ``-reference_depth[r, c]`` is the 0-based in-focus slice index at
image pixel ``(r + 20, c + 20)`` (see that folder's SOURCE.md).  Depth is in slices (z = index).

Reference: an OpenCV-only argmax of the modified Laplacian gets RMSE 0.51 / 0.34 slices.  The
default pipeline (focus operator, W = 9, default interpolation, reliability and fill) must
reach <= 0.30 on both, without spikes.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from hdrsff.focus import OPERATORS, focus_volume
from hdrsff.focus.depth import estimate_depth
from hdrsff.focus.quadtree import quadtree_depth

from _wlsr import DATA
from _wlsr import load as _load
from _wlsr import rmse as _rmse


@pytest.fixture(scope="module", params=["stack4", "stack6"])
def wlsr(request):
    stack, ref = _load(request.param)
    return request.param, stack, ref


def _spikes(depth):
    d = np.ascontiguousarray(depth, np.float32)
    return float(np.mean(np.abs(d - cv2.medianBlur(d, 5)) > 2))


def _argmax_rmse(vol, ref):
    return _rmse(vol.argmax(0).astype(np.float32), ref)


@pytest.mark.parametrize("op", ["LAPM", "SML", "GLVM"])
def test_default_pipeline_rmse(wlsr, op):
    name, stack, ref = wlsr
    if op not in OPERATORS:
        pytest.skip(f"operator {op} not registered yet")
    vol = focus_volume(stack, op, 9)
    z = np.arange(stack.shape[0], dtype=np.float32)  # one unit per slice
    r = estimate_depth(vol, z)
    rmse = _rmse(r.depth, ref)
    assert rmse <= 0.30, f"{name} {op}: RMSE {rmse:.3f} slices"
    assert rmse < 0.75 * _argmax_rmse(vol, ref)
    assert _spikes(r.depth) <= 0.03
    assert np.isfinite(r.depth).all()


def test_quadtree_rmse(wlsr):
    name, stack, ref = wlsr
    vol = focus_volume(stack, "LAPM", 9)
    q = quadtree_depth(vol, np.arange(stack.shape[0], dtype=np.float32))
    rmse = _rmse(q.depth, ref)
    assert rmse <= 0.30, f"{name} quad-tree: RMSE {rmse:.3f} slices"
    assert _spikes(q.depth) <= 0.03


if __name__ == "__main__":  # the RMSE table: python tests/focus/test_wlsr.py
    import sys
    import time

    ops = sys.argv[1:] or ["LAPM", "SML", "GLVM", "TENG", "LAPD", "GRAT", "SWML", "LAP3", "GRA3"]
    k = np.array([[1.0, -2.0, 1.0]], np.float32)
    for name in ("stack4", "stack6"):
        folder = DATA / name
        imgs = np.stack([cv2.imread(str(folder / f"image_{i}.jpg"), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255
                         for i in range(1, 42)])
        ref = -np.load(folder / "reference_depth.npy")
        # the OpenCV-only peer: |[1 -2 1]| responses, 9 x 9 box mean, argmax
        peer = np.stack([cv2.blur(np.abs(cv2.filter2D(g, -1, k)) + np.abs(cv2.filter2D(g, -1, k.T)), (9, 9))
                         for g in imgs])
        print(f"{name}: OpenCV-peer argmax RMSE {_argmax_rmse(peer, ref):.3f} slices")
        cols = ("argmax", "gauss3P", "default", "quadtree", "spikes", "t_depth")
        print("  op    " + " ".join(f"{c:>8s}" for c in cols))
        for op in ops:
            if op not in OPERATORS:
                continue
            vol = focus_volume(imgs, op, 9)
            z = np.arange(41, dtype=np.float32)
            t = time.perf_counter()
            r = estimate_depth(vol, z)
            dt = time.perf_counter() - t
            g3 = estimate_depth(vol, z, support=1, step=2)  # Pertuz's gauss3P, step 2
            q = quadtree_depth(vol, z)
            vals = (_argmax_rmse(vol, ref), _rmse(g3.depth, ref), _rmse(r.depth, ref), _rmse(q.depth, ref))
            print(f"  {op:6s}" + " ".join(f"{v:8.3f}" for v in vals) + f" {_spikes(r.depth):8.4f} {dt:7.2f}s")


@pytest.mark.parametrize("name", ["stack4", "stack6"])
def test_reconstruct_defaults_on_wlsr(name):
    """`hdrsff reconstruct` at its defaults (SML, edge-aware aggregation) stays within 0.30 slices."""
    import hdrsff

    d = DATA / name
    if not d.is_dir():
        pytest.skip(f"WLSR data not found at {d}")
    rec = hdrsff.reconstruct(d, z_step=1.0, pattern="image_*.jpg")
    ref = -np.load(d / "reference_depth.npy")
    est = rec.depth[20:20 + ref.shape[0], 20:20 + ref.shape[1]]
    assert float(np.sqrt(np.mean((est - ref) ** 2))) <= 0.30
