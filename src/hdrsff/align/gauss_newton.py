"""Gauss-Newton (Lucas-Kanade) fit of a motion model between two registration images (:func:`_lk`).

Weighted, forward-additive, with the ESM gradient (the mean of both images' gradients) and a
gain; optional Cauchy re-weighting of the residuals; the bicubic warp in the first iterations,
Lanczos-4 in the last ones.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from .models import _increment, _model_fields

_LANCZOS_FROM = 0.05  # px: the fine fit switches from the bicubic to the Lanczos warp below this step
_ROBUST_UPDATES = 2  # iterations that recompute the Cauchy weights (then frozen: IRLS that keeps
# re-weighting a near-converged fit only oscillates)


def _grad(img: np.ndarray):
    return (cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=1, scale=0.5),
            cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=1, scale=0.5))


def _lk(a: np.ndarray, b: np.ndarray, m0, *, model: str = "similarity", weight=None, iterations: int = 30,
        tol: float = 2e-2, interpolation=cv2.INTER_LANCZOS4, robust: float = 0.0, border: int = 4):
    """Weighted Gauss-Newton fit of ``b(M x) ~ g a(x)`` (forward-additive, ESM gradient).

    Minimises ``sum_x w(x) (a(x) - g b(M x))^2`` over the motion model and a gain ``g``; the
    Jacobian uses the mean of the template and warped gradients (efficient second-order
    minimisation, Benhimane & Malis 2004), which also makes the fit symmetric in the two images.
    ``b`` is resampled with Lanczos-4: OpenCV's bicubic warp biases a 512 px similarity fit by
    0.05-0.1 px at the corners (measured on a slice registered to a warped copy of itself),
    Lanczos by 0.005 px.  ``robust`` > 0 adds Cauchy weights on the locally averaged squared
    residual (``1 / (1 + r2 / (robust^2 median r2))``) after the first iteration.

    Returns ``(M, info)``: ``info`` has ``cc`` (weighted correlation of ``a`` and the warped
    ``b``), ``iterations``, ``cov`` (parameter covariance ``H^-1 s^2``) and ``converged``.
    """
    h, w = a.shape
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    X = (np.arange(w, dtype=np.float32) - np.float32(c[0]))[None, :].repeat(h, 0)
    Y = (np.arange(h, dtype=np.float32) - np.float32(c[1]))[:, None].repeat(w, 1)
    fields = _model_fields(model, X, Y)
    n = len(fields)
    base = np.zeros((h, w), np.float32)
    if min(h, w) > 4 * border:
        base[border:h - border, border:w - border] = 1.0
    else:
        base[:] = 1.0
    if weight is not None:
        base *= np.asarray(weight, np.float32)
    gxa, gya = _grad(a)
    m = np.asarray(m0, np.float64).copy()
    g = 1.0
    info = {"cc": None, "iterations": 0, "cov": None, "converged": False}
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], np.float64).T
    rw = None
    ones = np.ones((h, w), np.float32)
    J = np.empty((n + 1, h, w), np.float32)
    lanczos = int(interpolation) == cv2.INTER_LANCZOS4
    fast = lanczos  # first iterations with the bicubic warp (4 x cheaper), the last ones with Lanczos
    for it in range(int(iterations)):
        flag = cv2.INTER_CUBIC if fast else int(interpolation)
        bw = cv2.warpAffine(b, m, (w, h), flags=flag | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
        valid = cv2.warpAffine(ones, m, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        wt = base * valid
        gxb, gyb = _grad(bw)
        gx = 0.5 * (gxa + g * gxb)
        gy = 0.5 * (gya + g * gyb)
        r = a - np.float32(g) * bw
        if robust > 0 and 1 <= it <= _ROBUST_UPDATES:
            rs = cv2.GaussianBlur(r * r, (0, 0), 2.0)
            sel = wt[::2, ::2] > 0
            scale = float(np.median(rs[::2, ::2][sel])) if sel.any() else 0.0
            rw = 1.0 / (1.0 + rs / np.float32(robust * robust * scale)) if scale > 0 else None
        if robust > 0 and it >= 1 and rw is not None:
            wt = wt * rw
        for i, (fx_, fy_) in enumerate(fields):
            if i == 0:
                J[0] = gx
            elif i == 1:
                J[1] = gy
            elif fy_ is None:
                np.multiply(gx, fx_, out=J[i])
            elif fx_ is None:
                np.multiply(gy, fy_, out=J[i])
            else:
                np.multiply(gx, fx_, out=J[i])
                J[i] += gy * fy_
        J[n] = bw
        Jf = J.reshape(n + 1, -1)
        Jw = Jf * wt.reshape(1, -1)
        H = (Jw @ Jf.T).astype(np.float64)
        e = (Jw @ r.reshape(-1)).astype(np.float64)
        try:
            d = np.linalg.solve(H, e)
        except np.linalg.LinAlgError as err:
            raise ValueError("singular normal equations (no structure to register)") from err
        if not np.all(np.isfinite(d)):
            raise ValueError("non-finite update")
        inc = _increment(model, d[:n], c)
        m = m + inc
        g += float(d[n])
        info["iterations"] = it + 1
        step = float(np.sqrt(((inc @ corners) ** 2).sum(axis=0)).max())
        if fast:
            fast = step > _LANCZOS_FROM
            continue
        if step < tol:
            info["converged"] = True
            break
    wsum = float(wt.sum(dtype=np.float64))
    if wsum > 0:
        s2 = float((wt * r * r).sum(dtype=np.float64)) / wsum
        try:
            info["cov"] = np.linalg.inv(H) * s2
        except np.linalg.LinAlgError:
            info["cov"] = None
        aa = float((wt * a * a).sum(dtype=np.float64))
        bb = float((wt * bw * bw).sum(dtype=np.float64))
        ab = float((wt * a * bw).sum(dtype=np.float64))
        info["cc"] = ab / math.sqrt(aa * bb) if aa > 0 and bb > 0 else 0.0
    return m, info
