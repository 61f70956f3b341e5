"""The result of registering a stack: :class:`Alignment` (maps onto the reference slice's grid,
coverage, magnification, drift, brightness gains, the report of every pair) and
:class:`AlignmentWarning` (a pair that fell back).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .models import corner_error


class AlignmentWarning(UserWarning):
    """A slice pair could not be registered and fell back to phase correlation (or was skipped)."""


@dataclass
class Alignment:
    """Transforms that bring every slice of a stack onto the reference slice's pixel grid.

    Attributes
    ----------
    matrices : float64 (P, 2, 3)
        Affine maps from reference-grid pixel coordinates ``(x, y)`` to slice ``k``'s pixel
        coordinates (warp slice ``k`` with ``WARP_INVERSE_MAP``); identity for the reference.
    reference : int
        Index of the reference slice (``P // 2`` by default).
    coverage : bool (H, W)
        Reference-grid pixels that map inside *every* slice (their value is never invented by
        the border extrapolation).  Depth outside it is unreliable.
    scale : float64 (P,)
        ``sqrt|det A_k|``: magnification of slice ``k`` relative to the reference.
    shift : float64 (P, 2)
        Displacement ``M_k(c) - c`` of the reference image centre ``c``, pixels ``(x, y)``.
    gain : float64 (P,)
        Brightness factor of each slice: ``gain[k] * slice_k`` matches the reference slice over
        the covered pixels (ones when not estimated).
    model : str
        The motion model used.
    pairs : list of dict
        One entry per registered pair: ``slice``, ``neighbour`` (the slice it was registered
        to), ``method`` (``"lk"``: Gauss-Newton fit, or ``"phase"``: fallback), ``cc``
        (correlation of the two registration images after the fit, or None), ``phase_response``,
        ``phase_shift`` (x, y, pixels of the working resolution) and ``note``.
    notes : list of str
        Human-readable warnings (fallbacks, skipped slices).
    working_scale : float
        Resolution of the registration relative to the images (``max_size`` / longer side, <= 1).
    fit : str
        What the stack-wide fit of the magnification found (:func:`hdrsff.align.stack._fit_steps`), "" without.
    domain : str
        Intensity domain the registration linearised ("linear", "display" or "log").
    """

    matrices: np.ndarray
    reference: int
    coverage: np.ndarray
    scale: np.ndarray
    shift: np.ndarray
    gain: np.ndarray
    model: str = "similarity"
    pairs: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    working_scale: float = 1.0
    fit: str = ""
    domain: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the reference grid."""
        return tuple(int(v) for v in self.coverage.shape)

    @property
    def n_slices(self) -> int:
        return int(self.matrices.shape[0])

    @property
    def motion_px(self) -> float:
        """Largest displacement (pixels) of a corner of the reference grid over all slices: how
        far the stack moves (:func:`corner_error` of every map against the identity)."""
        eye = np.eye(2, 3)
        return max((corner_error(m, eye, self.shape) for m in self.matrices), default=0.0)

    @classmethod
    def identity(cls, n_slices: int, shape, reference: int | None = None) -> "Alignment":
        """The alignment of an already registered stack (identity maps, full coverage)."""
        p = int(n_slices)
        ref = p // 2 if reference is None else int(reference)
        m = np.repeat(np.eye(2, 3)[None], p, axis=0)
        return cls(m, ref, np.ones(tuple(shape), bool), np.ones(p), np.zeros((p, 2)), np.ones(p), "identity")

    def to_json(self) -> dict:
        """A JSON-serialisable summary (for ``summary.json``): every number as a plain float."""
        cov = self.coverage
        return {
            "model": self.model,
            "reference": int(self.reference),
            "shape": list(self.shape),
            "matrices": [[[float(v) for v in row] for row in m] for m in self.matrices],
            "scale": [float(v) for v in self.scale],
            "shift_px": [[float(v) for v in s] for s in self.shift],
            "gain": [float(v) for v in self.gain],
            "coverage_fraction": float(cov.mean()) if cov.size else 0.0,
            "working_scale": float(self.working_scale),
            "pairs": [_jsonable(p) for p in self.pairs],
            "notes": list(self.notes),
            "fit": self.fit,
            "domain": self.domain,
        }


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, (np.floating, float)):
            out[k] = None if not math.isfinite(float(v)) else float(v)
        elif isinstance(v, (np.integer, int)) and not isinstance(v, bool):
            out[k] = int(v)
        elif isinstance(v, (np.ndarray, list, tuple)):
            out[k] = [float(x) for x in np.ravel(v)]
        else:
            out[k] = v
    return out
