"""Tone-mapping primitives shared by the registry and every operator family.

This module imports nothing else of :mod:`hdrsff.tonemap`: the dispatcher in :mod:`.registry`
and the operator modules build on it (``shared/spec/hdr.md`` section 2.1).

* :func:`luminance` -- Rec. 709 luminance ``L = 0.2126 R + 0.7152 G + 0.0722 B`` (HT ``lum.m``);
* :func:`restore_colour` -- ``out_c = Y (C_c / L)^s`` (HT ``ChangeLuminance`` for ``s = 1``,
  OpenCV ``mapLuminance`` for general ``s``);
* :func:`gamma_encode`, :func:`rec709_encode`, :func:`encode` -- display encodings (HT
  ``GammaTMO`` and ``GammaDrago``);
* :func:`guided_filter` -- He, Sun & Tang's box-filter guided filter (``cv2.ximgproc`` is not
  part of opencv-python-headless);
* :func:`relative_epsilon`, :func:`stack_quantiles`, :func:`quantiles`, :func:`as_mask`,
  :func:`masked_values`, :func:`log_luminance` -- the small stack-global statistics the
  operators share;
* :func:`synthesize_brackets` -- an LDR exposure bracket rendered from radiance, for the
  ``"bracket"`` operators when only radiance is given.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

REC709 = (0.2126, 0.7152, 0.0722)
"""Rec. 709 / sRGB luminance weights (HT ``ColorSpace/lum.m``)."""


# --------------------------------------------------------------------------------------------
# Colour and encodings
# --------------------------------------------------------------------------------------------
def luminance(radiance, colour: bool | None = None) -> np.ndarray:
    """Luminance of a grey or RGB image or stack, float32.

    Parameters
    ----------
    radiance : array_like, (..., H, W) or (..., H, W, 3)
        Relative radiance.
    colour : bool, optional
        Whether the last axis holds R, G, B.  By default an array of 3 or more dimensions whose
        last axis has length 3 is read as RGB (pass ``colour=False`` for a grey (P, H, 3)
        stack); anything else is already luminance and is returned as float32.

    Returns
    -------
    L : ndarray, float32, (..., H, W)
        ``L = 0.2126 R + 0.7152 G + 0.0722 B`` (Rec. 709; HDR Toolbox ``lum.m``,
        ``shared/spec/hdr.md`` section 2.1).
    """
    a = np.asarray(radiance)
    if colour is None:
        colour = a.ndim >= 3 and a.shape[-1] == 3
    if colour:
        if a.shape[-1] != 3:
            raise ValueError(f"an RGB array needs a last axis of length 3, got shape {a.shape}")
        a = a.astype(np.float32, copy=False)
        return (np.float32(REC709[0]) * a[..., 0] + np.float32(REC709[1]) * a[..., 1]
                + np.float32(REC709[2]) * a[..., 2])
    return np.ascontiguousarray(a, dtype=np.float32)


def restore_colour(colour, lum, y, saturation: float = 1.0) -> np.ndarray:
    """Put colour back on a tone-mapped luminance: ``out_c = Y (C_c / L)^s``.

    Parameters
    ----------
    colour : ndarray, (..., 3)
        The input radiance ``C``.
    lum : ndarray, (...)
        Its luminance ``L`` (:func:`luminance`).
    y : ndarray, (...)
        The new (linear) luminance ``Y``.
    saturation : float
        Exponent ``s``; 1 keeps the colour ratios exactly (HT ``ChangeLuminance``), smaller
        values desaturate (OpenCV ``mapLuminance``).

    Returns
    -------
    out : ndarray, float32, (..., 3), linear (not clipped).  Where ``L = 0`` the ratio is taken
    as 0, as HT's ``RemoveSpecials`` does.
    """
    c = np.asarray(colour, dtype=np.float32)
    lum = np.asarray(lum, dtype=np.float32)
    tiny = np.float32(np.finfo(np.float32).tiny)
    ratio = np.maximum(c, 0) / np.maximum(lum, tiny)[..., None]
    if saturation != 1.0:
        ratio = np.power(ratio, np.float32(saturation))
    return (ratio * np.asarray(y, dtype=np.float32)[..., None]).astype(np.float32, copy=False)


def gamma_encode(y, gamma: float = 2.2) -> np.ndarray:
    """Display encoding ``V = clip(Y, 0, 1)^(1/gamma)`` (HT ``GammaTMO(img, gamma, 0, 0)``), float32."""
    y = np.clip(np.asarray(y, dtype=np.float32), 0.0, 1.0)
    return np.power(y, np.float32(1.0 / float(gamma)), dtype=np.float32)


def rec709_encode(y) -> np.ndarray:
    """Rec. 709-like encoding used for Drago (HT ``GammaDrago``), float32 in [0, 1].

    ``V = 4.5 Y`` for ``Y <= 0.018``, otherwise ``1.099 Y^(0.9/2.2) - 0.099``
    (``shared/spec/hdr.md`` section 2.1; HT ``GammaDrago.m`` with its defaults gamma 2.2,
    slope 4.5, start 0.018).  As in HT the exponent is ``0.9/2.2`` rather than Rec. 709's 0.45,
    so the curve is not continuous at the knee (0.081 below, 0.114 above).
    """
    y = np.clip(np.asarray(y, dtype=np.float32), 0.0, 1.0)
    hi = np.float32(1.099) * np.power(y, np.float32(0.9 / 2.2)) - np.float32(0.099)
    return np.clip(np.where(y <= 0.018, np.float32(4.5) * y, hi), 0.0, 1.0).astype(np.float32)


ENCODINGS = {
    "gamma": "clip(Y)^(1/display_gamma), display_gamma = 2.2 by default (HT GammaTMO)",
    "rec709": "Rec. 709-like curve (HT GammaDrago)",
    "display": "the operator's output is already display-encoded",
}


def encode(y, encoding: str, display_gamma: float = 2.2) -> np.ndarray:
    """Apply one of :data:`ENCODINGS` and clip to [0, 1]."""
    if encoding == "gamma":
        return gamma_encode(y, display_gamma)
    if encoding == "rec709":
        return rec709_encode(y)
    if encoding == "display":
        return np.clip(np.asarray(y, dtype=np.float32), 0.0, 1.0)
    raise ValueError(f"unknown encoding {encoding!r}; known: {', '.join(ENCODINGS)}")


# --------------------------------------------------------------------------------------------
# Guided filter (He, Sun & Tang, ECCV 2010 / TPAMI 2013)
# --------------------------------------------------------------------------------------------
def _window_mean(f: np.ndarray, ksize: int, count: np.ndarray) -> np.ndarray:
    # Sum over the part of the window inside the image, divided by the number of such pixels.
    # cv2.blur with a zero (constant) border gives sum / ksize^2; ``count`` is blur(ones).
    return cv2.blur(f, (ksize, ksize), borderType=cv2.BORDER_CONSTANT) / count


_COUNTS: dict = {}


def _window_count(shape, ksize: int) -> np.ndarray:
    """``blur(ones)`` with a zero border: the in-image pixel count of every window / ksize^2
    (cached per shape: every slice of a stack uses the same one; read-only)."""
    key = (tuple(shape), int(ksize))
    c = _COUNTS.get(key)
    if c is None:
        c = cv2.blur(np.ones(shape, np.float32), (ksize, ksize), borderType=cv2.BORDER_CONSTANT)
        c.flags.writeable = False
        if len(_COUNTS) > 8:
            _COUNTS.clear()
        _COUNTS[key] = c
    return c


def guided_filter(guide, src=None, radius: int = 8, eps: float = 0.01) -> np.ndarray:
    """Box-filter guided filter of He, Sun & Tang (2010), grey guide, float32.

    For each window ``w_k`` of size ``(2r+1)^2`` the output is locally linear in the guide,
    ``q = a_k I + b_k`` with ``a_k = cov_k(I, p) / (var_k(I) + eps)`` and
    ``b_k = mean_k(p) - a_k mean_k(I)``; the coefficients are averaged over all windows that
    cover a pixel: ``q_i = mean(a)_i I_i + mean(b)_i`` (He et al. 2010, Algorithm 1).

    Parameters
    ----------
    guide : ndarray (H, W)
        Guidance image ``I``.
    src : ndarray (H, W), optional
        Image to filter ``p``; defaults to the guide itself (self-guided, edge-preserving
        smoothing, the use in FS-LTMO, ``shared/spec/hdr.md`` section 2.6 step 2).
    radius : int
        Window radius ``r`` in pixels (the window is ``2r+1`` wide).
    eps : float
        Regulariser, in squared units of the guide (for a log10 image, decades squared:
        ``eps = 0.16`` means edges of about 0.4 decades are kept).

    Returns
    -------
    q : ndarray, float32, (H, W)

    Notes
    -----
    As in He's reference code the box means are over the part of each window that lies inside
    the image (``N = boxfilter(ones)``), not over a padded image.  ``cv2.ximgproc.guidedFilter``
    reflects the border instead, so the two differ within ``r`` pixels of the edge.  A constant
    is subtracted from the guide and the source before the box sums (the filter is exactly
    shift-equivariant) to keep the float32 variance free of cancellation.
    """
    guide = np.asarray(guide, dtype=np.float32)
    if guide.ndim != 2:
        raise ValueError(f"guided_filter needs a 2-D guide, got shape {guide.shape}")
    self_guided = src is None
    p = guide if self_guided else np.asarray(src, dtype=np.float32)
    if p.shape != guide.shape:
        raise ValueError(f"guide {guide.shape} and source {p.shape} differ in shape")
    r = int(radius)
    if r < 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    if r == 0 or guide.size == 0:
        return p.copy()
    k = 2 * r + 1
    count = _window_count(guide.shape, k)
    i0 = np.float32(np.mean(guide, dtype=np.float64))
    ic = np.ascontiguousarray(guide - i0)
    mean_i = _window_mean(ic, k, count)
    var_i = _window_mean(ic * ic, k, count) - mean_i * mean_i
    np.maximum(var_i, 0, out=var_i)
    if self_guided:
        pc, p0, mean_p, cov = ic, i0, mean_i, var_i
    else:
        p0 = np.float32(np.mean(p, dtype=np.float64))
        pc = np.ascontiguousarray(p - p0)
        mean_p = _window_mean(pc, k, count)
        cov = _window_mean(ic * pc, k, count) - mean_i * mean_p
    a = cov / (var_i + np.float32(eps))
    b = mean_p - a * mean_i
    q = _window_mean(a, k, count) * ic + _window_mean(b, k, count)
    q += p0
    return q.astype(np.float32, copy=False)


# --------------------------------------------------------------------------------------------
# Stack-global statistics
# --------------------------------------------------------------------------------------------
def as_mask(mask, shape: tuple[int, ...]) -> np.ndarray | None:
    """Validate a foreground mask against a (P, H, W) stack; return it as bool (H, W) or (P, H, W).

    ``None`` stays ``None``.  A mask with no foreground pixel is an error (no statistics can be
    taken over it).
    """
    if mask is None:
        return None
    m = np.asarray(mask).astype(bool, copy=False)
    if m.shape != tuple(shape[1:]) and m.shape != tuple(shape):
        raise ValueError(f"mask of shape {m.shape} matches neither one slice {tuple(shape[1:])} "
                         f"nor the stack {tuple(shape)}")
    if not m.any():
        raise ValueError("mask selects no pixel")
    return m


def masked_values(stack: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """The values of a (P, H, W) stack inside ``mask`` ((H, W) applies to every slice), 1-D."""
    if mask is None:
        return stack.reshape(-1)
    if mask.ndim == stack.ndim - 1:
        return stack[:, mask].reshape(-1)
    return stack[mask]


def quantiles(values, qs, *, sample: int = 64) -> np.ndarray:
    """``np.quantile(values, qs)`` (linear interpolation, float64), bit for bit, in a few passes.

    A whole stack holds ~10^7 values, and a full ``np.partition`` of them costs ~0.1 s per call.
    Here the two order statistics of each quantile are bracketed from a sorted random sample
    (``n / sample`` values drawn at random; the bracket is 6 binomial standard deviations wide), counted
    below the bracket, and selected from the values inside it; interpolated as numpy does.  If a
    bracket misses (it cannot for finite values but for a pathological order) -- or for NaN, or
    a small input -- it is ``np.quantile`` itself.
    """
    v = np.ravel(np.asarray(values))
    q = np.asarray(qs, dtype=np.float64)
    n = v.size
    if n < 64 * sample or q.ndim != 1:
        return np.quantile(v, q).astype(np.float64)
    # a random sample (fixed seed): a strided one aliases with the image rows
    sub = np.sort(v[np.random.default_rng(12345).integers(0, n, n // sample)])
    m = sub.size
    ks, brackets = [], []
    for qi in q:
        h = (n - 1) * float(qi)
        k = int(math.floor(h))
        pos = float(qi) * (m - 1)
        margin = 6.0 * math.sqrt(max(m * float(qi) * (1.0 - float(qi)), 1.0)) + 2.0
        ks.append((h, k, min(k + 1, n - 1)))
        brackets.append((sub[max(int(pos - margin), 0)], sub[min(int(math.ceil(pos + margin)), m - 1)]))
    # one pass over the values in blocks that stay in the cache: the NaN test (a NaN sum: a NaN, or
    # both infinities), and per quantile the count below its bracket and the values inside it
    total = 0.0
    below = [0] * q.size
    inside: list[list[np.ndarray]] = [[] for _ in range(q.size)]
    step = _QUANTILE_BLOCK
    for s0 in range(0, n, step):
        blk = v[s0:s0 + step]
        total += float(blk.sum(dtype=np.float64))
        for i, (a, b) in enumerate(brackets):
            below[i] += int(np.count_nonzero(blk < a))
            inside[i].append(blk[(blk >= a) & (blk <= b)])
    if math.isnan(total):
        return np.quantile(v, q).astype(np.float64)
    out = np.empty(q.size, np.float64)
    for i, (h, k, k1) in enumerate(ks):
        ins = np.concatenate(inside[i])
        if not (below[i] <= k and k1 < below[i] + ins.size):
            return np.quantile(v, q).astype(np.float64)
        part = np.partition(ins, [k - below[i], k1 - below[i]])
        pair = np.array([part[k - below[i]], part[k1 - below[i]]], dtype=v.dtype)
        out[i] = np.quantile(pair, np.array([h - k]))[0]  # numpy's own interpolation between the two
    return out


_QUANTILE_BLOCK = 1 << 18
""":func:`quantiles` reads the values in blocks of this many (1 MB of float32: they stay in the cache)."""


def stack_quantiles(stack: np.ndarray, qs, mask: np.ndarray | None = None) -> np.ndarray:
    """Quantiles (fractions in [0, 1]) of a stack over all slices (and over ``mask``), float64.

    Linear interpolation between order statistics (numpy's default, :func:`quantiles`).
    """
    v = masked_values(np.asarray(stack), mask)
    return quantiles(v, qs)


def relative_epsilon(lum: np.ndarray, rel: float = 1e-6, quantile: float = 0.999) -> float:
    """The log offset ``eps = rel * P99.9(L)`` over the whole stack (spec 2.6 step 1).

    Falls back to the smallest normal float32 when the stack is black, so that ``log10(L + eps)``
    stays finite.
    """
    p = float(quantiles(np.asarray(lum).reshape(-1), [quantile])[0]) if np.size(lum) else 0.0
    eps = rel * p
    return eps if eps > 0 else float(np.finfo(np.float32).tiny)


def log_luminance(lum: np.ndarray, eps: float) -> np.ndarray:
    """``log10(max(L, 0) + eps)`` in float32."""
    l = np.maximum(np.asarray(lum, dtype=np.float32), 0) + np.float32(eps)
    return np.log10(l, dtype=np.float32)


# --------------------------------------------------------------------------------------------
# Synthetic brackets from radiance
# --------------------------------------------------------------------------------------------
def synthesize_brackets(radiance, *, fstop_step: float = 1.0, gamma: float = 2.2, q_lo: float = 0.001,
                        q_hi: float = 0.999) -> tuple[np.ndarray, np.ndarray]:
    """An LDR exposure bracket rendered from HDR radiance, as HT's ``GenerateExposureBracketing``.

    With ``L_lo``, ``L_hi`` the ``q_lo`` and ``q_hi`` quantiles of the positive luminance over the
    **whole stack**, the exposures are ``t_i = 2^i`` for
    ``i = -(floor(log2 L_hi) + 1), ..., 1 - ceil(log2 L_lo)`` in steps of ``fstop_step`` (the
    darkest leaves ``L_hi`` unclipped, the brightest lifts ``L_lo`` to about 1), and exposure
    ``i`` is ``clip((t_i C)^(1/gamma), 0, 1)`` per channel (HT-old
    ``Tmo/util/GenerateExposureBracketing.m``; spec section 2.2, operator 7: 1 f-stop apart,
    gamma 2.2).

    Parameters
    ----------
    radiance : ndarray (P, H, W) or (P, H, W, 3)
        Relative radiance.
    fstop_step : float
        Spacing of the exposures in f-stops (1, as ``MertensTMO`` asks).
    gamma : float
        Encoding gamma of the synthetic camera (2.2).
    q_lo, q_hi : float
        Quantiles of the positive luminance that the bracket must cover (0.1 %, 99.9 %).

    Returns
    -------
    brackets : ndarray, float32, (P, E, H, W[, 3]) in [0, 1]
    exposures : ndarray, float64, (E,), relative exposure times ``2^i`` ("seconds" for a unit
        radiance scale).

    Notes
    -----
    Deviation: HT computes the exposures per image; a focal stack needs one bracket shape
    (E exposures for every slice) and a real acquisition uses the same times for every slice,
    so the quantiles are taken over the whole stack.  HT-new's default ``'histogram'``
    sampling (greedy covering, not 1 stop apart) is not reproduced.  An all-black stack gets the
    single exposure 1.
    """
    rad = np.asarray(radiance, dtype=np.float32)
    if not (rad.ndim == 3 or (rad.ndim == 4 and rad.shape[-1] == 3)):
        raise ValueError(f"radiance must be (P, H, W) or (P, H, W, 3), got shape {rad.shape}")
    if not np.isfinite(rad).all():
        raise ValueError("radiance contains NaN or infinite values")
    if fstop_step <= 0 or gamma <= 0:
        raise ValueError(f"fstop_step and gamma must be positive, got {fstop_step}, {gamma}")
    rad = np.maximum(rad, 0)
    lum = luminance(rad, colour=rad.ndim == 4)
    pos = lum[lum > 0]
    if pos.size == 0:
        t = np.array([1.0])
    else:
        lo, hi = np.quantile(pos.astype(np.float64), [q_lo, q_hi])
        i_min = -(math.floor(math.log2(hi)) + 1)
        i_max = 1 - math.ceil(math.log2(lo))
        n = int(math.floor((i_max - i_min) / fstop_step + 1e-9)) + 1
        t = 2.0 ** (i_min + fstop_step * np.arange(max(n, 1)))
    inv_g = np.float32(1.0 / gamma)
    out = np.empty((rad.shape[0], t.size) + rad.shape[1:], np.float32)
    for e, te in enumerate(t):
        out[:, e] = np.clip(np.power(rad * np.float32(te), inv_g), 0.0, 1.0)
    return out, t
