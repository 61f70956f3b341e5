"""Result output: TIFF, PNG and JSON files, written atomically.

:func:`atomic_path` yields a temporary file in the destination folder and renames it onto the
destination only once it is complete, so a failed run never leaves a half-written file nor
destroys an earlier result; :func:`write_tiff`, :func:`write_tiff_stack`, :func:`write_png` and
:func:`write_json` all write through it.  Problems raise :class:`hdrsff.errors.HdrsffError` with a
one-line message naming the file.  tifffile and OpenCV are imported only when writing.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import secrets
from pathlib import Path

import numpy as np

from ..errors import HdrsffError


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


def replace_folder(tmp, out) -> Path:
    """Move the complete folder ``tmp`` onto ``out`` (a sibling): an existing ``out`` is first moved
    aside, then deleted once ``tmp`` is in its place, so that a failure leaves one or the other
    whole, never a mixture.  Returns ``out``."""
    import shutil
    import tempfile

    tmp, out = Path(tmp), Path(out)
    if out.exists():
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        else:
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, trash / "old")
            os.replace(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
            return out
    os.replace(tmp, out)
    return out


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
