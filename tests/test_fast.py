"""The fast preset (``--fast``, ``ReconstructOptions.fast_preset``): more accurate than the OpenCV
pipeline, on data we did not make and on our own, and its log tone mapping."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from _synth import modified_laplacian_volume

from hdrsff import io as hio
from hdrsff.options import ReconstructOptions
from hdrsff.pipeline import reconstruct
from hdrsff.stream import reconstruct_stream, stack_slices
from hdrsff.tonemap.local import LOG_DECADES, StreamingLog

INDEPENDENT = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "independent_sim"


def _opencv_peer(manifest: Path) -> tuple[np.ndarray, np.ndarray]:
    """What a user writes with OpenCV alone (benchmarks/peer_opencv.py): CalibrateDebevec on the
    middle slice's bracket, MergeDebevec per slice, log, modified Laplacian in a 9 x 9 box, argmax.
    Returns (depth in um, z)."""
    import cv2

    rows = list(csv.DictReader(open(manifest)))
    zs = sorted({float(r["z_um"]) for r in rows})
    by = {z: sorted([r for r in rows if float(r["z_um"]) == z], key=lambda r: float(r["exposure_s"])) for z in zs}

    def load(z):
        imgs = [cv2.imread(str(manifest.parent / r["file"]), cv2.IMREAD_COLOR) for r in by[z]]
        return imgs, np.array([float(r["exposure_s"]) for r in by[z]], np.float32)

    imgs, t = load(zs[len(zs) // 2])
    crf = cv2.createCalibrateDebevec().process(imgs, t)
    merge = cv2.createMergeDebevec()
    logs = []
    for z in zs:
        imgs, t = load(z)
        logs.append(np.log(cv2.cvtColor(merge.process(imgs, t, crf), cv2.COLOR_BGR2GRAY) + 1e-6))
    vol = modified_laplacian_volume(np.stack(logs), 9)
    return np.asarray(zs, np.float32)[np.argmax(vol, axis=0)], np.asarray(zs)


@pytest.mark.parametrize("scene", ["letter", "chip", "dome"])
def test_fast_is_more_accurate_than_the_opencv_pipeline_on_independent_scenes(scene):
    """On independent_sim (another renderer, exact truth) the fast preset's depth error is well below
    the OpenCV pipeline's (measured, RMSE in z-steps over the mask, fast / peer: letter 0.33 / 1.28,
    chip 1.24 / 4.57, dome 0.66 / 2.05; every scene in docs/performance.md)."""
    folder = INDEPENDENT / scene
    if not (folder / "truth.npy").is_file():
        pytest.skip("independent_sim not found")
    truth, mask = np.load(folder / "truth.npy"), np.load(folder / "mask.npy")
    dz = float(json.loads((folder / "meta.json").read_text())["z_step_um"])

    def rmse(d):
        return float(np.sqrt(np.mean((d[mask] - truth[mask]) ** 2))) / dz

    fast = reconstruct(folder / "hdr.csv", fast=True)
    peer, _ = _opencv_peer(folder / "hdr.csv")
    assert rmse(fast.depth) < 0.5 * rmse(peer)
    assert fast.params["fast"] and fast.params["tonemap"] == "log (fast)"


@pytest.fixture(scope="module")
def screw(tmp_path_factory):
    from hdrsff.simulate.acquire import simulate, write_acquisition

    root = tmp_path_factory.mktemp("fast")
    acq = simulate("screw", height=192, width=256, seed=2, mode="bracket")
    return acq, write_acquisition(acq, root / "acq")


def test_fast_is_more_accurate_than_the_opencv_pipeline_on_the_simulator(screw):
    import tifffile

    acq, folder = screw
    truth = tifffile.imread(folder / "truth" / "height_um.tiff")
    dz = float(np.mean(np.diff(acq.z_um)))
    fast = reconstruct(folder / "manifest.csv", fast=True)
    peer, _ = _opencv_peer(folder / "manifest.csv")
    rmse = lambda d: float(np.sqrt(np.mean((d - truth) ** 2))) / dz  # noqa: E731
    assert rmse(fast.depth) < rmse(peer)


def test_fast_api_is_the_stream_with_the_preset(screw):
    """``reconstruct(..., fast=True)`` is the streaming reconstruction with :meth:`fast_preset`."""
    _, folder = screw
    got = reconstruct(folder / "manifest.csv", fast=True)
    st = hio.load_stack(folder / "manifest.csv")
    want = reconstruct_stream(stack_slices(st), ReconstructOptions().fast_preset())
    np.testing.assert_array_equal(got.depth, want.depth)
    np.testing.assert_array_equal(got.all_in_focus, want.all_in_focus)
    o = got.options
    assert (o.fast, o.stream_depth, o.aggregation, o.align, o.segment) == (True, "fast", "box", False, False)


def test_cli_fast_writes_the_maps_and_no_mesh_or_report(screw, tmp_path):
    from typer.testing import CliRunner

    from hdrsff.cli import app

    _, folder = screw
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["reconstruct", str(folder / "manifest.csv"), "--out", str(out), "--fast", "-q"])
    assert r.exit_code == 0, r.output
    names = {p.name for p in out.iterdir()}
    assert {"depth.tiff", "reliability.tiff", "mask.png", "all_in_focus.png", "summary.json"} <= names
    assert "report.html" not in names and not any(n.startswith("surface.") for n in names)
    s = json.loads((out / "summary.json").read_text())
    assert s["options"]["fast"] is True and s["parameters"]["fast"] is True


def test_streaming_log_is_the_log_encoding_relative_to_the_first_slices_white():
    """The focus image is ``max(1 + log10(Y / Y_w) / D, 0)`` with ``Y_w`` the first slice's 99.9th
    percentile, fixed for the stack; scaling the radiance of every slice by one factor (another
    exposure scale of the merge) changes neither output."""
    rng = np.random.default_rng(0)
    slices = [np.exp(rng.normal(0, 2, (64, 80))).astype(np.float32) * (k + 1) for k in range(3)]

    def run(scale):
        tm = StreamingLog()
        out = [tm.push(s * np.float32(scale))[0] for s in slices]
        return tm, out

    tm, out = run(1.0)
    assert tm.white == pytest.approx(float(np.quantile(slices[0], 0.999)), rel=0.05)
    for s, (k, disp, foc) in zip(slices, out):
        want = np.maximum(1 + np.log10(s / np.float32(tm.white)) / LOG_DECADES, 0)
        np.testing.assert_allclose(foc, want, atol=2e-5)
        np.testing.assert_allclose(disp, np.clip(s / tm.white, 0, 1) ** (1 / 2.2), atol=2e-5)
    _, scaled = run(1000.0)
    for (_, d1, f1), (_, d2, f2) in zip(out, scaled):
        np.testing.assert_allclose(f1, f2, atol=2e-5)
        np.testing.assert_allclose(d1, d2, atol=2e-5)
