"""The CSV manifest reader (:func:`read_manifest`): a header naming the columns ``file``,
``z_um`` and optionally ``exposure_s``, then one row per image (formats.md, "Stack manifest (CSV)").

Every message names the manifest and the row: ``"<manifest>, row N: <problem>"``, N being the
line number in the file (the header is line 1).
"""
from __future__ import annotations

import csv
import math
import os
from pathlib import Path

from ..errors import InputError
from .common import MIN_SLICES, _Z_DECIMALS, _ImageError, _is_number
from .images import IMAGE_SUFFIXES, _mismatch, _read_headers
from .stack import Frame, Stack, _group_slices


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
    path, header, header_line, records = _manifest_records(path)
    cols = _manifest_columns(path, header, header_line)
    return stack_of_records(path, cols, records, min_slices=min_slices)


def _manifest_records(path):
    """``(path, header, header_line, records)`` of a CSV manifest: its header cells and line, and
    ``(line, cells)`` for every non-blank row (cells whitespace-trimmed)."""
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
    return path, header, header_line, records


def stack_of_records(path: Path, cols: dict, records, *, min_slices: int = MIN_SLICES) -> Stack:
    """The :class:`Stack` of the manifest rows ``records`` (``(line, cells)``), ``cols`` the
    column indices (:func:`_manifest_columns`): the body of :func:`read_manifest`, shared with the
    mosaic manifest's reader (one stack per stage position)."""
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


def _manifest_columns(path, header, line, extra: tuple = ()) -> dict[str, int]:
    """The index of each known column (``file``, ``z_um``, ``exposure_s`` and ``extra``)."""
    names = [h.lower() for h in header]
    cols: dict[str, int] = {}
    for i, n in enumerate(names):
        if n in ("file", "z_um", "exposure_s") + tuple(extra):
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
