"""OME metadata, shared by the OME-TIFF and OME-Zarr readers.

:func:`_ome_metadata` reads the z step, the pixel size, the exposure time and z position of every
plane from OME-XML (the ``Pixels`` element and its ``Plane`` children), converting lengths to
micrometres and times to seconds with the unit tables here; :func:`_square_pixel` gives one pixel
size only where x and y agree.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np

from .common import _is_number


_LENGTH_UM = {
    "m": 1e6, "cm": 1e4, "mm": 1e3, "um": 1.0, "µm": 1.0, "μm": 1.0, "\\u00b5m": 1.0,
    "micron": 1.0, "microns": 1.0, "micrometer": 1.0, "micrometre": 1.0, "nm": 1e-3, "pm": 1e-6,
    "å": 1e-4, "angstrom": 1e-4,
}
_TIME_S = {
    "s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "μs": 1e-6, "ns": 1e-9, "ps": 1e-12,
    "min": 60.0, "h": 3600.0,
}


def _square_pixel(x_um, y_um, scale: float = 1.0) -> float | None:
    """The pixel size (um) when x and y give the same positive size (within 1 %), else None: the
    mesh has one pixel size, and a guess for anisotropic pixels would put wrong micrometres in it."""
    if x_um is None or y_um is None or not (x_um > 0 and y_um > 0):
        return None
    if abs(x_um - y_um) > 0.01 * max(x_um, y_um):
        return None
    return float(0.5 * (x_um + y_um) * scale)


def _ome_metadata(xml_text, n_z, n_c, z_axis, meta, image: int = 0):
    try:
        root = ET.fromstring(xml_text)
    except ET.ParseError:
        return
    # the image-th Image's Pixels (a multi-position file holds one Image per stage position)
    every = [el for el in root.iter() if el.tag.rsplit("}", 1)[-1] == "Pixels"]
    if image >= len(every):
        return
    pixels = every[image]
    def length(axis):  # PhysicalSize<axis> in micrometres, or None
        v = pixels.get(f"PhysicalSize{axis}")
        u = _LENGTH_UM.get(pixels.get(f"PhysicalSize{axis}Unit", "µm").strip().lower())
        return float(v) * u if v is not None and u is not None and _is_number(v) and math.isfinite(float(v)) else None

    if meta.get("pixel") is None:
        meta["pixel"] = _square_pixel(length("X"), length("Y"))
        meta["pixel_from"] = "OME PhysicalSizeX" if meta["pixel"] else None
    step = length("Z")
    if step:
        meta["step"] = step
        meta["step_from"] = "OME PhysicalSizeZ"
    planes = [el for el in pixels if el.tag.rsplit("}", 1)[-1] == "Plane"]
    if not planes:
        return
    # the z index of a plane is TheZ, or TheT when the stack runs along T
    z_attr = "TheT" if z_axis == "T" else "TheZ"
    exposure = [[None] * n_c for _ in range(n_z)]
    position = [[] for _ in range(n_z)]
    for pl in planes:
        try:
            iz, ic = int(pl.get(z_attr, 0)), int(pl.get("TheC", 0))
        except ValueError:
            continue
        if not (0 <= iz < n_z and 0 <= ic < n_c):
            continue
        e, e_unit = pl.get("ExposureTime"), _TIME_S.get(pl.get("ExposureTimeUnit", "s").strip().lower())
        if e is not None and e_unit is not None and _is_number(e) and float(e) > 0 and math.isfinite(float(e)):
            exposure[iz][ic] = float(e) * e_unit
        p, p_unit = pl.get("PositionZ"), _LENGTH_UM.get(pl.get("PositionZUnit", "reference frame").strip().lower())
        if p is not None and p_unit is not None and _is_number(p) and math.isfinite(float(p)):
            position[iz].append(float(p) * p_unit)
    if all(e is not None for row in exposure for e in row):
        meta["exposure"] = exposure
    if all(position):
        meta["position_z"] = np.array([np.mean(p) for p in position], dtype=np.float64)
