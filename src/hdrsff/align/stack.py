"""Registration of a whole focal stack onto its reference slice (:func:`estimate_alignment`), with
the stack-wide fit of magnification and rotation (:func:`_fit_steps`).

The difficulty is that neighbouring slices of a deep specimen are not two views of one image:
defocus changes what each region looks like, differently across the field.  Registered
naively (ECC on the slices SFF measures, as an earlier version of this registration did), the
simulator's screw and dome read about 0.25 % of magnification per slice where there is none
(6-7 px at the corners of a 14-slice stack).  Three things cause it, and the steps below answer each.

* A blurred highlight or edge is not, in a log or display encoding, the encoding of its sharp
  version blurred: in log the halo of a blooming highlight grows with the blur, and the 50 %
  point of a blurred edge moves towards its dark side.  Defocus blurs *light*: the registration
  works on linear light (the HDR radiance when it is given, else the images linearised).
* Between two differently defocused images any intensity fit is biased towards the scale that
  shrinks the blurrier one.  Each pair is blur-equalised in linear light (the sharper image is
  blurred locally, in scatter form, until the band energies agree), and registered on a
  representation that follows the phase of the texture more than its amplitude.
* Where the surface is inclined, the blur changes across the texture, and the texture is
  displaced from slice to slice along the blur gradient (by the gather-form defocus of the
  simulator, Pertuz's model ``focus_measures.md`` 5.1, by ~ kappa^2 dz grad h per slice): on
  a dome that displacement *is* a scale.  The fine fit is weighted towards flat regions, found
  from a rough depth of the coarsely aligned stack; what bias is left is averaged by fitting
  the magnification over the stack.

Algorithm (:func:`estimate_alignment`)
--------------------------------------
1. Every slice is reduced to linear-light luminance (``linear`` given: that; else
   ``domain``: sRGB-decoded display values or ``exp`` of log values), downsampled
   (``INTER_AREA``) to at most ``max_size`` px, divided by its local mean (Gaussian, 16 px: an
   exposure-free image, still linear at the scale of the defocus).  Registration image: its
   band-pass ``G_1 - G_3`` divided by the local amplitude ``sqrt(G_3 * B^2 + floor)``
   (:func:`hdrsff.align.prepare._representation`); the floor, twice the median local energy,
   keeps noise-only regions from being amplified.  Ladders of band energies
   (``log G_6 * (Laplacian G_0.5 * (G_s * x))^2``, ``s = 0, 0.5, ... max_blur`` px, stored at half
   size) for the equalisation.
2. Coarse chain: every slice ``b`` is registered to its neighbour ``a`` one step closer to the
   reference (``P // 2``): phase correlation of gradient magnitudes (``hdr.md`` 4.1,
   :func:`cv2.phaseCorrelate`, at <= 256 px), then Gauss-Newton on the half-size registration
   images.  The maps are composed onto the reference grid.
3. Weights on the reference grid: the coverage of every slice (eroded by 3 px: the frames of a
   drifting acquisition do not repeat their borders, and the simulator fills them by
   reflection), times ``1 / (1 + (|grad depth| / flat_slope)^2)``, the depth a focus-measure
   argmax of the coarsely aligned slices (:func:`_flat_weight`).
4. Fine fit of each pair: blur equalisation in linear light
   (:func:`hdrsff.align.equalise._equalised_pair`) with the coarse map, registration images of the
   equalised pair, weighted Gauss-Newton at the working size with a Cauchy re-weighting of the
   residuals and Lanczos-4 resampling (:func:`hdrsff.align.gauss_newton._lk`).
5. Stack-wide fit (``scale_degree``, default 1): ``log`` scale and rotation of slice ``k`` as a
   polynomial in ``k - ref`` by inverse-variance weighted least squares over the pairs; a pair
   whose scale is off the fit by more than 7e-4 per step and 25 standard errors keeps its own
   (an uneven focus step is real, :func:`_fit_steps`).  Translations stay per pair.  A pair's
   variance is the larger of the Gauss-Newton one and the tile-clustered ("sandwich") one of
   :func:`hdrsff.align.uncertainty.pair_band` (32 px tiles as clusters; White 1980, Liang & Zeger 1986):
   where defocus changes the look of a few structures (a blurred bright pad grows, the sharp
   side of a height step moves) those tiles disagree with the rest, and the pair's scale is
   that uncertain.  On independent_sim's chip (pillbox-like defocus, 1.6 px per slice) the
   pairs next to the reference read 1.1-1.5 % of scale per step where the truth is 0 (still)
   or 0.25 % (drift); with model-based variances alone they were "significant" (> 25 standard
   errors) and kept their own scale: 5.5 px at the corners on the still chip, 7.4 px off the
   same-focus near-truth on chip_drift; now 0.26 / 0.47 px (``tests/test_align_accuracy.py``);
   the simulator's stacks are unchanged (0.095 px on the 1024 x 768 screw).
6. Composition ``M_b = T_ab o M_a``, ``M_ref = I``; coverage; gains (least-squares brightness
   factor per slice, :func:`normalise_brightness`).

All the pairs that fell back are reported in one :class:`AlignmentWarning` line (one entry
each in ``Alignment.notes``).  A pair whose fit fails (singular, implausible -- scale step > 10 %, rotation > 0.05 rad, the
image centre more than ``max(3 px, 2 %)`` from the phase-correlation shift --, or whose
registration images correlate below 0.2) falls back to the phase-correlation shift, or to the
identity when phase correlation is inconclusive too, and says so (``Alignment.notes``, an
:class:`AlignmentWarning`); the next slice is then registered over the failed one.

Measurements
------------
Largest corner error over all slices, simulator (``simulate(name, drift_px=10,
magnification=0.0025)``, 512 x 384 px, 14 slices, HDR brackets, seed 0; registered on the merged
radiance), and time of :func:`estimate_alignment` on 2 cores:

=================  =========  =============  =========  ============
stack               screw      screw, drift   dome       dome, drift
=================  =========  =============  =========  ============
previous (ECC)      6.7 px     7.5 px         6.1 px     6.7 px
this registration   0.08 px    0.09 px        0.02 px    0.05 px
=================  =========  =============  =========  ============

Scatter-form defocus instead: 0.09 / 0.12 / 0.05 / 0.05 px; other seeds <= 0.16 px; at 384 x 288
<= 0.16 px.  1.0-1.7 s per stack (the ECC version: 2.5-4 s).  Each piece matters (worst of the
eight stacks above, gather and scatter): registered on the display images SFF measures instead
of the radiance 0.78 px; without the flat-region weights 1.6 px (the dome: its cap is a
scale-like displacement field); per-pair scales and rotations, no stack fit, 0.34 px (the top
slices of the dome, whose sharp structure is a specular highlight, are the least determined);
without the blur equalisation 0.17 px.  ``tests/test_align.py`` synthetic stacks (160 px, 9
slices): 0.02-0.06 px.  pcb_focus_stack at 1/4 and 1/2 size (JPEG, display-encoded): SSIM of
"""
from __future__ import annotations

import math
import warnings

import cv2
import numpy as np

from .alignment import Alignment, AlignmentWarning
from .brightness import normalise_brightness
from .flat import _FLAT_SMOOTH, _depth_index, _flat_weight
from .models import MODELS, _compose, _rescale, _scale_of
from .pair import _coarse_pair, _fine_pair, _one_line, _short
from .phase_correlation import _MIN_PHASE_RESPONSE, _phase_shift
from .prepare import _WINDOW, _domain_of, _grey, _grey_view, _prepare, _resize, _slice_options, _to_linear
from .warp import coverage_mask

_COVERAGE_MARGIN = 3  # px eroded off the rough coverage before it weights the fine fit


def _pmap(fn, items, workers):
    """``[fn(x) for x in items]`` on ``workers`` threads (:func:`hdrsff._threads.pmap`)."""
    from .._threads import pmap

    return pmap(fn, items, workers)


def _workers(workers) -> int:
    from .._threads import workers as default

    return default() if workers is None else max(1, int(workers))


def _linear_stack(images, linear, domain, f, workers=1):
    """Linear-light grey slices at the working size (and the domain used), on ``workers`` threads."""
    src = images if linear is None else linear
    dom = "linear" if linear is not None and domain == "auto" else domain
    if dom == "auto":
        dom = _domain_of([_grey(x) for x in src])
    return _pmap(lambda x: _resize(_to_linear(_grey_view(x), dom), f), src, workers), dom


def _similarity_parts(m):
    a = np.asarray(m, np.float64)[:, :2]
    p = 0.5 * (a[0, 0] + a[1, 1])
    q = 0.5 * (a[1, 0] - a[0, 1])
    return math.log(math.hypot(p, q)), math.atan2(q, p)


def _fit_steps(pair_mats, variances, ref, degree, centre, model, notes, tolerance: float = 7e-4,
               significance: float = 25.0):
    """Replace the pairs' scale (and rotation) by a weighted polynomial fit over the stack.

    ``log s(k)`` and ``theta(k)`` of slice ``k`` relative to the reference are modelled as
    ``sum_{j=1..degree} c_j (k - ref)^j``; every registered pair ``(a, b)`` measures the
    difference ``f(b) - f(a)``, weighted by the inverse variance of its Gauss-Newton estimate.
    Degree 1 is a constant magnification ratio per slice step, what a non-telecentric objective
    gives for equally spaced slices (magnification ~ 1 / object distance; ``hdr.md`` 4.2: "fit
    scale(k) with a low-order polynomial").  The fit carries the well-determined pairs over the
    ill-determined ones and averages the defocus bias of single pairs (on the simulator's dome
    up to 6e-4 in log scale per step, of one sign over several steps).

    A pair whose scale departs from the fit by more than ``tolerance`` (log scale per slice
    step; 7e-4 moves a point 300 px from the centre by 0.2 px) *and* by more than
    ``significance`` times its own standard error keeps its own scale and is left out of the fit
    (iteratively): such a departure is real -- the hand-focused pcb_focus_stack has steps from
    0.36 % to 0.99 % (departures of 63 to 250 standard errors), which a constant ratio would
    misplace by up to 5e-3 (SSIM of its fusion 0.83 instead of 0.94).  The Gauss-Newton standard
    error ignores the defocus bias, so the factor is large: the simulator's dome has pairs off by
    up to 13 standard errors (1e-3 per step, at the top slices, where the sharp structure is a
    specular highlight).  The rotation has no such exception: a focus drive does not
    turn the image from one slice to the next, and a single pair's rotation is its least
    determined parameter (9e-4 rad off on the simulator's dome at 384 x 288).  The pair's
    translation is kept by keeping the image of the ``centre``.
    """
    ks = [b for b in pair_mats if variances.get(b) is not None]
    fit_rot = model in ("similarity", "euclidean")
    fit_scale = model in ("similarity", "scale")
    if len(ks) < degree + 1 or not (fit_rot or fit_scale):
        return pair_mats
    basis = {b: np.array([(b - ref) ** j - (pair_mats[b][0] - ref) ** j for j in range(1, degree + 1)], np.float64)
             for b in pair_mats}
    parts = {b: _similarity_parts(pair_mats[b][1]) for b in pair_mats}

    def robust_fit(which, var_i, tol):
        keep = list(ks)
        coef = None
        for _ in range(len(ks)):
            if len(keep) < degree + 1:
                return None, set()
            A = np.array([basis[b] for b in keep])
            y = np.array([parts[b][which] for b in keep])
            sw = np.sqrt(np.array([1.0 / max(variances[b][var_i], 1e-16) for b in keep]))
            coef = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)[0]
            new = [b for b in ks if abs(parts[b][which] - basis[b] @ coef)
                   <= max(tol * abs(b - pair_mats[b][0]), significance * math.sqrt(variances[b][var_i]))]
            if new == keep:
                break
            keep = new
        return coef, set(keep)

    cs, keep_s = robust_fit(0, 0, tolerance) if fit_scale else (None, set())
    ct, keep_t = robust_fit(1, 1, math.inf) if fit_rot else (None, set())
    out = dict(pair_mats)
    c = np.asarray(centre, np.float64)
    for b, (a, m) in pair_mats.items():
        l0, t0 = parts[b]
        inside = b not in variances  # pairs without an estimate of their own (fallbacks) take the fit
        l1 = float(basis[b] @ cs) if cs is not None and (b in keep_s or inside) else l0
        t1 = float(basis[b] @ ct) if ct is not None and (b in keep_t or inside) else t0
        s1 = math.exp(l1)
        bmat = s1 * np.array([[math.cos(t1), -math.sin(t1)], [math.sin(t1), math.cos(t1)]])
        m = np.asarray(m, np.float64).copy()
        m[:, 2] = m[:, 2] + (m[:, :2] - bmat) @ c
        m[:, :2] = bmat
        out[b] = (a, m)
    if cs is not None:
        own = sorted(set(ks) - keep_s)
        notes.append(f"scale per slice step fitted: {math.exp(cs[0]):.6f}"
                     + ("" if degree == 1 else f" (degree {degree}: {np.round(cs, 8).tolist()})")
                     + (f"; slices {own} keep their own scale (beyond the fit by more than {tolerance:g})" if own else ""))
    return out


def _check_stack(images, linear, reference):
    """Check the slices of :func:`estimate_alignment` (and their ``linear`` version): one shape,
    finite values.  Returns ``(P, reference, H, W, every value >= 0)``."""
    p = len(images)
    if p < 1:
        raise ValueError("no images")
    ref = p // 2 if reference is None else int(reference)
    if not 0 <= ref < p:
        raise ValueError(f"reference {ref} outside 0..{p - 1}")
    if linear is not None and len(linear) != p:
        raise ValueError(f"linear has {len(linear)} slices, images {p}")
    h, w = _grey_view(images[0]).shape
    nonneg = True
    for k in range(p):
        g = _grey_view(images[k])
        if g.shape != (h, w):
            raise ValueError(f"slice {k} has shape {g.shape}, expected {(h, w)}")
        lo, hi = float(g.min()), float(g.max())  # NaN propagates through both; +-inf shows in one
        if not (np.isfinite(lo) and np.isfinite(hi)):
            raise ValueError(f"slice {k} has non-finite values")
        nonneg = nonneg and lo >= 0.0
        if linear is not None and linear is not images:
            lg = _grey_view(linear[k])
            if lg.shape != (h, w):
                raise ValueError(f"linear slice {k} has shape {lg.shape}, expected {(h, w)}")
            if not (np.isfinite(float(lg.min())) and np.isfinite(float(lg.max()))):
                raise ValueError(f"linear slice {k} has non-finite values")
    return p, ref, h, w, nonneg


def _coarse_chain(slices, order, ref, model, workers):
    """Step 1 of :func:`estimate_alignment`: the first estimate of every neighbour pair ``(a, b)`` of
    ``order`` (:func:`hdrsff.align.pair._coarse_pair`), on ``workers`` threads.

    A pair that fails is registered over its neighbour (to ``2 a - b``, when that one registered),
    else takes the phase-correlation shift, or the identity when phase correlation is inconclusive
    too.  Returns ``pair_mats`` (``{b: (a, M_ab)}``, working grids) and ``pairs`` (``{b: info}``).
    """
    p = len(slices)
    sh, sw = slices[0].rep.shape

    def coarse(ab):
        try:
            m, info = _coarse_pair(slices[ab[0]], slices[ab[1]], model=model)
            return m, info, ""
        except (cv2.error, ValueError, np.linalg.LinAlgError) as err:
            return None, None, _short(err)

    first = dict(zip(order, _pmap(coarse, order, workers)))
    pair_mats: dict[int, tuple[int, np.ndarray]] = {}
    pairs: dict[int, dict] = {}
    ok = {ref: True}
    for a, b in order:
        m, info, err = first[(a, b)]
        used = a
        if m is None:
            d, resp = _phase_shift(slices[a].phase, slices[b].phase)
            d = d / np.array([slices[a].phase.shape[1] / sw, slices[a].phase.shape[0] / sh])
            info = {"method": "phase", "cc": None, "phase_shift": d, "phase_response": resp,
                    "note": f"registration failed ({err}); phase-correlation shift used"}
            m = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]])
            a2 = 2 * a - b  # the neighbour may be the bad slice (blank, out of the field): skip over it
            if a != ref and 0 <= a2 < p and ok.get(a2, False):
                m2, info2, _ = coarse((a2, b))
                if m2 is not None:
                    info2["note"] = f"registered to slice {a2}: registration failed with slice {a}"
                    m, info, used = m2, info2, a2
            if info["method"] != "lk" and resp < _MIN_PHASE_RESPONSE:
                m = np.eye(2, 3)
                info["note"] += (f"; phase correlation inconclusive (response {resp:.3f}), "
                                 "slice taken as registered to its neighbour")
        ok[b] = info["method"] == "lk"
        pair_mats[b] = (used, m)
        pairs[b] = {"slice": b, "neighbour": used, **info}
    return pair_mats, pairs


def _chain(mats, order, ref, p):
    """The pair maps ``{b: (a, M_ab)}`` composed onto the reference grid along ``order``: ``(P, 2, 3)``."""
    comp = np.zeros((p, 2, 3))
    comp[ref] = np.eye(2, 3)
    for _, bb in order:
        used_, mm = mats[bb]
        comp[bb] = _compose(mm, comp[used_])
    return comp


def _fine_weights(slices, comp, flat_slope):
    """Step 2 of :func:`estimate_alignment`: weights of the fine fit on the reference grid (working
    size), from the composed coarse maps ``comp``: the coverage of every slice, eroded by
    :data:`_COVERAGE_MARGIN`, times the flat-region weight (:func:`hdrsff.align.flat._flat_weight`;
    ``flat_slope`` None: none); all ones where nothing is left."""
    p = len(slices)
    sh, sw = slices[0].rep.shape
    cov = coverage_mask(comp, (sh, sw)).astype(np.uint8)
    if _COVERAGE_MARGIN and min(sh, sw) > 8 * _COVERAGE_MARGIN:
        k_ = 2 * _COVERAGE_MARGIN + 1
        cov = cv2.erode(cov, np.ones((k_, k_), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    wref = cov.astype(np.float32)
    if flat_slope is not None and p >= 3:
        hh, hw = slices[0].phase.shape
        fx, fy = hw / sw, hh / sh
        depth = _depth_index(slices, [_rescale(c_, fx, fy) for c_ in comp], (hh, hw))
        flat = _flat_weight(depth, float(flat_slope), _FLAT_SMOOTH, 1.0 / fx)
        wref *= cv2.resize(flat, (sw, sh), interpolation=cv2.INTER_LINEAR)
    if not wref.any():
        wref = np.ones((sh, sw), np.float32)
    return wref


def _fine_chain(slices, pair_mats, pairs, order, comp, wref, ref, *, model, equalise, iterations, robust, workers):
    """Step 3 of :func:`estimate_alignment`: the fine fit (:func:`hdrsff.align.pair._fine_pair`) of every
    pair the coarse chain registered, weighted by ``wref`` carried onto the pair's first slice, on
    ``workers`` threads.

    Updates ``pair_mats`` and ``pairs`` in place (a pair whose fit fails keeps its coarse estimate,
    with a note) and returns the variances of the fitted log scale and rotation, ``{b: (var_s,
    var_r)}``: the larger of the Gauss-Newton and the tile-clustered one.
    """
    sh, sw = slices[0].rep.shape
    var_idx = {"similarity": (2, 3), "scale": (2, None), "euclidean": (None, 2)}.get(model)

    def fine(b):
        a, m = pair_mats[b]
        wa = cv2.warpAffine(wref, comp[a], (sw, sh), flags=cv2.INTER_LINEAR)  # onto slice a's grid
        if float(wa.mean()) < 0.02:
            wa = None
        info = pairs[b]
        check = info["phase_shift"] if (info["phase_response"] or 0) >= _MIN_PHASE_RESPONSE and a == b - np.sign(
            b - ref) else None
        try:
            return _fine_pair(slices[a], slices[b], m, model=model, equalise=equalise, window=_WINDOW,
                              iterations=iterations, robust=robust, weight=wa, check=check,
                              sandwich=var_idx is not None)
        except (cv2.error, ValueError, np.linalg.LinAlgError) as err:
            return None, _short(err)

    todo = [b for _, b in order if pairs[b]["method"] == "lk"]
    variances = {}
    for b, (m, lk) in zip(todo, _pmap(fine, todo, workers)):
        if m is None:
            pairs[b]["note"] = f"fine registration failed ({lk}); coarse estimate kept"
            continue
        pair_mats[b] = (pair_mats[b][0], m)
        pairs[b]["cc"] = lk["cc"]
        cv_ = lk["cov"]
        if var_idx is not None and cv_ is not None:
            variances[b] = tuple(float(cv_[i, i]) if i is not None else 1.0 for i in var_idx)
            if lk.get("sandwich") is not None:
                # the stack fit weighs each pair by the larger of its model-based and its
                # tile-clustered variance: a defocus artefact (a blurred pad, a step edge) that
                # drives a pair's scale is a few tiles disagreeing with the rest, noise is not
                sv = {"similarity": (2, 3), "scale": (2, None), "euclidean": (None, 3)}[model]
                variances[b] = tuple(max(v, float(lk["sandwich"][i, i])) if i is not None else v
                                     for v, i in zip(variances[b], sv))
    return variances


def estimate_alignment(
    images,
    *,
    model: str = "similarity",
    reference: int | None = None,
    max_size: int = 512,
    linear=None,
    domain: str = "auto",
    iterations: int = 10,
    equalise: bool = True,
    max_blur: float = 3.0,
    flat_slope: float | None = 0.02,
    scale_degree: int | None = 1,
    robust: float = 2.0,
    brightness: bool | str = "auto",
    workers: int | None = None,
    state: dict | None = None,
) -> Alignment:
    """Register every slice of a focal stack onto the reference slice's grid.

    Parameters
    ----------
    images : (P, H, W) array or sequence of P images
        One grey image per slice (colour ``(H, W, 3)`` is converted to luminance): the frames of
        an exposure bracket share the slice's transform.  Used for the registration unless
        ``linear`` is given, and for the brightness gains.
    model : {"similarity", "scale", "translation", "euclidean", "affine"}
        Motion model of each neighbour pair (see :data:`MODELS`).  "similarity" handles the
        magnification change with focus plus drift (and a residual rotation).
    reference : int, optional
        Reference slice, default ``P // 2`` (``formats.md``).
    max_size : int
        Registration runs on images downsampled (``INTER_AREA``) to at most this many pixels
        along the longer side; the maps are converted back to full resolution.
    linear : (P, H, W[, 3]) array, optional
        The same slices in linear light (HDR radiance; colour is reduced to luminance).  The
        registration then runs on these (recommended: defocus blurs light, see the module notes).
    domain : {"auto", "display", "linear", "log"}
        Intensity encoding of ``images`` when ``linear`` is not given: "display" (sRGB-like,
        integer or float in [0, 1]) is linearised by the sRGB curve, "log" by ``exp``; "auto"
        guesses (:func:`_domain_of`).
    iterations : int
        Gauss-Newton iterations of the fine level (it stops earlier when the corners move by
        less than 0.002 px).
    equalise : bool
        Equalise the local defocus blur of each pair before the fine fit.
    max_blur : float
        Largest extra blur (px at the working size) the equalisation applies.
    flat_slope : float or None
        Weight of a pixel in the fine fit ``1 / (1 + (|grad depth| / flat_slope)^2)``, the depth
        (in slices per pixel of the working size) from a rough focus measure of the coarsely
        aligned stack; None: uniform weights.
    scale_degree : int or None
        Replace the per-pair scale and rotation by a weighted polynomial of this degree in the
        slice index (:func:`_fit_steps`; 1 = a constant magnification ratio per slice step);
        None: keep each pair's own.
    robust : float
        Cauchy weight scale of the fine fit (in robust residual units, 0 = plain least squares).
    brightness : bool or "auto"
        Fit :attr:`Alignment.gain` on ``images`` (:func:`normalise_brightness`).  "auto": only
        when every value is >= 0 (a gain is meaningless on log radiance).
    workers : int, optional
        Threads (default: the CPU count, at most 4).
    state : dict, optional
        Receives what the motion test (:func:`hdrsff.align.motion.motion_test`) needs: ``slices`` (the
        prepared slices), ``pair_mats`` (final pair maps on the working grid, ``{b: (a, M_ab)}``),
        ``order``, ``weights`` (fine-fit weights on the reference grid) and ``composed``
        (working-grid maps onto the reference).

    Returns
    -------
    Alignment

    Notes
    -----
    Pairs that cannot be registered fall back to the phase-correlation shift, listed in
    ``Alignment.notes`` and reported by an :class:`AlignmentWarning`.
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, not {model!r}")
    p, ref, h, w, nonneg = _check_stack(images, linear, reference)
    nw = _workers(workers)
    f = min(1.0, float(max_size) / max(h, w))
    lins, dom = _linear_stack(images, linear, domain, f, nw)
    norm = float(np.mean(lins[ref]))
    norm = norm if norm > 0 else 1.0
    opts = _slice_options(max_blur if equalise else 0.0)
    if not equalise:
        opts["ladder_levels"] = 0
    slices = _pmap(lambda x: _prepare(x / np.float32(norm), **opts), lins, nw)
    sh, sw = slices[0].rep.shape
    centre_w = np.array([(sw - 1) / 2.0, (sh - 1) / 2.0])

    # 1. coarse chain (phase correlation + half-size Gauss-Newton), with fallbacks
    order = [(k - 1, k) for k in range(ref + 1, p)] + [(k + 1, k) for k in range(ref - 1, -1, -1)]
    pair_mats, pairs = _coarse_chain(slices, order, ref, model, nw)
    comp = _chain(pair_mats, order, ref, p)

    # 2. weights of the fine fit on the reference grid: coverage of every slice, flat regions
    wref = _fine_weights(slices, comp, flat_slope)

    # 3. fine fit of every registered pair on the equalised images, weighted
    variances = _fine_chain(slices, pair_mats, pairs, order, comp, wref, ref, model=model, equalise=equalise,
                            iterations=iterations, robust=robust, workers=nw)

    notes: list[str] = []
    failed = []
    for b in [b for _, b in order]:
        if pairs[b]["note"]:
            notes.append(f"slice {b} -> {pairs[b]['neighbour']}: {pairs[b]['note']}")
            failed.append((b, pairs[b]["note"]))
    if failed:
        warnings.warn(_one_line(failed), AlignmentWarning, stacklevel=3)
    fit_notes: list[str] = []
    if scale_degree is not None and model in ("similarity", "scale", "euclidean"):
        pair_mats = _fit_steps(pair_mats, variances, ref, int(scale_degree), centre_w, model, fit_notes)

    composed = _chain(pair_mats, order, ref, p)
    if state is not None:
        state.update(slices=slices, pair_mats=dict(pair_mats), order=order, weights=wref, reference=ref,
                     composed=composed.copy(), pairs=pairs, workers=nw)
    if (sh, sw) != (h, w):
        for k in range(p):
            if k != ref:
                composed[k] = _rescale(composed[k], w / sw, h / sh)
    composed[ref] = np.eye(2, 3)
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0, 1.0])
    scale = np.array([_scale_of(m) for m in composed])
    shift = np.array([m @ centre - centre[:2] for m in composed])
    al = Alignment(composed, ref, coverage_mask(composed, (h, w)), scale, shift, np.ones(p), model,
                   [pairs[b] for _, b in order], notes, float(sw) / w)
    al.fit = fit_notes[0] if fit_notes else ""
    al.domain = dom
    if brightness is True or (brightness == "auto" and nonneg):
        al.gain = normalise_brightness(images, al, aligned=False, max_size=256)
    return al
