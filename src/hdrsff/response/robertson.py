"""Robertson, Borman & Stevenson's calibration: :func:`calibrate_robertson`.

Robertson, Borman & Stevenson 1999/2003 ("Dynamic range improvement through multiple exposures";
"Estimation-theoretic approach to dynamic range enhancement using multiple exposures"): alternating
estimation of the irradiances and of ``I(m) = f^-1(m)`` with Gaussian weights (spec 1.2).
"""
from __future__ import annotations

import numpy as np

from .curve import MID, N_VALUES, Response, enforce_monotone
from .sampling import _as_masks, _as_stacks, _random_pixels, robertson_weights


def _fill_missing_log(i_lin, have):
    """Interpolate I(m) (in log) at values that never occurred, extrapolating linearly in log."""
    z = np.arange(N_VALUES, dtype=np.float64)
    good = have & (i_lin > 0)
    if good.sum() < 2:
        raise ValueError("too few distinct values to estimate a response")
    lg = np.log(np.where(good, i_lin, 1.0))
    zg, lgg = z[good], lg[good]
    out = np.interp(z, zg, lgg)
    # linear extrapolation in log beyond the observed ends
    lo, hi = zg[0], zg[-1]
    if lo > 0:
        k = min(4, zg.size - 1)
        slope = (lgg[k] - lgg[0]) / (zg[k] - zg[0])
        out[z < lo] = lgg[0] + slope * (z[z < lo] - lo)
    if hi < N_VALUES - 1:
        k = min(4, zg.size - 1)
        slope = (lgg[-1] - lgg[-1 - k]) / (zg[-1] - zg[-1 - k])
        out[z > hi] = lgg[-1] + slope * (z[z > hi] - hi)
    return out


def calibrate_robertson(stacks, exposures_s, *, iterations=30, tol=1e-4, max_pixels=200_000, seed=0,
                        mask=None) -> Response:
    """Recover the inverse response with Robertson, Borman & Stevenson's iteration (spec 1.2).

    With ``I(m) = f^-1(m)`` and Gaussian weights ``w`` (:func:`robertson_weights`), alternate

        x_i  <- sum_j w(y_ij) t_ij I(y_ij) / sum_j w(y_ij) t_ij^2
        I(m) <- mean of t_ij x_i over all (i, j) with y_ij = m

    then normalise ``I(128) = 1``, starting from the linear ``I(m) = m/128`` (as OpenCV), until the largest
    change of ``ln I`` over the values that occur is below ``tol`` or after ``iterations`` passes.  All
    usable pixels of all slices take part (up to ``max_pixels``, a random subset; ``None`` for all).

    Parameters
    ----------
    stacks, exposures_s, mask : as :func:`~hdrsff.response.calibrate_debevec`.
    iterations : int
        Maximum number of passes (OpenCV's default is 30).
    tol : float
        Convergence threshold on ``max |delta ln I|``.
    max_pixels : int or None
        Cap on the number of pixels (for speed); drawn with ``seed``.

    Notes
    -----
    Values that never occur are interpolated in ``ln I`` from their neighbours (OpenCV divides by a zero
    count there, issue #18180).  Unlike OpenCV, any number of channels is supported.
    """
    st, times = _as_stacks(stacks, exposures_s)
    masks = _as_masks(mask, st)
    rng = np.random.default_rng(seed)
    z, t = _random_pixels(st, times, masks, max_pixels, rng)
    w_lut = robertson_weights()
    g_all = []
    for c in range(z.shape[-1]):
        y = z[..., c].astype(np.intp)
        w = w_lut[y]
        wt2 = (w * t * t).sum(axis=1)
        ok = wt2 > 0
        y, w, tt, wt2 = y[ok], w[ok], t[ok], wt2[ok]
        yf = y.ravel()
        cnt = np.bincount(yf, minlength=N_VALUES).astype(np.float64)
        have = cnt > 0
        i_lin = np.arange(N_VALUES, dtype=np.float64) / MID
        i_lin[0] = 0.5 / MID
        lg_old = np.log(i_lin)
        for _ in range(int(iterations)):
            x = (w * tt * i_lin[y]).sum(axis=1) / wt2
            s = np.bincount(yf, weights=(tt * x[:, None]).ravel(), minlength=N_VALUES)
            i_new = np.where(have, s / np.maximum(cnt, 1), 0.0)
            lg = _fill_missing_log(i_new, have)
            lg -= lg[MID]
            i_lin = np.exp(lg)
            delta = np.max(np.abs(lg - lg_old)[have])
            lg_old = lg
            if delta < tol:
                break
        g_all.append(lg_old)
    return Response(enforce_monotone(np.stack(g_all, axis=1)), method="robertson")
