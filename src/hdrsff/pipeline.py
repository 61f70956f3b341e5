"""The batch reconstruction: the list of stages a focal stack goes through.

:func:`reconstruct` runs the stages of :mod:`hdrsff.stages` over a complete stack
(:func:`hdrsff.runner.run`): load, calibrate, merge, register, tone-map, measure focus, segment,
estimate depth, fuse; :func:`hdrsff.outputs.write_outputs` writes the files of
``shared/spec/formats.md``.  Its options are one :class:`hdrsff.options.ReconstructOptions`.  The
streaming reconstruction (:func:`hdrsff.stream.reconstruct_stream`) runs its stages through the
same runner as the slices arrive.

Every stage is also callable on its own on numpy arrays (see :mod:`hdrsff.focus`,
:mod:`hdrsff.focus.depth`, :mod:`hdrsff.fusion`); :func:`hdr_stage` and :func:`load_focus_stack`
run the first stages alone.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .options import AGGREGATIONS, ALIGN_STILL_PX, INTERPOLATIONS, METHODS, ReconstructOptions
from .outputs import MESH_FACES, write_outputs
from .result import Reconstruction
from .runner import Work, run
from .stages import (CALIBRATION_SLICES, Calibrate, EstimateDepth, Fuse, HdrStage, Load, MeasureFocus, Merge,
                     Register, Segment, ToneMap, batch_memory_bytes, calibration_slices as _calibration_slices,
                     focus_volume_of, hdr_focus_images)  # noqa: F401 - _calibration_slices: for cli, tests

__all__ = ["reconstruct", "ReconstructOptions", "Reconstruction", "write_outputs", "hdr_stage", "load_focus_stack",
           "focus_volume_of", "hdr_focus_images", "batch_memory_bytes", "HdrStage", "FocusStack", "MESH_FACES",
           "CALIBRATION_SLICES", "AGGREGATIONS", "INTERPOLATIONS", "METHODS", "ALIGN_STILL_PX"]

DEFAULT_FOCUS = ReconstructOptions.focus
DEFAULT_WINDOW = ReconstructOptions.window
DEFAULT_TONEMAP = ReconstructOptions.tonemap


def reconstruct(source, options: ReconstructOptions | None = None, *,
                progress: Callable[[str, int, int], None] | None = None, **overrides) -> "Reconstruction":
    """Reconstruct depth, reliability and the all-in-focus image from a focal stack.

    ``source``: a CSV manifest, a folder of images (needs ``z_step``), a multi-page TIFF, an
    OME-Zarr, or a :class:`hdrsff.io.Stack`.  ``options``: a :class:`ReconstructOptions` (default:
    the defaults); ``overrides``: any of its fields by name (``reconstruct(path, focus="TENG")``).
    ``progress(stage, done, total)`` is called as slices are processed.
    """
    opts = ReconstructOptions.of(options, **overrides)
    if opts.fast:  # the fast preset is the streaming reconstruction of the stack
        from .stream import reconstruct_stack

        return reconstruct_stack(source, opts.fast_preset(), progress=progress)
    opts.checked_batch()
    work = run([
        Load(source),                       # the stack, the memory check, a saved response
        Calibrate(),                        # 8-bit brackets: the camera response
        Merge(),                            # brackets -> radiance (single frames: read)
        Register(),                         # a test for motion; where moving, the registration
        ToneMap(),                          # brackets: display images and the images SFF measures
        MeasureFocus(),                     # the focus volume, registered
        Segment(background=not opts.grabcut),  # the specimen mask, beside the depth (GrabCut: after fusion)
        EstimateDepth(),                    # sub-slice depth, reliability, fill
        Fuse(),                             # the all-in-focus image
    ], Work(opts, progress))
    return _reconstruction(work)


def _reconstruction(work: Work) -> "Reconstruction":
    """The :class:`Reconstruction` of a batch run, with the parameters it used."""
    o, stack, al, hdr, result = work.options, work.stack, work.alignment, work.hdr, work.result
    moving = o.align and stack.n_slices > 1
    params = {
        "focus": o.operator().name,
        "window": int(o.window),
        "method": o.method,
        "aggregation": o.aggregation,
        "interpolation": o.interpolation,
        "median": int(o.median),
        "threshold_db": o.threshold_db,
        "z_step_um": o.z_step,
        "segment": bool(o.segment),
        "segmentation": work.segmentation,
        "grabcut": bool(o.grabcut),
        "align": al is not None,
        "align_model": o.align_model if al is not None else None,
        "align_motion_px": None if "px" not in work.motion else round(float(work.motion["px"]), 4),
        "align_still_px": o.align_still_px if moving else None,
        "align_reason": work.motion.get("reason") if moving else None,
        "hdr": hdr is not None,
        "reference_slice": int(stack.reference_index),
    }
    if hdr is not None:
        given = o.response
        params.update({
            "tonemap": o.tonemap,
            "response": "linear (16-bit)" if hdr.response is None else hdr.response.method,
            "response_source": str(given) if isinstance(given, (str, Path)) else
            ("given" if given is not None else "calibrated"),
            "saturated_fraction": float(hdr.saturated[stack.reference_index].mean()),
        })
    return Reconstruction(depth=result.depth.astype(np.float32), reliability=result.reliability.astype(np.float32),
                          mask=work.mask, all_in_focus=work.all_in_focus.astype(np.float32), result=result,
                          stack=stack, params=params, timings=work.timer.t, hdr=hdr, alignment=al, options=o)


def hdr_stage(stack, *, response=None, tonemap: str = DEFAULT_TONEMAP, response_method: str = "debevec",
              progress=None) -> HdrStage:
    """The HDR stages alone (calibrate unless ``response`` is given, merge every bracket, tone-map;
    no registration): :class:`HdrStage`."""
    opts = ReconstructOptions(tonemap=tonemap, response=response, response_method=response_method, align=False)
    return run([Load(stack), Calibrate(), Merge(), ToneMap()], Work(opts.checked(), progress)).hdr


@dataclass
class FocusStack:
    """The images SFF measures focus on, and the colour images the all-in-focus image is made of."""

    grey: np.ndarray  # float32 (P, H, W)
    colour: np.ndarray | None  # float32 (P, H, W, 3) or None for grey input
    hdr: HdrStage | None  # the HDR stage's products for bracketed input




def load_focus_stack(stack, *, tonemap: str = DEFAULT_TONEMAP, response=None, response_method: str = "debevec",
                     progress=None) -> FocusStack:
    """The grey images SFF measures (HDR input: calibrate, merge, tone-map first; no registration)
    and the colour images of the all-in-focus image."""
    opts = ReconstructOptions(tonemap=tonemap, response=response, response_method=response_method, align=False)
    work = run([Load(stack), Calibrate(), Merge(), ToneMap()], Work(opts.checked(), progress))
    return FocusStack(work.grey, work.colour, work.hdr)


def check_depth_options(*, window, aggregation, interpolation, median, threshold_db, response_method) -> None:
    """:meth:`ReconstructOptions.checked` of these options (a one-line error naming the option)."""
    ReconstructOptions(window=window, aggregation=aggregation, interpolation=interpolation, median=median,
                       threshold_db=threshold_db, response_method=response_method).checked()
