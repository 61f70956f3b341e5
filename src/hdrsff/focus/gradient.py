"""Gradient-based focus operators (Pertuz 2013 families GRA and three MIS members).

Image operators (``func(image, window) -> map``): GDER, GRAE, GRAT (alias GRAI), GRAS, TENG,
TENV, SFIL, BREN, SFRQ.  Stack operator (``func(stack, window) -> volume``): GRA3.

Every definition follows ``shared/spec/focus_measures.md`` section 1.1, which documents the
per-pixel behaviour of Pertuz's ``focusmeasure.m`` (SFF toolbox, 2016; "FM16"), with the MATLAB
semantics of section 0.2 reproduced by :mod:`._filters`:

* ``B_W[f]`` -- W x W box mean, replicate border (:func:`._filters.box_mean`);
* ``V_W[f]`` -- unbiased W x W local variance, symmetric border (:func:`._filters.local_var`);
* ``f (*) K`` -- true convolution, replicate border (``imfilter(f, K, 'replicate', 'conv')``);
* ``Ix``, ``Iy`` -- forward differences.  FM16 leaves the raw intensity in the last column
  (row); here the difference is **0** there (spec section 0.2 and 1.3 item 3), so the border
  no longer looks like a sharp edge.  This applies to GRAE, GRAT, GRAS and SFRQ.

All operators work in float32 and return a float32 map of the input's shape.  Maps that are
non-negative by definition are clipped at 0 after box filtering, because OpenCV's running-sum
box filter can leave round-off of order 1e-7 x max below zero (the Gaussian fit takes a log).

Family tags follow Pertuz 2013: BREN, SFIL and SFRQ are "misc" (MIS2, MIS7, MIS8) although
they live in this module with the other derivative filters.
"""
from __future__ import annotations

import cv2
import numpy as np

from ._filters import REPLICATE, SYMMETRIC, as_float, box_mean_nonneg, fdiff_x, fdiff_y, local_var
from .registry import register

__all__ = [
    "gder", "grae", "grat", "gras", "teng", "tenv", "sfil", "bren", "sfrq", "gra3",
    "gaussian_derivative_responses",
]




def _sep_conv(f: np.ndarray, kx: np.ndarray, ky: np.ndarray, border: int = REPLICATE) -> np.ndarray:
    """Separable *convolution* ``f (*) (ky kx^T)``: both 1-D kernels are flipped before
    ``cv2.sepFilter2D`` (which correlates).  Odd-length kernels only."""
    kx = np.ascontiguousarray(np.asarray(kx, np.float32)[::-1])
    ky = np.ascontiguousarray(np.asarray(ky, np.float32)[::-1])
    return cv2.sepFilter2D(as_float(f), cv2.CV_32F, kx, ky, borderType=border)


# ------------------------------------------------------------------------------------------
# Gaussian derivative responses (GDER, SFIL)
# ------------------------------------------------------------------------------------------

def _gaussian_derivative_kernels(window: int, sigma: float | None):
    """1-D factors of FM16's normalised Gaussian-derivative kernels.

    FM16: N = floor(W/2), x, y in -N..N, ``G = exp(-(x^2+y^2)/(2 sigma^2)) / (2 pi sigma)``,
    ``Gx = -x G / sigma^2``.  ``Gx`` factorises as ``(-x g(x)) g(y)`` with ``g(t) = exp(-t^2/(2 sigma^2))``,
    and ``sum|Gx| = sum|x g(x)| * sum g(y) / (2 pi sigma^3)``, so ``Gx / sum|Gx|`` is the outer
    product of ``d = -x g / sum|x g|`` and ``s = g / sum g``.
    """
    n = max(int(window) // 2, 1)  # W < 3 would give N = 0 and sigma = 0: use the 3x3 kernel instead
    sig = float(sigma) if sigma is not None else n / 3.0
    if not sig > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    t = np.arange(-n, n + 1, dtype=np.float64)
    g = np.exp(-(t * t) / (2.0 * sig * sig))
    d = -t * g
    d /= np.abs(d).sum()
    s = g / g.sum()
    return d.astype(np.float32), s.astype(np.float32)


def gaussian_derivative_responses(image: np.ndarray, window: int, sigma: float | None = None):
    """Gaussian-derivative responses ``(Rx, Ry)`` used by GDER and SFIL.

    ``Rx = I (*) Gx / sum|Gx|`` and ``Ry = I (*) Gy / sum|Gy|`` (true convolution, replicate
    border) with the FM16 kernel of support (2N+1)^2, ``N = floor(W/2)``, and ``sigma = N/3``.

    Parameters
    ----------
    image : (H, W) float array
    window : int
        Window side W in pixels; sets the kernel support.  For W < 3, N = 1 is used.
    sigma : float, optional
        Gaussian standard deviation in pixels (default N/3, as FM16; the FEX ``fmeasure`` uses N/2.5).

    Returns
    -------
    rx, ry : float32 arrays of the image's shape
        The derivative along columns (x) and along rows (y).

    Notes
    -----
    **Bug fix** (spec section 1.1 GDER/SFIL, 1.3 item 1): FM16 divides ``Gx`` by ``sum(Gx(:))``,
    which is ~1e-17 or exactly 0 for an antisymmetric kernel (Inf/NaN output).  We divide by
    ``sum(|Gx|)`` as FEX ``fmeasure`` v2.1 does for GDER.  The kernel is applied in separable form
    (``cv2.sepFilter2D``), which is exact because the Gaussian factorises.
    """
    f = as_float(image)
    d, s = _gaussian_derivative_kernels(window, sigma)
    rx = _sep_conv(f, d, s)  # derivative along x (columns), smoothing along y
    ry = _sep_conv(f, s, d)
    return rx, ry


@register("GDER", family="gradient")
def gder(image: np.ndarray, window: int, sigma: float | None = None) -> np.ndarray:
    """Gaussian derivative (Geusebroek et al. 2000): B_W[Rx^2 + Ry^2].

    Parameters
    ----------
    image : (H, W) float32 array
        Grey image (any intensity units).
    window : int
        Window side W in pixels: the box mean is W x W and the Gaussian-derivative kernel has
        support (2N+1)^2 with N = floor(W/2).
    sigma : float, optional
        Gaussian standard deviation in pixels; default N/3 (FM16).

    Returns
    -------
    (H, W) float32 array, >= 0; scales as gain^2.

    Notes
    -----
    ``Rx, Ry`` from :func:`gaussian_derivative_responses`; ``FM = B_W[Rx^2 + Ry^2]``
    (spec section 1.1 GDER).  Fix: kernels normalised by ``sum|Gx|`` instead of FM16's
    ``sum(Gx)`` (which is 0 and gives Inf/NaN).

    References
    ----------
    J.-M. Geusebroek et al., Cytometry 39:1-9, 2000; Pertuz et al., Pattern Recognition
    46:1415-1432, 2013 (GRA1).
    """
    rx, ry = gaussian_derivative_responses(image, window, sigma)
    return box_mean_nonneg(rx * rx + ry * ry, window)


@register("GRAE", family="gradient")
def grae(image: np.ndarray, window: int) -> np.ndarray:
    """Energy of gradient (Subbarao et al. 1992): B_W[Ix^2 + Iy^2], forward differences.

    Parameters
    ----------
    image : (H, W) float32 array
    window : int
        Box-mean window side W in pixels.

    Returns
    -------
    (H, W) float32 array, >= 0; scales as gain^2.

    Notes
    -----
    ``Ix = I(y, x+1) - I(y, x)``, ``Iy = I(y+1, x) - I(y, x)`` (spec section 1.1 GRAE).
    Fix: the differences are 0 in the last column / row, where FM16 keeps the raw intensity.

    References
    ----------
    M. Subbarao, T. Choi, A. Nikzad, Opt. Eng. 32(11), 1993; Pertuz 2013 (GRA2).
    """
    ix = fdiff_x(image)
    iy = fdiff_y(image)
    return box_mean_nonneg(ix * ix + iy * iy, window)


@register("GRAT", family="gradient", aliases=("GRAI",))
def grat(image: np.ndarray, window: int, threshold: float = 0.0) -> np.ndarray:
    """Thresholded absolute gradient (Santos et al. 1997): B_W[max(|Ix|, |Iy|)].

    Also registered as **GRAI**, the name in the target paper's Table 1 (see Notes).

    Parameters
    ----------
    image : (H, W) float32 array
    window : int
        Box-mean window side W in pixels.
    threshold : float, default 0
        Gradient threshold Th in the image's own units: ``max(|Ix|, |Iy|)`` values below Th are
        set to 0 before the box mean.  Th = 0 (default) is FM16's local version, which has no
        threshold; the FEX scalar version also uses Th = 0.

    Returns
    -------
    (H, W) float32 array, >= 0; scales linearly with the gain.

    Notes
    -----
    Spec section 1.1 GRAI/GRAT.  Forward differences with 0 in the last column / row (fix of
    FM16's raw-intensity border).

    *Reading of "GRAI".*  The HDR SFF paper (``shared/paper``) lists GRAI in Table 1 but
    defines no operator; no public code defines GRAI.  The paper's list holds GRAE, GRAS and
    GRA3 but not GRAT, the remaining standard gradient operator of Pertuz's set, so we read
    GRAI as GRAT (a mis-typed / mis-rendered T).

    References
    ----------
    A. Santos et al., J. Microscopy 188(3):264-272, 1997; Pertuz 2013 (GRA3 in the paper's
    numbering -- not our 3-D GRA3).
    """
    g = np.maximum(np.abs(fdiff_x(image)), np.abs(fdiff_y(image)))
    if threshold > 0:
        g[g < np.float32(threshold)] = 0
    return box_mean_nonneg(g, window)


@register("GRAS", family="gradient")
def gras(image: np.ndarray, window: int) -> np.ndarray:
    """Squared gradient (Eskicioglu & Fisher 1995): B_W[Ix^2], horizontal differences only.

    Parameters
    ----------
    image : (H, W) float32 array
    window : int
        Box-mean window side W in pixels.

    Returns
    -------
    (H, W) float32 array, >= 0; scales as gain^2.  Blind to purely horizontal structure
    (intensity varying only along y), as in FM16.

    Notes
    -----
    Spec section 1.1 GRAS.  Fix: ``Ix`` is 0 in the last column (FM16 keeps the raw intensity).

    References
    ----------
    A.M. Eskicioglu, P.S. Fisher, IEEE Trans. Commun. 43(12):2959-2965, 1995; Pertuz 2013 (GRA4).
    """
    ix = fdiff_x(image)
    return box_mean_nonneg(ix * ix, window)


def _sobel_pair(image: np.ndarray):
    """``(I (*) S, I (*) S^T)`` with ``S = fspecial('sobel') = [1 2 1; 0 0 0; -1 -2 -1]`` (no 1/8),
    true convolution, replicate border.  The first is the derivative along y, the second along x."""
    f = as_float(image)
    smooth = np.array([1, 2, 1], np.float32)
    deriv = np.array([1, 0, -1], np.float32)  # S = deriv (rows) x smooth (columns)
    g_s = _sep_conv(f, smooth, deriv)  # I (*) S
    g_st = _sep_conv(f, deriv, smooth)  # I (*) S^T
    return g_s, g_st


def _tenengrad_energy(image: np.ndarray) -> np.ndarray:
    gx, gy = _sobel_pair(image)
    return gx * gx + gy * gy


@register("TENG", family="gradient")
def teng(image: np.ndarray, window: int) -> np.ndarray:
    """Tenengrad (Krotkov 1986): B_W[Gx^2 + Gy^2] with 3x3 Sobel derivatives.

    Parameters
    ----------
    image : (H, W) float32 array
    window : int
        Box-mean window side W in pixels.

    Returns
    -------
    (H, W) float32 array, >= 0; scales as gain^2.

    Notes
    -----
    ``Gx = I (*) S``, ``Gy = I (*) S^T``, ``S = [1 2 1; 0 0 0; -1 -2 -1]`` (MATLAB
    ``fspecial('sobel')``, no 1/8 factor), replicate border; no gradient threshold (FM16;
    Krotkov's original thresholds the gradient).  Spec section 1.1 TENG.  Unlike one public
    Python port, the two derivatives are along different axes.

    References
    ----------
    E. Krotkov, Int. J. Computer Vision 1:223-237, 1987; Pertuz 2013 (GRA6).
    """
    return box_mean_nonneg(_tenengrad_energy(image), window)


@register("TENV", family="gradient")
def tenv(image: np.ndarray, window: int) -> np.ndarray:
    """Tenengrad variance (Pech-Pacheco et al. 2000): V_W[Gx^2 + Gy^2].

    Parameters
    ----------
    image : (H, W) float32 array
    window : int
        Local-variance window side W in pixels.

    Returns
    -------
    (H, W) float32 array, >= 0; scales as gain^4.

    Notes
    -----
    ``G = Gx^2 + Gy^2`` as TENG; ``FM = V_W[G]``, the unbiased local variance with symmetric
    padding (MATLAB ``stdfilt(G).^2``), no further box filter.  Spec section 1.1 TENV.
    Float32: G reaches ~1e9 for radiance 1e4, G^2 ~1e19, well inside float32 range.

    References
    ----------
    J.L. Pech-Pacheco et al., Proc. ICPR 2000, vol. 3, 314-317; Pertuz 2013 (GRA7).
    """
    return local_var(_tenengrad_energy(image), window)


@register("SFIL", family="misc")
def sfil(image: np.ndarray, window: int, sigma: float | None = None) -> np.ndarray:
    """Steerable filters (Minhas et al. 2009): B_W[max over 8 directions of R_theta].

    Parameters
    ----------
    image : (H, W) float32 array
    window : int
        Window side W in pixels (box mean W x W; Gaussian-derivative support as GDER).
    sigma : float, optional
        Gaussian standard deviation in pixels; default N/3 (FM16), N = floor(W/2).

    Returns
    -------
    (H, W) float32 array, >= 0; scales linearly with the gain.

    Notes
    -----
    ``R_theta = cos(theta) Rx + sin(theta) Ry`` for theta = 0, 45, ..., 315 degrees, with the
    GDER responses ``Rx, Ry``; ``FM = B_W[max_theta R_theta]`` (spec section 1.1 SFIL).  For this
    symmetric set of 8 angles the maximum has the closed form
    ``max(|Rx|, |Ry|, (|Rx| + |Ry|)/sqrt 2)``, which is what is computed.

    Fixes: (1) all 8 directions are used -- FM16 assigns the 270 degree response and then
    overwrites it with 315 degrees, leaving 7 (so e.g. a pure ``-y`` gradient was under-rated by
    1/sqrt 2); (2) kernels normalised by ``sum|Gx|`` instead of ``sum(Gx)`` (= 0, Inf/NaN).

    References
    ----------
    R. Minhas, A.A. Mohammed, Q.M.J. Wu, M.A. Sid-Ahmed, Proc. ICIAR 2009, LNCS 5627:
    573-582; Pertuz 2013 (MIS7).
    """
    rx, ry = gaussian_derivative_responses(image, window, sigma)
    ax = np.abs(rx)
    ay = np.abs(ry)
    r = np.maximum(ax, ay)
    diag = (ax + ay) * np.float32(1.0 / np.sqrt(2.0))
    np.maximum(r, diag, out=r)
    return box_mean_nonneg(r, window)


@register("BREN", family="misc")
def bren(image: np.ndarray, window: int, signed: bool = False) -> np.ndarray:
    """Brenner's measure (Santos 1997 variant): B_W[max(|DH|, |DV|)^2], 2-pixel differences.

    Parameters
    ----------
    image : (H, W) float32 array
    window : int
        Box-mean window side W in pixels.
    signed : bool, default False
        If True, reproduce FM16 literally: ``max(DH, DV)^2`` with *signed* differences.

    Returns
    -------
    (H, W) float32 array, >= 0; scales as gain^2.

    Notes
    -----
    ``DH(y, x) = I(y, x+2) - I(y, x)`` (0 in the last two columns) and
    ``DV(y, x) = I(y+2, x) - I(y, x)`` (0 in the last two rows); spec section 1.1 BREN.

    *Decision: absolute values by default.*  FM16 takes ``max(DH, DV)`` of the signed
    differences, so an edge that gets darker towards +x and +y (both differences negative)
    scores ``min(|DH|, |DV|)^2`` -- 0 for an axis-aligned falling edge -- while the mirrored
    rising edge scores fully, and a dark speck on a bright background scores differently from
    a bright speck on a dark one.  ``max(|DH|, |DV|)^2`` treats rising and falling edges alike
    (it is invariant to contrast polarity, ``FM(-I) = FM(I)``) and keeps Brenner's idea, the
    larger squared 2-pixel difference.  ``signed=True`` gives the FM16 form for comparison
    with published numbers.

    References
    ----------
    J.F. Brenner et al., J. Histochem. Cytochem. 24:100-111, 1976; A. Santos et al.,
    J. Microscopy 188(3):264-272, 1997; Pertuz 2013 (MIS2).
    """
    f = as_float(image)
    dh = np.zeros_like(f)
    dv = np.zeros_like(f)
    dh[:, :-2] = f[:, 2:] - f[:, :-2]
    dv[:-2, :] = f[2:, :] - f[:-2, :]
    if not signed:
        np.abs(dh, out=dh)
        np.abs(dv, out=dv)
    m = np.maximum(dh, dv)
    return box_mean_nonneg(m * m, window)


@register("SFRQ", family="misc")
def sfrq(image: np.ndarray, window: int) -> np.ndarray:
    """Spatial frequency (Eskicioglu & Fisher 1995): sqrt(B_W[Iy^2] + B_W[Ix^2]).

    Parameters
    ----------
    image : (H, W) float32 array
    window : int
        Box-mean window side W in pixels.

    Returns
    -------
    (H, W) float32 array, >= 0; scales linearly with the gain.

    Notes
    -----
    Row frequency plus column frequency with forward differences (spec section 1.1 SFRQ),
    computed as ``sqrt(B_W[Ix^2 + Iy^2])`` (the box mean is linear).  Fix: differences are 0 in
    the last column / row (FM16 keeps the raw intensity there).

    References
    ----------
    A.M. Eskicioglu, P.S. Fisher, IEEE Trans. Commun. 43(12), 1995; Pertuz 2013 (MIS8).
    """
    ix = fdiff_x(image)
    iy = fdiff_y(image)
    e = box_mean_nonneg(ix * ix + iy * iy, window)
    return np.sqrt(e, out=e)


# ------------------------------------------------------------------------------------------
# GRA3: 3-D gradient over the stack
# ------------------------------------------------------------------------------------------

_A3 = np.float32(np.sqrt(2.0) / 2.0)  # 1/distance of an edge neighbour
_B3 = np.float32(np.sqrt(3.0) / 3.0)  # 1/distance of a corner neighbour
_W3 = np.array([[_B3, _A3, _B3], [_A3, 1.0, _A3], [_B3, _A3, _B3]], np.float32)
_CENTRE = np.array([_A3, 1.0, _A3], np.float32)  # the row of _W3 in the same slab
_SIDE = np.array([_B3, _A3, _B3], np.float32)  # a row of _W3 in a neighbouring slab
_DIFF = np.array([1.0, 0.0, -1.0], np.float32)


@register("GRA3", family="gradient", kind="stack")
def gra3(stack: np.ndarray, window: int) -> np.ndarray:
    """3-D gradient (Ahmad & Choi 2007): B_W[sqrt(Vx^2 + Vy^2 + Vz^2)] over the (z, y, x) stack.

    Parameters
    ----------
    stack : (P, H, W) float32 array
        The whole focus stack, slices in focus order.
    window : int
        Box-mean window side W in pixels (per slice).

    Returns
    -------
    (P, H, W) float32 focus volume, >= 0; scales linearly with the gain.

    Notes
    -----
    Spec section 1.1 GRA3 (FM16 calls it a "3D Laplacian", but it is a gradient).  Each of the
    three 3x3x3 kernels is a central difference along one axis (+w on one end slab, 0 in the
    middle, -w on the other) whose in-slab weights ``w = [b a b; a 1 a; b a b]``, a = sqrt(2)/2,
    b = sqrt(3)/3, are 1/distance from the cube centre.  ``V_d = stack (*) O_d`` with symmetric
    padding on all three axes (for a 1-sample pad this equals edge replication, also along z:
    the first and last slices are repeated).  The sign convention of the convolution does not
    matter because the responses are squared.

    Computation: the 3-D kernels are applied as 2-D separable filters per slice (a central
    difference along the derivative axis times ``[a 1 a]`` or ``[b a b]`` along the other
    in-plane axis) that are then combined across neighbouring slices; ``Vz`` is ``w`` applied to
    ``S[k+1] - S[k-1]``.  Memory: a few slices beyond the output volume.

    Caveat (a property of the operator, not of this implementation): ``Vz`` vanishes at the
    sharpest slice by symmetry and is largest on the flanks of the focus curve.  When the blur
    changes by about 1 px (Gaussian sigma) or more between neighbouring slices, the volume can
    peak at ``k0 +- 1`` instead of the sharpest slice ``k0``.  Measured on 128 x 128 noise textures
    smoothed with sigma 0.7 / 1 / 2 px, 15 slices, blur sigma = step * |k - k0|, W = 9 (fraction of
    interior pixels whose argmax is ``k0``): step 0.25 and 0.5 px -> 1.00 for all three textures;
    step 1 px -> 1.00 / 0.94 / 0.40; step 2 px -> 0.00 for all (the rest at ``k0 +- 1``).  Use a
    focus step finer than the depth of field with GRA3, or another operator.

    References
    ----------
    M.B. Ahmad, T.-S. Choi, Image Vis. Comput. 25:411-422, 2007 (3-D neighbourhood); Pertuz 2013
    (GRA5).
    """
    s = np.asarray(stack, dtype=np.float32)
    if s.ndim != 3:
        raise ValueError(f"GRA3 needs a (z, y, x) stack, got shape {s.shape}")
    p = s.shape[0]
    out = np.empty(s.shape, np.float32)
    cache: dict[int, tuple[np.ndarray, ...]] = {}

    def parts(q: int):
        q = min(max(q, 0), p - 1)  # symmetric (edge-repeat) padding along z
        if q not in cache:
            f = np.ascontiguousarray(s[q])
            cache[q] = (
                # derivative along y (rows), weights along x
                cv2.sepFilter2D(f, cv2.CV_32F, _CENTRE, _DIFF, borderType=SYMMETRIC),
                cv2.sepFilter2D(f, cv2.CV_32F, _SIDE, _DIFF, borderType=SYMMETRIC),
                # derivative along x (columns), weights along y
                cv2.sepFilter2D(f, cv2.CV_32F, _DIFF, _CENTRE, borderType=SYMMETRIC),
                cv2.sepFilter2D(f, cv2.CV_32F, _DIFF, _SIDE, borderType=SYMMETRIC),
            )
        return cache[q]

    for k in range(p):
        for old in [q for q in cache if q < k - 1]:
            del cache[old]
        yc, _, xc, _ = parts(k)
        _, ys_lo, _, xs_lo = parts(k - 1)
        _, ys_hi, _, xs_hi = parts(k + 1)
        vy = yc + ys_lo + ys_hi
        vx = xc + xs_lo + xs_hi
        dz = s[min(k + 1, p - 1)] - s[max(k - 1, 0)]
        vz = cv2.filter2D(np.ascontiguousarray(dz), cv2.CV_32F, _W3, borderType=SYMMETRIC)
        mag = vy * vy
        mag += vx * vx
        mag += vz * vz
        np.sqrt(mag, out=mag)
        out[k] = box_mean_nonneg(mag, window)
    return out
