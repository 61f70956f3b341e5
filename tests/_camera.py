"""A small synthetic camera for the response and merge tests (independent of ``hdrsff.simulate``).

Model, per channel c:

* sensor signal ``s = E * t`` in units of the full well (``s = 1`` is a full well), with ``E`` the
  scene radiance in full wells per second and ``t`` the exposure in seconds;
* photo-electrons ``n ~ Poisson(s * full_well)`` plus Gaussian read noise, clipped to ``[0, full_well]``;
* the camera response ``v = f(n / full_well)``: an sRGB transfer curve (linear toe, then a 1/2.4 power,
  about gamma 1/2.2 overall) applied after a soft shoulder ``u = h(s)/h(1)``,
  ``h(s) = s / (1 + (s/sigma)^k)^(1/k)``; each channel has its own shoulder so the three curves differ;
* 8-bit quantisation ``Z = round(v)``.

``f`` and its inverse are closed-form, so the true inverse response ``ln f^-1(z)`` is exact.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

LN2 = np.log(2.0)


@dataclass
class Camera:
    """An 8-bit camera with a known smooth non-linear response (one shoulder per channel)."""

    shoulders: tuple = ((0.55, 3.0),)  # (sigma, k) per channel
    full_well: float = 10000.0  # electrons
    read_noise: float = 4.0  # electrons rms
    bits: int = 8
    linear: bool = False  # True: a linear camera (v = s * vmax), used for 16-bit tests

    @property
    def channels(self) -> int:
        return len(self.shoulders)

    @property
    def vmax(self) -> float:
        return float(2**self.bits - 1)

    # -- the response -------------------------------------------------------------------------------
    def _h(self, s, c):
        sig, k = self.shoulders[c]
        return s / (1.0 + (s / sig) ** k) ** (1.0 / k)

    def crf(self, s, c=0):
        """Continuous value ``v = f(s)`` in [0, vmax] for signal ``s`` (full wells), channel ``c``."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
        if self.linear:
            return s * self.vmax
        u = self._h(s, c) / self._h(1.0, c)
        v = np.where(u <= 0.0031308, 12.92 * u, 1.055 * np.power(u, 1 / 2.4) - 0.055)
        return self.vmax * v

    def inverse_crf(self, v, c=0):
        """``f^-1(v)``: the signal (full wells) that the noiseless camera maps to value ``v``."""
        v = np.clip(np.asarray(v, dtype=np.float64) / self.vmax, 0.0, 1.0)
        if self.linear:
            return v
        u = np.where(v <= 12.92 * 0.0031308, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
        y = u * self._h(1.0, c)
        sig, k = self.shoulders[c]
        return y / (1.0 - (y / sig) ** k) ** (1.0 / k)

    def true_log_exposure(self):
        """(256, C) float64: ``ln f^-1(z)`` for z = 0..255 (-inf at z = 0)."""
        z = np.arange(256, dtype=np.float64)
        with np.errstate(divide="ignore"):
            return np.stack([np.log(self.inverse_crf(z, c)) for c in range(self.channels)], axis=1)

    # -- imaging ------------------------------------------------------------------------------------
    def expose(self, radiance, t, rng, noise=True):
        """Image ``radiance`` ((H,W) or (H,W,C), full wells per second) for ``t`` seconds -> uint8/16."""
        s = np.asarray(radiance, dtype=np.float64) * float(t)
        if noise:
            e = rng.poisson(np.minimum(s, 50.0) * self.full_well).astype(np.float64)
            e += rng.normal(0.0, self.read_noise, size=e.shape)
            s = e / self.full_well
        s = np.clip(s, 0.0, 1.0)
        if s.ndim == 2 or self.channels == 1:
            v = self.crf(s, 0)
        else:
            v = np.stack([self.crf(s[..., c], c) for c in range(s.shape[-1])], axis=-1)
        dtype = np.uint8 if self.bits <= 8 else np.uint16
        return np.clip(np.rint(v), 0, self.vmax).astype(dtype)

    def bracket(self, radiance, times, rng, noise=True):
        return np.stack([self.expose(radiance, t, rng, noise) for t in times])


GREY = Camera()
COLOUR = Camera(shoulders=((0.45, 2.5), (0.55, 3.0), (0.7, 4.0)))


def make_scene(shape=(96, 96), n_slices=4, decades=3.5, colour=False, e_max=700.0, highlight=30.0, seed=1):
    """A ramp of log radiance over ``decades`` decades with multiplicative texture, a small highlight
    ``highlight * e_max`` bright (saturated in every exposure) and slices blurred by 0..n-1 px."""
    rng = np.random.default_rng(seed)
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    ramp = (xx / (w - 1) * 0.8 + yy / (h - 1) * 0.2)  # 0..1, mostly along x
    log_e = np.log10(e_max) - decades * (1.0 - ramp)
    tex = ndimage.gaussian_filter(rng.normal(size=shape), 1.5)
    tex *= 0.08 / tex.std()
    base = 10.0 ** (log_e + tex)
    cy, cx = int(h * 0.15), int(w * 0.85)
    spot = (yy - cy) ** 2 + (xx - cx) ** 2 <= (min(h, w) * 0.06) ** 2
    base[spot] = highlight * e_max
    if colour:
        tint = np.stack([1.0 - 0.25 * yy / h, np.ones_like(yy), 0.8 + 0.3 * xx / w], axis=-1) * 0.9
        base = base[..., None] * tint
    slices = []
    for k in range(n_slices):
        sig = tuple([float(k)] * 2 + [0.0] * (base.ndim - 2))  # blur x, y only
        slices.append(ndimage.gaussian_filter(base, sig) if k else base.copy())
    return slices


def bracket_times(n=5, stops=2.0, s_max=0.7, e_max=700.0):
    """``n`` exposures ``stops`` apart; the shortest puts ``e_max`` at ``s_max`` of the full well."""
    t0 = s_max / e_max
    return t0 * 2.0 ** (stops * np.arange(n))


def make_stacks(camera, slices, times, seed=2, noise=True):
    rng = np.random.default_rng(seed)
    return [camera.bracket(r, times, rng, noise) for r in slices]


def rms_stops(log_exposure, truth, lo, hi):
    """RMS of ``(g - g_true)/ln 2`` over values lo..hi (inclusive), after removing the mean offset.

    Both arguments are (256, C); returns one figure per channel."""
    d = (np.asarray(log_exposure)[lo:hi + 1] - truth[lo:hi + 1]) / LN2
    d = d - d.mean(axis=0)
    return np.sqrt((d ** 2).mean(axis=0))


def observed_range(stacks, lo_cap=5, hi_cap=250):
    """The value range the bracket observes: 0.1th..99.9th percentile of every value, within the
    window where the value still resolves exposure (quantisation steps at 0..4 are wider than 20 %
    in exposure and values above 250 are within a few codes of clipping)."""
    allv = np.concatenate([np.asarray(s).ravel() for s in stacks])
    lo, hi = np.percentile(allv, [0.1, 99.9])
    return max(int(lo), lo_cap), min(int(hi), hi_cap)


# ---------------------------------------------------------------------------------------------------
# A family of cameras with a black level (gamma, S-curve, linear with a knee) and focal-stack scenes
# ---------------------------------------------------------------------------------------------------
def _softplus(x, beta):
    """``ln(1 + exp(beta x)) / beta``, overflow-safe."""
    bx = beta * np.asarray(x, dtype=np.float64)
    return (np.maximum(bx, 0.0) + np.log1p(np.exp(-np.abs(bx)))) / beta


@dataclass
class CurveCamera:
    """An 8-bit camera ``Z = round(black + (255 - black) F(s) + n_dn)`` with a chosen shape ``F``.

    ``s`` is the noisy linear signal (full wells; Poisson shot noise of ``full_well`` electrons and
    Gaussian read noise ``read_noise`` electrons, floored at 0 and clipped at 1), ``n_dn`` Gaussian noise
    of ``dn_noise`` codes added after the curve (ADC and processing), so values below the black level
    occur and carry no signal.  Shapes, all with ``F(0) = 0`` and ``F(1) = 1``:

    * ``"gamma"``: ``F(s) = s^(1/gamma)``;
    * ``"scurve"``: a logistic in log exposure (a Hill function), ``F(s) = s^k (1 + c) / (s^k + c)`` with
      ``c = mid^k``: a toe below ``mid`` (slope ``k`` in log-log) and a shoulder above it;
    * ``"knee"``: linear, then ``knee_slope`` times less steep above ``knee`` (a soft knee of width
      ``1/knee_beta`` in signal): ``F(s) = a [s - (1 - knee_slope) softplus(s - knee)]``.

    The inverse is tabulated on a dense grid (exact to well below 1e-4 stops over the codes used).
    """

    shape: str = "gamma"
    black: float = 12.0
    gamma: float = 2.2
    k: float = 1.6
    mid: float = 0.12
    knee: float = 0.45
    knee_slope: float = 0.25
    knee_beta: float = 40.0
    full_well: float = 10000.0
    read_noise: float = 6.0
    dn_noise: float = 0.4
    vmax: float = 255.0

    channels = 1

    def F(self, s):
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
        if self.shape == "gamma":
            return s ** (1.0 / self.gamma)
        if self.shape == "scurve":
            c = self.mid ** self.k
            sk = s ** self.k
            return sk * (1.0 + c) / (sk + c)
        if self.shape == "knee":
            r = 1.0 - self.knee_slope

            def raw(x):
                return x - r * (_softplus(x - self.knee, self.knee_beta) - _softplus(-self.knee, self.knee_beta))

            return raw(s) / raw(1.0)
        raise ValueError(f"unknown shape {self.shape!r}")

    def crf(self, s, c=0):
        return self.black + (self.vmax - self.black) * self.F(s)

    def inverse_crf(self, v, c=0):
        """``f^-1(v)``: the signal whose noiseless value is ``v`` (0 at and below the black level)."""
        grid = np.concatenate([[0.0], np.geomspace(1e-9, 1.0, 200001)])
        return np.interp(np.asarray(v, dtype=np.float64), self.crf(grid), grid)

    def true_log_exposure(self):
        """(256, 1): ``ln f^-1(z)`` (-inf at and below the black level)."""
        with np.errstate(divide="ignore"):
            return np.log(self.inverse_crf(np.arange(256.0)))[:, None]

    def expose(self, radiance, t, rng, noise=True):
        s = np.asarray(radiance, dtype=np.float64) * float(t)
        if noise:
            e = rng.poisson(np.minimum(s, 50.0) * self.full_well).astype(np.float64)
            s = (e + rng.normal(0.0, self.read_noise, size=e.shape)) / self.full_well
        v = self.crf(np.clip(s, 0.0, 1.0))
        if noise and self.dn_noise > 0:
            v = v + rng.normal(0.0, self.dn_noise, size=v.shape)
        return np.clip(np.rint(v), 0, self.vmax).astype(np.uint8)

    def bracket(self, radiance, times, rng, noise=True):
        return np.stack([self.expose(radiance, t, rng, noise) for t in times])


def focal_scene(shape=(120, 160), n_slices=6, dynamic_range=250.0, e_max=700.0, specular=0.02,
                max_blur=6.0, seed=1):
    """Focal-stack-like radiance maps: ``n_slices`` views of one textured relief, each in focus at a
    different height.

    Reflectance: a printed pattern (bars and dots, 1:6 contrast) on a multi-scale log-normal texture,
    times a smooth shading, scaled so that the 0.5th..99.5th percentiles of the diffuse part span
    ``dynamic_range``; plus specular glints (``specular`` of the pixels, 5-30x brighter than the
    brightest diffuse value).  Height: two smooth bumps, a tilt and a step; slice ``k`` is in focus
    at height ``k / (n_slices - 1)`` and blurred by ``max_blur * |height - focus|`` px (a Gaussian of
    spatially varying width, interpolated between 8 fixed widths).  Returns a list of (H, W) arrays
    of radiance (full wells per second); the brightest diffuse value is ``e_max``.
    """
    rng = np.random.default_rng(seed)
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    yn, xn = yy / h, xx / w
    tex = sum(ndimage.gaussian_filter(rng.normal(size=shape), s) * a for s, a in ((1.0, 0.5), (4.0, 1.0),
                                                                                  (12.0, 1.5)))
    tex /= tex.std()
    pattern = np.where((np.sin(2 * np.pi * xn * 5 + 3 * yn) > 0.6) | (((xn * 8) % 1 - 0.5) ** 2 +
                                                                      ((yn * 6) % 1 - 0.5) ** 2 < 0.04),
                       1.0 / 6.0, 1.0)
    shading = 0.5 + 0.5 * np.cos(np.pi * (xn - 0.3)) * np.cos(0.7 * np.pi * (yn - 0.5))
    log_r = np.log(pattern) + 0.6 * tex + np.log(0.15 + shading)
    lo, hi = np.percentile(log_r, [0.5, 99.5])
    log_r = (log_r - hi) * (np.log(dynamic_range) / (hi - lo))  # 0 at the 99.5th percentile
    diffuse = e_max * np.exp(np.maximum(log_r, -1.5 * np.log(dynamic_range)))
    glint = rng.random(shape) < specular
    glint = ndimage.binary_dilation(glint, iterations=1) & (rng.random(shape) < 0.7)
    base = np.where(glint, e_max * rng.uniform(5, 30, size=shape), diffuse)
    height = (0.55 * np.exp(-((xn - 0.3) ** 2 + (yn - 0.4) ** 2) / 0.05) +
              0.35 * np.exp(-((xn - 0.75) ** 2 + (yn - 0.7) ** 2) / 0.02) + 0.25 * xn + 0.15 * (yn > 0.6))
    height = (height - height.min()) / np.ptp(height)
    levels = np.array([0.0, 0.5, 1.0, 1.5, 2.5, 4.0, 6.0, 9.0])
    blurred = np.stack([ndimage.gaussian_filter(base, s) if s else base for s in levels])
    out = []
    for k in range(n_slices):
        focus = k / max(n_slices - 1, 1)
        sig = np.clip(max_blur * np.abs(height - focus), 0, levels[-1])
        i = np.clip(np.searchsorted(levels, sig, side="right") - 1, 0, levels.size - 2)
        f = (sig - levels[i]) / (levels[i + 1] - levels[i])
        out.append(np.take_along_axis(blurred, i[None], 0)[0] * (1 - f) +
                   np.take_along_axis(blurred, (i + 1)[None], 0)[0] * f)
    return out


RESPONSE_CASES = {
    # name: (camera, exposures, stops, scene dynamic range)
    "gamma_2st_5": (CurveCamera("gamma", black=12.0), 5, 2.0, 250.0),
    "scurve_2st_5": (CurveCamera("scurve", black=12.0), 5, 2.0, 250.0),
    "knee_2st_5": (CurveCamera("knee", black=12.0), 5, 2.0, 250.0),
    "gamma_2st_5_lowdr": (CurveCamera("gamma", gamma=2.0, black=8.0), 5, 2.0, 12.0),
    "scurve_2st_5_lowdr": (CurveCamera("scurve", black=16.0), 5, 2.0, 12.0),
    "gamma_1st_7": (CurveCamera("gamma", black=8.0), 7, 1.0, 250.0),
    "scurve_1st_3": (CurveCamera("scurve", black=16.0), 3, 1.0, 250.0),
    "knee_1st_5": (CurveCamera("knee", black=16.0), 5, 1.0, 250.0),
    "gamma_3st_4": (CurveCamera("gamma", black=12.0), 4, 3.0, 1000.0),
    "scurve_3st_4": (CurveCamera("scurve", black=12.0), 4, 3.0, 1000.0),
    "scurve_3st_4_b16": (CurveCamera("scurve", black=16.0, k=2.0, mid=0.2), 4, 3.0, 1000.0),
    "knee_3st_4": (CurveCamera("knee", black=12.0), 4, 3.0, 1000.0),
    "gamma_2st_3_hidr": (CurveCamera("gamma", gamma=1.8, black=10.0), 3, 2.0, 2000.0),
}
"""Synthetic calibration cases: a :class:`CurveCamera`, the number of exposures, their spacing in
stops, and the diffuse dynamic range of :func:`focal_scene`."""


def response_case(name, seed=0, shape=(120, 160), n_slices=6):
    """(stacks, times, truth (256, 1)) for ``RESPONSE_CASES[name]``: ``n_slices`` brackets of a
    :func:`focal_scene`, centred as a photographer brackets: the middle exposure puts the scene's
    median radiance at 0.18 of the full well (a grey card), the others ``stops`` apart around it."""
    cam, n, stops, dr = RESPONSE_CASES[name]
    slices = focal_scene(shape, n_slices, dynamic_range=dr, seed=100 + seed)
    t_mid = 0.18 / float(np.median(np.concatenate([s.ravel() for s in slices])))
    times = t_mid * 2.0 ** (stops * (np.arange(n) - (n - 1) / 2.0))
    stacks = make_stacks(cam, slices, times, seed=200 + seed)
    return stacks, times, cam.true_log_exposure()
