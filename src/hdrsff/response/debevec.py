"""Debevec & Malik's calibration: :func:`calibrate_debevec`.

Debevec & Malik 1997 (SIGGRAPH), "Recovering high dynamic range radiance maps from photographs":
sparse weighted least squares on ``g(Z_ij) = ln E_i + ln t_ij`` with a second-difference smoothness
prior (spec 1.1, recommendations 1.8), on pixels chosen by :func:`hdrsff.response.sampling.select_samples`.
The per-channel solve is :func:`hdrsff.response.gsolve._gsolve`, or with ``model="slope"`` the log-slope
model of :mod:`hdrsff.response.logslope`, or with ``model="auto"`` the log-slope model unless it fails
to fit the data (:data:`LACK_OF_FIT`).
"""
from __future__ import annotations

import numpy as np

from .curve import Response, enforce_monotone
from .gsolve import _gsolve
from .logslope import _gsolve_slope, _held_out_cost
from .sampling import _as_stacks, hat_weights, select_samples

DEFAULT_SMOOTHNESS = 10.0
DEFAULT_DEBEVEC_SAMPLES = 2000

NARROW_SPAN = 2.0
"""Exposure steps: where the samples' log radiance spans (5-95 %) fewer than this many steps of the
bracket, the smoothness is raised by ``(NARROW_SPAN * step / span)^2`` (:func:`_span_factor`)."""

LACK_OF_FIT = 1.8
"""``model="auto"``: the log-slope curve is taken unless its data cost (Debevec's weighted consistency
residual over the samples, all channels) exceeds this many times the free-form curve's.  The log-slope
model is a restricted one (a smooth log slope: gamma curves with a black level, S-curves); where the
camera's curve lies outside it (a sharp knee) its misfit is systematic and large.  On the synthetic
cameras of ``tests/_camera.py`` (``RESPONSE_CASES``, seeds 0 and 1) the ratio is 0.68-1.31 where the
log-slope curve is the more accurate (gamma and S-curves, 1-3 stops apart: RMS 0.001-0.075 stops
against Debevec's 0.006-0.214), 1.52-1.70 on a knee 3 stops apart (log-slope 0.067, Debevec 0.12),
and 2.06-3.00 on a knee 1-2 stops apart, where Debevec's curve is right (0.009-0.037 against
0.086-0.120); 1.8 lies between the last two groups."""


def _log_t_full(log_t, n, p):
    log_t = np.asarray(log_t, dtype=np.float64)
    return np.broadcast_to(log_t, (n, p)) if log_t.ndim == 1 else log_t


def calibrate_debevec(stacks, exposures_s, *, smoothness=None, n_samples=None, seed=0, mask=None,
                      model="debevec") -> Response:
    """Recover the inverse response with Debevec & Malik's least squares (spec 1.1, 1.8).

    Minimises, per channel,

        sum_ij [w(Z_ij) (g(Z_ij) - ln E_i - ln t_ij)]^2 + lam^2 sum_{z=1}^{254} [w(z) g''(z)]^2

    with the hat weight ``w`` (zero at 0 and 255), ``g''(z) = g(z-1) - 2 g(z) + g(z+1)`` and ``g(128) = 0``.
    The system (one row per sample and exposure, 254 smoothness rows, 256 + N unknowns) is solved in
    float64 through its normal equations, the diagonal ``ln E`` block eliminated exactly (a dense
    256 x 256 solve; the former sparse LU, ``scipy.sparse.linalg.spsolve``, agrees to 1e-9).

    Parameters
    ----------
    stacks : list of ndarray
        One bracket per focal slice, (Q,H,W) or (Q,H,W,3) uint8.
    exposures_s : array_like
        (Q,) exposure times in seconds, or (S,Q) per slice.
    smoothness : float, optional
        ``lambda`` per data row (default 10).  **Rule:** the smoothness rows are weighted
        ``lam = smoothness * sqrt(n_rows / 254)``, with ``n_rows`` the number of data rows of non-zero
        weight, so the balance between data and prior does not change with the number of samples or
        exposures (the cause of OpenCV issue #26613; spec 1.7).  For OpenCV's defaults (70 samples,
        5 exposures) its ``lambda = 10`` corresponds to ``smoothness`` of about 8.5.
    n_samples : int, optional
        Pixels used (default 2000), chosen by :func:`select_samples`.
    seed : int
        Seed of the sample choice.
    mask : (H,W) bool or list of them, optional
        False on pixels that must not be sampled.
    model : {"debevec", "slope"}
        ``"debevec"`` (default): the system above.  ``"slope"``: :func:`_gsolve_slope`, the curve
        parametrised by its log slope ``h = dz/d ln X`` (a P-spline whose penalty leaves gamma curves
        with a black level and logistic-in-log S-curves unpenalised), fitted to values >=
        :data:`~hdrsff.response.logslope.SLOPE_FLOOR`; more accurate on such cameras, less on a sharp
        knee (docs/response.md).

    Returns
    -------
    Response
        ``method="debevec"``; ``g(128) = 0`` per channel; made strictly increasing.

    Notes
    -----
    Deviations from OpenCV ``CalibrateDebevec``: float64 (not float32) and a sparse solve instead of a
    dense SVD; zero end weights; smoothness scaled with the number of data rows; low-variance samples
    stratified over the radiance range instead of a fixed grid; samples that are clipped in all but one
    exposure are dropped.
    """
    st, times = _as_stacks(stacks, exposures_s)
    lam = DEFAULT_SMOOTHNESS if smoothness is None else float(smoothness)
    if lam <= 0:
        raise ValueError("smoothness must be > 0")
    n = DEFAULT_DEBEVEC_SAMPLES if n_samples is None else int(n_samples)
    z, log_t = select_samples(st, times, n, seed, mask=mask)
    if z.shape[0] == 0:
        raise ValueError("no usable sample: every pixel is clipped in all but one exposure")
    z = z[..., None] if z.ndim == 2 else z
    lt = _log_t_full(log_t, z.shape[0], z.shape[1])
    if model not in ("debevec", "slope", "auto"):
        raise ValueError(f"unknown model {model!r}; choose 'debevec', 'slope' or 'auto'")
    channels = range(z.shape[-1])
    if model == "auto":
        free = [enforce_monotone(_gsolve(z[..., c], lt, lam)) for c in channels]
        smooth = [enforce_monotone(_gsolve_slope(z[..., c], lt, lam)) for c in channels]
        cost_free = sum(_held_out_cost(z[..., c], lt, free[c]) for c in channels)
        cost_smooth = sum(_held_out_cost(z[..., c], lt, smooth[c]) for c in channels)
        if cost_smooth <= LACK_OF_FIT * cost_free:
            return Response(enforce_monotone(np.stack(smooth, axis=1)), method="slope")
        return Response(enforce_monotone(np.stack(free, axis=1)), method="debevec")
    solve = {"debevec": lambda zc, lm: _gsolve(zc, lt, lm),
             "slope": lambda zc, lm: _gsolve_slope(zc, lt, lm)}[model]
    g = np.stack([solve(z[..., c], lam) for c in channels], axis=1)
    if model == "debevec":
        factor = _span_factor(z, lt, g)
        if factor > 1.0:
            g = np.stack([solve(z[..., c], lam * factor) for c in channels], axis=1)
    return Response(enforce_monotone(g), method="debevec")


def _span_factor(z: np.ndarray, log_t: np.ndarray, g: np.ndarray) -> float:
    """How much smoother the curve must be where the samples hold too narrow a range of radiance.

    The data rows tie ``g`` at the values one radiance takes in the bracket's exposures, so where
    every sample's radiance lies within less than about one exposure step of the others (a plane
    of one albedo under even light) they fix ``g`` only at a few clusters of values a step apart,
    and any wave with the bracket's period between them fits as well: the simulator's slanted
    plane (samples over 1.3 stops, steps of 2) came out with a +-0.2 stop wave, 0.094 stops RMS.
    The curve's shape between the clusters then comes from the prior alone, which must outweigh
    the noise: the smoothness is multiplied by ``(NARROW_SPAN * step / span)^2`` where the 5-95 %
    span of the samples' log radiance (from ``g``) is below :data:`NARROW_SPAN` exposure steps
    (there: 9.8, and the wave 0.094 -> 0.011 stops); elsewhere the factor is 1 (every other scene
    we validate spans 5.5 stops or more)."""
    w = hat_weights()
    zc = z[..., 0]
    lt = np.asarray(log_t, np.float64)
    wz = w[zc]
    lne = (wz * (g[zc, 0] - lt)).sum(axis=1) / np.maximum(wz.sum(axis=1), 1e-12)
    used = wz.sum(axis=1) > 0
    steps = np.diff(np.sort(lt, axis=1), axis=1)
    steps = steps[steps > 1e-9]
    if used.sum() < 10 or steps.size == 0:
        return 1.0
    span = float(np.subtract(*np.percentile(lne[used], [95, 5])))
    step = float(np.median(steps))
    if span >= NARROW_SPAN * step:
        return 1.0
    return float((NARROW_SPAN * step / max(span, 0.05 * step)) ** 2)
