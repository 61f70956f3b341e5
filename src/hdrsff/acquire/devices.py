"""The microscope an acquisition drives: a Micro-Manager core opened from a configuration.

:func:`open_core` gives a :class:`pymmcore_plus.CMMCorePlus` for

* a Micro-Manager configuration file (``.cfg``), loaded with its device adapters;
* ``"demo"``: Micro-Manager's demo configuration (``MMConfig_demo.cfg`` of ``mm-test-adapters``:
  DemoCamera, a Z stage, ...), which runs without hardware;
* ``"simulated:NAME"``: a ``UniMMCore`` whose camera and Z stage are Python devices
  (:class:`SimulatedCamera`, :class:`SimulatedStage`) looking at the simulator's specimen ``NAME``
  (:class:`hdrsff.simulate.microscope.Microscope`): the frame is rendered for the stage's z and the
  exposure set, so a capture can be checked against the specimen's true height map.
  ``simulated:NAME@WxH`` sets the image size (default 512 x 384).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import HdrsffError

__all__ = ["open_core", "SimulatedCamera", "SimulatedStage", "SIMULATED_SIZE"]

SIMULATED_SIZE = (512, 384)
"""Default image size (width, height) of the simulated microscope."""


def _require():
    try:
        import pymmcore_plus  # noqa: F401
    except ImportError:
        raise HdrsffError("acquisition needs pymmcore-plus (pip install 'hdrsff[acquire]')") from None


def _device_classes():
    from pymmcore_plus.experimental.unicore import SimpleCameraDevice, StageDevice

    class SimulatedStage(StageDevice):
        """A Z stage that is where it was told to go (micrometres)."""

        def __init__(self) -> None:
            super().__init__()
            self._z = 0.0

        def set_position_um(self, val: float) -> None:
            self._z = float(val)

        def get_position_um(self) -> float:
            return self._z

        def home(self) -> None:
            self._z = 0.0

        def stop(self) -> None:
            pass

        def set_origin(self) -> None:
            self._z = 0.0

    class SimulatedCamera(SimpleCameraDevice):
        """An 8-bit camera on the simulated microscope: each snap renders the specimen defocused for
        the stage's z and exposed for the exposure set (milliseconds, as Micro-Manager sets it)."""

        def __init__(self, microscope, stage) -> None:
            super().__init__()
            self._mic, self._stage, self._exposure_ms = microscope, stage, 10.0

        def get_exposure(self) -> float:
            return self._exposure_ms

        def set_exposure(self, exposure: float) -> None:
            self._exposure_ms = float(exposure)

        def sensor_shape(self) -> tuple[int, int]:
            return tuple(self._mic.shape)

        def dtype(self):
            return np.uint8

        def snap(self, buffer: np.ndarray):
            buffer[:] = self._mic.frame(self._stage.get_position_um(), self._exposure_ms / 1000.0)
            return {"z_um": self._stage.get_position_um()}

    return SimulatedCamera, SimulatedStage


def __getattr__(name):  # the device classes need pymmcore-plus: defined when first asked for
    if name in ("SimulatedCamera", "SimulatedStage"):
        _require()
        cam, stage = _device_classes()
        return {"SimulatedCamera": cam, "SimulatedStage": stage}[name]
    raise AttributeError(name)


def _simulated(spec: str):
    m = re.fullmatch(r"simulated:([a-z_]+)(?:@(\d+)x(\d+))?", spec)
    if not m:
        raise HdrsffError(f"{spec}: not a simulated microscope (simulated:NAME or simulated:NAME@WxH)")
    from ..simulate.microscope import Microscope
    from ..simulate.specimens import ALL_SPECIMENS

    name = m.group(1)
    if name not in ALL_SPECIMENS:
        raise HdrsffError(f"{spec}: no simulated specimen {name!r}; choose one of {', '.join(ALL_SPECIMENS)}")
    w, h = (int(m.group(2)), int(m.group(3))) if m.group(2) else SIMULATED_SIZE
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise HdrsffError(f"{spec}: image size {w} x {h} is outside 16..4096 pixels")
    from pymmcore_plus.experimental.unicore import UniMMCore

    mic = Microscope(name, height=h, width=w)
    cam_cls, stage_cls = _device_classes()
    core = UniMMCore()
    stage = stage_cls()
    core.loadPyDevice("Z", stage)
    core.loadPyDevice("Camera", cam_cls(mic, stage))
    core.initializeAllDevices()
    core.setFocusDevice("Z")
    core.setCameraDevice("Camera")
    core.definePixelSizeConfig("simulated")
    core.setPixelSizeUm("simulated", float(mic.specimen.pixel_um))
    core.setPixelSizeConfig("simulated")
    core.setPosition("Z", float(np.mean(mic.z_range_um)))
    core.hdrsff_microscope, core.hdrsff_stage = mic, stage  # the truth and the stage, for tests
    return core


def open_core(config: str):
    """A loaded :class:`pymmcore_plus.CMMCorePlus` for ``config`` (module docstring)."""
    _require()
    config = str(config)
    if config.startswith("simulated:"):
        return _simulated(config)
    from pymmcore_plus import CMMCorePlus

    if config == "demo":
        try:
            import mm_test_adapters
        except ImportError:
            raise HdrsffError("--config demo needs mm-test-adapters (pip install 'hdrsff[acquire]')") from None
        adapters = mm_test_adapters.device_adapter_path()
        path = Path(adapters) / "MMConfig_demo.cfg"
        search = [adapters]
    else:
        path = Path(config)
        if not path.is_file():
            raise HdrsffError(f"{path}: no such Micro-Manager configuration file")
        search = None
    core = CMMCorePlus()
    if search is None:
        try:
            import mm_test_adapters

            search = [mm_test_adapters.device_adapter_path()]
        except ImportError:
            search = []
    if search:
        core.setDeviceAdapterSearchPaths([str(s) for s in search] + list(core.getDeviceAdapterSearchPaths()))
    try:
        core.loadSystemConfiguration(str(path))
    except (RuntimeError, OSError, ValueError) as e:
        first = " ".join(str(e).split())[:300]
        raise HdrsffError(f"{path}: the configuration did not load ({first})") from None
    return core
