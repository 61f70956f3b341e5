"""The stages of the batch reconstruction (:func:`hdrsff.pipeline.reconstruct`), each a
:class:`hdrsff.runner.Stage` over the whole stack.

In order: :class:`Load` (the stack, the memory check, a saved response), :class:`Calibrate` (the
camera response from up to :data:`CALIBRATION_SLICES` slices spread over z), :class:`Merge` (every
bracket into radiance; single frames are read), :class:`Register` (the test for motion and, where
the stack moves, the registration onto the reference slice), :class:`ToneMap` (the display images
and the images SFF measures), :class:`MeasureFocus` (the focus volume, registered),
:class:`Segment` (the specimen mask, beside the depth), :class:`EstimateDepth` (the sub-slice depth,
its reliability and the fill), :class:`Fuse` (the all-in-focus image).  Each leaves its products in
the shared :class:`hdrsff.runner.Work`; the stages that a stack does not need (no bracket: no
calibration, no tone mapping) pass.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import io as hio
from ._threads import parallel, pmap, workers
from .errors import HdrsffError
from .runner import Stage

CALIBRATION_SLICES = 6
"""At most this many slices (evenly spread over z) feed the response calibration."""

_LANCZOS = 4  # cv2.INTER_LANCZOS4 (cv2 is imported lazily by the stages that need it).  The FS-LTMO base
# keeps its edges (guided filter), and resampling it bilinearly twice leaves a phase-dependent
# ridge in the detail layer at every edge, which SFF measures: screw, seed 2, drift 10 px +
# 0.25 %/slice, depth RMSE x1.165 of the still stack with bilinear, x1.072 cubic, x1.030 Lanczos-4.
_LINEAR, _CUBIC = 1, 2  # cv2.INTER_LINEAR, cv2.INTER_CUBIC


def calibration_slices(n: int, k: int = CALIBRATION_SLICES) -> list[int]:
    """The indices of at most ``k`` slices evenly spread over ``n``."""
    if n <= k:
        return list(range(n))
    return sorted(set(np.linspace(0, n - 1, k).round().astype(int).tolist()))



@dataclass
class HdrStage:
    """What the HDR stage produced for a stack with exposure brackets."""

    radiance: np.ndarray  # float32 (P, H, W[, 3]) relative radiance per slice
    display: np.ndarray  # float32 (P, H, W[, 3]) tone-mapped values in [0, 1] (what SFF measures)
    saturated: np.ndarray  # bool (P, H, W): clipped in every exposure of that slice
    response: "Response | None"  # None for linear (16-bit) input
    exposures_s: list  # per slice, the bracket's exposure times (s)
    thumbnail: list  # the reference slice's bracket (native dtype), for the report
    focus: np.ndarray | None = None  # float32 (P, H, W): what SFF measures, when the tone mapper gives its own
    alignment: object | None = None  # hdrsff.align.Alignment: the arrays above are then on each slice's own grid



def hdr_focus_images(hdr: HdrStage, tonemap: str = "local") -> tuple[np.ndarray, np.ndarray | None]:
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



_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


def _luminance(display: np.ndarray) -> np.ndarray:
    """Luminance of tone-mapped RGB display values (Rec. 709 weights, as the tone mappers use)."""
    return np.tensordot(display, _LUMA, axes=([-1], [0])).astype(np.float32)



def batch_memory_bytes(stack: "hio.Stack") -> int:
    """The peak memory (bytes) that :func:`reconstruct` is expected to take on ``stack``.

    ``2.7e8 + V * (12 + E * C + 8 [colour])`` for ``V`` voxels (slices x pixels), ``E`` exposures
    per slice and ``C`` channels: the brackets are held until merged (``E C`` bytes a voxel), then
    the radiance, the display and focus images and the focus volume (float32).  Measured as the
    maximum RSS of ``hdrsff reconstruct`` (2 cores, no GPU): 463 MB at 1024 x 768 x 14 x 5 grey,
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


def check_memory(stack: "hio.Stack") -> None:
    """Refuse, before any work, a stack whose batch reconstruction cannot fit in memory (it would
    be killed by the system after minutes, without a word): the stream's memory does not grow
    with the number of slices."""
    need, have = batch_memory_bytes(stack), _available_memory()
    if have is not None and need > have:
        raise HdrsffError(f"{stack.source}: reconstructing {stack.n_slices} slices of {stack.width} x {stack.height} "
                          f"at once needs about {need / 1e9:.1f} GB and {have / 1e9:.1f} GB is available: use "
                          f"--stream (hdrsff.stream.reconstruct_stream), whose memory does not grow with the slices")



def focus_volume_of(grey: np.ndarray, name: str, window: int, aggregation: str = "edge") -> np.ndarray:
    """The focus volume the pipeline uses: every slice's :func:`hdrsff.focus.aggregate.focus_map`
    (edge-aware aggregation by default, or the operator's box), the map the stream measures too.

    ``"edge"`` replaces the operator's W x W box by adaptive support weights from each slice's own
    intensities, so a window that straddles a height step does not mix the two sides' focus curves;
    ``"box"`` is the operator as defined (Pertuz).  Stack operators (LAP3, GRA3) always use their own
    definition, on the whole stack.
    """
    from .focus import focus_volume, get_operator
    from .focus.aggregate import focus_map

    op = get_operator(name)
    if op.kind == "stack":
        return focus_volume(grey, op.name, window)
    out = np.empty(np.shape(grey), np.float32)

    def one(k):
        out[k] = focus_map(grey[k], op.name, window, aggregation)

    parallel(one, range(out.shape[0]))
    return out


class _WholeStack(Stage):
    whole_stack = True


class Load(_WholeStack):
    """The stack (:func:`hdrsff.io.load_stack`, or a :class:`hdrsff.io.Stack` given), refused before
    any work when it cannot fit in memory, and a saved response curve read.

    Leaves ``stack``, ``response`` (None: calibrate) and the per-slice ``exposures``."""

    name = "load"

    def __init__(self, source):
        self.source = source

    def finish(self, work):
        from .response import Response

        o = work.options
        with work.timer("load"):
            stack = open_stack(self.source, o)
        check_memory(stack)
        work.stack = stack
        work.response = Response.from_csv(o.response) if isinstance(o.response, (str, Path)) else o.response
        work.exposures = [[f.exposure_s for f in sl.frames] for sl in stack.slices]
        work.alignment, work.motion, work.hdr, work.colour = None, {}, None, None
        return []


def open_stack(source, o) -> "hio.Stack":
    """The :class:`hdrsff.io.Stack` that ``source`` names, read with the options' ``z_step``,
    ``pattern`` and ``bracket`` (a ``Stack`` is returned as it is)."""
    if isinstance(source, hio.Stack):
        return source
    kw = {"pattern": o.pattern} if o.pattern else {}
    if o.bracket != 1:
        kw["bracket"] = None if o.bracket is None else int(o.bracket)
    return hio.load_stack(source, z_step=o.z_step, **kw)


class Calibrate(_WholeStack):
    """The camera response of 8-bit brackets (:func:`hdrsff.response.calibrate`) from up to
    :data:`CALIBRATION_SLICES` slices spread over z, so that samples span the value range and
    several slices; 16-bit input is linear and needs none, nor does a given response.

    Reads those slices' brackets first and starts decoding the others in the background (the
    calibration is single-threaded), for :class:`Merge`.  Leaves ``response``, ``brackets`` (the
    calibration slices' arrays, None for the others) and ``decoding`` (the others' futures)."""

    name = "calibrate"

    def abort(self, work):
        _stop_reader(work)

    def finish(self, work):
        stack, o = work.stack, work.options
        work.brackets = [None] * stack.n_slices
        work.decoding = {}
        if not stack.is_hdr:
            return []
        for sl, ex in zip(stack.slices, work.exposures):
            if len(ex) > 1 and any(e is None for e in ex):
                bad = next(f for f in sl.frames if f.exposure_s is None)
                raise HdrsffError(f"{bad.source}: no exposure time for an image of the bracket at z={sl.z_um:g} um")
        linear = np.dtype(stack.dtype).itemsize > 1
        if linear and work.response is not None:
            raise HdrsffError(f"{stack.source}: 16-bit input is merged as linear data; --response applies to 8-bit "
                              f"brackets")
        if np.dtype(stack.dtype) == np.float32:
            raise HdrsffError(f"{stack.source}: float images cannot be merged as exposure brackets")
        need_curve = not linear and work.response is None
        work.calibration_slices = idx = calibration_slices(stack.n_slices) if need_curve else []
        # the frames of the other slices are decoded in the background from the start (while the
        # calibration, which is single-threaded, runs), then merged as they become available
        work.reader = ThreadPoolExecutor(workers(), thread_name_prefix="hdrsff-read")
        try:
            if need_curve:
                with work.timer("read"):
                    for i, frames in zip(idx, pmap(stack.read_slice, idx, 4)):
                        work.brackets[i] = np.stack(frames)
            rest = [k for k in range(stack.n_slices) if work.brackets[k] is None]
            work.decoding.update({k: [work.reader.submit(stack.read, f) for f in stack.slices[k].frames]
                                  for k in rest})
            if need_curve:
                from .response import calibrate

                with work.timer("calibrate"):
                    try:
                        work.response = calibrate([work.brackets[i] for i in idx], [work.exposures[i] for i in idx],
                                                  method=o.response_method)
                    except ValueError as e:
                        raise HdrsffError(f"{stack.source}: camera response calibration failed: {e}") from None
            r = work.response
            if r is not None and r.channels not in (1, stack.channels):
                raise HdrsffError(f"response curve has {r.channels} channels but the images have {stack.channels}")
        except BaseException:
            _stop_reader(work)
            raise
        return []


def _stop_reader(work) -> None:
    for futs in getattr(work, "decoding", {}).values():
        for fut in futs:
            fut.cancel()
    reader = getattr(work, "reader", None)
    if reader is not None:
        reader.shutdown(wait=True, cancel_futures=True)
        work.reader = None


class Merge(_WholeStack):
    """Every bracket merged into relative radiance (:func:`hdrsff.merge.merge_bracket`, two or more
    at once); a stack of single frames is read into grey (and colour) images instead.

    Leaves ``radiance``, ``saturated``, ``thumbnail`` (the reference slice's bracket, for the
    report) and, for the tone mappers that fuse the bracket itself, ``fusion_input``; or, for single
    frames, ``grey`` and ``colour``."""

    name = "merge"

    def finish(self, work):
        stack = work.stack
        P, H, W, C = stack.n_slices, stack.height, stack.width, stack.channels
        if not stack.is_hdr:
            work.grey = np.empty((P, H, W), np.float32)
            work.colour = np.empty((P, H, W, C), np.float32) if C > 1 else None
            with work.timer("read"):
                for k, frames in stack.iter_slices():
                    work.grey[k] = hio.to_gray(frames[0])
                    if work.colour is not None:
                        work.colour[k] = hio.to_float(frames[0])
                    work.progress("reading", k + 1, P)
            return []
        from .merge import merge_bracket

        brackets, exposures, response = work.brackets, work.exposures, work.response
        radiance = np.empty((P, H, W) if C == 1 else (P, H, W, C), np.float32)
        saturated = np.empty((P, H, W), bool)

        def merge_one(k):
            m = merge_bracket(brackets[k], exposures[k], response)
            radiance[k] = m.radiance
            saturated[k] = m.saturated

        try:
            # "merge" includes waiting for the decoding of the slices that were not read for the calibration
            with work.timer("merge"), ThreadPoolExecutor(workers()) as ex:  # NumPy / OpenCV release the GIL
                futures = [ex.submit(merge_one, i) for i in work.calibration_slices]
                for k in list(work.decoding):
                    brackets[k] = np.stack([fut.result() for fut in work.decoding.pop(k)])
                    futures.append(ex.submit(merge_one, k))
                for done, fut in enumerate(futures, 1):
                    fut.result()
                    work.progress("merging", done, P)
        finally:
            _stop_reader(work)
        work.thumbnail = list(brackets[stack.reference_index])
        tm = work.options.tonemapper()
        work.fusion_input = {}
        if tm.kind == "bracket":  # exposure fusion works on the LDR bracket itself
            if len({len(e) for e in exposures}) != 1:
                raise HdrsffError(f"{stack.source}: --tonemap {work.options.tonemap} needs the same number of "
                                  f"exposures at every z")
            work.fusion_input = {"brackets": np.stack(brackets), "exposures_s": np.asarray(exposures, np.float64)}
        work.brackets = None
        work.radiance, work.saturated = radiance, saturated
        return []


class Register(_WholeStack):
    """Where the stack moves, its registration onto the reference slice
    (:func:`hdrsff.align.align_if_moving`: a test for motion, then phase correlation and a
    Gauss-Newton fit per neighbour pair, the magnification fitted over the stack), on the merged
    radiance for brackets (linear light: defocus blurs light, and a blurred highlight is not the
    display encoding of the sharp one blurred), else on the grey images; the slices of a bracket
    share one transform.  Leaves ``alignment`` (None: not resampled) and ``motion`` (what the test
    found, for ``summary.json``)."""

    name = "align"

    def finish(self, work):
        o, stack = work.options, work.stack
        work.alignment, work.motion = None, {}
        if not o.align or stack.n_slices <= 1:
            return []
        from .align import align_if_moving

        images = work.radiance if stack.is_hdr else work.grey
        kw = {"linear": images, "brightness": False} if stack.is_hdr else {}
        with work.timer("align"):
            work.alignment, work.motion["px"] = align_if_moving(
                images, still_px=o.align_still_px, model=o.align_model, reference=stack.reference_index,
                report=work.motion, **kw)
        return []


class ToneMap(_WholeStack):
    """Brackets: the tone-mapped display images and the images SFF measures
    (:func:`hdrsff.tonemap.local.local_outputs` for FS-LTMO, which smooths its base along z on the
    reference grid where the slices were registered; else :func:`hdrsff.tonemap.tonemap_stack`).
    Leaves ``hdr`` (:class:`HdrStage`), ``grey`` and ``colour``."""

    name = "tonemap"

    def finish(self, work):
        stack, o = work.stack, work.options
        if not stack.is_hdr:
            return []
        tm = o.tonemapper()
        focus = None
        with work.timer("tonemap"):
            if tm.name == "local":
                # one FS-LTMO decomposition gives both the display and the log-encoded focus images
                from .tonemap.local import local_outputs

                warp = {}
                if work.alignment is not None:
                    from .align import unwarp_slice, warp_slice

                    mats, shp = work.alignment.matrices, (stack.height, stack.width)
                    warp = {"to_ref": lambda k, x: warp_slice(x, mats[k], shp, interpolation=_LANCZOS, clip=False),
                            "to_native": lambda k, x: unwarp_slice(x, mats[k], shp, interpolation=_LANCZOS)}
                display, focus = local_outputs(work.radiance, **warp)
            else:
                from .tonemap import tonemap_stack

                display = tonemap_stack(work.radiance, o.tonemap, **work.fusion_input)
        work.fusion_input = None
        work.hdr = HdrStage(work.radiance, display, work.saturated, work.response, work.exposures, work.thumbnail,
                            focus, work.alignment)
        work.grey, work.colour = hdr_focus_images(work.hdr, o.tonemap)
        if not o.keep_radiance:
            work.hdr.radiance = None  # merged, registered and tone-mapped: nothing below needs it
        work.radiance = None
        return []


class MeasureFocus(_WholeStack):
    """The focus volume (:func:`focus_volume_of`), measured on every slice's own
    grid and then registered (:func:`hdrsff.align.warp_volume`: resampling the images would blur
    them by their sub-pixel phase), with the images the all-in-focus image is composed of.
    Leaves ``volume``, the halo gate's ``gate_images`` / ``gate_to_ref`` and, where registered,
    the registered ``colour`` / display images and their brightness gains."""

    name = "focus"

    def finish(self, work):
        o, stack = work.options, work.stack
        work.gate_images, work.gate_to_ref = work.grey, None  # the focus images, on each slice's own grid
        with work.timer("focus"):
            work.volume = focus_volume_of(work.grey, o.operator().name, o.window, o.aggregation)
        al, hdr = work.alignment, work.hdr
        if al is None:
            return []
        from .align import apply_alignment, normalise_brightness, warp_slice, warp_volume

        with work.timer("align"):
            work.volume = warp_volume(work.volume, al)

            def gate_to_ref(k, m, mats=al.matrices, shp=(stack.height, stack.width)):
                # the halo gate's window statistics, smooth maps, onto the output grid as the volume
                return warp_slice(m, mats[k], shp, interpolation=_LINEAR, clip=False)

            work.gate_to_ref = gate_to_ref
            # the images the all-in-focus image is composed of (display images: bicubic is enough); the
            # reference slice's own grid is the output grid.  hdr.radiance / hdr.saturated stay on each
            # slice's grid (hdr.alignment says so; write_outputs registers the radiance it saves).
            if hdr is not None:
                hdr.display = apply_alignment(hdr.display, al, interpolation=_CUBIC)
                hdr.focus = None
                work.colour = hdr.display if work.colour is not None else None
                # brightness gains of the display images, for the all-in-focus image
                al.gain = normalise_brightness(hdr.display, al, aligned=True, max_size=256)
            elif work.colour is not None:
                work.colour = apply_alignment(work.colour, al, interpolation=_CUBIC)
            else:
                work.grey = apply_alignment(work.grey, al, interpolation=_CUBIC)
        return []


class Segment(_WholeStack):
    """The specimen mask (:func:`hdrsff.segment.segment_specimen`: focus texture, the support plane,
    intensity cues), from the focus volume alone on a thread of its own beside the depth
    (``background``; its per-pixel fits leave a core part idle), or after the fusion when GrabCut
    refines it with the all-in-focus image.  Off: the whole frame.  Leaves ``mask`` and
    ``segmentation`` (what it found)."""

    name = "segment"

    def __init__(self, *, background: bool):
        self.background = background

    def finish(self, work):
        o = work.options
        if not o.segment:
            work.mask, work.segmentation = np.ones(work.volume.shape[1:], bool), None
            return []
        from .segment import segment_specimen

        t0 = time.perf_counter()
        kw = {} if self.background else {"image": work.all_in_focus, "grabcut": o.grabcut}
        work.mask, work.segmentation = segment_specimen(work.volume, window=o.window, support="border",
                                                        return_info=True, **kw)
        work.timer.add("segment", time.perf_counter() - t0)  # its own time, on its thread
        return []


class EstimateDepth(_WholeStack):
    """The sub-slice depth, its reliability and the fill of unreliable pixels
    (:func:`hdrsff.focus.depth.estimate_depth`, or :func:`hdrsff.focus.quadtree.quadtree_depth`),
    with the halo gate on the focus images; pixels that some slice never covers are refilled.
    Leaves ``result`` (:class:`hdrsff.focus.depth.DepthResult`)."""

    name = "depth"

    def finish(self, work):
        from .focus.depth import estimate_depth
        from .focus.gates import operator_degree, repick_drift_for
        from .fusion import sharpest_slice_image

        o, al, grey, volume = work.options, work.alignment, work.grey, work.volume
        hdr = work.hdr
        op = o.operator()
        z = work.stack.z.astype(np.float64)
        with work.timer("depth"):
            # the fill's edge guide: every pixel of the focus images at its sharpest slice, on the output grid
            if al is None or (hdr is None and work.colour is None):  # grey is on the output grid
                guide_images = grey
            else:  # the focus images, registered as the volume was
                from .align import apply_alignment

                guide_images = apply_alignment(grey, al, interpolation=_CUBIC)
            guide = sharpest_slice_image(guide_images, volume)
            kw = dict(interpolation=o.interpolation, window=o.window, median=o.median, guide=guide)
            if o.threshold_db is not None:
                kw["threshold_db"] = o.threshold_db
            # the halo gate gets the focus images (their window statistics are registered like the
            # volume); the peak floor is in units of image contrast, for the operator's degree
            kw.update(images=work.gate_images, degree=operator_degree(op.name), images_to_ref=work.gate_to_ref)
            # the halo re-pick: HDR focus images, operators that respond to a smooth ramp
            kw["repick_drift"] = repick_drift_for(op.name, hdr=hdr is not None)
            # pixels that some slice never covers are refilled below: the estimator's own fill would be discarded
            uncovered = al is not None and not al.coverage.all()
            kw["fill"] = not uncovered
            if o.method == "pixel":
                result = estimate_depth(volume, z, **kw)
            else:
                from .focus.quadtree import quadtree_depth

                result = quadtree_depth(volume, z, **kw)
            if uncovered:
                _refill_uncovered(result, al.coverage, z, guide, o.median)
        work.result = result
        return []


def _refill_uncovered(result, coverage, z, guide, median: int) -> None:
    """Pixels that some slice never covers have no complete focus curve: marked unreliable, and the
    depth filled (the estimator ran without its fill) as :func:`hdrsff.focus.depth.estimate_depth` fills."""
    from .focus.depth import fill_depth
    from .focus.zaxis import index_to_z

    result.reliable &= coverage
    if result.repicked is not None:  # the halo re-pick's weak estimates, where covered
        result.repicked = result.repicked & coverage
    result.depth = fill_depth(index_to_z(result.subslice, z), result.reliable, result.reliability,
                              result.threshold_db, z, guide, median=median, soft=result.repicked, votes=coverage)


class Fuse(_WholeStack):
    """The all-in-focus image (:func:`hdrsff.fusion.all_in_focus`) from the display images (HDR; not
    the log-encoded focus images), brightness-matched where registered.  Leaves ``all_in_focus``."""

    name = "fusion"

    def finish(self, work):
        from .fusion import all_in_focus

        hdr, grey, al = work.hdr, work.grey, work.alignment
        with work.timer("fusion"):
            images = work.colour if work.colour is not None else (hdr.display if hdr is not None else grey)
            if al is not None and (np.asarray(al.gain) != 1).any() and images.min() >= 0:
                images = images * np.asarray(al.gain, np.float32).reshape((-1,) + (1,) * (images.ndim - 1))
            aif = all_in_focus(images, work.volume, work.result)
            work.all_in_focus = np.clip(aif, 0, 1) if images is not grey else aif
        return []
