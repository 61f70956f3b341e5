"""Debevec & Malik's least-squares system for one channel (the ``gsolve`` of their appendix).

Debevec & Malik 1997 (SIGGRAPH), "Recovering high dynamic range radiance maps from photographs": the
curve ``g`` and the log radiances ``ln E_i`` minimise the weighted squared residuals of
``g(Z_ij) = ln E_i + ln t_ij`` (hat weights) plus a second-difference smoothness prior, with
``g(128) = 0``.  :func:`_normal_system` builds the data term with the ``ln E`` block eliminated (shared
with the log-slope model of :mod:`hdrsff.response.logslope`); :func:`_gsolve` adds the prior and solves.
"""
from __future__ import annotations

import math

import numpy as np

from .curve import MID, N_VALUES
from .sampling import hat_weights


def _gsolve(z, log_t, smoothness):
    """Solve Debevec's system for one channel.  z: (N,P) uint8, log_t: (N,P).  Returns g (256,)."""
    w_lut = hat_weights()
    if not ((w_lut[z] > 0).sum(axis=1) >= 2).any():  # a sample seen in fewer than 2 usable exposures says nothing
        raise ValueError("no sample is inside (0, 255) in two exposures: cannot calibrate")
    # Least squares over the unknowns [ln E_0 .. ln E_{N-1}, g(0) .. g(255)] of the rows
    #   data:       w_ij (g(Z_ij) - ln E_i) = w_ij ln t_ij
    #   scale:      g(128) = 0
    #   smoothness: lam w(z) (g(z-1) - 2 g(z) + g(z+1)) = 0,  z = 1..254
    # by its normal equations, the ln E block eliminated exactly (_normal_system).
    h, rhs, rows_used = _normal_system(z, log_t, w_lut)
    lam = float(smoothness) * math.sqrt(rows_used / (N_VALUES - 2))
    zz = np.arange(1, N_VALUES - 1)
    lap = np.zeros((zz.size, N_VALUES))
    ws = lam * w_lut[zz]
    lap[np.arange(zz.size), zz - 1] = ws
    lap[np.arange(zz.size), zz] = -2.0 * ws
    lap[np.arange(zz.size), zz + 1] = ws
    h += lap.T @ lap
    g = np.linalg.solve(h, rhs)
    return g - g[MID]


def _normal_system(z, log_t, w_lut):
    """Debevec's data term with the ``ln E`` block eliminated: (A, rhs, rows) such that the weighted
    squared residual of a curve ``g`` (each pixel at its best ``ln E``) is ``g A g - 2 rhs g + const``;
    ``A`` includes the scale row ``g(128) = 0``.  z: (N,P) uint8, log_t: (N,P), w_lut: (256,).

    The normal equations' ln E block is diagonal (``D_i = sum_j w_ij^2``), so it is eliminated exactly
    (Schur complement): ``A = H_gg - B D^-1 B^T``, ``rhs = c_g + B D^-1 f``, a dense 256 x 256 system,
    with ``B[k, i] = sum_j [Z_ij = k] w_ij^2``, ``f_i = -sum_j w_ij^2 ln t_ij``,
    ``c_g[k] = sum_{Z_ij = k} w_ij^2 ln t_ij``."""
    w = w_lut[z]
    keep = (w > 0).sum(axis=1) >= 2
    z, log_t, w = z[keep], log_t[keep], w[keep]
    n, p = z.shape
    w2 = w * w
    zf = z.ravel().astype(np.int64)
    d = w2.sum(axis=1)
    f = -(w2 * log_t).sum(axis=1)
    b = np.zeros((N_VALUES, n))
    np.add.at(b, (zf, np.repeat(np.arange(n), p)), w2.ravel())
    h = np.diag(np.bincount(zf, weights=w2.ravel(), minlength=N_VALUES))
    c = np.bincount(zf, weights=(w2 * log_t).ravel(), minlength=N_VALUES)
    bd = b / np.maximum(d, 1e-300)
    a = h - bd @ b.T
    a[MID, MID] += 1.0
    return a, c + bd @ f, int((w > 0).sum())
