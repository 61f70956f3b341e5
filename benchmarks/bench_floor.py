"""The least an HDR shape-from-focus run can do here: a floor under ``hdrsff reconstruct``'s time.

Run: ``.venv/bin/python benchmarks/bench_floor.py [--repeat 3] [--specimens]``.

How fast can the reconstruction get?  The target is ``hdrsff reconstruct`` in <= 0.5x the OpenCV-only peer's
wall time with a lower depth RMSE.  This script times, as whole processes alternated with that peer on the same 70-frame
stack (``bench_hdr.py``'s: the screw, 1024 x 768, 14 slices x 5 exposures, PNG), a *minimal*
pipeline: the peer's own steps done as cheaply as this project can -- frames decoded as stored
(grey) on two threads, the response calibrated on the first bracket while the others decode
(:func:`hdrsff.response.calibrate`), the brackets merged by :func:`hdrsff.merge.merge_bracket` on
two threads, log radiance, modified Laplacian in a 9 x 9 box, a running argmax with the
three-point Gaussian fit, depth.tiff -- no alignment, tone mapping, reliability, fill, segmentation,
all-in-focus image or other output.  Its time is what any pipeline with these inputs pays before
it does anything that makes it better than the peer.

It also times the same pipeline *gated*: the running sum of each pixel's focus values gives the
peak-to-mean ratio, pixels below 3 dB (``--stream-depth fast``'s default threshold, not tuned
here) are refilled by the plain push-pull of :func:`hdrsff.focus.depth.fill_unreliable`.

``--specimens`` prints, instead of timing, the depth RMSE of the floor, the gated floor, the peer
and ``hdrsff reconstruct`` at defaults on the simulated screw, letter, chip and dome at the demo's
size (512 x 384, 14 slices, seed 0): what the benchmark stack's RMSE, which its textureless
background decides, does not show.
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
        total = f.copy()
        continue
    total += f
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
depth = (np.asarray(zs, np.float32)[idx] + off * (zs[1] - zs[0])).astype(np.float32)
gate = {gate!r}
if gate is not None:  # peak-to-mean ratio (dB) from the running sum; the plain push-pull fill
    from hdrsff.focus.depth import fill_unreliable
    ratio = 10 * np.log10(np.maximum(best, 1e-30) * len(zs) / np.maximum(total, 1e-30))
    depth = fill_unreliable(depth, ratio > gate).astype(np.float32)
tifffile.imwrite({out!r}, depth)
"""

GATE_DB = 3.0
SPECIMENS = ("screw", "letter", "chip", "dome")


def _rmse(truth, dz):
    return lambda d: float(np.sqrt(np.mean((d - truth) ** 2))) / dz


def _commands(folder: Path, tmp: Path, label: str):
    from bench_hdr import PEER

    script = lambda gate, name: [sys.executable, "-c", FLOOR.format(  # noqa: E731
        folder=str(folder), out=str(tmp / f"{label}-{name}.tiff"), gate=gate)]
    return {"floor": script(None, "floor"), "gated": script(GATE_DB, "gated"),
            "peer": [sys.executable, "-c", PEER.format(here=str(HERE), man=str(folder / "manifest.csv"),
                                                       folder=str(folder), out=str(tmp / f"{label}-peer.npy"))]}


def _depth(tmp: Path, label: str, name: str):
    if name == "peer":
        return np.load(tmp / f"{label}-peer.npy")
    return tifffile.imread(tmp / f"{label}-{name}.tiff")


def specimens(tmp: Path):
    """RMSE (z-steps) of the floor, the gated floor, the peer and the defaults at the demo's size."""
    from hdrsff.simulate import simulate, write_acquisition

    hdrsff = Path(sys.executable).with_name("hdrsff")
    print("512 x 384, 14 slices x 5 exposures, seed 0: depth RMSE in z-steps")
    print(f"{'specimen':9s} {'floor':>7s} {'gated':>7s} {'peer':>7s} {'defaults':>9s}")
    for name in SPECIMENS:
        acq = simulate(name, mode="bracket", seed=0)
        folder = write_acquisition(acq, tmp / name)
        rm = _rmse(tifffile.imread(folder / "truth" / "height_um.tiff"), float(np.mean(np.diff(acq.z_um))))
        for cmd in _commands(folder, tmp, name).values():
            subprocess.run(cmd, check=True)
        subprocess.run([str(hdrsff), "reconstruct", str(folder / "manifest.csv"), "--out", str(tmp / f"{name}-out"),
                        "-q"], check=True)
        r = {n: rm(_depth(tmp, name, n)) for n in ("floor", "gated", "peer")}
        r["defaults"] = rm(tifffile.imread(tmp / f"{name}-out" / "depth.tiff"))
        print(f"{name:9s} {r['floor']:7.3f} {r['gated']:7.3f} {r['peer']:7.3f} {r['defaults']:9.3f}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--specimens", action="store_true",
                    help="the RMSE of each pipeline on the simulated specimens at 512 x 384 instead of the timing")
    args = ap.parse_args()
    sys.path.insert(0, str(HERE))
    from _bytecode import bytecompile
    from bench_hdr import timed

    from hdrsff.simulate import simulate, write_acquisition

    bytecompile()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.specimens:
            specimens(tmp)
            return
        acq = simulate("screw", height=768, width=1024, n_slices=14, mode="bracket", seed=0)
        folder = write_acquisition(acq, tmp / "stack")
        rm = _rmse(tifffile.imread(folder / "truth" / "height_um.tiff"), float(np.mean(np.diff(acq.z_um))))
        cmds = _commands(folder, tmp, "stack")
        t = {n: [] for n in cmds}
        mem = {n: [] for n in cmds}
        for _ in range(args.repeat):
            for n, cmd in cmds.items():
                s, m = timed(cmd)
                t[n].append(s)
                mem[n].append(m)
        med = {n: statistics.median(v) for n, v in t.items()}
        what = {"floor": "minimal pipeline", "gated": f"  + {GATE_DB:g} dB gate, fill", "peer": "OpenCV-only peer"}
        for n in cmds:
            print(f"{what[n]:17s}: {med[n]:5.2f} s  peak {max(mem[n]):4.0f} MB  RMSE {rm(_depth(tmp, 'stack', n)):.3f} "
                  f"z-steps  (runs {', '.join(f'{x:.2f}' for x in t[n])} s)")
        print(f"ratio to the peer : {med['floor'] / med['peer']:5.2f} (floor), {med['gated'] / med['peer']:.2f} (gated); "
              f"median of {args.repeat} alternated runs; depth.tiff only")


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"({time.perf_counter() - t0:.0f} s)")
