"""The OME-Zarr reader (:func:`read_zarr_stack`, :func:`is_zarr`): OME-NGFF 0.4 on Zarr v2 or
0.5 on Zarr v3, z the focal axis and channels the exposures of a bracket.

The image is opened and its metadata interpreted by :func:`hdrsff.io.planes._zarr_layout`, which
the stack also uses to read the planes on demand; exposure times and z positions come from the
OME-XML that bioformats2raw writes (:func:`hdrsff.io.ome._ome_metadata`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import MIN_SLICES, _Z_DECIMALS, _ImageError
from .images import _supported_dtype
from .ome import _ome_metadata
from .planes import _ZarrSource, _zarr_layout
from .stack import Frame, Stack, _check_start, _check_step, _group_slices


_ZARR_MARKERS = (".zattrs", ".zgroup", "zarr.json")


def is_zarr(path) -> bool:
    """Whether the folder ``path`` is a Zarr group (OME-Zarr / OME-NGFF: v2 ``.zattrs`` or
    ``.zgroup``, v3 ``zarr.json``)."""
    p = Path(path)
    return p.is_dir() and any((p / m).is_file() for m in _ZARR_MARKERS)


def read_zarr_stack(path, z_step=None, z_start: float = 0.0, *, min_slices: int = MIN_SLICES) -> Stack:
    """Read an OME-Zarr image (OME-NGFF 0.4 on Zarr v2, or 0.5 on Zarr v3) as a focal stack.

    The full-resolution level (the first dataset of the first ``multiscales``) is used, read plane
    by plane as the pipeline asks (chunked, never whole: with ``--stream`` a stack larger than the
    memory is measured slice by slice).  Axes by name: ``z`` the focal axis, ``c`` the
    **exposures** of a bracket (as in :func:`read_tiff_stack`: they need exposure times, from
    the OME-XML ``Plane@ExposureTime`` that bioformats2raw writes to ``OME/METADATA.ome.xml``),
    ``t`` of size 1, ``y`` and ``x``.  A bioformats2raw root (``bioformats2raw.layout``) is read
    through its first image, ``0``.

    z positions, by priority: ``z_start + k * z_step`` when ``z_step`` is given; else the
    OME-XML planes' ``PositionZ``; else ``z_start + k * scale_z`` with the z scale of the
    coordinate transformations in its axis unit (converted to micrometres).  Without a length unit
    on z the step is **required** (InputError).
    """
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, "no such folder" if not path.exists() else "is not an OME-Zarr folder")
    z_start = _check_start(path, z_start)
    step = None if z_step is None else _check_step(path, z_step, "")
    try:
        lay = _zarr_layout(path)
        dtype = _supported_dtype(lay.image.dtype)
    except _ImageError as err:
        raise InputError(path, str(err)) from None
    if lay.n_z < min_slices:
        raise InputError(path, f"only {lay.n_z} slice(s) along z; shape from focus needs at least {min_slices}")
    meta = {"position_z": None, "step": None, "step_from": None, "exposure": None, "pixel": None, "pixel_from": None}
    if lay.ome_xml:
        _ome_metadata(lay.ome_xml, lay.n_z, lay.n_c, "Z", meta)
    if meta["pixel"] is None and lay.pixel_um is not None:
        meta["pixel"], meta["pixel_from"] = lay.pixel_um, "OME-Zarr scale"
    if step is not None:
        z, z_from = z_start + step * np.arange(lay.n_z), "z_step"
    elif meta["position_z"] is not None:
        z, z_from = meta["position_z"], "OME PositionZ"
    elif lay.step_um is not None:
        z, z_from = z_start + lay.step_um * np.arange(lay.n_z), "OME-Zarr scale"
    else:
        raise InputError(path, "its z axis has no length unit: give the stage step between slices with --z-step UM")
    exposures = meta["exposure"]
    if lay.n_c > 1 and exposures is None:
        raise InputError(path, f"has {lay.n_c} channels (c axis) but no exposure times for them: hdrsff reads an "
                               f"OME-Zarr's channels as an exposure bracket, which needs OME/METADATA.ome.xml with "
                               f"Plane ExposureTime")
    items = []
    for iz in range(lay.n_z):
        for ic in range(lay.n_c):
            e = None if exposures is None else exposures[iz][ic]
            name = f"plane (z index {iz}" + (f", channel {ic})" if lay.n_c > 1 else ")")
            items.append((None, name, Frame(source=path, page=iz * lay.n_c + ic, row=None, z_um=float(z[iz]),
                                            exposure_s=e)))
    if len({round(it[2].z_um, _Z_DECIMALS) for it in items}) < lay.n_z:
        raise InputError(path, "two z indices have the same z position")
    slices = _group_slices(path, items, what=lambda line, name: name)
    size = dict(zip(lay.axes, lay.image.shape))
    stack = Stack(source=path, slices=slices, height=int(size["y"]), width=int(size["x"]), channels=1, dtype=dtype,
                  kind="zarr", z_from=z_from, pixel_size_um=meta["pixel"], pixel_size_from=meta["pixel_from"])
    stack._tiffs[path] = _ZarrSource(path, lay)
    return stack
