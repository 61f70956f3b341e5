"""The dense fill of the unreliable pixels of a depth map from the reliable ones, edge-aware.

A multi-scale push-pull (Gortler, Grzeszczuk, Szeliski & Cohen, "The Lumigraph", SIGGRAPH 1996)
whose push step is a joint bilateral upsampling guided by an image of the scene (Kopf, Cohen,
Lischinski & Uyttendaele, "Joint bilateral upsampling", SIGGRAPH 2007): every pixel gets a value
whenever one pixel is reliable, and across an edge of the guide a pixel takes its value from coarse
cells that look like it rather than from the other side (:func:`fill_unreliable`); and the median
filter with symmetric padding of the final depth (:func:`_median`).
"""
from __future__ import annotations

import cv2
import numpy as np

from .._threads import parallel

__all__ = ["FILL_SIGMA_RANGE", "CONSISTENT_WEIGHT", "CONSISTENT_TOLERANCE", "CONSISTENT_AGREEMENT", "CONSISTENT_PASSES",
           "fill_unreliable",
           "fill_consistent"]


FILL_SIGMA_RANGE = 0.3
"""Range sigma of the guided fill in :func:`hdrsff.focus.depth.estimate_depth` (fraction of the guide's
1-99 % range; :func:`fill_unreliable`'s own default is 0.1)."""


CONSISTENT_WEIGHT = 0.05
"""Largest confidence with which a gated pixel's own depth enters the fill (:func:`fill_consistent`)."""

CONSISTENT_TOLERANCE = 2.5
"""Slices: the width of the agreement between a gated pixel's own depth and the fill around it
(:func:`fill_consistent`)."""

CONSISTENT_AGREEMENT = 0.5
"""A connected area of gated pixels votes only where more than this share of it agrees with the fill from
the reliable pixels (within :data:`CONSISTENT_TOLERANCE`); all of it agreeing: full weight."""

CONSISTENT_PASSES = 2
"""Fills after the first in :func:`fill_consistent`, each weighting the gated pixels by their agreement
with the one before."""


def _median(img: np.ndarray, size: int) -> np.ndarray:
    """``size`` x ``size`` median with symmetric padding (MATLAB ``medfilt2`` pads with zeros)."""
    size = int(size)
    if size <= 1:
        return img
    if size % 2 == 0:
        size += 1
    if size <= 5:  # OpenCV's float median (3 and 5 only) on a symmetrically padded copy
        r = size // 2
        padded = cv2.copyMakeBorder(np.ascontiguousarray(img, np.float32), r, r, r, r, cv2.BORDER_REFLECT)
        return np.ascontiguousarray(cv2.medianBlur(padded, size)[r:-r, r:-r])
    from scipy import ndimage  # wider medians only (not on the default path)

    return ndimage.median_filter(img, size=size, mode="reflect").astype(np.float32)


def _pool_sum(a: np.ndarray) -> np.ndarray:
    """2 x 2 sums over the first two axes (odd sizes padded with zeros)."""
    h, w = a.shape[:2]
    if h % 2 or w % 2:
        a = np.pad(a, ((0, h % 2), (0, w % 2)) + ((0, 0),) * (a.ndim - 2))
    return _area_half(a) * np.float32(4)


def _pool_mean(a: np.ndarray) -> np.ndarray:
    """2 x 2 means over the first two axes (odd sizes padded by replication)."""
    h, w = a.shape[:2]
    if h % 2 or w % 2:
        a = np.pad(a, ((0, h % 2), (0, w % 2)) + ((0, 0),) * (a.ndim - 2), mode="edge")
    return _area_half(a)


def _area_half(a: np.ndarray) -> np.ndarray:
    """The 2 x 2 block means of an even-sized float32 array (H, W) or (H, W, C): OpenCV's area
    resampling at exactly half the size (20 x faster than numpy's reshape-and-sum, the same values)."""
    a = np.ascontiguousarray(a, np.float32)
    h2, w2 = a.shape[0] // 2, a.shape[1] // 2
    if a.ndim == 3 and a.shape[2] > 4:  # OpenCV resizes at most 4 channels at once
        return np.stack([_area_half(a[..., k]) for k in range(a.shape[2])], axis=-1)
    out = cv2.resize(a, (w2, h2), interpolation=cv2.INTER_AREA)
    return out.reshape((h2, w2) + a.shape[2:])


def _tent(d: float) -> np.float32:
    return np.float32(max(0.0, 1.5 - abs(d)))


def _jb_upsample(coarse: np.ndarray, g_fine, g_coarse, shape, floor: np.float32) -> np.ndarray:
    """Joint bilateral upsampling by 2 (Kopf et al. 2007) of a dense coarse map.

    Every fine pixel combines the 3 x 3 coarse pixels around its parent with tent weights of
    the distance between centres (radius 1.5 coarse pixels) times the range weight of the guide,
    ``max(exp(-(g_fine - g_coarse)^2 / 2), floor)`` (guides pre-scaled by the range sigma).
    """
    h, w = shape
    ch, cw = coarse.shape
    cp = cv2.copyMakeBorder(coarse, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    gcp = None
    if g_coarse is not None:
        gcp = np.pad(g_coarse, ((1, 1), (1, 1)) + ((0, 0),) * (g_coarse.ndim - 2), mode="edge")
    out = np.empty((h, w), np.float32)

    def phase(pp):  # the fine pixels of one parity (py, px): disjoint, so the four run on threads
        py, px = pp
        ny, nx = (h - py + 1) // 2, (w - px + 1) // 2
        if ny <= 0 or nx <= 0:
            return
        dy = (2 * py - 1) / 4.0  # fine centre relative to its parent's centre, coarse units
        dx = (2 * px - 1) / 4.0
        gf = None if g_fine is None else g_fine[py::2, px::2]
        num = np.zeros((ny, nx), np.float32)
        den = np.zeros((ny, nx), np.float32)
        for oy in (-1, 0, 1):
            wy = _tent(oy - dy)
            for ox in (-1, 0, 1):
                ws = wy * _tent(ox - dx)
                sl = (slice(1 + oy, 1 + oy + ny), slice(1 + ox, 1 + ox + nx))
                if gcp is not None:
                    diff = gcp[sl] - gf
                    dd = diff * diff if diff.ndim == 2 else np.einsum("ijk,ijk->ij", diff, diff)
                    r = np.exp(np.float32(-0.5) * dd)
                    np.maximum(r, floor, out=r)
                    r *= ws
                else:
                    r = ws
                num += r * cp[sl]
                den += r
        out[py::2, px::2] = num / den

    phases = [(0, 0), (0, 1), (1, 0), (1, 1)]
    if h * w >= 1 << 16:
        parallel(phase, phases)
    else:  # small levels: not worth the threads
        for pp in phases:
            phase(pp)
    return out


def fill_unreliable(
    depth,
    reliable,
    guide=None,
    *,
    weights=None,
    sigma_range: float = 0.1,
    floor: float = 1e-3,
    median: int = 0,
    soft=None,
    soft_weight: float = 0.1,
) -> np.ndarray:
    """Dense depth: unreliable pixels take depth from reliable neighbours, edge-aware.

    A multi-scale push-pull (Gortler et al., "The Lumigraph", SIGGRAPH 1996) whose push step is a
    joint bilateral upsampling guided by ``guide`` (Kopf et al., SIGGRAPH 2007):

    * pull: ``W_{l+1} = min(1, sum_children W_l)``, ``X_{l+1} = sum W_l X_l / sum W_l`` over 2 x 2
      children, from the full-resolution confidence ``W_0`` (1 on reliable pixels, or
      ``weights``; 0 elsewhere) up to a 1 x 1 level; the guide is averaged alongside;
    * push: from the coarsest level down, ``X_l <- W_l X_l + (1 - W_l) U(X_{l+1})`` where ``U``
      combines the 3 x 3 coarse neighbours with tent weights and the range weight
      ``r = max(exp(-(g_l - g_{l+1})^2 / (2 (sigma_range range(g))^2)), floor)``.

    So a hole of any size is filled from the nearest data at the right scale (dense: every
    pixel gets a value whenever one pixel is reliable), and across a guide edge a pixel takes
    its value from coarse cells that look like it (high ``r``) rather than from the other side.
    Reliable pixels keep their depth exactly.  Cost: about 4/3 x 9 bilateral taps per pixel.

    Parameters
    ----------
    depth : (H, W) array
        Depth (any unit); values at unreliable pixels are ignored (NaN allowed there).
    reliable : (H, W) bool array
        Pixels whose depth is trusted.
    guide : (H, W) or (H, W, C) array, optional
        Edge guide, e.g. the all-in-focus or a grey image.  Without it, the plain push-pull.
    weights : (H, W) array, optional
        Confidence of the reliable pixels in ``(0, 1]`` (e.g. a normalised reliability) for the
        pull; default 1.
    sigma_range : float
        Range sigma as a fraction of the guide's 1-99 percentile range.
    floor : float
        Smallest range weight (keeps the result defined when no coarse neighbour is similar).
    median : int
        Side of a final median filter (0: none).
    soft : (H, W) bool or float array, optional
        Pixels whose depth is a weak estimate (e.g. :func:`hdrsff.focus.gates.halo_repick`'s): they enter the pull
        *and* the finest push with confidence ``soft_weight`` instead of 0, so they decide a hole
        that no reliable pixel reaches, while among reliable pixels they are outvoted; their value
        is blended, not kept.  A float array gives every pixel its own confidence (0: not soft).
    soft_weight : float
        Confidence of the ``soft`` pixels, in ``(0, 1)``, when ``soft`` is a bool array.

    Returns
    -------
    float32 (H, W), finite everywhere.  If no pixel is reliable (nor soft), the input (NaN
    replaced by its finite mean) is returned.
    """
    d_in = np.asarray(depth, np.float32)
    rel = np.asarray(reliable, bool)
    if rel.shape != d_in.shape or d_in.ndim != 2:
        raise ValueError(f"depth {d_in.shape} and reliable {rel.shape} must be the same 2-D shape")
    rel = rel & np.isfinite(d_in)
    h, w = d_in.shape
    sft = None
    if soft is not None:
        soft = np.asarray(soft)
        if soft.shape != rel.shape:
            raise ValueError(f"soft {soft.shape} must have the depth's shape {rel.shape}")
        if soft.dtype == bool:
            soft_w = np.where(soft, np.float32(min(max(float(soft_weight), 1e-6), 1.0)), np.float32(0))
        else:
            soft_w = np.clip(np.nan_to_num(soft.astype(np.float32)), 0.0, 1.0)
        sft = (soft_w > 0) & ~rel & np.isfinite(d_in)
        if not sft.any():
            sft = None
        elif not rel.any():  # only weak estimates: they are all there is
            rel, sft = sft, None

    if not rel.any():
        fin = np.isfinite(d_in)
        out = np.where(fin, d_in, np.float32(d_in[fin].mean()) if fin.any() else np.float32(0))
        return _median(out.astype(np.float32), median)
    known = rel if sft is None else rel | sft
    d = np.where(known, d_in, np.float32(0)).astype(np.float32)
    if rel.all():
        return _median(d, median)
    c = rel.astype(np.float32)
    if weights is not None:
        c *= np.clip(np.asarray(weights, np.float32), 1e-6, 1.0)
    w0 = rel.astype(np.float32)  # confidence at the finest level of the push
    if sft is not None:
        c[sft] = soft_w[sft]
        w0[sft] = soft_w[sft]
    g = guide if isinstance(guide, _GuidePyramid) or guide is None else _GuidePyramid(guide, (h, w), sigma_range)
    x = _push_pull(d, c, w0, g, np.float32(floor))
    x = np.where(rel, d, x).astype(np.float32)
    return _median(x, median)


def _scaled_guide(guide, shape, sigma_range: float) -> np.ndarray:
    """The fill's guide in units of its range sigma (``sigma_range`` times the guide's 1-99 percentile
    range), float32 (H, W) or (H, W, C)."""
    h, w = shape
    g = np.asarray(guide, np.float32)
    if g.shape[:2] != (h, w) or g.ndim not in (2, 3):
        raise ValueError(f"guide shape {g.shape} does not match depth {(h, w)}")
    lo, hi = np.percentile(g, [1, 99])
    sr = float(sigma_range) * max(float(hi - lo), 1e-12)
    g = (g / np.float32(sr)).astype(np.float32)  # in units of the range sigma
    if g.ndim == 3 and g.shape[2] == 1:
        g = g[..., 0]
    return g


class _GuidePyramid:
    """The fill's guide in units of its range sigma (:func:`_scaled_guide`) and its 2 x 2 means down to
    1 x 1 pixel, the levels of the push-pull: made once for the fills of one depth map."""

    def __init__(self, guide, shape, sigma_range: float):
        g = _scaled_guide(guide, shape, sigma_range)
        self.shape = tuple(shape)
        self.levels = [g]
        while max(self.levels[-1].shape[:2]) > 1:
            self.levels.append(_pool_mean(self.levels[-1]))


def _push_pull(d: np.ndarray, c: np.ndarray, w0: np.ndarray, g, fl: np.float32) -> np.ndarray:
    """The push-pull of :func:`fill_unreliable`: ``d`` with confidence ``c`` pulled up to a 1 x 1 level
    (``g``: the :class:`_GuidePyramid` of the guide, or None), then pushed down by joint bilateral
    upsampling with range weight floor ``fl``; ``w0`` is the confidence of the finest level of the push."""
    if g is not None and g.shape != d.shape:
        raise ValueError(f"guide shape {g.shape} does not match depth {d.shape}")
    # pull
    xs, ws = [d], [c]
    gs = g.levels if g is not None else None
    while max(xs[-1].shape) > 1:
        wl, xl = ws[-1], xs[-1]
        sw = _pool_sum(wl)
        sx = _pool_sum(wl * xl)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = np.where(sw > 0, sx / sw, np.float32(0)).astype(np.float32)
        xs.append(xn)
        ws.append(np.minimum(sw, np.float32(1)).astype(np.float32))
    if gs is None:
        gs = [None] * len(xs)
    # push
    x = xs[-1]
    for lev in range(len(xs) - 2, -1, -1):
        up = _jb_upsample(x, gs[lev], gs[lev + 1], xs[lev].shape, fl)
        wl = ws[lev] if lev > 0 else w0
        x = (wl * xs[lev] + (1 - wl) * up).astype(np.float32)
    return x


def fill_consistent(depth, reliable, candidates, step: float, guide=None, *, sigma_range: float = 0.1,
                    median: int = 0, soft=None, soft_weight: float = 0.1, weight: float = CONSISTENT_WEIGHT,
                    tolerance: float = CONSISTENT_TOLERANCE, agreement: float = CONSISTENT_AGREEMENT,
                    passes: int = CONSISTENT_PASSES) -> np.ndarray:
    """:func:`fill_unreliable`, with the gated pixels that agree with their neighbourhood as weak votes.

    A gate (the halo gate above all) removes whole areas whose focus curves passed the fit test,
    and on many specimens most of them peak where the surface is: the rim of an embossed letter,
    the walls of a chip's steps.  A fill from the reliable pixels alone then smooths the surface
    across them.  Here the ``candidates`` (those gated pixels) vote, weakly and only where they
    agree with their surroundings:

    1. ``f``: the fill from the reliable (and ``soft``) pixels alone;
    2. every connected area (8-neighbours) of candidates gets the factor
       ``clip((a - agreement) / (1 - agreement), 0, 1)`` where ``a`` is the share of its pixels
       within ``tolerance * step`` of ``f``: an area of false peaks (a defocused highlight's
       ring, which can be smooth and coherent) disagrees as a whole and keeps no vote, even
       where its border happens to meet the fill;
    3. ``passes`` times, every candidate enters :func:`fill_unreliable` as a soft pixel with
       confidence ``weight * factor * exp(-(d - f)^2 / (2 (tolerance step)^2))``, ``f`` the
       previous fill.

    Reliable pixels keep their depth; ``soft`` pixels (bool) keep at least ``soft_weight``.  The
    validation table (``docs/validation.md``) has the effect on every scene with truth.
    """
    d = np.asarray(depth, np.float32)
    rel = np.asarray(reliable, bool)
    cand = np.asarray(candidates, bool) & ~rel & np.isfinite(d)
    base = None
    if soft is not None:
        base = np.where(np.asarray(soft, bool), np.float32(soft_weight), np.float32(0))
    if guide is not None:  # scaled and pooled once for every fill below
        guide = _GuidePyramid(guide, d.shape, sigma_range)
    f = fill_unreliable(d, rel, guide, sigma_range=sigma_range, soft=base)
    if cand.any() and rel.any():
        tol = max(float(tolerance) * float(step), 1e-12)
        factor = _area_agreement(cand, np.abs(d - f) < tol, float(agreement))
        s2 = np.float32(-0.5 / tol ** 2)
        for _ in range(int(passes)):
            w = np.zeros(d.shape, np.float32)
            diff = d[cand] - f[cand]
            w[cand] = np.float32(weight) * factor[cand] * np.exp(s2 * diff * diff)
            if base is not None:
                np.maximum(w, base, out=w)
            f = fill_unreliable(d, rel, guide, sigma_range=sigma_range, soft=w)
    return _median(f, median)


def _area_agreement(cand: np.ndarray, agrees: np.ndarray, agreement: float) -> np.ndarray:
    """float32 per pixel: ``clip((a - agreement) / (1 - agreement), 0, 1)`` of the connected area of
    ``cand`` it lies in, ``a`` the share of that area's pixels where ``agrees``; 0 off ``cand``."""
    n, lab = cv2.connectedComponents(cand.astype(np.uint8), connectivity=8)
    flat = lab.ravel()
    count = np.bincount(flat, minlength=n).astype(np.float64)
    good = np.bincount(flat, weights=(agrees & cand).ravel().astype(np.float64), minlength=n)
    share = good / np.maximum(count, 1)
    fac = np.clip((share - agreement) / max(1.0 - agreement, 1e-12), 0.0, 1.0).astype(np.float32)
    fac[0] = 0.0  # label 0: the pixels that are no candidate
    return fac[lab]
