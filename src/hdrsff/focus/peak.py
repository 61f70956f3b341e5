"""Sub-slice peak: the Gaussian fit of every focus curve around its argmax, and the equalisation of
the fitted offsets over the stack.

The fit (:func:`interpolate_peak`): the model ``F(x) = A exp(-(x - mu)^2 / (2 sigma^2))`` is fitted to
the focus curve around its argmax by a parabola through ``ln F``, Pertuz's three-point ``gauss3P``
(``shared/spec/focus_measures.md`` section 2.2 step 3, tag SFF16; Nayar & Nakagawa 1994), generalised
to a weighted least-squares fit with Guo's weights (H. Guo, IEEE Signal Process. Mag. 28(5), 2011)
whose support adapts to the width of the curve (the default, chosen by measurement), with a
parabola-on-F fallback where the Gaussian fit does not exist, and a one-sided fit for peaks at the
stack ends, whose depth is clamped to the end.

The equalisation of the fitted offsets (:func:`equalise_offsets`): the Gaussian fit is exact only
where the focus curve is a Gaussian in ``z``.  A real focus curve is not: with little blur per slice
its top is flatter than a Gaussian, with much blur per slice it is cusped (heavier tails), and the
shape changes with the optics, the operator and its window.  The fitted vertex is then biased by an
amount ``b(f)`` that depends on where the surface lies between two slices, its fractional position
``f``: on a smooth, sloping surface the error forms contour rings at the slice spacing.
For a symmetric curve the bias is odd about the samples and about the mid-point,
``b(-f) = -b(f)``, ``b(1 - f) = -b(f)``, so ``b(0) = b(1/2) = 0``.

Correction without truth, per stack (:func:`offset_mapping`): on the smooth, sloping parts of a
surface the true depth is spread evenly over the phase ``f`` in ``[0, 1)``; the estimated phase
``g = f + b(f)`` is not, its density is ``1 / (1 + b'(f))``.  The monotone map that makes it even
again, the cumulative distribution of ``g``, is ``g -> f`` -- histogram equalisation of sub-pixel
positions, the classical fix of the "pixel locking" of sub-pixel peak estimators (Westerweel,
"Fundamentals of digital particle image velocimetry", Meas. Sci. Technol. 8, 1997, section 5;
Christensen & Adrian, "Peak-locking of PIV", Exp. Fluids 36, 2004: the estimated displacement's
cumulative histogram as the correction).  Two details make it hold on surfaces that are not a
plane:

* only sloping, smooth pixels count (a flat plateau puts all its pixels at one phase), the slope
  taken from a widely smoothed map (the slope of the estimates themselves is ``1 + b'(f)`` times the
  true one: selecting by it would select by phase), and the ends of the stack are left out;
* the slow change of the density along ``z`` (a cone has more area at its base than at its tip) is
  removed by dividing the fine histogram of the estimates over the whole stack by its moving
  average over exactly one slice (which leaves a linear trend unchanged and removes the periodic
  part entirely), before the histogram is pooled by phase.

The map is symmetrised (``b(1 - f) = -b(f)``) and is the identity where the data are too few or the
estimated phases are already even: on an unbiased estimator it changes nothing but noise, bounded
by the ``min_weight`` of evidence it demands.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .._threads import parallel
from .zaxis import _by_rows, _check_volume, _check_z, _take, z_to_index

__all__ = ["interpolate_peak", "AUTO_HMAX", "END_MARGIN",
           "OffsetMapping", "offset_mapping", "equalise_offsets", "even_slices", "EQUALISE", "PHASE_BINS"]

_TINY = np.float32(1e-30)


# ----------------------------------------------------------------------------------------------
# the fit


def _vertex(xm, x0, xp, ym, y0, yp):
    """Parabola ``y = y0 + b t + c t^2`` (``t = x - x0``) through three points; returns (b, c).

    The general (non-uniform) form of Pertuz's ``gauss3P`` coefficients, centred on the
    middle sample for float32 accuracy.  With ``h1 = x0 - xm`` and ``h3 = xp - x0``:
    ``d1 = (ym - y0)/h1``, ``d3 = (yp - y0)/h3``, ``c = (d1 + d3)/(h1 + h3)``, ``b = d3 - c h3``.
    For equal spacing this is Nayar's ``t* = (h/2)(ym - yp)/(ym - 2 y0 + yp)``.
    """
    h1 = x0 - xm
    h3 = xp - x0
    d1 = (ym - y0) / h1
    d3 = (yp - y0) / h3
    c = (d1 + d3) / (h1 + h3)
    b = d3 - c * h3
    return b, c


def _positions(p: int, z):
    """Sample positions used by the fits: the index, or ``z - z[0]`` (float32), and the mean spacing."""
    if z is None:
        return np.arange(p, dtype=np.float32), 1.0
    z = np.asarray(z, np.float64)
    return (z - z[0]).astype(np.float32), float((z[-1] - z[0]) / max(p - 1, 1))


def _three_point(volume, index, pos, step, log: bool):
    """Three-point fit at ``k - s, k, k + s`` (``k`` clamped so the triplet exists).

    Returns ``(mu, var, amp, ok)`` in position units: ``mu`` the vertex, ``var`` the Gaussian
    variance (``-1/(2c)`` on ``ln F``; on ``F`` the variance of the Gaussian with the same
    relative curvature at the peak, ``-F_peak/(2c)``), ``amp`` the peak height.
    """
    p = volume.shape[0]
    s = int(step)
    if p < 2 * s + 1:
        s = 1
    ic = np.clip(index, s, p - 1 - s)
    fm, fc, fp = _take(volume, ic - s), _take(volume, ic), _take(volume, ic + s)
    xm, xc, xp = pos[ic - s], pos[ic], pos[ic + s]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if log:
            ok = (fm > 0) & (fc > 0) & (fp > 0)
            lm, lc, lp = (np.log(np.maximum(f, _TINY)) for f in (fm, fc, fp))
            b, c = _vertex(xm, xc, xp, lm, lc, lp)
            t = -b / (2 * c)
            var = -1.0 / (2 * c)
            amp = np.exp(lc + 0.5 * b * t)  # ln A = y0 - b^2/(4c)
            ok &= (c < 0)
        else:
            b, c = _vertex(xm, xc, xp, fm, fc, fp)
            t = -b / (2 * c)
            amp = fc + 0.5 * b * t
            var = -amp / (2 * c)
            ok = (c < 0) & (amp > 0)
        mu = xc + t
        ok &= np.isfinite(mu) & np.isfinite(var) & np.isfinite(amp)
    return mu, var, amp, ok


def _weighted_ls(volume, index, pos, dzm, half, log: bool):
    """Weighted least-squares parabola over the ``2h + 1`` slices around the peak (``h`` per pixel).

    On ``ln F`` with Guo's weights ``w = (F / F_k)^2`` (H. Guo, "A simple algorithm for fitting
    a Gaussian function", IEEE Signal Process. Mag. 28(5), 2011), which down-weight the noisy
    tails; on ``F`` with unit weights.  Solved per pixel by Cramer's rule on the 3 x 3 normal
    equations, with the abscissa scaled to ``[-1, 1]`` for float32 conditioning.  With
    ``h = 1`` it is exactly the three-point fit at step 1.
    """
    p = volume.shape[0]
    h = np.clip(half, 1, max((p - 1) // 2, 1)).astype(np.int32)
    ic = np.clip(index, h, p - 1 - h)
    fc = _take(volume, ic)
    xc = pos[ic]
    scale = (h * np.float32(dzm)).astype(np.float32)
    s0, s1, s2, s3, s4, t0, t1, t2 = (np.zeros(index.shape, np.float32) for _ in range(8))
    hmax = int(h.max())
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_fc = np.where(fc > 0, 1.0 / fc, 0).astype(np.float32)
        for o in range(-hmax, hmax + 1):
            j = np.clip(ic + o, 0, p - 1)
            f = _take(volume, j)
            x = (pos[j] - xc) / scale
            inside = np.abs(o) <= h
            if log:
                r = f * inv_fc
                w = np.where(inside & (f > 0), r * r, np.float32(0))
                y = np.log(np.maximum(r, _TINY))
            else:
                w = inside.astype(np.float32)
                y = f * inv_fc
            wx = w * x
            wx2 = wx * x
            s0 += w
            s1 += wx
            s2 += wx2
            s3 += wx2 * x
            s4 += wx2 * x * x
            t0 += w * y
            t1 += wx * y
            t2 += wx2 * y
        # Cramer's rule on [[s0 s1 s2] [s1 s2 s3] [s2 s3 s4]] (a, b, c) = (t0, t1, t2).
        m11 = s2 * s4 - s3 * s3
        m12 = s1 * s4 - s3 * s2
        m13 = s1 * s3 - s2 * s2
        det = s0 * m11 - s1 * m12 + s2 * m13
        a = (t0 * m11 - s1 * (t1 * s4 - s3 * t2) + s2 * (t1 * s3 - s2 * t2)) / det
        b = (s0 * (t1 * s4 - s3 * t2) - t0 * m12 + s2 * (s1 * t2 - t1 * s2)) / det
        c = (s0 * (s2 * t2 - s3 * t1) - s1 * (s1 * t2 - t1 * s2) + t0 * m13) / det
        t = -b / (2 * c)
        peak = a + 0.5 * b * t  # = a - b^2/(4c), in units of y
        if log:
            amp = fc * np.exp(peak)
            var = -1.0 / (2 * c)
            ok = (fc > 0) & (c < 0)
        else:
            amp = fc * peak
            var = -peak / (2 * c)
            ok = (c < 0) & (peak > 0)
        mu = xc + t * scale
        var = var * scale * scale
        ok &= (det > 0) & np.isfinite(mu) & np.isfinite(var) & np.isfinite(amp)
    return mu, var, amp, ok


AUTO_KAPPA = 1.5
"""Adaptive support: half-width ``h = round(AUTO_KAPPA * sigma)`` slices (sigma: the 5 x 5 median of
the three-point width), clipped to ``[1, AUTO_HMAX]``; ``h = 1`` where ``sigma < AUTO_MIN_SIGMA``."""
AUTO_HMAX = 5
AUTO_MIN_SIGMA = 4.0 / 3.0
"""Curves narrower than this (slices) are fitted on three samples: ``round(1.5 sigma)`` would give
``h = 2``, i.e. samples beyond +-1.5 sigma, where a peaked (non-Gaussian) focus curve has its heavy
tails and the Guo fit is biased.  Measured: depth on the simulated letter's card (sharp curves,
14 slices) 0.188 -> 0.044 slices RMSE; WLSR stacks 4 / 6 (wide curves) 0.237 -> 0.243 and 0.104
-> 0.114 slices."""


def _three_point_width(tp, dzm) -> np.ndarray:
    """Per-pixel width (slices) of the three-point Gaussian fit ``tp``; 1 where it does not exist."""
    mu, var, amp, ok = tp
    return np.where(ok & (var > 0), np.sqrt(np.maximum(var, 0)) / np.float32(dzm), np.float32(1)).astype(np.float32)


def _half_from_width(width: np.ndarray) -> np.ndarray:
    """The adaptive half-width from the three-point width map: its 5 x 5 median, scaled and clipped."""
    sig = cv2.medianBlur(np.ascontiguousarray(width), 5) if min(width.shape) >= 3 else width
    h = np.clip(np.rint(AUTO_KAPPA * sig), 1, AUTO_HMAX).astype(np.int32)
    return np.where(sig < np.float32(AUTO_MIN_SIGMA), np.int32(1), h)


def _auto_half(volume, index, pos, dzm, tp=None) -> np.ndarray:
    """The adaptive half-width map of :func:`_fit` (``support="auto"``) for the curves at ``index``."""
    tp = _three_point(volume, index, pos, 1, True) if tp is None else tp
    return _half_from_width(_three_point_width(tp, dzm))


END_MARGIN = 2.0
"""Furthest (slices) beyond a stack end that the centre of an end peak's Gaussian model may lie, for
the reliability; the depth itself is clamped to the end."""


def _end_fit(volume, index, pos, dzm, f0, mu, var, amp, ok, tp=None):
    """Peaks at the first or last slice: the one-sided fit (:func:`interpolate_peak`, Notes).

    Where the argmax is an end slice the focus curve is monotone towards that end: the surface lies
    at the end or (a little) beyond it.  The Gaussian is fitted to the end triplet (0, 1, 2) or
    (P-3, P-2, P-1) -- the samples nearest the peak -- and its vertex may lie outside the stack.
    Where ``ln F`` is convex there (a curve that rises faster than a Gaussian towards the end, i.e. a
    peak at the end sample itself), the model is centred on the end with the width that matches the
    drop to the neighbour, ``F(end -+ 1) / F(end) = exp(-dz^2 / (2 sigma^2))``.
    """
    p = volume.shape[0]
    end = (index == 0) | (index == p - 1)
    if p < 3 or not end.any():
        return mu, var, amp, ok
    mu_e, var_e, amp_e, ok_e = _three_point(volume, index, pos, 1, True) if tp is None else tp
    f_nb = _take(volume, np.where(index == 0, 1, p - 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = f_nb / f0
        var_c = (np.float32(-0.5) / np.log(ratio)) * np.float32(dzm) ** 2
    ok_c = (f0 > 0) & (ratio > 0) & (ratio < 1) & np.isfinite(var_c)
    use_e = end & ok_e
    use_c = end & ~ok_e & ok_c
    mu = np.where(use_e, mu_e, np.where(use_c, pos[index], mu))
    var = np.where(use_e, var_e, np.where(use_c, var_c, var))
    amp = np.where(use_e, amp_e, np.where(use_c, f0, amp))
    ok = np.where(end, use_e | use_c, ok)
    return mu, var, amp, ok


def _adaptive_fit(volume, index, pos, dzm, half, log: bool, tp):
    """:func:`_weighted_ls` with a per-pixel half-width, evaluated where it is needed.

    Pixels with ``h = 1`` take the three-point fit (the least-squares parabola through three
    points is their interpolant: the same fit, to rounding); the others are gathered into
    columns, grouped by ``h`` (2-3, then 4 and more) so that each group runs over its own
    ``2 h_max + 1`` slices -- a zero weight adds exactly nothing, so the result is the same as
    one pass over the widest window."""
    three = tp if log else _three_point(volume, index, pos, 1, False)
    mu, var, amp, ok = (np.array(a, copy=True) for a in three)
    hh = np.asarray(half)
    h, w = hh.shape
    # image row blocks of about _FIT_COLUMNS pixels, two at a time: each block's columns are gathered
    # and fitted on their own, which bounds the temporaries (a whole-frame gather of the selected
    # curves was the 2 MP run's peak memory)
    rows = max(1, _FIT_COLUMNS // max(w, 1))
    for lo, hi in ((2, 3), (4, None)):
        sel = (hh >= lo) if hi is None else ((hh >= lo) & (hh <= hi))
        if not sel.any():
            continue

        def block(r0, sel=sel):
            rs = slice(r0, min(h, r0 + rows))
            m = sel[rs]
            if not m.any():
                return
            got = _weighted_ls(volume[:, rs][:, m][:, :, None], index[rs][m][:, None], pos, dzm,
                               hh[rs][m][:, None], log)
            for out, g in zip((mu, var, amp, ok), got):
                out[rs][m] = g[:, 0]

        parallel(block, range(0, h, rows))
    return mu, var, amp, ok


_FIT_COLUMNS = 1 << 17
"""Pixels per block of :func:`_adaptive_fit` (~130 000: the block's (P, N) curves and the fit's
temporaries, a few tens of MB, stay well below the volume's size)."""


def _fit(volume: np.ndarray, index, method: str, z, support, step, *, half=None, stash: dict | None = None,
         equalise: bool | None = None):
    """Core of :func:`interpolate_peak`: returns (subslice, sigma, amplitude, valid, centre).

    The model is fitted in position units (:func:`_fit_model`) and its vertex and width are then
    mapped to slices (:func:`_in_slices`).  ``half``: the adaptive half-width map, when the caller
    has it (``support="auto"`` only); ``stash``: a dict that receives the three-point width map
    ``"width"`` and ``"half"``; ``equalise``: equalise the fractional offsets of the ``"gauss"`` fit
    (:func:`equalise_offsets`; uniform slices only).  The estimator
    (:func:`hdrsff.focus.depth.estimate_depth`) equalises the final offsets itself (after the halo
    re-pick), so the default is off here."""
    p, h, w = volume.shape
    index = np.asarray(index)
    if index.shape != (h, w):
        raise ValueError(f"index shape {index.shape} does not match the volume's {(h, w)}")
    if method not in ("gauss", "parabola", "none"):
        raise ValueError(f"interpolation must be 'gauss', 'parabola' or 'none', not {method!r}")
    index = np.clip(index, 0, p - 1).astype(np.int32)
    f0 = _take(volume, index)
    if p < 3:
        return (index.astype(np.float32), np.full((h, w), np.float32(p), np.float32), f0.copy(),
                np.zeros((h, w), bool), index.astype(np.float32))
    if int(step) < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    pos, dzm = _positions(p, z)
    mu, var, amp, ok = _fit_model(volume, index, f0, method != "parabola", pos, dzm, support, step, half, stash)
    return _in_slices(mu, var, amp, ok, index, f0, pos, z, method, equalise)


def _fit_model(volume, index, f0, fit_log: bool, pos, dzm, support, step, half, stash):
    """The Gaussian (``fit_log``) or parabola model of every curve around ``index``, in position
    units: ``(mu, var, amp, ok)`` -- the three-point or adaptive fit, the parabola-on-F fallback
    where the Gaussian does not exist, and the one-sided fit of the end peaks."""
    p, h, w = volume.shape
    # shared below; per pixel, so evaluated on row blocks in threads (the same values)
    tp = _by_rows(lambda rs: _three_point(volume[:, rs], index[rs], pos, 1, True), h) \
        if (support == "auto" or fit_log) else None
    if support == "auto":
        if half is None:
            width = _three_point_width(tp, dzm)
            half = _half_from_width(width)
            if stash is not None:
                stash["width"] = width
        half = np.asarray(half, np.int32)
        if stash is not None:
            stash["half"] = half
    else:
        if int(support) < 1:
            raise ValueError(f"support must be 'auto' or a half-width >= 1, got {support!r}")
        half = None if int(support) == 1 else np.full((h, w), int(support), np.int32)
    if half is None:
        mu, var, amp, ok = tp if (fit_log and int(step) == 1 and p >= 3) else _three_point(volume, index, pos, step,
                                                                                             fit_log)
    else:
        mu, var, amp, ok = _adaptive_fit(volume, index, pos, dzm, half, fit_log, tp)
    if fit_log:  # parabola-on-F fallback where the Gaussian does not exist (on those curves only)
        bad = ~ok
        if bad.any():
            cols = volume[:, bad][:, :, None]
            mu2, var2, amp2, ok2 = (a[:, 0] for a in _three_point(cols, index[bad][:, None], pos,
                                                                   1 if half is not None else step, False))
            mu, var, amp, ok = (np.array(a, copy=True) for a in (mu, var, amp, ok))
            use2 = np.zeros(ok.shape, bool)
            use2[bad] = ok2
            mu[use2], var[use2], amp[use2] = mu2[ok2], var2[ok2], amp2[ok2]
            ok |= use2
    if fit_log:
        mu, var, amp, ok = _by_rows(lambda rs: _end_fit(volume[:, rs], index[rs], pos, dzm, f0[rs], mu[rs], var[rs],
                                                        amp[rs], ok[rs], tuple(a[rs] for a in tp)), h)
    return mu, var, amp, ok


def _in_slices(mu, var, amp, ok, index, f0, pos, z, method: str, equalise):
    """:func:`_fit`'s outputs from the model in position units: the vertex as a fractional slice
    index (clipped to the stack; the reliability's ``centre`` may lie up to :data:`END_MARGIN`
    outside), the width in slices and the capped height; the argmax where no fit exists."""
    p = pos.shape[0]
    if z is None:
        sub = mu
        centre = mu
    else:
        sub = z_to_index(np.clip(mu, pos[0], pos[-1]) + np.float32(np.asarray(z, np.float64)[0]), z)
        # beyond the ends: extrapolate the index with the end spacing (for the reliability model only)
        e0, e1 = np.float32(pos[1] - pos[0]), np.float32(pos[-1] - pos[-2])
        centre = np.where(mu < pos[0], (mu - pos[0]) / e0,
                          np.where(mu > pos[-1], np.float32(p - 1) + (mu - pos[-1]) / e1, sub))
    sub = np.where(ok & np.isfinite(sub), sub, index.astype(np.float32))
    centre = np.where(ok & np.isfinite(centre), centre, sub)
    if method == "gauss" and equalise and even_slices(pos):
        # the periodic bias of the fitted offset (equalise_offsets): peaks off the stack ends only
        inner = ok & (index > 0) & (index < p - 1)
        sub, _ = equalise_offsets(sub, inner, p)
        centre = np.where(inner, sub, centre)
    centre = np.clip(centre, -END_MARGIN, p - 1 + END_MARGIN).astype(np.float32)
    sub = np.clip(sub, 0, p - 1).astype(np.float32)
    if z is None:
        dz_local = np.float32(1)
    else:
        dz = np.gradient(pos.astype(np.float64)).astype(np.float32)
        dz_local = dz[np.clip(np.rint(sub).astype(np.int32), 0, p - 1)]
    with np.errstate(invalid="ignore"):
        sig = np.sqrt(np.maximum(var, 0)) / dz_local
    sig = np.where(ok & np.isfinite(sig) & (sig > 0), sig, np.float32(p))
    sig = np.clip(sig, 1e-3, p).astype(np.float32)
    # A vertex far outside the samples can give an absurd height: cap it (16x the argmax value).
    amp = np.where(ok, np.minimum(amp, np.float32(16) * f0), f0).astype(np.float32)
    if method == "none":
        sub = index.astype(np.float32)
        centre = sub
    return sub, sig, amp, ok, centre


def interpolate_peak(volume, index, method: str = "gauss", *, z=None, support="auto", step: int = 1):
    """Sub-slice position, width and height of the focus peak.

    The Gaussian model ``F(x) = A exp(-(x - mu)^2 / (2 sigma^2))`` is fitted to the focus curve
    around the argmax ``k`` by a parabola through ``ln F`` (Pertuz's ``gauss3P``, spec section
    2.2 step 3; Nayar & Nakagawa 1994): ``ln F = a + b t + c t^2`` with ``c < 0`` gives
    ``sigma^2 = -1/(2c)``, ``mu = x_k - b/(2c)``, ``ln A = a - b^2/(4c)``.

    Parameters
    ----------
    volume : (P, H, W) array
        Focus volume (larger = sharper).
    index : (H, W) int array
        Slice index of the focus maximum (0-based), usually ``volume.argmax(0)``.
    method : {"gauss", "parabola", "none"}
        ``gauss``: the Gaussian fit, with the three-point parabola on ``F`` as fallback where it
        does not exist (a central sample ``F <= 0``, or ``ln F`` not concave).  ``parabola``:
        the parabola on ``F`` only.  ``none``: ``subslice = index`` (sigma and amplitude still
        come from the Gaussian fit, so that :func:`hdrsff.focus.reliability.reliability` can be computed).
    z : (P,) array, optional
        Slice positions (micrometres, increasing, any spacing).  When given, the fit is made on
        the true positions (so a Gaussian in ``z`` is recovered exactly even for non-uniform
        spacing) and ``mu`` is mapped back to a fractional index by inverting the
        piecewise-linear ``z(index)``.  When omitted the slices are equally spaced.
    support : "auto" or int
        Half-width ``h`` of the fit in slices.  ``1``: Pertuz's three-point ``gauss3P`` on the
        samples ``k - step, k, k + step``.  ``h > 1``: weighted least squares over the ``2h + 1``
        slices ``k - h .. k + h`` with Guo's weights ``(F/F_k)^2``.  ``"auto"`` (default):
        ``h = clip(round(1.5 sigma3), 1, 5)`` per pixel, where ``sigma3`` is the 5 x 5 median of
        the three-point (step 1) width, i.e. the fit spans about +-1.5 sigma of the curve; and
        ``h = 1`` where ``sigma3 < 4/3`` (:data:`AUTO_MIN_SIGMA`).
    step : int
        Slice step of the three-point fit (``support=1`` only): 1 (adjacent) or Pertuz's 2.

    Returns
    -------
    subslice : float32 (H, W)
        Fractional slice index of the peak, clipped to ``[0, P - 1]``.  Where no fit exists the
        argmax index itself.
    sigma : float32 (H, W)
        Gaussian width in slices (for the parabola fallback: the width of the Gaussian with the
        same relative curvature at the peak, ``sigma^2 = -F_peak / F''``); ``P`` where no fit
        exists.  Never NaN.
    amplitude : float32 (H, W)
        Peak height ``A`` of the fitted model; 0 where no fit exists.

    Notes
    -----
    Why ``support="auto"`` rather than ``gauss3P``'s fixed step 2: the best support scales with
    the width of the focus curve.  Measured RMSE (slices) of LAPM (W = 9) before any fill --
    WLSR stack 4 / stack 6: step 1 0.382 / 0.162, step 2 0.285 / 0.137, auto 0.242 / 0.104; on
    ``tests/_synth.py`` cones with narrow curves (blur 1 px/um, noise 0.01): step 1 0.059,
    step 2 0.227, auto 0.063.  Other deviations from ``gauss3P``: non-concave or non-positive
    triplets are detected explicitly (MATLAB returns complex numbers there) and fall back to
    the parabola and then to the argmax; the support is clamped at the stack ends as in SFF16
    (FST16's index bug is not reproduced) and ``mu`` is clipped to the stack.

    Peaks at an end slice (argmax 0 or P - 1): the curve is monotone towards the end, the surface
    lies at or just beyond it.  The Gaussian is fitted to the three samples nearest the end
    whatever the support (a wider, one-sided support reaches into the far tail), its vertex may
    lie outside the stack (the depth is clamped to the end; the reliability uses the unclamped
    model, up to :data:`END_MARGIN` slices outside); where ``ln F`` is convex there (the curve
    rises faster than a Gaussian, the peak is at the end sample itself) the model is centred on
    the end with the width that matches the drop to the neighbour.  Before, such curves often got
    no fit at all (R = 0) and were filled from their neighbours: on the simulated stacks, whose
    sweep ends at the specimen's lowest and highest points, that was the V-block, the card and
    the chip's mould at the first slice and the screw's crests at the last.
    """
    v = _check_volume(volume)
    zz = None if z is None else _check_z(z, v.shape[0])
    sub, sig, amp, valid, _ = _fit(v, index, method, zz, support, step)
    amp = np.where(valid, amp, np.float32(0)).astype(np.float32)
    return sub, sig, amp


# ----------------------------------------------------------------------------------------------
# the equalisation of the fitted offsets


EQUALISE = True
"""Whether the depth estimator (:func:`hdrsff.focus.depth.estimate_depth`, and the quad-tree's) and the
running state of :mod:`hdrsff.stream` equalise the fractional offsets of their Gaussian fit
(:func:`interpolate_peak` itself does not).  Measured (the tables of ``benchmarks/peak_bias.py``):
largest |median bias| over 20 phase bins, before -> after."""

PHASE_BINS = 20
"""Bins per slice of the phase histogram."""

SLOPE_SMOOTH_PX = 12.0
"""Gaussian sigma (px) of the smoothed sub-slice map whose gradient selects the sloping pixels."""
RESIDUAL_SMOOTH_PX = 3.0
"""Gaussian sigma (px) of the smoothed sub-slice map a counted pixel must lie near."""
MIN_SLOPE = 0.004
"""Slices per pixel: flatter pixels (plateaus, whose phase is one value) do not count.  Low enough that
the treads of a gentle slope count: where the estimates lock onto the slices, a plane of 0.01 slices/px
smoothed over :data:`SLOPE_SMOOTH_PX` still dips to a few thousandths on its treads, and a threshold
there would count the risers only -- it doubled the terrace of ``independent_sim``'s letter card
(0.01: 0.159 slices; 0.004: 0.019)."""
MAX_SLOPE = 0.5
"""Slices per pixel: steeper pixels (steps, noise) do not count."""
SLOPE_AGREEMENT = 0.3
"""The slope of the map smoothed at :data:`RESIDUAL_SMOOTH_PX` must lie within this factor of the wide
slope (the bias changes it by ``1 + b'(f)``, within a factor 2 for the biases measured)."""
MAX_RESIDUAL = 0.5
"""Slices: a pixel further than this from the smoothed map (an outlier, a step) does not count."""
MIN_WEIGHT = 1500.0
"""The least number of counted pixels for a map; fewer: the identity."""
MIN_SLICES = 2
"""The sloping pixels must cover at least this many whole slices of the phase trend's average."""


@dataclass
class OffsetMapping:
    """Monotone map of the fractional offset ``g`` in ``[0, 1]`` to the corrected one.

    ``edges``: the phase bin edges (``PHASE_BINS + 1`` values from 0 to 1); ``cdf``: the corrected
    offset at each edge (0 at 0, 1 at 1, increasing); ``weight``: the evidence it was built from.
    ``identity`` when no correction applies.
    """

    edges: np.ndarray
    cdf: np.ndarray
    weight: float = 0.0

    @classmethod
    def identity(cls, bins: int = PHASE_BINS) -> "OffsetMapping":
        e = np.linspace(0.0, 1.0, bins + 1)
        return cls(e, e.copy(), 0.0)

    @property
    def is_identity(self) -> bool:
        return bool(np.array_equal(self.edges, self.cdf))

    def bias(self) -> np.ndarray:
        """Estimated bias ``g - f`` at the bin edges (slices)."""
        return (self.edges - self.cdf).astype(np.float32)

    def __call__(self, sub) -> np.ndarray:
        """Apply to fractional slice indices: ``floor(s) + map(s - floor(s))`` (float32)."""
        s = np.asarray(sub, np.float32)
        if self.is_identity:
            return s.copy()
        k = np.floor(s)
        g = s - k
        return (k + np.interp(g, self.edges, self.cdf).astype(np.float32)).astype(np.float32)


def even_slices(pos) -> bool:
    """Whether slice positions are equally spaced to 0.1 % (the phase is then the index's; a
    manifest's z rounded to 1 nm is uneven by ~1e-4 relative)."""
    d = np.diff(np.asarray(pos, np.float64))
    return bool(d.size > 0 and d[0] > 0 and np.allclose(d, d[0], rtol=1e-3, atol=0))


def _smooth_masked(a: np.ndarray, m: np.ndarray, sigma: float) -> np.ndarray:
    """Normalised (masked) Gaussian smoothing of ``a`` over the pixels ``m``."""
    mf = m.astype(np.float32)
    num = cv2.GaussianBlur(np.where(m, a, 0).astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    den = cv2.GaussianBlur(mf, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 1e-3, num / den, np.float32(np.nan)).astype(np.float32)


def offset_mapping(sub, valid, p: int, *, bins: int = PHASE_BINS, min_weight: float = MIN_WEIGHT) -> OffsetMapping:
    """The equalisation map of the fractional offsets of a sub-slice map (module docstring).

    Parameters
    ----------
    sub : (H, W) float array
        Fractional slice index of the fitted peaks (0-based, uniform slices).
    valid : (H, W) bool array
        Pixels whose fit exists and whose peak is not at an end slice.
    p : int
        Number of slices.
    """
    s = np.asarray(sub, np.float32)
    m = np.asarray(valid, bool) & np.isfinite(s)
    if s.ndim != 2 or min(s.shape) < 8 or p < 4 or not m.any():
        return OffsetMapping.identity(bins)
    ss = _smooth_masked(s, m, RESIDUAL_SMOOTH_PX)
    # the slope of a map smoothed over a wide window: the local slope of the estimates themselves
    # is (1 + b'(f)) times the true one and would select (or weigh) by phase
    gy, gx = np.gradient(_smooth_masked(s, m, SLOPE_SMOOTH_PX))
    slope = np.hypot(gx, gy)
    # and the slope at the small scale must be of the same order: the wide smoothing makes the
    # plateaus beside a height step look sloping, but they are flat at the small scale
    hy, hx = np.gradient(ss)
    fine = np.hypot(hx, hy)
    with np.errstate(invalid="ignore"):
        use = m & np.isfinite(slope) & (slope >= MIN_SLOPE) & (slope <= MAX_SLOPE) & \
            (fine >= SLOPE_AGREEMENT * slope) & (fine <= slope / SLOPE_AGREEMENT) & \
            (np.abs(s - ss) < MAX_RESIDUAL) & (s > 0.5) & (s < p - 1.5)
    if not use.any():
        return OffsetMapping.identity(bins)
    return _phase_map(s[use], p, bins, min_weight)


def _phase_map(x, p: int, bins: int, min_weight: float) -> OffsetMapping:
    """The equalisation map of the estimated offsets ``x`` (fractional slice indices of the counted
    pixels) of a stack of ``p`` slices (:func:`offset_mapping`)."""
    x = np.asarray(x, np.float64)
    w = np.ones(x.size)
    total = float(x.size)
    nb = bins * (p - 1)
    hist = np.bincount(np.clip((x * bins).astype(np.int64), 0, nb - 1), weights=w, minlength=nb)
    # moving average over exactly one slice: bins + 1 taps, half weight at both ends
    ker = np.ones(bins + 1)
    ker[0] = ker[-1] = 0.5
    ker /= bins
    trend = np.convolve(hist, ker, mode="same")
    inside = np.zeros(nb, bool)
    inside[bins // 2: nb - bins // 2] = True  # the whole kernel lies over the histogram
    inside &= trend > 0
    covered = np.unique(np.arange(nb)[inside] // bins).size
    if total < min_weight or covered < MIN_SLICES:
        return OffsetMapping.identity(bins)
    phase = np.arange(nb) % bins
    # the density of the phase: the histogram relative to its trend, pooled by phase (ratio of sums)
    num = np.bincount(phase[inside], weights=hist[inside], minlength=bins)
    den = np.bincount(phase[inside], weights=trend[inside], minlength=bins)
    if (den <= 0).any():
        return OffsetMapping.identity(bins)
    dens = num / den
    dens = 0.5 * (dens + dens[::-1])  # b(1 - f) = -b(f): the density is even about 1/2
    # circular [1 2 1] / 4 smoothing over the phase: a regular pixel grid on a plane puts a whole
    # number of columns in each fine bin, a lumpiness that is not the estimator's
    dens = 0.25 * (np.roll(dens, 1) + 2 * dens + np.roll(dens, -1))
    dens = np.maximum(dens, 1e-3 * dens.mean())
    cdf = np.concatenate([[0.0], np.cumsum(dens)])
    cdf /= cdf[-1]
    edges = np.linspace(0.0, 1.0, bins + 1)
    cdf = 0.5 * (cdf + 1.0 - cdf[::-1])  # exactly odd about 1/2 (rounding)
    return OffsetMapping(edges, cdf, total)


EQUALISE_PASSES = 2
"""Passes of :func:`equalise_offsets`: the noise of the estimates smooths their phase density, so one
pass corrects a little less than the bias; the second pass takes most of the rest."""


def _compose(a: OffsetMapping, b: OffsetMapping) -> OffsetMapping:
    """``b(a(g))`` as one map on ``a``'s edges."""
    if b.is_identity:
        return a
    return OffsetMapping(a.edges, np.interp(a.cdf, b.edges, b.cdf), a.weight)


def equalise_offsets(sub, valid, p: int, *, passes: int | None = None, **kw) -> tuple[np.ndarray, OffsetMapping]:
    """``(corrected sub, map)``: :func:`offset_mapping` of ``sub`` applied to the ``valid`` pixels,
    re-estimated on the corrected map ``passes`` times (:data:`EQUALISE_PASSES`); the returned map is
    the composition of the passes."""
    s = np.asarray(sub, np.float32)
    valid = np.asarray(valid, bool)
    total = OffsetMapping.identity(kw.get("bins", PHASE_BINS))
    out = s
    for _ in range(EQUALISE_PASSES if passes is None else int(passes)):
        mp = offset_mapping(out, valid, p, **kw)
        if mp.is_identity:
            break
        total = _compose(total, mp) if not total.is_identity else mp
        out = np.where(valid, total(s), s).astype(np.float32)
    return out, total
