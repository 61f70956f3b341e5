"""Capture on a microscope through Micro-Manager (pymmcore-plus): a z x exposure acquisition that
``hdrsff reconstruct`` reads.

>>> from hdrsff.acquire import open_core, capture, z_plan              # doctest: +SKIP
>>> core = open_core("demo")             # or a .cfg file, or "simulated:screw"
>>> capture(core, z_plan("-10:10:2"), [5, 20, 80], "acq")   # exposures in ms

:mod:`.devices` opens the core (a configuration file, Micro-Manager's demo configuration, or the
simulated specimen microscope); :mod:`.bracket` chooses the exposures from a quick sweep;
:mod:`.capture` runs the plan and writes the frames, the manifest and ``acquisition.json``.  Needs the ``acquire`` extra (pymmcore-plus, useq-schema, mm-test-adapters).
"""
from __future__ import annotations

from .bracket import auto_bracket
from .capture import Z_TOLERANCE_UM, capture, z_plan
from .devices import SIMULATED_SIZE, open_core

__all__ = ["open_core", "capture", "z_plan", "auto_bracket", "Z_TOLERANCE_UM", "SIMULATED_SIZE"]
