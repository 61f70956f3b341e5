"""The multi-page TIFF reader (:func:`read_tiff_stack`): a plain multi-page TIFF, an ImageJ
hyperstack or an OME-TIFF, pages along z and exposures as channels.

:func:`_tiff_layout` maps one image series (the first by default) onto (z, channel) pages and gathers the z step,
the pixel size and the exposure times from the OME-XML or ImageJ metadata.  The pages are decoded
later, through :class:`hdrsff.io.planes._TiffSource`.  tifffile is imported only when reading.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import MIN_SLICES, _Z_DECIMALS, _ImageError, _short
from .images import _describe, _page_geometry, _supported_dtype
from .ome import _LENGTH_UM, _ome_metadata, _square_pixel
from .stack import Frame, Stack, _check_start, _check_step, _group_slices


def read_tiff_stack(path, z_step=None, z_start: float = 0.0, *, min_slices: int = MIN_SLICES,
                    series: int = 0) -> Stack:
    """Read a multi-page TIFF (plain, ImageJ hyperstack or OME-TIFF) as a focal stack.

    The image series ``series`` is used (the first by default; a multi-position OME-TIFF holds one
    series, an OME ``Image``, per stage position).  Its axes other than Y, X and samples (S, the RGB channels of
    a page) must be one z axis (whatever its letter: Z, or Q / I / T for a plain page sequence)
    and optionally a channel axis C, which holds the **exposures** of a bracket; C therefore needs
    exposure times, from OME ``Plane@ExposureTime``.

    z positions, by priority: ``z_start + k * z_step`` when ``z_step`` is given; else the OME
    planes' ``PositionZ`` (when given in a length unit); else ``z_start + k * step`` with the step
    from OME ``PhysicalSizeZ`` or the ImageJ ``spacing`` (converted to micrometres).  Without any
    of these the step is **required** (InputError), rather than silently taken as 1 um.

    Pages are decoded lazily from a file handle kept open by the stack (see :meth:`Stack.close`).
    """
    import tifffile

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file" if not path.exists() else "is not a file")
    z_start = _check_start(path, z_start)
    step = None if z_step is None else _check_step(path, z_step, "")
    try:
        tif = tifffile.TiffFile(path)
    except Exception as err:  # tifffile raises TiffFileError, ValueError, struct.error, ...
        raise InputError(path, f"is not a readable TIFF ({_short(err)})") from None
    with tif:
        try:
            layout = _tiff_layout(path, tif, series)
        except _ImageError as err:
            raise InputError(path, str(err)) from None

    axes, shape, page_index, height, width, channels, dtype, meta = layout
    z_ax = meta["z_axis"]
    c_ax = meta["c_axis"]
    n_z = shape[axes.index(z_ax)] if z_ax else 1
    n_c = shape[axes.index(c_ax)] if c_ax else 1
    if n_z < min_slices:
        raise InputError(path, f"only {n_z} slice(s) along z; shape from focus needs at least {min_slices}")

    # z positions
    if step is not None:
        z = z_start + step * np.arange(n_z)
        z_from = "z_step"
    elif meta["position_z"] is not None:
        z = meta["position_z"]
        z_from = "OME PositionZ"
    elif meta["step"] is not None:
        z = z_start + meta["step"] * np.arange(n_z)
        z_from = meta["step_from"]
    else:
        raise InputError(path, "its metadata gives no z spacing: give the stage step between pages with --z-step UM")

    exposures = meta["exposure"]  # (n_z, n_c) or None
    if n_c > 1 and exposures is None:
        raise InputError(path, f"has {n_c} channels (C axis) but no exposure times for them: hdrsff reads a TIFF's "
                               f"channels as an exposure bracket, which needs OME Plane ExposureTime")
    items = []
    for iz in range(n_z):
        for ic in range(n_c):
            ifd = page_index[iz][ic]
            e = None if exposures is None else exposures[iz][ic]
            name = f"page {ifd} (z index {iz}" + (f", channel {ic})" if n_c > 1 else ")")
            items.append((None, name, Frame(source=path, page=ifd, row=None, z_um=float(z[iz]), exposure_s=e)))
    if len({round(it[2].z_um, _Z_DECIMALS) for it in items}) < n_z:
        raise InputError(path, "two z indices have the same z position")
    slices = _group_slices(path, items, what=lambda line, name: name)
    return Stack(source=path, slices=slices, height=height, width=width, channels=channels, dtype=dtype,
                 kind="tiff", z_from=z_from, pixel_size_um=meta["pixel"], pixel_size_from=meta["pixel_from"])


def _per_unit(tag) -> float | None:
    """Units per pixel from a TIFF X/YResolution tag (pixels per unit, a rational), else None."""
    try:
        num, den = tag.value
        return float(den) / float(num) if num else None
    except (AttributeError, TypeError, ValueError):
        return None


def _tiff_layout(path, tif, index: int = 0):
    """Interpret a TiffFile's series ``index`` as (z, c) pages; raise _ImageError if unsupported."""
    if not tif.series:
        raise _ImageError("has no images")
    if not 0 <= int(index) < len(tif.series):
        raise _ImageError(f"has {len(tif.series)} image series; there is no series {index}")
    series = tif.series[int(index)]
    key = series.keyframe
    page_shape = tuple(key.shape)
    page_axes = key.axes
    dtype = _supported_dtype(key.dtype)
    height, width, channels = _page_geometry(page_axes, page_shape)
    axes, shape = series.axes, tuple(series.shape)
    n_page_dims = len(page_shape)
    if axes[-n_page_dims:] != page_axes:
        raise _ImageError(f"has an unsupported layout (series axes {axes}, page axes {page_axes})")
    lead_axes, lead_shape = axes[:-n_page_dims], shape[:-n_page_dims]
    n_planes = int(np.prod(lead_shape)) if lead_shape else 1
    pages = list(series.pages)
    if len(pages) != n_planes or any(p is None for p in pages):
        raise _ImageError(f"has {n_planes} images stored in {len(pages)} pages; only one image per page is supported")
    if any(getattr(p, "parent", tif) is not tif for p in pages):
        raise _ImageError("is a multi-file OME-TIFF (pages in other files); only single-file stacks are supported")
    if not tif.is_ome and not tif.is_imagej and len(tif.series) > 1 and index == 0:
        # a plain multi-page TIFF whose pages differ: report the first page that differs
        for other in tif.series[1:]:
            k = other.keyframe
            if k is not None and not getattr(k, "is_reduced", False):
                h2, w2, c2 = _page_geometry(k.axes, tuple(k.shape))
                raise _ImageError(f"page {k.index} is {_describe(h2, w2, c2, k.dtype)}, but page {key.index} is "
                                  f"{_describe(height, width, channels, dtype)}")
    nonunit = [a for a, n in zip(lead_axes, lead_shape) if n > 1]
    c_axis = "C" if "C" in nonunit else None
    others = [a for a in nonunit if a != "C"]
    if len(others) > 1:
        raise _ImageError(f"has several stack axes ({lead_axes} = {lead_shape}); expected one z axis and "
                          f"optionally a channel (exposure) axis C")
    z_axis = others[0] if others else None
    n_z = lead_shape[lead_axes.index(z_axis)] if z_axis else 1
    n_c = lead_shape[lead_axes.index(c_axis)] if c_axis else 1
    page_index = [[0] * n_c for _ in range(n_z)]
    for i, page in enumerate(pages):
        idx = dict(zip(lead_axes, np.unravel_index(i, lead_shape))) if lead_shape else {}
        iz = int(idx[z_axis]) if z_axis else 0
        ic = int(idx[c_axis]) if c_axis else 0
        page_index[iz][ic] = int(page.index)

    meta = {"z_axis": z_axis, "c_axis": c_axis, "position_z": None, "step": None, "step_from": None, "exposure": None,
            "pixel": None, "pixel_from": None}
    if tif.is_ome and tif.ome_metadata:
        _ome_metadata(tif.ome_metadata, n_z, n_c, z_axis, meta, image=int(index))
    if tif.is_imagej:
        ij = tif.imagej_metadata or {}
        spacing, unit = ij.get("spacing"), str(ij.get("unit", "")).strip().lower()
        scale = _LENGTH_UM.get(unit)
        if meta["step"] is None and spacing is not None and scale is not None and math.isfinite(float(spacing)) \
                and float(spacing) != 0:
            meta["step"] = float(spacing) * scale
            meta["step_from"] = "ImageJ spacing"
        if meta["pixel"] is None and scale is not None:  # ImageJ: XResolution = pixels per unit
            meta["pixel"] = _square_pixel(*(_per_unit(key.tags.get(t)) for t in ("XResolution", "YResolution")),
                                          scale)
            meta["pixel_from"] = "ImageJ resolution" if meta["pixel"] else None
    return axes, shape, page_index, height, width, channels, dtype, meta
