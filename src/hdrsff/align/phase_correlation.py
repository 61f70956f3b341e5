"""Phase correlation of two slices (:func:`_phase_shift`; Kuglin & Hines 1975).

The translation that initialises the Gauss-Newton fit of a pair, and the fallback when that fit
fails.
"""
from __future__ import annotations

import cv2
import numpy as np

_PHASE_QUANTUM = 2.0 ** -16  # px: the phase-correlation shift is rounded to this (_phase_shift)
_MIN_PHASE_RESPONSE = 0.02  # below this the phase-correlation peak is not trusted (cv2.phaseCorrelate's response)


def _gradient_magnitude(img: np.ndarray) -> np.ndarray:
    g = cv2.GaussianBlur(img, (0, 0), 1.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    return cv2.magnitude(gx, gy)


def _phase_shift(template: np.ndarray, moving: np.ndarray):
    """Translation ``d`` (x, y) with ``moving(x + d) ~ template(x)``, and the correlation peak.

    Phase correlation (``hdr.md`` 4.1, :func:`cv2.phaseCorrelate`) of the Hann-windowed,
    mean-free gradient magnitudes: defocus and exposure differ between the two images, and the
    gradient magnitude and the spectral whitening remove both offsets and gains.  The peak
    height is returned as the response (1 for a pure shift, ~0.05 for unrelated images).  It
    only initialises the Gauss-Newton fit, so OpenCV's 5 x 5 centroid is precise enough (and
    25 x faster than the upsampled DFT).
    """
    h, w = template.shape
    if min(h, w) < 8:
        return np.zeros(2), 0.0
    win = cv2.createHanningWindow((w, h), cv2.CV_32F)
    ga = _gradient_magnitude(np.ascontiguousarray(template, np.float32))
    gb = _gradient_magnitude(np.ascontiguousarray(moving, np.float32))
    ga = ga - np.float32(ga.mean())
    gb = gb - np.float32(gb.mean())
    if not (np.abs(ga).max() > 0 and np.abs(gb).max() > 0):
        return np.zeros(2), 0.0  # an image without structure: no shift can be measured
    (dx, dy), response = cv2.phaseCorrelate(gb.astype(np.float64), ga.astype(np.float64), win.astype(np.float64))
    # phaseCorrelate(src1, src2) returns the shift of src2 relative to src1: template(x) = moving(x + d).
    # Rounded to 2^-16 px: this result varied in its last bits from process to process on the same
    # inputs (~1e-14 px, seen in the stream's threads; the cause was not found), and the Gauss-Newton
    # fit carried that on into the maps and, through the fixed-point warps, into 0.3 % of the depth
    # map's pixels (1e-4 um); the estimate itself is good to ~0.1 px.
    q = float(_PHASE_QUANTUM)
    return np.array([-round(dx / q) * q, -round(dy / q) * q]), round(float(response) / q) * q
