"""Laplacian-based focus operators (Pertuz 2013 family LAP, plus Nayar's SML and Bai's SWML).

Image operators (``func(image, window) -> map``): LAPE, LAPM, LAPV, LAPD, SML, SWML.
Stack operator (``func(stack, window) -> volume``): LAP3.

Definitions follow ``shared/spec/focus_measures.md`` section 1.1 (FM16 = Pertuz's
``focusmeasure.m``; BAI = the Bai et al. 2015 demo code, re-implemented from its description),
with the MATLAB semantics of section 0.2 (:mod:`._filters`): ``B_W`` box mean with replicate
border, ``V_W`` unbiased local variance with symmetric border, ``(*)`` true convolution with
replicate border.  Float32 throughout; output maps have the input's shape.

Note on SML vs LAPM: with step 1 and threshold 0 the modified Laplacian is exactly LAPM's raw
map, so ``SML = W^2 * LAPM``; the threshold T (and the step) are what distinguish them.
"""
from __future__ import annotations

import cv2
import numpy as np

from ._filters import LAPLACIAN_MATLAB, REPLICATE, SYMMETRIC, as_float, box_mean_nonneg, box_sum, conv, local_var
from .registry import register

__all__ = [
    "lape", "lapm", "lapv", "lapd", "sml", "swml", "lap3",
    "modified_laplacian", "wml_kernel",
]

_M1 = np.array([[-1.0, 2.0, -1.0]], np.float32)
_R2 = np.float32(1.0 / np.sqrt(2.0))
_M2 = np.array([[0, 0, -1], [0, 2, 0], [-1, 0, 0]], np.float32) * _R2
_M3 = np.array([[-1, 0, 0], [0, 2, 0], [0, 0, -1]], np.float32) * _R2




def _laplacian(image: np.ndarray) -> np.ndarray:
    """``I (*) fspecial('laplacian')`` (alpha = 0.2), replicate border."""
    return conv(image, LAPLACIAN_MATLAB)


@register("LAPE", family="laplacian")
def lape(image: np.ndarray, window: int) -> np.ndarray:
    """Energy of Laplacian (Subbarao et al. 1993): B_W[L^2].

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
    ``L = I (*) K`` with MATLAB's ``fspecial('laplacian')``, alpha = 0.2:
    ``K = [1/6 2/3 1/6; 2/3 -10/3 2/3; 1/6 2/3 1/6]`` (not ``cv2.Laplacian``), replicate border.
    Spec section 1.1 LAPE and 0.2.

    References
    ----------
    M. Subbarao, T. Choi, A. Nikzad, Opt. Eng. 32(11), 1993; Pertuz 2013 (LAP1).
    """
    lap = _laplacian(image)
    return box_mean_nonneg(lap * lap, window)


def _lapm_raw(image: np.ndarray) -> np.ndarray:
    """``|I (*) [-1 2 -1]| + |I (*) [-1 2 -1]^T|``, replicate border."""
    f = as_float(image)
    lx = cv2.filter2D(f, cv2.CV_32F, _M1, borderType=REPLICATE)  # symmetric kernel: conv == corr
    ly = cv2.filter2D(f, cv2.CV_32F, _M1.T, borderType=REPLICATE)
    np.abs(lx, out=lx)
    np.abs(ly, out=ly)
    lx += ly
    return lx


@register("LAPM", family="laplacian")
def lapm(image: np.ndarray, window: int) -> np.ndarray:
    """Modified Laplacian (Nayar 1989): B_W[|Lx| + |Ly|].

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
    ``Lx = I (*) [-1 2 -1]``, ``Ly = I (*) [-1 2 -1]^T`` (a genuinely vertical kernel -- one
    public Python port transposes a 1-D array and filters horizontally twice), replicate border.
    Spec section 1.1 LAPM.

    References
    ----------
    S.K. Nayar, Y. Nakagawa, IEEE PAMI 16(8):824-831, 1994; Pertuz 2013 (LAP2).
    """
    return box_mean_nonneg(_lapm_raw(image), window)


@register("LAPV", family="laplacian")
def lapv(image: np.ndarray, window: int) -> np.ndarray:
    """Variance of Laplacian (Pech-Pacheco et al. 2000): V_W[L].

    Parameters
    ----------
    image : (H, W) float32 array
    window : int
        Local-variance window side W in pixels.

    Returns
    -------
    (H, W) float32 array, >= 0; scales as gain^2.

    Notes
    -----
    ``L`` as in LAPE (alpha = 0.2 MATLAB Laplacian, replicate border); ``FM = V_W[L]``, the
    unbiased local variance with symmetric padding (``stdfilt(L).^2``), no further box mean.
    Spec section 1.1 LAPV.

    References
    ----------
    J.L. Pech-Pacheco et al., Proc. ICPR 2000; Pertuz 2013 (LAP4).
    """
    return local_var(_laplacian(image), window)


@register("LAPD", family="laplacian")
def lapd(image: np.ndarray, window: int) -> np.ndarray:
    """Diagonal Laplacian (Thelen et al. 2009): B_W[|I*M1| + |I*M1'| + |I*M2| + |I*M3|].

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
    ``M1 = [-1 2 -1]``, ``M2 = [0 0 -1; 0 2 0; -1 0 0]/sqrt 2``,
    ``M3 = [-1 0 0; 0 2 0; 0 0 -1]/sqrt 2`` (true convolution, replicate border).  Spec section
    1.1 LAPD.

    References
    ----------
    A. Thelen, S. Frey, S. Hirsch, P. Hering, IEEE TIP 18(1):151-157, 2009; Pertuz 2013 (LAP3 in
    the paper's numbering -- not our 3-D LAP3).
    """
    acc = _lapm_raw(image)
    for k in (_M2, _M3):
        r = conv(image, k)
        np.abs(r, out=r)
        acc += r
    return box_mean_nonneg(acc, window)


def modified_laplacian(image: np.ndarray, step: int = 1, threshold: float = 0.0) -> np.ndarray:
    """Thresholded modified Laplacian ``ML * [ML >= T]`` (Nayar & Nakagawa 1994), per pixel.

    ``ML(x, y) = |2I(x,y) - I(x-s,y) - I(x+s,y)| + |2I(x,y) - I(x,y-s) - I(x,y+s)|``.

    Parameters
    ----------
    image : (H, W) float array
    step : int, default 1
        Sampling step s in pixels.
    threshold : float, default 0
        T in the image's own units; values ``ML < T`` are set to 0.  T = 0 keeps every value.

    Returns
    -------
    (H, W) float32 array, >= 0.

    Notes
    -----
    Border: symmetric padding by s (BAI ``SML.m``); for s = 1 this is edge replication.
    """
    f = as_float(image)
    s = int(step)
    if s < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    k = np.zeros((1, 2 * s + 1), np.float32)
    k[0, 0], k[0, s], k[0, -1] = -1.0, 2.0, -1.0
    lx = cv2.filter2D(f, cv2.CV_32F, k, borderType=SYMMETRIC)
    ly = cv2.filter2D(f, cv2.CV_32F, np.ascontiguousarray(k.T), borderType=SYMMETRIC)
    np.abs(lx, out=lx)
    np.abs(ly, out=ly)
    lx += ly
    if threshold > 0:
        lx[lx < np.float32(threshold)] = 0
    return lx


@register("SML", family="laplacian")
def sml(image: np.ndarray, window: int, threshold: float = 0.0, step: int = 1) -> np.ndarray:
    """Sum of modified Laplacian (Nayar & Nakagawa 1994): W x W box sum of ML * [ML >= T].

    Parameters
    ----------
    image : (H, W) float32 array
        Grey image in [0, 1], radiance or log radiance.
    window : int
        Window side W = 2N + 1 in pixels of the box *sum* (Nayar's form, not a mean).
    threshold : float, default 0
        T, an absolute threshold in the image's own units (see Notes).
    step : int, default 1
        Sampling step s of the modified Laplacian in pixels.

    Returns
    -------
    (H, W) float32 array, >= 0; scales linearly with the gain when T = 0.

    Notes
    -----
    ``SML(i, j) = sum_{|x-i|<=N, |y-j|<=N} ML(x, y) [ML(x, y) >= T]`` with ML from
    :func:`modified_laplacian` (spec section 1.1 SML); box sum with replicate border.  A global
    scale (sum vs mean) does not change depth (argmax, Gaussian fit).

    *Threshold default.*  T = 0, i.e. no thresholding, because a fixed absolute T has no meaning
    across data scales: Bai et al. use T = 5 on 0-255 grey values (= 5/255 ~ 0.0196 for images in
    [0, 1]), which would erase most of the response of a linear radiance map and means something
    else again on log radiance.  T is in data units; set it from the noise floor of your data
    (e.g. a few times the ML of a flat, in-focus-free region).  With T = 0 and s = 1,
    ``SML = W^2 * LAPM`` exactly.

    References
    ----------
    S.K. Nayar, Y. Nakagawa, Shape from focus, IEEE PAMI 16(8):824-831, 1994; X. Bai et al.,
    Information Fusion 22:105-118, 2015 (s = 1, T = 5 on 0-255 data).
    """
    ml = modified_laplacian(image, step, threshold)
    out = box_sum(ml, window)
    np.maximum(out, 0, out=out)
    return out


def wml_kernel(size: int = 17) -> np.ndarray:
    """Bai's un-normalised weight kernel ``H(i, j) = 1 / (1 + d(i, j))``, d the Euclidean distance
    from the kernel centre; ``size`` x ``size`` (odd), float32.  Its sum is ~45.4 for 17 x 17."""
    size = int(size)
    if size < 1 or size % 2 == 0:
        raise ValueError(f"kernel size must be odd and >= 1, got {size}")
    r = size // 2
    t = np.arange(-r, r + 1, dtype=np.float64)
    d = np.hypot(t[:, None], t[None, :])
    return (1.0 / (1.0 + d)).astype(np.float32)


@register("SWML", family="laplacian")
def swml(image: np.ndarray, window: int, threshold: float = 0.0, kernel_size: int = 17) -> np.ndarray:
    """Weighted modified Laplacian (Bai et al. 2015): ML * [ML >= T] correlated with 1/(1+d).

    Parameters
    ----------
    image : (H, W) float32 array
        Grey image in [0, 1], radiance or log radiance.
    window : int
        Accepted for the common operator interface but **not used**: Bai's neighbourhood is the
        ``kernel_size`` x ``kernel_size`` weight kernel.
    threshold : float, default 0
        T in the image's own units, as for :func:`sml` (Bai: T = 5 on 0-255 data).
    kernel_size : int, default 17
        Side of the weight kernel (Bai: 17).

    Returns
    -------
    (H, W) float32 array, >= 0; scales linearly with the gain when T = 0.

    Notes
    -----
    ``WML = ML_T (x) H`` with ``H = 1/(1 + d)`` un-normalised (:func:`wml_kernel`), correlation
    with symmetric border (MATLAB ``imfilter(..., 'symmetric')``), ML with step 1 (spec sections
    1.1 SWML and 3.1).  This is the per-pixel WML map; the "sum" of SWML is the sum of this map
    over a quad-tree block, which the quad-tree code does.  Threshold default 0 for the reasons
    given in :func:`sml`.

    References
    ----------
    X. Bai, Y. Zhang, F. Zhou, B. Xue, Quadtree-based multi-focus image fusion using a weighted
    focus-measure, Information Fusion 22:105-118, 2015.
    """
    ml = modified_laplacian(image, 1, threshold)
    out = cv2.filter2D(ml, cv2.CV_32F, wml_kernel(kernel_size), borderType=SYMMETRIC)
    np.maximum(out, 0, out=out)
    return out


@register("LAP3", family="laplacian", kind="stack")
def lap3(stack: np.ndarray, window: int) -> np.ndarray:
    """Laplacian in a 3-D window (An et al. 2008): LAPM averaged over slices k-1, k, k+1.

    Parameters
    ----------
    stack : (P, H, W) float32 array
        The whole focus stack, slices in focus order.
    window : int
        Box-mean window side W in pixels of the per-slice LAPM.

    Returns
    -------
    (P, H, W) float32 focus volume, >= 0.

    Notes
    -----
    ``F_k = (LAPM_{k-1} + LAPM_k + LAPM_{k+1}) / 3`` for interior slices, ``F_0 = LAPM_0`` and
    ``F_{P-1} = LAPM_{P-1}`` (spec section 1.1 LAP3).  **Bug fix:** FM16 sets the last slice to
    ``LAPM`` of the *first* slice; we use the last slice's own LAPM.  With P = 1 (e.g. when called
    slice by slice, as ``sff.m`` does) LAP3 reduces to LAPM.

    References
    ----------
    Y. An, G. Kang, I.-J. Kim, H.-S. Chung, J. Park, Shape from focus through Laplacian using 3D
    window, Proc. FGCNS 2008; Pertuz 2013 (LAP5).
    """
    s = np.asarray(stack, dtype=np.float32)
    if s.ndim != 3:
        raise ValueError(f"LAP3 needs a (z, y, x) stack, got shape {s.shape}")
    vol = np.empty(s.shape, np.float32)
    for k in range(s.shape[0]):
        vol[k] = lapm(np.ascontiguousarray(s[k]), window)
    if s.shape[0] < 3:
        return vol
    out = vol.copy()
    mid = out[1:-1]
    mid += vol[:-2]
    mid += vol[2:]
    mid *= np.float32(1.0 / 3.0)
    return out
