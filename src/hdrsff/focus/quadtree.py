"""Quad-tree decomposition of a focus volume (Bai, Zhang, Zhou & Xue 2015) and quad-tree depth.

Bai et al., "Quadtree-based multi-focus image fusion using a weighted focus-measure",
Information Fusion 22:105-118, 2015; ``shared/spec/focus_measures.md`` section 3; the HDR-SFF
paper's "3D shape recovery" section (eqs. 4-5).  Re-implemented from the description; no code
of the authors' demo is used.

For a block ``b`` and the P focus maps ``G_n`` (here: the slices of a focus volume):

* block focus measures ``FM_n(b) = sum_b G_n``;
* ``MDFM(b) = max_n FM_n(b) - min_n FM_n(b)`` (eq. 4);
* ``SMDG(b) = sum_b (max_n G_n - min_n G_n)`` (eq. 5).  Always ``0 <= MDFM <= SMDG``.
* A block is split into four iff ``0 < MDFM < ratio * SMDG`` (ratio 0.98) and it is larger
  than ``min_block``; otherwise it is a leaf, labelled with ``argmax_n FM_n(b)`` (the sharpest
  slice of the block; -1 when several tie, e.g. all-zero padding).

Canvas (a documented deviation from the demo's centred power-of-two square): the image is
padded with zeros at the bottom and right to a multiple of the root block size
``root = min_block * 2^L``, the largest such size ``<= min(H, W)``.  The root level is then a
grid of ``root x root`` blocks rather than one square, so the padding stays below one root
block per axis instead of up to the next power of two.  Zero padding is neutral for every block
sum (it adds nothing to ``FM_n`` nor to ``SMDG``).

Vectorised: block sums are computed once at the finest level (one pass over the volume, slice by
slice) and summed 2 x 2 upwards, so each level is an array operation on the block grid; the
only Python loops run over the quad-tree levels, the slices and the labels.
"""
from __future__ import annotations

import cv2
import numpy as np

from .depth import DepthResult, _finish
from .gates import PEAK_FLOOR_DB
from .zaxis import _check_volume, _take

__all__ = [
    "DEFAULT_MIN_BLOCK",
    "block_measures",
    "quadtree_blocks",
    "quadtree_labels",
    "clean_decision_map",
    "quadtree_depth",
]

DEFAULT_MIN_BLOCK = 4
"""Smallest block side in pixels (Bai's demo: 2).  Chosen by measurement: with the per-pixel
refinement the WLSR depth error is the same for 2 and 4 (0.237 / 0.104 slices, LAPM W = 9) and
grows from 8 up (stack 4: 0.269 at 8, 0.399 at 16), while on noisy ``tests/_synth.py`` cones
(noise 0.05) 4 beats 2 (0.56 vs 0.66 slices) and the block-sum grid is 4 times smaller."""


def _root_size(h: int, w: int, min_block: int) -> int:
    s = int(min_block)
    while 2 * s <= min(h, w):
        s *= 2
    return s


def _finest_sums(maps: np.ndarray, m: int, hc: int, wc: int):
    """Block sums at the finest level on the padded canvas: FM (P, hc/m, wc/m) and SMDG (hc/m, wc/m)."""
    p, h, w = maps.shape
    by, bx = hc // m, wc // m
    fm = np.zeros((p, by, bx), np.float64)
    gmax = np.full((h, w), -np.inf, np.float32)
    gmin = np.full((h, w), np.inf, np.float32)
    buf = np.zeros((hc, wc), np.float32)
    for k in range(p):
        g = np.asarray(maps[k], np.float32)
        buf[:h, :w] = g
        fm[k] = buf.reshape(by, m, bx, m).sum(axis=(1, 3), dtype=np.float64)
        np.maximum(gmax, g, out=gmax)
        np.minimum(gmin, g, out=gmin)
    diff = np.zeros((hc, wc), np.float64)  # in float64 so that MDFM <= SMDG holds to rounding
    diff[:h, :w] = gmax
    diff[:h, :w] -= gmin
    smdg = diff.reshape(by, m, bx, m).sum(axis=(1, 3))
    return fm, smdg


def _pool2(a: np.ndarray) -> np.ndarray:
    """2 x 2 sum over the last two axes."""
    *lead, by, bx = a.shape
    return a.reshape(*lead, by // 2, 2, bx // 2, 2).sum(axis=(-3, -1))


def block_measures(maps, size: int):
    """Block focus measures of ``size`` x ``size`` blocks (zero padding at the bottom/right).

    Returns ``(FM, MDFM, SMDG)``: ``FM`` (P, by, bx) float64 block sums of each map, ``MDFM`` and
    ``SMDG`` (by, bx) as in Bai et al. 2015 eqs. 4-5 (paper eqs. 4-5 of the HDR-SFF paper).
    """
    v = _check_volume(maps)
    p, h, w = v.shape
    size = int(size)
    hc = -(-h // size) * size
    wc = -(-w // size) * size
    fm, smdg = _finest_sums(v, size, hc, wc)
    return fm, fm.max(axis=0) - fm.min(axis=0), smdg


def _decompose(maps: np.ndarray, ratio: float, min_block: int):
    p, h, w = maps.shape
    m = int(min_block)
    if m < 1:
        raise ValueError(f"min_block must be >= 1, got {min_block}")
    if not 0 < ratio <= 1:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    root = _root_size(h, w, m)
    hc = -(-h // root) * root
    wc = -(-w // root) * root
    fm, smdg = _finest_sums(maps, m, hc, wc)
    # Pyramid of block sums, finest first.
    pyr = [(fm, smdg)]
    s = m
    while s < root:
        fm, smdg = _pool2(fm), _pool2(smdg)
        pyr.append((fm, smdg))
        s *= 2
    nlev = len(pyr)
    by_f, bx_f = pyr[0][1].shape
    label_f = np.full((by_f, bx_f), -1, np.int32)  # label on the finest grid
    blocks = []
    active = np.ones(pyr[-1][1].shape, bool)
    for lev in range(nlev - 1, -1, -1):
        fm, smdg = pyr[lev]
        size = m << lev
        mx = fm.max(axis=0)
        mdfm = mx - fm.min(axis=0)
        split = active & (mdfm > 0) & (mdfm < ratio * smdg) if lev > 0 else np.zeros_like(active)
        leaf = active & ~split
        lab = np.argmax(fm, axis=0).astype(np.int32)
        ties = (fm == mx[None]).sum(axis=0) > 1
        lab[ties] = -1
        ys, xs = np.nonzero(leaf)
        keep = (ys * size < h) & (xs * size < w)
        blocks.extend(zip((ys[keep] * size).tolist(), (xs[keep] * size).tolist(), [size] * int(keep.sum())))
        f = 1 << lev
        leaf_f = np.repeat(np.repeat(leaf, f, 0), f, 1)
        lab_f = np.repeat(np.repeat(lab, f, 0), f, 1)
        label_f[leaf_f] = lab_f[leaf_f]
        active = np.repeat(np.repeat(split, 2, 0), 2, 1)
    labels = np.repeat(np.repeat(label_f, m, 0), m, 1)[:h, :w]
    return blocks, np.ascontiguousarray(labels)


def quadtree_blocks(maps, ratio: float = 0.98, min_block: int = DEFAULT_MIN_BLOCK) -> list[tuple[int, int, int]]:
    """Leaf blocks of Bai's quad-tree decomposition of ``maps``.

    Parameters
    ----------
    maps : (P, H, W) array
        Focus maps of the P images (a focus volume), non-negative.
    ratio : float
        Split threshold: a block set is split iff ``0 < MDFM < ratio * SMDG`` (Bai: 0.98).
    min_block : int
        Smallest block side (pixels); blocks of this size are never split.

    Returns
    -------
    list of (y, x, size)
        Top-left corner and side (pixels) of every leaf that overlaps the image; leaves may
        extend into the zero padding past the bottom/right border.
    """
    v = _check_volume(maps)
    return _decompose(v, float(ratio), int(min_block))[0]


def quadtree_labels(maps, ratio: float = 0.98, min_block: int = DEFAULT_MIN_BLOCK):
    """Initial decision map: ``(labels, blocks)``.

    ``labels`` (H, W) int32 holds, for every pixel, the index of the map with the largest block
    focus measure in its leaf block (spec section 3.4), or -1 where several maps tie.
    """
    v = _check_volume(maps)
    blocks, labels = _decompose(v, float(ratio), int(min_block))
    return labels, blocks


def clean_decision_map(labels, *, radius: int = 3, min_area: int | None = None) -> np.ndarray:
    """Post-process a decision map (Bai et al. 2015; spec section 3.5).

    1. Per label ``n``: morphological opening then closing of ``labels == n`` with a disk of
       ``radius`` (Bai: ``strel('disk', 3)``).  Pixels claimed by exactly one label keep it.
    2. Per label: remove 8-connected components smaller than ``min_area`` and fill holes
       (4-connected components of the complement) smaller than ``min_area``.  Pixels claimed
       by exactly one label keep it.

    Every other pixel gets -1 ("undefined").  ``min_area`` defaults to Bai's ``H W / 40``; for
    a focus stack with many slices a smaller value keeps the thin iso-depth bands of a slope
    (see :func:`quadtree_depth`).

    Parameters
    ----------
    labels : (H, W) int array
        Decision map, -1 for undefined.
    radius : int
        Disk radius in pixels (0 skips step 1).
    min_area : int, optional
        Area threshold in pixels (0 skips step 2).

    Returns
    -------
    int32 (H, W)
    """
    lab = np.asarray(labels, np.int32)
    if lab.ndim != 2:
        raise ValueError(f"labels must be 2-D, got shape {lab.shape}")
    h, w = lab.shape
    if min_area is None:
        min_area = (h * w) // 40
    present = [int(n) for n in np.unique(lab) if n >= 0]

    def claim(masks):
        count = np.zeros((h, w), np.uint16)
        out = np.full((h, w), -1, np.int32)
        for n, mk in masks:
            count += mk
            out[mk.astype(bool)] = n
        out[count != 1] = -1
        return out

    if radius and radius > 0:
        se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        masks = []
        for n in present:
            mk = (lab == n).astype(np.uint8)
            mk = cv2.morphologyEx(mk, cv2.MORPH_OPEN, se, borderType=cv2.BORDER_REPLICATE)
            mk = cv2.morphologyEx(mk, cv2.MORPH_CLOSE, se, borderType=cv2.BORDER_REPLICATE)
            masks.append((n, mk))
        lab = claim(masks)
    if min_area and min_area > 0:
        masks = []
        for n in present:
            mk = (lab == n).astype(np.uint8)
            if not mk.any():
                continue
            ncc, cc, stats, _ = cv2.connectedComponentsWithStats(mk, connectivity=8)
            small = np.zeros(ncc, bool)
            small[1:] = stats[1:, cv2.CC_STAT_AREA] < min_area
            mk[small[cc]] = 0
            inv = (mk == 0).astype(np.uint8)
            ncc, cc, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
            holes = np.zeros(ncc, bool)
            holes[1:] = stats[1:, cv2.CC_STAT_AREA] < min_area
            mk[holes[cc]] = 1
            masks.append((n, mk))
        lab = claim(masks)
    return lab


def _constrained_argmax(volume: np.ndarray, labels: np.ndarray, search: int) -> np.ndarray:
    """Per-pixel argmax within ``[L - search, L + search]`` of the block label ``L``; global where ``L < 0``."""
    p = volume.shape[0]
    glob = np.argmax(volume, axis=0).astype(np.int32)
    defined = labels >= 0
    lab = np.where(defined, labels, 0).astype(np.int32)
    best = np.full(lab.shape, -np.inf, np.float32)
    idx = lab.copy()
    for o in range(-int(search), int(search) + 1):
        j = lab + o
        inside = (j >= 0) & (j < p)
        f = _take(volume, np.clip(j, 0, p - 1))
        better = inside & (f > best)
        best = np.where(better, f, best)
        idx = np.where(better, j, idx)
    return np.where(defined, idx, glob).astype(np.int32)


def quadtree_depth(
    volume,
    z,
    *,
    ratio: float = 0.98,
    min_block: int = DEFAULT_MIN_BLOCK,
    clean: bool = True,
    interpolation: str = "gauss",
    window: int = 9,
    search: int = 2,
    radius: int = 3,
    min_area: int | None = None,
    median: int = 0,
    threshold_db: float | None = None,
    fill: bool = True,
    guide=None,
    support="auto",
    step: int = 1,
    peak_floor_db: float | None = PEAK_FLOOR_DB,
    maps=None,
    images=None,
    degree: float = 1.0,
    images_to_ref=None,
    repick_drift: float | None = None,
) -> DepthResult:
    """Depth from the quad-tree decision map, refined per pixel to sub-slice precision.

    1. :func:`quadtree_labels` on the focus volume (the slices are Bai's N source images): every
       leaf block gets the slice with the largest block focus measure.
    2. ``clean``: :func:`clean_decision_map` (opening/closing per label, small-region removal)
       with ``min_area`` defaulting to ``H W / (40 P)`` -- Bai's ``H W / 40`` shared among the
       P slices, since one slice of a sloped specimen is a thin band (Bai fuses 2 images).
    3. Per pixel: argmax of the focus curve within ``label +- search`` slices (the global argmax
       where the label is undefined, as Bai's fusion rule falls back to the per-pixel focus
       measure), then the peak fit, reliability and fill of :func:`estimate_depth`.

    Parameters are those of :func:`estimate_depth` plus ``ratio``, ``min_block`` (pixels),
    ``clean``, ``search`` (slices), ``radius`` and ``min_area`` (pixels), and ``maps``: focus
    maps for the decomposition only (e.g. Bai's SWML volume), default the volume itself;
    ``images``, ``degree``, ``images_to_ref`` and ``repick_drift`` are passed to the gates as by
    :func:`estimate_depth` (the halo test and its re-pick, the peak floor in contrast units).

    Measured on the WLSR stacks 4 / 6 (LAPM, W = 9; ``python tests/focus/test_wlsr.py``): RMSE
    0.237 / 0.104 slices, the same as :func:`estimate_depth` on these clean stacks; on noisy
    ``tests/_synth.py`` cones (noise 0.05) 0.56 against 0.69 slices.

    Returns
    -------
    DepthResult
    """
    v = _check_volume(volume)
    p, h, w = v.shape
    m = v if maps is None else _check_volume(maps)
    if m.shape != v.shape:
        raise ValueError(f"maps shape {m.shape} does not match the volume's {v.shape}")
    labels, _ = quadtree_labels(m, ratio, min_block)
    if clean:
        area = max(1, (h * w) // (40 * p)) if min_area is None else int(min_area)
        labels = clean_decision_map(labels, radius=radius, min_area=area)
    index = _constrained_argmax(v, labels, search)
    return _finish(v, z, index, interpolation=interpolation, window=window, median=median,
                   threshold_db=threshold_db, fill=fill, guide=guide, support=support, step=step,
                   peak_floor_db=peak_floor_db, images=images, degree=degree, images_to_ref=images_to_ref,
                   repick_drift=repick_drift)
