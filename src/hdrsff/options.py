"""The options of a reconstruction: one typed, validated settings object.

:class:`ReconstructOptions` is what ``hdrsff reconstruct`` builds from its command line, what
:func:`hdrsff.reconstruct` and :func:`hdrsff.stream.reconstruct_stream` take (as the object, or as
keyword arguments of the same names), and what ``summary.json`` records under ``"options"``.
:meth:`ReconstructOptions.checked` refuses, before anything is read, an option that would fail
only once the stack has been merged and measured, in one line naming the option.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import HdrsffError

METHODS = ("pixel", "quadtree")
"""Depth methods: per pixel (Pertuz 2013) or the quad-tree of Bai et al. (2015)."""

AGGREGATIONS = ("edge", "box")
"""How a focus measure is aggregated over its window (:func:`hdrsff.pipeline.focus_volume_of`)."""

INTERPOLATIONS = ("gauss", "parabola", "none")
"""Sub-slice peak interpolations (:func:`hdrsff.focus.peak.interpolate_peak`)."""

STREAM_DEPTHS = ("running", "fast", "batch")
"""The depth estimators of the streaming reconstruction (``stream_depth``, ``--stream-depth``)."""

ALIGN_STILL_PX = 0.2
"""Default ``align_still_px`` (the tolerance of :func:`hdrsff.align.align_if_moving`; the same number as
``hdrsff.align.STILL_PX``, kept here so that reading the options does not import the alignment)."""


@dataclass(frozen=True)
class ReconstructOptions:
    """Every option of a reconstruction, with its default.

    Depth:

    * ``focus``: focus-measure operator (any of :data:`hdrsff.focus.OPERATORS`, case-insensitive).
    * ``window``: focus-measure window side in pixels (odd).
    * ``method``: ``"pixel"`` (Pertuz 2013) or ``"quadtree"`` (Bai et al. 2015).
    * ``aggregation``: ``"edge"`` (edge-aware, :func:`hdrsff.focus.aggregate.aggregate_focus`) or
      ``"box"`` (the operator as defined).
    * ``interpolation``: sub-slice peak interpolation, ``"gauss"``, ``"parabola"`` or ``"none"``.
    * ``median``: side of an optional median filter on the depth map (0 = off).
    * ``threshold_db``: reliability threshold (dB) below which a pixel is refilled from reliable
      neighbours; None: the adaptive default of :func:`hdrsff.focus.depth.estimate_depth`.

    Input (folder and TIFF stacks):

    * ``z_step``: slice spacing in micrometres; ``pattern``: a glob selecting a folder's images;
      ``bracket``: every ``bracket`` consecutive images form one slice's exposure bracket (None:
      the cycle the EXIF exposure times repeat, else 1, :func:`hdrsff.io.bracket_cycle`).

    HDR:

    * ``tonemap``: tone mapper (:data:`hdrsff.tonemap.TONEMAPPERS`); ``"local"`` is FS-LTMO.
    * ``response``: a saved camera response (a CSV path or a :class:`hdrsff.response.Response`)
      used instead of calibrating; ``response_method``: the calibration
      (``"debevec"``, ``"robertson"``, ``"mitsunaga"``, ``"slope"``, ``"auto"``).
    * ``keep_radiance``: keep the merged radiance in the result (for ``save_radiance``).

    Alignment and segmentation:

    * ``align``: register the slices onto the reference (middle) slice (:mod:`hdrsff.align`);
      ``align_model``: its motion model; ``align_still_px``: a stack a quick registration finds
      moving by no more than this many pixels is not resampled (None: always align).
    * ``segment``: segment the specimen (:func:`hdrsff.segment.segment_specimen`); ``grabcut``:
      refine the mask with GrabCut.

    Streaming:

    * ``stream_depth``: the depth estimator of :func:`hdrsff.stream.reconstruct_stream`
      (``"running"``, ``"fast"``, ``"batch"``).
    * ``fast``: the fast preset (:meth:`fast_preset`, ``--fast``): the streaming reconstruction with
      the least work per slice that is still more accurate than the OpenCV pipeline.
    """

    focus: str = "SML"
    window: int = 9
    method: str = "pixel"
    aggregation: str = "edge"
    interpolation: str = "gauss"
    median: int = 0
    threshold_db: float | None = None
    z_step: float | None = None
    pattern: str | None = None
    bracket: int | None = 1
    tonemap: str = "local"
    align: bool = True
    align_model: str = "similarity"
    align_still_px: float | None = ALIGN_STILL_PX
    segment: bool = True
    grabcut: bool = False
    response: Any = field(default=None, compare=False)
    response_method: str = "debevec"
    keep_radiance: bool = True
    stream_depth: str = "running"
    fast: bool = False

    def fast_preset(self) -> "ReconstructOptions":
        """The options of ``--fast``: the streaming reconstruction (:func:`hdrsff.stream.reconstruct_stream`)
        with the three-point running peak (``stream_depth="fast"``), the operator's own box
        (``aggregation="box"``), focus measured on the log of the merged luminance instead of FS-LTMO,
        no halo test, no registration and no segmentation.  Measured in docs/performance.md."""
        return self.replace(fast=True, stream_depth="fast", aggregation="box", align=False, segment=False)

    @classmethod
    def of(cls, options: "ReconstructOptions | None" = None, **overrides) -> "ReconstructOptions":
        """``options`` (default: the defaults) with the fields named in ``overrides`` replaced;
        an unknown name is a ``TypeError``, as for a function's keyword."""
        base = cls() if options is None else options
        if not isinstance(base, cls):
            raise TypeError(f"options must be a ReconstructOptions, not {type(base).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise TypeError(f"unknown reconstruction option(s): {', '.join(unknown)}")
        return dataclasses.replace(base, **overrides) if overrides else base

    def replace(self, **changes) -> "ReconstructOptions":
        """A copy with ``changes``."""
        return type(self).of(self, **changes)

    def checked(self) -> "ReconstructOptions":
        """Refuse an option that would fail (or be meaningless) only once the stack is processed:
        :class:`hdrsff.errors.HdrsffError` naming it, in one line.  Returns ``self``."""
        from .response import METHODS as RESPONSE_METHODS

        window, median, threshold_db = self.window, self.median, self.threshold_db
        if window < 1 or window % 2 == 0:
            raise HdrsffError(f"--window must be a positive odd number of pixels, got {window}")
        if self.aggregation not in AGGREGATIONS:
            raise HdrsffError(f"unknown aggregation {self.aggregation!r}; choose one of {', '.join(AGGREGATIONS)}")
        if self.interpolation not in INTERPOLATIONS:
            raise HdrsffError(f"unknown interpolation {self.interpolation!r}; "
                              f"choose one of {', '.join(INTERPOLATIONS)}")
        if int(median) != median or median < 0:
            raise HdrsffError(f"--median must be a whole number >= 0, got {median}")
        if threshold_db is not None and not math.isfinite(threshold_db):
            raise HdrsffError(f"--threshold-db must be a number of dB, got {threshold_db}")
        if str(self.response_method).lower() not in RESPONSE_METHODS:
            raise HdrsffError(f"unknown response method {self.response_method!r}; "
                              f"choose one of {', '.join(RESPONSE_METHODS)}")
        if self.stream_depth not in STREAM_DEPTHS:
            raise HdrsffError(f"--stream-depth must be one of {', '.join(STREAM_DEPTHS)}, not {self.stream_depth!r}")
        return self

    def checked_batch(self) -> "ReconstructOptions":
        """:meth:`checked`, and the options that only the batch reconstruction reads."""
        self.checked()
        if self.method not in METHODS:
            raise HdrsffError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        self.operator()
        self.tonemapper()
        if self.align and self.align_model not in _align_models():
            raise HdrsffError(f"unknown alignment model {self.align_model!r}; choose one of {', '.join(_align_models())}")
        if self.align and self.align_still_px is not None and not self.align_still_px >= 0:
            raise HdrsffError(f"--align-still-px must be >= 0, got {self.align_still_px}")
        return self

    def checked_stream(self) -> "ReconstructOptions":
        """:meth:`checked`, and the options that the streaming reconstruction does not have."""
        self.checked()
        op = self.operator()
        if op.kind == "stack":
            raise HdrsffError(f"streaming: {op.name} is a stack operator (it needs the neighbouring slices); "
                              f"pick another")
        if self.align_model not in _align_models():
            raise HdrsffError(f"unknown alignment model {self.align_model!r}; choose one of {', '.join(_align_models())}")
        return self

    def stream_refusals(self, *, save_radiance: bool = False, save_tonemapped: bool = False,
                        align_still_px_given: bool | None = None) -> None:
        """``--stream`` / ``--follow``: refuse the options the streaming reconstruction does not have
        (rather than ignore them): each slice is tone-mapped by the streaming FS-LTMO and dropped
        once measured.  ``align_still_px_given``: whether the user gave ``--align-still-px`` (None:
        whether it differs from the default)."""
        from .tonemap import get as tonemapper

        try:
            local = tonemapper(self.tonemap).name == "local"
        except KeyError:
            local = False
        given = [(self.method != "pixel", f"--method {self.method}"), (not local, f"--tonemap {self.tonemap}"),
                 (self.grabcut, "--grabcut"), (self.align_still_px != ALIGN_STILL_PX if align_still_px_given is None else align_still_px_given,
                  "--align-still-px"),
                 (save_radiance, "--save-radiance"), (save_tonemapped, "--save-tonemapped")]
        bad = [text for on, text in given if on]
        if bad:
            raise HdrsffError(f"{', '.join(bad)}: not available with --stream/--follow (the streaming "
                              f"reconstruction tone-maps with FS-LTMO, fits the peak per pixel and keeps no slice); "
                              f"run without --stream for {'it' if len(bad) == 1 else 'them'}")

    def operator(self):
        """The focus operator (:class:`hdrsff.focus.Operator`); an unknown name is a one-line error."""
        from .focus import get_operator

        try:
            return get_operator(self.focus)
        except KeyError as e:
            raise HdrsffError(str(e.args[0])) from None

    def tonemapper(self):
        """The tone mapper (:class:`hdrsff.tonemap.ToneMapper`); an unknown name is a one-line error."""
        from .tonemap import get

        try:
            return get(self.tonemap)
        except KeyError as e:
            raise HdrsffError(str(e.args[0])) from None

    def to_json(self) -> dict:
        """The options as ``summary.json`` records them (a response given as an object: ``"given"``)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        r = d["response"]
        d["response"] = str(r) if isinstance(r, (str, Path)) else (None if r is None else "given")
        return d


def _align_models() -> tuple:
    from .align import MODELS

    return MODELS
