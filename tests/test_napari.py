"""The napari plugin: the reader on each input kind, the Reconstruct widget (the depth of
``hdrsff reconstruct`` bit for bit, the viewer live during the run, Cancel), the writer, "Save
all outputs", the 3-D view of the surface, the Measure dock and ``hdrsff view``.

The GUI tests run under a virtual X server with Mesa's software OpenGL: started here (``Xvfb``)
when no display is set; without Xvfb they skip, saying so.  Without the ``napari`` extra only the
tests of the core pieces (cancellation, the layers as data) run.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import hdrsff
from hdrsff.errors import Cancelled
from hdrsff.simulate import simulate, write_acquisition

H, W, SLICES = 96, 128, 7


@pytest.fixture(scope="module")
def screw(tmp_path_factory):
    """A small simulated screw (grey, five-exposure brackets): its folder and acquisition."""
    acq = simulate("screw", height=H, width=W, n_slices=SLICES, seed=1)
    return write_acquisition(acq, tmp_path_factory.mktemp("screw") / "acq"), acq


# ---- core: cancellation through the progress callback ------------------------------------------
def _hdrsff_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("hdrsff")]


@pytest.mark.parametrize("at", ["merging", "focus", "fusion"])
def test_a_progress_callback_raising_cancelled_stops_the_run_and_its_threads(screw, at):
    """Raised while the brackets are merged (the reader's threads busy) or between stages: the
    run stops there, Cancelled comes through, and no thread of the reconstruction is left."""
    seen = []

    def progress(stage, done, total):
        seen.append(stage)
        if stage == at:
            raise Cancelled()

    with pytest.raises(Cancelled):
        hdrsff.reconstruct(screw[0] / "manifest.csv", progress=progress)
    assert seen[-1] == at and "fusion" not in seen[:-1]
    deadline = time.monotonic() + 2
    while _hdrsff_threads() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert _hdrsff_threads() == []
