"""The one entry point of input, :func:`load_stack`: it picks the reader for what the user named --
a CSV manifest, a folder of images (or its ``manifest.csv``), an OME-Zarr folder, a multi-page TIFF.
"""
from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from .common import MIN_SLICES
from .folder import read_folder
from .images import _TIFF_SUFFIXES
from .manifest import read_manifest
from .stack import Stack
from .tiff import read_tiff_stack
from .zarr import is_zarr, read_zarr_stack


def load_stack(path, *, z_step=None, z_start: float = 0.0, bracket: int | None = 1, pattern: str | None = None,
               min_slices: int = MIN_SLICES) -> Stack:
    """Open the stack the user named: a CSV manifest, a folder of images, or a multi-page TIFF.

    Parameters
    ----------
    path : str or Path
        ``*.csv`` -> :func:`read_manifest`; a folder -> its ``manifest.csv`` if it has one, else
        :func:`read_zarr_stack` if it is an OME-Zarr (:func:`is_zarr`), else :func:`read_folder`;
        ``*.tif`` / ``*.tiff`` -> :func:`read_tiff_stack`.
    z_step : float, optional
        Stage step between slices in micrometres, for a folder (required) or a TIFF (required
        unless its OME / ImageJ metadata gives the z spacing).  Giving it for a manifest, which
        has its own z positions, is an error rather than silently ignored.
    z_start : float
        z of the first slice in micrometres when z comes from a step.
    bracket, pattern :
        Folder options, see :func:`read_folder`.
    min_slices : int
        Fewest slices (distinct z) accepted: :data:`MIN_SLICES` for shape from focus; 1 where only
        the exposure brackets are used (``hdrsff calibrate``).

    Raises
    ------
    InputError
        For anything wrong with the input, with a one-line message naming the file (and row).
    """
    p = Path(path)
    folder_only = bracket not in (1, None) or pattern is not None
    if not p.exists():
        raise InputError(p, "no such file or folder")
    if p.is_dir():
        manifest = p / "manifest.csv"
        if not manifest.is_file() and is_zarr(p):
            if folder_only:
                raise InputError(p, "bracket and pattern apply only to a folder of images, not to an OME-Zarr")
            return read_zarr_stack(p, z_step, z_start, min_slices=min_slices)
        if manifest.is_file():
            _no_step_for_manifest(manifest, z_step, z_start)
            if folder_only:
                raise InputError(manifest, "the folder has a manifest.csv: bracket and pattern apply only to "
                                           "folders of images without one")
            return read_manifest(manifest, min_slices=min_slices)
        return read_folder(p, z_step, z_start, bracket=bracket, pattern=pattern, min_slices=min_slices)
    if folder_only:
        raise InputError(p, "bracket and pattern apply only to a folder of images")
    suffix = p.suffix.lower()
    if suffix == ".csv":
        _no_step_for_manifest(p, z_step, z_start)
        return read_manifest(p, min_slices=min_slices)
    if suffix in _TIFF_SUFFIXES:
        return read_tiff_stack(p, z_step, z_start, min_slices=min_slices)
    raise InputError(p, "not a stack: give a CSV manifest (.csv), a folder of images, or a multi-page TIFF (.tif)")


def _no_step_for_manifest(path, z_step, z_start):
    if z_step is not None or z_start != 0.0:
        raise InputError(path, "a manifest gives the z of every image itself: drop the z step / z start options")
