"""Blur equalisation of a slice pair in linear light (:func:`_equalised_pair`).

Between two differently defocused slices any intensity fit is biased towards the scale that
shrinks the blurrier one.  Where one slice is sharper than the other (its ladder of band energies,
:func:`hdrsff.align.prepare._ladder`, above the other's) it is blurred locally by the extra blur
the two ladders say (:func:`_blur_from_ladder`), in scatter form (:func:`_scatter_blur`), so that
both carry the same local blur.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from .models import _rescale
from .prepare import _EQ_STEP, _Slice


def _blur_from_ladder(ladder: np.ndarray, target: np.ndarray, step: float) -> np.ndarray:
    """Per-pixel extra blur (px) at which ``ladder`` (log energies) falls to ``target``.

    Interpolated linearly between the two ladder levels that bracket the target; 0 where the
    image is already at or below the target, the last level where even that is not enough.
    """
    n = ladder.shape[0] - 1
    sigma = np.zeros(target.shape, np.float32)
    todo = ladder[0] > target
    for i in range(1, n + 1):
        if not todo.any():
            break
        hit = todo & (ladder[i] <= target)
        if hit.any():
            t = np.clip((ladder[i - 1] - target) / np.maximum(ladder[i - 1] - ladder[i], np.float32(1e-6)), 0, 1)
            sigma[hit] = ((i - 1 + t) * step)[hit]
        todo &= ~hit
    sigma[todo] = n * step
    return sigma


def _scatter_blur(img: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Space-variant Gaussian blur in *scatter* form: every pixel spreads with its own ``sigma``.

    ``sum_i G_{s_i} * (img w_i)`` with ``w_i`` the linear-interpolation weights of ``sigma``
    between ladder levels ``s_i = 0.5 i``.  Unlike the gather form (each output pixel averages
    with its own width) it moves no feature where the blur varies, so it does not distort the
    geometry that is being measured, and it is what defocus does to the light of each surface
    point.
    """
    u = np.clip(sigma / _EQ_STEP, 0, None).astype(np.float32)
    out = np.zeros_like(img)
    for i in range(int(math.floor(float(u.max()))) + 2):
        wi = np.maximum(np.float32(1.0) - np.abs(u - np.float32(i)), np.float32(0.0))  # tent weights
        if not wi.any():
            continue
        src = img * wi
        out += cv2.GaussianBlur(src, (0, 0), i * _EQ_STEP, borderType=cv2.BORDER_REFLECT) if i else src
    return out


def _equalised_pair(sa: _Slice, sb: _Slice, m, *, window: float):
    """Blur the sharper of two slices, locally, to the other's sharpness (linear light).

    Why: between two slices with different defocus, any intensity-based fit is biased towards
    the scale that shrinks the blurrier image, since shrinking sharpens it.  Where one image is
    sharper (band energy of the ladders, compared on ``a``'s grid at half size) it is blurred in
    scatter form until the energies agree; both then carry the same local blur.  This is done on
    linear light: defocus blurs light, so in linear light the blurred slice *is* the sharp one
    blurred further, while a log or display encoding of a blurred highlight or edge is not the
    encoding of its sharp version blurred (measured: the simulator's screw registered on the
    tone-mapped slices reads 0.24 % of scale per slice where there is none).  ``m`` maps ``a``'s
    grid to ``b``'s.  Returns the two blurred normalised images.
    """
    lad_a, lad_b = sa.ladder, sb.ladder
    hh, hw = lad_a.shape[1:]
    h, w = sa.norm.shape
    fx, fy = hw / w, hh / h
    mh = _rescale(m, fx, fy)
    # contrast match (a gamma or tone curve differing between slices scales the band energies)
    gain2 = np.float32(2.0 * math.log(sa.contrast / sb.contrast)) if sa.contrast > 0 and sb.contrast > 0 else 0.0
    lbw = np.empty_like(lad_b)
    for i in range(lad_b.shape[0]):
        lbw[i] = cv2.warpAffine(lad_b[i], mh, (hw, hh), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_REPLICATE)
    lbw += gain2
    step = _EQ_STEP
    win = 0.5 * window
    sig_a = cv2.GaussianBlur(_blur_from_ladder(lad_a, lbw[0], step), (0, 0), win)
    sig_bg = cv2.GaussianBlur(_blur_from_ladder(lbw, lad_a[0], step), (0, 0), win)
    # back to the working grid (the blurs are already in its pixels)
    sig_a = cv2.resize(sig_a, (w, h), interpolation=cv2.INTER_LINEAR)
    sig_bg = cv2.resize(sig_bg, (w, h), interpolation=cv2.INTER_LINEAR)
    # b's blur map onto b's own grid: out(u) = sig_bg(m^-1 u)
    sig_b = cv2.warpAffine(sig_bg, np.asarray(m, np.float64), (w, h), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
    return _scatter_blur(sa.norm, sig_a), _scatter_blur(sb.norm, sig_b)
