"""FS-LTMO: the focal-stack-coherent local tone-mapping operator (``"local"``, the default).

Definition: ``shared/spec/hdr.md`` section 2.6 (the paper's "local video tone-mapping operator",
``shared/paper/hdr_sff_paper.txt``, Table 2 row "OURs", whose formulas the paper does not give;
section 2.5 of the spec collects the video-TMO background it draws on: Durand & Dorsey's
base/detail split, Aydin et al.'s temporally filtered base, Kiser's and Boitard's coherent
statistics).  A focal stack behaves like a video in which only defocus changes, so the tone
mapping must be one slowly varying function across slices, keep the in-focus detail SFF
measures, and compress the large-scale range.  For a luminance stack ``L[k, y, x]``:

1. ``l_k = log10(L_k + eps)``, ``eps = 1e-6 * P99.9(L over the stack)``;
2. ``b_k = GF(l_k)``: self-guided filter (He et al. 2010), radius
   ``r = max(4, round(0.02 max(H, W)))``, regulariser ``eps_g = 0.16`` decades^2;
3. ``b~_k = sum_j G(k - j) b_j / sum_j G(k - j)``: Gaussian along z, ``sigma_z = 1.5`` slices,
   taps with ``|k - j| <= 3 sigma_z``, renormalised where the window leaves the stack;
4. ``d_k = l_k - b~_k`` (never filtered across slices);
5. ``p_lo, p_hi`` = 0.5 % and 99.5 % quantiles of ``b~`` over all slices (and the mask);
   ``c = min(1, D_t / (p_hi - p_lo))`` with ``D_t = 2`` decades;
6. ``l'_k = c (b~_k - p_hi) + g d_k`` with ``g = 1``;
7. ``Y_k = clip(10^l'_k, 0, 1)``; display ``V = Y^(1/2.2)``; colour ``out_c = Y (C_c / L)^s``,
   ``s = 1`` (the last two are applied by :func:`hdrsff.tonemap.tonemap_stack`).

When the base range is at most ``D_t`` the operator is the single global scaling
``Y = (L + eps) / 10^p_hi`` for every slice.

:class:`StreamingLocal` is the same operator for slices that arrive one at a time.

For shape from focus, :func:`sff_stack` measures on a *log* encoding of the same output, not
clipped at white, ``V = max(1 + l'/D, 0)`` (``D = 4`` decades), instead of the display gamma:
see its Notes for why and for the measured effect.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from .primitives import (as_mask, encode, guided_filter, log_luminance, luminance,
                         relative_epsilon, restore_colour, stack_quantiles)
from .registry import register

# Spec 2.6 defaults (also the keyword defaults below; kept here so tests and callers can read them).
DEFAULTS = {
    "eps_rel": 1e-6,
    "radius": None,  # auto: max(4, round(0.02 * max(H, W)))
    "eps_g": 0.16,
    "sigma_z": 1.5,
    "truncate": 3.0,
    "q_lo": 0.005,
    "q_hi": 0.995,
    "target_range": 2.0,
    "detail_gain": 1.0,
}


@dataclass(frozen=True)
class LocalStats:
    """Stack-global quantities of one FS-LTMO run.

    Attributes
    ----------
    eps : float
        Log offset (relative-radiance units).
    p_lo, p_hi : float
        Low and high quantiles of the z-smoothed base, log10 units.
    compression : float
        ``c = min(1, target_range / (p_hi - p_lo))``.
    radius : int
        Guided-filter radius used, pixels.
    """

    eps: float
    p_lo: float
    p_hi: float
    compression: float
    radius: int


@dataclass(frozen=True)
class LocalDecomposition:
    """The intermediate layers of FS-LTMO (all float32, (P, H, W), log10 units)."""

    log_lum: np.ndarray  # l
    base: np.ndarray  # b (per slice)
    base_z: np.ndarray  # b~ (smoothed along z)
    stats: LocalStats

    @property
    def detail(self) -> np.ndarray:
        """``d = l - b~``."""
        return self.log_lum - self.base_z


# --------------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------------
def guided_radius(shape: tuple[int, ...]) -> int:
    """Default base-layer radius ``r = max(4, round(0.02 * max(H, W)))`` (half-up rounding), pixels."""
    h, w = int(shape[-2]), int(shape[-1])
    return max(4, int(math.floor(0.02 * max(h, w) + 0.5)))


def z_taps(sigma_z: float, truncate: float = 3.0) -> int:
    """Half-width of the z kernel: the taps ``|k - j| <= truncate * sigma_z`` (4 for the defaults)."""
    if sigma_z < 0 or truncate < 0:
        raise ValueError(f"sigma_z and truncate must be >= 0, got {sigma_z}, {truncate}")
    return int(math.floor(truncate * sigma_z + 1e-9))


def z_weights(n: int, sigma_z: float = 1.5, truncate: float = 3.0, lead: int | None = None) -> np.ndarray:
    """The (n, n) matrix of step 3: row k holds ``G(k - j) / sum_j G(k - j)``.

    Parameters
    ----------
    n : int
        Number of slices.
    sigma_z : float
        Gaussian width in slices (0 gives the identity).
    truncate : float
        Taps with ``|k - j| <= truncate * sigma_z`` are used.
    lead : int, optional
        Look-ahead of a short-delay filter: only ``j - k <= lead`` taps are used (the streaming
        variant); ``None`` means the symmetric window.

    Rows are renormalised over the taps that fall inside the stack, so the stack ends (and a
    causal window) keep unit gain.  Float64.
    """
    k = np.arange(n)
    dist = k[None, :] - k[:, None]  # j - k
    if sigma_z == 0:
        return np.eye(n)
    rad = z_taps(sigma_z, truncate)
    w = np.exp(-0.5 * (dist / float(sigma_z)) ** 2)
    w[np.abs(dist) > rad] = 0.0
    if lead is not None:
        w[dist > int(lead)] = 0.0
    return w / w.sum(axis=1, keepdims=True)


def base_layer(log_lum: np.ndarray, radius: int, eps_g: float = 0.16) -> np.ndarray:
    """Step 2: the self-guided filter of every slice of a (P, H, W) log-luminance stack, float32."""
    log_lum = np.asarray(log_lum, dtype=np.float32)
    out = np.empty_like(log_lum)

    def one(k):
        out[k] = guided_filter(log_lum[k], None, radius, eps_g)

    _per_slice(one, log_lum.shape[0])
    return out


def _per_slice(fn, n: int) -> None:
    """``fn(k)`` for k in range(n) on a small thread pool (the OpenCV box filters and NumPy
    arithmetic of each slice release the GIL)."""
    from .._threads import parallel

    parallel(fn, range(n))


def smooth_along_z(base: np.ndarray, sigma_z: float = 1.5, truncate: float = 3.0) -> np.ndarray:
    """Step 3: Gaussian smoothing of a (P, H, W) stack along z with renormalised ends, float32."""
    base = np.asarray(base, dtype=np.float32)
    p = base.shape[0]
    w = z_weights(p, sigma_z, truncate).astype(np.float32)
    return (w @ base.reshape(p, -1)).reshape(base.shape)


def local_statistics(base_z: np.ndarray, *, mask=None, q_lo: float = 0.005, q_hi: float = 0.995,
                     target_range: float = 2.0) -> tuple[float, float, float]:
    """Step 5: ``(p_lo, p_hi, c)`` from the quantiles of the z-smoothed base (over ``mask``)."""
    if not 0.0 <= q_lo < q_hi <= 1.0:
        raise ValueError(f"need 0 <= q_lo < q_hi <= 1, got q_lo={q_lo}, q_hi={q_hi}")
    if not target_range > 0:
        raise ValueError(f"target_range must be > 0 decades, got {target_range}")
    m = as_mask(mask, base_z.shape)
    p_lo, p_hi = stack_quantiles(base_z, (q_lo, q_hi), m)
    return float(p_lo), float(p_hi), _compression(p_lo, p_hi, target_range)


def _compression(p_lo: float, p_hi: float, target_range: float) -> float:
    span = float(p_hi) - float(p_lo)
    return 1.0 if span <= target_range else float(target_range) / span


def log_output(log_lum, base_z, p_hi: float, compression: float, detail_gain: float = 1.0, *,
               clip: bool = True) -> np.ndarray:
    """Steps 4 and 6: ``l' = min(c (b~ - p_hi) + g (l - b~), 0)``, float32 (log10 of the output ``Y``).

    ``clip=False`` keeps the values above white (``l' > 0``): the focus images of
    :func:`local_outputs` keep the texture of whatever lies above the base's white point."""
    l = np.asarray(log_lum, dtype=np.float32)
    b = np.asarray(base_z, dtype=np.float32)
    c = np.float32(compression)
    g = np.float32(detail_gain)
    x = np.subtract(l, b, dtype=np.float32)  # g (l - b) + c (b - p_hi), two arrays at a time
    x *= g
    t = np.subtract(b, np.float32(p_hi), dtype=np.float32)
    t *= c
    x += t
    del t
    if clip:
        np.minimum(x, 0, out=x)  # Y <= 1; also keeps 10^x from overflowing
    return x


def compose(log_lum, base_z, p_hi: float, compression: float, detail_gain: float = 1.0) -> np.ndarray:
    """Steps 4, 6, 7: ``Y = clip(10^(c (b~ - p_hi) + g (l - b~)), 0, 1)``, float32 linear luminance."""
    x = log_output(log_lum, base_z, p_hi, compression, detail_gain)
    x *= np.float32(math.log(10.0))
    return np.exp(x, out=x)


def _check_params(sigma_z, truncate, eps_g, detail_gain, eps_rel):
    if sigma_z < 0 or truncate < 0:
        raise ValueError(f"sigma_z and truncate must be >= 0, got {sigma_z}, {truncate}")
    if not eps_g > 0:
        raise ValueError(f"eps_g must be > 0, got {eps_g}")
    if not detail_gain > 0:
        raise ValueError(f"detail_gain must be > 0 (Y increasing in L), got {detail_gain}")
    if not eps_rel > 0:
        raise ValueError(f"eps_rel must be > 0, got {eps_rel}")


# --------------------------------------------------------------------------------------------
# Offline operator
# --------------------------------------------------------------------------------------------
def fs_ltmo_decompose(lum, *, mask=None, eps_rel: float = 1e-6, radius: int | None = None,
                      eps_g: float = 0.16, sigma_z: float = 1.5, truncate: float = 3.0,
                      q_lo: float = 0.005, q_hi: float = 0.995, target_range: float = 2.0,
                      to_ref=None, to_native=None) -> LocalDecomposition:
    """Steps 1-5 of FS-LTMO on a (P, H, W) luminance stack; see :func:`local_tonemap` for the parameters.

    ``to_ref(k, img)`` and ``to_native(k, img)`` (both or neither) resample an (H, W) float32
    image of slice ``k`` between its own pixel grid and the reference slice's, for a stack whose
    slices are not registered (drift, focus breathing; :mod:`hdrsff.align`).  Step 3 then
    smooths the bases along z *on the reference grid*, where the same pixel is the same point
    of the specimen, and only the smoothing's correction ``b~_k - b_k`` is taken back to slice
    ``k``'s grid: ``b~_k(native) = b_k + to_native(k, b~_k(ref) - to_ref(k, b_k))``.  Every
    layer of the result stays on the slices' own grids (``log_lum`` is never resampled), so a
    focus measure of the output sees the texture as the camera recorded it -- a sub-pixel
    resampling of the images themselves would low-pass each slice by an amount that depends on
    its sub-pixel phase (Lanczos-4 halves the Laplacian energy of white noise at half a pixel),
    which SFF reads as defocus.  The quantiles of step 5 are taken on the reference grid.
    """
    lum = np.asarray(lum, dtype=np.float32)
    if lum.ndim != 3:
        raise ValueError(f"FS-LTMO needs a (P, H, W) luminance stack, got shape {lum.shape}")
    if (to_ref is None) != (to_native is None):
        raise ValueError("give both to_ref and to_native, or neither")
    _check_params(sigma_z, truncate, eps_g, 1.0, eps_rel)
    r = guided_radius(lum.shape) if radius is None else int(radius)
    eps = relative_epsilon(lum, eps_rel)
    l = np.empty_like(lum)

    def log_one(k):
        l[k] = log_luminance(lum[k], eps)

    _per_slice(log_one, lum.shape[0])
    b = base_layer(l, r, eps_g)
    if to_ref is None:
        bz = smooth_along_z(b, sigma_z, truncate)
        stat_base = bz
    else:
        b_ref = np.empty_like(b)

        def fwd(k):
            b_ref[k] = to_ref(k, b[k])

        _per_slice(fwd, len(b))
        stat_base = smooth_along_z(b_ref, sigma_z, truncate)
        p_lo, p_hi, c = local_statistics(stat_base, mask=mask, q_lo=q_lo, q_hi=q_hi, target_range=target_range)
        np.subtract(stat_base, b_ref, out=b_ref)  # the z-smoothing's correction, on the reference grid
        del stat_base
        bz = np.empty_like(b)

        def back(k):
            bz[k] = b[k] + np.asarray(to_native(k, b_ref[k]), np.float32)

        _per_slice(back, len(b))
        del b_ref
        return LocalDecomposition(l, b, bz, LocalStats(eps, p_lo, p_hi, c, r))
    p_lo, p_hi, c = local_statistics(stat_base, mask=mask, q_lo=q_lo, q_hi=q_hi, target_range=target_range)
    return LocalDecomposition(l, b, bz, LocalStats(eps, p_lo, p_hi, c, r))


@register("local", kind="stack", channels="luminance", encoding="gamma", family="local",
          aliases=("fs-ltmo", "fsltmo", "ours"))
def local_tonemap(lum, *, mask=None, eps_rel: float = 1e-6, radius: int | None = None, eps_g: float = 0.16,
                  sigma_z: float = 1.5, truncate: float = 3.0, q_lo: float = 0.005, q_hi: float = 0.995,
                  target_range: float = 2.0, detail_gain: float = 1.0) -> np.ndarray:
    """FS-LTMO: focal-stack-coherent local tone mapping (z-smoothed log base, stack-global range, detail kept).

    Parameters
    ----------
    lum : ndarray, (P, H, W)
        Luminance stack, relative radiance (any global scale: the result does not depend on it).
    mask : ndarray of bool, (H, W) or (P, H, W), optional
        Specimen mask; the quantiles of step 5 are taken over it only.
    eps_rel : float
        Log offset relative to the stack's 99.9th luminance percentile (step 1; 1e-6).
    radius : int, optional
        Guided-filter radius in pixels; default ``max(4, round(0.02 max(H, W)))`` (step 2).
    eps_g : float
        Guided-filter regulariser in decades^2 (0.16, i.e. edges above ~0.4 decades are kept).
    sigma_z : float
        Width of the Gaussian that smooths the base along z, in slices (1.5; 0 turns it off).
    truncate : float
        The z kernel keeps taps with ``|k - j| <= truncate * sigma_z`` (3).
    q_lo, q_hi : float
        Quantile fractions of the base that define its range (0.005, 0.995).
    target_range : float
        Target base range ``D_t`` in decades (2).
    detail_gain : float
        Detail gain ``g`` (1).

    Returns
    -------
    Y : ndarray, float32, (P, H, W)
        Linear display luminance in [0, 1].  :func:`hdrsff.tonemap.tonemap_stack` encodes it as
        ``Y^(1/2.2)`` and restores colour.

    Notes
    -----
    ``shared/spec/hdr.md`` section 2.6, implemented as stated.  Choices the spec leaves open:
    the guided filter averages over the in-image part of each window (He's reference code);
    the z kernel keeps the taps within ``3 sigma_z`` (``|k - j| <= 4`` for sigma 1.5; scipy's
    ``truncate=3`` would keep 5); quantiles interpolate linearly between order statistics;
    ``round`` is half-up; ``10^l'`` is computed as ``exp(l' ln 10)`` after clipping
    ``l' <= 0``, which is the same as clipping ``Y`` to [0, 1].  The top of the base range
    maps to white, so a flat (constant) stack comes out white; an all-black stack (no positive
    value) is returned as 0 instead.
    """
    _check_params(sigma_z, truncate, eps_g, detail_gain, eps_rel)
    lum = np.asarray(lum, dtype=np.float32)
    if lum.ndim == 3 and not (lum > 0).any():
        as_mask(mask, lum.shape)  # still validate it
        return np.zeros(lum.shape, np.float32)  # a black stack stays black
    dec = fs_ltmo_decompose(lum, mask=mask, eps_rel=eps_rel, radius=radius, eps_g=eps_g, sigma_z=sigma_z,
                            truncate=truncate, q_lo=q_lo, q_hi=q_hi, target_range=target_range)
    return compose(dec.log_lum, dec.base_z, dec.stats.p_hi, dec.stats.compression, detail_gain)


# --------------------------------------------------------------------------------------------
# Focus images for shape from focus
# --------------------------------------------------------------------------------------------
SFF_DECADES = 4.0
"""Decades of tone-mapped luminance below white that :func:`sff_stack` spreads over [0, 1]."""


def log_encode(y, decades: float = SFF_DECADES) -> np.ndarray:
    """Log encoding of linear display luminance: ``V = clip(1 + log10(Y) / decades, 0, 1)``.

    Parameters
    ----------
    y : array_like
        Linear luminance in [0, 1] (e.g. :func:`local_tonemap`); values <= 0 map to 0.
    decades : float
        The range ``[10^-decades, 1]`` maps linearly in ``log10 Y`` onto [0, 1].

    Returns
    -------
    V : ndarray, float32, same shape.  Increasing in ``Y``; equal steps in ``V`` are equal ratios
    of ``Y`` (one decade = ``1 / decades``).
    """
    if not decades > 0:
        raise ValueError(f"decades must be > 0, got {decades}")
    y = np.asarray(y, dtype=np.float32)
    floor = np.float32(10.0 ** (-float(decades)))
    v = np.log10(np.maximum(y, floor)) * np.float32(1.0 / float(decades)) + np.float32(1.0)
    return np.clip(v, 0.0, 1.0).astype(np.float32)


def sff_stack(radiance, *, mask=None, decades: float = SFF_DECADES, **params) -> np.ndarray:
    """The grey images SFF measures focus on for HDR input: FS-LTMO's log output, unclipped.

    ``V_k = max(1 + l'_k / D, 0)`` with ``l'_k = c (b~_k - p_hi) + g d_k`` the FS-LTMO output
    log-luminance (spec ``hdr.md`` section 2.6, steps 1-6) and ``D = decades``.  The tone mapping
    is the one of :func:`local_tonemap` -- same base, z-coherence and compression -- but step 7's
    clip at white and display gamma ``Y^(1/2.2)`` are replaced by a log encoding that keeps what
    lies above white.  The same as the ``focus`` output of :func:`local_outputs`.

    Parameters
    ----------
    radiance : ndarray, (P, H, W) or (P, H, W, 3)
        Merged relative radiance per slice (colour is reduced to Rec. 709 luminance).
    mask : ndarray of bool, optional
        Specimen mask for the FS-LTMO statistics.
    decades : float
        ``D``: one decade of ``Y`` is ``1 / D`` of the encoding (4).
    **params
        Parameters of :func:`local_tonemap`.

    Returns
    -------
    V : ndarray, float32, (P, H, W), ``>= 0``; above 1 where the output exceeds white.

    Notes
    -----
    Why log and not the display gamma: a focus measure responds to local contrast in the units of
    the image it is given.  On ``V = Y^(1/2.2)`` the same relative texture (say 20 % albedo
    variation) gives a ~100 times weaker response on a dark flank (``Y ~ 10^-3``) than on a bright
    crest, so in every window that holds both, the crest's curve decides the argmax; on
    ``log10 Y`` the response is the same everywhere.

    Why not clipped at white: the clip turns whatever lies above the base's white point (the
    bright card around ``independent_sim``'s letter, a broad highlight) into a flat plateau with
    no texture, whose defocused neighbours then win the argmax.  On ``independent_sim`` (SML, the
    pipeline's defaults, unaligned; depth RMSE in z-steps) clipped -> unclipped: letter 0.841 ->
    0.214, chip 0.763 -> 0.447, dome 0.683 -> 0.406, screw 0.215 -> 0.219; on the simulator
    (``tests/test_hdr_sff.py``'s chip, whole frame) SML 1.179 -> 1.181, TENG 2.360 -> 2.364.
    Dropping the base compression as well (``l - p_hi``) helped one independent scene (dome 0.409
    -> 0.392) and cost the simulator's chip (SML 1.18 -> 1.23, TENG 2.36 -> 3.04): it is kept.
    """
    rad = np.asarray(radiance, dtype=np.float32)
    if not np.isfinite(rad).all():
        raise ValueError("radiance contains NaN or infinite values")
    return local_outputs(rad, mask=mask, decades=decades, **params)[1]


def local_outputs(radiance, *, decades: float = SFF_DECADES, to_ref=None, to_native=None, display_gamma: float = 2.2,
                  saturation: float = 1.0, **params) -> tuple[np.ndarray, np.ndarray]:
    """One FS-LTMO run, both products: ``(display, focus)``.

    ``display`` is :func:`hdrsff.tonemap.tonemap_stack` ``(radiance, "local")`` (gamma-encoded,
    colour restored) and ``focus`` is :func:`sff_stack` ``(radiance)``, from a single
    decomposition (the pipeline needs both, and the guided filters are the operator's cost).
    ``to_ref`` / ``to_native``: a stack whose slices are not registered, see
    :func:`fs_ltmo_decompose`; both outputs then stay on the slices' own grids.

    Returns
    -------
    display : float32, (P, H, W) or (P, H, W, 3), in [0, 1];  focus : float32, (P, H, W), in [0, 1].
    """
    rad = np.asarray(radiance, dtype=np.float32)
    if not (rad.ndim == 3 or (rad.ndim == 4 and rad.shape[-1] == 3)):
        raise ValueError(f"radiance must be a (P, H, W) or (P, H, W, 3) stack, got shape {rad.shape}")
    lo, hi = (float(rad.min()), float(rad.max())) if rad.size else (0.0, 0.0)  # NaN propagates, +-inf shows
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError("radiance contains NaN or infinite values")
    if lo < 0:  # merged radiance is >= 0: no copy then
        rad = np.maximum(rad, 0)
    colour = rad.ndim == 4
    lum = luminance(rad, colour=colour)
    detail_gain = params.pop("detail_gain", 1.0)
    _check_params(params.get("sigma_z", 1.5), params.get("truncate", 3.0), params.get("eps_g", 0.16),
                  detail_gain, params.get("eps_rel", 1e-6))
    if not decades > 0:
        raise ValueError(f"decades must be > 0, got {decades}")
    if not (lum > 0).any():  # a black stack stays black
        y = np.zeros(lum.shape, np.float32)
        focus = log_encode(y, decades)
        if colour:
            return encode(restore_colour(rad, lum, y, saturation), "gamma", display_gamma), focus
        return y, focus
    dec = fs_ltmo_decompose(lum, to_ref=to_ref, to_native=to_native, **params)
    l, bz, st = dec.log_lum, dec.base_z, dec.stats
    del dec  # the per-slice base b is not needed any more
    # Per slice, from l' = c (b~ - p_hi) + g (l - b~): focus = max(1 + l'/D, 0) (:func:`sff_stack`,
    # not clipped at white), display = Y^(1/gamma) = 10^(min(l', 0)/gamma) (grey) -- one exp per pixel.
    # Both are written over the layers they come from (each slice's l and b~ are read once, first):
    # focus into l, the grey display into b~ -- two stacks less at the operator's peak memory.
    focus = l
    display = bz if not colour else np.empty(rad.shape, np.float32)
    ln10 = math.log(10.0)

    def one(k):
        # focus: l' unclipped at white (log_encode's floor only), written over l[k] once the display's
        # clipped l' has been taken from it
        x = log_output(l[k], bz[k], st.p_hi, st.compression, detail_gain, clip=False)
        f = np.multiply(x, np.float32(1.0 / float(decades)), out=focus[k])
        f += np.float32(1.0)
        np.maximum(f, 0.0, out=f)  # > 1 above the base's white point
        np.minimum(x, 0, out=x)  # the display: Y <= 1
        if colour:
            x *= np.float32(ln10)
            y = np.exp(x, out=x)
            display[k] = encode(restore_colour(rad[k], lum[k], y, saturation), "gamma", display_gamma)
        else:
            x *= np.float32(ln10 / float(display_gamma))
            np.exp(x, out=display[k])

    _per_slice(one, l.shape[0])
    return display, focus


# --------------------------------------------------------------------------------------------
# Streaming variant
# --------------------------------------------------------------------------------------------
class StreamingLocal:
    """FS-LTMO for slices that arrive one at a time (acquisition-time tone mapping).

    Usage::

        tm = StreamingLocal([stack[0], stack[len(stack) // 2]])   # a cheap first look
        for rad in slices:                                           # radiance, (H, W) or (H, W, 3)
            for k, v in tm.push(rad):                                # display values in [0, 1]
                ...
        for k, v in tm.finish():
            ...

    How it differs from the offline :func:`local_tonemap` (same parameters and defaults):

    * ``eps`` comes from the 99.9th luminance percentile of the first look and then stays fixed;
    * the base is smoothed along z with the same Gaussian, but only ``delay`` slices ahead are
      used (rows of :func:`z_weights` with ``lead=delay``, renormalised); slice ``k`` is returned
      when slice ``k + delay`` has been pushed (or at :meth:`finish`).  The default
      ``delay = floor(3 sigma_z)`` (4 slices) is the full symmetric window, so the base equals
      the offline one; ``delay=0`` is causal;
    * the quantiles ``p_lo``, ``p_hi`` start from the per-slice bases (not z-smoothed) of the
      first look; with ``refine=True`` each output slice's smoothed base is added to the pool
      (on a pixel grid subsampled to at most ~65 000 samples per slice) and the quantiles and
      ``c`` are recomputed before that slice is mapped, so they converge towards the stack-global
      values while changing a little from slice to slice.  The first look stays in the pool.
      With ``refine=False`` (or ``stats=`` given) the mapping is one fixed function;
    * ``stats`` (a :class:`LocalStats`, e.g. from a previous offline run) fixes ``eps``, the
      quantiles and ``c``: with the default delay the output then equals the offline operator's.

    Parameters
    ----------
    first_look : sequence of ndarray
        A few radiance slices (H, W) or (H, W, 3), e.g. the first and the middle one.  They are
        only used for the statistics; push them again in their place in the stream.
    mask : ndarray of bool (H, W), optional
        Specimen mask for the quantiles.
    delay : int, optional
        Look-ahead in slices (see above).
    refine : bool
        Refine the quantiles as slices arrive.
    stats : LocalStats, optional
        Fixed statistics (``first_look`` may then be empty).
    focus : bool
        Also return each slice's focus image, the log encoding of the same tone mapping
        unclipped at white (what :func:`sff_stack` gives offline): the outputs are then
        ``(index, V, focus)``.
    display_gamma, saturation : float
        Display encoding ``V = Y^(1/display_gamma)`` and colour exponent, as
        :func:`hdrsff.tonemap.tonemap_stack`.
    eps_rel, radius, eps_g, sigma_z, truncate, q_lo, q_hi, target_range, detail_gain
        As :func:`local_tonemap`.
    """

    _MAX_SAMPLES = 65536

    def __init__(self, first_look: Sequence[np.ndarray], *, mask=None, delay: int | None = None,
                 refine: bool = True, stats: LocalStats | None = None, display_gamma: float = 2.2,
                 saturation: float = 1.0, eps_rel: float = 1e-6, radius: int | None = None, eps_g: float = 0.16,
                 sigma_z: float = 1.5, truncate: float = 3.0, q_lo: float = 0.005, q_hi: float = 0.995,
                 target_range: float = 2.0, detail_gain: float = 1.0, focus: bool = False):
        _check_params(sigma_z, truncate, eps_g, detail_gain, eps_rel)
        self.focus = bool(focus)
        if not 0.0 <= q_lo < q_hi <= 1.0:
            raise ValueError(f"need 0 <= q_lo < q_hi <= 1, got q_lo={q_lo}, q_hi={q_hi}")
        self.sigma_z, self.truncate = float(sigma_z), float(truncate)
        self.taps = z_taps(sigma_z, truncate)
        self.delay = self.taps if delay is None else int(delay)
        if self.delay < 0:
            raise ValueError(f"delay must be >= 0 slices, got {delay}")
        self.eps_g, self.q_lo, self.q_hi = float(eps_g), float(q_lo), float(q_hi)
        self.target_range, self.detail_gain = float(target_range), float(detail_gain)
        self.display_gamma, self.saturation = float(display_gamma), float(saturation)
        self.refine = bool(refine) and stats is None
        self._radius_arg = stats.radius if (stats is not None and radius is None) else radius
        self._shape: tuple[int, int] | None = None
        self._mask = None if mask is None else np.asarray(mask).astype(bool)
        if self._mask is not None and not self._mask.any():
            raise ValueError("mask selects no pixel")

        self._pool: list[np.ndarray] = []
        if stats is not None:
            self._stats = stats
        else:
            first = [np.asarray(f, dtype=np.float32) for f in first_look]
            if not first:
                raise ValueError("StreamingLocal needs at least one first-look slice (or stats=)")
            lums = np.stack([luminance(f, colour=f.ndim == 3) for f in first])
            self._set_shape(lums.shape[1:])
            eps = relative_epsilon(lums, eps_rel)
            r = self._radius
            for lum in lums:
                self._pool.append(self._samples(guided_filter(log_luminance(lum, eps), None, r, self.eps_g)))
            p_lo, p_hi = self._pool_quantiles()
            self._stats = LocalStats(eps, p_lo, p_hi, _compression(p_lo, p_hi, self.target_range), r)
        self._pending: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # k -> (radiance, l), not yet output
        self._bases: dict[int, np.ndarray] = {}  # k -> b, kept while a later output needs it
        self._n = 0  # slices pushed
        self._next = 0  # next slice to output
        self._done = False

    # -- helpers --------------------------------------------------------------------------
    def _set_shape(self, shape):
        shape = tuple(int(s) for s in shape)
        if self._shape is None:
            self._shape = shape
            if self._mask is not None and self._mask.shape != shape:
                raise ValueError(f"mask of shape {self._mask.shape} does not match slices {shape}")
            self._radius = guided_radius(shape) if self._radius_arg is None else int(self._radius_arg)
            self._stride = max(1, math.ceil(math.sqrt(shape[0] * shape[1] / self._MAX_SAMPLES)))
        elif shape != self._shape:
            raise ValueError(f"slice of shape {shape} differs from the first ({self._shape})")

    def _samples(self, b: np.ndarray) -> np.ndarray:
        s = self._stride
        sub = b[::s, ::s]
        return (sub[self._mask[::s, ::s]] if self._mask is not None else sub.reshape(-1)).astype(np.float32)

    def _pool_quantiles(self) -> tuple[float, float]:
        v = np.concatenate(self._pool)
        if v.size == 0:
            raise ValueError("mask selects no pixel of the subsampled grid")
        lo, hi = np.quantile(v, (self.q_lo, self.q_hi))
        return float(lo), float(hi)

    @property
    def stats(self) -> LocalStats:
        """The statistics used for the latest output slice."""
        return self._stats

    def _emit(self, k: int, last: int) -> tuple[int, np.ndarray]:
        lo, hi = max(0, k - self.taps), min(last, k + min(self.delay, self.taps))
        js = np.arange(lo, hi + 1)
        w = np.exp(-0.5 * ((js - k) / self.sigma_z) ** 2) if self.sigma_z > 0 else (js == k).astype(float)
        w = (w / w.sum()).astype(np.float32)
        bz = np.zeros(self._shape, np.float32)
        for wj, j in zip(w, js):
            bz += wj * self._bases[j]
        if self.refine:
            self._pool.append(self._samples(bz))
            p_lo, p_hi = self._pool_quantiles()
            self._stats = LocalStats(self._stats.eps, p_lo, p_hi,
                                     _compression(p_lo, p_hi, self.target_range), self._stats.radius)
        rad, l = self._pending.pop(k)
        x = log_output(l, bz, self._stats.p_hi, self._stats.compression, self.detail_gain, clip=False)
        for j in [j for j in self._bases if j < k + 1 - self.taps]:
            del self._bases[j]  # no later slice needs it
        f = None
        if self.focus:  # as sff_stack: max(1 + l' / D, 0), not clipped at white
            f = x * np.float32(1.0 / SFF_DECADES)
            f += np.float32(1.0)
            np.maximum(f, 0.0, out=f)
        np.minimum(x, 0, out=x)  # log10 Y of the display, Y <= 1
        if rad.ndim == 3:
            x *= np.float32(math.log(10.0))
            y = restore_colour(rad, luminance(rad, colour=True), np.exp(x, out=x), self.saturation)
            v = encode(y, "gamma", self.display_gamma)
        else:  # Y^(1/gamma) = 10^(log10 Y / gamma): one exp
            x *= np.float32(math.log(10.0) / self.display_gamma)
            v = np.exp(x, out=x)
        return (k, v, f) if self.focus else (k, v)

    # -- API ------------------------------------------------------------------------------
    def push(self, radiance_slice) -> list[tuple[int, np.ndarray]]:
        """Add the next slice (radiance (H, W) or (H, W, 3)); return the slices now final as (index, V)."""
        if self._done:
            raise RuntimeError("finish() was called; start a new StreamingLocal")
        rad = np.asarray(radiance_slice, dtype=np.float32)
        if not (rad.ndim == 2 or (rad.ndim == 3 and rad.shape[-1] == 3)):
            raise ValueError(f"a slice must be (H, W) or (H, W, 3), got shape {rad.shape}")
        if not np.isfinite(rad).all():
            raise ValueError("radiance contains NaN or infinite values")
        rad = np.maximum(rad, 0)
        lum = luminance(rad, colour=rad.ndim == 3)
        self._set_shape(lum.shape)
        l = log_luminance(lum, self._stats.eps)
        k = self._n
        self._bases[k] = guided_filter(l, None, self._radius, self.eps_g)
        self._pending[k] = (rad, l)
        self._n += 1
        out = []
        while self._next + self.delay <= k:
            out.append(self._emit(self._next, k))
            self._next += 1
        return out

    def finish(self) -> list[tuple[int, np.ndarray]]:
        """End of the stack: return the remaining slices (their z windows end at the last slice)."""
        self._done = True
        last = self._n - 1
        out = []
        while self._next <= last:
            out.append(self._emit(self._next, last))
            self._next += 1
        return out


LOG_DECADES = 6.0
"""Decades below white that :class:`StreamingLog`'s focus images keep (``D``): two more than FS-LTMO's
:data:`SFF_DECADES`, since no base compression lifts the shadows (benchmark stack, fast preset: depth
RMSE 3.54 at 4 decades, 2.52 at 6 and 8; independent_sim unchanged)."""


class StreamingLog:
    """The fast preset's tone mapping of slices that arrive one at a time: the log of the merged
    luminance, no local decomposition.

    White ``Y_w`` is the 99.9th luminance percentile of the first slice pushed (on a grid
    subsampled to at most ~65 000 samples), then fixed for the stack.  Each slice gives

    * its focus image ``V = max(1 + log10(Y / Y_w) / D, 0)`` (``D = decades``, default
      :data:`LOG_DECADES`): the encoding of :func:`sff_stack` without FS-LTMO's base compression,
      unclipped above white, so that a focus
      measure responds to the same relative texture alike in shadows and highlights;
    * its display image ``clip(C / Y_w, 0, 1) ** (1 / display_gamma)`` per channel.

    Why: FS-LTMO's guided filter and z-smoothed base are most of a streamed slice's work.  On the
    focus images the decomposition mostly matters where a window holds both a shadow and a
    highlight; a plain log is what ``--fast`` trades it for (figures in docs/performance.md).

    ``push(radiance)`` returns ``[(k, display, focus)]`` at once (no look-ahead); ``finish()``
    returns ``[]``: the interface of :class:`StreamingLocal`.
    """

    _MAX_SAMPLES = 65536

    def __init__(self, *, decades: float | None = None, display_gamma: float = 2.2, white_quantile: float = 0.999):
        decades = LOG_DECADES if decades is None else decades
        if not decades > 0:
            raise ValueError(f"decades must be > 0, got {decades}")
        self.decades, self.display_gamma, self.white_quantile = float(decades), float(display_gamma), float(white_quantile)
        self.white: float | None = None
        self._n = 0

    def push(self, radiance) -> list:
        rad = np.asarray(radiance, dtype=np.float32)
        lum = luminance(rad, colour=rad.ndim == 3)
        if self.white is None:
            stride = max(1, math.ceil(math.sqrt(lum.size / self._MAX_SAMPLES)))
            w = float(np.quantile(lum[::stride, ::stride], self.white_quantile))
            self.white = w if w > 0 else (float(lum.max()) or 1.0)
        # cv2's log and pow are vectorised: 5-20x NumPy's on one core
        inv = np.float32(1.0 / self.white)
        floor = np.float32(10.0 ** (-self.decades))
        focus = cv2.log(np.maximum(lum * inv, floor))  # natural log
        focus *= np.float32(1.0 / (self.decades * math.log(10.0)))
        focus += np.float32(1.0)
        display = cv2.pow(np.clip(rad * inv, 0.0, 1.0), 1.0 / self.display_gamma)
        k, self._n = self._n, self._n + 1
        return [(k, display, focus)]

    def finish(self) -> list:
        return []
