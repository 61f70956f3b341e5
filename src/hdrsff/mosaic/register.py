"""Tile registration from the overlaps: pairwise phase correlation, checked by cross-correlation, then
one global least-squares placement of every tile.

The pairwise step is the phase correlation of Kuglin & Hines (1975) on the all-in-focus images'
nominal overlap: the normalised cross-power spectrum's inverse transform peaks at the shift between
them.  As in the stitching of Preibisch, Saalfeld & Tomancak (2009), the few highest peaks are only
candidates (the transform is periodic and thin overlaps make spurious peaks): each is verified by
the normalised cross-correlation (NCC) of the two images on their common part, and the best is
refined to a sub-pixel shift by a parabola through its NCC and its neighbours'.  The global step solves, in the
least-squares sense, for all tile positions at once from every accepted pairwise shift (weighted by
its NCC), with a weak pull to the commanded positions that fixes the gauge and places a tile without
a usable overlap at its stage position; the pair with the largest residual above a tolerance is
dropped and the system solved again, as Preibisch et al. do.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PairShift", "overlap_window", "phase_correlation", "ncc_shift", "pair_shift", "register_tiles",
           "neighbour_pairs", "solve_positions", "subpixel_shift"]

PRIOR_WEIGHT = 1e-3
"""Weight (relative to an NCC of 1) of the pull of every tile to its commanded position."""


@dataclass(frozen=True)
class PairShift:
    """The measured residual shift ``(dy, dx)`` of tile ``b`` relative to tile ``a`` (pixels: b's
    true position minus a's, minus the commanded difference), its NCC, and whether it was used."""

    a: int
    b: int
    dy: float
    dx: float
    ncc: float
    used: bool = True


def overlap_window(pa, pb, shape):
    """The overlap ``(y0, y1, x0, x1)`` of two tiles of ``shape`` at top-left pixels ``pa`` and
    ``pb`` (field coordinates), or None where they do not overlap."""
    H, W = shape
    y0, y1 = max(pa[0], pb[0]), min(pa[0], pb[0]) + H
    x0, x1 = max(pa[1], pb[1]), min(pa[1], pb[1]) + W
    return None if y1 <= y0 or x1 <= x0 else (int(y0), int(y1), int(x0), int(x1))


def neighbour_pairs(nominal, shape, min_px: int = 4) -> list[tuple[int, int]]:
    """The pairs ``(a, b)``, a < b, of tiles whose commanded rectangles overlap by at least
    ``min_px`` in both directions."""
    nominal = np.asarray(nominal)
    out = []
    for a in range(len(nominal)):
        for b in range(a + 1, len(nominal)):
            w = overlap_window(nominal[a], nominal[b], shape)
            if w is not None and w[1] - w[0] >= min_px and w[3] - w[2] >= min_px:
                out.append((a, b))
    return out


def phase_correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The phase-correlation surface of two equal-size images (Kuglin & Hines 1975): its peak is at
    the shift ``s`` (modulo the size) where ``b(i) = a(i + s)``.  The images are mean-subtracted and
    zero-padded to twice their size, so shifts up to their size are not folded onto each other."""
    h, w = a.shape
    fa = np.fft.rfft2(a - a.mean(), s=(2 * h, 2 * w))
    fb = np.fft.rfft2(b - b.mean(), s=(2 * h, 2 * w))
    r = fa * np.conj(fb)
    r /= np.maximum(np.abs(r), 1e-12)
    return np.fft.irfft2(r, s=(2 * h, 2 * w)).astype(np.float32)


def _ncc(a, b, dy: int, dx: int, min_px: int) -> float:
    """NCC of ``a(i + (dy, dx))`` with ``b(i)`` over their common part (-1 where it is smaller than
    ``min_px`` in either direction)."""
    h, w = a.shape
    ya, yb = max(dy, 0), max(-dy, 0)
    xa, xb = max(dx, 0), max(-dx, 0)
    hh, ww = h - abs(dy), w - abs(dx)
    if hh < min_px or ww < min_px:
        return -1.0
    pa = a[ya:ya + hh, xa:xa + ww].ravel()
    pb = b[yb:yb + hh, xb:xb + ww].ravel()
    pa, pb = pa - pa.mean(), pb - pb.mean()
    den = float(np.sqrt((pa @ pa) * (pb @ pb)))
    return float(pa @ pb) / den if den > 0 else -1.0


def _parabola(lo: float, mid: float, hi: float) -> float:
    """The sub-sample offset in (-0.5, 0.5) of the vertex of the parabola through three samples."""
    den = lo - 2 * mid + hi
    return 0.0 if den >= 0 else float(np.clip(0.5 * (lo - hi) / den, -0.5, 0.5))


def ncc_shift(a: np.ndarray, b: np.ndarray, candidates, max_shift: int, min_px: int = 4):
    """The best of the integer ``candidates`` shifts by NCC (:func:`_ncc`), within ``max_shift``:
    ``(dy, dx, ncc)``, ncc -1 where none fits."""
    best, score = None, -1.0
    for dy, dx in candidates:
        if abs(dy) <= max_shift and abs(dx) <= max_shift:
            s = _ncc(a, b, int(dy), int(dx), min_px)
            if s > score:
                best, score = (int(dy), int(dx)), s
    if best is None:
        return 0, 0, -1.0
    return best[0], best[1], score


def subpixel_shift(a: np.ndarray, b: np.ndarray, dy: int, dx: int) -> tuple[float, float]:
    """The integer shift ``(dy, dx)`` refined to sub-pixel: a parabola per axis through the NCC at it
    and its two neighbours, all three on the same pixels of ``b`` (its common part with ``a``
    inset by one pixel), so that the curve is not biased by a common part that changes size."""
    h, w = a.shape
    y0, x0 = max(-dy, 0) + 1, max(-dx, 0) + 1
    hh, ww = h - abs(dy) - 2, w - abs(dx) - 2
    if hh < 2 or ww < 2:
        return float(dy), float(dx)
    pb = b[y0:y0 + hh, x0:x0 + ww]
    pb = (pb - pb.mean()).ravel()
    nb = float(np.sqrt(pb @ pb))

    def at(i, j):
        pa = a[y0 + dy + i:y0 + dy + i + hh, x0 + dx + j:x0 + dx + j + ww].ravel()
        pa = pa - pa.mean()
        den = float(np.sqrt(pa @ pa)) * nb
        return float(pa @ pb) / den if den > 0 else -1.0

    c = at(0, 0)
    return dy + _parabola(at(-1, 0), c, at(1, 0)), dx + _parabola(at(0, -1), c, at(0, 1))


def _peak_candidates(surface: np.ndarray, n_peaks: int) -> list[tuple[int, int]]:
    """The integer shifts of the ``n_peaks`` highest values of a phase-correlation surface (signed:
    an index past half the size is a negative shift), each with its 3 x 3 neighbourhood."""
    H2, W2 = surface.shape
    idx = np.argpartition(surface.ravel(), -n_peaks)[-n_peaks:]
    ys, xs = np.unravel_index(idx, surface.shape)
    out = set()
    for y, x in zip(ys.tolist(), xs.tolist()):
        sy, sx = (y if y < H2 // 2 else y - H2), (x if x < W2 // 2 else x - W2)
        out.update((sy + i, sx + j) for i in (-1, 0, 1) for j in (-1, 0, 1))
    return sorted(out)


def pair_shift(img_a, img_b, pa, pb, max_shift: int, *, n_peaks: int = 8, min_px: int = 4):
    """The residual shift of tile b relative to tile a from their commanded overlap:
    ``(dy, dx, ncc)`` (:func:`phase_correlation` candidates verified by :func:`ncc_shift`)."""
    win = overlap_window(pa, pb, img_a.shape[:2])
    if win is None:
        return 0.0, 0.0, -1.0
    y0, y1, x0, x1 = win
    a = np.asarray(img_a[y0 - pa[0]:y1 - pa[0], x0 - pa[1]:x1 - pa[1]], np.float32)
    b = np.asarray(img_b[y0 - pb[0]:y1 - pb[0], x0 - pb[1]:x1 - pb[1]], np.float32)
    surface = phase_correlation(a, b)
    dy, dx, score = ncc_shift(a, b, _peak_candidates(surface, n_peaks), max_shift, min_px)
    fy, fx = subpixel_shift(a, b, dy, dx) if score > -1 else (0.0, 0.0)
    return fy, fx, score


def solve_positions(nominal, pairs: list[PairShift], *, max_residual_px: float = 0.5,
                    prior_weight: float = PRIOR_WEIGHT):
    """The global least-squares tile positions ``(N, 2)`` (float pixels) from the pairwise shifts.

    Each used pair says ``P_b - P_a = n_b - n_a + (dy, dx)`` with weight its NCC; every tile adds
    ``P_k = n_k`` with ``prior_weight``.  While the largest residual of a used pair exceeds
    ``max_residual_px`` that pair is dropped and the system solved again (Preibisch et al. 2009).
    Returns ``(positions, pairs)`` with ``used`` updated.
    """
    nominal = np.asarray(nominal, np.float64)
    n = len(nominal)
    pairs = list(pairs)
    while True:
        used = [k for k, p in enumerate(pairs) if p.used]
        rows = len(used) + n
        A = np.zeros((rows, n))
        rhs = np.zeros((rows, 2))
        w = np.empty(rows)
        for r, k in enumerate(used):
            p = pairs[k]
            A[r, p.b], A[r, p.a] = 1.0, -1.0
            rhs[r] = nominal[p.b] - nominal[p.a] + (p.dy, p.dx)
            w[r] = max(p.ncc, 0.0)
        A[len(used):] = np.eye(n)
        rhs[len(used):] = nominal
        w[len(used):] = prior_weight
        sw = np.sqrt(w)[:, None]
        P = np.linalg.lstsq(A * sw, rhs * sw, rcond=None)[0]
        if not used:
            return P, pairs
        res = np.linalg.norm(A[:len(used)] @ P - rhs[:len(used)], axis=1)
        worst = int(np.argmax(res))
        if res[worst] <= max_residual_px:
            return P, pairs
        k = used[worst]
        p = pairs[k]
        pairs[k] = PairShift(p.a, p.b, p.dy, p.dx, p.ncc, used=False)


def register_tiles(images, nominal, *, max_shift: int = 12, min_ncc: float = 0.7, max_residual_px: float = 0.5):
    """Register a mosaic: every neighbouring pair (:func:`pair_shift` on the images, grey (H, W),
    None for a missing tile), those of NCC >= ``min_ncc`` placed by :func:`solve_positions`.
    Returns ``(positions (N, 2) float pixels, pairs)``."""
    nominal = np.asarray(nominal, int)
    shape = next(im.shape[:2] for im in images if im is not None)
    pairs = []
    for a, b in neighbour_pairs(nominal, shape):
        if images[a] is None or images[b] is None:
            continue
        dy, dx, s = pair_shift(images[a], images[b], nominal[a], nominal[b], max_shift)
        pairs.append(PairShift(a, b, dy, dx, s, used=s >= min_ncc))
    return solve_positions(nominal, pairs, max_residual_px=max_residual_px)
