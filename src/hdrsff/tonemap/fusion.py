"""Exposure fusion (Mertens, Kautz & Van Reeth 2007): the ``mertens`` operator of Table 2.

Unlike the other operators, exposure fusion never forms a radiance map: it blends the LDR
exposures of each slice directly (``kind="bracket"``: :func:`hdrsff.tonemap.tonemap_stack`
passes the brackets (P, E, H, W[, 3]) and their exposure times (P, E)).  Per exposure ``k`` of a
bracket (values in [0, 1], gamma-encoded as the camera wrote them):

* contrast ``C_k = |Laplacian(grey_k)|`` (4-neighbour kernel ``[0 1 0; 1 -4 1; 0 1 0]``);
* saturation ``S_k`` = standard deviation over R, G, B (colour only);
* well-exposedness ``E_k = prod_c exp(-(I_c - 0.5)^2 / (2 sigma^2))``, ``sigma = 0.2``;
* ``W_k = C_k^wC S_k^wS E_k^wE + 1e-12``, normalised to sum 1 over ``k``;
* ``R = sum_k`` Laplacian pyramid of ``I_k`` times Gaussian pyramid of ``W_k`` (per level),
  collapsed.

HT ``Tmo/MertensTMO.m`` with ``Tmo/util/MertensWellExposedness.m``, ``MertensSaturation.m``,
``MertensContrast.m`` and ``LaplacianPyramids/``; spec ``shared/spec/hdr.md`` section 2.2,
operator 7.  The output is already display-encoded (registered ``encoding="display"``).

When only radiance is available, :func:`synthesize_brackets` (defined in :mod:`.primitives`, which
the dispatcher uses too, and re-exported here) builds the bracket as HT's
``GenerateExposureBracketing`` does (1 f-stop apart, gamma 2.2) and :func:`mertens_from_radiance`
fuses it.

Cross-check: OpenCV ``cv2.createMergeMertens`` implements the same method; the differences are
listed in :func:`exposure_fusion` and the test suite bounds their effect.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from .primitives import synthesize_brackets
from .registry import register

__all__ = [
    "mertens_weights", "exposure_fusion", "mertens_tonemap", "synthesize_brackets", "mertens_from_radiance",
]

GREYS = ("mean", "rec601", "rec709")
NORMALISATIONS = ("max", "minmax", "stack-max", "clip")


# --------------------------------------------------------------------------------------------
# Input handling
# --------------------------------------------------------------------------------------------
def _to_unit(images) -> np.ndarray:
    """uint8 / uint16 / float LDR images as float32 in [0, 1] (HT: uint8 / 255, uint16 / 65535)."""
    a = np.asarray(images)
    if a.dtype == np.uint8:
        return a.astype(np.float32) * np.float32(1.0 / 255.0)
    if a.dtype == np.uint16:
        return a.astype(np.float32) * np.float32(1.0 / 65535.0)
    if a.dtype == bool or not np.issubdtype(a.dtype, np.number):
        raise TypeError(f"LDR images must be uint8, uint16 or float, got {a.dtype}")
    a = a.astype(np.float32)
    if not np.isfinite(a).all():
        raise ValueError("LDR images contain NaN or infinite values")
    if a.size and (a.min() < -1e-6 or a.max() > 1.0 + 1e-6):
        raise ValueError(f"float LDR images must lie in [0, 1], got [{a.min()}, {a.max()}]")
    return np.clip(a, 0.0, 1.0)


def _grey(img: np.ndarray, grey: str) -> np.ndarray:
    if img.ndim == 2:
        return img
    if grey == "mean":
        return (img[..., 0] + img[..., 1] + img[..., 2]) * np.float32(1.0 / 3.0)
    if grey == "rec601":
        w = (0.299, 0.587, 0.114)
    elif grey == "rec709":
        w = (0.2126, 0.7152, 0.0722)
    else:
        raise ValueError(f"grey must be one of {GREYS}, not {grey!r}")
    return (np.float32(w[0]) * img[..., 0] + np.float32(w[1]) * img[..., 1]
            + np.float32(w[2]) * img[..., 2]).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Weights and pyramid blending
# --------------------------------------------------------------------------------------------
def mertens_weights(images, *, w_exposedness: float = 1.0, w_saturation: float = 1.0, w_contrast: float = 1.0,
                    sigma: float = 0.2, grey: str = "mean") -> np.ndarray:
    """Normalised Mertens weights of one bracket, float32 (E, H, W), summing to 1 over E.

    Parameters
    ----------
    images : ndarray (E, H, W) or (E, H, W, 3)
        The exposures, uint8 / uint16 or float in [0, 1] (display-encoded, as captured).
    w_exposedness, w_saturation, w_contrast : float
        Exponents ``wE``, ``wS``, ``wC`` of the three measures (HT: 1, 1, 1; OpenCV's
        defaults are ``wE = 0``, ``wS = 1``, ``wC = 1``).
    sigma : float
        Width of the well-exposedness Gaussian around 0.5 (0.2, Mertens et al. and HT).
    grey : {"mean", "rec601", "rec709"}
        Grey image the contrast is measured on: the channel mean (HT), Rec. 601 luma (OpenCV's
        ``COLOR_RGB2GRAY``) or Rec. 709 luminance.

    Returns
    -------
    W : ndarray, float32, (E, H, W)

    Notes
    -----
    ``W_k = C_k^wC S_k^wS E_k^wE + 1e-12`` before normalisation (HT adds 1e-12 as OpenCV does).
    A term whose exponent is 0 is left out (``x^0 = 1``).  For grey images the saturation is
    not defined and is left out (as OpenCV does; HT's ``MertensSaturation`` needs 3 channels).
    """
    ims = _to_unit(images)
    if ims.ndim not in (3, 4) or (ims.ndim == 4 and ims.shape[-1] != 3):
        raise ValueError(f"a bracket must be (E, H, W) or (E, H, W, 3), got shape {ims.shape}")
    if sigma <= 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    if grey not in GREYS:
        raise ValueError(f"grey must be one of {GREYS}, not {grey!r}")
    return _weights(ims, float(w_exposedness), float(w_saturation), float(w_contrast), float(sigma), grey)


def _weights(ims: np.ndarray, w_e: float, w_s: float, w_c: float, sigma: float, grey: str) -> np.ndarray:
    colour = ims.ndim == 4
    inv2s2 = np.float32(1.0 / (2.0 * sigma * sigma))
    half = np.float32(0.5)
    weights = np.empty(ims.shape[:3], np.float32)
    for k in range(ims.shape[0]):
        im = ims[k]
        chans = (im[..., 0], im[..., 1], im[..., 2]) if colour else (im,)
        wk = np.ones(im.shape[:2], np.float32)
        if w_c != 0:
            lap = cv2.Laplacian(_grey(im, grey), cv2.CV_32F, ksize=1, borderType=cv2.BORDER_REFLECT_101)
            wk *= np.abs(lap) if w_c == 1 else np.power(np.abs(lap), np.float32(w_c))
        if colour and w_s != 0:
            mu = (chans[0] + chans[1] + chans[2]) * np.float32(1.0 / 3.0)
            var = ((chans[0] - mu) ** 2 + (chans[1] - mu) ** 2 + (chans[2] - mu) ** 2) * np.float32(1.0 / 3.0)
            sat = np.sqrt(var)  # standard deviation over R, G, B
            wk *= sat if w_s == 1 else np.power(sat, np.float32(w_s))
        if w_e != 0:
            # prod_c exp(-(I_c - 0.5)^2 / 2 sigma^2) = exp(-sum_c (I_c - 0.5)^2 / 2 sigma^2)
            ssq = np.zeros(im.shape[:2], np.float32)
            for c in chans:
                ssq += (c - half) ** 2
            wk *= np.exp(ssq * np.float32(-inv2s2 * w_e))
        weights[k] = wk + np.float32(1e-12)
    weights /= weights.sum(axis=0, keepdims=True)
    return weights


def _default_levels(shape) -> int:
    """OpenCV's ``maxlevel = floor(log2(min(H, W)))`` (the coarsest level is 1 to 2 pixels)."""
    m = min(shape[0], shape[1])
    return int(math.floor(math.log2(m))) if m >= 1 else 0


def exposure_fusion(images, *, w_exposedness: float = 1.0, w_saturation: float = 1.0, w_contrast: float = 1.0,
                    sigma: float = 0.2, grey: str = "mean", levels: int | None = None,
                    normalise: str = "max") -> np.ndarray:
    """Mertens exposure fusion of one bracket: weighted Laplacian-pyramid blend of the exposures.

    ``R = collapse(sum_k Lap(I_k) * Gauss(W_k))`` with the weights of :func:`mertens_weights`;
    the pyramids are Burt & Adelson's with the 5-tap binomial kernel ``[1 4 6 4 1] / 16``
    (``cv2.pyrDown`` / ``cv2.pyrUp``).

    Parameters
    ----------
    images : ndarray (E, H, W) or (E, H, W, 3)
        The exposures (uint8 / uint16 or float in [0, 1]); their order does not matter.
    w_exposedness, w_saturation, w_contrast, sigma, grey
        See :func:`mertens_weights`.
    levels : int, optional
        Pyramid levels below the full resolution; default ``floor(log2(min(H, W)))`` (OpenCV;
        HT goes on until the smallest side is 1 pixel, which is the same or one level more).
    normalise : {"max", "minmax", "clip"}
        ``"max"``: ``clip(R / max R, 0, 1)`` (HT-old ``MertensTMO.m``, the default);
        ``"minmax"``: ``(R - min R) / (max R - min R)`` (HT-new); ``"clip"``: ``clip(R, 0, 1)``
        (OpenCV returns ``R`` itself).

    Returns
    -------
    V : ndarray, float32, (H, W) or (H, W, 3), display-encoded.

    Notes
    -----
    Differences from HT: HT blurs with the same 5-tap kernel but decimates with ``imresize``
    (bicubic) and expands bilinearly; here ``pyrDown`` / ``pyrUp`` (as OpenCV and Burt &
    Adelson).  Differences from OpenCV ``MergeMertens``: the contrast is measured on the channel
    mean (``grey="mean"``, HT) instead of Rec. 601 luma (``grey="rec601"`` reproduces OpenCV);
    saturation is the standard deviation over channels (OpenCV omits the ``1/3`` under the square
    root, a constant factor that cancels in the normalisation); OpenCV does not rescale the
    result.  The well-exposedness width and the 1e-12 regulariser are the same.
    """
    ims = _to_unit(images)
    if normalise not in ("max", "minmax", "clip"):
        raise ValueError(f"normalise must be 'max', 'minmax' or 'clip', not {normalise!r}")
    raw = _fuse(ims, mertens_weights(ims, w_exposedness=w_exposedness, w_saturation=w_saturation,
                                     w_contrast=w_contrast, sigma=sigma, grey=grey), levels)
    return _normalise(raw, normalise)


def _fuse(ims: np.ndarray, weights: np.ndarray, levels: int | None) -> np.ndarray:
    """Blend the exposures ``ims`` (E, H, W[, 3]) with ``weights`` (E, H, W); unnormalised result."""
    h, w = ims.shape[1:3]
    nlev = _default_levels((h, w)) if levels is None else int(levels)
    if nlev < 0:
        raise ValueError(f"levels must be >= 0, got {levels}")
    colour = ims.ndim == 4
    acc: list[np.ndarray] | None = None
    for k in range(ims.shape[0]):
        gauss = [np.ascontiguousarray(ims[k])]
        wpyr = [np.ascontiguousarray(weights[k])]
        for _ in range(nlev):
            gauss.append(cv2.pyrDown(gauss[-1]))
            wpyr.append(cv2.pyrDown(wpyr[-1]))
        lap = []
        for lv in range(nlev):
            size = (gauss[lv].shape[1], gauss[lv].shape[0])
            lap.append(gauss[lv] - cv2.pyrUp(gauss[lv + 1], dstsize=size))
        lap.append(gauss[nlev])
        terms = [lp * (wp[..., None] if colour else wp) for lp, wp in zip(lap, wpyr)]
        if acc is None:
            acc = terms
        else:
            for lv in range(nlev + 1):
                acc[lv] += terms[lv]
    assert acc is not None
    out = acc[nlev]
    for lv in range(nlev - 1, -1, -1):
        size = (acc[lv].shape[1], acc[lv].shape[0])
        out = cv2.pyrUp(out, dstsize=size) + acc[lv]
    return out.astype(np.float32, copy=False)


def _normalise(raw: np.ndarray, how: str, scale: float | None = None) -> np.ndarray:
    if how == "clip":
        return np.clip(raw, 0.0, 1.0)
    if how == "minmax":
        lo, hi = float(raw.min()), float(raw.max())
        return np.clip((raw - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.clip(raw, 0.0, 1.0)
    m = float(raw.max()) if scale is None else scale
    return np.clip(raw / np.float32(m), 0.0, 1.0) if m > 0 else np.zeros_like(raw)


# --------------------------------------------------------------------------------------------
# The registered operator
# --------------------------------------------------------------------------------------------
@register("mertens", kind="bracket", channels="colour", encoding="display", family="fusion",
          aliases=("mertenstmo", "exposure-fusion", "mertens07"))
def mertens_tonemap(brackets, exposures_s, *, w_exposedness: float = 1.0, w_saturation: float = 1.0,
                    w_contrast: float = 1.0, sigma: float = 0.2, grey: str = "mean", levels: int | None = None,
                    normalise: str = "max") -> np.ndarray:
    """Mertens et al. (2007) exposure fusion of each slice's LDR bracket (HT MertensTMO).

    Parameters
    ----------
    brackets : ndarray (P, E, H, W) or (P, E, H, W, 3)
        The exposure bracket of every slice (uint8 / uint16, or float in [0, 1]).
    exposures_s : ndarray (P, E)
        Exposure times in seconds.  Exposure fusion does not use them (the weights depend on
        pixel values only); they are accepted for the bracket interface.
    w_exposedness, w_saturation, w_contrast, sigma, grey, levels
        See :func:`exposure_fusion` (HT defaults: all weights 1, sigma 0.2, channel-mean grey).
    normalise : {"max", "minmax", "stack-max", "clip"}
        As :func:`exposure_fusion`, per slice; ``"stack-max"`` divides every slice by the
        maximum over the whole stack (one scale for the focal stack instead of HT's per-image
        one).

    Returns
    -------
    V : ndarray, float32, (P, H, W[, 3]), display values in [0, 1] (already gamma-encoded).
    """
    br = np.asarray(brackets)
    if br.ndim not in (4, 5) or (br.ndim == 5 and br.shape[-1] != 3):
        raise ValueError(f"brackets must be (P, E, H, W) or (P, E, H, W, 3), got shape {br.shape}")
    if normalise not in NORMALISATIONS:
        raise ValueError(f"normalise must be one of {NORMALISATIONS}, not {normalise!r}")
    if sigma <= 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    if grey not in GREYS:
        raise ValueError(f"grey must be one of {GREYS}, not {grey!r}")
    raw = np.empty((br.shape[0],) + br.shape[2:], np.float32)
    for p in range(br.shape[0]):
        ims = _to_unit(br[p])
        wts = _weights(ims, float(w_exposedness), float(w_saturation), float(w_contrast), float(sigma), grey)
        raw[p] = _fuse(ims, wts, levels)
    if normalise == "stack-max":
        return _normalise(raw, "max")
    for p in range(raw.shape[0]):
        raw[p] = _normalise(raw[p], normalise)
    return raw


def mertens_from_radiance(radiance, *, fstop_step: float = 1.0, gamma: float = 2.2, **params) -> np.ndarray:
    """``mertens`` on a radiance stack: :func:`synthesize_brackets`, then :func:`mertens_tonemap`.

    ``params`` are those of :func:`mertens_tonemap`.  Returns float32 (P, H, W[, 3]) in [0, 1].
    This is HT ``MertensTMO(img)`` with an HDR image as input.
    """
    br, t = synthesize_brackets(radiance, fstop_step=fstop_step, gamma=gamma)
    return mertens_tonemap(br, np.broadcast_to(t, br.shape[:2]), **params)
