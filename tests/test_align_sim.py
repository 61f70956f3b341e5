"""Issue 5 "Must show" on the simulator: slice alignment of deep, specular specimens.

Stacks from :func:`hdrsff.simulate.acquire.simulate` (512 x 384 px, 14 slices over the whole
relief, HDR brackets; defocus up to 8 px, specular highlights that bloom out of focus) with stage
drift up to 10 px and a magnification change of 0.25 % per slice
(``simulate(..., drift_px=10, magnification=0.0025, supersample=2)``: the optics rendered on a
grid twice as fine and integrated over the camera pixels, so that the drift does not resample
the camera image itself; the true maps are ``slice_affine`` in the acquisition parameters, the
convention of ``Alignment.matrices``).

* the recovered maps are within 0.2 px of the truth at every corner of every slice --
  :func:`hdrsff.align.estimate_alignment` given the linear radiance, and through
  :func:`hdrsff.reconstruct`;
* aligning a stack that does not drift costs at most 2 % of depth RMSE;
* depth RMSE of the drifting stack, aligned, within 10 % of the same stack without drift, over
  the pixels every slice covers (outside them some slices have no data); the estimated maps
  serve depth as well as the true ones.

The whole file takes about 70 s on 2 cores.
"""
from __future__ import annotations

import numpy as np
import pytest

import hdrsff
from hdrsff import align as al
from hdrsff.align import corner_error, coverage_mask, estimate_alignment

H, W = 384, 512
DRIFT_PX, MAGNIFICATION = 10.0, 0.0025
TOL_PX = 0.2  # issue 5: recovered transforms within 0.2 px of the truth


def _max_corner_error(matrices, truth, shape):
    return max(corner_error(m, t, shape) for m, t in zip(matrices, truth))


@pytest.fixture(scope="module", params=["screw", "dome"])
def sim(request, tmp_path_factory):
    """(name, undrifted manifest, drifted manifest, true maps, true height, slice step)."""
    from hdrsff.simulate.acquire import simulate, write_acquisition

    name = request.param
    root = tmp_path_factory.mktemp(f"align_sim_{name}")
    still = simulate(name, height=H, width=W, seed=0, supersample=2)
    drift = simulate(name, height=H, width=W, seed=0, drift_px=DRIFT_PX, magnification=MAGNIFICATION, supersample=2)
    write_acquisition(still, root / "still")
    write_acquisition(drift, root / "drift")
    truth = np.asarray(drift.params["slice_affine"], np.float64)
    dz = float(np.mean(np.diff(still.z_um)))
    return name, root / "still" / "manifest.csv", root / "drift" / "manifest.csv", truth, \
        np.asarray(still.specimen.height_um, np.float64), dz


@pytest.fixture(scope="module")
def runs(sim):
    """Depth RMSE (in slices) of the reconstructions the tests compare, and their alignments."""
    name, still, drift, truth, height, dz = sim
    covered = coverage_mask(truth, (H, W))  # pixels that every slice of the drifting stack sees

    def rmse(r):
        return float(np.sqrt(np.mean((np.asarray(r.depth, np.float64) - height)[covered] ** 2)) / dz)

    r_still = hdrsff.reconstruct(still, align=False)
    r_still_aligned = hdrsff.reconstruct(still, align=True, align_still_px=None)  # aligned whatever it finds
    r_still_default = hdrsff.reconstruct(still)
    r_drift = hdrsff.reconstruct(drift, align=True)
    return {"still": rmse(r_still), "still_aligned": rmse(r_still_aligned), "drift": rmse(r_drift),
            "still_default": r_still_default, "drift_params": r_drift.params,
            "still_alignment": r_still_aligned.alignment, "drift_alignment": r_drift.alignment, "rmse": rmse}


def test_transforms_within_0_2_px_given_the_radiance(sim):
    """estimate_alignment on the slices SFF measures, registering on their linear radiance."""
    from hdrsff import io as hio
    from hdrsff.pipeline import load_focus_stack

    name, _, drift, truth, _, _ = sim
    fs = load_focus_stack(hio.load_stack(drift))
    a = estimate_alignment(fs.grey, linear=fs.hdr.radiance)
    err = _max_corner_error(a.matrices, truth, (H, W))
    assert err <= TOL_PX, f"{name}: {err:.3f} px"
    assert all(p["method"] == "lk" for p in a.pairs) and not a.notes
    # the magnification of every slice to 3e-4
    np.testing.assert_allclose(a.scale, np.sqrt(np.abs(np.linalg.det(truth[:, :, :2]))), atol=3e-4)


def test_reconstruct_registers_on_radiance(sim, runs):
    """Through the pipeline: needs ``reconstruct`` to pass the HDR radiance to
    ``estimate_alignment(..., linear=...)`` (registered on the tone-mapped slices instead, the
    maps are off by 0.5-1 px)."""
    name, _, _, truth, _, _ = sim
    err = _max_corner_error(runs["drift_alignment"].matrices, truth, (H, W))
    assert err <= TOL_PX, f"{name}: {err:.3f} px"
    still = _max_corner_error(runs["still_alignment"].matrices, np.repeat(np.eye(2, 3)[None], len(truth), 0), (H, W))
    assert still <= TOL_PX, f"{name} without drift: {still:.3f} px"


def test_aligning_a_still_stack_costs_at_most_2_percent(runs):
    assert runs["still_aligned"] <= 1.02 * runs["still"]


def test_defaults_leave_a_still_stack_alone_and_align_a_drifting_one(sim, runs):
    """At defaults the quick registration finds the still stack still (nothing resampled: the
    depth is that of ``align=False``) or aligns it within the tolerance; the drifting one moves."""
    name, _, _, truth, _, _ = sim
    d = runs["still_default"]
    if d.alignment is None:  # within the tolerance, or a fitted motion the still test finds insignificant
        assert d.params["align_motion_px"] <= al.STILL_PX or d.params["align_reason"].startswith("still: fitted"), \
            d.params
    else:
        assert d.params["align_motion_px"] <= 0.5, d.params
    if d.alignment is None:
        assert runs["rmse"](d) == pytest.approx(runs["still"], rel=1e-6)
    moving = _max_corner_error(truth, np.repeat(np.eye(2, 3)[None], len(truth), 0), (H, W))
    assert runs["drift_params"]["align"] and runs["drift_params"]["align_motion_px"] == pytest.approx(moving, abs=0.2)


def test_depth_of_drifting_stack_within_10_percent(runs):
    assert runs["drift"] <= 1.10 * runs["still"], f"x{runs['drift'] / runs['still']:.3f}"


def test_estimated_maps_serve_depth_as_well_as_the_true_ones(sim, runs, monkeypatch):
    """What depth RMSE the drift adds is not the alignment's: with the true maps the drifting
    stack reconstructs no better."""
    name, _, drift, truth, _, _ = sim
    if name != "screw":
        pytest.skip("run on the screw only (4 s), where the drift costs most")
    estimate = al.estimate_alignment

    def true_maps(images, **kw):
        a = estimate(images, **kw)
        a.matrices = truth.copy()
        a.coverage = coverage_mask(truth, (H, W))
        return a

    monkeypatch.setattr("hdrsff.align.motion.estimate_alignment", true_maps)  # what align_if_moving calls
    with_truth = runs["rmse"](hdrsff.reconstruct(drift, align=True))
    assert runs["drift"] <= 1.03 * with_truth, f"estimated {runs['drift']:.4f} vs true maps {with_truth:.4f}"
