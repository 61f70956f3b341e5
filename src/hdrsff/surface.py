"""3-D surface outputs of a reconstruction: triangle mesh, X3P and height TIFF.

* :func:`depth_to_mesh` turns the depth map into a triangle mesh in micrometres, coloured by
  the all-in-focus image, the background masked out; :func:`write_mesh` writes it as binary
  PLY (``surface.ply``, formats.md "Reconstruction outputs"), STL or OBJ with trimesh.
* :func:`write_x3p` / :func:`read_x3p` (from :mod:`hdrsff.x3p`): ISO 5436-2 / ISO 25178-72 X3P
  for surface-metrology software.
* :func:`write_height_tiff`: a float32 height TIFF whose pixel size Fiji / ImageJ and generic
  TIFF readers both understand.

Mesh axes (right-handed, z up, units micrometres)::

    x = col * pixel_size_um                 (to the right in the image)
    y = (H - 1 - row) * pixel_size_um       (flip_y=True, the default: up in the image)
    z = depth_um[row, col]                  (height)

With the flip, a viewer looking down the -z axis with x to the right and y up sees the surface
exactly as the image shows it (not mirrored), and the triangles are wound counter-clockwise seen
from above, so their normals point up (+z).  ``flip_y=False`` gives ``y = row * pixel_size_um``
(image coordinates, which viewed from above in a right-handed frame is mirrored top-bottom); the
winding is then reversed so the normals still point up.  The X3P writer uses the same y-up
convention.

trimesh (the ``mesh`` extra) is imported only by the mesh functions; the X3P and TIFF writers
need only numpy, tifffile and the standard library.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import HdrsffError
from .io import atomic_path, to_float, write_tiff
from .x3p import read_x3p, write_x3p

__all__ = ["depth_to_mesh", "mesh_arrays", "MeshArrays", "write_mesh", "write_ply", "write_surface_ply", "write_x3p",
           "read_x3p",
           "write_height_tiff", "MESH_FORMATS", "mesh_stride"]

#: Mesh file formats written by :func:`write_mesh` (the first is the default).
MESH_FORMATS = ("ply", "stl", "obj")


def _trimesh():
    try:
        import trimesh
    except ImportError:  # pragma: no cover - trimesh is installed with the "mesh" extra
        raise HdrsffError("writing a mesh needs trimesh: pip install 'hdrsff[mesh]'") from None
    return trimesh


# --------------------------------------------------------------------------------------------
# mesh
# --------------------------------------------------------------------------------------------
def _grid(n: int, step: int) -> np.ndarray:
    """Sample indices 0, step, 2 step, ... and always the last index n - 1 (the mesh keeps the
    full extent of the image; the last row / column of cells may then be narrower)."""
    idx = np.arange(0, n, step, dtype=np.int64)
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx


def _valid(depth: np.ndarray, mask) -> np.ndarray:
    ok = np.isfinite(depth)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != depth.shape:
            raise ValueError(f"mask shape {m.shape} does not match the depth map {depth.shape}")
        ok &= m != 0
    return ok


def _cells(ok_sub: np.ndarray) -> np.ndarray:
    """Grid cells whose four corners are all valid."""
    return ok_sub[:-1, :-1] & ok_sub[1:, :-1] & ok_sub[:-1, 1:] & ok_sub[1:, 1:]


def _face_count(ok: np.ndarray, step: int) -> int:
    sub = ok[np.ix_(_grid(ok.shape[0], step), _grid(ok.shape[1], step))]
    return 2 * int(np.count_nonzero(_cells(sub)))


def mesh_stride(depth_um, *, mask=None, step: int = 1, max_faces: int | None = None) -> int:
    """The subsampling stride :func:`depth_to_mesh` uses: the smallest stride >= ``step`` whose
    mesh has at most ``max_faces`` triangles (``step`` itself when ``max_faces`` is None).

    A grid with N valid cells at stride 1 has about ``2 N / s**2`` triangles at stride s, so the
    search starts at ``s = step * sqrt(faces(step) / max_faces)`` and moves by one to the
    smallest stride that fits.  ``max_faces`` must be at least 2 (one cell).
    """
    depth = np.asarray(depth_um)
    step = int(step)
    if step < 1:
        raise ValueError(f"step must be a positive integer, got {step}")
    if max_faces is None:
        return step
    target = int(max_faces)
    if target < 2:
        raise ValueError(f"decimate (target face count) must be at least 2, got {max_faces}")
    ok = _valid(depth, mask)
    faces = _face_count(ok, step)
    if faces <= target:
        return step
    s_max = max(ok.shape) - 1  # a 2 x 2 grid: at most one cell, 2 faces
    s = min(s_max, max(step + 1, math.ceil(step * math.sqrt(faces / target))))
    while s < s_max and _face_count(ok, s) > target:
        s += 1
    while s - 1 > step and _face_count(ok, s - 1) <= target:
        s -= 1
    return s


def _vertex_colours(colour, shape: tuple[int, int], rows=None, cols=None) -> np.ndarray:
    """(H, W[, C]) image -> (H, W, 4) uint8 RGBA; float in [0, 1] (clipped), integers scaled by
    their dtype's maximum (:func:`hdrsff.io.to_float`); grey is repeated into R, G, B.  With
    ``rows``, ``cols`` (equal-length index arrays): the (N, 4) colours of those pixels only, the
    same values (the conversion is per pixel, so it is done after the gather)."""
    img = np.asarray(colour)
    if img.shape[:2] != tuple(shape) or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 3, 4)):
        raise ValueError(f"colour must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) with (H, W) = {shape}, "
                         f"got shape {img.shape}")
    if rows is not None:
        img = img[rows, cols][:, None]  # (N, 1[, C]): a one-column image of the chosen pixels
        shape = img.shape[:2]
    f = to_float(img)
    if f.ndim == 2:
        f = f[..., None]
    if f.shape[2] == 4:
        f = f[..., :3]
    if f.shape[2] == 1:
        f = np.repeat(f, 3, axis=2)
    f = np.nan_to_num(f, nan=0.0, posinf=1.0, neginf=0.0)
    rgb = np.rint(np.clip(f, 0.0, 1.0) * np.float32(255.0)).astype(np.uint8)
    alpha = np.full(tuple(shape) + (1,), 255, dtype=np.uint8)
    out = np.concatenate([rgb, alpha], axis=2)
    return out[:, 0] if rows is not None else out


def depth_to_mesh(depth_um, *, pixel_size_um: float = 1.0, colour=None, mask=None, step: int = 1,
                  decimate: int | None = None, flip_y: bool = True):
    """The depth map as a triangle mesh in micrometres.

    Every grid cell (four neighbouring samples) whose four corners are valid becomes two
    triangles, split along the diagonal from (row, col) to (row + 1, col + 1); a corner is valid
    when its depth is finite and it is inside ``mask``.  Vertices that no triangle uses (the
    masked background) are dropped.  Vectorised: no Python loop over cells.

    Parameters
    ----------
    depth_um : (H, W) array_like of float
        Height map in micrometres (NaN = no depth, treated as masked).
    pixel_size_um : float
        Pixel pitch in micrometres (x and y).
    colour : (H, W), (H, W, 3) or (H, W, 4) array_like, optional
        The all-in-focus image: float grey / RGB in [0, 1] (clipped), or uint8 / uint16 (scaled
        by the dtype's maximum).  Becomes uint8 RGBA vertex colours (alpha 255); an alpha channel
        of the image is ignored.  Without it the mesh has trimesh's default colour.
    mask : (H, W) array_like of bool, optional
        Specimen mask (True / non-zero = specimen); ``None`` = every pixel.
    step : int
        Subsampling stride in pixels: samples at rows and columns 0, step, 2 step, ... and the
        last row / column (so the mesh always spans the whole image).
    decimate : int, optional
        Target (maximum) number of triangles.  Implemented as an **adaptive stride**: the smallest
        stride >= ``step`` whose mesh has at most ``decimate`` triangles (:func:`mesh_stride`).
        Deviation: trimesh's quadric simplification needs the ``fast_simplification`` package,
        which is not a dependency; a regular grid also keeps the vertex colours on the image grid
        and the mesh well shaped.  Quadric decimation would keep more detail at steep edges for
        the same triangle budget.
    flip_y : bool
        ``True`` (default): ``y = (H - 1 - row) * pixel_size_um`` so the mesh seen from above is
        not mirrored; ``False``: ``y = row * pixel_size_um``.  See the module docstring.

    Returns
    -------
    trimesh.Trimesh
        ``vertices`` (N, 3) float64 micrometres, ``faces`` (M, 3) int64, wound counter-clockwise
        seen from +z (normals up); ``visual.vertex_colors`` (N, 4) uint8 when ``colour`` is
        given.  Built with ``process=False``: vertices are in row-major order of the sampled
        grid and are never merged or reordered.  ``mesh.units`` is ``"microns"``;
        ``mesh.metadata["stride"]`` is the stride used.
    """
    arrays = mesh_arrays(depth_um, pixel_size_um=pixel_size_um, colour=colour, mask=mask, step=step,
                         decimate=decimate, flip_y=flip_y)
    return arrays.to_trimesh()


@dataclass
class MeshArrays:
    """A mesh as plain arrays (what :func:`depth_to_mesh` builds its ``trimesh.Trimesh`` from):
    ``vertices`` (N, 3) float64 micrometres, ``faces`` (M, 3) int64, ``colours`` (N, 4) uint8 RGBA
    or None, the ``stride`` used and the pixel size."""

    vertices: np.ndarray
    faces: np.ndarray
    colours: np.ndarray | None
    stride: int
    pixel_size_um: float

    def to_trimesh(self):
        trimesh = _trimesh()
        kwargs = {} if self.colours is None else {"vertex_colors": self.colours}
        mesh = trimesh.Trimesh(vertices=self.vertices, faces=self.faces, process=False, validate=False, **kwargs)
        mesh.units = "microns"
        mesh.metadata["stride"] = int(self.stride)
        mesh.metadata["pixel_size_um"] = self.pixel_size_um
        return mesh


@dataclass
class _MeshGrid:
    depth: np.ndarray  # (H, W) as given
    H: int
    W: int
    px: float
    stride: int
    rows: np.ndarray  # the sampled rows and columns
    cols: np.ndarray
    ok: np.ndarray  # valid samples of the grid
    cell: np.ndarray  # cells with four valid corners
    used: np.ndarray  # samples some cell uses: the vertices


def _mesh_grid(depth_um, pixel_size_um, mask, step, decimate) -> _MeshGrid:
    """The checked inputs and the sampled grid shared by :func:`mesh_arrays` and :func:`write_surface_ply`."""
    depth = np.asarray(depth_um)
    if depth.ndim != 2 or depth.shape[0] < 2 or depth.shape[1] < 2:
        raise ValueError(f"depth_to_mesh expects an (H, W) depth map with H, W >= 2, got shape {depth.shape}")
    if depth.dtype.kind not in "fiu":
        raise TypeError(f"depth_to_mesh expects real depths, not {depth.dtype}")
    px = float(pixel_size_um)
    if not (math.isfinite(px) and px > 0):
        raise ValueError(f"pixel_size_um must be positive, got {pixel_size_um!r}")
    H, W = depth.shape
    stride = mesh_stride(depth, mask=mask, step=step, max_faces=decimate)
    rows, cols = _grid(H, stride), _grid(W, stride)
    ok = _valid(depth, mask)
    ok = ok if stride == 1 else ok[np.ix_(rows, cols)]
    cell = _cells(ok)
    used = np.zeros_like(ok)
    used[:-1, :-1] |= cell
    used[1:, :-1] |= cell
    used[:-1, 1:] |= cell
    used[1:, 1:] |= cell
    return _MeshGrid(depth, H, W, px, stride, rows, cols, ok, cell, used)


def mesh_arrays(depth_um, *, pixel_size_um: float = 1.0, colour=None, mask=None, step: int = 1,
                decimate: int | None = None, flip_y: bool = True) -> MeshArrays:
    """The arrays of :func:`depth_to_mesh` (same parameters), without building a trimesh object."""
    g = _mesh_grid(depth_um, pixel_size_um, mask, step, decimate)
    H, W, px, stride, rows, cols, ok, cell, used = g.H, g.W, g.px, g.stride, g.rows, g.cols, g.ok, g.cell, g.used
    z = g.depth[np.ix_(rows, cols)].astype(np.float64)
    index = np.full(ok.shape, -1, dtype=np.int64)
    n_vertices = int(np.count_nonzero(used))
    index[used] = np.arange(n_vertices, dtype=np.int64)  # row-major, the order of np.nonzero

    r, c = np.nonzero(cell)
    a = index[r, c]            # (row, col)
    b = index[r + 1, c]        # (row + 1, col)
    d = index[r + 1, c + 1]    # (row + 1, col + 1)
    e = index[r, c + 1]        # (row, col + 1)
    if flip_y:  # y decreases with row: a -> b -> d and a -> d -> e are counter-clockwise from +z
        tri = np.stack([np.stack([a, b, d], axis=1), np.stack([a, d, e], axis=1)], axis=1)
    else:
        tri = np.stack([np.stack([a, d, b], axis=1), np.stack([a, e, d], axis=1)], axis=1)
    faces = tri.reshape(-1, 3)

    vr, vc = np.nonzero(used)
    y_rows = (H - 1 - rows[vr]) if flip_y else rows[vr]
    vertices = np.stack([cols[vc] * px, y_rows * px, z[vr, vc]], axis=1).astype(np.float64)

    rgba = None
    if colour is not None:
        rgba = _vertex_colours(colour, (H, W), rows[vr], cols[vc])
    return MeshArrays(vertices, faces, rgba, int(stride), px)


def write_ply(path, mesh: "MeshArrays") -> Path:
    """Binary little-endian PLY of a :class:`MeshArrays`, written atomically with NumPy: float32
    ``x y z``, uint8 ``red green blue alpha`` (when coloured), faces as ``uchar`` count + 3
    ``int`` indices -- the layout of trimesh's PLY writer, which reads it back identically,
    without importing trimesh (0.5 s) or building its object."""
    path = Path(path)
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.faces)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    props = ["property float x", "property float y", "property float z"]
    if mesh.colours is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
        props += ["property uchar red", "property uchar green", "property uchar blue", "property uchar alpha"]
    vert = np.empty(len(v), dtype=fields)
    vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
    if mesh.colours is not None:
        c = np.asarray(mesh.colours, np.uint8)
        vert["red"], vert["green"], vert["blue"], vert["alpha"] = c[:, 0], c[:, 1], c[:, 2], c[:, 3]
    face = np.empty(len(f), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"] = 3
    face["v"] = f
    header = "\n".join(["ply", "format binary_little_endian 1.0", "comment hdrsff surface, micrometres",
                        f"element vertex {len(v)}", *props, f"element face {len(f)}",
                        "property list uchar int vertex_indices", "end_header"]) + "\n"
    with atomic_path(path) as tmp:
        try:
            with open(tmp, "wb") as fh:
                fh.write(header.encode("ascii"))
                fh.write(vert.tobytes())
                fh.write(face.tobytes())
        except OSError as err:
            raise HdrsffError(f"{path}: cannot write ({err.strerror or err})") from None
    return path


def write_surface_ply(path, depth_um, *, pixel_size_um: float = 1.0, colour=None, mask=None, step: int = 1,
                      decimate: int | None = None, flip_y: bool = True) -> Path:
    """``write_ply(path, mesh_arrays(depth_um, ...))`` (same parameters, the same bytes), with the
    PLY records built directly: 32-bit indices, float32 coordinates and the colours gathered at
    the vertices only, no (N, 3) float64 / (M, 3) int64 intermediates (3x faster on a
    megapixel map, the largest output of ``hdrsff reconstruct``)."""
    g = _mesh_grid(depth_um, pixel_size_um, mask, step, decimate)
    H, W, px, rows, cols, cell, used = g.H, g.W, g.px, g.rows, g.cols, g.cell, g.used
    sub = g.depth if g.stride == 1 else g.depth[np.ix_(rows, cols)]
    h, w = used.shape
    vflat = np.flatnonzero(used)  # row-major, the vertex order of mesh_arrays
    n_v = vflat.size
    if n_v >= 2 ** 31:
        raise ValueError("the mesh has more vertices than a PLY int index holds")
    index = np.full(h * w, -1, np.int32)
    index[vflat] = np.arange(n_v, dtype=np.int32)
    cflat = np.flatnonzero(cell)  # on the (h - 1, w - 1) grid of cells
    p = cflat + cflat // (w - 1)  # the cell's (row, col) corner on the (h, w) grid
    props = ["property float x", "property float y", "property float z"]
    if colour is not None:
        props += ["property uchar red", "property uchar green", "property uchar blue", "property uchar alpha"]
    # the records as plain little-endian arrays (structured dtypes would keep the GIL held: the
    # report is rendered on another thread meanwhile): vertices x, y, z float32 (+ RGBA bytes)
    vert = np.empty((n_v, 4 if colour is not None else 3), "<f4")
    vr, vc = np.divmod(vflat, w)
    vert[:, 0] = cols[vc] * px
    vert[:, 1] = ((H - 1 - rows[vr]) if flip_y else rows[vr]) * px
    vert[:, 2] = np.asarray(sub, np.float64).reshape(-1)[vflat] if sub.dtype != np.float32 else sub.reshape(-1)[vflat]
    if colour is not None:
        rgba = _vertex_colours(colour, (H, W), rows[vr], cols[vc])  # (n_v, 4) uint8
        vert.view(np.uint8).reshape(n_v, 16)[:, 12:] = rgba
    del vr, vc
    # faces: a count byte (3) and three little-endian int32 indices, 13 bytes each
    m = 2 * p.size
    idx = np.empty((m, 3), "<i4")
    a, b, d, e = index[p], index[p + w], index[p + w + 1], index[p + 1]
    first, second = ((a, b, d), (a, d, e)) if flip_y else ((a, d, b), (a, e, d))
    for k in range(3):
        idx[0::2, k] = first[k]
        idx[1::2, k] = second[k]
    face = np.empty((m, 13), np.uint8)
    face[:, 0] = 3
    face[:, 1:] = idx.view(np.uint8).reshape(m, 12)
    del idx
    header = "\n".join(["ply", "format binary_little_endian 1.0", "comment hdrsff surface, micrometres",
                        f"element vertex {n_v}", *props, f"element face {m}",
                        "property list uchar int vertex_indices", "end_header"]) + "\n"
    path = Path(path)
    with atomic_path(path) as tmp:
        try:
            with open(tmp, "wb") as fh:
                fh.write(header.encode("ascii"))
                fh.write(memoryview(vert.reshape(-1).view(np.uint8)))
                fh.write(memoryview(face.reshape(-1)))
        except OSError as err:
            raise HdrsffError(f"{path}: cannot write ({err.strerror or err})") from None
    return path


def write_mesh(mesh, path, format: str | None = None) -> Path:  # noqa: A002 - the pipeline's name
    """Write a mesh atomically (:func:`hdrsff.io.atomic_path`) with trimesh's exporters.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    path : str or Path
    format : {"ply", "stl", "obj"}, optional
        Default: from the suffix of ``path``, else ``"ply"``.
        ``ply``: binary little-endian PLY, float32 vertices (trimesh's PLY writer) and uint8 RGBA
        vertex colours;
        ``stl``: binary STL (float32 coordinates, no colours: STL has none);
        ``obj``: text OBJ with the vertex colours as ``v x y z r g b`` (8 decimals).

    Returns the path.  Raises HdrsffError for an unknown format or a failed write.
    """
    trimesh = _trimesh()
    path = Path(path)
    fmt = (format or path.suffix.lstrip(".") or MESH_FORMATS[0]).lower().lstrip(".")
    if fmt not in MESH_FORMATS:
        raise HdrsffError(f"mesh format must be one of {', '.join(MESH_FORMATS)}, got {fmt!r}")
    if len(mesh.faces) == 0 and fmt == "obj":
        data = b"# hdrsff: empty mesh\n"  # trimesh writes bare "v" / "f" lines for an empty mesh
    elif fmt == "ply":
        data = trimesh.exchange.ply.export_ply(mesh, encoding="binary")
    elif fmt == "stl":
        data = trimesh.exchange.stl.export_stl(mesh)
    else:
        data = trimesh.exchange.obj.export_obj(mesh, include_normals=False, include_color=True,
                                               include_texture=False, header="hdrsff")
    if isinstance(data, str):
        data = data.encode("utf-8")
    with atomic_path(path) as tmp:
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
        except OSError as err:
            raise HdrsffError(f"{path}: cannot write ({err.strerror or err})") from None
    return path


# --------------------------------------------------------------------------------------------
# height TIFF
# --------------------------------------------------------------------------------------------
def write_height_tiff(path, depth_um, pixel_size_um: float) -> Path:
    """Write the height map as a float32 TIFF that carries its pixel size, atomically.

    * X/YResolution = ``1e4 / pixel_size_um`` pixels per centimetre, ResolutionUnit CENTIMETER:
      the TIFF 6.0 way, read by generic TIFF software (the same tags as
      :func:`hdrsff.io.write_tiff`'s ``resolution_um``).
    * ImageDescription ``ImageJ=1.11a`` / ``unit=um`` / ``vunit=um`` / ``min`` / ``max``: Fiji /
      ImageJ read the calibration from it.  ImageJ's TIFF reader takes pixel width = 1 /
      XResolution in the ResolutionUnit (cm here) and, when the description says ``unit=um``
      after a centimetre unit, multiplies by 10^4 (``FileOpener.decodeDescriptionString``), so
      it shows the pixel size in micrometres.  Deviation from "unit=micron": with a centimetre
      resolution ImageJ applies that conversion only for the exact text ``um``; ``micron`` would
      be read as a pitch 10^4 times too small.  ``min`` / ``max`` (finite heights) set Fiji's
      display range; ``vunit`` labels the values as micrometres.

    Parameters
    ----------
    depth_um : (H, W) array_like of float
        Heights in micrometres (NaN kept).
    pixel_size_um : float
        Pixel pitch in micrometres.
    """
    d = np.asarray(depth_um)
    if d.ndim != 2:
        raise ValueError(f"write_height_tiff expects an (H, W) height map, got shape {d.shape}")
    d = d.astype(np.float32, copy=False)
    px = float(pixel_size_um)
    if not (math.isfinite(px) and px > 0):
        raise ValueError(f"pixel_size_um must be positive, got {pixel_size_um!r}")
    finite = d[np.isfinite(d)]
    lines = ["ImageJ=1.11a", "unit=um", "vunit=um"]
    if finite.size:
        lines += [f"min={float(finite.min())!r}", f"max={float(finite.max())!r}"]
    return write_tiff(path, d, resolution_um=px, description="\n".join(lines) + "\n")
