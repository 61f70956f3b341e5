"""HDR shape from focus on the simulated specimens: HDR against plain SFF and naive HDR pipelines, and its accuracy against the truth.

(a) On every simulated specimen (512 x 384, 14 slices, seed 0), HDR-SFF from the default
    5-exposure brackets beats plain SFF from the auto-exposed frames in depth RMSE over the whole
    frame, for the default operator (SML, W = 9) and for LAPM, TENG and GLVA.
(b) A naive OpenCV HDR pipeline (CalibrateDebevec + MergeDebevec, then a log or Reinhard tone map,
    then the same SFF) can be worse than plain SFF; ours is not: it beats both.
(c) Depth RMSE <= 0.3 z-steps on ``screw`` and ``letter`` at the defaults; the sub-slice
    interpolation is needed for it (the argmax alone is worse).
(d) The response recovered from the simulated brackets is within 0.04 stops RMS of the simulator's
    true curve over the values the bracket observes.
(e) The merged radiance is within 2 % of the simulator's true radiance: noise off, wherever one
    exposure resolves 2 % (8-bit quantisation bounds it elsewhere, and the merge stays within
    1.15x the best exposure's half quantisation step); noise on, as a bias (per-pixel shot noise
    alone is ~1-3 %), averaged over draws and over pixels of similar exposure.

All stacks go through the same SFF back end: the focus operator aggregated edge-aware over its
W x W window (:func:`hdrsff.focus.depth.edge_aware_volume`), then
:func:`hdrsff.focus.depth.estimate_depth` at its defaults.  HDR focus images are
:func:`hdrsff.tonemap.local.sff_stack` of the merged radiance.  The full table (3 seeds, the mask
too) is ``benchmarks/hdr_vs_plain.py``.  Runtime: about 60 s on 2 cores, mostly the 512 x 384
simulations of (a).
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from _camera import observed_range
from hdrsff.focus import focus_volume
from hdrsff.focus import depth as D
from hdrsff.focus.depth import aggregate_focus, bimodal, edge_aware_volume, estimate_depth
from hdrsff.merge import merge_bracket
from hdrsff.pipeline import DEFAULT_FOCUS, DEFAULT_WINDOW, _calibration_slices
from hdrsff.response import Response, calibrate
from hdrsff.simulate import SPECIMENS, Camera, simulate
from hdrsff.simulate.acquire import HIGHLIGHT_EXPOSURE_S
from hdrsff.tonemap.local import fs_ltmo_decompose, local_tonemap, log_encode, log_output, sff_stack

OPS = (DEFAULT_FOCUS, "LAPM", "TENG", "GLVA")
LN2 = np.log(2.0)


# ----------------------------------------------------------------------------------------------
# the pipelines under comparison


def _brackets(acq):
    return np.array([[f for f in sl] for sl in acq.frames])


def _hdr_images(acq):
    """Ours, as hdrsff.pipeline.hdr_stage: calibrate on <= 6 slices, merge, FS-LTMO + log encoding."""
    br, t = _brackets(acq), np.asarray(acq.exposures_s, np.float64)
    idx = _calibration_slices(len(br))
    resp = calibrate([br[i] for i in idx], [t] * len(idx))
    rad = np.stack([merge_bracket(b, t, resp).radiance for b in br])
    return sff_stack(rad), resp, [br[i] for i in idx]


def _plain_images(auto):
    return np.stack([sl[0] for sl in auto.frames]).astype(np.float32) / np.float32(255)


def _naive_images(acq, tonemap):
    """OpenCV only: CalibrateDebevec on the middle bracket, MergeDebevec per slice, log or Reinhard."""
    br, t = _brackets(acq), np.asarray(acq.exposures_s, np.float32)
    bgr = lambda fr: [cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) for f in fr]  # noqa: E731
    crf = cv2.createCalibrateDebevec().process(bgr(br[len(br) // 2]), t)
    merge = cv2.createMergeDebevec()
    rad = np.stack([merge.process(bgr(b), t, crf)[..., 1] for b in br]).astype(np.float32)
    if tonemap == "log":
        lr = np.log(np.maximum(rad, np.float32(1e-12)))
        return ((lr - lr.min()) / (lr.max() - lr.min())).astype(np.float32)
    tm = cv2.createTonemapReinhard()
    out = np.stack([tm.process(np.ascontiguousarray(np.dstack([r] * 3)))[..., 1] for r in rad])
    return np.clip(np.nan_to_num(out), 0, 1).astype(np.float32)


def _depth(images, z, op=DEFAULT_FOCUS, **kw):
    vol = edge_aware_volume(images, op, DEFAULT_WINDOW)
    return estimate_depth(vol, z, window=DEFAULT_WINDOW, guide=images[len(images) // 2], **kw)


def _rmse(depth, acq):
    """Depth RMSE over the whole frame in z-steps (slice spacings)."""
    dz = float(np.mean(np.diff(acq.z_um)))
    return float(np.sqrt(np.mean(((np.asarray(depth, np.float64) - acq.height_um) / dz) ** 2)))


@pytest.fixture(scope="module")
def runs():
    """Per specimen: RMSE of HDR and plain for every operator, plus what (b)-(d) need."""
    out = {}
    for name in SPECIMENS:
        br, au = simulate(name, seed=0), simulate(name, mode="auto", seed=0)
        assert br.height_um.shape == (384, 512) and br.n_slices == 14 and br.n_exposures == 5
        hdr, resp, cal = _hdr_images(br)
        plain = _plain_images(au)
        r = {"acq": br, "response": resp, "cal": cal}
        for op in OPS:
            r[("HDR", op)] = _rmse(_depth(hdr, br.z_um, op).depth, br)
            r[("plain", op)] = _rmse(_depth(plain, br.z_um, op).depth, br)
        if name in ("screw", "letter"):
            r["argmax"] = _rmse(_depth(hdr, br.z_um, interpolation="none").depth, br)
        if name == "chip":
            for tm in ("log", "reinhard"):
                naive = _naive_images(br, tm)
                for op in (DEFAULT_FOCUS, "TENG"):
                    r[(f"naive-{tm}", op)] = _rmse(_depth(naive, br.z_um, op).depth, br)
        out[name] = r
    return out


# ----------------------------------------------------------------------------------------------
# (a) - (c)


@pytest.mark.parametrize("name", SPECIMENS)
def test_a_hdr_beats_plain_on_every_specimen_and_operator(runs, name):
    r = runs[name]
    for op in OPS:
        assert r[("HDR", op)] < r[("plain", op)], (name, op, r[("HDR", op)], r[("plain", op)])


def test_b_naive_opencv_hdr_can_lose_to_plain_ours_does_not(runs):
    r = runs["chip"]
    # OpenCV merge + Reinhard (SML) and OpenCV merge + log (TENG) are worse than the plain frames ...
    assert r[("naive-reinhard", DEFAULT_FOCUS)] > r[("plain", DEFAULT_FOCUS)]
    assert r[("naive-log", "TENG")] > r[("plain", "TENG")]
    # ... ours beats both there
    for naive, op in (("naive-reinhard", DEFAULT_FOCUS), ("naive-log", "TENG")):
        assert r[("HDR", op)] < r[("plain", op)] and r[("HDR", op)] < r[(naive, op)], (naive, op)


@pytest.mark.parametrize("name", ["screw", "letter"])
def test_c_depth_rmse_within_0p3_z_steps_at_defaults(runs, name):
    r = runs[name]
    assert r[("HDR", DEFAULT_FOCUS)] <= 0.30, r[("HDR", DEFAULT_FOCUS)]
    assert r["argmax"] > r[("HDR", DEFAULT_FOCUS)]  # the sub-slice interpolation gets it there


# ----------------------------------------------------------------------------------------------
# (d) response, (e) merge


@pytest.mark.parametrize("name", SPECIMENS)
def test_d_response_within_0p04_stops_of_the_simulator_curve(runs, name):
    r = runs[name]
    cam = r["acq"].camera
    truth = np.log(cam.true_inverse_response(np.arange(256)))
    lo, hi = observed_range(r["cal"])  # 0.1..99.9 % of the values, within 5..250
    d = (r["response"].log_exposure[lo:hi + 1, 0] - truth[lo:hi + 1]) / LN2
    d -= d.mean()  # the curve's scale is arbitrary
    assert lo <= 10 and hi >= 240
    assert float(np.sqrt(np.mean(d ** 2))) <= 0.04


def _quantisation_bound(cam):
    """Relative half step of the exposure of each 8-bit code: (X(z+1/2) - X(z-1/2)) / (2 X(z))."""
    z = np.arange(256) / 255.0
    x = cam.true_inverse_response(z)
    up = cam.true_inverse_response(np.minimum(z + 0.5 / 255, 1.0))
    dn = cam.true_inverse_response(np.maximum(z - 0.5 / 255, 0.0))
    return (up - dn) / (2 * x)


@pytest.mark.parametrize("name", SPECIMENS)
def test_e_merge_noise_free_within_2_percent_where_an_exposure_resolves_it(name):
    acq = simulate(name, height=96, width=128, n_slices=4, noise=0.0, seed=0)
    cam, t = acq.camera, acq.exposures_s
    resp = Response(np.log(cam.response_table()[:, 1]), method="truth")
    br = _brackets(acq)
    rad = np.stack([merge_bracket(b, t, resp).radiance for b in br])
    rel = np.abs(rad / acq.radiance - 1)
    q = _quantisation_bound(cam)
    usable = (br >= 3) & (br <= 250)  # the merge's window (unclipped, above the noise floor)
    q_best = np.where(usable, q[br], np.inf).min(axis=1)
    some = np.isfinite(q_best)
    assert some.mean() > 0.99
    assert np.all(rel[some] <= 1.15 * q_best[some])  # as good as the best exposure's quantisation
    fine = q_best <= 0.02
    assert fine.mean() > 0.9
    assert rel[fine].max() <= 0.02


@pytest.mark.parametrize("name", ["screw", "chip"])
def test_e_merge_unbiased_with_noise(name):
    """Mean over 12 noise draws of the merged radiance, per 1/4-decade bin of true radiance: within
    2 % of the truth in every bin (overall within 0.5 %)."""
    acq = simulate(name, height=64, width=96, n_slices=3, noise=0.0, seed=0)
    cam = Camera(noise=1.0)
    resp = Response(np.log(cam.response_table()[:, 1]), method="truth")
    t = acq.exposures_s
    rng = np.random.default_rng(7)
    n = 12
    acc = np.zeros(acq.radiance.shape)
    for _ in range(n):
        for p, e in enumerate(acq.radiance):
            frames = np.stack([cam.expose(e, tt, rng) for tt in t])
            acc[p] += merge_bracket(frames, t, resp).radiance
    rel = acc / n / acq.radiance - 1
    # pixels that one noise-free exposure records inside the merge's window
    ideal = np.stack([[np.rint(255 * cam.expected_value(e, tt)) for tt in t] for e in acq.radiance])
    ok = ((ideal >= 3) & (ideal <= 250)).any(axis=1)
    assert ok.mean() > 0.99
    assert abs(float(rel[ok].mean())) < 0.005
    lg = np.log10(acq.radiance[ok])
    bins = np.floor(lg * 4)
    for b in np.unique(bins):
        sel = bins == b
        if sel.sum() >= 200:
            assert abs(float(rel[ok][sel].mean())) < 0.02, (b / 4, float(rel[ok][sel].mean()))


# ----------------------------------------------------------------------------------------------
# the pieces: simulator lamp, log encoding, edge-aware aggregation, end peaks, two-peak curves


def test_default_lamp_puts_the_highlights_one_stop_below_clip_in_the_shortest_exposure():
    acq = simulate("chip", height=96, width=128, n_slices=4, noise=0.0)
    x = acq.radiance * HIGHLIGHT_EXPOSURE_S
    p999 = max(np.percentile(r, 99.9) for r in x)
    assert p999 == pytest.approx(acq.camera.x_white / 2, rel=1e-3)
    shortest = _brackets(acq)[:, int(np.argmin(acq.exposures_s))]
    assert np.mean(shortest == 255) < 0.001  # nothing clips in the shortest exposure
    # the former rule left more than a stop at the top of the shortest exposure unused
    old = simulate("chip", height=96, width=128, n_slices=4, noise=0.0, lamp="centre")
    assert max(np.percentile(r, 99.9) for r in old.radiance * HIGHLIGHT_EXPOSURE_S) < 0.5 * p999


def test_log_encode_by_hand_and_sff_stack_is_fs_ltmo_then_log():
    y = np.array([1.0, 0.1, 1e-4, 1e-6, 0.0, 2.0], np.float32)
    np.testing.assert_allclose(log_encode(y), [1.0, 0.75, 0.0, 0.0, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(log_encode(np.float32(0.01), decades=2.0), 0.0, atol=1e-6)
    rng = np.random.default_rng(0)
    lum = np.exp(rng.normal(0, 2.0, (4, 40, 50))).astype(np.float32)
    v = sff_stack(lum)
    # below white: the display's tone mapping, log-encoded; above white: kept (not clipped at 1)
    below = local_tonemap(lum) < 1
    np.testing.assert_allclose(v[below], log_encode(local_tonemap(lum))[below], atol=1e-6)
    dec = fs_ltmo_decompose(lum)
    lp = log_output(dec.log_lum, dec.base_z, dec.stats.p_hi, dec.stats.compression, clip=False)
    np.testing.assert_allclose(v, np.maximum(1 + lp / 4, 0), atol=1e-6)
    assert (v[~below] > 1).all() and (~below).any()
    rgb = np.stack([lum, 0.5 * lum, 2 * lum], axis=-1)
    L = 0.2126 * rgb[..., 0] + 0.7152 * rgb[..., 1] + 0.0722 * rgb[..., 2]
    np.testing.assert_allclose(sff_stack(rgb), sff_stack(L), atol=1e-5)
    # equal ratios of radiance give equal steps in V where no compression is needed
    small = np.full((3, 30, 30), 0.5, np.float32)
    small[:, :, 15:] = 0.05
    v = sff_stack(small)
    assert v[0, 0, 0] - v[0, 0, 20] == pytest.approx(0.25, abs=1e-4)


def test_aggregate_focus_matches_a_brute_force_bilateral_and_tends_to_the_box():
    rng = np.random.default_rng(3)
    f = rng.random((2, 23, 29)).astype(np.float32)
    g = rng.random((2, 23, 29)).astype(np.float32)
    w, s = 5, 0.2
    r = w // 2
    fp = np.pad(f, ((0, 0), (r, r), (r, r)), mode="symmetric").astype(np.float64)
    gp = np.pad(g, ((0, 0), (r, r), (r, r)), mode="symmetric").astype(np.float64)
    num = np.zeros(f.shape)
    den = np.zeros(f.shape)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            sl = (slice(None), slice(r + dy, r + dy + 23), slice(r + dx, r + dx + 29))
            wt = np.exp(-((gp[sl] - g) ** 2) / (2 * s * s))
            num += wt * fp[sl]
            den += wt
    np.testing.assert_allclose(aggregate_focus(f, g, w, sigma_range=s), num / den, atol=2e-6)
    box = np.stack([cv2.blur(x, (w, w), borderType=cv2.BORDER_REFLECT) for x in f])
    np.testing.assert_allclose(aggregate_focus(f, g, w, sigma_range=1e4), box, atol=2e-6)


def test_edge_aware_volume_keeps_a_height_step_sharp():
    """Two halves with the same texture, 6 slices apart, the upper one 30x brighter.  In the log
    encoding the brightness step itself is the strongest feature, sharpest at the dark half's
    focus (simblur's gather model blurs each pixel with its own sigma): a W x W box lets it pull
    the bright half's pixels near the step to the dark half's height; the edge-aware aggregation
    keeps them on their own surface."""
    rng = np.random.default_rng(1)
    h, w, p = 40, 60, 12
    low = np.arange(w) < 30
    tex = np.exp(0.3 * rng.standard_normal((h, w))).astype(np.float32)
    scene = np.where(low, 0.02, 0.6)[None, :] * tex
    height = np.where(low, 3.0, 9.0)
    stack = []
    for k in range(p):
        img = np.empty((h, w), np.float32)
        for side in (low, ~low):  # every pixel blurred with its own sigma
            sig = 0.6 * abs(k - float(height[side][0]))
            img[:, side] = (cv2.GaussianBlur(scene, (0, 0), sig) if sig > 0 else scene)[:, side]
        stack.append(img)
    v = log_encode(np.stack(stack))
    z = np.arange(p, dtype=np.float32)
    band = (slice(5, -5), slice(30, 33))  # the first 3 bright columns past the step
    box = estimate_depth(focus_volume(v, "SML", 9), z).subslice
    edge = estimate_depth(edge_aware_volume(v, "SML", 9), z).subslice
    assert np.mean(np.abs(box[band] - 9.0) > 1) > 0.5
    assert np.mean(np.abs(edge[band] - 9.0) > 1) < 0.05
    truth = np.broadcast_to(height, (h, w))
    assert np.sqrt(np.mean((edge - truth) ** 2)) < 0.5 * np.sqrt(np.mean((box - truth) ** 2))


def test_peak_at_a_stack_end_is_a_reliable_clamped_answer():
    p = 12
    x = np.arange(p, dtype=np.float64)[:, None, None]
    mu = np.array([[-0.4, 0.0, 0.3], [10.8, 11.0, 11.6]])[None]
    vol = (np.exp(-((x - mu) ** 2) / (2 * 1.2 ** 2)) + 0.01).astype(np.float32)
    vol = np.tile(vol, (1, 4, 4))  # 8 x 12 pixels, R needs a 9 x 9 box
    r = estimate_depth(vol, None, fill=False, threshold_db=20.0, peak_floor_db=None)
    want = np.clip(np.tile(mu[0], (4, 4)), 0, p - 1)
    np.testing.assert_allclose(r.subslice, want, atol=0.05)
    assert r.reliable.all() and (r.reliability > 20).all()
    # a flat (noise-floor) curve whose maximum happens to be at the end is not a peak
    rng = np.random.default_rng(0)
    flat = (1.0 + 0.2 * rng.random((p, 8, 12))).astype(np.float32)
    flat[0] = 1.25
    assert not estimate_depth(flat, None, fill=False, threshold_db=0.0).reliable.any()


def test_bimodal_flags_two_surfaces_not_a_noise_floor():
    p = 14
    x = np.arange(p, dtype=np.float64)[:, None, None]
    g = lambda m, s: np.exp(-((x - m) ** 2) / (2 * s * s))  # noqa: E731
    two = (g(2.0, 0.8) + 0.7 * g(8.0, 0.8) + 0.05).astype(np.float32)
    one = (g(5.0, 1.0) + 0.05).astype(np.float32)
    wide = (g(5.0, 3.0) + 0.05).astype(np.float32)  # one surface, a broad curve
    rng = np.random.default_rng(2)
    noisy = (0.5 + 0.1 * rng.random((p, 1, 1)) + 0.5 * g(4.0, 0.7)).astype(np.float32)
    vol = np.concatenate([two, one, wide, noisy], axis=2)
    np.testing.assert_array_equal(bimodal(vol)[0], [True, False, False, False])
    assert not bimodal(vol, ratio=0.8)[0, 0]  # the second peak is 0.7 of the first


def test_default_support_uses_three_points_on_narrow_curves():
    """Curves narrower than 4/3 slices are fitted on the three samples around the peak (a wider
    Guo fit is biased on peaked, non-Gaussian curves); wider curves keep the adaptive support."""
    p = 15
    x = np.arange(p, dtype=np.float64)[:, None, None]
    mu = np.linspace(5.0, 6.0, 11)[None, None, :]
    lorentz = (1.0 / (1.0 + ((x - mu) / 0.6) ** 2)).astype(np.float32)  # peaked, heavy tails
    idx = lorentz.argmax(0)
    auto, _, _ = D.interpolate_peak(lorentz, idx)
    three, _, _ = D.interpolate_peak(lorentz, idx, support=1)
    np.testing.assert_allclose(auto, three, atol=1e-5)
    half = D._auto_half(np.tile(lorentz, (1, 5, 1)), np.tile(idx, (5, 1)), np.arange(p, dtype=np.float32), 1.0)
    assert (half == 1).all()
    wide = np.exp(-((x - mu) ** 2) / (2 * 2.5 ** 2)).astype(np.float32)
    half = D._auto_half(np.tile(wide, (1, 5, 1)), np.tile(wide.argmax(0), (5, 1)), np.arange(p, dtype=np.float32), 1.0)
    assert (half == 4).all()  # round(1.5 * 2.5)
