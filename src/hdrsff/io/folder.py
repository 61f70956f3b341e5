"""The folder-of-images reader (:func:`read_folder`): images sorted by name in natural order,
one per slice or ``bracket`` per slice, z from a step, exposure times from EXIF; and
:func:`bracket_cycle`, which finds the bracket size from a cycle of exposure times.
"""
from __future__ import annotations

import fnmatch
import math
import re
from pathlib import Path

from ..errors import InputError
from .common import MIN_SLICES, _EXPOSURE_RTOL, _ImageError
from .images import IMAGE_SUFFIXES, _mismatch, _read_headers
from .stack import Frame, Stack, _check_start, _check_step, _group_slices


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


def _natural_key(name: str):
    parts = re.split(r"(\d+)", name, flags=re.ASCII)
    return tuple(int(p) if i % 2 else p.casefold() for i, p in enumerate(parts)), name
