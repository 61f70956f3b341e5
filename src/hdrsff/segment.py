"""Specimen (foreground) segmentation from focus, depth and intensity cues.

Shape from focus measures a height at every pixel, but only the specimen's heights are wanted in
the mesh and the statistics: the stage, a V-block or a card behind the specimen is background.
:func:`segment_specimen` computes a boolean specimen mask from the focus volume (and optionally an
all-in-focus image); the depth map itself is never touched (it stays dense: the mask only says
which pixels to exclude downstream). The pipeline writes the mask to ``mask.png``
(``shared/spec/formats.md``); :func:`mask_statistics` summarises the depth on the specimen only.

Cues (``shared/spec/hdr.md`` section 4.3):

* **texture** (:func:`texture_mask`) -- ``F1 = ln(max_k FM_k)``, the log peak focus, and
  ``F2 = max_k FM_k / mean_k FM_k``, the peakedness. A textureless background has a low peak
  focus and a flat focus curve; Otsu's threshold on ``F1`` separates it, and the low class must
  have flat curves (median ``F2 <= 1.3``) for the cue to count.
* **support** (:func:`support_mask`) -- the position of the focus peak (the coarse depth
  ``argmax_k FM_k``, Nayar & Nakagawa 1994). A *textured* background (anodised V-block, printed
  card, mould compound: every specimen of :mod:`hdrsff.simulate`) has as much texture as the
  specimen, so ``F1`` cannot tell them apart; but it is the surface the specimen rests on: the
  lowest (by default) large, nearly planar part of the depth map. The specimen is what stands
  more than a slice clear of a plane fitted to it. This cue is an addition to the spec's list
  (still a focus cue: nothing but the volume is used).
* **intensity** (:func:`intensity_mask`) -- Otsu on the all-in-focus image, for dark-field or
  back-lit samples whose background is uniformly dark or bright (spec 4.3).
* optional **GrabCut** refinement (:func:`grabcut_refine`; Rother, Kolmogorov & Blake 2004) of
  the mask on the all-in-focus image (spec 4.3).

Every cue is *gated* by a bimodality test (:func:`otsu_split`, :func:`is_bimodal`): Otsu's
threshold always cuts a histogram in two, even when the whole field is specimen; a cue whose
histogram is not clearly bimodal is dropped (it votes "all specimen") instead of cutting the
specimen in half. The cues that pass are combined by logical AND and cleaned by morphology
(:func:`clean_mask`): elliptical open / close, hole filling except for holes that a cue saw as
background (:func:`fill_holes_without_evidence`), small components dropped.

A focus measure summed over a W x W window sees up to W/2 px beyond an edge, so the stronger
textured side of every edge claims a band of the other side. Both focus cues undo it (the
texture cue erodes by W/2; the support cue moves its edge by the amount a two-texture model
predicts, :func:`_bleed_correction`); ``window`` must be the window that made the volume.

Measured (``SML``, 9 x 9, IoU against :mod:`hdrsff.simulate`'s true mask, 384 x 512, 14
slices, mean of seeds 0-2, defaults, no GrabCut; ``python tests/test_segment.py`` prints the
table): plain auto-exposed frames: screw 0.985, dome 0.984, letter 0.74, chip 0.51; HDR
(true-response merge, FS-LTMO ``local`` tone map): screw 0.995, dome 0.996, letter 0.97,
chip 0.74. Known failures: the letter's dark, steep shoulder in single exposures (its depth
is the card's, and the bleed correction then erodes instead of dilating), and the chip's dark
mould compound, whose depth is noise in single exposures and still scattered over 2-4 slices
in HDR, so that the lead fingers 4 slices above it are not separable by depth alone.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

__all__ = [
    "METHODS",
    "SUPPORTS",
    "OtsuSplit",
    "focus_features",
    "otsu_split",
    "is_bimodal",
    "floor_mask",
    "texture_mask",
    "support_mask",
    "intensity_mask",
    "fill_holes_without_evidence",
    "clean_mask",
    "grabcut_refine",
    "segment_specimen",
    "mask_statistics",
    "mask_iou",
]

METHODS: tuple[str, ...] = ("auto", "focus", "depth", "intensity", "both", "all")
"""Cue combinations of :func:`segment_specimen`:

* ``"auto"`` (default): texture AND support -- everything the focus volume says;
* ``"focus"``: the texture cue (Otsu on ``F1``) alone, as in spec 4.3;
* ``"depth"``: the support cue alone;
* ``"intensity"``: Otsu on the image alone;
* ``"both"``: texture AND intensity;
* ``"all"``: texture AND support AND intensity.
"""

SUPPORTS: tuple[str, ...] = ("low", "high", "border")
"""Where the support (background) surface is in the depth map: at the lowest slice indices (the
default: slice index increasing with height, as in :mod:`hdrsff.simulate` and the manifest's
``z_um``), at the highest, or ``"border"``: the depth class that holds most of the image border."""

# defaults of the bimodality test (see is_bimodal)
MIN_SEPARATION = 3.0
MAX_DIP = 0.5
FLAT_F2 = 1.3


# ---------------------------------------------------------------------------------------------
# features and the bimodality test
# ---------------------------------------------------------------------------------------------
def _check_volume(volume) -> np.ndarray:
    v = np.asarray(volume)
    if v.ndim != 3 or v.shape[0] < 1 or v.shape[1] < 2 or v.shape[2] < 2:
        raise ValueError(f"volume must be a (P, H, W) focus volume, got shape {v.shape}")
    if not np.issubdtype(v.dtype, np.floating):
        v = v.astype(np.float32)
    return v


def focus_features(volume, eps_rel: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The per-pixel focus features of spec 4.3.

    Parameters
    ----------
    volume : (P, H, W) array
        Focus volume ``FM_k(y, x)`` (any non-negative focus measure, e.g. ``hdrsff.focus.focus_volume``).
    eps_rel : float
        ``F1`` is ``ln(max_k FM + eps)`` with ``eps = eps_rel * max(FM)`` (so that a saturated or
        perfectly flat pixel, FM = 0, gets a finite, very low value).

    Returns
    -------
    f1 : (H, W) float32
        ``ln(max_k FM_k + eps)``, the log peak focus.
    f2 : (H, W) float32
        ``max_k FM_k / mean_k FM_k`` (peakedness; 1 for a flat focus curve, up to P for one peak).
    peak : (H, W) intp
        ``argmax_k FM_k``, the coarse depth as a slice index (first maximum on ties).
    """
    return _features(_check_volume(volume), eps_rel)[:3]


def _features(v, eps_rel: float = 1e-6):
    """:func:`focus_features` of a checked volume, and ``max_k FM_k`` (its floor mask's input)."""
    from .focus.zaxis import argmax_z

    idx, vmax = argmax_z(v)  # np.argmax along the strided first axis is 3x slower
    vmax = vmax.astype(np.float32, copy=False)
    peak = idx.astype(np.intp) if not np.isnan(vmax).any() else np.argmax(v, axis=0)  # NaN: NumPy's rule
    vmean = v.mean(axis=0, dtype=np.float32)
    top = float(vmax.max()) if vmax.size else 0.0
    eps = np.float32(max(eps_rel * top, np.finfo(np.float32).tiny))
    f1 = np.log(np.maximum(vmax, 0.0) + eps).astype(np.float32)
    f2 = np.where(vmean > 0, vmax / np.maximum(vmean, eps), 1.0).astype(np.float32)
    return f1, f2, peak, vmax


@dataclass(frozen=True)
class OtsuSplit:
    """Otsu's split of a histogram and how bimodal it is.

    Attributes
    ----------
    threshold : the Otsu threshold (values ``> threshold`` are the high class).
    eta : Otsu's separability measure ``sigma_B^2 / sigma_T^2`` in [0, 1] (Otsu 1979): 2/pi = 0.64
        for a Gaussian, 0.75 for a uniform distribution, -> 1 for two well-separated modes.
    separation : Ashman's D of the two classes, ``sqrt(2) |mu_1 - mu_0| / sqrt(s_0^2 + s_1^2)``
        (Ashman, Bird & Zepf 1994), on the classes as cut: 2.65 for a Gaussian cut at its mean,
        3.46 for a uniform distribution; for an equal mixture of two unit Gaussians 3 / 4 / 6
        apart, 3.4 / 4.2 / 6.0 (measured).
    dip : the lowest bin of the (lightly smoothed) histogram between the two class modes, divided
        by the lower of the two modes: 1 when there is no valley (one mode, or a plateau), -> 0 for
        two modes with an empty valley (equal mixture of unit Gaussians 3 / 4 / 6 apart: 0.64 /
        0.27 / 0.02).
    low_fraction : fraction of the values in the low class.
    low_mean, high_mean, low_std, high_std : class means and standard deviations.
    """

    threshold: float
    eta: float
    separation: float
    dip: float
    low_fraction: float
    low_mean: float
    high_mean: float
    low_std: float
    high_std: float

    def as_dict(self) -> dict:
        return {k: float(v) for k, v in asdict(self).items()}


def _smooth_hist(h: np.ndarray, sigma_bins: float) -> np.ndarray:
    if sigma_bins <= 0:
        return h
    r = int(np.ceil(3 * sigma_bins))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_bins) ** 2)
    k /= k.sum()
    return np.convolve(np.pad(h, r, mode="constant"), k, mode="valid")


def otsu_split(values, nbins: int = 256, *, bins=None, smooth_bins: float = 1.0,
               clip_quantile: float = 0.0) -> OtsuSplit:
    """Otsu's threshold (Otsu 1979, IEEE TSMC 9(1):62) of ``values`` and bimodality statistics.

    The threshold maximises the between-class variance ``w0 w1 (mu1 - mu0)^2`` over the bins of a
    histogram and is the centre of the last bin of the low class, as in
    ``skimage.filters.threshold_otsu``; the high class is ``values > threshold``. The class
    statistics are then computed on the raw values.

    Parameters
    ----------
    values : array
        Any shape; non-finite values are ignored.
    nbins : int
        Histogram bins over ``[min, max]`` (ignored when ``bins`` is given).
    bins : array, optional
        Explicit bin edges (e.g. ``np.arange(P + 1) - 0.5`` for integer slice indices).
    smooth_bins : float
        Gaussian smoothing (in bins) of the histogram used for the ``dip`` statistic only.
    clip_quantile : float
        If > 0, values are clipped to the ``[q, 1 - q]`` quantiles first (robust to outliers).

    Returns
    -------
    :class:`OtsuSplit`
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        raise ValueError("otsu_split: no finite values")
    if clip_quantile > 0:
        lo, hi = np.quantile(x, [clip_quantile, 1.0 - clip_quantile])
        x = np.clip(x, lo, hi)
    if bins is None:
        lo, hi = float(x.min()), float(x.max())
        if not hi > lo:
            return OtsuSplit(lo, 0.0, 0.0, 1.0, 1.0, lo, lo, 0.0, 0.0)
        edges = np.linspace(lo, hi, int(nbins) + 1)
    else:
        edges = np.asarray(bins, dtype=np.float64)
    hist, edges = np.histogram(x, bins=edges)
    centres = 0.5 * (edges[:-1] + edges[1:])
    hist = hist.astype(np.float64)
    n = hist.sum()
    if n == 0 or np.count_nonzero(hist) < 2:
        m = float(x.mean())
        return OtsuSplit(m, 0.0, 0.0, 1.0, 1.0, m, m, 0.0, 0.0)
    p = hist / n
    w0 = np.cumsum(p)[:-1]                     # class 0 = bins 0..i
    m0 = np.cumsum(p * centres)[:-1]
    mt = float(np.sum(p * centres))
    w1 = 1.0 - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        sb = np.where((w0 > 0) & (w1 > 0), (mt * w0 - m0) ** 2 / (w0 * w1), -1.0)
    i = int(np.argmax(sb))
    thr = float(centres[i])
    lo_v, hi_v = x[x <= thr], x[x > thr]
    if lo_v.size == 0 or hi_v.size == 0:
        m = float(x.mean())
        return OtsuSplit(thr, 0.0, 0.0, 1.0, float(lo_v.size / x.size), m, m, 0.0, 0.0)
    mu0, mu1 = float(lo_v.mean()), float(hi_v.mean())
    s0, s1 = float(lo_v.std()), float(hi_v.std())
    var_t = float(x.var())
    w_lo = lo_v.size / x.size
    sb_raw = w_lo * (1.0 - w_lo) * (mu1 - mu0) ** 2
    eta = sb_raw / var_t if var_t > 0 else 0.0
    pooled = np.sqrt(s0 * s0 + s1 * s1)
    sep = float(np.sqrt(2.0) * abs(mu1 - mu0) / pooled) if pooled > 0 else float("inf")
    # dip: the valley between the two class modes of the smoothed histogram
    hs = _smooth_hist(hist, smooth_bins)
    a = int(np.argmax(hs[: i + 1]))
    b = i + 1 + int(np.argmax(hs[i + 1:]))
    lower_peak = min(hs[a], hs[b])
    valley = float(hs[a:b + 1].min())
    dip = valley / lower_peak if lower_peak > 0 else 1.0
    return OtsuSplit(thr, float(min(max(eta, 0.0), 1.0)), sep, float(dip), float(w_lo), mu0, mu1, s0, s1)


def is_bimodal(split: OtsuSplit, *, min_separation: float = MIN_SEPARATION, max_dip: float = MAX_DIP,
               min_fraction: float = 0.01) -> bool:
    """Whether Otsu's split is a real two-class split.

    True when the two classes are separated by at least ``min_separation`` (Ashman's D; a single
    Gaussian cut in half gives 2.65, so the default 3.0 rejects it), the histogram has a valley
    between the two modes no higher than ``max_dip`` times the lower mode (a uniform or
    single-mode histogram has ``dip`` ~ 1: this rejects the uniform distribution, D = 3.46), and
    each class holds at least ``min_fraction`` of the values. With the defaults, an equal mixture
    of two unit Gaussians passes from about 3.5 sigma apart.
    """
    return (split.separation >= min_separation and split.dip <= max_dip
            and min_fraction <= split.low_fraction <= 1.0 - min_fraction)


# ---------------------------------------------------------------------------------------------
# cues
# ---------------------------------------------------------------------------------------------
def _median(img: np.ndarray, k: int) -> np.ndarray:
    if k <= 1:
        return img
    if img.dtype == np.uint8 or (k <= 5 and img.dtype == np.float32):
        return cv2.medianBlur(img, k)
    from scipy import ndimage  # only for float medians wider than 5 px (cv2.medianBlur's limit)

    return ndimage.median_filter(img, size=k, mode="nearest")


def floor_mask(volume_max, floor_rel: float = 1e-3) -> np.ndarray:
    """Pixels without focus information: ``max_k FM <= floor_rel * P99(max_k FM)``.

    A region that is clipped (saturated) or flat in every slice has a zero focus measure: it is
    neither specimen nor background evidence. Such pixels are left out of the texture histogram
    and are decided by their surroundings (hole filling, :func:`fill_holes_without_evidence`).
    """
    vm = np.asarray(volume_max, np.float32)
    ref = float(np.quantile(vm, 0.99)) if vm.size else 0.0
    return vm <= np.float32(floor_rel * ref)


def texture_mask(f1, f2=None, *, floor=None, smooth: int = 5, window: int = 0, flat_f2: float = FLAT_F2,
                 min_separation: float = MIN_SEPARATION, max_dip: float = MAX_DIP, min_fraction: float = 0.01):
    """The texture cue: Otsu on the log peak focus ``F1`` (spec 4.3).

    ``F1`` is median-filtered (``smooth`` x ``smooth``); the pixels in ``floor`` (no focus
    information: clipped, or flat without noise) are left out of the histogram (they would be a
    far outlier class that captures Otsu's split) and put in the low class. The histogram spans
    the 0.5 % .. 99.5 % quantiles of the others. The cue is used when the split is bimodal
    (:func:`is_bimodal`) *and* the low class has flat focus curves, median ``F2 <= flat_f2``
    (when ``f2`` is given): spec 4.3 characterises a textureless background by both a low peak
    focus and a flat profile. A low-``F1`` class whose focus curves are peaked is a darker or less
    textured *surface* (a steel flank, a printed card) whose depth is measurable, not a
    textureless background; a low class made mostly of floor pixels is clipped highlights. The
    flatness test assumes sensor noise: a noiseless render's faint defocus halo has peaked curves.

    A ``window`` x ``window`` focus measure sees texture up to ``window // 2`` px beyond the edge
    of a textured region, so the high class extends that far into a textureless background; the
    mask is eroded by ``window // 2`` px (elliptical kernel) to undo it (0: no erosion).

    Returns ``(mask, background_evidence, split, used)``: ``mask`` is ``F1 > threshold`` (eroded)
    when used, else all True; ``background_evidence`` the low-class pixels that are not floor
    (all False when unused).
    """
    f = _median(np.ascontiguousarray(f1, dtype=np.float32), smooth)
    shape = f.shape
    fl = np.zeros(shape, bool) if floor is None else np.asarray(floor, bool)
    none = np.zeros(shape, bool)
    if np.count_nonzero(~fl) < 16:
        return np.ones(shape, bool), none, None, False
    split = otsu_split(f[~fl], 128, clip_quantile=0.005)
    used = is_bimodal(split, min_separation=min_separation, max_dip=max_dip, min_fraction=min_fraction)
    low = (f <= split.threshold) | fl
    if used and fl.any():
        # a low class made mostly of floor pixels is clipped highlights or a noiseless render
        used = np.count_nonzero(fl) <= 0.5 * np.count_nonzero(low)
    if used and f2 is not None:
        f2s = _median(np.ascontiguousarray(f2, dtype=np.float32), smooth)
        used = bool(low.any()) and float(np.median(f2s[low])) <= flat_f2
    if not used:
        return np.ones(shape, bool), none, split, False
    mask = ~low
    r = int(window) // 2
    if r > 0:
        mask = cv2.erode(mask.astype(np.uint8), _disk(r), borderType=cv2.BORDER_REPLICATE).astype(bool)
    return mask, low & ~fl, split, True


def _fit_plane(yy, xx, d):
    """Least-squares plane ``d = c0 + c1 x + c2 y`` (float64; a 3-column design matrix)."""
    A = np.stack([np.ones_like(xx), xx, yy], axis=1)
    coef, *_ = np.linalg.lstsq(A, d, rcond=None)
    return coef


def _robust_sigma(r: np.ndarray) -> float:
    """1.4826 x the median absolute deviation (the standard deviation for Gaussian data)."""
    if r.size == 0:
        return 0.0
    return 1.4826 * float(np.median(np.abs(r - np.median(r))))


def _bleed_correction(mask: np.ndarray, log_amp: np.ndarray, window: int) -> tuple[np.ndarray, int]:
    """Undo the focus window's bleed across the outline of ``mask`` (a cleaned, depth-classified
    specimen mask: interior holes would bias the rings).

    A ``window`` x ``window`` sum of the modified Laplacian (whose 3-tap kernel adds a pixel on
    each side: footprint ``window + 2``) at a pixel ``d`` px from the edge of a region, on the side
    whose focus measure is weaker (``w``), sums a fraction ``((window + 2)/2 - d)/(window + 2)``
    of the stronger side (``S``); its focus curve peaks at the stronger side's depth when that
    fraction times ``S`` exceeds the rest times ``w``, i.e. up to
    ``d = (window + 2) (1/2 - w / (S + w))`` px beyond the edge. ``S`` and ``w`` are the median
    focus-curve amplitudes ``max_k FM - min_k FM`` (the texture's share of the peak, above the
    noise floor; ``log_amp`` is their log) on each side, in the ring ``window/2 .. window`` px
    from the edge (just beyond the bleed, still close to the edge); the mask is eroded by ``d``
    when the specimen is the stronger side and dilated by ``d`` otherwise. On a straight edge
    between textures of contrast ratio 5 (noise 0.01) the bleed is 5 px and the model says 3.6:
    it under-corrects by about a pixel (``tests/test_segment.py`` checks the corrected edge to
    2 px), never over-corrects there.
    A global correction: one shift for the whole outline. It is wrong where the specimen's edge
    is a third, darker zone (the shaded shoulder of an embossed letter: the ring inside is the
    bright top, but the bleed at the edge goes inwards).
    Returns the corrected mask and the signed shift (px, negative = eroded).
    """
    if window <= 1 or mask.all() or not mask.any():
        return mask, 0
    u = mask.astype(np.uint8)
    din = cv2.distanceTransform(u, cv2.DIST_L2, 3)
    dout = cv2.distanceTransform(1 - u, cv2.DIST_L2, 3)
    half = window // 2
    ring_in = (din > half) & (din <= window)
    ring_out = (dout > half) & (dout <= window)
    if np.count_nonzero(ring_in) < 16 or np.count_nonzero(ring_out) < 16:
        return mask, 0
    diff = float(np.median(log_amp[ring_in])) - float(np.median(log_amp[ring_out]))
    # w / (S + w) = 1 / (1 + exp|ln S - ln w|), in the log domain (no overflow)
    frac = 1.0 / (1.0 + np.exp(min(abs(diff), 50.0)))
    d = int(round((window + 2) * (0.5 - frac)))
    if d <= 0:
        return mask, 0
    k = _disk(d)
    if diff > 0:
        return cv2.erode(u, k, borderType=cv2.BORDER_REPLICATE).astype(bool), -d
    return cv2.dilate(u, k, borderType=cv2.BORDER_REPLICATE).astype(bool), d


def support_mask(peak, f2=None, *, valid=None, support: str = "low", smooth: int = 5,
                 margin_slices: float = 1.0, k_sigma: float = 3.0, tilt: bool = True,
                 reliable_quantile: float = 0.2, min_separation: float = MIN_SEPARATION,
                 max_dip: float = MAX_DIP, min_fraction: float = 0.01, max_samples: int = 200_000):
    """The support cue: the specimen is what stands clear of the surface it rests on.

    1. ``d`` = the coarse depth ``peak`` (slice index), median-filtered ``smooth`` x ``smooth``.
       The statistics use the ``valid`` pixels (default all) whose focus curve is peaked:
       ``f2`` (median-filtered) above its ``reliable_quantile`` quantile over ``valid``.
    2. Otsu on ``d`` (one bin per slice). The cue is used only when the split is bimodal
       (:func:`is_bimodal`). The support is the low class (``support="low"``), the high class
       (``"high"``) or the class that holds most of the image border (``"border"``).
    3. A plane ``d = c0 + c1 x + c2 y`` is fitted by least squares to the pixels of the support
       class within the band of step 4 of it, three times, starting from the constant plane at
       the class's lowest (highest for ``"high"``) depth level that holds at least 10 % as many
       pixels as its most populated level, so that a tilted card is one support
       (``tilt=False``: a constant, the inliers' median).
    4. Specimen = pixels more than ``t = max(margin_slices, k_sigma * s)`` slices above (below for
       ``"high"``) the plane, ``s`` = 1.4826 MAD of the inliers' residuals.

    The focus window's bleed across the outline is not corrected here: :func:`segment_specimen`
    does it on the cleaned mask (:func:`_bleed_correction`).

    Returns ``(mask, background_evidence, split, used)``; the evidence is the reliable pixels
    within ``t`` of the plane.
    """
    if support not in SUPPORTS:
        raise ValueError(f"support must be one of {SUPPORTS}, got {support!r}")
    pk = np.asarray(peak)
    H, W = pk.shape
    P = int(pk.max()) + 1 if pk.size else 1
    if P <= 256:
        d = _median(pk.astype(np.uint8), smooth).astype(np.float32)
    else:
        d = _median(pk.astype(np.float32), smooth)
    sel = np.ones((H, W), bool) if valid is None else np.asarray(valid, bool).copy()
    if f2 is not None and sel.any() and reliable_quantile > 0:
        f2s = _median(np.ascontiguousarray(f2, dtype=np.float32), smooth)
        sel &= f2s > np.quantile(f2s[sel], reliable_quantile)
    none = np.zeros((H, W), bool)
    if np.count_nonzero(sel) < 16:
        return np.ones((H, W), bool), none, None, False
    split = otsu_split(d[sel], bins=np.arange(P + 1) - 0.5, smooth_bins=0.0)
    used = is_bimodal(split, min_separation=min_separation, max_dip=max_dip, min_fraction=min_fraction)
    if not used:
        return np.ones((H, W), bool), none, split, False
    cut = split.threshold + 0.5                       # integer depths: low class is d < cut
    side = support
    if side == "border":
        border = np.concatenate([d[0], d[-1], d[:, 0], d[:, -1]])
        side = "low" if np.mean(border < cut) >= 0.5 else "high"
    sign = np.float32(1.0 if side == "low" else -1.0)
    yy, xx = np.nonzero(sel & ((d < cut) if side == "low" else (d >= cut)))
    if yy.size > max_samples:
        idx = np.linspace(0, yy.size - 1, max_samples).astype(np.intp)
        yy, xx = yy[idx], xx[idx]
    scale = float(max(H, W))
    ds = d[yy, xx].astype(np.float64)
    yf = (yy - (H - 1) / 2.0) / scale
    xf = (xx - (W - 1) / 2.0) / scale
    # start from the support class's outermost well-populated depth level (lowest for "low"):
    # not its median nor its mode, which a low step of the specimen (a chip's lead fingers, on a
    # mould whose depth is noisy) can hold
    levels = np.rint(ds).astype(np.intp)
    lo_level = int(levels.min())
    counts = np.bincount(levels - lo_level)
    populated = np.nonzero(counts >= 0.1 * counts.max())[0]         # never empty
    mode = float(lo_level + (populated[0] if side == "low" else populated[-1]))
    coef = np.array([mode, 0.0, 0.0])
    thr = max(float(margin_slices), 1.0)
    for _ in range(3):
        r = ds - (coef[0] + coef[1] * xf + coef[2] * yf)
        inl = np.abs(r) <= thr
        if np.count_nonzero(inl) < 3:
            break
        coef = _fit_plane(yf[inl], xf[inl], ds[inl]) if tilt else np.array([float(np.median(ds[inl])), 0.0, 0.0])
        r = ds - (coef[0] + coef[1] * xf + coef[2] * yf)
        thr = max(float(margin_slices), k_sigma * _robust_sigma(r[np.abs(r) <= thr]))
    Yf = ((np.arange(H, dtype=np.float32) - (H - 1) / 2.0) / scale)[:, None]
    Xf = ((np.arange(W, dtype=np.float32) - (W - 1) / 2.0) / scale)[None, :]
    height = sign * (d - (np.float32(coef[0]) + np.float32(coef[1]) * Xf + np.float32(coef[2]) * Yf))
    mask = height > np.float32(thr)
    evidence = sel & (np.abs(height) <= np.float32(thr))
    return mask, evidence, split, True


def _grey(image) -> np.ndarray:
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[..., 0]
        else:
            img = img[..., :3] @ np.array([0.299, 0.587, 0.114], np.float32)
    if img.ndim != 2:
        raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {np.shape(image)}")
    return img


def intensity_mask(image, *, f1=None, polarity: str = "auto", smooth: int = 5,
                   min_separation: float = MIN_SEPARATION, max_dip: float = MAX_DIP, min_fraction: float = 0.01):
    """The intensity cue: Otsu on the (all-in-focus, tone-mapped) image (spec 4.3).

    The image (luminance for colour, Rec. 601 weights) is median-filtered ``smooth`` x ``smooth``;
    the histogram spans its 0.1 % .. 99.9 % quantiles. ``polarity`` says which class is the
    specimen: ``"bright"`` (dark-field: dark background), ``"dark"`` (back-lit: bright
    background) or ``"auto"``: the class with the higher mean ``f1`` (more texture) when ``f1`` is
    given, else the class that holds less of the image border.

    Returns ``(mask, background_evidence, split, used)``. The evidence is always empty: a dark
    flank of a bright specimen looks like a dark background, so intensity alone never keeps a
    hole open (see :func:`fill_holes_without_evidence`).
    """
    if polarity not in ("auto", "bright", "dark"):
        raise ValueError(f"polarity must be 'auto', 'bright' or 'dark', got {polarity!r}")
    g = _median(np.ascontiguousarray(_grey(image)), smooth)
    split = otsu_split(g, 256, clip_quantile=0.001)
    used = is_bimodal(split, min_separation=min_separation, max_dip=max_dip, min_fraction=min_fraction)
    if not used:
        return np.ones(g.shape, bool), np.zeros(g.shape, bool), split, False
    bright = g > split.threshold
    if polarity == "auto":
        if f1 is not None:
            f = np.asarray(f1, np.float32)
            polarity = "bright" if f[bright].mean() >= f[~bright].mean() else "dark"
        else:
            border = np.concatenate([bright[0], bright[-1], bright[:, 0], bright[:, -1]])
            polarity = "dark" if border.mean() >= 0.5 else "bright"
    fg = bright if polarity == "bright" else ~bright
    return fg, np.zeros(g.shape, bool), split, True


# ---------------------------------------------------------------------------------------------
# morphology and GrabCut
# ---------------------------------------------------------------------------------------------
def _disk(radius: int) -> np.ndarray:
    r = int(radius)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def fill_holes_without_evidence(mask, evidence=None, max_evidence: float = 0.5, min_area: int = 0) -> np.ndarray:
    """Fill the holes of ``mask`` unless they are known background.

    A hole is a connected (4-connected) region of ``~mask`` that does not touch the image border
    (``scipy.ndimage.binary_fill_holes``'s definition). It is filled unless more than
    ``max_evidence`` of its pixels are in ``evidence`` (pixels that a cue positively identified as
    background, e.g. reliable depth on the support plane) and it has at least ``min_area`` pixels
    (smaller holes are always filled: a few stray depths on a dark flank are not a hole).
    Saturated highlights and dark, noisy flanks (no focus information) are filled; the counter
    of a letter "d", whose card is in focus on the support plane, is kept. ``evidence=None``
    fills every hole.
    """
    m = np.asarray(mask, bool)
    # the 4-connected components of ~mask (OpenCV; label 0 is the mask itself), and which touch the border
    n, lab = cv2.connectedComponents((~m).astype(np.uint8), connectivity=4, ltype=cv2.CV_32S)
    hole = np.ones(n, bool)
    hole[0] = False
    for edge in (lab[0], lab[-1], lab[:, 0], lab[:, -1]):
        hole[edge] = False
    if evidence is None:
        return m | hole[lab]
    if not hole.any():
        return m.copy()
    ev = np.asarray(evidence, bool)
    area = np.bincount(lab.ravel(), minlength=n).astype(np.float64)
    known = np.bincount(lab.ravel(), weights=ev.ravel().astype(np.float64), minlength=n)
    fill = hole & ((known <= max_evidence * np.maximum(area, 1.0)) | (area < min_area))
    return m | fill[lab]


def clean_mask(mask, *, open_radius: int = 2, close_radius: int = 4, fill_holes: bool = True,
               evidence=None, min_fraction: float = 0.01, keep_largest: bool = False) -> np.ndarray:
    """Morphological clean-up of a binary mask (spec 4.3).

    1. opening with an elliptical kernel (``cv2.MORPH_ELLIPSE``) of radius ``open_radius`` px
       (removes specks and thin spurs), then closing with radius ``close_radius`` px (bridges
       cracks and dark seams); the image is padded by replication so the border does not erode;
    2. hole filling (:func:`fill_holes_without_evidence` with ``evidence``; every hole when
       ``evidence`` is None; holes smaller than ``min_fraction`` of the image are always filled);
    3. connected components (8-connected) smaller than ``min_fraction`` of the image are dropped;
       with ``keep_largest`` only the largest remains.
    """
    m = np.asarray(mask, bool)
    H, W = m.shape
    u = m.astype(np.uint8)
    pad = int(max(open_radius, close_radius, 0))
    if pad > 0:
        up = cv2.copyMakeBorder(u, pad, pad, pad, pad, cv2.BORDER_REPLICATE)
        if open_radius > 0:
            up = cv2.morphologyEx(up, cv2.MORPH_OPEN, _disk(open_radius), borderType=cv2.BORDER_REPLICATE)
        if close_radius > 0:
            up = cv2.morphologyEx(up, cv2.MORPH_CLOSE, _disk(close_radius), borderType=cv2.BORDER_REPLICATE)
        u = up[pad:pad + H, pad:pad + W]
    m = u.astype(bool)
    if fill_holes:
        m = fill_holes_without_evidence(m, evidence, min_area=int(np.ceil(min_fraction * H * W)))
    if m.any() and (min_fraction > 0 or keep_largest):
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
        areas = stats[1:, cv2.CC_STAT_AREA]
        keep = np.zeros(n, bool)
        if keep_largest:
            keep[1 + int(np.argmax(areas))] = True
        else:
            keep[1:] = areas >= min_fraction * H * W
        m = keep[lab]
    return m


def _to_bgr8(image) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(np.rint(np.asarray(img, np.float32) * 255.0), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    elif img.ndim == 3 and img.shape[2] >= 3:
        img = img[..., 2::-1]  # RGB -> BGR, OpenCV's channel order
    else:
        raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {img.shape}")
    return np.ascontiguousarray(img)


def grabcut_refine(mask, image, *, iterations: int = 5, band: int = 6, seed: int = 0) -> np.ndarray:
    """Refine a mask with GrabCut (Rother, Kolmogorov & Blake 2004; ``cv2.grabCut``; spec 4.3).

    The initial labels come from ``mask``: the foreground eroded by ``band`` px is sure foreground
    (``GC_FGD``), the background eroded by ``band`` px is sure background (``GC_BGD``), and the
    band in between is probable foreground / background as ``mask`` says (spec 4.3: "eroded
    foreground is GC_FGD; the dilated complement is GC_BGD; the band in between is PR").
    GrabCut then runs ``iterations`` times with ``GC_INIT_WITH_MASK`` on the 8-bit, 3-channel
    version of ``image`` (floats in [0, 1] are scaled by 255 and rounded; grey is repeated
    into three channels). Only the band can change, so the result stays within ``band`` px of
    ``mask``. A mask that is all True or all False is returned unchanged. The GMM initialisation
    (k-means) uses OpenCV's global RNG, seeded with ``seed`` for reproducibility.
    """
    m = np.asarray(mask, bool)
    if m.all() or not m.any():
        return m.copy()
    img = _to_bgr8(image)
    if img.shape[:2] != m.shape:
        raise ValueError(f"image shape {img.shape[:2]} does not match mask shape {m.shape}")
    k = _disk(band)
    u = m.astype(np.uint8)
    sure_fg = cv2.erode(u, k, borderType=cv2.BORDER_REPLICATE).astype(bool)
    sure_bg = cv2.erode(1 - u, k, borderType=cv2.BORDER_REPLICATE).astype(bool)
    gc = np.where(m, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
    gc[sure_fg] = cv2.GC_FGD
    gc[sure_bg] = cv2.GC_BGD
    if not (gc == cv2.GC_FGD).any() or not (gc == cv2.GC_BGD).any():
        return m.copy()
    bgd = np.zeros((1, 65), np.float64)
    fgd = np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(int(seed))
    try:
        cv2.grabCut(img, gc, None, bgd, fgd, int(iterations), cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return m.copy()
    return (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)


# ---------------------------------------------------------------------------------------------
# the segmentation
# ---------------------------------------------------------------------------------------------
def segment_specimen(volume, *, image=None, method: str = "auto", grabcut: bool = False,
                     min_fraction: float = 0.01, open_radius: int = 2, close_radius: int = 4,
                     keep_largest: bool = False, fill_holes: bool = True, support: str = "low",
                     margin_slices: float = 1.0, polarity: str = "auto", smooth: int = 5,
                     window: int = 9, min_separation: float = MIN_SEPARATION, max_dip: float = MAX_DIP,
                     flat_f2: float = FLAT_F2, grabcut_iterations: int = 5, grabcut_band: int = 6,
                     return_info: bool = False):
    """Boolean specimen mask from a focus volume (and optionally an all-in-focus image).

    Parameters
    ----------
    volume : (P, H, W) array
        Focus volume (e.g. ``hdrsff.focus.focus_volume(grey_stack, "SML", 9)``), slices in
        increasing z. Only read.
    image : (H, W) or (H, W, 3) float array in [0, 1], optional
        All-in-focus (tone-mapped) image: needed by the intensity cue and by GrabCut.
    method : str
        One of :data:`METHODS` (default ``"auto"``: texture AND support).
    grabcut : bool
        Refine the mask with :func:`grabcut_refine` on ``image``.
    min_fraction : float
        Components smaller than this fraction of the image are dropped, and each cue's two classes
        must hold at least this fraction. When nothing is left the mask is all True (nothing is
        excluded, rather than everything).
    open_radius, close_radius : int
        Radii (px) of the elliptical opening and closing (:func:`clean_mask`).
    keep_largest : bool
        Keep only the largest connected component (a single specimen).
    fill_holes : bool
        Fill the holes of the mask that no cue identified as background
        (:func:`fill_holes_without_evidence`).
    support : {"low", "high", "border"}
        Where the background surface is in the depth (:func:`support_mask`).
    margin_slices : float
        The specimen must stand at least this many slices clear of the support plane.
    polarity : {"auto", "bright", "dark"}
        Which intensity class is the specimen (:func:`intensity_mask`).
    smooth : int
        Median filter side (px) applied to each cue before thresholding.
    window : int
        Side (px) of the focus-measure window that made ``volume`` (9 for ``"SML", 9``). The
        window's bleed across the outline is undone: the texture cue's mask is eroded by
        ``window // 2`` px (:func:`texture_mask`); a mask from the support cue (texture cue
        unused) is eroded or dilated, after the clean-up, by the shift that
        :func:`_bleed_correction` predicts. 0: no correction.
    min_separation, max_dip, flat_f2 : float
        The bimodality test (:func:`is_bimodal`) and the flatness test of the texture cue
        (:func:`texture_mask`).
    grabcut_iterations, grabcut_band : int
        GrabCut iterations and the width (px) of the uncertain band around the mask's edge.
    return_info : bool
        Also return a dict: per cue whether it was used and its Otsu split statistics, and the
        final specimen fraction.

    Returns
    -------
    mask : (H, W) bool
        True on the specimen; ``(mask, info)`` when ``return_info``.

    Notes
    -----
    Spec ``shared/spec/hdr.md`` section 4.3 (focus-based mask: ``F1``, ``F2``, Otsu on ``F1``,
    open / close, fill holes, largest component; intensity-based mask; GrabCut refinement).
    Deviations, each for a measured failure: the bimodality gate (an all-specimen field would be
    cut in half); the flatness test of the texture cue and the support cue (the simulator's
    backgrounds are textured); the window-bleed correction of the outline (4 px of a 9 x 9
    window cost the screw 0.04 of IoU); holes with background evidence are kept (the counter of
    a letter); keeping only the largest component is optional and off by default (a chip's lead
    fingers are separate components). Order: cues, AND, :func:`clean_mask`, bleed correction,
    optional GrabCut (then holes filled again, small components dropped).

    ``info`` (``return_info``) holds, per cue, ``used`` and the :class:`OtsuSplit` fields, the
    ``edge_shift_px`` of the bleed correction (negative: eroded) when it ran, and ``fraction``.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    v = _check_volume(volume)
    _, H, W = v.shape
    f1, f2, peak, vmax = _features(v)
    floor = floor_mask(vmax)
    need_image = method in ("intensity", "both", "all") or grabcut
    if need_image and image is None:
        raise ValueError(f"method={method!r}{' with grabcut' if grabcut else ''} needs the image")
    if image is not None and np.shape(image)[:2] != (H, W):
        raise ValueError(f"image shape {np.shape(image)[:2]} does not match the volume's {(H, W)}")
    gate = dict(min_separation=min_separation, max_dip=max_dip, min_fraction=min_fraction)
    info: dict = {"method": method, "cues": {}}
    mask = np.ones((H, W), bool)
    evidence = np.zeros((H, W), bool)

    def record(name, used, split):
        info["cues"][name] = {"used": bool(used), **({} if split is None else split.as_dict())}

    textured = None
    if method in ("auto", "focus", "both", "all"):
        tex, ev, split, used = texture_mask(f1, f2, floor=floor, smooth=smooth, window=window, flat_f2=flat_f2,
                                            **gate)
        record("texture", used, split)
        mask &= tex
        evidence |= ev
        textured = tex if used else None
    if method in ("auto", "depth", "all"):
        valid = ~floor if textured is None else (textured & ~floor)
        sup, ev, split, used = support_mask(peak, f2, valid=valid, support=support, smooth=smooth,
                                            margin_slices=margin_slices, **gate)
        record("support", used, split)
        mask &= sup
        evidence |= ev
    if method in ("intensity", "both", "all"):
        inten, ev, split, used = intensity_mask(image, f1=f1, polarity=polarity, smooth=smooth, **gate)
        record("intensity", used, split)
        mask &= inten
        evidence |= ev
    mask = clean_mask(mask, open_radius=open_radius, close_radius=close_radius, fill_holes=fill_holes,
                      evidence=evidence, min_fraction=min_fraction, keep_largest=keep_largest)
    cues = info["cues"]
    if cues.get("support", {}).get("used") and not cues.get("texture", {}).get("used") and window > 1:
        # the texture cue's edge is already corrected (eroded) in texture_mask
        vmax = v.max(axis=0)
        amp = np.maximum(vmax - v.min(axis=0), np.float32(1e-6) * max(float(vmax.max()), 1e-30))
        mask, shift = _bleed_correction(mask, np.log(amp), int(window))
        info["edge_shift_px"] = int(shift)
    if grabcut and mask.any() and not mask.all():
        mask = grabcut_refine(mask, image, iterations=grabcut_iterations, band=grabcut_band)
        mask = clean_mask(mask, open_radius=0, close_radius=0, fill_holes=fill_holes, evidence=evidence,
                          min_fraction=min_fraction, keep_largest=keep_largest)
    if not mask.any():
        mask = np.ones((H, W), bool)
        info["fallback"] = "empty mask: all True"
    info["fraction"] = float(mask.mean())
    return (mask, info) if return_info else mask


# ---------------------------------------------------------------------------------------------
# statistics
# ---------------------------------------------------------------------------------------------
def mask_iou(a, b) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    a = np.asarray(a, bool)
    b = np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"mask shapes differ: {a.shape} vs {b.shape}")
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else float(np.count_nonzero(a & b) / union)


def mask_statistics(mask, depth) -> dict:
    """Foreground fraction and depth statistics on the specimen only.

    Parameters
    ----------
    mask : (H, W) bool
        Specimen mask.
    depth : (H, W) float
        Depth (height) map in micrometres; it is only read. Non-finite values are ignored.

    Returns
    -------
    dict with ``fraction`` (specimen pixels / all pixels), ``n_pixels``, and, over the finite
    specimen depths, ``depth_min``, ``depth_max``, ``depth_mean``, ``depth_median``, ``depth_std``,
    ``depth_p01``, ``depth_p99`` (µm) and ``relief`` (p99 - p01, µm); the depth entries are None
    when the mask is empty. Reductions are in float64.
    """
    m = np.asarray(mask, bool)
    d = np.asarray(depth)
    if m.shape != d.shape:
        raise ValueError(f"mask shape {m.shape} does not match depth shape {d.shape}")
    vals = d[m].astype(np.float64)
    vals = vals[np.isfinite(vals)]
    out = {"fraction": float(m.mean()) if m.size else 0.0, "n_pixels": int(np.count_nonzero(m))}
    keys = ("depth_min", "depth_max", "depth_mean", "depth_median", "depth_std", "depth_p01", "depth_p99", "relief")
    if vals.size == 0:
        out.update({k: None for k in keys})
        return out
    p01, p50, p99 = np.percentile(vals, [1.0, 50.0, 99.0])
    out.update(depth_min=float(vals.min()), depth_max=float(vals.max()), depth_mean=float(vals.mean()),
               depth_median=float(p50), depth_std=float(vals.std()), depth_p01=float(p01), depth_p99=float(p99),
               relief=float(p99 - p01))
    return out
