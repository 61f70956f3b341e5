"""The values of ``hdrsff experiment``'s options, shared by every experiment of the command line
(Table 1, Table 2, the materials figures, validate): comma-separated lists (:func:`parse_list`),
``--seeds`` (:func:`parse_seeds`) and ``--size`` / ``--width`` / ``--height`` / ``--slices`` as
:class:`~hdrsff.experiments.trials.Settings` (:func:`make_settings`, :data:`SIZES`).
"""
from __future__ import annotations

from ..errors import HdrsffError
from .trials import Settings

SIZES: dict[str, tuple[int, int]] = {"small": (128, 96), "default": (512, 384), "large": (1024, 768)}
"""Named image sizes (width, height) in pixels; the field of view is always 1024 x 768 µm."""


def parse_list(text: str | None) -> list[str] | None:
    """``"a, b,c"`` -> ``["a", "b", "c"]``; None or empty -> None (the default)."""
    if text is None or not str(text).strip():
        return None
    return [t.strip() for t in str(text).split(",") if t.strip()]


def parse_seeds(text) -> list[int]:
    """``--seeds``: ``"N"`` means seeds ``0 .. N-1``; ``"4,7,9"`` names them."""
    s = str(text).strip()
    try:
        if "," in s:
            seeds = [int(t) for t in s.split(",") if t.strip()]
        else:
            n = int(s)
            if n < 1:
                raise HdrsffError(f"--seeds must be at least 1, got {n}")
            seeds = list(range(n))
    except ValueError:
        raise HdrsffError(f"--seeds must be a count or comma-separated integers, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise HdrsffError(f"--seeds must name distinct non-negative integers, got {text!r}")
    return seeds


def make_settings(size: str = "default", width: int | None = None, height: int | None = None,
                  slices: int = 14) -> Settings:
    """Settings from ``--size`` (:data:`SIZES`), overridden by ``--width`` / ``--height``."""
    if size not in SIZES:
        raise HdrsffError(f"--size must be one of {', '.join(SIZES)}, not {size!r}")
    w, h = SIZES[size]
    w, h = int(width or w), int(height or h)
    if w < 32 or h < 32:
        raise HdrsffError(f"--width and --height must be at least 32 pixels, got {w}x{h}")
    if slices < 3:
        raise HdrsffError(f"--slices must be at least 3, got {slices}")
    return Settings(width=w, height=h, n_slices=int(slices))
