"""The reconstruction pipeline: stages wired together.

``reconstruct(source)`` loads a focal stack (manifest, folder or multi-page TIFF), computes the
focus volume on luminance, estimates a dense sub-slice depth map with its reliability, and
composes the all-in-focus image.  :func:`write_outputs` writes the files of
``shared/spec/formats.md`` (each to a temporary name, renamed when complete).

Every stage is also callable on its own on numpy arrays (see :mod:`hdrsff.focus`,
:mod:`hdrsff.focus.depth`, :mod:`hdrsff.fusion`).
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import __version__
from . import io as hio
from .errors import HdrsffError
from .focus import focus_measure, get_operator
from .focus.depth import DepthResult, estimate_depth, operator_degree, repick_drift_for
from .focus.quadtree import quadtree_depth
from .fusion import all_in_focus, sharpest_slice_image
from .merge import merge_bracket
from .response import Response, calibrate

DEFAULT_FOCUS = "SML"
DEFAULT_WINDOW = 9
DEFAULT_TONEMAP = "local"
METHODS = ("pixel", "quadtree")
CALIBRATION_SLICES = 6
"""At most this many slices (evenly spread over z) feed the response calibration."""


@dataclass
class HdrStage:
    """What the HDR stage produced for a stack with exposure brackets."""

    radiance: np.ndarray  # float32 (P, H, W[, 3]) relative radiance per slice
    display: np.ndarray  # float32 (P, H, W[, 3]) tone-mapped values in [0, 1] (what SFF measures)
    saturated: np.ndarray  # bool (P, H, W): clipped in every exposure of that slice
    response: Response | None  # None for linear (16-bit) input
    exposures_s: list  # per slice, the bracket's exposure times (s)
    thumbnail: list  # the reference slice's bracket (native dtype), for the report
    focus: np.ndarray | None = None  # float32 (P, H, W): what SFF measures, when the tone mapper gives its own
    alignment: object | None = None  # hdrsff.align.Alignment: the arrays above are then on each slice's own grid


def _calibration_slices(n: int, k: int = CALIBRATION_SLICES) -> list[int]:
    if n <= k:
        return list(range(n))
    return sorted(set(np.linspace(0, n - 1, k).round().astype(int).tolist()))


def hdr_stage(stack, *, response=None, tonemap: str = DEFAULT_TONEMAP, response_method: str = "debevec",
              progress=None, timer=None, register=None) -> HdrStage:
    """Calibrate (unless ``response`` is given), merge every bracket and tone-map the stack.

    8-bit brackets need a response curve (calibrated from up to :data:`CALIBRATION_SLICES`
    slices spread over z, so samples span the value range and several slices); 16-bit input is
    taken as linear and merges without one.

    ``register(radiance) -> Alignment``, when given, registers the merged radiance (linear
    light: :mod:`hdrsff.align`) before the tone mapping, which then takes the misregistration
    into account (FS-LTMO smooths its base along z on the reference grid,
    :func:`hdrsff.tonemap.local.fs_ltmo_decompose`); every array of the result stays on its
    slice's own grid, and ``alignment`` says how to bring it onto the reference grid.
    """
    from .tonemap import luminance, tonemap_stack  # noqa: F401  (import cost only for HDR input)

    progress = progress or _noop_progress
    timer = timer or _Timer()
    exposures = [[f.exposure_s for f in sl.frames] for sl in stack.slices]
    for sl, ex in zip(stack.slices, exposures):
        if len(ex) > 1 and any(e is None for e in ex):
            bad = next(f for f in sl.frames if f.exposure_s is None)
            raise HdrsffError(f"{bad.source}: no exposure time for an image of the bracket at z={sl.z_um:g} um")
    linear = np.dtype(stack.dtype).itemsize > 1
    if linear and response is not None:
        raise HdrsffError(f"{stack.source}: 16-bit input is merged as linear data; --response applies to 8-bit brackets")
    if np.dtype(stack.dtype) == np.float32:
        raise HdrsffError(f"{stack.source}: float images cannot be merged as exposure brackets")
    P = stack.n_slices
    brackets = [None] * P
    need_curve = not linear and response is None
    idx = _calibration_slices(P) if need_curve else []
    from concurrent.futures import ThreadPoolExecutor

    from ._threads import workers

    # the frames of the other slices are decoded in the background from the start (while the
    # calibration, which is single-threaded, runs), then merged as they become available
    reader = ThreadPoolExecutor(workers(), thread_name_prefix="hdrsff-read")
    decoding: dict = {}
    try:
        if need_curve:
            # the calibration slices first (spread over z)
            with timer("read"):
                from ._threads import pmap

                for i, frames in zip(idx, pmap(stack.read_slice, idx, 4)):
                    brackets[i] = np.stack(frames)
        rest = [k for k in range(P) if brackets[k] is None]
        decoding.update({k: [reader.submit(stack.read, f) for f in stack.slices[k].frames] for k in rest})
        if need_curve:
            with timer("calibrate"):
                try:
                    response = calibrate([brackets[i] for i in idx], [exposures[i] for i in idx],
                                         method=response_method)
                except ValueError as e:
                    raise HdrsffError(f"{stack.source}: camera response calibration failed: {e}") from None
        if response is not None and response.channels not in (1, stack.channels):
            raise HdrsffError(f"response curve has {response.channels} channels but the images have "
                              f"{stack.channels}")
        H, W, C = stack.height, stack.width, stack.channels
        shape = (P, H, W) if C == 1 else (P, H, W, C)
        radiance = np.empty(shape, np.float32)
        saturated = np.empty((P, H, W), bool)

        def merge_one(k):
            m = merge_bracket(brackets[k], exposures[k], response)
            radiance[k] = m.radiance
            saturated[k] = m.saturated

        # "merge" includes waiting for the decoding of the slices that were not read for the calibration
        with timer("merge"), ThreadPoolExecutor(workers()) as ex:  # NumPy / OpenCV release the GIL
            futures = [ex.submit(merge_one, i) for i in idx]
            for k in rest:
                brackets[k] = np.stack([fut.result() for fut in decoding.pop(k)])
                futures.append(ex.submit(merge_one, k))
            for done, fut in enumerate(futures, 1):
                fut.result()
                progress("merging", done, P)
    finally:
        for futs in decoding.values():
            for fut in futs:
                fut.cancel()
        reader.shutdown(wait=True, cancel_futures=True)
    thumb = list(brackets[stack.reference_index])
    from .tonemap import get as get_tonemapper

    try:
        kind = get_tonemapper(tonemap).kind
    except KeyError as e:
        raise HdrsffError(str(e.args[0])) from None
    kw = {}
    if kind == "bracket":  # exposure fusion works on the LDR bracket itself
        if len({len(e) for e in exposures}) != 1:
            raise HdrsffError(f"{stack.source}: --tonemap {tonemap} needs the same number of exposures at every z")
        kw = {"brackets": np.stack(brackets), "exposures_s": np.asarray(exposures, np.float64)}
    del brackets
    alignment = None
    if register is not None and P > 1:
        with timer("align"):
            alignment = register(radiance)
    focus = None
    with timer("tonemap"):
        if get_tonemapper(tonemap).name == "local":
            # one FS-LTMO decomposition gives both the display and the log-encoded focus images
            from .tonemap.local import local_outputs

            warp = {}
            if alignment is not None:
                from .align import unwarp_slice, warp_slice

                mats, shp = alignment.matrices, (H, W)
                warp = {"to_ref": lambda k, x: warp_slice(x, mats[k], shp, interpolation=_LANCZOS, clip=False),
                        "to_native": lambda k, x: unwarp_slice(x, mats[k], shp, interpolation=_LANCZOS)}
            display, focus = local_outputs(radiance, **warp)
        else:
            display = tonemap_stack(radiance, tonemap, **kw)
    kw.clear()
    return HdrStage(radiance, display, saturated, response, exposures, thumb, focus, alignment)


ALIGN_STILL_PX = 0.2
"""Default ``align_still_px`` of :func:`reconstruct` (the tolerance of :func:`hdrsff.align.align_if_moving`;
``hdrsff.align.STILL_PX`` is the same number, kept here so that importing the pipeline does not import
the alignment)."""

_LANCZOS = 4  # cv2.INTER_LANCZOS4 (cv2 is imported lazily by the stages that need it).  The FS-LTMO base
# keeps its edges (guided filter), and resampling it bilinearly twice leaves a phase-dependent
# ridge in the detail layer at every edge, which SFF measures: screw, seed 2, drift 10 px +
# 0.25 %/slice, depth RMSE x1.165 of the still stack with bilinear, x1.072 cubic, x1.030 Lanczos-4.


@dataclass
class Reconstruction:
    """Everything :func:`reconstruct` produced (arrays on the reference slice's pixel grid)."""

    depth: np.ndarray  # float32 (H, W), micrometres
    reliability: np.ndarray  # float32 (H, W), dB
    mask: np.ndarray  # bool (H, W), specimen
    all_in_focus: np.ndarray  # float32 (H, W[, 3]) in [0, 1]
    result: DepthResult
    stack: "hio.Stack"
    params: dict
    timings: dict = field(default_factory=dict)
    hdr: HdrStage | None = None  # when aligned: display registered, radiance/saturated on each slice's own grid
    alignment: object | None = None  # hdrsff.align.Alignment when the slices were aligned

    def summary(self, timings: dict | None = None) -> dict:
        """The content of summary.json; ``timings``: the seconds per stage to report (default
        :attr:`timings`)."""
        d = self.depth
        return {
            "hdrsff_version": __version__,
            "input": self.stack.summary(),
            "parameters": self.params,
            "timings_s": _rounded(self.timings if timings is None else timings),
            "result": {
                "depth_um": {"min": float(d.min()), "max": float(d.max()), "mean": float(d.mean())},
                "reliable_fraction": float(self.result.reliable.mean()),
                "reliability_db_median": float(np.median(self.reliability)),
                "mask_fraction": float(self.mask.mean()),
                "specimen": _specimen_stats(self.mask, d),
                "reference_slice": int(self.stack.reference_index),
            },
            "alignment": None if self.alignment is None else self.alignment.to_json(),
        }


def _rounded(timings: dict) -> dict:
    return {k: round(v, 4) for k, v in dict(timings).items()}


def _specimen_stats(mask, depth) -> dict:
    from .segment import mask_statistics

    return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in mask_statistics(mask, depth).items()}


class _Timer:
    """Seconds per stage, summed over the stage's calls (from any thread: the stream's pool stages
    time themselves on two)."""

    def __init__(self):
        import threading

        self.t: dict[str, float] = {}
        self._lock = threading.Lock()

    @contextmanager
    def __call__(self, name):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            dt = time.perf_counter() - t0
            with self._lock:
                self.t[name] = self.t.get(name, 0.0) + dt


def _noop_progress(*_a, **_k):
    return None


@dataclass
class FocusStack:
    """The images SFF measures focus on, and the colour images the all-in-focus image is made of."""

    grey: np.ndarray  # float32 (P, H, W)
    colour: np.ndarray | None  # float32 (P, H, W, 3) or None for grey input
    hdr: HdrStage | None  # the HDR stage's products for bracketed input


def hdr_focus_images(hdr: HdrStage, tonemap: str = DEFAULT_TONEMAP) -> tuple[np.ndarray, np.ndarray | None]:
    """(grey, colour) of an HDR stage: the images SFF measures, and the colour for the all-in-focus image.

    For the default ``local`` tone mapper SFF measures the log-encoded FS-LTMO output
    (:func:`hdrsff.tonemap.local.sff_stack`: the same tone mapping with ``V = 1 + log10(Y)/4``, not clipped at white,
    instead of the display gamma, which crushes the detail of dark regions); the display values
    are kept for the all-in-focus image.  Other tone mappers are measured on the luminance of
    their display values, as the paper's Table 2 does.
    """
    display = hdr.display
    colour = display if display.ndim == 4 else None
    from .tonemap import get as get_tonemapper

    if get_tonemapper(tonemap).name == "local":
        if hdr.focus is not None:
            return hdr.focus, colour
        from .tonemap.local import sff_stack

        return sff_stack(hdr.radiance), colour
    return (_luminance(display) if colour is not None else display), colour


def load_focus_stack(stack, *, tonemap: str = DEFAULT_TONEMAP, response=None, response_method: str = "debevec",
                     progress=None, timer=None, register=None) -> FocusStack:
    """Read a stack into the grey images SFF measures (HDR input: calibrate, merge, tone-map first).

    ``register``: see :func:`hdr_stage` (HDR input only; the images stay on each slice's grid).
    """
    progress = progress or _noop_progress
    timer = timer or _Timer()
    if stack.is_hdr:
        hdr = hdr_stage(stack, response=response, tonemap=tonemap, response_method=response_method,
                        progress=progress, timer=timer, register=register)
        grey, colour = hdr_focus_images(hdr, tonemap)
        return FocusStack(grey, colour, hdr)
    P, H, W = stack.n_slices, stack.height, stack.width
    grey = np.empty((P, H, W), np.float32)
    colour = np.empty((P, H, W, stack.channels), np.float32) if stack.channels > 1 else None
    with timer("read"):
        for k, frames in stack.iter_slices():
            grey[k] = hio.to_gray(frames[0])
            if colour is not None:
                colour[k] = hio.to_float(frames[0])
            progress("reading", k + 1, P)
    return FocusStack(grey, colour, None)


AGGREGATIONS = ("edge", "box")

INTERPOLATIONS = ("gauss", "parabola", "none")
"""Sub-slice peak interpolations (:func:`hdrsff.focus.depth.interpolate_peak`)."""


def batch_memory_bytes(stack: "hio.Stack") -> int:
    """The peak memory (bytes) that :func:`reconstruct` is expected to take on ``stack``.

    ``2.7e8 + V * (12 + E * C + 8 [colour])`` for ``V`` voxels (slices x pixels), ``E`` exposures
    per slice and ``C`` channels: the brackets are held until merged (``E C`` bytes a voxel), then
    the radiance, the display and focus images and the focus volume (float32).  Measured as the
    maximum RSS of ``hdrsff reconstruct`` (eighth session): 463 MB at 1024 x 768 x 14 x 5 grey,
    672 MB at x 30, 1.32 GB at 1632 x 1224 x 30 x 5, 656 MB at 1024 x 768 x 14 x 5 RGB; the formula
    gives 457 MB, 671 MB, 1.29 GB and 655 MB.
    """
    voxels = stack.n_slices * stack.height * stack.width
    exposures = max((len(s.frames) for s in stack.slices), default=1)
    per_voxel = 12 + exposures * stack.channels + (8 if stack.channels > 1 else 0)
    return int(2.7e8 + voxels * per_voxel)


def _available_memory() -> int | None:
    """Memory the system can give (MemAvailable + SwapFree, bytes), or None where it cannot say."""
    try:
        info = {}
        with open("/proc/meminfo") as fh:
            for line in fh:  # "MemAvailable:   12345678 kB"
                name, _, rest = line.partition(":")
                if rest.split():
                    info[name] = int(rest.split()[0]) * 1024
        return info["MemAvailable"] + info.get("SwapFree", 0)
    except (OSError, KeyError, ValueError, IndexError):
        return None


def _check_memory(stack: "hio.Stack") -> None:
    """Refuse, before any work, a stack whose batch reconstruction cannot fit in memory (it would
    be killed by the system after minutes, without a word): the stream's memory does not grow
    with the number of slices."""
    need, have = batch_memory_bytes(stack), _available_memory()
    if have is not None and need > have:
        raise HdrsffError(f"{stack.source}: reconstructing {stack.n_slices} slices of {stack.width} x {stack.height} "
                          f"at once needs about {need / 1e9:.1f} GB and {have / 1e9:.1f} GB is available: use "
                          f"--stream (hdrsff.stream.reconstruct_stream), whose memory does not grow with the slices")


def check_depth_options(*, window, aggregation, interpolation, median, threshold_db, response_method) -> None:
    """Refuse, before anything is read, the options of :func:`reconstruct` and
    :func:`hdrsff.stream.reconstruct_stream` that would fail (or be meaningless) only once the
    stack has been merged and measured: one line naming the option."""
    from .response import METHODS as RESPONSE_METHODS

    if window < 1 or window % 2 == 0:
        raise HdrsffError(f"--window must be a positive odd number of pixels, got {window}")
    if aggregation not in AGGREGATIONS:
        raise HdrsffError(f"unknown aggregation {aggregation!r}; choose one of {', '.join(AGGREGATIONS)}")
    if interpolation not in INTERPOLATIONS:
        raise HdrsffError(f"unknown interpolation {interpolation!r}; choose one of {', '.join(INTERPOLATIONS)}")
    if int(median) != median or median < 0:
        raise HdrsffError(f"--median must be a whole number >= 0, got {median}")
    if threshold_db is not None and not np.isfinite(threshold_db):
        raise HdrsffError(f"--threshold-db must be a number of dB, got {threshold_db}")
    if str(response_method).lower() not in RESPONSE_METHODS:
        raise HdrsffError(f"unknown response method {response_method!r}; choose one of {', '.join(RESPONSE_METHODS)}")


def focus_volume_of(grey: np.ndarray, name: str, window: int, aggregation: str = "edge") -> np.ndarray:
    """The focus volume the pipeline uses: edge-aware aggregation by default, or the operator's box.

    ``"edge"`` (:func:`hdrsff.focus.depth.edge_aware_volume`) replaces the operator's W x W box by
    adaptive support weights from each slice's own intensities, so a window that straddles a
    height step does not mix the two sides' focus curves; ``"box"`` is the operator as defined
    (Pertuz).  Stack operators (LAP3, GRA3) always use their own definition.
    """
    op = get_operator(name)
    if op.kind == "stack" or aggregation == "box":
        from .focus import focus_volume

        return focus_volume(grey, op.name, window)
    from .focus.depth import edge_aware_volume

    return edge_aware_volume(grey, op.name, window)


def reconstruct(
    source,
    *,
    focus: str = DEFAULT_FOCUS,
    window: int = DEFAULT_WINDOW,
    method: str = "pixel",
    aggregation: str = "edge",
    interpolation: str = "gauss",
    median: int = 0,
    threshold_db: float | None = None,
    z_step: float | None = None,
    pattern: str | None = None,
    bracket: int | None = 1,
    tonemap: str = DEFAULT_TONEMAP,
    align: bool = True,
    align_model: str = "similarity",
    align_still_px: float | None = ALIGN_STILL_PX,
    segment: bool = True,
    grabcut: bool = False,
    response: "Response | str | Path | None" = None,
    response_method: str = "debevec",
    progress: Callable[[str, int, int], None] | None = None,
    keep_radiance: bool = True,
) -> Reconstruction:
    """Reconstruct depth, reliability and the all-in-focus image from a focal stack.

    Parameters
    ----------
    source : path or :class:`hdrsff.io.Stack`
        A CSV manifest, a folder of images (needs ``z_step``) or a multi-page TIFF.
    focus : str
        Focus-measure operator (any of :data:`hdrsff.focus.OPERATORS`, case-insensitive).
    window : int
        Focus-measure window side in pixels (odd).
    method : {"pixel", "quadtree"}
        Per-pixel depth (Pertuz 2013) or the quad-tree of Bai et al. (2015).
    aggregation : {"edge", "box"}
        How the focus measure is aggregated over its window (:func:`focus_volume_of`).
    interpolation : {"gauss", "parabola", "none"}
        Sub-slice peak interpolation.
    median : int
        Side of an optional median filter on the depth map (0 = off).
    threshold_db : float, optional
        Reliability threshold (dB) below which a pixel's depth is re-filled from reliable
        neighbours; ``None`` uses the default of :func:`hdrsff.focus.depth.estimate_depth`.
    z_step : float, optional
        Slice spacing in micrometres for folder / TIFF input.
    pattern : str, optional
        Glob that selects the images of a folder (e.g. ``"pcb_*.jpg"``).
    bracket : int or None
        Folder input: every ``bracket`` consecutive images (by name) form one slice's exposure
        bracket, with exposure times from EXIF; None: the cycle the EXIF times repeat, else 1
        (:func:`hdrsff.io.bracket_cycle`).
    align : bool
        Register every slice onto the reference (middle) slice (:mod:`hdrsff.align`: phase
        correlation, then a blur-equalised, flat-region-weighted Gauss-Newton fit of a similarity
        per neighbour pair, the magnification fitted over the stack), on the merged radiance for
        HDR input; the slices of a bracket share one transform.  Focus is measured on every
        slice's own grid and the focus volume is registered (:func:`hdrsff.align.warp_volume`);
        FS-LTMO smooths its base along z on the reference grid.  Pixels some slice never covers
        are marked unreliable and refilled.  On a stack that does not drift it changes the depth
        RMSE by <= 1 % (simulator, ``tests/test_align_sim.py``).
    align_model : {"similarity", "translation", "scale", "euclidean", "affine"}
        Motion model of the alignment.
    align_still_px : float or None
        A stack that a quick registration (at 256 px) finds moving by no more than this many
        pixels at any corner is taken as registered and not resampled
        (:func:`hdrsff.align.align_if_moving`; the measured motion is in ``params``).
        ``None``: always align.
    segment : bool
        Segment the specimen from the background (:func:`hdrsff.segment.segment_specimen`: focus
        texture, the support plane and intensity cues); the mask excludes the background from the
        mesh and the statistics, the depth map stays dense.  Off: the whole frame is specimen.
    grabcut : bool
        Refine the mask with GrabCut.
    tonemap : str
        Tone mapper for HDR input (:data:`hdrsff.tonemap.TONEMAPPERS`); ``"local"`` is the
        focal-stack-coherent FS-LTMO, ``"none"`` measures focus on log radiance.
    response : Response or path, optional
        A saved camera response (``hdrsff calibrate``) to use instead of calibrating.
    response_method : {"debevec", "robertson", "mitsunaga", "slope"}
        Calibration method when no response is given.
    progress : callable(stage, done, total), optional
        Called as slices are processed.
    keep_radiance : bool
        Keep the merged radiance in ``result.hdr.radiance`` (for :func:`write_outputs`'s
        ``save_radiance``); False frees it once it is tone-mapped (one float32 stack less at the
        peak memory; ``hdr.radiance`` is then None).
    """
    check_depth_options(window=window, aggregation=aggregation, interpolation=interpolation, median=median,
                        threshold_db=threshold_db, response_method=response_method)
    if method not in METHODS:
        raise HdrsffError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    try:
        op = get_operator(focus)
    except KeyError as e:
        raise HdrsffError(str(e.args[0])) from None
    from .tonemap import get as _get_tonemapper

    try:
        _get_tonemapper(tonemap)
    except KeyError as e:
        raise HdrsffError(str(e.args[0])) from None
    progress = progress or _noop_progress
    timer = _Timer()
    response_arg = response

    with timer("load"):
        if isinstance(source, hio.Stack):
            stack = source
        else:
            kw = {"pattern": pattern} if pattern else {}
            if bracket != 1:
                kw["bracket"] = None if bracket is None else int(bracket)
            stack = hio.load_stack(source, z_step=z_step, **kw)
    P, H, W = stack.n_slices, stack.height, stack.width
    _check_memory(stack)
    if isinstance(response, (str, Path)):
        response = Response.from_csv(response)
    register = None
    motion = {}
    if align and P > 1:
        from .align import MODELS, align_if_moving

        if align_model not in MODELS:
            raise HdrsffError(f"unknown alignment model {align_model!r}; choose one of {', '.join(MODELS)}")
        if align_still_px is not None and not align_still_px >= 0:
            raise HdrsffError(f"--align-still-px must be >= 0, got {align_still_px}")

        def register(images, **kw):
            al, motion["px"] = align_if_moving(images, still_px=align_still_px, model=align_model,
                                               reference=stack.reference_index, report=motion, **kw)
            return al

        def register_radiance(radiance):
            # on linear light: defocus blurs light, and a blurred highlight is not the display
            # encoding of the sharp one blurred (hdrsff.align)
            return register(radiance, linear=radiance, brightness=False)

    fs = load_focus_stack(stack, tonemap=tonemap, response=response, response_method=response_method,
                          progress=progress, timer=timer, register=register_radiance if register else None)
    grey, colour, hdr = fs.grey, fs.colour, fs.hdr
    if hdr is not None and not keep_radiance:
        hdr.radiance = None  # merged, registered and tone-mapped: nothing below needs it
    alignment = hdr.alignment if hdr is not None else None
    if align and P > 1 and hdr is None:
        with timer("align"):
            alignment = register(grey)
    gate_images, gate_to_ref = grey, None  # the focus images, on each slice's own grid
    with timer("focus"):
        # focus is measured on every slice's own grid, then the volume is registered
        # (hdrsff.align.warp_volume: resampling the images would blur them by their sub-pixel phase)
        volume = focus_volume_of(grey, op.name, window, aggregation)
    if alignment is not None:
        from .align import apply_alignment, normalise_brightness, warp_volume

        with timer("align"):
            volume = warp_volume(volume, alignment)
            from .align import warp_slice

            def gate_to_ref(k, m, mats=alignment.matrices, shp=(H, W)):
                # the halo gate's window statistics, smooth maps, onto the output grid as the volume
                return warp_slice(m, mats[k], shp, interpolation=1, clip=False)  # cv2.INTER_LINEAR

            # the images the all-in-focus image is composed of (display images: bicubic is
            # enough); the reference slice's own grid is the output grid, so the guide of the
            # depth fill needs no warp.  hdr.radiance / hdr.saturated stay on each slice's grid
            # (hdr.alignment says so; write_outputs registers the radiance it saves).
            cubic = 2  # cv2.INTER_CUBIC
            if hdr is not None:
                hdr.display = apply_alignment(hdr.display, alignment, interpolation=cubic)
                hdr.focus = None
                colour = hdr.display if colour is not None else None
                # brightness gains of the display images, for the all-in-focus image
                alignment.gain = normalise_brightness(hdr.display, alignment, aligned=True, max_size=256)
            elif colour is not None:
                colour = apply_alignment(colour, alignment, interpolation=cubic)
            else:
                grey = apply_alignment(grey, alignment, interpolation=cubic)

    z = stack.z.astype(np.float64)
    ref = grey[stack.reference_index]  # the reference slice's map is the identity: native = output grid
    seg_job = None
    if segment and not grabcut:
        # the segmentation's cues (texture, support) read the focus volume only: it runs on a thread of
        # its own while the depth is estimated, whose per-pixel fits leave a core part idle
        from concurrent.futures import ThreadPoolExecutor

        from .segment import segment_specimen

        def segment_job():
            t0 = time.perf_counter()
            got = segment_specimen(volume, window=window, support="border", return_info=True)
            return got, time.perf_counter() - t0

        seg_pool = ThreadPoolExecutor(1, thread_name_prefix="hdrsff-segment")
        seg_job = seg_pool.submit(segment_job)
        seg_pool.shutdown(wait=False)
    with timer("depth"):
        # the fill's edge guide: every pixel of the focus images at its sharpest slice, on the output grid
        if alignment is None or (hdr is None and colour is None):  # grey is on the output grid
            guide_images = grey
        else:  # the focus images, registered as the volume was
            from .align import apply_alignment

            guide_images = apply_alignment(grey, alignment, interpolation=2)  # cv2.INTER_CUBIC
        ref = sharpest_slice_image(guide_images, volume)
        kw = dict(interpolation=interpolation, window=window, median=median, guide=ref)
        if threshold_db is not None:
            kw["threshold_db"] = threshold_db
        # the halo gate gets the focus images (their window statistics are registered like the
        # volume); the peak floor is in units of image contrast, for the operator's degree
        kw.update(images=gate_images, degree=operator_degree(op.name), images_to_ref=gate_to_ref)
        # the halo re-pick: HDR focus images, operators that respond to a smooth ramp
        kw["repick_drift"] = repick_drift_for(op.name, hdr=hdr is not None)
        if method == "pixel":
            result = estimate_depth(volume, z, **kw)
        else:
            result = quadtree_depth(volume, z, **kw)
        if alignment is not None and not alignment.coverage.all():
            # pixels that some slice never covers have no complete focus curve: refill them
            from .focus.depth import FILL_SIGMA_RANGE, REPICK_WEIGHT, fill_unreliable, index_to_z

            result.reliable &= alignment.coverage
            soft = None
            if result.repicked is not None:  # the halo re-pick's weak estimates, where covered
                result.repicked = result.repicked & alignment.coverage
                soft = result.repicked
            # the same fill as estimate_depth's (its range sigma: the default 0.1 pulls harder)
            result.depth = fill_unreliable(index_to_z(result.subslice, z), result.reliable, ref,
                                           sigma_range=FILL_SIGMA_RANGE, median=median, soft=soft,
                                           soft_weight=REPICK_WEIGHT)
    with timer("fusion"):
        # HDR: the display images (registered above when aligned), not the log-encoded focus images
        images = colour if colour is not None else (hdr.display if hdr is not None else grey)
        if alignment is not None and (np.asarray(alignment.gain) != 1).any() and images.min() >= 0:
            images = images * np.asarray(alignment.gain, np.float32).reshape((-1,) + (1,) * (images.ndim - 1))
        aif = np.clip(all_in_focus(images, volume, result), 0, 1) if images is not grey else \
            all_in_focus(images, volume, result)
    seg_info = None
    if seg_job is not None:
        (mask, seg_info), secs = seg_job.result()
        timer.t["segment"] = secs  # its own time, on its thread
    elif segment:
        from .segment import segment_specimen

        with timer("segment"):
            mask, seg_info = segment_specimen(volume, image=aif, window=window, grabcut=grabcut, support="border",
                                              return_info=True)
    else:
        mask = np.ones((H, W), bool)

    params = {
        "focus": op.name,
        "window": int(window),
        "method": method,
        "aggregation": aggregation,
        "interpolation": interpolation,
        "median": int(median),
        "threshold_db": threshold_db,
        "z_step_um": z_step,
        "segment": bool(segment),
        "segmentation": seg_info,
        "grabcut": bool(grabcut),
        "align": alignment is not None,
        "align_model": align_model if alignment is not None else None,
        "align_motion_px": None if "px" not in motion else round(float(motion["px"]), 4),
        "align_still_px": align_still_px if align and P > 1 else None,
        "align_reason": motion.get("reason") if align and P > 1 else None,
        "hdr": hdr is not None,
        "reference_slice": int(stack.reference_index),
    }
    if hdr is not None:
        params.update({
            "tonemap": tonemap,
            "response": "linear (16-bit)" if hdr.response is None else hdr.response.method,
            "response_source": str(response_arg) if isinstance(response_arg, (str, Path)) else
            ("given" if response_arg is not None else "calibrated"),
            "saturated_fraction": float(hdr.saturated[stack.reference_index].mean()),
        })
    return Reconstruction(
        depth=result.depth.astype(np.float32),
        reliability=result.reliability.astype(np.float32),
        mask=mask,
        all_in_focus=aif.astype(np.float32),
        result=result,
        stack=stack,
        params=params,
        timings=timer.t,
        hdr=hdr,
        alignment=alignment,
    )


_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


def _luminance(display: np.ndarray) -> np.ndarray:
    """Luminance of tone-mapped RGB display values (Rec. 709 weights, as the tone mappers use)."""
    return np.tensordot(display, _LUMA, axes=([-1], [0])).astype(np.float32)


def _to_uint(img: np.ndarray, bits: int) -> np.ndarray:
    vmax = (1 << bits) - 1
    out = np.clip(np.rint(np.asarray(img, np.float32) * vmax), 0, vmax)
    return out.astype(np.uint16 if bits > 8 else np.uint8)


def _write_hdr_extras(rec: Reconstruction, out: Path, save_radiance: bool, save_tonemapped: bool) -> dict:
    import cv2

    paths = {}
    hdr = rec.hdr
    if hdr is None:
        return paths
    if save_radiance:
        if hdr.radiance is None:
            raise HdrsffError("save_radiance: the radiance was not kept (reconstruct(..., keep_radiance=True))")
        paths["radiance"] = out / "radiance.tiff"
        if hdr.alignment is not None:  # hdr.radiance is on each slice's own grid
            from .align import apply_alignment

            hdr.radiance = apply_alignment(hdr.radiance, hdr.alignment)
            hdr.saturated = apply_alignment(hdr.saturated.view(np.uint8), hdr.alignment, interpolation=0).astype(bool)
            hdr.alignment = None
        hio.write_tiff_stack(paths["radiance"], hdr.radiance,
                             description="hdrsff relative radiance per slice (z, y, x[, c])")
        d = out / "radiance"
        d.mkdir(exist_ok=True)
        for k, r in enumerate(hdr.radiance):
            rgb = np.dstack([r, r, r]) if r.ndim == 2 else r
            target = d / f"slice_{k:03d}.hdr"
            with hio.atomic_path(target) as tmp:
                if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[..., ::-1], np.float32)):
                    raise OSError(f"OpenCV could not write {target}")
        paths["radiance_hdr"] = d
    if save_tonemapped:
        d = out / "tonemapped"
        d.mkdir(exist_ok=True)
        for k, v in enumerate(hdr.display):
            hio.write_png(d / f"slice_{k:03d}.png", _to_uint(v, 8))
        paths["tonemapped"] = d
    return paths


MESH_FACES = 2_000_000
"""Largest surface mesh written by default (faces); denser depth maps are subsampled by stride."""


def write_outputs(rec: Reconstruction, out_dir, *, save_radiance: bool = False,
                  save_tonemapped: bool = False, mesh: bool = True, mesh_format: str = "ply",
                  pixel_size_um: float | None = None, report: bool = True, x3p: bool = False,
                  max_faces: int | None = MESH_FACES) -> dict[str, Path]:
    """Write the reconstruction outputs of ``formats.md`` into ``out_dir``.

    Each file is written under a temporary name and renamed when complete, so an existing
    result is never left half-overwritten.  For HDR input, ``save_radiance`` also writes the
    merged radiance (``radiance.tiff``, float32 multi-page, and ``radiance/slice_NNN.hdr``,
    Radiance RGBE) and ``save_tonemapped`` the 8-bit slices SFF measured
    (``tonemapped/slice_NNN.png``).  ``mesh`` writes ``surface.<mesh_format>`` (ply, stl or obj;
    x, y, z in micrometres with ``pixel_size_um`` per pixel, coloured by the all-in-focus image,
    background masked out), ``x3p`` writes ``surface.x3p`` (ISO 5436-2) and ``report`` the
    self-contained ``report.html``.  ``pixel_size_um`` None: the stack's own (its metadata:
    :attr:`hdrsff.io.Stack.pixel_size_um`), else 1; ``params`` records it and where it came from.
    Returns the paths written.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise HdrsffError(f"{out}: cannot create the output folder ({e.strerror or e})") from None
    t0 = time.perf_counter()
    paths = {
        "depth": out / "depth.tiff",
        "reliability": out / "reliability.tiff",
        "mask": out / "mask.png",
        "all_in_focus": out / "all_in_focus.png",
        "summary": out / "summary.json",
    }
    bits = 16 if (rec.params.get("hdr") or np.dtype(rec.stack.dtype).itemsize > 1) else 8
    try:
        from concurrent.futures import ThreadPoolExecutor

        from ._threads import workers
        from .surface import write_height_tiff

        if pixel_size_um is not None:
            rec.params["pixel_size_from"] = "given"
        elif getattr(rec.stack, "pixel_size_um", None):
            pixel_size_um = rec.stack.pixel_size_um
            rec.params["pixel_size_from"] = rec.stack.pixel_size_from
        else:
            pixel_size_um = 1.0
            rec.params["pixel_size_from"] = "default (1 um: the stack's metadata gives none)"
        rec.params["pixel_size_um"] = pixel_size_um = float(pixel_size_um)

        def write_mesh_file():
            from .surface import mesh_arrays, write_mesh, write_surface_ply

            t1 = time.perf_counter()
            kw = dict(pixel_size_um=pixel_size_um, colour=rec.all_in_focus, mask=rec.mask, decimate=max_faces)
            target = out / f"surface.{mesh_format}"
            if mesh_format == "ply":  # NumPy writer: no trimesh import on the default path
                done = write_surface_ply(target, rec.depth, **kw)
            else:
                done = write_mesh(mesh_arrays(rec.depth, **kw).to_trimesh(), target, format=mesh_format)
            rec.timings["mesh"] = time.perf_counter() - t1
            return {"surface": done}

        def write_x3p_file():
            from .surface import write_x3p

            return {"x3p": write_x3p(out / "surface.x3p", rec.depth, pixel_size_um=pixel_size_um, mask=rec.mask)}

        early = dict(rec.timings)  # before the jobs time themselves in

        def report_page():
            # rendered while the files are written (its timings and summary sections are put in
            # once those are known, hdrsff.report.finish_report); the summary's statistics are
            # computed here, once
            from .report import report_template

            t1 = time.perf_counter()
            summary = rec.summary(early)
            hdr = rec.hdr
            page = report_template(
                depth_um=rec.depth, all_in_focus=rec.all_in_focus, reliability=rec.reliability, mask=rec.mask,
                z_um=rec.stack.z, params=rec.params, timings=early, summary=summary,
                pixel_size_um=pixel_size_um, response=None if hdr is None else hdr.response,
                bracket=None if hdr is None else hdr.thumbnail,
                exposures_s=None if hdr is None else hdr.exposures_s[rec.stack.reference_index],
            )
            return page, summary, time.perf_counter() - t1

        # the files are independent, and their encoders (zlib, PNG, NumPy) release the GIL: write them at
        # once -- the report page on one thread, the maps (depth.tiff first: what a user waits for) and
        # then the mesh on the other
        jobs = [
            lambda: write_height_tiff(paths["depth"], rec.depth, pixel_size_um),  # float32 um, with the pixel size
            lambda: hio.write_tiff(paths["reliability"], rec.reliability, description="hdrsff reliability (dB)"),
            lambda: hio.write_png(paths["mask"], np.where(rec.mask, 255, 0).astype(np.uint8)),
            lambda: hio.write_png(paths["all_in_focus"], _to_uint(rec.all_in_focus, bits)),
            lambda: _write_hdr_extras(rec, out, save_radiance, save_tonemapped),
        ] + ([write_mesh_file] if mesh else []) + ([write_x3p_file] if x3p else [])
        with ThreadPoolExecutor(workers()) as ex:
            page_job = ex.submit(report_page) if report else None
            futures = [ex.submit(job) for job in jobs]
            for fut in futures:
                got = fut.result()
                if isinstance(got, dict):
                    paths.update(got)
            rec.timings["write"] = time.perf_counter() - t0
            if page_job is not None:
                page, summary, secs = page_job.result()  # its statistics; the timings as they are now
                summary["timings_s"] = _rounded(rec.timings)
            else:
                summary = rec.summary()
            summary["outputs"] = {k: p.name for k, p in paths.items()}
            if rec.hdr is not None and rec.hdr.response is not None:
                summary["response_log_exposure"] = rec.hdr.response.log_exposure.tolist()
            hio.write_json(paths["summary"], summary)
            if page_job is not None:
                from .report import finish_report, write_page

                t1 = time.perf_counter()
                paths["report"] = write_page(out / "report.html", finish_report(page, rec.timings, summary))
                rec.timings["report"] = secs + time.perf_counter() - t1
    except OSError as e:
        raise HdrsffError(f"{out}: cannot write outputs ({e.strerror or e})") from None
    return paths
