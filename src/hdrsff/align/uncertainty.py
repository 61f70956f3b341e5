"""How certain a pair's fitted similarity is: its tile-clustered ("sandwich") covariance.

:func:`pair_band` evaluates a pair map ``M_ab`` on tiles of two registration images: per tile
``i`` the Gauss-Newton normal equations ``H_i`` and score ``s_i = sum_tile J^T w r`` of the
similarity (+ gain) at ``M_ab``.  The uncertainty of the fitted parameters is the cluster-robust
covariance with the tiles as clusters, ``H^-1 (sum_i e_i e_i^T) H^-1 * G / (G - n)``,
``H = sum_i H_i``, ``e_i = s_i - H_i H^-1 sum_j s_j`` (White 1980, Econometrica 48:817; Liang &
Zeger 1986, Biometrika 73:13; small-sample factor of the ``HC1`` form).  Noise gives every tile a
small score; a real motion leaves all tiles agreeing at ``M_ab``; a defocus artefact leaves the
tiles that drove the fit disagreeing with those that did not, so its uncertainty is as large as
the artefact itself.  :func:`pair_statistics` does this on the blur-equalised pair in one or more
bands.

Used by the stack-wide fit of the magnification (the pairs' variances,
:mod:`hdrsff.align.stack`) and by the test for motion (:mod:`hdrsff.align.motion`).
"""
from __future__ import annotations

import cv2
import numpy as np

from .equalise import _equalised_pair
from .gauss_newton import _grad
from .prepare import _WINDOW, _representation

_TILE = 32  # px of the working grid: larger than the structures whose defocus looks like motion
_MIN_TILE_WEIGHT = 0.02  # a tile whose weight sum is below this fraction of a full tile is left out


def _params_of(m, centre) -> np.ndarray:
    """Similarity parameters ``(tx, ty, a, b)`` of a 2 x 3 map about ``centre``: ``m(x) = c + t + [[1 + a, -b],
    [b, 1 + a]] (x - c)`` (the nearest similarity: the mean of the diagonal, half the skew)."""
    m = np.asarray(m, np.float64)
    c = np.asarray(centre, np.float64)
    t = m[:, :2] @ c + m[:, 2] - c
    a = 0.5 * (m[0, 0] + m[1, 1]) - 1.0
    b = 0.5 * (m[1, 0] - m[0, 1])
    return np.array([t[0], t[1], a, b])


def _block_sum(x: np.ndarray, t: int) -> np.ndarray:
    h, w = x.shape
    ny, nx = h // t, w // t
    return x[:ny * t, :nx * t].reshape(ny, t, nx, t).sum(axis=(1, 3), dtype=np.float64).ravel()


def pair_statistics(sa, sb, m, weight=None, *, tile: int = _TILE, equalise: bool = True, bands=((1.0, 3.0),)) -> list:
    """Parameters of the pair map ``m`` (a's working grid -> b's) and their cluster-robust covariance.

    Returns ``theta`` (``(tx, ty, a, b)`` of ``m`` after one more Gauss-Newton step), ``cov`` (4 x 4
    sandwich covariance), ``cov_model`` (the model-based ``H^-1 s^2``, for comparison) and
    ``tiles`` (how many tiles entered).
    """
    if equalise and sa.ladder is not None and sb.ladder is not None:
        ea, eb = _equalised_pair(sa, sb, m, window=_WINDOW)
    else:
        ea, eb = sa.norm, sb.norm
    return [pair_band(_representation(ea, band), _representation(eb, band), m, weight, tile) for band in bands]


def pair_band(ra, rb, m, weight, tile):
    """The statistics of :func:`pair_statistics` on two registration images ``ra``, ``rb`` (a's grid
    and b's) at the map ``m``, weighted by ``weight`` (a's grid, or None), tiles of ``tile`` px."""
    h, w = ra.shape
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    m = np.asarray(m, np.float64)
    bw = cv2.warpAffine(rb, m, (w, h), flags=cv2.INTER_LANCZOS4 | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
    valid = cv2.warpAffine(np.ones((h, w), np.float32), m, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    wt = valid
    b_ = 4
    if min(h, w) > 4 * b_:
        wt[:b_] = 0
        wt[-b_:] = 0
        wt[:, :b_] = 0
        wt[:, -b_:] = 0
    if weight is not None:
        wt = wt * np.asarray(weight, np.float32)
    bb = float((wt * bw * bw).sum(dtype=np.float64))
    g = float((wt * ra * bw).sum(dtype=np.float64)) / bb if bb > 0 else 1.0
    gxa, gya = _grad(ra)
    gxb, gyb = _grad(bw)
    gx = 0.5 * (gxa + np.float32(g) * gxb)
    gy = 0.5 * (gya + np.float32(g) * gyb)
    r = ra - np.float32(g) * bw
    X = (np.arange(w, dtype=np.float32) - np.float32(c[0]))[None, :]
    Y = (np.arange(h, dtype=np.float32) - np.float32(c[1]))[:, None]
    J = [gx, gy, gx * X + gy * Y, gy * X - gx * Y, bw]
    n = len(J)
    wsum = _block_sum(wt, tile)
    keep = wsum >= _MIN_TILE_WEIGHT * tile * tile
    G = int(keep.sum())
    Ht = np.empty((G, n, n))
    st = np.empty((G, n))
    for i in range(n):
        wj = wt * J[i]
        st[:, i] = _block_sum(wj * r, tile)[keep]
        for j in range(i, n):
            Ht[:, i, j] = Ht[:, j, i] = _block_sum(wj * J[j], tile)[keep]
    H = Ht.sum(axis=0)
    s = st.sum(axis=0)
    out = {"theta": _params_of(m, c), "cov": None, "cov_model": None, "tiles": G}
    if G <= n + 1:
        return out
    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return out
    d = Hi @ s
    e = st - Ht @ d
    meat = e.T @ e * (G / (G - n))
    cov = Hi @ meat @ Hi
    tot = float(wsum[keep].sum())
    s2 = float((wt * r * r).sum(dtype=np.float64)) / max(tot, 1e-12)
    out["theta"] = out["theta"] + d[:4]
    out["cov"] = cov[:4, :4]
    out["cov_model"] = (Hi * s2)[:4, :4]
    return out


def _too_small(shape, tile: int = _TILE) -> bool:
    """Whether a working grid holds too few tiles for the cluster-robust covariance of the five fitted
    parameters (similarity + gain) however textured it is: there, only the motion's size can decide."""
    return (shape[0] // tile) * (shape[1] // tile) <= 6


def corners_jacobian(shape) -> np.ndarray:
    """(4 corners, 2, 4): displacement of each corner of an ``(h, w)`` grid per similarity parameter."""
    h, w = shape
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    out = []
    for x, y in ((0, 0), (w - 1, 0), (0, h - 1), (w - 1, h - 1)):
        dx, dy = x - c[0], y - c[1]
        out.append([[1.0, 0.0, dx, -dy], [0.0, 1.0, dy, dx]])
    return np.array(out)
