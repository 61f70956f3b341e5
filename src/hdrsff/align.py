"""Slice alignment of a focal stack: drift and focus-dependent magnification.

Real focal stacks are not registered: the stage wanders between slices and, in a microscope that
is not telecentric, the magnification changes with focus ("focus breathing";
``shared/spec/hdr.md`` section 4.2).  The paper aligns its slices with phase correlation
(Kuglin & Hines 1975, paper section 2, ref. [12]); pure translation leaves a radial
misregistration that grows towards the image edges, so here phase correlation only initialises
an area-based fit of a similarity (or another model of :data:`MODELS`).

The difficulty is that neighbouring slices of a deep specimen are not two views of one image:
defocus changes what each region looks like, differently across the field.  Registered
naively (ECC on the slices SFF measures, the previous version of this module), the simulator's
screw and dome read about 0.25 % of magnification per slice where there is none (6-7 px at the
corners of a 14-slice stack).  Three things cause it, and the steps below answer each.

* A blurred highlight or edge is not, in a log or display encoding, the encoding of its sharp
  version blurred: in log the halo of a blooming highlight grows with the blur, and the 50 %
  point of a blurred edge moves towards its dark side.  Defocus blurs *light*: the registration
  works on linear light (the HDR radiance when it is given, else the images linearised).
* Between two differently defocused images any intensity fit is biased towards the scale that
  shrinks the blurrier one.  Each pair is blur-equalised in linear light (the sharper image is
  blurred locally, in scatter form, until the band energies agree), and registered on a
  representation that follows the phase of the texture more than its amplitude.
* Where the surface is inclined, the blur changes across the texture, and the texture is
  displaced from slice to slice along the blur gradient (by the gather-form defocus of the
  simulator, Pertuz's model ``focus_measures.md`` 5.1, by ~ kappa^2 dz grad h per slice): on
  a dome that displacement *is* a scale.  The fine fit is weighted towards flat regions, found
  from a rough depth of the coarsely aligned stack; what bias is left is averaged by fitting
  the magnification over the stack.

Algorithm (:func:`estimate_alignment`)
--------------------------------------
1. Every slice is reduced to linear-light luminance (``linear`` given: that; else
   ``domain``: sRGB-decoded display values or ``exp`` of log values), downsampled
   (``INTER_AREA``) to at most ``max_size`` px, divided by its local mean (Gaussian, 16 px: an
   exposure-free image, still linear at the scale of the defocus).  Registration image: its
   band-pass ``G_1 - G_3`` divided by the local amplitude ``sqrt(G_3 * B^2 + floor)``
   (``_representation``); the floor, twice the median local energy, keeps noise-only regions
   from being amplified.  Ladders of band energies (``log G_6 * (Laplacian G_0.5 * (G_s * x))^2``,
   ``s = 0, 0.5, ... max_blur`` px, stored at half size) for the equalisation.
2. Coarse chain: every slice ``b`` is registered to its neighbour ``a`` one step closer to the
   reference (``P // 2``): phase correlation of gradient magnitudes (``hdr.md`` 4.1,
   :func:`cv2.phaseCorrelate`, at <= 256 px), then Gauss-Newton on the half-size registration
   images.  The maps are composed onto the reference grid.
3. Weights on the reference grid: the coverage of every slice (eroded by 3 px: the frames of a
   drifting acquisition do not repeat their borders, and the simulator fills them by
   reflection), times ``1 / (1 + (|grad depth| / flat_slope)^2)``, the depth a focus-measure
   argmax of the coarsely aligned slices (:func:`_flat_weight`).
4. Fine fit of each pair: blur equalisation in linear light (:func:`_equalised_pair`) with the
   coarse map, registration images of the equalised pair, weighted Gauss-Newton at the working
   size with a Cauchy re-weighting of the residuals and Lanczos-4 resampling (:func:`_lk`).
5. Stack-wide fit (``scale_degree``, default 1): ``log`` scale and rotation of slice ``k`` as a
   polynomial in ``k - ref`` by inverse-variance weighted least squares over the pairs; a pair
   whose scale is off the fit by more than 7e-4 per step and 25 standard errors keeps its own
   (an uneven focus step is real, :func:`_fit_steps`).  Translations stay per pair.  A pair's
   variance is the larger of the Gauss-Newton one and the tile-clustered ("sandwich") one of
   :func:`hdrsff._motion.pair_band` (32 px tiles as clusters; White 1980, Liang & Zeger 1986):
   where defocus changes the look of a few structures (a blurred bright pad grows, the sharp
   side of a height step moves) those tiles disagree with the rest, and the pair's scale is
   that uncertain.  On independent_sim's chip (pillbox-like defocus, 1.6 px per slice) the
   pairs next to the reference read 1.1-1.5 % of scale per step where the truth is 0 (still)
   or 0.25 % (drift); with model-based variances alone they were "significant" (> 25 standard
   errors) and kept their own scale: 5.5 px at the corners on the still chip, 7.4 px off the
   same-focus near-truth on chip_drift; now 0.26 / 0.47 px (``tests/test_align_accuracy.py``);
   the simulator's stacks are unchanged (0.095 px on the 1024 x 768 screw).
6. Composition ``M_b = T_ab o M_a``, ``M_ref = I``; coverage; gains (least-squares brightness
   factor per slice, :func:`normalise_brightness`).

All the pairs that fell back are reported in one :class:`AlignmentWarning` line (one entry
each in ``Alignment.notes``).  A pair whose fit fails (singular, implausible -- scale step > 10 %, rotation > 0.05 rad, the
image centre more than ``max(3 px, 2 %)`` from the phase-correlation shift --, or whose
registration images correlate below 0.2) falls back to the phase-correlation shift, or to the
identity when phase correlation is inconclusive too, and says so (``Alignment.notes``, an
:class:`AlignmentWarning`); the next slice is then registered over the failed one.

Conventions
-----------
``Alignment.matrices[k]`` is the 2 x 3 affine map from reference-grid pixel coordinates
``(x, y)`` (x = column, pixel centres at integers) to slice ``k``'s pixel coordinates, so slice
``k`` is resampled onto the reference grid with ``cv2.warpAffine(..., flags=WARP_INVERSE_MAP)``
(:func:`warp_slice`).  This is the direction of ``cv2.findTransformECC`` (template -> input)
and of the simulator's ``slice_affine``.

Measurements
------------
Largest corner error over all slices, simulator (``simulate(name, drift_px=10,
magnification=0.0025)``, 512 x 384 px, 14 slices, HDR brackets, seed 0; registered on the merged
radiance), and time of :func:`estimate_alignment` on 2 cores:

=================  =========  =============  =========  ============
stack               screw      screw, drift   dome       dome, drift
=================  =========  =============  =========  ============
previous (ECC)      6.7 px     7.5 px         6.1 px     6.7 px
this module         0.08 px    0.09 px        0.02 px    0.05 px
=================  =========  =============  =========  ============

Scatter-form defocus instead: 0.09 / 0.12 / 0.05 / 0.05 px; other seeds <= 0.16 px; at 384 x 288
<= 0.16 px.  1.0-1.7 s per stack (the ECC version: 2.5-4 s).  Each piece matters (worst of the
eight stacks above, gather and scatter): registered on the display images SFF measures instead
of the radiance 0.78 px; without the flat-region weights 1.6 px (the dome: its cap is a
scale-like displacement field); per-pair scales and rotations, no stack fit, 0.34 px (the top
slices of the dome, whose sharp structure is a specular highlight, are the least determined);
without the blur equalisation 0.17 px.  ``tests/test_align.py`` synthetic stacks (160 px, 9
slices): 0.02-0.06 px.  pcb_focus_stack at 1/4 and 1/2 size (JPEG, display-encoded): SSIM of
the fusion with focus-stack's expected.jpg 0.937 and 0.915 (ECC version 0.941 / 0.925; with
``max_size=1024`` at 1/2 size 0.923), magnification 1.0208 (first frame) to 0.9835 (last).

Deliberate deviations: OpenCV's bicubic warp is not used in the fine fit (it biases a 512 px
similarity by 0.05-0.1 px at the corners, Lanczos-4 by 0.005 px); no Fourier-Mellin (defocus
changes the magnitude spectrum radially, the direction that encodes scale).
"""
from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass, field

import cv2
import numpy as np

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

MODELS = ("translation", "euclidean", "scale", "similarity", "affine")
"""Motion models: shift (2 DOF), rotation + shift (3), scale + shift (3), similarity (4), affine (6)."""

_MAX_SCALE_STEP = 0.1  # a pair whose scale differs from 1 by more than 10 % is implausible
_MAX_SHEAR = 0.1  # nor one whose linear part is that far from a similarity
_MAX_ROTATION = 0.05  # rad; a focal stack does not rotate between slices by more
_PHASE_QUANTUM = 2.0 ** -16  # px: the phase-correlation shift is rounded to this (_phase_shift)
_MIN_PHASE_RESPONSE = 0.02  # below this the phase-correlation peak is not trusted (cv2.phaseCorrelate's response)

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
        What the stack-wide fit of the magnification found (:func:`_fit_steps`), "" without.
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
# ----------------------------------------------------------------------------------------------
# affine helpers (2 x 3 matrices acting on column vectors (x, y, 1))


def _h(m) -> np.ndarray:
    """2 x 3 -> 3 x 3 homogeneous."""
    out = np.eye(3)
    out[:2] = np.asarray(m, np.float64)[:2]
    return out


def _compose(outer, inner) -> np.ndarray:
    """The map ``x -> outer(inner(x))``, 2 x 3."""
    return (_h(outer) @ _h(inner))[:2]


def _rescale(m, fx: float, fy: float | None = None) -> np.ndarray:
    """Express a map between full-resolution grids on grids resampled by ``fx`` (x), ``fy`` (y).

    ``cv2.resize`` (``INTER_AREA`` and ``INTER_LINEAR``) places pixel centres so that
    ``x_s = f (x + 0.5) - 0.5``; with ``S = [[fx, 0, 0.5 fx - 0.5], [0, fy, 0.5 fy - 0.5]]``
    the map becomes ``S M S^-1``.
    """
    fy = fx if fy is None else fy
    s = np.array([[fx, 0.0, 0.5 * fx - 0.5], [0.0, fy, 0.5 * fy - 0.5]])
    return (_h(s) @ _h(m) @ np.linalg.inv(_h(s)))[:2]


def _scale_of(m) -> float:
    return float(math.sqrt(abs(np.linalg.det(np.asarray(m, np.float64)[:, :2]))))


def corner_error(m_est, m_true, shape) -> float:
    """Largest distance (px) between two maps' images of the four corners of an ``(H, W)`` grid."""
    h, w = shape
    c = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], np.float64).T
    d = (np.asarray(m_est, np.float64)[:2] - np.asarray(m_true, np.float64)[:2]) @ c
    return float(np.sqrt((d * d).sum(axis=0)).max())


# ----------------------------------------------------------------------------------------------
# image preparation


def _grey(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        from .io import to_gray

        return to_gray(img)
    if img.ndim != 2:
        raise ValueError(f"expected a 2-D grey image (or H x W x C colour), got shape {img.shape}")
    if np.issubdtype(img.dtype, np.integer):
        return img.astype(np.float32) / np.float32(np.iinfo(img.dtype).max)
    return img.astype(np.float32)


def _grey_view(image) -> np.ndarray:
    """:func:`_grey` without its copy of an image that is already 2-D float32 (for reading only)."""
    img = np.asarray(image)
    return img if img.ndim == 2 and img.dtype == np.float32 else _grey(img)


def _resize(img: np.ndarray, f: float) -> np.ndarray:
    if f == 1.0:
        return np.ascontiguousarray(img, np.float32)
    h, w = img.shape[:2]
    size = (max(1, int(round(w * f))), max(1, int(round(h * f))))
    return cv2.resize(np.ascontiguousarray(img, np.float32), size, interpolation=cv2.INTER_AREA)


def _gradient_magnitude(img: np.ndarray) -> np.ndarray:
    g = cv2.GaussianBlur(img, (0, 0), 1.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    return cv2.magnitude(gx, gy)


def _implausible(m, model: str, shift=None, centre=None) -> str:
    """Why a pair map cannot be right ("" when it can): not finite, a scale step beyond 10 %, a
    rotation beyond 0.05 rad (3 degrees), an affine shear beyond 10 %, or a displacement of the
    image ``centre`` more than ``max(3 px, 2 % of the size)`` away from the phase-correlation
    ``shift`` (when that is given)."""
    m = np.asarray(m, np.float64)
    if not np.all(np.isfinite(m)):
        return "not finite"
    a = m[:, :2]
    s = _scale_of(m)
    if not (1.0 / (1.0 + _MAX_SCALE_STEP) < s < 1.0 + _MAX_SCALE_STEP):
        return f"scale {s:.4f}"
    p = 0.5 * (a[0, 0] + a[1, 1])
    q = 0.5 * (a[1, 0] - a[0, 1])
    rot = math.atan2(q, p)
    if abs(rot) > _MAX_ROTATION:
        return f"rotation {rot:.3f} rad"
    if model == "affine" and np.abs(a - np.array([[p, -q], [q, p]])).max() > _MAX_SHEAR * s:
        return "shear"
    if shift is not None and centre is not None:
        c = np.asarray(centre, np.float64)
        d = a @ c + m[:, 2] - c
        tol = max(3.0, 0.02 * 2.0 * float(np.max(c)))
        if np.abs(d - np.asarray(shift)).max() > tol:
            return f"centre moves ({d[0]:.1f}, {d[1]:.1f}) px, phase correlation says ({shift[0]:.1f}, {shift[1]:.1f})"
    return ""


def _one_line(failed) -> str:
    """One warning line for the pairs that fell back: ``[(slice, note), ...]`` grouped by the note
    (correlation values dropped), e.g. "alignment: slices 11-13: fine registration failed (the
    registered images do not correlate, cc < 0.2); coarse estimate kept"."""
    groups: dict[str, list[int]] = {}
    for b, note in failed:
        key = re.sub(r" \(cc -?[0-9.]+\)", f", cc < {_MIN_CC:g}", note)
        groups.setdefault(key, []).append(int(b))
    parts = []
    for key, ks in groups.items():
        ks = sorted(ks)
        runs, start = [], ks[0]
        for x, y in zip(ks, ks[1:] + [None]):
            if y != x + 1:
                runs.append(f"{start}" if start == x else f"{start}-{x}")
                start = y
        parts.append(f"slice{'s' if len(ks) > 1 else ''} {', '.join(runs)}: {key}")
    return "alignment: " + "; ".join(parts)


def _short(err: Exception) -> str:
    """One line from an exception (OpenCV's ``file:line: error: (-7:Iterations ...) text in function``)."""
    text = " ".join(str(err).split())
    hit = re.search(r"error: \((-?\d+):([^)]*)\)\s*(.*?)(?: in function .*)?$", text)
    if hit:
        return f"{hit.group(2).strip()}: {hit.group(3).strip()}".rstrip(": ")
    return text or type(err).__name__


# ----------------------------------------------------------------------------------------------
# the image the registration sees


def _domain_of(images) -> str:
    """Guess the intensity domain of a stack: integer or [0, 1] float -> "display"; clearly
    negative values (more than 5 % of the range below zero) -> "log"; else "linear"."""
    first = np.asarray(images[0])
    if np.issubdtype(first.dtype, np.integer):
        return "display"
    lo = min(float(np.min(x)) for x in images)
    hi = max(float(np.max(x)) for x in images)
    if lo < -0.05 * max(hi - lo, 1e-12):
        return "log"
    if lo >= 0.0 and hi <= 1.0 + 1e-6:
        return "display"
    return "linear"


def _to_linear(img: np.ndarray, domain: str) -> np.ndarray:
    """Linear light (float32, >= 0) from a grey image in ``domain``.

    "display": the sRGB transfer function is inverted (IEC 61966-2-1; the curve of 8-bit cameras
    and of the tone mappers' display encoding); "log": ``exp`` (natural log radiance, any offset);
    "linear": negative values (noise) are clipped to 0.
    """
    x = np.asarray(img, np.float32)
    if domain == "linear":
        return np.maximum(x, 0.0)
    if domain == "log":
        return np.exp(x - np.float32(x.max())).astype(np.float32)
    if domain == "display":
        x = np.clip(x, 0.0, 1.0)
        return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)
    raise ValueError(f"domain must be 'auto', 'linear', 'display' or 'log', not {domain!r}")


def _local_mean(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian local mean of width ``sigma`` px, computed at reduced size for wide kernels."""
    h, w = img.shape
    f = 1.0
    while sigma * f > 4.0 and min(h, w) * f >= 32:
        f *= 0.5
    if f == 1.0:
        return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    small = cv2.resize(img, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma * f, borderType=cv2.BORDER_REFLECT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def _normalised(lin: np.ndarray, sigma: float) -> np.ndarray:
    """``L / (G_sigma * L)``: linear light divided by its local mean (exposure-free, still linear in
    ``L`` at the scale of the defocus since the divisor is much smoother than the blur)."""
    mean = _local_mean(lin, sigma)
    return (lin / (mean + np.float32(1e-3 * max(float(mean.mean()), 1e-30)))).astype(np.float32)


def _representation(norm: np.ndarray, band=(1.0, 3.0), envelope: float = 3.0, floor: float = 2.0) -> np.ndarray:
    """Band-pass ``G_b1 - G_b2`` of the normalised image, divided by its local amplitude.

    ``B / sqrt(G_envelope * B^2 + floor * median(G_envelope * B^2))``: the envelope division makes
    the registration follow the *phase* of the texture (unchanged by a symmetric blur) rather than
    its amplitude (changed by defocus); the floor keeps noise-only regions (amplitude below the
    typical one) from being amplified to unit contrast.
    """
    bp = cv2.GaussianBlur(norm, (0, 0), band[0]) - cv2.GaussianBlur(norm, (0, 0), band[1])
    if envelope <= 0:
        return bp.astype(np.float32)
    e = cv2.GaussianBlur(bp * bp, (0, 0), envelope)
    fl = np.float32(floor * max(float(np.median(e[::3, ::3])), 1e-30))
    return (bp / np.sqrt(e + fl)).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# blur equalisation


_EQ_STEP = 0.5  # blur ladder step of the equalisation, pixels of the working grid


def _ladder(norm: np.ndarray, levels: int, step: float, window: float) -> np.ndarray:
    """Log band energy of an image blurred by ``0, step, ..., levels * step`` px, at half size.

    ``log(G_window * (Laplacian(G_0.5 * (G_s * img)))^2)`` per level ``s`` (``levels + 1``
    float32 maps at half the image size: the energies are smooth, the band is that of the full
    grid -- the finest, most sensitive to a small change of blur).  The blurs are incremental.
    """
    h, w = norm.shape
    hh, hw = max(8, round(h / 2)), max(8, round(w / 2))
    out = np.empty((levels + 1, hh, hw), np.float32)
    x = norm
    prev = 0.0
    tiny = np.float32(1e-20)
    for i in range(levels + 1):
        s = i * step
        if i:
            x = cv2.GaussianBlur(x, (0, 0), math.sqrt(s * s - prev * prev), borderType=cv2.BORDER_REFLECT)
            prev = s
        lap = cv2.Laplacian(cv2.GaussianBlur(x, (0, 0), 0.5), cv2.CV_32F)
        e = cv2.resize(lap * lap, (hw, hh), interpolation=cv2.INTER_AREA)
        out[i] = np.log(cv2.GaussianBlur(e, (0, 0), 0.5 * window) + tiny)
    return out


def _blur_from_ladder(ladder: np.ndarray, target: np.ndarray, step: float) -> np.ndarray:
    """Per-pixel extra blur (px) at which ``ladder`` (log energies) falls to ``target``.

    Interpolated linearly between the two ladder levels that bracket the target; 0 where the
    image is already at or below the target, the last level where even that is not enough.
    """
    n = ladder.shape[0] - 1
    sigma = np.zeros(target.shape, np.float32)
    todo = ladder[0] > target
    for i in range(1, n + 1):
        if not todo.any():
            break
        hit = todo & (ladder[i] <= target)
        if hit.any():
            t = np.clip((ladder[i - 1] - target) / np.maximum(ladder[i - 1] - ladder[i], np.float32(1e-6)), 0, 1)
            sigma[hit] = ((i - 1 + t) * step)[hit]
        todo &= ~hit
    sigma[todo] = n * step
    return sigma


def _scatter_blur(img: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Space-variant Gaussian blur in *scatter* form: every pixel spreads with its own ``sigma``.

    ``sum_i G_{s_i} * (img w_i)`` with ``w_i`` the linear-interpolation weights of ``sigma``
    between ladder levels ``s_i = 0.5 i``.  Unlike the gather form (each output pixel averages
    with its own width) it moves no feature where the blur varies, so it does not distort the
    geometry that is being measured, and it is what defocus does to the light of each surface
    point.
    """
    u = np.clip(sigma / _EQ_STEP, 0, None).astype(np.float32)
    out = np.zeros_like(img)
    for i in range(int(math.floor(float(u.max()))) + 2):
        wi = np.maximum(np.float32(1.0) - np.abs(u - np.float32(i)), np.float32(0.0))  # tent weights
        if not wi.any():
            continue
        src = img * wi
        out += cv2.GaussianBlur(src, (0, 0), i * _EQ_STEP, borderType=cv2.BORDER_REFLECT) if i else src
    return out


@dataclass
class _Slice:
    """What the registration needs of one slice, computed once per slice."""

    norm: np.ndarray  # linear light at the working size / its local mean
    rep: np.ndarray  # registration image (band-pass, envelope-normalised) at the working size
    rep_half: np.ndarray  # the same at half the working size (coarse level)
    ladder: np.ndarray | None  # log band energies at half size (blur equalisation, depth index)
    contrast: float  # std of the heavily low-passed normalised image (contrast match)
    phase: np.ndarray  # image for phase correlation (<= 256 px)


def _prepare(lin: np.ndarray, *, sn: float, band, envelope: float, floor: float, ladder_levels: int,
             window: float) -> _Slice:
    norm = _normalised(lin, sn)
    rep = _representation(norm, band, envelope, floor)
    h, w = norm.shape
    hh, hw = max(8, round(h / 2)), max(8, round(w / 2))
    norm_half = cv2.resize(norm, (hw, hh), interpolation=cv2.INTER_AREA)
    rep_half = _representation(norm_half, band, envelope, floor)
    lad = _ladder(norm, ladder_levels, _EQ_STEP, window) if ladder_levels else None
    contrast = float(cv2.GaussianBlur(norm_half, (0, 0), 8.0).std())  # a scale the defocus hardly changes
    f = min(1.0, 256.0 / max(h, w))
    small = _resize(np.log(lin + np.float32(1e-3 * max(float(lin.mean()), 1e-30))), f)
    return _Slice(norm, rep, rep_half, lad, contrast, small)


def _equalised_pair(sa: _Slice, sb: _Slice, m, *, window: float):
    """Blur the sharper of two slices, locally, to the other's sharpness (linear light).

    Why: between two slices with different defocus, any intensity-based fit is biased towards
    the scale that shrinks the blurrier image, since shrinking sharpens it.  Where one image is
    sharper (band energy of the ladders, compared on ``a``'s grid at half size) it is blurred in
    scatter form until the energies agree; both then carry the same local blur.  This is done on
    linear light: defocus blurs light, so in linear light the blurred slice *is* the sharp one
    blurred further, while a log or display encoding of a blurred highlight or edge is not the
    encoding of its sharp version blurred (measured: the simulator's screw registered on the
    tone-mapped slices reads 0.24 % of scale per slice where there is none).  ``m`` maps ``a``'s
    grid to ``b``'s.  Returns the two blurred normalised images.
    """
    lad_a, lad_b = sa.ladder, sb.ladder
    hh, hw = lad_a.shape[1:]
    h, w = sa.norm.shape
    fx, fy = hw / w, hh / h
    mh = _rescale(m, fx, fy)
    # contrast match (a gamma or tone curve differing between slices scales the band energies)
    gain2 = np.float32(2.0 * math.log(sa.contrast / sb.contrast)) if sa.contrast > 0 and sb.contrast > 0 else 0.0
    lbw = np.empty_like(lad_b)
    for i in range(lad_b.shape[0]):
        lbw[i] = cv2.warpAffine(lad_b[i], mh, (hw, hh), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_REPLICATE)
    lbw += gain2
    step = _EQ_STEP
    win = 0.5 * window
    sig_a = cv2.GaussianBlur(_blur_from_ladder(lad_a, lbw[0], step), (0, 0), win)
    sig_bg = cv2.GaussianBlur(_blur_from_ladder(lbw, lad_a[0], step), (0, 0), win)
    # back to the working grid (the blurs are already in its pixels)
    sig_a = cv2.resize(sig_a, (w, h), interpolation=cv2.INTER_LINEAR)
    sig_bg = cv2.resize(sig_bg, (w, h), interpolation=cv2.INTER_LINEAR)
    # b's blur map onto b's own grid: out(u) = sig_bg(m^-1 u)
    sig_b = cv2.warpAffine(sig_bg, np.asarray(m, np.float64), (w, h), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
    return _scatter_blur(sa.norm, sig_a), _scatter_blur(sb.norm, sig_b)


# ----------------------------------------------------------------------------------------------
# Gauss-Newton (Lucas-Kanade) registration of two registration images


def _model_fields(model: str, X: np.ndarray, Y: np.ndarray):
    """Displacement fields of the model's parameters (centred coordinates ``X, Y``)."""
    one, zero = None, None
    if model == "translation":
        return [(one, zero), (zero, one)]
    if model == "euclidean":
        return [(one, zero), (zero, one), (-Y, X)]
    if model == "scale":
        return [(one, zero), (zero, one), (X, Y)]
    if model == "similarity":
        return [(one, zero), (zero, one), (X, Y), (-Y, X)]
    return [(one, zero), (zero, one), (X, zero), (Y, zero), (zero, X), (zero, Y)]


def _increment(model: str, d, c) -> np.ndarray:
    """The 2 x 3 increment ``u(x) = dt + D (x - c)`` of parameter step ``d``."""
    dt = np.array(d[:2], np.float64)
    if model == "translation":
        D = np.zeros((2, 2))
    elif model == "euclidean":
        D = np.array([[0.0, -d[2]], [d[2], 0.0]])
    elif model == "scale":
        D = np.array([[d[2], 0.0], [0.0, d[2]]])
    elif model == "similarity":
        D = np.array([[d[2], -d[3]], [d[3], d[2]]])
    else:
        D = np.array([[d[2], d[3]], [d[4], d[5]]])
    return np.concatenate([D, (dt - D @ c)[:, None]], axis=1)


def _grad(img: np.ndarray):
    return (cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=1, scale=0.5),
            cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=1, scale=0.5))


def _lk(a: np.ndarray, b: np.ndarray, m0, *, model: str = "similarity", weight=None, iterations: int = 30,
        tol: float = 2e-2, interpolation=cv2.INTER_LANCZOS4, robust: float = 0.0, border: int = 4):
    """Weighted Gauss-Newton fit of ``b(M x) ~ g a(x)`` (forward-additive, ESM gradient).

    Minimises ``sum_x w(x) (a(x) - g b(M x))^2`` over the motion model and a gain ``g``; the
    Jacobian uses the mean of the template and warped gradients (efficient second-order
    minimisation, Benhimane & Malis 2004), which also makes the fit symmetric in the two images.
    ``b`` is resampled with Lanczos-4: OpenCV's bicubic warp biases a 512 px similarity fit by
    0.05-0.1 px at the corners (measured on a slice registered to a warped copy of itself),
    Lanczos by 0.005 px.  ``robust`` > 0 adds Cauchy weights on the locally averaged squared
    residual (``1 / (1 + r2 / (robust^2 median r2))``) after the first iteration.

    Returns ``(M, info)``: ``info`` has ``cc`` (weighted correlation of ``a`` and the warped
    ``b``), ``iterations``, ``cov`` (parameter covariance ``H^-1 s^2``) and ``converged``.
    """
    h, w = a.shape
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    X = (np.arange(w, dtype=np.float32) - np.float32(c[0]))[None, :].repeat(h, 0)
    Y = (np.arange(h, dtype=np.float32) - np.float32(c[1]))[:, None].repeat(w, 1)
    fields = _model_fields(model, X, Y)
    n = len(fields)
    base = np.zeros((h, w), np.float32)
    if min(h, w) > 4 * border:
        base[border:h - border, border:w - border] = 1.0
    else:
        base[:] = 1.0
    if weight is not None:
        base *= np.asarray(weight, np.float32)
    gxa, gya = _grad(a)
    m = np.asarray(m0, np.float64).copy()
    g = 1.0
    info = {"cc": None, "iterations": 0, "cov": None, "converged": False}
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], np.float64).T
    rw = None
    ones = np.ones((h, w), np.float32)
    J = np.empty((n + 1, h, w), np.float32)
    lanczos = int(interpolation) == cv2.INTER_LANCZOS4
    fast = lanczos  # first iterations with the bicubic warp (4 x cheaper), the last ones with Lanczos
    for it in range(int(iterations)):
        flag = cv2.INTER_CUBIC if fast else int(interpolation)
        bw = cv2.warpAffine(b, m, (w, h), flags=flag | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
        valid = cv2.warpAffine(ones, m, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        wt = base * valid
        gxb, gyb = _grad(bw)
        gx = 0.5 * (gxa + g * gxb)
        gy = 0.5 * (gya + g * gyb)
        r = a - np.float32(g) * bw
        if robust > 0 and 1 <= it <= _ROBUST_UPDATES:
            rs = cv2.GaussianBlur(r * r, (0, 0), 2.0)
            sel = wt[::2, ::2] > 0
            scale = float(np.median(rs[::2, ::2][sel])) if sel.any() else 0.0
            rw = 1.0 / (1.0 + rs / np.float32(robust * robust * scale)) if scale > 0 else None
        if robust > 0 and it >= 1 and rw is not None:
            wt = wt * rw
        for i, (fx_, fy_) in enumerate(fields):
            if i == 0:
                J[0] = gx
            elif i == 1:
                J[1] = gy
            elif fy_ is None:
                np.multiply(gx, fx_, out=J[i])
            elif fx_ is None:
                np.multiply(gy, fy_, out=J[i])
            else:
                np.multiply(gx, fx_, out=J[i])
                J[i] += gy * fy_
        J[n] = bw
        Jf = J.reshape(n + 1, -1)
        Jw = Jf * wt.reshape(1, -1)
        H = (Jw @ Jf.T).astype(np.float64)
        e = (Jw @ r.reshape(-1)).astype(np.float64)
        try:
            d = np.linalg.solve(H, e)
        except np.linalg.LinAlgError as err:
            raise ValueError("singular normal equations (no structure to register)") from err
        if not np.all(np.isfinite(d)):
            raise ValueError("non-finite update")
        inc = _increment(model, d[:n], c)
        m = m + inc
        g += float(d[n])
        info["iterations"] = it + 1
        step = float(np.sqrt(((inc @ corners) ** 2).sum(axis=0)).max())
        if fast:
            fast = step > _LANCZOS_FROM
            continue
        if step < tol:
            info["converged"] = True
            break
    wsum = float(wt.sum(dtype=np.float64))
    if wsum > 0:
        s2 = float((wt * r * r).sum(dtype=np.float64)) / wsum
        try:
            info["cov"] = np.linalg.inv(H) * s2
        except np.linalg.LinAlgError:
            info["cov"] = None
        aa = float((wt * a * a).sum(dtype=np.float64))
        bb = float((wt * bw * bw).sum(dtype=np.float64))
        ab = float((wt * a * bw).sum(dtype=np.float64))
        info["cc"] = ab / math.sqrt(aa * bb) if aa > 0 and bb > 0 else 0.0
    return m, info


def _phase_shift(template: np.ndarray, moving: np.ndarray):
    """Translation ``d`` (x, y) with ``moving(x + d) ~ template(x)``, and the correlation peak.

    Phase correlation (``hdr.md`` 4.1, :func:`cv2.phaseCorrelate`) of the Hann-windowed,
    mean-free gradient magnitudes: defocus and exposure differ between the two images, and the
    gradient magnitude and the spectral whitening remove both offsets and gains.  The peak
    height is returned as the response (1 for a pure shift, ~0.05 for unrelated images).  It
    only initialises the Gauss-Newton fit, so OpenCV's 5 x 5 centroid is precise enough (and
    25 x faster than the upsampled DFT).
    """
    h, w = template.shape
    if min(h, w) < 8:
        return np.zeros(2), 0.0
    win = cv2.createHanningWindow((w, h), cv2.CV_32F)
    ga = _gradient_magnitude(np.ascontiguousarray(template, np.float32))
    gb = _gradient_magnitude(np.ascontiguousarray(moving, np.float32))
    ga = ga - np.float32(ga.mean())
    gb = gb - np.float32(gb.mean())
    if not (np.abs(ga).max() > 0 and np.abs(gb).max() > 0):
        return np.zeros(2), 0.0  # an image without structure: no shift can be measured
    (dx, dy), response = cv2.phaseCorrelate(gb.astype(np.float64), ga.astype(np.float64), win.astype(np.float64))
    # phaseCorrelate(src1, src2) returns the shift of src2 relative to src1: template(x) = moving(x + d).
    # Rounded to 2^-16 px: this result varied in its last bits from process to process on the same
    # inputs (~1e-14 px, seen in the stream's threads; the cause was not found), and the Gauss-Newton
    # fit carried that on into the maps and, through the fixed-point warps, into 0.3 % of the depth
    # map's pixels (1e-4 um); the estimate itself is good to ~0.1 px.
    q = float(_PHASE_QUANTUM)
    return np.array([-round(dx / q) * q, -round(dy / q) * q]), round(float(response) / q) * q


# ----------------------------------------------------------------------------------------------
# where defocus does not move the texture: a rough depth index and the flat regions


def _depth_index(slices, maps_small, shape_small) -> np.ndarray:
    """Rough depth (fractional slice index) on the reference grid, at the size of ``Slice.phase``.

    Focus measure: ``G_2 * (Laplacian(G_0.5 * log L))^2`` of each slice's small log image,
    carried onto the reference grid with the rough maps; argmax over the slices with a
    parabolic sub-slice step in log energy.
    """
    sh_, sw_ = shape_small
    p = len(slices)
    e = np.empty((p, sh_, sw_), np.float32)
    for k, s in enumerate(slices):
        lap = cv2.Laplacian(cv2.GaussianBlur(s.phase, (0, 0), 0.5), cv2.CV_32F)
        fm = np.log(cv2.GaussianBlur(lap * lap, (0, 0), 2.0) + np.float32(1e-12))
        e[k] = cv2.warpAffine(fm, maps_small[k], (sw_, sh_), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)
    k0 = np.argmax(e, axis=0)
    if p < 3:
        return k0.astype(np.float32)
    km = np.clip(k0 - 1, 0, p - 1)
    kp = np.clip(k0 + 1, 0, p - 1)
    l0 = np.take_along_axis(e, k0[None], 0)[0]
    lm = np.take_along_axis(e, km[None], 0)[0]
    lp = np.take_along_axis(e, kp[None], 0)[0]
    den = lm - 2.0 * l0 + lp
    inner = (k0 > 0) & (k0 < p - 1) & (den < 0)
    off = np.where(inner, 0.5 * (lm - lp) / np.where(inner, den, -1.0), 0.0)
    return (k0 + np.clip(off, -0.5, 0.5)).astype(np.float32)


def _flat_weight(depth_half: np.ndarray, slope: float, smooth: float, half: float) -> np.ndarray:
    """``1 / (1 + (|grad depth| / slope)^2)`` with the gradient in slices per working-grid pixel.

    ``depth_half`` is on a grid ``half`` times coarser than the working one; ``smooth`` (working
    px) is the Gaussian applied to it (after a 5 x 5 median) and to the gradient magnitude.

    Where the surface is inclined the defocus changes across the texture, and a texture whose
    blur varies is displaced between slices (by the gather-form defocus of Pertuz's simulator,
    ``focus_measures.md`` 5.1, and by the changing aperture weighting of real optics): neighbour
    registration there reads the displacement as scale.  On flat parts the blur is uniform and
    equalisation makes the two slices agree exactly.
    """
    d = cv2.medianBlur(np.ascontiguousarray(depth_half, np.float32), 5)
    s = max(0.5, smooth / half)  # px of the half-size grid
    d = cv2.GaussianBlur(d, (0, 0), s)
    gx = cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    g = cv2.GaussianBlur(cv2.magnitude(gx, gy), (0, 0), s) * np.float32(1.0 / half)  # slices per working px
    return (1.0 / (1.0 + (g / np.float32(slope)) ** 2)).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# smooth magnification and rotation across the stack


def _similarity_parts(m):
    a = np.asarray(m, np.float64)[:, :2]
    p = 0.5 * (a[0, 0] + a[1, 1])
    q = 0.5 * (a[1, 0] - a[0, 1])
    return math.log(math.hypot(p, q)), math.atan2(q, p)


def _fit_steps(pair_mats, variances, ref, degree, centre, model, notes, tolerance: float = 7e-4,
               significance: float = 25.0):
    """Replace the pairs' scale (and rotation) by a weighted polynomial fit over the stack.

    ``log s(k)`` and ``theta(k)`` of slice ``k`` relative to the reference are modelled as
    ``sum_{j=1..degree} c_j (k - ref)^j``; every registered pair ``(a, b)`` measures the
    difference ``f(b) - f(a)``, weighted by the inverse variance of its Gauss-Newton estimate.
    Degree 1 is a constant magnification ratio per slice step, what a non-telecentric objective
    gives for equally spaced slices (magnification ~ 1 / object distance; ``hdr.md`` 4.2: "fit
    scale(k) with a low-order polynomial").  The fit carries the well-determined pairs over the
    ill-determined ones and averages the defocus bias of single pairs (on the simulator's dome
    up to 6e-4 in log scale per step, of one sign over several steps).

    A pair whose scale departs from the fit by more than ``tolerance`` (log scale per slice
    step; 7e-4 moves a point 300 px from the centre by 0.2 px) *and* by more than
    ``significance`` times its own standard error keeps its own scale and is left out of the fit
    (iteratively): such a departure is real -- the hand-focused pcb_focus_stack has steps from
    0.36 % to 0.99 % (departures of 63 to 250 standard errors), which a constant ratio would
    misplace by up to 5e-3 (SSIM of its fusion 0.83 instead of 0.94).  The Gauss-Newton standard
    error ignores the defocus bias, so the factor is large: the simulator's dome has pairs off by
    up to 13 standard errors (1e-3 per step, at the top slices, where the sharp structure is a
    specular highlight).  The rotation has no such exception: a focus drive does not
    turn the image from one slice to the next, and a single pair's rotation is its least
    determined parameter (9e-4 rad off on the simulator's dome at 384 x 288).  The pair's
    translation is kept by keeping the image of the ``centre``.
    """
    ks = [b for b in pair_mats if variances.get(b) is not None]
    fit_rot = model in ("similarity", "euclidean")
    fit_scale = model in ("similarity", "scale")
    if len(ks) < degree + 1 or not (fit_rot or fit_scale):
        return pair_mats
    basis = {b: np.array([(b - ref) ** j - (pair_mats[b][0] - ref) ** j for j in range(1, degree + 1)], np.float64)
             for b in pair_mats}
    parts = {b: _similarity_parts(pair_mats[b][1]) for b in pair_mats}

    def robust_fit(which, var_i, tol):
        keep = list(ks)
        coef = None
        for _ in range(len(ks)):
            if len(keep) < degree + 1:
                return None, set()
            A = np.array([basis[b] for b in keep])
            y = np.array([parts[b][which] for b in keep])
            sw = np.sqrt(np.array([1.0 / max(variances[b][var_i], 1e-16) for b in keep]))
            coef = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)[0]
            new = [b for b in ks if abs(parts[b][which] - basis[b] @ coef)
                   <= max(tol * abs(b - pair_mats[b][0]), significance * math.sqrt(variances[b][var_i]))]
            if new == keep:
                break
            keep = new
        return coef, set(keep)

    cs, keep_s = robust_fit(0, 0, tolerance) if fit_scale else (None, set())
    ct, keep_t = robust_fit(1, 1, math.inf) if fit_rot else (None, set())
    out = dict(pair_mats)
    c = np.asarray(centre, np.float64)
    for b, (a, m) in pair_mats.items():
        l0, t0 = parts[b]
        inside = b not in variances  # pairs without an estimate of their own (fallbacks) take the fit
        l1 = float(basis[b] @ cs) if cs is not None and (b in keep_s or inside) else l0
        t1 = float(basis[b] @ ct) if ct is not None and (b in keep_t or inside) else t0
        s1 = math.exp(l1)
        bmat = s1 * np.array([[math.cos(t1), -math.sin(t1)], [math.sin(t1), math.cos(t1)]])
        m = np.asarray(m, np.float64).copy()
        m[:, 2] = m[:, 2] + (m[:, :2] - bmat) @ c
        m[:, :2] = bmat
        out[b] = (a, m)
    if cs is not None:
        own = sorted(set(ks) - keep_s)
        notes.append(f"scale per slice step fitted: {math.exp(cs[0]):.6f}"
                     + ("" if degree == 1 else f" (degree {degree}: {np.round(cs, 8).tolist()})")
                     + (f"; slices {own} keep their own scale (beyond the fit by more than {tolerance:g})" if own else ""))
    return out


# ----------------------------------------------------------------------------------------------
# pair registration


_LK_ITER_COARSE = 12
_LANCZOS_FROM = 0.05  # px: the fine fit switches from the bicubic to the Lanczos warp below this step
_ROBUST_UPDATES = 2  # iterations that recompute the Cauchy weights (then frozen: IRLS that keeps
# re-weighting a near-converged fit only oscillates)
_SANDWICH_TILE = 32  # px of the working grid: tiles (clusters) of the pair fits' sandwich covariance
_MIN_CC = 0.2  # a pair whose registration images correlate less than this did not register


def _coarse_pair(sa: _Slice, sb: _Slice, *, model: str, coarse: bool = True):
    """First estimate of the map from slice ``a``'s working grid to slice ``b``'s.

    Phase correlation (translation, <= 256 px), then Gauss-Newton on the half-size registration
    images (bicubic; the band-pass there is twice as wide, so the capture range is too).
    Raises ValueError when the estimate is implausible.
    """
    h, w = sa.rep.shape
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    d, response = _phase_shift(sa.phase, sb.phase)
    d = d / np.array([sa.phase.shape[1] / w, sa.phase.shape[0] / h])
    info = {"method": "lk", "cc": None, "phase_shift": d, "phase_response": response, "note": ""}
    # an inconclusive peak is no estimate (a periodic texture, a thread, aliases it by a whole period):
    # the fit then starts from no motion
    m = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]]) if response >= _MIN_PHASE_RESPONSE else np.eye(2, 3)
    if coarse:
        hh, hw = sa.rep_half.shape
        fx, fy = hw / w, hh / h
        mc, lk = _lk(sa.rep_half, sb.rep_half, _rescale(m, fx, fy), model=model, iterations=_LK_ITER_COARSE,
                     tol=1e-2, interpolation=cv2.INTER_CUBIC)
        m = _rescale(mc, 1.0 / fx, 1.0 / fy)
        if lk["cc"] is None or lk["cc"] < _MIN_CC:
            raise ValueError(f"the registration images do not correlate (cc {lk['cc'] or 0.0:.3f})")
    why = _implausible(m, model, d if response >= _MIN_PHASE_RESPONSE else None, centre)
    if why:
        raise ValueError(f"implausible first estimate: {why}")
    return m, info


def _fine_pair(sa: _Slice, sb: _Slice, m, *, model: str, equalise: bool, window: float, iterations: int,
               robust: float, weight=None, check=None, sandwich: bool = False):
    """Refine ``m`` on the blur-equalised registration images at the working size (Lanczos),
    weighted by ``weight`` (on ``a``'s grid).  Raises ValueError when the fit fails.

    ``sandwich``: also return, as ``info["sandwich"]``, the tile-clustered covariance of the
    similarity parameters ``(tx, ty, a, b)`` at the fitted map (:func:`hdrsff._motion.pair_band`,
    tiles of :data:`_SANDWICH_TILE` px), or None where it cannot be formed.
    """
    h, w = sa.rep.shape
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    if equalise and sa.ladder is not None and sb.ladder is not None:
        ea, eb = _equalised_pair(sa, sb, m, window=window)
        ra, rb = _representation(ea), _representation(eb)
    else:
        ra, rb = sa.rep, sb.rep
    m, lk = _lk(ra, rb, m, model=model, weight=weight, iterations=iterations, robust=robust)
    why = _implausible(m, model, check, centre)
    if why:
        raise ValueError(f"implausible transform: {why}")
    if lk["cc"] is not None and lk["cc"] < _MIN_CC:
        raise ValueError(f"the registered images do not correlate (cc {lk['cc']:.3f})")
    if sandwich:
        from ._motion import pair_band

        lk["sandwich"] = pair_band(ra, rb, m, weight, _SANDWICH_TILE)["cov"]
    return m, lk


# ----------------------------------------------------------------------------------------------
# stack alignment


def _pmap(fn, items, workers):
    """``[fn(x) for x in items]`` on ``workers`` threads (:func:`hdrsff._threads.pmap`)."""
    from ._threads import pmap

    return pmap(fn, items, workers)


def _workers(workers) -> int:
    from ._threads import workers as default

    return default() if workers is None else max(1, int(workers))


def _linear_stack(images, linear, domain, f, workers=1):
    """Linear-light grey slices at the working size (and the domain used), on ``workers`` threads."""
    src = images if linear is None else linear
    dom = "linear" if linear is not None and domain == "auto" else domain
    if dom == "auto":
        dom = _domain_of([_grey(x) for x in src])
    return _pmap(lambda x: _resize(_to_linear(_grey_view(x), dom), f), src, workers), dom


def _slice_options(max_blur: float):
    levels = int(math.ceil(float(max_blur) / _EQ_STEP))
    return dict(sn=_NORM_SIGMA, band=_BAND, envelope=_ENVELOPE, floor=_FLOOR, ladder_levels=levels,
                window=_WINDOW)


_NORM_SIGMA = 16.0  # px: local mean that normalises linear light
_BAND = (1.0, 3.0)  # px: band-pass of the registration images
_ENVELOPE = 3.0  # px: local amplitude normalisation
_FLOOR = 2.0  # noise floor of the amplitude normalisation, in median local energies
_WINDOW = 6.0  # px: window of the band energies that drive the blur equalisation
_FLAT_SMOOTH = 6.0  # px: smoothing of the rough depth before its gradient
_COVERAGE_MARGIN = 3  # px eroded off the rough coverage before it weights the fine fit


def estimate_alignment(
    images,
    *,
    model: str = "similarity",
    reference: int | None = None,
    max_size: int = 512,
    linear=None,
    domain: str = "auto",
    iterations: int = 10,
    equalise: bool = True,
    max_blur: float = 3.0,
    flat_slope: float | None = 0.02,
    scale_degree: int | None = 1,
    robust: float = 2.0,
    brightness: bool | str = "auto",
    workers: int | None = None,
    state: dict | None = None,
) -> Alignment:
    """Register every slice of a focal stack onto the reference slice's grid.

    Parameters
    ----------
    images : (P, H, W) array or sequence of P images
        One grey image per slice (colour ``(H, W, 3)`` is converted to luminance): the frames of
        an exposure bracket share the slice's transform.  Used for the registration unless
        ``linear`` is given, and for the brightness gains.
    model : {"similarity", "scale", "translation", "euclidean", "affine"}
        Motion model of each neighbour pair (see :data:`MODELS`).  "similarity" handles the
        magnification change with focus plus drift (and a residual rotation).
    reference : int, optional
        Reference slice, default ``P // 2`` (``formats.md``).
    max_size : int
        Registration runs on images downsampled (``INTER_AREA``) to at most this many pixels
        along the longer side; the maps are converted back to full resolution.
    linear : (P, H, W[, 3]) array, optional
        The same slices in linear light (HDR radiance; colour is reduced to luminance).  The
        registration then runs on these (recommended: defocus blurs light, see the module notes).
    domain : {"auto", "display", "linear", "log"}
        Intensity encoding of ``images`` when ``linear`` is not given: "display" (sRGB-like,
        integer or float in [0, 1]) is linearised by the sRGB curve, "log" by ``exp``; "auto"
        guesses (:func:`_domain_of`).
    iterations : int
        Gauss-Newton iterations of the fine level (it stops earlier when the corners move by
        less than 0.002 px).
    equalise : bool
        Equalise the local defocus blur of each pair before the fine fit.
    max_blur : float
        Largest extra blur (px at the working size) the equalisation applies.
    flat_slope : float or None
        Weight of a pixel in the fine fit ``1 / (1 + (|grad depth| / flat_slope)^2)``, the depth
        (in slices per pixel of the working size) from a rough focus measure of the coarsely
        aligned stack; None: uniform weights.
    scale_degree : int or None
        Replace the per-pair scale and rotation by a weighted polynomial of this degree in the
        slice index (:func:`_fit_steps`; 1 = a constant magnification ratio per slice step);
        None: keep each pair's own.
    robust : float
        Cauchy weight scale of the fine fit (in robust residual units, 0 = plain least squares).
    brightness : bool or "auto"
        Fit :attr:`Alignment.gain` on ``images`` (:func:`normalise_brightness`).  "auto": only
        when every value is >= 0 (a gain is meaningless on log radiance).
    workers : int, optional
        Threads (default: the CPU count, at most 4).
    state : dict, optional
        Receives what the motion test (:func:`hdrsff._motion.motion_test`) needs: ``slices`` (the
        prepared slices), ``pair_mats`` (final pair maps on the working grid, ``{b: (a, M_ab)}``),
        ``order``, ``weights`` (fine-fit weights on the reference grid) and ``composed``
        (working-grid maps onto the reference).

    Returns
    -------
    Alignment

    Notes
    -----
    Pairs that cannot be registered fall back to the phase-correlation shift, listed in
    ``Alignment.notes`` and reported by an :class:`AlignmentWarning`.
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, not {model!r}")
    p = len(images)
    if p < 1:
        raise ValueError("no images")
    ref = p // 2 if reference is None else int(reference)
    if not 0 <= ref < p:
        raise ValueError(f"reference {ref} outside 0..{p - 1}")
    if linear is not None and len(linear) != p:
        raise ValueError(f"linear has {len(linear)} slices, images {p}")
    h, w = _grey_view(images[0]).shape
    nonneg = True
    for k in range(p):
        g = _grey_view(images[k])
        if g.shape != (h, w):
            raise ValueError(f"slice {k} has shape {g.shape}, expected {(h, w)}")
        lo, hi = float(g.min()), float(g.max())  # NaN propagates through both; +-inf shows in one
        if not (np.isfinite(lo) and np.isfinite(hi)):
            raise ValueError(f"slice {k} has non-finite values")
        nonneg = nonneg and lo >= 0.0
        if linear is not None and linear is not images:
            lg = _grey_view(linear[k])
            if lg.shape != (h, w):
                raise ValueError(f"linear slice {k} has shape {lg.shape}, expected {(h, w)}")
            if not (np.isfinite(float(lg.min())) and np.isfinite(float(lg.max()))):
                raise ValueError(f"linear slice {k} has non-finite values")
    nw = _workers(workers)
    f = min(1.0, float(max_size) / max(h, w))
    lins, dom = _linear_stack(images, linear, domain, f, nw)
    norm = float(np.mean(lins[ref]))
    norm = norm if norm > 0 else 1.0
    opts = _slice_options(max_blur if equalise else 0.0)
    if not equalise:
        opts["ladder_levels"] = 0
    slices = _pmap(lambda x: _prepare(x / np.float32(norm), **opts), lins, nw)
    sh, sw = slices[0].rep.shape
    centre_w = np.array([(sw - 1) / 2.0, (sh - 1) / 2.0])

    # 1. coarse chain (phase correlation + half-size Gauss-Newton), with fallbacks
    order = [(k - 1, k) for k in range(ref + 1, p)] + [(k + 1, k) for k in range(ref - 1, -1, -1)]

    def coarse(ab):
        try:
            m, info = _coarse_pair(slices[ab[0]], slices[ab[1]], model=model)
            return m, info, ""
        except (cv2.error, ValueError, np.linalg.LinAlgError) as err:
            return None, None, _short(err)

    first = dict(zip(order, _pmap(coarse, order, nw)))
    pair_mats: dict[int, tuple[int, np.ndarray]] = {}
    pairs: dict[int, dict] = {}
    notes: list[str] = []
    ok = {ref: True}
    for a, b in order:
        m, info, err = first[(a, b)]
        used = a
        if m is None:
            d, resp = _phase_shift(slices[a].phase, slices[b].phase)
            d = d / np.array([slices[a].phase.shape[1] / sw, slices[a].phase.shape[0] / sh])
            info = {"method": "phase", "cc": None, "phase_shift": d, "phase_response": resp,
                    "note": f"registration failed ({err}); phase-correlation shift used"}
            m = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]])
            a2 = 2 * a - b  # the neighbour may be the bad slice (blank, out of the field): skip over it
            if a != ref and 0 <= a2 < p and ok.get(a2, False):
                m2, info2, _ = coarse((a2, b))
                if m2 is not None:
                    info2["note"] = f"registered to slice {a2}: registration failed with slice {a}"
                    m, info, used = m2, info2, a2
            if info["method"] != "lk" and resp < _MIN_PHASE_RESPONSE:
                m = np.eye(2, 3)
                info["note"] += (f"; phase correlation inconclusive (response {resp:.3f}), "
                                 "slice taken as registered to its neighbour")
        ok[b] = info["method"] == "lk"
        pair_mats[b] = (used, m)
        pairs[b] = {"slice": b, "neighbour": used, **info}

    def chain(mats):
        comp = np.zeros((p, 2, 3))
        comp[ref] = np.eye(2, 3)
        for _, bb in order:
            used_, mm = mats[bb]
            comp[bb] = _compose(mm, comp[used_])
        return comp

    comp = chain(pair_mats)

    # 2. weights of the fine fit on the reference grid: coverage of every slice, flat regions
    cov = coverage_mask(comp, (sh, sw)).astype(np.uint8)
    if _COVERAGE_MARGIN and min(sh, sw) > 8 * _COVERAGE_MARGIN:
        k_ = 2 * _COVERAGE_MARGIN + 1
        cov = cv2.erode(cov, np.ones((k_, k_), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    wref = cov.astype(np.float32)
    if flat_slope is not None and p >= 3:
        hh, hw = slices[0].phase.shape
        fx, fy = hw / sw, hh / sh
        depth = _depth_index(slices, [_rescale(c_, fx, fy) for c_ in comp], (hh, hw))
        flat = _flat_weight(depth, float(flat_slope), _FLAT_SMOOTH, 1.0 / fx)
        wref *= cv2.resize(flat, (sw, sh), interpolation=cv2.INTER_LINEAR)
    if not wref.any():
        wref = np.ones((sh, sw), np.float32)

    # 3. fine fit of every registered pair on the equalised images, weighted
    var_idx = {"similarity": (2, 3), "scale": (2, None), "euclidean": (None, 2)}.get(model)

    def fine(b):
        a, m = pair_mats[b]
        wa = cv2.warpAffine(wref, comp[a], (sw, sh), flags=cv2.INTER_LINEAR)  # onto slice a's grid
        if float(wa.mean()) < 0.02:
            wa = None
        info = pairs[b]
        check = info["phase_shift"] if (info["phase_response"] or 0) >= _MIN_PHASE_RESPONSE and a == b - np.sign(
            b - ref) else None
        try:
            return _fine_pair(slices[a], slices[b], m, model=model, equalise=equalise, window=_WINDOW,
                              iterations=iterations, robust=robust, weight=wa, check=check,
                              sandwich=var_idx is not None)
        except (cv2.error, ValueError, np.linalg.LinAlgError) as err:
            return None, _short(err)

    todo = [b for _, b in order if pairs[b]["method"] == "lk"]
    variances = {}
    for b, (m, lk) in zip(todo, _pmap(fine, todo, nw)):
        if m is None:
            pairs[b]["note"] = f"fine registration failed ({lk}); coarse estimate kept"
            continue
        pair_mats[b] = (pair_mats[b][0], m)
        pairs[b]["cc"] = lk["cc"]
        cv_ = lk["cov"]
        if var_idx is not None and cv_ is not None:
            variances[b] = tuple(float(cv_[i, i]) if i is not None else 1.0 for i in var_idx)
            if lk.get("sandwich") is not None:
                # the stack fit weighs each pair by the larger of its model-based and its
                # tile-clustered variance: a defocus artefact (a blurred pad, a step edge) that
                # drives a pair's scale is a few tiles disagreeing with the rest, noise is not
                sv = {"similarity": (2, 3), "scale": (2, None), "euclidean": (None, 3)}[model]
                variances[b] = tuple(max(v, float(lk["sandwich"][i, i])) if i is not None else v
                                     for v, i in zip(variances[b], sv))

    failed = []
    for b in [b for _, b in order]:
        if pairs[b]["note"]:
            notes.append(f"slice {b} -> {pairs[b]['neighbour']}: {pairs[b]['note']}")
            failed.append((b, pairs[b]["note"]))
    if failed:
        warnings.warn(_one_line(failed), AlignmentWarning, stacklevel=3)
    fit_notes: list[str] = []
    if scale_degree is not None and model in ("similarity", "scale", "euclidean"):
        pair_mats = _fit_steps(pair_mats, variances, ref, int(scale_degree), centre_w, model, fit_notes)

    composed = chain(pair_mats)
    if state is not None:
        state.update(slices=slices, pair_mats=dict(pair_mats), order=order, weights=wref, reference=ref,
                     composed=composed.copy(), pairs=pairs, workers=nw)
    if (sh, sw) != (h, w):
        for k in range(p):
            if k != ref:
                composed[k] = _rescale(composed[k], w / sw, h / sh)
    composed[ref] = np.eye(2, 3)
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0, 1.0])
    scale = np.array([_scale_of(m) for m in composed])
    shift = np.array([m @ centre - centre[:2] for m in composed])
    al = Alignment(composed, ref, coverage_mask(composed, (h, w)), scale, shift, np.ones(p), model,
                   [pairs[b] for _, b in order], notes, float(sw) / w)
    al.fit = fit_notes[0] if fit_notes else ""
    al.domain = dom
    if brightness is True or (brightness == "auto" and nonneg):
        al.gain = normalise_brightness(images, al, aligned=False, max_size=256)
    return al


STILL_PX = 0.2
"""A stack whose maps move no corner of the reference grid by more than this many pixels is taken
as registered (:func:`align_if_moving`)."""

PROBE_SIZE = 256
"""Working size (px, longer side) of the motion probe of :func:`align_if_moving`."""


def align_if_moving(images, *, still_px: float | None = STILL_PX, probe_size: int = PROBE_SIZE,
                    max_size: int = 512, report: dict | None = None, **kwargs) -> tuple[Alignment | None, float]:
    """Align a stack only where it moves: a cheap registration and a motion test first, the full
    registration if needed.

    The stack is registered at ``probe_size`` px (:func:`estimate_alignment`, about a quarter of
    the work at 512 px).  It is taken as registered, and ``(None, motion)`` returned so that
    nothing is resampled, when no slice's map moves a corner of the reference grid by more than
    ``still_px`` (:attr:`Alignment.motion_px`, full-resolution pixels) *or* when the motion the
    probe fitted is not distinguishable from defocus change: :func:`hdrsff._motion.motion_test`
    compares each slice's composed motion with its uncertainty from the spatial consistency of the
    pair fits (tiles as clusters) and their agreement across two bands.  Otherwise the stack is
    registered at ``max_size`` and ``(alignment, motion)`` returned.

    Why the test: defocus changes what a blurred pad, a height step or a bevel highlight looks
    like, and registration reads that as motion: the probe alone read 1.4-8.4 px on
    independent_sim's still scenes (all resampled, chip's depth RMSE 0.763 -> 1.110 z-steps).  With
    the test none of those, nor the simulator's still specimens (seeds 0-2), nor the WLSR stacks is
    resampled; the drifting scenes and a 0.6 px drift still are (figures in :data:`hdrsff._motion.Z_MOVING`).

    Why a tolerance of 0.2 px: on the simulator (512 x 384, 14 slices, HDR, seed 0, supersample 2)
    leaving a drift of 0.25 px at the extreme slices uncorrected changes the depth RMSE by
    -0.1 % (screw) and +1.7 % (dome), 0.5 px by +0.9 % / +9.4 %, 1 px by +10 % / +30 %
    (``benchmarks/align_accuracy.py --still``).

    Parameters
    ----------
    images, kwargs
        As :func:`estimate_alignment` (``linear=`` the radiance for HDR input).
    still_px : float or None
        Motion tolerance in pixels of the full-resolution grid; None: always align at
        ``max_size`` (no test).
    probe_size, max_size : int
        Working sizes of the probe and of the alignment.
    report : dict, optional
        Receives ``reason`` (one line: why the stack was or was not resampled), and ``z``,
        ``sigma_px``, ``slice`` of the test.
    """
    from ._motion import motion_test

    report = {} if report is None else report
    if still_px is None:
        al = estimate_alignment(images, max_size=max_size, **kwargs)
        report["reason"] = "aligned: always (no still test)"
        return al, al.motion_px
    first = np.asarray(images[0])
    longer = max(first.shape[:2])
    size = min(probe_size, max_size)
    full = size >= min(longer, max_size)  # the probe is the full alignment
    state: dict = {}
    with warnings.catch_warnings():  # the probe's fallbacks are reported by the full alignment, if any
        warnings.simplefilter("ignore", AlignmentWarning)
        probe = estimate_alignment(images, max_size=max_size if full else size, state=state, **kwargs)
    motion = probe.motion_px
    test = motion_test(state, probe.working_scale, still_px) if motion > still_px else {
        "moving": False, "reason": f"still: fitted motion {motion:.2f} px is within the tolerance {still_px:g} px"}
    report.update({k: v for k, v in test.items() if k in ("reason", "z", "sigma_px", "slice")})
    if not test["moving"]:
        return None, motion
    if full:
        failed = [(p_["slice"], p_["note"]) for p_ in probe.pairs if p_["note"]]
        if failed:
            warnings.warn(_one_line(failed), AlignmentWarning, stacklevel=2)
        return probe, motion
    al = estimate_alignment(images, max_size=max_size, **kwargs)
    return al, al.motion_px


class PairRegistrar:
    """Chained registration of slices that arrive one at a time (:mod:`hdrsff.stream`).

    :meth:`push` registers each slice to the previous one -- the pair step of
    :func:`estimate_alignment` (phase correlation, then the blur-equalised Gauss-Newton fit at
    the working size of at most ``max_size`` px) -- keeping the prepared previous slice, so every
    slice is prepared once.  No flat-region weights and no stack-wide fit of the magnification
    (they need the whole stack).  ``linear`` images: linear light (radiance).
    """

    def __init__(self, *, model: str = "similarity", max_size: int = 512, equalise: bool = True,
                 iterations: int = 10, max_blur: float = 3.0, robust: float = 2.0, still_px: float | None = None):
        if model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, not {model!r}")
        self.model, self.max_size, self.equalise = model, int(max_size), bool(equalise)
        # still_px: test the chain for motion as it grows (hdrsff._motion.ChainTest); :attr:`moving`
        # says whether the stack has been found moving (always True without the test)
        self.still_px = None if still_px is None else float(still_px)
        self.test = None
        self.count = 0
        self.iterations, self.robust = int(iterations), float(robust)
        self.opts = _slice_options(max_blur if equalise else 0.0)
        if not equalise:
            self.opts["ladder_levels"] = 0
        self.prev = None
        self.norm = None
        self.shape = None

    def push(self, linear):
        """Register ``linear`` (H, W[, 3]) to the previous slice: ``(M, info)`` with ``M`` the map from
        the previous slice's pixel grid to this one's (full resolution), or ``(None, None)`` for the
        first slice."""
        g = _grey(linear)
        if self.shape is None:
            self.shape = g.shape
        elif g.shape != self.shape:
            raise ValueError(f"slice of shape {g.shape}, expected {self.shape}")
        h, w = g.shape
        f = min(1.0, float(self.max_size) / max(h, w))
        lin = _resize(np.maximum(g, 0), f)
        if self.norm is None:
            self.norm = float(np.mean(lin)) or 1.0
        cur = _prepare(lin / np.float32(self.norm), **self.opts)
        prev, self.prev = self.prev, cur
        if prev is None:
            return None, None
        sh, sw = cur.rep.shape
        try:
            m, info = _coarse_pair(prev, cur, model=self.model)
            check = info["phase_shift"] if (info.get("phase_response") or 0) >= _MIN_PHASE_RESPONSE else None
            m, lk = _fine_pair(prev, cur, m, model=self.model, equalise=self.equalise, window=_WINDOW,
                               iterations=self.iterations, robust=self.robust, check=check)
            info["cc"] = lk["cc"]
        except (cv2.error, ValueError, np.linalg.LinAlgError) as err:
            d, resp = _phase_shift(prev.phase, cur.phase)
            d = d / np.array([prev.phase.shape[1] / sw, prev.phase.shape[0] / sh])
            info = {"method": "phase", "cc": None, "phase_shift": d, "phase_response": resp,
                    "note": f"registration failed ({_short(err)}); phase-correlation shift used"}
            m = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]])
            if resp < _MIN_PHASE_RESPONSE:
                m = np.eye(2, 3)
                info["note"] += f"; phase correlation inconclusive (response {resp:.3f}), identity used"
        self.count += 1
        if self.still_px is not None:
            from ._motion import ChainTest

            if self.test is None:
                self.test = ChainTest(sw / w, self.still_px)
            info["moving"] = self.test.push(prev, cur, m, self.count)
        if (sh, sw) != (h, w):
            m = _rescale(m, w / sw, h / sh)
        return np.asarray(m, np.float64), info

    @property
    def moving(self) -> bool:
        """Whether the slices pushed so far move (True when no test was asked for)."""
        return self.test.moving if self.test is not None else self.still_px is None

    @property
    def reason(self) -> str | None:
        """Why the stack is taken as moving or still (None without the test)."""
        return None if self.test is None else self.test.reason


def register_pair(template, moving, *, model: str = "similarity", equalise: bool = True, iterations: int = 10,
                  domain: str = "auto", max_blur: float = 3.0, robust: float = 2.0):
    """Affine map from ``template``'s pixel grid to ``moving``'s: ``moving(M x) ~ template(x)``.

    The pair step of :func:`estimate_alignment` on two images (no depth weighting, no fit over a
    stack): phase correlation, Gauss-Newton at half size, blur equalisation in linear light,
    Gauss-Newton at full size (see the module notes).

    Parameters
    ----------
    template, moving : (H, W) arrays
        Two grey images of the same size, in the same ``domain`` (see :func:`estimate_alignment`).
    model : {"translation", "euclidean", "scale", "similarity", "affine"}
    equalise, iterations, domain, max_blur, robust :
        As :func:`estimate_alignment`.

    Returns
    -------
    matrix : float64 (2, 3)
    info : dict
        ``method`` ("lk" or "phase"), ``cc`` (correlation of the registration images after the
        fit; None after a fallback), ``phase_shift`` (x, y), ``phase_response``, ``note`` (why it
        fell back).
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, not {model!r}")
    ta, tb = _grey(template), _grey(moving)
    if ta.shape != tb.shape:
        raise ValueError(f"template {ta.shape} and moving {tb.shape} must have the same shape")
    dom = _domain_of([ta, tb]) if domain == "auto" else domain
    la, lb = _to_linear(ta, dom), _to_linear(tb, dom)
    norm = float(la.mean()) or 1.0
    opts = _slice_options(max_blur if equalise else 0.0)
    sa = _prepare(la / np.float32(norm), **opts)
    sb = _prepare(lb / np.float32(norm), **opts)
    try:
        m, info = _coarse_pair(sa, sb, model=model)
        m, lk = _fine_pair(sa, sb, m, model=model, equalise=equalise, window=_WINDOW, iterations=iterations,
                           robust=robust)
        info["cc"] = lk["cc"]
    except (cv2.error, ValueError, np.linalg.LinAlgError) as err:
        d, resp = _phase_shift(sa.phase, sb.phase)
        d = d / np.array([sa.phase.shape[1] / ta.shape[1], sa.phase.shape[0] / ta.shape[0]])
        info = {"method": "phase", "cc": None, "phase_shift": d, "phase_response": resp,
                "note": f"registration failed ({_short(err)}); phase-correlation shift used"}
        m = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]])
    return np.asarray(m, np.float64), info


# ----------------------------------------------------------------------------------------------
# coverage, warping


def coverage_mask(matrices, shape, source_shape=None) -> np.ndarray:
    """Reference-grid pixels whose mapped position lies inside every slice (bool ``(H, W)``).

    A pixel is covered by slice ``k`` when ``M_k(x, y)`` falls within ``[0, W_k - 1] x
    [0, H_k - 1]``: bilinear interpolation then reads only pixels of the slice, never the
    border extrapolation.
    """
    h, w = (int(v) for v in shape)
    sh, sw = (h, w) if source_shape is None else (int(v) for v in source_shape)
    # each constraint lo <= a x + (b y + c) <= hi is, along row y, an interval of x: intersect the
    # intervals of every slice row by row, then compare the columns once
    y = np.arange(h, dtype=np.float64)
    tol = 1e-6
    x_lo, x_hi = np.zeros(h), np.full(h, w - 1.0)
    empty = np.zeros(h, bool)
    for m in np.asarray(matrices, np.float64).reshape(-1, 2, 3):
        if (h, w) == (sh, sw) and np.array_equal(m, np.eye(2, 3)):
            continue  # the identity covers every pixel
        for row, hi in ((m[0], sw - 1), (m[1], sh - 1)):
            a, c = row[0], row[1] * y + row[2]
            if a == 0:
                empty |= (c < -tol) | (c > hi + tol)
                continue
            x0, x1 = (-tol - c) / a, (hi + tol - c) / a
            if a < 0:
                x0, x1 = x1, x0
            np.maximum(x_lo, x0, out=x_lo)
            np.minimum(x_hi, x1, out=x_hi)
    x = np.arange(w, dtype=np.float64)[None, :]
    out = (x >= x_lo[:, None]) & (x <= x_hi[:, None])
    out[empty] = False
    return out


def warp_slice(image, matrix, shape=None, *, border=cv2.BORDER_REFLECT, interpolation=cv2.INTER_LANCZOS4,
               border_value=0.0, clip: bool = True) -> np.ndarray:
    """Resample one image onto the reference grid: ``out(x) = image(M x)``.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
        uint8, uint16, float32 or float64 (kept; other dtypes become float32).
    matrix : (2, 3) array
        Map from reference-grid to image pixel coordinates (``Alignment.matrices[k]``).
    shape : (H, W), optional
        Reference grid size; default the image's own.
    border : int
        OpenCV border mode for positions outside the image (reflect by default;
        ``cv2.BORDER_CONSTANT`` fills ``border_value``).
    interpolation : int
        ``cv2.INTER_LANCZOS4`` (default), ``INTER_CUBIC``, ``INTER_LINEAR``, ``INTER_NEAREST``.
        Deliberately not bilinear: its smoothing depends on the sub-pixel phase of the shift,
        so it changes the focus measure from slice to slice.  Measured (SML, 9 slices,
        128 x 128 px, drift <= 10 px): depth RMSE x4 to x6 that of the undrifted stack with
        ``INTER_LINEAR``, even with the true transforms; within 3 to 11 % with
        ``INTER_LANCZOS4`` (and ``INTER_CUBIC``, 6 to 14 %).
    clip : bool
        Clip the result to the image's own range (Lanczos and cubic kernels overshoot; a
        radiance must not turn negative).
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise ValueError(f"warp_slice expects (H, W) or (H, W, C), got shape {img.shape}")
    if img.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        img = img.astype(np.float32)
    h, w = img.shape[:2] if shape is None else (int(shape[0]), int(shape[1]))
    m = np.asarray(matrix, np.float64)[:2]
    flags = int(interpolation) | cv2.WARP_INVERSE_MAP
    if img.ndim == 3 and img.shape[2] > 4:
        return np.stack([warp_slice(img[..., c], m, (h, w), border=border, interpolation=interpolation,
                                    border_value=border_value) for c in range(img.shape[2])], axis=-1)
    out = cv2.warpAffine(np.ascontiguousarray(img), m, (w, h), flags=flags, borderMode=int(border),
                         borderValue=(border_value,) * 4)
    if img.ndim == 3 and out.ndim == 2:  # one channel: OpenCV drops the axis
        out = out[..., None]
    if clip and np.issubdtype(out.dtype, np.floating) and int(interpolation) in (cv2.INTER_CUBIC, cv2.INTER_LANCZOS4):
        lo, hi = float(img.min()), float(img.max())
        if border == cv2.BORDER_CONSTANT:
            lo, hi = min(lo, border_value), max(hi, border_value)
        np.clip(out, lo, hi, out=out)
    return out


def unwarp_slice(image, matrix, shape=None, *, border=cv2.BORDER_REFLECT,
                 interpolation=cv2.INTER_LINEAR) -> np.ndarray:
    """The inverse of :func:`warp_slice`: an image on the reference grid onto slice ``k``'s own
    grid, ``out(y) = image(M^-1 y)``.

    Used for smooth layers (the z-smoothing correction of FS-LTMO's base,
    :func:`hdrsff.tonemap.local.fs_ltmo_decompose`), so bilinear by default.  ``shape`` is the
    slice's size (default the image's own).
    """
    img = np.ascontiguousarray(np.asarray(image, dtype=np.float32))
    h, w = img.shape[:2] if shape is None else (int(shape[0]), int(shape[1]))
    m = np.asarray(matrix, np.float64)[:2]
    if np.allclose(m, np.eye(2, 3), atol=1e-12, rtol=0) and img.shape[:2] == (h, w):
        return img
    return cv2.warpAffine(img, m, (w, h), flags=int(interpolation), borderMode=int(border))


def warp_volume(volume, alignment: "Alignment") -> np.ndarray:
    """A focus volume measured on every slice's own grid, resampled onto the reference grid.

    Measuring focus before resampling is the point: a focus measure aggregated over its window
    is smooth, so bilinear resampling of it is harmless, whereas resampling the *images* at a
    sub-pixel phase low-passes their texture by an amount that depends on the phase, which SFF
    reads as defocus.  Measured on the simulator (dome, 512 x 384, 14 slices, noise-free, every
    slice shifted by half a pixel, true maps): depth RMSE x2.03 that of the unshifted stack when
    the images are warped (Lanczos-4) before the focus measure, x0.99 when the focus volume is.
    Values stay >= 0 (bilinear of non-negative values).
    """
    vol = np.asarray(volume, dtype=np.float32)
    if len(vol) != alignment.n_slices:
        raise ValueError(f"volume has {len(vol)} slices, the alignment {alignment.n_slices}")
    out = np.empty((len(vol),) + tuple(alignment.shape), np.float32)
    for k in range(len(vol)):
        out[k] = warp_slice(vol[k], alignment.matrices[k], alignment.shape, interpolation=cv2.INTER_LINEAR,
                            clip=False)
    return out


def apply_alignment(stack, alignment: Alignment, *, interpolation=cv2.INTER_LANCZOS4, border=cv2.BORDER_REFLECT,
                    gain: bool = False, clip: bool = True) -> np.ndarray:
    """Warp every slice of ``stack`` onto the reference grid.

    Parameters
    ----------
    stack : (P, H, W) or (P, H, W, C) array, or a sequence of P such images
        The slices (any grey/colour representation: the transforms are geometric).  For an
        exposure bracket, warp each frame of slice ``k`` with ``alignment.matrices[k]``
        (:func:`warp_slice`): a bracket shares one transform.
    alignment : Alignment
    interpolation, border, clip :
        As :func:`warp_slice` (Lanczos by default, see there).
    gain : bool
        Multiply slice ``k`` by ``alignment.gain[k]`` (float output).

    Returns
    -------
    ndarray (P, H_ref, W_ref[, C]); the reference slice is copied unchanged.
    """
    p = len(stack)
    if p != alignment.n_slices:
        raise ValueError(f"stack has {p} slices, the alignment {alignment.n_slices}")
    shape = alignment.shape
    first = np.asarray(stack[0])
    out_dtype = np.float32 if gain and not np.issubdtype(first.dtype, np.floating) else first.dtype
    if out_dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        out_dtype = np.float32
    out = np.empty((p,) + tuple(shape) + first.shape[2:], out_dtype)
    for k in range(p):
        img = np.asarray(stack[k])
        m = alignment.matrices[k]
        if np.allclose(m, np.eye(2, 3), atol=1e-12, rtol=0) and img.shape[:2] == tuple(shape):
            wk = img
        else:
            wk = warp_slice(img, m, shape, border=border, interpolation=interpolation, clip=clip)
        if gain:
            wk = wk.astype(np.float32) * np.float32(alignment.gain[k])
        out[k] = wk
    return out


# ----------------------------------------------------------------------------------------------
# brightness


def normalise_brightness(images, alignment: Alignment | None = None, *, aligned: bool = True,
                         sigma: float | None = None, max_size: int = 512) -> np.ndarray:
    """Least-squares brightness gain of every slice relative to the reference slice.

    ``gain[k] = sum(L_k L_ref) / sum(L_k^2)`` over the covered pixels, where ``L`` is the slice
    low-passed by a Gaussian of ``sigma`` pixels (default 2 % of the longer side, after
    downsampling to ``max_size``): the low-pass makes the fit blind to the defocus, which
    changes the detail but not the local mean.  The masked blur is a normalised convolution,
    so uncovered pixels do not leak in.  (focus-stack matches exposure by least squares on
    sampled pixels, ``hdr.md`` 4.2; this is that fit on low-passed images.)

    Parameters
    ----------
    images : (P, H, W) or (P, H, W, C) array or sequence
        Non-negative intensities (linear or tone-mapped, not log: a gain is multiplicative).
    alignment : Alignment, optional
        Gives the reference index and the coverage; without it the middle slice and all pixels.
    aligned : bool
        ``images`` are already on the reference grid (:func:`apply_alignment`); if False they
        are warped first (at the reduced size).
    sigma : float, optional
        Low-pass width in pixels of the reduced image.
    max_size : int
        The fit runs on images downsampled to at most this many pixels along the longer side.

    Returns
    -------
    float64 (P,), 1 for the reference slice (and for a slice with no signal).
    """
    p = len(images)
    ref = p // 2 if alignment is None else int(alignment.reference)
    first = np.asarray(images[0])
    h, w = first.shape[:2]
    f = min(1.0, float(max_size) / max(h, w))
    if alignment is None:
        cov = np.ones((h, w), bool)
    else:
        cov = alignment.coverage
        if cov.shape != (h, w) and aligned:
            raise ValueError(f"images {first.shape[:2]} do not match the alignment grid {cov.shape}")
    covf = _resize(cov.astype(np.float32), f)
    sig = float(sigma) if sigma is not None else 0.02 * max(covf.shape)
    sig = max(sig, 0.5)
    mask = (covf > 0.999).astype(np.float32)
    mblur = cv2.GaussianBlur(mask, (0, 0), sig)
    inside = (mblur > 0.5) & (mask > 0)

    def low(k):
        img = np.asarray(images[k])
        if not aligned and alignment is not None:
            img = warp_slice(img, alignment.matrices[k], alignment.shape)
        g = _resize(np.asarray(img, np.float32) if np.issubdtype(img.dtype, np.floating)
                    else img.astype(np.float32) / np.float32(np.iinfo(img.dtype).max), f)
        if g.ndim == 2:
            g = g[..., None]
        out = np.empty(g.shape, np.float32)
        norm = np.maximum(mblur, np.float32(1e-6))
        for c in range(g.shape[2]):
            out[..., c] = cv2.GaussianBlur(np.ascontiguousarray(g[..., c]) * mask, (0, 0), sig) / norm
        return out[inside].astype(np.float64)

    lref = low(ref)
    gains = np.ones(p)
    if not inside.any():
        return gains
    for k in range(p):
        if k == ref:
            continue
        lk = low(k)
        den = float((lk * lk).sum())
        if den > 0:
            g = float((lk * lref).sum()) / den
            if math.isfinite(g) and g > 0:
                gains[k] = g
    return gains
