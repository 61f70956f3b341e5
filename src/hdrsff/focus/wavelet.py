"""Wavelet-based focus operators (Pertuz 2013 family WAV): WAVS, WAVV, WAVR.

All three use a Daubechies-6 transform with half-point symmetric extension (MATLAB's default
'sym' = PyWavelets ``mode='symmetric'``) and, as Pertuz's ``focusmeasure.m`` (FM16) does with
``wrcoef2``, reconstruct each sub-band *separately to full image size*, so that the result is a
per-pixel map (``shared/spec/focus_measures.md`` sections 0.2 and 1.1/1.2).

Reconstruction of one band = ``pywt.idwt2`` with every other band set to zero (``None``), cropped
to the size of the level below.  For db6 the single-level inverse is either exactly the target
size (even length) or one sample longer (odd length); MATLAB's ``wkeep`` then keeps the first
samples, as the crop ``[:h, :w]`` does.  By linearity the four level-1 reconstructions add up to
the image (perfect reconstruction), which the tests check.

The WAV operators are slower than the 3x3-kernel ones (several full-size inverse transforms)
but need no per-pixel loop.  PyWavelets keeps float32 inputs in float32.
"""
from __future__ import annotations

import numpy as np

from ._filters import as_float, box_mean, local_var
from .registry import register

__all__ = ["wavs", "wavv", "wavr", "level1_bands", "approximations"]

WAVELET = "db6"
MODE = "symmetric"


def _rec(coeffs, shape) -> np.ndarray:
    """Single-level inverse of ``(cA, (cH, cV, cD))`` (``None`` = zero band), cropped to ``shape``."""
    import pywt  # imported when a wavelet operator runs (0.15 s; not on the default path)

    r = pywt.idwt2(coeffs, WAVELET, mode=MODE)
    return np.ascontiguousarray(r[: shape[0], : shape[1]], dtype=np.float32)


def _decompose(f: np.ndarray, levels: int):
    """``[(cA_1, details_1), ..., (cA_L, details_L)]`` and the array shapes of levels 0..L."""
    import pywt

    out, shapes = [], [f.shape]
    ca = f
    for _ in range(int(levels)):
        ca, det = pywt.dwt2(ca, WAVELET, mode=MODE)
        out.append((ca, det))
        shapes.append(ca.shape)
    return out, shapes


def _details(level1, shape):
    """Full-size reconstructions ``(H, V, D)`` of the level-1 detail coefficients."""
    ch, cv, cd = level1[1]
    return (
        _rec((None, (ch, None, None)), shape),
        _rec((None, (None, cv, None)), shape),
        _rec((None, (None, None, cd)), shape),
    )


def _approximation(levels, shapes, k: int) -> np.ndarray:
    """Full-size reconstruction of the level-k approximation coefficients alone."""
    r = levels[k - 1][0]
    for lev in range(k, 0, -1):  # up through levels k-1, ..., 0, cropping to each size
        r = _rec((r, (None, None, None)), shapes[lev - 1])
    return r


def level1_bands(image: np.ndarray):
    """Full-size reconstructions ``(A1, H, V, D)`` of the one-level db6 decomposition of ``image``.

    ``A1 + H + V + D == image`` up to float32 round-off.  H, V, D are MATLAB's
    ``wrcoef2('h'|'v'|'d', C, S, 'db6', 1)`` and A1 is ``wrcoef2('a', C, S, 'db6', 1)``; the
    arrays are signed (the operators take absolute values).
    """
    f = as_float(image)
    levels, shapes = _decompose(f, 1)
    return (_approximation(levels, shapes, 1),) + _details(levels[0], f.shape)


def approximations(image: np.ndarray, levels: int = 3):
    """Full-size reconstructions ``[A1, ..., A_levels]`` of the db6 approximations, each from its
    approximation coefficients alone (MATLAB ``wrcoef2('a', C, S, 'db6', k)``)."""
    f = as_float(image)
    dec, shapes = _decompose(f, levels)
    return [_approximation(dec, shapes, k) for k in range(1, int(levels) + 1)]


@register("WAVS", family="wavelet")
def wavs(image: np.ndarray, window: int) -> np.ndarray:
    """Sum of wavelet coefficients (Yang & Nelson 2003): B_W[|H| + |V| + |D|].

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
    H, V, D: the level-1 db6 detail bands (symmetric extension), each reconstructed to full size
    (:func:`level1_bands`); spec section 1.1 WAVS.  The paper-level definition sums |detail
    coefficients| in the wavelet domain; reconstruct-then-box-filter is FM16's per-pixel analogue.

    References
    ----------
    G. Yang, B.J. Nelson, Proc. IROS 2003, 2143-2148; Pertuz 2013 (WAV1).
    """
    f = as_float(image)
    levels, _ = _decompose(f, 1)
    h, v, d = _details(levels[0], f.shape)
    acc = np.abs(h)
    acc += np.abs(v)
    acc += np.abs(d)
    out = box_mean(acc, window)
    np.maximum(out, 0, out=out)
    return out


@register("WAVV", family="wavelet")
def wavv(image: np.ndarray, window: int) -> np.ndarray:
    """Variance of wavelet coefficients (Yang & Nelson 2003): V_W[|H|] + V_W[|V|] + V_W[|D|].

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
    Same full-size level-1 bands as WAVS, absolute values, unbiased local variance with symmetric
    padding (``stdfilt(.).^2``); spec section 1.1 WAVV.  (The whole-image branch of FM16/FEX
    squares only the first std -- a typo; the per-pixel form here has no such issue.)

    References
    ----------
    G. Yang, B.J. Nelson, Proc. IROS 2003; Pertuz 2013 (WAV2).
    """
    f = as_float(image)
    levels, _ = _decompose(f, 1)
    h, v, d = _details(levels[0], f.shape)
    out = local_var(np.abs(h), window)
    out += local_var(np.abs(v), window)
    out += local_var(np.abs(d), window)
    return out


@register("WAVR", family="wavelet")
def wavr(image: np.ndarray, window: int, eps: float = 1e-6) -> np.ndarray:
    """Ratio of wavelet coefficients (Xie et al. 2006): B_W[H^2 + V^2 + D^2] / B_W[A^2].

    Parameters
    ----------
    image : (H, W) float32 array
    window : int
        Box-mean window side W in pixels.
    eps : float, default 1e-6
        Relative regulariser of the denominator: ``B_W[A^2] + eps * mean(B_W[A^2]) + tiny``, so a
        black (all-zero) image gives 0 instead of 0/0 and the ratio stays gain invariant.

    Returns
    -------
    (H, W) float32 array, >= 0; invariant to the gain (a ratio of energies).

    Notes
    -----
    Three-level db6 decomposition; H, V, D = level-1 detail bands reconstructed to full size;
    ``A = |A1| + |A2| + |A3|``, the reconstructed approximations of levels 1 to 3
    (:func:`approximations`); ``FM = B_W[H^2+V^2+D^2] / B_W[A^2]`` (spec section 1.2 WAVR).
    The whole-image variant of FM16 divides by mean(A) rather than mean(A^2); the per-pixel ratio
    of energies is used here.

    Not shift invariant: the denominator is an intensity energy, so on data that cross zero (log
    radiance around 0) the ratio is inflated where A ~ 0.  Prefer WAVS/WAVV there, or offset the data.

    References
    ----------
    H. Xie, W. Rong, L. Sun, Proc. IEEE ICMA 2006, 2061-2066; Pertuz 2013 (WAV3).
    """
    f = as_float(image)
    dec, shapes = _decompose(f, 3)
    h, v, d = _details(dec[0], f.shape)
    num = h * h
    num += v * v
    num += d * d
    num = box_mean(num, window)
    np.maximum(num, 0, out=num)
    a = np.zeros_like(f)
    for k in (1, 2, 3):
        a += np.abs(_approximation(dec, shapes, k))
    den = box_mean(a * a, window)
    np.maximum(den, 0, out=den)
    den += np.float32(eps * float(den.mean(dtype=np.float64)) + np.finfo(np.float32).tiny)
    num /= den
    return num
