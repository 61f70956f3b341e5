"""Is a focal stack moving?  A test that tells drift from defocus change (:func:`motion_test`).

Registration of two differently defocused slices returns *some* motion even when nothing moved:
where defocus changes what a structure looks like (a bright pad spreads, a height step moves the
sharp side of its edge, a slope displaces its texture along the blur gradient), the fit reads a
local displacement, and the fitted similarity is whatever average of those displacements the
weights make.  Real motion of the stage or of the magnification moves *every* structure of the
image by the same similarity.  So the question "does the stack move?" is asked of the spatial
consistency of the fit, not of its size:

* every neighbour pair's fitted map ``M_ab`` (from the quick registration) is evaluated on tiles
  of the blur-equalised registration images: per tile ``i`` the Gauss-Newton normal equations
  ``H_i`` and score ``s_i = sum_tile J^T w r`` of the similarity (+ gain) at ``M_ab``;
* the uncertainty of the fitted parameters is the cluster-robust ("sandwich") covariance with the
  tiles as clusters, ``H^-1 (sum_i e_i e_i^T) H^-1 * G / (G - n)``, ``H = sum_i H_i``,
  ``e_i = s_i - H_i H^-1 sum_j s_j`` (White 1980, Econometrica 48:817; Liang & Zeger 1986,
  Biometrika 73:13; small-sample factor of the ``HC1`` form).  Noise gives every tile a small score;
  a real motion leaves all tiles agreeing at ``M_ab``; a defocus artefact leaves the tiles that
  drove the fit disagreeing with those that did not, so its uncertainty is as large as the
  artefact itself;
* the motion of slice ``k`` relative to the reference is that of the composed map, and its
  covariance the sum of the covariances of the pairs of its chain (independent pairs); the stack
  is moving when some slice's corner displacement is both beyond ``still_px`` and beyond
  ``z`` standard errors of itself (a Mahalanobis distance of the composed similarity).

The test costs one blur equalisation and one residual per pair at the probe's working size (the
registration has computed everything else).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from . import align as _al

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
        ea, eb = _al._equalised_pair(sa, sb, m, window=_al._WINDOW)
    else:
        ea, eb = sa.norm, sb.norm
    return [pair_band(_al._representation(ea, band), _al._representation(eb, band), m, weight, tile) for band in bands]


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
    gxa, gya = _al._grad(ra)
    gxb, gyb = _al._grad(bw)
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


_BANDS = ((1.0, 3.0), (2.0, 6.0))  # px: the registration band and one twice as coarse
Z_MOVING = 18.0
"""Mahalanobis distance (composed similarity of a slice against its uncertainty) beyond which a
stack moves.  Measured at the probe size (256 px), largest over the slices that move by more than
0.2 px: independent_sim's still scenes 1.6-10.7 (chip_rgb8), its drift scenes 30 (chip_drift) and
59 (letter_drift); the simulator's still specimens (screw/letter/chip/dome, seeds 0-2) <= 5.5, its
drifting ones (10 px, 0.25 %/slice) >= 400; a 0.6 px drift of ``tests/test_align.py`` 184, a 1.5 px
shift 470.  18 is the geometric mean of 10.7 and 30."""


def motion_test(state: dict, working_scale: float, still_px: float, *, z_moving: float = Z_MOVING,
                tile: int = _TILE) -> dict:
    """Decide whether a registered stack moves (see the module notes).

    ``state``: what :func:`hdrsff.align.estimate_alignment` leaves in its ``state`` dict;
    ``working_scale``: its :attr:`Alignment.working_scale`.  Covariance of a pair:
    ``S + d d^T``, ``S`` the sandwich covariance in the registration band and ``d`` the difference of
    the parameters fitted in that band and in a band twice as coarse (a real motion moves every band
    alike; the change of a blurred structure's appearance does not).  Of a slice: the sums over its
    chain of the pairs' ``S + d d^T``, plus ``D D^T`` with ``D`` the sum of the chain's ``d`` (a
    band disagreement that keeps its sign along the chain is a bias, not noise).

    Returns a dict: ``moving`` (bool), ``slice`` (the slice that decides), ``motion_px`` (its largest
    corner displacement, full-resolution px), ``sigma_px`` (the standard error of that corner along
    the displacement), ``z`` (its Mahalanobis distance) and ``reason`` (one line).
    """
    slices, pair_mats, order = state["slices"], state["pair_mats"], state["order"]
    comp, wref = state["composed"], state["weights"]
    sh, sw = slices[0].rep.shape
    c = np.array([(sw - 1) / 2.0, (sh - 1) / 2.0])
    jc = corners_jacobian((sh, sw))
    unknown = np.diag([1e6, 1e6, 1.0, 1.0])  # a pair that cannot be assessed says nothing

    def one(b):
        used, m = pair_mats[b]
        wa = cv2.warpAffine(wref, comp[used], (sw, sh), flags=cv2.INTER_LINEAR)
        return pair_statistics(slices[used], slices[b], m, wa, tile=tile, bands=_BANDS)

    todo = [b for _, b in order]
    results = dict(zip(todo, _al._pmap(one, todo, state.get("workers", 1))))
    ref = int(state["reference"])
    S, D = {ref: np.zeros((4, 4))}, {ref: np.zeros(4)}
    for _, b in order:
        used = pair_mats[b][0]
        fine, coarse = results[b]
        cov = fine["cov"] if fine["cov"] is not None else unknown
        d = fine["theta"] - coarse["theta"] if fine["cov"] is not None and coarse["cov"] is not None else np.zeros(4)
        S[b] = S[used] + cov + np.outer(d, d)
        D[b] = D[used] + d
    best = {"moving": False, "slice": None, "motion_px": 0.0, "sigma_px": 0.0, "z": 0.0}
    worst_motion = (0.0, None)
    if results and _too_small((sh, sw), tile) and all(fine["cov"] is None for fine, _ in results.values()):
        # too few tiles in every pair to tell drift from defocus (a small image): the size alone decides
        motion, k = max(((float(np.sqrt(((jc @ _params_of(comp[k], c)) ** 2).sum(axis=1)).max()) / working_scale, k)
                         for k in results), key=lambda t: t[0])
        moving = motion > still_px
        return {"moving": moving, "slice": int(k), "motion_px": motion, "sigma_px": float("nan"), "z": float("nan"),
                "reason": (f"{'moving' if moving else 'still'}: fitted motion {motion:.2f} px (slice {k}) "
                           f"{'beyond' if moving else 'within'} the tolerance {still_px:g} px (the image is too small "
                           "to test the motion's significance)")}
    for k in results:
        th = _params_of(comp[k], c)
        u = jc @ th  # (4, 2) corner displacements, working px
        mag = np.sqrt((u * u).sum(axis=1))
        i = int(np.argmax(mag))
        motion = float(mag[i]) / working_scale
        if motion > worst_motion[0]:
            worst_motion = (motion, k)
        if motion <= still_px:
            continue
        cov = S[k] + np.outer(D[k], D[k])
        try:
            z = float(math.sqrt(max(th @ np.linalg.solve(cov, th), 0.0)))
        except np.linalg.LinAlgError:
            continue
        direction = u[i] / max(float(mag[i]), 1e-12)
        sigma = float(math.sqrt(max(direction @ jc[i] @ cov @ jc[i].T @ direction, 0.0))) / working_scale
        if z > best["z"]:
            best = {"moving": z > z_moving, "slice": int(k), "motion_px": motion, "sigma_px": sigma, "z": z}
    if best["slice"] is None:
        k = worst_motion[1]
        best["motion_px"] = worst_motion[0]
        best["reason"] = (f"still: fitted motion {worst_motion[0]:.2f} px"
                          + ("" if k is None else f" (slice {k})") + f" is within the tolerance {still_px:g} px")
    elif best["moving"]:
        best["reason"] = (f"moving: slice {best['slice']} moves {best['motion_px']:.2f} px at a corner, "
                          f"{best['z']:.0f} times its uncertainty (+-{best['sigma_px']:.2f} px; moving beyond {z_moving:g})")
    else:
        best["reason"] = (f"still: fitted motion {best['motion_px']:.2f} px (slice {best['slice']}) is not significant "
                          f"against its tile-to-tile and band-to-band uncertainty (distance {best['z']:.1f}, "
                          f"motion needs > {z_moving:g}): defocus change, not drift")
    return best


class ChainTest:
    """:func:`motion_test` for slices that arrive one at a time (:class:`hdrsff.align.PairRegistrar`).

    :meth:`push` takes each neighbour pair as it is registered (the prepared slices and the pair map
    on the working grid) and accumulates, along the chain from the first slice, the composed map and
    the covariance ``S + d d^T`` of every pair (and ``D D^T`` of the chain's band disagreements), as
    :func:`motion_test` does from the reference.  The stack is *moving* from the first slice whose
    composed map displaces a corner by more than ``still_px`` (full-resolution px) and lies more than
    :data:`Z_MOVING` standard errors from no motion; it stays moving from then on.  Until then the
    stream uses the identity for every slice (a still stack is never resampled).
    """

    def __init__(self, working_scale: float, still_px: float = 0.2, *, z_moving: float = Z_MOVING,
                 tile: int = _TILE):
        self.scale, self.still_px, self.z_moving, self.tile = float(working_scale), float(still_px), z_moving, tile
        self.composed = None  # working grid of slice 0 -> the last slice
        self.S = np.zeros((4, 4))
        self.D = np.zeros(4)
        self.moving = False
        self.untestable = False  # some pair had too few tiles to be assessed
        self.decided: dict = {"slice": None, "motion_px": 0.0, "z": 0.0}

    def push(self, sa, sb, m, k: int) -> bool:
        """Add the pair (slice ``k - 1`` -> ``k``, map ``m`` on the working grid); return :attr:`moving`."""
        m3 = np.vstack([np.asarray(m, np.float64), [0, 0, 1]])
        self.composed = m3 if self.composed is None else m3 @ self.composed
        fine, coarse = pair_statistics(sa, sb, m, None, tile=self.tile, bands=_BANDS)
        if fine["cov"] is None:  # a pair that cannot be assessed says nothing; in a small image, the size decides
            self.untestable = self.untestable or _too_small(sa.rep.shape, self.tile)
        else:
            d = fine["theta"] - coarse["theta"] if coarse["cov"] is not None else np.zeros(4)
            self.S = self.S + fine["cov"] + np.outer(d, d)
            self.D = self.D + d
        if self.moving:
            return True
        sh, sw = sa.rep.shape
        c = np.array([(sw - 1) / 2.0, (sh - 1) / 2.0])
        th = _params_of(self.composed[:2], c)
        u = corners_jacobian((sh, sw)) @ th
        motion = float(np.sqrt((u * u).sum(axis=1)).max()) / self.scale
        if motion <= self.still_px:
            return False
        if self.untestable:
            self.decided = {"slice": int(k), "motion_px": motion, "z": float("inf")}
            self.moving = True
            return True
        try:
            z = float(math.sqrt(max(th @ np.linalg.solve(self.S + np.outer(self.D, self.D), th), 0.0)))
        except np.linalg.LinAlgError:
            return False
        if z > self.decided["z"]:
            self.decided = {"slice": int(k), "motion_px": motion, "z": z}
        self.moving = z > self.z_moving
        return self.moving

    @property
    def reason(self) -> str:
        d = self.decided
        if self.moving and self.untestable:
            return (f"moving: slice {d['slice']} moves {d['motion_px']:.2f} px at a corner from slice 0, beyond the "
                    f"tolerance {self.still_px:g} px (the image is too small to test the motion's significance)")
        if self.moving:
            return (f"moving: slice {d['slice']} moves {d['motion_px']:.2f} px at a corner from slice 0, "
                    f"{d['z']:.0f} times its uncertainty (moving beyond {self.z_moving:g})")
        if d["slice"] is None:
            return f"still: no slice moves beyond the tolerance {self.still_px:g} px"
        return (f"still: fitted motion {d['motion_px']:.2f} px (slice {d['slice']}) is not significant "
                f"(distance {d['z']:.1f}, moving beyond {self.z_moving:g})")
