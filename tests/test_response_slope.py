"""The log-slope model of calibrate_debevec (model="slope") against cameras with a black level.

Cases are ``_camera.RESPONSE_CASES`` (focal-stack scenes, 6 slices of 120 x 160); the error is RMS in
stops over values 32..250 with the offset removed.  Bounds are the measured figures (seed 0) with a
margin of about 1.5x; the Debevec figures of the same brackets are 3-15x larger.
"""
from __future__ import annotations

import numpy as np
import pytest

from _camera import response_case, rms_stops
from hdrsff.response import calibrate_debevec


@pytest.mark.parametrize("name, bound", [("gamma_2st_5", 0.013), ("scurve_2st_5", 0.008),
                                         ("scurve_3st_4", 0.02)])
def test_slope_model_recovers_curves_with_a_black_level(name, bound):
    stacks, times, truth = response_case(name, 0)
    slope = rms_stops(calibrate_debevec(stacks, times, model="slope").log_exposure, truth, 32, 250)[0]
    deb = rms_stops(calibrate_debevec(stacks, times).log_exposure, truth, 32, 250)[0]
    print(f"{name}: slope {slope:.4f}, debevec {deb:.4f} stops")
    assert slope <= bound
    assert slope < 0.5 * deb


def test_slope_model_monotone_and_anchored():
    stacks, times, _ = response_case("scurve_3st_4", 1)
    g = calibrate_debevec(stacks, times, model="slope").log_exposure[:, 0]
    assert g[128] == pytest.approx(0.0, abs=1e-12)
    assert np.all(np.diff(g) > 0)
    with pytest.raises(ValueError, match="unknown model"):
        calibrate_debevec(stacks, times, model="nope")


@pytest.mark.parametrize("name, want", [("gamma_2st_5", "slope"), ("scurve_3st_4", "slope"),
                                        ("knee_2st_5", "debevec"), ("knee_1st_5", "debevec")])
def test_auto_takes_the_log_slope_curve_unless_it_misfits(name, want):
    """``model="auto"``: the log-slope curve on gamma and S-curves, Debevec's on a sharp knee 1-2 stops
    apart (outside the log-slope model, whose misfit there is 2-3 times the free-form curve's); its
    error is then the smaller of the two within 10 %."""
    from hdrsff.response import calibrate

    stacks, times, truth = response_case(name, 0)
    auto = calibrate(stacks, times, "auto")
    err = {m: rms_stops(calibrate_debevec(stacks, times, model=m).log_exposure, truth, 32, 250)[0]
           for m in ("debevec", "slope")}
    got = rms_stops(auto.log_exposure, truth, 32, 250)[0]
    assert auto.method == want
    assert got <= 1.1 * min(err.values()), (got, err)
