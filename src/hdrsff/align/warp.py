"""Resampling with an alignment's maps.

Which reference-grid pixels every slice covers (:func:`coverage_mask`); one image onto the
reference grid and back onto a slice's own grid (:func:`warp_slice`, :func:`unwarp_slice`); a
focus volume measured on each slice's own grid (:func:`warp_volume`) and a whole stack
(:func:`apply_alignment`) onto the reference grid.
"""
from __future__ import annotations

import cv2
import numpy as np

from .alignment import Alignment


def coverage_mask(matrices, shape, source_shape=None) -> np.ndarray:
    """Reference-grid pixels whose mapped position lies inside every slice (bool ``(H, W)``).

    A pixel is covered by slice ``k`` when ``M_k(x, y)`` falls within ``[0, W_k - 1] x
    [0, H_k - 1]``: bilinear interpolation then reads only pixels of the slice, never the
    border extrapolation.
    """
    h, w = (int(v) for v in shape)
    sh, sw = (h, w) if source_shape is None else (int(v) for v in source_shape)
    # each constraint lo <= a x + (b y + c) <= hi is, along row y, an interval of x: intersect the
    # intervals of every slice row by row, then compare the columns once
    y = np.arange(h, dtype=np.float64)
    tol = 1e-6
    x_lo, x_hi = np.zeros(h), np.full(h, w - 1.0)
    empty = np.zeros(h, bool)
    for m in np.asarray(matrices, np.float64).reshape(-1, 2, 3):
        if (h, w) == (sh, sw) and np.array_equal(m, np.eye(2, 3)):
            continue  # the identity covers every pixel
        for row, hi in ((m[0], sw - 1), (m[1], sh - 1)):
            a, c = row[0], row[1] * y + row[2]
            if a == 0:
                empty |= (c < -tol) | (c > hi + tol)
                continue
            x0, x1 = (-tol - c) / a, (hi + tol - c) / a
            if a < 0:
                x0, x1 = x1, x0
            np.maximum(x_lo, x0, out=x_lo)
            np.minimum(x_hi, x1, out=x_hi)
    x = np.arange(w, dtype=np.float64)[None, :]
    out = (x >= x_lo[:, None]) & (x <= x_hi[:, None])
    out[empty] = False
    return out


def warp_slice(image, matrix, shape=None, *, border=cv2.BORDER_REFLECT, interpolation=cv2.INTER_LANCZOS4,
               border_value=0.0, clip: bool = True) -> np.ndarray:
    """Resample one image onto the reference grid: ``out(x) = image(M x)``.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
        uint8, uint16, float32 or float64 (kept; other dtypes become float32).
    matrix : (2, 3) array
        Map from reference-grid to image pixel coordinates (``Alignment.matrices[k]``).
    shape : (H, W), optional
        Reference grid size; default the image's own.
    border : int
        OpenCV border mode for positions outside the image (reflect by default;
        ``cv2.BORDER_CONSTANT`` fills ``border_value``).
    interpolation : int
        ``cv2.INTER_LANCZOS4`` (default), ``INTER_CUBIC``, ``INTER_LINEAR``, ``INTER_NEAREST``.
        Deliberately not bilinear: its smoothing depends on the sub-pixel phase of the shift,
        so it changes the focus measure from slice to slice.  Measured (SML, 9 slices,
        128 x 128 px, drift <= 10 px): depth RMSE x4 to x6 that of the undrifted stack with
        ``INTER_LINEAR``, even with the true transforms; within 3 to 11 % with
        ``INTER_LANCZOS4`` (and ``INTER_CUBIC``, 6 to 14 %).
    clip : bool
        Clip the result to the image's own range (Lanczos and cubic kernels overshoot; a
        radiance must not turn negative).
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise ValueError(f"warp_slice expects (H, W) or (H, W, C), got shape {img.shape}")
    if img.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        img = img.astype(np.float32)
    h, w = img.shape[:2] if shape is None else (int(shape[0]), int(shape[1]))
    m = np.asarray(matrix, np.float64)[:2]
    flags = int(interpolation) | cv2.WARP_INVERSE_MAP
    if img.ndim == 3 and img.shape[2] > 4:
        return np.stack([warp_slice(img[..., c], m, (h, w), border=border, interpolation=interpolation,
                                    border_value=border_value) for c in range(img.shape[2])], axis=-1)
    out = cv2.warpAffine(np.ascontiguousarray(img), m, (w, h), flags=flags, borderMode=int(border),
                         borderValue=(border_value,) * 4)
    if img.ndim == 3 and out.ndim == 2:  # one channel: OpenCV drops the axis
        out = out[..., None]
    if clip and np.issubdtype(out.dtype, np.floating) and int(interpolation) in (cv2.INTER_CUBIC, cv2.INTER_LANCZOS4):
        lo, hi = float(img.min()), float(img.max())
        if border == cv2.BORDER_CONSTANT:
            lo, hi = min(lo, border_value), max(hi, border_value)
        np.clip(out, lo, hi, out=out)
    return out


def unwarp_slice(image, matrix, shape=None, *, border=cv2.BORDER_REFLECT,
                 interpolation=cv2.INTER_LINEAR) -> np.ndarray:
    """The inverse of :func:`warp_slice`: an image on the reference grid onto slice ``k``'s own
    grid, ``out(y) = image(M^-1 y)``.

    Used for smooth layers (the z-smoothing correction of FS-LTMO's base,
    :func:`hdrsff.tonemap.local.fs_ltmo_decompose`), so bilinear by default.  ``shape`` is the
    slice's size (default the image's own).
    """
    img = np.ascontiguousarray(np.asarray(image, dtype=np.float32))
    h, w = img.shape[:2] if shape is None else (int(shape[0]), int(shape[1]))
    m = np.asarray(matrix, np.float64)[:2]
    if np.allclose(m, np.eye(2, 3), atol=1e-12, rtol=0) and img.shape[:2] == (h, w):
        return img
    return cv2.warpAffine(img, m, (w, h), flags=int(interpolation), borderMode=int(border))


def warp_volume(volume, alignment: "Alignment") -> np.ndarray:
    """A focus volume measured on every slice's own grid, resampled onto the reference grid.

    Measuring focus before resampling is the point: a focus measure aggregated over its window
    is smooth, so bilinear resampling of it is harmless, whereas resampling the *images* at a
    sub-pixel phase low-passes their texture by an amount that depends on the phase, which SFF
    reads as defocus.  Measured on the simulator (dome, 512 x 384, 14 slices, noise-free, every
    slice shifted by half a pixel, true maps): depth RMSE x2.03 that of the unshifted stack when
    the images are warped (Lanczos-4) before the focus measure, x0.99 when the focus volume is.
    Values stay >= 0 (bilinear of non-negative values).
    """
    vol = np.asarray(volume, dtype=np.float32)
    if len(vol) != alignment.n_slices:
        raise ValueError(f"volume has {len(vol)} slices, the alignment {alignment.n_slices}")
    out = np.empty((len(vol),) + tuple(alignment.shape), np.float32)
    for k in range(len(vol)):
        out[k] = warp_slice(vol[k], alignment.matrices[k], alignment.shape, interpolation=cv2.INTER_LINEAR,
                            clip=False)
    return out


def apply_alignment(stack, alignment: Alignment, *, interpolation=cv2.INTER_LANCZOS4, border=cv2.BORDER_REFLECT,
                    gain: bool = False, clip: bool = True) -> np.ndarray:
    """Warp every slice of ``stack`` onto the reference grid.

    Parameters
    ----------
    stack : (P, H, W) or (P, H, W, C) array, or a sequence of P such images
        The slices (any grey/colour representation: the transforms are geometric).  For an
        exposure bracket, warp each frame of slice ``k`` with ``alignment.matrices[k]``
        (:func:`warp_slice`): a bracket shares one transform.
    alignment : Alignment
    interpolation, border, clip :
        As :func:`warp_slice` (Lanczos by default, see there).
    gain : bool
        Multiply slice ``k`` by ``alignment.gain[k]`` (float output).

    Returns
    -------
    ndarray (P, H_ref, W_ref[, C]); the reference slice is copied unchanged.
    """
    p = len(stack)
    if p != alignment.n_slices:
        raise ValueError(f"stack has {p} slices, the alignment {alignment.n_slices}")
    shape = alignment.shape
    first = np.asarray(stack[0])
    out_dtype = np.float32 if gain and not np.issubdtype(first.dtype, np.floating) else first.dtype
    if out_dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        out_dtype = np.float32
    out = np.empty((p,) + tuple(shape) + first.shape[2:], out_dtype)
    for k in range(p):
        img = np.asarray(stack[k])
        m = alignment.matrices[k]
        if np.allclose(m, np.eye(2, 3), atol=1e-12, rtol=0) and img.shape[:2] == tuple(shape):
            wk = img
        else:
            wk = warp_slice(img, m, shape, border=border, interpolation=interpolation, clip=clip)
        if gain:
            wk = wk.astype(np.float32) * np.float32(alignment.gain[k])
        out[k] = wk
    return out
