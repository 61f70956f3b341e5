"""Stack input and result output.

Input: a focal stack (optionally exposure-bracketed) from one of

* a **CSV manifest** (``file,z_um,exposure_s``; ``formats.md`` "Stack manifest"): :func:`read_manifest`;
* a **folder of images**, sorted by name (natural order), one image per slice, z from a step:
  :func:`read_folder`;
* a **multi-page TIFF / OME-TIFF / ImageJ hyperstack** (pages along z, exposures as channels):
  :func:`read_tiff_stack`;

all dispatched by :func:`load_stack`.  Building a :class:`Stack` only reads image *headers*
(size, channels, bit depth, EXIF exposure time) so a stack of many frames is validated quickly;
pixels are decoded lazily by :meth:`Stack.read` and :meth:`Stack.iter_slices` (a thread pool a
few slices ahead, never the whole stack at once).

Output: :func:`write_tiff`, :func:`write_png`, :func:`write_json` write through
:func:`atomic_path` -- a temporary file in the destination folder, renamed onto the destination
only once it is complete, so a failed run never leaves a half-written file nor destroys an
earlier result.

Every problem with the user's input raises :class:`hdrsff.errors.InputError`, whose message is
one line ``"<file>, row N: <problem>"`` (``row`` is the line number in the manifest, the header
being line 1).  Problems writing outputs raise :class:`hdrsff.errors.HdrsffError`.

Pixel conventions: arrays are ``(H, W)`` for grey and ``(H, W, 3)`` in **RGB** order for colour,
in the file's native dtype (uint8, uint16, or float32 for float TIFF).  An alpha channel is
dropped.  z and heights are micrometres, exposure times seconds.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import fnmatch
import json
import math
import os
import re
import secrets
import threading
import weakref
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import HdrsffError, InputError

__all__ = [
    "Frame",
    "Slice",
    "Stack",
    "load_stack",
    "read_manifest",
    "read_folder",
    "read_tiff_stack",
    "read_image",
    "read_zarr_stack",
    "is_zarr",
    "to_gray",
    "to_float",
    "atomic_path",
    "write_tiff",
    "write_png",
    "write_json",
    "IMAGE_SUFFIXES",
    "write_tiff_stack",
    "LUMA_WEIGHTS",
    "MIN_SLICES",
]

#: File suffixes taken as images when reading a folder (case-insensitive).
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".pnm", ".webp")
_TIFF_SUFFIXES = (".tif", ".tiff")
#: Luminance weights of MATLAB's ``rgb2gray`` as used by Pertuz's ``fmeasure`` (focus_measures.md, "I").
LUMA_WEIGHTS = (0.2989, 0.5870, 0.1140)
#: Shape from focus needs at least this many slices (formats.md: "fewer than 3 slices" is an error).
MIN_SLICES = 3

_Z_DECIMALS = 6  # z values equal to 1e-6 um (1 pm) are the same slice
_EXPOSURE_RTOL = 1e-6  # exposures equal to 1 ppm are the same exposure
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_TIFF_MAGICS = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
_JPEG_MAGIC = b"\xff\xd8\xff"
_EXIF_IFD = 0x8769
_EXPOSURE_TIME = 0x829A
_BIT_DEPTH = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16, np.dtype(np.float32): 32}

_LENGTH_UM = {
    "m": 1e6, "cm": 1e4, "mm": 1e3, "um": 1.0, "µm": 1.0, "μm": 1.0, "\\u00b5m": 1.0,
    "micron": 1.0, "microns": 1.0, "micrometer": 1.0, "micrometre": 1.0, "nm": 1e-3, "pm": 1e-6,
    "å": 1e-4, "angstrom": 1e-4,
}
_TIME_S = {
    "s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "μs": 1e-6, "ns": 1e-9, "ps": 1e-12,
    "min": 60.0, "h": 3600.0,
}


# --------------------------------------------------------------------------------------------
# data model
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Frame:
    """One image of a stack.

    Attributes
    ----------
    source : Path
        The image file, or the TIFF file for a page of a multi-page TIFF.
    page : int or None
        IFD index of the page inside a multi-page TIFF, else None.
    row : int or None
        Line number of the frame in the manifest, the header being line 1 (so the first data row
        is normally row 2); None for folders and TIFF stacks.
    z_um : float
        Stage position, micrometres.
    exposure_s : float or None
        Exposure time in seconds, None where neither the manifest nor the image gives one.
    """

    source: Path
    page: int | None
    row: int | None
    z_um: float
    exposure_s: float | None


@dataclass
class Slice:
    """The frames taken at one z, sorted by exposure (shortest first)."""

    z_um: float
    frames: list[Frame]


@dataclass
class Stack:
    """A validated focal stack whose pixels are decoded on demand.

    ``slices`` are sorted by z (increasing); every frame has the same ``height`` x ``width``,
    ``channels`` (1 grey, 3 RGB) and ``dtype`` (uint8, uint16, or float32 for float TIFF).
    ``kind`` is ``"manifest"``, ``"folder"``, ``"tiff"`` or ``"zarr"``; ``z_from`` says where the z
    positions came from.  A stack built from a multi-page TIFF keeps the file open for fast page
    access: use it as a context manager or call :meth:`close` (it is also closed when collected).
    """

    source: Path
    slices: list[Slice]
    height: int
    width: int
    channels: int
    dtype: np.dtype
    kind: str = "manifest"
    z_from: str = "manifest"
    pixel_size_um: float | None = None  # on the specimen, where the file's metadata gives it (square pixels)
    pixel_size_from: str | None = None
    _tiffs: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    _tiffs_lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False, compare=False)

    def __post_init__(self):
        self.dtype = np.dtype(self.dtype)
        weakref.finalize(self, _close_tiffs, self._tiffs)

    # ---- properties ----------------------------------------------------------------------
    @property
    def z(self) -> np.ndarray:
        """z of every slice, float64 micrometres, increasing."""
        return np.array([s.z_um for s in self.slices], dtype=np.float64)

    @property
    def n_slices(self) -> int:
        return len(self.slices)

    @property
    def n_frames(self) -> int:
        return sum(len(s.frames) for s in self.slices)

    @property
    def is_hdr(self) -> bool:
        """True when any slice is an exposure bracket (more than one frame)."""
        return any(len(s.frames) > 1 for s in self.slices)

    @property
    def exposures(self) -> list[list[float | None]]:
        """Exposure times (s) of each slice's frames, shortest first."""
        return [[f.exposure_s for f in s.frames] for s in self.slices]

    @property
    def reference_index(self) -> int:
        """Index of the reference slice, the middle one (formats.md, "Reconstruction outputs")."""
        return self.n_slices // 2

    @property
    def frames(self) -> list[Frame]:
        """All frames, in z order then exposure order."""
        return [f for s in self.slices for f in s.frames]

    # ---- pixel access --------------------------------------------------------------------
    def read(self, frame: Frame) -> np.ndarray:
        """Decode one frame: native dtype, ``(H, W)`` or ``(H, W, 3)`` RGB.

        Raises InputError (naming the manifest row, or the file) when the file can no longer be
        decoded or no longer matches the stack's size, channels or dtype.
        """
        try:
            if frame.page is not None:
                arr = self._plane_source(frame.source).read(frame.page)
            else:
                arr = _decode_file(frame.source)
        except _ImageError as err:
            raise self._frame_error(frame, str(err)) from None
        if arr.ndim == 3 and self.channels == 1 and _equal_channels(arr):
            arr = np.ascontiguousarray(arr[..., 0])
        got = _describe(arr.shape[0], arr.shape[1], 1 if arr.ndim == 2 else arr.shape[2], arr.dtype)
        want = _describe(self.height, self.width, self.channels, self.dtype)
        if got != want:
            raise self._frame_error(frame, f"decodes as {got}, but the stack is {want}")
        return arr

    def read_slice(self, k: int) -> list[np.ndarray]:
        """Decode the frames of slice ``k`` (shortest exposure first), sequentially."""
        return [self.read(f) for f in self.slices[k].frames]

    def iter_slices(self, threads: int | None = None, prefetch: int = 2,
                    indices=None) -> Iterator[tuple[int, list[np.ndarray]]]:
        """Yield ``(k, [arrays of slice k's frames])`` for every slice, in z order (or for the slices
        ``indices``, in that order).

        Frames are decoded by :meth:`read` in a pool of ``threads`` threads (default
        ``min(8, cpu count)``; OpenCV and tifffile release the GIL while decoding), at most
        ``prefetch`` slices ahead of the one being yielded: at any time no more than
        ``prefetch + 1`` slices are held by the reader, never the whole stack.  Closing the
        generator early (``break``) cancels the reads not yet started.
        """
        order = list(range(self.n_slices)) if indices is None else [int(i) for i in indices]
        n = len(order)
        workers = int(threads) if threads else min(8, os.cpu_count() or 1)
        prefetch = max(0, int(prefetch))
        pool = ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="hdrsff-read")
        pending: dict[int, list] = {}
        submitted = 0
        try:
            for i in range(n):
                while submitted < n and submitted <= i + prefetch:
                    pending[submitted] = [pool.submit(self.read, f) for f in self.slices[order[submitted]].frames]
                    submitted += 1
                futures = pending.pop(i)
                arrays = [fut.result() for fut in futures]
                del futures
                yield order[i], arrays
                arrays = None  # noqa: F841  (drop our reference before decoding further)
        finally:
            for futures in pending.values():
                for fut in futures:
                    fut.cancel()
            pool.shutdown(wait=True, cancel_futures=True)

    def summary(self) -> dict:
        """A JSON-ready description of the stack (for ``summary.json`` and ``hdrsff info``)."""
        z = self.z
        steps = np.diff(z)
        step = float(np.median(steps)) if steps.size else None
        uniform = bool(steps.size == 0 or np.all(np.abs(steps - step) <= 1e-3 * abs(step) + 1e-9))
        exposures = sorted({e for s in self.slices for f in s.frames if (e := f.exposure_s) is not None})
        return {
            "source": str(self.source),
            "source_kind": self.kind,
            "z_from": self.z_from,
            "n_slices": self.n_slices,
            "n_frames": self.n_frames,
            "is_hdr": self.is_hdr,
            "z_um": {
                "min": float(z[0]) if z.size else None,
                "max": float(z[-1]) if z.size else None,
                "step": step,
                "uniform_step": uniform,
            },
            "exposures_s": self.exposures,
            "distinct_exposures_s": exposures,
            "height": self.height,
            "width": self.width,
            "channels": self.channels,
            "bit_depth": _BIT_DEPTH.get(self.dtype, self.dtype.itemsize * 8),
            "pixel_size_um": self.pixel_size_um,
            "pixel_size_from": self.pixel_size_from,
            "dtype": self.dtype.name,
            "reference_index": self.reference_index,
        }

    # ---- resources -----------------------------------------------------------------------
    def __getstate__(self):  # picklable (e.g. for a process pool): open TIFF handles are not carried
        return {k: v for k, v in self.__dict__.items() if k not in ("_tiffs", "_tiffs_lock")}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._tiffs = {}
        self._tiffs_lock = threading.Lock()
        weakref.finalize(self, _close_tiffs, self._tiffs)

    def close(self) -> None:
        """Close the TIFF files kept open for page access (reading again reopens them)."""
        _close_tiffs(self._tiffs)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _plane_source(self, path: Path):
        """The open container (multi-page TIFF, or OME-Zarr image) that ``path``'s frames are planes of."""
        with self._tiffs_lock:
            src = self._tiffs.get(path)
            if src is None:
                src = self._tiffs[path] = _ZarrSource(path) if self.kind == "zarr" else _TiffSource(path)
            return src

    def _frame_error(self, frame: Frame, problem: str) -> InputError:
        if frame.row is not None:
            name = _rel(frame.source, Path(self.source).parent)
            return InputError(self.source, f"image '{name}' {problem}", row=frame.row)
        if frame.page is not None:
            return InputError(frame.source, f"{'plane' if self.kind == 'zarr' else 'page'} {frame.page} {problem}")
        return InputError(frame.source, problem)


# --------------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------------
def load_stack(path, *, z_step=None, z_start: float = 0.0, bracket: int | None = 1, pattern: str | None = None,
               min_slices: int = MIN_SLICES) -> Stack:
    """Open the stack the user named: a CSV manifest, a folder of images, or a multi-page TIFF.

    Parameters
    ----------
    path : str or Path
        ``*.csv`` -> :func:`read_manifest`; a folder -> its ``manifest.csv`` if it has one, else
        :func:`read_zarr_stack` if it is an OME-Zarr (:func:`is_zarr`), else :func:`read_folder`;
        ``*.tif`` / ``*.tiff`` -> :func:`read_tiff_stack`.
    z_step : float, optional
        Stage step between slices in micrometres, for a folder (required) or a TIFF (required
        unless its OME / ImageJ metadata gives the z spacing).  Giving it for a manifest, which
        has its own z positions, is an error rather than silently ignored.
    z_start : float
        z of the first slice in micrometres when z comes from a step.
    bracket, pattern :
        Folder options, see :func:`read_folder`.
    min_slices : int
        Fewest slices (distinct z) accepted: :data:`MIN_SLICES` for shape from focus; 1 where only
        the exposure brackets are used (``hdrsff calibrate``).

    Raises
    ------
    InputError
        For anything wrong with the input, with a one-line message naming the file (and row).
    """
    p = Path(path)
    folder_only = bracket not in (1, None) or pattern is not None
    if not p.exists():
        raise InputError(p, "no such file or folder")
    if p.is_dir():
        manifest = p / "manifest.csv"
        if not manifest.is_file() and is_zarr(p):
            if folder_only:
                raise InputError(p, "bracket and pattern apply only to a folder of images, not to an OME-Zarr")
            return read_zarr_stack(p, z_step, z_start, min_slices=min_slices)
        if manifest.is_file():
            _no_step_for_manifest(manifest, z_step, z_start)
            if folder_only:
                raise InputError(manifest, "the folder has a manifest.csv: bracket and pattern apply only to "
                                           "folders of images without one")
            return read_manifest(manifest, min_slices=min_slices)
        return read_folder(p, z_step, z_start, bracket=bracket, pattern=pattern, min_slices=min_slices)
    if folder_only:
        raise InputError(p, "bracket and pattern apply only to a folder of images")
    suffix = p.suffix.lower()
    if suffix == ".csv":
        _no_step_for_manifest(p, z_step, z_start)
        return read_manifest(p, min_slices=min_slices)
    if suffix in _TIFF_SUFFIXES:
        return read_tiff_stack(p, z_step, z_start, min_slices=min_slices)
    raise InputError(p, "not a stack: give a CSV manifest (.csv), a folder of images, or a multi-page TIFF (.tif)")


def _no_step_for_manifest(path, z_step, z_start):
    if z_step is not None or z_start != 0.0:
        raise InputError(path, "a manifest gives the z of every image itself: drop the z step / z start options")


def read_manifest(path, *, min_slices: int = MIN_SLICES) -> Stack:
    """Read a stack manifest (formats.md, "Stack manifest (CSV)").

    The first non-blank line is the header; it must name the columns ``file`` and ``z_um``
    (``exposure_s`` optional), in any order, case-insensitive; other columns are ignored, cells
    are whitespace-trimmed.  ``file`` is relative to the manifest's folder or absolute.  Rows with
    the same ``z_um`` (to 1e-6 um) form one slice; two frames of a slice whose exposures agree to
    1 ppm are a duplicate (z, exposure) pair.  Where the ``exposure_s`` column is absent or
    a cell is empty, the exposure is the image's EXIF ExposureTime, else None.

    Only image headers are read (PNG IHDR, JPEG markers via PIL, TIFF tags via tifffile), in
    parallel threads; pixels are decoded later by :meth:`Stack.read`.  ``min_slices``: the fewest
    distinct z accepted (:func:`load_stack`).

    Raises
    ------
    InputError
        ``"<manifest>, row N: <problem>"`` (N = line number, header = line 1) for: a missing or
        unreadable image (the file named), images of different sizes, channel counts or bit depths
        (both files and sizes named), a missing header or column, a non-numeric or non-finite
        value, a non-positive exposure, duplicate (z, exposure) pairs, several images at one z
        without exposure times; and without a row: an unreadable or empty manifest, fewer than 3
        slices.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file" if not path.exists() else "is not a file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(path, "is not a UTF-8 text (CSV) file") from None
    except OSError as err:
        raise InputError(path, f"cannot be read ({err.strerror or err})") from None

    reader = csv.reader(text.splitlines(keepends=True))
    header, header_line = None, None
    records = []
    try:
        for rec in reader:
            cells = [c.strip() for c in rec]
            if not any(cells):
                continue
            if header is None:
                header, header_line = cells, reader.line_num
            else:
                records.append((reader.line_num, cells))
    except csv.Error as err:
        raise InputError(path, f"is not valid CSV ({err})", row=reader.line_num) from None
    if header is None:
        raise InputError(path, "empty manifest: no header and no image rows")
    cols = _manifest_columns(path, header, header_line)
    if not records:
        raise InputError(path, "empty manifest: a header but no image rows")

    base = path.parent
    parsed = []  # (line, cell_text, image_path, z, exposure or None)
    for line, cells in records:
        def cell(name):
            i = cols.get(name)
            return cells[i] if i is not None and i < len(cells) else ""

        name = cell("file")
        if not name:
            raise InputError(path, "no image file named (empty 'file' cell)", row=line)
        z = _parse_number(path, line, "z_um", cell("z_um"))
        exposure = None
        if "exposure_s" in cols and cell("exposure_s"):
            exposure = _parse_number(path, line, "exposure_s", cell("exposure_s"))
            if exposure <= 0:
                raise InputError(path, f"exposure_s must be positive, got {cell('exposure_s')}", row=line)
        img = _manifest_path(base, name)
        parsed.append((line, name, img, z, exposure))

    n_z = len({round(p[3], _Z_DECIMALS) for p in parsed})
    if n_z < min_slices:
        raise InputError(path, f"only {n_z} slice(s) (distinct z_um values); "
                               f"shape from focus needs at least {min_slices}")

    headers = _read_headers([(p[2], p[4] is None) for p in parsed])
    for (line, name, _img, _z, _e), hdr in zip(parsed, headers):
        if isinstance(hdr, _ImageError):
            raise InputError(path, f"image '{name}' {hdr}", row=line)

    ref = headers[0]
    ref_line, ref_name = parsed[0][0], parsed[0][1]
    for (line, name, _img, _z, _e), hdr in zip(parsed[1:], headers[1:]):
        problem = _mismatch(hdr, ref)
        if problem:
            got, want = problem
            raise InputError(path, f"image '{name}' is {got}, but '{ref_name}' (row {ref_line}) is {want}", row=line)

    items = []  # (line, name, frame)
    for (line, name, img, z, exposure), hdr in zip(parsed, headers):
        e = exposure if exposure is not None else hdr.exposure_s
        items.append((line, name, Frame(source=img, page=None, row=line, z_um=z, exposure_s=e)))
    slices = _group_slices(path, items, what=lambda line, name: f"row {line}")
    return Stack(source=path, slices=slices, height=ref.height, width=ref.width, channels=ref.channels,
                 dtype=ref.dtype, kind="manifest", z_from="manifest")


def _manifest_path(base: Path, name: str) -> Path:
    """The image path of a manifest cell: relative to the manifest's folder, or absolute.

    A manifest written on Windows may use backslashes; where the literal name does not exist on
    a POSIX system, the name with ``/`` separators is used instead.
    """
    img = Path(name).expanduser()
    if not img.is_absolute():
        img = base / img
    if os.sep == "/" and "\\" in name and not img.exists():
        alt = Path(name.replace("\\", "/")).expanduser()
        alt = alt if alt.is_absolute() else base / alt
        if alt.exists():
            return alt
    return img


def _manifest_columns(path, header, line) -> dict[str, int]:
    names = [h.lower() for h in header]
    cols: dict[str, int] = {}
    for i, n in enumerate(names):
        if n in ("file", "z_um", "exposure_s"):
            if n in cols:
                raise InputError(path, f"column '{n}' appears twice in the header", row=line)
            cols[n] = i
    missing = [n for n in ("file", "z_um") if n not in cols]
    if not missing:
        return cols
    found = ",".join(header)
    if len(header) == 1 and (";" in header[0] or "\t" in header[0]):
        raise InputError(path, f"the header '{found}' is not comma-separated; the manifest must be a "
                               f"comma-separated CSV", row=line)
    looks_like_data = any(_is_number(c) or Path(c).suffix.lower() in IMAGE_SUFFIXES for c in header)
    if len(missing) == 2 and looks_like_data:
        raise InputError(path, f"missing header: the first line must name the columns, e.g. "
                               f"'file,z_um,exposure_s' (found '{found}')", row=line)
    plural = "s" if len(missing) > 1 else ""
    names = ", ".join(repr(m) for m in missing)
    raise InputError(path, f"missing column{plural} {names} in the header (found '{found}')", row=line)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _parse_number(path, line, column, text) -> float:
    if text == "":
        raise InputError(path, f"missing {column} value", row=line)
    try:
        value = float(text)
    except ValueError:
        raise InputError(path, f"{column} '{text}' is not a number", row=line) from None
    if not math.isfinite(value):
        raise InputError(path, f"{column} '{text}' is not a finite number", row=line)
    return value


def _group_slices(source, items, what) -> list[Slice]:
    """Group (line, name, Frame) items into slices by z and validate exposures.

    ``what(line, name)`` names an item inside a message; errors are raised on ``source`` with the
    item's line as row (None for folders/TIFFs).
    """
    groups: dict[float, list] = {}
    for it in items:
        groups.setdefault(round(it[2].z_um, _Z_DECIMALS), []).append(it)
    hdr_stack = any(len(g) > 1 for g in groups.values())
    slices = []
    for key in sorted(groups):
        group = groups[key]
        z = group[0][2].z_um
        known = [it for it in group if it[2].exposure_s is not None]
        unknown = [it for it in group if it[2].exposure_s is None]
        if len(group) > 1 and unknown:
            line, name, fr = unknown[1] if not known else unknown[0]
            if not known:
                listed = ", ".join(what(i[0], i[1]) for i in group)
                raise _item_error(source, line, name,
                                  f"several images at z={_fmt(z)} µm ({listed}) but no exposure times: "
                                  f"give an exposure_s column or images with EXIF ExposureTime")
            raise _item_error(source, line, name,
                              f"no exposure time (no exposure_s value, no EXIF ExposureTime), "
                              f"but other images at z={_fmt(z)} µm have one")
        known.sort(key=lambda it: it[2].exposure_s)
        for a, b in zip(known, known[1:]):
            ea, eb = a[2].exposure_s, b[2].exposure_s
            if math.isclose(ea, eb, rel_tol=_EXPOSURE_RTOL, abs_tol=0.0):
                first, second = sorted((a, b), key=lambda it: (it[0] is None, it[0] or 0))
                raise _item_error(source, second[0], second[1],
                                  f"duplicate (z, exposure) pair: z={_fmt(z)} µm, exposure {_fmt(eb)} s "
                                  f"is also given by {what(first[0], first[1])}")
        frames = [it[2] for it in (known if not unknown else group)]
        slices.append(Slice(z_um=z, frames=frames))
    if hdr_stack:  # after the per-slice checks, whose messages are more specific
        for it in items:
            if it[2].exposure_s is None:
                raise _item_error(source, it[0], it[1],
                                  "no exposure time (no exposure_s value, no EXIF ExposureTime), but the stack is "
                                  "exposure-bracketed (other slices have several exposures): every image needs one")
    return slices


def _item_error(source, line, name, problem) -> InputError:
    if line is None:  # folder / TIFF: the item name is the file (or page) itself
        return InputError(source, f"{name}: {problem}" if name else problem)
    return InputError(source, f"image '{name}': {problem}", row=line)


def read_folder(path, z_step=None, z_start: float = 0.0, *, bracket: int | None = 1, pattern: str | None = None,
                min_slices: int = MIN_SLICES) -> Stack:
    """Read a folder of images, sorted by name in natural order (``image_2`` before ``image_10``).

    Parameters
    ----------
    path : str or Path
        The folder.  Files with a suffix in :data:`IMAGE_SUFFIXES` are used, hidden files skipped.
    z_step : float
        Stage step between consecutive slices, micrometres (required, non-zero; negative when the
        names run from high z to low z).
    z_start : float
        z of the first slice, micrometres.
    bracket : int or None
        Images per slice (keyword, default 1).  With ``bracket=n`` every n consecutive images
        form one exposure bracket; their exposure times must come from EXIF.  ``None``: found
        from the EXIF exposure times when they repeat a cycle of n distinct values
        (:func:`bracket_cycle`, e.g. 0.01, 0.04, 0.16, 0.01, 0.04, 0.16, ... is n = 3), else 1.
    pattern : str, optional
        Shell-style pattern the file names must match (keyword), e.g. ``"pcb_*.jpg"``.
    min_slices : int
        The fewest slices accepted (keyword, :func:`load_stack`).

    Slice k has z = ``z_start + k * z_step``.  Exposure times come from EXIF where present.
    Raises InputError naming the folder or the offending image.
    """
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, "no such folder" if not path.exists() else "is not a folder")
    step = _check_step(path, z_step, "a folder of images needs the stage step between images: give --z-step UM")
    z_start = _check_start(path, z_start)
    if bracket is not None:
        bracket = int(bracket)
        if bracket < 1:
            raise InputError(path, f"bracket must be at least 1 image per slice, got {bracket}")
    try:
        entries = list(path.iterdir())
    except OSError as err:
        raise InputError(path, f"cannot be listed ({err.strerror or err})") from None
    files = [
        p for p in entries
        if not p.name.startswith(".") and p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
        and (pattern is None or fnmatch.fnmatch(p.name, pattern))
    ]
    files.sort(key=lambda p: _natural_key(p.name))
    if not files:
        which = f" matching '{pattern}'" if pattern else f" ({', '.join(IMAGE_SUFFIXES)})"
        raise InputError(path, f"no images{which} in the folder")
    if bracket is not None and len(files) % bracket:
        raise InputError(path, f"{len(files)} images is not a whole number of brackets of {bracket}")
    if bracket is not None and len(files) // bracket < min_slices:
        raise InputError(path, f"only {len(files) // bracket} slice(s) ({len(files)} images); "
                               f"shape from focus needs at least {min_slices}")

    headers = _read_headers([(f, True) for f in files])
    for f, hdr in zip(files, headers):
        if isinstance(hdr, _ImageError):
            raise InputError(f, str(hdr))
    if bracket is None:
        bracket = bracket_cycle([h.exposure_s for h in headers], min_slices=min_slices)
        if len(files) // bracket < min_slices:
            raise InputError(path, f"only {len(files)} image(s); shape from focus needs at least {min_slices} slices")
    ref = headers[0]
    for f, hdr in zip(files[1:], headers[1:]):
        problem = _mismatch(hdr, ref)
        if problem:
            raise InputError(f, f"image is {problem[0]}, but {files[0].name} (the first image) is {problem[1]}")

    items = []
    for i, (f, hdr) in enumerate(zip(files, headers)):
        z = z_start + (i // bracket) * step
        items.append((None, f.name, Frame(source=f, page=None, row=None, z_um=z, exposure_s=hdr.exposure_s)))
    slices = _group_slices(path, items, what=lambda line, name: name)
    return Stack(source=path, slices=slices, height=ref.height, width=ref.width, channels=ref.channels,
                 dtype=ref.dtype, kind="folder", z_from="z_step")


def bracket_cycle(exposures, *, min_slices: int = MIN_SLICES) -> int:
    """The bracket size that a sequence of exposure times (s, in file order) repeats: the smallest
    ``n >= 2`` such that the times cycle through the same ``n`` distinct values (to 1 ppm) and
    there are at least ``min_slices`` whole cycles; 1 when there is none (one image per slice,
    e.g. a plain stack, or auto-exposure, whose times do not cycle) or a time is missing."""
    e = list(exposures)
    if not e or any(x is None for x in e):
        return 1
    for n in range(2, len(e) // max(1, min_slices) + 1):
        if len(e) % n:
            continue
        head = e[:n]
        if any(math.isclose(a, b, rel_tol=_EXPOSURE_RTOL) for i, a in enumerate(head) for b in head[i + 1:]):
            continue  # not n distinct times
        if all(math.isclose(x, head[i % n], rel_tol=_EXPOSURE_RTOL) for i, x in enumerate(e)):
            return n
    return 1


def _check_step(path, z_step, missing_message) -> float:
    if z_step is None:
        raise InputError(path, missing_message)
    try:
        step = float(z_step)
    except (TypeError, ValueError):
        raise InputError(path, f"the z step must be a number of micrometres, got {z_step!r}") from None
    if not math.isfinite(step) or step == 0:
        raise InputError(path, f"the z step must be a finite, non-zero number of micrometres, got {z_step!r}")
    return step


def _check_start(path, z_start) -> float:
    try:
        start = float(z_start)
    except (TypeError, ValueError):
        raise InputError(path, f"the z start must be a number of micrometres, got {z_start!r}") from None
    if not math.isfinite(start):
        raise InputError(path, f"the z start must be finite, got {z_start!r}")
    return start


def _natural_key(name: str):
    parts = re.split(r"(\d+)", name, flags=re.ASCII)
    return tuple(int(p) if i % 2 else p.casefold() for i, p in enumerate(parts)), name


def read_tiff_stack(path, z_step=None, z_start: float = 0.0, *, min_slices: int = MIN_SLICES) -> Stack:
    """Read a multi-page TIFF (plain, ImageJ hyperstack or OME-TIFF) as a focal stack.

    The first image series is used.  Its axes other than Y, X and samples (S, the RGB channels of
    a page) must be one z axis (whatever its letter: Z, or Q / I / T for a plain page sequence)
    and optionally a channel axis C, which holds the **exposures** of a bracket; C therefore needs
    exposure times, from OME ``Plane@ExposureTime``.

    z positions, by priority: ``z_start + k * z_step`` when ``z_step`` is given; else the OME
    planes' ``PositionZ`` (when given in a length unit); else ``z_start + k * step`` with the step
    from OME ``PhysicalSizeZ`` or the ImageJ ``spacing`` (converted to micrometres).  Without any
    of these the step is **required** (InputError), rather than silently taken as 1 um.

    Pages are decoded lazily from a file handle kept open by the stack (see :meth:`Stack.close`).
    """
    import tifffile

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file" if not path.exists() else "is not a file")
    z_start = _check_start(path, z_start)
    step = None if z_step is None else _check_step(path, z_step, "")
    try:
        tif = tifffile.TiffFile(path)
    except Exception as err:  # tifffile raises TiffFileError, ValueError, struct.error, ...
        raise InputError(path, f"is not a readable TIFF ({_short(err)})") from None
    with tif:
        try:
            layout = _tiff_layout(path, tif)
        except _ImageError as err:
            raise InputError(path, str(err)) from None

    axes, shape, page_index, height, width, channels, dtype, meta = layout
    z_ax = meta["z_axis"]
    c_ax = meta["c_axis"]
    n_z = shape[axes.index(z_ax)] if z_ax else 1
    n_c = shape[axes.index(c_ax)] if c_ax else 1
    if n_z < min_slices:
        raise InputError(path, f"only {n_z} slice(s) along z; shape from focus needs at least {min_slices}")

    # z positions
    if step is not None:
        z = z_start + step * np.arange(n_z)
        z_from = "z_step"
    elif meta["position_z"] is not None:
        z = meta["position_z"]
        z_from = "OME PositionZ"
    elif meta["step"] is not None:
        z = z_start + meta["step"] * np.arange(n_z)
        z_from = meta["step_from"]
    else:
        raise InputError(path, "its metadata gives no z spacing: give the stage step between pages with --z-step UM")

    exposures = meta["exposure"]  # (n_z, n_c) or None
    if n_c > 1 and exposures is None:
        raise InputError(path, f"has {n_c} channels (C axis) but no exposure times for them: hdrsff reads a TIFF's "
                               f"channels as an exposure bracket, which needs OME Plane ExposureTime")
    items = []
    for iz in range(n_z):
        for ic in range(n_c):
            ifd = page_index[iz][ic]
            e = None if exposures is None else exposures[iz][ic]
            name = f"page {ifd} (z index {iz}" + (f", channel {ic})" if n_c > 1 else ")")
            items.append((None, name, Frame(source=path, page=ifd, row=None, z_um=float(z[iz]), exposure_s=e)))
    if len({round(it[2].z_um, _Z_DECIMALS) for it in items}) < n_z:
        raise InputError(path, "two z indices have the same z position")
    slices = _group_slices(path, items, what=lambda line, name: name)
    return Stack(source=path, slices=slices, height=height, width=width, channels=channels, dtype=dtype,
                 kind="tiff", z_from=z_from, pixel_size_um=meta["pixel"], pixel_size_from=meta["pixel_from"])


def _square_pixel(x_um, y_um, scale: float = 1.0) -> float | None:
    """The pixel size (um) when x and y give the same positive size (within 1 %), else None: the
    mesh has one pixel size, and a guess for anisotropic pixels would put wrong micrometres in it."""
    if x_um is None or y_um is None or not (x_um > 0 and y_um > 0):
        return None
    if abs(x_um - y_um) > 0.01 * max(x_um, y_um):
        return None
    return float(0.5 * (x_um + y_um) * scale)


def _per_unit(tag) -> float | None:
    """Units per pixel from a TIFF X/YResolution tag (pixels per unit, a rational), else None."""
    try:
        num, den = tag.value
        return float(den) / float(num) if num else None
    except (AttributeError, TypeError, ValueError):
        return None


def _tiff_layout(path, tif):
    """Interpret a TiffFile's first series as (z, c) pages; raise _ImageError if unsupported."""
    if not tif.series:
        raise _ImageError("has no images")
    series = tif.series[0]
    key = series.keyframe
    page_shape = tuple(key.shape)
    page_axes = key.axes
    dtype = _supported_dtype(key.dtype)
    height, width, channels = _page_geometry(page_axes, page_shape)
    axes, shape = series.axes, tuple(series.shape)
    n_page_dims = len(page_shape)
    if axes[-n_page_dims:] != page_axes:
        raise _ImageError(f"has an unsupported layout (series axes {axes}, page axes {page_axes})")
    lead_axes, lead_shape = axes[:-n_page_dims], shape[:-n_page_dims]
    n_planes = int(np.prod(lead_shape)) if lead_shape else 1
    pages = list(series.pages)
    if len(pages) != n_planes or any(p is None for p in pages):
        raise _ImageError(f"has {n_planes} images stored in {len(pages)} pages; only one image per page is supported")
    if any(getattr(p, "parent", tif) is not tif for p in pages):
        raise _ImageError("is a multi-file OME-TIFF (pages in other files); only single-file stacks are supported")
    if not tif.is_ome and not tif.is_imagej and len(tif.series) > 1:
        # a plain multi-page TIFF whose pages differ: report the first page that differs
        for other in tif.series[1:]:
            k = other.keyframe
            if k is not None and not getattr(k, "is_reduced", False):
                h2, w2, c2 = _page_geometry(k.axes, tuple(k.shape))
                raise _ImageError(f"page {k.index} is {_describe(h2, w2, c2, k.dtype)}, but page {key.index} is "
                                  f"{_describe(height, width, channels, dtype)}")
    nonunit = [a for a, n in zip(lead_axes, lead_shape) if n > 1]
    c_axis = "C" if "C" in nonunit else None
    others = [a for a in nonunit if a != "C"]
    if len(others) > 1:
        raise _ImageError(f"has several stack axes ({lead_axes} = {lead_shape}); expected one z axis and "
                          f"optionally a channel (exposure) axis C")
    z_axis = others[0] if others else None
    n_z = lead_shape[lead_axes.index(z_axis)] if z_axis else 1
    n_c = lead_shape[lead_axes.index(c_axis)] if c_axis else 1
    page_index = [[0] * n_c for _ in range(n_z)]
    for i, page in enumerate(pages):
        idx = dict(zip(lead_axes, np.unravel_index(i, lead_shape))) if lead_shape else {}
        iz = int(idx[z_axis]) if z_axis else 0
        ic = int(idx[c_axis]) if c_axis else 0
        page_index[iz][ic] = int(page.index)

    meta = {"z_axis": z_axis, "c_axis": c_axis, "position_z": None, "step": None, "step_from": None, "exposure": None,
            "pixel": None, "pixel_from": None}
    if tif.is_ome and tif.ome_metadata:
        _ome_metadata(tif.ome_metadata, n_z, n_c, z_axis, meta)
    if tif.is_imagej:
        ij = tif.imagej_metadata or {}
        spacing, unit = ij.get("spacing"), str(ij.get("unit", "")).strip().lower()
        scale = _LENGTH_UM.get(unit)
        if meta["step"] is None and spacing is not None and scale is not None and math.isfinite(float(spacing)) \
                and float(spacing) != 0:
            meta["step"] = float(spacing) * scale
            meta["step_from"] = "ImageJ spacing"
        if meta["pixel"] is None and scale is not None:  # ImageJ: XResolution = pixels per unit
            meta["pixel"] = _square_pixel(*(_per_unit(key.tags.get(t)) for t in ("XResolution", "YResolution")),
                                          scale)
            meta["pixel_from"] = "ImageJ resolution" if meta["pixel"] else None
    return axes, shape, page_index, height, width, channels, dtype, meta


def _ome_metadata(xml_text, n_z, n_c, z_axis, meta):
    try:
        root = ET.fromstring(xml_text)
    except ET.ParseError:
        return
    pixels = next((el for el in root.iter() if el.tag.rsplit("}", 1)[-1] == "Pixels"), None)
    if pixels is None:
        return
    def length(axis):  # PhysicalSize<axis> in micrometres, or None
        v = pixels.get(f"PhysicalSize{axis}")
        u = _LENGTH_UM.get(pixels.get(f"PhysicalSize{axis}Unit", "µm").strip().lower())
        return float(v) * u if v is not None and u is not None and _is_number(v) and math.isfinite(float(v)) else None

    if meta.get("pixel") is None:
        meta["pixel"] = _square_pixel(length("X"), length("Y"))
        meta["pixel_from"] = "OME PhysicalSizeX" if meta["pixel"] else None
    step = length("Z")
    if step:
        meta["step"] = step
        meta["step_from"] = "OME PhysicalSizeZ"
    planes = [el for el in pixels if el.tag.rsplit("}", 1)[-1] == "Plane"]
    if not planes:
        return
    # the z index of a plane is TheZ, or TheT when the stack runs along T
    z_attr = "TheT" if z_axis == "T" else "TheZ"
    exposure = [[None] * n_c for _ in range(n_z)]
    position = [[] for _ in range(n_z)]
    for pl in planes:
        try:
            iz, ic = int(pl.get(z_attr, 0)), int(pl.get("TheC", 0))
        except ValueError:
            continue
        if not (0 <= iz < n_z and 0 <= ic < n_c):
            continue
        e, e_unit = pl.get("ExposureTime"), _TIME_S.get(pl.get("ExposureTimeUnit", "s").strip().lower())
        if e is not None and e_unit is not None and _is_number(e) and float(e) > 0 and math.isfinite(float(e)):
            exposure[iz][ic] = float(e) * e_unit
        p, p_unit = pl.get("PositionZ"), _LENGTH_UM.get(pl.get("PositionZUnit", "reference frame").strip().lower())
        if p is not None and p_unit is not None and _is_number(p) and math.isfinite(float(p)):
            position[iz].append(float(p) * p_unit)
    if all(e is not None for row in exposure for e in row):
        meta["exposure"] = exposure
    if all(position):
        meta["position_z"] = np.array([np.mean(p) for p in position], dtype=np.float64)


# --------------------------------------------------------------------------------------------
# OME-Zarr
# --------------------------------------------------------------------------------------------
_ZARR_MARKERS = (".zattrs", ".zgroup", "zarr.json")


def is_zarr(path) -> bool:
    """Whether the folder ``path`` is a Zarr group (OME-Zarr / OME-NGFF: v2 ``.zattrs`` or
    ``.zgroup``, v3 ``zarr.json``)."""
    p = Path(path)
    return p.is_dir() and any((p / m).is_file() for m in _ZARR_MARKERS)


@dataclass(frozen=True)
class _ZarrLayout:
    image: object  # the zarr array of the full-resolution level
    axes: tuple  # its axis names, lower case ("t", "c", "z", "y", "x")
    n_z: int
    n_c: int
    step_um: float | None  # the z scale in micrometres, when its unit is a length
    pixel_um: float | None  # the y and x scale in micrometres, when equal and in a length unit
    ome_xml: str | None  # OME/METADATA.ome.xml of a bioformats2raw layout (exposure times, z positions)
    dataset: str  # the level's path inside the store, for messages


def _zarr_layout(path: Path) -> _ZarrLayout:
    """Open an OME-Zarr image (the group holding ``multiscales``, or a bioformats2raw root whose
    first image is ``0``) and interpret its first (full-resolution) level; raise _ImageError."""
    try:
        import zarr
    except ImportError:  # pragma: no cover - a dependency; kept for a clear message
        raise _ImageError("is an OME-Zarr, and reading it needs the zarr package (pip install zarr)") from None
    try:
        root = zarr.open_group(str(path), mode="r")
        attrs = dict(root.attrs)
        ome = attrs.get("ome", attrs)  # OME-Zarr 0.5 (Zarr v3) nests its metadata under "ome"
        group, where = root, path
        if "multiscales" not in ome and ("bioformats2raw.layout" in ome or "0" in root):
            group, where = root["0"], path / "0"
            attrs = dict(group.attrs)
            ome = attrs.get("ome", attrs)
    except Exception as err:
        raise _ImageError(f"cannot be opened as OME-Zarr ({_short(err)})") from None
    ms = ome.get("multiscales")
    if not ms or not isinstance(ms, list) or not ms[0].get("datasets"):
        raise _ImageError("is a Zarr group without OME-Zarr multiscales metadata (axes and datasets)")
    m = ms[0]
    raw_axes = m.get("axes") or []
    names = tuple(str(a.get("name") if isinstance(a, dict) else a).lower() for a in raw_axes)
    units = [a.get("unit") if isinstance(a, dict) else None for a in raw_axes]
    ds = m["datasets"][0]
    try:
        image = group[ds["path"]]
    except Exception as err:
        raise _ImageError(f"has no array {ds.get('path')!r} for its first level ({_short(err)})") from None
    shape = tuple(int(n) for n in image.shape)
    if len(names) != len(shape):
        raise _ImageError(f"has axes {list(names)} for an array of {len(shape)} dimensions")
    unknown = [a for a in names if a not in ("t", "c", "z", "y", "x")]
    if unknown or "y" not in names or "x" not in names or len(set(names)) != len(names):
        raise _ImageError(f"has axes {list(names)}; hdrsff reads t, c, z, y, x (z the focal axis, c exposures)")
    size = dict(zip(names, shape))
    if size.get("t", 1) > 1:
        raise _ImageError(f"has {size['t']} time points; a focal stack is one (z along 'z')")
    scale = [1.0] * len(shape)
    for tr in list(ds.get("coordinateTransformations") or []) + list(m.get("coordinateTransformations") or []):
        if tr.get("type") == "scale" and len(tr.get("scale", [])) == len(shape):
            scale = [a * float(b) for a, b in zip(scale, tr["scale"])]

    def length(axis):  # the axis' scale in micrometres, or None
        k = names.index(axis)
        unit = _LENGTH_UM.get(str(units[k]).strip().lower()) if units[k] else None
        return scale[k] * unit if unit is not None and math.isfinite(scale[k]) and scale[k] != 0 else None

    step = length("z") if "z" in names else None
    pixel = _square_pixel(length("x"), length("y"))
    xml = None
    for cand in (where / "OME" / "METADATA.ome.xml", where.parent / "OME" / "METADATA.ome.xml"):
        if cand.is_file():
            xml = cand.read_text(encoding="utf-8", errors="replace")
            break
    return _ZarrLayout(image, names, size.get("z", 1), size.get("c", 1), step, pixel, xml,
                       str(where.relative_to(path) / ds["path"]))


def read_zarr_stack(path, z_step=None, z_start: float = 0.0, *, min_slices: int = MIN_SLICES) -> Stack:
    """Read an OME-Zarr image (OME-NGFF 0.4 on Zarr v2, or 0.5 on Zarr v3) as a focal stack.

    The full-resolution level (the first dataset of the first ``multiscales``) is used, read plane
    by plane as the pipeline asks (chunked, never whole: with ``--stream`` a stack larger than the
    memory is measured slice by slice).  Axes by name: ``z`` the focal axis, ``c`` the
    **exposures** of a bracket (as in :func:`read_tiff_stack`: they need exposure times, from
    the OME-XML ``Plane@ExposureTime`` that bioformats2raw writes to ``OME/METADATA.ome.xml``),
    ``t`` of size 1, ``y`` and ``x``.  A bioformats2raw root (``bioformats2raw.layout``) is read
    through its first image, ``0``.

    z positions, by priority: ``z_start + k * z_step`` when ``z_step`` is given; else the
    OME-XML planes' ``PositionZ``; else ``z_start + k * scale_z`` with the z scale of the
    coordinate transformations in its axis unit (converted to micrometres).  Without a length unit
    on z the step is **required** (InputError).
    """
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, "no such folder" if not path.exists() else "is not an OME-Zarr folder")
    z_start = _check_start(path, z_start)
    step = None if z_step is None else _check_step(path, z_step, "")
    try:
        lay = _zarr_layout(path)
        dtype = _supported_dtype(lay.image.dtype)
    except _ImageError as err:
        raise InputError(path, str(err)) from None
    if lay.n_z < min_slices:
        raise InputError(path, f"only {lay.n_z} slice(s) along z; shape from focus needs at least {min_slices}")
    meta = {"position_z": None, "step": None, "step_from": None, "exposure": None, "pixel": None, "pixel_from": None}
    if lay.ome_xml:
        _ome_metadata(lay.ome_xml, lay.n_z, lay.n_c, "Z", meta)
    if meta["pixel"] is None and lay.pixel_um is not None:
        meta["pixel"], meta["pixel_from"] = lay.pixel_um, "OME-Zarr scale"
    if step is not None:
        z, z_from = z_start + step * np.arange(lay.n_z), "z_step"
    elif meta["position_z"] is not None:
        z, z_from = meta["position_z"], "OME PositionZ"
    elif lay.step_um is not None:
        z, z_from = z_start + lay.step_um * np.arange(lay.n_z), "OME-Zarr scale"
    else:
        raise InputError(path, "its z axis has no length unit: give the stage step between slices with --z-step UM")
    exposures = meta["exposure"]
    if lay.n_c > 1 and exposures is None:
        raise InputError(path, f"has {lay.n_c} channels (c axis) but no exposure times for them: hdrsff reads an "
                               f"OME-Zarr's channels as an exposure bracket, which needs OME/METADATA.ome.xml with "
                               f"Plane ExposureTime")
    items = []
    for iz in range(lay.n_z):
        for ic in range(lay.n_c):
            e = None if exposures is None else exposures[iz][ic]
            name = f"plane (z index {iz}" + (f", channel {ic})" if lay.n_c > 1 else ")")
            items.append((None, name, Frame(source=path, page=iz * lay.n_c + ic, row=None, z_um=float(z[iz]),
                                            exposure_s=e)))
    if len({round(it[2].z_um, _Z_DECIMALS) for it in items}) < lay.n_z:
        raise InputError(path, "two z indices have the same z position")
    slices = _group_slices(path, items, what=lambda line, name: name)
    size = dict(zip(lay.axes, lay.image.shape))
    stack = Stack(source=path, slices=slices, height=int(size["y"]), width=int(size["x"]), channels=1, dtype=dtype,
                  kind="zarr", z_from=z_from, pixel_size_um=meta["pixel"], pixel_size_from=meta["pixel_from"])
    stack._tiffs[path] = _ZarrSource(path, lay)
    return stack


class _ZarrSource:
    """An OME-Zarr image's full-resolution level, read one (z, c) plane at a time (thread-safe reads)."""

    def __init__(self, path: Path, layout: _ZarrLayout | None = None):
        self.layout = layout or _zarr_layout(path)

    def read(self, index: int) -> np.ndarray:
        lay = self.layout
        iz, ic = divmod(int(index), lay.n_c)
        at = {"t": 0, "z": iz, "c": ic, "y": slice(None), "x": slice(None)}
        try:
            arr = np.asarray(lay.image[tuple(at[a] for a in lay.axes)])
        except Exception as err:
            raise _ImageError(f"cannot be read from {lay.dataset} ({_short(err)})") from None
        return np.ascontiguousarray(arr if arr.dtype.kind != "f" else arr.astype(np.float32))

    def close(self):
        pass


# --------------------------------------------------------------------------------------------
# image headers and decoding
# --------------------------------------------------------------------------------------------
class _ImageError(Exception):
    """Internal: a problem with one image file; the caller adds the file / row context."""


@dataclass(frozen=True)
class _Header:
    height: int
    width: int
    channels: int
    dtype: np.dtype
    exposure_s: float | None = None


def _describe(h, w, c, dtype, parts=("size", "colour", "depth")) -> str:
    dt = np.dtype(dtype)
    text = {
        "size": f"{w}x{h} pixels (width x height)",
        "colour": "grey" if c == 1 else "RGB",
        "depth": "float" if dt.kind == "f" else f"{dt.itemsize * 8}-bit",
    }
    return ", ".join(text[p] for p in parts)


def _mismatch(hdr: _Header, ref: _Header):
    """(this, reference) descriptions of what differs in size / channels / dtype, or None."""
    parts = []
    if (hdr.height, hdr.width) != (ref.height, ref.width):
        parts.append("size")
    if hdr.channels != ref.channels:
        parts.append("colour")
    if np.dtype(hdr.dtype) != np.dtype(ref.dtype):
        parts.append("depth")
    if not parts:
        return None
    return (_describe(hdr.height, hdr.width, hdr.channels, hdr.dtype, parts),
            _describe(ref.height, ref.width, ref.channels, ref.dtype, parts))


def _read_headers(requests) -> list:
    """Headers of [(path, want_exposure)], in parallel; a failed one is returned as its _ImageError."""
    def one(req):
        try:
            return _image_header(*req)
        except _ImageError as err:
            return err

    if len(requests) <= 1:
        return [one(r) for r in requests]
    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1, len(requests))) as pool:
        return list(pool.map(one, requests))


def _open_magic(path: Path) -> bytes:
    if not path.exists():
        raise _ImageError("not found")
    if path.is_dir():
        raise _ImageError("is a folder, not an image file")
    try:
        with open(path, "rb") as fh:
            return fh.read(33)
    except OSError as err:
        raise _ImageError(f"cannot be read ({err.strerror or err})") from None


def _image_header(path: Path, want_exposure: bool = False) -> _Header:
    """Size, channels, dtype (and EXIF exposure if asked) of one image, without decoding pixels."""
    path = Path(path)
    head = _open_magic(path)
    if head.startswith(_PNG_SIGNATURE):
        if len(head) < 33 or head[12:16] != b"IHDR":
            raise _ImageError("is not a valid PNG (truncated or missing IHDR)")
        width = int.from_bytes(head[16:20], "big")
        height = int.from_bytes(head[20:24], "big")
        bit_depth, colour = head[24], head[25]
        if colour not in (0, 2, 3, 4, 6):
            raise _ImageError(f"is not a valid PNG (colour type {colour})")
        channels = 1 if colour in (0, 4) else 3
        dtype = np.dtype(np.uint16 if bit_depth == 16 else np.uint8)
        exposure = _pil_exposure(path, png=True) if want_exposure else None
        return _Header(height, width, channels, dtype, exposure)
    if head[:4] in _TIFF_MAGICS:
        return _tiff_header(path, want_exposure)
    if head.startswith(_JPEG_MAGIC):
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as im:
                width, height = im.size
                mode = im.mode
                exposure = _exif_exposure(im.getexif()) if want_exposure else None
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
            raise _ImageError(f"is not a readable JPEG ({_short(err)})") from None
        channels = 1 if mode in ("L", "1", "I", "F") else 3
        return _Header(height, width, channels, np.dtype(np.uint8), exposure)
    # any other format OpenCV decodes (BMP, PNM, WebP, ...): decode once to learn its header
    arr = _decode_file(path)
    exposure = _pil_exposure(path, png=False) if want_exposure else None
    return _Header(arr.shape[0], arr.shape[1], 1 if arr.ndim == 2 else arr.shape[2], arr.dtype, exposure)


def _pil_exposure(path: Path, png: bool) -> float | None:
    from PIL import Image

    try:
        with Image.open(path) as im:
            if png and "exif" not in im.info:  # getexif() would decode a PNG to look after IDAT
                return None
            return _exif_exposure(im.getexif())
    except Exception:  # EXIF is optional: an unreadable EXIF block is no exposure time
        return None


def _exif_exposure(exif) -> float | None:
    try:
        value = exif.get_ifd(_EXIF_IFD).get(_EXPOSURE_TIME)
    except Exception:
        value = None
    if value is None:
        value = exif.get(_EXPOSURE_TIME)
    return _positive(value)


def _positive(value) -> float | None:
    """An EXIF / TIFF rational or number as a positive finite float, else None."""
    try:
        if isinstance(value, (tuple, list)) and len(value) == 2:
            value = value[0] / value[1]
        elif isinstance(value, (tuple, list)) and len(value) == 1:
            value = value[0]
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def _supported_dtype(dtype) -> np.dtype:
    dt = np.dtype(dtype)
    if dt in (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32)):
        return dt
    if dt.kind == "f":
        return np.dtype(np.float32)  # float16 / float64 pages are read as float32
    raise _ImageError(f"has unsupported samples ({dt.name}); use 8- or 16-bit unsigned, or float")


def _page_geometry(axes: str, shape: tuple) -> tuple[int, int, int]:
    """(height, width, channels) of a TIFF page with axes YX, YXS or SYX."""
    dims = dict(zip(axes, shape))
    if set(axes) - set("YXS") or "Y" not in dims or "X" not in dims:
        raise _ImageError(f"has pages with unsupported axes {axes}")
    s = dims.get("S", 1)
    if s not in (1, 2, 3, 4):
        raise _ImageError(f"has {s} samples per pixel; expected grey, grey+alpha, RGB or RGBA")
    return dims["Y"], dims["X"], 1 if s <= 2 else 3


def _tiff_header(path: Path, want_exposure: bool) -> _Header:
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            if not tif.series:
                raise _ImageError("is a TIFF without images")
            series = tif.series[0]
            key = series.keyframe
            n_images = int(np.prod(series.shape[: len(series.shape) - len(key.shape)] or (1,)))
            extra = [s for s in tif.series[1:] if not getattr(s.keyframe, "is_reduced", False)]
            if n_images > 1 or extra:
                raise _ImageError(f"is a multi-page TIFF ({max(n_images, len(tif.series))} images); "
                                  f"here it must hold one image (a multi-page TIFF is a stack by itself)")
            height, width, channels = _page_geometry(key.axes, tuple(key.shape))
            dtype = _supported_dtype(key.dtype)
            exposure = None
            if want_exposure:
                page = tif.pages[0]
                tag = page.tags.get("ExposureTime")
                exposure = _positive(tag.value) if tag is not None else None
                exif = page.tags.get("ExifTag")
                if exposure is None and exif is not None and isinstance(exif.value, dict):
                    exposure = _positive(exif.value.get("ExposureTime"))
    except _ImageError:
        raise
    except Exception as err:
        raise _ImageError(f"is not a readable TIFF ({_short(err)})") from None
    return _Header(height, width, channels, dtype, exposure)


def _tiff_page_to_image(arr: np.ndarray, axes: str) -> np.ndarray:
    """Page array with axes YX / YXS / SYX -> (H, W) or (H, W, 3), alpha dropped, float as float32."""
    if axes.startswith("S"):
        arr = np.moveaxis(arr, 0, -1)
    if arr.ndim == 3:
        arr = arr[..., 0] if arr.shape[2] <= 2 else arr[..., :3]
    if arr.dtype.kind == "f" and arr.dtype != np.float32:
        arr = arr.astype(np.float32)
    else:
        _supported_dtype(arr.dtype)
    return np.ascontiguousarray(arr)


def _decode_file(path: Path) -> np.ndarray:
    """Decode one image file: native dtype, (H, W) or (H, W, 3) RGB, alpha dropped."""
    import cv2

    path = Path(path)
    head = _open_magic(path)
    if head[:4] in _TIFF_MAGICS:
        import tifffile

        try:
            with tifffile.TiffFile(path) as tif:
                series = tif.series[0]
                key = series.keyframe
                if int(np.prod(series.shape[: len(series.shape) - len(key.shape)] or (1,))) > 1:
                    raise _ImageError("is a multi-page TIFF; expected one image")
                arr = key.asarray()
                axes = key.axes
        except _ImageError:
            raise
        except Exception as err:
            raise _ImageError(f"cannot be decoded as TIFF ({_short(err)})") from None
        return _tiff_page_to_image(arr, axes)
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError as err:
        raise _ImageError(f"cannot be read ({err.strerror or err})") from None
    arr = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if arr is None:
        raise _ImageError("cannot be decoded (not an image, truncated, or an unsupported format)")
    if arr.dtype not in (np.uint8, np.uint16, np.float32):
        raise _ImageError(f"has unsupported samples ({arr.dtype.name}); use 8- or 16-bit unsigned")
    if arr.ndim == 3:
        n = arr.shape[2]
        if n == 4:
            arr = cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB)
        elif n == 3:
            arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
        elif n == 1:
            arr = arr[..., 0]
        else:
            raise _ImageError(f"has {n} channels; expected grey, RGB or RGBA")
        # a grey+alpha PNG decodes as BGRA with B = G = R: keep it grey
        if arr.ndim == 3 and buf[:8].tobytes() == _PNG_SIGNATURE and buf.size > 25 and buf[25] == 4:
            arr = arr[..., 0]
    return np.ascontiguousarray(arr)


def _equal_channels(arr: np.ndarray) -> bool:
    return arr.shape[2] >= 1 and all(np.array_equal(arr[..., 0], arr[..., c]) for c in range(1, arr.shape[2]))


class _TiffSource:
    """An open multi-page TIFF shared by reader threads (tifffile's file lock serialises reads)."""

    def __init__(self, path: Path):
        import tifffile

        try:
            self.tif = tifffile.TiffFile(path)
        except Exception as err:
            raise _ImageError(f"cannot be opened as TIFF ({_short(err)})") from None
        self.tif.filehandle.set_lock(True)
        self.lock = self.tif.filehandle.lock

    def read(self, index: int) -> np.ndarray:
        try:
            with self.lock:
                page = self.tif.pages[index]
            arr = page.asarray(lock=self.lock, maxworkers=1)
        except Exception as err:
            raise _ImageError(f"cannot be decoded ({_short(err)})") from None
        return _tiff_page_to_image(arr, page.axes)

    def close(self):
        self.tif.close()


def _close_tiffs(tiffs: dict):
    for src in list(tiffs.values()):
        with contextlib.suppress(Exception):
            src.close()
    tiffs.clear()


def read_image(path) -> np.ndarray:
    """Read one image file: PNG, TIFF or JPEG (and what else OpenCV decodes), 8 or 16 bit.

    Returns the native dtype (uint8 / uint16; float32 for a float TIFF), ``(H, W)`` for grey or
    ``(H, W, 3)`` in RGB order; an alpha channel is dropped, a grey+alpha image stays grey.
    JPEG EXIF orientation is not applied (pixels as stored).  Decoding: ``cv2.imdecode`` with
    ``IMREAD_UNCHANGED`` (BGR converted to RGB), TIFF with tifffile.

    Raises InputError naming the file when it is missing, unreadable or cannot be decoded.
    """
    path = Path(path)
    try:
        return _decode_file(path)
    except _ImageError as err:
        raise InputError(path, str(err)) from None


# --------------------------------------------------------------------------------------------
# conversions
# --------------------------------------------------------------------------------------------
def _scale(dtype) -> float:
    dt = np.dtype(dtype)
    if dt == np.bool_:
        return 1.0
    if dt.kind == "u" or dt.kind == "i":
        return 1.0 / np.iinfo(dt).max
    if dt.kind == "f":
        return 1.0
    raise TypeError(f"unsupported image dtype {dt}")


def to_gray(image) -> np.ndarray:
    """Luminance of an image as float32.

    Integer images are scaled by their dtype's maximum (uint8 / 255, uint16 / 65535) to [0, 1];
    float images are not scaled (radiance stays radiance).  Colour ``(H, W, 3)`` (RGB order; a 4th
    alpha channel is ignored) becomes ``0.2989 R + 0.5870 G + 0.1140 B``, the weights of MATLAB's
    ``rgb2gray`` that Pertuz's ``fmeasure`` uses (focus_measures.md, "I"); grey ``(H, W)`` is only
    scaled.  Deviation: Pertuz rounds ``rgb2gray`` of uint8 back to uint8 before ``im2double``; we
    keep the full float precision (and 16-bit data).  The weights are used as published, so they
    sum to 0.9999 (white -> 0.9999).
    """
    import cv2

    img = np.asarray(image)
    scale = _scale(img.dtype)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 2:
        out = img.astype(np.float32)  # always a new array
        if scale != 1.0:
            out *= np.float32(scale)
        return out
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"to_gray expects (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got shape {img.shape}")
    rgb = np.ascontiguousarray(img[..., :3], dtype=np.float32)
    m = np.array([LUMA_WEIGHTS], dtype=np.float64) * scale
    return cv2.transform(rgb, m.astype(np.float32))


def to_float(image) -> np.ndarray:
    """The image as float32, channels kept: integer dtypes scaled by their maximum to [0, 1]
    (uint8 / 255, uint16 / 65535); float images converted to float32 unscaled."""
    img = np.asarray(image)
    scale = _scale(img.dtype)
    out = img.astype(np.float32)
    if scale != 1.0:
        out *= np.float32(scale)
    return out


# --------------------------------------------------------------------------------------------
# atomic output
# --------------------------------------------------------------------------------------------
@contextlib.contextmanager
def atomic_path(path):
    """Context manager yielding a temporary path beside ``path``; renamed onto ``path`` on success.

    The temporary name is ``.<name>.tmp-<random><suffix>`` in the same folder (so the rename is
    atomic and writers that look at the extension still work), e.g. ``.depth.tiff.tmp-1a2b3c4d.tiff``.
    When the body completes, the file is flushed to disk and ``os.replace``-d onto ``path``; when
    it raises, the temporary file is deleted and ``path`` -- if it existed -- is left untouched.
    The destination folder is created if needed.  Raises HdrsffError when the folder cannot be
    created, the body wrote no file, or the rename fails.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise HdrsffError(f"{path.parent}: cannot create the output folder ({err.strerror or err})") from None
    tmp = path.with_name(f".{path.name}.tmp-{secrets.token_hex(4)}{path.suffix}")
    try:
        yield tmp
        if not tmp.is_file():
            raise HdrsffError(f"{path}: nothing was written")
        try:
            fd = os.open(tmp, os.O_RDONLY | getattr(os, "O_BINARY", 0))
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, path)
        except OSError as err:
            raise HdrsffError(f"{path}: cannot write ({err.strerror or err})") from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def _writing(path):
    """atomic_path, with OSErrors of the writer reported as one-line HdrsffErrors."""
    with atomic_path(path) as tmp:
        try:
            yield tmp
        except OSError as err:
            raise HdrsffError(f"{path}: cannot write ({err.strerror or err})") from None


def write_tiff(path, array, *, resolution_um: float | None = None, description: str | None = None) -> Path:
    """Write an image or map as an uncompressed TIFF, atomically (via :func:`atomic_path`).

    Parameters
    ----------
    array : ndarray
        ``(H, W)`` or ``(H, W, 3|4)`` (RGB order).  Float data are written as float32 (depth,
        reliability; NaN kept), uint8 / uint16 as they are (e.g. a 16-bit all-in-focus image).
    resolution_um : float, optional
        Pixel size in micrometres, stored as X/YResolution in pixels per centimetre.
    description : str, optional
        Stored in the ImageDescription tag (tifffile's own JSON description is not written).
    """
    import tifffile

    arr = np.asarray(array)
    if arr.dtype.kind == "f":
        arr = arr.astype(np.float32, copy=False)
    elif arr.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"write_tiff writes float32, uint8 or uint16 data, not {arr.dtype}")
    if arr.ndim == 2:
        photometric = "minisblack"
    elif arr.ndim == 3 and arr.shape[2] in (3, 4):
        photometric = "rgb"
    else:
        raise ValueError(f"write_tiff expects (H, W) or (H, W, 3|4), got shape {arr.shape}")
    kwargs = {}
    if resolution_um is not None:
        r = float(resolution_um)
        if not (math.isfinite(r) and r > 0):
            raise ValueError(f"resolution_um must be positive, got {resolution_um!r}")
        kwargs.update(resolution=(1e4 / r, 1e4 / r), resolutionunit="CENTIMETER")
    if arr.ndim == 3 and arr.shape[2] == 4:
        kwargs["extrasamples"] = ("unassalpha",)
    path = Path(path)
    with _writing(path) as tmp:
        tifffile.imwrite(tmp, np.ascontiguousarray(arr), photometric=photometric, description=description,
                         metadata=None, **kwargs)
    return path


def write_tiff_stack(path, stack, *, description: str | None = None) -> Path:
    """Write a stack ``(P, H, W)`` or ``(P, H, W, 3)`` as a multi-page TIFF (one page per slice, float32 /
    uint8 / uint16 as for :func:`write_tiff`), atomically.  :func:`read_tiff_stack` reads it back."""
    import tifffile

    arr = np.asarray(stack)
    if arr.dtype.kind == "f":
        arr = arr.astype(np.float32, copy=False)
    elif arr.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"write_tiff_stack writes float32, uint8 or uint16 data, not {arr.dtype}")
    if not (arr.ndim == 3 or (arr.ndim == 4 and arr.shape[3] == 3)):
        raise ValueError(f"write_tiff_stack expects (P, H, W) or (P, H, W, 3), got shape {arr.shape}")
    path = Path(path)
    with _writing(path) as tmp:
        with tifffile.TiffWriter(tmp) as tw:
            for page in arr:
                tw.write(np.ascontiguousarray(page), photometric="rgb" if arr.ndim == 4 else "minisblack",
                         description=description, metadata=None)
    return path


def write_png(path, array) -> Path:
    """Write a uint8 or uint16 PNG, grey ``(H, W)`` or colour ``(H, W, 3|4)`` in RGB(A) order,
    atomically (``cv2.imencode`` then one write through :func:`atomic_path`).  A boolean array is
    written as 0 / 255 (a mask)."""
    import cv2

    arr = np.asarray(array)
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8) * np.uint8(255)
    if arr.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"write_png writes uint8 or uint16 data, not {arr.dtype}")
    if arr.ndim == 3 and arr.shape[2] == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    elif arr.ndim == 3 and arr.shape[2] == 4:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGBA2BGRA)
    elif arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    elif arr.ndim != 2:
        raise ValueError(f"write_png expects (H, W) or (H, W, 3|4), got shape {arr.shape}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr))
    if not ok:
        raise HdrsffError(f"{path}: PNG encoding failed")
    path = Path(path)
    with _writing(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(buf.tobytes())
    return path


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        items = sorted(obj, key=repr) if isinstance(obj, (set, frozenset)) else obj
        return [_jsonable(v) for v in items]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    if isinstance(obj, (Path, np.dtype)):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if not f.name.startswith("_")})
    if isinstance(obj, complex):
        return [_jsonable(obj.real), _jsonable(obj.imag)]
    return str(obj)


def write_json(path, obj) -> Path:
    """Write ``obj`` as UTF-8 JSON with indent 2, atomically.

    numpy scalars and arrays become numbers and lists, Paths and dtypes strings, dataclasses
    dicts (public fields), sets sorted lists; NaN and infinities become ``null`` so the file is
    strict JSON.
    """
    text = json.dumps(_jsonable(obj), indent=2, ensure_ascii=False, allow_nan=False) + "\n"
    path = Path(path)
    with _writing(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
    return path


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------
def _rel(p: Path, base: Path) -> str:
    try:
        return str(Path(p).relative_to(base))
    except ValueError:
        return str(p)


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def _short(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    msg = text[0] if text else type(err).__name__
    return msg[:200]
