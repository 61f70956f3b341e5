"""The edge-aware focus volume: a point focus measure aggregated with adaptive support weights.

The W x W box mean of a focus operator is replaced by a joint-bilateral weighted mean guided by each
slice's own image, the adaptive support weights of Yoon & Kweon (IEEE TPAMI 28(4), 2006) as used for
the cost volume of stereo (Hosni et al., IEEE TPAMI 35(2), 2013), so that a window straddling a height
step does not take the other side's depth (measured in ``benchmarks/hdr_vs_plain.py``):
:func:`aggregate_focus` / :func:`aggregate_slice` aggregate a point measure, :func:`edge_aware_volume`
evaluates an operator that way.
"""
from __future__ import annotations

import cv2
import numpy as np

from .._threads import parallel
from .zaxis import _check_volume

__all__ = ["EDGE_SIGMA_RANGE", "POINT_OPERATORS", "aggregate_focus", "aggregate_slice", "edge_aware_volume",
           "focus_map", "AGGREGATIONS"]


EDGE_SIGMA_RANGE = 0.1
"""Range sigma of :func:`aggregate_focus`, in the units of the focus images (display values in
[0, 1]; 0.1 is 0.4 decades of the log encoding of :func:`hdrsff.tonemap.local.sff_stack`)."""


def aggregate_focus(point_volume, images, window: int = 9, *, sigma_range: float = EDGE_SIGMA_RANGE,
                    out=None) -> np.ndarray:
    """Edge-aware W x W aggregation of a point focus measure (adaptive support weights).

    ``F[p, x] = sum_o w_p(x, x+o) f[p, x+o] / sum_o w_p(x, x+o)`` over the ``W x W`` offsets ``o``,
    with the joint-bilateral weight of the slice's own image ``I_p``,
    ``w_p(x, x') = exp(-(I_p(x) - I_p(x'))^2 / (2 sigma_range^2))``: the adaptive support weights of
    Yoon & Kweon (IEEE TPAMI 28(4), 2006) used for cost aggregation in stereo, here for the focus
    volume (the "cost volume filtering" of Hosni et al., IEEE TPAMI 35(2), 2013).  The box mean of
    a focus operator (``B_W[...]`` in ``shared/spec/focus_measures.md``) is the case
    ``sigma_range = inf``.

    Why: a W x W box straddling a height step or a silhouette adds the focus energy of the other
    side, which peaks at the other side's height; where the other side is brighter or more
    contrasted it wins the argmax, and the depth map is wrong in a band of W/2 pixels along every
    edge.  Pixels across an intensity edge of the slice get a small weight here, so each pixel's
    curve is made of the curves of the pixels that look like it.  At defocused slices the image
    is blurred and the weights approach the box; at the in-focus slice the edge is sharp and the
    support follows it.

    Parameters
    ----------
    point_volume : (P, H, W) array
        Focus measure with a small support, e.g. ``focus_volume(images, op, 1)``.
    images : (P, H, W) array
        The focus images the measure was computed on (the guide of each slice).
    window : int
        Side of the aggregation window (odd), pixels.
    sigma_range : float
        Range sigma in image units.
    out : (P, H, W) float32 array, optional
        Where to write the result; may be ``point_volume`` itself (each slice is read into a padded
        copy before its result is written).

    Returns
    -------
    float32 (P, H, W).  Borders are mirrored (``BORDER_REFLECT``).  Cost: ``W^2 / 2`` exponentials
    per voxel (the weight of ``o`` and ``-o`` is the same array, shifted).
    """
    f = _check_volume(point_volume)
    g = np.asarray(images, np.float32)
    if g.shape != f.shape:
        raise ValueError(f"images {g.shape} and point volume {f.shape} must have the same shape")
    win = int(window)
    if win < 1 or win % 2 == 0:
        raise ValueError(f"window must be a positive odd number of pixels, got {window}")
    if not sigma_range > 0:
        raise ValueError(f"sigma_range must be > 0, got {sigma_range}")
    r = win // 2
    if r == 0:
        return f.copy()
    inv = -0.5 / float(sigma_range) ** 2
    if out is None:
        out = np.empty_like(f)
    elif out.shape != f.shape or out.dtype != np.float32:
        raise ValueError(f"out must be a float32 array of shape {f.shape}")

    def one(k):
        out[k] = aggregate_slice(f[k], g[k], r, inv)

    parallel(one, range(f.shape[0]))
    return out


_STRIP_ROWS = 48  # rows per strip of aggregate_slice: the strip's arrays stay in the L2 cache


def aggregate_slice(f: np.ndarray, g: np.ndarray, r: int, inv: float) -> np.ndarray:
    """:func:`aggregate_focus` of one slice: ``f`` its point measure, ``g`` its image (both
    (H, W) float32), window ``2 r + 1``, ``inv = -1 / (2 sigma_range^2)``.

    OpenCV arithmetic (SIMD, no temporaries beyond one strip) over strips of
    :data:`_STRIP_ROWS` rows of the reflect-padded slice; the same sums as the definition, in the
    same order per pixel.
    """
    f = np.ascontiguousarray(f, np.float32)
    g = np.ascontiguousarray(g, np.float32)
    h, w = f.shape
    fp = cv2.copyMakeBorder(f, r, r, r, r, cv2.BORDER_REFLECT)  # numpy's "symmetric"
    gp = cv2.copyMakeBorder(g, r, r, r, r, cv2.BORDER_REFLECT)
    out = np.empty_like(f)
    for y0 in range(0, h, _STRIP_ROWS):
        y1 = min(h, y0 + _STRIP_ROWS)
        out[y0:y1] = _aggregate_strip(fp[y0:y1 + 2 * r], gp[y0:y1 + 2 * r], r, float(inv))
    return out


def _aggregate_strip(fp: np.ndarray, gp: np.ndarray, r: int, inv: float) -> np.ndarray:
    hp, wp_ = gp.shape
    h, w = hp - 2 * r, wp_ - 2 * r
    num = fp[r:r + h, r:r + w].copy()
    den = np.ones((h, w), np.float32)
    # offsets o = (dy, dx) > 0 in raster order; -o uses the same pair weights, shifted
    for dy in range(0, r + 1):
        for dx in range(-r, r + 1):
            if dy == 0 and dx <= 0:
                continue
            x0, x1 = max(0, -dx), wp_ - max(0, dx)
            d = cv2.subtract(gp[0:hp - dy, x0:x1], gp[dy:hp, x0 + dx:x1 + dx])  # pair (q, q + o)
            wgt = cv2.exp(cv2.multiply(d, d, scale=inv))
            # neighbour x + o of pixel x: the pair starts at q = x
            qx = r - x0
            w_plus = wgt[r:r + h, qx:qx + w]
            cv2.accumulateProduct(w_plus, fp[r + dy:r + dy + h, r + dx:r + dx + w], num)
            cv2.accumulate(w_plus, den)
            # neighbour x - o: the pair (x - o, x) starts at q = x - o
            qx = r - dx - x0
            w_minus = wgt[r - dy:r - dy + h, qx:qx + w]
            cv2.accumulateProduct(w_minus, fp[r - dy:r - dy + h, r - dx:r - dx + w], num)
            cv2.accumulate(w_minus, den)
    return cv2.divide(num, den)


POINT_OPERATORS = frozenset({"SML", "LAPM", "LAPE", "LAPD", "TENG", "GRAE", "GRAS", "GRAT", "BREN"})
"""Operators defined as the W x W box mean of a per-pixel quantity (``B_W[q]`` with ``q`` from a fixed
stencil): :func:`edge_aware_volume` evaluates them with no box (``point_window = 1``).  The others
(variances, histograms, moments, ratios of box means) get a 3 x 3 neighbourhood."""


def edge_aware_volume(images, operator: str = "SML", window: int = 9, *, sigma_range: float = EDGE_SIGMA_RANGE,
                      point_window: int | None = None) -> np.ndarray:
    """Focus volume of ``operator`` with the W x W box replaced by :func:`aggregate_focus`.

    The operator is evaluated with a ``point_window`` x ``point_window`` box (1: its own stencil
    only, e.g. the modified Laplacian's 3 x 3) and aggregated over ``window`` x ``window`` with the
    adaptive support weights of each slice.  Operators whose measure needs a neighbourhood (the
    variances, histograms, moments) need ``point_window >= 3``; the default is 1 for
    :data:`POINT_OPERATORS` and 3 for the others.  Stack operators (LAP3, GRA3) are evaluated on
    the whole stack with ``point_window``.

    Parameters
    ----------
    images : (P, H, W) array
        Grey focus images (e.g. :func:`hdrsff.tonemap.local.sff_stack`, or frames / 255).
    operator : str
        A registered focus operator (:data:`hdrsff.focus.OPERATORS`).
    window : int
        Aggregation window side (pixels, odd): the operator's ``W``.
    sigma_range : float
        Range sigma (image units), see :func:`aggregate_focus`.
    point_window : int, optional
        Window of the point measure (odd); default 1 or 3, see above.

    Returns
    -------
    float32 (P, H, W), for :func:`hdrsff.focus.depth.estimate_depth`.

    Notes
    -----
    Measured (``benchmarks/hdr_vs_plain.py``, 512 x 384, 14 slices, mean of 3 seeds, whole-frame
    RMSE in slices, HDR focus images; edge-aware against the box): SML 0.257 / 0.372 (screw),
    0.241 / 0.315 (letter), 1.195 / 0.995 (chip), 0.101 / 0.201 (dome); GLVA better on all four;
    TENG worse on three (e.g. screw 1.50 / 1.24), since a gradient measure of a blurred
    highlight's ramp is spread along the ramp, where the intensity weights cut the support.
    About 1 s per 14 slices of 512 x 384 for W = 9 (``W^2 / 2`` exponentials per voxel).
    """
    from . import focus_volume, get_operator

    g = np.ascontiguousarray(images, dtype=np.float32)
    if g.ndim != 3:
        raise ValueError(f"images must be a (P, H, W) stack, got shape {g.shape}")
    if point_window is None:
        point_window = 1 if get_operator(operator).name in POINT_OPERATORS else 3
    f = focus_volume(g, operator, int(point_window))
    return aggregate_focus(f, g, window, sigma_range=sigma_range, out=f)  # f is ours: aggregated in place


AGGREGATIONS = ("edge", "box")
"""How :func:`focus_map` aggregates a measure over its window: edge-aware, or the operator's own box."""


def focus_map(image, operator: str = "SML", window: int = 9, aggregation: str = "edge") -> np.ndarray:
    """The focus map of one slice as the reconstruction measures it, batch and stream alike.

    ``aggregation="edge"``: the operator's point measure (:data:`POINT_OPERATORS`: its own stencil;
    the others: a 3 x 3 box) aggregated over ``window`` x ``window`` with the slice's own adaptive
    support weights (:func:`aggregate_slice`, range sigma :data:`EDGE_SIGMA_RANGE`), the slice of
    :func:`edge_aware_volume`; ``"box"``: the operator as defined, in its ``window`` box
    (:func:`hdrsff.focus.focus_measure`).  ``image``: (H, W) float focus image.  Stack operators
    (LAP3, GRA3) need the neighbouring slices and have no map of one slice.  Returns float32 (H, W).
    """
    from .registry import get

    op = get(operator)
    if op.kind == "stack":
        raise ValueError(f"{op.name} is a stack operator (it needs the neighbouring slices)")
    if aggregation not in AGGREGATIONS:
        raise ValueError(f"aggregation must be one of {', '.join(AGGREGATIONS)}, not {aggregation!r}")
    g = np.ascontiguousarray(image, dtype=np.float32)
    if aggregation == "box":
        return np.asarray(op.func(g, int(window)), dtype=np.float32)
    f = np.asarray(op.func(g, 1 if op.name in POINT_OPERATORS else 3), dtype=np.float32)
    r = int(window) // 2
    return aggregate_slice(f, g, r, -0.5 / float(EDGE_SIGMA_RANGE) ** 2) if r > 0 else f
