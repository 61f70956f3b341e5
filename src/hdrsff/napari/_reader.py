"""The reader: a focal stack (CSV manifest, folder of frames, OME-TIFF, OME-Zarr) as an image
layer, or an output folder of ``hdrsff reconstruct`` as its result layers.

A folder of frames or a TIFF without z metadata has no z step: 1 µm is assumed (said in a
notification; the Reconstruct widget takes the real one).  Bad input is a one-line napari
notification naming the file and the problem, never a traceback.
"""
from __future__ import annotations

from pathlib import Path

from . import _layers

ASSUMED_Z_STEP = 1.0
"""z step (µm) assumed for a stack whose files do not give one."""


def get_reader(path):
    """napari's ``get_reader`` hook: :func:`read` for one path this plugin opens, else None."""
    if isinstance(path, (list, tuple)):
        if len(path) != 1:
            return None
        path = path[0]
    p = Path(path)
    if p.is_dir() or p.suffix.lower() in (".csv", ".tif", ".tiff"):
        return read
    return None


def read(path) -> list[tuple]:
    """The layers of ``path`` (:func:`layers_of`); an input error becomes a notification and no layer."""
    from napari.utils.notifications import show_error, show_info

    from ..errors import HdrsffError

    p = Path(path[0] if isinstance(path, (list, tuple)) else path)
    try:
        layers, note = layers_of(p)
    except HdrsffError as e:
        show_error(str(e))
        return [(None,)]  # npe2's "read, nothing to show": no other reader tries, no traceback
    if note:
        show_info(note)
    return layers


def layers_of(path: Path) -> tuple[list[tuple], str | None]:
    """``(layers, note)``: an output folder's result layers, or the stack's image layer (with a
    note where its z step or pixel size is assumed)."""
    if _layers.is_output_folder(path):
        return _layers.folder_layers(path), None
    stack, assumed = open_stack(path)
    notes = [f"{path.name}: no z step in the files, {ASSUMED_Z_STEP:g} µm assumed"] if assumed else []
    if not stack.pixel_size_um:
        notes.append(f"{path.name}: no pixel size in the metadata, 1 µm assumed")
    return [_layers.stack_layer(stack)], "; ".join(notes) or None


def open_stack(path: Path, z_step: float | None = None):
    """``(stack, z_step_assumed)``: :func:`hdrsff.io.load_stack` of ``path``, with
    :data:`ASSUMED_Z_STEP` where the files need a z step and none is given."""
    from .. import io as hio
    from ..errors import InputError

    try:
        return hio.load_stack(path, z_step=z_step), False
    except InputError as e:
        if z_step is not None or "--z-step" not in e.problem:  # the readers ask for the step so
            raise
    return hio.load_stack(path, z_step=ASSUMED_Z_STEP), True
