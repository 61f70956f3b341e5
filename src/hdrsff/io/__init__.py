"""Stack input and result output.

Input: a focal stack (optionally exposure-bracketed) from one of

* a **CSV manifest** (``file,z_um,exposure_s``; ``formats.md`` "Stack manifest"): :func:`read_manifest`
  (:mod:`hdrsff.io.manifest`);
* a **folder of images**, sorted by name (natural order), one image per slice, z from a step:
  :func:`read_folder` (:mod:`hdrsff.io.folder`);
* a **multi-page TIFF / OME-TIFF / ImageJ hyperstack** (pages along z, exposures as channels):
  :func:`read_tiff_stack` (:mod:`hdrsff.io.tiff`);
* an **OME-Zarr** image (z the focal axis, channels the exposures): :func:`read_zarr_stack`
  (:mod:`hdrsff.io.zarr`);

all dispatched by :func:`load_stack` (:mod:`hdrsff.io.load`).  Building a :class:`Stack`
(:mod:`hdrsff.io.stack`) only reads image *headers* (size, channels, bit depth, EXIF exposure time;
:mod:`hdrsff.io.images`) so a stack of many frames is validated quickly; pixels are decoded lazily
by :meth:`Stack.read` and :meth:`Stack.iter_slices` (a thread pool a few slices ahead, never the
whole stack at once).

Output (:mod:`hdrsff.io.write`): :func:`write_tiff`, :func:`write_png`, :func:`write_json` write
through :func:`atomic_path` -- a temporary file in the destination folder, renamed onto the
destination only once it is complete, so a failed run never leaves a half-written file nor
destroys an earlier result.

Every problem with the user's input raises :class:`hdrsff.errors.InputError`, whose message is
one line ``"<file>, row N: <problem>"`` (``row`` is the line number in the manifest, the header
being line 1).  Problems writing outputs raise :class:`hdrsff.errors.HdrsffError`.

Pixel conventions: arrays are ``(H, W)`` for grey and ``(H, W, 3)`` in **RGB** order for colour,
in the file's native dtype (uint8, uint16, or float32 for float TIFF).  An alpha channel is
dropped.  z and heights are micrometres, exposure times seconds.

Modules, each importing only those before it in this list:

* ``common`` -- slice rules (:data:`MIN_SLICES`, z and exposure tolerances) and message helpers;
* ``images`` -- image headers, decoding (:func:`read_image`), :func:`to_gray` / :func:`to_float`;
* ``write`` -- :func:`atomic_path` and the TIFF, PNG and JSON writers;
* ``ome`` -- OME-XML metadata (z step, pixel size, exposure times, z positions) and length units;
* ``planes`` -- the open multi-page TIFF or OME-Zarr image whose planes a stack's frames are;
* ``stack`` -- :class:`Frame`, :class:`Slice`, :class:`Stack` and the slice grouping of the readers;
* ``manifest``, ``folder``, ``tiff``, ``zarr`` -- one reader per input format;
* ``load`` -- :func:`load_stack`.
"""
from __future__ import annotations

from .common import MIN_SLICES
from .folder import _natural_key, bracket_cycle, read_folder  # noqa: F401  (used as hdrsff.io.X)
from .images import IMAGE_SUFFIXES, LUMA_WEIGHTS, _image_header, read_image, to_float, to_gray  # noqa: F401
from .load import load_stack
from .manifest import read_manifest
from .stack import Frame, Slice, Stack
from .tiff import read_tiff_stack
from .write import atomic_path, write_json, write_png, write_tiff, write_tiff_stack
from .zarr import is_zarr, read_zarr_stack

__all__ = [
    "Frame",
    "Slice",
    "Stack",
    "load_stack",
    "read_manifest",
    "read_folder",
    "read_tiff_stack",
    "read_image",
    "read_zarr_stack",
    "is_zarr",
    "to_gray",
    "to_float",
    "atomic_path",
    "write_tiff",
    "write_png",
    "write_json",
    "IMAGE_SUFFIXES",
    "write_tiff_stack",
    "LUMA_WEIGHTS",
    "MIN_SLICES",
]
