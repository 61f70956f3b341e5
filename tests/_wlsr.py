"""The WLSR synthetic stacks with ground truth (``../shared/data/wlsr_synthetic_gt``, SOURCE.md there):
loading and the error against the reference depth, for the tests that use them."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "wlsr_synthetic_gt"


def load(name):
    """``(stack, reference)``: the 41 images of ``name`` as float32 in [0, 1] (P, H, W), and the reference
    depth in slices (its sign as the images' order); skips the test when the data is absent."""
    folder = DATA / name
    if not (folder / "reference_depth.npy").is_file():
        pytest.skip(f"WLSR data not found at {folder}")
    imgs = []
    for i in range(1, 42):
        g = cv2.imread(str(folder / f"image_{i}.jpg"), cv2.IMREAD_GRAYSCALE)
        assert g is not None, f"cannot read image_{i}.jpg"
        imgs.append(g.astype(np.float32) / 255.0)
    return np.stack(imgs), -np.load(folder / "reference_depth.npy")


def rmse(depth, ref):
    """RMSE (slices) of ``depth`` against the reference, which covers the image less a 20 px border."""
    h, w = ref.shape
    e = depth[20:20 + h, 20:20 + w] - ref
    return float(np.sqrt(np.mean(e * e)))
