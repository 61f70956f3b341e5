"""The images the registration works on, prepared once per slice (:class:`_Slice`, :func:`_prepare`).

A slice is reduced to grey (:func:`_grey`) and linear light (:func:`_to_linear`, the encoding
guessed by :func:`_domain_of`), downsampled to the working size (:func:`_resize`) and divided by
its local mean (:func:`_normalised`).  From that: the registration image, a band-pass divided by
its local amplitude (:func:`_representation`), at the working size and at half of it; the ladder
of band energies at increasing blur that the blur equalisation reads (:func:`_ladder`,
:mod:`hdrsff.align.equalise`); a contrast figure; and the small log image that phase correlation
and the rough depth use.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

_NORM_SIGMA = 16.0  # px: local mean that normalises linear light
_BAND = (1.0, 3.0)  # px: band-pass of the registration images
_ENVELOPE = 3.0  # px: local amplitude normalisation
_FLOOR = 2.0  # noise floor of the amplitude normalisation, in median local energies
_WINDOW = 6.0  # px: window of the band energies that drive the blur equalisation
_EQ_STEP = 0.5  # blur ladder step of the equalisation, pixels of the working grid


def _grey(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        from ..io import to_gray

        return to_gray(img)
    if img.ndim != 2:
        raise ValueError(f"expected a 2-D grey image (or H x W x C colour), got shape {img.shape}")
    if np.issubdtype(img.dtype, np.integer):
        return img.astype(np.float32) / np.float32(np.iinfo(img.dtype).max)
    return img.astype(np.float32)


def _grey_view(image) -> np.ndarray:
    """:func:`_grey` without its copy of an image that is already 2-D float32 (for reading only)."""
    img = np.asarray(image)
    return img if img.ndim == 2 and img.dtype == np.float32 else _grey(img)


def _resize(img: np.ndarray, f: float) -> np.ndarray:
    if f == 1.0:
        return np.ascontiguousarray(img, np.float32)
    h, w = img.shape[:2]
    size = (max(1, int(round(w * f))), max(1, int(round(h * f))))
    return cv2.resize(np.ascontiguousarray(img, np.float32), size, interpolation=cv2.INTER_AREA)


def _domain_of(images) -> str:
    """Guess the intensity domain of a stack: integer or [0, 1] float -> "display"; clearly
    negative values (more than 5 % of the range below zero) -> "log"; else "linear"."""
    first = np.asarray(images[0])
    if np.issubdtype(first.dtype, np.integer):
        return "display"
    lo = min(float(np.min(x)) for x in images)
    hi = max(float(np.max(x)) for x in images)
    if lo < -0.05 * max(hi - lo, 1e-12):
        return "log"
    if lo >= 0.0 and hi <= 1.0 + 1e-6:
        return "display"
    return "linear"


def _to_linear(img: np.ndarray, domain: str) -> np.ndarray:
    """Linear light (float32, >= 0) from a grey image in ``domain``.

    "display": the sRGB transfer function is inverted (IEC 61966-2-1; the curve of 8-bit cameras
    and of the tone mappers' display encoding); "log": ``exp`` (natural log radiance, any offset);
    "linear": negative values (noise) are clipped to 0.
    """
    x = np.asarray(img, np.float32)
    if domain == "linear":
        return np.maximum(x, 0.0)
    if domain == "log":
        return np.exp(x - np.float32(x.max())).astype(np.float32)
    if domain == "display":
        x = np.clip(x, 0.0, 1.0)
        return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)
    raise ValueError(f"domain must be 'auto', 'linear', 'display' or 'log', not {domain!r}")


def _local_mean(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian local mean of width ``sigma`` px, computed at reduced size for wide kernels."""
    h, w = img.shape
    f = 1.0
    while sigma * f > 4.0 and min(h, w) * f >= 32:
        f *= 0.5
    if f == 1.0:
        return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    small = cv2.resize(img, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma * f, borderType=cv2.BORDER_REFLECT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def _normalised(lin: np.ndarray, sigma: float) -> np.ndarray:
    """``L / (G_sigma * L)``: linear light divided by its local mean (exposure-free, still linear in
    ``L`` at the scale of the defocus since the divisor is much smoother than the blur)."""
    mean = _local_mean(lin, sigma)
    return (lin / (mean + np.float32(1e-3 * max(float(mean.mean()), 1e-30)))).astype(np.float32)


def _representation(norm: np.ndarray, band=(1.0, 3.0), envelope: float = 3.0, floor: float = 2.0) -> np.ndarray:
    """Band-pass ``G_b1 - G_b2`` of the normalised image, divided by its local amplitude.

    ``B / sqrt(G_envelope * B^2 + floor * median(G_envelope * B^2))``: the envelope division makes
    the registration follow the *phase* of the texture (unchanged by a symmetric blur) rather than
    its amplitude (changed by defocus); the floor keeps noise-only regions (amplitude below the
    typical one) from being amplified to unit contrast.
    """
    bp = cv2.GaussianBlur(norm, (0, 0), band[0]) - cv2.GaussianBlur(norm, (0, 0), band[1])
    if envelope <= 0:
        return bp.astype(np.float32)
    e = cv2.GaussianBlur(bp * bp, (0, 0), envelope)
    fl = np.float32(floor * max(float(np.median(e[::3, ::3])), 1e-30))
    return (bp / np.sqrt(e + fl)).astype(np.float32)


def _ladder(norm: np.ndarray, levels: int, step: float, window: float) -> np.ndarray:
    """Log band energy of an image blurred by ``0, step, ..., levels * step`` px, at half size.

    ``log(G_window * (Laplacian(G_0.5 * (G_s * img)))^2)`` per level ``s`` (``levels + 1``
    float32 maps at half the image size: the energies are smooth, the band is that of the full
    grid -- the finest, most sensitive to a small change of blur).  The blurs are incremental.
    """
    h, w = norm.shape
    hh, hw = max(8, round(h / 2)), max(8, round(w / 2))
    out = np.empty((levels + 1, hh, hw), np.float32)
    x = norm
    prev = 0.0
    tiny = np.float32(1e-20)
    for i in range(levels + 1):
        s = i * step
        if i:
            x = cv2.GaussianBlur(x, (0, 0), math.sqrt(s * s - prev * prev), borderType=cv2.BORDER_REFLECT)
            prev = s
        lap = cv2.Laplacian(cv2.GaussianBlur(x, (0, 0), 0.5), cv2.CV_32F)
        e = cv2.resize(lap * lap, (hw, hh), interpolation=cv2.INTER_AREA)
        out[i] = np.log(cv2.GaussianBlur(e, (0, 0), 0.5 * window) + tiny)
    return out


@dataclass
class _Slice:
    """What the registration needs of one slice, computed once per slice."""

    norm: np.ndarray  # linear light at the working size / its local mean
    rep: np.ndarray  # registration image (band-pass, envelope-normalised) at the working size
    rep_half: np.ndarray  # the same at half the working size (coarse level)
    ladder: np.ndarray | None  # log band energies at half size (blur equalisation, depth index)
    contrast: float  # std of the heavily low-passed normalised image (contrast match)
    phase: np.ndarray  # image for phase correlation (<= 256 px)


def _prepare(lin: np.ndarray, *, sn: float, band, envelope: float, floor: float, ladder_levels: int,
             window: float) -> _Slice:
    norm = _normalised(lin, sn)
    rep = _representation(norm, band, envelope, floor)
    h, w = norm.shape
    hh, hw = max(8, round(h / 2)), max(8, round(w / 2))
    norm_half = cv2.resize(norm, (hw, hh), interpolation=cv2.INTER_AREA)
    rep_half = _representation(norm_half, band, envelope, floor)
    lad = _ladder(norm, ladder_levels, _EQ_STEP, window) if ladder_levels else None
    contrast = float(cv2.GaussianBlur(norm_half, (0, 0), 8.0).std())  # a scale the defocus hardly changes
    f = min(1.0, 256.0 / max(h, w))
    small = _resize(np.log(lin + np.float32(1e-3 * max(float(lin.mean()), 1e-30))), f)
    return _Slice(norm, rep, rep_half, lad, contrast, small)


def _slice_options(max_blur: float):
    levels = int(math.ceil(float(max_blur) / _EQ_STEP))
    return dict(sn=_NORM_SIGMA, band=_BAND, envelope=_ENVELOPE, floor=_FLOOR, ladder_levels=levels,
                window=_WINDOW)
