"""Optics of the simulated microscope: reflectance under coaxial light and thin-lens defocus.

Reflectance (coaxial / epi-illumination: the light arrives along the optical axis, so the
illumination, view and half-vector directions coincide and there are no cast shadows)::

    cos t   = 1 / sqrt(1 + |grad h|^2)                  (surface normal from the height map)
    L_diff  = E · albedo / pi · cos t                    (Lambert)
    L_spec  = E · ks · D(t) / (4 cos t)                  (Cook-Torrance microfacet BRDF x E cos t)
    D(t)    = exp(-tan^2 t / m_e^2) / (pi m_e^2 cos^4 t)  (Beckmann facet distribution, rms slope m_e)
    m_e^2   = m^2 + NA_ill^2 / 4

(Cook & Torrance 1982.) The finite illumination aperture NA_ill widens the lobe: for a perfect
mirror (m -> 0) a flat surface gives L = ks·E/(pi NA_ill^2) = ks·L_source, the radiance of the
lamp's image, as it must. Neglected: the Fresnel variation with angle (ks is the reflectance at
normal incidence) and Smith shadowing-masking (both matter only at grazing angles, where the
lobe is already negligible). Beckmann rather than GGX: its steep tail gives tilted polished metal
the black look it has under coaxial light. (With GGX and the same roughness the screw's 60°
flanks come out at 1/470 of the flat crests instead of 1/3400, and its dynamic range, P1 to P99,
at 2.9 decades instead of 4.4.) Flat polished metal is then 100-1000 x brighter than the diffuse
background, and 3-4 decades brighter than tilted metal: the dynamic range the paper's specimens
show.

Defocus: Pertuz's ``simblur`` model (``shared/spec/focus_measures.md`` §5.1): a space-variant
Gaussian PSF, gather form (each output pixel uses its own sigma), with
``sigma(x, y) = kappa · |z - h(x, y)|`` in pixels. The thin-lens geometric blur disc of a
microscope objective of numerical aperture NA has radius NA·|dz| in the object plane, and the
standard deviation of a uniform disc is half its radius, so ``kappa = NA / (2 · pixel_um)``
px/µm. Implementation: the image is blurred once at a ladder of sigma levels (separable
Gaussian, symmetric border as simblur), and every slice interpolates per pixel between the two
levels that bracket its own sigma, linearly in the *variance* (the mixture of the two kernels
then has exactly the second moment of simblur's sampled kernel of that sigma, which for
sigma < 0.5 px is much less than sigma^2: the kernel is then nearly a delta). Deviations from
simblur: the kernel is truncated at 4 sigma rather than at 1.25 sigma_max, and the two-level
interpolation replaces the exact per-pixel kernel (on white noise, the worst case, the error is
0.06 % of the image range on average and 1 % at worst).

Ring light (:func:`ring_radiance`): the light arrives from an annulus at polar angle theta_r
around the axis, evenly in azimuth. A micro-facet mirrors it into the (vertical) view when its
normal is the half vector of the view and one of the ring's directions, i.e. when its slope vector
is ``b (cos phi, sin phi)`` with ``b = tan(theta_r / 2)``. With the Beckmann facet slopes Gaussian
in slope space about the macro slope ``s`` (|s| = tan t) -- the coaxial lobe above is the case
b = 0 -- the azimuth average is a Rice-type integral::

    <exp(-|s - b e_phi|^2 / m_e^2)>_phi = exp(-(|s| - b)^2 / m_e^2) · I0e(2 |s| b / m_e^2)
    L_spec  = E' · ks · that / (pi m_e^2 cos^4(t - theta_r/2) · 4 cos t)
    L_diff  = E' · albedo / pi · <max(n·l, 0)>_phi          (clipped-cosine average, closed form)
    E'      = E / cos theta_r,   m_e^2 = m^2 + w^2 / 4     (w: half-width of the ring, radians)

(I0e = exp(-x) I0(x), the scaled modified Bessel function.) E is the irradiance the ring gives a
plane normal to the axis, so a flat matte surface has the same radiance under both lights. Flat
polished metal goes dark (its facets point at the camera, not at the ring); surfaces tilted by
theta_r / 2 light up. Neglected: cast shadows, the angular variation of Fresnel, masking.

Pillbox defocus (``psf="pillbox"``): the geometric-optics blur of a thin lens is a uniform disc of
radius ``R = NA·|dz|`` (object plane), which is ``R = 2 kappa |dz|`` px with the same kappa: the
disc's per-axis standard deviation is R / 2 = sigma, so both PSFs share the radius-vs-defocus law
and the second moment. The disc is integrated over each pixel's area (:func:`pillbox_kernel`); the
ladder then holds discs of radius 2 sigma_k and interpolates linearly in variance as above (the mix
of two discs 15 % apart in radius stands for the disc in between).

Vignetting (:func:`vignetting_map`): the natural cos^4 falloff of the irradiance off-axis,
``V = cos^4 theta = (1 + tan^2 theta)^-2`` with ``tan theta = a · r / r_corner`` (e.g. Ray,
*Applied Photographic Optics*, §"cos^4 law"); ``a`` is set by the strength, the relative loss at
the image corner: ``V(corner) = 1 - strength``.

Physical order (as in a real instrument): the light leaving the surface -- illumination times
reflectance, specular highlights included -- is what the defocus blurs; the camera then applies
exposure, noise, response and quantisation to the blurred irradiance (:mod:`.camera`).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["surface_cos", "coaxial_radiance", "ring_radiance", "defocus_sigma", "kappa_from_na", "BlurLadder",
           "space_variant_blur", "warp_affine", "pillbox_kernel", "vignetting_map", "PSFS", "LIGHTS"]

PSFS: tuple[str, ...] = ("gaussian", "pillbox")
"""Defocus point-spread functions: simblur's Gaussian, or the geometric-optics uniform disc."""

LIGHTS: tuple[str, ...] = ("coaxial", "ring")
"""Illuminations: coaxial (epi) light along the axis, or a ring light at an angle."""


def surface_cos(height_um: np.ndarray, pixel_um: float) -> np.ndarray:
    """cos of the angle between the surface normal and the optical axis, from the height map.

    Central differences (``np.gradient``) of ``height_um`` (µm) with pixel size ``pixel_um`` (µm).
    """
    gy, gx = np.gradient(np.asarray(height_um, dtype=np.float32), np.float32(pixel_um))
    return (1.0 / np.sqrt(1.0 + gx * gx + gy * gy)).astype(np.float32)


def coaxial_radiance(albedo, specular, roughness, cos_t, *, irradiance: float = 1.0,
                     illum_na: float = 0.05, specular_gain: float = 1.0,
                     diffuse_tint=None, specular_tint=None):
    """Radiance leaving the surface under coaxial light (see the module docstring for the formulas).

    Parameters
    ----------
    albedo, specular, roughness, cos_t : (H, W) float maps (Lambertian albedo, ks, Beckmann m, cos t).
    irradiance : illumination E at normal incidence (arbitrary radiometric unit; the camera's
        relative exposure is radiance x exposure time).
    illum_na : numerical aperture of the illumination cone (aperture diaphragm).
    specular_gain : scales ks (0 turns the specimen into a purely diffuse one: a low dynamic
        range control scene).
    diffuse_tint, specular_tint : optional (H, W, 3) RGB tints; then the result is (H, W, 3).

    Returns
    -------
    float32 radiance, (H, W) or (H, W, 3).
    """
    c = np.clip(np.asarray(cos_t, dtype=np.float32), 0.02, 1.0)
    c2 = c * c
    tan2 = (1.0 - c2) / c2
    m2 = np.asarray(roughness, dtype=np.float32) ** 2 + np.float32(illum_na * illum_na / 4.0)
    lobe = np.exp(-tan2 / m2) / (np.float32(4.0 * np.pi) * m2 * c2 * c2 * c)
    diff = np.asarray(albedo, dtype=np.float32) * c / np.float32(np.pi)
    spec = np.float32(specular_gain) * np.asarray(specular, dtype=np.float32) * lobe
    e = np.float32(irradiance)
    if diffuse_tint is None and specular_tint is None:
        return (e * (diff + spec)).astype(np.float32)
    dt = np.ones(c.shape + (3,), np.float32) if diffuse_tint is None else np.asarray(diffuse_tint, np.float32)
    st = np.ones(c.shape + (3,), np.float32) if specular_tint is None else np.asarray(specular_tint, np.float32)
    return (e * (diff[..., None] * dt + spec[..., None] * st)).astype(np.float32)


def _clipped_cos_mean(a, b):
    """Mean over psi of max(a + b cos psi, 0), b >= 0 (closed form)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    safe = np.maximum(b, 1e-12)
    r = np.clip(a / safe, -1.0, 1.0)
    part = (a * np.arccos(-r) + safe * np.sqrt(np.maximum(1.0 - r * r, 0.0))) / np.pi
    return np.where(a >= b, a, np.maximum(part, 0.0))


def ring_radiance(albedo, specular, roughness, cos_t, *, ring_angle_deg: float = 35.0,
                  ring_width_deg: float = 10.0, irradiance: float = 1.0, specular_gain: float = 1.0,
                  diffuse_tint=None, specular_tint=None):
    """Radiance leaving the surface under a ring light (see the module docstring for the formulas).

    Parameters
    ----------
    albedo, specular, roughness, cos_t : (H, W) maps as for :func:`coaxial_radiance`.
    ring_angle_deg : polar angle theta_r of the ring's light from the optical axis (0 < theta_r < 90).
    ring_width_deg : full angular width of the annulus (widens the specular lobe).
    irradiance : E, the irradiance the ring gives a plane normal to the axis.
    specular_gain, diffuse_tint, specular_tint : as for :func:`coaxial_radiance`.

    Returns
    -------
    float32 radiance, (H, W) or (H, W, 3).
    """
    if not 0.0 < float(ring_angle_deg) < 90.0:
        raise ValueError(f"ring_angle_deg must lie in (0, 90), got {ring_angle_deg}")
    if not 0.0 <= float(ring_width_deg) < 90.0:
        raise ValueError(f"ring_width_deg must lie in [0, 90), got {ring_width_deg}")
    from scipy.special import i0e

    th = np.radians(float(ring_angle_deg))
    half_w = 0.5 * np.radians(float(ring_width_deg))
    c = np.clip(np.asarray(cos_t, dtype=np.float64), 0.02, 1.0)
    sin_t = np.sqrt(1.0 - c * c)
    slope = sin_t / c
    b = np.tan(0.5 * th)
    m2 = np.asarray(roughness, dtype=np.float64) ** 2 + half_w * half_w / 4.0
    ch = np.cos(np.arccos(c) - 0.5 * th)
    ring_avg = np.exp(-(slope - b) ** 2 / m2) * i0e(2.0 * slope * b / m2)
    lobe = ring_avg / (4.0 * np.pi * m2 * ch ** 4 * c)
    cos_in = _clipped_cos_mean(c * np.cos(th), sin_t * np.sin(th))
    diff = np.asarray(albedo, dtype=np.float64) * cos_in / np.pi
    spec = float(specular_gain) * np.asarray(specular, dtype=np.float64) * lobe
    e = float(irradiance) / np.cos(th)
    diff = (e * diff).astype(np.float32)
    spec = (e * spec).astype(np.float32)
    if diffuse_tint is None and specular_tint is None:
        return (diff + spec).astype(np.float32)
    dt = np.ones(c.shape + (3,), np.float32) if diffuse_tint is None else np.asarray(diffuse_tint, np.float32)
    st = np.ones(c.shape + (3,), np.float32) if specular_tint is None else np.asarray(specular_tint, np.float32)
    return (diff[..., None] * dt + spec[..., None] * st).astype(np.float32)


def pillbox_kernel(radius_px: float, subsamples: int = 8) -> np.ndarray:
    """The uniform-disc PSF of radius ``radius_px`` integrated over each pixel's area.

    (2r+1, 2r+1) float32 kernel, r = ceil(radius - 0.5), summing to 1: the fraction of each pixel
    the disc covers (``subsamples``^2 points per pixel), normalised. A disc of radius <= 0.5 px
    lies inside the centre pixel: the kernel is then a delta.
    """
    R = float(radius_px)
    if not (np.isfinite(R) and R >= 0):
        raise ValueError(f"radius must be >= 0, got {radius_px}")
    if R <= 0.5:
        return np.ones((1, 1), np.float32)
    r = int(np.ceil(R - 0.5))
    n = int(subsamples)
    off = (np.arange(n) + 0.5) / n - 0.5
    u = (np.arange(-r, r + 1)[:, None] + off[None, :]).ravel()            # sub-sample coordinates
    inside = (u[:, None] ** 2 + u[None, :] ** 2) <= R * R
    cover = inside.reshape(2 * r + 1, n, 2 * r + 1, n).mean(axis=(1, 3))
    return (cover / cover.sum()).astype(np.float32)


def _kernel_axis_variance(ker: np.ndarray) -> float:
    ker = np.asarray(ker, np.float64)
    r = ker.shape[0] // 2
    i = np.arange(-r, r + 1)
    return float(np.sum(ker.sum(axis=1) * i * i) / ker.sum())


_PILL_R = np.linspace(0.0, 12.0, 241)
_PILL_VAR: np.ndarray | None = None


def pillbox_kernel_variance(sigma) -> np.ndarray:
    """Per-axis variance (px^2) of :func:`pillbox_kernel` of radius 2 sigma (zero up to sigma =
    0.25, then about sigma^2 + 1/12: the disc convolved with the pixel)."""
    global _PILL_VAR
    if _PILL_VAR is None:
        _PILL_VAR = np.array([_kernel_axis_variance(pillbox_kernel(R)) for R in _PILL_R])
    R = 2.0 * np.asarray(sigma, dtype=np.float64)
    return np.where(R <= _PILL_R[-1], np.interp(R, _PILL_R, _PILL_VAR), R * R / 4.0 + 1.0 / 12.0)


def vignetting_map(shape, strength: float) -> np.ndarray | None:
    """cos^4 vignetting (H, W) float32: ``V = (1 + a^2 rho^2)^-2``, rho = distance from the image
    centre over the half diagonal, ``a^2 = (1 - strength)^(-1/2) - 1`` so that the corners get
    ``1 - strength`` of the centre's irradiance. None for strength 0."""
    s = float(strength)
    if not (np.isfinite(s) and 0.0 <= s < 1.0):
        raise ValueError(f"vignetting strength must lie in [0, 1), got {strength}")
    if s == 0.0:
        return None
    H, W = shape[:2]
    y = np.arange(H, dtype=np.float64) - (H - 1) / 2.0
    x = np.arange(W, dtype=np.float64) - (W - 1) / 2.0
    rho2 = (y[:, None] ** 2 + x[None, :] ** 2) / (((H - 1) / 2.0) ** 2 + ((W - 1) / 2.0) ** 2)
    a2 = (1.0 - s) ** -0.5 - 1.0
    return ((1.0 + a2 * rho2) ** -2).astype(np.float32)


def kappa_from_na(na: float, pixel_um: float) -> float:
    """Blur growth kappa (px of sigma per µm of defocus) of an objective of numerical aperture ``na``."""
    return float(na) / (2.0 * float(pixel_um))


def defocus_sigma(height_um, z_um: float, kappa: float) -> np.ndarray:
    """sigma(x, y) = kappa · |z - h(x, y)| in pixels (simblur, gather form)."""
    return (np.float32(kappa) * np.abs(np.float32(z_um) - np.asarray(height_um, dtype=np.float32))).astype(np.float32)


def _sigma_levels(max_sigma: float) -> np.ndarray:
    lv = [0.0, 0.4, 0.5, 0.625, 0.75, 0.875, 1.0, 1.25, 1.5, 1.75, 2.0]
    while lv[-1] < max_sigma:
        lv.append(lv[-1] * 1.15)
    return np.asarray(lv, dtype=np.float64)


def _sampled_variance_table():
    """Variance (px^2) of the sampled, normalised Gaussian kernel exp(-i^2 / 2 sigma^2) as a
    function of sigma, on a fine grid up to 3 px (beyond, it equals sigma^2 to < 1e-6)."""
    sig = np.linspace(0.0, 3.0, 3001)
    i = np.arange(-15, 16, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.exp(-(i[None, :] ** 2) / (2.0 * sig[1:, None] ** 2))
    var = np.concatenate([[0.0], (g * i ** 2).sum(1) / g.sum(1)])
    return sig, var


_SIG_TAB, _VAR_TAB = _sampled_variance_table()


def sampled_kernel_variance(sigma) -> np.ndarray:
    """Per-axis variance of simblur's sampled Gaussian kernel of std ``sigma`` (px): below 0.5 px
    it is much smaller than sigma^2 (the kernel is then nearly a delta), above 1 px it is sigma^2."""
    s = np.asarray(sigma, dtype=np.float64)
    return np.where(s < 3.0, np.interp(s, _SIG_TAB, _VAR_TAB), s * s)


@dataclass
class BlurLadder:
    """An image blurred at a ladder of Gaussian sigmas, for space-variant blur by interpolation.

    Attributes
    ----------
    sigmas : (K,) nominal sigma of each level (px); level 0 is the unblurred image.
    variances : (K,) actual per-axis variance of each sampled, normalised kernel (px^2).
    kernels : the K kernels (level 0: None): 1-D separable Gaussians, or 2-D discs for the pillbox.
    stack : (K, H, W[, C]) float32 blurred images.
    psf : ``"gaussian"`` or ``"pillbox"``; sigma is the per-axis standard deviation either way
        (the disc's radius is 2 sigma).
    """

    sigmas: np.ndarray
    variances: np.ndarray
    kernels: list
    stack: np.ndarray
    psf: str = "gaussian"

    @classmethod
    def build(cls, image: np.ndarray, max_sigma: float, psf: str = "gaussian") -> "BlurLadder":
        """Blur ``image`` ((H, W) or (H, W, C) float) at every level up to ``max_sigma`` px.

        ``psf="gaussian"`` (simblur's sampled Gaussian, separable) or ``"pillbox"`` (the uniform
        disc of radius 2 sigma integrated over the pixels, :func:`pillbox_kernel`).
        """
        if psf not in PSFS:
            raise ValueError(f"psf must be one of {', '.join(PSFS)}, got {psf!r}")
        img = np.ascontiguousarray(image, dtype=np.float32)
        sig = _sigma_levels(max(float(max_sigma), 0.0))
        out = np.empty((len(sig),) + img.shape, np.float32)
        var = np.zeros(len(sig), np.float64)
        kernels = [None]
        out[0] = img
        for k in range(1, len(sig)):
            if psf == "pillbox":
                ker = pillbox_kernel(2.0 * sig[k])
                var[k] = _kernel_axis_variance(ker)
                kernels.append(ker)
            else:
                r = int(np.ceil(4.0 * sig[k]))
                ker = cv2.getGaussianKernel(2 * r + 1, sig[k], cv2.CV_64F).ravel()
                ker /= ker.sum()
                var[k] = float(np.sum(ker * (np.arange(-r, r + 1) ** 2)))
                kernels.append(ker.astype(np.float32))
            out[k] = _blur(img, kernels[k])
        return cls(sigmas=sig, variances=var, kernels=kernels, stack=out, psf=psf)

    @property
    def max_sigma(self) -> float:
        return float(np.sqrt(self.variances[-1]))

    def _levels(self, sigma):
        """Per pixel: the lower ladder level and the weight of the upper one (variance-linear)."""
        K = len(self.variances)
        sig = np.asarray(sigma, dtype=np.float64).reshape(-1)
        v = pillbox_kernel_variance(sig) if self.psf == "pillbox" else sampled_kernel_variance(sig)
        v = np.minimum(v, self.variances[-1])
        idx = np.clip(np.searchsorted(self.variances, v, side="right") - 1, 0, K - 2)
        v0, v1 = self.variances[idx], self.variances[idx + 1]
        a = np.clip((v - v0) / (v1 - v0), 0.0, 1.0).astype(np.float32)
        return idx, a

    def render(self, sigma: np.ndarray) -> np.ndarray:
        """Gather form: each output pixel is the image blurred with *its own* sigma (H, W) px.

        This is simblur's model. Sigmas beyond the ladder's top are clamped to it.
        """
        K = len(self.variances)
        H, W = self.stack.shape[1:3]
        idx, a = self._levels(sigma)
        flat = self.stack.reshape(K, H * W, -1)
        pix = np.arange(H * W)
        lo = flat[idx, pix]
        hi = flat[idx + 1, pix]
        out = lo + a[:, None] * (hi - lo)
        return out.reshape(self.stack.shape[1:])

    def render_scatter(self, sigma: np.ndarray) -> np.ndarray:
        """Scatter form: each *source* pixel spreads its light with its own sigma (H, W) px.

        The image of every surface point is its own defocus blur (thin lens, no occlusion), so
        light is conserved and a defocused bright edge spreads over its in-focus neighbour instead
        of leaving a spurious sharp edge there, as the gather form does at height steps. Cost: one
        blur per ladder level in use, per call.
        """
        K = len(self.variances)
        img = self.stack[0]
        H, W = img.shape[:2]
        idx, a = self._levels(sigma)
        idx = idx.reshape(H, W)
        a = a.reshape(H, W)
        out = np.zeros_like(img)
        for k in range(K):
            w = np.where(idx == k, 1.0 - a, 0.0) + np.where(idx == k - 1, a, 0.0)
            if not np.any(w):
                continue
            layer = img * (w[..., None] if img.ndim == 3 else w).astype(np.float32)
            out += layer if k == 0 else _blur(layer, self.kernels[k])
        return out


def _blur(img: np.ndarray, ker: np.ndarray) -> np.ndarray:
    if ker.ndim == 2:
        if ker.size == 1:
            return img.copy()
        return cv2.filter2D(img, cv2.CV_32F, ker, borderType=cv2.BORDER_REFLECT).reshape(img.shape)
    return cv2.sepFilter2D(img, cv2.CV_32F, ker, ker, borderType=cv2.BORDER_REFLECT).reshape(img.shape)


def space_variant_blur(image: np.ndarray, sigma: np.ndarray, form: str = "gather", psf: str = "gaussian") -> np.ndarray:
    """Space-variant blur of ``image`` with per-pixel std ``sigma`` (px): Gaussian, or the uniform
    disc of radius 2 sigma (``psf="pillbox"``).

    ``form="gather"`` (simblur: each output pixel uses its own sigma) or ``"scatter"`` (each source
    pixel spreads with its own sigma); see :class:`BlurLadder`.
    """
    ladder = BlurLadder.build(image, float(np.max(sigma)), psf=psf)
    if form == "gather":
        return ladder.render(sigma)
    if form == "scatter":
        return ladder.render_scatter(sigma)
    raise ValueError(f"form must be 'gather' or 'scatter', got {form!r}")


def warp_affine(image: np.ndarray, matrix) -> np.ndarray:
    """Resample ``image`` with a 2x3 affine ``matrix`` (output -> input pixel coordinates are
    ``matrix^-1``, OpenCV convention), Lanczos interpolation, reflected border. Identity is a no-op.

    This is the hook for stage drift and focus-dependent magnification (a per-slice warp of the
    rendered irradiance before the camera).  Lanczos (clipped at 0) rather than bilinear: a
    bilinear resampling low-passes each slice by an amount that depends on its sub-pixel shift,
    which a camera sampling a shifted scene does not do, and which would bias focus measures.
    """
    m = np.asarray(matrix, dtype=np.float64).reshape(2, 3)
    if np.allclose(m, [[1, 0, 0], [0, 1, 0]]):
        return image
    H, W = image.shape[:2]
    out = cv2.warpAffine(np.ascontiguousarray(image, np.float32), m, (W, H), flags=cv2.INTER_LANCZOS4,
                         borderMode=cv2.BORDER_REFLECT)
    return np.maximum(out, 0, out=out)


def drift_affines(n_slices: int, shape, *, drift_px: float = 0.0, magnification: float = 0.0,
                  reference: int | None = None, seed: int = 0) -> np.ndarray:
    """Per-slice affine maps (P, 2, 3) for stage drift and focus-dependent magnification.

    Slice ``k`` sees the scene scaled by ``(1 + magnification) ** (k - reference)`` about the image
    centre (focus breathing) and shifted by a random walk of the stage (Gaussian steps, the walk
    then scaled so that its largest displacement is ``drift_px`` pixels).  The reference slice
    (default the middle one, ``P // 2``, the grid every output is on) is the identity, so the true
    height map stays on the reference grid.  Maps go from reference-grid pixel coordinates (x, y)
    to slice-k pixel coordinates, the convention of :func:`warp_affine` and of
    :class:`hdrsff.align.Alignment`.
    """
    if not (np.isfinite(drift_px) and drift_px >= 0):
        raise ValueError(f"drift must be a number of pixels >= 0, got {drift_px}")
    if not (np.isfinite(magnification) and magnification > -1):
        raise ValueError(f"magnification is a relative change per slice and must be > -1, got {magnification}")
    p = int(n_slices)
    ref = p // 2 if reference is None else int(reference)
    h, w = shape[:2]
    rng = np.random.default_rng(seed + 7919)
    steps = rng.normal(size=(p, 2))
    walk = np.zeros((p, 2))
    for k in range(ref + 1, p):
        walk[k] = walk[k - 1] + steps[k]
    for k in range(ref - 1, -1, -1):
        walk[k] = walk[k + 1] + steps[k]
    peak = float(np.max(np.hypot(walk[:, 0], walk[:, 1])))
    walk *= (float(drift_px) / peak) if peak > 0 else 0.0
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    out = np.zeros((p, 2, 3))
    for k in range(p):
        s = (1.0 + float(magnification)) ** (k - ref)
        out[k, :, :2] = s * np.eye(2)
        out[k, :, 2] = c - s * c + walk[k]
    return out
