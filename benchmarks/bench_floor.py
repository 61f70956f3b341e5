"""The least an HDR shape-from-focus run can do here: a floor under ``hdrsff reconstruct``'s time.

Run: ``.venv/bin/python benchmarks/bench_floor.py [--repeat 3]``.

Issue 7 asks for ``hdrsff reconstruct`` in <= 0.5x the OpenCV-only peer's wall time with a lower
depth RMSE.  This script times, as whole processes alternated with that peer on the same 70-frame
stack (``bench_hdr.py``'s: the screw, 1024 x 768, 14 slices x 5 exposures, PNG), a *minimal*
pipeline: the peer's own steps done as cheaply as this project can -- frames decoded as stored
(grey) on two threads, the response calibrated on the first bracket while the others decode
(:func:`hdrsff.response.calibrate`), the brackets merged by :func:`hdrsff.merge.merge_bracket` on
two threads, log radiance, modified Laplacian in a 9 x 9 box, a running argmax with the
three-point Gaussian fit, depth.tiff -- no alignment, tone mapping, reliability, fill, segmentation,
all-in-focus image or other output.  Its time is what any pipeline with these inputs pays before
it does anything that makes it better than the peer.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import tifffile

HERE = Path(__file__).resolve().parent

FLOOR = r"""
import csv, sys, numpy as np, cv2, tifffile
from concurrent.futures import ThreadPoolExecutor
from hdrsff.response import calibrate
from hdrsff.merge import merge_bracket
folder = {folder!r}
rows = list(csv.DictReader(open(folder + "/manifest.csv")))
zs = sorted({{float(r["z_um"]) for r in rows}})
by = {{z: sorted([r for r in rows if float(r["z_um"]) == z], key=lambda r: float(r["exposure_s"])) for z in zs}}
pool = ThreadPoolExecutor(2)
def load(z):
    return (np.stack([cv2.imread(folder + "/" + r["file"], cv2.IMREAD_UNCHANGED) for r in by[z]]),
            [float(r["exposure_s"]) for r in by[z]])
loads = [pool.submit(load, z) for z in zs]
br, t = loads[0].result()
resp = calibrate([br], [t])
kx = np.array([[-1, 2, -1]], np.float32)
def focus(k):
    br, t = loads[k].result()
    rad = merge_bracket(br, t, resp).radiance
    y = rad if rad.ndim == 2 else cv2.cvtColor(rad, cv2.COLOR_RGB2GRAY)
    g = cv2.log(np.maximum(y, np.float32(1e-6)))
    ml = cv2.absdiff(cv2.filter2D(g, -1, kx), 0) + cv2.absdiff(cv2.filter2D(g, -1, kx.T), 0)
    return cv2.boxFilter(ml, -1, (9, 9))
best = None
for k, f in enumerate(pool.map(focus, range(len(zs)))):
    if best is None:
        best, idx, left, right, last = f.copy(), np.zeros(f.shape, np.int32), f.copy(), np.zeros_like(f), f
        continue
    np.copyto(right, f, where=idx == k - 1)
    m = f > best
    np.copyto(left, last, where=m)
    np.copyto(best, f, where=m)
    idx[m] = k
    right[m] = 0
    last = f
ln = np.log(np.maximum(np.stack([left, best, right]), 1e-12))
den = ln[0] - 2 * ln[1] + ln[2]
ok = (idx > 0) & (idx < len(zs) - 1) & (den < 0) & (right > 0)
off = np.clip(np.where(ok, 0.5 * (ln[0] - ln[2]) / np.where(ok, den, -1), 0), -0.5, 0.5)
tifffile.imwrite({out!r}, (np.asarray(zs, np.float32)[idx] + off * (zs[1] - zs[0])).astype(np.float32))
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    sys.path.insert(0, str(HERE))
    from _bytecode import bytecompile
    from bench_hdr import PEER, timed

    from hdrsff.simulate import simulate, write_acquisition

    bytecompile()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        acq = simulate("screw", height=768, width=1024, n_slices=14, mode="bracket", seed=0)
        folder = write_acquisition(acq, tmp / "stack")
        truth = tifffile.imread(folder / "truth" / "height_um.tiff")
        dz = float(np.mean(np.diff(acq.z_um)))
        floor = [sys.executable, "-c", FLOOR.format(folder=str(folder), out=str(tmp / "floor.tiff"))]
        peer = [sys.executable, "-c", PEER.format(here=str(HERE), man=str(folder / "manifest.csv"),
                                                  folder=str(folder), out=str(tmp / "peer.npy"))]
        t_f, t_p, m_f = [], [], []
        for _ in range(args.repeat):
            s, m = timed(floor)
            t_f.append(s)
            m_f.append(m)
            t_p.append(timed(peer)[0])
        rm = lambda d: float(np.sqrt(np.mean((d - truth) ** 2))) / dz  # noqa: E731
        mf, mp = statistics.median(t_f), statistics.median(t_p)
        d_f = tifffile.imread(tmp / "floor.tiff")
        print(f"minimal pipeline : {mf:5.2f} s  peak {max(m_f):4.0f} MB  RMSE {rm(d_f):.3f} z-steps (depth.tiff only)")
        print(f"OpenCV-only peer : {mp:5.2f} s  RMSE {rm(np.load(tmp / 'peer.npy')):.3f} z-steps")
        print(f"ratio            : {mf / mp:5.2f}  (median of {args.repeat} alternated runs; each: "
              + ", ".join(f"{a:.2f}/{b:.2f}" for a, b in zip(t_f, t_p)) + " s)")


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"({time.perf_counter() - t0:.0f} s)")
