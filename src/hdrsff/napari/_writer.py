"""The writer: a depth layer as the float32 height TIFF of formats.md
(:func:`hdrsff.surface.write_height_tiff`: micrometres, the pixel size in its resolution tags)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def write_depth(path: str, data, meta: dict) -> list[str]:
    """napari's single-layer writer: ``data`` as a float32 height TIFF at ``path``, with the layer's
    pixel size (its scale, µm)."""
    from ..surface import write_height_tiff

    d = np.asarray(data)
    if d.ndim != 2 or d.dtype.kind != "f":
        return []  # not a height map: leave it to another writer
    scale = meta.get("scale") or (1.0, 1.0)
    return [str(write_height_tiff(Path(path), d.astype(np.float32, copy=False), float(scale[-1])))]
