"""hdrsff.surface: depth map -> triangle mesh (PLY / STL / OBJ) and the height TIFF."""
from __future__ import annotations

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")
tifffile = pytest.importorskip("tifffile")

from hdrsff.errors import HdrsffError  # noqa: E402
from hdrsff.surface import depth_to_mesh, mesh_stride, write_height_tiff, write_mesh  # noqa: E402


def _pixels_of(mesh, shape, px, flip_y=True):
    """(row, col) of every vertex, recovered from its x, y coordinates."""
    H, _ = shape
    col = np.rint(mesh.vertices[:, 0] / px).astype(int)
    yi = np.rint(mesh.vertices[:, 1] / px).astype(int)
    row = (H - 1 - yi) if flip_y else yi
    return row, col


def _ref_cells(valid):
    """Reference: every grid cell whose four corners are valid, by a plain loop."""
    H, W = valid.shape
    return [(r, c) for r in range(H - 1) for c in range(W - 1)
            if valid[r, c] and valid[r + 1, c] and valid[r, c + 1] and valid[r + 1, c + 1]]


@pytest.mark.parametrize("flip_y", [True, False])
def test_vertex_coordinates_are_col_row_times_pixel_and_depth(flip_y):
    rng = np.random.default_rng(1)
    H, W, px = 7, 9, 0.8
    depth = rng.normal(0, 50, (H, W)).astype(np.float32)
    mesh = depth_to_mesh(depth, pixel_size_um=px, flip_y=flip_y)
    assert len(mesh.vertices) == H * W
    row, col = _pixels_of(mesh, (H, W), px, flip_y)
    # coordinates are exactly on the grid, and every pixel is one vertex
    np.testing.assert_allclose(mesh.vertices[:, 0], col * px, rtol=0, atol=1e-12)
    y_expected = ((H - 1 - row) if flip_y else row) * px
    np.testing.assert_allclose(mesh.vertices[:, 1], y_expected, rtol=0, atol=1e-12)
    assert len(set(zip(row.tolist(), col.tolist()))) == H * W
    np.testing.assert_array_equal(mesh.vertices[:, 2], depth[row, col].astype(np.float64))
    # sampled points by hand: pixel (2, 5) and the top-left pixel
    for r, c in [(2, 5), (0, 0), (H - 1, W - 1)]:
        y = ((H - 1 - r) if flip_y else r) * px
        k = np.flatnonzero(np.isclose(mesh.vertices[:, 0], c * px) & np.isclose(mesh.vertices[:, 1], y))
        assert k.size == 1 and mesh.vertices[k[0], 2] == pytest.approx(float(depth[r, c]))


@pytest.mark.parametrize("flip_y", [True, False])
def test_plane_normals_point_up_and_area_is_exact(flip_y):
    """A tilted plane: every face normal equals the analytic one (up, not mirrored) and the
    total area equals the plane's area over the image rectangle."""
    H, W, px = 6, 8, 1.5
    a, b = 0.3, 0.2  # depth = a * (col px) + b * (row px)
    rr, cc = np.mgrid[:H, :W]
    depth = (a * cc * px + b * rr * px).astype(np.float64)
    mesh = depth_to_mesh(depth, pixel_size_um=px, flip_y=flip_y)
    # in mesh coordinates z = a x + b (H-1) px - b y (flipped) or z = a x + b y (not flipped)
    dzdy = -b if flip_y else b
    n = np.array([-a, -dzdy, 1.0]) / np.sqrt(1 + a * a + b * b)
    np.testing.assert_allclose(mesh.face_normals, np.broadcast_to(n, mesh.face_normals.shape), atol=1e-9)
    area = (H - 1) * (W - 1) * px * px * np.sqrt(1 + a * a + b * b)
    assert mesh.area == pytest.approx(area, rel=1e-12)


def test_face_count_of_a_masked_grid_by_hand():
    H, W = 10, 12
    depth = np.zeros((H, W), np.float32)
    mask = np.zeros((H, W), bool)
    mask[2:7, 3:10] = True  # 5 x 7 pixels -> 4 x 6 cells -> 48 triangles
    assert len(depth_to_mesh(depth, mask=mask).faces) == 48
    depth[4, 5] = np.nan  # an interior hole removes the 4 cells around it
    mesh = depth_to_mesh(depth, mask=mask)
    assert len(mesh.faces) == 2 * (24 - 4)
    assert len(mesh.vertices) == 5 * 7 - 1  # every masked-in finite pixel is used, no other
    mask2 = mask.copy()
    mask2[2, 3] = False  # a corner pixel of the rectangle: only its one cell goes
    assert len(depth_to_mesh(depth, mask=mask2).faces) == 2 * (24 - 4 - 1)


def test_no_face_touches_a_masked_pixel_and_every_full_cell_is_meshed():
    rng = np.random.default_rng(7)
    H, W, px = 24, 31, 2.0
    depth = rng.random((H, W)).astype(np.float32)
    mask = rng.random((H, W)) > 0.3
    depth[rng.random((H, W)) > 0.95] = np.nan
    mesh = depth_to_mesh(depth, pixel_size_um=px, mask=mask)
    row, col = _pixels_of(mesh, (H, W), px)
    valid = mask & np.isfinite(depth)
    assert valid[row, col].all()  # no vertex (hence no face) on a masked or NaN pixel
    cells = _ref_cells(valid)
    assert len(mesh.faces) == 2 * len(cells)
    # each face spans exactly one reference cell (its top-left pixel is the min row / col)
    fr, fc = row[mesh.faces], col[mesh.faces]
    got = sorted(zip(fr.min(1).tolist(), fc.min(1).tolist()))
    assert got == sorted(cells * 2)
    assert (fr.max(1) - fr.min(1) == 1).all() and (fc.max(1) - fc.min(1) == 1).all()
    assert np.all(mesh.face_normals[:, 2] > 0)


def test_vertex_colours_match_the_image():
    rng = np.random.default_rng(3)
    H, W, px = 8, 10, 1.0
    depth = rng.random((H, W)).astype(np.float32)
    rgb8 = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    mesh = depth_to_mesh(depth, colour=rgb8)
    row, col = _pixels_of(mesh, (H, W), px)
    vc = mesh.visual.vertex_colors
    assert vc.dtype == np.uint8 and vc.shape == (H * W, 4)
    np.testing.assert_array_equal(vc[:, :3], rgb8[row, col])
    assert (vc[:, 3] == 255).all()
    # float RGB in [0, 1] (with out-of-range values clipped) and float grey
    rgbf = rng.uniform(-0.1, 1.1, (H, W, 3)).astype(np.float32)
    vc = depth_to_mesh(depth, colour=rgbf).visual.vertex_colors
    np.testing.assert_array_equal(vc[:, :3], np.rint(np.clip(rgbf[row, col], 0, 1) * 255).astype(np.uint8))
    grey = rng.random((H, W)).astype(np.float32)
    vc = depth_to_mesh(depth, colour=grey).visual.vertex_colors
    g = np.rint(grey[row, col] * 255).astype(np.uint8)
    np.testing.assert_array_equal(vc[:, :3], np.stack([g, g, g], axis=1))
    # 16-bit is scaled by 65535
    rgb16 = rng.integers(0, 65536, (H, W, 3), dtype=np.uint16)
    vc = depth_to_mesh(depth, colour=rgb16).visual.vertex_colors
    np.testing.assert_array_equal(vc[:, :3], np.rint(rgb16[row, col] / 65535 * 255).astype(np.uint8))


def test_step_subsamples_and_keeps_the_full_extent():
    H, W, px = 10, 12, 0.5
    depth = np.arange(H * W, dtype=np.float32).reshape(H, W)
    mesh = depth_to_mesh(depth, pixel_size_um=px, step=3)
    row, col = _pixels_of(mesh, (H, W), px)
    assert sorted(set(row.tolist())) == [0, 3, 6, 9]
    assert sorted(set(col.tolist())) == [0, 3, 6, 9, 11]  # the last column is kept
    assert len(mesh.vertices) == 4 * 5 and len(mesh.faces) == 2 * 3 * 4
    np.testing.assert_array_equal(mesh.vertices[:, 2], depth[row, col])
    assert mesh.metadata["stride"] == 3


def test_decimate_is_the_smallest_stride_that_fits_the_target():
    rng = np.random.default_rng(5)
    H, W = 60, 80
    depth = rng.random((H, W)).astype(np.float32)
    mask = np.ones((H, W), bool)
    mask[:, :20] = False
    full = len(depth_to_mesh(depth, mask=mask).faces)
    for target in (full, full // 3, 500, 50, 2):
        mesh = depth_to_mesh(depth, mask=mask, decimate=target)
        s = mesh.metadata["stride"]
        assert len(mesh.faces) <= target
        assert s == mesh_stride(depth, mask=mask, max_faces=target)
        if s > 1:  # the next finer stride would exceed the target
            assert len(depth_to_mesh(depth, mask=mask, step=s - 1).faces) > target
    with pytest.raises(ValueError):
        depth_to_mesh(depth, decimate=1)


def test_ply_is_binary_and_reads_back_identically(tmp_path):
    rng = np.random.default_rng(11)
    H, W, px = 12, 15, 0.65
    depth = rng.normal(100, 30, (H, W)).astype(np.float32)
    mask = rng.random((H, W)) > 0.2
    rgb = rng.random((H, W, 3)).astype(np.float32)
    mesh = depth_to_mesh(depth, pixel_size_um=px, colour=rgb, mask=mask)
    out = write_mesh(mesh, tmp_path / "surface.ply")
    head = out.read_bytes()[:200]
    assert head.startswith(b"ply\nformat binary_little_endian 1.0\n")
    back = trimesh.load(out, process=False)
    np.testing.assert_allclose(back.vertices, mesh.vertices, rtol=1e-6, atol=1e-5)  # float32 in the file
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_array_equal(back.visual.vertex_colors, mesh.visual.vertex_colors)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["surface.ply"]  # no temporary left


def test_stl_and_obj_write_and_read_back(tmp_path):
    rng = np.random.default_rng(12)
    H, W, px = 9, 11, 2.5
    depth = rng.normal(0, 10, (H, W)).astype(np.float32)
    mask = np.ones((H, W), bool)
    mask[3:5, 4:7] = False
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    mesh = depth_to_mesh(depth, pixel_size_um=px, colour=rgb, mask=mask)

    stl = write_mesh(mesh, tmp_path / "s.stl")
    assert stl.stat().st_size == 84 + 50 * len(mesh.faces)  # binary STL
    back = trimesh.load(stl, process=False)
    np.testing.assert_allclose(back.triangles, mesh.triangles, rtol=1e-6, atol=1e-5)

    obj = write_mesh(mesh, tmp_path / "s.bin", format="OBJ")  # format wins over the suffix
    back = trimesh.load(obj, file_type="obj", process=False)
    np.testing.assert_allclose(back.vertices, mesh.vertices, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_array_equal(back.visual.vertex_colors, mesh.visual.vertex_colors)

    with pytest.raises(HdrsffError):
        write_mesh(mesh, tmp_path / "s.xyz")


def test_empty_mesh_when_everything_is_masked(tmp_path):
    depth = np.zeros((5, 5), np.float32)
    mesh = depth_to_mesh(depth, mask=np.zeros((5, 5), bool))
    assert len(mesh.faces) == 0 and len(mesh.vertices) == 0
    for fmt in ("ply", "stl", "obj"):
        assert write_mesh(mesh, tmp_path / f"e.{fmt}").stat().st_size > 0


def test_height_tiff_values_and_pixel_size(tmp_path):
    rng = np.random.default_rng(2)
    depth = rng.normal(-20, 5, (13, 17)).astype(np.float32)
    depth[3, 4] = np.nan
    px = 0.65
    out = write_height_tiff(tmp_path / "height.tiff", depth, px)
    with tifffile.TiffFile(out) as tif:
        page = tif.pages[0]
        data = page.asarray()
        assert data.dtype == np.float32
        np.testing.assert_array_equal(data, depth)  # NaN included (assert_array_equal treats NaN == NaN)
        xres = page.tags["XResolution"].value
        yres = page.tags["YResolution"].value
        unit = page.tags["ResolutionUnit"].value
        assert int(unit) == 3  # centimetre
        for num, den in (xres, yres):
            assert 1e4 / (num / den) == pytest.approx(px, rel=1e-6)  # um per pixel
        ij = tif.imagej_metadata
        assert ij is not None and ij["unit"] == "um"
        finite = depth[np.isfinite(depth)]
        assert float(ij["min"]) == pytest.approx(float(finite.min()))
        assert float(ij["max"]) == pytest.approx(float(finite.max()))
        # ImageJ's rule: pixel width = 1 / XResolution (cm) times 1e4 for "unit=um"
        assert (xres[1] / xres[0]) * 1e4 == pytest.approx(px, rel=1e-6)


def test_numpy_ply_writer_matches_trimesh(tmp_path):
    """write_ply (the pipeline's default path, no trimesh import) reads back as the same mesh."""
    from hdrsff.surface import mesh_arrays, write_ply

    rng = np.random.default_rng(5)
    depth = rng.normal(50, 10, (14, 19)).astype(np.float32)
    mask = rng.random((14, 19)) > 0.25
    rgb = rng.random((14, 19, 3)).astype(np.float32)
    arr = mesh_arrays(depth, pixel_size_um=1.5, colour=rgb, mask=mask)
    ref = depth_to_mesh(depth, pixel_size_um=1.5, colour=rgb, mask=mask)
    out = write_ply(tmp_path / "a.ply", arr)
    back = trimesh.load(out, process=False)
    np.testing.assert_allclose(back.vertices, ref.vertices, rtol=1e-6, atol=1e-5)
    np.testing.assert_array_equal(back.faces, ref.faces)
    np.testing.assert_array_equal(back.visual.vertex_colors, ref.visual.vertex_colors)
    grey = write_ply(tmp_path / "b.ply", mesh_arrays(depth, mask=mask))
    assert len(trimesh.load(grey, process=False).faces) == len(ref.faces)


@pytest.mark.parametrize("kw", [
    dict(pixel_size_um=1.5, colour="rgb", mask="mask"),
    dict(pixel_size_um=0.7, colour="grey", mask=None, flip_y=False),
    dict(pixel_size_um=2.0, colour=None, mask="mask", step=3),
    dict(pixel_size_um=1.0, colour="rgb", mask=None, decimate=120),
])
def test_direct_ply_writer_equals_mesh_arrays_then_write_ply(tmp_path, kw):
    """write_surface_ply (what reconstruct writes) gives the bytes of write_ply(mesh_arrays(...)),
    with masks, NaN depths, strides, decimation, both y conventions, grey / RGB / no colour."""
    from hdrsff.surface import mesh_arrays, write_ply, write_surface_ply

    rng = np.random.default_rng(7)
    depth = rng.normal(50, 10, (23, 31)).astype(np.float32)
    depth[3, 4] = np.nan
    images = {"rgb": rng.random((23, 31, 3)).astype(np.float32), "grey": rng.random((23, 31)).astype(np.float32),
              None: None}
    kw = dict(kw, colour=images[kw["colour"]], mask=(rng.random((23, 31)) > 0.2) if kw["mask"] else None)
    a = write_ply(tmp_path / "a.ply", mesh_arrays(depth, **kw)).read_bytes()
    b = write_surface_ply(tmp_path / "b.ply", depth, **kw).read_bytes()
    assert len(a) > 1000 and a == b


def test_vertex_colours_at_chosen_pixels_equal_the_whole_image_conversion():
    from hdrsff.surface import _vertex_colours

    rng = np.random.default_rng(5)
    grey = rng.random((40, 30), dtype=np.float32) * 1.2 - 0.1
    grey[3, 4], grey[5, 6] = np.nan, np.inf
    images = [grey, (rng.random((40, 30, 3)) * 65535).astype(np.uint16),
              (rng.random((40, 30, 4)) * 255).astype(np.uint8), grey[..., None]]
    r = rng.integers(0, 40, 500)
    c = rng.integers(0, 30, 500)
    r[:2], c[:2] = (3, 5), (4, 6)
    for img in images:
        assert np.array_equal(_vertex_colours(img, (40, 30), r, c), _vertex_colours(img, (40, 30))[r, c])
