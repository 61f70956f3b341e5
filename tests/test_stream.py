"""Streaming reconstruction: running depth state, the stream pipeline, --follow."""
from __future__ import annotations

import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import hdrsff
from hdrsff import io as hio
from hdrsff.focus.depth import interpolate_peak
from hdrsff.stream import StreamingDepth, _Arrived, follow, reconstruct_stream, stack_slices


def _gauss_volume(p=11, shape=(40, 50), seed=0, z=None):
    rng = np.random.default_rng(seed)
    mu = rng.uniform(1.2, p - 2.2, shape)
    sig = rng.uniform(0.8, 2.5, shape)
    amp = rng.uniform(0.5, 3.0, shape)
    k = np.arange(p, dtype=np.float64)[:, None, None]
    vol = amp * np.exp(-0.5 * ((k - mu) / sig) ** 2) + 1e-3
    return vol.astype(np.float32), mu


def test_running_state_equals_the_three_point_fit_on_the_whole_volume():
    vol, mu = _gauss_volume()
    sd = StreamingDepth()
    for f in vol:
        sd.push(f)
    sub, rel, idx = sd.result()
    np.testing.assert_array_equal(idx, vol.argmax(0))
    want = interpolate_peak(vol, vol.argmax(0), "gauss", support=1)[0]
    inner = (idx > 0) & (idx < len(vol) - 1)
    np.testing.assert_allclose(sub[inner], want[inner], atol=2e-4)
    # a sampled Gaussian: the three-point Gaussian fit is exact
    np.testing.assert_allclose(sub[inner], mu[inner], atol=0.02)
    assert (rel[inner] > 3).all()


def test_running_state_with_uneven_z_and_decreasing_order():
    vol, mu = _gauss_volume(p=9, seed=2)
    z = np.cumsum(np.r_[0.0, np.linspace(1.0, 2.0, 8)])  # uneven spacing, micrometres
    fwd, back = StreamingDepth(), StreamingDepth()
    for f, zz in zip(vol, z):
        fwd.push(f, zz)
    for f, zz in zip(vol[::-1], z[::-1]):
        back.push(f, zz)
    s1, _, i1 = fwd.result()
    s2, _, i2 = back.result()
    inner = (i1 > 0) & (i1 < 8)
    # the same peak position, counted from either end
    np.testing.assert_allclose(s1[inner], 8 - s2[inner], atol=1e-3)


def test_state_does_not_grow_with_the_number_of_slices():
    sd = StreamingDepth()
    sizes = []
    for k in range(30):
        sd.push(np.random.default_rng(k).random((16, 16), np.float32))
        sizes.append(sum(a.nbytes for a in (sd.best, sd.index, sd.before, sd.after, sd.total, sd.total_abs,
                                            sd.low, *sd.ring)))
    assert len(set(sizes[sd.keep:])) == 1 and len(sd.ring) == sd.keep


def test_adaptive_running_state_is_the_batch_fit():
    """:meth:`StreamingDepth.result_adaptive` is ``interpolate_peak(support="auto")`` of the whole
    volume wherever the maximum is ``keep`` slices or more from both ends; nearer an end (where the
    batch fit shifts its window inward, beyond the kept samples) its median error is within 10 %; and its
    reliability is Pertuz's where the model's tails end within the window it sums over."""
    from hdrsff.focus.depth import reliability

    rng = np.random.default_rng(5)
    for p, sig_hi in ((14, 3.5), (30, 3.5), (9, 3.5), (14, 0.9)):
        shape = (50, 60)
        k = np.arange(p)[:, None, None]
        mu = rng.uniform(-0.5, p - 0.5, shape)
        sig = rng.uniform(0.6, sig_hi, shape)
        amp = rng.uniform(0.5, 3.0, shape)
        vol = (amp * np.exp(-0.5 * ((k - mu) / sig) ** 2) + 0.02 * rng.random((p,) + shape) + 1e-3).astype(np.float32)
        sd = StreamingDepth()
        for f in vol:
            sd.push(f)
        fit = sd.result_adaptive()
        sub, idx, valid, sg, am = fit.subslice, fit.index, fit.valid, fit.sigma, fit.amplitude
        want_sub, want_sig, want_amp = interpolate_peak(vol, vol.argmax(0), "gauss", support="auto")
        np.testing.assert_array_equal(idx, vol.argmax(0))
        inner = (idx >= sd.keep) & (idx <= p - 1 - sd.keep)
        if p > 2 * sd.keep + 1:
            assert inner.mean() > 0.2  # enough pixels tested
            np.testing.assert_allclose(sub[inner], want_sub[inner], atol=1e-5)
            np.testing.assert_allclose(sg[inner], want_sig[inner], rtol=1e-5)
            np.testing.assert_allclose(am[inner], want_amp[inner], rtol=1e-5)
        # near the ends, against the true peak: the median error within 10 % (+0.005 slices) of the batch fit's
        near = ~inner & (mu > 0) & (mu < p - 1)
        e_run = np.median(np.abs(sub - mu)[near])
        e_bat = np.median(np.abs(want_sub - mu)[near])
        assert e_run <= 1.1 * e_bat + 0.005, (p, e_run, e_bat)
        if sig_hi < 1:  # narrow curves: nothing of the model beyond +-3 slices, R as Pertuz's (per pixel)
            r1 = sd.result_adaptive(window=1).reliability
            exact = reliability(vol, sub, sg, np.where(valid, am, 0), window=1)
            ok = inner & valid & (exact > 0)
            assert ok.mean() > 0.2
            # within 0.2 dB (of 40-55 dB): the model's last bits beyond +-3 slices count as error
            np.testing.assert_allclose(r1[ok], exact[ok], atol=0.2)


def test_adaptive_running_state_bimodality_on_its_window():
    """``AdaptiveFit.bimodal`` is :func:`hdrsff.focus.depth.bimodal` of the curves with the samples more
    than ``keep`` slices from the maximum set to the curve's minimum, which is the floor instead of the
    median; it finds a second peak within the window and ignores a single one."""
    from hdrsff.focus.depth import bimodal

    rng = np.random.default_rng(7)
    p, shape = 16, (40, 50)
    k = np.arange(p)[:, None, None]
    mu = rng.uniform(0, p - 1, shape)
    second = mu + rng.choice([-4.0, -3.0, 3.0, 4.0, 8.0], shape)  # 8: beyond the kept samples
    h2 = np.where(rng.random(shape) < 0.5, rng.uniform(0.6, 0.9, shape), 0.0)
    vol = (np.exp(-0.5 * ((k - mu) / 0.8) ** 2) + h2 * np.exp(-0.5 * ((k - second) / 0.8) ** 2)
           + 0.01 * rng.random((p,) + shape)).astype(np.float32)
    for offset in (0.0, -0.5):  # a floor below 0 takes the other path
        v = vol + np.float32(offset)
        sd = StreamingDepth()
        for f in v:
            sd.push(f)
        got = sd.result_adaptive().bimodal
        idx = v.argmax(0)
        low = v.min(0)
        masked = np.where(np.abs(k - idx) <= sd.keep, v, low).astype(np.float32)
        np.testing.assert_array_equal(got, bimodal(masked, idx, median=low))
    near = (h2 > 0) & (np.abs(second - mu) <= 4) & (second > 0.5) & (second < p - 1.5)
    assert got[near].mean() > 0.9 and not got[h2 == 0].any()


def test_stream_running_and_fast(plain_stack):
    _, st = plain_stack
    auto = reconstruct_stream(stack_slices(st), align=False)
    three = reconstruct_stream(stack_slices(st), align=False, depth="fast")
    assert auto.params["depth"] == "running" and three.params["depth"] == "fast"
    assert auto.params["method"] == "pixel (streaming, adaptive fit)"
    assert three.params["reliability"] == "peak-to-mean (dB)" and auto.params["reliability"].startswith("Pertuz")
    np.testing.assert_array_equal(auto.result.index, three.result.index)  # the same running maximum
    assert (auto.result.subslice != three.result.subslice).any()


def test_running_state_parabola_and_none():
    vol, _ = _gauss_volume(seed=3)
    sd = StreamingDepth()
    for f in vol:
        sd.push(f)
    idx = vol.argmax(0)
    inner = (idx > 0) & (idx < len(vol) - 1)
    sub, _, _ = sd.result("parabola")
    want = interpolate_peak(vol, idx, "parabola", support=1)[0]
    np.testing.assert_allclose(sub[inner], want[inner], atol=2e-4)
    assert np.abs(sub - idx).max() <= 0.5 + 1e-6  # the vertex of a concave three-point parabola
    np.testing.assert_array_equal(sd.result("none")[0], idx.astype(np.float32))
    with pytest.raises(ValueError, match="interpolation"):
        sd.result("spline")


def _simulated(tmp_path_factory, specimen, height, width, seed, mode="bracket"):
    from hdrsff.simulate.acquire import simulate, write_acquisition

    root = tmp_path_factory.mktemp(specimen)
    acq = simulate(specimen, height=height, width=width, seed=seed, mode=mode)
    write_acquisition(acq, root / "acq")
    return acq, root / "acq"


@pytest.fixture(scope="module")
def acquisition(tmp_path_factory):
    return _simulated(tmp_path_factory, "screw", 192, 256, 1)


def test_stream_leaves_a_still_stack_on_its_grid(acquisition):
    """The stream's chain test (hdrsff.align.motion.ChainTest): a still stack is measured as it is, exactly as with
    the alignment off, and summary.json says why."""
    acq, folder = acquisition
    man = folder / "manifest.csv"
    on = reconstruct_stream(stack_slices(hio.load_stack(man)), source=man)
    off = reconstruct_stream(stack_slices(hio.load_stack(man)), source=man, align=False)
    assert not on.params["align"] and on.alignment is None
    assert on.params["align_reason"].startswith("still"), on.params["align_reason"]
    np.testing.assert_array_equal(on.depth, off.depth)


def test_stream_aligns_a_drifting_stack(tmp_path):
    from hdrsff.simulate.acquire import simulate, write_acquisition

    acq = simulate("screw", height=192, width=256, seed=1, drift_px=6)
    write_acquisition(acq, tmp_path / "acq")
    man = tmp_path / "acq" / "manifest.csv"
    rec = reconstruct_stream(stack_slices(hio.load_stack(man)), source=man)
    assert rec.params["align"] and rec.params["align_reason"].startswith("moving"), rec.params["align_reason"]
    raw = reconstruct_stream(stack_slices(hio.load_stack(man)), source=man, align=False)
    h = np.asarray(acq.specimen.height_um, np.float64)
    dz = float(np.mean(np.diff(acq.z_um)))
    cov = rec.alignment.coverage

    def rmse(d):
        return float(np.sqrt(np.mean(((d - h) / dz)[cov] ** 2)))

    assert rmse(rec.depth) < 0.7 * rmse(raw.depth), (rmse(rec.depth), rmse(raw.depth))  # measured 0.715 vs 1.124


def test_stream_is_as_accurate_as_the_batch_pipeline(acquisition):
    acq, folder = acquisition
    man = folder / "manifest.csv"
    h = np.asarray(acq.specimen.height_um, np.float64)
    dz = float(np.mean(np.diff(acq.z_um)))
    s = reconstruct_stream(stack_slices(hio.load_stack(man)), source=man)
    b = hdrsff.reconstruct(man)
    rs = np.sqrt(np.mean((s.depth - h) ** 2)) / dz
    rb = np.sqrt(np.mean((b.depth - h) ** 2)) / dz
    assert s.depth.shape == h.shape and np.isfinite(s.depth).all()
    assert rs < 0.6 and rs <= 1.3 * rb, (rs, rb)
    assert s.all_in_focus.shape == h.shape and 0 <= s.all_in_focus.min() and s.all_in_focus.max() <= 1


def _acquire_live(folder, tmp_path, batches, pause_s):
    """Start writing an acquisition into ``tmp_path / "live"`` as a camera program would: for each batch
    of manifest rows, their images are copied, then the rows appended; returns (writer thread, manifest)."""
    rows = (folder / "manifest.csv").read_text().splitlines(keepends=True)
    live = tmp_path / "live"
    (live / "frames").mkdir(parents=True)
    out = live / "manifest.csv"
    out.write_text(rows[0])

    def writer():
        for rs in batches:
            for r in rs:
                name = r.split(",")[0]
                shutil.copy(folder / name, live / name)
            with open(out, "a") as fh:
                fh.writelines(rs)
            time.sleep(pause_s)

    t = threading.Thread(target=writer)
    t.start()
    return t, out


def _rows(folder):
    return (folder / "manifest.csv").read_text().splitlines(keepends=True)[1:]


def test_follow_a_manifest_that_is_still_being_written(acquisition, tmp_path):
    """Rows and images appear one slice at a time; the result equals the complete stack's."""
    acq, folder = acquisition
    man = folder / "manifest.csv"
    by_z: dict = {}
    for r in _rows(folder):
        by_z.setdefault(r.split(",")[1], []).append(r)
    t, out = _acquire_live(folder, tmp_path, list(by_z.values()), 0.05)
    got = reconstruct_stream(follow(out, slices=len(by_z), timeout_s=5.0, poll_s=0.01), source=out)
    t.join()
    ref = reconstruct_stream(stack_slices(hio.load_stack(man)), source=man)
    assert got.stack.n_slices == len(by_z)
    np.testing.assert_allclose(got.depth, ref.depth, rtol=1e-4, atol=1e-3)  # up to float32 rounding


def test_follow_waits_for_the_last_slices_whole_bracket(acquisition, tmp_path):
    """An acquisition program that appends each frame's row as soon as the frame is written: the last
    slice (``slices=N``, no later row to mark it complete) is taken only once it has as many frames as
    the first slice, so every bracket arrives whole."""
    acq, folder = acquisition
    rows = _rows(folder)
    n_slices = len({r.split(",")[1] for r in rows})
    t, out = _acquire_live(folder, tmp_path, [[r] for r in rows], 0.03)
    arrived = list(follow(out, slices=n_slices, timeout_s=5.0, poll_s=0.01))
    t.join()
    ref = hio.load_stack(folder / "manifest.csv")
    assert [len(a.frames) for a in arrived] == [len(s.frames) for s in ref.slices]


def test_follow_retries_a_file_whose_writer_paused(tmp_path):
    """A frame that is still incomplete when its size has been stable for a poll (its writer paused)
    is read again at the next polls instead of ending the run; a file that stays broken ends it,
    after the timeout, with one error naming it."""
    import cv2

    from hdrsff.errors import HdrsffError

    rng = np.random.default_rng(0)
    img = (rng.random((64, 80)) * 255).astype(np.uint8)
    ok, buf = cv2.imencode(".png", img)
    data = buf.tobytes()
    live = tmp_path / "live"
    live.mkdir()
    target = live / "img_0.png"

    def writer():
        target.write_bytes(data[: len(data) // 2])  # the first half, then a pause of many polls
        time.sleep(0.25)
        with open(target, "ab") as fh:
            fh.write(data[len(data) // 2:])

    t = threading.Thread(target=writer)
    t.start()
    got = list(follow(live, z_step=1.0, slices=1, timeout_s=3.0, poll_s=0.01))
    t.join()
    assert len(got) == 1 and np.array_equal(got[0].frames[0], img)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "img_0.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(HdrsffError, match="img_0.png"):
        list(follow(broken, z_step=1.0, slices=1, timeout_s=0.3, poll_s=0.01))


def test_follow_gives_up_with_one_clear_error(tmp_path):
    from hdrsff.errors import HdrsffError

    man = tmp_path / "manifest.csv"
    man.write_text("file,z_um,exposure_s\n")
    with pytest.raises(HdrsffError, match="no complete slice appeared"):
        list(follow(man, timeout_s=0.2, poll_s=0.02))


def test_cli_stream_writes_the_outputs(acquisition, tmp_path):
    from typer.testing import CliRunner

    from hdrsff.cli import app

    _, folder = acquisition
    res = CliRunner().invoke(app, ["reconstruct", str(folder / "manifest.csv"), "--out", str(tmp_path / "o"),
                                   "--stream", "-q", "--no-report"])
    assert res.exit_code == 0, res.output
    for f in ("depth.tiff", "reliability.tiff", "mask.png", "all_in_focus.png", "surface.ply", "summary.json"):
        assert (tmp_path / "o" / f).is_file()
    import json

    assert json.loads((tmp_path / "o" / "summary.json").read_text())["parameters"]["mode"] == "stream"


def test_follow_a_folder_of_plain_frames(tmp_path):
    """Plain SFF frames appearing in a folder (--follow DIR --z-step): the same depth as the complete folder."""
    from hdrsff.simulate.acquire import simulate

    acq = simulate("dome", height=96, width=128, seed=2, mode="auto")
    live = tmp_path / "live"
    live.mkdir()
    dz = float(np.mean(np.diff(acq.z_um)))
    import cv2

    def writer():
        for k, fr in enumerate(acq.frames):
            cv2.imwrite(str(live / f"img_{k}.png"), fr[0])
            time.sleep(0.03)

    t = threading.Thread(target=writer)
    t.start()
    got = reconstruct_stream(follow(live, z_step=dz, slices=len(acq.frames), timeout_s=5.0, poll_s=0.01),
                             source=live)
    t.join()
    ref = reconstruct_stream(stack_slices(hio.load_stack(live, z_step=dz)), source=live)
    # equal up to float32 rounding: the registration's BLAS float32 reductions are not bit-reproducible across
    # thread schedules (two runs on the same files differ by ~1e-4 um), and the fill can amplify the last bit
    np.testing.assert_allclose(got.depth, ref.depth, rtol=1e-4, atol=1e-3)
    h = np.asarray(acq.specimen.height_um, np.float64) - acq.z_um[0]
    assert np.sqrt(np.mean((got.depth - h) ** 2)) / dz < 1.5


def test_stream_rejects_bad_options_in_one_line(acquisition):
    from hdrsff.errors import HdrsffError

    _, folder = acquisition
    st = hio.load_stack(folder / "manifest.csv")
    for kw, msg in (({"focus": "LAP3"}, "stack operator"), ({"align_model": "warp"}, "alignment model"),
                    ({"window": 4}, "odd")):
        with pytest.raises(HdrsffError, match=msg):
            reconstruct_stream(stack_slices(st), **kw)


@pytest.fixture(scope="module")
def letter_512(tmp_path_factory):
    return _simulated(tmp_path_factory, "letter", 384, 512, 0)


def test_stream_batch_depth_has_the_defaults_accuracy(letter_512):
    """``depth="batch"`` (the focus maps kept, the batch estimator and segmentation at the end): on the
    simulated letter at the experiments' size its depth error is close to the batch defaults' and below
    the running state's, whose adaptive fit is well below its three-point fit (measured: defaults 0.218,
    batch 0.226, running 0.244, ``depth="fast"`` 0.322 z-steps), and its specimen mask
    matches the batch one."""
    import tifffile

    from hdrsff.pipeline import reconstruct
    from hdrsff.segment import mask_iou

    acq, folder = letter_512
    st = hio.load_stack(folder / "manifest.csv")
    truth = tifffile.imread(folder / "truth" / "height_um.tiff")
    dz = float(np.mean(np.diff(acq.z_um)))

    def rmse(rec):
        return float(np.sqrt(np.mean((rec.depth - truth) ** 2))) / dz

    defaults = reconstruct(st)
    running = reconstruct_stream(stack_slices(st), source=folder)
    three = reconstruct_stream(stack_slices(st), source=folder, depth="fast")
    batch = reconstruct_stream(stack_slices(st), source=folder, depth="batch")
    assert rmse(batch) <= 1.1 * rmse(defaults)
    assert rmse(batch) <= rmse(running)
    assert rmse(running) <= 0.8 * rmse(three)
    assert mask_iou(batch.mask, defaults.mask) > 0.97 and running.mask.all()  # the running state: no mask
    assert batch.params["depth"] == "batch" and batch.params["segment"]


def test_cli_stream_depth_batch(acquisition, tmp_path):
    import json

    import cv2
    from typer.testing import CliRunner

    from hdrsff.cli import app

    _, folder = acquisition
    out = tmp_path / "o"
    res = CliRunner().invoke(app, ["reconstruct", str(folder / "manifest.csv"), "--out", str(out), "--stream",
                                   "--stream-depth", "batch", "-q", "--no-report"])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "summary.json").read_text())["parameters"]["depth"] == "batch"
    mask = cv2.imread(str(out / "mask.png"), cv2.IMREAD_UNCHANGED)
    assert 0.05 < (mask > 0).mean() < 0.98  # the specimen segmented, not the whole frame
    import subprocess
    import sys

    bad = subprocess.run([sys.executable, "-m", "hdrsff", "reconstruct", str(folder / "manifest.csv"), "--out",
                          str(tmp_path / "b"), "--stream", "--stream-depth", "slow", "-q"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "--stream-depth" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "b").exists()  # refused before any work


@pytest.fixture(scope="module")
def plain_stack(tmp_path_factory):
    acq, folder = _simulated(tmp_path_factory, "chip", 96, 128, 2, mode="auto")
    return acq, hio.load_stack(folder / "manifest.csv")


def test_stream_box_aggregation_is_the_operator_in_its_window(plain_stack):
    """``aggregation="box"``: each slice's focus map is the operator as defined in its window, the
    pipeline's ``aggregation="box"`` volume; the running state's argmax and peak-to-mean
    reliability are those of that volume."""
    from hdrsff.focus import focus_volume

    _, st = plain_stack
    grey = np.stack([hio.to_gray(hio.read_image(s.frames[0].source)) for s in st.slices])
    vol = focus_volume(grey, "SML", 9)
    got = reconstruct_stream(stack_slices(st), aggregation="box", align=False, interpolation="none", depth="fast")
    np.testing.assert_array_equal(got.result.index, vol.argmax(0))
    np.testing.assert_allclose(got.result.peak, vol.max(0), rtol=1e-5)
    want_r = 20 * np.log10(vol.max(0) / vol.astype(np.float64).mean(0))
    np.testing.assert_allclose(got.reliability, np.maximum(want_r, 0), atol=1e-3)
    assert got.params["aggregation"] == "box"
    edge = reconstruct_stream(stack_slices(st), align=False, interpolation="none", depth="fast")
    assert (edge.result.index != got.result.index).any()  # the default is the edge-aware aggregation


def test_stream_threshold_and_median(plain_stack):
    """The running state refills the pixels below ``threshold_db`` (Pertuz's reliability; the
    peak-to-mean ratio with ``depth="fast"``), and ``median`` is the median filter of the final depth map."""
    from hdrsff.focus.depth import _median

    _, st = plain_stack
    for depth, default in (("fast", 3.0), ("running", None)):
        base = reconstruct_stream(stack_slices(st), align=False, depth=depth)
        strict = reconstruct_stream(stack_slices(st), align=False, threshold_db=15.0, depth=depth)
        rel = base.reliability
        assert strict.result.threshold_db == 15.0
        assert base.result.threshold_db == default if default else 6.0 <= base.result.threshold_db <= 20.0
        np.testing.assert_array_equal(strict.result.reliable, base.result.reliable & (rel >= 15.0))
        assert strict.result.reliable.sum() < base.result.reliable.sum()
    med = reconstruct_stream(stack_slices(st), align=False, median=5)
    np.testing.assert_allclose(med.depth, _median(base.depth, 5), atol=1e-5)
    assert med.params["median"] == 5


def test_stream_batch_takes_the_estimator_settings(plain_stack):
    _, st = plain_stack
    got = reconstruct_stream(stack_slices(st), align=False, depth="batch", threshold_db=12.0, segment=False,
                             interpolation="none")
    assert got.result.threshold_db == 12.0 and got.mask.all() and not got.params["segment"]
    np.testing.assert_array_equal(got.result.subslice, got.result.index.astype(np.float32))


def test_stream_calibrates_with_the_response_method(acquisition):
    from hdrsff.response import calibrate

    _, folder = acquisition
    st = hio.load_stack(folder / "manifest.csv")
    first = st.slices[0]
    br = np.stack([hio.read_image(f.source) for f in first.frames])
    given = reconstruct_stream(stack_slices(st), align=False,
                               response=calibrate([br], [[f.exposure_s for f in first.frames]], "robertson"))
    named = reconstruct_stream(stack_slices(st), align=False, response_method="robertson")
    debevec = reconstruct_stream(stack_slices(st), align=False)
    np.testing.assert_array_equal(named.depth, given.depth)
    assert (named.depth != debevec.depth).any()
    assert named.params["response_method"] == "robertson" and given.params["response_method"] is None


def test_cli_stream_refuses_the_options_it_does_not_have(acquisition, tmp_path):
    import subprocess
    import sys

    _, folder = acquisition
    for extra in (["--tonemap", "drago"], ["--method", "quadtree"], ["--save-radiance"], ["--grabcut"],
                  ["--align-still-px", "0.5"], ["--save-tonemapped"]):
        r = subprocess.run([sys.executable, "-m", "hdrsff", "reconstruct", str(folder / "manifest.csv"), "--out",
                            str(tmp_path / "o"), "--stream", "-q", *extra], capture_output=True, text=True)
        assert r.returncode != 0 and extra[0] in r.stderr and "--stream" in r.stderr, (extra, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "o").exists()
    from hdrsff.options import ReconstructOptions

    ReconstructOptions(tonemap="FS-LTMO").stream_refusals()  # local's other names are local


@pytest.mark.parametrize("name", ["stack4", "stack6"])
def test_stream_running_fit_on_the_wlsr_stacks(name):
    """On data it was not tuned on (the WLSR stacks, 41 plain slices with ground truth), the running
    state's adaptive fit is as accurate as the batch estimator on the same focus maps and well below
    the three-point state (measured, RMSE in slices, fast / running / batch: stack4 0.378 / 0.262 /
    0.258, stack6 0.183 / 0.130 / 0.130)."""
    from _wlsr import load, rmse

    stack, ref = load(name)
    frames = [np.rint(s * 255).astype(np.uint8) for s in stack]

    def slices():
        for k, g in enumerate(frames):
            yield _Arrived(float(k), [g], [None], [None])

    got = {d: rmse(reconstruct_stream(slices(), depth=d, align=False).depth, ref) for d in ("fast", "running", "batch")}
    assert got["running"] <= 1.05 * got["batch"] and got["running"] <= 0.75 * got["fast"], got
