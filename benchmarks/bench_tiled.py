"""One field larger than a worker's memory: a generated 20 MP x 60 slices x 5 exposures stack,
reconstructed as overlapping blocks on a LocalCluster of 2 workers with a 2 GiB memory limit each,
against the same field reconstructed whole in this process.

    .venv/bin/python benchmarks/bench_tiled.py [--width 5472 --height 3648 --slices 60] [--block 1536]
        [--limit-gib 2] [--no-untiled] [--dir DIR [--reuse]]

The field is rendered block by block (:func:`hdrsff.simulate.mosaic.render_field_blocks`) straight
into an uncompressed OME-TIFF (``tifffile.memmap``: ZCYX, the exposure times and z positions in the
OME-XML), which the blocks read through a memory map.  Prints the times, the workers' peak resident
memory (VmHWM) against the limit, the in-memory run's peak, and the largest depth difference in
z-steps.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _peak_rss() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    return 0


def generate(path: Path, width: int, height: int, slices: int, block: int) -> float:
    """Render the field into ``path``; returns its focus step (µm)."""
    import tifffile

    from hdrsff.simulate import DEFAULT_EXPOSURES_S
    from hdrsff.simulate.mosaic import render_field_blocks

    ex = list(DEFAULT_EXPOSURES_S)
    gen = render_field_blocks("screw", height=height, width=width, block=block, n_slices=slices, seed=5)
    _, _, z = next(gen)
    n = slices * len(ex)
    mm = tifffile.memmap(path, shape=(slices, len(ex), height, width), dtype=np.uint8, metadata={
        "axes": "ZCYX", "Plane": {"ExposureTime": ex * slices, "ExposureTimeUnit": ["s"] * n,
                                  "PositionZ": [float(v) for v in z for _ in ex], "PositionZUnit": ["µm"] * n}})
    for y, x, acq in gen:
        h, w = acq.specimen.shape
        for p in range(slices):
            for q in range(len(ex)):
                mm[p, q, y:y + h, x:x + w] = acq.frames[p][q]
        print(f"  block at ({y}, {x}) rendered", flush=True)
    mm.flush()
    del mm
    return float(np.diff(z).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=5472)
    ap.add_argument("--height", type=int, default=3648)
    ap.add_argument("--slices", type=int, default=60)
    ap.add_argument("--block", type=int, default=1536)
    ap.add_argument("--limit-gib", type=float, default=2.0)
    ap.add_argument("--no-untiled", action="store_true")
    ap.add_argument("--dir", default=None, help="where to write the field (default a temporary folder)")
    ap.add_argument("--reuse", action="store_true", help="with --dir: use the field already there")
    a = ap.parse_args()
    import dask
    import distributed  # noqa: F401  (its config defaults, before dask.config.set)

    from hdrsff.mosaic.tasks import close_client, make_client
    from hdrsff.mosaic.tiled import reconstruct_tiled, reconstruct_untiled

    tmp = Path(a.dir) if a.dir else Path(tempfile.mkdtemp(prefix="bench-tiled-"))
    tmp.mkdir(parents=True, exist_ok=True)
    src = tmp / "field.ome.tif"
    try:
        t = time.perf_counter()
        if a.reuse and src.is_file():
            from hdrsff.io import load_stack

            with load_stack(src) as st:
                step = float(np.diff(st.z).mean())
        else:
            step = generate(src, a.width, a.height, a.slices, 2048)
        print(f"field {a.width} x {a.height} ({a.width * a.height / 1e6:.1f} MP) x {a.slices} slices x 5 exposures, "
              f"{src.stat().st_size / 2**30:.1f} GiB, generated (or read) in {time.perf_counter() - t:.0f} s", flush=True)
        limit = int(a.limit_gib * 2**30)
        with dask.config.set({"distributed.worker.memory.target": False, "distributed.worker.memory.spill": False,
                              "distributed.worker.memory.pause": False}):
            client = make_client(n_workers=2, memory_limit=limit)
        try:
            t = time.perf_counter()
            d1, r1, a1 = reconstruct_tiled(src, block=a.block, client=client)
            t_tiled = time.perf_counter() - t
            peak = max(client.run(_peak_rss).values())
        finally:
            close_client(client)
        print(f"tiled (blocks of {a.block} px) on 2 workers of {a.limit_gib:g} GiB: {t_tiled:.0f} s, "
              f"workers' peak {peak / 2**30:.2f} GiB", flush=True)
        if not a.no_untiled:
            t = time.perf_counter()
            d0, r0, a0 = reconstruct_untiled(src)
            print(f"untiled in this process: {time.perf_counter() - t:.0f} s, peak {_peak_rss() / 2**30:.2f} GiB")
            print(f"max |depth difference| {np.abs(d1 - d0).max() / step:.2e} z-steps; reliability "
                  f"{np.abs(r1 - r0).max():.2e} dB; all-in-focus {np.abs(a1 - a0).max():.2e}")
    finally:
        if not a.dir:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
