"""The mosaic input: a CSV manifest ``file,z_um,exposure_s,x_um,y_um`` (the rows of every stage
position), or a folder of OME-TIFF stacks or OME-Zarr images, one per stage position
(``Plane@PositionX/PositionY``).

Rows with the same stage position ``(x_um, y_um)`` (to 1e-3 µm) are one tile, a focal stack read
exactly as a single-stack manifest's rows are (:func:`hdrsff.io.manifest.stack_of_records`), so
every message still names the mosaic manifest and the row.  A :class:`TileSpec` is small and
picklable: a Dask worker rebuilds the tile's :class:`~hdrsff.io.Stack` from it
(:func:`load_tile`), the stack itself (open files, locks) never travels.

An OME-TIFF or OME-Zarr tile is read as ``hdrsff reconstruct`` reads one
(:func:`hdrsff.io.read_tiff_stack`, :func:`hdrsff.io.read_zarr_stack`: z the focal axis, the
exposures as channels with their ``ExposureTime``); its stage position is the first
plane's ``PositionX``/``PositionY`` (in their units, micrometres by default), as Micro-Manager and
bioformats write a multi-position acquisition's positions.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from ..io.manifest import _manifest_columns, _manifest_records, _parse_number, stack_of_records

__all__ = ["TileSpec", "read_mosaic", "read_mosaic_manifest", "read_ome_positions", "read_ome_series", "load_tile",
           "POSITION_DECIMALS"]

OME_SUFFIXES = (".ome.tif", ".ome.tiff", ".ome.zarr")

POSITION_DECIMALS = 3
"""Stage positions equal to this many decimals of a micrometre are one tile."""


@dataclass(frozen=True)
class TileSpec:
    """One stage position of a mosaic: its name, commanded position (µm), and where it is: the
    manifest and its rows (``kind="csv"``), or the OME-TIFF file (``kind="ome-tiff"``, no rows)."""

    name: str
    x_um: float
    y_um: float
    manifest: str
    lines: tuple[int, ...]
    kind: str = "csv"
    series: int = 0  # the image series of a multi-position OME-TIFF

    @property
    def rows(self) -> str:
        """Where the tile is, as a message names it: its manifest rows, or its file (and series)."""
        if not self.lines:
            return Path(self.manifest).name + (f" series {self.series}" if self.series else "")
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


def read_mosaic(source) -> list[TileSpec]:
    """The tiles of a mosaic: a folder of OME-TIFF stacks (:func:`read_ome_positions`), a
    multi-position OME-TIFF (:func:`read_ome_series`), else a CSV mosaic manifest
    (:func:`read_mosaic_manifest`)."""
    p = Path(source)
    if p.is_dir():
        return read_ome_positions(p)
    if p.name.lower().endswith((".ome.tif", ".ome.tiff")):
        return read_ome_series(p)
    return read_mosaic_manifest(p)


def _first_planes(xml: str | None) -> list:
    """The first ``Plane`` element (or None) of every image's ``Pixels`` in OME-XML, in order."""
    import xml.etree.ElementTree as ET

    if not xml:
        return []
    try:
        root = ET.fromstring(xml)
    except ET.ParseError:
        return []
    tag = lambda el: el.tag.rsplit("}", 1)[-1]  # noqa: E731
    return [next((el for el in px if tag(el) == "Plane"), None) for px in root.iter() if tag(px) == "Pixels"]


def _plane_position(plane, path: Path) -> tuple[float, float]:
    """``(x_um, y_um)``: an OME ``Plane`` element's PositionX/PositionY in micrometres."""
    from ..io.ome import _LENGTH_UM

    out = []
    for axis in ("X", "Y"):
        v = None if plane is None else plane.get(f"Position{axis}")
        unit = _LENGTH_UM.get(((plane.get(f"Position{axis}Unit") if plane is not None else None) or "µm").lower())
        try:
            out.append(float(v) * unit)
        except (TypeError, ValueError):
            raise InputError(path, f"no stage position: its OME-XML Plane has no Position{axis} in a length "
                                   f"unit (a mosaic tile needs PositionX and PositionY)") from None
    return out[0], out[1]


def _first_position(xml: str | None, path: Path) -> tuple[float, float]:
    """``(x_um, y_um)`` of the first image's first plane."""
    planes = _first_planes(xml)
    return _plane_position(planes[0] if planes else None, path)


def _ome_stage_position(path: Path) -> tuple[float, float]:
    """``(x_um, y_um)`` of an OME-TIFF or an OME-Zarr (its ``OME/METADATA.ome.xml``)."""
    if path.is_dir():
        from ..io.common import _ImageError
        from ..io.planes import _zarr_layout

        try:
            xml = _zarr_layout(path).ome_xml
        except _ImageError as e:
            raise InputError(path, str(e)) from None
        return _first_position(xml, path)
    import tifffile

    try:
        with tifffile.TiffFile(path) as tf:
            xml = tf.ome_metadata
    except (OSError, ValueError, tifffile.TiffFileError) as e:
        raise InputError(path, f"cannot be read as an OME-TIFF ({e})") from None
    return _first_position(xml, path)


def read_ome_positions(folder) -> list[TileSpec]:
    """The tiles of a folder of OME-TIFF stacks (``*.ome.tif``, ``*.ome.tiff``) or OME-Zarr images
    (``*.ome.zarr``, the bioformats2raw layout with ``OME/METADATA.ome.xml``), one per stage
    position, in raster order (by y, then x: the scan order of a grid); a file without a stage
    position is an :class:`~hdrsff.errors.InputError`."""
    folder = Path(folder)
    files = sorted(f for f in folder.iterdir() if f.name.lower().endswith(OME_SUFFIXES))
    if len(files) < 2:
        raise InputError(folder, f"{len(files)} OME-TIFF or OME-Zarr stack(s) (*.ome.tif, *.ome.zarr): a mosaic "
                                 f"needs one per stage position, at least 2")
    specs = []
    for f in files:
        x, y = _ome_stage_position(f)
        suffix = next(s for s in OME_SUFFIXES if f.name.lower().endswith(s))
        specs.append(TileSpec(f.name[:-len(suffix)], round(x, POSITION_DECIMALS), round(y, POSITION_DECIMALS),
                              str(f), (), "ome-zarr" if suffix == ".ome.zarr" else "ome-tiff"))
    return sorted(specs, key=lambda t: (t.y_um, t.x_um))


def read_ome_series(path) -> list[TileSpec]:
    """The tiles of one multi-position OME-TIFF: one image series (OME ``Image``) per stage position,
    its position from the series' first plane, in raster order; fewer than 2 series, or a series
    without a stage position, is an :class:`~hdrsff.errors.InputError`."""
    import tifffile

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file" if not path.exists() else "is not a file")
    try:
        with tifffile.TiffFile(path) as tf:
            n, xml = len(tf.series), tf.ome_metadata
    except (OSError, ValueError, tifffile.TiffFileError) as e:
        raise InputError(path, f"cannot be read as an OME-TIFF ({e})") from None
    if n < 2:
        raise InputError(path, f"{n} image series: a multi-position OME-TIFF holds one per stage position, and a "
                               f"mosaic needs at least 2 (one stack: use hdrsff reconstruct)")
    stem = path.name[:-len(next(s for s in (".ome.tiff", ".ome.tif") if path.name.lower().endswith(s)))]
    planes = _first_planes(xml)
    specs = []
    for k in range(n):
        x, y = _plane_position(planes[k] if k < len(planes) else None, path)
        specs.append(TileSpec(f"{stem}_s{k}", round(x, POSITION_DECIMALS), round(y, POSITION_DECIMALS), str(path), (),
                              "ome-tiff", k))
    return sorted(specs, key=lambda t: (t.y_um, t.x_um))


def load_tile(spec: TileSpec):
    """The focal stack (:class:`~hdrsff.io.Stack`) of one tile: its rows of the mosaic manifest, or
    its OME-TIFF."""
    if spec.kind == "ome-tiff":
        from ..io import read_tiff_stack

        return read_tiff_stack(spec.manifest, series=spec.series)
    if spec.kind == "ome-zarr":
        from ..io import read_zarr_stack

        return read_zarr_stack(spec.manifest)
    path, header, header_line, records = _manifest_records(spec.manifest)
    cols = _manifest_columns(path, header, header_line, extra=("x_um", "y_um"))
    keep = set(spec.lines)
    return stack_of_records(path, cols, [r for r in records if r[0] in keep])
