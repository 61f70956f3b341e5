"""Sub-slice peak model: removing the periodic bias of the fitted fractional offset.

The Gaussian peak fit of :func:`hdrsff.focus.depth.interpolate_peak` is exact only where the focus
curve is a Gaussian in ``z``.  A real focus curve is not: with little blur per slice its top is
flatter than a Gaussian, with much blur per slice it is cusped (heavier tails), and the shape
changes with the optics, the operator and its window.  The fitted vertex is then biased by an
amount ``b(f)`` that depends on where the surface lies between two slices, its fractional
position ``f``: on a smooth, sloping surface the error forms contour rings at the slice spacing.
For a symmetric curve the bias is odd about the samples and about the mid-point,
``b(-f) = -b(f)``, ``b(1 - f) = -b(f)``, so ``b(0) = b(1/2) = 0``.

Correction without truth, per stack (:func:`offset_mapping`): on the smooth, sloping parts of a
surface the true depth is spread evenly over the phase ``f`` in ``[0, 1)``; the estimated phase
``g = f + b(f)`` is not, its density is ``1 / (1 + b'(f))``.  The monotone map that makes it even
again, the cumulative distribution of ``g``, is ``g -> f`` -- histogram equalisation of sub-pixel
positions, the classical fix of the "pixel locking" of sub-pixel peak estimators (Westerweel,
"Fundamentals of digital particle image velocimetry", Meas. Sci. Technol. 8, 1997, section 5;
Christensen & Adrian, "Peak-locking of PIV", Exp. Fluids 36, 2004: the estimated displacement's
cumulative histogram as the correction).  Two details make it hold on surfaces that are not a
plane:

* only sloping, smooth pixels count (a flat plateau puts all its pixels at one phase), the slope
  taken from a widely smoothed map (the slope of the estimates themselves is ``1 + b'(f)`` times the
  true one: selecting by it would select by phase), and the ends of the stack are left out;
* the slow change of the density along ``z`` (a cone has more area at its base than at its tip) is
  removed by dividing the fine histogram of the estimates over the whole stack by its moving
  average over exactly one slice (which leaves a linear trend unchanged and removes the periodic
  part entirely), before the histogram is pooled by phase.

The map is symmetrised (``b(1 - f) = -b(f)``) and is the identity where the data are too few or the
estimated phases are already even: on an unbiased estimator it changes nothing but noise, bounded
by the ``min_weight`` of evidence it demands.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["OffsetMapping", "offset_mapping", "equalise_offsets", "even_slices", "EQUALISE", "PHASE_BINS"]

EQUALISE = True
"""Whether :func:`hdrsff.focus.depth.interpolate_peak` (and the estimator, and the running state of
:mod:`hdrsff.stream`) equalise the fractional offsets of their Gaussian fit.  Measured (the tables
of ``benchmarks/peak_bias.py``): largest |median bias| over 20 phase bins, before -> after."""

PHASE_BINS = 20
"""Bins per slice of the phase histogram."""

SLOPE_SMOOTH_PX = 12.0
"""Gaussian sigma (px) of the smoothed sub-slice map whose gradient selects the sloping pixels."""
RESIDUAL_SMOOTH_PX = 3.0
"""Gaussian sigma (px) of the smoothed sub-slice map a counted pixel must lie near."""
MIN_SLOPE = 0.01
"""Slices per pixel: flatter pixels (plateaus, whose phase is one value) do not count."""
MAX_SLOPE = 0.5
"""Slices per pixel: steeper pixels (steps, noise) do not count."""
SLOPE_AGREEMENT = 0.3
"""The slope of the map smoothed at :data:`RESIDUAL_SMOOTH_PX` must lie within this factor of the wide
slope (the bias changes it by ``1 + b'(f)``, within a factor 2 for the biases measured)."""
MAX_RESIDUAL = 0.5
"""Slices: a pixel further than this from the smoothed map (an outlier, a step) does not count."""
MIN_WEIGHT = 1500.0
"""The least number of counted pixels for a map; fewer: the identity."""
MIN_SLICES = 2
"""The sloping pixels must cover at least this many whole slices of the phase trend's average."""


@dataclass
class OffsetMapping:
    """Monotone map of the fractional offset ``g`` in ``[0, 1]`` to the corrected one.

    ``edges``: the phase bin edges (``PHASE_BINS + 1`` values from 0 to 1); ``cdf``: the corrected
    offset at each edge (0 at 0, 1 at 1, increasing); ``weight``: the evidence it was built from.
    ``identity`` when no correction applies.
    """

    edges: np.ndarray
    cdf: np.ndarray
    weight: float = 0.0

    @classmethod
    def identity(cls, bins: int = PHASE_BINS) -> "OffsetMapping":
        e = np.linspace(0.0, 1.0, bins + 1)
        return cls(e, e.copy(), 0.0)

    @property
    def is_identity(self) -> bool:
        return bool(np.array_equal(self.edges, self.cdf))

    def bias(self) -> np.ndarray:
        """Estimated bias ``g - f`` at the bin edges (slices)."""
        return (self.edges - self.cdf).astype(np.float32)

    def __call__(self, sub) -> np.ndarray:
        """Apply to fractional slice indices: ``floor(s) + map(s - floor(s))`` (float32)."""
        s = np.asarray(sub, np.float32)
        if self.is_identity:
            return s.copy()
        k = np.floor(s)
        g = s - k
        return (k + np.interp(g, self.edges, self.cdf).astype(np.float32)).astype(np.float32)


def even_slices(pos) -> bool:
    """Whether slice positions are equally spaced to 0.1 % (the phase is then the index's; a
    manifest's z rounded to 1 nm is uneven by ~1e-4 relative)."""
    d = np.diff(np.asarray(pos, np.float64))
    return bool(d.size > 0 and d[0] > 0 and np.allclose(d, d[0], rtol=1e-3, atol=0))


def _smooth_masked(a: np.ndarray, m: np.ndarray, sigma: float) -> np.ndarray:
    """Normalised (masked) Gaussian smoothing of ``a`` over the pixels ``m``."""
    mf = m.astype(np.float32)
    num = cv2.GaussianBlur(np.where(m, a, 0).astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    den = cv2.GaussianBlur(mf, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 1e-3, num / den, np.float32(np.nan)).astype(np.float32)


def offset_mapping(sub, valid, p: int, *, bins: int = PHASE_BINS, min_weight: float = MIN_WEIGHT) -> OffsetMapping:
    """The equalisation map of the fractional offsets of a sub-slice map (module docstring).

    Parameters
    ----------
    sub : (H, W) float array
        Fractional slice index of the fitted peaks (0-based, uniform slices).
    valid : (H, W) bool array
        Pixels whose fit exists and whose peak is not at an end slice.
    p : int
        Number of slices.
    """
    s = np.asarray(sub, np.float32)
    m = np.asarray(valid, bool) & np.isfinite(s)
    if s.ndim != 2 or min(s.shape) < 8 or p < 4 or not m.any():
        return OffsetMapping.identity(bins)
    ss = _smooth_masked(s, m, RESIDUAL_SMOOTH_PX)
    # the slope of a map smoothed over a wide window: the local slope of the estimates themselves
    # is (1 + b'(f)) times the true one and would select (or weigh) by phase
    gy, gx = np.gradient(_smooth_masked(s, m, SLOPE_SMOOTH_PX))
    slope = np.hypot(gx, gy)
    # and the slope at the small scale must be of the same order: the wide smoothing makes the
    # plateaus beside a height step look sloping, but they are flat at the small scale
    hy, hx = np.gradient(ss)
    fine = np.hypot(hx, hy)
    with np.errstate(invalid="ignore"):
        use = m & np.isfinite(slope) & (slope >= MIN_SLOPE) & (slope <= MAX_SLOPE) & \
            (fine >= SLOPE_AGREEMENT * slope) & (fine <= slope / SLOPE_AGREEMENT) & \
            (np.abs(s - ss) < MAX_RESIDUAL) & (s > 0.5) & (s < p - 1.5)
    if not use.any():
        return OffsetMapping.identity(bins)
    x = s[use].astype(np.float64)
    w = np.ones(x.size)
    total = float(x.size)
    nb = bins * (p - 1)
    hist = np.bincount(np.clip((x * bins).astype(np.int64), 0, nb - 1), weights=w, minlength=nb)
    # moving average over exactly one slice: bins + 1 taps, half weight at both ends
    ker = np.ones(bins + 1)
    ker[0] = ker[-1] = 0.5
    ker /= bins
    trend = np.convolve(hist, ker, mode="same")
    inside = np.zeros(nb, bool)
    inside[bins // 2: nb - bins // 2] = True  # the whole kernel lies over the histogram
    inside &= trend > 0
    covered = np.unique(np.arange(nb)[inside] // bins).size
    if total < min_weight or covered < MIN_SLICES:
        return OffsetMapping.identity(bins)
    phase = np.arange(nb) % bins
    # the density of the phase: the histogram relative to its trend, pooled by phase (ratio of sums)
    num = np.bincount(phase[inside], weights=hist[inside], minlength=bins)
    den = np.bincount(phase[inside], weights=trend[inside], minlength=bins)
    if (den <= 0).any():
        return OffsetMapping.identity(bins)
    dens = num / den
    dens = 0.5 * (dens + dens[::-1])  # b(1 - f) = -b(f): the density is even about 1/2
    # circular [1 2 1] / 4 smoothing over the phase: a regular pixel grid on a plane puts a whole
    # number of columns in each fine bin, a lumpiness that is not the estimator's
    dens = 0.25 * (np.roll(dens, 1) + 2 * dens + np.roll(dens, -1))
    dens = np.maximum(dens, 1e-3 * dens.mean())
    cdf = np.concatenate([[0.0], np.cumsum(dens)])
    cdf /= cdf[-1]
    edges = np.linspace(0.0, 1.0, bins + 1)
    cdf = 0.5 * (cdf + 1.0 - cdf[::-1])  # exactly odd about 1/2 (rounding)
    return OffsetMapping(edges, cdf, total)


EQUALISE_PASSES = 2
"""Passes of :func:`equalise_offsets`: the noise of the estimates smooths their phase density, so one
pass corrects a little less than the bias; the second pass takes most of the rest."""


def _compose(a: OffsetMapping, b: OffsetMapping) -> OffsetMapping:
    """``b(a(g))`` as one map on ``a``'s edges."""
    if b.is_identity:
        return a
    return OffsetMapping(a.edges, np.interp(a.cdf, b.edges, b.cdf), a.weight)


def equalise_offsets(sub, valid, p: int, *, passes: int | None = None, **kw) -> tuple[np.ndarray, OffsetMapping]:
    """``(corrected sub, map)``: :func:`offset_mapping` of ``sub`` applied to the ``valid`` pixels,
    re-estimated on the corrected map ``passes`` times (:data:`EQUALISE_PASSES`); the returned map is
    the composition of the passes."""
    s = np.asarray(sub, np.float32)
    valid = np.asarray(valid, bool)
    total = OffsetMapping.identity(kw.get("bins", PHASE_BINS))
    out = s
    for _ in range(EQUALISE_PASSES if passes is None else int(passes)):
        mp = offset_mapping(out, valid, p, **kw)
        if mp.is_identity:
            break
        total = _compose(total, mp) if not total.is_identity else mp
        out = np.where(valid, total(s), s).astype(np.float32)
    return out, total
