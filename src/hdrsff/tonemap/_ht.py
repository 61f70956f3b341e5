"""Statistics the HDR Toolbox operators share (one implementation for :mod:`.global_ops` and :mod:`.local_ops`).

Source: the HDR Toolbox (F. Banterle), HT-old fork ``stoneyang/HDR_Toolbox``, ``source_code/Tmo/util/``:
``MaxQuart.m`` (:func:`max_quart`), ``logMean.m`` (:func:`log_mean`), ``ReinhardAlpha.m``
(:func:`reinhard_alpha`) and ``ReinhardWhitePoint.m`` (:func:`reinhard_white_point`);
``shared/spec/hdr.md`` section 2.1 (conventions) and 2.2 (operators 9 and 10, Reinhard).
All statistics are accumulated in float64, as MATLAB's doubles.
"""
from __future__ import annotations

import math

import numpy as np

HT_LOGMEAN_DELTA = 1e-6
"""Offset of HT ``Tmo/util/logMean.m``: ``exp(mean(ln(L + delta)))``.  (``shared/spec/hdr.md``
2.1 writes 1e-8; every stored HT-old revision of ``logMean.m`` we read uses 1e-6.)"""

REINHARD_QUANTILES = (0.01, 0.99)
"""``Lmin``, ``Lmax`` of HT ``ReinhardAlpha.m`` / ``ReinhardWhitePoint.m``: the 1 % and 99 %
``MaxQuart`` quantiles (spec section 2.2; one HT-old revision of ``ReinhardWhitePoint.m`` reads
11 %, HT-new uses min / max)."""

REINHARD_DEFAULT_KEY = 0.18
"""Reinhard's middle grey, the key of an image whose 1 % and 99 % quantiles coincide."""


def stat_values(a: np.ndarray, mask) -> np.ndarray:
    """The pixels statistics are taken over: all of ``a`` (flattened), or those inside ``mask``.

    ``mask`` must have ``a``'s shape (an (H, W) mask for one frame) and select at least one pixel.
    """
    a = np.asarray(a)
    if mask is None:
        return a.reshape(-1)
    m = np.asarray(mask).astype(bool, copy=False)
    if m.shape != a.shape:
        raise ValueError(f"mask of shape {m.shape} does not match the frame {a.shape}")
    if not m.any():
        raise ValueError("mask selects no pixel")
    return a[m]


def max_quart(values, p: float) -> float:
    """The ``p`` quantile as HT ``util/MaxQuart.m`` takes it: sort, element ``round(n p)`` (1-based).

    Parameters
    ----------
    values : array_like
        Any shape (flattened).
    p : float
        Fraction; clamped to [0, 1] as ``MaxQuart`` does.

    Returns
    -------
    float
        ``sorted(values)[clip(round(n p), 1, n) - 1]`` with MATLAB rounding (half away from
        zero), found with :func:`numpy.partition` (no full sort); no interpolation between order
        statistics (spec section 2.1).
    """
    v = np.asarray(values).reshape(-1)
    if v.size == 0:
        raise ValueError("max_quart of an empty array")
    p = float(p)
    if math.isnan(p):
        raise ValueError("p must be a number, got NaN")
    p = min(max(p, 0.0), 1.0)
    idx = min(max(int(math.floor(v.size * p + 0.5)), 1), v.size) - 1
    return float(np.partition(v, idx)[idx])


def log_mean(values, delta: float = HT_LOGMEAN_DELTA) -> float:
    """HT ``Tmo/util/logMean.m``: the log-average ``exp(mean(ln(L + delta)))``, in float64.

    Negative values (merge noise) count as 0.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        raise ValueError("log_mean of an empty array")
    return float(np.exp(np.mean(np.log(np.maximum(v, 0.0) + float(delta)))))


def _log2_range(values) -> tuple[float, float]:
    """``(log2(Lmin + 1e-9), log2(Lmax + 1e-9))`` with the :data:`REINHARD_QUANTILES`."""
    lo_q, hi_q = REINHARD_QUANTILES
    return math.log2(max_quart(values, lo_q) + 1e-9), math.log2(max_quart(values, hi_q) + 1e-9)


def reinhard_alpha(values) -> float:
    """Automatic key, HT ``Tmo/util/ReinhardAlpha.m`` (Reinhard 2002, JGT, "parameter estimation").

    ``alpha = 0.18 * 4^((2 log2 Lav - log2 Lmin - log2 Lmax) / (log2 Lmax - log2 Lmin))`` with
    ``Lav = logMean(L)`` and ``Lmin``, ``Lmax`` the 1 % and 99 % ``MaxQuart`` quantiles (each
    ``+ 1e-9`` inside the log).  An image without range (``Lmin = Lmax``) gets 0.18 (HT divides
    by zero).
    """
    v = np.asarray(values).reshape(-1)
    lo, hi = _log2_range(v)
    if not hi > lo:
        return REINHARD_DEFAULT_KEY
    lav = math.log2(log_mean(v) + 1e-9)
    return REINHARD_DEFAULT_KEY * 4.0 ** ((2.0 * lav - lo - hi) / (hi - lo))


def reinhard_white_point(values) -> float:
    """Automatic white point, HT ``Tmo/util/ReinhardWhitePoint.m``: ``1.5 * 2^(log2 Lmax - log2 Lmin - 5)``.

    ``Lmin``, ``Lmax`` as in :func:`reinhard_alpha`.
    """
    lo, hi = _log2_range(np.asarray(values).reshape(-1))
    return 1.5 * 2.0 ** (hi - lo - 5.0)
