"""HDR-SFF against plain SFF and a naive OpenCV HDR pipeline on the simulated specimens.

For every specimen (screw, letter, chip, dome) and seed the
simulator (:mod:`hdrsff.simulate`, defaults: 512 x 384, 14 slices) records the same scene twice:
with the default 5-exposure bracket at every slice and with one auto-exposed frame per slice
(``mode="auto"``).  Three focus stacks are built and measured by the *same* SFF back end
(focus operator, W = 9, :func:`hdrsff.focus.depth.estimate_depth` as :func:`hdrsff.reconstruct` calls
it: the focus images for the halo gate, the operator's degree for the peak floor):

* ``HDR``   -- ours: Debevec calibration on 6 slices (:func:`hdrsff.response.calibrate`, as
  :func:`hdrsff.pipeline.hdr_stage`), noise-optimal merge (:func:`hdrsff.merge.merge_bracket`),
  FS-LTMO with the log encoding for SFF (:func:`hdrsff.tonemap.local.sff_stack`);
* ``plain`` -- the auto-exposed frames / 255;
* ``naive-log`` / ``naive-Reinhard`` -- OpenCV only: ``CalibrateDebevec`` (defaults) on the middle
  slice's bracket, ``MergeDebevec`` on every slice, then ``log`` of the radiance normalised to
  [0, 1] over the stack, or ``TonemapReinhard`` (defaults, per slice).

The focus volume is aggregated over the W x W window either edge-aware (``--aggregation edge``,
:func:`hdrsff.focus.depth.edge_aware_volume`, the proposed default) or by the operators' own box
(``--aggregation box``, :func:`hdrsff.focus.focus_volume`, the current pipeline).  Simulated slices
are registered, so no alignment is run.

Prints the depth RMSE in z-steps (slice spacings) over the whole frame, mean over the seeds, for
the default operator and LAPM, TENG, GLVA (the default is SML, W = 9; LAPM gives the same depth
as SML, since it is the same modified Laplacian up to a constant factor and the threshold), and
the same on the specimen mask.

Run from the repository root::

    .venv/bin/python benchmarks/hdr_vs_plain.py                      # 3 seeds, 512 x 384 (~3-6 min on 2 cores)
    .venv/bin/python benchmarks/hdr_vs_plain.py --seeds 1 --aggregation box
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from hdrsff.focus import focus_volume  # noqa: E402
from hdrsff.focus.depth import edge_aware_volume, estimate_depth, operator_degree, repick_drift_for  # noqa: E402
from hdrsff.fusion import sharpest_slice_image  # noqa: E402
from hdrsff.merge import merge_bracket  # noqa: E402
from hdrsff.pipeline import DEFAULT_FOCUS, DEFAULT_WINDOW, _calibration_slices  # noqa: E402
from hdrsff.response import calibrate  # noqa: E402
from hdrsff.simulate import SPECIMENS, simulate  # noqa: E402
from hdrsff.tonemap.local import sff_stack  # noqa: E402

OPERATORS = (DEFAULT_FOCUS, "LAPM", "TENG", "GLVA")
SOURCES = ("HDR", "plain", "naive-log", "naive-Reinhard")


def brackets(acq) -> np.ndarray:
    """(P, Q, H, W) uint8 frames of an acquisition."""
    return np.array([[f for f in sl] for sl in acq.frames])


def hdr_images(acq) -> np.ndarray:
    """Ours: calibrate on <= 6 slices, merge every bracket, FS-LTMO + log encoding."""
    br, t = brackets(acq), np.asarray(acq.exposures_s, np.float64)
    idx = _calibration_slices(len(br))
    resp = calibrate([br[i] for i in idx], [t] * len(idx))
    rad = np.stack([merge_bracket(b, t, resp).radiance for b in br])
    return sff_stack(rad)


def plain_images(auto) -> np.ndarray:
    """Plain SFF: the auto-exposed frames, / 255."""
    return np.stack([sl[0] for sl in auto.frames]).astype(np.float32) / np.float32(255)


def opencv_radiance(acq) -> np.ndarray:
    """OpenCV CalibrateDebevec (defaults) on the middle bracket, MergeDebevec on every slice (grey)."""
    br, t = brackets(acq), np.asarray(acq.exposures_s, np.float32)
    bgr = lambda frames: [cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) for f in frames]  # noqa: E731
    crf = cv2.createCalibrateDebevec().process(bgr(br[len(br) // 2]), t)
    merge = cv2.createMergeDebevec()
    return np.stack([merge.process(bgr(b), t, crf)[..., 1] for b in br]).astype(np.float32)


def naive_images(rad: np.ndarray, tonemap: str) -> np.ndarray:
    """The naive tone maps: log radiance over the stack's range, or OpenCV Reinhard per slice."""
    if tonemap == "log":
        lr = np.log(np.maximum(rad, np.float32(1e-12)))
        return ((lr - lr.min()) / max(float(lr.max() - lr.min()), 1e-12)).astype(np.float32)
    tm = cv2.createTonemapReinhard()
    out = np.stack([tm.process(np.ascontiguousarray(np.dstack([r] * 3)))[..., 1] for r in rad])
    return np.clip(np.nan_to_num(out), 0, 1).astype(np.float32)


def depth_map(images, z, op=DEFAULT_FOCUS, window=DEFAULT_WINDOW, aggregation="edge", hdr=True):
    """The common SFF back end: focus volume (edge-aware or box), then estimate_depth as the pipeline calls it
    (the halo re-pick as ``reconstruct`` makes it: HDR images, ramp-sensitive operators)."""
    if aggregation == "edge":
        vol = edge_aware_volume(images, op, window)
    else:
        vol = focus_volume(images, op, window)
    return estimate_depth(vol, z, window=window, guide=sharpest_slice_image(images, vol), images=images,
                          degree=operator_degree(op), repick_drift=repick_drift_for(op, hdr))


def rmse_slices(depth, acq, mask=None) -> float:
    """Depth RMSE in slice spacings (over ``mask``, default the whole frame)."""
    dz = float(np.mean(np.diff(acq.z_um)))
    e = (np.asarray(depth, np.float64) - acq.height_um) / dz
    return float(np.sqrt(np.mean(e[mask] ** 2 if mask is not None else e ** 2)))


def run(specimens, seeds, height, width, n_slices, ops, aggregation, verbose=True):
    """{(specimen, source, op): [(rmse_frame, rmse_mask) per seed]}."""
    res = {}
    for name in specimens:
        for seed in seeds:
            t0 = time.perf_counter()
            kw = dict(height=height, width=width, n_slices=n_slices, seed=seed)
            br, au = simulate(name, **kw), simulate(name, mode="auto", **kw)
            rad = opencv_radiance(br)
            stacks = {"HDR": hdr_images(br), "plain": plain_images(au),
                      "naive-log": naive_images(rad, "log"), "naive-Reinhard": naive_images(rad, "reinhard")}
            for src, imgs in stacks.items():
                for op in ops:
                    d = depth_map(imgs, br.z_um, op, aggregation=aggregation, hdr=src != "plain").depth
                    res.setdefault((name, src, op), []).append((rmse_slices(d, br), rmse_slices(d, br, br.mask)))
            if verbose:
                print(f"  {name} seed {seed}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return res


def print_table(res, specimens, ops, col=0, title=""):
    print(title)
    print(f"{'specimen':8s} {'source':15s} " + " ".join(f"{op:>8s}" for op in ops))
    for name in specimens:
        for src in SOURCES:
            vals = [np.mean([r[col] for r in res[(name, src, op)]]) for op in ops]
            print(f"{name:8s} {src:15s} " + " ".join(f"{v:8.3f}" for v in vals))
        print()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="number of seeds (0, 1, ...)")
    ap.add_argument("--size", default="512x384", help="WxH in pixels")
    ap.add_argument("--slices", type=int, default=14)
    ap.add_argument("--specimens", default=",".join(SPECIMENS))
    ap.add_argument("--ops", default=",".join(OPERATORS))
    ap.add_argument("--aggregation", choices=("edge", "box"), default="edge")
    a = ap.parse_args(argv)
    w, h = (int(v) for v in a.size.lower().split("x"))
    specimens, ops = a.specimens.split(","), a.ops.split(",")
    t0 = time.perf_counter()
    res = run(specimens, range(a.seeds), h, w, a.slices, ops, a.aggregation)
    hdr = f"{w}x{h}, {a.slices} slices, mean over {a.seeds} seed(s), {a.aggregation} aggregation, W = {DEFAULT_WINDOW}"
    print_table(res, specimens, ops, 0, f"Depth RMSE (z-steps), whole frame; {hdr}")
    print_table(res, specimens, ops, 1, f"Depth RMSE (z-steps), specimen mask; {hdr}")
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
