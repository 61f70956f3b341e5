"""Frames stored as planes of one container: a multi-page TIFF, or an OME-Zarr image.

A :class:`~hdrsff.io.stack.Stack` of kind ``"tiff"`` or ``"zarr"`` keeps one open source per file
and reads a frame's page (plane) through it: :class:`_TiffSource` shares an open ``TiffFile``
between the reader threads, :class:`_ZarrSource` reads one (z, c) plane of an OME-Zarr image's
full-resolution level.  :func:`_zarr_layout` opens an OME-Zarr and interprets its multiscales
metadata (axes, scales and units, the bioformats2raw layout); it is here, below the stack, because
a stack reopens its source after :meth:`~hdrsff.io.stack.Stack.close` or unpickling.  tifffile and
zarr are imported only when a source is opened.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .common import _ImageError, _short
from .images import _tiff_page_to_image
from .ome import _LENGTH_UM, _square_pixel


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


def _close_tiffs(tiffs: dict):
    for src in list(tiffs.values()):
        with contextlib.suppress(Exception):
            src.close()
    tiffs.clear()
