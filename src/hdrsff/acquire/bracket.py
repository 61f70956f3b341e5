"""Choosing the exposure bracket from the scene: :func:`auto_bracket`.

A quick sweep at one z (the middle of the plan) snaps frames at exposures a factor 4 (:data:`STOPS`
= 2 stops) apart over the camera's range.  The bracket starts at the **shortest exposure needed**: the
longest probe at which no more than :data:`CLIP_FRACTION` of the pixels clip (the highlights hold).
It then takes the next longer probe as long as that brings at least :data:`COVERAGE_GAIN` of the
pixels into the useful range for the first time (between :data:`DARK_LEVEL` of full scale and
clipping in some exposure of the bracket): the shadows get a useful signal, and a black background
that never does adds no frames.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import HdrsffError

__all__ = ["auto_bracket", "STOPS", "CLIP_FRACTION", "COVERAGE_GAIN", "DARK_LEVEL", "PROBE_RANGE_MS"]

STOPS = 2.0
"""Spacing of the probes and of the chosen bracket, in stops (the calibration and the merge want
neighbouring exposures to overlap; 2 stops is the spacing of the simulator's default bracket and of
independent_sim)."""
CLIP_FRACTION = 0.001
"""The shortest exposure clips at most this fraction of the pixels."""
DARK_LEVEL = 0.2
"""A pixel's value is useful from this fraction of full scale up to clipping."""
COVERAGE_GAIN = 0.01
"""A longer exposure joins the bracket if it brings at least this fraction of the pixels into the
useful range for the first time."""
PROBE_RANGE_MS = (0.01, 10_000.0)
"""The exposures probed, milliseconds."""


def _small(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 3:
        a = a.max(axis=-1)
    step = max(1, int(math.sqrt(a.size / 65536.0)))
    return a[::step, ::step].astype(np.float32)


def auto_bracket(core, z_um: float, *, stops: float = STOPS) -> tuple[list[float], dict]:
    """``(exposures_ms, record)``: the bracket for the scene under ``core``'s camera at ``z_um``
    (module docstring); ``record`` holds the probes and the choice, for ``acquisition.json``."""
    focus = core.getFocusDevice()
    if focus:
        core.setPosition(focus, float(z_um))
        core.waitForDevice(focus)
    full = float(2 ** int(core.getImageBitDepth()) - 1)
    ratio = 2.0 ** float(stops)
    lo, hi = PROBE_RANGE_MS
    n = int(math.floor(math.log(hi / lo, ratio))) + 1
    probes, frames = [], []
    for k in range(n):
        core.setExposure(lo * ratio ** k)
        try:
            img = _small(core.snap())
        except Exception as e:  # noqa: BLE001 - a C++ adapter raises RuntimeError, a Python device anything
            raise HdrsffError(f"{core.getCameraDevice()}: the camera did not deliver a probe frame at "
                              f"{lo * ratio ** k:g} ms ({' '.join(str(e).split())})") from None
        clipped = float(np.mean(img >= 0.98 * full))
        probes.append({"exposure_ms": float(core.getExposure()), "clipped": clipped,
                       "useful": float(np.mean((img >= DARK_LEVEL * full) & (img < 0.98 * full)))})
        frames.append(img)
        if clipped > 0.5:  # most of the frame is white: longer probes say nothing more
            break
    holds = [i for i, p in enumerate(probes) if p["clipped"] <= CLIP_FRACTION]
    if not holds:
        raise HdrsffError(f"the scene clips at the shortest exposure probed ({probes[0]['exposure_ms']:g} ms): "
                          f"reduce the light")
    first = holds[-1]
    covered = (frames[first] >= DARK_LEVEL * full) & (frames[first] < 0.98 * full)
    chosen = [first]
    for i in range(first + 1, len(frames)):
        new = (frames[i] >= DARK_LEVEL * full) & (frames[i] < 0.98 * full) & ~covered
        gain = float(np.mean(new))
        probes[i]["gain"] = gain
        if gain < COVERAGE_GAIN:
            break
        covered |= new
        chosen.append(i)
    exposures = [probes[i]["exposure_ms"] for i in chosen]
    record = {"z_um": float(z_um), "probes": probes, "stops": float(stops), "exposures_ms": exposures,
              "covered": float(np.mean(covered))}
    return exposures, record
