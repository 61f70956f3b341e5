"""End-to-end reconstruction on synthetic stacks written to disk as a user would."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from _synth import synth_stack

import hdrsff
from hdrsff import pipeline


def write_stack(folder: Path, synth, *, colour=False, bits=8, z_offset=-140.0, shuffle=True) -> Path:
    """Write a synthetic stack as PNG frames plus a CSV manifest (rows shuffled); return the manifest."""
    frames = folder / "frames"
    frames.mkdir(parents=True, exist_ok=True)
    rows = []
    vmax = (1 << bits) - 1
    for k, img in enumerate(synth.stack):
        v = np.rint(np.clip(img, 0, 1) * vmax).astype(np.uint16 if bits > 8 else np.uint8)
        if colour:
            v = np.dstack([v, v, v])
            v[..., 0] = (v[..., 0] * 0.9).astype(v.dtype)  # a tint, in RGB order
            v = v[..., ::-1]  # cv2 writes BGR
        name = f"frames/z{k:02d}.png"
        cv2.imwrite(str(folder / name), v)
        rows.append(f"{name},{z_offset + float(synth.z[k]):.3f},0.01")
    if shuffle:
        rows = rows[::-1]
    man = folder / "manifest.csv"
    man.write_text("file,z_um,exposure_s\n" + "\n".join(rows) + "\n")
    return man


@pytest.fixture(scope="module")
def cone(tmp_path_factory):
    s = synth_stack((96, 112), 15, dz=2.0, surface="cone", blur=0.6, noise=0.004, quantize=True, seed=3)
    d = tmp_path_factory.mktemp("cone")
    return s, write_stack(d, s)


def test_reconstruct_recovers_height_in_micrometres(cone):
    s, man = cone
    rec = hdrsff.reconstruct(man)
    truth = s.height - 140.0  # the manifest's z offset
    err = rec.depth - truth
    dz = 2.0
    inner = (slice(8, -8), slice(8, -8))
    rmse = float(np.sqrt(np.mean(err[inner] ** 2)))
    assert rmse < 0.3 * dz, rmse  # sub-slice accuracy, in micrometres
    assert rec.depth.dtype == np.float32 and rec.depth.shape == (96, 112)
    assert np.isfinite(rec.depth).all() and np.isfinite(rec.reliability).all()
    # the all-in-focus image is closer to the sharp texture than the middle slice
    aif_err = np.sqrt(np.mean((rec.all_in_focus - s.texture)[inner] ** 2))
    mid_err = np.sqrt(np.mean((s.stack[7] - s.texture)[inner] ** 2))
    assert aif_err < 0.6 * mid_err


def test_quadtree_method_agrees_with_truth(cone):
    s, man = cone
    rec = hdrsff.reconstruct(man, method="quadtree")
    err = (rec.depth - (s.height - 140.0))[8:-8, 8:-8]
    assert np.sqrt(np.mean(err ** 2)) < 0.4 * 2.0


def test_stack_operator_runs_on_whole_stack(cone):
    s, man = cone
    rec = hdrsff.reconstruct(man, focus="LAP3")
    err = (rec.depth - (s.height - 140.0))[8:-8, 8:-8]
    assert np.sqrt(np.mean(err ** 2)) < 0.3 * 2.0


def test_outputs_match_formats_contract(cone, tmp_path):
    s, man = cone
    rec = hdrsff.reconstruct(man)
    paths = pipeline.write_outputs(rec, tmp_path / "out")
    depth = tifffile.imread(paths["depth"])
    assert depth.dtype == np.float32 and depth.shape == (96, 112)
    np.testing.assert_array_equal(depth, rec.depth)
    rel = tifffile.imread(paths["reliability"])
    assert rel.dtype == np.float32
    mask = cv2.imread(str(paths["mask"]), cv2.IMREAD_UNCHANGED)
    assert mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255}
    aif = cv2.imread(str(paths["all_in_focus"]), cv2.IMREAD_UNCHANGED)
    assert aif.shape[:2] == (96, 112) and aif.dtype == np.uint8
    summary = json.loads(paths["summary"].read_text())
    assert summary["hdrsff_version"] == hdrsff.__version__
    assert summary["parameters"]["focus"] == "SML" and summary["parameters"]["window"] == 9
    assert summary["input"]["n_slices"] == 15
    assert {"load", "read", "focus", "depth", "fusion", "write"} <= set(summary["timings_s"])
    assert not list((tmp_path / "out").glob("*tmp*")), "temporary files left behind"
    # the surface mesh is in micrometres on the reference grid, z = depth
    import trimesh

    mesh = trimesh.load(paths["surface"], process=False)
    assert len(mesh.vertices) == 96 * 112
    np.testing.assert_allclose(np.sort(mesh.vertices[:, 2]), np.sort(rec.depth.ravel()), atol=1e-3)
    html = paths["report"].read_text()
    assert "plotly" in html.lower() and 'src="http' not in html


def test_pixel_size_scales_mesh_and_x3p(cone, tmp_path):
    s, man = cone
    rec = hdrsff.reconstruct(man)
    paths = pipeline.write_outputs(rec, tmp_path / "o", pixel_size_um=2.5, x3p=True, report=False, mesh_format="stl")
    import trimesh

    from hdrsff.surface import read_x3p

    mesh = trimesh.load(paths["surface"], process=False)
    np.testing.assert_allclose(mesh.bounds[1, :2] - mesh.bounds[0, :2], [2.5 * 111, 2.5 * 95], rtol=1e-6)
    h, px, _ = read_x3p(paths["x3p"])
    assert px == pytest.approx(2.5)
    np.testing.assert_array_equal(h, rec.depth)


def test_colour_and_16_bit_input(tmp_path):
    s = synth_stack((64, 80), 9, dz=1.0, surface="plane", blur=0.8, seed=5)
    man = write_stack(tmp_path / "c16", s, colour=True, bits=16)
    rec = hdrsff.reconstruct(man)
    assert rec.all_in_focus.shape == (64, 80, 3)
    err = (rec.depth - (s.height - 140.0))[8:-8, 8:-8]
    assert np.sqrt(np.mean(err ** 2)) < 0.3
    paths = pipeline.write_outputs(rec, tmp_path / "out")
    aif = cv2.imread(str(paths["all_in_focus"]), cv2.IMREAD_UNCHANGED)
    assert aif.dtype == np.uint16 and aif.shape == (64, 80, 3)
    # colour is kept: the red channel was tinted down (RGB order in memory, BGR on disk)
    assert aif[..., 2].mean() < 0.95 * aif[..., 1].mean()


def test_textureless_and_saturated_patches_leave_no_spikes(tmp_path):
    s = synth_stack((128, 128), 15, dz=1.0, surface="bumps", blur=0.7, noise=0.003, quantize=True,
                    textureless=[(20, 20, 56, 56)], saturated=[(70, 64, 110, 110)], gain=6.0, seed=7)
    man = write_stack(tmp_path / "patches", s)
    rec = hdrsff.reconstruct(man)
    idx = rec.depth + 140.0  # back to slice units (dz = 1, z0 = 0)
    from hdrsff.experiments import spike_fraction

    assert spike_fraction(idx) <= 0.03
    assert np.isfinite(rec.depth).all()
    assert (~rec.result.reliable).any(), "the patches should be flagged unreliable"


def test_write_outputs_does_not_clobber_on_failure(cone, tmp_path, monkeypatch):
    s, man = cone
    rec = hdrsff.reconstruct(man)
    out = tmp_path / "out"
    pipeline.write_outputs(rec, out)
    before = (out / "depth.tiff").read_bytes()
    from hdrsff import io as hio

    def boom(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(hio, "write_png", boom)
    with pytest.raises(hdrsff.errors.HdrsffError, match="cannot write outputs"):
        pipeline.write_outputs(rec, out)
    # depth.tiff was rewritten atomically (complete), summary untouched, no temp files
    assert tifffile.imread(out / "depth.tiff").shape == (96, 112)
    assert not list(out.glob("*tmp*"))
    assert len(before) > 0


@pytest.mark.parametrize("args, word", [
    (["--interp", "bogus"], "interpolation"),
    (["--stream", "--interp", "bogus"], "interpolation"),
    (["--median", "-3"], "--median"),
    (["--threshold-db", "nan"], "--threshold-db"),
    (["--response-method", "nope"], "response method"),
    (["--aggregation", "gauss"], "aggregation"),
    (["--mesh-format", "xyz"], "--mesh-format"),
    (["--pixel-size", "inf"], "--pixel-size"),
    (["--pixel-size", "0"], "--pixel-size"),
    (["--follow", "--slices", "2"], "--slices"),
    (["--follow", "--follow-timeout", "0"], "--follow-timeout"),
])
def test_cli_refuses_bad_options_before_reading(cone, tmp_path, capsys, monkeypatch, args, word):
    """An option that could only fail (or mean nothing) once the stack is merged and measured
    is refused first: one line naming it, exit status 2, the stack not read, nothing written."""
    from hdrsff import cli
    from hdrsff import io as hio

    _, man = cone
    read = []
    monkeypatch.setattr(hio.Stack, "read", lambda *a, **k: read.append(1))
    with pytest.raises(SystemExit) as e:
        cli.main(["reconstruct", str(man), "--out", str(tmp_path / "o"), "-q"] + args)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert e.value.code == 2 and len(lines) == 1 and word in lines[0], lines
    assert not read and not (tmp_path / "o").exists()
    assert cli.MIN_SLICES == hio.MIN_SLICES


def test_a_stack_too_large_for_memory_is_refused_first(cone, monkeypatch, tmp_path):
    """Where the batch reconstruction cannot fit in the memory the system has, it is refused
    before any work, in one line that points to --stream (whose memory does not grow with the
    slices); the estimate grows with slices x pixels x exposures, and a stack that fits runs."""
    from hdrsff import io as hio
    from hdrsff import stages

    s, man = cone
    st = hio.load_stack(man)
    need = pipeline.batch_memory_bytes(st)
    monkeypatch.setattr(stages, "_available_memory", lambda: need - 1)
    read = []
    monkeypatch.setattr(hio.Stack, "read", lambda *a, **k: read.append(1))
    with pytest.raises(hdrsff.errors.HdrsffError, match="--stream") as e:
        hdrsff.reconstruct(man)
    assert str(man) in str(e.value) and "\n" not in str(e.value) and not read
    monkeypatch.undo()
    monkeypatch.setattr(stages, "_available_memory", lambda: need)
    assert hdrsff.reconstruct(man).depth.shape == (st.height, st.width)
    monkeypatch.setattr(stages, "_available_memory", lambda: None)  # a system that cannot say: no check
    assert hdrsff.reconstruct(man).depth.shape == (st.height, st.width)
    big = hio.Stack(st.source, st.slices * 2, st.height * 2, st.width, st.channels, st.dtype)
    assert pipeline.batch_memory_bytes(big) - 2.7e8 == pytest.approx(4 * (need - 2.7e8), rel=1e-6)


def test_stream_needs_three_slices(cone):
    """A stream that ends after two slices (a --follow that timed out) is refused in one line
    instead of giving a depth map of two slices."""
    from hdrsff.stream import reconstruct_stream, stack_slices

    _, man = cone
    two = list(stack_slices(hdrsff.io.load_stack(man)))[:2]
    with pytest.raises(hdrsff.errors.HdrsffError, match="only 2 slice"):
        reconstruct_stream(iter(two), source=man)


def test_cli_reconstruct_and_errors(cone, tmp_path):
    s, man = cone
    exe = [sys.executable, "-m", "hdrsff"]
    r = subprocess.run(exe + ["reconstruct", str(man), "--out", str(tmp_path / "o"), "-q"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "o" / "depth.tiff").exists()
    # bad input: one line naming the file and row, non-zero exit, no traceback
    bad = man.parent / "bad.csv"
    text = man.read_text().splitlines()
    text[3] = text[3].replace(",0.01", ",-1")
    bad.write_text("\n".join(text) + "\n")
    r = subprocess.run(exe + ["reconstruct", str(bad), "--out", str(tmp_path / "o2")], capture_output=True, text=True)
    assert r.returncode != 0
    lines = [l for l in r.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and "bad.csv" in lines[0] and "row 4" in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "o2" / "depth.tiff").exists()
    r = subprocess.run(exe + ["reconstruct", str(man), "--out", str(tmp_path / "o3"), "--focus", "NOPE"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "NOPE" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(exe + ["reconstruct", str(man), "--out", str(tmp_path / "o3"), "--window", "4"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "window" in r.stderr and "Traceback" not in r.stderr
    # a usage error (typer reports it through click, or its own copy of click): its message, exit 2
    r = subprocess.run(exe + ["reconstruct", str(man), "--out", str(tmp_path / "o3"), "--no-such-flag"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "no-such-flag" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = subprocess.run(exe + ["reconstruct"], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr


def test_cli_info(cone):
    s, man = cone
    r = subprocess.run([sys.executable, "-m", "hdrsff", "info", str(man)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["n_slices"] == 15 and info["width"] == 112 and info["height"] == 96


def test_save_radiance_and_tonemapped_of_a_drifting_colour_stack(tmp_path):
    """--save-radiance / --save-tonemapped: one registered page per slice, the reference slice unchanged."""
    import tifffile

    from hdrsff.pipeline import write_outputs
    from hdrsff.simulate.acquire import simulate, write_acquisition

    acq = simulate("letter", height=64, width=80, n_slices=5, seed=1, colour=True, drift_px=2)
    write_acquisition(acq, tmp_path / "a")
    rec = hdrsff.reconstruct(tmp_path / "a" / "manifest.csv")
    native = rec.hdr.radiance.copy()  # on each slice's own grid until written
    native_ref = native[rec.stack.reference_index]
    paths = write_outputs(rec, tmp_path / "o", save_radiance=True, save_tonemapped=True, report=False)
    rad = tifffile.imread(paths["radiance"])
    assert rad.shape == (5, 64, 80, 3) and rad.dtype == np.float32
    np.testing.assert_array_equal(rad[rec.stack.reference_index], native_ref)  # the reference grid is its own
    assert len(list(paths["radiance_hdr"].glob("slice_*.hdr"))) == 5
    assert len(list(paths["tonemapped"].glob("slice_*.png"))) == 5
    # registered: the neighbours of the reference correlate with it better than as recorded
    lum, raw = rad.mean(-1)[:, 4:-4, 4:-4], native.mean(-1)[:, 4:-4, 4:-4]
    ref = lum[rec.stack.reference_index].ravel()
    for k in (1, 3):
        assert np.corrcoef(lum[k].ravel(), ref)[0, 1] > np.corrcoef(raw[k].ravel(), ref)[0, 1]


def test_keep_radiance_false_frees_it_and_changes_nothing_else(tmp_path):
    """``keep_radiance=False`` (the CLI without --save-radiance): the radiance is dropped after the
    tone mapping, every result is the same, and asking to save it then is a clear error."""
    from hdrsff.errors import HdrsffError
    from hdrsff.pipeline import write_outputs
    from hdrsff.simulate.acquire import simulate, write_acquisition

    acq = simulate("letter", height=64, width=80, n_slices=5, seed=2)
    write_acquisition(acq, tmp_path / "a")
    kept = hdrsff.reconstruct(tmp_path / "a" / "manifest.csv")
    freed = hdrsff.reconstruct(tmp_path / "a" / "manifest.csv", keep_radiance=False)
    assert kept.hdr.radiance is not None and freed.hdr.radiance is None
    for name in ("depth", "reliability", "mask", "all_in_focus"):
        np.testing.assert_array_equal(getattr(kept, name), getattr(freed, name))
    with pytest.raises(HdrsffError, match="keep_radiance"):
        write_outputs(freed, tmp_path / "o", save_radiance=True, report=False, mesh=False)


def test_the_command_caps_malloc_arenas_unless_the_user_set_them(monkeypatch):
    """``hdrsff`` (cli.run) asks glibc for one malloc arena per worker thread (M_ARENA_MAX = -8),
    and leaves the allocator alone when MALLOC_ARENA_MAX is already set."""
    import ctypes
    import sys

    from hdrsff import _threads, cli

    calls = []

    class FakeLibc:
        def mallopt(self, param, value):
            calls.append((param.value, value.value))
            return 1

    monkeypatch.setattr(ctypes, "CDLL", lambda name: FakeLibc())
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setattr(_threads, "workers", lambda: 3)
    monkeypatch.delenv("MALLOC_ARENA_MAX", raising=False)
    cli._cap_malloc_arenas()
    assert calls == [(-8, 3)]
    monkeypatch.setenv("MALLOC_ARENA_MAX", "8")
    cli._cap_malloc_arenas()
    assert calls == [(-8, 3)]
