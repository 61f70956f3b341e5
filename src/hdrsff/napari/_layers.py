"""The napari layers of a stack and of a reconstruction, as layer data tuples ``(data, kwargs, type)``.

Pure functions over NumPy (and, for a lazy stack, dask): no Qt, no viewer, so they are tested
without a display.  Every length is in micrometres: the stack's z spacing comes from its z
positions, the pixel size from its metadata (else 1 µm, said in the layer's metadata).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

DEPTH = "depth (µm)"
ALL_IN_FOCUS = "all-in-focus"
RELIABILITY = "reliability (dB)"
MASK = "mask"
SURFACE = "surface"

SURFACE_FACES = 200_000
"""Most triangles of the surface layer (a denser depth map is subsampled by stride: the viewer
stays fluid in software OpenGL)."""

NO_PIXEL_SIZE = "default (1 um: the stack's metadata gives none)"


def pixel_size(stack) -> tuple[float, str]:
    """The stack's pixel size on the specimen (µm) and where it came from; 1 µm where its metadata
    gives none (as :func:`hdrsff.outputs.write_outputs` assumes)."""
    px = getattr(stack, "pixel_size_um", None)
    if px:
        return float(px), str(stack.pixel_size_from)
    return 1.0, NO_PIXEL_SIZE


def z_spacing(z_um) -> tuple[float, float]:
    """``(step, start)`` of the z axis in µm: the median step of the stack's z positions (1 for a
    single slice) and the first z."""
    z = np.asarray(z_um, np.float64)
    steps = np.diff(z)
    return (float(np.median(steps)) if steps.size else 1.0), float(z[0])


def frames_per_slice(stack) -> int:
    """The number of exposures of every slice; a stack whose slices differ is refused in one line."""
    counts = {len(s.frames) for s in stack.slices}
    if len(counts) != 1:
        from ..errors import InputError

        raise InputError(stack.source, f"the slices have different numbers of exposures ({sorted(counts)}): "
                                       f"napari needs one (z, exposure) grid")
    return counts.pop()


def stack_array(stack):
    """The stack's frames as a lazy dask array ``(z, exposure, y, x[, 3])``, or ``(z, y, x[, 3])``
    without brackets, in the files' dtype; a frame is decoded when the viewer shows it."""
    import dask
    import dask.array as da

    n_e = frames_per_slice(stack)
    shape = (stack.height, stack.width) + ((3,) if stack.channels == 3 else ())
    read = dask.delayed(stack.read, pure=True)
    rows = [da.stack([da.from_delayed(read(f), shape, stack.dtype) for f in s.frames]) for s in stack.slices]
    arr = da.stack(rows)
    return arr[:, 0] if n_e == 1 else arr


def _display_range(dtype) -> tuple[float, float]:
    dt = np.dtype(dtype)
    return (0.0, float(np.iinfo(dt).max)) if dt.kind in "ui" else (0.0, 1.0)


def stack_layer(stack, name: str | None = None) -> tuple:
    """The image layer of a :class:`hdrsff.io.Stack`: axes (z, exposure, y, x) or (z, y, x), scaled
    in µm (z from the stack's z positions), the path the reconstruction reads in its metadata."""
    data = stack_array(stack)
    step, z0 = z_spacing(stack.z)
    px, px_from = pixel_size(stack)
    bracketed = data.ndim - (stack.channels == 3) == 4
    labels = ("z", "exposure", "y", "x") if bracketed else ("z", "y", "x")
    scale = (step, 1.0, px, px) if bracketed else (step, px, px)
    translate = (z0, 0.0, 0.0, 0.0) if bracketed else (z0, 0.0, 0.0)
    meta = {"hdrsff_source": str(stack.source), "pixel_size_um": px, "pixel_size_from": px_from,
            "z_um": stack.z.tolist(), "exposures_s": stack.exposures}
    kwargs = dict(name=name or Path(stack.source).stem, scale=scale, translate=translate, axis_labels=labels,
                  rgb=stack.channels == 3, contrast_limits=_display_range(stack.dtype), metadata=meta)
    return data, kwargs, "image"


def specimen_limits(values, mask=None, percentiles=(1.0, 99.0)) -> tuple[float, float]:
    """The 1-99 % range of ``values`` on the specimen (``mask``; every finite pixel where it is
    empty): contrast limits that a few outliers or the background do not stretch."""
    v = np.asarray(values, np.float64)
    ok = np.isfinite(v)
    if mask is not None and (ok & np.asarray(mask, bool)).any():
        ok &= np.asarray(mask, bool)
    if not ok.any():
        return 0.0, 1.0
    lo, hi = np.percentile(v[ok], percentiles)
    return float(lo), float(hi if hi > lo else lo + 1e-6)


def surface_data(depth, mask, pixel_size_um: float, max_faces: int = SURFACE_FACES) -> tuple:
    """The mesh of :func:`hdrsff.surface.mesh_arrays` as napari Surface data ``(vertices, faces,
    values)``: vertices (height, row, column) in µm, the height the value its colour map shows."""
    from ..surface import mesh_arrays

    m = mesh_arrays(depth, pixel_size_um=pixel_size_um, mask=mask, decimate=max_faces, flip_y=False)
    v = np.asarray(m.vertices, np.float32)  # (x, y, z)
    # the axes reversed mirror the mesh: the faces' winding too, so that their normals still point up
    return v[:, ::-1].copy(), np.asarray(m.faces, np.int32)[:, ::-1].copy(), v[:, 2].copy()


def result_layers(depth, all_in_focus, reliability, mask, pixel_size_um: float, *, pixel_size_from: str = "",
                  surface: bool = True) -> list[tuple]:
    """The layers of a reconstruction: depth (viridis, the specimen's 1-99 %), all-in-focus (RGB
    when colour), reliability, mask (labels) and the surface coloured by height."""
    px = float(pixel_size_um)
    scale = (px, px)
    meta = {"pixel_size_um": px, "pixel_size_from": pixel_size_from}
    depth = np.asarray(depth)
    mask = np.ones(depth.shape, bool) if mask is None else np.asarray(mask, bool)
    limits = specimen_limits(depth, mask)
    aif = np.asarray(all_in_focus, np.float32)
    common = dict(scale=scale, axis_labels=("y", "x"), metadata=meta)
    layers = [
        (aif, dict(name=ALL_IN_FOCUS, rgb=aif.ndim == 3, contrast_limits=(0.0, 1.0), **common), "image"),
        (np.asarray(reliability, np.float32), dict(name=RELIABILITY, colormap="magma", visible=False,
                                                   contrast_limits=specimen_limits(reliability), **common), "image"),
        (depth, dict(name=DEPTH, colormap="viridis", contrast_limits=limits, **common), "image"),
        (mask.astype(np.uint8), dict(name=MASK, opacity=0.3, visible=False, **common), "labels"),
    ]
    if surface and mask.any():
        layers.append((surface_data(depth, mask, px), dict(name=SURFACE, colormap="viridis", contrast_limits=limits,
                                                            metadata=meta), "surface"))
    return layers


def reconstruction_layers(rec, pixel_size_um: float | None = None, **kw) -> list[tuple]:
    """:func:`result_layers` of a :class:`hdrsff.result.Reconstruction` (its own arrays, unchanged:
    the depth layer is ``rec.depth``); the pixel size: given, else the stack's (else 1 µm)."""
    px, px_from = (float(pixel_size_um), "given") if pixel_size_um else pixel_size(rec.stack)
    return result_layers(rec.depth, rec.all_in_focus, rec.reliability, rec.mask, px, pixel_size_from=px_from, **kw)


def folder_layers(out_dir, **kw) -> list[tuple]:
    """:func:`result_layers` of an output folder (``hdrsff reconstruct --out``): depth.tiff,
    all_in_focus.png, reliability.tiff and mask.png, the pixel size that depth.tiff (or
    summary.json) records."""
    import tifffile

    from .. import io as hio
    from ..cli import _pixel_size_of
    from ..errors import InputError

    out = Path(out_dir)
    depth_path = out / "depth.tiff"
    if not depth_path.is_file():
        raise InputError(out, "not an hdrsff output folder (no depth.tiff)")
    depth = tifffile.imread(depth_path)
    px, px_from = _pixel_size_of(depth_path)
    aif = _optional(out / "all_in_focus.png", lambda p: hio.to_float(hio.read_image(p)), np.zeros_like(depth))
    rel = _optional(out / "reliability.tiff", tifffile.imread, np.zeros_like(depth))
    mask = _optional(out / "mask.png", lambda p: hio.read_image(p) > 0, None)
    if mask is not None and mask.ndim == 3:
        mask = mask[..., 0]
    return result_layers(depth, aif, rel, mask, px or 1.0, pixel_size_from=px_from or NO_PIXEL_SIZE, **kw)


def _optional(path: Path, read, default):
    return read(path) if path.is_file() else default


def is_output_folder(path) -> bool:
    """Whether ``path`` is an output folder of ``hdrsff reconstruct`` (depth.tiff and summary.json)."""
    p = Path(path)
    return p.is_dir() and (p / "depth.tiff").is_file() and (p / "summary.json").is_file()

