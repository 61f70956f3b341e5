"""Tests of the simulator's widened acquisitions (brackets, responses, black level, bit depth,
vignetting, PRNU, ring light, pillbox defocus, textureless patches, the slanted plane and sphere,
the named cases).

Each check is a property of the documented model: hand re-implementations of the formulas,
brute-force integrals against the closed forms, measured PSF radii and falloffs, and exact
geometry of the truth. Images are small (at most 96 x 128) to keep the file to a few seconds.
"""
from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest
import tifffile

from hdrsff.simulate import (DEFAULT_EXPOSURES_S, EXTRA_SPECIMENS, SPECIMENS, Camera, Specimen, bracket_exposures,
                             cases, coaxial_radiance, make_specimen, pillbox_kernel, response_error_stops,
                             ring_radiance, simulate, simulate_case, surface_cos, vignetting_map, write_acquisition,
                             write_case)
from hdrsff.simulate.acquire import HIGHLIGHT_EXPOSURE_S

SMALL = dict(height=64, width=96, n_slices=3)


def flat(shape=(48, 64), h0=50.0, albedo=0.3, ks=0.0, rough=0.3, pixel_um=2.0, impulse=False):
    """A flat plane at h0; optionally a single bright albedo point in the middle."""
    alb = np.full(shape, albedo, np.float32)
    if impulse:
        alb[:] = 0.0
        alb[shape[0] // 2, shape[1] // 2] = 1.0
    return Specimen(name="flat", height_um=np.full(shape, h0, np.float32), albedo=alb,
                    specular=np.full(shape, ks, np.float32), roughness=np.full(shape, rough, np.float32),
                    mask=np.ones(shape, bool), pixel_um=pixel_um)


def frames_of(acq):
    return np.stack([np.stack(f) for f in acq.frames])


# ---------------------------------------------------------------------------------------------
# bracket
# ---------------------------------------------------------------------------------------------
def test_bracket_generalises_the_default():
    assert bracket_exposures(5, 2.0) == pytest.approx(DEFAULT_EXPOSURES_S, rel=1e-12)
    for n, st in ((3, 1.0), (4, 3.0), (7, 1.5)):
        t = np.array(bracket_exposures(n, st))
        assert len(t) == n and t[0] == pytest.approx(HIGHLIGHT_EXPOSURE_S)
        np.testing.assert_allclose(np.log2(t[1:] / t[:-1]), st, rtol=1e-12)
    # a linear 16-bit noiseless camera: frames scale by 2**stops between neighbouring exposures
    acq = simulate("dome", **SMALL, noise=0.0, n_exposures=4, stops=3.0, response="linear", bits=16)
    assert acq.n_exposures == 4 and acq.params["bracket"] == dict(n_exposures=4, stops=3.0)
    f = frames_of(acq).astype(np.float64)[1]
    ok = (f[:-1] > 200) & (f[1:] < 60000)
    ratio = f[1:][ok] / f[:-1][ok]
    assert np.median(ratio) == pytest.approx(8.0, rel=0.01)
    with pytest.raises(ValueError):
        simulate("dome", **SMALL, exposures=(0.01, 0.02), n_exposures=3)
    with pytest.raises(ValueError):
        bracket_exposures(0, 2.0)


# ---------------------------------------------------------------------------------------------
# camera response shapes, black level, bit depth
# ---------------------------------------------------------------------------------------------
def ref_value(shape, x, *, x_white=2.0, black=0.002, s=1.5, kx=0.5, kv=0.75):
    """The documented response shapes written out in float64 (a hand calculation)."""
    x = np.asarray(x, np.float64)
    if shape == "s_curve":
        lg = lambda v: 1.0 / (1.0 + np.exp(-np.log2(v / 0.18) / s))  # noqa: E731
        xc = np.clip(x, black, x_white)
        return (lg(xc) - lg(black)) / (lg(x_white) - lg(black))
    xc = np.minimum(x, x_white)
    if shape == "knee":
        return np.where(xc <= kx, kv * xc / kx, kv + (1 - kv) * (xc - kx) / (x_white - kx))
    return xc / x_white


@pytest.mark.parametrize("shape,bits,bl", [("s_curve", 8, 12.0), ("knee", 8, 8.0), ("linear", 16, 256.0),
                                           ("linear", 12, 0.0)])
def test_response_shapes_match_their_formulas_and_the_truth_table(shape, bits, bl):
    acq = simulate("screw", **SMALL, noise=0.0, response=shape, bits=bits, black_level=bl, seed=2)
    cam = acq.camera
    top = (1 << bits) - 1
    assert frames_of(acq).dtype == (np.uint8 if bits == 8 else np.uint16)
    table = cam.response_table()
    assert table.shape == (top + 1, 2) and np.all(np.diff(table[:, 1]) > 0) and table[0, 1] > 0
    for q in range(acq.n_exposures):
        x = acq.radiance[1].astype(np.float64) * acq.exposure(1, q)
        want = np.clip(np.rint(bl + (top - bl) * np.maximum(ref_value(shape, x), -bl / (top - bl))), 0, top)
        got = acq.frames[1][q].astype(np.float64)
        assert np.abs(got - want).max() <= 1 and np.mean(got == want) > 0.999
        # the truth table maps each recorded code back to the exposure that made it
        inside = (got > cam.floor_code + 4) & (got < top - 1)
        err = np.log2(table[got[inside].astype(int), 1] / x[inside])
        step = np.log2((got[inside] + 0.5 - bl) / (got[inside] - 0.5 - bl)) if shape == "linear" else 0.2
        assert np.all(np.abs(err) <= np.maximum(step, 0.02) + 1e-6)
    # an exact (rescaled) table scores 0 stops, one with every other code 0.1 stop off ~0.05
    assert response_error_stops(table[:, 1] * 7.0, cam) < 1e-9
    off = table[:, 1] * np.where(np.arange(top + 1) % 2 == 0, 2 ** 0.1, 1.0)
    assert response_error_stops(off, cam) == pytest.approx(0.05, abs=0.005)


def test_black_level_is_the_floor_of_a_dark_frame():
    dark = np.zeros((200, 200), np.float32)
    rng = np.random.default_rng(0)
    # tone-curve cameras crush the noise floor onto the pedestal
    for shape in ("gamma", "s_curve"):
        f = Camera(response_shape=shape, black_level=12).expose(dark, 0.01, rng)
        assert f.min() == 12 and np.mean(f == 12) > 0.95
    # a raw-like camera scatters the read noise on both sides of the pedestal: mean on it, nothing
    # below it by more than the noise (5 e- of 10000 e- full well at 16 bits = 32.8 DN rms)
    cam = Camera(response_shape="linear", bits=16, black_level=600)
    f = cam.expose(dark, 0.01, rng).astype(np.float64)
    sigma_dn = 5.0 * (65535 - 600) / 10000.0
    assert f.mean() == pytest.approx(600, abs=1.0)
    assert f.std() == pytest.approx(sigma_dn, rel=0.05)
    assert f.min() > 600 - 6 * sigma_dn
    # in a whole noisy bracket with a 12 DN pedestal no pixel goes below it
    acq = simulate("chip", **SMALL, response="s_curve", black_level=12)
    assert frames_of(acq).min() == 12


def test_s_curve_is_s_shaped_and_the_knee_bends():
    cam = Camera(response_shape="s_curve")
    stops = np.linspace(np.log2(0.004), 1.0, 400)
    codes_per_stop = np.gradient(255 * cam.response(2.0 ** stops), stops)
    mid = np.argmax(codes_per_stop)
    assert abs(stops[mid] - np.log2(0.18)) < 0.1                  # steepest at 18 % grey
    assert codes_per_stop[mid] > 3 * codes_per_stop[5] and codes_per_stop[mid] > 1.5 * codes_per_stop[-5]
    knee = Camera(response_shape="knee")
    lo = np.diff(knee.response([0.1, 0.4]))[0] / 0.3
    hi = np.diff(knee.response([0.8, 1.8]))[0] / 1.0
    assert lo / hi == pytest.approx(9.0, rel=1e-4)                 # 0.75/0.5 against 0.25/1.5


def test_twelve_bit_frames_are_written_left_justified(tmp_path):
    acq = simulate("dome", **SMALL, bits=12, response="linear")
    assert frames_of(acq).max() <= 4095
    out = write_acquisition(acq, tmp_path / "a")
    img = cv2.imread(str(out / "frames" / "z01_e2.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16
    np.testing.assert_array_equal(img >> 4, acq.frames[1][2])
    assert np.all(img % 16 == 0)
    with open(out / "truth" / "response.csv", newline="") as fh:
        rows = list(csv.reader(fh))[1:]
    assert len(rows) == 4096 and int(rows[-1][0]) == 4095 << 4
    scene = json.loads((out / "truth" / "scene.json").read_text(encoding="utf-8"))
    assert scene["camera"]["bits"] == 12 and scene["camera"]["file_code_shift"] == 4


# ---------------------------------------------------------------------------------------------
# vignetting, PRNU
# ---------------------------------------------------------------------------------------------
def test_vignetting_follows_the_cos4_law():
    base = simulate("letter", **SMALL, noise=0.0, seed=1, irradiance=50.0)
    vig = simulate("letter", **SMALL, noise=0.0, seed=1, irradiance=50.0, vignetting=0.3)
    ratio = vig.radiance / base.radiance
    H, W = 64, 96
    y, x = np.mgrid[:H, :W].astype(np.float64)
    rho2 = ((y - (H - 1) / 2) ** 2 + (x - (W - 1) / 2) ** 2) / (((H - 1) / 2) ** 2 + ((W - 1) / 2) ** 2)
    a2 = 0.7 ** -0.5 - 1.0
    # cos^4 of the field angle theta, tan theta = sqrt(a2) rho
    theta = np.arctan(np.sqrt(a2 * rho2))
    for p in range(3):
        np.testing.assert_allclose(ratio[p], np.cos(theta) ** 4, rtol=1e-5)
    assert ratio[0, 0, 0] == pytest.approx(0.7, rel=1e-5) and ratio[0].max() == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(vig.vignetting, vignetting_map((H, W), 0.3))
    assert vignetting_map((H, W), 0.0) is None


def test_prnu_is_a_fixed_gain_pattern(tmp_path):
    kw = dict(**SMALL, noise=0.0, seed=4, response="linear", bits=16, irradiance=20.0)
    plain = simulate("dome", **kw)
    acq = simulate("dome", **kw, prnu=0.01)
    g = acq.pixel_gain
    assert g.mean() == pytest.approx(1.0, abs=0.002) and g.std() == pytest.approx(0.01, rel=0.05)
    np.testing.assert_array_equal(acq.radiance, plain.radiance)          # the gain is in the sensor
    f0, f1 = frames_of(plain).astype(np.float64), frames_of(acq).astype(np.float64)
    ok = (f0 > 2000) & (f0 < 30000)
    rel = (f1 / np.where(ok, f0, 1.0))[ok]
    gains = np.broadcast_to(g, f0.shape)[ok]
    assert np.max(np.abs(rel - gains)) < 1e-3                            # every frame carries it
    auto = simulate("dome", **dict(kw, n_slices=3), prnu=0.01, mode="auto")
    np.testing.assert_array_equal(auto.pixel_gain, g)                    # the same sensor in both modes
    np.testing.assert_allclose(acq.flat_field, g)
    out = write_acquisition(acq, tmp_path / "a")
    np.testing.assert_array_equal(tifffile.imread(out / "truth" / "pixel_gain.tiff"), g)


# ---------------------------------------------------------------------------------------------
# ring light
# ---------------------------------------------------------------------------------------------
def test_ring_light_closed_form_matches_brute_force_azimuth_average():
    th, w = np.radians(35.0), np.radians(10.0)
    tilt = np.radians(np.array([0.0, 5.0, 12.0, 17.5, 25.0, 40.0, 70.0]))
    c = np.cos(tilt).astype(np.float32)
    m = np.full(tilt.shape, 0.1, np.float32)
    one = np.ones(tilt.shape, np.float32)
    got_s = ring_radiance(0 * one, one, m, c)
    got_d = ring_radiance(one, 0 * one, m, c)
    phi = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    b = np.tan(th / 2)
    m2 = 0.01 + (w / 2) ** 2 / 4
    for k, t in enumerate(tilt):
        s = np.tan(t)
        facet = np.exp(-((s - b * np.cos(phi)) ** 2 + (b * np.sin(phi)) ** 2) / m2).mean()
        spec = facet / (np.pi * m2 * np.cos(t - th / 2) ** 4) / (4 * np.cos(t)) / np.cos(th)
        assert got_s[k] == pytest.approx(spec, rel=1e-4)
        n = np.array([np.sin(t), 0.0, np.cos(t)])
        light = np.stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.full_like(phi, np.cos(th))])
        diff = np.maximum(n @ light, 0).mean() / np.pi / np.cos(th)
        assert got_d[k] == pytest.approx(diff, rel=1e-4)


def test_ring_light_lights_slopes_and_darkens_flat_polish():
    # tilted polished planes: the highlight is where the normal bisects the ring direction and the view
    tilt = np.radians(np.linspace(0.0, 40.0, 401))
    c = np.cos(tilt).astype(np.float32)
    one = np.ones(tilt.shape, np.float32)
    spec = ring_radiance(0.004 * one, 0.6 * one, 0.03 * one, c, ring_angle_deg=40.0)
    assert np.degrees(tilt[np.argmax(spec)]) == pytest.approx(20.0, abs=0.5)
    coax = coaxial_radiance(0.004 * one, 0.6 * one, 0.03 * one, c)
    assert spec[0] < 1e-3 * coax[0]                                     # the flat mirror goes dark
    # a flat matte surface has the same radiance under both lights (E on a plane normal to the axis)
    assert ring_radiance(one[:1] * 0.4, one[:1] * 0, one[:1] * 0.3, one[:1])[0] == pytest.approx(
        coaxial_radiance(one[:1] * 0.4, one[:1] * 0, one[:1] * 0.3, one[:1])[0], rel=1e-5)
    # the screw: its flat crests and roots (tilt < 5°) are much darker under the ring at the same lamp
    kw = dict(height=96, width=128, n_slices=3, noise=0.0, irradiance=100.0, seed=1)
    a, r = simulate("screw", **kw), simulate("screw", light="ring", **kw)
    spc = a.specimen
    gy, gx = np.gradient(cv2.GaussianBlur(spc.height_um, (0, 0), 1.0), spc.pixel_um)
    flat_metal = spc.mask & (np.hypot(gx, gy) < np.tan(np.radians(5.0)))
    sharp = int(np.argmax(a.z_um))                                       # the top slice: crests in focus
    assert flat_metal.sum() > 50
    assert np.median(r.radiance[sharp][flat_metal]) < 0.1 * np.median(a.radiance[sharp][flat_metal])
    assert r.params["light"] == "ring" and "light" not in a.params


# ---------------------------------------------------------------------------------------------
# pillbox defocus
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("radius", [0.3, 1.7, 4.0, 9.5])
def test_pillbox_kernel_is_a_unit_disc_of_the_right_radius(radius):
    k = pillbox_kernel(radius).astype(np.float64)
    assert k.sum() == pytest.approx(1.0, abs=1e-6)
    if radius <= 0.5:
        assert k.shape == (1, 1)
        return
    r = k.shape[0] // 2
    y, x = np.mgrid[-r:r + 1, -r:r + 1]
    d = np.hypot(x, y)
    assert np.all(k[d > radius + 0.71] == 0)                            # nothing beyond the disc
    inner = k[d < radius - 0.71]                                        # pixels wholly inside
    np.testing.assert_allclose(inner, 1.0 / (np.pi * radius ** 2), rtol=0.03)
    var = float(np.sum(k * x * x))
    # the disc's R^2/4 plus the pixel's 1/12 (up to the sampling of a small disc)
    assert var == pytest.approx(radius ** 2 / 4 + 1 / 12, rel=0.05 if radius < 3 else 0.01)


def test_pillbox_defocus_images_a_point_as_a_disc_of_radius_twice_sigma():
    kappa, h0 = 0.05, 50.0
    spec = flat(shape=(64, 64), h0=h0, impulse=True)
    acq = simulate(specimen=spec, n_slices=3, z_range_um=(h0 - 80.0, h0 + 40.0), kappa_px_per_um=kappa,
                   noise=0.0, exposures=(0.01,), psf="pillbox", irradiance=1.0)
    for p, z in enumerate(acq.z_um):
        img = acq.radiance[p].astype(np.float64)
        R = 2 * kappa * abs(z - h0)                                      # 8 px, 4 px, 2 px
        assert img.sum() == pytest.approx(1.0 / np.pi, rel=1e-3)         # the light is conserved
        if R == 0:
            continue
        # a uniform disc: its plateau is total / (pi R^2), and no light beyond its rim (the ladder
        # mixes discs at most 15 % apart in radius)
        assert np.sqrt(img.sum() / (np.pi * img.max())) == pytest.approx(R, rel=0.05)
        y, x = np.mgrid[:64, :64]
        d = np.hypot(y - 32, x - 32)
        assert img[d > 1.15 * R + 0.75].max() < 1e-6 * img.max()
        assert np.all(img[d < R - 0.75] > 0.5 * img.max())


def edge_sigma(row):
    """Std (px) of the line-spread function of a rising edge profile."""
    d = np.diff(np.asarray(row, np.float64))
    d = d / d.sum()
    x = np.arange(d.size)
    mu = np.sum(x * d)
    return float(np.sqrt(np.sum(d * (x - mu) ** 2)))


def test_pillbox_and_gaussian_share_the_blur_law():
    """An albedo edge blurred by either PSF has the line-spread second moment kappa |dz| (a disc of
    radius R has per-axis std R / 2 = kappa |dz|); the pillbox's edge is a steeper, bounded ramp."""
    H, W = 24, 160
    alb = np.full((H, W), 0.05, np.float32)
    alb[:, W // 2:] = 0.5
    spec = Specimen(name="edge", height_um=np.full((H, W), 50.0, np.float32), albedo=alb,
                    specular=np.zeros((H, W), np.float32), roughness=np.full((H, W), 0.3, np.float32),
                    mask=np.ones((H, W), bool), pixel_um=2.0)
    kappa = 0.04
    kw = dict(specimen=spec, n_slices=3, z_range_um=(-50.0, 150.0), kappa_px_per_um=kappa, noise=0.0,
              exposures=(0.01,), irradiance=1.0)
    gauss, pill = simulate(**kw), simulate(**kw, psf="pillbox")
    for p, z in enumerate(gauss.z_um):
        want = kappa * abs(z - 50.0)
        for acq in (gauss, pill):
            row = acq.radiance[p][H // 2, 40:120]
            if want == 0:
                assert edge_sigma(row) < 0.05
            else:
                assert np.hypot(edge_sigma(row), 0.0) == pytest.approx(np.sqrt(want ** 2 + (1 / 12 if acq is pill
                                                                                       else 0)), rel=0.04)
    # 4 px of sigma: the disc's ramp is bounded by R = 8 px, the Gaussian's tail is not
    d_p = np.diff(pill.radiance[0][H // 2].astype(np.float64))
    d_g = np.diff(gauss.radiance[0][H // 2].astype(np.float64))
    far = np.abs(np.arange(W - 1) - (W // 2 - 0.5)) > 9
    assert np.abs(d_p[far]).max() < 1e-6 * np.abs(d_p).max() < np.abs(d_g[far]).max()


# ---------------------------------------------------------------------------------------------
# textureless patches
# ---------------------------------------------------------------------------------------------
def laplacian_energy(img):
    return cv2.Laplacian(np.ascontiguousarray(img, np.float64), cv2.CV_64F) ** 2


def test_textureless_patch_has_no_texture_and_an_exact_truth(tmp_path):
    # the slanted plane in focus everywhere (no defocus): the patch's radiance is flat, the rest is textured
    kw = dict(height=64, width=96, n_slices=3, noise=0.0, kappa_px_per_um=0.0, irradiance=1.0)
    acq = simulate("slanted", textureless=(0.5, 0.2, 0.9, 0.8), **kw)
    plain = simulate("slanted", **kw)
    patch = acq.specimen.textureless
    assert patch.mean() == pytest.approx(0.4 * 0.6, abs=0.02)
    inner = cv2.erode(patch.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    outer = cv2.erode((~patch).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    e = laplacian_energy(acq.radiance[1])
    assert e[inner].mean() < 1e-8 * e[outer].mean()                      # ~zero texture energy at focus
    e_plain = laplacian_energy(plain.radiance[1])
    assert e[outer].mean() == pytest.approx(e_plain[outer].mean(), rel=1e-6)   # outside: as without
    # the truth is still the exact plane, inside and outside the patch
    np.testing.assert_array_equal(acq.height_um, plain.height_um)
    # on the screw (micro-relief everywhere else): inside the patch the relief is gone, maps are flat
    screw = make_specimen("screw", height=64, width=96, textureless=True)
    ref = make_specimen("screw", height=64, width=96)
    p = screw.textureless
    for name in ("albedo", "specular", "roughness"):
        for mat in np.unique(screw.material[p]):
            vals = getattr(screw, name)[p & (screw.material == mat)]
            assert np.ptp(vals) == 0.0
    dev = np.abs(screw.height_um - ref.height_um)
    assert np.all(dev[~p] == 0) and 0 < dev[p].max() < 2.0                # only the (µm-scale) relief removed
    out = write_acquisition(simulate("screw", **SMALL, textureless=True), tmp_path / "t")
    m = cv2.imread(str(out / "truth" / "textureless.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(m == 255, make_specimen("screw", height=64, width=96, textureless=True).textureless)
    with pytest.raises(ValueError):
        make_specimen("screw", height=64, width=96, textureless=(0.5, 0.5, 0.2, 0.9))


# ---------------------------------------------------------------------------------------------
# the slanted plane and the sphere
# ---------------------------------------------------------------------------------------------
def test_slanted_plane_truth_is_planar_with_the_set_slope():
    acq = simulate("slanted", height=96, width=128, n_slices=14, noise=0.0)
    s = acq.specimen
    H, W = s.shape
    y, x = np.mgrid[:H, :W].astype(np.float64) * s.pixel_um
    A = np.column_stack([x.ravel(), y.ravel(), np.ones(H * W)])
    coef, *_ = np.linalg.lstsq(A, s.height_um.ravel().astype(np.float64), rcond=None)
    assert coef[0] == pytest.approx(0.15, abs=1e-5) and coef[1] == pytest.approx(0.03, abs=1e-5)
    assert np.abs(A @ coef - s.height_um.ravel()).max() < 1e-3              # exactly a plane (float32)
    assert s.mask.all() and s.params["slope_x"] == 0.15
    # it spans the whole sweep, so every fractional position between two slices occurs
    step = acq.z_um[1] - acq.z_um[0]
    frac = np.mod((s.height_um - acq.z_um[0]) / step, 1.0)
    assert np.ptp(s.height_um) > 10 * step
    assert np.histogram(frac, bins=10, range=(0, 1))[0].min() > 0.05 * frac.size
    # and its texture is fine and strong (broadband: local contrast at the pixel scale)
    a = s.albedo.astype(np.float64)
    assert np.median(np.abs(cv2.Laplacian(a, cv2.CV_64F)) / a) > 0.2


def test_sphere_is_a_spherical_cap():
    s = make_specimen("sphere", height=96, width=128)
    R, hc = s.params["sphere_radius_um"], s.params["cap_height_um"]
    assert (R, hc) == (450.0, 180.0)
    H, W = s.shape
    y, x = np.mgrid[:H, :W].astype(np.float64)
    r2 = ((x - (W - 1) / 2) ** 2 + (y - (H - 1) / 2) ** 2) * s.pixel_um ** 2
    inner = r2 < (0.9 * s.params["base_radius_um"]) ** 2
    # every point lies on the sphere of radius R centred R - hc below the stage (up to the micro-relief)
    dist = np.sqrt(r2[inner] + (s.height_um[inner] + (R - hc)) ** 2)
    assert np.abs(dist - R).max() < 2.0 and (dist - R).std() < 0.3
    assert s.height_um.max() == pytest.approx(hc, abs=0.5)
    assert np.array_equal(s.mask, r2 < s.params["base_radius_um"] ** 2)


def test_extra_specimens_keep_the_reference_set_and_seeds():
    assert SPECIMENS == ("screw", "letter", "chip", "dome") and EXTRA_SPECIMENS == ("slanted", "sphere")
    with pytest.raises(ValueError, match="slanted"):
        make_specimen("spoon")


# ---------------------------------------------------------------------------------------------
# defaults, cases, CLI
# ---------------------------------------------------------------------------------------------
def test_explicit_defaults_change_nothing():
    a = simulate("letter", **SMALL, seed=5)
    b = simulate("letter", **SMALL, seed=5, n_exposures=5, stops=2.0, response="gamma", black_level=0.0, bits=8,
                 vignetting=0.0, prnu=0.0, light="coaxial", psf="gaussian", textureless=None)
    np.testing.assert_array_equal(frames_of(a), frames_of(b))
    np.testing.assert_array_equal(a.radiance, b.radiance)
    assert a.pixel_gain is None and a.vignetting is None and a.flat_field is None
    assert not {"light", "psf", "vignetting", "textureless", "bracket"} & set(a.params)


@pytest.mark.parametrize("name", list(cases(extra=True)))
def test_every_case_has_its_hdr_and_plain_acquisition(name):
    kw = dict(height=48, width=64, n_slices=3, seed=0)
    hdr = simulate_case(name, "screw", **kw)
    plain = simulate_case(name, "screw", mode="auto", **kw)
    assert plain.n_exposures == 1 and len(plain.exposures_s) == 3
    assert hdr.n_exposures == cases(extra=True)[name].get("n_exposures", 5)
    np.testing.assert_array_equal(hdr.radiance, plain.radiance)           # the same scene in both modes
    np.testing.assert_array_equal(hdr.height_um, plain.height_um)
    # the case differs from the default acquisition
    base = simulate("screw", **kw)
    assert hdr.params != base.params


def test_required_cases_and_their_settings():
    c = cases()
    assert list(c)[:6] == ["bracket4_3stops", "s_curve_black", "ring_light", "pillbox", "textureless",
                           "vignette_prnu"]
    assert c["bracket4_3stops"] == dict(n_exposures=4, stops=3.0)
    assert c["s_curve_black"]["black_level"] == 12.0
    c["pillbox"]["psf"] = "x"                                             # a copy: the table is safe
    assert cases()["pillbox"]["psf"] == "pillbox"
    with pytest.raises(ValueError, match="sets"):
        simulate_case("pillbox", "dome", psf="gaussian")


def test_write_case_and_the_cli(tmp_path):
    from hdrsff import cli

    hdr, plain = write_case("bracket4_3stops", "dome", tmp_path / "c", height=48, width=64, n_slices=3)
    with open(hdr, newline="") as fh:
        assert len(list(csv.reader(fh))) - 1 == 3 * 4
    with open(plain, newline="") as fh:
        assert len(list(csv.reader(fh))) - 1 == 3
    try:
        cli.main(["simulate", "sphere", "-o", str(tmp_path / "s"), "--width", "64", "--height", "48", "--slices",
                  "3", "--case", "s_curve_black", "--n-exposures", "3", "--stops", "2.5", "--psf", "pillbox"])
    except SystemExit as e:
        assert e.code in (0, None)
    scene = json.loads((tmp_path / "s" / "truth" / "scene.json").read_text(encoding="utf-8"))
    assert scene["specimen"] == "sphere" and scene["camera"]["response_shape"] == "s_curve"
    assert scene["camera"]["black_level_dn"] == 12.0 and scene["psf"] == "pillbox"
    assert scene["exposures_s"] == pytest.approx(bracket_exposures(3, 2.5))
