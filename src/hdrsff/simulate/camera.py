"""The simulated camera: response curve, shot and read noise, quantisation, auto-exposure.

The model follows the image-formation chain of a real CMOS camera (``shared/spec/hdr.md`` §1,
the model Z = f(E·Δt) of Debevec & Malik 1997, and the synthetic protocol of §2.6):

1. the sensor integrates the irradiance E (the defocused radiance of :mod:`.optics`) for the
   exposure time t: the relative exposure is X = E·t (dimensionless; X = 1 is "100 % white",
   an 18 % grey card is X = 0.18);
2. photo-electrons: n ~ Poisson(X · full_well / x_white), plus Gaussian read noise; the well
   clips at ``full_well`` electrons, which is reached at X = ``x_white``;
3. the image processor applies a smooth non-linear response curve f to the noisy exposure:
   a soft highlight shoulder (Reinhard's extended operator with white point ``x_white``), a
   black point (the pedestal is over-subtracted by ``black``, 2 read-noise sigmas by default,
   so that the noise floor prints as black, as JPEG engines do), and the sRGB transfer curve
   (gamma ~ 1/2.2 with a linear toe);
4. the value is quantised to ``bits`` bits.

``f`` maps [x_black, x_white] one-to-one onto [0, 1] (x_black = the exposure at the black point,
about ``black``) and clips outside, so ``true_inverse_response`` is exact for every code above 0.
A single 8-bit frame then holds about 9.5 stops (2.9 decades) between the first code above black
and white, as real 8-bit cameras do; the sensor itself holds 11 stops. Noise is added to the
linear signal *before* the response, as in a real camera (raw noise, then the tone curve), so
the gamma amplifies it in the shadows.

Other response shapes (``Camera.response_shape``), as cameras users own apply them:

* ``"gamma"`` (default) -- the curve above;
* ``"s_curve"`` -- a film-like S-shaped tone curve: a logistic function of log exposure centred on
  18 % grey, rescaled so that the black point ``black`` (here a relative exposure) maps to 0 and
  ``x_white`` to 1 (the logistic "sigmoidal" CRF family, e.g. Mann & Picard 1995's
  ``f = (1 + e^{-a ln q})^{-c}`` with ``c = 1``);
* ``"knee"`` -- a linear sensor with a knee (industrial cameras' "knee" / dual-slope compression):
  linear up to ``knee_exposure``, where it reaches ``knee_value``, then linear with a smaller
  slope up to the white clip;
* ``"linear"`` -- a raw-like linear output, value = X / x_white (use ``bits=12`` or ``16``).

``black_level`` adds a pedestal (in output DN, e.g. 8-16 for an 8-bit camera): the code is
``black_level + f · (max_code - black_level)``. With ``"linear"`` and ``"knee"`` the value stays
linear below zero exposure, so read noise scatters dark pixels on both sides of the pedestal, as a
raw sensor does; ``"gamma"`` and ``"s_curve"`` crush the noise floor to the pedestal.

``prnu`` is the photo-response non-uniformity: a fixed per-pixel gain ``1 + prnu · N(0, 1)``
(:meth:`Camera.gain_map`) that multiplies the signal before shot noise (EMVA 1288, release 4.0,
§4: PRNU is a relative gain variation of the pixels).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Camera", "MID_GREY", "RESPONSE_SHAPES", "response_error_stops"]

MID_GREY = 0.18
"""Relative exposure of an 18 % grey card: the metering target of the auto-exposure."""

RESPONSE_SHAPES: tuple[str, ...] = ("gamma", "s_curve", "knee", "linear")
"""The camera response shapes :class:`Camera` offers (``response_shape``)."""

# sRGB transfer curve (IEC 61966-2-1)
_SRGB_A = 0.055
_SRGB_LIN_SLOPE = 12.92
_SRGB_LIN_LIMIT = 0.0031308
_SRGB_GAMMA = 2.4


def _srgb_encode(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    lo = u * np.float32(_SRGB_LIN_SLOPE)
    hi = np.float32(1.0 + _SRGB_A) * np.power(np.maximum(u, np.float32(_SRGB_LIN_LIMIT)),
                                               np.float32(1.0 / _SRGB_GAMMA)) - np.float32(_SRGB_A)
    return np.where(u <= _SRGB_LIN_LIMIT, lo, hi)


def _srgb_decode(v: np.ndarray) -> np.ndarray:
    v = np.clip(v, 0.0, 1.0)
    lo = v / _SRGB_LIN_SLOPE
    hi = np.power((np.maximum(v, _SRGB_LIN_SLOPE * _SRGB_LIN_LIMIT) + _SRGB_A) / (1.0 + _SRGB_A), _SRGB_GAMMA)
    return np.where(v <= _SRGB_LIN_SLOPE * _SRGB_LIN_LIMIT, lo, hi)


@dataclass
class Camera:
    """An 8-bit camera with a non-linear response, shot noise and read noise.

    Parameters
    ----------
    full_well : float
        Electrons at saturation (reached at relative exposure ``x_white``). Default 10000 e-.
    read_noise : float
        Gaussian read noise, electrons rms. Default 5 e- (a dynamic range of 2000:1, 66 dB).
    bits : int
        Output bit depth (8 -> uint8, otherwise uint16).
    x_white : float
        Relative exposure X = E·t that reaches the top code value (the white clip point). X = 1
        is nominal white, so ``x_white = 2`` gives one stop of highlight headroom through the
        soft shoulder. Must be > 1.
    black : float
        Black point, as a fraction of the white level after the shoulder: everything darker
        prints as code 0. Default 0.002 (twice the default read noise, 0.001 of white).
    noise : float
        Scale of both noise sources: 0 = noiseless (quantisation only), 1 = physical.
    response_shape : str
        One of :data:`RESPONSE_SHAPES`: ``"gamma"`` (default, the curve below), ``"s_curve"``,
        ``"knee"`` or ``"linear"`` (see the module docstring and the Notes).
    black_level : float
        Pedestal in output DN (codes of ``bits`` bits) added to every value; 0 by default.
        Must be below half the code range.
    s_curve_stops : float
        ``"s_curve"``: scale of the logistic in stops (larger = flatter, more stops between black
        and white). Default 1.5.
    knee_exposure, knee_value : float
        ``"knee"``: the relative exposure X of the knee (0 < X < x_white) and the value there
        (0 < value < 1). Defaults 0.5 and 0.75: above the knee the slope drops ninefold.
    prnu : float
        Photo-response non-uniformity, the rms of the fixed per-pixel gain (0.01 = 1 %); 0 by
        default. :meth:`gain_map` draws the pattern; :meth:`expose` applies a given one.

    Notes
    -----
    Response curve f (relative exposure X -> value in [0, 1])::

        u = X (1 + X / x_white**2) / (1 + X)          soft shoulder, u(x_white) = 1
        b = max(u - black, 0) / (1 - black)           black point
        f = sRGB(b)  = 12.92 b                         for b <= 0.0031308
                     = 1.055 b**(1/2.4) - 0.055        otherwise

    (Reinhard et al. 2002 "extended" global operator as the shoulder; IEC 61966-2-1 sRGB as the
    gamma.) An 18 % grey card (X = 0.18) maps to code 111 of 255.

    The other shapes (X clipped to [0, x_white], then to the black point where there is one)::

        s_curve:  L(X) = 1 / (1 + exp(-log2(X / 0.18) / s_curve_stops))
                  f = (L(X) - L(black)) / (L(x_white) - L(black)),  0 below X = black
        knee:     f = knee_value · X / knee_exposure                              X <= knee_exposure
                    = knee_value + (1 - knee_value) (X - knee_exposure) / (x_white - knee_exposure)
        linear:   f = X / x_white

    (``"knee"`` and ``"linear"`` keep negative X, so that read noise goes below the pedestal.)
    The code is ``round(black_level + f · (max_code - black_level))``, clipped to the code range.
    """

    full_well: float = 10000.0
    read_noise: float = 5.0
    bits: int = 8
    x_white: float = 2.0
    black: float = 0.002
    noise: float = 1.0
    response_shape: str = "gamma"
    black_level: float = 0.0
    s_curve_stops: float = 1.5
    knee_exposure: float = 0.5
    knee_value: float = 0.75
    prnu: float = 0.0

    def __post_init__(self):
        if not self.x_white > 1.0:
            raise ValueError(f"x_white must be > 1, got {self.x_white}")
        if self.full_well <= 0 or self.read_noise < 0 or self.noise < 0:
            raise ValueError("full_well must be > 0, read_noise and noise >= 0")
        if not 0.0 <= self.black < 0.5:
            raise ValueError(f"black must lie in [0, 0.5), got {self.black}")
        if self.bits not in (8, 10, 12, 14, 16):
            raise ValueError(f"bits must be 8, 10, 12, 14 or 16, got {self.bits}")
        if self.response_shape not in RESPONSE_SHAPES:
            raise ValueError(f"response_shape must be one of {', '.join(RESPONSE_SHAPES)}, got {self.response_shape!r}")
        if not (np.isfinite(self.black_level) and 0.0 <= self.black_level < 0.5 * self.max_code):
            raise ValueError(f"black_level must lie in [0, {0.5 * self.max_code:g}) DN, got {self.black_level}")
        if not (np.isfinite(self.s_curve_stops) and self.s_curve_stops > 0):
            raise ValueError(f"s_curve_stops must be > 0, got {self.s_curve_stops}")
        if self.response_shape == "s_curve" and not 0.0 < self.black < MID_GREY:
            raise ValueError(f"the s_curve needs a black point 0 < black < {MID_GREY}, got {self.black}")
        if not 0.0 < self.knee_exposure < self.x_white:
            raise ValueError(f"knee_exposure must lie in (0, x_white = {self.x_white}), got {self.knee_exposure}")
        if not 0.0 < self.knee_value < 1.0:
            raise ValueError(f"knee_value must lie in (0, 1), got {self.knee_value}")
        if not (np.isfinite(self.prnu) and 0.0 <= self.prnu < 0.2):
            raise ValueError(f"prnu must lie in [0, 0.2), got {self.prnu}")

    # ------------------------------------------------------------------ response curve
    @property
    def max_code(self) -> int:
        return (1 << self.bits) - 1

    @property
    def electrons_per_unit(self) -> float:
        """Photo-electrons per unit of relative exposure X."""
        return self.full_well / self.x_white

    @property
    def code_span(self) -> float:
        """Codes between the pedestal and the top code: ``max_code - black_level``."""
        return float(self.max_code) - float(self.black_level)

    @property
    def floor_value(self) -> float:
        """Lowest value the response takes (the value of code 0): 0, or ``-black_level / code_span``
        for the ``"knee"`` and ``"linear"`` shapes, which stay linear below zero exposure."""
        if self.response_shape in ("knee", "linear") and self.black_level > 0:
            return -float(self.black_level) / self.code_span
        return 0.0

    def _logistic(self, x):
        """s_curve: the logistic of log2(X / 18 % grey) with scale ``s_curve_stops`` (float64)."""
        lx = np.log2(np.maximum(np.asarray(x, dtype=np.float64), 1e-300) / MID_GREY)
        return 1.0 / (1.0 + np.exp(-lx / self.s_curve_stops))

    def response(self, x) -> np.ndarray:
        """The true response f: relative exposure X = E·t (>= 0) -> value in [0, 1] (float32).

        (For ``"knee"`` and ``"linear"`` with a ``black_level``, X < 0 -- read noise below zero
        exposure -- maps to values down to :attr:`floor_value`, the value of code 0.)
        """
        shape = self.response_shape
        if shape == "gamma":
            x = np.clip(np.asarray(x, dtype=np.float32), 0.0, np.float32(self.x_white))
            w2 = np.float32(1.0 / (self.x_white * self.x_white))
            u = x * (np.float32(1.0) + x * w2) / (np.float32(1.0) + x)
            if self.black > 0:
                u = np.maximum(u - np.float32(self.black), 0.0) / np.float32(1.0 - self.black)
            return _srgb_encode(u).astype(np.float32)
        if shape == "s_curve":
            x = np.clip(np.asarray(x, dtype=np.float64), self.black, self.x_white)
            l0, l1 = self._logistic(self.black), self._logistic(self.x_white)
            return ((self._logistic(x) - l0) / (l1 - l0)).astype(np.float32)
        x = np.minimum(np.asarray(x, dtype=np.float32), np.float32(self.x_white))
        if shape == "linear":
            v = x / np.float32(self.x_white)
        else:  # knee
            kx, kv = np.float32(self.knee_exposure), np.float32(self.knee_value)
            v = np.where(x <= kx, kv * x / kx,
                         kv + (np.float32(1.0) - kv) * (x - kx) / (np.float32(self.x_white) - kx))
        return np.maximum(v, np.float32(self.floor_value)).astype(np.float32)

    def true_inverse_response(self, values) -> np.ndarray:
        """The exact inverse f^-1: value -> relative exposure X (float64).

        ``values`` is either an integer array of code values (0 .. 2**bits - 1; the pedestal
        ``black_level`` is taken off: value = (code - black_level) / (max_code - black_level)) or
        floats in [0, 1] (values of f). Values are clipped to the range of f; f^-1(1) = ``x_white``
        and f^-1(0) = x_black, the top of the exposure interval that prints as black (0 for
        ``"knee"`` and ``"linear"``, whose codes below the pedestal give negative X).
        """
        v = np.asarray(values)
        if np.issubdtype(v.dtype, np.integer):
            if self.black_level > 0:
                v = (v.astype(np.float64) - self.black_level) / self.code_span
            else:
                v = v.astype(np.float64) / self.max_code
        v = np.clip(v.astype(np.float64), self.floor_value, 1.0)
        shape = self.response_shape
        if shape == "s_curve":
            l0, l1 = self._logistic(self.black), self._logistic(self.x_white)
            lg = np.clip(l0 + v * (l1 - l0), 1e-300, 1.0 - 1e-16)
            return np.clip(MID_GREY * np.exp2(self.s_curve_stops * np.log(lg / (1.0 - lg))), self.black, self.x_white)
        if shape == "linear":
            return v * self.x_white
        if shape == "knee":
            kx, kv = self.knee_exposure, self.knee_value
            return np.where(v <= kv, v * kx / kv, kx + (v - kv) * (self.x_white - kx) / (1.0 - kv))
        u = _srgb_decode(v)
        u = self.black + u * (1.0 - self.black)
        # invert u = X (1 + X/w^2) / (1 + X):  X^2/w^2 + X (1 - u) - u = 0
        w2 = self.x_white ** 2
        b = 1.0 - u
        x = 0.5 * w2 * (-b + np.sqrt(b * b + 4.0 * u / w2))
        return np.minimum(x, self.x_white)

    @property
    def floor_code(self) -> int:
        """The code a zero exposure prints as: ``round(black_level)`` (0 without a pedestal)."""
        return int(np.floor(self.black_level + 0.5))

    def response_table(self) -> np.ndarray:
        """The true curve as ``shared/spec/formats.md`` writes it: (2**bits, 2) [value, exposure].

        Row v holds the relative exposure that produces code v: f^-1 of its value, except the
        floor row (:attr:`floor_code`, code 0 without a pedestal), whose exposure interval is
        [0, f^-1 of its upper rounding boundary) and which holds that interval's midpoint, so that
        the column is strictly positive and increasing (log-safe). Codes below the floor (below
        the pedestal: only noise reaches them, no exposure) hold the floor's exposure halved per
        code; score a recovered curve on codes above the floor only (:func:`response_error_stops`).
        """
        codes = np.arange(self.max_code + 1)
        expo = self.true_inverse_response(codes)
        c0 = self.floor_code
        top = (c0 + 0.5 - self.black_level) / self.code_span if self.black_level > 0 else 0.5 / self.max_code
        expo[c0] = 0.5 * float(self.true_inverse_response(top))
        if c0 > 0:
            expo[:c0] = expo[c0] * np.exp2(np.arange(-c0, 0, dtype=np.float64))
        return np.stack([codes.astype(np.float64), expo], axis=1)

    # ------------------------------------------------------------------ exposure
    def expected_value(self, irradiance, t: float) -> np.ndarray:
        """Noise-free value f(E·t) in [0, 1] before quantisation (float32)."""
        return self.response(np.asarray(irradiance, dtype=np.float32) * np.float32(t))

    def gain_map(self, shape, seed: int = 0) -> np.ndarray | None:
        """The fixed per-pixel gain pattern (PRNU) of this sensor: ``1 + prnu · N(0, 1)`` per pixel
        (float32, ``shape`` = (H, W)), from its own random stream (``seed``); None when ``prnu`` is 0."""
        if self.prnu <= 0:
            return None
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x9F1A]))
        g = rng.standard_normal(tuple(shape)[:2], dtype=np.float32)
        return (np.float32(1.0) + np.float32(self.prnu) * g).astype(np.float32)

    def expose(self, irradiance, t: float, rng: np.random.Generator | None = None, gain=None) -> np.ndarray:
        """Take one frame: irradiance E (float array, any shape) and exposure time t (s) -> image.

        ``gain`` (optional, (H, W)) is the sensor's fixed per-pixel gain (:meth:`gain_map`): it
        multiplies the signal X = E·t before the noise. Shot noise (Poisson in electrons) and
        Gaussian read noise, both scaled by ``noise``, are added to the linear signal; the well
        clips at ``full_well``; then the response curve, the pedestal ``black_level`` and
        quantisation to ``bits`` bits (uint8 for 8 bits, else uint16). With ``noise == 0`` and no
        gain the result is exactly round(black_level + (max_code - black_level) · f(E·t)).
        """
        if not t > 0:
            raise ValueError(f"exposure time must be > 0, got {t}")
        x = np.asarray(irradiance, dtype=np.float32) * np.float32(t)
        if gain is not None:
            g = np.asarray(gain, dtype=np.float32)
            x = x * (g[..., None] if x.ndim == g.ndim + 1 else g)
        if self.noise > 0:
            if rng is None:
                raise ValueError("a numpy Generator is needed when noise > 0")
            k = np.float32(self.electrons_per_unit)
            lam = np.clip(x * k, 0.0, 4.0 * self.full_well)   # beyond 4x full well the well is clipped anyway
            shot = rng.poisson(lam).astype(np.float32) - lam
            read = rng.standard_normal(x.shape, dtype=np.float32) * np.float32(self.read_noise)
            electrons = lam + np.float32(self.noise) * (shot + read)
            x = electrons / k
        v = self.response(x)
        if self.black_level > 0:
            code = np.clip(np.rint(np.float32(self.black_level) + v * np.float32(self.code_span)), 0, self.max_code)
        else:
            code = np.rint(v * np.float32(self.max_code))
        dtype = np.uint8 if self.bits == 8 else np.uint16
        return code.astype(dtype)

    # ------------------------------------------------------------------ metering
    def metered_value(self, values, weights=None) -> float:
        """What the exposure meter reads: the (weighted) mean of the values in [0, 1].

        ``values`` may be code values (integers; the pedestal ``black_level`` is taken off) or
        floats in [0, 1]; colour images are metered on their luma (Rec. 601 weights).
        """
        v = np.asarray(values)
        if np.issubdtype(v.dtype, np.integer):
            if self.black_level > 0:
                v = (v.astype(np.float32) - np.float32(self.black_level)) / np.float32(self.code_span)
            else:
                v = v.astype(np.float32) / self.max_code
        if v.ndim == 3:
            v = v @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
        if weights is None:
            return float(np.mean(v, dtype=np.float64))
        return float(np.sum(v * weights, dtype=np.float64) / np.sum(weights, dtype=np.float64))

    def target_value(self) -> float:
        """The metering target: the value of an 18 % grey card, f(0.18)."""
        return float(self.response(MID_GREY))

    def centre_exposure(self) -> float:
        """Log-centre of the code range: sqrt(f^-1(2.5 codes above the pedestal) · x_white), the
        relative exposure halfway (in stops) between the first code above black and the white clip."""
        first = 2.5 / (self.code_span if self.black_level > 0 else self.max_code)
        return float(np.sqrt(max(float(self.true_inverse_response(first)), 1e-12) * self.x_white))

    def description(self) -> str:
        """The response formula in words (for ``truth/scene.json``)."""
        f = {"gamma": "sRGB(max(u - black, 0) / (1 - black)), u = X (1 + X/x_white^2) / (1 + X)",
             "s_curve": f"(L(X) - L(black)) / (L(x_white) - L(black)), L(X) = 1 / (1 + exp(-log2(X / 0.18) / "
                        f"{self.s_curve_stops:g})), X clipped to [black, x_white]",
             "knee": f"{self.knee_value:g} X / {self.knee_exposure:g} up to X = {self.knee_exposure:g}, then linear "
                     f"to 1 at X = x_white",
             "linear": "X / x_white"}[self.response_shape]
        if self.black_level > 0:
            f = f"code = black_level + (max_code - black_level) * f, black_level = {self.black_level:g} DN, f = " + f
        return f + ", X = radiance * exposure_s" + (" * pixel_gain" if self.prnu > 0 else "")

    def meter(self, irradiance, t: float, weights=None, *, meter_factor: int = 2) -> float:
        """What the camera's exposure meter reads for irradiance E at exposure t (noise-free).

        Like a real metering sensor it works at a lower resolution: E (luma, if colour) and the
        weights are area-averaged by ``meter_factor``, then the (weighted) mean of the value
        f(E·t) is taken.
        """
        e, w = self._meter_grid(irradiance, weights, meter_factor)
        return self.metered_value(self.expected_value(e, t), w)

    @staticmethod
    def _meter_grid(irradiance, weights, meter_factor):
        import cv2

        e = np.asarray(irradiance, dtype=np.float32)
        if e.ndim == 3:
            e = e @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
        w = None if weights is None else np.asarray(weights, dtype=np.float32)
        if meter_factor > 1 and min(e.shape) >= 8 * meter_factor:
            size = (e.shape[1] // meter_factor, e.shape[0] // meter_factor)
            e = cv2.resize(e, size, interpolation=cv2.INTER_AREA)
            if w is not None:
                w = cv2.resize(w, size, interpolation=cv2.INTER_AREA)
        return e, w

    def auto_exposure(self, irradiance, weights=None, *, target: float | None = None,
                      t_bounds=(1e-9, 1e6), meter_factor: int = 2) -> float:
        """Exposure time (s) that a plain camera's meter chooses for this irradiance.

        The meter (:meth:`meter`) reads the (centre-weighted, if ``weights``) mean of the value
        f(E·t), as a camera does in its live view, and the exposure is adjusted until the reading
        equals ``target`` (default: the 18 % grey value f(0.18)). The monotone equation is solved
        by bisection in log t (noise-free: what a converged live-view loop settles to).
        """
        e, w = self._meter_grid(irradiance, weights, meter_factor)
        target = self.target_value() if target is None else float(target)
        if not 0.0 < target < 1.0:
            raise ValueError(f"target must lie in (0, 1), got {target}")
        lo, hi = np.log(t_bounds[0]), np.log(t_bounds[1])
        for _ in range(36):                       # 36 halvings of ln(1e15): 1e-9 relative in t
            mid = 0.5 * (lo + hi)
            if self.metered_value(self.expected_value(e, np.exp(mid)), w) < target:
                lo = mid
            else:
                hi = mid
        return float(np.exp(0.5 * (lo + hi)))


def response_error_stops(exposure, camera: Camera, codes=None) -> float:
    """RMS error, in stops, of a recovered response curve against ``camera``'s true one.

    ``exposure`` holds the recovered relative exposure of every code (``(2**bits,)`` or
    ``(2**bits, C)``, the second column of a ``formats.md`` response CSV; any global scale, as
    formats.md allows). The error is ``log2(recovered / true)`` on the codes strictly between the
    floor (:attr:`Camera.floor_code`, the pedestal) and the top code -- the codes some positive
    exposure produces -- or on ``codes`` if given, after removing its median (the free global
    scale). Non-positive recovered exposures count as missing and are skipped.
    """
    e = np.asarray(exposure, dtype=np.float64)
    if e.shape[0] != camera.max_code + 1:
        raise ValueError(f"expected {camera.max_code + 1} rows (one per code), got {e.shape[0]}")
    true = camera.response_table()[:, 1]
    if codes is None:
        codes = np.arange(camera.floor_code + 1, camera.max_code)
    codes = np.asarray(codes, dtype=np.intp)
    e = e[codes].reshape(len(codes), -1)
    t = true[codes][:, None]
    ok = np.isfinite(e) & (e > 0)
    if not np.any(ok):
        raise ValueError("no positive recovered exposure on the scored codes")
    d = np.log2(np.where(ok, e, 1.0) / t)
    out = []
    for c in range(d.shape[1]):
        dc = d[ok[:, c], c]
        out.append(dc - np.median(dc))
    r = np.concatenate(out)
    return float(np.sqrt(np.mean(r * r)))
