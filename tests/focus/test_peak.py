"""Sub-slice peak: the periodic bias of the fitted offset and its equalisation (hdrsff.focus.peak)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import hdrsff.focus.peak as PK
from hdrsff.focus.depth import argmax_z, estimate_depth, interpolate_peak
from hdrsff.pipeline import focus_volume_of

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from peak_bias import bias_curve, slanted_plane  # noqa: E402


@pytest.fixture(scope="module", params=[1.0, 1.6])
def plane(request):
    st, truth = slanted_plane(request.param, shape=(64, 320))
    vol = focus_volume_of(st, "SML", 9, "edge")
    m = np.zeros(truth.shape, bool)
    m[10:-10, 10:-10] = True
    return request.param, vol, truth, m


def _plane_bias(vol, truth, m, eq):
    idx = argmax_z(vol)[0]
    sub = interpolate_peak(vol, idx)[0]  # the raw fit
    if eq:
        p = vol.shape[0]
        sub = PK.equalise_offsets(sub, (idx > 0) & (idx < p - 1), p)[0]
    return bias_curve(sub, truth, m)


def test_slanted_plane_has_no_terraces(plane):
    """The true surface is spread evenly over the phase: |median bias| <= 0.05 slices in every bin."""
    k, vol, truth, m = plane
    b0, e0 = _plane_bias(vol, truth, m, False)
    b1, e1 = _plane_bias(vol, truth, m, True)
    assert b0 > 0.08, f"blur {k}: the Gaussian fit's bias {b0:.3f} (the test's premise)"
    assert b1 <= 0.05, f"blur {k}: bias {b0:.3f} -> {b1:.3f} slices"
    assert e1 < e0


def test_estimator_on_the_plane_equals_the_interpolation(plane):
    k, vol, truth, m = plane
    r = estimate_depth(vol, None, fill=False)
    b, _ = bias_curve(r.subslice, truth, m & r.reliable)
    assert b <= 0.05


def test_identity_on_an_unbiased_estimator():
    """Exact sub-slice positions of a smooth surface (no bias): the map stays within noise of identity."""
    h, w, p = 96, 320, 14
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    truth = 3.0 + 6.0 * xx / w + 1.5 * np.sin(yy / 20.0)
    rng = np.random.default_rng(0)
    sub = (truth + rng.normal(0, 0.03, truth.shape)).astype(np.float32)
    out, mp = PK.equalise_offsets(sub, np.ones(sub.shape, bool), p)
    assert not mp.is_identity  # evidence enough: it did estimate a map
    assert np.abs(mp.bias()).max() < 0.02
    assert np.abs(out - sub).max() < 0.02


def test_corrects_a_known_periodic_bias_without_truth():
    """A synthetic bias b(f) = -a sin(2 pi f) / (2 pi) on an exact plane is removed to < 0.01 slices."""
    h, w, p = 96, 320, 14
    xx = np.mgrid[0:h, 0:w][1].astype(np.float32)
    truth = (3.0 + 7.0 * xx / w).astype(np.float32)
    f = truth - np.floor(truth)
    est = truth - 0.6 * np.sin(2 * np.pi * f) / (2 * np.pi)  # monotone: 1 + b' = 1 - 0.6 cos >= 0.4
    # a little noise, as every real estimate has (a noise-free plane on a pixel grid has lumpy phases)
    est = est + np.random.default_rng(2).normal(0, 0.02, est.shape)
    out, mp = PK.equalise_offsets(est.astype(np.float32), np.ones(est.shape, bool), p)
    assert np.abs(mp.bias()).max() > 0.08
    # the recovered bias map matches the applied one at the bin edges, to noise
    want = -0.6 * np.sin(2 * np.pi * mp.cdf) / (2 * np.pi)  # b = g - f at g = edge, f = cdf
    np.testing.assert_allclose(mp.bias(), want, atol=0.015)
    e_before = np.median(np.abs(est - truth))
    assert np.median(np.abs(out - truth)) < 0.5 * e_before


def test_strong_bias_on_a_gentle_slope_is_removed():
    """A gentle plane (0.0105 slices/px, as independent_sim's letter card) whose estimates lock onto the
    slices (``1 + b'`` down to 0.4): its treads are nearly flat even smoothed over the slope window, so
    a selection by the smoothed slope that left them out would count the risers only (with
    ``MIN_SLOPE = 0.01`` the terrace doubled, 0.096 -> 0.200).  Every phase counts: <= 0.03 slices."""
    h, w, p = 96, 320, 8
    xx = np.mgrid[0:h, 0:w][1].astype(np.float32)
    truth = (0.6 + 0.0105 * xx).astype(np.float32)
    f = truth - np.floor(truth)
    est = truth - 0.6 * np.sin(2 * np.pi * f) / (2 * np.pi)
    est = (est + np.random.default_rng(3).normal(0, 0.05, est.shape)).astype(np.float32)
    b0, _ = bias_curve(est, truth, np.ones(est.shape, bool))
    out, mp = PK.equalise_offsets(est, np.ones(est.shape, bool), p)
    b1, _ = bias_curve(out, truth, np.ones(est.shape, bool))
    assert b0 > 0.08, b0
    assert b1 <= 0.03, f"terrace {b0:.3f} -> {b1:.3f} slices"


def test_map_is_monotone_odd_and_fixes_samples_and_midpoints():
    h, w, p = 96, 320, 14
    xx = np.mgrid[0:h, 0:w][1].astype(np.float32)
    truth = 3.0 + 7.0 * xx / w
    est = (truth - 0.5 * np.sin(2 * np.pi * truth) / (2 * np.pi)).astype(np.float32)
    mp = PK.offset_mapping(est, np.ones(est.shape, bool), p)
    assert np.all(np.diff(mp.cdf) > 0)
    np.testing.assert_allclose(mp.cdf + mp.cdf[::-1], 1.0, atol=1e-12)
    assert mp.cdf[0] == 0 and mp.cdf[-1] == 1
    np.testing.assert_allclose(mp.cdf[len(mp.cdf) // 2], 0.5, atol=1e-12)


def test_no_evidence_gives_the_identity():
    """Independent random peaks (no smooth surface) or a flat plateau: nothing to equalise on."""
    rng = np.random.default_rng(1)
    p = 11
    noise = rng.uniform(1.2, p - 2.2, (60, 80)).astype(np.float32)
    assert PK.offset_mapping(noise, np.ones(noise.shape, bool), p).is_identity
    flat = np.full((60, 80), 4.3, np.float32) + rng.normal(0, 0.01, (60, 80)).astype(np.float32)
    assert PK.offset_mapping(flat, np.ones(flat.shape, bool), p).is_identity


def test_exact_gaussian_curves_of_a_smooth_surface_are_recovered():
    """The fit's own family (a sampled Gaussian in z): exact vertices without the equalisation."""
    h, w, p = 64, 256, 12
    xx = np.mgrid[0:h, 0:w][1].astype(np.float64)
    mu = 2.5 + 6.0 * xx / w
    k = np.arange(p, dtype=np.float64)[:, None, None]
    vol = (np.exp(-0.5 * ((k - mu) / 1.0) ** 2) + 1e-6).astype(np.float32)
    old = PK.EQUALISE
    PK.EQUALISE = False
    try:
        sub = interpolate_peak(vol, argmax_z(vol)[0], support=1)[0]
    finally:
        PK.EQUALISE = old
    np.testing.assert_allclose(sub, mu, atol=2e-3)


DOME = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "independent_sim" / "screw"


def test_independent_screw_bias_not_worse():
    """On independent_sim's screw (smooth threads) the equalised bias stays <= 0.05 slices."""
    if not (DOME / "hdr.csv").is_file():
        pytest.skip("independent_sim not found")
    from peak_bias import _sim_volume

    vol, z, kw, truth, mask = _sim_volume("screw")
    r = estimate_depth(vol, z, **kw)
    b, _ = bias_curve(r.subslice, truth, mask & r.reliable)
    assert b <= 0.05
