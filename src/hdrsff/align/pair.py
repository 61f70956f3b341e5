"""Registration of one slice pair.

:func:`_coarse_pair`: phase correlation, then Gauss-Newton on the half-size registration images;
:func:`_fine_pair`: the blur-equalised, weighted Gauss-Newton fit at the working size (and, for
the stack fit, the pair's tile-clustered covariance); :func:`_implausible`: what a pair map cannot
be; :func:`register_pair`: all of it on two images.  :func:`_one_line` and :func:`_short` word the
reports of the pairs that fell back.
"""
from __future__ import annotations

import math
import re

import cv2
import numpy as np

from .equalise import _equalised_pair
from .gauss_newton import _lk
from .models import MODELS, _rescale, _scale_of
from .phase_correlation import _MIN_PHASE_RESPONSE, _phase_shift
from .prepare import _WINDOW, _Slice, _domain_of, _grey, _prepare, _representation, _slice_options, _to_linear
from .uncertainty import pair_band

_MAX_SCALE_STEP = 0.1  # a pair whose scale differs from 1 by more than 10 % is implausible
_MAX_SHEAR = 0.1  # nor one whose linear part is that far from a similarity
_MAX_ROTATION = 0.05  # rad; a focal stack does not rotate between slices by more
_LK_ITER_COARSE = 12
_SANDWICH_TILE = 32  # px of the working grid: tiles (clusters) of the pair fits' sandwich covariance
_MIN_CC = 0.2  # a pair whose registration images correlate less than this did not register


def _implausible(m, model: str, shift=None, centre=None) -> str:
    """Why a pair map cannot be right ("" when it can): not finite, a scale step beyond 10 %, a
    rotation beyond 0.05 rad (3 degrees), an affine shear beyond 10 %, or a displacement of the
    image ``centre`` more than ``max(3 px, 2 % of the size)`` away from the phase-correlation
    ``shift`` (when that is given)."""
    m = np.asarray(m, np.float64)
    if not np.all(np.isfinite(m)):
        return "not finite"
    a = m[:, :2]
    s = _scale_of(m)
    if not (1.0 / (1.0 + _MAX_SCALE_STEP) < s < 1.0 + _MAX_SCALE_STEP):
        return f"scale {s:.4f}"
    p = 0.5 * (a[0, 0] + a[1, 1])
    q = 0.5 * (a[1, 0] - a[0, 1])
    rot = math.atan2(q, p)
    if abs(rot) > _MAX_ROTATION:
        return f"rotation {rot:.3f} rad"
    if model == "affine" and np.abs(a - np.array([[p, -q], [q, p]])).max() > _MAX_SHEAR * s:
        return "shear"
    if shift is not None and centre is not None:
        c = np.asarray(centre, np.float64)
        d = a @ c + m[:, 2] - c
        tol = max(3.0, 0.02 * 2.0 * float(np.max(c)))
        if np.abs(d - np.asarray(shift)).max() > tol:
            return f"centre moves ({d[0]:.1f}, {d[1]:.1f}) px, phase correlation says ({shift[0]:.1f}, {shift[1]:.1f})"
    return ""


def _one_line(failed) -> str:
    """One warning line for the pairs that fell back: ``[(slice, note), ...]`` grouped by the note
    (correlation values dropped), e.g. "alignment: slices 11-13: fine registration failed (the
    registered images do not correlate, cc < 0.2); coarse estimate kept"."""
    groups: dict[str, list[int]] = {}
    for b, note in failed:
        key = re.sub(r" \(cc -?[0-9.]+\)", f", cc < {_MIN_CC:g}", note)
        groups.setdefault(key, []).append(int(b))
    parts = []
    for key, ks in groups.items():
        ks = sorted(ks)
        runs, start = [], ks[0]
        for x, y in zip(ks, ks[1:] + [None]):
            if y != x + 1:
                runs.append(f"{start}" if start == x else f"{start}-{x}")
                start = y
        parts.append(f"slice{'s' if len(ks) > 1 else ''} {', '.join(runs)}: {key}")
    return "alignment: " + "; ".join(parts)


def _short(err: Exception) -> str:
    """One line from an exception (OpenCV's ``file:line: error: (-7:Iterations ...) text in function``)."""
    text = " ".join(str(err).split())
    hit = re.search(r"error: \((-?\d+):([^)]*)\)\s*(.*?)(?: in function .*)?$", text)
    if hit:
        return f"{hit.group(2).strip()}: {hit.group(3).strip()}".rstrip(": ")
    return text or type(err).__name__


def _coarse_pair(sa: _Slice, sb: _Slice, *, model: str, coarse: bool = True):
    """First estimate of the map from slice ``a``'s working grid to slice ``b``'s.

    Phase correlation (translation, <= 256 px), then Gauss-Newton on the half-size registration
    images (bicubic; the band-pass there is twice as wide, so the capture range is too).
    Raises ValueError when the estimate is implausible.
    """
    h, w = sa.rep.shape
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    d, response = _phase_shift(sa.phase, sb.phase)
    d = d / np.array([sa.phase.shape[1] / w, sa.phase.shape[0] / h])
    info = {"method": "lk", "cc": None, "phase_shift": d, "phase_response": response, "note": ""}
    # an inconclusive peak is no estimate (a periodic texture, a thread, aliases it by a whole period):
    # the fit then starts from no motion
    m = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]]) if response >= _MIN_PHASE_RESPONSE else np.eye(2, 3)
    if coarse:
        hh, hw = sa.rep_half.shape
        fx, fy = hw / w, hh / h
        mc, lk = _lk(sa.rep_half, sb.rep_half, _rescale(m, fx, fy), model=model, iterations=_LK_ITER_COARSE,
                     tol=1e-2, interpolation=cv2.INTER_CUBIC)
        m = _rescale(mc, 1.0 / fx, 1.0 / fy)
        if lk["cc"] is None or lk["cc"] < _MIN_CC:
            raise ValueError(f"the registration images do not correlate (cc {lk['cc'] or 0.0:.3f})")
    why = _implausible(m, model, d if response >= _MIN_PHASE_RESPONSE else None, centre)
    if why:
        raise ValueError(f"implausible first estimate: {why}")
    return m, info


def _fine_pair(sa: _Slice, sb: _Slice, m, *, model: str, equalise: bool, window: float, iterations: int,
               robust: float, weight=None, check=None, sandwich: bool = False):
    """Refine ``m`` on the blur-equalised registration images at the working size (Lanczos),
    weighted by ``weight`` (on ``a``'s grid).  Raises ValueError when the fit fails.

    ``sandwich``: also return, as ``info["sandwich"]``, the tile-clustered covariance of the
    similarity parameters ``(tx, ty, a, b)`` at the fitted map (:func:`hdrsff.align.uncertainty.pair_band`,
    tiles of :data:`_SANDWICH_TILE` px), or None where it cannot be formed.
    """
    h, w = sa.rep.shape
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    if equalise and sa.ladder is not None and sb.ladder is not None:
        ea, eb = _equalised_pair(sa, sb, m, window=window)
        ra, rb = _representation(ea), _representation(eb)
    else:
        ra, rb = sa.rep, sb.rep
    m, lk = _lk(ra, rb, m, model=model, weight=weight, iterations=iterations, robust=robust)
    why = _implausible(m, model, check, centre)
    if why:
        raise ValueError(f"implausible transform: {why}")
    if lk["cc"] is not None and lk["cc"] < _MIN_CC:
        raise ValueError(f"the registered images do not correlate (cc {lk['cc']:.3f})")
    if sandwich:
        lk["sandwich"] = pair_band(ra, rb, m, weight, _SANDWICH_TILE)["cov"]
    return m, lk


def register_pair(template, moving, *, model: str = "similarity", equalise: bool = True, iterations: int = 10,
                  domain: str = "auto", max_blur: float = 3.0, robust: float = 2.0):
    """Affine map from ``template``'s pixel grid to ``moving``'s: ``moving(M x) ~ template(x)``.

    The pair step of :func:`hdrsff.align.estimate_alignment` on two images (no depth weighting, no fit over a
    stack): phase correlation, Gauss-Newton at half size, blur equalisation in linear light,
    Gauss-Newton at full size (see :mod:`hdrsff.align.stack`).

    Parameters
    ----------
    template, moving : (H, W) arrays
        Two grey images of the same size, in the same ``domain`` (see :func:`hdrsff.align.estimate_alignment`).
    model : {"translation", "euclidean", "scale", "similarity", "affine"}
    equalise, iterations, domain, max_blur, robust :
        As :func:`hdrsff.align.estimate_alignment`.

    Returns
    -------
    matrix : float64 (2, 3)
    info : dict
        ``method`` ("lk" or "phase"), ``cc`` (correlation of the registration images after the
        fit; None after a fallback), ``phase_shift`` (x, y), ``phase_response``, ``note`` (why it
        fell back).
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, not {model!r}")
    ta, tb = _grey(template), _grey(moving)
    if ta.shape != tb.shape:
        raise ValueError(f"template {ta.shape} and moving {tb.shape} must have the same shape")
    dom = _domain_of([ta, tb]) if domain == "auto" else domain
    la, lb = _to_linear(ta, dom), _to_linear(tb, dom)
    norm = float(la.mean()) or 1.0
    opts = _slice_options(max_blur if equalise else 0.0)
    sa = _prepare(la / np.float32(norm), **opts)
    sb = _prepare(lb / np.float32(norm), **opts)
    try:
        m, info = _coarse_pair(sa, sb, model=model)
        m, lk = _fine_pair(sa, sb, m, model=model, equalise=equalise, window=_WINDOW, iterations=iterations,
                           robust=robust)
        info["cc"] = lk["cc"]
    except (cv2.error, ValueError, np.linalg.LinAlgError) as err:
        d, resp = _phase_shift(sa.phase, sb.phase)
        d = d / np.array([sa.phase.shape[1] / ta.shape[1], sa.phase.shape[0] / ta.shape[0]])
        info = {"method": "phase", "cc": None, "phase_shift": d, "phase_response": resp,
                "note": f"registration failed ({_short(err)}); phase-correlation shift used"}
        m = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]])
    return np.asarray(m, np.float64), info
