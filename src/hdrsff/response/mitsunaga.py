"""Mitsunaga & Nayar's calibration: :func:`calibrate_mitsunaga`.

Mitsunaga & Nayar 1999 (CVPR), "Radiometric self calibration": a polynomial inverse response fitted to
ratios of consecutive exposures (spec 1.3).
"""
from __future__ import annotations

import numpy as np

from .curve import MID, N_VALUES, Response, enforce_monotone
from .sampling import _as_masks, _as_stacks, _random_pixels


def _mn_pairs(z, t, lo, hi):
    """Consecutive-exposure pairs of normalised values: (Ma, Mb, R, pair_id) with t_a < t_b, R = t_a/t_b."""
    order = np.argsort(t, axis=1, kind="stable")
    zs = np.take_along_axis(z, order, axis=1).astype(np.float64)
    ts = np.take_along_axis(t, order, axis=1)
    ma, mb = zs[:, :-1], zs[:, 1:]
    r = ts[:, :-1] / ts[:, 1:]
    ok = (ma >= lo) & (ma <= hi) & (mb >= lo) & (mb <= hi) & (r < 1.0)
    # one ratio per distinct pair of exposure times (shared by all pixels and slices that used it)
    pairs = np.stack([ts[:, :-1][ok], ts[:, 1:][ok]], axis=1)
    pid = np.unique(pairs, axis=0, return_inverse=True)[1].ravel() if pairs.size else np.zeros(0, np.intp)
    return ma[ok] / 255.0, mb[ok] / 255.0, r[ok], pid


def _mn_design(ma, mb, r, max_order):
    """Columns d_n = M_a^n - R M_b^n, n = 0..max_order (float64)."""
    n = int(max_order) + 1
    pa = np.cumprod(np.concatenate([np.ones((ma.size, 1)), np.repeat(ma[:, None], n - 1, 1)], 1), 1)
    pb = np.cumprod(np.concatenate([np.ones((mb.size, 1)), np.repeat(mb[:, None], n - 1, 1)], 1), 1)
    return pa - r[:, None] * pb


def _mn_fit(d, order):
    """Least-squares coefficients c_0..c_N (N = order) with sum c = 1 (f(1) = 1).  Returns (c, rms)."""
    dn = d[:, order]
    a = d[:, :order] - dn[:, None]
    c, *_ = np.linalg.lstsq(a, -dn, rcond=None)
    c = np.append(c, 1.0 - c.sum())
    res = d[:, : order + 1] @ c
    return c, float(np.sqrt(np.mean(res ** 2)))


def calibrate_mitsunaga(stacks, exposures_s, *, order=None, max_order=10, update_ratios=False, iterations=10,
                        low=3, high=250, max_pixels=20_000, seed=0, mask=None) -> Response:
    """Recover the inverse response as a polynomial, after Mitsunaga & Nayar 1999 (spec 1.3).

    ``I(M) = sum_{n=0}^{N} c_n M^n`` with ``M = z/255`` and ``I(1) = 1``; the coefficients minimise

        sum_q sum_p [I(M_{p,q}) - R_{q,q+1} I(M_{p,q+1})]^2,   R_{q,q+1} = t_q / t_{q+1},

    over consecutive exposures (sorted by time) of every sampled pixel, a linear least-squares problem once
    ``c_N = 1 - sum_{n<N} c_n`` is substituted.

    Parameters
    ----------
    stacks, exposures_s, mask : as :func:`~hdrsff.response.calibrate_debevec`.
    order : int, optional
        Polynomial degree N.  ``None`` tries 2..``max_order`` and keeps the degree of smallest rms
        residual, the paper's rule.
    update_ratios : bool
        Re-estimate each exposure ratio as ``sum_p I(M_q) / sum_p I(M_{q+1})`` and refit, ``iterations``
        times (the paper's loop, for inexact exposure times).  Off by default: the times are known.
    low, high : int
        Values outside ``[low, high]`` are not used (clipping and the noise floor; HT drops M < 0.01).
    max_pixels : int or None
        Random pixels used (seeded).

    Notes
    -----
    The fit minimises absolute (not relative) errors in ``I``, as in the paper, so dark values are fitted
    less accurately in stops than by Debevec's log-domain system.  Where the polynomial is not positive
    (possible near 0) it is floored at ``1e-6 I(255)`` before taking logs, then made strictly increasing.
    """
    st, times = _as_stacks(stacks, exposures_s)
    masks = _as_masks(mask, st)
    rng = np.random.default_rng(seed)
    z, t = _random_pixels(st, times, masks, max_pixels, rng)
    m_all = np.arange(N_VALUES) / 255.0
    g_all = []
    for c in range(z.shape[-1]):
        ma, mb, r, pid = _mn_pairs(z[..., c], t, low, high)
        if ma.size < (max_order + 2):
            raise ValueError("too few unclipped pairs of consecutive exposures for Mitsunaga-Nayar")
        degrees = [int(order)] if order is not None else list(range(2, int(max_order) + 1))
        best = None
        d_all = _mn_design(ma, mb, r, max(degrees))
        for deg in degrees:
            rr, d = r, d_all
            for _ in range(int(iterations) if update_ratios else 1):
                coef, rms = _mn_fit(d, deg)
                if not update_ratios:
                    break
                ia = np.polynomial.polynomial.polyval(ma, coef)
                ib = np.polynomial.polynomial.polyval(mb, coef)
                num = np.bincount(pid, weights=ia)
                den = np.bincount(pid, weights=ib)
                ratio = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
                rr = ratio[pid]
                d = _mn_design(ma, mb, rr, deg)
            if best is None or rms < best[1] * (1 - 1e-9):
                best = (coef, rms)
        i_lin = np.polynomial.polynomial.polyval(m_all, best[0])
        i_lin = np.maximum(i_lin, 1e-6 * max(i_lin[-1], 1e-300))
        g = np.log(i_lin)
        g_all.append(g - g[MID])
    return Response(enforce_monotone(np.stack(g_all, axis=1)), method="mitsunaga")
