"""The gates of the depth's reliability beyond Pertuz's R, and the re-pick of halo peaks.

A pixel whose fit passes the reliability threshold (:mod:`hdrsff.focus.reliability`) is still
unreliable where

* its peak lies at the first or last slice and does not stand out of its curve (the end gate,
  :data:`END_PROMINENCE`);
* its peak lies below a floor in units of image contrast, the operator's homogeneity degree times
  :data:`PEAK_FLOOR_DB` on the focus value (the floor gate, :func:`operator_degree`);
* its curve has two distinct peaks (:func:`bimodal`);
* given the focus images, its peak lies at a slice where the defocused light of a brighter or darker
  neighbour is sweeping through the window (the halo gate, :func:`halo`, :class:`HaloState`).

For operators that respond to a smooth intensity ramp (:func:`operator_ramp_response`,
:func:`repick_drift_for`), a clear halo peak is replaced by the curve's strongest non-halo peak
(:func:`halo_repick`), which is re-tested on its curve with the halo slices lowered (:func:`_retest`).
The gates are additions to Pertuz's criteria; the halo gate and the re-pick are hdrsff's own.
"""
from __future__ import annotations

import cv2
import numpy as np

from .peak import _fit, _half_from_width, _positions, _three_point, _three_point_width
from .reliability import _adaptive_threshold, _fit_error, _reliability_of
from .zaxis import _by_rows, _check_volume, _take

__all__ = [
    "END_PROMINENCE", "END_CLEAR", "BIMODAL_RATIO", "BIMODAL_SEPARATION", "PEAK_FLOOR_DB", "HALO_DRIFT", "HALO_CONTRAST",
    "HALO_MARGIN", "REPICK_DRIFT", "REPICK_WEIGHT", "REPICK_RAMP",
    "median_z", "bimodal", "halo", "HaloState", "halo_repick",
    "operator_degree", "operator_ramp_response", "repick_drift_for",
]


END_PROMINENCE = 2.0
"""A peak at the first or last slice is reliable only if it is at least this many times the median of
its focus curve (see :func:`hdrsff.focus.depth.estimate_depth`)."""

END_CLEAR = 4.0
"""A peak at the first or last slice at least this many times the median of its focus curve is a clear
peak, reliable whatever the fit error ``R`` says (the other gates still apply): the one-sided fit of a
surface that lies at the end of the stack meets a cusp, not a Gaussian, and its ``R`` falls below the
threshold while the depth, clamped to the end slice, is right.  The widened simulator's chip under a
ring light (surfaces at both ends): 99.9 % of its end pixels below the threshold had their argmax
within one slice of the truth, and the fill that replaced them took the die's depth into the mould."""

BIMODAL_RATIO = 0.5
"""A focus curve with a second, separate local maximum at least this fraction of its peak is
unreliable (see :func:`bimodal`)."""

BIMODAL_SEPARATION = 2
"""Slices between the argmax and a second maximum for it to count as a separate peak."""

PEAK_FLOOR_DB = 30.0
"""Pixels whose peak focus value is more than this many dB *of image contrast* below the 90th
percentile of the peak map are unreliable (see :func:`hdrsff.focus.depth.estimate_depth`): ``30 k`` dB of the focus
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
"""Confidence of a re-picked peak in the fill (:func:`hdrsff.focus.fill.fill_unreliable`'s ``soft_weight``)."""


# ----------------------------------------------------------------------------------------------
# the end and floor gates


def _end_prominent(index, peak, median, p: int, prominence: float) -> np.ndarray:
    """The end gate: false where the peak is at the first or last slice (``index`` 0 or ``p - 1``) and
    lower than ``prominence`` times the median of its curve (:data:`END_PROMINENCE`)."""
    end = (index == 0) | (index == p - 1)
    return ~end | (peak >= np.float32(prominence) * median)


def _end_clear(index, peak, median, p: int, clear: float) -> np.ndarray:
    """True where the peak is at the first or last slice and at least ``clear`` times the median of its
    curve (:data:`END_CLEAR`)."""
    end = (index == 0) | (index == p - 1)
    return end & (peak >= np.float32(clear) * median)


def _floor_level(peak: np.ndarray, peak_floor_db: float, degree) -> np.float32:
    """The peak floor: ``peak_floor_db`` dB of image contrast (``max(k, 1)`` times that on a focus value
    of degree ``k``, :func:`_degree`) below the 90th percentile of the peak map ``peak``
    (:data:`PEAK_FLOOR_DB`)."""
    ref = float(np.percentile(peak, 90))
    return np.float32(ref * 10.0 ** (-float(peak_floor_db) * _degree(degree) / 20.0))


def _apply_gates(reliable, index, peak, median, bimodal_mask, p: int, *, end_prominence, peak_floor_db,
                 degree) -> np.ndarray:
    """``reliable`` (changed in place) less the pixels that fail the end gate (``end_prominence``,
    needs the curves' ``median``), the bimodality gate (``bimodal_mask``, or ``None``) and the peak
    floor (``peak_floor_db``); a gate whose parameter is ``None`` is skipped."""
    if end_prominence is not None and p >= 3:
        reliable &= _end_prominent(index, peak, median, p, end_prominence)
    if bimodal_mask is not None:
        reliable &= ~bimodal_mask
    if peak_floor_db is not None and reliable.any():
        # the floor is in dB of image contrast: k times that on a focus value of degree k
        reliable &= peak >= _floor_level(peak, peak_floor_db, degree)
    return reliable


# ----------------------------------------------------------------------------------------------
# bimodality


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


def _median_and_bimodal(volume, index, bimodal_ratio):
    """``(median_z(volume), bimodal mask or None)``: the gates that need the argmax only."""
    med = median_z(volume)
    bim = bimodal(volume, index, bimodal_ratio, median=med) if bimodal_ratio is not None else None
    return med, bim


# ----------------------------------------------------------------------------------------------
# the halo gate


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


class HaloState:
    """The running state of :func:`halo` over slices that arrive one at a time (four maps).

    ``statistics(image)`` gives a slice's window mean (over the wider box) and window standard
    deviation; ``fold(mean, sd, at_peak)`` adds them (``at_peak``: the pixels whose peak is now
    this slice, e.g. :meth:`hdrsff.focus.running.StreamingDepth.push`'s mask); ``result()`` is the test.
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


# ----------------------------------------------------------------------------------------------
# the re-pick of halo peaks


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
    re-pick (the estimator passes the halo peaks that lie more than :data:`REPICK_DRIFT` of the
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
        curves a re-picked peak is judged on (:func:`_retest`) are the volume with the halo slices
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


def _repick(volume, images, state: "HaloState", candidates, index, first: dict, *, to_ref, z_fit, support,
            **test):
    """The halo re-pick of the estimator: ``(passed, subslice)`` of the re-picked peaks, or ``None``.

    :func:`halo_repick` finds the strongest non-halo peak of the ``candidates``; where it found one,
    :func:`_retest` applies the whole test to it on the curves with their halo slices lowered.
    ``first``: the first pass's per-pixel terms (``rel``, ``bad``, ``valid``, ``peak``, and the adaptive
    fit's ``"width"`` and ``"half"``, which are made here when the caller's own fit did not);
    ``test``: the rest of :func:`_retest`'s parameters."""
    pick, found, halo_p, low = halo_repick(volume, images, state, candidates, to_ref=to_ref)
    if not found.any():
        return None
    if "half" not in first and support == "auto":  # a caller's own fit
        pos, dzm = _positions(volume.shape[0], z_fit)
        first["width"] = _three_point_width(_three_point(volume, index, pos, 1, True), dzm)
        first["half"] = _half_from_width(first["width"])
    return _retest(volume, index, pick, found, halo_p, low, first, z_fit=z_fit, support=support, **test)


def _retest(volume, index, pick, found, halo_p, floor, first: dict, *, z_fit, interpolation, support, step,
            window, threshold_db, peak_floor_db, end_prominence, bimodal_ratio, degree):
    """The estimator's test (:func:`hdrsff.focus.depth._finish`) of the re-picked peaks: ``(passed,
    subslice)`` on ``found``.

    What a second pass of the estimator on the lowered curves (the volume with ``halo_p`` slices set
    to ``floor`` on ``found``) at index ``pick`` would decide there, computed on the pixels that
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
    fvalid = valid.reshape(-1)[ffl]
    ok = fvalid & (r.reshape(-1)[ffl] >= thr)
    fpeak = peak.reshape(-1)[ffl]
    if p >= 3 and (end_prominence is not None or bimodal_ratio is not None):
        med = median_z(fcols)[0]
        if end_prominence is not None:
            ok |= fvalid & _end_clear(fix[0], fpeak, med, p, END_CLEAR)
            ok &= _end_prominent(fix[0], fpeak, med, p, end_prominence)
        if bimodal_ratio is not None:
            ok &= ~bimodal(fcols, fix, bimodal_ratio, median=med[None])[0]
    if peak_floor_db is not None and (valid & (r >= thr)).any():
        ok &= fpeak >= _floor_level(peak, peak_floor_db, degree)
    passed = np.zeros(found.shape, bool)
    passed.reshape(-1)[ffl] = ok
    sub = np.zeros(found.shape, np.float32)
    sub.reshape(-1)[ffl] = sub_c[0, fpos]
    return passed, sub


# ----------------------------------------------------------------------------------------------
# the operators' homogeneity degree and ramp response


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
    """``repick_drift`` of :func:`hdrsff.focus.depth.estimate_depth` as :func:`hdrsff.pipeline.reconstruct` sets it:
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
