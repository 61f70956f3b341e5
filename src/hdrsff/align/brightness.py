"""Brightness gain of every slice relative to the reference slice (:func:`normalise_brightness`).

A least-squares gain on low-passed images over the covered pixels: blind to the defocus, which
changes the detail but not the local mean.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from .alignment import Alignment
from .prepare import _resize
from .warp import warp_slice


def normalise_brightness(images, alignment: Alignment | None = None, *, aligned: bool = True,
                         sigma: float | None = None, max_size: int = 512) -> np.ndarray:
    """Least-squares brightness gain of every slice relative to the reference slice.

    ``gain[k] = sum(L_k L_ref) / sum(L_k^2)`` over the covered pixels, where ``L`` is the slice
    low-passed by a Gaussian of ``sigma`` pixels (default 2 % of the longer side, after
    downsampling to ``max_size``): the low-pass makes the fit blind to the defocus, which
    changes the detail but not the local mean.  The masked blur is a normalised convolution,
    so uncovered pixels do not leak in.  (focus-stack matches exposure by least squares on
    sampled pixels, ``hdr.md`` 4.2; this is that fit on low-passed images.)

    Parameters
    ----------
    images : (P, H, W) or (P, H, W, C) array or sequence
        Non-negative intensities (linear or tone-mapped, not log: a gain is multiplicative).
    alignment : Alignment, optional
        Gives the reference index and the coverage; without it the middle slice and all pixels.
    aligned : bool
        ``images`` are already on the reference grid (:func:`hdrsff.align.apply_alignment`); if False they
        are warped first (at the reduced size).
    sigma : float, optional
        Low-pass width in pixels of the reduced image.
    max_size : int
        The fit runs on images downsampled to at most this many pixels along the longer side.

    Returns
    -------
    float64 (P,), 1 for the reference slice (and for a slice with no signal).
    """
    p = len(images)
    ref = p // 2 if alignment is None else int(alignment.reference)
    first = np.asarray(images[0])
    h, w = first.shape[:2]
    f = min(1.0, float(max_size) / max(h, w))
    if alignment is None:
        cov = np.ones((h, w), bool)
    else:
        cov = alignment.coverage
        if cov.shape != (h, w) and aligned:
            raise ValueError(f"images {first.shape[:2]} do not match the alignment grid {cov.shape}")
    covf = _resize(cov.astype(np.float32), f)
    sig = float(sigma) if sigma is not None else 0.02 * max(covf.shape)
    sig = max(sig, 0.5)
    mask = (covf > 0.999).astype(np.float32)
    mblur = cv2.GaussianBlur(mask, (0, 0), sig)
    inside = (mblur > 0.5) & (mask > 0)

    def low(k):
        img = np.asarray(images[k])
        if not aligned and alignment is not None:
            img = warp_slice(img, alignment.matrices[k], alignment.shape)
        g = _resize(np.asarray(img, np.float32) if np.issubdtype(img.dtype, np.floating)
                    else img.astype(np.float32) / np.float32(np.iinfo(img.dtype).max), f)
        if g.ndim == 2:
            g = g[..., None]
        out = np.empty(g.shape, np.float32)
        norm = np.maximum(mblur, np.float32(1e-6))
        for c in range(g.shape[2]):
            out[..., c] = cv2.GaussianBlur(np.ascontiguousarray(g[..., c]) * mask, (0, 0), sig) / norm
        return out[inside].astype(np.float64)

    lref = low(ref)
    gains = np.ones(p)
    if not inside.any():
        return gains
    for k in range(p):
        if k == ref:
            continue
        lk = low(k)
        den = float((lk * lk).sum())
        if den > 0:
            g = float((lk * lref).sum()) / den
            if math.isfinite(g) and g > 0:
                gains[k] = g
    return gains
