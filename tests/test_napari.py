"""The napari plugin: the reader on each input kind, the Reconstruct widget (the depth of
``hdrsff reconstruct`` bit for bit, the viewer live during the run, Cancel), the writer, "Save
all outputs", the 3-D view of the surface, the Measure dock and ``hdrsff view``.

The GUI tests run under a virtual X server with Mesa's software OpenGL: started here (``Xvfb``)
when no display is set; without Xvfb they skip, saying so.  Without the ``napari`` extra only the
tests of the core pieces (cancellation, the layers as data) run.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import threading
import time

import numpy as np
import pytest
import tifffile

import hdrsff
from hdrsff import io as hio
from hdrsff.errors import Cancelled
from hdrsff.simulate import simulate, write_acquisition

H, W, SLICES = 96, 128, 7


@pytest.fixture(scope="module")
def screw(tmp_path_factory):
    """A small simulated screw (grey, five-exposure brackets): its folder and acquisition."""
    acq = simulate("screw", height=H, width=W, n_slices=SLICES, seed=1)
    return write_acquisition(acq, tmp_path_factory.mktemp("screw") / "acq"), acq


@pytest.fixture(scope="module")
def cli_out(screw, tmp_path_factory):
    """``hdrsff reconstruct`` of the screw at its defaults: the output folder."""
    from hdrsff import cli

    out = tmp_path_factory.mktemp("cli") / "out"
    with pytest.raises(SystemExit) as e:
        cli.main(["reconstruct", str(screw[0] / "manifest.csv"), "--out", str(out), "-q"])
    assert e.value.code == 0
    return out


# ---- core: cancellation through the progress callback ------------------------------------------
def _hdrsff_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("hdrsff")]


@pytest.mark.parametrize("at", ["merging", "focus", "fusion"])
def test_a_progress_callback_raising_cancelled_stops_the_run_and_its_threads(screw, at):
    """Raised while the brackets are merged (the reader's threads busy) or between stages: the
    run stops there, Cancelled comes through, and no thread of the reconstruction is left."""
    seen = []

    def progress(stage, done, total):
        seen.append(stage)
        if stage == at:
            raise Cancelled()

    with pytest.raises(Cancelled):
        hdrsff.reconstruct(screw[0] / "manifest.csv", progress=progress)
    assert seen[-1] == at and "fusion" not in seen[:-1]
    deadline = time.monotonic() + 2
    while _hdrsff_threads() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert _hdrsff_threads() == []


# ---- the layers as data --------------------------------------------------------------------------
def test_the_layers_of_a_reconstruction_are_its_arrays(screw):
    from hdrsff.napari import _layers

    rec = hdrsff.reconstruct(screw[0] / "manifest.csv")
    layers = {kw["name"]: (data, kw, kind) for data, kw, kind in _layers.reconstruction_layers(rec)}
    depth, kw, kind = layers[_layers.DEPTH]
    assert kind == "image" and depth is rec.depth and depth.dtype == np.float32
    assert kw["colormap"] == "viridis" and kw["scale"] == (1.0, 1.0)
    assert kw["contrast_limits"] == pytest.approx(np.percentile(rec.depth[rec.mask], [1, 99]))
    assert layers[_layers.MASK][2] == "labels"
    np.testing.assert_array_equal(layers[_layers.MASK][0], rec.mask)
    vertices, faces, values = layers[_layers.SURFACE][0]
    assert layers[_layers.SURFACE][2] == "surface" and faces.max() < len(vertices)
    np.testing.assert_array_equal(values, vertices[:, 0])  # coloured by height
    # every vertex is a specimen pixel at its depth (rows, columns in µm at 1 µm per pixel)
    r, c = vertices[:, 1].astype(int), vertices[:, 2].astype(int)
    assert rec.mask[r, c].all()
    np.testing.assert_allclose(vertices[:, 0], rec.depth[r, c], rtol=1e-6)


def _write_ome_tiff(path, acq, pixel_um):
    vol = np.stack([np.stack(acq.frames[p]) for p in range(acq.n_slices)])  # z, c = exposure, y, x
    n_z, n_c = vol.shape[:2]
    planes = {"ExposureTime": [acq.exposure(z, c) * 1e3 for z in range(n_z) for c in range(n_c)],
              "ExposureTimeUnit": ["ms"] * (n_z * n_c)}
    dz = float(np.diff(acq.z_um).mean())
    tifffile.imwrite(path, vol, ome=True, metadata={"axes": "ZCYX", "PhysicalSizeZ": dz, "PhysicalSizeX": pixel_um,
                                                    "PhysicalSizeY": pixel_um, "Plane": planes})
    return path


def _write_frames_folder(folder, acq, exposure=2):
    folder.mkdir()
    for p in range(acq.n_slices):
        hio.write_png(folder / f"slice_{p:02d}.png", acq.frames[p][exposure])
    return folder


def test_the_reader_opens_each_input_kind_with_the_stack_s_shape_and_scale(screw, tmp_path):
    from test_inputs_e2e import _write_ome_zarr

    from hdrsff.napari import _reader

    folder, acq = screw
    dz = float(np.diff(acq.z_um).mean())
    kinds = {
        "manifest": (folder / "manifest.csv", 1.0, dz),
        "frames": (_write_frames_folder(tmp_path / "frames", acq), 1.0, _reader.ASSUMED_Z_STEP),
        "ome-tiff": (_write_ome_tiff(tmp_path / "s.ome.tif", acq, 2.5), 2.5, dz),
        "ome-zarr": (_write_ome_zarr(tmp_path / "s.ome.zarr", acq, 3), 2.0, dz),
    }
    for kind, (path, px, step) in kinds.items():
        (data, kw, layer_type), = _reader.layers_of(path)[0]
        stack = _reader.open_stack(path)[0]
        n_e = len(stack.slices[0].frames)
        want = (stack.n_slices,) + ((n_e,) if n_e > 1 else ()) + (stack.height, stack.width)
        assert layer_type == "image" and data.shape == want, kind
        assert kw["scale"][0] == pytest.approx(step, rel=1e-6), kind
        assert kw["scale"][-2:] == (px, px) and kw["translate"][0] == pytest.approx(stack.z[0]), kind
        assert kw["axis_labels"] == (("z", "exposure", "y", "x") if n_e > 1 else ("z", "y", "x")), kind
        k = stack.n_slices // 2  # the pixels are the stack's
        np.testing.assert_array_equal(np.asarray(data[k]), np.stack(stack.read_slice(k)).squeeze(), err_msg=kind)


def test_a_colour_stack_and_its_all_in_focus_open_as_rgb(viewer, tmp_path):
    from hdrsff.napari import _layers
    from hdrsff.napari._reader import layers_of

    acq = simulate("letter", height=48, width=64, n_slices=5, seed=2, colour=True)
    manifest = write_acquisition(acq, tmp_path / "c") / "manifest.csv"
    (data, kw, _kind), = layers_of(manifest)[0]
    assert data.shape == (5, len(acq.exposures_s), 48, 64, 3) and kw["rgb"] and len(kw["scale"]) == 4
    stack_layer = viewer.add_image(data, **kw)
    assert stack_layer.rgb and stack_layer.ndim == 4
    rec = hdrsff.reconstruct(manifest)
    aif = next(d for d, k, _t in _layers.reconstruction_layers(rec) if k["name"] == _layers.ALL_IN_FOCUS)
    assert aif.shape == (48, 64, 3) and np.array_equal(aif, rec.all_in_focus)


def test_the_writer_round_trips_the_depth_as_a_float32_height_tiff(tmp_path):
    from hdrsff.cli import _pixel_size_of
    from hdrsff.napari._writer import write_depth

    depth = np.random.default_rng(0).normal(50, 10, (40, 60)).astype(np.float32)
    written = write_depth(str(tmp_path / "d.tiff"), depth, {"scale": (2.5, 2.5)})
    back = tifffile.imread(written[0])
    assert back.dtype == np.float32 and np.array_equal(back, depth)
    assert _pixel_size_of(tmp_path / "d.tiff") == (pytest.approx(2.5), "TIFF resolution")
    assert write_depth(str(tmp_path / "x.tiff"), np.zeros((3, 4, 5), np.uint8), {}) == []  # not a height map


def test_a_line_s_measure_is_the_metrology_of_the_depth_along_it():
    from hdrsff.metrology import profile, profile_parameters, step_height
    from hdrsff.napari._measure import measure_line

    yy, xx = np.mgrid[:60, :80]
    depth = (10.0 + 5.0 * (xx >= 40) + 0.1 * np.sin(yy)).astype(np.float32)
    m = measure_line(depth, (30, 5), (30, 75), 2.0, step=True)
    t, h = profile(depth, (5, 30, 75, 30), 2.0)
    np.testing.assert_array_equal(m.heights_um, h)
    np.testing.assert_array_equal(m.t_um, t)
    assert m.parameters == profile_parameters(h, spacing_um=2.0)
    assert m.step == step_height(depth, (5, 30, 75, 30), 2.0) and m.step["height_um"] == pytest.approx(5.0, abs=1e-3)
    assert "Ra" in m.text() and "step 5" in m.text()


# ---- the GUI -------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def display():
    """An X display for Qt and OpenGL: the session's own, else a virtual one (Xvfb, Mesa's software
    OpenGL) for the tests' time."""
    pytest.importorskip("napari")
    os.environ.setdefault("LIBGL_ALWAYS_SOFTWARE", "1")
    if os.environ.get("DISPLAY"):
        _qt_starts()
        return os.environ["DISPLAY"]
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        pytest.skip("no X display and no Xvfb to start one (apt-get install xvfb libgl1-mesa-dri)")
    r, w = os.pipe()
    # it ends with this process (Qt ends a process whose X server goes away, so not before)
    proc = subprocess.Popen([xvfb, "-displayfd", str(w), "-screen", "0", "1280x1024x24", "-nolisten", "tcp"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            preexec_fn=_die_with_parent)
    os.close(w)
    with os.fdopen(r) as f:
        number = f.readline().strip()
    if not number:
        proc.kill()
        pytest.skip("Xvfb did not start")
    os.environ["DISPLAY"] = f":{number}"
    _qt_starts()
    return os.environ["DISPLAY"]


def _qt_starts() -> None:
    """Skip, saying why, where Qt cannot open the display (a missing xcb library would otherwise
    abort this process): a QApplication started once in a child process first."""
    import sys

    r = subprocess.run([sys.executable, "-c", "from qtpy.QtWidgets import QApplication; QApplication([])"],
                       capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no message"])[-1]
        pytest.skip(f"Qt cannot start on the virtual display (the Qt xcb libraries: .ci/run installs them): {last}")


def _die_with_parent() -> None:
    """In the child: SIGTERM when the parent ends (Linux prctl PR_SET_PDEATHSIG)."""
    import ctypes
    import signal

    ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # 1: PR_SET_PDEATHSIG


@pytest.fixture
def viewer(display, make_napari_viewer):
    return make_napari_viewer()


def _run(widget, qtbot, timeout=60_000):
    """Run the widget's reconstruction; the progress reported and the Qt timer ticks seen meanwhile."""
    from qtpy.QtCore import QTimer

    seen, ticks = [], []
    widget._bridge.progressed.connect(lambda *a: seen.append((time.perf_counter(),) + a))
    timer = QTimer()
    timer.timeout.connect(lambda: ticks.append(time.perf_counter()))
    timer.start(5)
    worker = widget.run()
    with qtbot.waitSignal(worker.finished, timeout=timeout):
        pass
    qtbot.waitUntil(lambda: widget.run_button.enabled, timeout=5000)
    timer.stop()
    return seen, np.asarray(ticks)


def _live_while(seen, ticks) -> tuple[int, float, float]:
    """The ticks of the timer between the first and the last progress message the GUI thread
    received (the worker running), the longest pause between ticks and the window's length."""
    t0, t1 = seen[0][0], seen[-1][0]
    inside = ticks[(ticks >= t0) & (ticks <= t1)]
    gaps = np.diff(np.concatenate([[t0], inside, [t1]]))
    return inside.size, float(gaps.max()), t1 - t0


def test_run_at_defaults_gives_the_cli_s_depth_bit_for_bit(screw, cli_out, viewer, qtbot, tmp_path):
    """Open the manifest, Run at defaults: the layers appear, the depth is depth.tiff of
    ``hdrsff reconstruct`` bit for bit, the progress bar moved, the viewer processed events all
    along; "Save all outputs" writes the CLI's folder."""
    from hdrsff.napari import _layers
    from hdrsff.napari._widget import ReconstructWidget

    viewer.open(str(screw[0] / "manifest.csv"), plugin="hdrsff")
    widget = ReconstructWidget(viewer)
    seen, ticks = _run(widget, qtbot)
    assert widget.status.value == "done"
    depth = viewer.layers[_layers.DEPTH].data
    cli_depth = tifffile.imread(cli_out / "depth.tiff")
    assert depth.dtype == np.float32 and np.array_equal(depth, cli_depth)
    assert {_layers.ALL_IN_FOCUS, _layers.RELIABILITY, _layers.MASK, _layers.SURFACE} <= {ly.name for ly in viewer.layers}
    assert viewer.layers[_layers.SURFACE].ndim == 3
    assert any(stage == "merging" and done > 0 for _at, stage, done, _t in seen) and widget.progress.value > 0
    n, longest, window = _live_while(seen, ticks)
    print(f"run {window:.2f} s: {n} ticks of a 5 ms timer, longest pause {1e3 * longest:.0f} ms")
    assert n >= 10 and longest < 0.5  # the event loop kept running while the worker did

    written = viewer.layers[_layers.DEPTH].save(str(tmp_path / "depth.tiff"), plugin="hdrsff")  # the writer
    assert np.array_equal(tifffile.imread(written[0]), cli_depth)

    worker = widget.save(tmp_path / "saved")
    with qtbot.waitSignal(worker.finished, timeout=60_000):
        pass
    qtbot.waitUntil(lambda: widget.status.value == "saved", timeout=5000)
    saved = tmp_path / "saved"
    assert sorted(p.name for p in saved.iterdir()) == sorted(p.name for p in cli_out.iterdir())
    assert (saved / "depth.tiff").read_bytes() == (cli_out / "depth.tiff").read_bytes()
    for name in ("reliability.tiff", "mask.png", "reliable.png", "all_in_focus.png"):
        assert (saved / name).read_bytes() == (cli_out / name).read_bytes(), name


def test_cancel_stops_the_worker_early_and_adds_nothing(screw, viewer, qtbot):
    from hdrsff.napari._widget import ReconstructWidget

    viewer.open(str(screw[0] / "manifest.csv"), plugin="hdrsff")
    n_layers = len(viewer.layers)
    widget = ReconstructWidget(viewer)
    widget._bridge.progressed.connect(lambda stage, *_: stage == "merging" and widget.cancel())
    seen, _ticks = _run(widget, qtbot)
    assert widget.status.value == "cancelled" and widget.rec is None
    assert len(viewer.layers) == n_layers and not widget.save_button.enabled
    assert "fusion" not in [stage for _at, stage, *_ in seen]  # stopped before the last stage
    assert _hdrsff_threads() == []


def test_a_bad_option_or_a_vanished_frame_is_a_notification_not_a_traceback(screw, viewer, qtbot, tmp_path,
                                                                           monkeypatch):
    import napari.utils.notifications as notifications

    from hdrsff.napari._widget import ReconstructWidget

    said = []
    monkeypatch.setattr(notifications, "show_error", said.append)
    folder = shutil.copytree(screw[0], tmp_path / "acq")
    viewer.open(str(folder / "manifest.csv"), plugin="hdrsff")
    widget = ReconstructWidget(viewer)
    widget.window.value = 4
    assert widget.run() is None and said == ["--window must be a positive odd number of pixels, got 4"]
    widget.window.value = 9
    next((folder / "frames").iterdir()).unlink()  # gone since the stack was opened
    _run(widget, qtbot)
    assert widget.status.value == "failed" and len(said) == 2 and "\n" not in said[1]
    assert str(folder / "manifest.csv") in said[1] and widget.run_button.enabled


def test_the_manifest_gives_napari_the_reader_writer_and_both_widgets(display):
    import npe2

    pm = npe2.PluginManager.instance()
    pm.discover()
    mf = pm.get_manifest("hdrsff")
    assert [w.display_name for w in mf.contributions.widgets] == ["Reconstruct", "Measure"]
    assert mf.contributions.readers and mf.contributions.writers
    from hdrsff.napari._measure import MeasureWidget
    from hdrsff.napari._widget import ReconstructWidget

    for cmd, cls in (("hdrsff.reconstruct_widget", ReconstructWidget), ("hdrsff.measure_widget", MeasureWidget)):
        assert pm.commands.get(cmd) is cls


def test_the_reader_says_what_is_wrong_in_one_notification(tmp_path, display, monkeypatch):
    import napari.utils.notifications as notifications

    from hdrsff.napari._reader import read

    bad = tmp_path / "m.csv"
    bad.write_text("file,z_um\nnone.png,1\n")
    said = []
    monkeypatch.setattr(notifications, "show_error", said.append)
    assert read(str(bad)) == [(None,)]
    assert len(said) == 1 and str(bad) in said[0] and "\n" not in said[0]


def _colormap_positions(rgb, cmap) -> np.ndarray:
    """Where in ``cmap`` (0 .. 1) each colour lies, by its hue alone (the nearest direction in RGB:
    the shading scales a colour, it does not turn it)."""
    lut = np.asarray(cmap.map(np.linspace(0, 1, 256)))[:, :3]
    unit = lambda a: a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-9)  # noqa: E731
    return np.argmax(unit(np.asarray(rgb, np.float64)) @ unit(lut).T, axis=1) / 255.0


def test_the_3d_view_shows_the_surface_coloured_across_viridis(cli_out, display, make_napari_viewer):
    """A screenshot of the 3-D view (software OpenGL): the surface covers much of the canvas and its
    colours reach both ends of viridis (the screw's valleys and crests)."""
    from napari.utils.colormaps import ensure_colormap

    from hdrsff.napari import _layers
    from hdrsff.napari._view import show_3d

    viewer = make_napari_viewer(show=True)  # a hidden window's canvas is not drawn
    viewer.window._qt_window.resize(800, 600)
    depth, mask = tifffile.imread(cli_out / "depth.tiff"), hio.read_image(cli_out / "mask.png") > 0
    for data, kwargs, kind in _layers.result_layers(depth, np.zeros_like(depth), depth, mask, 8.0):
        getattr(viewer, f"add_{kind}")(data, **kwargs)  # 8 µm pixels: the screw in its proportions
    show_3d(viewer)
    shot = viewer.screenshot(canvas_only=True, flash=False)[..., :3].astype(np.float64)
    background = shot[0, 0]
    on = np.abs(shot - background).sum(-1) > 30
    fraction = float(on.mean())
    pos = _colormap_positions(shot[on], ensure_colormap("viridis"))
    lo, hi = np.percentile(pos, [2, 98])
    print(f"surface covers {100 * fraction:.1f} % of the canvas; its colours span viridis {lo:.2f} .. {hi:.2f}")
    assert fraction > 0.2
    assert lo < 0.25 and hi > 0.75


def test_the_measure_dock_profiles_a_drawn_line(cli_out, viewer):
    from hdrsff.metrology import profile
    from hdrsff.napari import _layers
    from hdrsff.napari._measure import MeasureWidget
    from hdrsff.napari._view import show_outputs

    show_outputs(viewer, cli_out)
    dock = MeasureWidget(viewer)
    depth = viewer.layers[_layers.DEPTH]
    px = float(depth.scale[-1])
    ends_um = np.array([[48.0, 10.0], [48.0, 118.0]]) * px  # world (y, x) in µm
    shapes = viewer.add_shapes(name="line", ndim=2)
    shapes.add_lines(ends_um)  # as drawn with the line tool
    m = dock.measure
    assert m is not None
    _t, h = profile(depth.data, (10, 48, 118, 48), px)
    np.testing.assert_array_equal(m.heights_um, h)
    assert "Ra" in dock.result.value


def test_hdrsff_view_opens_the_output_folder_s_layers(cli_out, viewer):
    from hdrsff.cli import _pixel_size_of
    from hdrsff.napari import _layers
    from hdrsff.napari._view import show_outputs

    from hdrsff.napari._reader import layers_of

    added = show_outputs(viewer, cli_out)
    names = [ly.name for ly in added]
    assert names == [_layers.ALL_IN_FOCUS, _layers.RELIABILITY, _layers.DEPTH, _layers.MASK, _layers.SURFACE]
    assert [kw["name"] for _d, kw, _k in layers_of(cli_out)[0]] == names  # the reader opens it the same way
    depth = viewer.layers[_layers.DEPTH]
    assert np.array_equal(depth.data, tifffile.imread(cli_out / "depth.tiff"))
    assert tuple(depth.scale) == (_pixel_size_of(cli_out / "depth.tiff")[0],) * 2


def test_hdrsff_view_without_the_extra_is_one_line_and_exit_1(cli_out, monkeypatch, capsys):
    import sys

    from hdrsff import cli

    monkeypatch.setitem(sys.modules, "napari", None)
    with pytest.raises(SystemExit) as e:
        cli.main(["view", str(cli_out)])
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert e.value.code == 1 and lines == ["hdrsff view needs the napari extra: pip install 'hdrsff[napari]'"]
