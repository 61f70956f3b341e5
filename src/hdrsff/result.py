"""What a reconstruction produced: :class:`Reconstruction`, the batch's and the stream's result alike,
and the content of its ``summary.json``."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._version import __version__
from . import io as hio
from .focus.depth import DepthResult
from .options import ReconstructOptions
from .outputs import _rounded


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
    hdr: "HdrStage | None" = None  # hdrsff.stages.HdrStage; when aligned: display registered, radiance/saturated on each slice's own grid
    alignment: object | None = None  # hdrsff.align.Alignment when the slices were aligned
    options: ReconstructOptions | None = None  # what it was asked for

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
            **({} if self.options is None else {"options": self.options.to_json()}),
        }




def _specimen_stats(mask, depth) -> dict:
    from .segment import mask_statistics

    return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in mask_statistics(mask, depth).items()}
