"""Image files: headers, decoding, and conversion to float.

:func:`_image_header` reads an image's size, channels, bit depth and EXIF exposure time without
decoding its pixels (PNG IHDR, JPEG via PIL, TIFF tags via tifffile); :func:`_read_headers` reads
many in parallel threads, which is how the readers validate a stack of many frames quickly.
:func:`read_image` (:func:`_decode_file` underneath) decodes one file to ``(H, W)`` grey or
``(H, W, 3)`` RGB in its native dtype, alpha dropped.  :func:`to_gray` and :func:`to_float` turn
such an array into float32, integer data scaled to [0, 1].

OpenCV, tifffile and PIL are imported only inside the functions that use them.
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import _ImageError, _short


#: File suffixes taken as images when reading a folder (case-insensitive).
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".pnm", ".webp")
_TIFF_SUFFIXES = (".tif", ".tiff")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_TIFF_MAGICS = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
_JPEG_MAGIC = b"\xff\xd8\xff"
_EXIF_IFD = 0x8769
_EXPOSURE_TIME = 0x829A


# --------------------------------------------------------------------------------------------
# headers (size, channels, bit depth, exposure time) without decoding pixels
# --------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------
# decoding
# --------------------------------------------------------------------------------------------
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
#: Luminance weights of MATLAB's ``rgb2gray`` as used by Pertuz's ``fmeasure`` (focus_measures.md, "I").
LUMA_WEIGHTS = (0.2989, 0.5870, 0.1140)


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
