"""Whole-mosaic time: sequential (every tile in this process, in turn) vs a Dask LocalCluster of 2
single-threaded worker processes, on one simulated mosaic, alternated, in one run.

    .venv/bin/python benchmarks/bench_mosaic.py [--grid 4] [--tile 384x288] [--slices 14] [--repeats 2]

Prints each run's seconds and the ratio LocalCluster / sequential (best of the repeats, and the
ratio of every alternated pair, which a loaded machine spreads) and the best ratio the cluster can
reach: the same sequential run on one core (this process pinned to it) over the number of cores, i.e.
the cluster's time if its workers were one-core pipelines spread perfectly, against the sequential
time -- the better a single tile uses both cores on its own, the closer that bound is to 1; the
cluster's start-up is timed separately and reported, not included in the ratio, since a cluster
serves many mosaics).  Both paths run the same :func:`hdrsff.mosaic.run_mosaic` (calibration on the
client, tiles, registration, blending, OME-Zarr).
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=4)
    ap.add_argument("--tile", default="384x288", help="WxH of a tile")
    ap.add_argument("--slices", type=int, default=14)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    from hdrsff.mosaic import run_mosaic
    from hdrsff.mosaic.tasks import close_client, make_client
    from hdrsff.simulate.mosaic import simulate_mosaic, write_mosaic

    w, h = (int(v) for v in a.tile.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="bench-mosaic-"))
    try:
        t = time.perf_counter()
        mos = simulate_mosaic("screw", grid=(a.grid, a.grid), tile_height=h, tile_width=w, n_slices=a.slices,
                              seed=3, pixel_um=2.0)
        scan = write_mosaic(mos, tmp / "scan")
        print(f"mosaic {a.grid}x{a.grid} of {w}x{h} px, {a.slices} slices x 5 exposures, simulated in "
              f"{time.perf_counter() - t:.1f} s; cores {len(os.sched_getaffinity(0))}")
        t = time.perf_counter()
        client = make_client(n_workers=a.workers)
        print(f"LocalCluster({a.workers}) start {time.perf_counter() - t:.2f} s")
        times = {"sequential": [], "dask": []}

        try:
            for r in range(a.repeats):
                for kind in ("sequential", "dask"):
                    out = tmp / f"out-{kind}-{r}"
                    t = time.perf_counter()
                    run_mosaic(scan / "manifest.csv", out, pixel_um=2.0, client=client if kind == "dask" else None)
                    times[kind].append(time.perf_counter() - t)
                    print(f"  {kind:10s} run {r}: {times[kind][-1]:.2f} s", flush=True)
                    shutil.rmtree(out)
        finally:
            close_client(client)
        s, d = min(times["sequential"]), min(times["dask"])
        pairs = sorted(b / a_ for a_, b in zip(times["sequential"], times["dask"]))
        print(f"best sequential {s:.2f} s, LocalCluster({a.workers}) {d:.2f} s: ratio {d / s:.3f}; "
              f"ratio of each alternated pair {', '.join(f'{r:.3f}' for r in pairs)} (median {pairs[len(pairs) // 2]:.3f})")
        cores = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cores[0]})
        try:
            t = time.perf_counter()
            run_mosaic(scan / "manifest.csv", tmp / "out-one-core", pixel_um=2.0)
            one = time.perf_counter() - t
        finally:
            os.sched_setaffinity(0, set(cores))
        print(f"sequential on one core {one:.2f} s: {len(cores)} one-core workers spread perfectly would take "
              f"{one / len(cores):.2f} s, ratio {one / len(cores) / s:.3f} at best")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
