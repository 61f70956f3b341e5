"""The stack model -- :class:`Frame`, :class:`Slice`, :class:`Stack` -- and the slice building
that the readers share.

A :class:`Stack` is validated from image headers only; its pixels are decoded on demand by
:meth:`Stack.read` and :meth:`Stack.iter_slices` (a thread pool a few slices ahead, never the whole
stack at once).  :func:`_group_slices` groups a reader's frames into slices by z and checks their
exposure times; :func:`_check_step` and :func:`_check_start` check the z step and z start of the
readers whose z positions come from a step.
"""
from __future__ import annotations

import math
import os
import threading
import weakref
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import _EXPOSURE_RTOL, _Z_DECIMALS, _ImageError, _fmt, _rel
from .images import _decode_file, _describe, _equal_channels
from .planes import _TiffSource, _ZarrSource, _close_tiffs


_BIT_DEPTH = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16, np.dtype(np.float32): 32}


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
# building slices from the frames of a reader
# --------------------------------------------------------------------------------------------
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
