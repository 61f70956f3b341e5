"""The same HDR acquisition given four ways gives the same reconstruction; the CLI's errors.

A simulated bracketed stack is written as (a) the manifest with frames, (b) a folder of TIFF
files whose exposure times live only in their EXIF ExposureTime tag (``--bracket N``),
(c) an OME-TIFF with z and exposure as dimensions and (d) an OME-Zarr (Zarr v2 and v3).  Lossless
formats, so the depth maps must be identical (accuracy against the truth is tested in
tests/test_hdr_sff.py at a realistic size).  Also: ``hdrsff calibrate`` on one bracket, and the
one-line errors of what the system refuses or a format lacks.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from fractions import Fraction

import numpy as np
import pytest
import tifffile

import hdrsff
from hdrsff import io as hio
from hdrsff.simulate import simulate, write_acquisition


@pytest.fixture(scope="module")
def acquisition(tmp_path_factory):
    acq = simulate("dome", height=96, width=128, n_slices=7, seed=2, exposures=(0.0025, 0.01, 0.04))
    folder = write_acquisition(acq, tmp_path_factory.mktemp("dome") / "acq")
    return acq, folder


def _write_exif_folder(acq, folder, slices=None):
    """The acquisition's frames (of ``slices``, default all) as TIFF files named in acquisition
    order, each exposure time only in its EXIF ExposureTime tag (33434, RATIONAL)."""
    folder.mkdir()
    n = 0
    for p in range(acq.n_slices) if slices is None else slices:
        for q in range(acq.n_exposures):
            t = Fraction(acq.exposure(p, q)).limit_denominator(1_000_000)
            n += 1
            tifffile.imwrite(folder / f"img_{n}.tif", acq.frames[p][q],
                             extratags=[(33434, "2I", 1, (t.numerator, t.denominator), True)])
    return folder


def test_exif_folder_and_ome_tiff_match_the_manifest(acquisition, tmp_path):
    acq, folder = acquisition
    ref = hdrsff.reconstruct(folder / "manifest.csv", focus="SML")
    dz = float(np.diff(acq.z_um).mean())
    # (b) folder of TIFFs, exposure only in the EXIF ExposureTime tag
    exif_dir = _write_exif_folder(acq, tmp_path / "exif")
    z0 = float(acq.z_um[0])
    via_exif = hdrsff.reconstruct(exif_dir, z_step=dz, bracket=acq.n_exposures)
    assert via_exif.params["hdr"]
    np.testing.assert_allclose(via_exif.depth - via_exif.stack.z[0], ref.depth - z0, atol=1e-3)
    # (c) OME-TIFF (z, c=exposure, y, x) with the exposure times and the z spacing in the metadata
    data = np.stack([np.stack(acq.frames[p]) for p in range(acq.n_slices)])
    ome = tmp_path / "stack.ome.tif"
    tifffile.imwrite(ome, data, metadata={
        "axes": "ZCYX", "PhysicalSizeZ": dz, "PhysicalSizeZUnit": "µm",
        "Plane": {"ExposureTime": [acq.exposure(p, q) for p in range(acq.n_slices) for q in range(acq.n_exposures)],
                  "ExposureTimeUnit": ["s"] * data.shape[0] * data.shape[1]}})
    via_ome = hdrsff.reconstruct(ome)
    assert via_ome.stack.is_hdr and via_ome.stack.n_slices == acq.n_slices
    np.testing.assert_allclose(via_ome.depth - via_ome.stack.z[0], ref.depth - z0, atol=1e-3)
    # the exposure times were really read from each source (not defaulted)
    for st in (via_exif.stack, via_ome.stack):
        np.testing.assert_allclose(st.exposures, acq.exposure_table, rtol=1e-5)


def test_info_reports_the_bracket(acquisition):
    acq, folder = acquisition
    r = subprocess.run([sys.executable, "-m", "hdrsff", "info", str(folder / "manifest.csv")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["is_hdr"] and info["n_slices"] == acq.n_slices and info["n_frames"] == acq.n_slices * acq.n_exposures
    np.testing.assert_allclose(info["distinct_exposures_s"], sorted(acq.exposures_s))
    assert info["bit_depth"] == 8 and info["width"] == 128 and info["height"] == 96


def test_info_is_json_for_any_path(acquisition, tmp_path):
    """`hdrsff info` prints JSON that parses back, whatever the path: long (no line wrapping in
    a string) or with characters that look like markup."""
    acq, folder = acquisition
    odd = tmp_path / ("[bold]run " + "x" * 150)
    odd.mkdir()
    rows = (folder / "manifest.csv").read_text().splitlines()
    man = odd / "manifest.csv"
    man.write_text("\n".join([rows[0]] + [f"{folder / r.split(',', 1)[0]},{r.split(',', 1)[1]}" for r in rows[1:]])
                   + "\n")
    r = subprocess.run([sys.executable, "-m", "hdrsff", "info", str(man)], capture_output=True, text=True,
                       env={**os.environ, "COLUMNS": "80"})
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["source"] == str(man)


def test_calibrate_takes_one_bracket(acquisition, tmp_path):
    """`hdrsff calibrate` needs exposure brackets, not a focal stack: one bracket (one z) is a
    manifest or a folder it takes, and the curve it writes is the Python API's on those frames
    (to the CSV's 10 digits) and the camera's true one within 0.1 stop; `reconstruct` still
    refuses fewer than 3 slices."""
    from _camera import observed_range, rms_stops

    from hdrsff.response import Response, calibrate

    acq, folder = acquisition
    rows = (folder / "manifest.csv").read_text().splitlines()
    z0 = rows[1].split(",")[1]
    one = folder / "one_bracket.csv"
    one.write_text("\n".join([rows[0]] + [r for r in rows[1:] if r.split(",")[1] == z0]) + "\n")
    exe = [sys.executable, "-m", "hdrsff"]
    r = subprocess.run(exe + ["calibrate", str(one), "--out", str(tmp_path / "r.csv")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    got = Response.from_csv(tmp_path / "r.csv")
    bracket = np.stack(acq.frames[0])
    api = calibrate([bracket], [[acq.exposure(0, q) for q in range(acq.n_exposures)]])
    np.testing.assert_allclose(got.log_exposure, api.log_exposure, atol=1e-8)
    truth = Response.from_csv(folder / "truth" / "response.csv").log_exposure
    lo, hi = observed_range([bracket])
    err = rms_stops(got.log_exposure, truth, lo, hi)[0]
    print(f"one bracket: {err:.4f} stops over values {lo}..{hi}")
    assert err < 0.1
    # a folder of the bracket's frames, exposures in EXIF, no z step (calibration does not use z)
    exif_dir = _write_exif_folder(acq, tmp_path / "exif", slices=[0])
    r = subprocess.run(exe + ["calibrate", str(exif_dir), "--bracket", str(acq.n_exposures),
                              "--out", str(tmp_path / "f.csv")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    np.testing.assert_allclose(Response.from_csv(tmp_path / "f.csv").log_exposure, api.log_exposure, atol=1e-8)
    r = subprocess.run(exe + ["calibrate", str(exif_dir), "--out", str(tmp_path / "g.csv")], capture_output=True,
                       text=True)  # the bracket found from the EXIF times
    assert r.returncode == 0, r.stderr
    np.testing.assert_allclose(Response.from_csv(tmp_path / "g.csv").log_exposure, api.log_exposure, atol=1e-8)
    # shape from focus still needs 3 slices: one line, the manifest named, nothing written
    r = subprocess.run(exe + ["reconstruct", str(one), "--out", str(tmp_path / "o")], capture_output=True, text=True)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode != 0 and len(lines) == 1 and "one_bracket.csv" in lines[0] and "at least 3" in lines[0]
    assert "Traceback" not in r.stderr and not (tmp_path / "o").exists()


def _one_line_error(r, name: str) -> str:
    lines = r.stderr.splitlines()  # exactly one line: no blank line either (a piped stderr has no progress bar)
    assert r.returncode == 2 and len(lines) == 1 and name in lines[0] and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def test_unwritable_outputs_are_one_line_errors(acquisition, tmp_path):
    """An output the system refuses (here a file where its folder should be) ends `calibrate`,
    `simulate` and `evaluate` in one line naming it, exit status 2, no traceback, nothing else
    touched."""
    acq, folder = acquisition
    blocker = tmp_path / "a_file"
    blocker.write_text("keep me\n")
    exe = [sys.executable, "-m", "hdrsff"]
    run = lambda *a: subprocess.run(exe + [str(x) for x in a], capture_output=True, text=True)  # noqa: E731
    line = _one_line_error(run("calibrate", folder / "manifest.csv", "--out", blocker / "r.csv"), "r.csv")
    assert "response curve" in line
    _one_line_error(run("simulate", "dome", "--out", blocker, "--width", 64, "--height", 48, "--slices", 3), "a_file")
    _one_line_error(run("simulate", "dome", "--out", blocker / "acq", "--width", 64, "--height", 48, "--slices", 3),
                    "acq")
    truth = folder / "truth" / "height_um.tiff"
    _one_line_error(run("evaluate", truth, "--truth", truth, "--error-map", blocker / "e.png"), "a_file")
    line = _one_line_error(run("reconstruct", folder / "manifest.csv", "--out", tmp_path / "o", "--response",
                               tmp_path / "none.csv"), "none.csv")
    assert "no such response file" in line and not (tmp_path / "o").exists()
    assert blocker.read_text() == "keep me\n"


def test_os_errors_reach_the_user_as_one_line(monkeypatch, capsys, tmp_path):
    """An OSError that no stage turned into a message of its own (a full disk, say) still ends in
    one line naming the file, exit status 2, no traceback; markup-like characters in the path
    are printed as they are."""
    from hdrsff import cli

    where = str(tmp_path / "[red]run" / "x.png")

    def full_disk(*_a, **_k):
        raise OSError(28, "No space left on device", where)

    monkeypatch.setattr("hdrsff.io.load_stack", full_disk)
    with pytest.raises(SystemExit) as e:
        cli.main(["info", str(tmp_path)])
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert e.value.code == 2 and lines == [f"error: {where}: No space left on device"]


@pytest.mark.parametrize("args, word", [
    (["--width", "8"], "too small"),
    (["--noise", "-1"], "noise"),
    (["--magnification", "-2"], "magnification"),
    (["--drift", "-5"], "drift"),
])
def test_simulate_refuses_bad_parameters_in_one_line(tmp_path, capsys, args, word):
    """Parameters the simulator cannot take end `hdrsff simulate` in one line naming them, exit
    status 2, nothing written."""
    from hdrsff import cli

    with pytest.raises(SystemExit) as e:
        cli.main(["simulate", "dome", "--out", str(tmp_path / "acq"), "--width", "64", "--height", "48",
                  "--slices", "3"] + args)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert e.value.code == 2 and len(lines) == 1 and word in lines[0], lines
    assert not (tmp_path / "acq").exists()


def _write_ome_zarr(root, acq, zarr_format: int, *, bf2raw: bool = True, z_unit="micrometer", times: int = 1):
    """The acquisition as an OME-Zarr image (t, c = exposure, z, y, x): OME-NGFF 0.4 on Zarr v2 or
    0.5 on Zarr v3, as bioformats2raw lays it out (the image in ``0``, the exposure times in
    ``OME/METADATA.ome.xml``) or as a bare image group."""
    import zarr

    data = np.stack([np.stack(acq.frames[p]) for p in range(acq.n_slices)]).transpose(1, 0, 2, 3)[None]
    data = np.repeat(data, times, axis=0)
    dz = float(np.diff(acq.z_um).mean())
    g = zarr.open_group(str(root), mode="w", zarr_format=zarr_format)
    img = g.create_group("0") if bf2raw else g
    arr = img.create_array("0", shape=data.shape, dtype=data.dtype, chunks=(1, 1, 1) + data.shape[3:])
    arr[...] = data
    z_axis = {"name": "z", "type": "space"} | ({"unit": z_unit} if z_unit else {})
    ms = [{"version": "0.4" if zarr_format == 2 else "0.5",
           "axes": [{"name": "t", "type": "time"}, {"name": "c", "type": "channel"}, z_axis,
                    {"name": "y", "type": "space", "unit": "micrometer"},
                    {"name": "x", "type": "space", "unit": "micrometer"}],
           "datasets": [{"path": "0", "coordinateTransformations": [{"type": "scale", "scale": [1, 1, dz, 2, 2]}]}]}]
    if zarr_format == 2:
        img.attrs["multiscales"] = ms
    else:
        img.attrs["ome"] = {"version": "0.5", "multiscales": ms}
    if bf2raw:
        g.attrs["bioformats2raw.layout"] = 3
        (root / "OME").mkdir()
        planes = "".join(f'<Plane TheZ="{z}" TheC="{c}" TheT="0" ExposureTime="{acq.exposure(z, c) * 1e3}" '
                         f'ExposureTimeUnit="ms"/>' for z in range(acq.n_slices) for c in range(acq.n_exposures))
        (root / "OME" / "METADATA.ome.xml").write_text(
            '<?xml version="1.0" encoding="UTF-8"?><OME xmlns="http://www.openmicroscopy.org/Schemas/OME/2016-06">'
            f'<Image ID="Image:0"><Pixels ID="Pixels:0" DimensionOrder="XYZCT" Type="uint8" SizeX="{data.shape[4]}" '
            f'SizeY="{data.shape[3]}" SizeZ="{acq.n_slices}" SizeC="{acq.n_exposures}" SizeT="1">{planes}'
            '</Pixels></Image></OME>')
    return root


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_ome_zarr_matches_the_manifest(acquisition, tmp_path, zarr_format):
    """The same bracketed acquisition as an OME-Zarr (formats.md's input for large stacks): the
    exposures from its OME-XML, z from the coordinate transformations' scale and unit, the same
    pixels read plane by plane, so the same depth map as the manifest's (batch and --stream)."""
    acq, folder = acquisition
    root = _write_ome_zarr(tmp_path / "stack.ome.zarr", acq, zarr_format)
    st = hio.load_stack(root)
    assert st.kind == "zarr" and st.z_from == "OME-Zarr scale" and st.n_slices == acq.n_slices
    np.testing.assert_allclose(st.exposures, acq.exposure_table, rtol=1e-9)
    np.testing.assert_allclose(np.diff(st.z), float(np.diff(acq.z_um).mean()), rtol=1e-12)  # the scale written
    np.testing.assert_allclose(st.z - st.z[0], acq.z_um - acq.z_um[0], atol=2e-3)  # the stage, to its 1e-3 um
    np.testing.assert_array_equal(st.read(st.slices[3].frames[2]), acq.frames[3][2])
    ref = hdrsff.reconstruct(folder / "manifest.csv", focus="SML")
    via = hdrsff.reconstruct(root, focus="SML")
    np.testing.assert_allclose(via.depth - via.stack.z[0], ref.depth - float(acq.z_um[0]), atol=1e-3)
    from hdrsff.stream import reconstruct_stream, stack_slices

    s_ref = reconstruct_stream(stack_slices(hio.load_stack(folder / "manifest.csv")), source=folder)
    s_via = reconstruct_stream(stack_slices(st), source=root)
    np.testing.assert_allclose(s_via.depth - st.z[0], s_ref.depth - float(acq.z_um[0]), atol=1e-3)


def test_ome_zarr_errors_are_one_line(acquisition, tmp_path):
    """What an OME-Zarr lacks is said in one line naming it: exposure times for its channels, a
    length unit on z (then --z-step works), a single time point, the multiscales metadata."""
    import zarr

    acq, _ = acquisition
    exe = [sys.executable, "-m", "hdrsff"]
    info = lambda *a: subprocess.run(exe + ["info"] + [str(x) for x in a], capture_output=True, text=True)  # noqa: E731
    bare = _write_ome_zarr(tmp_path / "bare.zarr", acq, 2, bf2raw=False)
    assert "exposure times" in _one_line_error(info(bare), "bare.zarr")
    no_unit = _write_ome_zarr(tmp_path / "no_unit.zarr", acq, 3, z_unit=None)
    assert "--z-step" in _one_line_error(info(no_unit), "no_unit.zarr")
    r = info(no_unit, "--z-step", 2.5)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["z_um"]["step"] == pytest.approx(2.5)
    movie = _write_ome_zarr(tmp_path / "movie.zarr", acq, 2, times=2)
    assert "time points" in _one_line_error(info(movie), "movie.zarr")
    zarr.open_group(str(tmp_path / "plain.zarr"), mode="w", zarr_format=3).create_array("a", shape=(3, 8, 8),
                                                                                       dtype="uint8")
    assert "multiscales" in _one_line_error(info(tmp_path / "plain.zarr"), "plain.zarr")
    r = subprocess.run(exe + ["reconstruct", str(bare), "--out", str(tmp_path / "o"), "--follow"], capture_output=True,
                       text=True)
    assert "--stream" in _one_line_error(r, "bare.zarr") and not (tmp_path / "o").exists()


def test_pixel_size_from_the_metadata(acquisition, tmp_path):
    """The pixel size on the specimen comes from the file where it says so (OME PhysicalSizeX/Y,
    ImageJ resolution, OME-Zarr x/y scale), puts micrometres into the mesh and the summary, and
    --pixel-size overrides it; anisotropic pixels, or none given, leave the default of 1 um."""
    import trimesh

    acq, _ = acquisition
    data = np.stack([np.stack(acq.frames[p]) for p in range(acq.n_slices)])
    times = {"Plane": {"ExposureTime": [acq.exposure(p, q) for p in range(acq.n_slices) for q in range(acq.n_exposures)],
                       "ExposureTimeUnit": ["s"] * data.shape[0] * data.shape[1]}}
    dz = float(np.diff(acq.z_um).mean())

    def ome(name, px, py, unit="µm"):
        f = tmp_path / name
        tifffile.imwrite(f, data, metadata={"axes": "ZCYX", "PhysicalSizeZ": dz, "PhysicalSizeX": px,
                                            "PhysicalSizeXUnit": unit, "PhysicalSizeY": py, "PhysicalSizeYUnit": unit,
                                            **times})
        return f

    st = hio.load_stack(ome("a.ome.tif", 2.5, 2.5))
    assert st.pixel_size_um == pytest.approx(2.5) and st.pixel_size_from == "OME PhysicalSizeX"
    assert hio.load_stack(ome("nm.ome.tif", 500, 500, "nm")).pixel_size_um == pytest.approx(0.5)
    assert hio.load_stack(ome("aniso.ome.tif", 2.5, 3.0)).pixel_size_um is None
    grey = data[:, 0]  # an ImageJ hyperstack: 0.8 um pixels as 1.25 pixels per micron
    tifffile.imwrite(tmp_path / "ij.tif", grey, imagej=True, resolution=(1.25, 1.25),
                     metadata={"spacing": dz, "unit": "micron", "axes": "ZYX"})
    st = hio.load_stack(tmp_path / "ij.tif")
    assert st.pixel_size_um == pytest.approx(0.8) and st.pixel_size_from == "ImageJ resolution"
    assert hio.load_stack(_write_ome_zarr(tmp_path / "s.zarr", acq, 3)).pixel_size_um == pytest.approx(2.0)

    exe = [sys.executable, "-m", "hdrsff", "reconstruct", str(tmp_path / "a.ome.tif"), "--no-report", "-q"]
    extent = {}
    for extra, px, src in [([], 2.5, "OME PhysicalSizeX"), (["--pixel-size", "1.5"], 1.5, "given"),
                           (["--pixel-size", "1"], 1.0, "given")]:
        out = tmp_path / f"out{px}"
        r = subprocess.run(exe + ["--out", str(out)] + extra, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        params = json.loads((out / "summary.json").read_text())["parameters"]
        assert params["pixel_size_um"] == pytest.approx(px) and params["pixel_size_from"] == src
        v = trimesh.load(out / "surface.ply").vertices
        extent[px] = np.ptp(v[:, :2], axis=0)  # the specimen's (masked) extent in x and y, micrometres
    np.testing.assert_allclose(extent[2.5], 2.5 * extent[1.0], rtol=1e-5)
    np.testing.assert_allclose(extent[1.5], 1.5 * extent[1.0], rtol=1e-5)


def test_a_folder_of_brackets_is_found_without_bracket(acquisition, tmp_path):
    """A folder whose EXIF exposure times repeat a cycle (a camera bracketing at every z) is read
    as brackets of that cycle without --bracket; `--bracket 1` still reads one image per slice;
    times that do not cycle (auto exposure) stay one image per slice."""
    acq, _ = acquisition
    exif_dir = _write_exif_folder(acq, tmp_path / "exif")
    exe = [sys.executable, "-m", "hdrsff", "info", str(exif_dir), "--z-step", "2"]
    info = json.loads(subprocess.run(exe, capture_output=True, text=True, check=True).stdout)
    assert info["n_slices"] == acq.n_slices and info["is_hdr"]
    np.testing.assert_allclose(info["exposures_s"], acq.exposure_table, rtol=1e-5)
    info = json.loads(subprocess.run(exe + ["--bracket", "1"], capture_output=True, text=True, check=True).stdout)
    assert info["n_slices"] == acq.n_slices * acq.n_exposures and not info["is_hdr"]

    from hdrsff.io import bracket_cycle

    cyc = [0.01, 0.04, 0.16] * 5
    assert bracket_cycle(cyc) == 3 and bracket_cycle(cyc[:-1]) == 1  # a cycle cut short is no cycle
    assert bracket_cycle([0.01, 0.012, 0.011, 0.013, 0.01, 0.012]) == 1  # auto exposure
    assert bracket_cycle([0.01] * 9) == 1 and bracket_cycle(cyc[:6] + [None] * 3) == 1
    assert bracket_cycle([0.01, 0.04] * 2) == 1  # two cycles: fewer than 3 slices
    assert bracket_cycle([2.0 ** -k for k in range(16)], min_slices=1) == 16  # one bracket (calibration)
