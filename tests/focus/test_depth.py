"""Depth estimation: peak interpolation (gauss3P and its generalisation), reliability, fill.

Checks exact recovery of Gaussian parameters (uniform and non-uniform z), Nayar's closed form
by hand, the parabola fallback, the clamp at the stack ends, the behaviour of Pertuz's R on
clean / noisy / flat curves (and a hand-computed value), the density and edge-awareness of the
fill, and the accuracy and spike rate of the whole chain on synthetic stacks (``_synth``).
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from _synth import modified_laplacian_volume, synth_stack
from hdrsff.focus import depth as D
from hdrsff.focus.depth import (
    DepthResult,
    estimate_depth,
    fill_unreliable,
    index_to_z,
    interpolate_peak,
    reliability,
    z_to_index,
)


def gaussian_volume(x, amp, mu, sig):
    """F[p, i, j] = amp exp(-(x_p - mu)^2 / (2 sig^2)) with per-pixel parameters (float64 -> float32)."""
    x = np.asarray(x, np.float64)[:, None, None]
    return (amp * np.exp(-((x - mu) ** 2) / (2 * sig ** 2))).astype(np.float32)


def spike_fraction(depth_slices):
    """Fraction of pixels more than 2 slices from their 5 x 5 median."""
    d = np.ascontiguousarray(depth_slices, np.float32)
    return float(np.mean(np.abs(d - cv2.medianBlur(d, 5)) > 2))


@pytest.fixture(scope="module")
def params():
    rng = np.random.default_rng(1)
    shape = (12, 10)
    amp = rng.uniform(0.5, 3.0, shape)
    mu = rng.uniform(3.0, 11.0, shape)
    sig = rng.uniform(0.8, 3.0, shape)
    return amp, mu, sig


# ------------------------------------------------------------------------------------------
# peak interpolation


@pytest.mark.parametrize("support,step", [(1, 1), (1, 2), (3, 1), ("auto", 1)])
def test_gauss_recovers_parameters_uniform(params, support, step):
    amp, mu, sig = params
    p = 15
    vol = gaussian_volume(np.arange(p), amp, mu, sig)
    idx = vol.argmax(0)
    sub, s, a = interpolate_peak(vol, idx, "gauss", support=support, step=step)
    np.testing.assert_allclose(sub, mu, atol=2e-4)
    np.testing.assert_allclose(s, sig, rtol=2e-4)
    np.testing.assert_allclose(a, amp, rtol=2e-4)


def test_gauss_recovers_parameters_nonuniform_z(params):
    amp, mu_i, sig = params
    rng = np.random.default_rng(7)
    z = np.concatenate([[0.0], np.cumsum(rng.uniform(0.6, 1.8, 14))])  # micrometres, uneven steps
    mu_z = np.interp(mu_i, np.arange(15), z)
    sig_z = sig * 1.1
    vol = gaussian_volume(z, amp, mu_z, sig_z)
    idx = vol.argmax(0)
    for support in (1, 2, "auto"):
        sub, s, a = interpolate_peak(vol, idx, "gauss", z=z, support=support)
        np.testing.assert_allclose(index_to_z(sub, z), mu_z, atol=1e-3)
        np.testing.assert_allclose(a, amp, rtol=1e-3)
    # sigma in z units, exactly, from the three-point core on the true positions
    pos, dzm = D._positions(15, z)
    m, var, am, ok = D._three_point(vol, idx, pos, 1, True)
    assert ok.all()
    np.testing.assert_allclose(np.sqrt(var), sig_z, rtol=1e-3)
    m, var, am, ok = D._weighted_ls(vol, idx, pos, dzm, np.full(idx.shape, 2, np.int32), True)
    np.testing.assert_allclose(np.sqrt(var), sig_z, rtol=1e-3)


def test_three_point_matches_nayar_closed_form():
    # Nayar: d = d0 + (h/2) (y- - y+) / (y- - 2 y0 + y+), sigma^2 = -h^2 / (y- - 2 y0 + y+), y = ln F
    f = np.array([0.2, 0.9, 1.0, 0.55, 0.1], np.float32)
    vol = np.tile(f[:, None, None], (1, 2, 2))
    for step in (1, 2):
        ym, y0, yp = np.log(f[2 - step]), np.log(f[2]), np.log(f[2 + step])
        den = ym - 2 * y0 + yp
        d_hand = 2 + step / 2 * (ym - yp) / den
        s_hand = np.sqrt(-(step ** 2) / den)
        sub, s, a = interpolate_peak(vol, np.full((2, 2), 2), "gauss", support=1, step=step)
        np.testing.assert_allclose(sub, d_hand, rtol=1e-5)
        np.testing.assert_allclose(s, s_hand, rtol=1e-5)


def test_parabola_fallback_where_gaussian_undefined():
    # F = 0 at the left neighbour: ln F undefined -> parabola on F through (1, 0), (2, 1), (3, 0.5)
    f = np.array([0.0, 0.0, 1.0, 0.5, 0.0], np.float32)
    vol = np.tile(f[:, None, None], (1, 3, 3))
    idx = np.full((3, 3), 2)
    hand = 2 + 0.5 * (0.0 - 0.5) / (0.0 - 2 * 1.0 + 0.5)  # Nayar's vertex on F
    for support in (1, "auto"):
        sub, s, a = interpolate_peak(vol, idx, "gauss", support=support)
        np.testing.assert_allclose(sub, hand, rtol=1e-6)
        # peak value of that parabola: y0 - b^2/(4c) with b = (yp - ym)/2, c = (ym - 2 y0 + yp)/2
        b, c = (0.5 - 0.0) / 2, (0.0 - 2 + 0.5) / 2
        np.testing.assert_allclose(a, 1.0 - b * b / (4 * c), rtol=1e-6)
        assert np.isfinite(s).all() and (s > 0).all()
    sub_p, _, _ = interpolate_peak(vol, idx, "parabola", support=1)
    np.testing.assert_allclose(sub_p, hand, rtol=1e-6)


def test_no_fit_on_flat_curve_falls_back_to_argmax():
    vol = np.ones((9, 4, 4), np.float32)
    idx = np.full((4, 4), 3)
    sub, s, a = interpolate_peak(vol, idx)
    np.testing.assert_array_equal(sub, 3.0)
    assert (a == 0).all() and np.isfinite(s).all()
    assert (reliability(vol, sub, s, a) == 0).all()


def test_clamped_at_stack_ends_and_clipped():
    p = 12
    x = np.arange(p)
    mu = np.array([[0.4, -0.6], [11.3, 12.8]])  # peaks near / beyond both ends
    vol = gaussian_volume(x, 1.0, mu, 1.5)
    idx = vol.argmax(0)
    assert set(idx.ravel()) <= {0, p - 1}
    sub, s, a = interpolate_peak(vol, idx, support=1)
    np.testing.assert_allclose(sub, np.clip(mu, 0, p - 1), atol=1e-4)
    np.testing.assert_allclose(s, 1.5, rtol=1e-3)  # exact fit from the clamped triplet


def test_interpolation_none_and_bad_arguments():
    vol = gaussian_volume(np.arange(9), 1.0, np.full((3, 3), 4.3), 1.2)
    idx = vol.argmax(0)
    sub, s, a = interpolate_peak(vol, idx, "none")
    np.testing.assert_array_equal(sub, idx)
    np.testing.assert_allclose(s, 1.2, rtol=1e-3)  # width still available for R and fusion
    with pytest.raises(ValueError):
        interpolate_peak(vol, idx, "cubic")
    with pytest.raises(ValueError):
        interpolate_peak(vol, idx[:2])
    with pytest.raises(ValueError):
        estimate_depth(vol, np.arange(8))
    with pytest.raises(ValueError):
        estimate_depth(vol, np.arange(9)[::-1])


def test_index_z_mapping_roundtrip():
    z = np.array([-3.0, -2.5, -1.0, 0.0, 4.0])
    i = np.linspace(0, 4, 41, dtype=np.float32)
    d = index_to_z(i, z)
    np.testing.assert_allclose(d, np.interp(i, np.arange(5), z), atol=1e-6)
    np.testing.assert_allclose(z_to_index(d, z), i, atol=1e-5)


# ------------------------------------------------------------------------------------------
# reliability


def _curves(kind, rng, p=21, n=400):
    x = np.arange(p)[:, None]
    mu = rng.uniform(6, 14, n)
    sg = rng.uniform(1.2, 2.5, n)
    g = np.exp(-((x - mu) ** 2) / (2 * sg ** 2))
    if kind == "clean":
        v = g
    elif kind == "noisy_peak":
        v = g + 0.02 * rng.standard_normal(g.shape)
    elif kind == "flat":
        v = 1 + 0.02 * rng.standard_normal(g.shape)
    else:  # pure noise
        v = np.abs(rng.standard_normal(g.shape))
    return np.clip(v, 1e-6, None).astype(np.float32).reshape(p, 20, 20)


def _r_of(vol, window=1):
    sub, s, a = interpolate_peak(vol, vol.argmax(0))
    return reliability(vol, sub, s, a, window=window)


def test_reliability_orders_clean_noisy_flat():
    rng = np.random.default_rng(3)
    r_clean = _r_of(_curves("clean", rng))
    r_noisy = _r_of(_curves("noisy_peak", rng))
    r_flat = _r_of(_curves("flat", rng))
    r_noise = _r_of(_curves("noise", rng))
    assert np.median(r_clean) > 100  # a perfect Gaussian: only float32 rounding error
    assert np.percentile(r_noisy, 5) > 20  # Pertuz's 20 dB: a clean peak with 2 % noise passes
    assert np.percentile(r_flat, 95) < 10
    assert np.median(r_noise) < 15
    assert np.median(r_noisy) > np.median(r_noise) + 15
    assert (r_flat >= 0).all() and (r_noise >= 0).all()


def test_reliability_hand_value_and_replicate_border():
    p = 11
    x = np.arange(p)
    vol = gaussian_volume(x, 2.0, np.full((6, 6), 5.0), 1.5)
    sub, s, a = interpolate_peak(vol, vol.argmax(0), support=1)
    vol2 = vol.copy()
    delta = 0.01
    vol2[9] += delta  # far from the three fitted samples: the fit is unchanged
    r = reliability(vol2, sub, s, a, window=1)
    np.testing.assert_allclose(r, -20 * np.log10(delta / (p * 2.0)), atol=0.05)
    # with a box window on a uniform field, replicate padding gives the same R at corners and centre
    r9 = reliability(vol2, sub, s, a, window=9)
    np.testing.assert_allclose(r9, r9[3, 3], atol=1e-3)


# ------------------------------------------------------------------------------------------
# fill


def test_fill_dense_no_nan_with_large_holes():
    rng = np.random.default_rng(0)
    h, w = 80, 90
    yy, xx = np.mgrid[0:h, 0:w]
    depth = (0.05 * xx + 0.02 * yy).astype(np.float32)
    reliable = rng.random((h, w)) > 0.6
    reliable[10:70, 20:80] = False  # a hole covering more than half of the image
    d_in = np.where(reliable, depth, np.nan).astype(np.float32)
    for guide in (None, rng.random((h, w)).astype(np.float32)):
        out = fill_unreliable(d_in, reliable, guide)
        assert out.dtype == np.float32 and np.isfinite(out).all()
        np.testing.assert_array_equal(out[reliable], depth[reliable])  # data kept
        assert out.min() >= depth.min() - 1e-4 and out.max() <= depth.max() + 1e-4  # convex combinations
    out = fill_unreliable(d_in, reliable)
    assert np.abs(out - depth).max() < 1.5  # smooth plane: interpolated, not garbage
    # a single reliable pixel fills everything; none at all still returns a dense map
    one = np.zeros((h, w), bool)
    one[5, 5] = True
    np.testing.assert_allclose(fill_unreliable(depth, one), depth[5, 5], rtol=1e-6)
    assert np.isfinite(fill_unreliable(d_in, np.zeros((h, w), bool))).all()


@pytest.mark.parametrize("edge", [48, 45, 37])  # on and off the 2^k grid of the pyramid
def test_fill_respects_guide_edge(edge):
    h, w = 64, 96
    xx = np.mgrid[0:h, 0:w][1]
    left = xx < edge
    depth = np.where(left, 10.0, 20.0).astype(np.float32)
    guide = np.where(left, 0.2, 0.8).astype(np.float32)
    guide = guide + np.random.default_rng(1).normal(0, 0.01, guide.shape).astype(np.float32)
    reliable = np.ones((h, w), bool)
    reliable[:, 28:75] = False  # an unreliable band across the edge
    d_in = np.where(reliable, depth, np.nan)
    guided = fill_unreliable(d_in, reliable, guide)
    plain = fill_unreliable(d_in, reliable)
    band = ~reliable
    err_g = np.abs(guided - depth)[band]
    err_p = np.abs(plain - depth)[band]
    assert err_g.max() < 0.5  # every pixel takes its depth from its own side of the edge
    assert err_p.max() > 3  # without the guide, depth bleeds across
    assert err_g.mean() < 0.02 * err_p.mean()
    # a textured guide (texture half as strong as the edge) still keeps most of the edge
    tex = 0.3 * np.random.default_rng(2).random((h, w)).astype(np.float32)
    err_t = np.abs(fill_unreliable(d_in, reliable, guide + tex) - depth)[band]
    assert err_t.mean() < 0.15 * err_p.mean()
    assert np.median(err_t) < 0.5  # 5 % of the step


def test_fill_median_option():
    d = np.zeros((20, 20), np.float32)
    d[10, 10] = 50.0  # an isolated reliable spike
    out = fill_unreliable(d, np.ones_like(d, bool), median=3)
    assert out[10, 10] == 0.0


# ------------------------------------------------------------------------------------------
# the whole chain on synthetic stacks


def test_estimate_depth_accuracy_and_fields():
    s = synth_stack((96, 96), 15, surface="cone", blur=1.0, noise=0.005, quantize=True, seed=2)
    vol = modified_laplacian_volume(s.stack)
    r = estimate_depth(vol, s.z)
    assert isinstance(r, DepthResult)
    for name, dt in [("depth", np.float32), ("index", np.int32), ("subslice", np.float32),
                     ("reliability", np.float32), ("reliable", np.bool_), ("peak", np.float32),
                     ("sigma", np.float32)]:
        arr = getattr(r, name)
        assert arr.shape == (96, 96) and arr.dtype == dt, name
    assert np.isfinite(r.depth).all() and np.isfinite(r.sigma).all() and (r.reliability >= 0).all()
    c = 9
    gt = s.height[c:-c, c:-c]
    rmse = float(np.sqrt(np.mean((r.depth[c:-c, c:-c] - gt) ** 2)))
    rmse_argmax = float(np.sqrt(np.mean((s.z[r.index][c:-c, c:-c] - gt) ** 2)))
    assert rmse < 0.12  # slices of 1 um
    assert rmse < 0.4 * rmse_argmax  # sub-slice interpolation beats the argmax (~0.29)
    assert r.reliable.mean() > 0.9
    np.testing.assert_allclose(r.peak, vol.max(0))


def test_estimate_depth_nonuniform_z():
    rng = np.random.default_rng(5)
    z = 10.0 + np.concatenate([[0.0], np.cumsum(rng.uniform(0.7, 1.4, 15))])
    s = synth_stack((96, 96), z=z, surface="plane", blur=1.0, noise=0.003, quantize=True, seed=4)
    vol = modified_laplacian_volume(s.stack)
    r = estimate_depth(vol, z)
    c = 9
    err = r.depth[c:-c, c:-c] - s.height[c:-c, c:-c]
    assert float(np.sqrt(np.mean(err ** 2))) < 0.12  # micrometres, mean step ~1 um
    assert abs(float(np.mean(err))) < 0.03  # no bias from the uneven spacing
    np.testing.assert_allclose(r.filled_index(), z_to_index(r.depth, z), rtol=1e-5)


def test_textureless_and_saturated_patches_no_spikes():
    tl = [(8, 8, 44, 44)]
    sat = [(64, 56, 104, 112)]
    for noise in (0.0, 0.02):
        s = synth_stack((120, 120), 15, surface="sphere", blur=1.0, noise=noise, quantize=True, seed=5,
                        textureless=tl, saturated=sat)
        vol = modified_laplacian_volume(s.stack)
        r = estimate_depth(vol, s.z)
        raw_spikes = spike_fraction(r.subslice)
        final_spikes = spike_fraction(r.filled_index())
        assert final_spikes <= 0.03
        assert final_spikes < raw_spikes  # the fill removed the spikes of the raw map
        # the deep interior of the textureless patch is flagged unreliable
        assert r.reliable[16:36, 16:36].mean() < 0.05
        near = cv2.dilate((s.textureless | s.saturated).astype(np.uint8), np.ones((19, 19), np.uint8)) > 0
        good = ~near  # away from the patches by more than the 9 x 9 focus window
        good[:9] = good[-9:] = False
        good[:, :9] = good[:, -9:] = False
        assert r.reliable[good].mean() > 0.95
        err = np.abs(r.depth - s.height)
        assert float(np.sqrt(np.mean(err[good] ** 2))) < (0.1 if noise == 0 else 0.25)
        assert float(np.sqrt(np.mean(err[s.textureless] ** 2))) < 1.5  # filled, not garbage (raw: ~3)


def test_fixed_threshold_and_no_fill():
    s = synth_stack((64, 64), 11, surface="plane", blur=1.0, seed=6, textureless=[(10, 10, 40, 40)])
    vol = modified_laplacian_volume(s.stack)
    r = estimate_depth(vol, s.z, threshold_db=20.0, fill=False)
    assert r.threshold_db == 20.0
    np.testing.assert_array_equal(r.reliable, r.reliable & (r.reliability >= 20.0))
    np.testing.assert_allclose(r.depth, index_to_z(r.subslice, s.z))


# ------------------------------------------------------------------------------------------
# the halo gate and the contrast-unit peak floor


def _halo_scene(seed: int = 3):
    """A bright textured region (radiance x 1000) at slice 9 beside a dark one at slice 0, imaged with
    the gather blur of ``_synth`` (every pixel blurred by its own distance to focus), log-encoded as
    the HDR focus images are, plus noise.  Returns (images, z, true slice, bright mask)."""
    from _synth import blur_ladder, make_texture, space_variant_blur

    h, w, p = 96, 128, 12
    z = np.arange(p, dtype=np.float32)
    bright = np.zeros((h, w), bool)
    bright[:, :40] = True
    height = np.where(bright, np.float32(9), np.float32(0)).astype(np.float32)
    radiance = make_texture((h, w), 1.0, seed=seed) * np.where(bright, 1000.0, 1.0).astype(np.float32)
    blur, step = 1.2, 0.25
    ladder = blur_ladder(radiance, blur * p + 1, step)
    stack = np.stack([space_variant_blur(ladder, np.minimum(0.5 + blur * np.abs(height - zp), blur * p), step)
                      for zp in z])
    images = (np.log10(np.maximum(stack, 1e-3)) / 3.5).astype(np.float32)
    images += np.random.default_rng(seed).normal(0, 0.002, images.shape).astype(np.float32)
    return images, z, height, bright


@pytest.mark.parametrize("operator", ["TENG", "HISR"])
def test_halo_gate_rejects_the_defocused_neighbours_edge_and_keeps_genuine_peaks(operator):
    images, z, height, bright = _halo_scene()
    vol = D.edge_aware_volume(images, operator, 9)
    guide = images[len(z) // 2]
    plain = estimate_depth(vol, z, window=9, guide=guide)
    gated = estimate_depth(vol, z, window=9, guide=guide, images=images)
    col = np.arange(images.shape[2])[None, :]
    band = ~bright & (col >= 40) & (col < 70)  # the dark side within 30 px of the bright edge
    far = ~bright & (col >= 90)
    wrong = lambda r: r.reliable & (np.abs(r.subslice - height) > 1)  # noqa: E731
    # the effect: without the gate a third of the band has confident peaks at the neighbour's side
    assert wrong(plain)[band].mean() > 0.2
    # with it, (almost) no reliable pixel of the band is wrong, and the fill is more accurate
    assert wrong(gated)[band].mean() < 0.01
    rmse = lambda r: float(np.sqrt(np.mean((r.depth - height) ** 2)))  # noqa: E731
    assert rmse(gated) < 0.75 * rmse(plain)
    # genuine peaks are kept: away from the edge, and on the bright side itself
    for region in (far, bright):
        kept = (gated.reliable & plain.reliable)[region].sum() / max(plain.reliable[region].sum(), 1)
        assert kept > 0.97
    assert np.abs(gated.subslice - height)[far & gated.reliable].max() <= 1


def test_halo_is_invariant_to_gain_and_offset_and_silent_on_a_flat_scene():
    images, z, height, bright = _halo_scene()
    idx = np.argmax(D.edge_aware_volume(images, "TENG", 9), axis=0)
    h0 = D.halo(images, idx, 9)
    np.testing.assert_array_equal(h0, D.halo(3.0 * images + 0.5, idx, 9))
    assert h0[~bright].mean() > 0.2
    # one textured surface, the same everywhere: the window means do not move beyond the noise
    from _synth import synth_stack

    s = synth_stack((64, 64), 11, surface="plane", blur=1.0, seed=2, noise=0.005)
    idx = np.argmax(modified_laplacian_volume(s.stack), axis=0)
    assert D.halo(s.stack, idx, 9).mean() < 0.02


def test_halo_of_unregistered_slices_from_their_own_grids():
    """``to_ref``: the window statistics are taken on each slice's own grid and resampled onto the
    output grid.  Slices displaced by whole pixels (the statistics then move exactly) give the same
    test as the registered slices, away from the borders the shift wraps."""
    images, z, height, bright = _halo_scene()
    idx = np.argmax(D.edge_aware_volume(images, "TENG", 9), axis=0)
    shifts = [(int(k % 3) - 1, int(k % 5) - 2) for k in range(len(z))]
    native = np.stack([np.roll(images[k], s, axis=(0, 1)) for k, s in enumerate(shifts)])

    def to_ref(k, m):
        return np.roll(m, (-shifts[k][0], -shifts[k][1]), axis=(0, 1))

    ref = D.halo(images, idx, 9)
    got = D.halo(native, idx, 9, to_ref=to_ref)
    inner = (slice(12, -12), slice(12, -12))
    np.testing.assert_array_equal(got[inner], ref[inner])
    assert ref[inner].mean() > 0.05  # the test does mark pixels here


def test_halo_state_folded_as_slices_arrive_equals_the_batch_test():
    """The streaming reconstruction folds the halo test slice by slice with the masks of its running
    maximum (``StreamingDepth.push``): the same test as on the whole stack."""
    from hdrsff.stream import StreamingDepth

    images, z, height, bright = _halo_scene()
    vol = D.edge_aware_volume(images, "TENG", 9)
    state, hs = StreamingDepth(), D.HaloState(9)
    for k in range(len(z)):
        moved = state.push(vol[k], float(z[k]))
        hs.fold(*hs.statistics(images[k]), moved)
    np.testing.assert_array_equal(state.index, np.argmax(vol, axis=0))
    ref = D.halo(images, np.argmax(vol, axis=0), 9)
    np.testing.assert_array_equal(hs.result(), ref)
    assert ref[~bright].mean() > 0.2


def test_fill_soft_pixels_decide_only_holes_no_reliable_pixel_reaches():
    """``soft`` pixels (weak estimates) enter the push-pull with a small confidence: in a hole with
    only soft pixels the fill follows them; where reliable pixels are dense they are outvoted."""
    h, w = 64, 96
    rel = np.zeros((h, w), bool)
    rel[:, :32] = True  # reliable at depth 5 on the left third
    depth = np.full((h, w), 5.0, np.float32)
    soft = np.zeros((h, w), bool)
    soft[::4, 40::4] = True  # sparse weak estimates at depth 0 in the rest
    depth[soft] = 0.0
    soft[10, 10] = True  # a soft pixel inside the reliable area is ignored
    plain = fill_unreliable(depth, rel)
    got = fill_unreliable(depth, rel, soft=soft, soft_weight=0.1)
    assert np.abs(plain[:, 60:] - 5).max() < 1e-4  # without them the hole takes the left's depth
    assert np.abs(got[:, 60:]).max() < 0.05  # with them, their depth
    np.testing.assert_array_equal(got[rel], depth[rel])  # reliable pixels are kept exactly
    # among reliable pixels a soft one hardly moves its neighbourhood
    rel2 = np.ones((h, w), bool)
    rel2[::2, ::2] = False
    soft2 = np.zeros((h, w), bool)
    soft2[30, 30] = True
    d2 = np.where(soft2, np.float32(0), np.float32(5))
    got2 = fill_unreliable(d2, rel2, soft=soft2, soft_weight=0.1)
    assert got2[30, 30] > 4.0 and np.abs(got2[~soft2] - 5).max() < 0.05


@pytest.fixture(scope="module")
def chip_small():
    """The simulated chip (black mould beside copper fingers and a die 3 decades brighter) at
    256 x 192, HDR focus images of the default tone mapper, as the experiments make them."""
    import tempfile

    from hdrsff import experiments as ex
    from hdrsff.pipeline import load_focus_stack

    with tempfile.TemporaryDirectory() as td:
        t = ex.acquire("chip", 0, ex.Settings(width=256, height=192), td)
        grey = load_focus_stack(t.hdr_stack).grey
    return grey, t


@pytest.mark.parametrize("operator", ["GRA3", "HISR", "SFIL"])
def test_halo_repick_finds_the_mould_under_the_fingers_halo(chip_small, operator):
    """On the mould between the copper fingers the halo of the fingers dominates the whole focus
    curve of GRA3, HISR and SFIL; the gate rejects those peaks and the fill would take the fingers'
    depth.  The re-pick finds the mould's own weaker peak: nearly every re-picked pixel is within a
    slice of the truth, and the depth RMSE falls by more than a quarter."""
    from hdrsff.pipeline import focus_volume_of

    grey, t = chip_small
    vol = focus_volume_of(grey, operator, 9)
    kw = dict(window=9, guide=grey[t.hdr_stack.reference_index], images=grey, degree=D.operator_degree(operator))
    off = estimate_depth(vol, t.z_um, repick_drift=None, **kw)
    on = estimate_depth(vol, t.z_um, repick_drift=D.REPICK_DRIFT, **kw)
    assert off.repicked is None and on.repicked is not None
    np.testing.assert_array_equal(on.reliable, off.reliable)  # the re-picked are not called reliable
    rp = on.repicked
    assert rp.mean() > 0.03
    truth = z_to_index(t.truth, on.z)
    assert (np.abs(on.subslice - truth)[rp] <= 1).mean() > 0.95
    rmse = lambda r: float(np.sqrt(np.mean((r.depth - t.truth) ** 2)))  # noqa: E731
    assert rmse(on) < 0.75 * rmse(off)


@pytest.mark.parametrize("operator,uniform", [("GRA3", True), ("HISR", False), ("SML", True)])
def test_halo_repick_test_equals_a_second_full_pass(chip_small, operator, uniform, monkeypatch):
    """``estimate_depth`` re-tests the re-picked peaks on the pixels that differ from its first pass
    only; the reference is the plain definition: a whole second pass of the tests (``_finish``
    without the halo gate) over the volume with the halo slices of the re-picked curves lowered.
    (The offsets' equalisation, :mod:`hdrsff.focus.peak`, maps the final offsets of a pass as a whole,
    so it is off here: the passes are compared before it.)"""
    import hdrsff.focus.peak as PK
    from hdrsff.pipeline import focus_volume_of

    monkeypatch.setattr(PK, "EQUALISE", False)

    grey, t = chip_small
    vol = focus_volume_of(grey, operator, 9)
    z = np.asarray(t.z_um, np.float64)
    if not uniform:
        z = z + 0.15 * np.sin(np.arange(z.size)) * (z[1] - z[0])
    deg = D.operator_degree(operator)
    got = estimate_depth(vol, z, window=9, images=grey, degree=deg, fill=False, repick_drift=D.REPICK_DRIFT)
    first = estimate_depth(vol, z, window=9, images=grey, degree=deg, fill=False, repick_drift=None)
    state = D._halo_state(grey, first.index, 9, D.HALO_DRIFT, D.HALO_CONTRAST, D.HALO_MARGIN, None)
    cand = state.result() & (state.position() > D.REPICK_DRIFT)
    pick, found, halo_p, low = D.halo_repick(vol, grey, state, cand)
    curves = np.where(halo_p & found[None], low[None], vol).astype(np.float32)
    second = D._finish(curves, z, pick, interpolation="gauss", window=9, median=0, threshold_db=None, fill=False,
                       guide=None, support="auto", step=1, degree=deg)
    want = found & second.reliable
    assert want.sum() > 20
    np.testing.assert_array_equal(got.repicked, want)
    np.testing.assert_array_equal(got.subslice, np.where(want, second.subslice, first.subslice))
    np.testing.assert_array_equal(got.reliable, first.reliable)


def test_ramp_response_separates_derivative_from_laplacian_operators():
    """A smooth ramp has a constant gradient and no second derivative: first-derivative operators
    see it as texture of its contrast, Laplacians and variances of a derivative do not."""
    ramp_blind = ["SML", "LAPM", "LAPD", "LAP3", "LAPE", "LAPV", "TENV", "WAVV"]
    ramp_seeing = ["TENG", "GDER", "GRAE", "GRAS", "HISR", "SFIL", "GRA3", "BREN", "SFRQ", "GLVA"]
    for name in ramp_blind:
        assert D.operator_ramp_response(name) < 0.01, name
        assert D.repick_drift_for(name) is None
    for name in ramp_seeing:
        assert D.operator_ramp_response(name) > 0.6, name
        assert D.repick_drift_for(name) == D.REPICK_DRIFT and D.repick_drift_for(name, hdr=False) is None


def test_operator_degree_is_the_homogeneity_of_the_operator():
    from hdrsff.focus import focus_volume

    expected = {"SML": 1, "LAPD": 1, "HISR": 1, "SFIL": 1, "GRA3": 1, "TENG": 2, "GLVA": 2, "LAPE": 2, "TENV": 4,
                "HELM": 0}
    rng = np.random.default_rng(7)
    img = (0.2 + 0.2 * rng.random((3, 40, 40))).astype(np.float32)
    for name, k in expected.items():
        assert D.operator_degree(name) == k
        f1 = focus_volume(img, name, 5)[1, 6:-6, 6:-6]
        f3 = focus_volume(1.5 * img, name, 5)[1, 6:-6, 6:-6]
        np.testing.assert_allclose(f3, f1 * np.float32(1.5 ** k), rtol=2e-3, atol=1e-12)


def test_peak_floor_is_in_units_of_image_contrast():
    # focus curves of a contrast map C: one area 20 dB of contrast below the rest
    rng = np.random.default_rng(4)
    h, w, p = 40, 40, 13
    contrast = np.where(np.arange(w)[None, :] < 20, 1.0, 0.1).repeat(h, 0)
    mu = rng.uniform(4, 8, (h, w))
    x = np.arange(p)[:, None, None]
    curve = (contrast * (0.05 + np.exp(-((x - mu) ** 2) / (2 * 1.5 ** 2)))).astype(np.float32)
    kw = dict(fill=False, threshold_db=0.0, end_prominence=None, bimodal_ratio=None)
    for k in (1, 2, 4):
        vol = curve ** np.float32(k)  # an operator of degree k
        r = estimate_depth(vol, None, degree=k, **kw)
        assert r.reliable[:, 20:].mean() > 0.99  # 20 dB below: above the 30 dB floor, whatever k
        old = estimate_depth(vol, None, degree=1, **kw)  # the floor on the focus value: 20 k dB below
        assert old.reliable[:, 20:].mean() == (1.0 if k == 1 else 0.0)
    # 40 dB of contrast below: under the floor for every k
    curve2 = np.where(np.arange(w)[None, None, :] < 20, curve, curve * np.float32(0.1))
    for k in (1, 2, 4):
        assert estimate_depth(curve2 ** np.float32(k), None, degree=k, **kw).reliable[:, 20:].mean() == 0.0



def test_take_on_row_blocks_and_threaded_row_evaluation_are_exact(monkeypatch):
    """The per-pixel helpers evaluated on row blocks (views of the volume) in threads give the
    values of one whole-frame pass: the gather on a row view, the fits, the fill's upsampling."""
    from hdrsff import _threads

    rng = np.random.default_rng(3)
    vol = rng.random((9, 300, 260), dtype=np.float32) + np.float32(0.01)
    idx = rng.integers(0, 9, (300, 260)).astype(np.int32)
    reliable = rng.random((300, 260)) > 0.6
    guide = rng.random((300, 260)).astype(np.float32)
    rows = slice(37, 211)
    ref = np.take_along_axis(vol, idx[None].astype(np.intp), axis=0)[0]
    assert np.array_equal(D._take(vol, idx), ref)
    assert np.array_equal(D._take(vol[:, rows], idx[rows]), ref[rows])
    z = np.arange(9, dtype=np.float64) * 2.5

    def run():
        fit = D._fit(vol, idx, "gauss", None, "auto", 1)
        return fit, D.fill_unreliable(D.index_to_z(fit[0], z), reliable, guide)

    threaded, depth = run()
    from hdrsff.focus import fill as fill_module, peak as peak_module

    for module in (peak_module, fill_module):  # the fits' column blocks, the fill's upsampling phases
        monkeypatch.setattr(module, "parallel", lambda fn, items, n=None: [fn(i) for i in items])
    monkeypatch.setattr(_threads, "workers", lambda: 1)  # _by_rows: one block
    serial, depth1 = run()
    for a, b in zip(threaded, serial):
        assert np.array_equal(a, b)
    assert np.array_equal(depth, depth1)


def test_clear_end_peaks_are_reliable_whatever_their_fit_error(monkeypatch):
    """A surface at the first slice gives a cusp-shaped end peak (log-convex: not a Gaussian), whose
    one-sided fit error ``R`` falls below the adaptive threshold that the interior Gaussian peaks
    set; such a peak, ``END_CLEAR`` times its curve's median, is right and stays reliable, while a
    flat noise curve whose maximum happens to lie at the end stays unreliable."""
    p, h, w = 14, 40, 90
    k = np.arange(p, dtype=np.float32)[:, None, None]
    rng = np.random.default_rng(4)
    mu = np.broadcast_to(np.linspace(3, 10, w, dtype=np.float32), (h, w))
    vol = np.exp(-0.5 * ((k - mu) / 1.2) ** 2)  # interior Gaussian peaks: a high median R
    # columns 0-29: a surface at slice 0, the curve of a mould pixel beside the die of the widened
    # simulator's chip under a ring light (SML; the die's edge at the last slice leaks into its window)
    end = np.array([1.0, 0.3, 0.09, 0.06, 0.05, 0.03, 0.02, 0.02, 0.03, 0.05, 0.05, 0.06, 0.1, 0.13], np.float32)
    vol[:, :, :30] = end[:, None, None]
    vol[:, :, 30:40] = 1.0  # columns 30-39: flat curves, noise only
    vol = (vol * (1 + 0.01 * rng.standard_normal(vol.shape))).astype(np.float32)
    vol[0, :, 30:40] = vol[:, :, 30:40].max(axis=0) * 1.01  # their maximum at the end
    kw = dict(fill=False, peak_floor_db=None)
    r = estimate_depth(vol, None, **kw)
    cusp, flat = (slice(None), slice(0, 30)), (slice(None), slice(30, 40))
    assert (r.reliability[cusp] < r.threshold_db).mean() > 0.9  # the premise: R rejects the cusps
    assert r.reliable[cusp].all() and np.all(r.subslice[cusp] == 0)
    assert not r.reliable[flat].any()
    monkeypatch.setattr(D, "END_CLEAR", np.inf)  # without the rule: the cusps are unreliable
    assert not estimate_depth(vol, None, **kw).reliable[cusp].any()


def test_fill_consistent_follows_gated_pixels_that_agree_and_ignores_false_peaks():
    """Gated pixels vote in the fill where their depth agrees with their neighbourhood: in a hole over
    a dome the fill from its rim alone is flat (two slices too low at the top) and the votes of the
    gated pixels bring it towards the dome, while scattered false peaks 6 slices off do not pull it
    up; a coherent area of false peaks, which disagrees with its surroundings as a whole, keeps no
    vote at all."""
    from hdrsff.focus.fill import fill_consistent

    h, w = 64, 160
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    r2 = (xx - 48) ** 2 + (yy - 32) ** 2
    truth = np.where(r2 < 28 ** 2, 10 - r2 / 300, 10 - 28 ** 2 / 300).astype(np.float32)  # slices, step 1
    rng = np.random.default_rng(0)
    depth = truth + rng.normal(0, 0.05, truth.shape).astype(np.float32)
    dome = r2 <= 26 ** 2
    false = dome & (rng.random(truth.shape) < 0.2)
    depth[false] += 6.0
    block = (np.abs(yy - 32) < 12) & (np.abs(xx - 130) < 12)  # a smooth area of false peaks on the flat part
    depth[block] += 4.0 + (xx[block] - 130) / 40
    rel = ~dome & ~block
    cand = dome | block
    plain = fill_unreliable(depth, rel)
    got = fill_consistent(depth, rel, cand, 1.0)
    hole = dome & ~false
    e_plain = np.sqrt(np.mean((plain - truth)[hole] ** 2))
    e_got = np.sqrt(np.mean((got - truth)[hole] ** 2))
    assert e_plain > 1.5
    assert e_got < 0.6 * e_plain
    assert np.all((got - truth)[dome] < 0.1)  # the false peaks above do not lift the fill over the dome
    np.testing.assert_allclose(got[block], plain[block], atol=1e-3)  # the false area has no vote
    np.testing.assert_array_equal(got[rel], depth[rel])
    # without candidates it is the plain fill
    np.testing.assert_array_equal(fill_consistent(depth, rel, np.zeros_like(rel), 1.0), plain)
