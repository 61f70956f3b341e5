"""Tests of hdrsff.segment: the specimen mask from focus, depth and intensity cues.

Scenes are rendered with the space-variant blur of ``tests/_synth.py`` (simblur's gather model):
a textured specimen of known outline on a textureless (dark or bright) background, or on a
textured support plane lower in z; the truth is the outline used to render them. The simulator
test uses ``hdrsff.simulate``'s true specimen mask.
"""
from __future__ import annotations

import numpy as np
import pytest
from _synth import blur_ladder, make_texture, space_variant_blur
from skimage.filters import threshold_otsu

from hdrsff.focus import focus_volume
from hdrsff.segment import (METHODS, clean_mask, fill_holes_without_evidence, focus_features, is_bimodal,
                            mask_iou, mask_statistics, otsu_split, segment_specimen)

SHAPE = (128, 160)
P = 12


# ---------------------------------------------------------------------------------------------
# scene rendering
# ---------------------------------------------------------------------------------------------
def _grid(shape):
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u = (xx - (w - 1) / 2) / (0.32 * w)
    v = (yy - (h - 1) / 2) / (0.30 * h)
    return u, v


def _render(height, radiance, *, n=P, blur=1.0, noise=0.01, seed=0):
    """Focal stack of ``radiance`` on surface ``height`` (slice units) at z = 0 .. n-1: blur
    sigma = blur * |h - z| px (capped at 8), Gaussian noise, clipped to [0, 1], 8-bit quantised."""
    ladder = blur_ladder(radiance.astype(np.float32), 8.0, 0.25)
    rng = np.random.default_rng(seed + 101)
    stack = np.empty((n,) + radiance.shape, np.float32)
    for p in range(n):
        sig = np.minimum(blur * np.abs(height - np.float32(p)), 8.0).astype(np.float32)
        img = space_variant_blur(ladder, sig, 0.25)
        img = img + rng.normal(0.0, noise, img.shape).astype(np.float32)
        stack[p] = np.round(np.clip(img, 0.0, 1.0) * 255.0) / 255.0
    return stack


def _specimen_height(r2, lo, hi):
    return (lo + (hi - lo) * np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))).astype(np.float32)


def disc_on_plain(bg: float, *, shape=SHAPE, ragged=False, seed=0, saturated_patch=False):
    """Textured elliptical (or star-shaped) specimen on a textureless background of level ``bg``."""
    u, v = _grid(shape)
    r2 = u * u + v * v
    if ragged:
        ang = np.arctan2(v, u)
        mask = r2 < (0.85 + 0.15 * np.sin(9 * ang)) ** 2
    else:
        mask = r2 < 1.0
    height = np.where(mask, _specimen_height(r2, 2.0, P - 3.0), 0.0).astype(np.float32)
    tex = make_texture(shape, 1.0, seed)
    rad = np.where(mask, tex, np.float32(bg)).astype(np.float32)
    if saturated_patch:  # a clipped highlight: radiance far above the white level inside the specimen
        rad = np.where(r2 < 0.12, np.float32(4.0), rad).astype(np.float32)
    return _render(height, rad, seed=seed), mask, height


def on_support(*, shape=SHAPE, tilt=1.5, annulus=False, seed=0):
    """Textured specimen standing >= 4 slices above a textured, tilted support plane."""
    u, v = _grid(shape)
    r2 = u * u + v * v
    mask = (r2 < 1.0) & (r2 > 0.3 ** 2) if annulus else r2 < 1.0
    h, w = shape
    xx = np.arange(w, dtype=np.float32)[None, :] / (w - 1) - 0.5
    support = np.broadcast_to(1.0 + tilt * xx, shape).astype(np.float32)    # 1 +- tilt/2 slices
    if annulus:  # a ring of half-width 0.35 round radius 0.65
        spec = _specimen_height(((np.sqrt(r2) - 0.65) / 0.35) ** 2, 6.0, P - 2.0)
    else:
        spec = _specimen_height(r2, 6.0, P - 2.0)
    height = np.where(mask, spec, support).astype(np.float32)
    tex_s = make_texture(shape, 1.0, seed)
    tex_b = 0.2 + 0.6 * make_texture(shape, 1.2, seed + 50)           # a darker, textured support
    rad = np.where(mask, tex_s, tex_b).astype(np.float32)
    return _render(height, rad, seed=seed), mask, height


def _aif(stack, volume):
    """All-in-focus image by slice selection at the focus maximum (enough for GrabCut's colour models)."""
    _, _, peak = focus_features(volume)
    return np.take_along_axis(stack, peak[None], 0)[0]


def _volume(stack):
    return focus_volume(stack, "SML", 9)


# ---------------------------------------------------------------------------------------------
# the Otsu split and the bimodality test
# ---------------------------------------------------------------------------------------------
def test_otsu_threshold_matches_scikit_image():
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.normal(0.0, 1.0, 6000), rng.normal(5.0, 0.7, 3000)]).astype(np.float32)
    split = otsu_split(x, 256)
    assert split.threshold == pytest.approx(threshold_otsu(x, nbins=256), abs=1e-6 * float(np.ptp(x)))
    # class statistics are those of the raw values on each side
    lo = x[x <= split.threshold]
    assert split.low_fraction == pytest.approx(lo.size / x.size, abs=2.0 / x.size)
    assert split.low_mean == pytest.approx(lo.mean(), abs=1e-3)


def test_bimodality_statistics_hand_values():
    # Ashman's D of a standard normal cut at its mean: halves have mean +-sqrt(2/pi) and variance
    # 1 - 2/pi, so D = sqrt(2) * 2 sqrt(2/pi) / sqrt(2 (1 - 2/pi)) = 2.65; uniform: D = 2 sqrt(3) = 3.46.
    rng = np.random.default_rng(0)
    g = otsu_split(rng.normal(0, 1, 200_000), 256)
    d_gauss = np.sqrt(2) * 2 * np.sqrt(2 / np.pi) / np.sqrt(2 * (1 - 2 / np.pi))
    assert g.separation == pytest.approx(d_gauss, rel=0.02)
    assert g.eta == pytest.approx(2 / np.pi, abs=0.01)               # Otsu's effectiveness of a Gaussian
    u = otsu_split(rng.uniform(0, 1, 200_000), 256)
    assert u.separation == pytest.approx(2 * np.sqrt(3), rel=0.02)
    assert u.eta == pytest.approx(0.75, abs=0.01)
    assert not is_bimodal(g) and not is_bimodal(u)
    two = otsu_split(np.concatenate([rng.normal(0, 1, 50_000), rng.normal(6, 1, 20_000)]), 256)
    assert is_bimodal(two) and two.dip < 0.1
    assert two.low_fraction == pytest.approx(50 / 70, abs=0.01)


# ---------------------------------------------------------------------------------------------
# textureless backgrounds (the texture cue)
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bg", [0.05, 0.9], ids=["dark", "bright"])
@pytest.mark.parametrize("method", ["auto", "focus"])
def test_textured_specimen_on_textureless_background(bg, method):
    stack, truth, _ = disc_on_plain(bg)
    vol = _volume(stack)
    mask, info = segment_specimen(vol, method=method, return_info=True)
    assert mask.dtype == bool and mask.shape == SHAPE
    assert info["cues"]["texture"]["used"]
    assert mask_iou(mask, truth) >= 0.95


@pytest.mark.parametrize("bg", [0.05, 0.9], ids=["dark", "bright"])
def test_intensity_cue_on_dark_and_bright_background(bg):
    stack, truth, _ = disc_on_plain(bg)
    vol = _volume(stack)
    img = _aif(stack, vol)
    for method in ("intensity", "both"):
        mask = segment_specimen(vol, image=img, method=method)
        assert mask_iou(mask, truth) >= 0.9, method
    # intensity alone on an inverted image still finds the specimen (polarity from the texture)
    inv = segment_specimen(vol, image=1.0 - img, method="intensity")
    assert mask_iou(inv, truth) >= 0.9


def test_all_specimen_field_is_not_cut_in_half():
    # a textured surface filling the field (a tilted plane): no background anywhere
    h, w = SHAPE
    xx = np.arange(w, dtype=np.float32)[None, :].repeat(h, 0)
    height = (2.0 + (P - 5.0) * xx / (w - 1)).astype(np.float32)
    stack = _render(height, make_texture(SHAPE, 1.0, 4), seed=4)
    vol = _volume(stack)
    for method in ("auto", "focus", "depth"):
        mask = segment_specimen(vol, method=method)
        assert mask.mean() >= 0.98, method
    # and a dome filling the field
    u, v = _grid(SHAPE)
    stack = _render(_specimen_height((u * u + v * v) / 4.0, 2.0, P - 3.0), make_texture(SHAPE, 1.0, 5), seed=5)
    assert segment_specimen(_volume(stack)).mean() >= 0.98


def test_saturated_highlight_inside_the_specimen_is_kept():
    stack, truth, _ = disc_on_plain(0.05, saturated_patch=True)
    vol = _volume(stack)
    assert (vol.max(axis=0)[SHAPE[0] // 2 - 3:SHAPE[0] // 2 + 3, SHAPE[1] // 2 - 3:SHAPE[1] // 2 + 3] == 0).all()
    mask = segment_specimen(vol)
    assert mask_iou(mask, truth) >= 0.95


# ---------------------------------------------------------------------------------------------
# textured support (the support cue)
# ---------------------------------------------------------------------------------------------
def test_specimen_on_textured_tilted_support():
    stack, truth, _ = on_support(tilt=2.0)
    vol = _volume(stack)
    mask, info = segment_specimen(vol, return_info=True)
    assert not info["cues"]["texture"]["used"]        # the support is as textured as the specimen
    assert info["cues"]["support"]["used"]
    assert mask_iou(mask, truth) >= 0.95
    # the texture cue alone cannot see it, and says so (all specimen) rather than guessing
    assert segment_specimen(vol, method="focus").all()


def test_hole_showing_the_support_stays_open():
    stack, truth, _ = on_support(annulus=True, tilt=0.0)
    vol = _volume(stack)
    mask = segment_specimen(vol)
    centre = (slice(SHAPE[0] // 2 - 5, SHAPE[0] // 2 + 5), slice(SHAPE[1] // 2 - 5, SHAPE[1] // 2 + 5))
    assert not mask[centre].any()
    assert mask_iou(mask, truth) >= 0.9


def test_support_high_is_the_mirror_of_support_low():
    stack, truth, _ = on_support(tilt=1.0)
    vol = _volume(stack)
    low = segment_specimen(vol, method="depth", support="low")
    high = segment_specimen(vol[::-1].copy(), method="depth", support="high")
    np.testing.assert_array_equal(low, high)
    border = segment_specimen(vol, method="depth", support="border")
    np.testing.assert_array_equal(low, border)


def test_mask_is_invariant_to_the_scale_of_the_focus_measure():
    stack, _, _ = disc_on_plain(0.9)
    vol = _volume(stack)
    a = segment_specimen(vol)
    b = segment_specimen(vol * np.float32(37.5))
    assert mask_iou(a, b) >= 0.999


# ---------------------------------------------------------------------------------------------
# GrabCut
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bg", [0.05, 0.9], ids=["dark", "bright"])
def test_grabcut_does_not_lower_iou_on_a_ragged_edge(bg):
    stack, truth, _ = disc_on_plain(bg, ragged=True)
    vol = _volume(stack)
    img = _aif(stack, vol)
    plain = segment_specimen(vol)
    refined = segment_specimen(vol, image=img, grabcut=True)
    assert refined.dtype == bool and refined.shape == SHAPE
    assert mask_iou(refined, truth) >= mask_iou(plain, truth)
    # grey and RGB images give the same refinement (the grey image is repeated into 3 channels)
    rgb = segment_specimen(vol, image=np.repeat(img[..., None], 3, axis=2), grabcut=True)
    np.testing.assert_array_equal(rgb, refined)


def test_grabcut_needs_the_image_and_bad_arguments_raise():
    vol = np.random.default_rng(0).random((4, 32, 32)).astype(np.float32)
    with pytest.raises(ValueError):
        segment_specimen(vol, grabcut=True)
    with pytest.raises(ValueError):
        segment_specimen(vol, method="intensity")
    with pytest.raises(ValueError):
        segment_specimen(vol, method="nope")
    with pytest.raises(ValueError):
        segment_specimen(vol[0])
    with pytest.raises(ValueError):
        segment_specimen(vol, image=np.zeros((16, 16)), method="intensity")
    assert set(METHODS) >= {"focus", "intensity", "both"}


# ---------------------------------------------------------------------------------------------
# morphology, statistics, and the depth map is never touched
# ---------------------------------------------------------------------------------------------
def test_clean_mask_and_hole_filling_by_evidence():
    m = np.zeros((60, 60), bool)
    m[10:50, 10:50] = True
    m[25:35, 25:35] = False            # a hole
    m[2, 2] = True                     # a speck
    out = clean_mask(m, open_radius=1, close_radius=0, min_fraction=0.0)
    assert not out[2, 2] and out[30, 30]                                   # speck gone, hole filled
    evidence = np.zeros_like(m)
    evidence[25:35, 25:35] = True
    kept = fill_holes_without_evidence(m, evidence)
    assert not kept[25:35, 25:35].any() and kept[10:50, 10:50].sum() == 40 * 40 - 100
    # a hole smaller than min_area is filled whatever the evidence
    assert fill_holes_without_evidence(m, evidence, min_area=101)[30, 30]
    assert clean_mask(m, open_radius=0, close_radius=0, keep_largest=True).sum() == 40 * 40


def test_segmentation_never_modifies_its_inputs_and_statistics_use_the_mask_only():
    stack, truth, height = disc_on_plain(0.05)
    vol = _volume(stack)
    img = _aif(stack, vol)
    vol0, img0 = vol.copy(), img.copy()
    depth = (height * 2.5 + 10.0).astype(np.float32)          # micrometres
    depth0 = depth.copy()
    mask = segment_specimen(vol, image=img, method="both", grabcut=True)
    stats = mask_statistics(mask, depth)
    np.testing.assert_array_equal(vol, vol0)
    np.testing.assert_array_equal(img, img0)
    np.testing.assert_array_equal(depth, depth0)
    vals = depth[mask].astype(np.float64)
    assert stats["fraction"] == pytest.approx(mask.mean())
    assert stats["n_pixels"] == int(mask.sum())
    assert stats["depth_mean"] == pytest.approx(vals.mean())
    assert stats["depth_median"] == pytest.approx(np.median(vals))
    assert stats["depth_min"] == pytest.approx(vals.min()) and stats["depth_max"] == pytest.approx(vals.max())
    assert stats["relief"] == pytest.approx(np.percentile(vals, 99) - np.percentile(vals, 1))
    # the background (depth 10 um) is excluded: the specimen's lowest point is above it
    assert stats["depth_p01"] > 10.0 + 2.5
    empty = mask_statistics(np.zeros_like(mask), depth)
    assert empty["fraction"] == 0.0 and empty["depth_mean"] is None
    with pytest.raises(ValueError):
        mask_statistics(mask, depth[:-1])


def test_mask_iou_hand_values():
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    a[:2] = True                        # 8 px
    b[1:3] = True                       # 8 px, 4 shared
    assert mask_iou(a, b) == pytest.approx(4 / 12)
    assert mask_iou(a, a) == 1.0 and mask_iou(~a & a, ~b & b) == 1.0


# ---------------------------------------------------------------------------------------------
# the simulator's screw: IoU >= 0.95 against the true specimen mask
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_screw_iou_against_the_simulator_truth(seed):
    try:
        from hdrsff.simulate import simulate
    except Exception as e:  # pragma: no cover - the simulator is another module
        pytest.skip(f"hdrsff.simulate is not importable: {e}")
    # plain SFF: one auto-exposed frame per slice, focus volume SML 9 x 9
    acq = simulate("screw", height=192, width=256, n_slices=10, mode="auto", seed=seed)
    grey = np.stack([f[0] for f in acq.frames]).astype(np.float32) / 255.0
    vol = focus_volume(grey, "SML", 9)
    mask, info = segment_specimen(vol, return_info=True)
    assert mask.dtype == bool and mask.shape == acq.mask.shape
    assert info["cues"]["support"]["used"] and not info["cues"]["texture"]["used"]
    assert mask_iou(mask, acq.mask) >= 0.95
    refined = segment_specimen(vol, image=_aif(grey, vol), grabcut=True)
    assert mask_iou(refined, acq.mask) >= 0.95


def test_window_bleed_correction_on_a_straight_edge():
    # left: a sharp texture standing 7 slices above a support of 5x less contrast (right half).
    # A 9 x 9 SML lets the stronger side claim about (9 + 2)(1/2 - 1/6) ~ 4 px of the weaker one
    # (5 px measured: the model, in the module, under-corrects by about a pixel).
    h, w = 64, 96
    left = np.zeros((h, w), bool)
    left[:, : w // 2] = True
    tex = make_texture((h, w), 1.0, 1)
    sup = 0.5 + 0.2 * (make_texture((h, w), 1.0, 2) - 0.5)
    stack = _render(np.where(left, 8.0, 1.0).astype(np.float32), np.where(left, tex, sup).astype(np.float32))
    vol = _volume(stack)

    def edge(mask):  # first column that is mostly background
        return int(np.argmax(mask.mean(axis=0) < 0.5))

    raw = segment_specimen(vol, method="depth", window=0)
    corrected = segment_specimen(vol, method="depth", window=9)
    assert edge(raw) - w // 2 >= 3                      # the bleed is real
    assert 0 <= edge(corrected) - w // 2 <= 2          # and mostly undone, never over-corrected
    assert mask_iou(corrected, left) > mask_iou(raw, left)


# ---------------------------------------------------------------------------------------------
# the IoU table of the report: .venv/bin/python tests/test_segment.py [HxWxP ...]
# ---------------------------------------------------------------------------------------------
def _report(sizes=((384, 512, 14), (192, 256, 10)), seeds=(0, 1, 2)):  # pragma: no cover
    import time

    from hdrsff.merge import merge_stack
    from hdrsff.response import Response
    from hdrsff.simulate import SPECIMENS, simulate
    from hdrsff.tonemap import tonemap_stack

    def grey_stack(name, h, w, p, seed, mode):
        acq = simulate(name, height=h, width=w, n_slices=p, mode=mode, seed=seed)
        if mode == "auto":
            return acq, np.stack([f[0] for f in acq.frames]).astype(np.float32) / 255.0
        resp = Response(np.log(acq.camera.response_table()[:, 1].astype(np.float64)), "true")
        rad = np.stack([r.radiance for r in merge_stack([np.stack(f) for f in acq.frames], acq.exposures_s, resp)])
        return acq, np.asarray(tonemap_stack(rad, "local"), np.float32)

    print("IoU against the simulator's true mask (SML 9x9; mean [min] over seeds", seeds, ")")
    for mode, label in (("auto", "plain (auto-exposed)"), ("bracket", "HDR (true response, FS-LTMO)")):
        for h, w, p in sizes:
            for name in SPECIMENS:
                a, b, t = [], [], 0.0
                for seed in seeds:
                    acq, grey = grey_stack(name, h, w, p, seed, mode)
                    vol = focus_volume(grey, "SML", 9)
                    t0 = time.perf_counter()
                    a.append(mask_iou(segment_specimen(vol), acq.mask))
                    t += time.perf_counter() - t0
                    b.append(mask_iou(segment_specimen(vol, image=_aif(grey, vol), grabcut=True), acq.mask))
                print(f"{label:30s} {h}x{w}x{p:<3d} {name:6s}  auto {np.mean(a):.3f} [{np.min(a):.3f}]"
                      f"  +grabcut {np.mean(b):.3f} [{np.min(b):.3f}]  ({1000 * t / len(seeds):.0f} ms)")


if __name__ == "__main__":  # pragma: no cover
    import sys

    _report(*([tuple(tuple(int(v) for v in s.split("x")) for s in sys.argv[1:])] if sys.argv[1:] else []))
