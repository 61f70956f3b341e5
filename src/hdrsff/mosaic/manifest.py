"""The mosaic manifest: one CSV, ``file,z_um,exposure_s,x_um,y_um``, the rows of every stage position.

Rows with the same stage position ``(x_um, y_um)`` (to 1e-3 µm) are one tile, a focal stack read
exactly as a single-stack manifest's rows are (:func:`hdrsff.io.manifest.stack_of_records`), so
every message still names the mosaic manifest and the row.  A :class:`TileSpec` is small and
picklable: a Dask worker rebuilds the tile's :class:`~hdrsff.io.Stack` from it
(:func:`load_tile`), the stack itself (open files, locks) never travels.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from ..io.manifest import _manifest_columns, _manifest_records, _parse_number, stack_of_records

__all__ = ["TileSpec", "read_mosaic_manifest", "load_tile", "POSITION_DECIMALS"]

POSITION_DECIMALS = 3
"""Stage positions equal to this many decimals of a micrometre are one tile."""


@dataclass(frozen=True)
class TileSpec:
    """One stage position of a mosaic: its name, commanded position (µm) and manifest rows."""

    name: str
    x_um: float
    y_um: float
    manifest: str
    lines: tuple[int, ...]

    @property
    def rows(self) -> str:
        """The manifest rows of the tile, as a message names them."""
        return f"rows {self.lines[0]}-{self.lines[-1]}" if len(self.lines) > 1 else f"row {self.lines[0]}"


def tile_name(x_um: float, y_um: float) -> str:
    """The name of the tile at stage position (x, y) µm: ``x<x>_y<y>``."""
    return f"x{x_um:g}_y{y_um:g}"


def read_mosaic_manifest(path) -> list[TileSpec]:
    """The tiles of a mosaic manifest, in the order of their first rows.

    Raises :class:`~hdrsff.errors.InputError` (``"<manifest>, row N: ..."``) for a missing
    ``x_um``/``y_um`` column, a non-numeric position, and fewer than 2 tiles.  The images are not
    read here: each tile's stack is checked by :func:`load_tile`, where a bad tile fails alone.
    """
    path, header, header_line, records = _manifest_records(path)
    cols = _manifest_columns(path, header, header_line, extra=("x_um", "y_um"))
    missing = [c for c in ("x_um", "y_um") if c not in cols]
    if missing:
        raise InputError(path, f"a mosaic manifest needs the stage position columns x_um and y_um "
                               f"(missing {', '.join(missing)})", row=header_line)
    if not records:
        raise InputError(path, "empty manifest: a header but no image rows")
    groups: dict[tuple, list[int]] = {}
    for line, cells in records:
        xy = tuple(round(_parse_number(path, line, c, cells[cols[c]] if cols[c] < len(cells) else ""),
                         POSITION_DECIMALS) for c in ("x_um", "y_um"))
        groups.setdefault(xy, []).append(line)
    if len(groups) < 2:
        raise InputError(path, "one stage position only: a mosaic needs at least 2 (use hdrsff reconstruct)")
    return [TileSpec(tile_name(x, y), float(x), float(y), str(path), tuple(lines)) for (x, y), lines in groups.items()]


def load_tile(spec: TileSpec):
    """The focal stack (:class:`~hdrsff.io.Stack`) of one tile: its rows of the mosaic manifest."""
    path, header, header_line, records = _manifest_records(spec.manifest)
    cols = _manifest_columns(path, header, header_line, extra=("x_um", "y_um"))
    keep = set(spec.lines)
    return stack_of_records(path, cols, [r for r in records if r[0] in keep])
