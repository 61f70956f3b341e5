"""Is a focal stack moving?  A test that tells drift from defocus change (:func:`motion_test`).

Registration of two differently defocused slices returns *some* motion even when nothing moved:
where defocus changes what a structure looks like (a bright pad spreads, a height step moves the
sharp side of its edge, a slope displaces its texture along the blur gradient), the fit reads a
local displacement, and the fitted similarity is whatever average of those displacements the
weights make.  Real motion of the stage or of the magnification moves *every* structure of the
image by the same similarity.  So the question "does the stack move?" is asked of the spatial
consistency of the fit, not of its size:

* every neighbour pair's fitted map ``M_ab`` (from the quick registration) is evaluated on tiles
  of the blur-equalised registration images, and the uncertainty of its parameters is the
  cluster-robust ("sandwich") covariance with the tiles as clusters
  (:mod:`hdrsff.align.uncertainty`).  Noise gives every tile a small score; a real motion leaves
  all tiles agreeing at ``M_ab``; a defocus artefact leaves the tiles that drove the fit
  disagreeing with those that did not, so its uncertainty is as large as the artefact itself;
* the motion of slice ``k`` relative to the reference is that of the composed map, and its
  covariance the sum of the covariances of the pairs of its chain (independent pairs); the stack
  is moving when some slice's corner displacement is both beyond ``still_px`` and beyond
  ``z`` standard errors of itself (a Mahalanobis distance of the composed similarity).

The test costs one blur equalisation and one residual per pair at the probe's working size (the
registration has computed everything else).

:func:`align_if_moving` aligns a stack only where the test finds it moving; :class:`ChainTest`
runs the test along a chain of slices that arrive one at a time.
"""
from __future__ import annotations

import math
import warnings

import cv2
import numpy as np

from .alignment import Alignment, AlignmentWarning
from .pair import _one_line
from .stack import _pmap, estimate_alignment
from .uncertainty import _TILE, _params_of, _too_small, corners_jacobian, pair_statistics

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
    results = dict(zip(todo, _pmap(one, todo, state.get("workers", 1))))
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


STILL_PX = 0.2
"""A stack whose maps move no corner of the reference grid by more than this many pixels is taken
as registered (:func:`align_if_moving`)."""


PROBE_SIZE = 256
"""Working size (px, longer side) of the motion probe of :func:`align_if_moving`."""


def align_if_moving(images, *, still_px: float | None = STILL_PX, probe_size: int = PROBE_SIZE,
                    max_size: int = 512, report: dict | None = None, **kwargs) -> tuple[Alignment | None, float]:
    """Align a stack only where it moves: a cheap registration and a motion test first, the full
    registration if needed.

    The stack is registered at ``probe_size`` px (:func:`estimate_alignment`, about a quarter of
    the work at 512 px).  It is taken as registered, and ``(None, motion)`` returned so that
    nothing is resampled, when no slice's map moves a corner of the reference grid by more than
    ``still_px`` (:attr:`Alignment.motion_px`, full-resolution pixels) *or* when the motion the
    probe fitted is not distinguishable from defocus change: :func:`motion_test`
    compares each slice's composed motion with its uncertainty from the spatial consistency of the
    pair fits (tiles as clusters) and their agreement across two bands.  Otherwise the stack is
    registered at ``max_size`` and ``(alignment, motion)`` returned.

    Why the test: defocus changes what a blurred pad, a height step or a bevel highlight looks
    like, and registration reads that as motion: the probe alone read 1.4-8.4 px on
    independent_sim's still scenes (all resampled, chip's depth RMSE 0.763 -> 1.110 z-steps).  With
    the test none of those, nor the simulator's still specimens (seeds 0-2), nor the WLSR stacks is
    resampled; the drifting scenes and a 0.6 px drift still are (figures in :data:`Z_MOVING`).

    Why a tolerance of 0.2 px: on the simulator (512 x 384, 14 slices, HDR, seed 0, supersample 2)
    leaving a drift of 0.25 px at the extreme slices uncorrected changes the depth RMSE by
    -0.1 % (screw) and +1.7 % (dome), 0.5 px by +0.9 % / +9.4 %, 1 px by +10 % / +30 %
    (``benchmarks/align_accuracy.py --still``).

    Parameters
    ----------
    images, kwargs
        As :func:`estimate_alignment` (``linear=`` the radiance for HDR input).
    still_px : float or None
        Motion tolerance in pixels of the full-resolution grid; None: always align at
        ``max_size`` (no test).
    probe_size, max_size : int
        Working sizes of the probe and of the alignment.
    report : dict, optional
        Receives ``reason`` (one line: why the stack was or was not resampled), and ``z``,
        ``sigma_px``, ``slice`` of the test.
    """
    report = {} if report is None else report
    if still_px is None:
        al = estimate_alignment(images, max_size=max_size, **kwargs)
        report["reason"] = "aligned: always (no still test)"
        return al, al.motion_px
    first = np.asarray(images[0])
    longer = max(first.shape[:2])
    size = min(probe_size, max_size)
    full = size >= min(longer, max_size)  # the probe is the full alignment
    state: dict = {}
    with warnings.catch_warnings():  # the probe's fallbacks are reported by the full alignment, if any
        warnings.simplefilter("ignore", AlignmentWarning)
        probe = estimate_alignment(images, max_size=max_size if full else size, state=state, **kwargs)
    motion = probe.motion_px
    test = motion_test(state, probe.working_scale, still_px) if motion > still_px else {
        "moving": False, "reason": f"still: fitted motion {motion:.2f} px is within the tolerance {still_px:g} px"}
    report.update({k: v for k, v in test.items() if k in ("reason", "z", "sigma_px", "slice")})
    if not test["moving"]:
        return None, motion
    if full:
        failed = [(p_["slice"], p_["note"]) for p_ in probe.pairs if p_["note"]]
        if failed:
            warnings.warn(_one_line(failed), AlignmentWarning, stacklevel=2)
        return probe, motion
    al = estimate_alignment(images, max_size=max_size, **kwargs)
    return al, al.motion_px
