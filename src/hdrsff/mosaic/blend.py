"""Blending the tiles' height maps into one field: per-tile z offsets, feathered reliability weights.

Where the stage's z reference drifts, two tiles measure the same surface at different heights.  Every
overlap gives the (reliability-weighted, outlier-trimmed) mean height difference of its two tiles;
one least-squares solve over all overlaps finds the z offset of every tile that best removes them
(with the offsets' mean fixed at 0), the same global optimisation as the XY registration
(:mod:`.register`) applied to z.  The tiles, offset, are then averaged with weights that fall
linearly to the tile's edge (feathering, so that no seam is visible where a tile ends) times the
pixel's reliability (a measured pixel outweighs a filled one of the other tile).  A pixel no tile
covers is a hole: NaN height, 0 reliability.
"""
from __future__ import annotations

import numpy as np

from .register import overlap_window

__all__ = ["integer_positions", "feather", "reliability_weight", "overlap_differences", "fit_z_offsets",
           "blend_tiles", "seam_steps", "edge_overlaps"]


def integer_positions(positions) -> tuple[np.ndarray, tuple[int, int]]:
    """Registered positions rounded to whole pixels and shifted to start at (0, 0):
    ``(int positions (N, 2), the (y, x) subtracted)``."""
    ip = np.rint(np.asarray(positions, np.float64)).astype(int)
    lo = ip.min(0)
    return ip - lo, (int(lo[0]), int(lo[1]))


def feather(shape) -> np.ndarray:
    """(H, W) float32 weight rising linearly from the tile's edge: 1 + the distance in pixels to the
    nearest edge, divided by its largest value."""
    H, W = shape
    dy = np.minimum(np.arange(H), np.arange(H)[::-1]).astype(np.float32)
    dx = np.minimum(np.arange(W), np.arange(W)[::-1]).astype(np.float32)
    w = np.minimum.outer(dy, dx) + 1.0
    return w / w.max()


def reliability_weight(reliability_db: np.ndarray) -> np.ndarray:
    """Blending weight of a pixel from its reliability (dB): ``max(R, 0) + 0.01`` (a filled pixel,
    R = 0, still counts where no tile measured it)."""
    return np.maximum(np.nan_to_num(reliability_db, nan=0.0), 0.0).astype(np.float32) + np.float32(0.01)


def _overlap_views(ip, shape, a: int, b: int):
    """The slices of tile a and of tile b on their overlap (integer positions), or None."""
    win = overlap_window(ip[a], ip[b], shape)
    if win is None:
        return None
    y0, y1, x0, x1 = win
    sa = np.s_[y0 - ip[a][0]:y1 - ip[a][0], x0 - ip[a][1]:x1 - ip[a][1]]
    sb = np.s_[y0 - ip[b][0]:y1 - ip[b][0], x0 - ip[b][1]:x1 - ip[b][1]]
    return sa, sb


def overlap_differences(depths, weights, ip, shape, min_px: int = 16):
    """For every overlapping pair ``(a, b)`` of present tiles: the weighted mean of ``z_a - z_b`` over
    their overlap, after trimming the differences farther than 3 MADs from the median (SFF's
    isolated wrong pixels), and its weight (the sum of ``min(w_a, w_b)``).  Returns a list of
    ``(a, b, mean_difference_um, weight)``."""
    out = []
    n = len(depths)
    for a in range(n):
        for b in range(a + 1, n):
            if depths[a] is None or depths[b] is None:
                continue
            v = _overlap_views(ip, shape, a, b)
            if v is None:
                continue
            sa, sb = v
            d = (depths[a][sa] - depths[b][sb]).ravel()
            w = np.minimum(weights[a][sa], weights[b][sb]).ravel()
            if d.size < min_px:
                continue
            med = np.median(d)
            mad = 1.4826 * np.median(np.abs(d - med)) + 1e-6
            keep = np.abs(d - med) <= 3 * mad
            if keep.sum() < min_px:
                continue
            ww = w[keep]
            out.append((a, b, float(np.sum(ww * d[keep]) / np.sum(ww)), float(np.sum(ww))))
    return out


def fit_z_offsets(n: int, differences, present=None) -> np.ndarray:
    """The z offset (µm) of each of ``n`` tiles minimising ``sum w (z_a + o_a - z_b - o_b)^2`` over
    the overlaps (:func:`overlap_differences`), with the mean offset of the present tiles 0.  A tile
    with no overlap keeps offset 0."""
    present = np.ones(n, bool) if present is None else np.asarray(present, bool)
    if not differences:
        return np.zeros(n)
    A = np.zeros((len(differences) + 1, n))
    rhs = np.zeros(len(differences) + 1)
    w = np.empty(len(differences) + 1)
    for r, (a, b, d, wt) in enumerate(differences):
        A[r, a], A[r, b], rhs[r] = 1.0, -1.0, -d
        w[r] = wt
    A[-1, present] = 1.0
    w[-1] = max(w[:-1].max(), 1.0)
    sw = np.sqrt(w / w.max())
    return np.linalg.lstsq(A * sw[:, None], rhs * sw, rcond=None)[0]


def edge_overlaps(differences, ip, shape) -> np.ndarray:
    """Which overlaps are seams between side neighbours (the overlap spans at least half the tile
    along one side), not the small corners that diagonal neighbours share."""
    out = []
    for a, b, _, _ in differences:
        y0, y1, x0, x1 = overlap_window(ip[a], ip[b], shape)
        out.append(y1 - y0 >= shape[0] / 2 or x1 - x0 >= shape[1] / 2)
    return np.array(out, bool)


def seam_steps(differences, offsets) -> np.ndarray:
    """The height step left at every overlap after the offsets: ``mean(z_a - z_b) + o_a - o_b`` (µm)."""
    return np.array([d + offsets[a] - offsets[b] for a, b, d, _ in differences], np.float64)


def blend_tiles(tiles, ip, offsets, field_shape):
    """Blend the present tiles (``tiles[k]`` a dict of float32 ``depth``, ``reliability``,
    ``all_in_focus`` or None) at integer positions ``ip`` with their z ``offsets``: weights
    :func:`feather` x :func:`reliability_weight`.  Returns ``(height, all_in_focus, reliability,
    coverage)``: float32 field maps (height NaN and reliability 0 in holes) and the uint8 number of
    tiles at each pixel."""
    H, W = field_shape
    num_z = np.zeros((H, W), np.float32)
    num_i = np.zeros((H, W), np.float32)
    num_r = np.zeros((H, W), np.float32)
    den = np.zeros((H, W), np.float32)
    cov = np.zeros((H, W), np.uint8)
    fw = None
    for k, t in enumerate(tiles):
        if t is None:
            continue
        d = t["depth"]
        fw = feather(d.shape) if fw is None or fw.shape != d.shape else fw
        w = fw * reliability_weight(t["reliability"])
        y, x = (int(v) for v in ip[k])
        sl = np.s_[y:y + d.shape[0], x:x + d.shape[1]]
        num_z[sl] += w * (d + np.float32(offsets[k]))
        num_i[sl] += w * t["all_in_focus"]
        num_r[sl] += w * np.nan_to_num(t["reliability"], nan=0.0)
        den[sl] += w
        cov[sl] += 1
    hole = den <= 0
    safe = np.where(hole, 1.0, den).astype(np.float32)
    height = np.where(hole, np.nan, num_z / safe).astype(np.float32)
    return height, np.where(hole, 0.0, num_i / safe).astype(np.float32), \
        np.where(hole, 0.0, num_r / safe).astype(np.float32), cov
