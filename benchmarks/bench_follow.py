"""Keeping up with the camera: ``hdrsff reconstruct --follow`` on an acquisition written at camera speed.

Run: ``.venv/bin/python benchmarks/bench_follow.py [--fps 20] [--width 1024 --height 768] [--stream-depth batch]
[--aggregation box] [--fast] [--timeline]``.

The metal screw (14 slices x 5 exposures) is simulated once; then a writer thread "acquires" it into a new folder
at ``--fps`` frames per second (each frame's PNG copied, then, when a slice's bracket is complete, its manifest
rows appended), while ``hdrsff reconstruct LIVE/manifest.csv --follow --slices 14`` runs as a separate process
from the first frame on.  Printed: the acquisition time, when the process finished, and the **latency** from the
last frame to the finished outputs (every file of formats.md written), and when depth.tiff was written; for
comparison the same options on the complete stack (its frames per second: the per-frame processing rate, start-up
and outputs included), the defaults and the OpenCV-only peer of ``bench_hdr.py``, started after the last frame,
and the ratios of the latencies to the peer's time.  ``--fast``: the follow run with the fast preset.
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fps", type=float, default=20.0)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--height", type=int, default=768)
    ap.add_argument("--stream-depth", default="running", choices=("running", "fast", "batch"),
                    help="the --follow run's --stream-depth (batch: the defaults' depth estimator at the end)")
    ap.add_argument("--aggregation", default="edge", choices=("edge", "box"),
                    help="the --follow run's --aggregation (box: the operator's plain window, faster)")
    ap.add_argument("--fast", action="store_true", help="the --follow run with --fast (the fast preset)")
    ap.add_argument("--timeline", action="store_true",
                    help="also print when each stage ran, slice by slice (benchmarks/trace_stream.py; the "
                         "process then exits through the interpreter's teardown, a little later)")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _bytecode import bytecompile

    bytecompile()  # hdrsff timed as installed: its modules' bytecode written (benchmarks/_bytecode.py)
    from hdrsff.simulate import simulate, write_acquisition

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        acq = simulate("screw", height=args.height, width=args.width, n_slices=14, mode="bracket", seed=0)
        src = write_acquisition(acq, tmp / "src")
        rows = (src / "manifest.csv").read_text().splitlines(keepends=True)
        by_z: dict[str, list[str]] = {}
        for r in rows[1:]:
            by_z.setdefault(r.split(",")[1], []).append(r)
        n_frames = len(rows) - 1
        live = tmp / "live"
        (live / "frames").mkdir(parents=True)
        (live / "manifest.csv").write_text(rows[0])
        dt = 1.0 / args.fps
        done = {}

        def camera():
            t0 = time.perf_counter()
            i = 0
            for rs in by_z.values():
                for r in rs:
                    i += 1
                    while time.perf_counter() < t0 + i * dt:  # frame i is read out at i / fps
                        time.sleep(0.001)
                    name = r.split(",")[0]
                    shutil.copy(src / name, live / name)
                with open(live / "manifest.csv", "a") as fh:
                    fh.writelines(rs)
            done["last_frame"] = time.perf_counter()
            done["last_frame_wall"] = time.time()

        log = tmp / "timeline.txt"
        runner = [str(Path(__file__).with_name("trace_stream.py")), str(log)] if args.timeline else ["-m", "hdrsff"]
        cmd = [sys.executable, *runner, "reconstruct", str(live / "manifest.csv"), "--out", str(tmp / "out"),
               "--follow", "--slices", str(len(by_z)), "-q"] + (
            ["--fast"] if args.fast else ["--stream-depth", args.stream_depth, "--aggregation", args.aggregation])
        t_start = time.perf_counter()
        cam = threading.Thread(target=camera)
        cam.start()
        subprocess.run(cmd, check=True)
        t_end = time.perf_counter()
        cam.join()
        acq_s = done["last_frame"] - t_start
        print(f"screw {args.width}x{args.height}, {n_frames} frames written at {args.fps:g} frames/s: "
              f"acquisition {acq_s:.2f} s")
        depth_at = (tmp / "out" / "depth.tiff").stat().st_mtime - done["last_frame_wall"]
        import numpy as np
        import tifffile

        truth = tifffile.imread(src / "truth" / "height_um.tiff")
        dz = float(np.mean(np.diff(acq.z_um)))
        err = float(np.sqrt(np.mean((tifffile.imread(tmp / "out" / "depth.tiff") - truth) ** 2))) / dz
        print(f"--follow   : finished {t_end - t_start:.2f} s after the first frame, "
              f"latency after the last frame {t_end - done['last_frame']:.2f} s "
              f"(depth.tiff written {depth_at:.2f} s after it); "
              + ("--fast, " if args.fast else f"--stream-depth {args.stream_depth}, --aggregation {args.aggregation}, ")
              + f"depth RMSE {err:.3f} z-steps")
        if args.timeline:
            from trace_stream import table

            print("timeline, seconds after the last frame:")
            print(table(str(log), done["last_frame_wall"]))
        runs = {}
        same = ["--fast"] if args.fast else ["--stream", "--stream-depth", args.stream_depth,
                                             "--aggregation", args.aggregation]
        for label, extra in (("same, whole", same), ("defaults", [])):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "hdrsff", "reconstruct", str(src / "manifest.csv"), "--out",
                            str(tmp / f"out-{label}"), "-q", *extra], check=True)
            runs[label] = time.perf_counter() - t0
            print(f"{label:11s}: {runs[label]:.2f} s when started after the last frame")
        # the per-frame processing rate: the follow run's options on the complete stack, start-up included
        print(f"per-frame processing: {n_frames / runs['same, whole']:.1f} frames/s "
              f"({' '.join(same)} on the complete stack, start-up and outputs included)")
        from bench_hdr import HERE, PEER  # the OpenCV-only peer of benchmarks/bench_hdr.py

        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", PEER.format(here=str(HERE), man=str(src / "manifest.csv"),
                                                          folder=str(src), out=str(tmp / "peer.npy"))], check=True)
        peer = time.perf_counter() - t0
        latency = t_end - done["last_frame"]
        print(f"peer       : {peer:.2f} s when started after the last frame (OpenCV-only, bench_hdr.py)")
        print(f"after the last frame, --follow / peer: {latency / peer:.2f} (all outputs), "
              f"{depth_at / peer:.2f} (depth.tiff)")


if __name__ == "__main__":
    main()
