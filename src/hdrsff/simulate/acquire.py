"""Simulated acquisition: render a specimen through the microscope and camera, and write it to disk.

:func:`simulate` chains the physical stages in their real order:

1. :func:`~.specimens.make_specimen` -- height, albedo, specular strength, roughness, mask;
2. :func:`~.optics.coaxial_radiance` (or :func:`~.optics.ring_radiance`, ``light="ring"``) --
   light leaving the in-focus surface;
3. per slice z_p: :class:`~.optics.BlurLadder` -- thin-lens defocus, sigma = kappa·|z_p - h|
   (simblur, ``shared/spec/focus_measures.md`` §5.1; or the uniform disc of radius 2 sigma,
   ``psf="pillbox"``), then an optional per-slice affine warp (the hook for stage drift /
   focus-dependent magnification), then the lens's vignetting (``vignetting``). The result is
   the true irradiance reaching the sensor, kept as :attr:`Acquisition.radiance`;
4. :class:`~.camera.Camera` -- pixel gain non-uniformity (``prnu``), exposure, shot + read noise,
   response curve (``response``), pedestal (``black_level``), quantisation (``bits``):
   either an exposure bracket at every slice (HDR-SFF, ``mode="bracket"``) or one frame per slice
   at the exposure the camera's own meter picks (plain SFF, ``mode="auto"``).

:func:`write_acquisition` writes the frames and a manifest exactly as a real acquisition would
(``shared/spec/formats.md``), plus the ground truth in ``truth/``.

The two modes of the same ``name``/``seed``/size render identical specimens and identical
per-slice radiance, so plain and HDR shape-from-focus can be compared on the same scene.
"""
from __future__ import annotations

import csv
import json
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .camera import RESPONSE_SHAPES, Camera
from .optics import (LIGHTS, PSFS, BlurLadder, coaxial_radiance, defocus_sigma, drift_affines, ring_radiance,
                     surface_cos, vignetting_map, warp_affine)
from .specimens import Specimen, default_pixel_um, make_specimen

__all__ = ["Acquisition", "simulate", "write_acquisition", "DEFAULT_EXPOSURES_S", "REFERENCE_EXPOSURE_S",
           "HIGHLIGHT_EXPOSURE_S", "LAMPS", "bracket_exposures",
           "metering_weights"]

REFERENCE_EXPOSURE_S = 0.01
"""Centre of the default bracket (s).  With ``lamp="centre"`` the scene's robust log-midrange (the
geometric mean of the 1st and 99th percentiles of the luminance reaching the sensor at the middle
slice) is exposed at the log-centre of the camera's code range (:meth:`Camera.centre_exposure`) at
this exposure time."""

DEFAULT_EXPOSURES_S: tuple[float, ...] = tuple(REFERENCE_EXPOSURE_S * 4.0 ** k for k in (-2, -1, 0, 1, 2))
"""Default bracket: 5 exposures two stops apart (0.625 ms .. 160 ms)."""

HIGHLIGHT_EXPOSURE_S = DEFAULT_EXPOSURES_S[0]
"""With the default ``lamp="highlights"``, the scene's highlights (:data:`HIGHLIGHT_PERCENTILE`) are
exposed :data:`HIGHLIGHT_HEADROOM_STOPS` below the white clip at this exposure time (the shortest
of the default bracket)."""

HIGHLIGHT_PERCENTILE = 99.9
"""Percentile of the luminance reaching the sensor (per slice; the largest over the focus sweep) that
stands for the scene's highlights."""

HIGHLIGHT_HEADROOM_STOPS = 1.0
"""Headroom (stops) between the highlights in the shortest default exposure and the white clip."""

LAMPS = ("highlights", "centre")


def bracket_exposures(n_exposures: int = 5, stops: float = 2.0, shortest_s: float | None = None) -> tuple[float, ...]:
    """An exposure bracket: ``n_exposures`` times ``stops`` stops apart, from ``shortest_s`` up
    (default :data:`HIGHLIGHT_EXPOSURE_S`, where the default lamp exposes the highlights).

    ``bracket_exposures(5, 2)`` is :data:`DEFAULT_EXPOSURES_S`; the brief's range is 3-7 exposures,
    1-3 stops apart (any n >= 1 and stops > 0 are accepted).
    """
    n = int(n_exposures)
    if n < 1 or n != n_exposures:
        raise ValueError(f"n_exposures must be a positive integer, got {n_exposures}")
    st = float(stops)
    if not (np.isfinite(st) and st > 0):
        raise ValueError(f"stops must be > 0, got {stops}")
    t0 = HIGHLIGHT_EXPOSURE_S if shortest_s is None else float(shortest_s)
    if not (np.isfinite(t0) and t0 > 0):
        raise ValueError(f"shortest_s must be > 0, got {shortest_s}")
    return tuple(t0 * 2.0 ** (st * k) for k in range(n))

_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


@dataclass
class Acquisition:
    """A simulated focal stack (with exposure brackets or auto-exposed frames) and its ground truth.

    Attributes
    ----------
    z_um : (P,) stage positions in µm, increasing.
    exposures_s : exposure times in seconds: (Q,) for ``mode="bracket"`` (the same bracket at every
        slice), (P,) for ``mode="auto"`` (one auto-exposed frame per slice). See :meth:`exposure`.
    frames : ``frames[p][q]`` image (H, W) or (H, W, 3) RGB of slice p, exposure q: uint8, or uint16
        codes 0 .. 2**bits - 1 for a camera of more than 8 bits.
    radiance : (P, H, W[, 3]) float32 true irradiance reaching the sensor at each slice (after
        defocus, before the camera): ``frames[p][q] == camera.expose(radiance[p], t_pq)``, and with
        noise off ``frames[p][q] == round(255 · f(radiance[p] · t_pq))``.
    specimen : the :class:`~.specimens.Specimen` (true height map and mask).
    camera : the :class:`~.camera.Camera` (its true response curve).
    mode : ``"bracket"`` or ``"auto"``.
    kappa_px_per_um : defocus blur growth (sigma in px per µm of defocus).
    params : every parameter of the simulation (written to ``truth/scene.json``).
    vignetting : (H, W) float32 relative irradiance of the lens's vignetting (already in
        ``radiance``), or None.
    pixel_gain : (H, W) float32 fixed per-pixel gain of the sensor (PRNU), or None:
        ``frames[p][q] == camera.expose(radiance[p], t_pq, rng, gain=pixel_gain)``.
    """

    z_um: np.ndarray
    exposures_s: np.ndarray
    frames: list
    radiance: np.ndarray
    specimen: Specimen
    camera: Camera
    mode: str = "bracket"
    kappa_px_per_um: float = 0.0
    params: dict = field(default_factory=dict)
    vignetting: np.ndarray | None = None
    pixel_gain: np.ndarray | None = None

    @property
    def flat_field(self) -> np.ndarray | None:
        """(H, W) float32 vignetting x pixel gain: what a flat-field calibration would measure
        (None when both are uniform)."""
        if self.vignetting is None and self.pixel_gain is None:
            return None
        v = np.ones(self.specimen.shape, np.float32) if self.vignetting is None else self.vignetting
        return (v * (1.0 if self.pixel_gain is None else self.pixel_gain)).astype(np.float32)

    @property
    def n_slices(self) -> int:
        return len(self.z_um)

    @property
    def n_exposures(self) -> int:
        return len(self.frames[0])

    def exposure(self, p: int, q: int = 0) -> float:
        """Exposure time (s) of frame ``frames[p][q]``."""
        return float(self.exposures_s[p] if self.mode == "auto" else self.exposures_s[q])

    @property
    def exposure_table(self) -> np.ndarray:
        """(P, Q) exposure time of every frame."""
        if self.mode == "auto":
            return np.asarray(self.exposures_s, dtype=np.float64).reshape(-1, 1)
        return np.tile(np.asarray(self.exposures_s, dtype=np.float64), (self.n_slices, 1))

    @property
    def height_um(self) -> np.ndarray:
        """The true height map (µm), on the frames' pixel grid."""
        return self.specimen.height_um

    @property
    def mask(self) -> np.ndarray:
        return self.specimen.mask

    def frame_name(self, p: int, q: int) -> str:
        return f"frames/z{p:02d}_e{q}.png"


def metering_weights(shape, metering: str = "centre") -> np.ndarray | None:
    """Weights of the camera's exposure meter: ``"centre"`` (Gaussian centre weighting, std 35 %
    of each image dimension) or ``"mean"`` (uniform average; returns None)."""
    if metering == "mean":
        return None
    if metering != "centre":
        raise ValueError(f"metering must be 'centre' or 'mean', got {metering!r}")
    H, W = shape[:2]
    y = (np.arange(H, dtype=np.float32) - (H - 1) / 2.0) / (0.35 * H)
    x = (np.arange(W, dtype=np.float32) - (W - 1) / 2.0) / (0.35 * W)
    return np.exp(-0.5 * (y[:, None] ** 2 + x[None, :] ** 2)).astype(np.float32)


def _luma(img: np.ndarray) -> np.ndarray:
    return img @ _LUMA if img.ndim == 3 else img


def _area_specimen(fine: Specimen, ss: int, pixel_um: float) -> Specimen:
    """The camera-pixel view of a specimen built ``ss`` times finer: every map averaged over the
    ``ss x ss`` fine pixels of a camera pixel (the mask by majority, the material by the block's
    first fine pixel)."""
    H, W = fine.shape[0] // ss, fine.shape[1] // ss

    def area(x):
        return cv2.resize(np.ascontiguousarray(x, np.float32), (W, H), interpolation=cv2.INTER_AREA)

    mat = None if fine.material is None else np.ascontiguousarray(fine.material[::ss, ::ss])
    patch = None if fine.textureless is None else area(fine.textureless.astype(np.float32)) >= 0.5
    return Specimen(fine.name, area(fine.height_um), area(fine.albedo), area(fine.specular), area(fine.roughness),
                    area(fine.mask.astype(np.float32)) >= 0.5, pixel_um=float(pixel_um), material=mat,
                    materials=fine.materials, params=dict(fine.params, supersample=ss), textureless=patch)


def simulate(name: str = "screw", *, height: int = 384, width: int = 512, n_slices: int = 14,
             exposures=DEFAULT_EXPOSURES_S, mode: str = "bracket", noise: float = 1.0, seed: int = 0,
             colour: bool = False, z_range_um=None, relief_um: float | None = None,
             pixel_um: float | None = None, max_blur_px: float = 8.0, kappa_px_per_um: float | None = None,
             illum_na: float = 0.05, irradiance: float | None = None, specular_gain: float = 1.0,
             metering: str = "centre", lamp: str = "highlights", blur: str = "gather",
             camera: Camera | None = None, slice_affine=None,
             drift_px: float = 0.0, magnification: float = 0.0,
             specimen: Specimen | None = None, supersample: int = 1,
             n_exposures: int | None = None, stops: float | None = None,
             response: str = "gamma", black_level: float = 0.0, bits: int = 8,
             vignetting: float = 0.0, prnu: float = 0.0,
             light: str = "coaxial", ring_angle_deg: float = 35.0, ring_width_deg: float = 10.0,
             psf: str = "gaussian", textureless=None) -> Acquisition:
    """Simulate a microscope acquisition of specimen ``name``.

    Parameters
    ----------
    name : one of :data:`~.specimens.ALL_SPECIMENS` (``screw``, ``letter``, ``chip``, ``dome``, and
        the extra ``slanted`` plane and ``sphere``).
    height, width : image size in pixels (the field of view stays 1024 µm wide unless ``pixel_um``).
    n_slices : number of focus positions P (>= 3), evenly spaced over ``z_range_um``.
    exposures : bracket exposure times in seconds (``mode="bracket"``); default
        :data:`DEFAULT_EXPOSURES_S`, five exposures two stops apart (placed on the scene by ``lamp``).
    mode : ``"bracket"`` (every exposure at every slice: HDR-SFF) or ``"auto"`` (one frame per slice
        at the exposure the camera's meter picks: plain SFF).
    noise : scale of shot and read noise (0 = noiseless, 1 = physical).
    seed : seeds both the specimen texture and the camera noise.
    colour : RGB frames (material tints) instead of grey.
    z_range_um : (z_min, z_max) of the focus sweep in µm; default the height range of the frame.
    relief_um, pixel_um : passed to :func:`~.specimens.make_specimen`.
    max_blur_px : default defocus: kappa is chosen so that sigma = ``max_blur_px`` at a defocus
        equal to the whole z range (the far slices). Ignored when ``kappa_px_per_um`` is given.
    kappa_px_per_um : defocus blur growth, px of sigma per µm of defocus
        (= NA / (2 pixel_um) for an objective of numerical aperture NA).
    illum_na : numerical aperture of the coaxial illumination (widens the specular lobe).
    irradiance : lamp irradiance; default: set by the rule ``lamp``. The lamp only rescales the
        time axis (X = irradiance · reflectance · t), so it cannot favour either mode: the auto mode
        meters its own exposure (its frames do not depend on the lamp at all).
    lamp : how the default irradiance is set, i.e. where the default bracket lies on the scene's
        range. ``"highlights"`` (default): the shortest default exposure holds the highlights --
        the 99.9th luminance percentile of the brightest slice is exposed one stop below the
        white clip at :data:`HIGHLIGHT_EXPOSURE_S` -- and the longer exposures reach into the
        shadows, the usual bracketing practice (start from the shortest exposure that does not
        clip, add longer ones two stops apart). ``"centre"`` (the former default): the scene's
        log-midrange at the middle slice is exposed at the centre of the code range at
        :data:`REFERENCE_EXPOSURE_S`; on these specimens it leaves the top 1.4-2.7 stops of the
        shortest exposure unused and the darkest 1 % at 24-43 DN in the longest.
    specular_gain : scales every specular strength (0: a diffuse, low-dynamic-range control scene).
    metering : ``"centre"`` (centre-weighted) or ``"mean"`` metering for ``mode="auto"``.
    blur : ``"gather"`` (default; simblur's model: each pixel is blurred with its own sigma) or
        ``"scatter"`` (each surface point spreads its light with its own sigma: light-conserving,
        no spurious sharp edges at height steps; slower). See :class:`~.optics.BlurLadder`.
    camera : a :class:`~.camera.Camera`; default ``Camera(noise=noise)``.
    slice_affine : optional (P, 2, 3) affine matrices applied to each slice's irradiance before the
        camera (stage drift / magnification hook); the truth stays on the undistorted grid.
    drift_px : largest stage drift in pixels, a random walk from the reference (middle) slice
        (:func:`~.optics.drift_affines`); 0 = none.
    magnification : relative magnification change per slice (e.g. 0.0025 = 0.25 %), about the
        image centre; 0 = none.  Both build ``slice_affine`` (which must then be None).
    specimen : use this specimen instead of building one (``name``, ``height``, ``width``,
        ``relief_um``, ``pixel_um`` are then taken from it).
    supersample : render the optics on a grid ``supersample`` times finer (the same specimen,
        ``pixel_um / supersample``) and integrate each camera pixel over its area
        (``INTER_AREA``).  With ``slice_affine`` (drift, magnification) the warp is then applied
        on the fine grid, as a camera sampling a shifted image does; at ``supersample=1`` the
        rendered irradiance itself is resampled at the camera's pixel scale, which low-passes
        each slice by an amount that depends on its sub-pixel shift (Lanczos-4 halves the
        Laplacian energy of white noise at half a pixel) -- a defocus cue that a real stage
        drift does not give.  The truth (``specimen``) is the fine specimen's maps averaged over
        the camera pixels.  Compare stacks with and without drift at the same ``supersample``.
    n_exposures, stops : build the bracket with :func:`bracket_exposures` instead of giving
        ``exposures``: ``n_exposures`` times (default 5) ``stops`` stops apart (default 2), from
        :data:`HIGHLIGHT_EXPOSURE_S` up (the default bracket is ``n_exposures=5, stops=2``).
    response : the camera's response shape (:data:`~.camera.RESPONSE_SHAPES`): ``"gamma"``
        (default: sRGB gamma with a soft shoulder), ``"s_curve"`` (logistic in log exposure),
        ``"knee"`` (linear with a knee) or ``"linear"``; see :class:`~.camera.Camera`.
    black_level : pedestal in DN added to every code (e.g. 8-16 for 8 bits), in codes of ``bits``
        bits (the files of a 10-14 bit camera hold them left-justified); default 0.
    bits : output bit depth, 8 (uint8, default), 10, 12, 14 or 16 (uint16 frames holding the codes
        0 .. 2**bits - 1; :func:`write_acquisition` writes them left-justified in 16-bit PNGs).
    vignetting : cos^4 vignetting strength, the relative irradiance lost at the image corners
        (:func:`~.optics.vignetting_map`; 0.3 = corners at 70 %); default 0.
    prnu : photo-response non-uniformity, the rms of the sensor's fixed per-pixel gain (0.01 =
        1 %); default 0. The pattern depends on ``seed`` only, so it is the same in both modes.
    light : ``"coaxial"`` (default) or ``"ring"`` (:func:`~.optics.ring_radiance`: light from an
        annulus at ``ring_angle_deg`` from the axis, ``ring_width_deg`` wide).
    psf : defocus PSF, ``"gaussian"`` (default, simblur) or ``"pillbox"`` (uniform disc of radius
        2 sigma: the same second moment and radius-vs-defocus law).
    textureless : None, True or a fractional box (x0, y0, x1, y1): a patch without texture
        (:func:`~.specimens.make_specimen`); the truth marks it (``specimen.textureless``).

    Camera options (``response``, ``black_level``, ``bits``, ``prnu``) build the default camera;
    with ``camera`` given they must keep their defaults. Every option works in both modes, so each
    setting has its plain-SFF counterpart (``mode="auto"``, same seed: the same specimen, radiance
    and pixel gain).

    Returns
    -------
    :class:`Acquisition`
    """
    if blur not in ("gather", "scatter"):
        raise ValueError(f"blur must be 'gather' or 'scatter', got {blur!r}")
    if psf not in PSFS:
        raise ValueError(f"psf must be one of {', '.join(PSFS)}, got {psf!r}")
    if light not in LIGHTS:
        raise ValueError(f"light must be one of {', '.join(LIGHTS)}, got {light!r}")
    if response not in RESPONSE_SHAPES:
        raise ValueError(f"response must be one of {', '.join(RESPONSE_SHAPES)}, got {response!r}")
    vignetting_map((2, 2), vignetting)  # checks the strength before the (slow) rendering
    if n_exposures is not None or stops is not None:
        if exposures is not DEFAULT_EXPOSURES_S:
            raise ValueError("give either exposures or n_exposures/stops, not both")
        exposures = bracket_exposures(5 if n_exposures is None else n_exposures, 2.0 if stops is None else stops)
    if mode not in ("bracket", "auto"):
        raise ValueError(f"mode must be 'bracket' or 'auto', got {mode!r}")
    n_slices = int(n_slices)
    if n_slices < 3:
        raise ValueError(f"n_slices must be >= 3, got {n_slices}")
    expo = np.asarray(exposures, dtype=np.float64).reshape(-1)
    if mode == "bracket":
        if expo.size < 1 or not np.all(np.isfinite(expo)) or np.any(expo <= 0):
            raise ValueError(f"exposures must be finite and > 0, got {list(expo)}")
        if len(np.unique(expo)) != expo.size:
            raise ValueError(f"exposures must be distinct, got {list(expo)}")
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    cam_kw = dict(response_shape=response, black_level=float(black_level), bits=int(bits), prnu=float(prnu))
    if camera is None:
        camera = Camera(noise=float(noise), **cam_kw)
    elif (response, black_level, bits, prnu) != ("gamma", 0.0, 8, 0.0):
        raise ValueError("response, black_level, bits and prnu build the default camera; set them on the "
                         "given camera instead")
    if textureless is not None and specimen is not None:
        raise ValueError("textureless is applied when the specimen is built; do not pass specimen")

    ss = int(supersample)
    if ss < 1 or ss != supersample:
        raise ValueError(f"supersample must be a positive integer, got {supersample}")
    if ss > 1 and specimen is not None:
        raise ValueError("supersample > 1 builds its own specimen on the fine grid; do not pass specimen")
    if ss == 1:
        spec = specimen if specimen is not None else make_specimen(
            name, height=height, width=width, seed=seed, relief_um=relief_um, pixel_um=pixel_um,
            textureless=textureless)
        fine = spec
    else:
        p_um = float(default_pixel_um(int(width)) if pixel_um is None else pixel_um)
        fine = make_specimen(name, height=int(height) * ss, width=int(width) * ss, seed=seed, relief_um=relief_um,
                             pixel_um=p_um / ss, textureless=textureless)
        spec = _area_specimen(fine, ss, p_um)
    name = spec.name
    H, W = spec.shape
    h = spec.height_um

    # --- light leaving the in-focus surface (on the render grid)
    cos_t = surface_cos(fine.height_um, fine.pixel_um)
    tints = fine.tints() if colour else (None, None)
    if light == "ring":
        scene = ring_radiance(fine.albedo, fine.specular, fine.roughness, cos_t, irradiance=1.0,
                              ring_angle_deg=ring_angle_deg, ring_width_deg=ring_width_deg,
                              specular_gain=specular_gain, diffuse_tint=tints[0], specular_tint=tints[1])
    else:
        scene = coaxial_radiance(fine.albedo, fine.specular, fine.roughness, cos_t, irradiance=1.0,
                                 illum_na=illum_na, specular_gain=specular_gain,
                                 diffuse_tint=tints[0], specular_tint=tints[1])
    if irradiance is not None and not float(irradiance) > 0:
        raise ValueError(f"irradiance must be > 0, got {irradiance}")

    # --- focus sweep and defocus
    if z_range_um is None:
        z_lo, z_hi = float(h.min()), float(h.max())
    else:
        z_lo, z_hi = (float(v) for v in z_range_um)
        if not (np.isfinite(z_lo) and np.isfinite(z_hi) and z_hi > z_lo):
            raise ValueError(f"z_range_um must be (low, high) with high > low, got {z_range_um}")
    z = np.round(np.linspace(z_lo, z_hi, n_slices), 3)
    if kappa_px_per_um is None:
        kappa = float(max_blur_px) / max(z_hi - z_lo, 1e-9)
    else:
        kappa = float(kappa_px_per_um)
    if not kappa >= 0:
        raise ValueError(f"kappa must be >= 0, got {kappa}")
    hf, kf = fine.height_um, kappa * ss  # the render grid: its heights, blur in its pixels
    max_sigma = kf * max(float(np.max(np.abs(z[0] - hf))), float(np.max(np.abs(z[-1] - hf))))
    ladder = BlurLadder.build(scene, max_sigma, psf=psf)
    if drift_px or magnification:
        if slice_affine is not None:
            raise ValueError("give either slice_affine or drift_px/magnification, not both")
        slice_affine = drift_affines(n_slices, (H, W), drift_px=drift_px, magnification=magnification,
                                     seed=seed)
    if slice_affine is not None:
        slice_affine = np.asarray(slice_affine, dtype=np.float64)
        if slice_affine.shape != (n_slices, 2, 3):
            raise ValueError(f"slice_affine must have shape ({n_slices}, 2, 3), got {slice_affine.shape}")
    radiance = np.empty((n_slices, H, W) + scene.shape[2:], np.float32)
    if slice_affine is not None and ss > 1:
        # camera pixel centre x -> fine-grid coordinate ss x + (ss - 1) / 2
        A = np.array([[ss, 0.0, (ss - 1) / 2.0], [0.0, ss, (ss - 1) / 2.0], [0.0, 0.0, 1.0]])
        warps = [(A @ np.vstack([m, [0.0, 0.0, 1.0]]) @ np.linalg.inv(A))[:2] for m in slice_affine]
    else:
        warps = slice_affine
    for p in range(n_slices):
        sig = defocus_sigma(hf, z[p], kf)
        r = ladder.render(sig) if blur == "gather" else ladder.render_scatter(sig)
        if warps is not None:
            r = warp_affine(r, warps[p])
        if ss > 1:
            r = cv2.resize(r, (W, H), interpolation=cv2.INTER_AREA)
        radiance[p] = r
    del ladder, scene
    vig = vignetting_map((H, W), vignetting)
    if vig is not None:                  # the lens's falloff, fixed to the camera (after any drift)
        radiance *= vig[None, :, :, None] if radiance.ndim == 4 else vig[None]
    gain = camera.gain_map((H, W), seed)

    # --- lamp: everything so far is linear in the lamp irradiance E (radiance computed at E = 1)
    lamp_default = irradiance is None
    if lamp not in LAMPS:
        raise ValueError(f"lamp must be one of {', '.join(LAMPS)}, got {lamp!r}")
    if irradiance is None and lamp == "highlights":
        # the highlights (the 99.9th luminance percentile of the brightest slice) one stop below
        # the white clip in the shortest default exposure
        step = max(1, int(np.sqrt(H * W / 65536.0)))
        bright = max(float(np.percentile(_luma(r)[::step, ::step], HIGHLIGHT_PERCENTILE)) for r in radiance)
        x_high = camera.x_white * 2.0 ** (-HIGHLIGHT_HEADROOM_STOPS)
        irradiance = x_high / (max(bright, 1e-20) * HIGHLIGHT_EXPOSURE_S)
    elif irradiance is None:
        # centred on the scene: its robust log-midrange sqrt(P1 · P99) (luminance at the middle
        # slice, over the frame) is exposed at the log-centre of the camera's code range at
        # REFERENCE_EXPOSURE_S
        lo, hi = np.percentile(_luma(radiance[n_slices // 2]), [1.0, 99.0])
        irradiance = camera.centre_exposure() / (float(np.sqrt(max(lo, 1e-20) * max(hi, 1e-20))) * REFERENCE_EXPOSURE_S)
    irradiance = float(irradiance)
    radiance *= np.float32(irradiance)
    weights = metering_weights((H, W), metering)

    # --- camera
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED, 1 if mode == "auto" else 0]))
    frames = []
    if mode == "bracket":
        for p in range(n_slices):
            frames.append([camera.expose(radiance[p], t, rng, gain=gain) for t in expo])
        exposures_s = expo
    else:
        ts = []
        for p in range(n_slices):
            # the meter sees the irradiance through the sensor's gain (exactly the radiance without PRNU)
            t = camera.auto_exposure(radiance[p] if gain is None else radiance[p] * (
                gain[..., None] if radiance.ndim == 4 else gain), weights)
            ts.append(t)
            frames.append([camera.expose(radiance[p], t, rng, gain=gain)])
        exposures_s = np.asarray(ts, dtype=np.float64)

    params = dict(
        specimen=name, seed=int(seed), height=H, width=W, pixel_um=spec.pixel_um, n_slices=n_slices,
        mode=mode, exposures_s=[float(t) for t in exposures_s], noise=float(camera.noise), colour=bool(colour),
        z_range_um=[z_lo, z_hi], z_um=[float(v) for v in z], kappa_px_per_um=kappa, blur=blur,
        objective_na=2.0 * kappa * spec.pixel_um, max_blur_px=kappa * (z_hi - z_lo), illum_na=illum_na,
        irradiance=irradiance, lamp=lamp if lamp_default else "given", reference_exposure_s=REFERENCE_EXPOSURE_S,
        highlight_exposure_s=HIGHLIGHT_EXPOSURE_S, specular_gain=specular_gain,
        metering=metering if mode == "auto" else None,
        camera=dict(full_well_e=camera.full_well, read_noise_e=camera.read_noise, bits=camera.bits,
                    x_white=camera.x_white, black=camera.black, noise=camera.noise,
                    response=camera.description()),
        slice_affine=None if slice_affine is None else slice_affine.tolist(),
        supersample=ss,
        specimen_params=spec.params,
    )
    # the widened settings, recorded where they differ from the defaults (absent = default), so that
    # a default run's scene.json stays as it was
    if camera.response_shape != "gamma":
        params["camera"].update(response_shape=camera.response_shape, s_curve_stops=camera.s_curve_stops,
                                knee_exposure=camera.knee_exposure, knee_value=camera.knee_value)
    if camera.black_level > 0:
        params["camera"]["black_level_dn"] = camera.black_level
    if camera.prnu > 0:
        params["camera"]["prnu"] = camera.prnu
    if camera.bits > 8:
        params["camera"]["file_code_shift"] = 16 - camera.bits
    extra = dict(light=(light, "coaxial"), psf=(psf, "gaussian"), vignetting=(float(vignetting), 0.0))
    for k, (v, default) in extra.items():
        if v != default:
            params[k] = v
    if light == "ring":
        params.update(ring_angle_deg=float(ring_angle_deg), ring_width_deg=float(ring_width_deg))
    if n_exposures is not None or stops is not None:
        params["bracket"] = dict(n_exposures=len(expo), stops=2.0 if stops is None else float(stops))
    if spec.textureless is not None:
        params["textureless"] = spec.params.get("textureless_box")
    return Acquisition(z_um=z, exposures_s=exposures_s, frames=frames, radiance=radiance, specimen=spec,
                       camera=camera, mode=mode, kappa_px_per_um=kappa, params=params, vignetting=vig,
                       pixel_gain=gain)


# ---------------------------------------------------------------------------------------------
# writer
# ---------------------------------------------------------------------------------------------
def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    arr = np.ascontiguousarray(img)
    if arr.ndim == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), arr):
        raise OSError(f"could not write {path}")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _file_codes(codes: np.ndarray, bits: int) -> np.ndarray:
    """Codes as written to a file: 8 and 16 bits as they are, 10-14 bits left-justified in 16."""
    if bits in (8, 16):
        return codes
    c = np.asarray(codes)
    return np.left_shift(c, np.array(16 - bits, dtype=c.dtype))  # stays in the dtype: 4095 << 4 = 65520


def write_acquisition(acq: Acquisition, out_dir, *, overwrite: bool = False) -> Path:
    """Write ``acq`` to ``out_dir`` like a real acquisition, plus the ground truth.

    Layout::

        out_dir/manifest.csv            file,z_um,exposure_s  (shared/spec/formats.md)
        out_dir/frames/zPP_eQ.png       8-bit frames (grey or RGB); with ``bits`` > 8, 16-bit PNGs
                                        holding the codes left-justified (code << (16 - bits)),
                                        as 16-bit exports of 10-14 bit sensors do
        out_dir/truth/height_um.tiff    float32 true height map (µm)
        out_dir/truth/mask.png          255 = specimen
        out_dir/truth/radiance.tiff     float32 (P, H, W[, 3]) irradiance at the sensor per slice
        out_dir/truth/response.csv      the true camera response: value,exposure (formats.md), one
                                        row per code the camera makes, values as in the files
        out_dir/truth/scene.json        every parameter, the seed, the pixel size

    and, only where the option is used::

        out_dir/truth/textureless.png   255 = inside the textureless patch
        out_dir/truth/vignetting.tiff   float32 (H, W) relative irradiance of the vignetting
        out_dir/truth/pixel_gain.tiff   float32 (H, W) the sensor's fixed per-pixel gain (PRNU)

    Everything is written to a temporary sibling folder that is renamed into place at the end, so
    a failed run leaves nothing half written. An existing non-empty ``out_dir`` is an error unless
    ``overwrite``. Returns the path of ``out_dir``.
    """
    import tifffile

    from .._version import __version__
    from ..errors import HdrsffError
    from ..io.write import replace_folder

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise HdrsffError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise HdrsffError(f"{out}: folder exists and is not empty (use overwrite)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        (tmp / "frames").mkdir()
        (tmp / "truth").mkdir()
        rows = []
        for p in range(acq.n_slices):
            for q in range(acq.n_exposures):
                fname = acq.frame_name(p, q)
                _write_png(tmp / fname, _file_codes(acq.frames[p][q], acq.camera.bits))
                rows.append((fname, f"{acq.z_um[p]:.3f}", f"{acq.exposure(p, q):.9g}"))
        with open(tmp / "manifest.csv", "w", newline="") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(["file", "z_um", "exposure_s"])
            w.writerows(rows)
        spec = acq.specimen
        tifffile.imwrite(tmp / "truth" / "height_um.tiff", spec.height_um.astype(np.float32))
        _write_png(tmp / "truth" / "mask.png", np.where(spec.mask, 255, 0).astype(np.uint8))
        colour = acq.radiance.ndim == 4
        tifffile.imwrite(tmp / "truth" / "radiance.tiff", acq.radiance.astype(np.float32),
                         photometric="rgb" if colour else "minisblack")
        table = acq.camera.response_table()
        table[:, 0] = _file_codes(table[:, 0].astype(np.int64), acq.camera.bits)
        with open(tmp / "truth" / "response.csv", "w", newline="") as fh:
            w = csv.writer(fh, lineterminator="\n")
            if colour:
                w.writerow(["value", "exposure_r", "exposure_g", "exposure_b"])
                w.writerows([(int(v), *(f"{e:.9g}",) * 3) for v, e in table])
            else:
                w.writerow(["value", "exposure"])
                w.writerows([(int(v), f"{e:.9g}") for v, e in table])
        truth = dict(height="truth/height_um.tiff", mask="truth/mask.png",
                     radiance="truth/radiance.tiff", response="truth/response.csv")
        if spec.textureless is not None:
            _write_png(tmp / "truth" / "textureless.png", np.where(spec.textureless, 255, 0).astype(np.uint8))
            truth["textureless"] = "truth/textureless.png"
        for key, arr in (("vignetting", acq.vignetting), ("pixel_gain", acq.pixel_gain)):
            if arr is not None:
                tifffile.imwrite(tmp / "truth" / f"{key}.tiff", arr.astype(np.float32))
                truth[key] = f"truth/{key}.tiff"
        scene = dict(acq.params, hdrsff_version=__version__,
                     units=dict(z="µm", height="µm", exposure="s", pixel="µm",
                                radiance="relative: camera exposure X = radiance * exposure_s"),
                     truth=truth,
                     specimen_fraction=float(spec.mask.mean()))
        with open(tmp / "truth" / "scene.json", "w", encoding="utf-8") as fh:
            json.dump(scene, fh, indent=2, default=_json_default, ensure_ascii=False)
        replace_folder(tmp, out)  # move into place
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
