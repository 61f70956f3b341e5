"""Local tone-mapping operators of the paper's Table 2, as the HDR Toolbox (HT) implements them.

Registered operators (``shared/spec/hdr.md`` section 2.2; all ``kind="frame"``: statistics are
taken per slice, as HT does per image; all map luminance and return *linear* luminance, so the
dispatcher :func:`hdrsff.tonemap.tonemap_stack` puts colour back (HT ``ChangeLuminance``) and
gamma-encodes with 2.2 (HT ``GammaTMO``, spec section 2.1)):

* ``ashikhmin`` -- :func:`ashikhmin_tonemap`, Ashikhmin (EGSR 2002), HT ``Tmo/AshikhminTMO.m``
  with ``Tmo/util/AshikhminFiltering.m`` and ``Tmo/util/TVI_Ashikhmin.m``.  It expects absolute
  luminance (cd/m^2): it is registered ``absolute=True``, and ``tonemap_stack`` multiplies the
  relative radiance by ``radiance_scale`` (cd/m^2 per unit) before calling it (warning when the
  scale is not given).  Record the scale used with the results.
* ``durand`` -- :func:`durand_tonemap`, Durand & Dorsey (SIGGRAPH 2002), HT ``Tmo/DurandTMO.m``
  with ``util/BilateralSeparation.m``.
* ``krawczyk`` -- :func:`krawczyk_tonemap`, Krawczyk, Myszkowski & Seidel (EG 2005, lightness
  anchoring), HT ``Tmo/KrawczykTMO.m`` with ``Tmo/util/KrawczykKMeans.m``,
  ``KrawczykImagePartition.m``, ``KrawczykMaxDistance.m``, ``KrawczykPNorm.m``.
* ``reinhard-bilateral`` -- :func:`reinhard_bilateral_tonemap`, Reinhard et al. (2002) with a
  bilateral adaptation luminance, HT-old ``Tmo/ReinhardBilTMO.m``.

Shared pieces: :func:`bilateral_filter` (a bilateral grid, Paris & Durand 2006 / Chen et al.
2007, the structure of HT ``util/bilateralFilter.m``; ``cv2.bilateralFilter`` is far too slow at
the spatial sigmas used here, ``cv2.ximgproc`` is not in opencv-python-headless), HT's
``MaxQuart`` quantile (:func:`max_quart`), ``logMean`` (:func:`log_mean`) and the Reinhard key /
white-point estimates (these from :mod:`hdrsff.tonemap._ht`, shared with :mod:`.global_ops`),
Ashikhmin's TVI (:func:`tvi_ashikhmin`).

OpenCV's Durand (``cv2.xphoto.createTonemapDurand``) needs opencv-contrib, which is not
installed, so there is no OpenCV cross-check for ``durand``; none of these four operators has a
colour-hdri counterpart (spec section 3.5).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ._ht import log_mean, max_quart
from ._ht import reinhard_alpha as _reinhard_alpha
from ._ht import reinhard_white_point as _reinhard_white
from ._ht import stat_values
from .registry import register

__all__ = [
    "bilateral_filter", "max_quart", "log_mean", "tvi_ashikhmin", "ashikhmin_adaptation",
    "ashikhmin_tonemap", "durand_decompose", "durand_tonemap", "KrawczykFrameworks",
    "krawczyk_frameworks", "krawczyk_tonemap", "reinhard_bilateral_tonemap",
]


# --------------------------------------------------------------------------------------------
# Small shared helpers
# --------------------------------------------------------------------------------------------
def _as_frame(lum, name: str) -> np.ndarray:
    a = np.asarray(lum, dtype=np.float32)
    if a.ndim != 2:
        raise ValueError(f"{name} maps one (H, W) luminance frame, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: luminance contains NaN or infinite values")
    return np.maximum(a, 0) if (a < 0).any() else a


def _safe_ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """``num / den`` with 0 where ``den`` is 0 (HT ``RemoveSpecials`` sets NaN/Inf to 0)."""
    out = np.zeros(np.broadcast_shapes(num.shape, den.shape), np.float32)
    np.divide(num, den, out=out, where=den > 0)
    return out


# --------------------------------------------------------------------------------------------
# Bilateral filter (bilateral grid)
# --------------------------------------------------------------------------------------------
def bilateral_filter(img, sigma_s: float, sigma_r: float, *, edge=None, oversample: float = 2.0,
                     truncate: float = 3.0, max_range_cells: int = 1024) -> np.ndarray:
    """Gaussian bilateral filter of a grey image, computed on a bilateral grid, float32.

    Approximates ``out(x) = sum_y g_s(|x-y|) g_r(|e(x)-e(y)|) img(y) / sum_y g_s g_r`` with
    Gaussians ``g_s`` (sigma ``sigma_s`` pixels) and ``g_r`` (sigma ``sigma_r``, units of the
    edge image ``e``, by default ``img`` itself; another ``edge`` gives the joint/cross filter).

    Method (Paris & Durand, ECCV 2006; Chen, Paris & Durand, SIGGRAPH 2007 -- the structure of HT
    ``util/bilateralFilter.m``): each pixel's value and a weight of 1 are spread (trilinear
    splatting) over the 8 cells around it in a 3-D grid with spacing ``sigma_s / oversample``
    pixels (at least 1 pixel) and ``sigma_r / oversample`` in range; both grids are blurred with
    a 3-D Gaussian (``scipy.ndimage.gaussian_filter``, zero outside the grid, taps to
    ``truncate`` sigmas); the result is read back at every pixel by trilinear interpolation and
    normalised (value / weight).  Splatting and slicing each add a unit tent (variance 1/6
    cell^2), so the grid Gaussian is narrowed to ``sqrt(b^2 - 1/3)`` cells (``b`` = sigma in
    cells) to keep the total spread at ``sigma_s``, ``sigma_r``.  Outside the image nothing is
    added, so near the border the average is over the part of the window inside the image.

    Parameters
    ----------
    img : ndarray (H, W)
        Image to filter.
    sigma_s : float
        Spatial sigma, pixels.
    sigma_r : float
        Range sigma, in units of ``edge`` (for a log10 image: decades).
    edge : ndarray (H, W), optional
        Edge (range) image; defaults to ``img``.
    oversample : float
        Grid cells per sigma (HT / Chen use 1 with nearest-cell splatting; 2 with trilinear
        splatting keeps the error against the exact filter below ~0.2 % of ``sigma_r`` on
        average, about 2 % at worst, in the tests).
    truncate : float
        Extent of the grid Gaussian in sigmas.
    max_range_cells : int
        Cap on the number of range cells (memory); when the edge image spans more than
        ``max_range_cells`` range cells the range spacing grows to fit, i.e. the filter
        becomes a little coarser in range for very small ``sigma_r``.

    Returns
    -------
    out : ndarray, float32, (H, W)

    Notes
    -----
    An approximation of the exact filter, as HT's grid is (HT: nearest-cell splatting, one cell
    per sigma, no tent correction).  Cost: about 0.1 s for a 512 x 384 frame.
    """
    img = np.asarray(img, dtype=np.float32)
    if img.ndim != 2:
        raise ValueError(f"bilateral_filter needs a 2-D image, got shape {img.shape}")
    e = img if edge is None else np.asarray(edge, dtype=np.float32)
    if e.shape != img.shape:
        raise ValueError(f"edge {e.shape} and image {img.shape} differ in shape")
    if not (sigma_s > 0 and sigma_r > 0 and oversample > 0):
        raise ValueError(f"sigma_s, sigma_r and oversample must be positive, got {sigma_s}, {sigma_r}, {oversample}")
    h, w = img.shape
    if img.size == 0:
        return img.copy()
    ss = max(1.0, float(sigma_s) / float(oversample))
    sr = float(sigma_r) / float(oversample)
    e_min = float(e.min())
    span = float(e.max()) - e_min
    if span / sr > max_range_cells - 1:
        sr = span / (max_range_cells - 1)
    bs, br = float(sigma_s) / ss, float(sigma_r) / sr  # blur sigmas in grid cells
    pad_s, pad_r = int(math.ceil(truncate * bs)) + 1, int(math.ceil(truncate * br)) + 1
    ny = int(math.floor((h - 1) / ss)) + 2 + 2 * pad_s
    nx = int(math.floor((w - 1) / ss)) + 2 + 2 * pad_s
    nz = int(math.floor(span / sr)) + 2 + 2 * pad_r

    ey = np.arange(h, dtype=np.float64) / ss + pad_s
    ex = np.arange(w, dtype=np.float64) / ss + pad_s
    ez = (e.astype(np.float64) - e_min) / sr + pad_r
    y0, x0, z0 = np.floor(ey).astype(np.intp), np.floor(ex).astype(np.intp), np.floor(ez).astype(np.intp)
    fy, fx, fz = ey - y0, ex - x0, ez - z0
    base = ((y0[:, None] * nx + x0[None, :]) * nz + z0).reshape(-1)
    vals = img.reshape(-1).astype(np.float64)
    fz = fz.reshape(-1)
    size = ny * nx * nz
    wgrid = np.zeros(size)
    vgrid = np.zeros(size)
    # trilinear splatting: each pixel spreads (value, 1) over the 8 cells around it
    for dy, wy in ((0, 1.0 - fy), (1, fy)):
        for dx, wx in ((0, 1.0 - fx), (1, fx)):
            wyx = (wy[:, None] * wx[None, :]).reshape(-1)
            for dz, wz in ((0, 1.0 - fz), (1, fz)):
                idx = base + ((dy * nx + dx) * nz + dz)
                wt = wyx * wz
                wgrid += np.bincount(idx, weights=wt, minlength=size)
                vgrid += np.bincount(idx, weights=wt * vals, minlength=size)
    wgrid = wgrid.astype(np.float32).reshape(ny, nx, nz)
    vgrid = vgrid.astype(np.float32).reshape(ny, nx, nz)
    # linear splatting and linear slicing each blur by a unit tent (variance 1/6 cell^2):
    # take that out of the grid Gaussian so the total spread matches sigma_s, sigma_r
    # (spatially only when the cells are coarser than the pixels)
    tent_s = 1.0 / 3.0 if ss > 1.0 else 0.0
    sig = (math.sqrt(max(bs * bs - tent_s, 0.25)), math.sqrt(max(bs * bs - tent_s, 0.25)),
           math.sqrt(max(br * br - 1.0 / 3.0, 0.25)))
    from scipy import ndimage as ndi  # imported here: the default pipeline does not need scipy

    wgrid = ndi.gaussian_filter(wgrid, sig, mode="constant", truncate=truncate)
    vgrid = ndi.gaussian_filter(vgrid, sig, mode="constant", truncate=truncate)

    # trilinear slicing at the same grid coordinates
    cy = np.broadcast_to(ey[:, None], (h, w)).reshape(-1)
    cx = np.broadcast_to(ex[None, :], (h, w)).reshape(-1)
    coords = np.stack([cy, cx, ez.reshape(-1)])
    num = ndi.map_coordinates(vgrid, coords, output=np.float32, order=1, mode="nearest", prefilter=False)
    den = ndi.map_coordinates(wgrid, coords, output=np.float32, order=1, mode="nearest", prefilter=False)
    ok = den > np.float32(1e-20)
    out = np.where(ok, num / np.where(ok, den, np.float32(1.0)), img.reshape(-1))
    return out.reshape(h, w).astype(np.float32, copy=False)


# --------------------------------------------------------------------------------------------
# Ashikhmin 2002
# --------------------------------------------------------------------------------------------
TVI_BREAKS = (0.0034, 1.0, 7.2444)
"""Break points (cd/m^2) of HT ``TVI_Ashikhmin.m``."""


def tvi_ashikhmin(lum) -> np.ndarray:
    """Ashikhmin's capacity function (HT ``Tmo/util/TVI_Ashikhmin.m``, natural log), float32.

    ``C(L) = L / 0.0014`` for ``L < 0.0034``; ``2.4483 + ln(L / 0.0034) / 0.4027`` for
    ``L < 1``; ``16.563 + (L - 1) / 0.4027`` for ``L < 7.2444``; otherwise
    ``32.0693 + ln(L / 7.2444) / 0.0556`` (``L`` in cd/m^2; spec section 2.2, operator 1).

    The pieces join continuously at 1 and 7.2444 (to the 4 digits of the constants); at 0.0034
    the first piece ends at 2.4286 and the second starts at 2.4483 (a jump of 0.0197, as in HT
    and Ashikhmin's paper).
    """
    L = np.maximum(np.asarray(lum, dtype=np.float32), 0)
    tiny = np.float32(np.finfo(np.float32).tiny)
    lnL = np.log(np.maximum(L, tiny))
    c1 = L / np.float32(0.0014)
    c2 = np.float32(2.4483) + (lnL - np.float32(math.log(0.0034))) / np.float32(0.4027)
    c3 = np.float32(16.5630) + (L - np.float32(1.0)) / np.float32(0.4027)
    c4 = np.float32(32.0693) + (lnL - np.float32(math.log(7.2444))) / np.float32(0.0556)
    out = np.where(L < 0.0034, c1, np.where(L < 1.0, c2, np.where(L < 7.2444, c3, c4)))
    return out.astype(np.float32, copy=False)


def _gaussian_window(img: np.ndarray, window: int) -> np.ndarray:
    """HT ``util/GaussianFilterWindow.m``: a ``window x window`` Gaussian, sigma ``window / 5``.

    As MATLAB's ``fspecial('gaussian', window, window/5)`` + ``imfilter(..., 'replicate')``:
    taps at ``-(window-1)/2 .. (window-1)/2``, normalised, the output pixel aligned with tap
    ``floor((window+1)/2)`` (1-based), so an even window is off-centre by half a pixel, as in
    HT.  ``window = 1`` is the identity.
    """
    if window <= 1:
        return img.copy()
    sigma = window / 5.0
    x = np.arange(window, dtype=np.float64) - (window - 1) / 2.0
    k = np.exp(-x * x / (2 * sigma * sigma))
    k = (k / k.sum()).astype(np.float32)
    a = (window + 1) // 2 - 1
    return cv2.sepFilter2D(img, cv2.CV_32F, k, k, anchor=(a, a), borderType=cv2.BORDER_REPLICATE)


def ashikhmin_adaptation(lum, *, s_max: int = 10, threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Ashikhmin's local adaptation luminance and detail (HT ``Tmo/util/AshikhminFiltering.m``).

    ``G_s`` = Gaussian window ``s`` (``s = 1 .. s_max``, :func:`_gaussian_window`); the
    band-limited local contrast is ``LC_s = |G_s - G_2s| / G_s`` (0 where ``G_s = 0``).  The
    adaptation luminance ``L_a`` is ``G_s`` at the largest ``s`` with ``LC_s < threshold``, or
    ``G_s_max`` where no scale qualifies; the detail is ``D = L / L_a`` (0 where ``L_a = 0``).

    Parameters
    ----------
    lum : ndarray (H, W)
        Luminance (cd/m^2; the filtering itself is scale-free).
    s_max : int
        Largest window, pixels (10, "one degree of visual angle" in HT and the paper).
    threshold : float
        Local-contrast threshold (0.5).

    Returns
    -------
    L_a, D : ndarray, float32, (H, W)
    """
    L = _as_frame(lum, "ashikhmin_adaptation")
    s_max = int(s_max)
    if s_max < 1:
        raise ValueError(f"s_max must be >= 1, got {s_max}")
    cache: dict[int, np.ndarray] = {}

    def g(win: int) -> np.ndarray:
        if win not in cache:
            cache[win] = _gaussian_window(L, win)
        return cache[win]

    l_adapt = g(s_max).copy()  # where no scale qualifies
    for s in range(1, s_max + 1):
        gs = g(s)
        lc = _safe_ratio(np.abs(gs - g(2 * s)), gs)
        sel = lc < threshold
        l_adapt[sel] = gs[sel]  # later (larger) s overwrite: the largest qualifying scale wins
    return l_adapt, _safe_ratio(L, l_adapt)


@register("ashikhmin", kind="frame", channels="luminance", encoding="gamma", absolute=True,
          family="local", aliases=("ashikhmintmo", "ashikhmin02"))
def ashikhmin_tonemap(lum, *, mask=None, ld_max: float = 100.0, local: bool = True, s_max: int = 10,
                      threshold: float = 0.5, q_lo: float = 0.0005, q_hi: float = 0.9995) -> np.ndarray:
    """Ashikhmin (2002) tone mapping: TVI-based range compression of a local adaptation luminance, detail kept.

    ``Ld = (ld_max / 100) (C(L_a) - C(L_min)) / (C(L_max) - C(L_min)) * D`` with ``C`` the TVI
    capacity function (:func:`tvi_ashikhmin`), ``L_a`` and ``D = L / L_a`` from
    :func:`ashikhmin_adaptation`, and ``L_min``, ``L_max`` the 0.05 % and 99.95 % HT ``MaxQuart``
    quantiles of ``L_a`` (HT ``Tmo/AshikhminTMO.m``; spec section 2.2, operator 1).  With
    ``local=False`` ``L_a = L`` and ``D = 1`` (HT ``pLocal = 0``).

    Parameters
    ----------
    lum : ndarray (H, W)
        Luminance in cd/m^2 (absolute: :func:`hdrsff.tonemap.tonemap_stack` multiplies the
        relative radiance by its ``radiance_scale``, e.g. from
        :func:`hdrsff.tonemap.global_ops.default_radiance_scale`; the result depends on that
        scale through the TVI break points, so record it).
    mask : ndarray of bool (H, W), optional
        Foreground; the quantiles are taken over it only.
    ld_max : float
        Maximum display luminance, cd/m^2 (HT ``LdMax = 100``); the output is scaled by
        ``ld_max / 100``.
    local : bool
        Local version (HT ``pLocal = 1``, the default).
    s_max : int
        Largest Gaussian window, pixels (10).
    threshold : float
        Local-contrast threshold (0.5).
    q_lo, q_hi : float
        Quantiles of ``L_a`` mapped to 0 and ``ld_max / 100`` (0.0005, 0.9995).

    Returns
    -------
    Ld : ndarray, float32, (H, W)
        Linear display luminance, nominally in ``[0, ld_max/100]``; the detail factor ``D`` can
        push it above (clipped by the display encoding, as in HT).

    Notes
    -----
    Deviations from HT: where ``C(L_max) = C(L_min)`` (a flat frame) HT divides by zero (NaN,
    then 0 via ``RemoveSpecials``: black); here the compressed term is 1 (white), as FS-LTMO
    does for a flat stack.  HT-old's ``AshikhminTMO.m`` had windows ``s + 1`` and no ``/ 100``;
    this follows the later HT (``AshikhminFiltering.m``, windows ``s``) as the spec does.
    """
    L = _as_frame(lum, "ashikhmin_tonemap")
    if ld_max <= 0:
        raise ValueError(f"ld_max must be positive, got {ld_max}")
    if local:
        l_a, detail = ashikhmin_adaptation(L, s_max=s_max, threshold=threshold)
    else:
        l_a, detail = L, None
    vals = stat_values(l_a, mask)
    c_min = float(tvi_ashikhmin(np.float32(max_quart(vals, q_lo))))
    c_max = float(tvi_ashikhmin(np.float32(max_quart(vals, q_hi))))
    span = c_max - c_min
    if span > 0:
        ld = (tvi_ashikhmin(l_a) - np.float32(c_min)) * np.float32(ld_max / 100.0 / span)
    else:
        ld = np.full(L.shape, np.float32(ld_max / 100.0), np.float32)
    if detail is not None:
        ld = ld * detail
    return ld.astype(np.float32, copy=False)


# --------------------------------------------------------------------------------------------
# Durand & Dorsey 2002
# --------------------------------------------------------------------------------------------
FLAT_DECADES = 1e-5
"""A base whose log10 range is below this (float32 rounding of a flat frame) counts as flat."""


def _durand_sigma_s(shape) -> float:
    return 0.02 * max(shape)


def durand_decompose(lum, *, sigma_s: float | None = None, sigma_r: float = 0.4,
                     eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Base / detail separation of HT ``util/BilateralSeparation.m`` (Durand & Dorsey 2002).

    ``base = max(10^bilateral(log10(L + eps)) - eps, 0)``, ``detail = L / base`` (0 where the
    base is 0), with the bilateral filter :func:`bilateral_filter` of spatial sigma ``sigma_s``
    pixels (default ``0.02 max(H, W)``) and range sigma ``sigma_r`` decades (0.4).

    Returns
    -------
    base, detail : ndarray, float32, (H, W)
    """
    L = _as_frame(lum, "durand_decompose")
    ss = _durand_sigma_s(L.shape) if sigma_s is None else float(sigma_s)
    l = np.log10(L + np.float32(eps))
    b = bilateral_filter(l, ss, sigma_r)
    base = np.maximum(np.power(np.float32(10.0), b) - np.float32(eps), 0).astype(np.float32)
    return base, _safe_ratio(L, base)


@register("durand", kind="frame", channels="luminance", encoding="gamma", family="local",
          aliases=("durandtmo", "durand02"))
def durand_tonemap(lum, *, mask=None, target_contrast: float = 5.0, sigma_s: float | None = None,
                   sigma_r: float = 0.4, eps: float = 1e-6) -> np.ndarray:
    """Durand & Dorsey (2002) tone mapping: bilateral log base compressed to a target contrast, detail kept.

    With ``base``, ``detail`` from :func:`durand_decompose` and ``b = log10(base + eps)``:
    ``cf = log10(target_contrast) / (max b - min b)`` and
    ``log10(Ld + eps) = cf (b - max b) + log10(detail)``, so the base spans exactly
    ``target_contrast`` (its maximum maps to 1) and the detail layer is kept unchanged
    (HT ``Tmo/DurandTMO.m``; spec section 2.2, operator 3).

    Parameters
    ----------
    lum : ndarray (H, W)
        Luminance, relative radiance.  The log offset ``eps`` is absolute, so the scale matters
        only for values near ``eps``.
    mask : ndarray of bool (H, W), optional
        Foreground; ``max b`` and ``min b`` are taken over it only.
    target_contrast : float
        Contrast (ratio) of the output base, 5 as in Durand & Dorsey's paper and HT.
    sigma_s : float, optional
        Bilateral spatial sigma, pixels; default ``0.02 max(H, W)`` (HT).
    sigma_r : float
        Bilateral range sigma, decades (0.4, HT).
    eps : float
        Log offset (1e-6, HT).

    Returns
    -------
    Ld : ndarray, float32, (H, W), linear, ``>= 0`` (detail above the base maximum exceeds 1;
    clipped by the display encoding, as in HT).

    Notes
    -----
    Deviations: the bilateral filter is :func:`bilateral_filter` (grid with 2 cells per sigma,
    HT's grid uses 1); where the base is flat (range below :data:`FLAT_DECADES` = 1e-5 decades,
    i.e. rounding noise) HT divides by zero or stretches the noise to the full target contrast,
    here ``cf = 1`` (the frame is scaled so that its base is 1).  As in HT and the paper, a base
    range below ``log10(target_contrast)`` is *expanded* to it (``cf > 1``).
    """
    L = _as_frame(lum, "durand_tonemap")
    if target_contrast <= 0:
        raise ValueError(f"target_contrast must be positive, got {target_contrast}")
    base, detail = durand_decompose(L, sigma_s=sigma_s, sigma_r=sigma_r, eps=eps)
    lb = np.log10(base + np.float32(eps))
    vals = stat_values(lb, mask)
    b_max, b_min = float(vals.max()), float(vals.min())
    cf = math.log10(target_contrast) / (b_max - b_min) if b_max - b_min > FLAT_DECADES else 1.0
    ld = detail * np.power(np.float32(10.0), np.float32(cf) * (lb - np.float32(b_max))) - np.float32(eps)
    return np.maximum(ld, 0).astype(np.float32, copy=False)


# --------------------------------------------------------------------------------------------
# Krawczyk, Myszkowski & Seidel 2005
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KrawczykFrameworks:
    """The frameworks Krawczyk's operator finds in one frame (log10 units).

    Attributes
    ----------
    centroids : ndarray (K,)
        Framework centroids ``C_i``, ascending.
    counts : ndarray (K,)
        Pixels (of the histogram) in each framework.
    sigma : float
        Width of the framework membership Gaussians: the largest distance between adjacent
        centroids (the histogram range when ``K = 1``).
    articulation : ndarray (K,)
        ``A_i = 1 - exp(-(max Y_i - min Y_i)^2 / (2 * 0.33^2))`` (0 for an empty framework).
    anchors : ndarray (K,)
        ``W_i`` = 95 % ``MaxQuart`` quantile of ``Y`` in framework ``i`` (NaN if empty).
    labels : ndarray of int, (H, W)
        Framework of each pixel (nearest centroid).
    """

    centroids: np.ndarray
    counts: np.ndarray
    sigma: float
    articulation: np.ndarray
    anchors: np.ndarray
    labels: np.ndarray


def _nearest_centroid(c: np.ndarray, x: np.ndarray) -> np.ndarray:
    # centroids ascending; ties go to the lower one (HT's strict "<" keeps the first)
    if c.size == 1:
        return np.zeros(x.shape, np.intp)
    mid = 0.5 * (c[:-1] + c[1:])
    return np.searchsorted(mid, x, side="left")


def _kmeans_histogram(bin_val: np.ndarray, hist: np.ndarray, lo: float, hi: float,
                      max_iter: int) -> tuple[np.ndarray, np.ndarray]:
    """HT ``KrawczykKMeans.m``: 1-D k-means over histogram bins from centroids at every decade."""
    c = np.arange(lo, hi + 1e-12, 1.0, dtype=np.float64)  # MATLAB lo:1:hi
    if c[-1] < hi:
        c = np.append(c, hi)
    counts = np.zeros(c.size)
    for _ in range(max_iter):
        lab = _nearest_centroid(c, bin_val)
        counts = np.bincount(lab, weights=hist, minlength=c.size)
        sums = np.bincount(lab, weights=hist * bin_val, minlength=c.size)
        keep = counts > 0
        new = sums[keep] / counts[keep]
        counts = counts[keep]
        converged = new.size == c.size and np.max(np.abs(new - c)) <= 1e-12
        c = new
        if converged:
            break
    # merge adjacent frameworks closer than one decade (first pair first, then start again)
    while c.size > 1:
        close = np.nonzero(np.abs(np.diff(c)) < 1.0)[0]
        if close.size == 0:
            break
        i = int(close[0])
        tot = counts[i] + counts[i + 1]
        c[i] = (c[i] * counts[i] + c[i + 1] * counts[i + 1]) / tot
        counts[i] = tot
        c = np.delete(c, i + 1)
        counts = np.delete(counts, i + 1)
    return c, counts


def _max_adjacent_distance(c: np.ndarray, lo: float, hi: float) -> float:
    """HT ``KrawczykMaxDistance.m``."""
    return float(np.max(np.diff(c))) if c.size > 1 else float(hi - lo)


def _membership(c: np.ndarray, y: np.ndarray, sigma: float) -> np.ndarray:
    """``exp(-(C_i - Y)^2 / (2 sigma^2))`` for every centroid, (K,) + y.shape, float32."""
    s2 = 2.0 * max(sigma, 1e-12) ** 2
    d = c.astype(np.float32).reshape((-1,) + (1,) * y.ndim) - y[None]
    return np.exp(-(d * d) / np.float32(s2)).astype(np.float32)


def krawczyk_frameworks(lum, *, mask=None, n_bins: int = 256, delta: float = 1e-6, p_threshold: float = 0.6,
                        sigma_articulation: float = 0.33, anchor_quantile: float = 0.95,
                        max_iter: int = 100) -> KrawczykFrameworks:
    """Krawczyk's framework decomposition of one frame (HT ``KrawczykKMeans`` / ``KrawczykImagePartition``).

    1. ``Y = log10(L + delta)``; histogram of ``Y`` with ``n_bins`` bins between its min and max
       (HT ``HistogramHDR``: bin width ``(max - min) / (n_bins - 1)``, bins represented by their
       left edges).
    2. k-means over the bins (weighted by their counts) from centroids at every decade
       ``min, min + 1, ...`` (plus ``max``); empty clusters are dropped.
    3. Adjacent centroids closer than one decade are merged (count-weighted mean).
    4. Each pixel belongs to its nearest centroid.  ``sigma`` = largest distance between
       adjacent centroids; ``P_i = exp(-(C_i - Y)^2 / 2 sigma^2) / sum_j exp(...)``; while some
       framework ``i < K`` has no pixel with ``P_i > p_threshold`` it is merged with framework
       ``i + 1`` and step 4 is repeated.
    5. Articulation ``A_i`` and anchor ``W_i`` (see :class:`KrawczykFrameworks`).

    Parameters as :func:`krawczyk_tonemap`.  With ``mask`` the histogram, the 0.6 test, the
    articulation and the anchors use only the foreground pixels; every pixel gets a label.
    """
    L = _as_frame(lum, "krawczyk_frameworks")
    if n_bins < 2:
        raise ValueError(f"n_bins must be >= 2, got {n_bins}")
    y = np.log10(L + np.float32(delta))
    yv = stat_values(y, mask).astype(np.float64)
    lo, hi = float(yv.min()), float(yv.max())
    if hi > lo:
        step = (hi - lo) / (n_bins - 1)
        idx = np.minimum(np.floor((yv - lo) / step).astype(np.intp), n_bins - 1)
        hist = np.bincount(idx, minlength=n_bins).astype(np.float64)
        bin_val = lo + (hi - lo) * np.arange(n_bins) / (n_bins - 1)
    else:
        hist = np.zeros(n_bins)
        hist[0] = yv.size
        bin_val = np.full(n_bins, lo)
    c, counts = _kmeans_histogram(bin_val, hist, lo, hi, max_iter)

    yv32 = yv.astype(np.float32)
    while True:
        lab_v = _nearest_centroid(c, yv32)
        sigma = _max_adjacent_distance(c, lo, hi)
        if c.size == 1:
            break
        memb = _membership(c, yv32, sigma)
        norm = memb.sum(axis=0)
        merged = False
        for i in range(c.size - 1):
            sel = lab_v == i
            p_i = _safe_ratio(memb[i][sel], norm[sel])
            if not (p_i > p_threshold).any():
                tot = counts[i] + counts[i + 1]
                c[i] = (c[i] * counts[i] + c[i + 1] * counts[i + 1]) / tot if tot > 0 else 0.5 * (c[i] + c[i + 1])
                counts[i] = tot
                c = np.delete(c, i + 1)
                counts = np.delete(counts, i + 1)
                merged = True
                break
        if not merged:
            break

    k = c.size
    art = np.zeros(k)
    anchors = np.full(k, np.nan)
    sa2 = 2.0 * sigma_articulation ** 2
    for i in range(k):
        yi = yv32[lab_v == i]
        if yi.size:
            art[i] = 1.0 - math.exp(-(float(yi.max()) - float(yi.min())) ** 2 / sa2)
            anchors[i] = max_quart(yi, anchor_quantile)
    labels = _nearest_centroid(c, y)
    return KrawczykFrameworks(c, counts, float(sigma), art, anchors, labels)


@register("krawczyk", kind="frame", channels="luminance", encoding="gamma", family="local",
          aliases=("krawczyktmo", "krawczyk05"))
def krawczyk_tonemap(lum, *, mask=None, n_bins: int = 256, delta: float = 1e-6, p_threshold: float = 0.6,
                     sigma_articulation: float = 0.33, anchor_quantile: float = 0.95, sigma_r: float = 0.4,
                     sigma_s: float | None = None) -> np.ndarray:
    """Krawczyk et al. (2005) lightness anchoring: log-histogram frameworks, each anchored at its 95th percentile.

    With the frameworks of :func:`krawczyk_frameworks` (centroids ``C_i``, width ``sigma``,
    articulation ``A_i``, anchors ``W_i``) and ``Y = log10(L + delta)``:
    ``P_i = exp(-(C_i - Y)^2 / 2 sigma^2)`` is smoothed by a bilateral filter
    (spatial sigma ``min(H, W) / 2``, range sigma 0.4), ``P_i' = A_i P_i / sum_j A_j P_j``,
    ``Y' = clip(Y - sum_i W_i P_i', -2, 0)`` and ``Ld = 10^(Y' + 2) / 100``
    (HT ``Tmo/KrawczykTMO.m``; spec section 2.2, operator 5).

    Parameters
    ----------
    lum : ndarray (H, W)
        Luminance, relative radiance (``delta`` is absolute).
    mask : ndarray of bool (H, W), optional
        Foreground for the histogram and framework statistics.
    n_bins : int
        Histogram bins (256).
    delta : float
        Log offset (1e-6, as HT's code; the spec text says 1e-4 for the histogram, HT's
        ``HistogramHDR`` call and ``LLog10`` both use 1e-6).
    p_threshold : float
        A framework with no pixel of normalised membership above this is merged (0.6).
    sigma_articulation : float
        Articulation width, decades (0.33).
    anchor_quantile : float
        Anchor quantile of each framework (0.95).
    sigma_r : float
        Range sigma of the bilateral smoothing of ``P_i`` (0.4, in units of ``P``).
    sigma_s : float, optional
        Spatial sigma of that smoothing, pixels; default ``min(H, W) / 2`` (HT).

    Returns
    -------
    Ld : ndarray, float32, (H, W), linear, in ``[0.01, 1]``.

    Notes
    -----
    Follows HT-new (the version the spec describes: sigma = *largest* adjacent distance, the
    0.6 merge loop, ``P_i`` filtered before the ``A``-weighted normalisation).  Deviations: the
    k-means stops at a true fixed point (HT's test ``sum(oldC - C) <= 0`` is signed and can stop
    early); clusters whose bins hold no pixel are dropped (HT would produce a NaN centroid
    there); after the 0.6 merges the merged centroids are used (HT-new's ``KrawczykTMO.m`` asks
    ``KrawczykImagePartition`` for the merged ``C`` but that function does not return it).  With
    ``A_i = 0`` for all frameworks (a flat frame) nothing is anchored: ``Ld = clip(L + delta)``
    in ``[0.01, 1]``.
    """
    L = _as_frame(lum, "krawczyk_tonemap")
    fw = krawczyk_frameworks(L, mask=mask, n_bins=n_bins, delta=delta, p_threshold=p_threshold,
                             sigma_articulation=sigma_articulation, anchor_quantile=anchor_quantile)
    y = np.log10(L + np.float32(delta))
    h, w = L.shape
    ss = 0.5 * min(h, w) if sigma_s is None else float(sigma_s)
    p = _membership(fw.centroids, y, fw.sigma)
    weighted = np.zeros((fw.centroids.size, h, w), np.float32)
    for i in range(fw.centroids.size):
        if fw.articulation[i] > 0 and np.isfinite(fw.anchors[i]):
            weighted[i] = np.float32(fw.articulation[i]) * bilateral_filter(p[i], max(ss, 1e-3), sigma_r)
    norm = weighted.sum(axis=0)
    shift = np.zeros((h, w), np.float32)
    for i in range(fw.centroids.size):
        if fw.articulation[i] > 0 and np.isfinite(fw.anchors[i]):
            shift += np.float32(fw.anchors[i]) * _safe_ratio(weighted[i], norm)
    yp = np.clip(y - shift, -2.0, 0.0)
    return (np.power(np.float32(10.0), yp + np.float32(2.0)) / np.float32(100.0)).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Reinhard et al. 2002 with a bilateral adaptation luminance (HT-old ReinhardBilTMO)
# --------------------------------------------------------------------------------------------
@register("reinhard-bilateral", kind="frame", channels="luminance", encoding="gamma", family="local",
          aliases=("reinhardbiltmo", "reinhard-bil", "reinhardbil"))
def reinhard_bilateral_tonemap(lum, *, mask=None, alpha: float | None = None, white: float | None = None,
                               phi: float = 8.0, sigma_s: float | None = None) -> np.ndarray:
    """Reinhard (2002) photographic operator with a bilateral-filtered adaptation luminance (HT-old ReinhardBilTMO).

    ``Ls = alpha L / logMean(L)``;
    ``L_adapt = f / (1 - f)`` with ``f`` the bilateral filter of ``Ls / (1 + Ls)`` (spatial sigma
    ``round(1.6^8) = 43`` pixels, range sigma ``(2^phi alpha / 8^2) * 0.05``, i.e. ``0.2 alpha``
    for ``phi = 8``); ``Ld = Ls (1 + Ls / white^2) / (1 + L_adapt)``
    (HT-old ``Tmo/ReinhardBilTMO.m``; spec section 2.2, operator 9).

    Parameters
    ----------
    lum : ndarray (H, W)
        Luminance, relative radiance (the result is scale-invariant up to the log-mean offset).
    mask : ndarray of bool (H, W), optional
        Foreground for the key, white point and log-mean.
    alpha : float, optional
        Key; default HT ``ReinhardAlpha(L)``:
        ``0.18 * 4^((2 log2 Lav - log2 Lmin - log2 Lmax) / (log2 Lmax - log2 Lmin))`` with
        ``Lmin``, ``Lmax`` the 1 % and 99 % ``MaxQuart`` quantiles (+1e-9) and ``Lav`` the log-mean.
    white : float, optional
        White point; default HT ``ReinhardWhitePoint(L)`` ``= 1.5 * 2^(log2 Lmax - log2 Lmin - 5)``.
    phi : float
        Sharpening parameter (8).
    sigma_s : float, optional
        Spatial sigma of the bilateral filter, pixels; default ``round(1.6^8) = 43`` (HT, fixed
        whatever the image size).

    Returns
    -------
    Ld : ndarray, float32, (H, W), linear (not clipped: values above 1 are clipped by the
    display encoding, as in HT).

    Notes
    -----
    Deviations: the bilateral filter is :func:`bilateral_filter`; a frame whose 1 % and 99 %
    quantiles coincide gets the key 0.18 (HT divides by zero).  The quantiles follow the spec
    (1 %, 99 %; one HT-old revision of ``ReinhardWhitePoint.m`` reads 11 %, HT-new uses min/max).
    """
    L = _as_frame(lum, "reinhard_bilateral_tonemap")
    vals = stat_values(L, mask)
    a = _reinhard_alpha(vals) if alpha is None else float(alpha)
    wp = _reinhard_white(vals) if white is None else float(white)
    if not (a > 0 and wp > 0):
        raise ValueError(f"alpha and white must be positive, got alpha={a}, white={wp}")
    l_wa = log_mean(vals)
    ls = L * np.float32(a / l_wa)
    ss = float(round(1.6 ** 8)) if sigma_s is None else float(sigma_s)
    sr = (2.0 ** phi) * a / 64.0 * 0.05
    f = bilateral_filter(ls / (ls + np.float32(1.0)), ss, sr)
    f = np.clip(f, 0.0, np.float32(1.0 - 1e-7))
    l_adapt = f / (np.float32(1.0) - f)
    ld = ls * (np.float32(1.0) + ls / np.float32(wp * wp)) / (np.float32(1.0) + l_adapt)
    return ld.astype(np.float32, copy=False)
