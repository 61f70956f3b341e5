"""Input brackets, value weights and pixel samples shared by the calibrations.

* checking and normalising the brackets, exposure times and masks every method takes
  (:func:`_as_stacks`, :func:`_as_masks`);
* the value weights: Debevec & Malik's hat (:func:`hat_weights`, also used to merge brackets) and
  Robertson, Borman & Stevenson's Gaussian bump (:func:`robertson_weights`);
* the pixels a calibration uses: :func:`select_samples` (a few thousand low-variance pixels stratified
  over the radiance range, for Debevec & Malik's system) and :func:`_random_pixels` (a random subset of
  the usable pixels, for Robertson's and Mitsunaga & Nayar's methods).  A usable pixel is strictly
  inside (0, 255) in at least two exposures of every channel (:func:`_usable`).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from .curve import N_VALUES


def hat_weights(n: int = N_VALUES) -> np.ndarray:
    """Debevec's triangle weight ``w(z) = z - Zmin`` below the middle, ``Zmax - z`` above (float64).

    Zero at both ends (``w(0) = w(255) = 0``), unlike OpenCV's ``triangleWeights`` before PR #27270
    (issue #24966, spec 1.7), so clipped values carry no weight.
    """
    z = np.arange(n, dtype=np.float64)
    return np.where(z <= (n - 1) / 2.0, z, (n - 1) - z)


def robertson_weights(n: int = N_VALUES) -> np.ndarray:
    """Robertson's Gaussian bump ``(exp(-16 (x - 1/2)^2) - e^-4) / (1 - e^-4)``, ``x = z/(n-1)``
    (spec 1.2; the same curve as OpenCV ``RobertsonWeights``): 0 at both ends, 1 in the middle."""
    x = np.arange(n, dtype=np.float64) / (n - 1)
    return (np.exp(-16.0 * (x - 0.5) ** 2) - math.exp(-4.0)) / (1.0 - math.exp(-4.0))



def _as_stacks(stacks, exposures_s, *, need_uint8=True):
    """Normalise the input to a list of (Q,H,W,C) arrays and a (S,Q) float64 array of times."""
    if isinstance(stacks, np.ndarray):
        if stacks.ndim == 3 or (stacks.ndim == 4 and stacks.shape[-1] in (1, 3)):
            stacks = [stacks]
        else:
            raise ValueError("pass a list of (Q,H,W) or (Q,H,W,3) brackets, one per slice")
    out = []
    for k, s in enumerate(stacks):
        a = np.asarray(s)
        if a.ndim == 3:
            a = a[..., None]
        if a.ndim != 4 or a.shape[-1] not in (1, 3):
            raise ValueError(f"slice {k}: expected (Q,H,W) or (Q,H,W,3), got shape {a.shape}")
        if need_uint8 and a.dtype != np.uint8:
            raise ValueError(f"slice {k}: response calibration needs 8-bit images, got {a.dtype}")
        out.append(a)
    if not out:
        raise ValueError("no slices given")
    q, c = out[0].shape[0], out[0].shape[-1]
    for k, a in enumerate(out):
        if a.shape[0] != q or a.shape[-1] != c:
            raise ValueError(f"slice {k}: {a.shape[0]} exposures x {a.shape[-1]} channels, "
                             f"slice 0 has {q} x {c}")
    t = np.asarray(exposures_s, dtype=np.float64)
    if t.ndim == 1:
        t = np.broadcast_to(t, (len(out), t.shape[0]))
    if t.shape != (len(out), q):
        raise ValueError(f"exposures_s must have shape ({q},) or ({len(out)}, {q}), got {np.shape(exposures_s)}")
    if not np.all(np.isfinite(t)) or np.any(t <= 0):
        raise ValueError("exposure times must be finite and > 0 (seconds)")
    if q < 2:
        raise ValueError("a response needs at least 2 exposures")
    return out, np.ascontiguousarray(t)


def _as_masks(mask, stacks):
    if mask is None:
        return [None] * len(stacks)
    if isinstance(mask, np.ndarray) and mask.ndim == 2:
        mask = [mask] * len(stacks)
    mask = [None if m is None else np.asarray(m, dtype=bool) for m in mask]
    if len(mask) != len(stacks):
        raise ValueError("mask: one (H,W) boolean array per slice")
    for k, (m, s) in enumerate(zip(mask, stacks)):
        if m is not None and m.shape != s.shape[1:3]:
            raise ValueError(f"mask {k}: shape {m.shape} does not match the images {s.shape[1:3]}")
    return mask


def _usable(a, lo=0, hi=255):
    """(H,W) bool: every channel is strictly inside (lo, hi) in at least 2 exposures.

    ``a`` is (Q,H,W,C) uint8; the counts are summed over the contiguous exposure axis
    (``(a - lo - 1) mod 256 < hi - lo - 1`` is ``lo < a < hi``), then the channels combined."""
    q = a.shape[0]
    inside = (a.reshape(q, -1) - np.uint8(lo + 1)) < np.uint8(hi - lo - 1)
    cnt = np.add.reduce(inside, axis=0, dtype=np.uint8).reshape(a.shape[1:]) >= 2
    out = cnt[..., 0].copy()
    for ch in range(1, cnt.shape[-1]):
        out &= cnt[..., ch]
    return out


def _bracket_sum(a) -> np.ndarray:
    """(H,W) integer ``sum_j sum_c a[j, :, :, c]`` of a (Q,H,W,C) uint8 bracket (uint16 when Q*C <= 257)."""
    q = a.shape[0]
    if q * a.shape[-1] > 257:  # the uint16 sum could overflow
        return a.sum(axis=(0, 3), dtype=np.uint32)
    s = np.add.reduce(a.reshape(q, -1), axis=0, dtype=np.uint16).reshape(a.shape[1:])
    if s.shape[-1] == 1:
        return s[..., 0]
    return cv2.transform(s, np.ones((1, s.shape[-1]), np.float32))


def _pack(zs, ts, shared):
    z = np.concatenate(zs, axis=0) if zs else np.zeros((0, 0, 1), np.uint8)
    t = np.concatenate(ts, axis=0) if ts else np.zeros((0, 0))
    log_t = np.log(t)
    if shared and log_t.shape[0]:
        log_t = log_t[0].copy()
    return z, log_t



MAX_CANDIDATES = 65_536
""":func:`select_samples` ranks at most about this many candidate pixels (a regular sub-grid beyond)."""


def _lexsort2(minor, major) -> np.ndarray:
    """``np.lexsort((minor, major))`` (sort by ``major``, ties by ``minor``, stable) as two argsorts,
    the second, stable, on small integers (radix sort): ~1.5x faster for 10^5-10^6 keys.  The first
    is NumPy's default (SIMD) sort, ~6x faster than its stable sort on floats and the same
    permutation when ``minor`` has no two equal values; where it has, the stable sort is used."""
    minor = np.asarray(minor)
    p = np.argsort(minor)
    s = minor[p]
    if s.size > 1 and (s[1:] == s[:-1]).any():  # ties: their order must be the index order
        p = np.argsort(minor, kind="stable")
    mj = np.asarray(major)[p]
    if mj.size and mj.min() >= 0 and mj.max() < 32768:
        mj = mj.astype(np.int16)
    return p[np.argsort(mj, kind="stable")]


def _group_starts(sorted_groups, n_groups: int) -> np.ndarray:
    """``np.searchsorted(g, g, side="left")`` for sorted non-negative integers ``g < n_groups``: the
    position of each element's first equal, from the group counts (~5x faster)."""
    first = np.zeros(n_groups + 1, np.intp)
    np.cumsum(np.bincount(sorted_groups, minlength=n_groups), out=first[1:])
    return first[sorted_groups]


def _rank_within_groups(var, group) -> np.ndarray:
    """``np.lexsort((var, group))`` for non-negative float32 ``var`` and small non-negative integer
    ``group``: one sort of the packed keys ``group | bits(var) | index`` (the bit pattern of a
    non-negative float orders as the float; the index breaks ties as a stable sort does)."""
    v = np.asarray(var, np.float32) + np.float32(0)  # -0.0 -> +0.0
    g = np.asarray(group)
    n = v.size
    ib = max(1, int(n).bit_length())
    gb = max(1, int(g.max()).bit_length()) if n else 1
    if n == 0 or gb + 31 + ib > 64 or g.min() < 0 or not (v >= 0).all():
        return _lexsort2(v, g)
    key = g.astype(np.uint64) << np.uint64(31 + ib)
    key |= v.view(np.uint32).astype(np.uint64) << np.uint64(ib)
    key |= np.arange(n, dtype=np.uint64)
    key.sort()
    return (key & np.uint64((1 << ib) - 1)).astype(np.intp)


def select_samples(images_by_slice, exposures_s, n_samples: int = 1000, seed: int = 0, *,
                   mask=None, window: int = 5, smooth_fraction: float = 0.5, return_positions: bool = False):
    """Pick pixels for Debevec's system: spread over the radiance range, spatially smooth, from all slices.

    Parameters
    ----------
    images_by_slice : list of ndarray
        One bracket per focal slice, (Q,H,W) or (Q,H,W,3) uint8, all with the same Q and channels.
    exposures_s : array_like
        (Q,) exposure times in seconds shared by every slice, or (S,Q) per slice.
    n_samples : int
        Number of pixels N to return (fewer only if the images hold fewer usable pixels).
    seed : int
        Seed of the random choice among equally good candidates (the result is reproducible).
    mask : (H,W) bool or list of them, optional
        True where a pixel may be used (e.g. False on padding).
    window : int
        Side of the square window, in pixels, for the local variance.
    smooth_fraction : float
        In each stratum, samples are drawn at random from the ``smooth_fraction`` of candidates with the
        lowest local variance.
    return_positions : bool
        Also return ``(slice, row, col)``, three (N,) int arrays locating each sample.

    Returns
    -------
    Z : ndarray, uint8
        (N,P) for grey input, (N,P,3) for colour (the same pixel in every channel).
    log_t : ndarray, float64
        (P,) ``ln t_j`` when the exposures are shared, else (N,P) per sample.
    positions : tuple of ndarray
        Only with ``return_positions``.

    Notes
    -----
    Strata are equal-width bins of the *bracket sum* ``sum_j sum_c Z_ij`` rather than of the value in the
    middle exposure: the sum is monotone in radiance for any monotone response,
    equals the middle exposure's ordering wherever that exposure is unclipped, and still separates
    radiances where the middle exposure reads 0 or 255.  Smoothness is the local variance of the same sum
    in a ``window`` x ``window`` box (Debevec & Malik pick low-variance pixels; spec 1.8).  Each stratum's
    quota is split evenly over the slices.  Pixels that are not strictly inside (0, 255) in at least two
    exposures of every channel are never chosen (they carry no constraint; spec 1.7).  Large stacks are
    searched on a regular sub-grid of at most :data:`MAX_CANDIDATES` pixels (the local variance is still
    computed at full resolution).
    """
    stacks, times = _as_stacks(images_by_slice, exposures_s)
    masks = _as_masks(mask, stacks)
    n_samples = int(n_samples)
    if n_samples < 1:
        raise ValueError("n_samples must be >= 1")
    rng = np.random.default_rng(seed)
    n_sl = len(stacks)
    q, c = stacks[0].shape[0], stacks[0].shape[-1]
    keys, var, slice_id, flat_id = [], [], [], []
    # candidates on a regular sub-grid: ranking every pixel of a megapixel stack costs seconds, and a few
    # hundred thousand candidates already span the value range and the slices many times over
    n_pix = sum(a.shape[1] * a.shape[2] for a in stacks)
    stride = max(1, int(math.floor(math.sqrt(n_pix / MAX_CANDIDATES))))
    for k, a in enumerate(stacks):
        ssum = _bracket_sum(a).astype(np.float32) / np.float32(q * c * 255.0)
        m = cv2.blur(ssum, (window, window), borderType=cv2.BORDER_REFLECT)
        m2 = cv2.blur(ssum * ssum, (window, window), borderType=cv2.BORDER_REFLECT)
        # the candidates: the sub-grid's usable pixels (only they are tested), in raster order
        grid = (slice(stride // 2, None, stride),) * 2 if stride > 1 else (slice(None),) * 2
        ok = _usable(a[(slice(None),) + grid])
        if masks[k] is not None:
            # a window that touches a masked pixel is not trusted either
            ok &= (cv2.erode(masks[k].astype(np.uint8), np.ones((window, window), np.uint8)) > 0)[grid]
        idx = np.flatnonzero(ok)
        if stride > 1:  # sub-grid -> full-resolution flat index
            gw = ok.shape[1]
            idx = (stride // 2 + (idx // gw) * stride) * a.shape[2] + stride // 2 + (idx % gw) * stride
        mi = m.ravel()[idx]
        keys.append(ssum.ravel()[idx])
        var.append(np.maximum(m2.ravel()[idx] - mi * mi, 0))  # the local variance, at the candidates
        slice_id.append(np.full(idx.size, k, np.int32))
        flat_id.append(idx)
    keys, var = np.concatenate(keys), np.concatenate(var)
    slice_id, flat_id = np.concatenate(slice_id), np.concatenate(flat_id)
    shared = bool(np.all(times == times[0]))
    if keys.size == 0:
        z = np.zeros((0, q) if c == 1 else (0, q, c), np.uint8)
        log_t = np.log(times[0]) if shared else np.zeros((0, q))
        empty = np.zeros(0, np.intp)
        return (z, log_t, (empty, empty, empty)) if return_positions else (z, log_t)

    n_bins = int(np.clip(n_samples // 8, 1, 64))
    lo, hi = float(keys.min()), float(keys.max())
    b = np.minimum(((keys - lo) / max(hi - lo, 1e-12) * n_bins).astype(np.int64), n_bins - 1)
    group = b * n_sl + slice_id
    quota = int(math.ceil(n_samples / n_bins / n_sl))
    # rank by local variance inside each (stratum, slice) group
    order = _rank_within_groups(var, group)
    g_sorted = group[order]
    starts = _group_starts(g_sorted, n_bins * n_sl)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size) - starts
    size = np.bincount(group, minlength=n_bins * n_sl)[group]
    smooth = rank < np.maximum(quota, np.ceil(size * smooth_fraction))
    # random pick among the smooth candidates of each group
    cand = np.flatnonzero(smooth)
    order2 = cand[_lexsort2(rng.random(cand.size), group[cand])]
    g2 = group[order2]
    rank2 = np.arange(order2.size) - _group_starts(g2, n_bins * n_sl)
    chosen = order2[rank2 < quota]
    if chosen.size > n_samples:  # trim evenly at random
        chosen = rng.choice(chosen, n_samples, replace=False)
    elif chosen.size < n_samples:  # top up from the remaining smooth candidates, then any usable pixel
        rest = np.setdiff1d(cand, chosen)
        if rest.size < n_samples - chosen.size:
            rest = np.setdiff1d(np.arange(keys.size), chosen)
        extra = rng.choice(rest, min(rest.size, n_samples - chosen.size), replace=False)
        chosen = np.concatenate([chosen, extra])
    chosen = np.sort(chosen)  # grouped by slice (candidates were concatenated slice by slice)
    zs, ts, pos = [], [], []
    for k, a in enumerate(stacks):
        sel = flat_id[chosen[slice_id[chosen] == k]]
        if sel.size == 0:
            continue
        flat = a.reshape(q, -1, c)
        zs.append(np.transpose(flat[:, sel, :], (1, 0, 2)))
        ts.append(np.broadcast_to(times[k], (sel.size, q)))
        pos.append(np.stack([np.full(sel.size, k), sel // a.shape[2], sel % a.shape[2]]))
    z, log_t = _pack(zs, ts, shared)
    z = z[..., 0] if c == 1 else z
    if return_positions:
        p = np.concatenate(pos, axis=1).astype(np.intp)
        return z, log_t, (p[0], p[1], p[2])
    return z, log_t


def _random_pixels(stacks, times, masks, max_pixels, rng, lo=0, hi=255):
    """Up to ``max_pixels`` usable pixels drawn at random over all slices: Z (N,P,C), t (N,P)."""
    q, c = stacks[0].shape[0], stacks[0].shape[-1]
    ids = []
    for k, a in enumerate(stacks):
        ok = _usable(a, lo, hi)
        if masks[k] is not None:
            ok &= masks[k]
        ids.append(np.flatnonzero(ok))
    total = sum(i.size for i in ids)
    if total == 0:
        raise ValueError("no pixel is inside (0, 255) in two exposures: cannot calibrate")
    take = total if max_pixels is None or total <= max_pixels else int(max_pixels)
    pick = np.sort(rng.choice(total, take, replace=False)) if take < total else np.arange(total)
    offs = np.cumsum([0] + [i.size for i in ids])
    zs, ts = [], []
    for k, a in enumerate(stacks):
        sel = pick[(pick >= offs[k]) & (pick < offs[k + 1])] - offs[k]
        if sel.size == 0:
            continue
        flat = a.reshape(q, -1, c)
        zs.append(np.transpose(flat[:, ids[k][sel], :], (1, 0, 2)))
        ts.append(np.broadcast_to(times[k], (sel.size, q)))
    return np.concatenate(zs), np.concatenate(ts)

