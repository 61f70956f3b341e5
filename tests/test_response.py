"""Camera response recovery (hdrsff.response) against a synthetic camera with a known curve.

Figures are in stops (log2 of exposure), RMS over the values the bracket observes (``_camera.observed_range``:
0.1th..99.9th percentile of the bracket's values, within 5..250), after removing the arbitrary offset.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from _camera import COLOUR, GREY, bracket_times, make_scene, make_stacks, observed_range, rms_stops
from hdrsff.errors import InputError
from hdrsff.response import (
    Response,
    _gsolve,
    calibrate,
    calibrate_debevec,
    calibrate_mitsunaga,
    calibrate_robertson,
    enforce_monotone,
    hat_weights,
    select_samples,
)

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
MEMORIAL = DATA / "memorial_exposures"


@pytest.fixture(scope="module")
def grey():
    times = bracket_times(5, 2.0)
    stacks = make_stacks(GREY, make_scene(), times)
    return stacks, times, GREY.true_log_exposure(), observed_range(stacks)


@pytest.fixture(scope="module")
def colour():
    times = bracket_times(5, 1.5)
    stacks = make_stacks(COLOUR, make_scene(colour=True), times)
    return stacks, times, COLOUR.true_log_exposure(), observed_range(stacks)


# ---------------------------------------------------------------------------------------------------
# Debevec & Malik
# ---------------------------------------------------------------------------------------------------
def test_debevec_narrow_radiance_span_gets_a_smoother_curve(grey, monkeypatch):
    """A scene of one radiance level (0.3 decades, 1 stop) under a bracket 2 stops apart ties the curve
    only at clusters of values a step apart: without the raised smoothness a wave of the bracket's
    period fits as well (0.12-0.13 stops); with it the curve is within 0.03 stops.  A scene that
    spans the bracket (the ``grey`` ramp, 3.5 decades) keeps the plain smoothness."""
    import hdrsff.response.debevec as db

    times = bracket_times(5, 2.0)
    truth = GREY.true_log_exposure()
    for e_max in (700 / 40, 700 / 10):
        stacks = make_stacks(GREY, make_scene(decades=0.3, highlight=1.0, seed=3, e_max=e_max), times)
        lo, hi = observed_range(stacks)
        err = rms_stops(calibrate_debevec(stacks, times).log_exposure, truth, lo, hi)[0]
        with monkeypatch.context() as m:
            m.setattr(db, "NARROW_SPAN", 0.0)
            plain = rms_stops(calibrate_debevec(stacks, times).log_exposure, truth, lo, hi)[0]
        assert err <= 0.03 and plain >= 0.1, (e_max, err, plain)
    wide, wtimes = grey[0], grey[1]
    with monkeypatch.context() as m:
        m.setattr(db, "NARROW_SPAN", 0.0)
        plain = calibrate_debevec(wide, wtimes).log_exposure
    np.testing.assert_array_equal(calibrate_debevec(wide, wtimes).log_exposure, plain)


def test_debevec_grey_recovers_true_curve(grey):
    stacks, times, truth, (lo, hi) = grey
    r = calibrate_debevec(stacks, times)
    err = rms_stops(r.log_exposure, truth, lo, hi)[0]
    print(f"debevec grey: {err:.4f} stops over {lo}..{hi}")
    assert err <= 0.04
    assert r.log_exposure[128, 0] == pytest.approx(0.0, abs=1e-12)
    assert np.all(np.diff(r.log_exposure[:, 0]) > 0)


def test_debevec_colour_per_channel(colour):
    stacks, times, truth, (lo, hi) = colour
    r = calibrate_debevec(stacks, times)
    assert r.channels == 3
    err = rms_stops(r.log_exposure, truth, lo, hi)
    print("debevec colour:", np.round(err, 4))
    assert np.all(err <= 0.04)
    # the three true curves differ by more than the error: each channel really has its own curve
    spread = rms_stops(truth[:, [0]], truth[:, [2]], lo, hi)[0]
    assert spread > 3 * err.max()


def test_debevec_beats_opencv_on_the_same_bracket(grey):
    stacks, times, truth, (lo, hi) = grey
    one = [stacks[0]]  # OpenCV takes one bracket: give both the same images
    ours = rms_stops(calibrate_debevec(one, times).log_exposure, truth, lo, hi)[0]
    imgs = [np.ascontiguousarray(np.repeat(f[..., None], 3, axis=-1)) for f in stacks[0]]
    cv_resp = cv2.createCalibrateDebevec().process(imgs, times.astype(np.float32)).reshape(256, 3)
    theirs = rms_stops(np.log(cv_resp[:, :1].astype(np.float64)), truth, lo, hi)[0]
    print(f"same bracket: ours {ours:.4f} stops, OpenCV CalibrateDebevec {theirs:.4f} stops")
    assert ours <= 0.04
    assert ours < theirs


def test_debevec_per_slice_exposures():
    """Slices bracketed with different times ((S,Q) exposures) still give the true curve."""
    sl = make_scene(n_slices=3, seed=4)
    rng = np.random.default_rng(3)
    times = np.stack([bracket_times(5, 2.0) * f for f in (1.0, 1.6, 0.7)])
    stacks = [GREY.bracket(r, t, rng) for r, t in zip(sl, times)]
    z, log_t = select_samples(stacks, times, 300)
    assert log_t.shape == z.shape  # one row of times per sample
    r = calibrate_debevec(stacks, times)
    err = rms_stops(r.log_exposure, GREY.true_log_exposure(), *observed_range(stacks))[0]
    assert err <= 0.04


def test_gsolve_exact_on_noiseless_linear_log_curve():
    """Hand calculation: g(z) = a (z - 128) has g'' = 0, so data generated from it exactly are fitted
    with zero residual and the unique solution (g(128) = 0) is the curve itself, at every value."""
    a = math.log(2.0) / 16.0  # 16 values per stop
    rng = np.random.default_rng(0)
    k = rng.integers(-110, 60, size=200)  # ln E_i = a k_i
    j = np.arange(5)  # t_j = 2^j  ->  ln t_j = 16 a j
    z = 128 + k[:, None] + 16 * j[None, :]
    ok = np.all((z > 0) & (z < 255), axis=1)
    z = z[ok].astype(np.uint8)
    log_t = np.broadcast_to(j * math.log(2.0), z.shape)
    g = _gsolve(z, log_t, 10.0)
    assert np.allclose(g, a * (np.arange(256) - 128), atol=1e-8)


def test_smoothness_is_relative_to_the_number_of_samples(grey):
    """The rule lam = smoothness * sqrt(rows / 254): repeating every sample twice changes nothing
    (with a fixed lambda, as in OpenCV, the prior would count half as much)."""
    stacks, times, _, _ = grey
    z, log_t = select_samples(stacks, times, 400)
    lt = np.broadcast_to(log_t, z.shape)
    g1 = _gsolve(z, lt, 10.0)
    g2 = _gsolve(np.concatenate([z, z]), np.concatenate([lt, lt]), 10.0)
    assert np.allclose(g1, g2, atol=1e-9)
    g3 = _gsolve(z, lt, 1000.0)  # and the parameter does act
    assert np.max(np.abs(g3 - g1)) > 0.01


# ---------------------------------------------------------------------------------------------------
# Robertson, Mitsunaga-Nayar
# ---------------------------------------------------------------------------------------------------
def test_robertson_accuracy(grey, colour):
    stacks, times, truth, (lo, hi) = grey
    e_grey = rms_stops(calibrate_robertson(stacks, times).log_exposure, truth, lo, hi)[0]
    cs, ct, ctruth, (clo, chi) = colour
    e_col = rms_stops(calibrate_robertson(cs, ct).log_exposure, ctruth, clo, chi)
    print(f"robertson grey {e_grey:.4f}, colour {np.round(e_col, 4)} stops")
    assert e_grey <= 0.05
    assert np.all(e_col <= 0.07)


def test_mitsunaga_accuracy(grey, colour):
    stacks, times, truth, (lo, hi) = grey
    e_grey = rms_stops(calibrate_mitsunaga(stacks, times).log_exposure, truth, lo, hi)[0]
    cs, ct, ctruth, (clo, chi) = colour
    e_col = rms_stops(calibrate_mitsunaga(cs, ct).log_exposure, ctruth, clo, chi)
    print(f"mitsunaga grey {e_grey:.4f}, colour {np.round(e_col, 4)} stops")
    assert e_grey <= 0.08
    assert np.all(e_col <= 0.10)  # the polynomial follows the strongest shoulder (red) least well


def test_mitsunaga_ratio_update_recovers_from_rough_times(grey):
    """The paper's loop: with exposure times off by up to 12 %, re-estimating the ratios repairs the fit."""
    stacks, times, truth, (lo, hi) = grey
    rough = times * np.array([1.0, 1.12, 0.9, 1.1, 0.92])
    fixed = rms_stops(calibrate_mitsunaga(stacks, rough).log_exposure, truth, lo, hi)[0]
    upd = rms_stops(calibrate_mitsunaga(stacks, rough, update_ratios=True).log_exposure, truth, lo, hi)[0]
    assert upd <= 0.08 and upd < fixed


def test_calibrate_dispatch(grey):
    stacks, times, _, _ = grey
    a = calibrate(stacks, times, "Debevec", n_samples=300)
    b = calibrate_debevec(stacks, times, n_samples=300)
    assert a.method == "debevec" and np.array_equal(a.log_exposure, b.log_exposure)
    with pytest.raises(ValueError, match="unknown response method"):
        calibrate(stacks, times, "nope")
    with pytest.raises(ValueError, match="8-bit"):
        calibrate_debevec([s.astype(np.uint16) for s in stacks], times)
    with pytest.raises(ValueError, match="> 0"):
        calibrate_debevec(stacks, -times)


# ---------------------------------------------------------------------------------------------------
# Samples, weights, monotonicity
# ---------------------------------------------------------------------------------------------------
def test_select_samples_spread_smooth_and_from_every_slice(grey):
    stacks, times, _, _ = grey
    n = 400
    z, log_t = select_samples(stacks, times, n, seed=1)
    assert z.shape == (n, 5) and z.dtype == np.uint8 and log_t.shape == (5,)
    assert np.allclose(log_t, np.log(times))
    assert np.array_equal(z, select_samples(stacks, times, n, seed=1)[0])  # seeded
    # spans the radiance range: the bracket sums of the samples cover >= 90 % of the possible span
    s_all = np.concatenate([s.reshape(5, -1).sum(0) for s in stacks])
    s_smp = z.astype(int).sum(1)
    usable = np.concatenate([((s > 0) & (s < 255)).sum(0).ravel() >= 2 for s in stacks])
    span = np.ptp(s_all[usable])
    assert np.ptp(s_smp) >= 0.9 * span
    # roughly uniform over that span (no quarter of it holds more than 40 % of the samples)
    q = np.histogram(s_smp, bins=4, range=(s_all[usable].min(), s_all[usable].max()))[0]
    assert q.max() <= 0.4 * n
    # every sample usable: strictly inside (0, 255) in >= 2 exposures
    assert np.all(((z > 0) & (z < 255)).sum(1) >= 2)


def test_select_samples_prefers_smooth_pixels_and_respects_mask():
    times = bracket_times(5, 2.0)
    sl = make_scene(n_slices=2, seed=7)
    rng = np.random.default_rng(0)
    textured = sl[0].copy()  # lower half of slice 0 gets strong texture: the sampler should avoid it
    textured[48:] *= np.exp(rng.normal(0, 0.5, size=textured[48:].shape))
    stacks = [GREY.bracket(textured, times, rng), GREY.bracket(sl[1], times, rng)]
    mask1 = np.ones((96, 96), bool)
    mask1[:, :30] = False  # slice 1: left stripe forbidden
    z, _, (k, row, col) = select_samples(stacks, times, 300, mask=[None, mask1], return_positions=True)
    assert np.array_equal(z, np.stack([stacks[a][:, r, c] for a, r, c in zip(k, row, col)]))
    assert 0.35 < np.mean(k == 0) < 0.65  # both slices contribute about equally
    assert np.mean(row[k == 0] >= 48) < 0.2  # the textured half is avoided
    assert np.all(col[k == 1] >= 30 + 2)  # masked pixels (and windows touching them) are never used


def test_select_samples_sub_grid(monkeypatch):
    """With more pixels than MAX_CANDIDATES, the candidates are the usable pixels of a regular
    sub-grid (offset stride // 2), masks eroded by the window still apply."""
    from hdrsff.response import sampling as R  # select_samples reads MAX_CANDIDATES there

    times = bracket_times(5, 2.0)
    sl = make_scene(n_slices=2, seed=3)
    rng = np.random.default_rng(1)
    stacks = [GREY.bracket(s, times, rng) for s in sl]
    mask1 = np.ones(sl[1].shape, bool)
    mask1[:, :40] = False
    monkeypatch.setattr(R, "MAX_CANDIDATES", 2 * sl[0].size // 16)  # stride 4
    z, _, (k, row, col) = select_samples(stacks, times, 200, mask=[None, mask1], return_positions=True)
    assert z.shape[0] == 200
    assert np.array_equal(z, np.stack([stacks[a][:, r, c] for a, r, c in zip(k, row, col)]))
    assert np.all(row % 4 == 2) and np.all(col % 4 == 2)
    assert np.all(((z > 0) & (z < 255)).sum(1) >= 2)
    assert np.all(col[k == 1] >= 40 + 2)


def test_sort_helpers_match_numpy():
    from hdrsff.response import _group_starts, _lexsort2

    rng = np.random.default_rng(0)
    major = rng.integers(0, 50, 5000)
    for minor in (rng.random(5000), rng.integers(0, 20, 5000).astype(np.float32)):  # distinct; many ties
        assert np.array_equal(_lexsort2(minor, major), np.lexsort((minor, major)))
    g = np.sort(major)
    assert np.array_equal(_group_starts(g, 50), np.searchsorted(g, g, side="left"))


def test_hat_weights_and_monotone():
    w = hat_weights()
    assert w[0] == 0 and w[255] == 0 and w[127] == w[128] == 127 and w[1] == 1
    g = np.linspace(-5, 2, 256)
    assert np.allclose(enforce_monotone(g), g)  # already increasing: unchanged (steps >> eps)
    bad = g.copy()
    bad[0] = 3.0  # an end value that overshoots
    bad[250] = -1.0  # a dip near the top
    out = enforce_monotone(bad)
    assert np.all(np.diff(out) > 0)
    assert out[128] == bad[128]
    assert np.allclose(out[2:240], g[2:240])  # the middle of the curve is untouched


# ---------------------------------------------------------------------------------------------------
# Response object, CSV
# ---------------------------------------------------------------------------------------------------
def test_exposure_lookup():
    g = np.stack([np.linspace(-4, 1, 256), np.linspace(-5, 1, 256), np.linspace(-3, 2, 256)], 1)
    r = Response(g, "t")
    v = np.array([[0, 128, 255], [10, 20, 30]], np.uint8)
    out = r.exposure(v)
    assert out.dtype == np.float32 and out.shape == (2, 3)
    assert out[0, 1] == pytest.approx(math.exp(g[128, 1]), rel=1e-6)
    assert out[1, 2] == pytest.approx(math.exp(g[30, 2]), rel=1e-6)
    grey = Response(g[:, 0], "t")
    assert grey.exposure(np.array([5, 6], np.uint8))[1] == pytest.approx(math.exp(g[6, 0]), rel=1e-6)
    with pytest.raises(ValueError):
        r.exposure(np.zeros((4, 4), np.uint8))


@pytest.mark.parametrize("channels", [1, 3])
def test_csv_round_trip(tmp_path, channels):
    rng = np.random.default_rng(channels)
    g = np.cumsum(rng.uniform(0.001, 0.2, size=(256, channels)), axis=0)
    g -= g[128]
    r = Response(g, "debevec")
    p = tmp_path / "response.csv"
    r.to_csv(p)
    text = p.read_text()
    head = text.splitlines()[0]
    assert head == ("value,exposure" if channels == 1 else "value,exposure_r,exposure_g,exposure_b")
    assert len(text.splitlines()) == 257
    back = Response.from_csv(p)
    assert back.channels == channels
    # exact to the printed precision (10 significant digits)
    assert np.allclose(np.exp(back.log_exposure), np.exp(g), rtol=1e-9, atol=0)
    back.to_csv(tmp_path / "again.csv")
    assert (tmp_path / "again.csv").read_text() == text
    assert sorted(os.listdir(tmp_path)) == ["again.csv", "response.csv"]  # no temp file left behind


def _write(tmp_path, lines):
    p = tmp_path / "bad.csv"
    p.write_text("\n".join(lines) + "\n")
    return p


def _good_lines(ch=1):
    head = "value,exposure" if ch == 1 else "value,exposure_r,exposure_g,exposure_b"
    return [head] + [f"{z}," + ",".join([f"{math.exp((z - 128) / 30):.6g}"] * ch) for z in range(256)]


def test_csv_malformed(tmp_path):
    lines = _good_lines()
    assert Response.from_csv(_write(tmp_path, lines)).channels == 1  # the template is valid

    with pytest.raises(InputError, match="missing column 'exposure'") as e:
        Response.from_csv(_write(tmp_path, ["value,expo"] + lines[1:]))
    assert e.value.row == 1 and e.value.path.endswith("bad.csv")

    col = _good_lines(3)
    col[0] = "value,exposure_r,exposure_g"
    with pytest.raises(InputError, match="exposure_b"):
        Response.from_csv(_write(tmp_path, col))

    bad = list(lines)
    bad[51] = "50,abc"
    with pytest.raises(InputError, match="not a number") as e:
        Response.from_csv(_write(tmp_path, bad))
    assert e.value.row == 52 and "row 52" in str(e.value)

    bad = list(lines)
    bad[101] = "100,1e-9"  # lower than value 99
    with pytest.raises(InputError, match="decreases") as e:
        Response.from_csv(_write(tmp_path, bad))
    assert e.value.row == 102

    with pytest.raises(InputError, match="255 data rows"):
        Response.from_csv(_write(tmp_path, lines[:-1]))

    bad = list(lines)
    bad[10] = "9,-1"
    with pytest.raises(InputError, match="> 0"):
        Response.from_csv(_write(tmp_path, bad))

    bad = list(lines)
    bad[10] = "9,inf"
    with pytest.raises(InputError, match="finite"):
        Response.from_csv(_write(tmp_path, bad))

    bad = list(lines)
    bad[10] = "8,0.5"
    with pytest.raises(InputError, match="appears twice"):
        Response.from_csv(_write(tmp_path, bad))

    with pytest.raises(InputError, match="missing.csv: no such response file"):
        Response.from_csv(tmp_path / "missing.csv")
    with pytest.raises(InputError, match="cannot read the response file"):
        Response.from_csv(tmp_path)  # a folder
    (tmp_path / "binary.csv").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    with pytest.raises(InputError, match="not a response CSV"):
        Response.from_csv(tmp_path / "binary.csv")


# ---------------------------------------------------------------------------------------------------
# Real data: Debevec's Memorial church series
# ---------------------------------------------------------------------------------------------------
def _memorial():
    if not MEMORIAL.is_dir():
        pytest.skip("shared/data/memorial_exposures is not available")
    rows = (MEMORIAL / "exposure_times.csv").read_text().splitlines()[1:]
    files = [MEMORIAL / r.split(",")[0] for r in rows]
    times = np.array([float(r.split(",")[1]) for r in rows])
    ims = np.stack([cv2.imread(str(f), cv2.IMREAD_COLOR)[..., ::-1] for f in files])  # RGB
    return ims, times


def test_memorial_matches_opencv_in_shape(tmp_path):
    ims, times = _memorial()
    pad = np.all(ims == np.array([0, 0, 255], np.uint8), axis=-1).any(axis=0)  # blue padding (SOURCE.md)
    sub = np.ascontiguousarray(ims[:, 128:640, :])  # a 512 x 512 window
    ours = calibrate_debevec([sub], times, mask=~pad[128:640, :])
    clean = ims[:, 40:-20, 10:-10]  # OpenCV cannot mask: give it a crop free of padding
    cv_resp = cv2.createCalibrateDebevec().process([np.ascontiguousarray(c[..., ::-1]) for c in clean],
                                                   times.astype(np.float32)).reshape(256, 3)[:, ::-1]
    theirs = Response(np.log(cv_resp.astype(np.float64)), "opencv")
    # observed range: no value below 11 occurs; 12..19 is the dark floor of the scan; 251..255 clipping
    lo, hi = 24, 250
    corr = [np.corrcoef(ours.log_exposure[lo:hi + 1, c], theirs.log_exposure[lo:hi + 1, c])[0, 1]
            for c in range(3)]
    diff = rms_stops(ours.log_exposure, theirs.log_exposure, lo, hi)
    print("memorial: correlation with OpenCV", np.round(corr, 5), "rms difference (stops)", np.round(diff, 3))
    assert min(corr) > 0.99
    assert np.all(diff < 0.25)
    p = tmp_path / "memorial.png"
    ours.plot(p, reference=theirs)
    img = cv2.imread(str(p))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 500
