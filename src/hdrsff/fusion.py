"""All-in-focus fusion of a focal stack from its depth map.

Every output pixel is a normalised weighted mean of the slices at that pixel.  The weights are a
function of that pixel's own depth only (no spatial smoothing of images or weights), so a depth
step cannot pull the defocused image of one side into the other: no halos beyond those already
present in the slices themselves.

Two weightings:

* ``"gauss"`` (default): ``w_p = exp(-(p - d)^2 / (2 s^2))`` around the dense fractional slice
  index ``d`` of the depth (:meth:`DepthResult.filled_index`, i.e. the fill included), with
  ``s = softness * 0.25 * sigma_F`` slices, ``sigma_F`` the median fitted width of the focus
  curves over the reliable pixels (``DepthResult.sigma``) and ``s`` clipped to [0.1, 3] slices.
  The focus-curve width measures how fast sharpness is lost per slice, so the weights average
  more slices (less noise) exactly when neighbouring slices are nearly as sharp.  Larger
  ``softness`` averages more slices; ``softness = 0`` interpolates linearly between the two
  bracketing slices.  The factor 0.25 was measured on ``tests/_synth.py`` cones (blur 0.25 to 2
  px/um, noise 0 and 0.02): it is within 5 % of the best fixed width in 6 of 8 cases.
* ``"fstack"``: Pertuz's selective fusion (``fstack.m``, IEEE TIP 22(3):1242, 2013; spec
  section 2.3): ``w_p = 0.5 + 0.5 tanh(phi (F_p / F_max - 1))`` with
  ``phi = 0.5 (1 + tanh(alpha (R - 13))) / alpha``, ``alpha = 0.2``, ``R`` the reliability in dB
  (3 x 3 median); unreliable pixels get nearly uniform weights (an average of the stack).
  Deviation: ``R`` is :func:`hdrsff.focus.reliability.reliability` (replicate border), and the
  ``softness`` scales ``phi`` down (``phi / softness``).
"""
from __future__ import annotations

import cv2
import numpy as np

from .focus.depth import DepthResult

__all__ = ["all_in_focus", "SOFTNESS_FRACTION"]

SOFTNESS_FRACTION = 0.25
"""Gaussian weight width at ``softness = 1``, as a fraction of the median focus-curve width."""


def _slice(images, p):
    return np.asarray(images[p], dtype=np.float32)


def all_in_focus(images, volume, result: DepthResult, *, softness: float = 1.0, method: str = "gauss") -> np.ndarray:
    """All-in-focus image of a focal stack.

    Parameters
    ----------
    images : (P, H, W) or (P, H, W, C) array
        The slices (any real dtype; read slice by slice, never copied as a whole).
    volume : (P, H, W) array or None
        The focus volume; only used by ``method="fstack"`` (may be None for ``"gauss"``).
    result : DepthResult
        Depth of the stack (:func:`hdrsff.focus.depth.estimate_depth` or the quad-tree).
    softness : float
        ``gauss``: width of the weights in units of a quarter of the focus-curve width (0: linear
        interpolation between the two bracketing slices).  ``fstack``: divides Pertuz's ``phi``.
    method : {"gauss", "fstack"}

    Returns
    -------
    float32 (H, W) or (H, W, C): a convex combination of the slices per pixel, so within the
    images' range.
    """
    p = len(images)
    if p < 1:
        raise ValueError("no images")
    first = _slice(images, 0)
    if first.ndim not in (2, 3):
        raise ValueError(f"images must be (P, H, W) or (P, H, W, C), got slice shape {first.shape}")
    h, w = first.shape[:2]
    if result.depth.shape != (h, w):
        raise ValueError(f"depth shape {result.depth.shape} does not match the images' {(h, w)}")
    soft = float(softness)
    if soft < 0:
        raise ValueError(f"softness must be >= 0, got {softness}")
    acc = np.zeros(first.shape, np.float32)
    wsum = np.zeros((h, w), np.float32)

    def add(k, wk):
        img = first if k == 0 else _slice(images, k)
        if img.shape != first.shape:
            raise ValueError(f"slice {k} has shape {img.shape}, expected {first.shape}")
        np.add(acc, img * (wk[..., None] if img.ndim == 3 else wk), out=acc)
        np.add(wsum, wk, out=wsum)

    if method == "gauss":
        d = np.clip(result.filled_index(), 0, p - 1).astype(np.float32)
        if soft == 0:
            k0 = np.minimum(np.floor(d).astype(np.int32), max(p - 2, 0))
            f = d - k0
            for k in range(p):
                wk = np.where(k0 == k, 1 - f, 0) + np.where(k0 + 1 == k, f, 0)
                wk = wk.astype(np.float32)
                if wk.any():
                    add(k, wk)
        else:
            sig = np.asarray(result.sigma, np.float32)
            rel = np.asarray(result.reliable, bool)
            sig_f = float(np.median(sig[rel])) if rel.any() else float(np.median(sig))
            s = np.float32(np.clip(SOFTNESS_FRACTION * soft * sig_f, 0.1, 3.0))
            reach = 5.0 * float(s)
            lo, hi = float(d.min()), float(d.max())
            inv = np.float32(-0.5) / (s * s)
            ks = [k for k in range(p) if lo - reach <= k <= hi + reach]
            for k in ks:
                if np.shape(images[k]) != first.shape:
                    raise ValueError(f"slice {k} has shape {np.shape(images[k])}, expected {first.shape}")

            def rows(rs):  # per pixel: image row blocks on threads give the same sums
                dr = d[rs]
                t0 = dr - np.rint(dr)  # offset to the nearest slice: its weight is 1 (no underflow)
                t0 *= t0
                a, ws = acc[rs], wsum[rs]
                for k in ks:
                    t = np.float32(k) - dr
                    wk = np.exp((t * t - t0) * inv)
                    img = np.asarray(images[k][rs], dtype=np.float32)
                    np.add(a, img * (wk[..., None] if img.ndim == 3 else wk), out=a)
                    np.add(ws, wk, out=ws)

            from ._threads import parallel, row_blocks

            parallel(rows, row_blocks(h, 64))
    elif method == "fstack":
        if volume is None:
            raise ValueError("method='fstack' needs the focus volume")
        vol = np.asarray(volume)
        if vol.shape != (p, h, w):
            raise ValueError(f"volume shape {vol.shape} does not match the images' {(p, h, w)}")
        fmax = np.maximum(np.asarray(vol.max(axis=0), np.float32), np.float32(1e-30))
        alpha = 0.2
        r = np.asarray(result.reliability, np.float32)
        phi = (0.5 * (1.0 + np.tanh(alpha * (r - 13.0))) / alpha).astype(np.float32)
        phi = cv2.medianBlur(np.ascontiguousarray(phi), 3)
        if soft > 0:
            phi = phi / np.float32(soft)
        for k in range(p):
            wk = (0.5 + 0.5 * np.tanh(phi * (np.asarray(vol[k], np.float32) / fmax - 1.0))).astype(np.float32)
            add(k, wk)
    else:
        raise ValueError(f"method must be 'gauss' or 'fstack', not {method!r}")
    tiny = np.float32(1e-30)
    norm = np.maximum(wsum, tiny)
    out = acc / (norm[..., None] if acc.ndim == 3 else norm)
    return out.astype(np.float32)


def sharpest_slice_image(images, volume) -> np.ndarray:
    """Each pixel's value in its sharpest slice (the argmax of ``volume``): a quick all-in-focus image.

    The depth fill's edge guide (:func:`hdrsff.focus.fill.fill_unreliable`): unlike any one slice of
    the stack, it shows every part of the specimen in focus, so its edges are the specimen's edges
    and not the defocused blur of the middle slice.  ``images`` (P, H, W) or (P, H, W, C) on the
    volume's grid; returns float32 (H, W) or (H, W, C).
    """
    imgs = np.asarray(images)
    idx = np.asarray(volume).argmax(axis=0)
    sel = idx[None, ..., None] if imgs.ndim == 4 else idx[None]
    return np.take_along_axis(imgs, sel, 0)[0].astype(np.float32)
