"""Slice alignment of a focal stack: drift and focus-dependent magnification.

Real focal stacks are not registered: the stage wanders between slices and, in a microscope that
is not telecentric, the magnification changes with focus ("focus breathing";
``shared/spec/hdr.md`` section 4.2).  The paper aligns its slices with phase correlation
(Kuglin & Hines 1975, paper section 2, ref. [12]); pure translation leaves a radial
misregistration that grows towards the image edges, so here phase correlation only initialises
an area-based fit of a similarity (or another model of :data:`MODELS`).

Modules, each importing only those above it in this list:

* :mod:`~hdrsff.align.models`: the motion models (:data:`MODELS`) and 2 x 3 affine map helpers,
  :func:`corner_error`;
* :mod:`~hdrsff.align.alignment`: the result, :class:`Alignment`, and :class:`AlignmentWarning`;
* :mod:`~hdrsff.align.warp`: resampling with the maps (:func:`warp_slice`, :func:`unwarp_slice`,
  :func:`warp_volume`, :func:`apply_alignment`) and :func:`coverage_mask`;
* :mod:`~hdrsff.align.prepare`: the images the registration works on (linear light, registration
  images, band-energy ladders), prepared once per slice;
* :mod:`~hdrsff.align.equalise`: blur equalisation of a slice pair in linear light;
* :mod:`~hdrsff.align.gauss_newton`: the Gauss-Newton (Lucas-Kanade) fit of two images;
* :mod:`~hdrsff.align.phase_correlation`: the translation that initialises it;
* :mod:`~hdrsff.align.uncertainty`: the tile-clustered covariance of a pair's fitted similarity;
* :mod:`~hdrsff.align.pair`: registration of one pair (:func:`register_pair`);
* :mod:`~hdrsff.align.flat`: the flat-region weights of the fine fit (rough depth);
* :mod:`~hdrsff.align.brightness`: brightness gains (:func:`normalise_brightness`);
* :mod:`~hdrsff.align.stack`: registration of a whole stack (:func:`estimate_alignment`, the
  algorithm and its measurements) with the stack-wide fit of the magnification;
* :mod:`~hdrsff.align.motion`: the test that tells drift from defocus change (:func:`motion_test`,
  :class:`ChainTest`) and :func:`align_if_moving`;
* :mod:`~hdrsff.align.registrar`: slices registered as they arrive (:class:`PairRegistrar`).

Conventions
-----------
``Alignment.matrices[k]`` is the 2 x 3 affine map from reference-grid pixel coordinates
``(x, y)`` (x = column, pixel centres at integers) to slice ``k``'s pixel coordinates, so slice
``k`` is resampled onto the reference grid with ``cv2.warpAffine(..., flags=WARP_INVERSE_MAP)``
(:func:`warp_slice`).  This is the direction of ``cv2.findTransformECC`` (template -> input)
and of the simulator's ``slice_affine``.
"""
from __future__ import annotations

import importlib

__all__ = [
    "Alignment",
    "AlignmentWarning",
    "MODELS",
    "estimate_alignment",
    "align_if_moving",
    "STILL_PX",
    "register_pair",
    "PairRegistrar",
    "warp_slice",
    "unwarp_slice",
    "apply_alignment",
    "warp_volume",
    "normalise_brightness",
    "coverage_mask",
    "corner_error",
]

_NAMES = {  # submodule -> the names importable from hdrsff.align that it defines
    "models": ("MODELS", "corner_error", "_h", "_scale_of"),
    "alignment": ("Alignment", "AlignmentWarning"),
    "warp": ("coverage_mask", "warp_slice", "unwarp_slice", "warp_volume", "apply_alignment"),
    "gauss_newton": ("_lk",),
    "phase_correlation": ("_PHASE_QUANTUM", "_phase_shift"),
    "uncertainty": ("pair_band", "pair_statistics", "corners_jacobian"),
    "pair": ("register_pair",),
    "brightness": ("normalise_brightness",),
    "stack": ("estimate_alignment", "_fit_steps"),
    "motion": ("motion_test", "ChainTest", "Z_MOVING", "STILL_PX", "PROBE_SIZE", "align_if_moving"),
    "registrar": ("PairRegistrar",),
}
_SUBMODULE = {name: module for module, names in _NAMES.items() for name in names}
_SUBMODULES = ("models", "alignment", "warp", "prepare", "equalise", "gauss_newton", "phase_correlation",
               "uncertainty", "pair", "flat", "brightness", "stack", "motion", "registrar")


def __getattr__(name):  # lazy: `import hdrsff.align` loads a submodule (and OpenCV) only when a name is used
    module = _SUBMODULE.get(name)
    if module is not None:
        value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_SUBMODULE) | set(_SUBMODULES))
