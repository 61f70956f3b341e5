"""Camera response recovery from exposure brackets.

The camera maps the exposure ``X = E * t`` of a pixel (radiance ``E``, exposure time ``t`` in seconds)
to an 8-bit value ``Z = f(X)``.  This package recovers the inverse response

    g(z) = ln f^-1(z),   z = 0..255,

up to one global scale per channel, from differently exposed images of a static scene.  Three methods
(``shared/spec/hdr.md`` section 1), and a variant of the first:

* :func:`calibrate_debevec` (:mod:`.debevec`) -- Debevec & Malik 1997 (SIGGRAPH), "Recovering high
  dynamic range radiance maps from photographs": sparse weighted least squares on
  ``g(Z_ij) = ln E_i + ln t_ij`` with a second-difference smoothness prior (spec 1.1, recommendations 1.8);
* :func:`calibrate_robertson` (:mod:`.robertson`) -- Robertson, Borman & Stevenson 1999/2003: alternating
  estimation of the irradiances and of ``I(m) = f^-1(m)`` (spec 1.2);
* :func:`calibrate_mitsunaga` (:mod:`.mitsunaga`) -- Mitsunaga & Nayar 1999 (CVPR), "Radiometric self
  calibration": a polynomial inverse response fitted to ratios of consecutive exposures (spec 1.3);
* :func:`calibrate_slope` (:mod:`.slope`) -- Debevec & Malik's system with the curve's log slope as a
  P-spline (:mod:`.logslope`);
* :func:`calibrate_auto` (:mod:`.slope`) -- the log-slope curve unless its misfit to the data shows the
  camera's curve lies outside that model (a sharp knee), then Debevec's.

:func:`calibrate` picks one by name (:data:`METHODS`).  A bracket may be given for several focal slices:
samples are drawn from all of them (:mod:`.sampling`), which widens the set of radiances a bracket sees.
All methods return a :class:`Response` (:mod:`.curve`), normalised so that ``g(128) = 0`` in every
channel (as OpenCV's ``response[128] = 1``): a neutral mid-grey value maps to the same relative exposure
in each channel, which is the per-channel grey balance of spec 1.8.  The curve is made strictly
increasing (:func:`enforce_monotone`).

The saved form is the response CSV of ``shared/spec/formats.md`` ("Camera response"):
``value,exposure`` (grey) or ``value,exposure_r,exposure_g,exposure_b`` with ``exposure = exp(g)``.

Modules, lower first: :mod:`.curve` (the curve and its CSV), :mod:`.sampling` (input checks, weights,
pixel samples), :mod:`.gsolve` (Debevec & Malik's per-channel system), :mod:`.logslope` (the log-slope
model), then one module per method.  The names below are re-exported from them; a module constant such
as ``MAX_CANDIDATES`` is read from its own module (:mod:`.sampling`), so patch it there.
"""
from __future__ import annotations

from .curve import _CHANNEL_NAMES, MID, N_VALUES, Response, enforce_monotone
from .debevec import DEFAULT_DEBEVEC_SAMPLES, DEFAULT_SMOOTHNESS, _log_t_full, calibrate_debevec
from .gsolve import _gsolve, _normal_system
from .logslope import (
    SLOPE_BASIS,
    SLOPE_FLOOR,
    SLOPE_SMOOTHNESS,
    _bspline_basis,
    _fit_log_slope,
    _gsolve_slope,
    _held_out_cost,
    _slope_integrator,
)
from .mitsunaga import _mn_design, _mn_fit, _mn_pairs, calibrate_mitsunaga
from .robertson import _fill_missing_log, calibrate_robertson
from .sampling import (
    MAX_CANDIDATES,
    _as_masks,
    _as_stacks,
    _bracket_sum,
    _group_starts,
    _lexsort2,
    _pack,
    _random_pixels,
    _rank_within_groups,
    _usable,
    hat_weights,
    robertson_weights,
    select_samples,
)
from .slope import calibrate_auto, calibrate_slope

__all__ = [
    "Response",
    "hat_weights",
    "robertson_weights",
    "enforce_monotone",
    "select_samples",
    "calibrate_debevec",
    "calibrate_robertson",
    "calibrate_mitsunaga",
    "calibrate_slope",
    "calibrate_auto",
    "calibrate",
    "METHODS",
]

METHODS = {
    "debevec": calibrate_debevec,
    "robertson": calibrate_robertson,
    "mitsunaga": calibrate_mitsunaga,
    "slope": calibrate_slope,
    "auto": calibrate_auto,
}


def calibrate(stacks, exposures_s, method: str = "debevec", **kw) -> Response:
    """Recover the camera response with ``method`` ("debevec", "robertson", "mitsunaga", "slope" or "auto").

    ``stacks``: one (Q,H,W[,3]) uint8 bracket per focal slice; ``exposures_s``: (Q,) or (S,Q) seconds;
    other keywords go to the method's function.
    """
    try:
        fn = METHODS[method.lower()]
    except (KeyError, AttributeError):
        raise ValueError(f"unknown response method {method!r}; choose one of {sorted(METHODS)}") from None
    return fn(stacks, exposures_s, **kw)
