"""Merge an exposure bracket into a float32 radiance map.

For each pixel the bracket gives one estimate of the radiance per exposure, ``E_j = X_j / t_j``, with
``X_j = f^-1(Z_j)`` the relative exposure of the value ``Z_j`` (from a :class:`hdrsff.response.Response`,
or ``X = Z - black_level`` for a linear camera) and ``t_j`` the exposure time in seconds.  The merged
radiance is their inverse-variance weighted mean

    E = sum_j w_j X_j / t_j / sum_j w_j,   w_j = m_j t_j^2 / Var(X_j),

where ``m_j`` excludes values within a margin of 0 and of the maximum (clipped or at the noise floor) and
the variance of ``X_j`` follows the sensor model of the issue: shot noise, read noise and the quantisation
step of the response,

    Var(X) = X / k + (sigma_read / k)^2 + (dX/dz)^2 / 12,   k = full_well / X_max  (electrons per unit X).

This is the maximum-likelihood (SNR-optimal) combination: a longer unsaturated exposure collects more
signal and counts more.  For pure shot noise it reduces to ``sum_j X_j / sum_j t_j`` (the Poisson MLE;
Robertson et al.'s ``t``-weighted merge, spec ``hdr.md`` 1.2, is the same estimator for shot-like noise).

**Deliberate deviation** from Debevec/Robertson/OpenCV merges, which evaluate the weight at the measured
value: ``Var(X_j)`` is evaluated at the *predicted* exposure ``E0 t_j``, where ``E0 = sum m_j X_j / sum m_j t_j``
is a first, unweighted Poisson estimate.  Weights computed from the noisy value itself correlate with its
error and bias the mean low (a dark fluctuation gets a smaller variance, hence more weight).

Pixels with no usable exposure (spec 1.8, after HDR Toolbox ``BuildHDR``): where some exposure is clipped
high the shortest exposure's estimate is kept (a lower bound), otherwise the longest's; they get weight 0.
``saturated`` flags pixels clipped high in every exposure, ``underexposed`` pixels below the low margin in
every exposure.

``weights="hat"`` gives the classic Debevec & Malik log-domain merge (``ln E = sum w (g(Z) - ln t) / sum w``
with the hat weight of ``response.hat_weights``) for comparison.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .response import Response, hat_weights

__all__ = ["MergeResult", "merge_bracket", "merge_stack"]


@dataclass
class MergeResult:
    """The radiance map of one bracket.

    Attributes
    ----------
    radiance : ndarray, float32, (H,W) or (H,W,3)
        Relative radiance ``E`` such that ``value = f(E * t)``: in units of the response's relative
        exposure per second (DN per second for a linear camera).
    saturated : ndarray, bool, (H,W)
        Clipped high in every exposure (in any channel): ``radiance`` there is only a lower bound.
    underexposed : ndarray, bool, (H,W)
        Below the low margin in every exposure and every channel.
    weight : ndarray, float32, (H,W)
        Confidence: the estimated ``SNR^2 = E^2 / Var(E)`` of the merged value (for a shot-noise-limited
        pixel, about the number of photo-electrons collected over the bracket); 0 where no exposure was
        usable.  For colour, the SNR^2 of the channel mean.
    """

    radiance: np.ndarray
    saturated: np.ndarray
    underexposed: np.ndarray
    _weight: object = field(repr=False, default=None)  # the array, or a function that computes it

    @property
    def weight(self) -> np.ndarray:
        # computed on first use: the pipeline does not need it, and it costs a fifth of the merge
        if callable(self._weight):
            self._weight = self._weight()
        return self._weight


def _check_frames(frames, exposures_s, bit_depth):
    f = np.asarray(frames)
    if f.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"frames must be uint8 or uint16, got {f.dtype}")
    if f.ndim == 3:
        f = f[..., None]
    if f.ndim != 4 or f.shape[-1] not in (1, 3):
        raise ValueError(f"frames must be (Q,H,W) or (Q,H,W,3), got shape {np.shape(frames)}")
    t = np.asarray(exposures_s, dtype=np.float64).ravel()
    if t.shape[0] != f.shape[0]:
        raise ValueError(f"{f.shape[0]} frames but {t.shape[0]} exposure times")
    if not np.all(np.isfinite(t)) or np.any(t <= 0):
        raise ValueError("exposure times must be finite and > 0 (seconds)")
    if bit_depth is None:
        bit_depth = 8 if f.dtype == np.uint8 else 16
    bit_depth = int(bit_depth)
    if not 1 <= bit_depth <= 16 or (f.dtype == np.uint8 and bit_depth > 8):
        raise ValueError(f"bit_depth {bit_depth} does not fit {f.dtype} frames")
    vmax = (1 << bit_depth) - 1
    if f.size and int(f.max()) > vmax:
        raise ValueError(f"frames hold values above {vmax}, the maximum for bit_depth={bit_depth}")
    return f, t, vmax


def merge_bracket(frames, exposures_s, response: Response | None = None, *, bit_depth=None,
                  weights: str = "noise", full_well: float = 10000.0, read_noise: float = 5.0,
                  low=None, high=None, black_level: float = 0.0) -> MergeResult:
    """Merge one exposure bracket of a slice into a float32 radiance map.

    Parameters
    ----------
    frames : ndarray
        (Q,H,W) or (Q,H,W,3), uint8 or uint16: the Q exposures of one focal slice.
    exposures_s : array_like
        (Q,) exposure times in seconds.
    response : Response, optional
        Inverse camera response for 8-bit values (grey, or one curve per channel).  ``None``: a linear
        camera, ``X = value - black_level`` (16-bit linear input merges without a curve).
    bit_depth : int, optional
        Bits used by the camera (default: 8 for uint8, 16 for uint16; e.g. 12 for a 12-bit sensor in
        16-bit words).  Sets the clipping level ``2**bit_depth - 1``.
    weights : {"noise", "hat"}
        "noise": inverse-variance weights of the sensor model (module docstring).  "hat": Debevec & Malik's
        hat-weighted mean of ``ln E`` (needs 8-bit values).
    full_well, read_noise : float
        Sensor model in electrons: the signal at the clipping value, and the read noise rms.  They only
        shape the weights (their ratio and the response's step size matter), not the scale of ``E``.
    low, high : int, optional
        Values ``< low`` or ``> high`` are excluded (at the noise floor / clipped).  Defaults:
        ``low = max(1, round(0.01 * vmax))`` (3 for 8 bits) and ``high = vmax - max(1, round(0.02 * vmax))``
        (250 for 8 bits).
    black_level : float
        Offset subtracted from linear values (DN); ignored with a response.

    Returns
    -------
    MergeResult
    """
    f, t, vmax = _check_frames(frames, exposures_s, bit_depth)
    q, h, w, c = f.shape
    if response is not None:
        if vmax != 255:
            raise ValueError("a response curve maps 8-bit values; merge 16-bit linear data with response=None")
        if response.channels not in (1, c):
            raise ValueError(f"a {response.channels}-channel response for {c}-channel frames")
    lo = max(1, int(round(0.01 * vmax))) if low is None else int(low)
    hi = vmax - max(1, int(round(0.02 * vmax))) if high is None else int(high)
    if not 0 <= lo < hi <= vmax:
        raise ValueError(f"need 0 <= low < high <= {vmax}, got low={lo}, high={hi}")
    if weights not in ("noise", "hat"):
        raise ValueError(f"weights must be 'noise' or 'hat', got {weights!r}")
    if weights == "hat" and vmax != 255:
        raise ValueError("hat weights are defined for 8-bit values")

    # relative exposure X per value, and the quantisation variance of each value
    if response is None:
        zs = np.arange(vmax + 1, dtype=np.float32)
        lut = np.maximum(zs - np.float32(black_level), 0)[:, None]
        qvar = None  # 1/12 DN^2 everywhere
    else:
        lut = response.lut()  # (256, Cr)
        lut64 = np.exp(response.log_exposure)
        step = np.gradient(lut64, axis=0)
        qvar = (step * step / 12.0).astype(np.float32)
    cr = lut.shape[1]
    zs = np.arange(vmax + 1)
    valid_t = ((zs >= lo) & (zs <= hi)).astype(np.float32)
    e = np.empty((h, w, c), np.float32)
    var_e = None if weights == "hat" else np.empty((h, w, c), np.float32)
    wsum_all = np.empty((h, w, c), np.float32)
    for ch in range(c):
        cc = min(ch, cr - 1)
        planes = [np.ascontiguousarray(f[j, ..., ch]) for j in range(q)]
        if weights == "hat":
            e[..., ch], wsum_all[..., ch] = _merge_hat_channel(planes, t, lut[:, cc], valid_t, response, cc)
        else:
            x_max = float(lut[min(hi + 1, vmax), cc])  # exposure at clipping
            k = float(full_well) / max(x_max, 1e-30)  # electrons per unit X
            qv = None if qvar is None else _QVarTable(lut[:, cc], qvar[:, cc])
            e[..., ch], var_e[..., ch] = _merge_noise_channel(planes, t, lut[:, cc], valid_t, k, float(read_noise), qv)

    # pixels with no usable exposure: shortest exposure if anything clipped high (lower bound), else longest
    fmax, fmin = f.max(axis=0), f.min(axis=0)  # (H, W, C), over the bracket
    any_hi = fmax > hi
    none = ~(((f >= lo) & (f <= hi)).any(axis=0)) if weights == "hat" else ~np.isfinite(var_e)
    if none.any():  # evaluated at those pixels only
        i_short, i_long = int(np.argmin(t)), int(np.argmax(t))
        sel = np.flatnonzero(none)  # into the (H, W, C) planes, which are contiguous
        col = np.minimum(sel % c, cr - 1)  # the response's channel of each
        lut32 = np.asarray(lut, np.float32)
        x_s = lut32[f[i_short].reshape(-1)[sel], col] / np.float32(t[i_short])
        x_l = lut32[f[i_long].reshape(-1)[sel], col] / np.float32(t[i_long])
        e.reshape(-1)[sel] = np.where(any_hi.reshape(-1)[sel], x_s, x_l)
    clip_hi, clip_lo = (fmin > hi)[None], (fmax < lo)[None]
    wsum = wsum_all
    sat_c = clip_hi[0]
    under_c = clip_lo[0]
    saturated = sat_c.any(axis=-1)
    underexposed = under_c.all(axis=-1)

    if var_e is None:  # hat merge: report the sum of hat weights (normalised to 1 per ideal exposure)
        def confidence(wsum=wsum):
            return wsum.mean(axis=-1).astype(np.float32)
    else:  # computed when asked for (only the radiance's own arrays are kept for it)
        def confidence(e=e, var_e=var_e, c=c):
            e_mean = e.mean(axis=-1, dtype=np.float64)
            v_mean = np.where(np.isfinite(var_e), var_e, np.inf).sum(axis=-1) / (c * c)
            conf = np.where(np.isfinite(v_mean) & (v_mean > 0), e_mean ** 2 / np.where(v_mean > 0, v_mean, 1), 0)
            return conf.astype(np.float32)

    rad = e if c > 1 else e[..., 0]
    return MergeResult(np.ascontiguousarray(rad, dtype=np.float32), saturated, underexposed, confidence)


class _QVarTable:
    """The quantisation variance ``(dX/dz)^2 / 12`` as a function of the exposure ``X``, for the
    weights at the predicted exposure ``X_j = E0 t_j``: linear interpolation along the response
    (``np.interp`` over the 256 ``(X(z), qvar(z))`` points) tabulated on 4096 points uniform in
    ``ln X``, looked up by nearest point.  The index of ``E0`` is computed once per pixel and
    each frame adds the integer offset of ``ln t_j`` (nearest), so a frame costs an integer add
    and a gather instead of ``np.interp``'s binary search (the merge's largest cost): the
    relative error of the ``X`` at which ``qvar`` is read is <= one table step, 0.2 % on an
    8-bit response."""

    N = 4096

    def __init__(self, x_of_z, qvar_of_z):
        x = np.asarray(x_of_z, np.float64)
        q = np.asarray(qvar_of_z, np.float64)
        pos = x[x > 0]
        a = float(np.log(pos.min())) if pos.size else -30.0
        b = float(np.log(max(x.max(), 1e-30)))
        b = b if b > a + 1e-6 else a + 1.0
        # margins of half the range below and above: E0 t_j reaches beyond the response's range
        span = b - a
        self.a, self.s = a - 0.5 * span, (self.N - 1) / (2.0 * span)
        grid = np.exp(self.a + np.arange(self.N) / self.s)
        self.table = np.interp(grid, x, q).astype(np.float32)
        self.low = np.float32(np.interp(0.0, x, q))  # X <= 0: np.interp's left value
        self._row = None

    def base(self, e0: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Fractional table position of ``E0`` (per pixel), float32; -1e9 (below the table: its
        first entry) where ``E0 <= 0``."""
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.log(e0, out=out)
        u -= np.float32(self.a)
        u *= np.float32(self.s)
        np.fmax(u, np.float32(-1e9), out=u)  # -inf (E0 = 0) and NaN -> -1e9
        return u

    def at(self, base: np.ndarray, t: float, *, off=None, zero=None, idx=None, out=None) -> np.ndarray:
        """``qvar(E0 t)``: the nearest table entry, positions clamped to the table.

        A 1-D ``cv2.remap`` (nearest, replicated border: the clamp), which is the gather
        ``table[rint(clip(base + off))]`` in one multithreaded pass."""
        import cv2

        off = np.float32(np.log(t) * self.s) if off is None else off
        idx = np.add(base, off, out=idx)
        if idx.ndim != 2 or max(idx.shape) >= 32767:  # remap's coordinate limits: the plain gather
            np.clip(idx, 0, self.N - 1, out=idx)
            return np.take(self.table, np.rint(idx).astype(np.int32), out=out)
        if self._row is None:
            self._row = self.table[None, :].copy()
        zero = np.zeros_like(idx) if zero is None else zero
        return cv2.remap(self._row, idx, zero, cv2.INTER_NEAREST, dst=out, borderMode=cv2.BORDER_REPLICATE)


_ROWS = 64  # rows per strip: a strip's ~10 float32 work planes (1024 px wide: 2.6 MB) stay in the L2 cache
_TINY = np.float32(np.finfo(np.float32).tiny)


def _table_into(values: np.ndarray, plane: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out[...] = values[plane]`` (``cv2.LUT`` for 8 bits, ``np.take`` else); ``values`` float32."""
    if plane.dtype == np.uint8 and values.shape[0] == 256:
        import cv2

        return cv2.LUT(plane, values, dst=out)
    return np.take(values, plane, out=out)


def _merge_noise_channel(planes, t, lut_c, valid_t, k: float, read_noise: float, qv):
    """Inverse-variance merge of one channel (module docstring), two passes over the Q frames:
    ``E0 = sum m_j X_j / sum m_j t_j``, then ``w_j = m_j t_j^2 / Var(E0 t_j)``.

    Computed over strips of :data:`_ROWS` rows whose work planes are reused (they stay in the
    cache); each frame's ``m_j X_j`` and ``m_j t_j`` are looked up once (``cv2.LUT``) and kept for
    the second pass, whose weight is applied as ``m_j t_j * (t_j / Var)``.  Equal to the whole-image
    form to float32 rounding; 90 -> 46 ms per 1024 x 768 slice on one thread."""
    import cv2

    h, w = planes[0].shape
    f32 = np.float32
    xv = (np.asarray(lut_c, f32) * valid_t).astype(f32)
    tj = [f32(x) for x in t]
    den_tab = [(valid_t * x).astype(f32) for x in tj]  # m_j t_j
    inv_k = f32(1.0 / k)
    c0 = f32((read_noise / k) ** 2 + (1.0 / 12.0 if qv is None else 0.0))
    e = np.empty((h, w), f32)
    var_e = np.empty((h, w), f32)
    q = len(planes)
    rows = max(1, min(_ROWS, h))
    num0, den0, e0, var, inv, num, wsum = (np.empty((rows, w), f32) for _ in range(7))
    xs = np.empty((q, rows, w), f32)  # m_j X_j of the strip, kept for the second pass
    ds = np.empty((q, rows, w), f32)  # m_j t_j
    if qv is not None:
        base, qbuf, zero = np.empty((rows, w), f32), np.empty((rows, w), f32), np.zeros((rows, w), f32)
        offs = [f32(np.log(float(x)) * qv.s) for x in t]
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        n = r1 - r0
        b_num0, b_den0, b_e0, b_var, b_inv, b_num, b_wsum = (a[:n] for a in (num0, den0, e0, var, inv, num, wsum))
        for j in range(q):
            _table_into(xv, planes[j][r0:r1], xs[j, :n])
            _table_into(den_tab[j], planes[j][r0:r1], ds[j, :n])
        np.add(xs[0, :n], xs[1, :n] if q > 1 else 0, out=b_num0)
        np.add(ds[0, :n], ds[1, :n] if q > 1 else 0, out=b_den0)
        for j in range(2, q):
            b_num0 += xs[j, :n]
            b_den0 += ds[j, :n]
        # E0 = num0 / den0, 0 where no exposure is usable (there num0 = 0 too)
        np.maximum(b_den0, _TINY, out=b_den0)
        np.divide(b_num0, b_den0, out=b_e0)
        if qv is not None:
            b_base = qv.base(b_e0, out=base[:n])
            positive = None if bool((b_e0 > 0).all()) else b_e0 > 0
        for j in range(q):
            np.multiply(b_e0, tj[j] * inv_k, out=b_var)
            b_var += c0
            if qv is not None:
                qj = qv.at(b_base, float(t[j]), off=offs[j], zero=zero[:n], idx=b_inv, out=qbuf[:n])
                if positive is not None:
                    np.copyto(qj, qv.low, where=~positive)
                b_var += qj
            # w_j = m_j t_j^2 / var;  contribution w_j X_j / t_j = m_j X_j t_j / var
            np.divide(tj[j], b_var, out=b_inv)  # t_j / var
            if j == 0:
                np.multiply(ds[j, :n], b_inv, out=b_wsum)
                np.multiply(xs[j, :n], b_inv, out=b_num)
            else:
                b_var = np.multiply(ds[j, :n], b_inv, out=b_var)
                b_wsum += b_var
                np.multiply(xs[j, :n], b_inv, out=b_var)
                b_num += b_var
        cv2.divide(1.0, b_wsum, dst=var_e[r0:r1])  # inf where no weight
        np.maximum(b_wsum, _TINY, out=b_wsum)
        np.divide(b_num, b_wsum, out=e[r0:r1])  # 0 where no weight (num = 0 there)
    return e, var_e


def _merge_hat_channel(planes, t, lut_c, valid_t, response, cc):
    """Debevec & Malik's hat merge of one channel (``_merge_hat`` on per-channel planes)."""
    f = np.stack(planes)[..., None]
    x = np.asarray(lut_c, np.float32)[f]
    t32 = t.astype(np.float32).reshape(-1, 1, 1, 1)
    valid = valid_t[f] > 0
    e, wsum = _merge_hat(f, x, t32, valid, response)
    return e[..., 0], wsum[..., 0]


def _merge_hat(f, x, t32, valid, response):
    """Debevec & Malik's log-domain merge with hat weights (zero outside the clip window)."""
    wl = (hat_weights() / 127.0).astype(np.float32)
    wj = wl[f] * valid
    with np.errstate(divide="ignore"):
        lx = np.log(np.maximum(x, np.float32(1e-30)))
    num = (wj * (lx - np.log(t32))).sum(axis=0)
    wsum = wj.sum(axis=0)
    e = np.where(wsum > 0, np.exp(num / np.where(wsum > 0, wsum, 1)), 0).astype(np.float32)
    return e, wsum


def merge_stack(stacks, exposures_s, response: Response | None = None, **kw) -> list:
    """:func:`merge_bracket` for every slice: ``stacks`` is a list of (Q,H,W[,3]) brackets and
    ``exposures_s`` is (Q,) shared or (S,Q) per slice.  Returns a list of :class:`MergeResult`."""
    t = np.asarray(exposures_s, dtype=np.float64)
    if t.ndim == 1:
        t = np.broadcast_to(t, (len(stacks), t.shape[0]))
    return [merge_bracket(s, t[k], response, **kw) for k, s in enumerate(stacks)]
