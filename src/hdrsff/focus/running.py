"""The per-pixel running state of the focus maximum, for slices that arrive one at a time.

:class:`StreamingDepth` keeps, per pixel, the largest focus value so far, its slice and a few of
its neighbours on each side (a fixed number of maps whatever the number of slices), and fits the
sub-slice peak from them as :func:`hdrsff.focus.peak.interpolate_peak` does on the whole curve;
:class:`AdaptiveFit` is what that fit returns.  The streaming reconstruction
(:mod:`hdrsff.stream`) folds every slice's focus map into it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .peak import AUTO_HMAX

__all__ = ["StreamingDepth", "AdaptiveFit", "RELIABILITY_HALF"]


class StreamingDepth:
    """Running state of the per-pixel focus maximum over slices that arrive one at a time.

    Kept per pixel: the largest focus value ``F_k`` so far, its slice ``k``, the values at
    ``k - 1 .. k - n`` and ``k + 1 .. k + n`` (``n = keep`` neighbours on each side; those after
    ``k`` are filled as the slices arrive), the sums of the values and of their magnitudes, their
    minimum, and (shared by all pixels) the last ``n`` maps -- ``3 n + 5`` maps whatever the number
    of slices.

    :meth:`result` interpolates the peak by the three-point Gaussian fit (Pertuz's ``gauss3P``,
    the parabola through ``ln F`` at ``k - 1, k, k + 1``, non-uniform z allowed) and returns the
    reliability ``20 log10(F_k / mean F)`` (dB): equal, for the depth, to
    :func:`hdrsff.focus.peak.interpolate_peak` with ``support=1`` on the whole volume away from
    the stack ends (``tests/test_stream.py``); a peak at the first or last slice stays there.

    :meth:`result_adaptive` (``keep >= AUTO_HMAX``, the default) is the batch estimator's fit on
    the kept neighbours: :func:`hdrsff.focus.peak.interpolate_peak` with ``support="auto"``
    (the support adapted to the curve's width, at most ``AUTO_HMAX`` slices on each side, the end
    fit), the same values wherever the maximum is ``keep`` slices or more from both ends, and
    Pertuz's reliability from the fitting error over ``RELIABILITY_HALF`` slices on each side of
    the maximum, the rest of the curve counted as error (its model taken as 0), and the bimodality
    test on the kept samples.
    """

    def __init__(self, keep: int | None = None):
        self.keep = AUTO_HMAX if keep is None else int(keep)
        if self.keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.n = 0
        self.best = self.index = self.before = self.after = self.total = self.total_abs = self.low = None
        self.last = None
        self.ring: list[np.ndarray] = []  # the last ``keep`` maps, newest last
        self.z: list[float] = []

    def push(self, focus_map, z_um: float | None = None) -> np.ndarray:
        """Add slice ``n``'s focus map (H, W); returns the mask of pixels whose maximum moved to it."""
        f = np.ascontiguousarray(focus_map, np.float32)
        k = self.n
        self.z.append(float(k if z_um is None else z_um))
        if k == 0:
            self.best = f.copy()
            self.index = np.zeros(f.shape, np.int32)
            self.before = np.full((self.keep,) + f.shape, np.nan, np.float32)  # before[j - 1] = F(k - j)
            self.after = np.full((self.keep,) + f.shape, np.nan, np.float32)  # after[j - 1] = F(k + j)
            self.total = f.astype(np.float64)
            if self.keep >= AUTO_HMAX:  # what only result_adaptive reads
                self.total_abs = np.abs(f).astype(np.float64)
                self.low = f.copy()  # the curve's minimum: the floor of the windowed bimodality test
            self.last = f.copy()
            self.ring = [self.last]
            self.n = 1
            return np.ones(f.shape, bool)
        if f.shape != self.best.shape:
            raise ValueError(f"focus map of shape {f.shape}, expected {self.best.shape}")
        reach = min(self.keep, k)
        if reach == 1:
            np.copyto(self.after[0], f, where=self.index == k - 1)  # the right neighbour of a peak at k - 1
        else:  # the j-th right neighbour of the peaks at k - j, j <= keep
            dist = np.int32(k) - self.index  # slices since each pixel's maximum
            for j in range(1, reach + 1):
                np.copyto(self.after[j - 1], f, where=dist == j)
        new = f > self.best
        if reach == 1:
            np.copyto(self.before[0], self.ring[-1], where=new)
            np.copyto(self.after[0], np.float32(np.nan), where=new)
        else:
            at = np.flatnonzero(new)
            for j in range(1, reach + 1):
                self.before[j - 1].reshape(-1)[at] = self.ring[-j].reshape(-1)[at]
            self.after.reshape(self.keep, -1)[:, at] = np.float32(np.nan)
        np.copyto(self.best, f, where=new)
        np.copyto(self.index, np.int32(k), where=new)
        self.total += f
        if self.total_abs is not None:
            self.total_abs += np.abs(f)
            np.minimum(self.low, f, out=self.low)
        self.last = f
        self.ring.append(f)
        if len(self.ring) > self.keep:
            del self.ring[0]
        self.n += 1
        return new

    def _neighbour(self, o: int) -> np.ndarray:
        """``F(k + o)`` per pixel (``k`` its maximum), ``|o| <= keep``; NaN outside the stack."""
        return self.best if o == 0 else (self.before[-o - 1] if o < 0 else self.after[o - 1])

    def result(self, interpolation: str = "gauss", *, equalise: bool = True):
        """``(subslice, reliability_db, index)`` after the last slice (float32, float32, int32).

        ``interpolation``: ``"gauss"`` (the three-point Gaussian fit, the parabola through
        ``ln F``), ``"parabola"`` (the three-point parabola through ``F``, as
        :func:`hdrsff.focus.peak.interpolate_peak`'s ``"parabola"`` with ``support=1``) or
        ``"none"`` (the slice of the maximum).  ``equalise``: the equalisation of the fitted
        offsets of the batch fit (:func:`hdrsff.focus.peak.equalise_offsets`, ``"gauss"`` only).
        """
        from ..options import INTERPOLATIONS

        if interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {', '.join(INTERPOLATIONS)}, not {interpolation!r}")
        if self.n == 0:
            raise ValueError("no slice pushed")
        p = self.n
        z = np.asarray(self.z, np.float64)
        idx = self.index
        sub = idx.astype(np.float32)
        before, after = self.before[0], self.after[0]
        if p >= 3 and interpolation != "none":
            inner = (idx > 0) & (idx < p - 1) & np.isfinite(before) & np.isfinite(after)
            if interpolation == "gauss":
                inner &= (before > 0) & (after > 0) & (self.best > 0)
            i = np.clip(idx, 1, p - 2)
            pos = np.abs(z - z[0]).astype(np.float32)  # increasing for a monotone stack either way
            xm, x0, xp = pos[i - 1], pos[i], pos[i + 1]
            value = np.log if interpolation == "gauss" else np.asarray
            with np.errstate(divide="ignore", invalid="ignore"):
                lm = value(np.where(inner, before, 1)).astype(np.float32)
                l0 = value(np.where(inner, self.best, 1)).astype(np.float32)
                lp = value(np.where(inner, after, 1)).astype(np.float32)
                h1, h3 = x0 - xm, xp - x0
                d1, d3 = (lm - l0) / h1, (lp - l0) / h3
                c = (d1 + d3) / (h1 + h3)
                b = d3 - c * h3
                mu = x0 - b / (2 * c)
            ok = inner & (c < 0) & np.isfinite(mu)
            mu = np.clip(np.where(ok, mu, x0), pos[0], pos[-1])
            # position -> fractional index (piecewise linear in z)
            sub = np.interp(mu.ravel(), pos, np.arange(p, dtype=np.float64)).reshape(mu.shape).astype(np.float32)
            sub = np.where(ok, sub, idx.astype(np.float32)).astype(np.float32)
            from . import peak as _peak

            if equalise and interpolation == "gauss" and _peak.EQUALISE and _peak.even_slices(pos):
                sub, _ = _peak.equalise_offsets(sub, ok, p)  # as the batch fit (hdrsff.focus.peak)
        mean = (self.total / p).astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = 20.0 * np.log10(self.best / mean)
        r = np.where(np.isfinite(r) & (mean > 0), np.maximum(r, 0), 0).astype(np.float32)
        return sub, r, idx.copy()

    def adaptive(self) -> bool:
        """Whether :meth:`result_adaptive` applies: the batch fit's neighbours kept, three slices or
        more, equally spaced to 0.1 % (the local windows are fitted in slice units; a manifest's z
        rounded to 1 nm on 13.13 um steps is uneven by 0.008 %)."""
        if self.n < 3 or self.keep < AUTO_HMAX:
            return False
        dz = np.diff(np.asarray(self.z, np.float64))
        return bool(dz[0] != 0 and np.allclose(dz, dz[0], rtol=1e-3, atol=0))

    def result_adaptive(self, interpolation: str = "gauss", window: int = 9) -> "AdaptiveFit":
        """The batch estimator's peak fit, reliability and bimodality test from the kept neighbours.

        Returns an :class:`AdaptiveFit`: the fit of
        :func:`hdrsff.focus.peak.interpolate_peak` with ``support="auto"`` (``interpolation``
        ``"gauss"``, or ``"none"`` for the fit's width and height only), evaluated on a window of
        ``2 keep + 1`` slices around each pixel's maximum (shifted to lie inside the stack, so the
        ends are where they are in the stack).  The same values where the maximum is at least
        ``keep`` slices from both ends; nearer an end the batch fit shifts its window inward (up to
        ``2 AUTO_HMAX`` slices from the maximum) and this one uses the samples it kept (the others
        get zero weight).

        Pertuz's reliability (:func:`hdrsff.focus.reliability.reliability`) with the fitting error summed
        over ``RELIABILITY_HALF`` slices on each side of the maximum plus the magnitudes of the rest
        of the curve (the running sum less the window's: those samples are counted as all error),
        which is lower than the exact R where the model's tails reach beyond the window.
        ``window``: the reliability's box (Pertuz's ``nhsize``).

        :func:`hdrsff.focus.gates.bimodal` on the window (the samples not kept at the floor), with
        the curve's minimum as its floor instead of the median (which a running state cannot keep):
        a second peak within ``keep`` slices of the maximum.  Needs :meth:`adaptive`.
        """
        from concurrent.futures import ThreadPoolExecutor

        from .._threads import parallel
        from .gates import bimodal
        from .peak import _fit

        if interpolation not in ("gauss", "none"):
            raise ValueError(f"interpolation must be 'gauss' or 'none', not {interpolation!r}")
        if not self.adaptive():
            raise ValueError("result_adaptive needs >= 3 equally spaced slices and keep >= AUTO_HMAX")
        p, n = self.n, self.keep
        h, w = self.best.shape
        k_len = min(p, 2 * n + 1)
        idx = self.index
        start = np.clip(idx - n, 0, p - k_len).astype(np.int32)  # the window's first slice
        if k_len == 2 * n + 1:  # centred on the maximum: the neighbours in order (NaN beyond the ends)
            local = np.concatenate([self.before[::-1], self.best[None], self.after])
            near = np.flatnonzero((idx - n != start).reshape(-1))
        else:
            local = np.zeros((k_len, h, w), np.float32)
            near = np.arange(h * w)
        # within keep of an end (or a short stack): the window starts at ``start``; samples not kept
        # (more than keep slices from the maximum) are 0, which the fit weighs 0 (unused)
        if near.size:
            flat = local.reshape(-1)
            npx = h * w
            for j in range(k_len):
                flat[j * npx + near] = 0
            i_n, s_n = idx.reshape(-1)[near], start.reshape(-1)[near]

            def put(o):  # each offset writes its own plane of every near pixel: threads do not overlap
                j = i_n + o - s_n
                ok = np.flatnonzero((j >= 0) & (j < k_len) & (i_n + o >= 0) & (i_n + o < p))
                flat[j[ok].astype(np.intp) * npx + near[ok]] = self._neighbour(o).reshape(-1)[near[ok]]

            parallel(put, range(-n, n + 1))
        # the offsets are equalised on the whole map below, not on the window's (shifted) indices
        sub_l, sig, amp, valid, centre_l = _fit(local, idx - start, interpolation, None, "auto", 1, equalise=False)
        # the bimodality test on the same window.  The samples not kept (near pixels only, 0 in the window)
        # lie beyond +-keep of the maximum: never between it and a candidate, and where the floor is >= 0
        # (focus measures are) their height above it, -floor <= 0, is never a peak and leaves a kept
        # neighbour's local maximum as the floor would; below 0 they are set to the floor
        if near.size and float(self.low.min()) < 0:
            low = self.low.reshape(-1)[near]
            for j in range(k_len):
                o = s_n + j - i_n
                out = np.flatnonzero((np.abs(o) > n) | (i_n + o < 0) | (i_n + o >= p))
                flat[j * npx + near[out]] = low[out]
        sub = (sub_l + start).astype(np.float32)
        centre = (centre_l + start).astype(np.float32)
        from . import peak as _peak

        if interpolation == "gauss" and _peak.EQUALISE:  # as the batch fit (hdrsff.focus.peak)
            inner = valid & (idx > 0) & (idx < p - 1)
            sub, _ = _peak.equalise_offsets(sub, inner, p)
            centre = np.where(inner, sub, centre).astype(np.float32)
        with ThreadPoolExecutor(1, thread_name_prefix="hdrsff-reliability") as ex:  # beside the bimodality test
            r_job = ex.submit(self._reliability, idx, centre, sig, np.where(valid, amp, np.float32(0)), window)
            bim = bimodal(local, idx - start, median=self.low)
            del local
            r = r_job.result()
        return AdaptiveFit(sub, r, idx.copy(), valid, sig, amp, bim)


    def _reliability(self, idx, centre, sig, amp_r, window):
        """Pertuz's R (dB) of :meth:`result_adaptive`: the fitting error over ``RELIABILITY_HALF`` slices
        on each side of the maximum, the rest of the curve counted as error."""
        from .reliability import _reliability_of

        p = self.n
        h, w = idx.shape
        amp_r = amp_r.astype(np.float32)
        inv = np.float32(-0.5) / np.square(np.maximum(sig, np.float32(1e-6)))
        err = np.zeros((h, w), np.float32)
        seen = np.zeros((h, w), np.float32)
        with np.errstate(over="ignore", invalid="ignore"):
            for o in range(-RELIABILITY_HALF, RELIABILITY_HALF + 1):
                at = idx + o
                ok = (at >= 0) & (at < p)
                v = np.where(ok, self._neighbour(o), np.float32(0))
                d = at.astype(np.float32) - centre
                model = amp_r * np.exp(d * d * inv)
                err += np.where(ok, np.abs(v - model), np.float32(0))
                seen += np.abs(v)
            err += np.maximum(self.total_abs - seen, 0).astype(np.float32)
            rel = err / (np.float32(p) * self.best)
        bad = ~(np.isfinite(rel) & (self.best > 0) & (amp_r > 0) & np.isfinite(amp_r)
                & (sig <= np.float32(max(p / 3.0, 1.5))))
        rel = np.where(bad, np.float32(1), rel).astype(np.float32)
        return _reliability_of(rel, bad, window)


@dataclass
class AdaptiveFit:
    """:meth:`StreamingDepth.result_adaptive`: per pixel (H, W) the sub-slice peak, Pertuz's reliability
    (dB), the slice of the maximum, whether the fit exists, the fitted width (slices) and height, and
    the windowed bimodality test (True: a second peak)."""

    subslice: np.ndarray
    reliability: np.ndarray
    index: np.ndarray
    valid: np.ndarray
    sigma: np.ndarray
    amplitude: np.ndarray
    bimodal: np.ndarray


RELIABILITY_HALF = 3
"""Slices on each side of the maximum over which :meth:`StreamingDepth.result_adaptive` sums the
fitting error (the rest of the curve counts as error).  Chosen on the stream's focus maps
(``depth="batch"``'s, the batch fit and fill on them, whole-frame RMSE in z-steps): on the 1024 x 768
benchmark stack 1.870 with 3 slices, 2.350 with 5, 2.446 with the exact R of the whole curve; on the
simulated specimens at 512 x 384 (seeds 0, 1) 3 and 5 slices within 0.01 of each other.
docs/performance.md has the running state's figures."""
