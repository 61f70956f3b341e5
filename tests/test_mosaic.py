"""XY mosaics and batches on Dask (hdrsff.mosaic): a simulated 4 x 4 mosaic with exact truth.

The mosaic: 4 x 4 tiles of 128 x 96 px, 10 % overlap, a stage error per tile of up to 5 px on each
axis, the z reference drifting by one focus step from the first tile to the last, 8 slices x 3
exposures per tile.  One LocalCluster of 2 worker processes serves the module.
"""
from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
import tifffile

pytest.importorskip("dask.distributed")

from hdrsff import cli, reconstruct  # noqa: E402
from hdrsff.errors import InputError  # noqa: E402
from hdrsff.mosaic import read_mosaic_manifest, run_mosaic  # noqa: E402
from hdrsff.mosaic.manifest import read_mosaic  # noqa: E402
from hdrsff.mosaic.blend import fit_z_offsets  # noqa: E402
from hdrsff.mosaic.register import pair_shift, solve_positions, PairShift  # noqa: E402
from hdrsff.mosaic.tasks import close_client, make_client  # noqa: E402
from hdrsff.simulate.mosaic import simulate_mosaic, write_mosaic  # noqa: E402

PIXEL_UM = 4.0
EXPOSURES = (0.000625, 0.005, 0.04)


@pytest.fixture(scope="module")
def mosaic_dir(tmp_path_factory):
    mos = simulate_mosaic("screw", grid=(4, 4), tile_height=96, tile_width=128, n_slices=8, exposures=EXPOSURES,
                          seed=1, pixel_um=PIXEL_UM)
    return write_mosaic(mos, tmp_path_factory.mktemp("mos") / "scan")


@pytest.fixture(scope="module")
def truth(mosaic_dir):
    t = json.loads((mosaic_dir / "truth" / "mosaic.json").read_text())
    t["height"] = tifffile.imread(mosaic_dir / "truth" / "height_um.tiff")
    return t


@pytest.fixture(scope="module")
def client():
    c = make_client(n_workers=2, memory_limit="1GiB")
    yield c
    close_client(c)


@pytest.fixture(scope="module")
def stitched(mosaic_dir, client, tmp_path_factory):
    out = tmp_path_factory.mktemp("mosout") / "out"
    return out, run_mosaic(mosaic_dir / "manifest.csv", out, pixel_um=PIXEL_UM, client=client)


def _relative(p):
    p = np.asarray(p, np.float64)
    return p - p.mean(0)


def test_registration_recovers_the_stage_errors(stitched, truth):
    _, r = stitched
    err = _relative(r.positions) - _relative(truth["true_px"])
    print(f"registration: largest error {np.abs(err).max():.3f} px (stage errors up to "
          f"{np.abs(np.asarray(truth['true_px']) - truth['nominal_px']).max()} px)")
    assert np.abs(err).max() < 0.5, err
    assert sum(p["used"] for p in r.summary["registration"]) >= 20


def test_z_offsets_recover_the_drift(stitched, truth):
    _, r = stitched
    d = np.asarray(truth["z_drift_um"])
    err = (r.offsets_um - r.offsets_um.mean()) - (d - d.mean())
    print(f"z offsets: largest error {np.abs(err).max() / truth['z_step_um']:.3f} z-steps")
    assert np.abs(err).max() < 0.1 * truth["z_step_um"], err / truth["z_step_um"]


def _field_error(r, truth):
    """The mosaic's height minus the truth, on the field, the gauge (one constant) removed."""
    H, W = r.height.shape
    tp = np.asarray(truth["true_px"])
    shift = tp[0] - r.placed[0]  # the field of the truth vs the mosaic's: the same tile's corner
    th = truth["height"]
    ys, xs = np.mgrid[0:H, 0:W]
    ty, tx = ys + shift[0], xs + shift[1]
    inside = (ty >= 0) & (ty < th.shape[0]) & (tx >= 0) & (tx < th.shape[1]) & np.isfinite(r.height)
    e = np.full((H, W), np.nan, np.float32)
    e[inside] = r.height[inside] - th[ty[inside], tx[inside]]
    return e - np.nanmedian(e)


def test_seams_within_a_fifth_of_a_z_step(stitched, truth):
    _, r = stitched
    step = truth["z_step_um"]
    assert r.summary["seams"]["step_rms_z_steps"] <= 0.2
    e = _field_error(r, truth)
    seam = r.coverage >= 2
    seam_rms = float(np.sqrt(np.nanmean(e[seam] ** 2))) / step
    print(f"seam step RMS {r.summary['seams']['step_rms_z_steps']:.3f} z-steps; "
          f"height RMSE vs truth on the seams {seam_rms:.3f} z-steps")
    assert seam_rms <= 0.2


def test_per_tile_rmse_as_single_tile(stitched, truth, mosaic_dir):
    _, r = stitched
    e = _field_error(r, truth)
    step = truth["z_step_um"]
    th, tw = 96, 128
    ratios = []
    for k, name in enumerate(truth["tiles"]):
        single = reconstruct(mosaic_dir / "tiles" / name / "manifest.csv")
        t_truth = tifffile.imread(mosaic_dir / "tiles" / name / "truth" / "height_um.tiff")
        rmse_single = float(np.sqrt(np.mean((single.depth - t_truth) ** 2)))
        y, x = r.placed[k]
        rmse_mosaic = float(np.sqrt(np.nanmean(e[y:y + th, x:x + tw] ** 2)))
        ratios.append(rmse_mosaic / rmse_single)
    ratios = np.array(ratios)
    print(f"per-tile RMSE mosaic / single: mean {ratios.mean():.3f}, range {ratios.min():.3f}..{ratios.max():.3f}")
    # on average the same (the overlaps, averaged over two tiles, are if anything better); a single
    # tile differs by its z offset's fit error and its share of blended overlap
    assert abs(ratios.mean() - 1) <= 0.05
    assert ratios.max() <= 1.15


def test_ome_zarr_is_ngff_05_multiscale(stitched):
    import zarr
    from ome_zarr.io import parse_url
    from ome_zarr.reader import Reader

    out, r = stitched
    root = zarr.open_group(str(out / "mosaic.ome.zarr"), mode="r")
    assert root.metadata.zarr_format == 3
    for name, ref in (("height", r.height), ("all_in_focus", r.all_in_focus), ("reliability", r.reliability)):
        g = root[name]
        ms = g.attrs["ome"]["multiscales"][0]
        assert g.attrs["ome"]["version"] == "0.5"
        assert [a["unit"] for a in ms["axes"]] == ["micrometer", "micrometer"]
        assert ms["datasets"][0]["coordinateTransformations"][0]["scale"] == [PIXEL_UM, PIXEL_UM]
        assert len(ms["datasets"]) >= 2 and g["1"].shape == (ref.shape[0] // 2, ref.shape[1] // 2)
        np.testing.assert_array_equal(g["0"][:], ref)
        nodes = list(Reader(parse_url(str(out / "mosaic.ome.zarr" / name)))())
        assert nodes and len(nodes[0].data) == len(ms["datasets"])
    s = json.loads((out / "summary.json").read_text())
    assert s["failed_tiles"] == [] and (out / "report.html").is_file()


def _copy_scan(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_bad_tile_skipped_marked_then_resumed(stitched, mosaic_dir, truth, client, tmp_path):
    _, good = stitched
    scan = _copy_scan(mosaic_dir, tmp_path / "scan")
    name = truth["tiles"][5]
    bad = scan / "tiles" / name / "frames" / "z03_e1.png"
    saved = bad.read_bytes()
    bad.write_bytes(b"not a png")
    out = tmp_path / "out"
    r = run_mosaic(scan / "manifest.csv", out, pixel_um=PIXEL_UM, client=client)
    tiles = read_mosaic_manifest(scan / "manifest.csv")
    assert r.summary["failed_tiles"] == [tiles[5].name]
    assert tiles[5].name in r.summary["errors"][0] and "z03_e1.png" in r.summary["errors"][0]
    hole = r.coverage == 0
    assert hole.sum() > 0.5 * 96 * 128  # the tile's interior no neighbour covers
    assert np.isnan(r.height[hole]).all() and (r.reliability[hole] == 0).all()
    assert np.isfinite(r.height[~hole]).all()
    # the input mended, --resume recomputes that tile alone and gives the full mosaic
    bad.write_bytes(saved)
    done = []
    r2 = run_mosaic(scan / "manifest.csv", out, pixel_um=PIXEL_UM, client=client, resume=True,
                    on_tile=lambda i, t: done.append(i))
    assert done == [5]
    np.testing.assert_array_equal(r2.height, good.height)
    with pytest.raises(Exception, match="not empty"):
        run_mosaic(scan / "manifest.csv", out, pixel_um=PIXEL_UM, client=client)


def test_killing_a_worker_gives_identical_output(stitched, mosaic_dir, tmp_path):
    _, good = stitched
    import signal

    c = make_client(n_workers=2, memory_limit="1GiB")
    pids = c.run(os.getpid)
    killed = []
    try:
        def kill_one(i, t):
            if killed:
                return
            busy = [w for w, tasks in c.processing().items() if tasks]
            if busy:  # a worker with a tile in flight dies at once (SIGKILL: no clean shutdown)
                os.kill(pids[busy[0]], signal.SIGKILL)
                killed.append(busy[0])

        r = run_mosaic(mosaic_dir / "manifest.csv", tmp_path / "out", pixel_um=PIXEL_UM, client=c, on_tile=kill_one)
    finally:
        close_client(c)
    assert killed, "no worker was busy to kill"
    assert r.summary["failed_tiles"] == []
    np.testing.assert_array_equal(r.height, good.height)
    np.testing.assert_array_equal(r.all_in_focus, good.all_in_focus)


def _tile_arrays(mosaic_dir):
    """Every tile of the scan as ``(spec, z positions, exposures, (Z, C, H, W) uint8 frames)``."""
    import csv

    import cv2

    rows = list(csv.DictReader(open(mosaic_dir / "manifest.csv")))
    for spec in read_mosaic_manifest(mosaic_dir / "manifest.csv"):
        mine = [r for r in rows if float(r["x_um"]) == spec.x_um and float(r["y_um"]) == spec.y_um]
        zs = sorted({float(r["z_um"]) for r in mine})
        ex = sorted({float(r["exposure_s"]) for r in mine})
        frame = {(float(r["z_um"]), float(r["exposure_s"])): r["file"] for r in mine}
        yield spec, zs, ex, np.stack([np.stack([cv2.imread(str(mosaic_dir / frame[z, e]), cv2.IMREAD_UNCHANGED)
                                                for e in ex]) for z in zs])


def test_ome_tiff_tiles_with_stage_positions(stitched, mosaic_dir, tmp_path):
    """The same scan as OME-TIFF stacks (z pages, the exposures as channels, Plane PositionX/Y/Z and
    PhysicalSizeX), one file per position: the same mosaic as from the CSV manifest."""
    _, good = stitched
    folder = tmp_path / "ome"
    folder.mkdir()
    for spec, zs, ex, data in _tile_arrays(mosaic_dir):
        n = data.shape[0] * data.shape[1]
        tifffile.imwrite(folder / f"{spec.name}.ome.tif", data, metadata={
            "axes": "ZCYX", "PhysicalSizeX": PIXEL_UM, "PhysicalSizeY": PIXEL_UM,
            "Plane": {"ExposureTime": [e for _ in zs for e in ex], "ExposureTimeUnit": ["s"] * n,
                      "PositionX": [spec.x_um] * n, "PositionY": [spec.y_um] * n, "PositionXUnit": ["µm"] * n,
                      "PositionYUnit": ["µm"] * n, "PositionZ": [z for z in zs for _ in ex],
                      "PositionZUnit": ["µm"] * n}})
    r = run_mosaic(folder, tmp_path / "out")  # the pixel size from PhysicalSizeX, tiles in turn
    assert r.summary["pixel_um"] == PIXEL_UM and r.summary["failed_tiles"] == []
    np.testing.assert_allclose(r.height, good.height, atol=1e-3, equal_nan=True)
    plain = tmp_path / "plain"
    plain.mkdir()
    for f in sorted(folder.iterdir())[:2]:
        tifffile.imwrite(plain / f.name, tifffile.imread(f))  # no OME positions
    with pytest.raises(InputError, match="no stage position"):
        run_mosaic(plain, tmp_path / "out2", pixel_um=PIXEL_UM)


def test_one_multi_position_ome_tiff(stitched, mosaic_dir, tmp_path):
    """The same scan as one OME-TIFF holding an image series (OME Image) per stage position: the same
    mosaic as from the CSV manifest; a file of one series is a one-line error."""
    _, good = stitched
    path = tmp_path / "scan.ome.tif"
    tiles = list(_tile_arrays(mosaic_dir))
    with tifffile.TiffWriter(path, ome=True) as tw:
        for spec, zs, ex, data in tiles:
            n = data.shape[0] * data.shape[1]
            tw.write(data, metadata={
                "axes": "ZCYX", "PhysicalSizeX": PIXEL_UM, "PhysicalSizeY": PIXEL_UM,
                "Plane": {"ExposureTime": [e for _ in zs for e in ex], "ExposureTimeUnit": ["s"] * n,
                          "PositionX": [spec.x_um] * n, "PositionY": [spec.y_um] * n, "PositionXUnit": ["µm"] * n,
                          "PositionYUnit": ["µm"] * n, "PositionZ": [z for z in zs for _ in ex],
                          "PositionZUnit": ["µm"] * n}})
    specs = read_mosaic(path)
    assert len(specs) == len(tiles) and len({s.series for s in specs}) == len(specs)
    r = run_mosaic(path, tmp_path / "out")
    assert r.summary["pixel_um"] == PIXEL_UM and r.summary["failed_tiles"] == []
    np.testing.assert_allclose(r.height, good.height, atol=1e-3, equal_nan=True)
    one = tmp_path / "one.ome.tif"
    spec, zs, ex, data = tiles[0]
    tifffile.imwrite(one, data, metadata={"axes": "ZCYX", "Plane": {"PositionX": [0.0] * (data.shape[0] * data.shape[1]),
                                                                   "PositionY": [0.0] * (data.shape[0] * data.shape[1])}})
    with pytest.raises(InputError, match="1 image series"):
        read_mosaic(one)


def test_ome_zarr_tiles_with_stage_positions(stitched, mosaic_dir, tmp_path):
    """The same scan as OME-Zarr images in the bioformats2raw layout (OME-NGFF 0.5; exposure times and
    stage positions in OME/METADATA.ome.xml), one per position: the same mosaic."""
    import zarr

    _, good = stitched
    folder = tmp_path / "zarr"
    folder.mkdir()
    for spec, zs, ex, data in _tile_arrays(mosaic_dir):
        root = folder / f"{spec.name}.ome.zarr"
        g = zarr.open_group(str(root), mode="w", zarr_format=3)
        g.attrs["bioformats2raw.layout"] = 3
        img = g.create_group("0")
        tczyx = data.transpose(1, 0, 2, 3)[None]
        img.create_array("0", shape=tczyx.shape, dtype=tczyx.dtype, chunks=(1, 1, 1) + tczyx.shape[3:])[...] = tczyx
        img.attrs["ome"] = {"version": "0.5", "multiscales": [{"axes": [
            {"name": "t", "type": "time"}, {"name": "c", "type": "channel"}, {"name": "z", "type": "space"},
            {"name": "y", "type": "space", "unit": "micrometer"}, {"name": "x", "type": "space", "unit": "micrometer"}],
            "datasets": [{"path": "0", "coordinateTransformations": [
                {"type": "scale", "scale": [1, 1, 1, PIXEL_UM, PIXEL_UM]}]}]}]}
        planes = "".join(f'<Plane TheZ="{i}" TheC="{c}" TheT="0" ExposureTime="{e}" ExposureTimeUnit="s" '
                         f'PositionX="{spec.x_um}" PositionY="{spec.y_um}" PositionXUnit="µm" PositionYUnit="µm" '
                         f'PositionZ="{z}" PositionZUnit="µm"/>'
                         for i, z in enumerate(zs) for c, e in enumerate(ex))
        (root / "OME").mkdir()
        (root / "OME" / "METADATA.ome.xml").write_text(
            '<?xml version="1.0" encoding="UTF-8"?><OME xmlns="http://www.openmicroscopy.org/Schemas/OME/2016-06">'
            f'<Image ID="Image:0"><Pixels ID="Pixels:0" DimensionOrder="XYZCT" Type="uint8" SizeX="{data.shape[3]}" '
            f'SizeY="{data.shape[2]}" SizeZ="{len(zs)}" SizeC="{len(ex)}" SizeT="1">{planes}</Pixels></Image></OME>',
            encoding="utf-8")
    r = run_mosaic(folder, tmp_path / "out", pixel_um=PIXEL_UM)
    assert r.summary["failed_tiles"] == []
    np.testing.assert_allclose(r.height, good.height, atol=1e-3, equal_nan=True)


def test_pair_shift_and_global_solve_are_exact_on_a_known_shift():
    import cv2

    rng = np.random.default_rng(0)
    S = cv2.GaussianBlur(rng.random((300, 300)).astype(np.float32), (0, 0), 1.5)
    a, b = S[0:80, 0:100], S[3:83, 86:186]  # b commanded at x = 90, really at (3, 86)
    dy, dx, ncc = pair_shift(a, b, (0, 0), (0, 90), 12)
    assert abs(dy - 3) < 0.1 and abs(dx + 4) < 0.1 and ncc > 0.99
    P, pairs = solve_positions([[0, 0], [0, 90], [90, 0]],
                               [PairShift(0, 1, 3, -4, 1.0), PairShift(0, 2, -2, 1, 1.0), PairShift(1, 2, 9, 9, 0.9)])
    assert not pairs[2].used  # the inconsistent pair is dropped
    np.testing.assert_allclose(P[1] - P[0], [3, 86], atol=0.01)


def test_z_offsets_least_squares():
    o = np.array([0.0, 2.0, -1.0])
    diffs = [(a, b, -(o[a] - o[b]) + 0.0, 1.0) for a, b in ((0, 1), (1, 2), (0, 2))]
    np.testing.assert_allclose(fit_z_offsets(3, diffs), o - o.mean(), atol=1e-9)


def test_mosaic_manifest_errors(tmp_path):
    m = tmp_path / "m.csv"
    m.write_text("file,z_um,exposure_s\na.png,0,0.01\n")
    with pytest.raises(InputError, match="x_um and y_um"):
        read_mosaic_manifest(m)
    m.write_text("file,z_um,exposure_s,x_um,y_um\na.png,0,0.01,abc,0\n")
    with pytest.raises(InputError, match=r"row 2: x_um 'abc' is not a number"):
        read_mosaic_manifest(m)


def test_cli_mosaic_one_line_errors(mosaic_dir, tmp_path, capsys):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    with pytest.raises(SystemExit) as e:
        cli.main(["mosaic", str(mosaic_dir / "manifest.csv"), "--out", str(tmp_path / "full"), "--workers", "0",
                  "--pixel-size", "4"])
    cap = capsys.readouterr()
    assert e.value.code != 0 and "not empty" in cap.err and len(cap.err.strip().splitlines()) == 1
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"
    with pytest.raises(SystemExit) as e:
        cli.main(["mosaic", str(mosaic_dir / "tiles" / "tile_r0_c0" / "manifest.csv"), "--out", str(tmp_path / "o")])
    cap = capsys.readouterr()
    assert e.value.code != 0 and "x_um and y_um" in cap.err and "Traceback" not in cap.err


def test_batch_csv_with_a_bad_stack(mosaic_dir, tmp_path, capsys):
    import csv

    good = [str(mosaic_dir / "tiles" / n / "manifest.csv") for n in ("tile_r0_c0", "tile_r1_c1")]
    bad = tmp_path / "bad" / "manifest.csv"
    bad.parent.mkdir()
    bad.write_text("file,z_um,exposure_s\nmissing.png,0,0.01\nmissing.png,1,0.01\nmissing.png,2,0.01\n")
    with pytest.raises(SystemExit) as e:
        cli.main(["batch", *good, str(bad), "--out", str(tmp_path / "out"), "--workers", "2"])
    cap = capsys.readouterr()
    assert e.value.code == 0 and "2 of 3 stacks" in cap.out and "missing.png" in cap.err
    rows = list(csv.DictReader(open(tmp_path / "out" / "summary.csv")))
    assert [r["name"] for r in rows] == ["tile_r0_c0", "tile_r1_c1", "bad"]
    assert [r["ok"] for r in rows] == ["True", "True", "False"] and "missing.png" in rows[2]["error"]
    single = reconstruct(good[0])
    assert float(rows[0]["depth_mean_um"]) == pytest.approx(float(single.depth.mean()), rel=1e-6)
    assert (tmp_path / "out" / "tile_r0_c0" / "depth.tiff").is_file()
    # --resume: the finished stacks are kept, the failed one is tried again
    kept = (tmp_path / "out" / "tile_r0_c0" / "depth.tiff").stat().st_mtime_ns
    with pytest.raises(SystemExit) as e:
        cli.main(["batch", *good, str(bad), "--out", str(tmp_path / "out"), "--workers", "0", "--resume"])
    assert e.value.code == 0 and "missing.png" in capsys.readouterr().err
    assert (tmp_path / "out" / "tile_r0_c0" / "depth.tiff").stat().st_mtime_ns == kept
    assert [r["ok"] for r in csv.DictReader(open(tmp_path / "out" / "summary.csv"))] == ["True", "True", "False"]


def _peak_rss() -> int:
    """This process's peak resident memory (VmHWM, reset at exec: a spawned worker's own)."""
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    return 0


WORKER_LIMIT = 400 * 2**20


def test_tiled_field_equals_untiled_under_a_worker_memory_limit(tmp_path):
    """A 1536 x 1152 field (8 slices x 3 exposures) on 2 workers of 400 MiB: the blocks fit and give
    the in-memory result; the in-memory path, sent to the same workers, is killed for memory."""
    import dask
    from dask.distributed import KilledWorker

    from hdrsff.mosaic.tiled import reconstruct_tiled, reconstruct_untiled
    from hdrsff.simulate import simulate, write_acquisition

    acq = simulate("screw", height=1152, width=1536, n_slices=8, exposures=EXPOSURES, seed=2, pixel_um=2.0)
    src = write_acquisition(acq, tmp_path / "field") / "manifest.csv"
    step = float(np.diff(acq.z_um).mean())
    d0, r0, a0 = reconstruct_untiled(src)
    with dask.config.set({"distributed.worker.memory.target": False, "distributed.worker.memory.spill": False,
                          "distributed.worker.memory.pause": False, "distributed.scheduler.allowed-failures": 0}):
        c = make_client(n_workers=2, memory_limit=WORKER_LIMIT)
    try:
        d1, r1, a1 = reconstruct_tiled(src, block=384, client=c)  # 3 x 4 blocks
        tiled_peak = max(c.run(_peak_rss).values())
        with pytest.raises(KilledWorker):
            c.submit(reconstruct_untiled, src, pure=False).result()
    finally:
        close_client(c)
    print(f"tiled vs untiled: max |depth| {np.abs(d1 - d0).max() / step:.2e} z-steps; "
          f"worker peak {tiled_peak / 2**20:.0f} MiB of {WORKER_LIMIT / 2**20:.0f}")
    assert tiled_peak < WORKER_LIMIT
    assert np.abs(d1 - d0).max() <= 1e-4 * step
    assert np.abs(r1 - r0).max() <= 1e-4 and np.abs(a1 - a0).max() <= 1e-6
    # the depth is not trivially equal: it follows the truth (no refill here: judged by the median)
    err = np.median(np.abs(d0 - acq.height_um)) / step
    print(f"untiled median |error| {err:.3f} z-steps")
    assert err < 0.25


def test_tiled_reads_a_memory_mapped_tiff_as_the_frames(tmp_path):
    """Blocks of an uncompressed OME-TIFF read their windows through a memory map: the same result
    as the same frames read from PNG files."""
    from hdrsff.io import load_stack
    from hdrsff.mosaic.tiled import _page_offsets, reconstruct_tiled, reconstruct_untiled
    from hdrsff.simulate import simulate, write_acquisition

    acq = simulate("screw", height=192, width=256, n_slices=6, exposures=EXPOSURES, seed=4)
    png = write_acquisition(acq, tmp_path / "png") / "manifest.csv"
    n = acq.n_slices * acq.n_exposures
    tif = tmp_path / "field.ome.tif"
    mm = tifffile.memmap(tif, shape=(acq.n_slices, acq.n_exposures, 192, 256), dtype=np.uint8, metadata={
        "axes": "ZCYX", "Plane": {"ExposureTime": list(EXPOSURES) * acq.n_slices, "ExposureTimeUnit": ["s"] * n,
                                  "PositionZ": [float(z) for z in acq.z_um for _ in EXPOSURES],
                                  "PositionZUnit": ["µm"] * n}})
    mm[:] = np.array(acq.frames)
    mm.flush()
    del mm
    with load_stack(tif) as st:
        assert _page_offsets(st) is not None
    d0, _, a0 = reconstruct_untiled(png)
    d1, _, a1 = reconstruct_tiled(tif, block=96)
    np.testing.assert_array_equal(d1, d0)
    np.testing.assert_array_equal(a1, a0)
