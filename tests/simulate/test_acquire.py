"""Simulator: the supersampled render that drift studies need."""
import numpy as np
import pytest


def test_supersampled_drift_does_not_blur_the_texture():
    """``supersample=2``: the warp of a drifting stage is applied on the fine render grid, then each
    camera pixel integrates its area, so a half-pixel shift keeps the texture's high-frequency
    energy; at ``supersample=1`` the camera image itself is Lanczos-resampled and loses it."""
    import cv2

    from hdrsff.simulate.acquire import simulate

    shift = np.repeat(np.eye(2, 3)[None], 3, axis=0)
    shift[[0, 2], :, 2] = 0.5  # slices 0 and 2 half a pixel off; slice 1 (the reference) not

    def energy_ratio(ss):
        still = simulate("dome", height=96, width=128, n_slices=3, noise=0.0, seed=3, supersample=ss, irradiance=1.0)
        moved = simulate("dome", height=96, width=128, n_slices=3, noise=0.0, seed=3, supersample=ss, irradiance=1.0,
                         slice_affine=shift)

        def e(r):
            return float(np.mean(cv2.Laplacian(np.ascontiguousarray(r), cv2.CV_32F)[8:-8, 8:-8] ** 2))

        np.testing.assert_array_equal(moved.radiance[1], still.radiance[1])  # the reference is not warped
        return e(moved.radiance[0]) / e(still.radiance[0])

    assert energy_ratio(2) > 0.9
    assert energy_ratio(1) < 0.8


def test_supersampled_truth_is_the_pixel_average():
    from hdrsff.simulate.acquire import simulate
    from hdrsff.simulate.specimens import default_pixel_um, make_specimen

    acq = simulate("screw", height=48, width=64, n_slices=3, noise=0.0, seed=1, supersample=2)
    fine = make_specimen("screw", height=96, width=128, seed=1, pixel_um=default_pixel_um(64) / 2)
    want = fine.height_um.reshape(48, 2, 64, 2).mean(axis=(1, 3))
    np.testing.assert_allclose(acq.specimen.height_um, want, rtol=1e-5, atol=1e-4)
    assert acq.specimen.pixel_um == default_pixel_um(64) and acq.params["supersample"] == 2
    with pytest.raises(ValueError, match="supersample"):
        simulate("screw", height=48, width=64, n_slices=3, supersample=0)
