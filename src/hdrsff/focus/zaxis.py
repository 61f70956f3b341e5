"""The slice axis of a focus volume: the checks, fractional index <-> z, the argmax and the gathers.

What every stage of the depth estimation needs of a (P, H, W) focus volume ``F[p, y, x]``: its
checks (:func:`_check_volume`, :func:`_check_z`), the piecewise-linear map between a fractional slice
index and the slice positions ``z`` (:func:`index_to_z`, :func:`z_to_index`), the first-occurrence
argmax over the slices (:func:`argmax_z`), the per-pixel gather ``F[k(y, x), y, x]`` (:func:`_take`),
and the evaluation of per-pixel work on row blocks in threads (:func:`_by_rows`).

Units: ``z`` (slice positions) and every depth are in micrometres; slice indices are 0-based.
"""
from __future__ import annotations

import numpy as np

__all__ = ["index_to_z", "z_to_index", "argmax_z"]


def _check_volume(volume) -> np.ndarray:
    v = np.asarray(volume)
    if v.ndim != 3:
        raise ValueError(f"focus volume must be (P, H, W), got shape {v.shape}")
    if v.shape[0] < 1:
        raise ValueError("focus volume has no slices")
    return v if v.dtype == np.float32 else v.astype(np.float32)


def _check_z(z, p: int) -> np.ndarray:
    if z is None:
        return np.arange(p, dtype=np.float32)
    z = np.asarray(z, dtype=np.float64).ravel()
    if z.size != p:
        raise ValueError(f"z has {z.size} positions but the volume has {p} slices")
    if not np.all(np.isfinite(z)):
        raise ValueError("z positions must be finite")
    if p > 1 and not np.all(np.diff(z) > 0):
        raise ValueError("z positions must be strictly increasing")
    return z


def index_to_z(index, z) -> np.ndarray:
    """Map fractional slice indices to positions by linear interpolation of ``z`` over the index."""
    z = np.asarray(z, dtype=np.float64).ravel()
    idx = np.asarray(index, dtype=np.float32)
    if z.size == 1:
        return np.full(idx.shape, z[0], np.float32)
    # z is piecewise linear in the index: z(i) = z[k] + (i - k) (z[k+1] - z[k]).
    i = np.clip(idx, 0, z.size - 1)
    k = np.minimum(np.floor(i).astype(np.int32), z.size - 2)
    z0 = z.astype(np.float32)
    dz = np.diff(z).astype(np.float32)
    return (z0[k] + (i - k) * dz[k]).astype(np.float32)


def z_to_index(depth, z) -> np.ndarray:
    """Inverse of :func:`index_to_z`: fractional slice index of positions ``depth`` (clipped)."""
    z = np.asarray(z, dtype=np.float64).ravel()
    d = np.asarray(depth, dtype=np.float32)
    if z.size == 1:
        return np.zeros(d.shape, np.float32)
    k = np.clip(np.searchsorted(z.astype(np.float32), d, side="right") - 1, 0, z.size - 2).astype(np.int32)
    z0 = z.astype(np.float32)
    dz = np.diff(z).astype(np.float32)
    return np.clip(k + (d - z0[k]) / dz[k], 0, z.size - 1).astype(np.float32)


def argmax_z(volume) -> tuple[np.ndarray, np.ndarray]:
    """``(np.argmax(volume, axis=0), volume.max(axis=0))`` of a (P, H, W) volume, int32 and float32.

    The same first-occurrence argmax, computed as the maximum (contiguous along the rows, fast)
    followed by one comparison per slice from the last to the first: NumPy's argmax along the
    strided first axis is ~3x slower."""
    v = np.asarray(volume)
    m = v.max(axis=0)
    idx = np.zeros(v.shape[1:], np.int32)
    for k in range(v.shape[0] - 1, 0, -1):
        np.copyto(idx, np.int32(k), where=(v[k] == m))
    np.copyto(idx, np.int32(0), where=(v[0] == m))
    return idx, m


def _take(volume: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``volume[idx[y, x], y, x]`` for an (H, W) integer index map."""
    it = volume.itemsize
    if volume.ndim == 3 and idx.shape == volume.shape[1:] and volume.strides[2] == it and \
            volume.strides[1] == volume.shape[2] * it and volume.strides[0] % it == 0 and volume.strides[0] > 0:
        # rows contiguous (the whole volume, or a block of its rows): one gather at the flat
        # positions idx * s0 + (y W + x) of the memory the view starts at
        n = idx.size
        s0 = volume.strides[0] // it
        flat = np.lib.stride_tricks.as_strided(volume, shape=((volume.shape[0] - 1) * s0 + n,), strides=(it,))
        lin = idx.reshape(-1).astype(np.intp) * s0
        lin += np.arange(n, dtype=np.intp)
        return np.take(flat, lin).reshape(idx.shape)
    return np.take_along_axis(volume, idx[None].astype(np.intp, copy=False), axis=0)[0]


def _by_rows(fn, h: int, min_rows: int = 128):
    """``fn(row_slice)`` -> tuple of (rows, W) arrays, evaluated on row blocks in threads and
    stacked back: for the per-pixel fits, whose NumPy arithmetic releases the GIL."""
    from .._threads import pmap, row_blocks

    blocks = row_blocks(h, min_rows)
    if len(blocks) <= 1:
        return fn(slice(0, h))
    parts = pmap(fn, blocks)
    return tuple(np.concatenate([p[j] for p in parts], axis=0) for j in range(len(parts[0])))
