"""The mosaic's OME-Zarr (OME-NGFF 0.5: Zarr v3 with ``ome`` attributes).

``mosaic.ome.zarr`` is a group of three images, ``height`` (µm), ``all_in_focus`` and ``reliability``
(dB), each a multiscale pyramid (levels ``0``, ``1``, ... downsampled 2 x 2 by the mean, NaN-aware,
until the image fits one chunk), float32, chunked, with the pixel size in micrometres in every
level's ``scale`` (and the half-pixel ``translation`` of a 2 x 2 mean) so that viewers place them.
Written to a temporary folder and renamed into place.
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..io.write import replace_folder

__all__ = ["pyramid", "write_ome_zarr", "multiscales", "NGFF_VERSION", "CHUNK"]

NGFF_VERSION = "0.5"
CHUNK = 256


def _half(a: np.ndarray) -> np.ndarray:
    """``a`` downsampled 2 x 2 by the NaN-aware mean (an odd last row/column is dropped)."""
    H, W = (a.shape[0] // 2) * 2, (a.shape[1] // 2) * 2
    b = a[:H, :W].reshape(H // 2, 2, W // 2, 2)
    valid = np.isfinite(b)
    n = valid.sum(axis=(1, 3))
    s = np.where(valid, b, 0).sum(axis=(1, 3), dtype=np.float64)
    return np.where(n > 0, s / np.maximum(n, 1), np.nan).astype(np.float32)


def pyramid(a: np.ndarray, chunk: int = CHUNK) -> list[np.ndarray]:
    """The levels of ``a``: itself, then halved (:func:`_half`) while larger than ``chunk`` and at
    least 2 x 2."""
    levels = [np.asarray(a, np.float32)]
    while max(levels[-1].shape) > chunk and min(levels[-1].shape) >= 4:
        levels.append(_half(levels[-1]))
    return levels


def multiscales(name: str, n_levels: int, pixel_um: float) -> dict:
    """The NGFF 0.5 ``multiscales`` entry of a 2-D (y, x) image in micrometres."""
    datasets = []
    for k in range(n_levels):
        s = float(pixel_um) * 2 ** k
        t = float(pixel_um) * (2 ** k - 1) / 2
        datasets.append({"path": str(k), "coordinateTransformations": [
            {"type": "scale", "scale": [s, s]}, {"type": "translation", "translation": [t, t]}]})
    return {"name": name, "axes": [{"name": "y", "type": "space", "unit": "micrometer"},
                                   {"name": "x", "type": "space", "unit": "micrometer"}],
            "datasets": datasets}


def write_ome_zarr(path, images: dict, pixel_um: float, *, chunk: int = CHUNK, attrs: dict | None = None) -> Path:
    """Write ``images`` (name -> (H, W) float array) as one OME-Zarr group at ``path`` (replacing
    it); ``attrs``: extra attributes of the root group (under ``hdrsff``)."""
    import zarr

    path = Path(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        root.attrs["ome"] = {"version": NGFF_VERSION}
        root.attrs["hdrsff"] = dict(attrs or {}, images=list(images))
        for name, img in images.items():
            g = root.create_group(name)
            levels = pyramid(img, chunk)
            for k, lev in enumerate(levels):
                arr = g.create_array(str(k), shape=lev.shape, chunks=(min(chunk, lev.shape[0]), min(chunk, lev.shape[1])),
                                     dtype="float32", fill_value=float("nan"), dimension_names=["y", "x"])
                arr[:] = lev
            g.attrs["ome"] = {"version": NGFF_VERSION, "multiscales": [multiscales(name, len(levels), pixel_um)]}
        replace_folder(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path
