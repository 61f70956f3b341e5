"""Reliability of the depth: Pertuz's measure of the Gaussian fit of every focus curve, and its threshold.

``R = -20 log10( B_W[ err / (P F_max) ] )`` dB with ``err = sum_p |F_p - A exp(-(p - mu)^2 / (2 sigma^2))|``
the fitting error of the sub-slice peak model (:func:`hdrsff.focus.peak.interpolate_peak`): the
reliability of Pertuz, Puig & Garcia (IMAVIS 31:725, 2013) in the ``fstack.m`` (FST16, "S-measure")
form with the peak focus *value* (``shared/spec/focus_measures.md`` section 2.2 step 5 and 2.3), a
signal-to-fitting-error ratio independent of the scale of the focus measure (:func:`reliability`).
The threshold a reliable pixel must reach is Pertuz's 20 dB or, by default, an adaptive rule below
the median R of the valid fits (:func:`_adaptive_threshold`).
"""
from __future__ import annotations

import cv2
import numpy as np

from .zaxis import _check_volume

__all__ = ["DEFAULT_THRESHOLD_DB", "reliability"]


DEFAULT_THRESHOLD_DB = 20.0
"""Reliability threshold in dB (Pertuz's 20 dB); see :func:`_adaptive_threshold` for the adaptive rule."""

_R_CAP_DB = 140.0  # float32 resolves ~1e-7 relative error: 140 dB; larger values are noise.


def reliability(volume, subslice, sigma, amplitude, window: int = 9, max_sigma: float | None = None) -> np.ndarray:
    """Pertuz's reliability measure ``R`` (dB) of the Gaussian fit of every focus curve.

    ``err = sum_p |F_p - A exp(-(p - mu)^2 / (2 sigma^2))|`` (index space, ``mu`` = subslice),
    ``R = -20 log10( B_W[ err / (P F_max) ] )`` with ``F_max = max_p F_p`` and ``B_W`` a W x W box
    mean.  This is the FST16 ("S-measure") form with the peak focus *value* (spec section 2.2
    step 5 and 2.3; Pertuz, Puig & Garcia, IMAVIS 31:725, 2013): a signal-to-fitting-error
    ratio, independent of the scale of the focus measure.

    Parameters
    ----------
    volume : (P, H, W) array
        Focus volume.
    subslice, sigma, amplitude : (H, W) arrays
        The fit from :func:`hdrsff.focus.peak.interpolate_peak` (sigma in slices).  ``amplitude <= 0`` marks
        pixels without a fit.
    window : int
        Side of the box filter (pixels); Pertuz's ``nhsize`` (9).
    max_sigma : float, optional
        Widest focus curve (slices) that counts as a peak; default ``max(P / 3, 1.5)``.  A wider
        fitted Gaussian is a flat curve, and R is set to 0 there.

    Returns
    -------
    float32 (H, W), ``>= 0``; 0 where there is no fit, no signal or no peak; capped at 140 dB.

    Notes
    -----
    Deviations: the box mean uses *replicate* padding, not MATLAB's default zero padding
    (which lowers ``B_W[err]`` near the border and so inflates R there); the per-pixel error is
    normalised by ``P F_max`` before smoothing (FST16), not after (SFF16); SFF16's
    ``fmax = focus(I*)`` (a position, a probable bug) is replaced by the peak value.  Added: a
    flat curve with an offset (textureless or saturated areas) is fitted well by a very wide
    Gaussian and would get a high R, so curves wider than ``max_sigma`` get R = 0.
    """
    rel, bad = _fit_error(_check_volume(volume), subslice, sigma, amplitude, max_sigma)
    return _reliability_of(rel, bad, window)


def _fit_error(v: np.ndarray, subslice, sigma, amplitude, max_sigma=None):
    """Per pixel: the fitting error of :func:`reliability` before its window, ``err / (P F_max)``
    (1 where there is no fit), and the mask of those pixels."""
    p = v.shape[0]
    mu = np.asarray(subslice, np.float32)
    sg = np.maximum(np.asarray(sigma, np.float32), np.float32(1e-6))
    a = np.asarray(amplitude, np.float32)
    inv = np.float32(-0.5) / (sg * sg)
    err = np.zeros(mu.shape, np.float32)
    fmax = np.full(mu.shape, -np.inf, np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(p):
            d = np.float32(k) - mu
            model = a * np.exp(d * d * inv)
            err += np.abs(v[k] - model)
            np.maximum(fmax, v[k], out=fmax)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = err / (np.float32(p) * fmax)
    smax = max(p / 3.0, 1.5) if max_sigma is None else float(max_sigma)
    bad = ~(np.isfinite(rel) & (fmax > 0) & (a > 0) & np.isfinite(a) & (sg <= np.float32(smax)))
    return np.where(bad, np.float32(1), rel).astype(np.float32), bad


def _reliability_of(rel: np.ndarray, bad: np.ndarray, window: int) -> np.ndarray:
    """R (dB) from the per-pixel fitting error: its ``window`` box mean, ``-20 log10``, 0 on ``bad``."""
    win = max(1, int(window))
    rel_s = cv2.blur(rel, (win, win), borderType=cv2.BORDER_REPLICATE) if win > 1 else rel
    with np.errstate(divide="ignore"):
        r = -20.0 * np.log10(np.maximum(rel_s, np.float32(1e-30)))
    r = np.where(bad | ~np.isfinite(r), np.float32(0), r)
    return np.clip(r, 0, _R_CAP_DB).astype(np.float32)


def _adaptive_threshold(r: np.ndarray, valid: np.ndarray, threshold_db) -> float:
    """The reliability threshold: ``threshold_db`` if given, else the adaptive default.

    Default: ``min(20 dB, median(R over valid fits) - 6 dB)``, floored at 6 dB.  R mostly
    measures the peak-to-floor ratio of the focus curve, and the floor rises with image noise:
    on ``tests/_synth.py`` stacks with noise 0.01 the well-focused textured pixels have R ~ 14 dB
    (a fixed 20 dB would reject almost all of them), on the WLSR stacks ~ 23 dB (20 dB rejects
    3 %).  Half the typical signal-to-error amplitude ratio (-6 dB) below the median keeps the
    typical pixel; textureless and saturated areas are caught by R = 0 (no peak) and by the
    peak floor.
    """
    if threshold_db is not None:
        return float(threshold_db)
    vals = r[valid & (r > 0)]
    if vals.size == 0:
        return DEFAULT_THRESHOLD_DB
    med = float(np.median(vals))
    return float(max(6.0, min(DEFAULT_THRESHOLD_DB, med - 6.0)))
