"""Bias of the sub-slice peak against the true fractional position, before / after the equalisation.

For each stack: the truth as a fractional slice index ``t``, its phase ``f = t - floor(t)`` in 20 bins,
and the error ``e = subslice - t`` of the peak fit (``DepthResult.subslice``, before the fill) over the
pixels that are reliable, in the truth mask and not gross errors (``|e| < 1``); printed: the largest
|median e| over the bins with >= 50 pixels, and the RMSE of those pixels.  Then the final RMSE
(the fill included) of ``hdrsff.pipeline.reconstruct`` (align=False) on the 8 independent_sim scenes
and of ``estimate_depth`` on the WLSR stacks (LAPM, W = 9), with :data:`hdrsff.focus.peak.EQUALISE`
off and on.

    .venv/bin/python benchmarks/peak_bias.py            # everything (~2 min on 2 cores)
    .venv/bin/python benchmarks/peak_bias.py --quick    # the bias table only
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

import hdrsff.focus.peak as PK
import hdrsff.focus.depth as D
import hdrsff.pipeline as P
from hdrsff.focus import focus_volume
from hdrsff.focus.depth import estimate_depth
from hdrsff.simulate.optics import space_variant_blur

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / ".." / "shared" / "data" / "independent_sim"
WLSR = ROOT / ".." / "shared" / "data" / "wlsr_synthetic_gt"
BINS = 20


def slanted_plane(blur_px_per_slice: float, n: int = 14, shape=(96, 320), lo: float = 4.0, hi: float = 9.0,
                  noise: float = 0.004, seed: int = 0):
    """A textured plane tilted from slice ``lo`` to ``hi`` along x, defocused by the simulator's optics
    (Gaussian PSF, sigma = blur * |slice - height|), with noise and 8-bit quantisation; returns
    (stack, true fractional index)."""
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), 1.0)
    t += 0.5 * cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), 3.0)
    t = np.clip(0.5 + 0.15 * t / t.std(), 0.02, 0.98).astype(np.float32)
    x = (np.arange(shape[1]) + 0.5) / shape[1]
    truth = np.broadcast_to((lo + (hi - lo) * x)[None], shape).astype(np.float32)
    st = np.empty((n,) + shape, np.float32)
    for p in range(n):
        img = space_variant_blur(t, blur_px_per_slice * np.abs(p - truth))
        img = img + rng.normal(0, noise, shape).astype(np.float32)
        st[p] = np.round(np.clip(img, 0, 1) * 255) / 255
    return st, truth


def bias_curve(sub, truth, use, bins: int = BINS, min_count: int = 50):
    """(largest |median error| over the phase bins, RMSE) of the non-gross errors on ``use``."""
    e = sub - truth
    ok = use & (np.abs(e) < 1)
    b = np.minimum(((truth - np.floor(truth)) * bins).astype(int), bins - 1)
    med = [np.median(e[ok & (b == i)]) for i in range(bins) if (ok & (b == i)).sum() >= min_count]
    return float(np.max(np.abs(med))) if med else float("nan"), float(np.sqrt(np.mean(e[ok] ** 2)))


def _both(fn):
    out = []
    for eq in (False, True):
        PK.EQUALISE = eq
        out.append(fn())
    PK.EQUALISE = True
    return out


def _sim_volume(scene, **kw):
    """The focus volume, z and DepthResult that reconstruct fits (align=False), and the truth index."""
    cap = {}
    orig = D.estimate_depth  # the depth stage looks it up there when it runs

    def grab(volume, z, **k):
        cap["v"], cap["z"], cap["k"] = np.asarray(volume, np.float32), np.asarray(z), k
        return orig(volume, z, **k)

    D.estimate_depth = grab
    try:
        P.reconstruct(SIM / scene / "hdr.csv", align=False, **kw)
    finally:
        D.estimate_depth = orig
    z = cap["z"]
    truth = (np.load(SIM / scene / "truth.npy") - z[0]) / (z[1] - z[0])
    return cap["v"], z, cap["k"], truth.astype(np.float32), np.load(SIM / scene / "mask.npy")


def _wlsr(name):
    folder = WLSR / name
    imgs = np.stack([cv2.imread(str(folder / f"image_{i}.jpg"), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255
                     for i in range(1, 42)])
    ref = -np.load(folder / "reference_depth.npy")
    h, w = ref.shape
    truth = np.full(imgs.shape[1:], np.nan, np.float32)
    truth[20:20 + h, 20:20 + w] = ref
    return focus_volume(imgs, "LAPM", 9), truth


def main(quick: bool = False):
    rows = []
    for k in (0.6, 1.0, 1.6):
        st, truth = slanted_plane(k)
        vol = P.focus_volume_of(st, "SML", 9, "edge")
        m = np.zeros(truth.shape, bool)
        m[10:-10, 10:-10] = True
        rows.append((f"plane blur {k} px/slice", _both(lambda: estimate_depth(vol, None, fill=False)), truth, m))
    if SIM.is_dir():
        for scene, kw in (("dome", {}), ("dome", {"tonemap": "logarithmic"}), ("screw", {}), ("letter", {}),
                          ("chip", {})):
            vol, z, k, truth, mask = _sim_volume(scene, **kw)
            label = scene + (" (log)" if kw else "")
            rows.append((label, _both(lambda: estimate_depth(vol, z, **k)), truth, mask))
    if WLSR.is_dir():
        for name in ("stack4", "stack6"):
            vol, truth = _wlsr(name)
            rows.append((f"WLSR {name}", _both(lambda: estimate_depth(vol, None)), truth, np.isfinite(truth)))
    print(f"{'stack':24s} {'max|median bias| before':>24s} {'after':>6s}   {'RMSE before':>11s} {'after':>6s}  (slices)")
    for label, (r0, r1), truth, m in rows:
        t = np.nan_to_num(truth)
        b0, e0 = bias_curve(r0.subslice, t, m & r0.reliable)
        b1, e1 = bias_curve(r1.subslice, t, m & r1.reliable)
        print(f"{label:24s} {b0:24.3f} {b1:6.3f}   {e0:11.3f} {e1:6.3f}", flush=True)
    if quick:
        return
    print("\nfinal RMSE (z-steps, fill included), EQUALISE off -> on")
    if SIM.is_dir():
        for scene in sorted(p.name for p in SIM.iterdir() if p.is_dir()):
            meta = json.load(open(SIM / scene / "meta.json"))
            t, m = np.load(SIM / scene / "truth.npy"), np.load(SIM / scene / "mask.npy")

            def run():
                e = (P.reconstruct(SIM / scene / "hdr.csv", align=False).depth - t)[m] / meta["z_step_um"]
                return float(np.sqrt(np.mean(e ** 2)))

            a, b = _both(run)
            print(f"{scene:24s} {a:.3f} -> {b:.3f}", flush=True)
    if WLSR.is_dir():
        for name in ("stack4", "stack6"):
            vol, truth = _wlsr(name)
            m = np.isfinite(truth)

            def run():
                d = estimate_depth(vol, np.arange(vol.shape[0], dtype=np.float32)).depth
                return float(np.sqrt(np.mean((d - truth)[m] ** 2)))

            a, b = _both(run)
            print(f"WLSR {name} (LAPM)        {a:.3f} -> {b:.3f}", flush=True)


if __name__ == "__main__":
    main("--quick" in sys.argv[1:])
