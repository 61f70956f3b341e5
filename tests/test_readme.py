"""The README's stage-by-stage Python example runs as written and is as accurate as the pipeline."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import tifffile

import hdrsff
from hdrsff.simulate import simulate, write_acquisition

README = Path(__file__).resolve().parents[1] / "README.md"


def _block(marker: str) -> str:
    text = README.read_text(encoding="utf-8")
    m = re.search(re.escape(marker) + r"\s*```python\n(.*?)```", text, re.S)
    assert m, f"no python block after {marker} in README.md"
    return m.group(1)


def test_stage_by_stage_example_matches_reconstruct(tmp_path, monkeypatch):
    acq = simulate("screw", height=192, width=256, n_slices=14, seed=1)
    folder = write_acquisition(acq, tmp_path / "acq")
    truth = tifffile.imread(folder / "truth" / "height_um.tiff")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(_block("<!-- stage-by-stage -->"), "README.md", "exec"), scope)
    depth, aif, mask = scope["depth_um"], scope["aif"], scope["mask"]
    assert depth.shape == truth.shape and aif.shape == truth.shape and mask.dtype == bool
    assert np.isfinite(depth).all() and 0 <= aif.min() and aif.max() <= 1
    dz = float(np.diff(acq.z_um).mean())
    rmse = lambda d: float(np.sqrt(np.mean((d - truth) ** 2))) / dz  # noqa: E731
    # the example does not align: compare with the pipeline on the same terms (a still stack)
    ref = rmse(hdrsff.reconstruct(folder / "manifest.csv", align=False).depth)
    got = rmse(depth)
    print(f"README stages {got:.3f} z-steps, reconstruct {ref:.3f}")
    assert got <= 1.1 * ref + 0.02
