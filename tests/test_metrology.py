"""hdrsff.metrology: closed forms on analytic surfaces, the Gaussian filter's transmission, and agreement
with an independent implementation (surfalize, GPL-3: a test-only reference, never imported by the
library); hdrsff measure on a reconstruction."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from hdrsff import metrology as M

N, PX = 512, 0.5  # 512 x 512 px of 0.5 um


def _grid():
    yy, xx = np.mgrid[0:N, 0:N].astype(np.float64)
    return xx * PX, yy * PX


def test_sinusoid_closed_forms_within_half_a_percent():
    """z = A sin(2 pi x / lambda), 8 whole periods: Sa = 2A/pi, Sq = A/sqrt 2, Sz = 2A, Ssk = 0, Sku = 1.5,
    Sdq = 2 pi A / (lambda sqrt 2)."""
    x, _ = _grid()
    a, lam = 2.0, N * PX / 8
    z = a * np.sin(2 * np.pi * x / lam)
    p = M.measure(z, PX, form="none")
    assert p["Sa"] == pytest.approx(2 * a / np.pi, rel=0.005)
    assert p["Sq"] == pytest.approx(a / math.sqrt(2), rel=0.005)
    assert p["Sz"] == pytest.approx(2 * a, rel=0.005)
    assert abs(p["Ssk"]) < 1e-3 and p["Sku"] == pytest.approx(1.5, rel=0.005)
    assert p["Sdq"] == pytest.approx(2 * np.pi * a / lam / math.sqrt(2), rel=0.005)


def test_plane_and_sphere_vanish_after_their_form_removal():
    x, y = _grid()
    plane = 3.0 + 0.02 * x - 0.05 * y
    p = M.measure(plane, PX, form="plane")
    assert p["Sq"] < 1e-9 and p["Sdr"] < 1e-9
    r, cx, cy = 400.0, 120.0, 140.0  # a spherical cap of radius 400 um
    cap = np.sqrt(r * r - (x - cx) ** 2 - (y - cy) ** 2) - 300.0
    sq_plane = M.measure(cap, PX, form="plane")["Sq"]
    assert sq_plane > 5.0
    assert M.measure(cap, PX, form="sphere")["Sq"] < 1e-6
    assert M.measure(cap + plane, PX, form="poly2")["Sq"] < 0.05 * sq_plane  # a quadratic takes > 95 % of it


def test_a_cylinder_vanishes_after_its_form_removal_along_either_axis():
    x, y = _grid()
    for u, c in ((y, 100.0), (x, 140.0)):  # axis along x, then along y
        shaft = np.sqrt(300.0 ** 2 - (u - c) ** 2) - 250.0
        assert M.measure(shaft, PX, form="plane")["Sq"] > 5.0
        assert M.measure(shaft, PX, form="cylinder")["Sq"] < 1e-6


def test_gaussian_noise_skewness_and_kurtosis():
    z = np.random.default_rng(0).normal(0.0, 0.3, (N, N))
    p = M.height_parameters(z)
    assert p["Sq"] == pytest.approx(0.3, rel=0.01)
    assert abs(p["Ssk"]) < 0.02 and p["Sku"] == pytest.approx(3.0, abs=0.05)


def test_a_step_gives_its_height_in_sz_and_sq():
    x, _ = _grid()
    z = np.where(x < N * PX / 2, 0.0, 5.0)  # a 5 um step, half the field each side
    p = M.measure(z, PX, form="none")
    assert p["Sz"] == pytest.approx(5.0, rel=1e-9) and p["Sq"] == pytest.approx(2.5, rel=1e-9)


@pytest.mark.parametrize("edge", ["normalised", "reflect"])
def test_gaussian_filter_transmits_half_the_amplitude_at_its_nesting_index(edge):
    """ISO 16610-61: a sinusoid of wavelength equal to the nesting index keeps 50 % (+-1 %) of its
    amplitude in the mean surface; at 10 x the index, ~100 %; at 1/3, ~0."""
    x, _ = _grid()
    lc = 16.0
    for lam, want, tol in ((lc, 0.5, 0.01), (10 * lc, 1.0, 0.02), (lc / 3, 0.0, 0.01)):
        z = np.sin(2 * np.pi * x / lam)
        f = M.gaussian_filter(z, lc, PX, edge=edge)
        inner = f[N // 2, 100:N - 100]  # away from the edges
        assert (inner.max() - inner.min()) / 2 == pytest.approx(want, abs=tol), lam
    assert M.gaussian_sigma_px(lc, PX) == pytest.approx(lc / PX * math.sqrt(math.log(2)) / (math.pi * math.sqrt(2)))


def test_masked_pixels_are_left_out():
    rng = np.random.default_rng(2)
    z = rng.normal(size=(64, 64))
    m = np.ones(z.shape, bool)
    m[:, :20] = False
    z2 = z.copy()
    z2[:, :20] = 1e6  # whatever lies outside the mask does not count
    assert M.measure(z2, 1.0, m, form="plane") == pytest.approx(M.measure(z, 1.0, m, form="plane"))
    assert M.measure(z, 1.0, m)["fraction_used"] == pytest.approx(44 / 64)


def _surfaces():
    from scipy.ndimage import gaussian_filter

    x, y = _grid()
    rough = gaussian_filter(np.random.default_rng(1).normal(size=(N, N)), 3) * 2 + 0.01 * x + 0.02 * y
    sine = 1.5 * np.sin(2 * np.pi * x / 37.0) * np.cos(2 * np.pi * y / 53.0) + 0.003 * x
    from hdrsff.pipeline import reconstruct
    from hdrsff.simulate import simulate, write_acquisition
    import tempfile, warnings
    with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        acq = simulate("chip", height=192, width=256, n_slices=14)
        chip = reconstruct(write_acquisition(acq, d) / "manifest.csv").depth.astype(np.float64)
    return {"rough": (rough, PX), "sinusoid": (sine, PX), "reconstructed chip": (chip, float(acq.specimen.pixel_um))}


@pytest.fixture(scope="module")
def surfaces():
    return _surfaces()


PARAMS = ("Sa", "Sq", "Sp", "Sv", "Sz", "Ssk", "Sku", "Sdq", "Sdr")


@pytest.mark.parametrize("name", ["rough", "sinusoid", "reconstructed chip"])
@pytest.mark.parametrize("l_cut", [None, 25.0])
def test_agrees_with_surfalize_within_1_percent(surfaces, name, l_cut):
    """The same form removal (least-squares plane) and, where given, the same L-filter (Gaussian,
    reflected at the edges): every parameter within 1 %."""
    surfalize = pytest.importorskip("surfalize")
    z, px = surfaces[name]
    mine = M.measure(z, px, form="plane", l_cutoff_um=l_cut, edge="reflect")
    s = surfalize.Surface(z.copy(), px, px)
    s.level(inplace=True)
    if l_cut is not None:
        s.filter("highpass", l_cut, inplace=True)
    for k in PARAMS:
        ref = float(getattr(s, k)())
        assert mine[k] == pytest.approx(ref, rel=0.01, abs=1e-9), (name, k, mine[k], ref)


def test_hdrsff_measure_prints_the_table_and_writes_json(tmp_path):
    from hdrsff.surface import write_height_tiff

    x, _ = _grid()
    z = (2.0 * np.sin(2 * np.pi * x / (N * PX / 8))).astype(np.float32)
    write_height_tiff(tmp_path / "depth.tiff", z, PX)
    p = subprocess.run([sys.executable, "-m", "hdrsff", "measure", str(tmp_path / "depth.tiff"), "--form", "none",
                        "--json", str(tmp_path / "m.json")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    got = json.loads((tmp_path / "m.json").read_text())
    assert got["pixel_size_um"] == pytest.approx(PX) and got["pixel_size_from"] == "TIFF resolution"
    assert got["Sa"] == pytest.approx(4.0 / np.pi, rel=0.005) and "Sdr" in p.stdout
    bad = subprocess.run([sys.executable, "-m", "hdrsff", "measure", str(tmp_path / "depth.tiff"), "--form", "cube"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--form must be one of" in bad.stderr and "Traceback" not in bad.stderr


def test_step_height_along_a_line_on_a_tilted_noisy_step():
    """A 7.5 um step on a plane tilted 0.01 along the line, noise 0.05 um: the height within 1 % and
    its stated uncertainty consistent with the scatter (the error within 4 uncertainties)."""
    x, y = _grid()
    rng = np.random.default_rng(5)
    z = 0.01 * x + 0.003 * y + np.where(x > 128.0, 7.5, 0.0) + rng.normal(0, 0.05, x.shape)
    r = M.step_height(z, (100, 256, 412, 256), PX)  # pixels: the edge at x = 256 px
    assert r["height_um"] == pytest.approx(7.5, rel=0.01)
    assert r["uncertainty_um"] < 0.05 and abs(r["height_um"] - 7.5) < 4 * r["uncertainty_um"] + 1e-3
    assert r["slope"] == pytest.approx(0.01, abs=1e-3)
    assert M.step_height(z, (412, 256, 100, 256), PX)["height_um"] == pytest.approx(-r["height_um"], rel=1e-9)
    with pytest.raises(ValueError, match="leaves"):
        M.step_height(z, (100, 256, 700, 256), PX)


def test_areal_step_height_between_two_regions():
    x, y = _grid()
    z = 0.02 * x - 0.01 * y + np.where(y > 128.0, -3.0, 0.0)
    lower, upper = y > 140.0, y < 116.0
    r = M.step_height_areal(z, lower, upper, PX)
    assert r["height_um"] == pytest.approx(3.0, rel=1e-9) and r["uncertainty_um"] < 1e-9


def test_step_height_on_the_simulated_chip_within_1_percent_of_the_truth(tmp_path):
    """The simulated chip, 512 x 384, areal steps between regions eroded by 5 px (the edges left out), on
    the reconstruction against the same on the true height map: the die (180 um) above the leads
    (60 um) within 1 % (measured +0.62 %), and above the mould within 1 %."""
    import cv2
    import warnings

    from hdrsff.pipeline import reconstruct
    from hdrsff.simulate import simulate, write_acquisition

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        acq = simulate("chip", n_slices=14)
        rec = reconstruct(write_acquisition(acq, tmp_path / "acq") / "manifest.csv")
    h, px = acq.specimen.height_um, float(acq.specimen.pixel_um)
    k = np.ones((11, 11), np.uint8)
    die = cv2.erode((h > 170).astype(np.uint8), k).astype(bool)
    lead = cv2.erode(((h > 50) & (h < 70)).astype(np.uint8), k).astype(bool)
    true = M.step_height_areal(h, lead, die, px)["height_um"]
    got = M.step_height_areal(rec.depth, lead, die, px)
    assert true == pytest.approx(120.0, rel=0.01)
    assert got["height_um"] == pytest.approx(true, rel=0.01), (got, true)
    assert 0 < got["uncertainty_um"] < 0.1
    # the die's own edge: the die above the mould (textureless, dark: most of it is filled), on the
    # pixels the reconstruction marks reliable (12 % of the mould; its R test and its gates) only:
    # measured +0.32 %.  The R test alone (reliability.tiff >= the threshold) keeps 5 times as many
    # mould pixels and gives -3 %.
    reliable = rec.result.reliable
    mould = cv2.erode((np.abs(h) < 2).astype(np.uint8), k).astype(bool)
    true = M.step_height_areal(h, mould & reliable, die & reliable, px)["height_um"]
    got = M.step_height_areal(rec.depth, mould & reliable, die & reliable, px)
    assert true == pytest.approx(180.0, rel=0.01)
    assert got["height_um"] == pytest.approx(true, rel=0.01), (got, true)


def test_profile_parameters_of_a_sinusoid_and_its_waviness_removed():
    """Ra = 2A/pi, Rq = A/sqrt 2, Rz = 2A of a sinusoid of wavelength well below the cut-off; a long
    waviness (10 cut-offs) added to it is removed by the profile filter (its amplitude drops to ~0)."""
    t = np.arange(4000) * 0.5  # 2 mm at 0.5 um
    a, lam, lc = 1.2, 25.0, 250.0
    rough = a * np.sin(2 * np.pi * t / lam)
    p = M.profile_parameters(rough, 0.5, lc)
    assert p["Ra"] == pytest.approx(2 * a / np.pi, rel=0.005) and p["Rq"] == pytest.approx(a / math.sqrt(2), rel=0.005)
    assert p["Rz"] == pytest.approx(2 * a, rel=0.005) and p["sampling_lengths"] == 5
    wavy = rough + 20.0 * np.sin(2 * np.pi * t / (10 * lc))
    assert M.profile_parameters(wavy, 0.5, lc)["Rq"] == pytest.approx(a / math.sqrt(2), rel=0.02)
    assert M.profile_parameters(wavy, 0.5)["Rq"] > 5.0  # without the filter the waviness counts


def test_profile_along_a_line_reads_the_map():
    x, y = _grid()
    z = 0.1 * x + 0.2 * y
    t, h = M.profile(z, (10, 20, 110, 20), PX)
    assert t[-1] == pytest.approx(100 * PX) and np.allclose(h, 0.1 * (10 + t / PX) * PX + 0.2 * 20 * PX, atol=1e-4)


def test_reconstruct_measure_puts_the_parameters_in_summary_and_report(tmp_path):
    """hdrsff reconstruct --measure: summary.json's "metrology" is what hdrsff.metrology.measure gives on the
    written depth.tiff and mask.png (plane removed), and report.html shows the table."""
    import tifffile

    from hdrsff.metrics import read_mask
    from hdrsff.simulate import simulate, write_acquisition

    acq = simulate("screw", height=96, width=128, n_slices=6)
    man = write_acquisition(acq, tmp_path / "acq") / "manifest.csv"
    p = subprocess.run([sys.executable, "-m", "hdrsff", "reconstruct", str(man), "--out", str(tmp_path / "rec"),
                        "-q", "--measure", "--no-mesh"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    summary = json.loads((tmp_path / "rec" / "summary.json").read_text())
    got, px = summary["metrology"], float(summary["parameters"]["pixel_size_um"])
    assert got["pixel_size_um"] == px
    depth = tifffile.imread(tmp_path / "rec" / "depth.tiff")
    want = M.measure(depth, px, read_mask(tmp_path / "rec" / "mask.png"), form="plane")
    for k in PARAMS:
        assert got[k] == pytest.approx(want[k], rel=1e-6), k
    # reliable.png: the pixels whose depth was measured; measure on the specimen's measured pixels only
    reliable = read_mask(tmp_path / "rec" / "reliable.png")
    both = read_mask(tmp_path / "rec" / "mask.png") & reliable
    assert 0 < reliable.mean() < 1
    q = subprocess.run([sys.executable, "-m", "hdrsff", "measure", str(tmp_path / "rec" / "depth.tiff"),
                        "--mask", str(tmp_path / "rec" / "mask.png"), "--mask", str(tmp_path / "rec" / "reliable.png"),
                        "--json", str(tmp_path / "m.json")], capture_output=True, text=True, timeout=120)
    assert q.returncode == 0, q.stderr
    mj = json.loads((tmp_path / "m.json").read_text())
    assert mj["fraction_used"] == pytest.approx(float(both.mean()))
    assert mj["Sa"] == pytest.approx(M.measure(depth, px, both, form="plane")["Sa"], rel=1e-6)
    page = (tmp_path / "rec" / "report.html").read_text()
    assert 'id="metrology"' in page and f"{got['Sa']:.5g}" in page and 'data-plot="plot-material-ratio"' in page
    curve = got["material_ratio_curve"]
    assert len(curve["mr_percent"]) == 101 and curve["height_um"][0] == pytest.approx(got["Sp"], rel=1e-4)
    assert curve["height_um"][-1] == pytest.approx(-got["Sv"], rel=1e-4)


def test_functional_parameters_closed_forms_and_surfalize(surfaces):
    """A plane ramp has a uniform height distribution: its material ratio curve is the equivalent
    straight line itself (Sk = the ramp's height, Spk = Svk = 0, Smr1 = 0 %, Smr2 = 100 %); a sinusoid
    has the material ratio curve A cos(pi mr / 100) (Sk from its line over [0, 40] %, Smr(0) = 50 %);
    against surfalize within 1 % for Sk,
    Smr1, Smr2 (its Spk and Svk integrate the peak and dale areas to the nearest curve sample)."""
    x, _ = _grid()
    ramp = 0.01 * x
    f = M.functional_parameters(ramp)
    assert f["Sk"] == pytest.approx(float(ramp.max() - ramp.min()), rel=0.002)
    assert f["Spk"] < 1e-3 and f["Svk"] < 1e-3 and f["Smr1"] < 0.1 and f["Smr2"] > 99.9
    # z = A sin(2 pi x / lambda), whole periods: the material ratio curve is A cos(pi mr / 100), steepest in
    # its middle, so the least steep 40 % window is at an end, [0, 40] % (the first of the two); its
    # least-squares line gives Sk = 100 |slope|
    a = 1.5
    _, y = _grid()
    # a phase that changes from row to row (golden-ratio steps): the heights fill the distribution
    # instead of repeating the 64 values of one period
    sine = a * np.sin(2 * np.pi * x / 32.0 + 2 * np.pi * ((y / PX * 0.6180339887) % 1.0))
    t = np.linspace(0.0, 40.0, 4001)
    slope = np.polyfit(t, a * np.cos(np.pi * t / 100.0), 1)[0]
    fs = M.functional_parameters(sine)
    assert fs["Sk"] == pytest.approx(100 * abs(slope), rel=0.005)
    assert M.material_ratio(sine, 0.0) == pytest.approx(50.0, abs=0.5)
    surfalize = pytest.importorskip("surfalize")
    for name in ("rough", "sinusoid", "reconstructed chip"):
        z, px = surfaces[name]
        mine = M.functional_parameters(z)
        s = surfalize.Surface(z.copy(), px, px)
        for k in ("Sk", "Smr1", "Smr2"):
            assert mine[k] == pytest.approx(float(getattr(s, k)()), rel=0.01), (name, k)


def test_spatial_parameters_closed_form_and_surfalize():
    """A sinusoid along x alone: its autocorrelation (~ cos(2 pi tx / lambda)) falls to 0.2 along x and
    never along y: Sal is where the unbiased estimate of a row, by direct sums, falls to 0.2 (within
    0.5 %), and Str undefined (NaN: the slowest decay lies beyond the field). Isotropic and
    anisotropic rough surfaces: Sal and Str within 1 % of surfalize."""
    from scipy.ndimage import gaussian_filter

    x, _ = _grid()
    lam = 32.0  # 8 whole periods
    z = np.sin(2 * np.pi * x / lam)
    sp = M.spatial_parameters(z, PX)
    # the unbiased estimate of one row by direct sums (no FFT): where it falls to 0.2 of its peak
    row = z[0] - z[0].mean()
    r = np.array([np.mean(row[:N - k] * row[k:]) for k in range(40)])
    k = int(np.argmax(r <= 0.2 * r[0]))
    want = (k - 1 + (r[k - 1] - 0.2 * r[0]) / (r[k - 1] - r[k])) * PX
    assert want == pytest.approx(lam * math.acos(0.2) / (2 * math.pi), rel=0.02)  # ~ the cosine's
    assert sp["Sal"] == pytest.approx(want, rel=0.005)
    assert math.isnan(sp["Str"])
    surfalize = pytest.importorskip("surfalize")
    rng = np.random.default_rng(1)
    for sig in (4, (2, 10)):
        r = gaussian_filter(rng.normal(size=(N, N)), sig)
        mine = M.spatial_parameters(r, PX)
        s = surfalize.Surface(r.copy(), PX, PX)
        assert mine["Sal"] == pytest.approx(float(s.Sal()), rel=0.01)
        assert mine["Str"] == pytest.approx(float(s.Str()), rel=0.01)
    # a mask: the estimate over the valid pixels only
    m = np.ones(r.shape, bool)
    m[:, :100] = False
    assert M.spatial_parameters(np.where(m, r, 99.0), PX, m)["Sal"] == pytest.approx(
        M.spatial_parameters(r[:, 100:], PX)["Sal"], rel=1e-6)
