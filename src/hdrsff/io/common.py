"""Constants and small helpers that every module of :mod:`hdrsff.io` shares.

The slice rules of a stack (the fewest slices accepted; when two z values, or two exposure times,
are the same), the internal per-image error that the readers turn into an InputError naming the
file or manifest row, and the short formatting helpers of their messages.
"""
from __future__ import annotations

from pathlib import Path


#: Shape from focus needs at least this many slices (formats.md: "fewer than 3 slices" is an error).
MIN_SLICES = 3

_Z_DECIMALS = 6  # z values equal to 1e-6 um (1 pm) are the same slice
_EXPOSURE_RTOL = 1e-6  # exposures equal to 1 ppm are the same exposure


class _ImageError(Exception):
    """Internal: a problem with one image file; the caller adds the file / row context."""


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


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
