"""FS-LTMO (``hdrsff.tonemap.local``), its building blocks and its streaming variant.

Checked against ``shared/spec/hdr.md`` section 2.6:

* an independent float64 re-implementation of the definition written here (scipy.ndimage box
  means, an explicit loop over z, numpy quantiles) -- the package must agree with it;
* the guided filter against a naive float64 version of He et al. (2010), Algorithm 1, plus its
  limits (eps -> infinity gives the box mean, constant images pass unchanged);
* the z kernel against hand-computed Gaussian taps;
* the spec's "properties to assert": a low-range stack is one global scaling ``Y = L / 10^p_hi``;
  for a fixed base ``Y`` is increasing in ``L``; brightness coherency (key spread < 2 %) on a
  stack whose slices differ only by blur, which a per-frame operator breaks; in-focus detail
  kept; SFF on the tone-mapped stack recovers depth about as well as on log radiance;
* invariance to the (arbitrary) global radiance scale; mask-restricted statistics; colour ratios;
* the streaming variant against the offline operator.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy import ndimage as ndi

from hdrsff.tonemap import StreamingLocal, guided_filter, local_tonemap, luminance, tonemap_stack
from hdrsff.tonemap import local as loc
from hdrsff.tonemap.local import compose, fs_ltmo_decompose, z_weights


# --------------------------------------------------------------------------------------------
# Synthetic HDR stacks (written for these tests)
# --------------------------------------------------------------------------------------------
def _texture(shape, rng, ln_std, sigma=1.5):
    n = ndi.gaussian_filter(rng.standard_normal(shape), sigma)
    return np.exp(ln_std * n / n.std())


def _illumination(shape, decades):
    """A smooth field spanning ``decades`` decades, from 10^-decades (top left) to 1 (bottom right)."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    t = 0.6 * xx / (w - 1) + 0.4 * yy / (h - 1)  # 0 .. 1
    return 10.0 ** (decades * (t - 1.0))


def blur_only_stack(p=11, shape=(160, 160), decades=4.0, ln_std=0.15, sigma_max=2.0, spots=True, seed=0):
    """Slices that differ only by a uniform Gaussian blur (in focus at the middle slice).

    Radiance = texture x illumination (4 decades), with 2x2 specular spots 30x brighter.
    """
    rng = np.random.default_rng(seed)
    r = _texture(shape, rng, ln_std) * _illumination(shape, decades)
    if spots:
        h, w = shape
        for cy, cx in [(0.8, 0.8), (0.6, 0.9), (0.9, 0.55), (0.3, 0.3)]:
            r[int(cy * h) - 1:int(cy * h) + 1, int(cx * w) - 1:int(cx * w) + 1] *= 30.0
    k0 = p // 2
    sig = sigma_max * np.abs(np.arange(p) - k0) / k0
    st = np.stack([r if s == 0 else ndi.gaussian_filter(r, s, mode="reflect") for s in sig])
    return st.astype(np.float32), k0


def depth_stack(p=15, shape=(96, 96), decades=4.0, blur_per_slice=0.8, noise=0.01, seed=0):
    """Space-variant defocus: slice k blurs pixel x by sigma = a |k - depth(x)|, depth in slice units.

    Radiance = lognormal texture x a 4-decade illumination; the blur is applied to the radiance
    (a bank of Gaussian blurs interpolated per pixel); 1 % multiplicative noise.
    """
    rng = np.random.default_rng(seed)
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    r = _texture(shape, rng, 0.5, sigma=1.0) * _illumination(shape, decades)
    depth = 2 + (p - 5) * (0.5 * xx + 0.5 * yy) + 1.5 * np.exp(-((yy - 0.5) ** 2 + (xx - 0.5) ** 2) / 0.05)
    step = 0.25
    levels = np.arange(0, blur_per_slice * p + 2 * step, step)
    bank = np.stack([r if s == 0 else ndi.gaussian_filter(r, s, mode="reflect") for s in levels])
    out = []
    for k in range(p):
        i = np.clip(blur_per_slice * np.abs(k - depth) / step, 0, len(levels) - 1 - 1e-6)
        i0 = np.floor(i).astype(int)
        f = i - i0
        img = (np.take_along_axis(bank, i0[None], 0)[0] * (1 - f)
               + np.take_along_axis(bank, i0[None] + 1, 0)[0] * f)
        out.append(img * (1 + noise * rng.standard_normal(shape)))
    return np.stack(out).astype(np.float32), depth


def key(y, region):
    """Boitard's key exp(mean ln Y) per slice over ``region``."""
    return np.exp(np.mean(np.log(np.maximum(y[:, region].astype(np.float64), 1e-12)), axis=1))


def rel_spread(k):
    return float((k.max() - k.min()) / k.mean())


# --------------------------------------------------------------------------------------------
# Independent reference of spec 2.6 (float64, scipy)
# --------------------------------------------------------------------------------------------
def ref_guided(i, p, r, eps):
    """He et al. 2010, Algorithm 1, with means over the in-image part of each window."""
    size = 2 * r + 1
    n = ndi.uniform_filter(np.ones_like(i), size, mode="constant")

    def mean(x):
        return ndi.uniform_filter(x, size, mode="constant") / n

    mi, mp = mean(i), mean(p)
    a = (mean(i * p) - mi * mp) / (mean(i * i) - mi * mi + eps)
    b = mp - a * mi
    return mean(a) * i + mean(b)


def ref_fs_ltmo(lum, mask=None):
    lum = lum.astype(np.float64)
    p, h, w = lum.shape
    eps = 1e-6 * np.quantile(lum, 0.999)
    l = np.log10(lum + eps)
    r = max(4, int(math.floor(0.02 * max(h, w) + 0.5)))
    b = np.stack([ref_guided(s, s, r, 0.16) for s in l])
    bz = np.empty_like(b)
    for k in range(p):
        js = [j for j in range(p) if abs(k - j) <= 4.5]
        g = np.array([math.exp(-0.5 * ((k - j) / 1.5) ** 2) for j in js])
        bz[k] = np.tensordot(g / g.sum(), b[js], axes=1)
    vals = bz[:, mask] if mask is not None else bz
    p_lo, p_hi = np.quantile(vals, [0.005, 0.995])
    c = min(1.0, 2.0 / (p_hi - p_lo))
    y = np.clip(10.0 ** (c * (bz - p_hi) + (l - bz)), 0, 1)
    return y, (p_lo, p_hi, c)


# --------------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------------
def test_guided_filter_matches_naive_reference():
    rng = np.random.default_rng(1)
    i = ndi.gaussian_filter(rng.standard_normal((37, 53)), 1.0) * 2.0 - 3.0  # a log-like image
    p = i + 0.3 * rng.standard_normal(i.shape)
    for r, eps in [(1, 0.01), (4, 0.16), (7, 1.0)]:
        got_self = guided_filter(i.astype(np.float32), None, r, eps)
        got = guided_filter(i.astype(np.float32), p.astype(np.float32), r, eps)
        assert got.dtype == np.float32
        np.testing.assert_allclose(got_self, ref_guided(i, i, r, eps), atol=2e-5)
        np.testing.assert_allclose(got, ref_guided(i, p, r, eps), atol=2e-5)


def test_guided_filter_limits():
    rng = np.random.default_rng(2)
    i = rng.standard_normal((30, 40)).astype(np.float32)
    # eps -> infinity: a = 0, q = mean over windows of the window means (box of box)
    n = ndi.uniform_filter(np.ones((30, 40)), 5, mode="constant")
    bm = ndi.uniform_filter(i.astype(np.float64), 5, mode="constant") / n
    bb = ndi.uniform_filter(bm, 5, mode="constant") / n
    np.testing.assert_allclose(guided_filter(i, None, 2, 1e12), bb, atol=1e-5)
    # a constant image passes unchanged; a tiny eps keeps a textured image (edge preservation)
    np.testing.assert_allclose(guided_filter(np.full((20, 20), -2.5, np.float32), None, 3, 0.16), -2.5, atol=1e-6)
    np.testing.assert_allclose(guided_filter(i, None, 2, 1e-8), i, atol=1e-3)


def test_default_radius_rule():
    assert loc.guided_radius((14, 1024, 768)) == 20  # round(0.02 * 1024) = round(20.48)
    assert loc.guided_radius((5, 100, 60)) == 4  # floor at 4
    assert loc.guided_radius((5, 225, 100)) == 5  # 4.5 rounds half up


def test_z_weights_hand_taps_and_renormalised_ends():
    w = z_weights(12, 1.5, 3.0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    g = np.exp(-0.5 * (np.arange(-4, 5) / 1.5) ** 2)  # |k - j| <= 4.5 -> 9 taps
    np.testing.assert_allclose(w[6, 2:11], g / g.sum(), rtol=1e-12)
    assert np.count_nonzero(w[6]) == 9
    # first slice: only j = 0..4, renormalised
    np.testing.assert_allclose(w[0, :5], g[4:] / g[4:].sum(), rtol=1e-12)
    assert np.count_nonzero(w[0]) == 5
    # a short-delay (streaming) row uses no future slice beyond the lead
    wl = z_weights(12, 1.5, 3.0, lead=1)
    assert np.count_nonzero(np.triu(wl, 2)) == 0
    np.testing.assert_allclose(wl.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(z_weights(5, 0.0), np.eye(5))


# --------------------------------------------------------------------------------------------
# The whole operator against the reference
# --------------------------------------------------------------------------------------------
def test_fs_ltmo_matches_independent_reference():
    st, _ = blur_only_stack(p=7, shape=(48, 60), ln_std=0.4, seed=3)
    y_ref, (p_lo, p_hi, c) = ref_fs_ltmo(st)
    assert c < 0.7  # the compression branch is exercised
    dec = fs_ltmo_decompose(st)
    assert dec.stats.radius == 4
    assert dec.stats.p_lo == pytest.approx(p_lo, abs=2e-4)
    assert dec.stats.p_hi == pytest.approx(p_hi, abs=2e-4)
    assert dec.stats.compression == pytest.approx(c, rel=2e-4)
    y = local_tonemap(st)
    assert y.dtype == np.float32 and y.shape == st.shape
    np.testing.assert_allclose(y, y_ref, atol=2e-4, rtol=1e-3)


def test_mask_restricts_the_statistics():
    st, _ = blur_only_stack(p=7, shape=(48, 60), ln_std=0.4, seed=4)
    mask = np.zeros(st.shape[1:], bool)
    mask[:, 30:] = True  # the brighter half only
    y_ref, (p_lo, p_hi, c) = ref_fs_ltmo(st, mask)
    dec = fs_ltmo_decompose(st, mask=mask)
    assert dec.stats.p_lo == pytest.approx(p_lo, abs=2e-4)
    assert dec.stats.p_lo > fs_ltmo_decompose(st).stats.p_lo + 0.5  # the dark half no longer counts
    np.testing.assert_allclose(tonemap_stack(st, "local", mask=mask), np.clip(y_ref, 0, 1) ** (1 / 2.2), atol=5e-4)


# --------------------------------------------------------------------------------------------
# Spec 2.6 properties
# --------------------------------------------------------------------------------------------
def test_low_range_stack_is_one_global_scaling():
    st, _ = blur_only_stack(p=9, shape=(64, 64), decades=1.0, ln_std=0.2, spots=False, seed=5)
    dec = fs_ltmo_decompose(st)
    assert dec.stats.p_hi - dec.stats.p_lo <= 2.0
    assert dec.stats.compression == 1.0
    y = local_tonemap(st)
    unclipped = y < 1.0
    assert unclipped.mean() > 0.95
    scale = y[unclipped] / st[unclipped]  # the same factor for every pixel of every slice
    np.testing.assert_allclose(scale, 10.0 ** -dec.stats.p_hi, rtol=1e-4)
    np.testing.assert_array_equal(y[~unclipped], 1.0)
    assert (st[~unclipped] >= 10.0 ** dec.stats.p_hi * (1 - 1e-4)).all()
    np.testing.assert_allclose(tonemap_stack(st, "local"), y ** (1 / 2.2), atol=1e-6)


@pytest.mark.parametrize("gain", [1.0, 0.6])
def test_increasing_in_luminance_for_a_fixed_base(gain):
    st, _ = blur_only_stack(p=7, shape=(48, 48), seed=6)
    dec = fs_ltmo_decompose(st)
    assert dec.stats.compression < 1
    factors = np.array([0.25, 0.5, 0.9, 1.0, 1.1, 2.0, 4.0])
    ys = np.stack([compose(dec.log_lum + np.float32(np.log10(f)), dec.base_z, dec.stats.p_hi,
                           dec.stats.compression, gain) for f in factors])
    assert (np.diff(ys, axis=0) >= 0).all()
    # strictly increasing, as Y(fL) = f^g Y(L), wherever nothing clips
    ok = ys[-1] < 1
    assert ok.mean() > 0.5
    ratio = ys[:, ok] / ys[3, ok]
    np.testing.assert_allclose(ratio, (factors ** gain)[:, None] * np.ones_like(ratio), rtol=1e-4)


def test_brightness_coherency_and_a_per_frame_operator_breaks_it():
    st, k0 = blur_only_stack()
    region = np.zeros(st.shape[1:], bool)
    region[16:-16, 16:-16] = True
    assert rel_spread(key(st, region)) < 0.025  # the input's own key barely moves with blur
    y = local_tonemap(st)
    assert fs_ltmo_decompose(st).stats.compression < 0.6  # 4 decades compressed to 2
    assert rel_spread(key(y, region)) < 0.02
    assert rel_spread(key(y, region)) <= rel_spread(key(st, region))  # adds no incoherence
    v = tonemap_stack(st, "local")
    assert rel_spread(key(v, region)) < 0.02
    # normalising each slice by its own maximum: the blurred specular spots drag the scale around
    per_frame = st / st.max(axis=(1, 2), keepdims=True)
    assert rel_spread(key(per_frame, region)) > 0.5


def _hp_energy(x, region):
    x = x.astype(np.float64)
    return np.array([np.mean((s - ndi.gaussian_filter(s, 1.0))[region] ** 2) for s in x])


def test_in_focus_detail_is_kept():
    st, k0 = blur_only_stack(spots=False, ln_std=0.3)
    region = np.zeros(st.shape[1:], bool)
    region[16:-16, 16:-16] = True
    c = fs_ltmo_decompose(st).stats.compression
    assert c < 0.6
    e_log = _hp_energy(np.log10(st), region)
    e_tm = _hp_energy(np.log10(local_tonemap(st)), region)
    # high-pass energy of the in-focus slice relative to blurred ones: as in the log radiance
    for k in (0, k0 - 2, k0 + 3):
        assert e_tm[k0] / e_tm[k] == pytest.approx(e_log[k0] / e_log[k], rel=0.15)
    # and the in-focus detail itself survives the range compression (a global log scaling by c
    # would keep only c^2 of it)
    assert e_tm[k0] / e_log[k0] > 0.85
    assert c ** 2 < 0.4
    # the same on the display values (V = Y^(1/2.2): energy of log V is (1/2.2)^2 that of log Y)
    e_v = _hp_energy(np.log10(np.maximum(tonemap_stack(st, "local"), 1e-12)), region)
    np.testing.assert_allclose(e_v, e_tm / 2.2 ** 2, rtol=1e-3)


def _sff_depth(stack, window=9):
    """Modified Laplacian summed over a window, argmax over slices, 3-point parabolic refinement."""
    fm = []
    for im in np.asarray(stack, np.float32):
        p = cv2.copyMakeBorder(im, 1, 1, 1, 1, cv2.BORDER_REFLECT)
        ml = (np.abs(2 * im - p[1:-1, :-2] - p[1:-1, 2:]) + np.abs(2 * im - p[:-2, 1:-1] - p[2:, 1:-1]))
        fm.append(cv2.blur(ml, (window, window)))
    fm = np.stack(fm).astype(np.float64)
    k = np.clip(np.argmax(fm, axis=0), 1, len(fm) - 2)
    f0, f1, f2 = (np.take_along_axis(fm, (k + d)[None], 0)[0] for d in (-1, 0, 1))
    den = f0 - 2 * f1 + f2
    off = np.where(den < 0, 0.5 * (f0 - f2) / np.where(den < 0, den, -1.0), 0.0)
    return k + np.clip(off, -0.5, 0.5)


def test_sff_on_tonemapped_stack_recovers_depth():
    st, depth = depth_stack()
    b = 8  # ignore the window's border band

    def rmse(v):
        return float(np.sqrt(np.mean((_sff_depth(v) - depth)[b:-b, b:-b] ** 2)))

    r_local = rmse(tonemap_stack(st, "local"))
    r_log = rmse(tonemap_stack(st, "none"))
    r_linear = rmse(np.clip(st / np.quantile(st, 0.999), 0, 1))  # a stack-global linear scaling
    r_frame = rmse(st / st.max(axis=(1, 2), keepdims=True))  # per-frame normalisation
    assert r_log < 0.1  # the synthetic stack is solvable (errors in slices)
    # Spec 2.6 expects FS-LTMO <= stack-global < per-frame.  Against log radiance it is close but
    # not better here (about 5 % worse, from the 1/2.2 display gamma): allow 10 %.
    assert r_local <= 1.10 * r_log
    assert r_local < r_linear
    assert r_local < r_frame


# --------------------------------------------------------------------------------------------
# Invariances, colour, validation
# --------------------------------------------------------------------------------------------
def test_invariant_to_the_global_radiance_scale():
    st, _ = blur_only_stack(p=7, shape=(48, 48), seed=7)
    v = tonemap_stack(st, "local")
    for s in (1e-3, 37.0, 1e4):
        np.testing.assert_allclose(tonemap_stack(st * np.float32(s), "local"), v, atol=2e-4)


def test_colour_ratios_and_luminance():
    rng = np.random.default_rng(8)
    st, _ = blur_only_stack(p=7, shape=(48, 48), spots=False, seed=8)
    tint = np.stack([0.6 + 0.4 * rng.random(st.shape[1:]) for _ in range(3)], -1).astype(np.float32)
    rgb = st[..., None] * tint[None]
    v = tonemap_stack(rgb, "local")
    assert v.shape == rgb.shape and v.dtype == np.float32
    lin = v.astype(np.float64) ** 2.2
    y = local_tonemap(luminance(rgb))
    ok = (v < 1).all(axis=-1)
    assert ok.mean() > 0.9
    # out_c = Y C_c / L: the luminance of the output is Y and the channel ratios are the input's
    np.testing.assert_allclose(luminance(lin)[ok], y[ok], rtol=2e-4, atol=1e-7)
    np.testing.assert_allclose((lin[..., 0] / lin[..., 1])[ok], (rgb[..., 0] / rgb[..., 1])[ok], rtol=2e-4)


@pytest.mark.parametrize("colour", [False, True])
def test_local_outputs_equal_the_display_and_focus_operators(colour):
    """The pipeline's single FS-LTMO run (``local_outputs``: display and focus images from one
    decomposition, each computed from ``l' = log10 Y``) gives what ``tonemap_stack(.., "local")``
    and ``sff_stack`` give separately, to float32 rounding."""
    st, _ = blur_only_stack(p=7, shape=(120, 150), decades=5.0)
    rad = st
    if colour:
        tint = np.array([1.3, 1.0, 0.6], np.float32)
        rad = st[..., None] * tint * (1.0 + 0.2 * np.sin(np.arange(150) / 9.0))[None, None, :, None].astype(np.float32)
    display, focus = loc.local_outputs(rad)
    np.testing.assert_allclose(focus, loc.sff_stack(rad), rtol=0, atol=2e-6)
    np.testing.assert_allclose(display, tonemap_stack(rad, "local"), rtol=0, atol=2e-6)
    assert display.dtype == focus.dtype == np.float32 and display.shape == rad.shape
    black_d, black_f = loc.local_outputs(np.zeros_like(rad))
    assert not black_d.any() and not black_f.any()


def test_parameter_validation():
    st = np.ones((3, 16, 16), np.float32)
    with pytest.raises(ValueError):
        local_tonemap(st[0])
    with pytest.raises(ValueError):
        local_tonemap(st, detail_gain=0)
    with pytest.raises(ValueError):
        local_tonemap(st, q_lo=0.9, q_hi=0.1)
    with pytest.raises(ValueError):
        local_tonemap(st, mask=np.zeros((16, 16), bool))
    # a flat stack is a valid (if dull) input: the top of the base range is white
    np.testing.assert_array_equal(local_tonemap(st * 0.3), 1.0)
    np.testing.assert_array_equal(local_tonemap(st * 0), 0.0)  # black stays black


# --------------------------------------------------------------------------------------------
# Streaming variant
# --------------------------------------------------------------------------------------------
def _stream(st, **kw):
    p = len(st)
    tm = StreamingLocal([st[0], st[p // 2]], **kw)
    got = {}
    for s in st:
        for k, v in tm.push(s):
            assert k not in got
            got[k] = v
    for k, v in tm.finish():
        got[k] = v
    assert sorted(got) == list(range(p))
    return np.stack([got[k] for k in range(p)]), tm


def test_streaming_with_fixed_stats_equals_offline():
    st, _ = blur_only_stack(p=9, shape=(64, 64), seed=9)
    dec = fs_ltmo_decompose(st)
    v, _ = _stream(st, stats=dec.stats)
    np.testing.assert_allclose(v, tonemap_stack(st, "local"), atol=1e-5)
    rgb = np.stack([st, 0.8 * st, 1.2 * st], -1)
    v, _ = _stream(rgb, stats=fs_ltmo_decompose(luminance(rgb)).stats)
    np.testing.assert_allclose(v, tonemap_stack(rgb, "local"), atol=1e-5)


def test_streaming_first_look_is_close_and_coherent():
    st, _ = blur_only_stack(seed=10)
    region = np.zeros(st.shape[1:], bool)
    region[16:-16, 16:-16] = True
    off = tonemap_stack(st, "local")
    spread_off = rel_spread(key(off ** 2.2, region))
    dec = fs_ltmo_decompose(st)
    for kw, tol in [({}, 0.005), ({"refine": False}, 0.005), ({"delay": 0}, 0.06)]:
        v, tm = _stream(st, **kw)
        assert np.abs(v - off).max() < tol, kw
        assert np.abs(v - off).mean() < 2e-3, kw
        assert abs(tm.stats.p_hi - dec.stats.p_hi) < 0.02 and abs(tm.stats.p_lo - dec.stats.p_lo) < 0.02
        assert rel_spread(key(v ** 2.2, region)) < min(0.02, spread_off + 0.003), kw
    # a short delay emits slice k once slice k + delay has arrived
    tm = StreamingLocal([st[0]], delay=2)
    assert tm.push(st[0]) == [] and tm.push(st[1]) == []
    assert [k for k, _ in tm.push(st[2])] == [0]


def test_streaming_mask_restricts_the_statistics():
    st, _ = blur_only_stack(p=9, shape=(96, 96), seed=11)
    mask = np.zeros(st.shape[1:], bool)
    mask[:, 48:] = True
    v, tm = _stream(st, mask=mask)
    dm = fs_ltmo_decompose(st, mask=mask)
    assert dm.stats.p_lo > fs_ltmo_decompose(st).stats.p_lo + 0.5
    assert abs(tm.stats.p_lo - dm.stats.p_lo) < 0.02 and abs(tm.stats.p_hi - dm.stats.p_hi) < 0.02
    np.testing.assert_allclose(v, tonemap_stack(st, "local", mask=mask), atol=0.005)
    with pytest.raises(ValueError):
        StreamingLocal([st[0]], mask=np.ones((5, 5), bool)).push(st[0])
    with pytest.raises(ValueError):
        StreamingLocal([])
