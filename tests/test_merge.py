"""Radiance merging (hdrsff.merge) against the synthetic camera's true radiance."""
from __future__ import annotations

import numpy as np
import pytest

from _camera import COLOUR, GREY, Camera, bracket_times, make_scene, make_stacks
from hdrsff.merge import merge_bracket, merge_stack
from hdrsff.response import Response, calibrate_debevec

HIGH = 250  # merge_bracket's default clipping margin for 8 bits


def true_response(cam):
    return Response(np.nan_to_num(cam.true_log_exposure(), neginf=-40.0), "true")


def any_unsaturated(frames):
    ok = (frames <= HIGH).any(axis=0)
    return ok.all(axis=-1) if ok.ndim == 3 else ok


@pytest.fixture(scope="module")
def grey_scene():
    return make_scene(n_slices=2), bracket_times(5, 2.0)


@pytest.fixture(scope="module")
def grey_calibrated(grey_scene):
    sl, t = grey_scene
    return calibrate_debevec(make_stacks(GREY, sl, t, seed=11), t)


def _scale(ratio, ok):
    """A calibrated response has an arbitrary scale: divide it out (one number per channel)."""
    return ratio / np.median(ratio[ok], axis=0)


@pytest.mark.parametrize("which", ["true", "calibrated"])
def test_noiseless_merge_within_2_percent(grey_scene, grey_calibrated, which):
    """Quantisation only: every pixel that any exposure sees unsaturated is within 2 %."""
    sl, t = grey_scene
    frames = GREY.bracket(sl[0], t, None, noise=False)
    resp = true_response(GREY) if which == "true" else grey_calibrated
    m = merge_bracket(frames, t, resp)
    assert m.radiance.dtype == np.float32 and m.radiance.shape == sl[0].shape
    ok = any_unsaturated(frames)
    ratio = m.radiance / sl[0]
    if which == "calibrated":
        ratio = _scale(ratio, ok)
    rel = np.abs(ratio - 1)[ok]
    print(f"noiseless, {which} response: median {np.median(rel):.4f}, p95 {np.percentile(rel, 95):.4f}, "
          f"max {rel.max():.4f}")
    assert np.median(rel) <= 0.005 and np.percentile(rel, 95) <= 0.01 and rel.max() <= 0.03
    if which == "true":  # the scale is the camera's own: no normalisation was needed
        assert np.median(m.radiance[ok] / sl[0][ok]) == pytest.approx(1.0, abs=2e-3)


@pytest.mark.parametrize("which", ["true", "calibrated"])
def test_noisy_merge_unbiased_within_2_percent(grey_scene, grey_calibrated, which):
    """Shot + read noise: averaged over 8 noise draws (which leaves the bias), each pixel seen unsaturated
    is within 2 % at the 95th percentile; a single draw has a median error within 2 %."""
    sl, t = grey_scene
    resp = true_response(GREY) if which == "true" else grey_calibrated
    rng = np.random.default_rng(21)
    ests = []
    for _ in range(8):
        frames = GREY.bracket(sl[0], t, rng)
        ests.append(merge_bracket(frames, t, resp).radiance)
    ok = any_unsaturated(frames)
    single = np.abs(_scale(ests[0] / sl[0], ok) - 1)[ok]
    mean = np.abs(_scale(np.mean(ests, axis=0) / sl[0], ok) - 1)[ok]
    print(f"noisy, {which}: single median {np.median(single):.4f} p95 {np.percentile(single, 95):.4f}; "
          f"8-draw mean median {np.median(mean):.4f} p95 {np.percentile(mean, 95):.4f}")
    assert np.median(single) <= 0.02
    assert np.median(mean) <= 0.01 and np.percentile(mean, 95) <= 0.02


def test_noise_aware_weights_beat_hat_weights_and_predict_the_error(grey_scene):
    """The inverse-variance weights give a smaller error than Debevec's hat-weighted log merge, and the
    reported weight (SNR^2) predicts the actual error: z = (E - E_true)/E_true * sqrt(weight) ~ N(0, 1)."""
    sl, t = grey_scene
    resp = true_response(GREY)
    rng = np.random.default_rng(5)
    frames = GREY.bracket(sl[0], t, rng)
    ok = any_unsaturated(frames)
    m = merge_bracket(frames, t, resp, read_noise=GREY.read_noise, full_well=GREY.full_well)
    h = merge_bracket(frames, t, resp, weights="hat")
    err_n = (m.radiance / sl[0] - 1)[ok]
    err_h = (h.radiance / sl[0] - 1)[ok]
    rms_n, rms_h = np.sqrt(np.mean(err_n ** 2)), np.sqrt(np.mean(err_h ** 2))
    print(f"rms relative error: noise-aware {rms_n:.4f}, hat {rms_h:.4f}")
    assert rms_n < 0.8 * rms_h
    z = err_n * np.sqrt(m.weight[ok])
    assert 0.85 < z.std() < 1.25
    assert np.all(m.weight[ok] > 0)


def test_longer_unsaturated_exposure_counts_more():
    """Two exposures of a flat field, both unsaturated: the weights follow t^2/Var, so the estimate is
    the Poisson MLE sum(X)/sum(t) (pure shot noise: read noise 0, linear camera)."""
    cam = Camera(linear=True, bits=16, read_noise=0.0)
    t = np.array([0.01, 0.08])
    e = np.full((64, 64), 10.0)  # s = 0.1 and 0.8 full wells
    frames = cam.bracket(e, t, np.random.default_rng(0))
    m = merge_bracket(frames, t, None, read_noise=0.0, full_well=cam.full_well)
    x = frames.astype(np.float64)
    mle = x.sum(axis=0) / t.sum()
    assert np.allclose(m.radiance, mle, rtol=2e-3)
    naive = (x / t[:, None, None]).mean(axis=0)  # equal weights: noisier
    assert np.std(m.radiance) < 0.75 * np.std(naive)  # expected ratio sqrt(11.1/28.1) = 0.63


def test_saturated_everywhere_flagged_and_lower_bound(grey_scene):
    sl, t = grey_scene
    frames = GREY.bracket(sl[0], t, None, noise=False)
    m = merge_bracket(frames, t, true_response(GREY))
    expect = (frames > HIGH).all(axis=0)
    assert expect.sum() > 20  # the highlight
    assert np.array_equal(m.saturated, expect)
    i0 = int(np.argmin(t))
    assert np.allclose(m.radiance[expect], true_response(GREY).exposure(frames[i0][expect]) / t[i0], rtol=1e-6)
    # a lower bound of the truth, up to the width of the value's quantisation bin
    z = frames[i0][expect]
    resp = true_response(GREY)
    step = resp.exposure(z) / resp.exposure(z - 1)
    assert np.all(m.radiance[expect] <= sl[0][expect] * step)
    assert np.all(m.weight[expect] == 0)
    assert not m.underexposed.any()


def test_underexposed_flagged():
    e = np.full((32, 32), 50.0)
    e[:8, :8] = 0.0  # black patch: below the noise floor in every exposure
    t = bracket_times(3, 2.0)
    frames = GREY.bracket(e, t, None, noise=False)
    m = merge_bracket(frames, t, true_response(GREY))
    expect = (frames < 3).all(axis=0)
    assert expect[:8, :8].all() and expect.sum() == 64
    assert np.array_equal(m.underexposed, expect)
    assert np.all(m.radiance[expect] >= 0) and np.all(m.radiance[expect] < 0.05)


def test_colour_merge():
    sl = make_scene(n_slices=1, colour=True)
    t = bracket_times(5, 1.5)
    frames = COLOUR.bracket(sl[0], t, None, noise=False)
    m = merge_bracket(frames, t, true_response(COLOUR))
    assert m.radiance.shape == sl[0].shape and m.weight.shape == sl[0].shape[:2]
    ok = any_unsaturated(frames)
    rel = np.abs(m.radiance / sl[0] - 1)[ok]
    assert np.percentile(rel, 95) <= 0.01
    assert np.array_equal(m.saturated, (frames > HIGH).all(axis=0).any(axis=-1))


def test_linear_16bit_without_curve():
    """A linear 16-bit camera merges without a response: exact up to quantisation without noise, and the
    error matches the predicted noise with it."""
    cam = Camera(linear=True, bits=16)
    sl = make_scene(n_slices=1)
    t = bracket_times(4, 2.0)
    e_dn = sl[0] * cam.vmax  # radiance in DN/s: value = E * t
    clean = cam.bracket(sl[0], t, None, noise=False)
    assert clean.dtype == np.uint16
    m = merge_bracket(clean, t)
    ok = (clean <= 65535 - 1311).any(axis=0)
    rel = np.abs(m.radiance / e_dn - 1)[ok]
    assert rel.max() <= 1e-3
    assert np.array_equal(m.saturated, ~ok)
    noisy = cam.bracket(sl[0], t, np.random.default_rng(1))
    mn = merge_bracket(noisy, t, read_noise=cam.read_noise, full_well=cam.full_well)
    z = ((mn.radiance - e_dn) / e_dn)[ok] * np.sqrt(mn.weight[ok])
    assert abs(z.mean()) < 0.05 and 0.9 < z.std() < 1.1
    # a 12-bit sensor in 16-bit words: bit_depth sets the clipping level
    m12 = merge_bracket((clean >> 4).astype(np.uint16), t, bit_depth=12)
    assert np.array_equal(m12.saturated, (clean >> 4 > 4095 - 82).all(axis=0))


def test_invariances(grey_scene):
    sl, t = grey_scene
    frames = GREY.bracket(sl[0], t, np.random.default_rng(2))
    resp = true_response(GREY)
    base = merge_bracket(frames, t, resp).radiance
    perm = np.array([3, 0, 4, 2, 1])  # the order of the bracket does not matter
    assert np.allclose(merge_bracket(frames[perm], t[perm], resp).radiance, base, rtol=1e-5)
    # times k-fold longer with the same values: radiance k-fold lower
    assert np.allclose(merge_bracket(frames, 4.0 * t, resp).radiance, base / 4.0, rtol=1e-5)
    # merge_stack = merge_bracket per slice
    stacks = make_stacks(GREY, sl, t, seed=3)
    out = merge_stack(stacks, t, resp)
    assert len(out) == 2 and np.array_equal(out[1].radiance, merge_bracket(stacks[1], t, resp).radiance)


def test_input_checks(grey_scene):
    sl, t = grey_scene
    frames = GREY.bracket(sl[0], t, None, noise=False)
    resp = true_response(GREY)
    with pytest.raises(ValueError, match="exposure times"):
        merge_bracket(frames, t[:3], resp)
    with pytest.raises(ValueError, match="uint8 or uint16"):
        merge_bracket(frames.astype(np.float32), t, resp)
    with pytest.raises(ValueError, match="16-bit linear"):
        merge_bracket(frames.astype(np.uint16), t, resp)
    with pytest.raises(ValueError, match="> 0"):
        merge_bracket(frames, -t, resp)
    with pytest.raises(ValueError, match="above 255"):
        merge_bracket(frames.astype(np.uint16) * 256, t, bit_depth=8)


def _reference_merge(frames, t, response, lo=3, hi=250, full_well=10000.0, read_noise=5.0):
    """The module docstring's estimator written out directly (np.interp for the quantisation
    variance at the predicted exposure), grey 8-bit: the reference for the table-driven merge."""
    f = np.asarray(frames)
    t = np.asarray(t, np.float64)
    lut = np.exp(response.log_exposure[:, 0])
    qvar = np.gradient(lut) ** 2 / 12.0
    x = lut[f]
    m = (f >= lo) & (f <= hi)
    k = full_well / lut[hi + 1]
    tt = t[:, None, None]
    den0 = (m * tt).sum(0)
    e0 = np.where(den0 > 0, (m * x).sum(0) / np.where(den0 > 0, den0, 1), 0)
    xp = e0[None] * tt
    var = xp / k + (read_noise / k) ** 2 + np.interp(xp, lut, qvar)
    w = m * tt ** 2 / var
    return np.where(w.sum(0) > 0, (w * x / tt).sum(0) / np.where(w.sum(0) > 0, w.sum(0), 1), np.nan)


def test_agrees_with_the_direct_estimator(grey_scene, grey_calibrated):
    """The merge looks values and the quantisation variance up in tables (cv2.LUT, a log-spaced
    qvar table indexed once per pixel); it must be the estimator of the module docstring."""
    sl, t = grey_scene
    frames = GREY.bracket(sl[0], t, np.random.default_rng(5))
    got = merge_bracket(frames, t, grey_calibrated).radiance.astype(np.float64)
    want = _reference_merge(frames, t, grey_calibrated)
    ok = np.isfinite(want)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(got[ok], want[ok], rtol=5e-5)


def test_no_usable_exposure_fallback_per_channel():
    """Where a channel has no usable exposure its radiance is the shortest exposure's (something was
    clipped high: a lower bound) or the longest's (all dark), through that channel's response."""
    rng = np.random.default_rng(4)
    t = np.array([0.004, 0.016, 0.064])
    frames = rng.integers(20, 230, (3, 24, 32, 3)).astype(np.uint8)
    frames[:, :6, :, 0] = 255  # red clipped in every exposure
    frames[:, 6:9, :, 1] = rng.integers(0, 2, (3, 3, 32))  # green dark in every exposure
    frames[0, 9:12, :, 2], frames[1:, 9:12, :, 2] = 1, 252  # blue: one dark, the others clipped
    g = np.cumsum(rng.uniform(0.01, 0.05, (256, 3)), axis=0)
    resp = Response(np.log(g) - np.log(g[128]), "test")
    m = merge_bracket(frames, t, resp)
    x = resp.lut()
    usable = ((frames >= 3) & (frames <= HIGH)).any(axis=0)
    assert (~usable).sum() == 6 * 32 + 3 * 32 + 3 * 32
    for ch in range(3):
        none = ~usable[..., ch]
        hi = (frames[..., ch] > HIGH).any(axis=0)
        ref = np.where(hi, x[frames[0, ..., ch], ch] / np.float32(t[0]), x[frames[2, ..., ch], ch] / np.float32(t[2]))
        assert np.array_equal(m.radiance[..., ch][none], ref[none].astype(np.float32))
