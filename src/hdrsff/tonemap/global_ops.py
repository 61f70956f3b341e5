"""The global tone-mapping operators of the paper's Table 2 (HDR Toolbox, pre-2017 "HT-old").

One function per operator, registered under the name ``--tonemap NAME`` selects.  Formulas,
parameters and defaults are those of the HDR Toolbox (F. Banterle) as preserved in the HT-old
fork ``stoneyang/HDR_Toolbox`` (``source_code/Tmo/*.m``), which the Table 2 names
(``TumblinRushmeierTMO``, ``ReinhardBilTMO``, ...) refer to; ``shared/spec/hdr.md`` section 2.2
is the contract, section 2.3 lists the OpenCV / colour-hdri counterparts and section 2.4 the two
operators that exist in no public code (``global-sgb``, ``global-pow-sgb``).

===================== ======= ========= ======== ========== ===================================
name                  kind    channels  encoding absolute   HT function
===================== ======= ========= ======== ========== ===================================
``drago``             frame   luminance rec709   no         ``DragoTMO``
``ferwerda``          frame   colour    gamma    **yes**    ``FerwerdaTMO``
``logarithmic``       frame   luminance gamma    no (*)     ``LogarithmicTMO``
``normalize``         frame   luminance gamma    no         ``NormalizeTMO``
``reinhard``          frame   luminance gamma    no         ``ReinhardTMO`` (global mode)
``schlick``           frame   luminance gamma    no         ``SchlickTMO``
``tumblin-rushmeier`` frame   luminance gamma    **yes**    ``TumblinRushmeierTMO``
``ward-global``       frame   luminance gamma    **yes**    ``WardGlobalTMO``
``ward-histogram``    frame   luminance gamma    no         ``WardHistAdjTMO``
``global-sgb``        stack   luminance gamma    no         none (spec 2.4 assumption)
``global-pow-sgb``    stack   luminance gamma    no         none (spec 2.4 assumption)
===================== ======= ========= ======== ========== ===================================

(*) ``log10(1 + q L) / log10(1 + k Lmax)`` is not invariant to the radiance scale (linear for
``L << 1``, logarithmic for ``L >> 1``) although HT does not treat it as absolute: its output
depends on the relative-radiance normalisation of the merge (spec section 1.8).

Conventions (spec section 2.1):

* ``kind="frame"`` operators take their statistics (max, percentiles, log-mean, histogram) from
  each slice separately, as HT does per image; :func:`hdrsff.tonemap.tonemap_stack` calls them
  slice by slice.  ``global-sgb`` / ``global-pow-sgb`` (``kind="stack"``) take one statistic
  over the whole stack.  Every operator accepts ``mask`` (bool (H, W), or (P, H, W) for the
  stack ones): the statistics are then taken over the specimen only (spec section 4.3); the
  mapping itself is applied to every pixel.
* Outputs are *linear* display luminance, as HT's (most lie in [0, 1]; some, e.g. Reinhard with
  its automatic white point or Ferwerda, can exceed 1 and are clipped by the encoding).  Drago's
  default encoding is HT ``GammaDrago`` (``"rec709"``), the others ``GammaTMO(.., 2.2)``.
* HT quantiles are ``MaxQuart`` (sort, take element ``round(n p)``, 1-based): :func:`ht_quantile`.
  HT's ``logMean`` is ``exp(mean(ln(L + 1e-6)))``: :func:`log_mean`.  Both, and Reinhard's key and
  white point, are :mod:`hdrsff.tonemap._ht`'s, shared with :mod:`.local_ops`.
* Non-finite results are set to 0, as HT's ``RemoveSpecials``; an all-black image maps to 0.

Absolute luminance.  Ferwerda, Tumblin-Rushmeier and Ward's global operator model the eye and
a display of ``Ld_Max = 100`` cd/m^2, so they expect the world luminance in cd/m^2 (registered
``absolute=True``).  :func:`hdrsff.tonemap.tonemap_stack` multiplies the relative radiance by its
``radiance_scale`` argument (cd/m^2 per unit) before calling them; when it is omitted it uses the
relative radiance *as* cd/m^2 (scale 1) and warns.  :func:`default_radiance_scale` gives a
principled value to pass instead: the scale that puts the geometric mean of the stack's positive
luminance (over the mask) at ``target_cd_m2 = 50`` cd/m^2, half the display maximum, i.e. the
adaptation level Ferwerda's defaults assume (``Lda = LdMax / 2``).  Record the value used
(e.g. in the run's metadata): the absolute operators' output depends on it.  Drago's and
Ashikhmin's ``Ld_Max`` only scales the display output (Drago as defined here divides by the
log-mean, so it is scale invariant).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from ._ht import HT_LOGMEAN_DELTA, log_mean, reinhard_alpha, reinhard_white_point
from ._ht import max_quart as ht_quantile
from ._ht import stat_values
from .primitives import as_mask, luminance, masked_values, stack_quantiles
from .registry import register

FERWERDA_RGB = (1.05, 0.97, 1.27)
"""Ferwerda's scotopic (rod) colour vector ``v`` in HT ``FerwerdaTMO.m`` (grey images use 1)."""

TUMBLIN_DELTA = 2.3e-5
"""Offset of HT ``gammaTumRushTMO.m`` and of Tumblin-Rushmeier's world adaptation."""

_TINY = float(np.finfo(np.float32).tiny)


# --------------------------------------------------------------------------------------------
# Small helpers (the HT statistics -- MaxQuart, logMean, Reinhard's key and white point --
# live in :mod:`._ht`, shared with the local operators)
# --------------------------------------------------------------------------------------------
def _clean(y) -> np.ndarray:
    """float32 copy with NaN / +-Inf set to 0 (HT ``RemoveSpecials``)."""
    y = np.asarray(y, dtype=np.float32)
    bad = ~np.isfinite(y)
    if bad.any():
        y = np.where(bad, np.float32(0), y)
    return y


def _frame_lum(lum) -> np.ndarray:
    lum = np.asarray(lum, dtype=np.float32)
    if lum.ndim != 2:
        raise ValueError(f"a frame operator needs one (H, W) luminance slice, got shape {lum.shape}")
    return np.maximum(lum, 0)


def default_radiance_scale(radiance, *, target_cd_m2: float = 50.0, mask=None) -> float:
    """A radiance scale (cd/m^2 per unit of relative radiance) for the absolute operators.

    ``s = target_cd_m2 / exp(mean(ln L))`` over the positive luminance of the whole stack (and
    ``mask``): the stack's geometric-mean luminance becomes ``target_cd_m2``.  The default 50
    cd/m^2 is half of HT's display maximum ``Ld_Max = 100`` cd/m^2, the adaptation luminance
    Ferwerda's defaults assume (``Lda = LdMax / 2``); Tumblin-Rushmeier's display adaptation is
    20 cd/m^2 and Ward's global operator reaches ``m = 1`` at ``Lwa = Ld_Max / 2 = 50``.

    Parameters
    ----------
    radiance : ndarray, (P, H, W) or (P, H, W, 3)
        Relative radiance stack.
    target_cd_m2 : float
        Luminance (cd/m^2) the geometric mean is mapped to.
    mask : ndarray of bool, (H, W) or (P, H, W), optional
        Specimen mask (background excluded from the mean).

    Returns
    -------
    float
        Pass it as ``tonemap_stack(..., radiance_scale=s)`` and record it; 1.0 for a black stack.
    """
    rad = np.asarray(radiance, dtype=np.float32)
    lum = luminance(rad, colour=rad.ndim == 4)
    if lum.ndim != 3:
        raise ValueError(f"radiance must be a (P, H, W) or (P, H, W, 3) stack, got shape {rad.shape}")
    m = as_mask(mask, lum.shape)
    v = masked_values(lum, m)
    v = v[v > 0]
    if v.size == 0:
        return 1.0
    return float(target_cd_m2) / float(np.exp(np.mean(np.log(v), dtype=np.float64)))


# --------------------------------------------------------------------------------------------
# Drago et al. 2003
# --------------------------------------------------------------------------------------------
def drago_curve(lum, l_wa: float, l_max: float, *, bias: float = 0.85, ld_max: float = 100.0) -> np.ndarray:
    """Drago's adaptive logarithmic curve for given world adaptation ``l_wa`` and maximum ``l_max``.

    ``Lw = L / l_wa``, ``Lmax_w = l_max / l_wa``,
    ``Ld = (ld_max / 100) / log10(1 + Lmax_w) * ln(1 + Lw) / ln(2 + 8 (Lw / Lmax_w)^(ln b / ln 0.5))``
    (Drago, Myszkowski, Annen & Chiba, Eurographics 2003, eq. 4; ``shared/spec/hdr.md`` 2.2
    item 2).  ``Ld(l_max) = ld_max / 100``.  The core of :func:`drago_tonemap` (and, with
    OpenCV's statistics, of ``cv2.TonemapDrago``).
    """
    lum = np.maximum(np.asarray(lum, dtype=np.float32), 0)
    if not (l_max > 0 and l_wa > 0):
        return np.zeros(lum.shape, np.float32)
    c1 = math.log(bias) / math.log(0.5)
    lmax_w = float(l_max) / float(l_wa)
    c2 = (float(ld_max) / 100.0) / math.log10(1.0 + lmax_w)
    lw = lum * np.float32(1.0 / l_wa)
    num = np.log1p(lw)
    den = np.log(np.float32(2) + np.float32(8) * np.power(lw * np.float32(1.0 / lmax_w), np.float32(c1)))
    return _clean(np.float32(c2) * num / den)


@register("drago", kind="frame", channels="luminance", encoding="rec709", family="global",
          aliases=("drago03", "dragotmo"))
def drago_tonemap(lum, *, mask=None, ld_max: float = 100.0, bias: float = 0.85, l_max: float | None = None) -> np.ndarray:
    """Drago et al. (2003) adaptive logarithmic mapping, HT ``DragoTMO`` (per-slice statistics).

    ``L_wa = logMean(L) / (1 + b - 0.85)^5``, then :func:`drago_curve`:
    ``Ld = [(Ld_Max/100) / log10(1 + Lmax_w)] ln(1 + Lw) / ln(2 + 8 (Lw/Lmax_w)^(ln b / ln 0.5))``
    with ``Lw = L / L_wa`` and ``Lmax_w = LMax / L_wa`` (``shared/spec/hdr.md`` 2.2 item 2; HT-old
    ``source_code/Tmo/DragoTMO.m``).

    Parameters
    ----------
    lum : ndarray (H, W)
        Luminance of one slice (relative radiance; the result is invariant to its scale).
    mask : ndarray of bool (H, W), optional
        Pixels over which ``logMean`` and ``LMax`` are taken.
    ld_max : float
        Display maximum ``Ld_Max`` in cd/m^2 (100); the output is ``Ld_Max / 100`` at ``LMax``.
    bias : float
        Bias ``b`` in (0, 1] (0.85, the paper's recommended value and HT's default).
    l_max : float, optional
        World maximum ``LMax`` (default: max of ``L``); HT accepts it so that a video can pass a
        smoothed maximum.

    Returns
    -------
    Ld : ndarray, float32, (H, W), linear, in [0, Ld_Max/100] for ``L <= LMax``.  HT asks for
    ``GammaDrago`` (Rec. 709-like) encoding, the registered default.

    Notes
    -----
    Older HT-old revisions (2010-13) applied the curve to ``L`` itself (no ``L_wa`` division, so
    they depended on the radiance scale); the spec's version divides by the log-mean, as the paper
    does, and HT-new's ``DragoTMO`` is the same formula.  ``cv2.createTonemapDrago`` differs
    (spec 2.3): it first min-max normalises the image, takes the log-mean of ``max(gray, 1e-4)``
    without the bias term, applies the same curve without the ``1/log10(1 + Lmax_w)`` factor and
    min-max normalises again before its gamma; the tests reproduce those steps on
    :func:`drago_curve`.
    """
    lum = _frame_lum(lum)
    if not 0 < bias <= 1:
        raise ValueError(f"bias must lie in (0, 1], got {bias}")
    v = stat_values(lum, mask)
    lmax = float(v.max()) if l_max is None else float(l_max)
    if not lmax > 0:
        return np.zeros(lum.shape, np.float32)
    lwa = log_mean(v) / (1.0 + bias - 0.85) ** 5
    return drago_curve(lum, lwa, lmax, bias=bias, ld_max=ld_max)


# --------------------------------------------------------------------------------------------
# Ferwerda et al. 1996
# --------------------------------------------------------------------------------------------
def tp_ferwerda(la: float) -> float:
    """Photopic (cone) threshold ``t(La)`` of Ferwerda et al. 1996, HT ``Tmo/util/TpFerwerda.m``.

    ``log t = -0.72`` for ``log La <= -2.6``, ``log La - 1.255`` for ``log La >= 1.9``, otherwise
    ``(0.249 log La + 0.65)^2.7 - 0.72`` (log10, cd/m^2).
    """
    x = math.log10(la) if la > 0 else -math.inf
    if x <= -2.6:
        lt = -0.72
    elif x >= 1.9:
        lt = x - 1.255
    else:
        lt = (0.249 * x + 0.65) ** 2.7 - 0.72
    return 10.0 ** lt


def ts_ferwerda(la: float) -> float:
    """Scotopic (rod) threshold ``t(La)`` of Ferwerda et al. 1996, HT ``Tmo/util/TsFerwerda.m``.

    ``log t = -2.86`` for ``log La <= -3.94``, ``log La - 0.395`` for ``log La >= -1.44``,
    otherwise ``(0.405 log La + 1.6)^2.18 - 2.86`` (log10, cd/m^2).
    """
    x = math.log10(la) if la > 0 else -math.inf
    if x <= -3.94:
        lt = -2.86
    elif x >= -1.44:
        lt = x - 0.395
    else:
        lt = (0.405 * x + 1.6) ** 2.18 - 2.86
    return 10.0 ** lt


@register("ferwerda", kind="frame", channels="colour", encoding="gamma", absolute=True, family="global",
          aliases=("ferwerda96", "ferwerdatmo"))
def ferwerda_tonemap(img, *, mask=None, ld_max: float = 100.0, l_da: float | None = None,
                     l_wa: float | None = None) -> np.ndarray:
    """Ferwerda et al. (1996) visual-adaptation model, HT-old ``FerwerdaTMO`` (absolute, cd/m^2).

    ``mR = Tp(Lda) / Tp(Lwa)``, ``mC = Ts(Lda) / Ts(Lwa)``,
    ``k = clamp((1 - (Lwa/2 - 0.01) / (10 - 0.01))^2, 0, 1)``,
    ``out_c = (mC C_c + v_c mR k L) / Ld_Max`` with ``v = (1.05, 0.97, 1.27)`` (1 for grey)
    (``shared/spec/hdr.md`` 2.2 item 4; HT-old ``source_code/Tmo/FerwerdaTMO.m``,
    :func:`tp_ferwerda`, :func:`ts_ferwerda`).

    Parameters
    ----------
    img : ndarray (H, W) or (H, W, 3)
        One slice of world radiance in cd/m^2 (the dispatcher applies ``radiance_scale``).
    mask : ndarray of bool (H, W), optional
        Pixels over which the default ``Lwa`` quantile is taken.
    ld_max : float
        Display maximum ``LdMax`` in cd/m^2 (100).
    l_da : float, optional
        Display adaptation luminance ``Lda`` in cd/m^2 (default ``LdMax / 2``, "as in the
        original paper").
    l_wa : float, optional
        World adaptation luminance ``Lwa`` in cd/m^2 (default ``P99.9(L) / 2``, HT ``MaxQuart``).

    Returns
    -------
    out : ndarray, float32, shape of ``img``, linear, not clipped (HT-old does not clip; the
    display encoding does).

    Notes
    -----
    Reproduces HT-old as written, including what HT-new later corrected: ``mR`` (rods) uses the
    photopic ``Tp`` and ``mC`` (cones) the scotopic ``Ts`` -- swapped relative to the paper --
    and ``k`` is clamped *after* squaring, so it falls to 0 at ``Lwa = 20`` cd/m^2 but rises
    again to 1 (full rod term) at ``Lwa ~ 40`` cd/m^2 and above, instead of staying 0 above the
    mesopic range.  HT-new uses ``Tp`` for
    ``mC``, ``Ts`` for ``mR``, ``k = WalravenValeton_k(Lwa)``, ``Lwa = max(L) / 2`` and clamps the
    output to [0, 1].  No OpenCV or colour-hdri counterpart exists.
    """
    x = np.maximum(np.asarray(img, dtype=np.float32), 0)
    colour = x.ndim == 3 and x.shape[-1] == 3
    if not (x.ndim == 2 or colour):
        raise ValueError(f"ferwerda needs one (H, W) or (H, W, 3) slice, got shape {x.shape}")
    lum = luminance(x, colour=True) if colour else x
    lda = float(ld_max) / 2.0 if l_da is None else float(l_da)
    lwa = ht_quantile(stat_values(lum, mask), 0.999) / 2.0 if l_wa is None else float(l_wa)
    m_r = tp_ferwerda(lda) / tp_ferwerda(lwa)
    m_c = ts_ferwerda(lda) / ts_ferwerda(lwa)
    k = min(max((1.0 - (lwa / 2.0 - 0.01) / (10.0 - 0.01)) ** 2, 0.0), 1.0)
    inv = np.float32(1.0 / float(ld_max))
    if colour:
        vec = np.asarray(FERWERDA_RGB, np.float32)
        out = (np.float32(m_c) * x + (np.float32(m_r * k) * vec) * lum[..., None]) * inv
    else:
        out = (np.float32(m_c) * x + np.float32(m_r * k) * x) * inv
    return _clean(out)


# --------------------------------------------------------------------------------------------
# Logarithmic, Normalize
# --------------------------------------------------------------------------------------------
@register("logarithmic", kind="frame", channels="luminance", encoding="gamma", family="global",
          aliases=("logarithmictmo",))
def logarithmic_tonemap(lum, *, mask=None, q: float = 1.0, k: float = 1.0) -> np.ndarray:
    """Logarithmic mapping, HT ``LogarithmicTMO``: ``Ld = log10(1 + q L) / log10(1 + k LMax)``.

    (``shared/spec/hdr.md`` 2.2 item 6; HT-old ``source_code/Tmo/LogarithmicTMO.m``.)

    Parameters
    ----------
    lum : ndarray (H, W)
        Luminance of one slice.  The curve is *not* scale invariant (about linear below
        ``L = 1/q``, logarithmic above), so it depends on the relative-radiance normalisation.
    mask : ndarray of bool (H, W), optional
        Pixels over which ``LMax`` is taken.
    q, k : float
        Appearance parameters, clamped to ``>= 1`` as HT does (1, 1).

    Returns
    -------
    Ld : ndarray, float32, (H, W), linear, in [0, 1] for ``L <= LMax`` when ``q <= k``.

    Notes
    -----
    colour-hdri ``tonemapping_operator_logarithmic(q=1, k=1)`` is the same formula (tested).
    """
    lum = _frame_lum(lum)
    q, k = max(float(q), 1.0), max(float(k), 1.0)
    lmax = float(stat_values(lum, mask).max())
    if not lmax > 0:
        return np.zeros(lum.shape, np.float32)
    den = math.log10(1.0 + lmax * k)
    return _clean(np.log10(np.float32(1) + lum * np.float32(q)) * np.float32(1.0 / den))


@register("normalize", kind="frame", channels="luminance", encoding="gamma", family="global",
          aliases=("normalise", "normalizetmo"))
def normalize_tonemap(lum, *, mask=None, robust: bool = True) -> np.ndarray:
    """Division by the (robust) maximum, HT ``NormalizeTMO``: ``Ld = L / P99.9(L)``.

    (``shared/spec/hdr.md`` 2.2 item 8; HT-old ``source_code/Tmo/NormalizeTMO.m``, "robust max"
    ``MaxQuart(L, 0.999)``.)

    Parameters
    ----------
    lum : ndarray (H, W)
        Luminance of one slice (result invariant to its scale).
    mask : ndarray of bool (H, W), optional
        Pixels over which the maximum is taken.
    robust : bool
        True (default, HT ``bRobust = 1``): divide by the 99.9th percentile (HT ``MaxQuart``);
        False: by ``max(L)``, as colour-hdri ``tonemapping_operator_normalisation`` and, for an
        image whose minimum is 0, ``cv2.createTonemap(1.0)`` (both tested).

    Returns
    -------
    Ld : ndarray, float32, (H, W), linear; values above the percentile exceed 1 (clipped by the
    encoding).
    """
    lum = _frame_lum(lum)
    v = stat_values(lum, mask)
    top = ht_quantile(v, 0.999) if robust else float(v.max())
    if not top > 0:
        return np.zeros(lum.shape, np.float32)
    return _clean(lum * np.float32(1.0 / top))


# --------------------------------------------------------------------------------------------
# Reinhard et al. 2002, global
# --------------------------------------------------------------------------------------------
@register("reinhard", kind="frame", channels="luminance", encoding="gamma", family="global",
          aliases=("reinhard02", "reinhardtmo", "reinhard-global"))
def reinhard_tonemap(lum, *, mask=None, alpha: float | None = None, white: float | None = None) -> np.ndarray:
    """Reinhard et al. (2002) photographic operator, global mode (HT-old ``ReinhardTMO`` default).

    ``Ls = alpha L / logMean(L)``, ``Ld = Ls (1 + Ls / Lwhite^2) / (1 + Ls)``
    (``shared/spec/hdr.md`` 2.2 item 10; HT-old ``source_code/Tmo/ReinhardTMO.m`` with
    ``pLocal = 0``, :func:`reinhard_alpha`, :func:`reinhard_white_point`).

    Parameters
    ----------
    lum : ndarray (H, W)
        Luminance of one slice (result invariant to its scale).
    mask : ndarray of bool (H, W), optional
        Pixels over which the log-mean, the key and the white point are estimated.
    alpha : float, optional
        Key ("exposure"); default :func:`reinhard_alpha` (automatic, per slice).
    white : float, optional
        White point ``Lwhite`` in units of ``Ls``; default :func:`reinhard_white_point`.
        ``numpy.inf`` gives the simple ``Ls / (1 + Ls)``.

    Returns
    -------
    Ld : ndarray, float32, (H, W), linear; exceeds 1 above the white point (clipped by the
    encoding).

    Notes
    -----
    The local (dodging-and-burning) mode and ``ReinhardBilTMO`` live in the local module.
    OpenCV's ``createTonemapReinhard`` and colour-hdri's ``tonemapping_operator_Reinhard2004``
    are the Reinhard & Devlin 2005 photoreceptor model ``C / (C + (f I_a)^m)``; with ``m = 1``,
    global adaptation (``a = c = 0``), ``f = ln alpha`` and ``Lwhite = inf`` it reduces to this
    operator up to the log-mean's offset (tested against colour-hdri).  Some older HT revisions
    used the 11 % quantile for ``Lmin`` in the key estimate; the spec's 1 % is used here.
    """
    lum = _frame_lum(lum)
    v = stat_values(lum, mask)
    if not (v > 0).any():
        return np.zeros(lum.shape, np.float32)
    a = reinhard_alpha(v) if alpha is None else float(alpha)
    w = reinhard_white_point(v) if white is None else float(white)
    inv_w2 = 1.0 / (w * w) if w > 0 else math.inf
    ls = lum * np.float32(a / log_mean(v))
    return _clean(ls * (np.float32(1) + ls * np.float32(inv_w2)) / (np.float32(1) + ls))


# --------------------------------------------------------------------------------------------
# Schlick 1994
# --------------------------------------------------------------------------------------------
SCHLICK_MODES = ("standard", "calib", "nonuniform")


@register("schlick", kind="frame", channels="luminance", encoding="gamma", family="global",
          aliases=("schlick94", "schlicktmo"))
def schlick_tonemap(lum, *, mask=None, mode: str = "nonuniform", p: float = 200.0, bit: int = 8,
                    dl0: float = 1.0, k: float = 0.5) -> np.ndarray:
    """Schlick (1994) rational quantisation, HT ``SchlickTMO``: ``Ld = p L / ((p - 1) L + LMax)``.

    (``shared/spec/hdr.md`` 2.2 item 11; HT-old ``source_code/Tmo/SchlickTMO.m``.)

    Modes (``LMin`` is the smallest *positive* luminance, ``LMax`` the maximum):

    * ``"standard"``: ``p`` as given (clamped to ``>= 1``);
    * ``"calib"``: ``p = dL0 LMax / (2^bit LMin)``;
    * ``"nonuniform"`` (HT default): the calib ``p`` times ``1 - k + k L / sqrt(LMax LMin)``,
      a per-pixel ``p`` (the curve stays increasing in ``L``).

    Parameters
    ----------
    lum : ndarray (H, W)
        Luminance of one slice (result invariant to its scale).
    mask : ndarray of bool (H, W), optional
        Pixels over which ``LMin`` and ``LMax`` are taken.
    mode : {"standard", "calib", "nonuniform"}
    p : float
        Model parameter of the standard mode (HT default ``1 / 0.005 = 200``).
    bit : int
        Quantisation bits (8).
    dl0 : float
        Smallest distinguishable display step ``dL0`` (1).
    k : float
        Non-uniformity weight in [0, 1] (0.5).

    Returns
    -------
    Ld : ndarray, float32, (H, W), linear, in [0, 1] for ``L <= LMax``.

    Notes
    -----
    colour-hdri ``tonemapping_operator_Schlick1994(p)`` is the standard mode only, and does not
    clamp ``p`` (tested equal).
    """
    lum = _frame_lum(lum)
    if mode not in SCHLICK_MODES:
        raise ValueError(f"mode must be one of {SCHLICK_MODES}, not {mode!r}")
    v = stat_values(lum, mask)
    lmax = float(v.max())
    if not lmax > 0:
        return np.zeros(lum.shape, np.float32)
    pos = v[v > 0]
    lmin = float(pos.min())
    if mode == "standard":
        pp = np.float32(max(float(p), 1.0))
    else:
        p0 = float(dl0) * lmax / (2.0 ** int(bit) * lmin)
        if mode == "calib":
            pp = np.float32(p0)
        else:
            pp = np.float32(p0) * (np.float32(1 - k) + np.float32(k / math.sqrt(lmax * lmin)) * lum)
    return _clean(pp * lum / ((pp - np.float32(1)) * lum + np.float32(lmax)))


# --------------------------------------------------------------------------------------------
# Tumblin & Rushmeier 1993 (revised 1999)
# --------------------------------------------------------------------------------------------
def tumblin_gamma(x):
    """Tumblin-Rushmeier's gamma, HT ``Tmo/util/gammaTumRushTMO.m``.

    ``gamma(x) = 1.855 + 0.4 log10(x + 2.3e-5)`` for ``x <= 100`` cd/m^2, otherwise 2.655.
    """
    x = np.asarray(x, dtype=np.float64)
    g = np.where(x <= 100, 1.855 + 0.4 * np.log10(np.maximum(x, 0) + TUMBLIN_DELTA), 2.655)
    return float(g) if g.ndim == 0 else g


@register("tumblin-rushmeier", kind="frame", channels="luminance", encoding="gamma", absolute=True,
          family="global", aliases=("tumblin", "tumblin99", "tumblinrushmeiertmo"))
def tumblin_rushmeier_tonemap(lum, *, mask=None, l_da: float = 20.0, ld_max: float = 100.0, c_max: float = 100.0,
                              l_wa: float | None = None) -> np.ndarray:
    """Tumblin & Rushmeier (1993; revised by Tumblin et al. 1999), HT-old ``TumblinRushmeierTMO`` (absolute).

    ``gamma_w = gamma(Lwa)``, ``gamma_d = gamma(Lda)``, ``gamma_wd = gamma_w / (1.855 + 0.4 ln Lda)``,
    ``m = sqrt(CMax)^(gamma_wd - 1)``, ``Ld = m Lda (L / Lwa)^(gamma_w / gamma_d) / LdMax``
    (``shared/spec/hdr.md`` 2.2 item 12; HT-old ``source_code/Tmo/TumblinRushmeierTMO.m``,
    :func:`tumblin_gamma`).

    Parameters
    ----------
    lum : ndarray (H, W)
        World luminance of one slice in cd/m^2 (the dispatcher applies ``radiance_scale``).
    mask : ndarray of bool (H, W), optional
        Pixels over which the default ``Lwa`` is taken.
    l_da : float
        Display adaptation luminance ``Lda``, cd/m^2 (20; HT suggests 10-30).
    ld_max : float
        Display maximum ``LdMax``, cd/m^2 (100).
    c_max : float
        Maximum display contrast ``CMax`` (100).
    l_wa : float, optional
        World adaptation luminance, cd/m^2; default ``exp(mean(ln(L + 2.3e-5)))``.

    Returns
    -------
    Ld : ndarray, float32, (H, W), linear, not clipped.

    Notes
    -----
    ``gamma_wd`` mixes ``log10`` (in ``gamma``) and ``ln`` (in its denominator) exactly as HT-old;
    colour-hdri ``tonemapping_operator_Tumblin1999(L_da=20, C_max=100, L_max=100)`` copies it
    (tested equal).  HT-new ``TumblinTMO`` writes ``m`` as ``CMax^((gamma_wd - 1)/2)``, the same
    value.  For very dark scenes (``Lwa`` below about 2e-5 cd/m^2) ``gamma_w <= 0`` and the curve
    inverts, as in HT: give a sensible ``radiance_scale`` (:func:`default_radiance_scale`).
    """
    lum = _frame_lum(lum)
    if not (l_da > 0 and ld_max > 0 and c_max > 0):
        raise ValueError("l_da, ld_max and c_max must be positive")
    if l_wa is None:
        v = stat_values(lum, mask)
        lwa = float(np.exp(np.mean(np.log(v + np.float32(TUMBLIN_DELTA)), dtype=np.float64)))
    else:
        lwa = float(l_wa)
    if not lwa > 0:
        return np.zeros(lum.shape, np.float32)
    g_w = tumblin_gamma(lwa)
    g_d = tumblin_gamma(l_da)
    g_wd = g_w / (1.855 + 0.4 * math.log(l_da))
    m = math.sqrt(c_max) ** (g_wd - 1.0)
    ld = np.power(lum * np.float32(1.0 / lwa), np.float32(g_w / g_d)) * np.float32(m * l_da / ld_max)
    return _clean(ld)


# --------------------------------------------------------------------------------------------
# Ward 1994 (global contrast-based scale factor)
# --------------------------------------------------------------------------------------------
@register("ward-global", kind="frame", channels="luminance", encoding="gamma", absolute=True, family="global",
          aliases=("ward94", "wardglobaltmo"))
def ward_global_tonemap(lum, *, mask=None, ld_max: float = 100.0) -> np.ndarray:
    """Ward (1994) contrast-based scale factor, HT ``WardGlobalTMO`` (absolute).

    ``m = [(1.219 + (Ld_Max / 2)^0.4) / (1.219 + Lwa^0.4)]^2.5``, ``Lwa = logMean(L)``,
    ``Ld = m L / Ld_Max`` (``shared/spec/hdr.md`` 2.2 item 13; HT-old
    ``source_code/Tmo/WardGlobalTMO.m``; Ward, "A contrast-based scalefactor for luminance
    display", Graphics Gems IV, 1994).

    Parameters
    ----------
    lum : ndarray (H, W)
        World luminance of one slice in cd/m^2 (the dispatcher applies ``radiance_scale``).
    mask : ndarray of bool (H, W), optional
        Pixels over which ``Lwa`` is taken.
    ld_max : float
        Display maximum, cd/m^2 (100; HT replaces a negative value by 100).

    Returns
    -------
    Ld : ndarray, float32, (H, W), linear (a pure scaling), not clipped.  At
    ``Lwa = Ld_Max / 2`` the scale is ``m = 1``.
    """
    lum = _frame_lum(lum)
    ld_max = 100.0 if ld_max < 0 else float(ld_max)
    v = stat_values(lum, mask)
    if not (v > 0).any():
        return np.zeros(lum.shape, np.float32)
    lwa = log_mean(v)
    m = ((1.219 + (ld_max / 2.0) ** 0.4) / (1.219 + lwa ** 0.4)) ** 2.5
    return _clean(lum * np.float32(m / ld_max))


# --------------------------------------------------------------------------------------------
# Ward Larson, Rushmeier & Piatko 1997 (histogram adjustment)
# --------------------------------------------------------------------------------------------
def ward_downsample_shape(shape) -> tuple[int, int]:
    """Size (rows, cols) HT ``Tmo/util/WardDownsampling.m`` resizes to: about one pixel per degree.

    The image is assumed to span a field of view of ``2 atan(n / (1.5 max(n, m)))`` on each
    axis; ``f = 2 tan(view / 2) / 0.01745`` (1 degree in radians) pixels, rounded.  The longer
    side becomes ``round(2 / (1.5 * 0.01745)) = 76`` pixels.
    """
    n, m = int(shape[0]), int(shape[1])
    big = max(n, m)
    rows, cols = [], []
    for size, out in ((m, cols), (n, rows)):
        view = 2.0 * math.atan(size / (2.0 * big * 0.75))
        out.append(int(math.floor(2.0 * math.tan(view / 2.0) / 0.01745 + 0.5)))
    return max(rows[0], 1), max(cols[0], 1)


def histogram_ceiling(hist, k: float, tolerance: float = 0.025, max_iter: int = 1000) -> np.ndarray:
    """Ward's histogram ceiling: cap every bin at ``T k`` until a pass trims at most ``tolerance``.

    ``T`` is the current total and ``k = db / (ln LdMax - ln LdMin)`` (``db`` the bin width in
    ln units), so no bin implies a display contrast above the linear one (Ward Larson et al.
    1997, section 4.4; HT ``Tmo/util/histogram_ceiling.m``).  Repeats until the amount trimmed in
    a pass is at most ``tolerance`` times the *original* total, or the total falls below that.

    Notes
    -----
    HT-old's loop is written the other way round (``while trimmings <= tolerance``): it stops after
    the first pass that trims more than the tolerance and never ends when nothing needs trimming.
    This follows Ward's paper instead (spec 2.2 item 14).
    """
    h = np.asarray(hist, dtype=np.float64).copy()
    tol = float(tolerance) * h.sum()
    for _ in range(int(max_iter)):
        total = h.sum()
        if total < tol or total <= 0:
            break
        ceiling = total * float(k)
        trimmed = np.maximum(h - ceiling, 0).sum()
        np.minimum(h, ceiling, out=h)
        if trimmed <= tol:
            break
    return h


@register("ward-histogram", kind="frame", channels="luminance", encoding="gamma", family="global",
          aliases=("ward-hist-adj", "ward97", "wardhistadjtmo"))
def ward_histogram_tonemap(lum, *, mask=None, n_bins: int = 256, ld_min: float = 1.0, ld_max: float = 100.0,
                           downsample: bool = True, tolerance: float = 0.025) -> np.ndarray:
    """Ward Larson, Rushmeier & Piatko (1997) histogram adjustment, HT ``WardHistAdjTMO``.

    1. ``L2`` = ``L`` reduced to about one pixel per degree (:func:`ward_downsample_shape`;
       HT ``WardDownsampling.m``);
    2. histogram of ``ln L2`` (positive pixels) with ``n_bins`` bins between its min and max;
    3. :func:`histogram_ceiling` with ``k = db / (ln LdMax - ln LdMin)``;
    4. ``P`` = normalised cumulative histogram; ``Ld = exp(ln LdMin + (ln LdMax - ln LdMin) P(ln L))``;
    5. output ``(Ld - LdMin) / (LdMax - LdMin)``.

    (``shared/spec/hdr.md`` 2.2 item 14; HT-old ``source_code/Tmo/WardHistAdjTMO.m``.)

    Parameters
    ----------
    lum : ndarray (H, W)
        Luminance of one slice (result invariant to its scale).
    mask : ndarray of bool (H, W), optional
        Pixels the histogram is built from (reduced pixels wholly inside the mask).
    n_bins : int
        Histogram bins (256).
    ld_min, ld_max : float
        Display range in cd/m^2 (HT: 1 and 100).
    downsample : bool
        Build the histogram from the one-pixel-per-degree reduction (True, HT) or from all
        pixels.
    tolerance : float
        Ceiling tolerance, fraction of the histogram total (0.025, Ward's paper).

    Returns
    -------
    Ld : ndarray, float32, (H, W), linear, in [0, 1], non-decreasing in ``L``.

    Notes
    -----
    Deliberate deviations from HT-old: the reduction uses ``cv2.INTER_AREA`` (box averaging)
    instead of MATLAB's antialiased bilinear ``imresize``, and never enlarges an image smaller
    than the target; ``P`` is the cumulative histogram at the bin *edges* (0 at the minimum, 1 at
    the maximum), interpolated linearly, instead of MATLAB's ``spline`` through ``cumsum`` placed
    at ``linspace(min, max, nBin)`` -- the spline can overshoot and make the curve non-monotone;
    values outside the reduced image's range are clamped to ``P = 0`` / ``P = 1`` instead of
    extrapolated; the ceiling loop follows Ward (see :func:`histogram_ceiling`).  A slice whose
    reduced luminance is constant maps its positive pixels at or above that level to 1.
    """
    lum = _frame_lum(lum)
    if int(n_bins) < 1:
        raise ValueError(f"n_bins must be >= 1, got {n_bins}")
    if not 0 < ld_min < ld_max:
        raise ValueError(f"need 0 < ld_min < ld_max, got {ld_min}, {ld_max}")
    m = None if mask is None else np.asarray(mask, dtype=bool)
    if m is not None:
        if m.shape != lum.shape:
            raise ValueError(f"mask of shape {m.shape} does not match the slice {lum.shape}")
        if not m.any():
            raise ValueError("mask selects no pixel")
    small, inside = lum, m
    if downsample:
        rows, cols = ward_downsample_shape(lum.shape)
        if rows < lum.shape[0] and cols < lum.shape[1]:
            small = cv2.resize(lum, (cols, rows), interpolation=cv2.INTER_AREA)
            if m is not None:
                frac = cv2.resize(m.astype(np.float32), (cols, rows), interpolation=cv2.INTER_AREA)
                inside = frac >= np.float32(0.999)
                if not inside.any():
                    inside = frac > 0
    v = small.reshape(-1) if inside is None else small[inside]
    v = v[v > 0]
    if v.size == 0:
        return np.zeros(lum.shape, np.float32)
    lv = np.log(v.astype(np.float64))
    lo, hi = float(lv.min()), float(lv.max())
    ll_dmin, ll_dmax = math.log(ld_min), math.log(ld_max)
    if not hi > lo:
        p_of_l = (lum >= np.float32(math.exp(lo))).astype(np.float32) * (lum > 0)
    else:
        counts, edges = np.histogram(lv, bins=int(n_bins), range=(lo, hi))
        k = ((hi - lo) / int(n_bins)) / (ll_dmax - ll_dmin)
        h = histogram_ceiling(counts, k, tolerance)
        cdf = np.concatenate(([0.0], np.cumsum(h)))
        cdf /= cdf[-1]
        ll = np.log(np.maximum(lum, np.float32(_TINY)))
        p_of_l = np.interp(ll, edges, cdf).astype(np.float32)
        p_of_l[lum <= 0] = 0
    ld = np.exp(np.float32(ll_dmin) + np.float32(ll_dmax - ll_dmin) * p_of_l)
    out = (ld - np.float32(ld_min)) * np.float32(1.0 / (ld_max - ld_min))
    return _clean(np.clip(out, 0, 1))


# --------------------------------------------------------------------------------------------
# GlobalSGB and GlobalPow SGB (not defined in any public code; spec 2.4 assumption)
# --------------------------------------------------------------------------------------------
def _stack_lum(lum) -> np.ndarray:
    lum = np.asarray(lum, dtype=np.float32)
    if lum.ndim != 3:
        raise ValueError(f"a stack operator needs a (P, H, W) luminance stack, got shape {lum.shape}")
    return np.maximum(lum, 0)


def _stack_top(lum: np.ndarray, mask, q: float) -> float:
    if not 0 < q <= 1:
        raise ValueError(f"q must lie in (0, 1], got {q}")
    return float(stack_quantiles(lum, (q,), as_mask(mask, lum.shape))[0])


@register("global-sgb", kind="stack", channels="luminance", encoding="gamma", family="global",
          aliases=("globalsgb", "sgb"))
def global_sgb_tonemap(lum, *, mask=None, q: float = 0.999) -> np.ndarray:
    """GlobalSGB (assumed reading): one linear scale for the whole stack, ``Y = clip(L / P99.9_stack, 0, 1)``.

    **Assumption.**  The paper's Table 2 row "GlobalSGB" names no public operator: no HDR Toolbox
    revision, OpenCV, colour-hdri, Luminance HDR or pfstmo has it (``shared/spec/hdr.md`` 2.4).
    It is implemented as the spec's labelled reading "stack-global-based": the ``q`` quantile of
    the luminance over *all* slices (and the mask), numpy's linear interpolation between order
    statistics, divides every slice, so the mapping is the same for every slice; the dispatcher
    then gamma-encodes (2.2).  Results with it must be reported as resting on this assumption.

    Parameters
    ----------
    lum : ndarray (P, H, W)
        Luminance stack (result invariant to its scale).
    mask : ndarray of bool, (H, W) or (P, H, W), optional
        Pixels over which the quantile is taken.
    q : float
        Quantile fraction mapped to white (0.999); 1 gives the stack maximum, when
        ``Y^(1/2.2)`` equals ``cv2.createTonemap(2.2)`` on a stack whose minimum is 0 (tested).

    Returns
    -------
    Y : ndarray, float32, (P, H, W), linear, in [0, 1].
    """
    lum = _stack_lum(lum)
    top = _stack_top(lum, mask, q)
    if not top > 0:
        return np.zeros(lum.shape, np.float32)
    return np.clip(lum * np.float32(1.0 / top), 0, 1).astype(np.float32)


@register("global-pow-sgb", kind="stack", channels="luminance", encoding="gamma", family="global",
          aliases=("globalpowsgb", "globalpow-sgb", "global-powsgb", "pow-sgb"))
def global_pow_sgb_tonemap(lum, *, mask=None, q: float = 0.999, p: float = 1.0 / 2.2) -> np.ndarray:
    """GlobalPow SGB (assumed reading): stack-global normalisation then a power law, ``Y = clip(L / P99.9_stack)^p``.

    **Assumption** (``shared/spec/hdr.md`` 2.4; like "GlobalSGB" the name exists in no public
    code): the normalisation of :func:`global_sgb_tonemap` (one ``q`` quantile over the whole
    stack) followed by one power law ``p`` shared by all slices, ``p = 1/2.2`` by default (HT
    ``GammaTMO`` / colour-hdri ``exponentiation_mapping`` applied with stack statistics).  The
    result is treated as linear luminance, so the dispatcher's default gamma encoding makes the
    display value ``V = (L / P)^(p / 2.2)`` (``(L/P)^(1/4.84)`` by default) -- which is what makes
    it differ from GlobalSGB (``V = (L/P)^(1/2.2)``), as the paper's two RMSE values do.  Pass
    ``encoding="display"`` for ``V = (L/P)^p``.  Results with it rest on this assumption.

    Parameters
    ----------
    lum : ndarray (P, H, W)
        Luminance stack (result invariant to its scale).
    mask : ndarray of bool, (H, W) or (P, H, W), optional
        Pixels over which the quantile is taken.
    q : float
        Quantile fraction mapped to white (0.999).
    p : float
        Exponent (``1/2.2``), > 0.

    Returns
    -------
    Y : ndarray, float32, (P, H, W), in [0, 1].
    """
    if not p > 0:
        raise ValueError(f"p must be positive, got {p}")
    y = global_sgb_tonemap(lum, mask=mask, q=q)
    return np.power(y, np.float32(p), dtype=np.float32)


GLOBAL_OPERATORS: tuple[str, ...] = (
    "drago", "ferwerda", "logarithmic", "normalize", "reinhard", "schlick", "tumblin-rushmeier",
    "ward-global", "ward-histogram", "global-sgb", "global-pow-sgb",
)
"""The operators this module registers (Table 2's global ones)."""
