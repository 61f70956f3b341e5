"""Issue 5 figures: alignment accuracy and its effect on depth, on the simulator.

For each specimen and seed: a 512 x 384, 14-slice HDR stack with stage drift up to 10 px and
0.25 % magnification per slice, and the same stack without drift (both ``supersample=2``, see
:func:`hdrsff.simulate.simulate`).  Prints the largest corner error of the recovered maps over all
slices, the time of the whole reconstruction and of its alignment stage, and the depth RMSE
(z-steps, over the pixels every slice of the drifting stack covers) of: the still stack
unaligned, the still stack aligned, the drifting stack aligned.

    .venv/bin/python benchmarks/align_accuracy.py [--seeds 0 1 2] [--specimens screw dome]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import hdrsff
from hdrsff.align import corner_error, coverage_mask
from hdrsff.simulate.acquire import simulate, write_acquisition

H, W = 384, 512


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--specimens", nargs="+", default=["screw", "dome"])
    args = ap.parse_args()
    print(f"{'specimen':8} {'seed':>4} {'corner px':>9} {'still':>7} {'still+al':>8} {'drift+al':>8} "
          f"{'ratio':>6} {'t_rec s':>7} {'t_align s':>9}")
    ratios = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.specimens:
            for seed in args.seeds:
                root = Path(tmp) / f"{name}{seed}"
                still = simulate(name, height=H, width=W, seed=seed, supersample=2)
                drift = simulate(name, height=H, width=W, seed=seed, drift_px=10, magnification=0.0025,
                                 supersample=2)
                write_acquisition(still, root / "still")
                write_acquisition(drift, root / "drift")
                truth = np.asarray(drift.params["slice_affine"])
                cov = coverage_mask(truth, (H, W))
                h = np.asarray(still.specimen.height_um, np.float64)
                dz = float(np.mean(np.diff(still.z_um)))

                def rmse(r):
                    return float(np.sqrt(np.mean((np.asarray(r.depth, np.float64) - h)[cov] ** 2)) / dz)

                a = rmse(hdrsff.reconstruct(root / "still" / "manifest.csv", align=False))
                b = rmse(hdrsff.reconstruct(root / "still" / "manifest.csv", align=True))
                t0 = time.perf_counter()
                rd = hdrsff.reconstruct(root / "drift" / "manifest.csv", align=True)
                t = time.perf_counter() - t0
                c = rmse(rd)
                err = max(corner_error(m, tm, (H, W)) for m, tm in zip(rd.alignment.matrices, truth))
                ratios.append(c / a)
                print(f"{name:8} {seed:4d} {err:9.3f} {a:7.4f} {b:8.4f} {c:8.4f} {c / a:6.3f} {t:7.2f} "
                      f"{rd.timings.get('align', 0.0):9.2f}", flush=True)
    print(f"worst drift / still ratio: {max(ratios):.3f}")


if __name__ == "__main__":
    main()
