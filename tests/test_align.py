"""Slice alignment: drift + magnification recovered to 0.2 px across defocus and exposure changes,
coverage, brightness gains, fallbacks, depth accuracy after alignment, and the real PCB stack.

Test stacks: a textured surface of known height is rendered on a grid larger than the image
(space-variant Gaussian defocus in *scatter* form: every surface point spreads with its own blur,
so no feature moves where the blur varies -- ``_synth.synth_stack`` uses the gather form, which
displaces features along the blur gradient, an apparent geometric distortion that no registration
should "correct"); slice ``k`` is then resampled (Lanczos) through a known map ``M_k`` (random-walk
drift scaled to at most 10 px, magnification ``1.0025^(k - ref)`` about an off-centre optical
axis) and cropped.  ``M_k`` maps reference-grid pixels to slice ``k`` pixels, the convention of
``Alignment.matrices``.

Run ``python tests/test_align.py`` to print the PCB figures and write ``docs/img/pcb_alignment.png``.
"""
from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from _synth import make_height, make_texture
from hdrsff import align as al
from hdrsff.align import (Alignment, AlignmentWarning, apply_alignment, corner_error, coverage_mask,
                          estimate_alignment, normalise_brightness, register_pair, warp_slice)

PCB = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pcb_focus_stack"
FIGURE = Path(__file__).resolve().parents[1] / "docs" / "img" / "pcb_alignment.png"
TOL_PX = 0.2  # issue 5: recovered transforms within 0.2 px of the truth (max over the corners)


# ----------------------------------------------------------------------------------------------
# synthetic drifting stack


def scatter_stack(shape, n, *, surface="bumps", blur=0.8, seed=0, max_sigma=8.0, step=0.25, margin=2.0):
    """Focal stack of a textured surface, z = 0..n-1 um, blur ``blur * |h - z|`` px (scatter form)."""
    h, w = shape
    z = np.arange(n, dtype=np.float64)
    height = make_height(shape, surface, z[0] + margin, z[-1] - margin)
    tex = make_texture(shape, 1.0, seed)
    levels = int(np.ceil(max_sigma / step)) + 1
    out = np.empty((n, h, w), np.float32)
    for p in range(n):
        u = np.minimum(blur * np.abs(height - z[p]), max_sigma) / step
        k = np.floor(u).astype(np.int32)
        f = (u - k).astype(np.float32)
        acc = np.zeros((h, w), np.float32)
        for i in range(levels + 1):
            wi = np.where(k == i, 1 - f, 0) + np.where(k + 1 == i, f, 0)
            if not wi.any():
                continue
            src = (tex * wi).astype(np.float32)
            acc += cv2.GaussianBlur(src, (0, 0), i * step, borderType=cv2.BORDER_REFLECT) if i else src
        out[p] = acc
    return out, height, z


def true_maps(n, ref, shape, seed, mag=0.0025, max_drift=10.0):
    """Random-walk drift (largest |component| = max_drift px) and magnification about (0.4 W, 0.6 H)."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(0.0, 3.0, (n, 2))
    d = np.zeros((n, 2))
    for k in range(ref + 1, n):
        d[k] = d[k - 1] + steps[k]
    for k in range(ref - 1, -1, -1):
        d[k] = d[k + 1] + steps[k]
    d *= max_drift / np.abs(d).max()
    h, w = shape
    c0 = np.array([0.4 * w, 0.6 * h])
    m = np.zeros((n, 2, 3))
    for k in range(n):
        s = (1.0 + mag) ** (k - ref)
        m[k, :, :2] = s * np.eye(2)
        m[k, :, 2] = c0 - s * c0 + d[k]
    return m


def drifting_stack(shape=(160, 160), n=9, *, surface="bumps", blur=0.8, noise=0.005, seed=0, pad=24,
                   mag=0.0025, max_drift=10.0):
    """(drifted slices, the same slices without drift, true maps, true height, z)."""
    h, w = shape
    big, height, z = scatter_stack((h + 2 * pad, w + 2 * pad), n, surface=surface, blur=blur, seed=seed)
    ref = n // 2
    maps = true_maps(n, ref, shape, seed + 10, mag=mag, max_drift=max_drift)
    to_big = np.array([[1.0, 0.0, pad], [0.0, 1.0, pad]])
    drifted = np.empty((n, h, w), np.float32)
    for k in range(n):
        inv = np.linalg.inv(np.vstack([maps[k], [0, 0, 1]]))[:2]  # slice k -> reference grid
        amap = np.vstack([to_big, [0, 0, 1]]) @ np.vstack([inv, [0, 0, 1]])
        drifted[k] = cv2.warpAffine(big[k], amap[:2], (w, h), flags=cv2.INTER_LANCZOS4 | cv2.WARP_INVERSE_MAP)
    still = big[:, pad:pad + h, pad:pad + w].copy()
    if noise > 0:
        nz = np.random.default_rng(seed + 99).normal(0.0, noise, drifted.shape).astype(np.float32)
        drifted += nz
        still += nz
    return drifted, still, maps, height[pad:pad + h, pad:pad + w], z


def max_corner_error(alignment, maps):
    shape = alignment.shape
    return max(corner_error(alignment.matrices[k], maps[k], shape) for k in range(len(maps)))


@pytest.fixture(scope="module")
def bumps():
    return drifting_stack(surface="bumps", blur=0.8, seed=0)


@pytest.fixture(scope="module")
def bumps_aligned(bumps):
    return estimate_alignment(bumps[0])


def test_align_if_moving_skips_a_still_stack_and_aligns_a_small_drift():
    """The quick registration at 256 px reads a still stack as still (nothing resampled) and a
    drift of 0.6 px as moving; the stack is then aligned at full accuracy."""
    drifted, still, maps, _, _ = drifting_stack((320, 400), n=7, seed=2, mag=0.0, max_drift=0.6, pad=8)
    a0, motion0 = al.align_if_moving(still)
    assert a0 is None and motion0 <= al.STILL_PX, motion0
    eye = np.eye(2, 3)
    moving = max(corner_error(m, eye, (320, 400)) for m in maps)
    a1, motion1 = al.align_if_moving(drifted)
    assert a1 is not None and abs(motion1 - moving) <= 0.1, (motion1, moving)
    assert max_corner_error(a1, maps) <= TOL_PX
    assert a1.working_scale == 1.0  # the full alignment (max_size 512), not the probe
    from hdrsff.pipeline import ALIGN_STILL_PX

    assert ALIGN_STILL_PX == al.STILL_PX  # the pipeline's default is this tolerance
    # always align when asked: the same maps as estimate_alignment
    a2, _ = al.align_if_moving(still, still_px=None)
    np.testing.assert_allclose(a2.matrices, estimate_alignment(still).matrices, atol=1e-9)


# ----------------------------------------------------------------------------------------------
# conventions


def test_pair_registration_convention_and_accuracy():
    """moving(M x) = template(x): the map found is the one used to build the pair, and warp_slice
    with it brings ``moving`` back onto the template."""
    h = w = 128
    pad = 24
    big = make_texture((h + 2 * pad, w + 2 * pad), 1.5, 3)
    s, d = 1.004, np.array([3.7, -2.2])
    c0 = np.array([50.0, 70.0])
    m = np.array([[s, 0.0, c0[0] - s * c0[0] + d[0]], [0.0, s, c0[1] - s * c0[1] + d[1]]])
    template = big[pad:pad + h, pad:pad + w]
    to_big = np.array([[1, 0, pad], [0, 1, pad], [0, 0, 1]], float)
    amap = (to_big @ np.linalg.inv(np.vstack([m, [0, 0, 1]])))[:2]
    moving = cv2.warpAffine(big, amap, (w, h), flags=cv2.INTER_LANCZOS4 | cv2.WARP_INVERSE_MAP)
    est, info = register_pair(template, moving)
    assert info["method"] == "lk" and info["cc"] > 0.99
    assert corner_error(est, m, (h, w)) < 0.05
    # the phase-correlation shift alone is the displacement of the image centre, to ~ a pixel
    centre = np.array([(w - 1) / 2, (h - 1) / 2, 1.0])
    assert np.abs(info["phase_shift"] - (m @ centre - centre[:2])).max() < 1.0
    back = warp_slice(moving, est, (h, w))
    inner = (slice(16, -16), slice(16, -16))
    assert np.abs(back - template)[inner].max() < 0.02 < np.abs(moving - template)[inner].max()


# ----------------------------------------------------------------------------------------------
# accuracy of the recovered transforms


@pytest.mark.parametrize("surface, seed", [("bumps", 0), ("cone", 1)])
def test_recovers_drift_and_magnification(surface, seed, bumps, bumps_aligned):
    if surface == "bumps":
        stack, _, maps, _, _ = bumps
        a = bumps_aligned
    else:
        stack, _, maps, _, _ = drifting_stack(surface=surface, seed=seed)
        a = estimate_alignment(stack)
    n = len(stack)
    assert a.reference == n // 2 and np.array_equal(a.matrices[n // 2], np.eye(2, 3))
    assert all(p["method"] == "lk" for p in a.pairs) and not a.notes
    assert max_corner_error(a, maps) < TOL_PX
    true_scale = np.sqrt(np.abs(np.linalg.det(maps[:, :, :2])))
    np.testing.assert_allclose(a.scale, true_scale, atol=1e-3)
    # the magnification matters: translation alone misses by more than the tolerance
    t = estimate_alignment(stack, model="translation")
    assert max_corner_error(t, maps) > 2 * TOL_PX


def test_registration_at_reduced_size_maps_back_to_full_resolution(bumps):
    """max_size below the image size: the maps found at 100 px are expressed on the 160 px grid."""
    stack, _, maps, _, _ = bumps
    a = estimate_alignment(stack, max_size=100)
    assert a.working_scale == pytest.approx(100 / 160) and a.shape == stack.shape[1:]
    assert max_corner_error(a, maps) < TOL_PX


def test_exposure_and_tone_mapping_do_not_fool_it(bumps, bumps_aligned):
    """Gain x2 between neighbouring slices and a different gamma on every third slice."""
    stack, _, maps, _, _ = bumps
    n = len(stack)
    gain = 2.0 ** (np.arange(n) % 2)
    gamma = np.array([0.8, 1.0, 1.25])[np.arange(n) % 3]
    exposed = np.stack([np.clip(s, 0, None) ** g * k for s, g, k in zip(stack, gamma, gain)]).astype(np.float32)
    a = estimate_alignment(exposed)
    base = max_corner_error(bumps_aligned, maps)
    err = max_corner_error(a, maps)
    assert err < TOL_PX
    assert err < base + 0.03
    # log radiance of the gain-only stack: same transforms, and no gain is fitted on logs
    logs = np.log(np.clip(stack, 1e-3, None) * gain[:, None, None]).astype(np.float32)
    b = estimate_alignment(logs)
    assert max_corner_error(b, maps) < TOL_PX
    np.testing.assert_array_equal(b.gain, np.ones(n))


def test_blur_equalisation_removes_the_defocus_bias():
    """Registered without drift, a stack of a flat surface (every slice uniformly defocused) must
    give identity maps pair by pair (no stack-wide scale fit); without the equalisation each pair
    is biased towards shrinking the blurrier slice."""
    stack, _, _ = scatter_stack((128, 128), 9, surface="flat", blur=1.2, seed=4)
    eye = np.repeat(np.eye(2, 3)[None], 9, axis=0)
    eq = estimate_alignment(stack, scale_degree=None)
    plain = estimate_alignment(stack, equalise=False, scale_degree=None)
    assert max_corner_error(eq, eye) < 0.1
    assert max_corner_error(plain, eye) > 2 * max_corner_error(eq, eye)
    # the stack-wide fit of the magnification (default) averages what is left
    assert max_corner_error(estimate_alignment(stack), eye) < 0.05


# ----------------------------------------------------------------------------------------------
# coverage, warping, brightness


def test_coverage_mask_matches_where_warped_pixels_come_from():
    h, w = 60, 80
    maps = np.array([[[1.0, 0.0, 3.3], [0.0, 1.0, -2.6]],
                     [[1.01, 0.002, -1.7], [-0.002, 1.01, 0.4]],
                     [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
                     [[0.98, 0.0, 0.9], [0.0, 0.98, 1.2]]])
    cov = coverage_mask(maps, (h, w))
    x = np.arange(w)[None, :].astype(np.float64)
    y = np.arange(h)[:, None].astype(np.float64)
    outside = np.full((h, w), -np.inf)  # how far (px) the farthest slice position lies outside
    ones_min = np.ones((h, w), np.float32)
    for m in maps:
        u = m[0, 0] * x + m[0, 1] * y + m[0, 2]
        v = m[1, 0] * x + m[1, 1] * y + m[1, 2]
        outside = np.maximum.reduce([outside, -u, u - (w - 1), -v, v - (h - 1)])
        ones = warp_slice(np.ones((h, w), np.float32), m, (h, w), border=cv2.BORDER_CONSTANT,
                          interpolation=cv2.INTER_LINEAR)
        ones_min = np.minimum(ones_min, ones)
    assert 0.8 < cov.mean() < 0.95
    # covered pixels read only real pixels of every slice
    assert ones_min[cov].min() > 1 - 1e-6
    # pixels whose source lies more than 1/16 px outside some slice are not covered, and they
    # do mix in the border (fixed-point coordinates of warpAffine: 1/32 px)
    far = outside > 1 / 16
    assert not cov[far].any() and ones_min[far].max() < 1 - 1e-3
    np.testing.assert_array_equal(cov[np.abs(outside) > 1 / 16], (outside <= 0)[np.abs(outside) > 1 / 16])


def test_estimated_coverage_agrees_with_the_truth(bumps, bumps_aligned):
    stack, _, maps, _, _ = bumps
    a = bumps_aligned
    truth = coverage_mask(maps, a.shape)
    band = cv2.dilate(truth.astype(np.uint8), np.ones((3, 3), np.uint8)) != cv2.erode(
        truth.astype(np.uint8), np.ones((3, 3), np.uint8))
    assert np.array_equal(a.coverage[~band], truth[~band])
    assert 0.7 < a.coverage.mean() < 0.95  # drift up to 10 px on 160 px


def test_apply_alignment_shapes_dtypes_reference_untouched(bumps, bumps_aligned):
    stack, _, maps, _, _ = bumps
    a = bumps_aligned
    rgb = np.clip(np.stack([stack] * 3, axis=-1) * 255, 0, 255).astype(np.uint8)
    out = apply_alignment(rgb, a)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out[a.reference], rgb[a.reference])
    # every aligned slice agrees with the reference where both are in focus-independent detail:
    # compare the heavily low-passed slices on the covered region
    g = apply_alignment(stack, a)
    lo = [cv2.GaussianBlur(s, (0, 0), 4) for s in g]
    lo_raw = [cv2.GaussianBlur(s, (0, 0), 4) for s in stack]
    cov = a.coverage
    ref = a.reference
    err_aligned = max(np.abs(lo[k] - lo[ref])[cov].mean() for k in range(len(g)))
    err_raw = max(np.abs(lo_raw[k] - lo_raw[ref])[cov].mean() for k in range(len(g)))
    assert err_aligned < 0.3 * err_raw
    # Lanczos overshoot is clipped to each slice's own range
    assert g.min() >= stack.min() - 1e-6 and g.max() <= stack.max() + 1e-6


def test_normalise_brightness_recovers_slice_gains(bumps, bumps_aligned):
    stack, _, _, _, _ = bumps
    a = bumps_aligned
    n = len(stack)
    factor = np.linspace(0.6, 1.5, n)
    dimmed = (np.clip(stack, 0, None) * factor[:, None, None]).astype(np.float32)
    g = normalise_brightness(dimmed, a, aligned=False)
    np.testing.assert_allclose(g * factor, factor[a.reference], rtol=0.01)
    g2 = normalise_brightness(apply_alignment(dimmed, a), a)
    np.testing.assert_allclose(g2 * factor, factor[a.reference], rtol=0.01)
    # estimate_alignment fits the same gains on non-negative images
    np.testing.assert_allclose(estimate_alignment(dimmed).gain * factor, factor[a.reference], rtol=0.01)


# ----------------------------------------------------------------------------------------------
# robustness and reporting


def test_blank_slice_falls_back_and_is_skipped(bumps):
    stack, _, maps, _, _ = bumps
    bad = stack.copy()
    bad[7] = 0.5  # a blank frame (lamp off, shutter closed)
    with pytest.warns(AlignmentWarning):
        a = estimate_alignment(bad)
    by_slice = {p["slice"]: p for p in a.pairs}
    assert by_slice[7]["method"] == "phase"
    assert by_slice[8]["method"] == "lk" and by_slice[8]["neighbour"] == 6  # registered over slice 7
    assert any("slice 7" in n for n in a.notes)
    good = [k for k in range(len(stack)) if k != 7]
    assert max(corner_error(a.matrices[k], maps[k], a.shape) for k in good) < TOL_PX


def test_stack_fit_of_scale_and_rotation_follows_the_well_determined_pairs():
    """_fit_steps: log-scale and rotation per slice step by inverse-variance weighted least
    squares.  A pair near the fit (an estimation error) gets the fitted values, a pair far from
    it (a real departure, as a hand-focused stack has) keeps its own; every pair keeps the image
    of the centre it measured."""
    centre = np.array([50.0, 40.0])
    ref = 4
    step = 1.0025
    pairs, var = {}, {}
    for b in range(9):
        if b == ref:
            continue
        a = b - 1 if b > ref else b + 1
        s = step if b > ref else 1 / step
        pairs[b] = (a, np.array([[s, 0, (1 - s) * 30 + 0.5], [0, s, (1 - s) * 20 - 0.3]]))
        var[b] = (1e-8, 1e-8)

    def sim(s, th):
        return s * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])

    near = pairs[7][1].copy()
    near[:, :2] = sim(step * np.exp(4e-4), 3e-4)  # within the tolerance (7e-4): an estimation error
    pairs[7] = (6, near)
    var[7] = (1e-4, 1e-4)  # and ill-determined
    far = pairs[1][1].copy()
    far[:, :2] = sim(np.exp(-0.004) / step, 0.0)  # 0.4 % off the fit: a real departure
    pairs[1] = (2, far)
    notes = []
    fixed = al._fit_steps(pairs, var, ref, 1, centre, "similarity", notes)
    assert len(notes) == 1 and f"{step:.6f}" in notes[0] and "[1]" in notes[0]
    c = np.append(centre, 1.0)
    for b in pairs:
        m = fixed[b][1]
        np.testing.assert_allclose(m @ c, pairs[b][1] @ c, atol=1e-9)
        if b == 1:
            np.testing.assert_allclose(np.linalg.det(m[:, :2]), np.linalg.det(pairs[1][1][:, :2]), rtol=1e-12)  # own scale
            continue
        want = step if b > ref else 1 / step
        np.testing.assert_allclose(np.sqrt(np.linalg.det(m[:, :2])), want, rtol=1e-7)
        assert abs(m[1, 0]) < 1e-7 and abs(m[0, 1]) < 1e-7  # rotation fitted to zero
    # degree 2: log s(k) = c1 (k - ref) + c2 (k - ref)^2, a magnification ratio per step that
    # changes linearly along the stack
    c1, c2 = 0.002, 0.0001
    logs = {b: c1 * (b - a) + c2 * ((b - ref) ** 2 - (a - ref) ** 2) for b, (a, _) in pairs.items()}
    pairs2 = {b: (a, np.array([[np.exp(logs[b]), 0, 0.0], [0, np.exp(logs[b]), 0.0]])) for b, (a, _) in pairs.items()}
    noisy = pairs2[7][1].copy()
    noisy[:, :2] *= np.exp(5e-4)
    pairs2[7] = (6, noisy)
    fixed2 = al._fit_steps(pairs2, var, ref, 2, centre, "similarity", [])
    for b in pairs2:
        np.testing.assert_allclose(np.log(np.sqrt(np.linalg.det(fixed2[b][1][:, :2]))), logs[b], atol=1e-7)


def test_to_json_is_serialisable_and_faithful(bumps_aligned):
    a = bumps_aligned
    d = json.loads(json.dumps(a.to_json()))
    assert d["reference"] == a.reference and d["model"] == "similarity"
    np.testing.assert_allclose(np.array(d["matrices"]), a.matrices)
    np.testing.assert_allclose(d["scale"], a.scale)
    np.testing.assert_allclose(np.array(d["shift_px"]), a.shift)
    assert d["coverage_fraction"] == pytest.approx(a.coverage.mean())
    assert len(d["pairs"]) == a.n_slices - 1 and all(p["method"] == "lk" for p in d["pairs"])
    ident = Alignment.identity(5, (10, 12))
    assert ident.coverage.all() and ident.reference == 2 and np.allclose(ident.matrices, np.eye(2, 3))


# ----------------------------------------------------------------------------------------------
# depth after alignment


def _rmse(d, h, mask):
    e = (np.asarray(d, np.float64) - h)[mask]
    return float(np.sqrt(np.mean(e * e)))


def test_depth_rmse_of_aligned_stack_within_10_percent_of_undrifted(bumps, bumps_aligned):
    from hdrsff.focus import focus_volume
    from hdrsff.focus.depth import estimate_depth

    drifted, still, _, height, z = bumps
    a = bumps_aligned
    mask = a.coverage.copy()
    mask[:6], mask[-6:], mask[:, :6], mask[:, -6:] = False, False, False, False
    ref_rmse = _rmse(estimate_depth(focus_volume(still, "SML", 9), z).depth, height, mask)
    aligned = _rmse(estimate_depth(focus_volume(apply_alignment(drifted, a), "SML", 9), z).depth, height, mask)
    unaligned = _rmse(estimate_depth(focus_volume(drifted, "SML", 9), z).depth, height, mask)
    assert aligned <= 1.10 * ref_rmse
    assert unaligned > 2 * ref_rmse  # the drift does matter


# ----------------------------------------------------------------------------------------------
# real data: a PCB focal stack whose magnification changes with focus


def _load_pcb(factor):
    from hdrsff.io import to_float

    def read(p):
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            pytest.skip(f"cannot read {p}")
        img = cv2.resize(img, (img.shape[1] // factor, img.shape[0] // factor), interpolation=cv2.INTER_AREA)
        return to_float(img[..., ::-1])

    frames = sorted(PCB.glob("pcb_0*.jpg"))
    return np.stack([read(p) for p in frames]), read(PCB / "expected.jpg")


def pcb_fusions(factor=4):
    """Colour AIFs (unaligned, aligned), expected.jpg, the alignment, SSIM (grey) of both fusions."""
    from skimage.metrics import structural_similarity

    from hdrsff.focus import focus_volume
    from hdrsff.focus.depth import estimate_depth
    from hdrsff.fusion import all_in_focus
    from hdrsff.io import to_gray

    rgb, expected = _load_pcb(factor)
    grey = np.stack([to_gray(x) for x in rgb])

    def fuse(images):
        g = np.stack([to_gray(x) for x in images])
        vol = focus_volume(g, "SML", 9)
        return all_in_focus(images, vol, estimate_depth(vol, None))

    a = estimate_alignment(grey)
    unaligned = fuse(rgb)
    aligned = fuse(apply_alignment(rgb, a, gain=True))
    exp = to_gray(expected)
    s_u = structural_similarity(to_gray(unaligned), exp, data_range=1.0)
    s_a = structural_similarity(to_gray(aligned), exp, data_range=1.0)
    return unaligned, aligned, expected, a, s_u, s_a


def test_pcb_all_in_focus_aligned_beats_unaligned():
    if not (PCB / "expected.jpg").is_file():
        pytest.skip(f"pcb_focus_stack not found at {PCB}")
    _, _, _, a, s_u, s_a = pcb_fusions(4)
    assert all(p["method"] == "lk" for p in a.pairs)
    # the magnification changes monotonically with focus (about 0.5-1 % per frame)
    assert np.all(np.diff(a.scale) < 0) and a.scale[0] > 1.01 and a.scale[-1] < 0.99
    assert s_a > s_u + 0.1
    assert s_a > 0.75


def write_pcb_figure(path=FIGURE, factor=2):
    """Crops at pixel scale: unaligned fusion, aligned fusion, focus-stack's expected.jpg."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    u, a, e, alignment, s_u, s_a = pcb_fusions(factor)
    h, w = e.shape[:2]
    crops = [(0.10, 0.02, 0.20, 0.24), (0.40, 0.33, 0.20, 0.24)]  # (y0, x0, height, width) as fractions
    fig, axes = plt.subplots(len(crops), 3, figsize=(10, 5.6), dpi=90)
    for r, (y0, x0, ch, cw) in enumerate(crops):
        ys = slice(int(y0 * h), int((y0 + ch) * h))
        xs = slice(int(x0 * w), int((x0 + cw) * w))
        for c, (img, name) in enumerate([(u, "unaligned fusion"), (a, "aligned fusion (similarity)"),
                                          (e, "focus-stack expected.jpg")]):
            ax = axes[r, c]
            ax.imshow(np.clip(img[ys, xs], 0, 1), interpolation="nearest")
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ssim = "" if c == 2 else f"  (SSIM {(s_u, s_a)[c]:.3f})"
                ax.set_title(name + ssim, fontsize=9)
    fig.suptitle(f"pcb_focus_stack at 1/{factor} size, crops at pixel scale; fitted magnification "
                 f"{alignment.scale[0]:.4f} (first frame) .. {alignment.scale[-1]:.4f} (last)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return s_u, s_a


if __name__ == "__main__":  # python tests/test_align.py : figures of the report
    warnings.simplefilter("default")
    for f in (4, 2):
        *_, a, s_u, s_a = pcb_fusions(f)
        print(f"pcb 1/{f}: SSIM vs expected.jpg  unaligned {s_u:.4f}  aligned {s_a:.4f}; "
              f"scale {np.round(a.scale, 5).tolist()}")
    write_pcb_figure()
    print(f"wrote {FIGURE} ({FIGURE.stat().st_size / 1024:.0f} kB)")
    sys.exit(0)


def test_phase_shift_is_on_a_fixed_grid_and_accurate():
    """The phase-correlation shift that starts the Gauss-Newton fit is rounded to
    ``_PHASE_QUANTUM`` px (its last bits varied from process to process; the rounding makes
    the registration, and the stream's outputs, the same bytes run to run) and still measures a
    known translation to 0.15 px (its 5 x 5 centroid's precision)."""
    rng = np.random.default_rng(4)
    tex = cv2.GaussianBlur(rng.random((260, 330)).astype(np.float32), (0, 0), 1.5)
    a = tex[20:212, 30:286]
    for dx, dy in ((3.0, -2.0), (-7.25, 4.5), (0.4, 0.0)):
        m = np.float32([[1, 0, dx], [0, 1, dy]])
        b = cv2.warpAffine(tex, m, (330, 260), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)[20:212, 30:286]
        d, resp = al._phase_shift(a, b)
        q = al._PHASE_QUANTUM
        assert np.all(d / q == np.round(d / q)) and resp / q == round(resp / q)
        # b(x) = a(x + (dx, dy)), so moving(x + d) ~ template(x) for d = -(dx, dy)
        np.testing.assert_allclose(d, [-dx, -dy], atol=0.15)
