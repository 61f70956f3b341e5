"""A simulated microscope that renders one frame at a time: any stage z, any exposure.

:func:`~.acquire.simulate` renders a whole acquisition at once; :class:`Microscope` holds the same
model -- specimen, coaxial reflectance, thin-lens defocus (:class:`~.optics.BlurLadder`), lamp,
camera -- and renders the frame a camera would take with the stage at ``z_um`` and the shutter open
``t_s`` seconds (:meth:`Microscope.frame`).  Built with the same arguments, it makes the frames of
:func:`~.acquire.simulate`'s default bracket acquisition at the same z (same specimen, irradiance and
defocus; other noise draws), so a capture driven through it (:mod:`hdrsff.acquire`) can be scored
against the same truth.
"""
from __future__ import annotations

import numpy as np

from .acquire import (HIGHLIGHT_EXPOSURE_S, HIGHLIGHT_HEADROOM_STOPS, HIGHLIGHT_PERCENTILE, _luma)
from .camera import Camera
from .optics import BlurLadder, coaxial_radiance, defocus_sigma, surface_cos
from .specimens import Specimen, make_specimen

__all__ = ["Microscope"]


class Microscope:
    """The simulator's specimen under a microscope, rendered for a stage position and an exposure.

    Parameters
    ----------
    name : specimen (:data:`~.specimens.ALL_SPECIMENS`).
    height, width, seed, noise, max_blur_px : as :func:`~.acquire.simulate`: the image size, the seed of
        the specimen and of the camera noise, the noise scale, and the defocus (sigma ``max_blur_px`` at
        a defocus of the specimen's whole height range).
    n_ref_slices : the lamp is set as :func:`~.acquire.simulate` sets it ("highlights": the 99.9th
        luminance percentile of the brightest of these slices, spread over the specimen's height
        range, one stop below white at the shortest default exposure), so that its default bracket
        holds the scene.
    """

    def __init__(self, name: str = "screw", *, height: int = 384, width: int = 512, seed: int = 0,
                 noise: float = 1.0, max_blur_px: float = 8.0, n_ref_slices: int = 14):
        self.specimen: Specimen = make_specimen(name, height=height, width=width, seed=seed)
        self.camera = Camera(noise=float(noise))
        h = self.specimen.height_um
        self.z_range_um = (float(h.min()), float(h.max()))
        span = max(self.z_range_um[1] - self.z_range_um[0], 1e-9)
        self.kappa = float(max_blur_px) / span  # px of sigma per um of defocus
        cos_t = surface_cos(h, self.specimen.pixel_um)
        scene = coaxial_radiance(self.specimen.albedo, self.specimen.specular, self.specimen.roughness, cos_t,
                                 irradiance=1.0)
        # the ladder reaches the defocus of a stage one whole height range beyond either end
        self._ladder = BlurLadder.build(scene, self.kappa * 2.0 * span)
        ref = np.linspace(self.z_range_um[0], self.z_range_um[1], int(n_ref_slices))
        step = max(1, int(np.sqrt(h.size / 65536.0)))
        bright = max(float(np.percentile(_luma(self._render(z))[::step, ::step], HIGHLIGHT_PERCENTILE)) for z in ref)
        x_high = self.camera.x_white * 2.0 ** (-HIGHLIGHT_HEADROOM_STOPS)
        self.irradiance = x_high / (max(bright, 1e-20) * HIGHLIGHT_EXPOSURE_S)
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED, 7]))

    @property
    def shape(self) -> tuple[int, int]:
        return self.specimen.shape

    def _render(self, z_um: float) -> np.ndarray:
        """Radiance leaving the specimen as imaged with the focal plane at ``z_um`` (lamp at 1)."""
        return self._ladder.render(defocus_sigma(self.specimen.height_um, float(z_um), self.kappa))

    def radiance(self, z_um: float) -> np.ndarray:
        """The irradiance on the sensor (float32 (H, W)) with the stage at ``z_um``."""
        return (self._render(z_um) * np.float32(self.irradiance)).astype(np.float32)

    def frame(self, z_um: float, t_s: float) -> np.ndarray:
        """The uint8 frame the camera records with the stage at ``z_um`` and exposure ``t_s`` seconds."""
        return self.camera.expose(self.radiance(z_um), float(t_s), self._rng)
