"""Whole-reconstruction time for a 14-slice 1024 x 768 stack, against the OpenCV-only peer.

Run: ``.venv/bin/python benchmarks/bench_reconstruct.py [--repeat 3]`` (or ``make bench``).

The stack is simulated (``hdrsff.simulate``: the metal screw, one auto-exposed 8-bit frame per
slice) and written to a temporary folder as PNG files plus a manifest.  Both pipelines run as
whole processes, alternated, and read the same files:

* ``hdrsff reconstruct MANIFEST --out DIR`` at defaults (outputs written);
* the peer: decode each slice with OpenCV, modified Laplacian, 9 x 9 box mean, argmax.

Prints the median wall time of each, their ratio, and the depth RMSE of both against the truth.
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

PEER = r"""
import sys, csv, numpy as np
sys.path.insert(0, {here!r})
from peer_opencv import sff_argmax
rows = sorted(csv.DictReader(open({man!r})), key=lambda r: float(r["z_um"]))
idx = sff_argmax([{folder!r} + "/" + r["file"] for r in rows])
z = np.array([float(r["z_um"]) for r in rows], np.float32)
np.save({out!r}, z[idx])
"""


def run(cmd) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--specimen", default="screw")
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--height", type=int, default=768)
    ap.add_argument("--slices", type=int, default=14)
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _bytecode import bytecompile

    bytecompile()  # hdrsff timed as installed: its modules' bytecode written (benchmarks/_bytecode.py)
    from hdrsff.simulate import simulate, write_acquisition

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        acq = simulate(args.specimen, height=args.height, width=args.width, n_slices=args.slices, mode="auto", seed=0)
        folder = write_acquisition(acq, tmp / "stack")
        print(f"simulated {args.specimen} {args.width}x{args.height}, {args.slices} slices in "
              f"{time.perf_counter() - t0:.1f} s")
        man = folder / "manifest.csv"
        truth = tifffile.imread(folder / "truth" / "height_um.tiff")
        ours_cmd = [sys.executable, "-m", "hdrsff", "reconstruct", str(man), "--out", str(tmp / "ours"), "-q"]
        peer_py = PEER.format(here=str(HERE), man=str(man), folder=str(folder), out=str(tmp / "peer.npy"))
        peer_cmd = [sys.executable, "-c", peer_py]
        t_ours, t_peer = [], []
        for _ in range(args.repeat):
            t_ours.append(run(ours_cmd))
            t_peer.append(run(peer_cmd))
        ours = tifffile.imread(tmp / "ours" / "depth.tiff")
        peer = np.load(tmp / "peer.npy")
        dz = float(np.mean(np.diff(acq.z_um)))
        rm = lambda d: float(np.sqrt(np.mean((d - truth) ** 2)))  # noqa: E731
        mo, mp = statistics.median(t_ours), statistics.median(t_peer)
        print(f"hdrsff reconstruct : {mo:6.2f} s  (median of {args.repeat}, whole process, outputs written)")
        print(f"OpenCV-only peer   : {mp:6.2f} s")
        print(f"ratio ours/peer    : {mo / mp:6.2f}")
        print(f"depth RMSE  hdrsff : {rm(ours):7.2f} um = {rm(ours) / dz:.3f} slices")
        print(f"depth RMSE  peer   : {rm(peer):7.2f} um = {rm(peer) / dz:.3f} slices")
        import json

        s = json.loads((tmp / "ours" / "summary.json").read_text())
        print("hdrsff stage times (s):", ", ".join(f"{k} {v:.2f}" for k, v in s["timings_s"].items()))


if __name__ == "__main__":
    main()
