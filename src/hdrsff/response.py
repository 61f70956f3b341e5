"""Camera response recovery from exposure brackets.

The camera maps the exposure ``X = E * t`` of a pixel (radiance ``E``, exposure time ``t`` in seconds)
to an 8-bit value ``Z = f(X)``.  This module recovers the inverse response

    g(z) = ln f^-1(z),   z = 0..255,

up to one global scale per channel, from differently exposed images of a static scene.  Three methods
(``shared/spec/hdr.md`` section 1):

* :func:`calibrate_debevec` -- Debevec & Malik 1997 (SIGGRAPH), "Recovering high dynamic range
  radiance maps from photographs": sparse weighted least squares on ``g(Z_ij) = ln E_i + ln t_j`` with a
  second-difference smoothness prior (spec 1.1, recommendations 1.8);
* :func:`calibrate_robertson` -- Robertson, Borman & Stevenson 1999/2003: alternating estimation of the
  irradiances and of ``I(m) = f^-1(m)`` (spec 1.2);
* :func:`calibrate_mitsunaga` -- Mitsunaga & Nayar 1999 (CVPR), "Radiometric self calibration": a
  polynomial inverse response fitted to ratios of consecutive exposures (spec 1.3).

A bracket may be given for several focal slices: samples are drawn from all of them, which widens the
set of radiances a bracket sees.  All methods return a :class:`Response`, normalised so that
``g(128) = 0`` in every channel (as OpenCV's ``response[128] = 1``): a neutral mid-grey value maps to
the same relative exposure in each channel, which is the per-channel grey balance of spec 1.8.
The curve is made strictly increasing (:func:`enforce_monotone`).

The saved form is the response CSV of ``shared/spec/formats.md`` ("Camera response"):
``value,exposure`` (grey) or ``value,exposure_r,exposure_g,exposure_b`` with ``exposure = exp(g)``.
"""
from __future__ import annotations

import csv
import io
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError

__all__ = [
    "Response",
    "hat_weights",
    "robertson_weights",
    "enforce_monotone",
    "select_samples",
    "calibrate_debevec",
    "calibrate_robertson",
    "calibrate_mitsunaga",
    "calibrate",
    "METHODS",
]

N_VALUES = 256
MID = 128
_CHANNEL_NAMES = ("r", "g", "b")


# --------------------------------------------------------------------------------------------------
# The response curve
# --------------------------------------------------------------------------------------------------
@dataclass
class Response:
    """An inverse camera response ``g(z) = ln(relative exposure E*t producing value z)``.

    Attributes
    ----------
    log_exposure : ndarray, float64, shape (256, C)
        ``g(z)`` per channel (C = 1 grey, C = 3 RGB in that order); increasing in ``z``; any global
        offset per channel (the methods here fix ``g(128) = 0``).
    method : str
        How the curve was obtained ("debevec", "robertson", "mitsunaga", "csv", ...).
    """

    log_exposure: np.ndarray
    method: str = "unknown"

    def __post_init__(self):
        g = np.asarray(self.log_exposure, dtype=np.float64)
        if g.ndim == 1:
            g = g[:, None]
        if g.ndim != 2 or g.shape[0] != N_VALUES or g.shape[1] not in (1, 3):
            raise ValueError(f"log_exposure must have shape (256, 1) or (256, 3), got {g.shape}")
        if not np.all(np.isfinite(g)):
            raise ValueError("log_exposure must be finite")
        self.log_exposure = g

    @property
    def channels(self) -> int:
        return self.log_exposure.shape[1]

    def lut(self) -> np.ndarray:
        """(256, C) float32 lookup table of relative exposures ``exp(g(z))``."""
        return np.exp(self.log_exposure).astype(np.float32)

    def exposure(self, values) -> np.ndarray:
        """Relative exposure ``exp(g(values))`` for 8-bit values, float32, same shape as ``values``.

        For a colour curve ``values`` must end in a channel axis of length 3 (each channel uses its own
        curve); a grey curve applies to any shape.
        """
        v = np.asarray(values)
        if v.dtype != np.uint8:
            if not np.issubdtype(v.dtype, np.integer) or (v.size and (v.min() < 0 or v.max() > 255)):
                raise ValueError("values must be 8-bit integers (0..255)")
            v = v.astype(np.intp)
        lut = self.lut()
        if self.channels == 1:
            return lut[:, 0][v]
        if v.ndim == 0 or v.shape[-1] != 3:
            raise ValueError(f"a colour response needs values with a last axis of 3, got shape {v.shape}")
        return lut[v, np.arange(3)]

    # -- CSV (formats.md "Camera response") -----------------------------------------------------
    def _header(self):
        if self.channels == 1:
            return ["value", "exposure"]
        return ["value"] + [f"exposure_{c}" for c in _CHANNEL_NAMES]

    def to_csv(self, path) -> None:
        """Write the curve as ``value,exposure`` (or ``value,exposure_r,exposure_g,exposure_b``).

        One row per value 0..255; ``exposure = exp(g)`` printed with 10 significant digits.  The file is
        written to a temporary file in the same folder and moved into place with ``os.replace``, so a
        reader never sees a half-written curve.
        """
        path = Path(path)
        e = np.exp(self.log_exposure)
        buf = io.StringIO()
        buf.write(",".join(self._header()) + "\n")
        for z in range(N_VALUES):
            buf.write(str(z) + "," + ",".join(f"{x:.10g}" for x in e[z]) + "\n")
        folder = path.parent if str(path.parent) else Path(".")
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
        try:
            with os.fdopen(fd, "w", newline="") as fh:
                fh.write(buf.getvalue())
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise

    @classmethod
    def from_csv(cls, path) -> "Response":
        """Read a response CSV (formats.md).  Rows are numbered as file lines (header = row 1).

        Raises :class:`hdrsff.errors.InputError` naming the file (and row) for: an unreadable file, a
        missing header or column, a non-numeric, non-finite or non-positive exposure, a value that is not
        an integer 0..255 or appears twice, a number of rows other than 256, or an exposure that
        decreases with value.  Extra columns are ignored.
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8-sig")
        except OSError as exc:
            raise InputError(path, "no such response file" if not path.exists()
                             else f"cannot read the response file ({exc.strerror or exc})") from None
        except UnicodeDecodeError:
            raise InputError(path, "not a response CSV (not text)") from None
        rows = [(i + 1, r) for i, r in enumerate(csv.reader(io.StringIO(text)))]
        rows = [(n, [c.strip() for c in r]) for n, r in rows if any(c.strip() for c in r)]
        if not rows:
            raise InputError(path, "empty response file (expected a header value,exposure)")
        hrow, header = rows[0]
        cols = [h.lower() for h in header]
        if "value" not in cols:
            raise InputError(path, "missing column 'value' (header must be value,exposure or "
                             "value,exposure_r,exposure_g,exposure_b)", hrow)
        if "exposure" in cols:
            names = ["exposure"]
        elif any(c.startswith("exposure_") for c in cols):
            names = [f"exposure_{c}" for c in _CHANNEL_NAMES]
            missing = [n for n in names if n not in cols]
            if missing:
                raise InputError(path, f"missing column '{missing[0]}' (a colour curve needs "
                                 "exposure_r,exposure_g,exposure_b)", hrow)
        else:
            raise InputError(path, "missing column 'exposure' (header must be value,exposure or "
                             "value,exposure_r,exposure_g,exposure_b)", hrow)
        iv = cols.index("value")
        ie = [cols.index(n) for n in names]
        data = rows[1:]
        if len(data) != N_VALUES:
            raise InputError(path, f"has {len(data)} data rows, expected {N_VALUES} (one per value 0..255)")
        out = np.empty((N_VALUES, len(names)), dtype=np.float64)
        seen = np.zeros(N_VALUES, dtype=bool)
        line_of = np.zeros(N_VALUES, dtype=int)
        for n, r in data:
            if len(r) <= max([iv] + ie):
                raise InputError(path, f"row has {len(r)} fields, expected {len(header)}", n)
            try:
                zf = float(r[iv])
            except ValueError:
                raise InputError(path, f"value '{r[iv]}' is not a number", n) from None
            if not (math.isfinite(zf) and zf == int(zf) and 0 <= zf <= 255):
                raise InputError(path, f"value '{r[iv]}' is not an integer 0..255", n)
            z = int(zf)
            if seen[z]:
                raise InputError(path, f"value {z} appears twice", n)
            seen[z] = True
            line_of[z] = n
            for k, (name, j) in enumerate(zip(names, ie)):
                try:
                    x = float(r[j])
                except ValueError:
                    raise InputError(path, f"{name} '{r[j]}' is not a number", n) from None
                if not math.isfinite(x) or x <= 0:
                    raise InputError(path, f"{name} {r[j]} must be finite and > 0", n)
                out[z, k] = x
        bad = np.nonzero(np.diff(out, axis=0) < 0)
        if bad[0].size:
            z, k = int(bad[0][0]), int(bad[1][0])
            raise InputError(path, f"{names[k]} decreases from value {z} to {z + 1} "
                             "(the exposure must increase with value)", int(line_of[z + 1]))
        return cls(np.log(out), method="csv")

    # -- plot -----------------------------------------------------------------------------------
    def plot(self, path, reference=None, *, title=None, label=None, reference_label=None,
             observed=None) -> None:
        """Save a PNG of ``log2 exposure`` against value (Agg backend, no global pyplot state).

        ``reference`` (another :class:`Response`) is drawn dashed on the same axes, shifted so that its
        mean over values 16..239 matches this curve's (the scale of a response is arbitrary).
        ``observed=(lo, hi)`` shades the values outside ``lo..hi`` (extrapolated, not measured) and fits
        the vertical axis to the observed part.
        """
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=(6.4, 4.4), dpi=110)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        z = np.arange(N_VALUES)
        colours = ["k"] if self.channels == 1 else ["tab:red", "tab:green", "tab:blue"]
        g2 = self.log_exposure / np.log(2.0)
        for c in range(self.channels):
            name = "" if self.channels == 1 else f" {_CHANNEL_NAMES[c]}"
            ax.plot(z, g2[:, c], color=colours[c], lw=1.6, label=f"{label or self.method}{name}")
        if reference is not None:
            r2 = reference.log_exposure / np.log(2.0)
            sl = slice(16, 240)
            for c in range(reference.channels):
                cc = min(c, self.channels - 1)
                shift = g2[sl, cc].mean() - r2[sl, c].mean()
                name = "" if reference.channels == 1 else f" {_CHANNEL_NAMES[c]}"
                col = colours[min(c, len(colours) - 1)] if reference.channels == self.channels else "0.4"
                ax.plot(z, r2[:, c] + shift, ls="--", color=col, lw=1.2, alpha=0.8,
                        label=f"{reference_label or reference.method}{name}")
        if observed is not None:
            lo, hi = int(observed[0]), int(observed[1])
            ax.axvspan(0, lo, color="0.85", alpha=0.6, lw=0)
            ax.axvspan(hi, 255, color="0.85", alpha=0.6, lw=0)
            part = g2[lo:hi + 1]
            ax.set_ylim(part.min() - 1.0, part.max() + 1.0)
        ax.set_xlabel("pixel value z")
        ax.set_ylabel("log2 relative exposure  g(z)/ln 2")
        ax.set_xlim(0, 255)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
        ax.set_title(title or f"camera response ({self.method})")
        fig.tight_layout()
        fig.savefig(str(path), format="png")


# --------------------------------------------------------------------------------------------------
# Weights and helpers
# --------------------------------------------------------------------------------------------------
def hat_weights(n: int = N_VALUES) -> np.ndarray:
    """Debevec's triangle weight ``w(z) = z - Zmin`` below the middle, ``Zmax - z`` above (float64).

    Zero at both ends (``w(0) = w(255) = 0``), unlike OpenCV's ``triangleWeights`` before PR #27270
    (issue #24966, spec 1.7), so clipped values carry no weight.
    """
    z = np.arange(n, dtype=np.float64)
    return np.where(z <= (n - 1) / 2.0, z, (n - 1) - z)


def robertson_weights(n: int = N_VALUES) -> np.ndarray:
    """Robertson's Gaussian bump ``(exp(-16 (x - 1/2)^2) - e^-4) / (1 - e^-4)``, ``x = z/(n-1)``
    (spec 1.2; the same curve as OpenCV ``RobertsonWeights``): 0 at both ends, 1 in the middle."""
    x = np.arange(n, dtype=np.float64) / (n - 1)
    return (np.exp(-16.0 * (x - 0.5) ** 2) - math.exp(-4.0)) / (1.0 - math.exp(-4.0))


def enforce_monotone(g: np.ndarray, eps: float = 1e-6, anchor: int = MID) -> np.ndarray:
    """Make each column of ``g`` strictly increasing (steps >= ``eps``), keeping ``g(anchor)``.

    Above ``anchor`` a running maximum raises values that dip; below it a running minimum taken
    downwards lowers values that overshoot.  The well-determined middle of the curve is kept and the
    poorly constrained ends give way, instead of one end value dragging the whole curve.
    """
    g = np.asarray(g, dtype=np.float64)
    one = g.ndim == 1
    g = g[:, None] if one else g
    z = np.arange(g.shape[0], dtype=np.float64)[:, None]
    v = g - eps * z  # strictly increasing g  <=>  non-decreasing v
    out = np.empty_like(v)
    out[anchor:] = np.maximum.accumulate(v[anchor:], axis=0)
    out[: anchor + 1] = np.minimum.accumulate(v[: anchor + 1][::-1], axis=0)[::-1]
    out = out + eps * z
    return out[:, 0] if one else out


def _as_stacks(stacks, exposures_s, *, need_uint8=True):
    """Normalise the input to a list of (Q,H,W,C) arrays and a (S,Q) float64 array of times."""
    if isinstance(stacks, np.ndarray):
        if stacks.ndim == 3 or (stacks.ndim == 4 and stacks.shape[-1] in (1, 3)):
            stacks = [stacks]
        else:
            raise ValueError("pass a list of (Q,H,W) or (Q,H,W,3) brackets, one per slice")
    out = []
    for k, s in enumerate(stacks):
        a = np.asarray(s)
        if a.ndim == 3:
            a = a[..., None]
        if a.ndim != 4 or a.shape[-1] not in (1, 3):
            raise ValueError(f"slice {k}: expected (Q,H,W) or (Q,H,W,3), got shape {a.shape}")
        if need_uint8 and a.dtype != np.uint8:
            raise ValueError(f"slice {k}: response calibration needs 8-bit images, got {a.dtype}")
        out.append(a)
    if not out:
        raise ValueError("no slices given")
    q, c = out[0].shape[0], out[0].shape[-1]
    for k, a in enumerate(out):
        if a.shape[0] != q or a.shape[-1] != c:
            raise ValueError(f"slice {k}: {a.shape[0]} exposures x {a.shape[-1]} channels, "
                             f"slice 0 has {q} x {c}")
    t = np.asarray(exposures_s, dtype=np.float64)
    if t.ndim == 1:
        t = np.broadcast_to(t, (len(out), t.shape[0]))
    if t.shape != (len(out), q):
        raise ValueError(f"exposures_s must have shape ({q},) or ({len(out)}, {q}), got {np.shape(exposures_s)}")
    if not np.all(np.isfinite(t)) or np.any(t <= 0):
        raise ValueError("exposure times must be finite and > 0 (seconds)")
    if q < 2:
        raise ValueError("a response needs at least 2 exposures")
    return out, np.ascontiguousarray(t)


def _as_masks(mask, stacks):
    if mask is None:
        return [None] * len(stacks)
    if isinstance(mask, np.ndarray) and mask.ndim == 2:
        mask = [mask] * len(stacks)
    mask = [None if m is None else np.asarray(m, dtype=bool) for m in mask]
    if len(mask) != len(stacks):
        raise ValueError("mask: one (H,W) boolean array per slice")
    for k, (m, s) in enumerate(zip(mask, stacks)):
        if m is not None and m.shape != s.shape[1:3]:
            raise ValueError(f"mask {k}: shape {m.shape} does not match the images {s.shape[1:3]}")
    return mask


def _usable(a, lo=0, hi=255):
    """(H,W) bool: every channel is strictly inside (lo, hi) in at least 2 exposures.

    ``a`` is (Q,H,W,C) uint8; the counts are summed over the contiguous exposure axis
    (``(a - lo - 1) mod 256 < hi - lo - 1`` is ``lo < a < hi``), then the channels combined."""
    q = a.shape[0]
    inside = (a.reshape(q, -1) - np.uint8(lo + 1)) < np.uint8(hi - lo - 1)
    cnt = np.add.reduce(inside, axis=0, dtype=np.uint8).reshape(a.shape[1:]) >= 2
    out = cnt[..., 0].copy()
    for ch in range(1, cnt.shape[-1]):
        out &= cnt[..., ch]
    return out


def _bracket_sum(a) -> np.ndarray:
    """(H,W) integer ``sum_j sum_c a[j, :, :, c]`` of a (Q,H,W,C) uint8 bracket (uint16 when Q*C <= 257)."""
    q = a.shape[0]
    if q * a.shape[-1] > 257:  # the uint16 sum could overflow
        return a.sum(axis=(0, 3), dtype=np.uint32)
    s = np.add.reduce(a.reshape(q, -1), axis=0, dtype=np.uint16).reshape(a.shape[1:])
    if s.shape[-1] == 1:
        return s[..., 0]
    return cv2.transform(s, np.ones((1, s.shape[-1]), np.float32))


def _pack(zs, ts, shared):
    z = np.concatenate(zs, axis=0) if zs else np.zeros((0, 0, 1), np.uint8)
    t = np.concatenate(ts, axis=0) if ts else np.zeros((0, 0))
    log_t = np.log(t)
    if shared and log_t.shape[0]:
        log_t = log_t[0].copy()
    return z, log_t


# --------------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------------
MAX_CANDIDATES = 300_000
""":func:`select_samples` ranks at most about this many candidate pixels (a regular sub-grid beyond)."""


def _lexsort2(minor, major) -> np.ndarray:
    """``np.lexsort((minor, major))`` (sort by ``major``, ties by ``minor``, stable) as two argsorts,
    the second, stable, on small integers (radix sort): ~1.5x faster for 10^5-10^6 keys.  The first
    is NumPy's default (SIMD) sort, ~6x faster than its stable sort on floats and the same
    permutation when ``minor`` has no two equal values; where it has, the stable sort is used."""
    minor = np.asarray(minor)
    p = np.argsort(minor)
    s = minor[p]
    if s.size > 1 and (s[1:] == s[:-1]).any():  # ties: their order must be the index order
        p = np.argsort(minor, kind="stable")
    mj = np.asarray(major)[p]
    if mj.size and mj.min() >= 0 and mj.max() < 32768:
        mj = mj.astype(np.int16)
    return p[np.argsort(mj, kind="stable")]


def _group_starts(sorted_groups, n_groups: int) -> np.ndarray:
    """``np.searchsorted(g, g, side="left")`` for sorted non-negative integers ``g < n_groups``: the
    position of each element's first equal, from the group counts (~5x faster)."""
    first = np.zeros(n_groups + 1, np.intp)
    np.cumsum(np.bincount(sorted_groups, minlength=n_groups), out=first[1:])
    return first[sorted_groups]


def _rank_within_groups(var, group) -> np.ndarray:
    """``np.lexsort((var, group))`` for non-negative float32 ``var`` and small non-negative integer
    ``group``: one sort of the packed keys ``group | bits(var) | index`` (the bit pattern of a
    non-negative float orders as the float; the index breaks ties as a stable sort does)."""
    v = np.asarray(var, np.float32) + np.float32(0)  # -0.0 -> +0.0
    g = np.asarray(group)
    n = v.size
    ib = max(1, int(n).bit_length())
    gb = max(1, int(g.max()).bit_length()) if n else 1
    if n == 0 or gb + 31 + ib > 64 or g.min() < 0 or not (v >= 0).all():
        return _lexsort2(v, g)
    key = g.astype(np.uint64) << np.uint64(31 + ib)
    key |= v.view(np.uint32).astype(np.uint64) << np.uint64(ib)
    key |= np.arange(n, dtype=np.uint64)
    key.sort()
    return (key & np.uint64((1 << ib) - 1)).astype(np.intp)


def select_samples(images_by_slice, exposures_s, n_samples: int = 1000, seed: int = 0, *,
                   mask=None, window: int = 5, smooth_fraction: float = 0.5, return_positions: bool = False):
    """Pick pixels for Debevec's system: spread over the radiance range, spatially smooth, from all slices.

    Parameters
    ----------
    images_by_slice : list of ndarray
        One bracket per focal slice, (Q,H,W) or (Q,H,W,3) uint8, all with the same Q and channels.
    exposures_s : array_like
        (Q,) exposure times in seconds shared by every slice, or (S,Q) per slice.
    n_samples : int
        Number of pixels N to return (fewer only if the images hold fewer usable pixels).
    seed : int
        Seed of the random choice among equally good candidates (the result is reproducible).
    mask : (H,W) bool or list of them, optional
        True where a pixel may be used (e.g. False on padding).
    window : int
        Side of the square window, in pixels, for the local variance.
    smooth_fraction : float
        In each stratum, samples are drawn at random from the ``smooth_fraction`` of candidates with the
        lowest local variance.
    return_positions : bool
        Also return ``(slice, row, col)``, three (N,) int arrays locating each sample.

    Returns
    -------
    Z : ndarray, uint8
        (N,P) for grey input, (N,P,3) for colour (the same pixel in every channel).
    log_t : ndarray, float64
        (P,) ``ln t_j`` when the exposures are shared, else (N,P) per sample.
    positions : tuple of ndarray
        Only with ``return_positions``.

    Notes
    -----
    Strata are equal-width bins of the *bracket sum* ``sum_j sum_c Z_ij`` rather than of the value in the
    middle exposure (the rule in the issue): the sum is monotone in radiance for any monotone response,
    equals the middle exposure's ordering wherever that exposure is unclipped, and still separates
    radiances where the middle exposure reads 0 or 255.  Smoothness is the local variance of the same sum
    in a ``window`` x ``window`` box (Debevec & Malik pick low-variance pixels; spec 1.8).  Each stratum's
    quota is split evenly over the slices.  Pixels that are not strictly inside (0, 255) in at least two
    exposures of every channel are never chosen (they carry no constraint; spec 1.7).  Large stacks are
    searched on a regular sub-grid of at most :data:`MAX_CANDIDATES` pixels (the local variance is still
    computed at full resolution).
    """
    stacks, times = _as_stacks(images_by_slice, exposures_s)
    masks = _as_masks(mask, stacks)
    n_samples = int(n_samples)
    if n_samples < 1:
        raise ValueError("n_samples must be >= 1")
    rng = np.random.default_rng(seed)
    n_sl = len(stacks)
    q, c = stacks[0].shape[0], stacks[0].shape[-1]
    keys, var, slice_id, flat_id = [], [], [], []
    # candidates on a regular sub-grid: ranking every pixel of a megapixel stack costs seconds, and a few
    # hundred thousand candidates already span the value range and the slices many times over
    n_pix = sum(a.shape[1] * a.shape[2] for a in stacks)
    stride = max(1, int(math.floor(math.sqrt(n_pix / MAX_CANDIDATES))))
    for k, a in enumerate(stacks):
        ssum = _bracket_sum(a).astype(np.float32) / np.float32(q * c * 255.0)
        m = cv2.blur(ssum, (window, window), borderType=cv2.BORDER_REFLECT)
        m2 = cv2.blur(ssum * ssum, (window, window), borderType=cv2.BORDER_REFLECT)
        # the candidates: the sub-grid's usable pixels (only they are tested), in raster order
        grid = (slice(stride // 2, None, stride),) * 2 if stride > 1 else (slice(None),) * 2
        ok = _usable(a[(slice(None),) + grid])
        if masks[k] is not None:
            # a window that touches a masked pixel is not trusted either
            ok &= (cv2.erode(masks[k].astype(np.uint8), np.ones((window, window), np.uint8)) > 0)[grid]
        idx = np.flatnonzero(ok)
        if stride > 1:  # sub-grid -> full-resolution flat index
            gw = ok.shape[1]
            idx = (stride // 2 + (idx // gw) * stride) * a.shape[2] + stride // 2 + (idx % gw) * stride
        mi = m.ravel()[idx]
        keys.append(ssum.ravel()[idx])
        var.append(np.maximum(m2.ravel()[idx] - mi * mi, 0))  # the local variance, at the candidates
        slice_id.append(np.full(idx.size, k, np.int32))
        flat_id.append(idx)
    keys, var = np.concatenate(keys), np.concatenate(var)
    slice_id, flat_id = np.concatenate(slice_id), np.concatenate(flat_id)
    shared = bool(np.all(times == times[0]))
    if keys.size == 0:
        z = np.zeros((0, q) if c == 1 else (0, q, c), np.uint8)
        log_t = np.log(times[0]) if shared else np.zeros((0, q))
        empty = np.zeros(0, np.intp)
        return (z, log_t, (empty, empty, empty)) if return_positions else (z, log_t)

    n_bins = int(np.clip(n_samples // 8, 1, 64))
    lo, hi = float(keys.min()), float(keys.max())
    b = np.minimum(((keys - lo) / max(hi - lo, 1e-12) * n_bins).astype(np.int64), n_bins - 1)
    group = b * n_sl + slice_id
    quota = int(math.ceil(n_samples / n_bins / n_sl))
    # rank by local variance inside each (stratum, slice) group
    order = _rank_within_groups(var, group)
    g_sorted = group[order]
    starts = _group_starts(g_sorted, n_bins * n_sl)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size) - starts
    size = np.bincount(group, minlength=n_bins * n_sl)[group]
    smooth = rank < np.maximum(quota, np.ceil(size * smooth_fraction))
    # random pick among the smooth candidates of each group
    cand = np.flatnonzero(smooth)
    order2 = cand[_lexsort2(rng.random(cand.size), group[cand])]
    g2 = group[order2]
    rank2 = np.arange(order2.size) - _group_starts(g2, n_bins * n_sl)
    chosen = order2[rank2 < quota]
    if chosen.size > n_samples:  # trim evenly at random
        chosen = rng.choice(chosen, n_samples, replace=False)
    elif chosen.size < n_samples:  # top up from the remaining smooth candidates, then any usable pixel
        rest = np.setdiff1d(cand, chosen)
        if rest.size < n_samples - chosen.size:
            rest = np.setdiff1d(np.arange(keys.size), chosen)
        extra = rng.choice(rest, min(rest.size, n_samples - chosen.size), replace=False)
        chosen = np.concatenate([chosen, extra])
    chosen = np.sort(chosen)  # grouped by slice (candidates were concatenated slice by slice)
    zs, ts, pos = [], [], []
    for k, a in enumerate(stacks):
        sel = flat_id[chosen[slice_id[chosen] == k]]
        if sel.size == 0:
            continue
        flat = a.reshape(q, -1, c)
        zs.append(np.transpose(flat[:, sel, :], (1, 0, 2)))
        ts.append(np.broadcast_to(times[k], (sel.size, q)))
        pos.append(np.stack([np.full(sel.size, k), sel // a.shape[2], sel % a.shape[2]]))
    z, log_t = _pack(zs, ts, shared)
    z = z[..., 0] if c == 1 else z
    if return_positions:
        p = np.concatenate(pos, axis=1).astype(np.intp)
        return z, log_t, (p[0], p[1], p[2])
    return z, log_t


def _random_pixels(stacks, times, masks, max_pixels, rng, lo=0, hi=255):
    """Up to ``max_pixels`` usable pixels drawn at random over all slices: Z (N,P,C), t (N,P)."""
    q, c = stacks[0].shape[0], stacks[0].shape[-1]
    ids = []
    for k, a in enumerate(stacks):
        ok = _usable(a, lo, hi)
        if masks[k] is not None:
            ok &= masks[k]
        ids.append(np.flatnonzero(ok))
    total = sum(i.size for i in ids)
    if total == 0:
        raise ValueError("no pixel is inside (0, 255) in two exposures: cannot calibrate")
    take = total if max_pixels is None or total <= max_pixels else int(max_pixels)
    pick = np.sort(rng.choice(total, take, replace=False)) if take < total else np.arange(total)
    offs = np.cumsum([0] + [i.size for i in ids])
    zs, ts = [], []
    for k, a in enumerate(stacks):
        sel = pick[(pick >= offs[k]) & (pick < offs[k + 1])] - offs[k]
        if sel.size == 0:
            continue
        flat = a.reshape(q, -1, c)
        zs.append(np.transpose(flat[:, ids[k][sel], :], (1, 0, 2)))
        ts.append(np.broadcast_to(times[k], (sel.size, q)))
    return np.concatenate(zs), np.concatenate(ts)


def _log_t_full(log_t, n, p):
    log_t = np.asarray(log_t, dtype=np.float64)
    return np.broadcast_to(log_t, (n, p)) if log_t.ndim == 1 else log_t


# --------------------------------------------------------------------------------------------------
# Debevec & Malik
# --------------------------------------------------------------------------------------------------
DEFAULT_SMOOTHNESS = 10.0
DEFAULT_DEBEVEC_SAMPLES = 2000


def _gsolve(z, log_t, smoothness):
    """Solve Debevec's system for one channel.  z: (N,P) uint8, log_t: (N,P).  Returns g (256,)."""
    w_lut = hat_weights()
    if not ((w_lut[z] > 0).sum(axis=1) >= 2).any():  # a sample seen in fewer than 2 usable exposures says nothing
        raise ValueError("no sample is inside (0, 255) in two exposures: cannot calibrate")
    # Least squares over the unknowns [ln E_0 .. ln E_{N-1}, g(0) .. g(255)] of the rows
    #   data:       w_ij (g(Z_ij) - ln E_i) = w_ij ln t_ij
    #   scale:      g(128) = 0
    #   smoothness: lam w(z) (g(z-1) - 2 g(z) + g(z+1)) = 0,  z = 1..254
    # by its normal equations, the ln E block eliminated exactly (_normal_system).
    h, rhs, rows_used = _normal_system(z, log_t, w_lut)
    lam = float(smoothness) * math.sqrt(rows_used / (N_VALUES - 2))
    zz = np.arange(1, N_VALUES - 1)
    lap = np.zeros((zz.size, N_VALUES))
    ws = lam * w_lut[zz]
    lap[np.arange(zz.size), zz - 1] = ws
    lap[np.arange(zz.size), zz] = -2.0 * ws
    lap[np.arange(zz.size), zz + 1] = ws
    h += lap.T @ lap
    g = np.linalg.solve(h, rhs)
    return g - g[MID]


SLOPE_FLOOR = 24
"""Values below this carry no weight in the log-slope model (black level plus read noise of typical cameras)."""
SLOPE_BASIS = 12
SLOPE_SMOOTHNESS = 1.0


def _normal_system(z, log_t, w_lut):
    """Debevec's data term with the ``ln E`` block eliminated: (A, rhs, rows) such that the weighted
    squared residual of a curve ``g`` (each pixel at its best ``ln E``) is ``g A g - 2 rhs g + const``;
    ``A`` includes the scale row ``g(128) = 0``.  z: (N,P) uint8, log_t: (N,P), w_lut: (256,).

    The normal equations' ln E block is diagonal (``D_i = sum_j w_ij^2``), so it is eliminated exactly
    (Schur complement): ``A = H_gg - B D^-1 B^T``, ``rhs = c_g + B D^-1 f``, a dense 256 x 256 system,
    with ``B[k, i] = sum_j [Z_ij = k] w_ij^2``, ``f_i = -sum_j w_ij^2 ln t_ij``,
    ``c_g[k] = sum_{Z_ij = k} w_ij^2 ln t_ij``."""
    w = w_lut[z]
    keep = (w > 0).sum(axis=1) >= 2
    z, log_t, w = z[keep], log_t[keep], w[keep]
    n, p = z.shape
    w2 = w * w
    zf = z.ravel().astype(np.int64)
    d = w2.sum(axis=1)
    f = -(w2 * log_t).sum(axis=1)
    b = np.zeros((N_VALUES, n))
    np.add.at(b, (zf, np.repeat(np.arange(n), p)), w2.ravel())
    h = np.diag(np.bincount(zf, weights=w2.ravel(), minlength=N_VALUES))
    c = np.bincount(zf, weights=(w2 * log_t).ravel(), minlength=N_VALUES)
    bd = b / np.maximum(d, 1e-300)
    a = h - bd @ b.T
    a[MID, MID] += 1.0
    return a, c + bd @ f, int((w > 0).sum())


def _bspline_basis(x, lo, hi, k):
    """(len(x), k) uniform cubic B-spline basis on [lo, hi] (k >= 4), after Eilers & Marx 1996."""
    nseg = k - 3
    u = np.clip((np.asarray(x, np.float64) - lo) / (hi - lo) * nseg, 0.0, nseg - 1e-9)
    i = np.floor(u).astype(np.intp)
    t = u - i
    w = np.stack([(1 - t) ** 3, 3 * t ** 3 - 6 * t ** 2 + 4, -3 * t ** 3 + 3 * t ** 2 + 3 * t + 1, t ** 3], 1) / 6.0
    b = np.zeros((u.size, k))
    for j in range(4):
        b[np.arange(u.size), i + j] = w[:, j]
    return b


def _slope_integrator(lo, hi):
    """(256, hi - lo) matrix S: ``g = S @ (1 / h)`` with ``h`` sampled at ``lo + 0.5 .. hi - 0.5``,
    ``g(128) = 0``, and ``g`` continued with its end slopes outside ``[lo, hi]``."""
    m = hi - lo
    s = np.zeros((N_VALUES, m))
    for z in range(N_VALUES):
        zc = min(max(z, lo), hi)
        if zc > MID:
            s[z, MID - lo:zc - lo] = 1.0
        elif zc < MID:
            s[z, zc - lo:MID - lo] = -1.0
    below = np.arange(lo)
    s[below, 0] -= lo - below
    above = np.arange(hi + 1, N_VALUES)
    s[above, m - 1] += above - hi
    return s


def _fit_log_slope(a, rhs, lo, hi, lam, g0, k, iterations=30):
    """Fit ``g`` through its log slope ``h(z) = dz/d ln X = 1/g'(z)``, a cubic P-spline of ``k``
    coefficients on ``[lo, hi]`` with a third-difference penalty ``lam`` (null space: quadratic ``h``),
    minimising ``g A g - 2 rhs g`` by Levenberg-Marquardt from the curve ``g0``."""
    y = np.arange(lo, hi) + 0.5
    bm = _bspline_basis(y, lo, hi, k)
    s = _slope_integrator(lo, hi)
    dm = np.diff(np.eye(k), 3, axis=0)
    pen = lam * (dm.T @ dm)
    h0 = 1.0 / np.maximum(np.diff(g0)[lo:hi], 1e-4)
    c = np.linalg.lstsq(bm, h0, rcond=None)[0]
    if np.any(bm @ c <= 0):
        c = np.full(k, float(np.median(h0)))

    def cost(cc):
        hh = bm @ cc
        if np.any(hh <= 0):
            return np.inf, None
        gg = s @ (1.0 / hh)
        return gg @ a @ gg - 2.0 * rhs @ gg + cc @ pen @ cc, gg

    f0, g = cost(c)
    mu = 1e-4
    for _ in range(iterations):
        hh = bm @ c
        jac = s @ (-(bm / (hh * hh)[:, None]))  # dg/dc
        hess = jac.T @ a @ jac + pen
        grad = jac.T @ (a @ g - rhs) + pen @ c
        diag = np.diag(np.diag(hess) + 1e-12)
        while True:
            step = -np.linalg.solve(hess + mu * diag, grad)
            f1, g1 = cost(c + step)
            if f1 <= f0 or mu > 1e10:
                break
            mu *= 10.0
        if not f1 <= f0:
            break
        done = f0 - f1 <= 1e-10 * abs(f0) + 1e-12
        c, f0, g, mu = c + step, f1, g1, max(mu / 5.0, 1e-9)
        if done:
            break
    return g


def _gsolve_slope(z, log_t, smoothness, floor=SLOPE_FLOOR, k=SLOPE_BASIS, lam=SLOPE_SMOOTHNESS):
    """The log-slope model for one channel: values ``>= floor`` fitted by :func:`_fit_log_slope`
    (started from Debevec's curve), values below it follow Debevec's curve, joined at ``floor``."""
    g0 = enforce_monotone(_gsolve(z, log_t, smoothness))
    w = hat_weights()
    w[:floor] = 0.0
    used = z[(w[z] > 0).sum(axis=1) >= 2].ravel()
    cnt = np.bincount(used[used >= floor], minlength=N_VALUES)  # values that carry weight
    have = np.flatnonzero(cnt >= 3)
    if have.size < 16 or have[-1] - have[0] < 32 or not have[0] < MID < have[-1]:
        return g0  # too few values above the floor for the model: keep Debevec's curve
    lo, hi = int(have[0]), int(min(have[-1], N_VALUES - 2))
    a, rhs, rows = _normal_system(z, log_t, w)
    g = _fit_log_slope(a, rhs, lo, hi, lam * rows, g0, k)
    g = g - g[MID]
    g[:lo] = g0[:lo] - g0[lo] + g[lo]
    return g


def _held_out_cost(z, log_t, g, floor=SLOPE_FLOOR):
    """Weighted squared consistency residual of ``g`` on samples (values >= ``floor``, hat weights)."""
    w = hat_weights()
    w[:floor] = 0.0
    a, rhs, _ = _normal_system(z, log_t, w)
    a[MID, MID] -= 1.0
    ww = w[z] ** 2
    keep = (w[z] > 0).sum(axis=1) >= 2
    const = (ww * log_t ** 2)[keep].sum() - (((ww * log_t).sum(1)) ** 2 / np.maximum(ww.sum(1), 1e-300))[keep].sum()
    return float(g @ a @ g - 2.0 * rhs @ g + const)


def calibrate_debevec(stacks, exposures_s, *, smoothness=None, n_samples=None, seed=0, mask=None,
                      model="debevec") -> Response:
    """Recover the inverse response with Debevec & Malik's least squares (spec 1.1, 1.8).

    Minimises, per channel,

        sum_ij [w(Z_ij) (g(Z_ij) - ln E_i - ln t_ij)]^2 + lam^2 sum_{z=1}^{254} [w(z) g''(z)]^2

    with the hat weight ``w`` (zero at 0 and 255), ``g''(z) = g(z-1) - 2 g(z) + g(z+1)`` and ``g(128) = 0``.
    The system (one row per sample and exposure, 254 smoothness rows, 256 + N unknowns) is solved in
    float64 through its normal equations, the diagonal ``ln E`` block eliminated exactly (a dense
    256 x 256 solve; the former sparse LU, ``scipy.sparse.linalg.spsolve``, agrees to 1e-9).

    Parameters
    ----------
    stacks : list of ndarray
        One bracket per focal slice, (Q,H,W) or (Q,H,W,3) uint8.
    exposures_s : array_like
        (Q,) exposure times in seconds, or (S,Q) per slice.
    smoothness : float, optional
        ``lambda`` per data row (default 10).  **Rule:** the smoothness rows are weighted
        ``lam = smoothness * sqrt(n_rows / 254)``, with ``n_rows`` the number of data rows of non-zero
        weight, so the balance between data and prior does not change with the number of samples or
        exposures (the cause of OpenCV issue #26613; spec 1.7).  For OpenCV's defaults (70 samples,
        5 exposures) its ``lambda = 10`` corresponds to ``smoothness`` of about 8.5.
    n_samples : int, optional
        Pixels used (default 2000), chosen by :func:`select_samples`.
    seed : int
        Seed of the sample choice.
    mask : (H,W) bool or list of them, optional
        False on pixels that must not be sampled.
    model : {"debevec", "slope"}
        ``"debevec"`` (default): the system above.  ``"slope"``: :func:`_gsolve_slope`, the curve
        parametrised by its log slope ``h = dz/d ln X`` (a P-spline whose penalty leaves gamma curves
        with a black level and logistic-in-log S-curves unpenalised), fitted to values >=
        :data:`SLOPE_FLOOR`; more accurate on such cameras, less on a sharp knee (docs/response.md).

    Returns
    -------
    Response
        ``method="debevec"``; ``g(128) = 0`` per channel; made strictly increasing.

    Notes
    -----
    Deviations from OpenCV ``CalibrateDebevec``: float64 (not float32) and a sparse solve instead of a
    dense SVD; zero end weights; smoothness scaled with the number of data rows; low-variance samples
    stratified over the radiance range instead of a fixed grid; samples that are clipped in all but one
    exposure are dropped.
    """
    st, times = _as_stacks(stacks, exposures_s)
    lam = DEFAULT_SMOOTHNESS if smoothness is None else float(smoothness)
    if lam <= 0:
        raise ValueError("smoothness must be > 0")
    n = DEFAULT_DEBEVEC_SAMPLES if n_samples is None else int(n_samples)
    z, log_t = select_samples(st, times, n, seed, mask=mask)
    if z.shape[0] == 0:
        raise ValueError("no usable sample: every pixel is clipped in all but one exposure")
    z = z[..., None] if z.ndim == 2 else z
    lt = _log_t_full(log_t, z.shape[0], z.shape[1])
    if model not in ("debevec", "slope"):
        raise ValueError(f"unknown model {model!r}; choose 'debevec' or 'slope'")
    solve = {"debevec": lambda zc: _gsolve(zc, lt, lam),
             "slope": lambda zc: _gsolve_slope(zc, lt, lam)}[model]
    g = np.stack([solve(z[..., c]) for c in range(z.shape[-1])], axis=1)
    return Response(enforce_monotone(g), method="debevec")


# --------------------------------------------------------------------------------------------------
# Robertson, Borman & Stevenson
# --------------------------------------------------------------------------------------------------
def _fill_missing_log(i_lin, have):
    """Interpolate I(m) (in log) at values that never occurred, extrapolating linearly in log."""
    z = np.arange(N_VALUES, dtype=np.float64)
    good = have & (i_lin > 0)
    if good.sum() < 2:
        raise ValueError("too few distinct values to estimate a response")
    lg = np.log(np.where(good, i_lin, 1.0))
    zg, lgg = z[good], lg[good]
    out = np.interp(z, zg, lgg)
    # linear extrapolation in log beyond the observed ends
    lo, hi = zg[0], zg[-1]
    if lo > 0:
        k = min(4, zg.size - 1)
        slope = (lgg[k] - lgg[0]) / (zg[k] - zg[0])
        out[z < lo] = lgg[0] + slope * (z[z < lo] - lo)
    if hi < N_VALUES - 1:
        k = min(4, zg.size - 1)
        slope = (lgg[-1] - lgg[-1 - k]) / (zg[-1] - zg[-1 - k])
        out[z > hi] = lgg[-1] + slope * (z[z > hi] - hi)
    return out


def calibrate_robertson(stacks, exposures_s, *, iterations=30, tol=1e-4, max_pixels=200_000, seed=0,
                        mask=None) -> Response:
    """Recover the inverse response with Robertson, Borman & Stevenson's iteration (spec 1.2).

    With ``I(m) = f^-1(m)`` and Gaussian weights ``w`` (:func:`robertson_weights`), alternate

        x_i  <- sum_j w(y_ij) t_ij I(y_ij) / sum_j w(y_ij) t_ij^2
        I(m) <- mean of t_ij x_i over all (i, j) with y_ij = m

    then normalise ``I(128) = 1``, starting from the linear ``I(m) = m/128`` (as OpenCV), until the largest
    change of ``ln I`` over the values that occur is below ``tol`` or after ``iterations`` passes.  All
    usable pixels of all slices take part (up to ``max_pixels``, a random subset; ``None`` for all).

    Parameters
    ----------
    stacks, exposures_s, mask : as :func:`calibrate_debevec`.
    iterations : int
        Maximum number of passes (OpenCV's default is 30).
    tol : float
        Convergence threshold on ``max |delta ln I|``.
    max_pixels : int or None
        Cap on the number of pixels (for speed); drawn with ``seed``.

    Notes
    -----
    Values that never occur are interpolated in ``ln I`` from their neighbours (OpenCV divides by a zero
    count there, issue #18180).  Unlike OpenCV, any number of channels is supported.
    """
    st, times = _as_stacks(stacks, exposures_s)
    masks = _as_masks(mask, st)
    rng = np.random.default_rng(seed)
    z, t = _random_pixels(st, times, masks, max_pixels, rng)
    w_lut = robertson_weights()
    g_all = []
    for c in range(z.shape[-1]):
        y = z[..., c].astype(np.intp)
        w = w_lut[y]
        wt2 = (w * t * t).sum(axis=1)
        ok = wt2 > 0
        y, w, tt, wt2 = y[ok], w[ok], t[ok], wt2[ok]
        yf = y.ravel()
        cnt = np.bincount(yf, minlength=N_VALUES).astype(np.float64)
        have = cnt > 0
        i_lin = np.arange(N_VALUES, dtype=np.float64) / MID
        i_lin[0] = 0.5 / MID
        lg_old = np.log(i_lin)
        for _ in range(int(iterations)):
            x = (w * tt * i_lin[y]).sum(axis=1) / wt2
            s = np.bincount(yf, weights=(tt * x[:, None]).ravel(), minlength=N_VALUES)
            i_new = np.where(have, s / np.maximum(cnt, 1), 0.0)
            lg = _fill_missing_log(i_new, have)
            lg -= lg[MID]
            i_lin = np.exp(lg)
            delta = np.max(np.abs(lg - lg_old)[have])
            lg_old = lg
            if delta < tol:
                break
        g_all.append(lg_old)
    return Response(enforce_monotone(np.stack(g_all, axis=1)), method="robertson")


# --------------------------------------------------------------------------------------------------
# Mitsunaga & Nayar
# --------------------------------------------------------------------------------------------------
def _mn_pairs(z, t, lo, hi):
    """Consecutive-exposure pairs of normalised values: (Ma, Mb, R, pair_id) with t_a < t_b, R = t_a/t_b."""
    order = np.argsort(t, axis=1, kind="stable")
    zs = np.take_along_axis(z, order, axis=1).astype(np.float64)
    ts = np.take_along_axis(t, order, axis=1)
    ma, mb = zs[:, :-1], zs[:, 1:]
    r = ts[:, :-1] / ts[:, 1:]
    ok = (ma >= lo) & (ma <= hi) & (mb >= lo) & (mb <= hi) & (r < 1.0)
    # one ratio per distinct pair of exposure times (shared by all pixels and slices that used it)
    pairs = np.stack([ts[:, :-1][ok], ts[:, 1:][ok]], axis=1)
    pid = np.unique(pairs, axis=0, return_inverse=True)[1].ravel() if pairs.size else np.zeros(0, np.intp)
    return ma[ok] / 255.0, mb[ok] / 255.0, r[ok], pid


def _mn_design(ma, mb, r, max_order):
    """Columns d_n = M_a^n - R M_b^n, n = 0..max_order (float64)."""
    n = int(max_order) + 1
    pa = np.cumprod(np.concatenate([np.ones((ma.size, 1)), np.repeat(ma[:, None], n - 1, 1)], 1), 1)
    pb = np.cumprod(np.concatenate([np.ones((mb.size, 1)), np.repeat(mb[:, None], n - 1, 1)], 1), 1)
    return pa - r[:, None] * pb


def _mn_fit(d, order):
    """Least-squares coefficients c_0..c_N (N = order) with sum c = 1 (f(1) = 1).  Returns (c, rms)."""
    dn = d[:, order]
    a = d[:, :order] - dn[:, None]
    c, *_ = np.linalg.lstsq(a, -dn, rcond=None)
    c = np.append(c, 1.0 - c.sum())
    res = d[:, : order + 1] @ c
    return c, float(np.sqrt(np.mean(res ** 2)))


def calibrate_mitsunaga(stacks, exposures_s, *, order=None, max_order=10, update_ratios=False, iterations=10,
                        low=3, high=250, max_pixels=20_000, seed=0, mask=None) -> Response:
    """Recover the inverse response as a polynomial, after Mitsunaga & Nayar 1999 (spec 1.3).

    ``I(M) = sum_{n=0}^{N} c_n M^n`` with ``M = z/255`` and ``I(1) = 1``; the coefficients minimise

        sum_q sum_p [I(M_{p,q}) - R_{q,q+1} I(M_{p,q+1})]^2,   R_{q,q+1} = t_q / t_{q+1},

    over consecutive exposures (sorted by time) of every sampled pixel, a linear least-squares problem once
    ``c_N = 1 - sum_{n<N} c_n`` is substituted.

    Parameters
    ----------
    stacks, exposures_s, mask : as :func:`calibrate_debevec`.
    order : int, optional
        Polynomial degree N.  ``None`` tries 2..``max_order`` and keeps the degree of smallest rms
        residual, the paper's rule.
    update_ratios : bool
        Re-estimate each exposure ratio as ``sum_p I(M_q) / sum_p I(M_{q+1})`` and refit, ``iterations``
        times (the paper's loop, for inexact exposure times).  Off by default: the times are known.
    low, high : int
        Values outside ``[low, high]`` are not used (clipping and the noise floor; HT drops M < 0.01).
    max_pixels : int or None
        Random pixels used (seeded).

    Notes
    -----
    The fit minimises absolute (not relative) errors in ``I``, as in the paper, so dark values are fitted
    less accurately in stops than by Debevec's log-domain system.  Where the polynomial is not positive
    (possible near 0) it is floored at ``1e-6 I(255)`` before taking logs, then made strictly increasing.
    """
    st, times = _as_stacks(stacks, exposures_s)
    masks = _as_masks(mask, st)
    rng = np.random.default_rng(seed)
    z, t = _random_pixels(st, times, masks, max_pixels, rng)
    m_all = np.arange(N_VALUES) / 255.0
    g_all = []
    for c in range(z.shape[-1]):
        ma, mb, r, pid = _mn_pairs(z[..., c], t, low, high)
        if ma.size < (max_order + 2):
            raise ValueError("too few unclipped pairs of consecutive exposures for Mitsunaga-Nayar")
        degrees = [int(order)] if order is not None else list(range(2, int(max_order) + 1))
        best = None
        d_all = _mn_design(ma, mb, r, max(degrees))
        for deg in degrees:
            rr, d = r, d_all
            for _ in range(int(iterations) if update_ratios else 1):
                coef, rms = _mn_fit(d, deg)
                if not update_ratios:
                    break
                ia = np.polynomial.polynomial.polyval(ma, coef)
                ib = np.polynomial.polynomial.polyval(mb, coef)
                num = np.bincount(pid, weights=ia)
                den = np.bincount(pid, weights=ib)
                ratio = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
                rr = ratio[pid]
                d = _mn_design(ma, mb, rr, deg)
            if best is None or rms < best[1] * (1 - 1e-9):
                best = (coef, rms)
        i_lin = np.polynomial.polynomial.polyval(m_all, best[0])
        i_lin = np.maximum(i_lin, 1e-6 * max(i_lin[-1], 1e-300))
        g = np.log(i_lin)
        g_all.append(g - g[MID])
    return Response(enforce_monotone(np.stack(g_all, axis=1)), method="mitsunaga")


# --------------------------------------------------------------------------------------------------
def calibrate_slope(stacks, exposures_s, **kw) -> Response:
    """:func:`calibrate_debevec` with ``model="slope"``: the curve's log slope as a smooth spline.

    For brackets whose exposures barely overlap (3 stops apart), where Debevec's curve waves with
    the bracket spacing; not for cameras whose response has a sharp knee (see ``docs/response.md``).
    """
    resp = calibrate_debevec(stacks, exposures_s, model="slope", **kw)
    resp.method = "slope"
    return resp


METHODS = {
    "debevec": calibrate_debevec,
    "robertson": calibrate_robertson,
    "mitsunaga": calibrate_mitsunaga,
    "slope": calibrate_slope,
}


def calibrate(stacks, exposures_s, method: str = "debevec", **kw) -> Response:
    """Recover the camera response with ``method`` ("debevec", "robertson", "mitsunaga" or "slope").

    ``stacks``: one (Q,H,W[,3]) uint8 bracket per focal slice; ``exposures_s``: (Q,) or (S,Q) seconds;
    other keywords go to the method's function.
    """
    try:
        fn = METHODS[method.lower()]
    except (KeyError, AttributeError):
        raise ValueError(f"unknown response method {method!r}; choose one of {sorted(METHODS)}") from None
    return fn(stacks, exposures_s, **kw)
