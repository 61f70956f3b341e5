"""The ``none`` operator; the shared tone-mapping helpers are re-exported here.

The ``none`` operator (:func:`none_tonemap`) is registered here: focus is measured on log
radiance, normalised to [0, 1] with stack-global robust percentiles.

The helpers used by every operator family (:func:`luminance`, :func:`restore_colour`,
:func:`gamma_encode`, :func:`rec709_encode`, :func:`encode`, :func:`guided_filter`,
:func:`relative_epsilon`, :func:`stack_quantiles`, :func:`quantiles`, :func:`as_mask`,
:func:`masked_values`, :func:`log_luminance`) are defined in :mod:`.primitives` and re-exported
here, so ``from hdrsff.tonemap.basic import luminance`` keeps working.
"""
from __future__ import annotations

import numpy as np

from .primitives import (ENCODINGS, REC709, _COUNTS, _QUANTILE_BLOCK, _window_count,  # noqa: F401  (re-exported)
                         _window_mean, as_mask, encode, gamma_encode, guided_filter, log_luminance,
                         luminance, masked_values, quantiles, rec709_encode, relative_epsilon,
                         restore_colour, stack_quantiles)
from .registry import register


# --------------------------------------------------------------------------------------------
# The `none` operator
# --------------------------------------------------------------------------------------------
@register("none", kind="stack", channels="colour", encoding="display", family="basic",
          aliases=("log", "log-radiance"))
def none_tonemap(radiance, *, mask=None, q_lo: float = 0.001, q_hi: float = 0.999,
                 eps_rel: float = 1e-6) -> np.ndarray:
    """No tone mapping: log radiance normalised to [0, 1] with stack-global robust percentiles.

    ``V = clip((log10(C + eps) - P_lo) / (P_hi - P_lo), 0, 1)`` with ``eps = eps_rel * P99.9(L)``
    (as FS-LTMO, ``shared/spec/hdr.md`` section 2.6 step 1) and ``P_lo``, ``P_hi`` the ``q_lo``
    and ``q_hi`` quantiles of ``log10(L + eps)`` over the whole stack (and over ``mask``).  One
    monotone function for every slice, so SFF measures focus on log radiance.

    Parameters
    ----------
    radiance : ndarray, (P, H, W) or (P, H, W, 3)
        Relative radiance.  Colour channels are each mapped with the luminance's
        percentiles, so their ratios survive as differences of logs.
    mask : ndarray of bool, (H, W) or (P, H, W), optional
        Foreground over which the percentiles are taken.
    q_lo, q_hi : float
        Quantile fractions mapped to 0 and 1 (default 0.1 % and 99.9 %).
    eps_rel : float
        ``eps`` relative to the stack's 99.9th percentile of luminance.

    Returns
    -------
    V : ndarray, float32, same shape as ``radiance``, in [0, 1] (already display values).
    """
    rad = np.asarray(radiance, dtype=np.float32)
    if not (rad.ndim == 3 or (rad.ndim == 4 and rad.shape[-1] == 3)):
        raise ValueError(f"radiance must be a (P, H, W) or (P, H, W, 3) stack, got shape {rad.shape}")
    lum = luminance(rad, colour=rad.ndim == 4)
    mask = as_mask(mask, lum.shape)
    if not 0.0 <= q_lo < q_hi <= 1.0:
        raise ValueError(f"need 0 <= q_lo < q_hi <= 1, got q_lo={q_lo}, q_hi={q_hi}")
    eps = relative_epsilon(lum, eps_rel)
    ll = log_luminance(lum, eps)
    lo, hi = stack_quantiles(ll, (q_lo, q_hi), mask)
    span = hi - lo
    if not (lum > 0).any():  # an all-black stack stays black
        return np.zeros(rad.shape, np.float32)
    if not span > 0:  # a flat stack: everything maps to mid-grey rather than dividing by zero
        return np.full(rad.shape, 0.5, np.float32)
    x = log_luminance(rad, eps) if rad.ndim == 4 else ll
    v = (x - np.float32(lo)) * np.float32(1.0 / span)
    return np.clip(v, 0.0, 1.0, out=v)
