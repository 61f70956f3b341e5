"""The camera response curve: :class:`Response`, its CSV form, and the monotone clean-up of a curve.

A :class:`Response` holds the inverse response ``g(z) = ln f^-1(z)``, ``z = 0..255``, of a camera that maps
the exposure ``X = E * t`` of a pixel to an 8-bit value ``Z = f(X)`` (up to one global scale per
channel).  The saved form is the response CSV of ``shared/spec/formats.md`` ("Camera response"):
``value,exposure`` (grey) or ``value,exposure_r,exposure_g,exposure_b`` with ``exposure = exp(g)``.
:func:`enforce_monotone` makes a recovered curve strictly increasing, keeping its value at the middle
grey (every calibration of :mod:`hdrsff.response` ends with it).
"""
from __future__ import annotations

import csv
import io
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

N_VALUES = 256
MID = 128
_CHANNEL_NAMES = ("r", "g", "b")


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
