"""HDR reconstruction speed: ``hdrsff reconstruct`` against the OpenCV-only HDR pipeline.

Run: ``.venv/bin/python benchmarks/bench_hdr.py [--repeat 3] [--big] [--variant "--stream --aggregation box"]``
(``make bench`` runs it).

A 1024 x 768 stack of 14 slices x 5 exposures (70 frames, the paper's camera at 20 frames/s
takes 3.5 s to record it) is simulated (the metal screw) and written as PNG files plus a
manifest. Both pipelines then run as whole processes, alternated ``--repeat`` times, on the
same files:

* ``hdrsff reconstruct MANIFEST --out DIR`` at defaults (every output written), with ``--stream``
  and with ``--fast`` (the fast preset: depth, reliability, mask, all-in-focus image, summary);
* the OpenCV-only peer: decode, ``CalibrateDebevec`` on the middle slice's bracket,
  ``MergeDebevec`` per slice, log, modified Laplacian in a 9 x 9 box, argmax.

Prints the median wall time of each and their ratio, frames per second, peak memory (max RSS
of the process), the depth RMSE of both against the truth, and hdrsff's time per stage.
``--big`` adds a 30-slice 2-megapixel stack (1632 x 1224) to show how time grows with size.
``--variant "OPTIONS"`` (repeatable) times ``hdrsff reconstruct`` with those options as well, in
the same alternation.
"""
from __future__ import annotations

import argparse
import json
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
import csv, sys, numpy as np, cv2
sys.path.insert(0, {here!r})
from peer_opencv import modified_laplacian
rows = list(csv.DictReader(open({man!r})))
zs = sorted({{float(r["z_um"]) for r in rows}})
by = {{z: sorted([r for r in rows if float(r["z_um"]) == z], key=lambda r: float(r["exposure_s"])) for z in zs}}
def load(z):
    imgs = [cv2.imread({folder!r} + "/" + r["file"], cv2.IMREAD_COLOR) for r in by[z]]
    return imgs, np.array([float(r["exposure_s"]) for r in by[z]], np.float32)
imgs, t = load(zs[len(zs) // 2])
crf = cv2.createCalibrateDebevec().process(imgs, t)
merge = cv2.createMergeDebevec()
best = idx = None
for k, z in enumerate(zs):
    imgs, t = load(z)
    hdr = merge.process(imgs, t, crf)
    g = np.log(cv2.cvtColor(hdr, cv2.COLOR_BGR2GRAY) + 1e-6)
    fm = modified_laplacian(g, 9)
    if best is None:
        best, idx = fm, np.zeros(fm.shape, np.int32)
    else:
        m = fm > best
        best = np.where(m, fm, best)
        idx[m] = k
np.save({out!r}, np.asarray(zs, np.float32)[idx])
"""

MEASURE = ("import resource, subprocess, sys, time; t = time.perf_counter(); "
           "subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL); "
           "print(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")


def timed(cmd) -> tuple[float, float]:
    """Wall time (s) and peak RSS (MB) of ``cmd`` as a whole process."""
    r = subprocess.run([sys.executable, "-c", MEASURE] + cmd, check=True, capture_output=True, text=True)
    secs, rss_kb = r.stdout.split()
    return float(secs), float(rss_kb) / 1024.0


def bench(width, height, slices, repeat, tmp: Path, label: str, variants=()):
    from hdrsff.simulate import simulate, write_acquisition

    t0 = time.perf_counter()
    acq = simulate("screw", height=height, width=width, n_slices=slices, mode="bracket", seed=0)
    folder = write_acquisition(acq, tmp / label)
    frames = slices * acq.n_exposures
    print(f"\n== {label}: screw {width}x{height}, {slices} slices x {acq.n_exposures} exposures = {frames} frames "
          f"(simulated in {time.perf_counter() - t0:.1f} s)")
    man = folder / "manifest.csv"
    truth = tifffile.imread(folder / "truth" / "height_um.tiff")
    ours = [sys.executable, "-m", "hdrsff", "reconstruct", str(man), "--out", str(tmp / f"{label}-ours"), "-q"]
    ours_stream = ours[:-3] + ["--out", str(tmp / f"{label}-stream"), "--stream", "-q"]
    peer = [sys.executable, "-c", PEER.format(here=str(HERE), man=str(man), folder=str(folder),
                                                out=str(tmp / f"{label}-peer.npy"))]
    t_o, t_p, m_o, m_p, t_s, m_s = [], [], [], [], [], []
    import shlex

    var_cmds = [ours[:-3] + ["--out", str(tmp / f"{label}-v{i}"), "-q", *shlex.split(v)]
                for i, v in enumerate(variants)]
    t_v = [[] for _ in variants]
    m_v = [[] for _ in variants]
    for _ in range(repeat):
        s, m = timed(ours)
        t_o.append(s)
        m_o.append(m)
        s, m = timed(peer)
        t_p.append(s)
        m_p.append(m)
        s, m = timed(ours_stream)
        t_s.append(s)
        m_s.append(m)
        for i, cmd in enumerate(var_cmds):
            s, m = timed(cmd)
            t_v[i].append(s)
            m_v[i].append(m)
    d_o = tifffile.imread(tmp / f"{label}-ours" / "depth.tiff")
    d_p = np.load(tmp / f"{label}-peer.npy")
    dz = float(np.mean(np.diff(acq.z_um)))
    rm = lambda d: float(np.sqrt(np.mean((d - truth) ** 2))) / dz  # noqa: E731
    d_s = tifffile.imread(tmp / f"{label}-stream" / "depth.tiff")
    mo, mp, ms = statistics.median(t_o), statistics.median(t_p), statistics.median(t_s)
    print(f"hdrsff reconstruct : {mo:6.2f} s  {frames / mo:6.1f} frames/s  peak {max(m_o):6.0f} MB  "
          f"RMSE {rm(d_o):.3f} z-steps")
    print(f"  ... --stream     : {ms:6.2f} s  {frames / ms:6.1f} frames/s  peak {max(m_s):6.0f} MB  "
          f"RMSE {rm(d_s):.3f} z-steps")
    for i, v in enumerate(variants):
        mv = statistics.median(t_v[i])
        d_v = tifffile.imread(tmp / f"{label}-v{i}" / "depth.tiff")
        print(f"  ... {v}: {mv:6.2f} s  {frames / mv:6.1f} frames/s  peak {max(m_v[i]):6.0f} MB  "
              f"RMSE {rm(d_v):.3f} z-steps  ratio {mv / statistics.median(t_p):.2f}")
    print(f"OpenCV-only peer   : {mp:6.2f} s  {frames / mp:6.1f} frames/s  peak {max(m_p):6.0f} MB  "
          f"RMSE {rm(d_p):.3f} z-steps")
    print(f"ratio hdrsff/peer  : {mo / mp:6.2f}  (--stream {ms / mp:.2f}; median of {repeat} alternated runs)")
    print("  each run         :", ", ".join(f"{o:.2f}/{p:.2f} s" for o, p in zip(t_o, t_p)),
          "(defaults/peer; this machine's speed drifts: compare runs side by side)")
    s = json.loads((tmp / f"{label}-ours" / "summary.json").read_text())
    print("hdrsff stages (s)  :", ", ".join(f"{k} {v:.2f}" for k, v in s["timings_s"].items()))
    s2 = json.loads((tmp / f"{label}-stream" / "summary.json").read_text())
    print("--stream stages (s):", ", ".join(f"{k} {v:.2f}" for k, v in s2["timings_s"].items()),
          "(two threads: stages overlap)")
    return mo, width * height * slices


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--big", action="store_true", help="also a 30-slice 2-megapixel stack")
    ap.add_argument("--variant", action="append", default=[], metavar="OPTIONS",
                    help="also time hdrsff reconstruct with these options (repeatable)")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _bytecode import bytecompile

    bytecompile()  # hdrsff timed as installed: its modules' bytecode written (benchmarks/_bytecode.py)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        variants = ["--fast"] + [v for v in args.variant if v != "--fast"]  # the fast preset, always
        runs = [bench(1024, 768, 14, args.repeat, tmp, "70-frame", variants)]
        if args.big:
            runs.append(bench(1632, 1224, 30, max(1, args.repeat - 1), tmp, "2MP-30-slice", variants))
            (t1, n1), (t2, n2) = runs
            print(f"\ntime per megavoxel: {1e6 * t1 / n1:.3f} s vs {1e6 * t2 / n2:.3f} s "
                  f"(x{n2 / n1:.1f} voxels took x{t2 / t1:.1f} time)")


if __name__ == "__main__":
    main()
