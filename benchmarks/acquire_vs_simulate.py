"""hdrsff acquire --reconstruct on the simulated microscope against hdrsff simulate + reconstruct.

Run: ``.venv/bin/python benchmarks/acquire_vs_simulate.py [screw letter chip]`` (~1 minute).

For each specimen (512 x 384): the simulator's acquisition (14 z over its height, the default
5-exposure bracket) is written and reconstructed at the defaults; then ``hdrsff acquire --config
simulated:NAME --reconstruct`` captures the same z positions and bracket through Micro-Manager
(pymmcore-plus's UniMMCore with the Python camera and stage) and reconstructs as it captures.
Prints both depth RMSEs (z-steps over the specimen mask, against the same true height map), their
ratio, and when depth.tiff was written after the last frame.
"""
from __future__ import annotations

import subprocess
import sys
import tempfile
import warnings

import numpy as np
import tifffile

from hdrsff.pipeline import reconstruct
from hdrsff.simulate import DEFAULT_EXPOSURES_S, simulate, write_acquisition


def main(specimens):
    warnings.simplefilter("ignore")
    with tempfile.TemporaryDirectory(prefix="hdrsff-acq-") as tmp:
        for spec in specimens:
            acq = simulate(spec, n_slices=14)
            sim = reconstruct(write_acquisition(acq, f"{tmp}/{spec}/sim") / "manifest.csv")
            z = acq.z_um
            p = subprocess.run([sys.executable, "-m", "hdrsff", "acquire", "--config", f"simulated:{spec}",
                                "--z", f"{z[0]}:{z[-1]}:{(z[-1] - z[0]) / (len(z) - 1)}", "--exposures",
                                ",".join(f"{t * 1000:g}" for t in DEFAULT_EXPOSURES_S),
                                "--out", f"{tmp}/{spec}/acq", "--reconstruct"], capture_output=True, text=True)
            if p.returncode:
                sys.exit(p.stderr)
            depth = tifffile.imread(f"{tmp}/{spec}/acq/reconstruction/depth.tiff")
            step = float(np.mean(np.diff(z)))
            rmse = lambda d: float(np.sqrt(np.mean(((d - acq.specimen.height_um)[acq.mask] / step) ** 2)))  # noqa: E731
            a, s = rmse(depth), rmse(sim.depth)
            when = p.stdout.split("(depth.tiff written", 1)[-1].split(")")[0].strip()
            print(f"{spec:8s} simulate + reconstruct {s:.3f}  acquire --reconstruct {a:.3f}  ratio {a / s:.3f}  "
                  f"(depth.tiff {when})")


if __name__ == "__main__":
    main(sys.argv[1:] or ["screw", "letter", "chip"])
