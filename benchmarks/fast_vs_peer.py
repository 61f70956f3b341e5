"""Accuracy of ``hdrsff reconstruct`` runs against the OpenCV-only peer on every independent_sim scene.

Run: ``.venv/bin/python benchmarks/fast_vs_peer.py ["--fast" ["OPTIONS" ...]]`` (default: ``--fast``).

Each scene's ``hdr.csv`` is reconstructed by ``hdrsff reconstruct`` with each set of options given, and by the
peer of ``benchmarks/bench_hdr.py`` (``CalibrateDebevec`` on the middle slice, ``MergeDebevec``, log, modified
Laplacian in a 9 x 9 box, argmax); printed: the RMSE in z-steps over the scene's mask, as independent_sim's
SOURCE.md scores it (the table of docs/performance.md).
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import tifffile

HERE = Path(__file__).resolve().parent
DATA = HERE.parent.parent / "shared" / "data" / "independent_sim"


def main(argv=None) -> int:
    variants = list(sys.argv[1:] if argv is None else argv) or ["--fast"]
    sys.path.insert(0, str(HERE))
    from bench_hdr import PEER

    if not DATA.is_dir():
        print(f"{DATA}: not found", file=sys.stderr)
        return 1
    hdrsff = Path(sys.executable).with_name("hdrsff")
    print(f"{'scene':15s} {'peer':>7s} " + " ".join(f"{v:>14s}" for v in variants))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for scene in sorted(p for p in DATA.iterdir() if (p / "hdr.csv").exists()):
            truth, mask = np.load(scene / "truth.npy"), np.load(scene / "mask.npy")
            dz = float(json.loads((scene / "meta.json").read_text())["z_step_um"])

            def rmse(d):
                return float(np.sqrt(np.mean((d[mask] - truth[mask]) ** 2))) / dz

            peer = tmp / f"{scene.name}-peer.npy"
            subprocess.run([sys.executable, "-c", PEER.format(here=str(HERE), man=str(scene / "hdr.csv"),
                                                              folder=str(scene), out=str(peer))], check=True)
            row = [rmse(np.load(peer))]
            for i, v in enumerate(variants):
                out = tmp / f"{scene.name}-{i}"
                subprocess.run([str(hdrsff), "reconstruct", str(scene / "hdr.csv"), "--out", str(out), "-q",
                                *v.split()], check=True)
                row.append(rmse(tifffile.imread(out / "depth.tiff")))
            print(f"{scene.name:15s} " + " ".join(f"{x:7.3f}" if k == 0 else f"{x:14.3f}" for k, x in enumerate(row)),
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
