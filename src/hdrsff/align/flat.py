"""Where defocus does not move the texture: the flat regions that weight the fine fit.

A rough depth (fractional slice index) of the coarsely aligned stack (:func:`_depth_index`), and
from its gradient the weight ``1 / (1 + (|grad depth| / slope)^2)`` of every pixel of the fine fit
(:func:`_flat_weight`).
"""
from __future__ import annotations

import cv2
import numpy as np

_FLAT_SMOOTH = 6.0  # px: smoothing of the rough depth before its gradient


def _depth_index(slices, maps_small, shape_small) -> np.ndarray:
    """Rough depth (fractional slice index) on the reference grid, at the size of ``Slice.phase``.

    Focus measure: ``G_2 * (Laplacian(G_0.5 * log L))^2`` of each slice's small log image,
    carried onto the reference grid with the rough maps; argmax over the slices with a
    parabolic sub-slice step in log energy.
    """
    sh_, sw_ = shape_small
    p = len(slices)
    e = np.empty((p, sh_, sw_), np.float32)
    for k, s in enumerate(slices):
        lap = cv2.Laplacian(cv2.GaussianBlur(s.phase, (0, 0), 0.5), cv2.CV_32F)
        fm = np.log(cv2.GaussianBlur(lap * lap, (0, 0), 2.0) + np.float32(1e-12))
        e[k] = cv2.warpAffine(fm, maps_small[k], (sw_, sh_), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)
    k0 = np.argmax(e, axis=0)
    if p < 3:
        return k0.astype(np.float32)
    km = np.clip(k0 - 1, 0, p - 1)
    kp = np.clip(k0 + 1, 0, p - 1)
    l0 = np.take_along_axis(e, k0[None], 0)[0]
    lm = np.take_along_axis(e, km[None], 0)[0]
    lp = np.take_along_axis(e, kp[None], 0)[0]
    den = lm - 2.0 * l0 + lp
    inner = (k0 > 0) & (k0 < p - 1) & (den < 0)
    off = np.where(inner, 0.5 * (lm - lp) / np.where(inner, den, -1.0), 0.0)
    return (k0 + np.clip(off, -0.5, 0.5)).astype(np.float32)


def _flat_weight(depth_half: np.ndarray, slope: float, smooth: float, half: float) -> np.ndarray:
    """``1 / (1 + (|grad depth| / slope)^2)`` with the gradient in slices per working-grid pixel.

    ``depth_half`` is on a grid ``half`` times coarser than the working one; ``smooth`` (working
    px) is the Gaussian applied to it (after a 5 x 5 median) and to the gradient magnitude.

    Where the surface is inclined the defocus changes across the texture, and a texture whose
    blur varies is displaced between slices (by the gather-form defocus of Pertuz's simulator,
    ``focus_measures.md`` 5.1, and by the changing aperture weighting of real optics): neighbour
    registration there reads the displacement as scale.  On flat parts the blur is uniform and
    equalisation makes the two slices agree exactly.
    """
    d = cv2.medianBlur(np.ascontiguousarray(depth_half, np.float32), 5)
    s = max(0.5, smooth / half)  # px of the half-size grid
    d = cv2.GaussianBlur(d, (0, 0), s)
    gx = cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    g = cv2.GaussianBlur(cv2.magnitude(gx, gy), (0, 0), s) * np.float32(1.0 / half)  # slices per working px
    return (1.0 / (1.0 + (g / np.float32(slope)) ** 2)).astype(np.float32)
