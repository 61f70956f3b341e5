"""The log-slope model of the response for one channel: a P-spline of ``dz / d ln X``.

The curve ``g`` is parametrised by its log slope ``h(z) = dz/d ln X = 1/g'(z)``, a uniform cubic
B-spline with a third-difference penalty (Eilers & Marx 1996, "Flexible smoothing with B-splines and
penalties"), and fitted to Debevec & Malik's data term (:func:`hdrsff.response.gsolve._normal_system`)
by Levenberg-Marquardt, starting from Debevec's curve.  The penalty leaves quadratic ``h`` free: gamma
curves with a black level and logistic-in-log S-curves are not penalised.  Values below
:data:`SLOPE_FLOOR` follow Debevec's curve.  Used by :func:`hdrsff.response.calibrate_debevec` with
``model="slope"`` and by :func:`hdrsff.response.calibrate_slope`.
"""
from __future__ import annotations

import numpy as np

from .curve import MID, N_VALUES, enforce_monotone
from .gsolve import _gsolve, _normal_system
from .sampling import hat_weights

SLOPE_FLOOR = 24
"""Values below this carry no weight in the log-slope model (black level plus read noise of typical cameras)."""
SLOPE_BASIS = 12
SLOPE_SMOOTHNESS = 1.0


def _bspline_basis(x, lo, hi, k):
    """(len(x), k) uniform cubic B-spline basis on [lo, hi] (k >= 4), after Eilers & Marx 1996."""
    nseg = k - 3
    u = np.clip((np.asarray(x, np.float64) - lo) / (hi - lo) * nseg, 0.0, nseg - 1e-9)
    i = np.floor(u).astype(np.intp)
    t = u - i
    w = np.stack([(1 - t) ** 3, 3 * t ** 3 - 6 * t ** 2 + 4, -3 * t ** 3 + 3 * t ** 2 + 3 * t + 1, t ** 3], 1) / 6.0
    b = np.zeros((u.size, k))
    for j in range(4):
        b[np.arange(u.size), i + j] = w[:, j]
    return b


def _slope_integrator(lo, hi):
    """(256, hi - lo) matrix S: ``g = S @ (1 / h)`` with ``h`` sampled at ``lo + 0.5 .. hi - 0.5``,
    ``g(128) = 0``, and ``g`` continued with its end slopes outside ``[lo, hi]``."""
    m = hi - lo
    s = np.zeros((N_VALUES, m))
    for z in range(N_VALUES):
        zc = min(max(z, lo), hi)
        if zc > MID:
            s[z, MID - lo:zc - lo] = 1.0
        elif zc < MID:
            s[z, zc - lo:MID - lo] = -1.0
    below = np.arange(lo)
    s[below, 0] -= lo - below
    above = np.arange(hi + 1, N_VALUES)
    s[above, m - 1] += above - hi
    return s


def _fit_log_slope(a, rhs, lo, hi, lam, g0, k, iterations=30):
    """Fit ``g`` through its log slope ``h(z) = dz/d ln X = 1/g'(z)``, a cubic P-spline of ``k``
    coefficients on ``[lo, hi]`` with a third-difference penalty ``lam`` (null space: quadratic ``h``),
    minimising ``g A g - 2 rhs g`` by Levenberg-Marquardt from the curve ``g0``."""
    y = np.arange(lo, hi) + 0.5
    bm = _bspline_basis(y, lo, hi, k)
    s = _slope_integrator(lo, hi)
    dm = np.diff(np.eye(k), 3, axis=0)
    pen = lam * (dm.T @ dm)
    h0 = 1.0 / np.maximum(np.diff(g0)[lo:hi], 1e-4)
    c = np.linalg.lstsq(bm, h0, rcond=None)[0]
    if np.any(bm @ c <= 0):
        c = np.full(k, float(np.median(h0)))

    def cost(cc):
        hh = bm @ cc
        if np.any(hh <= 0):
            return np.inf, None
        gg = s @ (1.0 / hh)
        return gg @ a @ gg - 2.0 * rhs @ gg + cc @ pen @ cc, gg

    f0, g = cost(c)
    mu = 1e-4
    for _ in range(iterations):
        hh = bm @ c
        jac = s @ (-(bm / (hh * hh)[:, None]))  # dg/dc
        hess = jac.T @ a @ jac + pen
        grad = jac.T @ (a @ g - rhs) + pen @ c
        diag = np.diag(np.diag(hess) + 1e-12)
        while True:
            step = -np.linalg.solve(hess + mu * diag, grad)
            f1, g1 = cost(c + step)
            if f1 <= f0 or mu > 1e10:
                break
            mu *= 10.0
        if not f1 <= f0:
            break
        done = f0 - f1 <= 1e-10 * abs(f0) + 1e-12
        c, f0, g, mu = c + step, f1, g1, max(mu / 5.0, 1e-9)
        if done:
            break
    return g


def _gsolve_slope(z, log_t, smoothness, floor=SLOPE_FLOOR, k=SLOPE_BASIS, lam=SLOPE_SMOOTHNESS):
    """The log-slope model for one channel: values ``>= floor`` fitted by :func:`_fit_log_slope`
    (started from Debevec's curve), values below it follow Debevec's curve, joined at ``floor``."""
    g0 = enforce_monotone(_gsolve(z, log_t, smoothness))
    w = hat_weights()
    w[:floor] = 0.0
    used = z[(w[z] > 0).sum(axis=1) >= 2].ravel()
    cnt = np.bincount(used[used >= floor], minlength=N_VALUES)  # values that carry weight
    have = np.flatnonzero(cnt >= 3)
    if have.size < 16 or have[-1] - have[0] < 32 or not have[0] < MID < have[-1]:
        return g0  # too few values above the floor for the model: keep Debevec's curve
    lo, hi = int(have[0]), int(min(have[-1], N_VALUES - 2))
    a, rhs, rows = _normal_system(z, log_t, w)
    g = _fit_log_slope(a, rhs, lo, hi, lam * rows, g0, k)
    g = g - g[MID]
    g[:lo] = g0[:lo] - g0[lo] + g[lo]
    return g


def _held_out_cost(z, log_t, g, floor=SLOPE_FLOOR):
    """Weighted squared consistency residual of ``g`` on samples (values >= ``floor``, hat weights)."""
    w = hat_weights()
    w[:floor] = 0.0
    a, rhs, _ = _normal_system(z, log_t, w)
    a[MID, MID] -= 1.0
    ww = w[z] ** 2
    keep = (w[z] > 0).sum(axis=1) >= 2
    const = (ww * log_t ** 2)[keep].sum() - (((ww * log_t).sum(1)) ** 2 / np.maximum(ww.sum(1), 1e-300))[keep].sum()
    return float(g @ a @ g - 2.0 * rhs @ g + const)
