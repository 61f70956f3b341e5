"""The physical microscope simulator: ground truth for HDR shape-from-focus.

A microscope with coaxial (epi) illumination looks at a specimen's height map; a thin-lens
objective defocuses it slice by slice; a camera with a non-linear response, shot and read noise
and 8-bit quantisation records either an exposure bracket at every slice (HDR-SFF) or one
auto-exposed frame per slice (plain SFF). See :mod:`.specimens`, :mod:`.optics`,
:mod:`.camera` and :mod:`.acquire` for the models and their sources.

Beyond the defaults, :func:`simulate` takes what users acquire: brackets of 3-7 exposures 1-3
stops apart, S-curve / knee / linear responses with a black level and 8-16 bit output, vignetting
and pixel gain non-uniformity, a ring light, a pillbox defocus PSF, textureless patches, and the
extra ``slanted`` plane and ``sphere`` specimens; :func:`cases` names a set of such settings
(:mod:`.cases`).

>>> from hdrsff.simulate import simulate, write_acquisition
>>> acq = simulate("screw", height=96, width=128, n_slices=5)   # doctest: +SKIP
>>> write_acquisition(acq, "out/screw")                          # doctest: +SKIP
"""
from __future__ import annotations

from .acquire import (DEFAULT_EXPOSURES_S, REFERENCE_EXPOSURE_S, Acquisition, bracket_exposures, metering_weights,
                      simulate, write_acquisition)
from .camera import MID_GREY, RESPONSE_SHAPES, Camera, response_error_stops
from .cases import CASES, EXTRA_CASES, cases, simulate_case, write_case
from .optics import (LIGHTS, PSFS, BlurLadder, coaxial_radiance, defocus_sigma, kappa_from_na, pillbox_kernel,
                     ring_radiance, space_variant_blur, surface_cos, vignetting_map, warp_affine)
from .specimens import (ALL_SPECIMENS, EXTRA_SPECIMENS, MATERIALS, SPECIMENS, Specimen, default_pixel_um,
                        make_specimen)

__all__ = [
    "SPECIMENS", "EXTRA_SPECIMENS", "ALL_SPECIMENS", "MATERIALS", "Specimen", "make_specimen", "default_pixel_um",
    "Camera", "MID_GREY", "RESPONSE_SHAPES", "response_error_stops",
    "BlurLadder", "coaxial_radiance", "ring_radiance", "defocus_sigma", "kappa_from_na", "space_variant_blur",
    "surface_cos", "warp_affine", "pillbox_kernel", "vignetting_map", "PSFS", "LIGHTS",
    "Acquisition", "simulate", "write_acquisition", "metering_weights", "DEFAULT_EXPOSURES_S",
    "REFERENCE_EXPOSURE_S", "bracket_exposures",
    "CASES", "EXTRA_CASES", "cases", "simulate_case", "write_case",
]
