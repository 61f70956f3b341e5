"""Motion models and the 2 x 3 affine maps they produce.

:data:`MODELS` names the models a slice pair is fitted with.  A map is a 2 x 3 matrix acting on
column vectors ``(x, y, 1)``, from one pixel grid to another (x = column, pixel centres at
integers).  Here: the homogeneous form and composition of maps, a map re-expressed on resampled
grids, its scale, the distance of two maps at the corners of a grid (:func:`corner_error`), and
each model's parameter fields and parameter steps for the Gauss-Newton fit.
"""
from __future__ import annotations

import math

import numpy as np

MODELS = ("translation", "euclidean", "scale", "similarity", "affine")
"""Motion models: shift (2 DOF), rotation + shift (3), scale + shift (3), similarity (4), affine (6)."""


def _h(m) -> np.ndarray:
    """2 x 3 -> 3 x 3 homogeneous."""
    out = np.eye(3)
    out[:2] = np.asarray(m, np.float64)[:2]
    return out


def _compose(outer, inner) -> np.ndarray:
    """The map ``x -> outer(inner(x))``, 2 x 3."""
    return (_h(outer) @ _h(inner))[:2]


def _rescale(m, fx: float, fy: float | None = None) -> np.ndarray:
    """Express a map between full-resolution grids on grids resampled by ``fx`` (x), ``fy`` (y).

    ``cv2.resize`` (``INTER_AREA`` and ``INTER_LINEAR``) places pixel centres so that
    ``x_s = f (x + 0.5) - 0.5``; with ``S = [[fx, 0, 0.5 fx - 0.5], [0, fy, 0.5 fy - 0.5]]``
    the map becomes ``S M S^-1``.
    """
    fy = fx if fy is None else fy
    s = np.array([[fx, 0.0, 0.5 * fx - 0.5], [0.0, fy, 0.5 * fy - 0.5]])
    return (_h(s) @ _h(m) @ np.linalg.inv(_h(s)))[:2]


def _scale_of(m) -> float:
    return float(math.sqrt(abs(np.linalg.det(np.asarray(m, np.float64)[:, :2]))))


def corner_error(m_est, m_true, shape) -> float:
    """Largest distance (px) between two maps' images of the four corners of an ``(H, W)`` grid."""
    h, w = shape
    c = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], np.float64).T
    d = (np.asarray(m_est, np.float64)[:2] - np.asarray(m_true, np.float64)[:2]) @ c
    return float(np.sqrt((d * d).sum(axis=0)).max())


def _model_fields(model: str, X: np.ndarray, Y: np.ndarray):
    """Displacement fields of the model's parameters (centred coordinates ``X, Y``)."""
    one, zero = None, None
    if model == "translation":
        return [(one, zero), (zero, one)]
    if model == "euclidean":
        return [(one, zero), (zero, one), (-Y, X)]
    if model == "scale":
        return [(one, zero), (zero, one), (X, Y)]
    if model == "similarity":
        return [(one, zero), (zero, one), (X, Y), (-Y, X)]
    return [(one, zero), (zero, one), (X, zero), (Y, zero), (zero, X), (zero, Y)]


def _increment(model: str, d, c) -> np.ndarray:
    """The 2 x 3 increment ``u(x) = dt + D (x - c)`` of parameter step ``d``."""
    dt = np.array(d[:2], np.float64)
    if model == "translation":
        D = np.zeros((2, 2))
    elif model == "euclidean":
        D = np.array([[0.0, -d[2]], [d[2], 0.0]])
    elif model == "scale":
        D = np.array([[d[2], 0.0], [0.0, d[2]]])
    elif model == "similarity":
        D = np.array([[d[2], -d[3]], [d[3], d[2]]])
    else:
        D = np.array([[d[2], d[3]], [d[4], d[5]]])
    return np.concatenate([D, (dt - D @ c)[:, None]], axis=1)
