"""Depth from a focus volume: the shape-from-focus back end, step by step.

This is the back end of Pertuz's ``sff.m`` (``shared/spec/focus_measures.md`` section 2.2, tag
SFF16) with the fixes the spec asks for; :func:`estimate_depth` runs the whole chain and returns a
:class:`DepthResult`:

1. coarse depth ``I*(y, x) = argmax_p F[p, y, x]`` (Nayar & Nakagawa 1994; paper eq. 2;
   :func:`hdrsff.focus.zaxis.argmax_z`);
2. Gaussian interpolation of the focus curve around it: Pertuz's three-point ``gauss3P``
   generalised to a weighted least-squares fit whose support adapts to the width of the curve, a
   parabola-on-F fallback, and a one-sided fit for the peaks at the stack ends
   (:func:`hdrsff.focus.peak.interpolate_peak`);
3. the reliability ``R`` of Pertuz, Puig & Garcia (IMAVIS 2013) in the ``fstack.m`` (FST16) form
   with the peak focus *value*, and its adaptive threshold (:mod:`hdrsff.focus.reliability`);
4. the gates (:mod:`hdrsff.focus.gates`): an end peak must stand out of its curve, a curve with two
   distinct peaks is unreliable, the peak must lie above a floor in units of image contrast (the
   operator's homogeneity degree), and, given the focus images, a peak at a slice where the light
   of a defocused neighbour is sweeping through the window is unreliable, or, for operators that
   respond to such a ramp, replaced by the curve's strongest non-halo peak;
5. the equalisation of the fitted offsets over the stack (:func:`hdrsff.focus.peak.equalise_offsets`);
6. an edge-aware, dense fill of the unreliable pixels from the reliable ones: push-pull with joint
   bilateral upsampling (:func:`hdrsff.focus.fill.fill_unreliable`), and an optional median filter.

The focus volume itself may be built with adaptive support weights instead of the operators' W x W
box (:mod:`hdrsff.focus.aggregate`).  The names of those modules are importable from here as well.

Units: ``z`` (slice positions) and every depth are in micrometres; slice indices are 0-based.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from . import peak as _peak
from .fill import FILL_SIGMA_RANGE, _median, fill_consistent, fill_unreliable
from .gates import (BIMODAL_RATIO, END_CLEAR, END_PROMINENCE, HALO_CONTRAST, HALO_DRIFT, HALO_MARGIN, PEAK_FLOOR_DB,
                    REPICK_WEIGHT, _apply_gates, _end_clear, _halo_state, _median_and_bimodal, _repick)
from .peak import _fit
from .reliability import DEFAULT_THRESHOLD_DB, _adaptive_threshold, _fit_error, _reliability_of
from .zaxis import _by_rows, _check_volume, _check_z, argmax_z, index_to_z, z_to_index

# the names other modules import from here, from their homes
from .aggregate import (EDGE_SIGMA_RANGE, POINT_OPERATORS, aggregate_focus, aggregate_slice,  # noqa: F401
                        edge_aware_volume)
from .gates import (BIMODAL_SEPARATION, REPICK_DRIFT, REPICK_RAMP, HaloState, bimodal, halo,  # noqa: F401
                    halo_repick, median_z, operator_degree, operator_ramp_response, repick_drift_for)
from .peak import (AUTO_HMAX, AUTO_KAPPA, AUTO_MIN_SIGMA, END_MARGIN, _auto_half, _positions,  # noqa: F401
                   _three_point, _weighted_ls, interpolate_peak)
from .reliability import reliability  # noqa: F401
from .zaxis import _take  # noqa: F401

__all__ = [
    "DepthResult",
    "DEFAULT_THRESHOLD_DB",
    "interpolate_peak",
    "reliability",
    "fill_unreliable",
    "fill_depth",
    "estimate_depth",
    "aggregate_focus",
    "edge_aware_volume",
    "bimodal",
    "halo",
    "operator_degree",
    "index_to_z",
    "z_to_index",
]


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


def _finish(volume, z, index, *, interpolation, window, median, threshold_db, fill, guide, support, step,
            peak_floor_db=PEAK_FLOOR_DB, fit=None, end_prominence=END_PROMINENCE,
            bimodal_ratio=BIMODAL_RATIO, images=None, degree: float = 1.0,
            halo_drift: float | None = HALO_DRIFT, images_to_ref=None, peak=None,
            repick_drift: float | None = None) -> DepthResult:
    """Shared tail of :func:`estimate_depth` and the quad-tree: fit, R, threshold, gates, halo re-pick,
    equalisation of the offsets, fill."""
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
    g = np.asarray(images) if want_halo else None
    if want_halo:
        if g.shape != volume.shape:
            raise ValueError(f"images {g.shape} must have the focus volume's shape {volume.shape}")

    # 1. the peak fit and its reliability; the gates that need only the argmax run on threads
    # meanwhile (each of them, and the fit, is threaded by rows as well: together they keep both
    # cores busy)
    with ThreadPoolExecutor(2, thread_name_prefix="hdrsff-gates") as ex:
        gates = ex.submit(_median_and_bimodal, volume, index, bimodal_ratio) if want_med else None
        halo_job = ex.submit(_halo_state, g, index, window, halo_drift, HALO_CONTRAST, HALO_MARGIN,
                             images_to_ref) if want_halo else None
        fit, rel, bad, r, thr = _fit_reliability(volume, index, fit, window, threshold_db, keep, first,
                                                 z_fit=z_fit, interpolation=interpolation, support=support,
                                                 step=step)
        sub, sig, amp, valid, centre = fit
        peak = volume.max(axis=0) if peak is None else peak
        med, bim = gates.result() if gates is not None else (None, None)
        state = halo_job.result() if halo_job is not None else None
    # 2. the end, bimodality and floor gates
    passed = valid & (r >= thr)
    if med is not None and end_prominence is not None:  # clear end peaks pass whatever their fit error
        passed |= valid & _end_clear(index, peak, med, p, END_CLEAR)
    reliable = _apply_gates(passed, index, peak, med, bim, p, end_prominence=end_prominence,
                            peak_floor_db=peak_floor_db, degree=degree)
    # 3. the halo gate, and the re-pick of the clear halo peaks (re-tested on their lowered curves)
    repicked = None
    if state is not None and reliable.any():
        hal = state.result()
        reliable &= ~hal
        if repick_drift is not None:
            cand = hal & (state.position() > np.float32(repick_drift))
            if cand.any():
                first.update(rel=rel, bad=bad, valid=valid, peak=peak)
                got = _repick(volume, g, state, cand, index, first, to_ref=images_to_ref, z_fit=z_fit,
                              support=support, interpolation=interpolation, step=step, window=window,
                              threshold_db=threshold_db, peak_floor_db=peak_floor_db,
                              end_prominence=end_prominence, bimodal_ratio=bimodal_ratio, degree=degree)
                if got is not None:
                    repicked, sub_r = got
                    sub = np.where(repicked, sub_r, sub).astype(np.float32)
    # 4. the periodic bias of the fitted offset (hdrsff.focus.peak), once on the final offsets
    if interpolation == "gauss" and _peak.EQUALISE and p >= 3 and _peak.even_slices(zz):
        inner = valid & (index > 0) & (index < p - 1)
        if repicked is not None:
            inner = inner | repicked
        sub, _ = _peak.equalise_offsets(sub, inner, p)
    # 5. the depth, and the fill of the unreliable pixels
    depth = index_to_z(sub, zz)
    if fill:
        depth = fill_depth(depth, reliable, r, thr, zz, guide, median=median, soft=repicked)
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


def fill_depth(depth, reliable, r, threshold, z, guide=None, *, median: int = 0, soft=None, votes=None):
    """The fill of :func:`estimate_depth`: the unreliable pixels of ``depth`` from the reliable ones
    (:func:`hdrsff.focus.fill.fill_consistent`, range sigma :data:`FILL_SIGMA_RANGE`), the pixels whose
    reliability ``r`` passed ``threshold`` but a gate removed voting where they agree with their
    neighbours (only within ``votes`` when given), the halo re-pick's ``soft`` pixels with
    :data:`REPICK_WEIGHT`; then the ``median``."""
    zz = np.asarray(z, np.float64)
    dz = float(np.median(np.abs(np.diff(zz)))) if zz.size >= 2 else 1.0
    cand = (np.asarray(r) >= threshold) & ~np.asarray(reliable, bool)
    if votes is not None:
        cand &= votes
    return fill_consistent(depth, reliable, cand, dz, guide, sigma_range=FILL_SIGMA_RANGE, median=median,
                           soft=soft, soft_weight=REPICK_WEIGHT)


def _fit_reliability(volume, index, fit, window, threshold_db, keep: bool, first: dict, *, z_fit,
                     interpolation, support, step):
    """Step 1 of :func:`_finish`: ``(fit, rel, bad, R, threshold)``.

    ``fit``: the caller's (the quad-tree's), else :func:`hdrsff.focus.peak._fit`'s; ``rel, bad``: the
    per-pixel fitting error and its mask (:func:`hdrsff.focus.reliability._fit_error`), returned for
    the halo re-pick's re-test when ``keep`` (else ``None``); then the fit also puts its adaptive
    width maps in ``first``."""
    if fit is None:
        fit = _fit(volume, index, interpolation, z_fit, support, step, stash=first if keep else None)
    sub, sig, amp, valid, centre = fit
    amp_r = np.where(valid, amp, np.float32(0)).astype(np.float32)
    rel, bad = _by_rows(lambda rs: _fit_error(volume[:, rs], centre[rs], sig[rs], amp_r[rs]), volume.shape[1])
    r = _reliability_of(rel, bad, window)
    if not keep:
        rel = bad = None
    thr = _adaptive_threshold(r, valid, threshold_db)
    return fit, rel, bad, r, thr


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
