"""Depth from a focus volume: argmax, sub-slice peak interpolation, reliability and dense fill.

This is the shape-from-focus back end of Pertuz's ``sff.m`` (``shared/spec/focus_measures.md``
section 2.2, tag SFF16) with the fixes the spec asks for:

1. coarse depth ``I*(y, x) = argmax_p F[p, y, x]`` (Nayar & Nakagawa 1994; paper eq. 2);
2. Gaussian interpolation of the focus curve: Pertuz's three-point ``gauss3P`` (a parabola
   through ``ln F``), generalised to a weighted least-squares fit whose support adapts to the
   width of the curve (the default, chosen by measurement), with a parabola-on-F fallback
   where the Gaussian fit does not exist, and a one-sided fit for peaks at the stack ends whose
   depth is clamped to the end (:func:`interpolate_peak`);
3. the reliability ``R`` of Pertuz, Puig & Garcia (IMAVIS 2013) in the ``fstack.m`` (FST16)
   form with the peak focus *value* (:func:`reliability`), plus gates: an end peak must stand
   out of its curve, a curve with two distinct peaks (:func:`bimodal`) is unreliable, the peak
   must lie above a floor in units of image contrast (the operator's homogeneity degree,
   :func:`operator_degree`), and, given the focus images, a peak at a slice where the light of a
   defocused neighbour is sweeping through the window is unreliable (:func:`halo`);
4. an edge-aware, dense fill of the unreliable pixels from the reliable ones: push-pull with
   joint bilateral upsampling (:func:`fill_unreliable`), and an optional median filter.

:func:`estimate_depth` runs the whole chain and returns a :class:`DepthResult`.

:func:`edge_aware_volume` / :func:`aggregate_focus` build the focus volume with adaptive
support weights instead of the operators' W x W box, so that a window straddling a height step
does not take the other side's depth (issue 3; measured in ``benchmarks/hdr_vs_plain.py``).

Units: ``z`` (slice positions) and every depth are in micrometres; slice indices are 0-based.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .._threads import parallel
from . import peak as _peak

__all__ = [
    "DepthResult",
    "DEFAULT_THRESHOLD_DB",
    "interpolate_peak",
    "reliability",
    "fill_unreliable",
    "estimate_depth",
    "aggregate_focus",
    "edge_aware_volume",
    "bimodal",
    "halo",
    "operator_degree",
    "index_to_z",
    "z_to_index",
]


DEFAULT_THRESHOLD_DB = 20.0
"""Reliability threshold in dB (Pertuz's 20 dB); see :func:`estimate_depth` for the adaptive rule."""

_R_CAP_DB = 140.0  # float32 resolves ~1e-7 relative error: 140 dB; larger values are noise.
_TINY = np.float32(1e-30)


@dataclass
class DepthResult:
    """Output of :func:`estimate_depth` (and :func:`hdrsff.focus.quadtree.quadtree_depth`).

    Attributes
    ----------
    depth : float32 (H, W)
        Dense depth in the units of ``z`` (micrometres): every pixel has a finite value.
    index : int32 (H, W)
        0-based slice index of the focus maximum (argmax over the stack; for the quad-tree,
        the argmax within a few slices of the block's slice).
    subslice : float32 (H, W)
        Fractional slice index of the peak after interpolation, before the fill; in
        ``[0, P - 1]``.
    reliability : float32 (H, W)
        Pertuz's reliability ``R`` in dB (FST16 form), ``>= 0``; 0 where no fit exists.
    reliable : bool (H, W)
        ``R >= threshold``, the peak fit is valid and the peak is above the noise floor
        (see :func:`estimate_depth`).
    peak : float32 (H, W)
        Largest focus value over the stack.
    sigma : float32 (H, W)
        Fitted Gaussian width of the focus curve in slices (NaN-free, in ``(0, P]``).
    z : float32 (P,) or None
        The slice positions the depth refers to (lets fusion map ``depth`` back to slices).
    threshold_db : float
        The reliability threshold that was applied.
    repicked : bool (H, W) or None
        Pixels whose halo peak was replaced by their strongest non-halo peak (:func:`halo_repick`);
        they enter the fill with the confidence :data:`REPICK_WEIGHT` and are not in ``reliable``.
        ``None`` when the test did not run.
    """

    depth: np.ndarray
    index: np.ndarray
    subslice: np.ndarray
    reliability: np.ndarray
    reliable: np.ndarray
    peak: np.ndarray
    sigma: np.ndarray
    z: np.ndarray | None = None
    threshold_db: float = DEFAULT_THRESHOLD_DB
    repicked: np.ndarray | None = None

    def filled_index(self) -> np.ndarray:
        """Fractional slice index of the dense ``depth`` (the fill included), float32 (H, W)."""
        if self.z is None:
            return self.subslice
        return z_to_index(self.depth, self.z)


# ----------------------------------------------------------------------------------------------
# helpers


def _check_volume(volume) -> np.ndarray:
    v = np.asarray(volume)
    if v.ndim != 3:
        raise ValueError(f"focus volume must be (P, H, W), got shape {v.shape}")
    if v.shape[0] < 1:
        raise ValueError("focus volume has no slices")
    return v if v.dtype == np.float32 else v.astype(np.float32)


def _check_z(z, p: int) -> np.ndarray:
    if z is None:
        return np.arange(p, dtype=np.float32)
    z = np.asarray(z, dtype=np.float64).ravel()
    if z.size != p:
        raise ValueError(f"z has {z.size} positions but the volume has {p} slices")
    if not np.all(np.isfinite(z)):
        raise ValueError("z positions must be finite")
    if p > 1 and not np.all(np.diff(z) > 0):
        raise ValueError("z positions must be strictly increasing")
    return z


def index_to_z(index, z) -> np.ndarray:
    """Map fractional slice indices to positions by linear interpolation of ``z`` over the index."""
    z = np.asarray(z, dtype=np.float64).ravel()
    idx = np.asarray(index, dtype=np.float32)
    if z.size == 1:
        return np.full(idx.shape, z[0], np.float32)
    # z is piecewise linear in the index: z(i) = z[k] + (i - k) (z[k+1] - z[k]).
    i = np.clip(idx, 0, z.size - 1)
    k = np.minimum(np.floor(i).astype(np.int32), z.size - 2)
    z0 = z.astype(np.float32)
    dz = np.diff(z).astype(np.float32)
    return (z0[k] + (i - k) * dz[k]).astype(np.float32)


def z_to_index(depth, z) -> np.ndarray:
    """Inverse of :func:`index_to_z`: fractional slice index of positions ``depth`` (clipped)."""
    z = np.asarray(z, dtype=np.float64).ravel()
    d = np.asarray(depth, dtype=np.float32)
    if z.size == 1:
        return np.zeros(d.shape, np.float32)
    k = np.clip(np.searchsorted(z.astype(np.float32), d, side="right") - 1, 0, z.size - 2).astype(np.int32)
    z0 = z.astype(np.float32)
    dz = np.diff(z).astype(np.float32)
    return np.clip(k + (d - z0[k]) / dz[k], 0, z.size - 1).astype(np.float32)


def argmax_z(volume) -> tuple[np.ndarray, np.ndarray]:
    """``(np.argmax(volume, axis=0), volume.max(axis=0))`` of a (P, H, W) volume, int32 and float32.

    The same first-occurrence argmax, computed as the maximum (contiguous along the rows, fast)
    followed by one comparison per slice from the last to the first: NumPy's argmax along the
    strided first axis is ~3x slower."""
    v = np.asarray(volume)
    m = v.max(axis=0)
    idx = np.zeros(v.shape[1:], np.int32)
    for k in range(v.shape[0] - 1, 0, -1):
        np.copyto(idx, np.int32(k), where=(v[k] == m))
    np.copyto(idx, np.int32(0), where=(v[0] == m))
    return idx, m


def _take(volume: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``volume[idx[y, x], y, x]`` for an (H, W) integer index map."""
    it = volume.itemsize
    if volume.ndim == 3 and idx.shape == volume.shape[1:] and volume.strides[2] == it and \
            volume.strides[1] == volume.shape[2] * it and volume.strides[0] % it == 0 and volume.strides[0] > 0:
        # rows contiguous (the whole volume, or a block of its rows): one gather at the flat
        # positions idx * s0 + (y W + x) of the memory the view starts at
        n = idx.size
        s0 = volume.strides[0] // it
        flat = np.lib.stride_tricks.as_strided(volume, shape=((volume.shape[0] - 1) * s0 + n,), strides=(it,))
        lin = idx.reshape(-1).astype(np.intp) * s0
        lin += np.arange(n, dtype=np.intp)
        return np.take(flat, lin).reshape(idx.shape)
    return np.take_along_axis(volume, idx[None].astype(np.intp, copy=False), axis=0)[0]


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


def _by_rows(fn, h: int, min_rows: int = 128):
    """``fn(row_slice)`` -> tuple of (rows, W) arrays, evaluated on row blocks in threads and
    stacked back: for the per-pixel fits, whose NumPy arithmetic releases the GIL."""
    from .._threads import pmap, row_blocks

    blocks = row_blocks(h, min_rows)
    if len(blocks) <= 1:
        return fn(slice(0, h))
    parts = pmap(fn, blocks)
    return tuple(np.concatenate([p[j] for p in parts], axis=0) for j in range(len(parts[0])))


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

    ``half``: the adaptive half-width map, when the caller has it (``support="auto"`` only);
    ``stash``: a dict that receives the three-point width map ``"width"`` and ``"half"``;
    ``equalise``: equalise the fractional offsets of the ``"gauss"`` fit (:mod:`.peak`; uniform
    slices only).  :func:`_finish` equalises the final offsets itself (after the halo re-pick), so
    the default is off here."""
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
    fit_log = method != "parabola"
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
    if method == "gauss" and equalise and _peak.even_slices(pos):
        # the periodic bias of the fitted offset (hdrsff.focus.peak): peaks off the stack ends only
        inner = ok & (index > 0) & (index < p - 1)
        sub, _ = _peak.equalise_offsets(sub, inner, p)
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


# ----------------------------------------------------------------------------------------------
# public API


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
        come from the Gaussian fit, so that :func:`reliability` can be computed).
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


def reliability(volume, subslice, sigma, amplitude, window: int = 9, max_sigma: float | None = None) -> np.ndarray:
    """Pertuz's reliability measure ``R`` (dB) of the Gaussian fit of every focus curve.

    ``err = sum_p |F_p - A exp(-(p - mu)^2 / (2 sigma^2))|`` (index space, ``mu`` = subslice),
    ``R = -20 log10( B_W[ err / (P F_max) ] )`` with ``F_max = max_p F_p`` and ``B_W`` a W x W box
    mean.  This is the FST16 ("S-measure") form with the peak focus *value* (spec section 2.2
    step 5 and 2.3; Pertuz, Puig & Garcia, IMAVIS 31:725, 2013): a signal-to-fitting-error
    ratio, independent of the scale of the focus measure.

    Parameters
    ----------
    volume : (P, H, W) array
        Focus volume.
    subslice, sigma, amplitude : (H, W) arrays
        The fit from :func:`interpolate_peak` (sigma in slices).  ``amplitude <= 0`` marks
        pixels without a fit.
    window : int
        Side of the box filter (pixels); Pertuz's ``nhsize`` (9).
    max_sigma : float, optional
        Widest focus curve (slices) that counts as a peak; default ``max(P / 3, 1.5)``.  A wider
        fitted Gaussian is a flat curve, and R is set to 0 there.

    Returns
    -------
    float32 (H, W), ``>= 0``; 0 where there is no fit, no signal or no peak; capped at 140 dB.

    Notes
    -----
    Deviations: the box mean uses *replicate* padding, not MATLAB's default zero padding
    (which lowers ``B_W[err]`` near the border and so inflates R there); the per-pixel error is
    normalised by ``P F_max`` before smoothing (FST16), not after (SFF16); SFF16's
    ``fmax = focus(I*)`` (a position, a probable bug) is replaced by the peak value.  Added: a
    flat curve with an offset (textureless or saturated areas) is fitted well by a very wide
    Gaussian and would get a high R, so curves wider than ``max_sigma`` get R = 0.
    """
    rel, bad = _fit_error(_check_volume(volume), subslice, sigma, amplitude, max_sigma)
    return _reliability_of(rel, bad, window)


def _fit_error(v: np.ndarray, subslice, sigma, amplitude, max_sigma=None):
    """Per pixel: the fitting error of :func:`reliability` before its window, ``err / (P F_max)``
    (1 where there is no fit), and the mask of those pixels."""
    p = v.shape[0]
    mu = np.asarray(subslice, np.float32)
    sg = np.maximum(np.asarray(sigma, np.float32), np.float32(1e-6))
    a = np.asarray(amplitude, np.float32)
    inv = np.float32(-0.5) / (sg * sg)
    err = np.zeros(mu.shape, np.float32)
    fmax = np.full(mu.shape, -np.inf, np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(p):
            d = np.float32(k) - mu
            model = a * np.exp(d * d * inv)
            err += np.abs(v[k] - model)
            np.maximum(fmax, v[k], out=fmax)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = err / (np.float32(p) * fmax)
    smax = max(p / 3.0, 1.5) if max_sigma is None else float(max_sigma)
    bad = ~(np.isfinite(rel) & (fmax > 0) & (a > 0) & np.isfinite(a) & (sg <= np.float32(smax)))
    return np.where(bad, np.float32(1), rel).astype(np.float32), bad


def _reliability_of(rel: np.ndarray, bad: np.ndarray, window: int) -> np.ndarray:
    """R (dB) from the per-pixel fitting error: its ``window`` box mean, ``-20 log10``, 0 on ``bad``."""
    win = max(1, int(window))
    rel_s = cv2.blur(rel, (win, win), borderType=cv2.BORDER_REPLICATE) if win > 1 else rel
    with np.errstate(divide="ignore"):
        r = -20.0 * np.log10(np.maximum(rel_s, np.float32(1e-30)))
    r = np.where(bad | ~np.isfinite(r), np.float32(0), r)
    return np.clip(r, 0, _R_CAP_DB).astype(np.float32)


def _median(img: np.ndarray, size: int) -> np.ndarray:
    """``size`` x ``size`` median with symmetric padding (MATLAB ``medfilt2`` pads with zeros)."""
    size = int(size)
    if size <= 1:
        return img
    if size % 2 == 0:
        size += 1
    if size <= 5:  # OpenCV's float median (3 and 5 only) on a symmetrically padded copy
        r = size // 2
        padded = cv2.copyMakeBorder(np.ascontiguousarray(img, np.float32), r, r, r, r, cv2.BORDER_REFLECT)
        return np.ascontiguousarray(cv2.medianBlur(padded, size)[r:-r, r:-r])
    from scipy import ndimage  # wider medians only (not on the default path)

    return ndimage.median_filter(img, size=size, mode="reflect").astype(np.float32)


def _pool_sum(a: np.ndarray) -> np.ndarray:
    """2 x 2 sums over the first two axes (odd sizes padded with zeros)."""
    h, w = a.shape[:2]
    if h % 2 or w % 2:
        a = np.pad(a, ((0, h % 2), (0, w % 2)) + ((0, 0),) * (a.ndim - 2))
    h2, w2 = a.shape[0] // 2, a.shape[1] // 2
    return a.reshape((h2, 2, w2, 2) + a.shape[2:]).sum(axis=(1, 3))


def _pool_mean(a: np.ndarray) -> np.ndarray:
    """2 x 2 means over the first two axes (odd sizes padded by replication)."""
    h, w = a.shape[:2]
    if h % 2 or w % 2:
        a = np.pad(a, ((0, h % 2), (0, w % 2)) + ((0, 0),) * (a.ndim - 2), mode="edge")
    h2, w2 = a.shape[0] // 2, a.shape[1] // 2
    return a.reshape((h2, 2, w2, 2) + a.shape[2:]).mean(axis=(1, 3), dtype=np.float32)


def _tent(d: float) -> np.float32:
    return np.float32(max(0.0, 1.5 - abs(d)))


def _jb_upsample(coarse: np.ndarray, g_fine, g_coarse, shape, floor: np.float32) -> np.ndarray:
    """Joint bilateral upsampling by 2 (Kopf et al. 2007) of a dense coarse map.

    Every fine pixel combines the 3 x 3 coarse pixels around its parent with tent weights of
    the distance between centres (radius 1.5 coarse pixels) times the range weight of the guide,
    ``max(exp(-(g_fine - g_coarse)^2 / 2), floor)`` (guides pre-scaled by the range sigma).
    """
    h, w = shape
    ch, cw = coarse.shape
    cp = cv2.copyMakeBorder(coarse, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    gcp = None
    if g_coarse is not None:
        gcp = np.pad(g_coarse, ((1, 1), (1, 1)) + ((0, 0),) * (g_coarse.ndim - 2), mode="edge")
    out = np.empty((h, w), np.float32)

    def phase(pp):  # the fine pixels of one parity (py, px): disjoint, so the four run on threads
        py, px = pp
        ny, nx = (h - py + 1) // 2, (w - px + 1) // 2
        if ny <= 0 or nx <= 0:
            return
        dy = (2 * py - 1) / 4.0  # fine centre relative to its parent's centre, coarse units
        dx = (2 * px - 1) / 4.0
        gf = None if g_fine is None else g_fine[py::2, px::2]
        num = np.zeros((ny, nx), np.float32)
        den = np.zeros((ny, nx), np.float32)
        for oy in (-1, 0, 1):
            wy = _tent(oy - dy)
            for ox in (-1, 0, 1):
                ws = wy * _tent(ox - dx)
                sl = (slice(1 + oy, 1 + oy + ny), slice(1 + ox, 1 + ox + nx))
                if gcp is not None:
                    diff = gcp[sl] - gf
                    dd = diff * diff if diff.ndim == 2 else np.einsum("ijk,ijk->ij", diff, diff)
                    r = np.exp(np.float32(-0.5) * dd)
                    np.maximum(r, floor, out=r)
                    r *= ws
                else:
                    r = ws
                num += r * cp[sl]
                den += r
        out[py::2, px::2] = num / den

    phases = [(0, 0), (0, 1), (1, 0), (1, 1)]
    if h * w >= 1 << 16:
        parallel(phase, phases)
    else:  # small levels: not worth the threads
        for pp in phases:
            phase(pp)
    return out


def fill_unreliable(
    depth,
    reliable,
    guide=None,
    *,
    weights=None,
    sigma_range: float = 0.1,
    floor: float = 1e-3,
    median: int = 0,
    soft=None,
    soft_weight: float = 0.1,
) -> np.ndarray:
    """Dense depth: unreliable pixels take depth from reliable neighbours, edge-aware.

    A multi-scale push-pull (Gortler et al., "The Lumigraph", SIGGRAPH 1996) whose push step is a
    joint bilateral upsampling guided by ``guide`` (Kopf et al., SIGGRAPH 2007):

    * pull: ``W_{l+1} = min(1, sum_children W_l)``, ``X_{l+1} = sum W_l X_l / sum W_l`` over 2 x 2
      children, from the full-resolution confidence ``W_0`` (1 on reliable pixels, or
      ``weights``; 0 elsewhere) up to a 1 x 1 level; the guide is averaged alongside;
    * push: from the coarsest level down, ``X_l <- W_l X_l + (1 - W_l) U(X_{l+1})`` where ``U``
      combines the 3 x 3 coarse neighbours with tent weights and the range weight
      ``r = max(exp(-(g_l - g_{l+1})^2 / (2 (sigma_range range(g))^2)), floor)``.

    So a hole of any size is filled from the nearest data at the right scale (dense: every
    pixel gets a value whenever one pixel is reliable), and across a guide edge a pixel takes
    its value from coarse cells that look like it (high ``r``) rather than from the other side.
    Reliable pixels keep their depth exactly.  Cost: about 4/3 x 9 bilateral taps per pixel.

    Parameters
    ----------
    depth : (H, W) array
        Depth (any unit); values at unreliable pixels are ignored (NaN allowed there).
    reliable : (H, W) bool array
        Pixels whose depth is trusted.
    guide : (H, W) or (H, W, C) array, optional
        Edge guide, e.g. the all-in-focus or a grey image.  Without it, the plain push-pull.
    weights : (H, W) array, optional
        Confidence of the reliable pixels in ``(0, 1]`` (e.g. a normalised reliability) for the
        pull; default 1.
    sigma_range : float
        Range sigma as a fraction of the guide's 1-99 percentile range.
    floor : float
        Smallest range weight (keeps the result defined when no coarse neighbour is similar).
    median : int
        Side of a final median filter (0: none).
    soft : (H, W) bool array, optional
        Pixels whose depth is a weak estimate (e.g. :func:`halo_repick`'s): they enter the pull
        *and* the finest push with confidence ``soft_weight`` instead of 0, so they decide a hole
        that no reliable pixel reaches, while among reliable pixels they are outvoted; their value
        is blended, not kept.
    soft_weight : float
        Confidence of the ``soft`` pixels, in ``(0, 1)``.

    Returns
    -------
    float32 (H, W), finite everywhere.  If no pixel is reliable (nor soft), the input (NaN
    replaced by its finite mean) is returned.
    """
    d_in = np.asarray(depth, np.float32)
    rel = np.asarray(reliable, bool)
    if rel.shape != d_in.shape or d_in.ndim != 2:
        raise ValueError(f"depth {d_in.shape} and reliable {rel.shape} must be the same 2-D shape")
    rel = rel & np.isfinite(d_in)
    h, w = d_in.shape
    sft = None
    if soft is not None:
        sft = np.asarray(soft, bool)
        if sft.shape != rel.shape:
            raise ValueError(f"soft {sft.shape} must have the depth's shape {rel.shape}")
        sft = sft & ~rel & np.isfinite(d_in)
        if not sft.any():
            sft = None
        elif not rel.any():  # only weak estimates: they are all there is
            rel, sft = sft, None

    if not rel.any():
        fin = np.isfinite(d_in)
        out = np.where(fin, d_in, np.float32(d_in[fin].mean()) if fin.any() else np.float32(0))
        return _median(out.astype(np.float32), median)
    known = rel if sft is None else rel | sft
    d = np.where(known, d_in, np.float32(0)).astype(np.float32)
    if rel.all():
        return _median(d, median)
    c = rel.astype(np.float32)
    if weights is not None:
        c *= np.clip(np.asarray(weights, np.float32), 1e-6, 1.0)
    w0 = rel.astype(np.float32)  # confidence at the finest level of the push
    if sft is not None:
        sw0 = np.float32(min(max(float(soft_weight), 1e-6), 1.0))
        c[sft] = sw0
        w0[sft] = sw0
    g = None
    if guide is not None:
        g = np.asarray(guide, np.float32)
        if g.shape[:2] != (h, w) or g.ndim not in (2, 3):
            raise ValueError(f"guide shape {g.shape} does not match depth {(h, w)}")
        lo, hi = np.percentile(g, [1, 99])
        sr = float(sigma_range) * max(float(hi - lo), 1e-12)
        g = (g / np.float32(sr)).astype(np.float32)  # in units of the range sigma
        if g.ndim == 3 and g.shape[2] == 1:
            g = g[..., 0]
    fl = np.float32(floor)
    # pull
    xs, ws, gs = [d], [c], [g]
    while max(xs[-1].shape) > 1:
        wl, xl = ws[-1], xs[-1]
        sw = _pool_sum(wl)
        sx = _pool_sum(wl * xl)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = np.where(sw > 0, sx / sw, np.float32(0)).astype(np.float32)
        xs.append(xn)
        ws.append(np.minimum(sw, np.float32(1)).astype(np.float32))
        gs.append(None if g is None else _pool_mean(gs[-1]))
    # push
    x = xs[-1]
    for lev in range(len(xs) - 2, -1, -1):
        up = _jb_upsample(x, gs[lev], gs[lev + 1], xs[lev].shape, fl)
        wl = ws[lev] if lev > 0 else w0
        x = (wl * xs[lev] + (1 - wl) * up).astype(np.float32)
    x = np.where(rel, d, x).astype(np.float32)
    return _median(x, median)


def _adaptive_threshold(r: np.ndarray, valid: np.ndarray, threshold_db) -> float:
    """The reliability threshold: ``threshold_db`` if given, else the adaptive default.

    Default: ``min(20 dB, median(R over valid fits) - 6 dB)``, floored at 6 dB.  R mostly
    measures the peak-to-floor ratio of the focus curve, and the floor rises with image noise:
    on ``tests/_synth.py`` stacks with noise 0.01 the well-focused textured pixels have R ~ 14 dB
    (a fixed 20 dB would reject almost all of them), on the WLSR stacks ~ 23 dB (20 dB rejects
    3 %).  Half the typical signal-to-error amplitude ratio (-6 dB) below the median keeps the
    typical pixel; textureless and saturated areas are caught by R = 0 (no peak) and by the
    peak floor.
    """
    if threshold_db is not None:
        return float(threshold_db)
    vals = r[valid & (r > 0)]
    if vals.size == 0:
        return DEFAULT_THRESHOLD_DB
    med = float(np.median(vals))
    return float(max(6.0, min(DEFAULT_THRESHOLD_DB, med - 6.0)))


END_PROMINENCE = 2.0
"""A peak at the first or last slice is reliable only if it is at least this many times the median of
its focus curve (see :func:`estimate_depth`)."""

BIMODAL_RATIO = 0.5
"""A focus curve with a second, separate local maximum at least this fraction of its peak is
unreliable (see :func:`bimodal`)."""

BIMODAL_SEPARATION = 2
"""Slices between the argmax and a second maximum for it to count as a separate peak."""


def median_z(volume) -> np.ndarray:
    """Median of every focus curve, ``median_p F[p, y, x]`` (float32 (H, W)); equal to
    ``np.median(volume, axis=0)``, computed by sorting column blocks that fit the cache (2-3x faster
    than NumPy's partition along the strided first axis)."""
    v = _check_volume(volume)
    p = v.shape[0]
    flat = v.reshape(p, -1)
    out = np.empty(flat.shape[1], np.float32)
    lo, hi = (p - 1) // 2, p // 2
    step = 1 << 16
    for s0 in range(0, flat.shape[1], step):
        blk = np.sort(flat[:, s0:s0 + step], axis=0)
        np.add(blk[lo], blk[hi], out=out[s0:s0 + step])
    out *= np.float32(0.5)
    return out.reshape(v.shape[1:])


def bimodal(volume, index=None, ratio: float = BIMODAL_RATIO, separation: int = BIMODAL_SEPARATION, *,
            median=None) -> np.ndarray:
    """Pixels whose focus curve has two distinct peaks.

    Heights are taken above the curve's floor, ``G = F - median_p(F)``: true where ``G`` has a local
    maximum ``G_j >= ratio * G_k`` (``k`` the argmax) at least ``separation`` slices from ``k``, with
    a dip between them, ``min(G_k..G_j) <= 0.8 G_j``.  (Above the floor, so that the fluctuations of
    a noise floor -- a flat curve at half the peak with random local maxima -- do not count.)
    Such a curve is the sum of two single-surface curves: the focus window straddles a height
    step (a silhouette or an edge between materials) or a defocused bright feature bleeds into
    it, and the argmax picks whichever contributes more energy, not necessarily the surface at the
    pixel.  Added to Pertuz's criteria, whose fitting error over the whole curve does not see a
    second peak of half the height (R stays near 20 dB).

    Parameters
    ----------
    volume : (P, H, W) array
        Focus volume.
    index : (H, W) int array, optional
        The argmax (default ``volume.argmax(0)``).
    ratio : float
        Height of the second maximum relative to the peak.
    separation : int
        Smallest distance (slices) between the two maxima.
    median : (H, W) array, optional
        :func:`median_z` of the volume, if the caller has it.

    Returns
    -------
    bool (H, W)
    """
    v = _check_volume(volume)
    p = v.shape[0]
    idx = np.argmax(v, axis=0) if index is None else np.asarray(index).astype(np.intp)
    if p < 3:
        return np.zeros(v.shape[1:], bool)
    med = median_z(v) if median is None else np.asarray(median, np.float32)
    return _by_rows(lambda sl: (_bimodal_rows(v[:, sl], idx[sl], med[sl], ratio, separation),), v.shape[1])[0]


def _bimodal_rows(v, idx, med, ratio, separation):
    p = v.shape[0]
    peak = _take(v, idx) - med  # G_k, the height of the peak above the floor
    thr = np.float32(ratio) * peak
    sep = int(separation)
    idx32 = idx.astype(np.int32, copy=False)
    # pass 1, slice by slice (no (P, H, W) temporaries): which curves have a candidate second maximum,
    # a local maximum of G >= ratio * G_k at least `sep` slices from the argmax
    some = np.zeros(v.shape[1:], bool)
    g_prev, g = None, v[0] - med
    for j in range(p):
        g_next = v[j + 1] - med if j + 1 < p else None
        c = np.ones(g.shape, bool) if g_prev is None else (g >= g_prev)
        if g_next is not None:
            c &= g >= g_next
        c &= g >= thr
        c &= (idx32 <= j - sep) | (idx32 >= j + sep)
        some |= c
        g_prev, g = g, g_next
    some &= peak > 0  # a flat curve has no peak to compare with (R = 0 catches it)
    out = np.zeros(v.shape[1:], bool)
    if not some.any():
        return out
    # pass 2 on those curves only, as (P, N) columns in chunks (bounded temporaries): the candidates
    # and the dip between the maxima
    cols = np.flatnonzero(some)
    hit = np.zeros(cols.size, bool)
    kc = np.arange(p, dtype=np.int32)[:, None]
    inf = np.float32(np.inf)
    vflat, mflat = v.reshape(p, -1), med.reshape(-1)
    tflat, iflat = thr.reshape(-1), idx32.reshape(-1)
    step = 1 << 15
    for c0 in range(0, cols.size, step):
        cs = cols[c0:c0 + step]
        vc = vflat[:, cs] - mflat[cs][None]
        ic = iflat[cs][None]
        locmax = np.empty(vc.shape, bool)
        locmax[1:-1] = (vc[1:-1] >= vc[:-2]) & (vc[1:-1] >= vc[2:])
        locmax[0] = vc[0] >= vc[1]
        locmax[-1] = vc[-1] >= vc[-2]
        cc = locmax & (np.abs(kc - ic) >= sep) & (vc >= tflat[cs][None])
        # running minimum of F from the argmax outwards (up and down the stack)
        above = kc >= ic
        up = np.minimum.accumulate(np.where(above, vc, inf), axis=0)
        down = np.minimum.accumulate(np.where(kc <= ic, vc, inf)[::-1], axis=0)[::-1]
        dip = np.where(above, up, down)
        hit[c0:c0 + step] = (cc & (dip <= np.float32(0.8) * vc)).any(axis=0)
    out.reshape(-1)[cols] = hit
    return out


FILL_SIGMA_RANGE = 0.3
"""Range sigma of the guided fill in :func:`estimate_depth` (fraction of the guide's 1-99 % range)."""


PEAK_FLOOR_DB = 30.0
"""Pixels whose peak focus value is more than this many dB *of image contrast* below the 90th
percentile of the peak map are unreliable (see :func:`estimate_depth`): ``30 k`` dB of the focus
value for an operator of homogeneity degree ``k`` (:func:`operator_degree`)."""

HALO_DRIFT = 0.1
""":func:`halo`: a peak is a halo where the window's mean intensity at the peak slice lies more than
this fraction of its range over the stack away from both of its extremes."""

HALO_CONTRAST = 1.0
""":func:`halo`: the test applies where the range over the stack of the window's mean intensity
exceeds this many times the window's own standard deviation at the peak slice."""

HALO_MARGIN = 4
""":func:`halo`: the mean is taken over ``(window + HALO_MARGIN)`` pixels square, the support of a
focus value (the ``window`` plus the reach of a 5 x 5 stencil on either side)."""

REPICK_DRIFT = 0.3
""":func:`halo_repick`: a halo peak whose window mean lies more than this fraction of its range from
both extremes (a clear halo, three times :data:`HALO_DRIFT`) gets its strongest non-halo peak."""

REPICK_WEIGHT = 0.1
"""Confidence of a re-picked peak in the fill (:func:`fill_unreliable`'s ``soft_weight``)."""


def halo(images, index, window: int = 9, *, drift: float = HALO_DRIFT, contrast: float = HALO_CONTRAST,
         margin: int = HALO_MARGIN, to_ref=None) -> np.ndarray:
    """Pixels whose focus peak is the defocused edge of a neighbour, not their own surface.

    A defocused image mixes into every pixel the light of its neighbourhood within the blur
    radius; at its in-focus slice the pixel shows its own radiance.  So the mean intensity of the
    window a focus value is computed on, ``m_p(x) = B_s[I_p](x)`` (an ``s x s`` box mean of the
    focus image of slice ``p``, ``s = window + margin``), is *at an extremum over p* (or constant)
    at the slice where that window is in focus: brighter neighbours at other heights raise it as
    the focus moves away, darker ones lower it.  Where a much brighter feature at another height
    lies within the blur radius -- a dark mould beside a polished die, a matte card beside a glossy
    letter's highlight -- its blurred edge sweeps through the window as the focus moves, and the
    log-contrast ramp it draws there has a focus value far above the window's own texture: the
    focus curve then peaks where that ramp is steepest, in the middle of the change of ``m``,
    not at the surface.  This test marks such peaks:

    ``halo(x) = [min(c - lo, hi - c) > drift (hi - lo)]  and  [hi - lo > contrast * sd_k(x)]``

    with ``lo, hi = min_p m_p(x), max_p m_p(x)``, ``c = m_k(x)`` at the argmax slice ``k`` and
    ``sd_k`` the standard deviation of ``I_k`` over the ``window x window`` window: the peak's
    mean intensity lies more than ``drift`` of its range from both extremes, and the mean moves
    over the stack by more than the window's own texture contrast (elsewhere the range of the
    mean is camera noise and the test would be noise too).  The gate is ours (hdrsff); it holds
    for any focus operator, since it looks at the images, not at the focus values.

    Parameters
    ----------
    images : (P, H, W) array
        The focus images the focus volume was measured on (any intensity scale: the test is
        invariant to a gain and an offset).
    index : (H, W) int array
        Slice of each pixel's focus peak (the argmax).
    window : int
        The focus window (pixels).
    drift, contrast, margin : float, float, int
        :data:`HALO_DRIFT`, :data:`HALO_CONTRAST`, :data:`HALO_MARGIN`.
    to_ref : callable ``(k, map) -> map``, optional
        For a stack whose slices are not registered: ``images`` are on each slice's own grid,
        ``index`` on the output grid, and ``to_ref`` resamples an (H, W) float32 map of slice ``k``
        onto it (e.g. :func:`hdrsff.align.warp_slice`).  The window statistics are computed on
        each slice's own grid and only these smooth maps are resampled -- resampling the images
        would low-pass their texture by its sub-pixel phase and bias ``sd``.

    Returns
    -------
    bool (H, W)

    Notes
    -----
    Measured (``docs/experiments.md``, Table 1 section): on the simulated chip the halo peaks of
    the first-order operators (HISR, SFIL, TENG, GDER, ...) on the mould between the copper
    fingers were 7-19 % of the frame (seed 0), reliable and 4-13 slices off; the test rejects most of them
    and the fill takes the mould's depth from its genuine pixels.  The earlier test "the window is
    darker at the peak than at some other slice" is backwards: a dark pixel beside a bright one is
    darkest exactly at its own focus.
    """
    return _halo_state(images, index, window, drift, contrast, margin, to_ref).result()


def _halo_slices(g: np.ndarray, state: "HaloState", to_ref):
    """``(k, mean_k, sd_k)`` of every slice in order, computed two at a time on threads (OpenCV
    releases the GIL) and resampled by ``to_ref`` when given."""
    from .._threads import pmap, workers

    def stats(k):
        m, sdk = state.statistics(g[k])
        if to_ref is not None:
            m = np.asarray(to_ref(k, m), np.float32)
            sdk = np.asarray(to_ref(k, sdk), np.float32)
        return m, sdk

    p, nw = g.shape[0], workers()
    for k0 in range(0, p, nw):
        ks = list(range(k0, min(p, k0 + nw)))
        for k, (m, sdk) in zip(ks, pmap(stats, ks, nw)):
            yield k, m, sdk


def _halo_state(images, index, window, drift, contrast, margin, to_ref) -> "HaloState":
    g = np.asarray(images, dtype=np.float32)
    idx = np.asarray(index)
    if g.ndim != 3 or idx.shape != g.shape[1:]:
        raise ValueError(f"images {g.shape} must be (P, H, W) with index {idx.shape} = (H, W)")
    state = HaloState(window, drift=drift, contrast=contrast, margin=margin)
    for k, m, sdk in _halo_slices(g, state, to_ref):
        state.fold(m, sdk, idx == k)
    return state


def halo_repick(volume, images, state: "HaloState", candidates, *, to_ref=None):
    """The strongest non-halo peak of every focus curve whose peak is a clear halo.

    :func:`halo` rejects a peak that is a brighter (or darker) neighbour's defocused edge sweeping
    through the window.  Where that sweep is the largest focus value of the whole curve -- a
    first-order or z-gradient operator (GRA3, HISR, SFIL, ...) on black mould between bright
    copper fingers -- the pixel's own, weaker texture peak is still there, at a slice where the
    window's mean is at an extreme.  This finds it: with ``H_p`` the halo test of :func:`halo`
    applied at every slice ``p`` (``m_p`` more than ``drift`` of its range from both extremes,
    where that range exceeds ``contrast`` times ``sd_p``), the pick is ``k' = argmax F_p`` over the
    slices with ``not H_p`` that are local maxima of the curve.  ``candidates`` are the pixels to
    re-pick (:func:`_finish` passes the halo peaks that lie more than :data:`REPICK_DRIFT` of the
    range from both extremes).  The gate is ours (hdrsff).

    Parameters
    ----------
    volume : (P, H, W) float32
        The focus volume.
    images : (P, H, W) array
        Its focus images (on each slice's own grid when ``to_ref`` is given, as in :func:`halo`).
    state : HaloState
        :func:`halo`'s folded state for these images (its extremes ``lo``, ``hi``).
    candidates : (H, W) bool
    to_ref : callable, optional
        As in :func:`halo`.

    Returns
    -------
    (index, ok, halo_slices, floor) : int (H, W), bool (H, W), bool (P, H, W), float32 (H, W)
        The re-picked slice (elsewhere the best non-halo local maximum, or 0), the candidates where
        one was found, the halo test of every slice, and the curve's smallest non-halo value.  The
        curves a re-picked peak is judged on (:func:`_finish`) are the volume with the halo slices
        of the ``ok`` pixels lowered to ``floor``.
    """
    v = _check_volume(volume)
    g = np.asarray(images, dtype=np.float32)
    p = v.shape[0]
    cand = np.asarray(candidates, bool)
    lo, hi = state.lo, state.hi
    rng = hi - lo
    d_lim = np.float32(state.drift) * rng
    c_lim = None
    halo_p = np.empty(v.shape, bool)
    for k, m, sdk in _halo_slices(g, state, to_ref):
        hk = halo_p[k]
        np.minimum(m - lo, hi - m, out=m)
        np.greater(m, d_lim, out=hk)
        c_lim = np.greater(rng, np.float32(state.contrast) * sdk, out=c_lim)
        hk &= c_lim
    best = np.full(v.shape[1:], -np.inf, np.float32)
    pick = np.zeros(v.shape[1:], np.int32)
    floor = np.full(v.shape[1:], np.inf, np.float32)
    for k in range(p):
        f = v[k]
        ok = ~halo_p[k]
        np.minimum(floor, np.where(ok, f, np.float32(np.inf)), out=floor)
        if k > 0:
            ok &= f >= v[k - 1]
        if k < p - 1:
            ok &= f >= v[k + 1]
        ok &= f > best
        best[ok] = f[ok]
        pick[ok] = k
    found = cand & (best > 0)
    return pick, found, halo_p, floor


def _retest(volume, index, pick, found, halo_p, floor, first: dict, *, z_fit, interpolation, support, step,
            window, threshold_db, peak_floor_db, end_prominence, bimodal_ratio, degree):
    """The test of :func:`_finish` on the re-picked peaks: ``(passed, subslice)`` on ``found``.

    What a second :func:`_finish` on the lowered curves (the volume with ``halo_p`` slices set to
    ``floor`` on ``found``) at index ``pick`` would decide there, computed on the pixels that
    differ from the first pass only: the curves of ``found`` and the pixels where ``pick != index``,
    plus those whose adaptive fit width changes through the 5 x 5 median; everything else -- the
    fitting errors the reliability's window averages, the peak map of the floor, the fits the
    adaptive threshold is the median of -- is the first pass's (``first``).  The result equals the
    second pass exactly, except that its floor gate is applied whenever a pixel passes R (the
    full pass applies it when a pixel passes every gate)."""
    p = volume.shape[0]
    changed = found | (pick != index)
    vflat = volume.reshape(p, -1)

    def columns(sel):
        flat = np.flatnonzero(sel)
        cols = vflat[:, flat]
        low = halo_p.reshape(p, -1)[:, flat] & found.reshape(-1)[flat][None]
        np.copyto(cols, np.broadcast_to(floor.reshape(-1)[flat][None], cols.shape), where=low)
        return flat, cols[:, None, :], pick.reshape(-1)[flat][None, :]

    half = None
    refit = changed
    if support == "auto":
        pos, dzm = _positions(p, z_fit)
        flat, cols, ix = columns(changed)
        w2 = first["width"].copy()
        w2.reshape(-1)[flat] = _three_point_width(_three_point(cols, ix, pos, 1, True), dzm)[0]
        half2 = _half_from_width(w2)
        refit = changed | (half2 != first["half"])
        half = half2.reshape(-1)[np.flatnonzero(refit)][None, :]
    flat, cols, ix = columns(refit)
    sub_c, sig_c, amp_c, valid_c, centre_c = _fit(cols, ix, interpolation, z_fit, support, step, half=half)
    rel_c, bad_c = _fit_error(cols, centre_c, sig_c, np.where(valid_c, amp_c, np.float32(0)).astype(np.float32))
    rel, bad, valid, peak = (first[k].copy() for k in ("rel", "bad", "valid", "peak"))
    for full, part in ((rel, rel_c), (bad, bad_c), (valid, valid_c), (peak, cols.max(axis=0))):
        full.reshape(-1)[flat] = part[0]
    r = _reliability_of(rel, bad, window)
    thr = _adaptive_threshold(r, valid, threshold_db)
    # the gates on the re-picked pixels (per-pixel tests: on their columns)
    fpos = np.flatnonzero(found.reshape(-1)[flat])  # positions of the found pixels among `flat`
    ffl = flat[fpos]
    fcols, fix = cols[:, :, fpos], ix[:, fpos]
    ok = valid.reshape(-1)[ffl] & (r.reshape(-1)[ffl] >= thr)
    fpeak = peak.reshape(-1)[ffl]
    if p >= 3 and (end_prominence is not None or bimodal_ratio is not None):
        med = median_z(fcols)[0]
        if end_prominence is not None:
            end = (fix[0] == 0) | (fix[0] == p - 1)
            ok &= ~end | (fpeak >= np.float32(end_prominence) * med)
        if bimodal_ratio is not None:
            ok &= ~bimodal(fcols, fix, bimodal_ratio, median=med[None])[0]
    if peak_floor_db is not None and (valid & (r >= thr)).any():
        ref = float(np.percentile(peak, 90))
        ok &= fpeak >= np.float32(ref * 10.0 ** (-float(peak_floor_db) * _degree(degree) / 20.0))
    passed = np.zeros(found.shape, bool)
    passed.reshape(-1)[ffl] = ok
    sub = np.zeros(found.shape, np.float32)
    sub.reshape(-1)[ffl] = sub_c[0, fpos]
    return passed, sub


class HaloState:
    """The running state of :func:`halo` over slices that arrive one at a time (four maps).

    ``statistics(image)`` gives a slice's window mean (over the wider box) and window standard
    deviation; ``fold(mean, sd, at_peak)`` adds them (``at_peak``: the pixels whose peak is now
    this slice, e.g. :meth:`hdrsff.stream.StreamingDepth.push`'s mask); ``result()`` is the test.
    """

    def __init__(self, window: int = 9, *, drift: float = HALO_DRIFT, contrast: float = HALO_CONTRAST,
                 margin: int = HALO_MARGIN):
        self.win = max(1, int(window))
        self.side = self.win + max(0, int(margin))
        self.drift, self.contrast = float(drift), float(contrast)
        self.lo = self.hi = self.c = self.sd = None

    def statistics(self, image) -> tuple[np.ndarray, np.ndarray]:
        im = np.ascontiguousarray(image, dtype=np.float32)
        side, win = self.side, self.win
        m = cv2.blur(im, (side, side), borderType=cv2.BORDER_REFLECT)
        mw = cv2.blur(im, (win, win), borderType=cv2.BORDER_REFLECT)
        m2 = cv2.blur(cv2.multiply(im, im), (win, win), borderType=cv2.BORDER_REFLECT)
        return m, cv2.sqrt(np.maximum(cv2.subtract(m2, cv2.multiply(mw, mw)), np.float32(0)))

    def fold(self, mean, sd, at_peak) -> None:
        if self.lo is None:
            shape = mean.shape
            self.lo = np.full(shape, np.inf, np.float32)
            self.hi = np.full(shape, -np.inf, np.float32)
            self.c = np.zeros(shape, np.float32)
            self.sd = np.zeros(shape, np.float32)
        np.minimum(self.lo, mean, out=self.lo)
        np.maximum(self.hi, mean, out=self.hi)
        np.copyto(self.c, mean, where=at_peak)
        np.copyto(self.sd, sd, where=at_peak)

    def position(self) -> np.ndarray:
        """How far the peak's window mean lies from the nearer extreme, as a fraction of the range
        (0 at an extreme, 0.5 in the middle)."""
        rng = self.hi - self.lo
        with np.errstate(divide="ignore", invalid="ignore"):
            pos = np.minimum(self.c - self.lo, self.hi - self.c) / rng
        return np.where(rng > 0, pos, np.float32(0)).astype(np.float32)

    def result(self) -> np.ndarray:
        rng = self.hi - self.lo
        return (np.minimum(self.c - self.lo, self.hi - self.c) > np.float32(self.drift) * rng) & \
            (rng > np.float32(self.contrast) * self.sd)


_DEGREES: dict[str, float] = {}


def _degree(degree) -> float:
    """The exponent of the peak floor: ``max(degree, 1)`` (operators of degree below 1, the ratios
    and partly scale-invariant measures such as HELM or DCTR, keep the floor on the focus value)."""
    k = float(degree)
    if not (np.isfinite(k) and k >= 0):
        raise ValueError(f"degree must be a number >= 0, got {degree!r}")
    return max(k, 1.0)


def operator_degree(operator: str) -> float:
    """Homogeneity degree ``k`` of a focus operator, ``F(a I) = a^k F(I)``, measured.

    The operator is applied to a fixed random probe stack and to twice that stack; ``k`` is the
    median over the pixels of ``log2(F(2 I) / F(I))``, rounded to an integer when within 0.05 of
    one.  Every Table 1 operator is exactly homogeneous: ``k = 1`` for the Laplacian / wavelet /
    frequency / range measures (SML, LAPM, LAPD, WAVS, SWML, SFRQ, GRAT, HISR, SFIL, LAP3, GRA3),
    ``k = 2`` for the energies and variances (TENG, GDER, GLVM, GLVA, WAVV, BREN, LAPE, LAPV, GRAS,
    GRAE), ``k = 4`` for TENV (the variance of the Tenengrad); ratios such as HELM, DCTR, WAVR
    have ``k = 0``.  So ``20 log10`` of a focus value is ``k`` times the image contrast in dB, and
    a floor in dB of image contrast is ``k`` times that on the focus value (:data:`PEAK_FLOOR_DB`;
    for ``k < 1`` the floor stays on the focus value).  Cached per operator.
    """
    from . import focus_volume, get_operator

    name = get_operator(operator).name
    if name not in _DEGREES:
        rng = np.random.default_rng(12345)
        base = cv2.GaussianBlur(rng.random((3, 48, 48), dtype=np.float32).reshape(3 * 48, 48), (0, 0), 1.0)
        probe = (0.1 + 0.3 * base.reshape(3, 48, 48)).astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            f1 = focus_volume(probe, name, 5)[1, 8:-8, 8:-8]
            f2 = focus_volume(2 * probe, name, 5)[1, 8:-8, 8:-8]
            ratio = np.log2(f2 / f1)
        ratio = ratio[np.isfinite(ratio) & (f1 > 0)]
        k = float(np.median(ratio)) if ratio.size else 1.0
        _DEGREES[name] = float(round(k)) if abs(k - round(k)) < 0.05 else round(k, 3)
    return _DEGREES[name]


_RAMPS: dict[str, float] = {}


def operator_ramp_response(operator: str) -> float:
    """How strongly a focus operator responds to a smooth intensity ramp, against texture, measured.

    A halo is a smooth ramp: the defocused edge of a brighter neighbour raises a window's
    brightness slowly across it and along z.  First-derivative operators (gradients, Tenengrad,
    Brenner, GRA3's z-gradient, ranges, local variances) respond to a ramp as to texture of the same
    local contrast; second-derivative ones (the Laplacians SML, LAPM, LAPD, LAP3, LAPE, LAPV) and
    the variances of a derivative (TENV, WAVV) hardly do -- the derivative of a ramp is constant.
    The probe: a 3-slice stack ``I = 0.3 + 0.004 x + 0.004 y + 0.02 p`` (pixels, slices) and a smooth
    random texture with the same standard deviation over a 5 px window; the value is
    ``(median F(ramp) / median F(texture)) ** (1 / max(k, 1))`` on the middle slice (``k`` the
    :func:`operator_degree`), i.e. a ratio of image contrasts.  Cached per operator.
    """
    from . import focus_volume, get_operator

    name = get_operator(operator).name
    if name not in _RAMPS:
        n = 48
        yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
        ramp = np.stack([0.3 + 0.004 * (xx + yy) + 0.02 * k for k in range(3)]).astype(np.float32)
        rng = np.random.default_rng(54321)
        tex = cv2.GaussianBlur(rng.random((3 * n, n), dtype=np.float32), (0, 0), 1.0).reshape(3, n, n)
        local = float(np.std(ramp[1, 20:25, 20:25]))
        tex = (0.3 + (tex - tex.mean()) * np.float32(local / max(float(tex[1].std()), 1e-12))).astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            fr = float(np.median(focus_volume(ramp, name, 5)[1, 8:-8, 8:-8]))
            ft = float(np.median(focus_volume(tex, name, 5)[1, 8:-8, 8:-8]))
        ratio = fr / ft if ft > 0 and np.isfinite(fr) else 0.0
        _RAMPS[name] = float(max(ratio, 0.0) ** (1.0 / max(operator_degree(name), 1.0)))
    return _RAMPS[name]


REPICK_RAMP = 0.25
"""The halo re-pick is for operators whose :func:`operator_ramp_response` is at least this (every
Table 1 operator is either below 0.01 or above 0.6)."""


def repick_drift_for(operator: str, hdr: bool = True) -> float | None:
    """``repick_drift`` of :func:`estimate_depth` as :func:`hdrsff.pipeline.reconstruct` sets it:
    :data:`REPICK_DRIFT` for HDR focus images and an operator that responds to a smooth ramp
    (:func:`operator_ramp_response` >= :data:`REPICK_RAMP`), else ``None``.

    Where the focus curve's largest peak is a halo, it is the ramp of a neighbour's defocused edge:
    operators blind to ramps (the Laplacians, the default SML) have no such peaks to replace, and on
    the simulated specimens the re-pick only cost them (SML, HDR, 512 x 384: screw 0.236 -> 0.237,
    chip 0.612 -> 0.616 z-steps; the screw at 1632 x 1224: 6.93 -> 7.46) and time.  On single
    auto-exposed frames its peaks were mostly wrong (docs/experiments.md)."""
    if not hdr:
        return None
    return REPICK_DRIFT if operator_ramp_response(operator) >= REPICK_RAMP else None


def _finish(volume, z, index, *, interpolation, window, median, threshold_db, fill, guide, support, step,
            peak_floor_db=PEAK_FLOOR_DB, fit=None, end_prominence=END_PROMINENCE,
            bimodal_ratio=BIMODAL_RATIO, images=None, degree: float = 1.0,
            halo_drift: float | None = HALO_DRIFT, images_to_ref=None, peak=None,
            repick_drift: float | None = None) -> DepthResult:
    """Shared tail of :func:`estimate_depth` and the quad-tree: fit, R, threshold, gates, fill."""
    p = volume.shape[0]
    zz = _check_z(z, p)
    uniform = p < 3 or np.allclose(np.diff(zz), zz[1] - zz[0], rtol=1e-6, atol=0)
    z_fit = None if uniform else zz
    # the first pass's per-pixel terms are kept for the halo re-pick's re-test only
    keep = images is not None and halo_drift is not None and repick_drift is not None and p >= 3
    first: dict = {}
    index = np.asarray(index)
    want_med = p >= 3 and (end_prominence is not None or bimodal_ratio is not None)
    want_halo = images is not None and halo_drift is not None and p >= 3
    if want_halo:
        g = np.asarray(images)
        if g.shape != volume.shape:
            raise ValueError(f"images {g.shape} must have the focus volume's shape {volume.shape}")

    def floor_gates():  # the curves' median and the bimodality gate: they need the argmax only
        med = median_z(volume)
        bim = bimodal(volume, index, bimodal_ratio, median=med) if bimodal_ratio is not None else None
        return med, bim

    # the gates that need only the argmax run on threads while the peak is fitted (each of them,
    # and the fit, is threaded by rows as well: together they keep both cores busy)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2, thread_name_prefix="hdrsff-gates") as ex:
        gates = ex.submit(floor_gates) if want_med else None
        halo_job = ex.submit(_halo_state, g, index, window, halo_drift, HALO_CONTRAST, HALO_MARGIN,
                             images_to_ref) if want_halo else None
        if fit is None:
            fit = _fit(volume, index, interpolation, z_fit, support, step, stash=first if keep else None)
        sub, sig, amp, valid, centre = fit
        amp_r = np.where(valid, amp, np.float32(0)).astype(np.float32)
        rel, bad = _by_rows(lambda rs: _fit_error(volume[:, rs], centre[rs], sig[rs], amp_r[rs]), volume.shape[1])
        r = _reliability_of(rel, bad, window)
        if not keep:
            rel = bad = None
        thr = _adaptive_threshold(r, valid, threshold_db)
        peak = volume.max(axis=0) if peak is None else peak
        med, bim = gates.result() if gates is not None else (None, None)
        state = halo_job.result() if halo_job is not None else None
    reliable = valid & (r >= thr)
    if end_prominence is not None and p >= 3:
        end = (index == 0) | (index == p - 1)
        if end.any():
            reliable &= ~end | (peak >= np.float32(end_prominence) * med)
    if bim is not None:
        reliable &= ~bim
    if peak_floor_db is not None and reliable.any():
        # the floor is in dB of image contrast: k times that on a focus value of degree k
        ref = float(np.percentile(peak, 90))
        reliable &= peak >= np.float32(ref * 10.0 ** (-float(peak_floor_db) * _degree(degree) / 20.0))
    repicked = None
    if state is not None and reliable.any():
        hal = state.result()
        reliable &= ~hal
        if repick_drift is not None:
            cand = hal & (state.position() > np.float32(repick_drift))
            if cand.any():
                pick, found, halo_p, low = halo_repick(volume, g, state, cand, to_ref=images_to_ref)
                if found.any():
                    # the re-picked peaks get the whole test on their curves (halo slices lowered)
                    if "half" not in first and support == "auto":  # a caller's own fit
                        pos, dzm = _positions(p, z_fit)
                        first["width"] = _three_point_width(_three_point(volume, index, pos, 1, True), dzm)
                        first["half"] = _half_from_width(first["width"])
                    first.update(rel=rel, bad=bad, valid=valid, peak=peak)
                    repicked, sub_r = _retest(volume, index, pick, found, halo_p, low, first, z_fit=z_fit,
                                              interpolation=interpolation, support=support, step=step,
                                              window=window, threshold_db=threshold_db,
                                              peak_floor_db=peak_floor_db, end_prominence=end_prominence,
                                              bimodal_ratio=bimodal_ratio, degree=degree)
                    sub = np.where(repicked, sub_r, sub).astype(np.float32)
    if interpolation == "gauss" and _peak.EQUALISE and p >= 3 and _peak.even_slices(zz):
        # the periodic bias of the fitted offset (hdrsff.focus.peak), once on the final offsets
        inner = valid & (index > 0) & (index < p - 1)
        if repicked is not None:
            inner = inner | repicked
        sub, _ = _peak.equalise_offsets(sub, inner, p)
    depth = index_to_z(sub, zz)
    if fill:
        depth = fill_unreliable(depth, reliable, guide, sigma_range=FILL_SIGMA_RANGE, median=median,
                                soft=repicked, soft_weight=REPICK_WEIGHT)
    else:
        depth = _median(depth, median)
    return DepthResult(
        depth=depth.astype(np.float32),
        index=np.asarray(index, np.int32),
        subslice=sub,
        reliability=r,
        reliable=reliable,
        peak=peak.astype(np.float32),
        sigma=sig,
        z=np.asarray(zz, np.float32),
        threshold_db=thr,
        repicked=repicked,
    )


def estimate_depth(
    volume,
    z,
    *,
    interpolation: str = "gauss",
    window: int = 9,
    median: int = 0,
    threshold_db: float | None = None,
    fill: bool = True,
    guide=None,
    support="auto",
    step: int = 1,
    peak_floor_db: float | None = PEAK_FLOOR_DB,
    end_prominence: float | None = END_PROMINENCE,
    bimodal_ratio: float | None = BIMODAL_RATIO,
    images=None,
    degree: float = 1.0,
    halo_drift: float | None = HALO_DRIFT,
    images_to_ref=None,
    repick_drift: float | None = None,
) -> DepthResult:
    """Depth map from a focus volume: argmax, sub-slice interpolation, reliability, fill.

    Parameters
    ----------
    volume : (P, H, W) float32 array
        Focus volume ``F[p, y, x]`` (e.g. :func:`hdrsff.focus.focus_volume`); must be finite.
    z : (P,) array or None
        Slice positions in micrometres, strictly increasing, any spacing.  ``None``: the slice
        index.  The fit is made in index space for uniform spacing and on the true positions
        otherwise; the fractional index is mapped to ``z`` by linear interpolation.
    interpolation : {"gauss", "parabola", "none"}
        Peak interpolation (:func:`interpolate_peak`).
    window : int
        Box window of the reliability (Pertuz's ``nhsize``, 9).
    median : int
        Side of a median filter applied to the final depth (0 = none, Pertuz's default).
    threshold_db : float or None
        Reliability threshold in dB.  ``None`` (default): adaptive,
        ``clip(median(R) - 6, 6, 20)`` dB over the pixels with a valid fit (see
        ``_adaptive_threshold``); Pertuz uses a fixed 20 dB.
    fill : bool
        Replace unreliable pixels by :func:`fill_unreliable` (dense, edge-aware with ``guide``).
    guide : (H, W) or (H, W, C) array, optional
        Edge guide for the fill (all-in-focus or grey image).
    support : "auto" or int
        Half-width of the peak fit in slices (:func:`interpolate_peak`); ``1`` is ``gauss3P``.
    step : int
        Slice step of the three-point fit when ``support=1`` (Pertuz: 2).
    peak_floor_db : float or None
        Also unreliable: pixels whose peak focus value lies more than this many dB *of image
        contrast* below the 90th percentile of the peak map (default 30 dB, i.e. 3 % of the
        contrast), i.e. ``peak_floor_db * degree`` dB of the focus value.  In a textureless
        patch the focus curve is zero but for quantisation-level leaks of the surrounding
        texture at defocused slices; such a curve can be a clean, narrow "peak" with a high R.
        ``None`` disables the gate.
    end_prominence : float or None
        A peak at the first or last slice is reliable only if it is at least this many times
        the median of its curve (default 2): the one-sided fit of an end peak can fit a flat,
        noise-floor curve whose maximum happens to be at the end (its R, a 9 x 9 mean, is
        carried by good neighbours).  ``None`` disables the gate.
    bimodal_ratio : float or None
        Curves with a second, distinct peak at least this fraction of the first (above the
        curve's median; :func:`bimodal`) are unreliable (default 0.5).  ``None`` disables.
    images : (P, H, W) array, optional
        The focus images the volume was measured on.  When given, peaks that :func:`halo` marks
        (the defocused edge of a brighter or darker neighbour sweeping through the window) are
        unreliable.  Without them the gate cannot be evaluated and is skipped.
    degree : float
        Homogeneity degree ``k`` of the focus operator, ``F(a I) = a^k F(I)``
        (:func:`operator_degree`: 1 for SML, 2 for TENG, 4 for TENV); sets the peak floor in
        units of image contrast (``max(k, 1)`` times ``peak_floor_db`` on the focus value).
        Default 1.
    halo_drift : float or None
        ``drift`` of :func:`halo` (default :data:`HALO_DRIFT`); ``None`` disables the halo gate.
    images_to_ref : callable ``(k, map) -> map``, optional
        ``images`` are on each slice's own grid and the volume registered onto the output grid:
        how to resample a map of slice ``k`` there (``to_ref`` of :func:`halo`).
    repick_drift : float or None
        A halo peak whose window mean lies more than this fraction of its range from both
        extremes (:data:`REPICK_DRIFT`, 0.3, is the value used) is replaced by the curve's strongest non-halo peak
        (:func:`halo_repick`); if that peak passes the same tests on the curve with its halo
        slices lowered, it enters the fill with the weak confidence :data:`REPICK_WEIGHT`
        (``DepthResult.repicked``).  ``None`` (default) disables; needs ``images``.
        :func:`hdrsff.pipeline.reconstruct` passes :func:`repick_drift_for` of its operator: on for
        HDR focus images with operators that respond to a smooth ramp, off for the Laplacians
        (the default SML), which it only cost.

    Returns
    -------
    DepthResult
        ``reliable = valid fit & R >= threshold & the gates`` (end prominence, bimodality, peak
        floor, and the halo test when ``images`` are given); ``depth`` is the fill
        of the reliable depths (or the raw interpolated depth when ``fill=False``).

    The fill's bilateral range sigma is :data:`FILL_SIGMA_RANGE` (0.3 of the guide's range; the
    function's own default is 0.1): with the middle slice as the guide (defocused for most of the
    scene) a sharper range term pulls whole shoulders of a relief to the plateau they resemble.

    Notes
    -----
    Measured on the WLSR stacks 4 and 6 (``python tests/focus/test_wlsr.py``) with LAPM,
    W = 9: RMSE 0.243 and 0.114 slices with these defaults, against 0.510 and 0.338 for the
    argmax and 0.285 and 0.137 for Pertuz's ``gauss3P`` (step 2).  On the simulated specimens
    (HDR focus images of :func:`hdrsff.tonemap.local.sff_stack`, SML, W = 9 box, 512 x 384,
    seed 0, whole-frame RMSE in slices, ``screw`` / ``letter`` / ``chip`` / ``dome``): 0.404 /
    0.500 / 3.191 / 0.293 with the former defaults, 0.382 / 0.291 / 2.035 / 0.367 with these
    (the end fit, the two gates, the three-point rule for narrow curves, the milder fill); with
    the simulator's highlight-safe lamp 0.375 / 0.310 / 0.981 / 0.199, and with
    :func:`edge_aware_volume` instead of the box 0.261 / 0.243 / 1.183 / 0.100
    (``benchmarks/hdr_vs_plain.py`` prints the table over 3 seeds and operators).
    """
    v = _check_volume(volume)
    index, peak = argmax_z(v)
    return _finish(v, z, index, peak=peak, interpolation=interpolation, window=window, median=median,
                   threshold_db=threshold_db, fill=fill, guide=guide, support=support, step=step,
                   peak_floor_db=peak_floor_db, end_prominence=end_prominence, bimodal_ratio=bimodal_ratio,
                   images=images, degree=degree, halo_drift=halo_drift, images_to_ref=images_to_ref,
                   repick_drift=repick_drift)


# ----------------------------------------------------------------------------------------------
# edge-aware focus volume


EDGE_SIGMA_RANGE = 0.1
"""Range sigma of :func:`aggregate_focus`, in the units of the focus images (display values in
[0, 1]; 0.1 is 0.4 decades of the log encoding of :func:`hdrsff.tonemap.local.sff_stack`)."""


def aggregate_focus(point_volume, images, window: int = 9, *, sigma_range: float = EDGE_SIGMA_RANGE,
                    out=None) -> np.ndarray:
    """Edge-aware W x W aggregation of a point focus measure (adaptive support weights).

    ``F[p, x] = sum_o w_p(x, x+o) f[p, x+o] / sum_o w_p(x, x+o)`` over the ``W x W`` offsets ``o``,
    with the joint-bilateral weight of the slice's own image ``I_p``,
    ``w_p(x, x') = exp(-(I_p(x) - I_p(x'))^2 / (2 sigma_range^2))``: the adaptive support weights of
    Yoon & Kweon (IEEE TPAMI 28(4), 2006) used for cost aggregation in stereo, here for the focus
    volume (the "cost volume filtering" of Hosni et al., IEEE TPAMI 35(2), 2013).  The box mean of
    a focus operator (``B_W[...]`` in ``shared/spec/focus_measures.md``) is the case
    ``sigma_range = inf``.

    Why: a W x W box straddling a height step or a silhouette adds the focus energy of the other
    side, which peaks at the other side's height; where the other side is brighter or more
    contrasted it wins the argmax, and the depth map is wrong in a band of W/2 pixels along every
    edge.  Pixels across an intensity edge of the slice get a small weight here, so each pixel's
    curve is made of the curves of the pixels that look like it.  At defocused slices the image
    is blurred and the weights approach the box; at the in-focus slice the edge is sharp and the
    support follows it.

    Parameters
    ----------
    point_volume : (P, H, W) array
        Focus measure with a small support, e.g. ``focus_volume(images, op, 1)``.
    images : (P, H, W) array
        The focus images the measure was computed on (the guide of each slice).
    window : int
        Side of the aggregation window (odd), pixels.
    sigma_range : float
        Range sigma in image units.
    out : (P, H, W) float32 array, optional
        Where to write the result; may be ``point_volume`` itself (each slice is read into a padded
        copy before its result is written).

    Returns
    -------
    float32 (P, H, W).  Borders are mirrored (``BORDER_REFLECT``).  Cost: ``W^2 / 2`` exponentials
    per voxel (the weight of ``o`` and ``-o`` is the same array, shifted).
    """
    f = _check_volume(point_volume)
    g = np.asarray(images, np.float32)
    if g.shape != f.shape:
        raise ValueError(f"images {g.shape} and point volume {f.shape} must have the same shape")
    win = int(window)
    if win < 1 or win % 2 == 0:
        raise ValueError(f"window must be a positive odd number of pixels, got {window}")
    if not sigma_range > 0:
        raise ValueError(f"sigma_range must be > 0, got {sigma_range}")
    r = win // 2
    if r == 0:
        return f.copy()
    inv = -0.5 / float(sigma_range) ** 2
    if out is None:
        out = np.empty_like(f)
    elif out.shape != f.shape or out.dtype != np.float32:
        raise ValueError(f"out must be a float32 array of shape {f.shape}")

    def one(k):
        out[k] = aggregate_slice(f[k], g[k], r, inv)

    parallel(one, range(f.shape[0]))
    return out


_STRIP_ROWS = 48  # rows per strip of aggregate_slice: the strip's arrays stay in the L2 cache


def aggregate_slice(f: np.ndarray, g: np.ndarray, r: int, inv: float) -> np.ndarray:
    """:func:`aggregate_focus` of one slice: ``f`` its point measure, ``g`` its image (both
    (H, W) float32), window ``2 r + 1``, ``inv = -1 / (2 sigma_range^2)``.

    OpenCV arithmetic (SIMD, no temporaries beyond one strip) over strips of
    :data:`_STRIP_ROWS` rows of the reflect-padded slice; the same sums as the definition, in the
    same order per pixel.
    """
    f = np.ascontiguousarray(f, np.float32)
    g = np.ascontiguousarray(g, np.float32)
    h, w = f.shape
    fp = cv2.copyMakeBorder(f, r, r, r, r, cv2.BORDER_REFLECT)  # numpy's "symmetric"
    gp = cv2.copyMakeBorder(g, r, r, r, r, cv2.BORDER_REFLECT)
    out = np.empty_like(f)
    for y0 in range(0, h, _STRIP_ROWS):
        y1 = min(h, y0 + _STRIP_ROWS)
        out[y0:y1] = _aggregate_strip(fp[y0:y1 + 2 * r], gp[y0:y1 + 2 * r], r, float(inv))
    return out


def _aggregate_strip(fp: np.ndarray, gp: np.ndarray, r: int, inv: float) -> np.ndarray:
    hp, wp_ = gp.shape
    h, w = hp - 2 * r, wp_ - 2 * r
    num = fp[r:r + h, r:r + w].copy()
    den = np.ones((h, w), np.float32)
    # offsets o = (dy, dx) > 0 in raster order; -o uses the same pair weights, shifted
    for dy in range(0, r + 1):
        for dx in range(-r, r + 1):
            if dy == 0 and dx <= 0:
                continue
            x0, x1 = max(0, -dx), wp_ - max(0, dx)
            d = cv2.subtract(gp[0:hp - dy, x0:x1], gp[dy:hp, x0 + dx:x1 + dx])  # pair (q, q + o)
            wgt = cv2.exp(cv2.multiply(d, d, scale=inv))
            # neighbour x + o of pixel x: the pair starts at q = x
            qx = r - x0
            w_plus = wgt[r:r + h, qx:qx + w]
            cv2.accumulateProduct(w_plus, fp[r + dy:r + dy + h, r + dx:r + dx + w], num)
            cv2.accumulate(w_plus, den)
            # neighbour x - o: the pair (x - o, x) starts at q = x - o
            qx = r - dx - x0
            w_minus = wgt[r - dy:r - dy + h, qx:qx + w]
            cv2.accumulateProduct(w_minus, fp[r - dy:r - dy + h, r - dx:r - dx + w], num)
            cv2.accumulate(w_minus, den)
    return cv2.divide(num, den)


POINT_OPERATORS = frozenset({"SML", "LAPM", "LAPE", "LAPD", "TENG", "GRAE", "GRAS", "GRAT", "BREN"})
"""Operators defined as the W x W box mean of a per-pixel quantity (``B_W[q]`` with ``q`` from a fixed
stencil): :func:`edge_aware_volume` evaluates them with no box (``point_window = 1``).  The others
(variances, histograms, moments, ratios of box means) get a 3 x 3 neighbourhood."""


def edge_aware_volume(images, operator: str = "SML", window: int = 9, *, sigma_range: float = EDGE_SIGMA_RANGE,
                      point_window: int | None = None) -> np.ndarray:
    """Focus volume of ``operator`` with the W x W box replaced by :func:`aggregate_focus`.

    The operator is evaluated with a ``point_window`` x ``point_window`` box (1: its own stencil
    only, e.g. the modified Laplacian's 3 x 3) and aggregated over ``window`` x ``window`` with the
    adaptive support weights of each slice.  Operators whose measure needs a neighbourhood (the
    variances, histograms, moments) need ``point_window >= 3``; the default is 1 for
    :data:`POINT_OPERATORS` and 3 for the others.  Stack operators (LAP3, GRA3) are evaluated on
    the whole stack with ``point_window``.

    Parameters
    ----------
    images : (P, H, W) array
        Grey focus images (e.g. :func:`hdrsff.tonemap.local.sff_stack`, or frames / 255).
    operator : str
        A registered focus operator (:data:`hdrsff.focus.OPERATORS`).
    window : int
        Aggregation window side (pixels, odd): the operator's ``W``.
    sigma_range : float
        Range sigma (image units), see :func:`aggregate_focus`.
    point_window : int, optional
        Window of the point measure (odd); default 1 or 3, see above.

    Returns
    -------
    float32 (P, H, W), for :func:`estimate_depth`.

    Notes
    -----
    Measured (``benchmarks/hdr_vs_plain.py``, 512 x 384, 14 slices, mean of 3 seeds, whole-frame
    RMSE in slices, HDR focus images; edge-aware against the box): SML 0.257 / 0.372 (screw),
    0.241 / 0.315 (letter), 1.195 / 0.995 (chip), 0.101 / 0.201 (dome); GLVA better on all four;
    TENG worse on three (e.g. screw 1.50 / 1.24), since a gradient measure of a blurred
    highlight's ramp is spread along the ramp, where the intensity weights cut the support.
    About 1 s per 14 slices of 512 x 384 for W = 9 (``W^2 / 2`` exponentials per voxel).
    """
    from . import focus_volume, get_operator

    g = np.ascontiguousarray(images, dtype=np.float32)
    if g.ndim != 3:
        raise ValueError(f"images must be a (P, H, W) stack, got shape {g.shape}")
    if point_window is None:
        point_window = 1 if get_operator(operator).name in POINT_OPERATORS else 3
    f = focus_volume(g, operator, int(point_window))
    return aggregate_focus(f, g, window, sigma_range=sigma_range, out=f)  # f is ours: aggregated in place
