"""One field larger than memory: reconstructed as overlapping XY blocks with ``dask.array.map_overlap``.

Each block task reads its window (the block and a margin) of every frame of the stack (from a
memory map where the stack is an uncompressed multi-page TIFF, else decoding each frame), and
reconstructs it with the streaming reconstruction (:func:`hdrsff.stream.reconstruct_stream`, which
keeps one slice at a time) given the response calibrated once on the whole field; ``map_overlap``
then trims the margins.  Every step of that reconstruction whose support is bounded (the merge and
the log luminance per pixel, the focus operator and its window, the per-pixel peak fit and
reliability) then gives on a block's interior exactly what it gives on the whole field, when the
margin is at least the largest window plus the alignment margin (:func:`margin_px`).  What is not
local is left out of this path: the registration of the slices (``align`` off: a field this size is
on a stage that does not move it), the segmentation, and the refill of unreliable pixels (a
multi-scale pull-push over the whole map, ``threshold_db`` :data:`NO_FILL_DB` here, to be run on the assembled
map).  The options are those of the ``--fast`` preset, whose tone mapping is per pixel.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["TILED_DTYPE", "tiled_options", "margin_px", "reconstruct_block", "reconstruct_tiled",
           "reconstruct_untiled"]

NO_FILL_DB = -1e9
"""The reliability threshold of the tiled path: every pixel counts as measured (none refilled)."""

TILED_DTYPE = np.dtype([("depth", "f4"), ("reliability", "f4"), ("all_in_focus", "f4")])
"""One pixel of a block's result: depth (µm), reliability (dB), grey all-in-focus."""


def tiled_options(options=None, response=None):
    """The options of the tiled path: the ``--fast`` preset (per-pixel tone mapping), no refill, the
    given response."""
    from ..options import ReconstructOptions

    return ReconstructOptions.of(options).fast_preset().replace(threshold_db=NO_FILL_DB, response=response,
                                                                keep_radiance=False)


def margin_px(options, align_margin_px: int = 0) -> int:
    """The overlap of the blocks: the focus window, plus the operator's own 3 x 3 support, plus
    ``align_margin_px`` (the largest registration shift, when slices are aligned)."""
    return int(options.window) + 2 + int(align_margin_px)


def _page_offsets(stack):
    """The byte offset of every page of a multi-page TIFF stack stored uncompressed and contiguous
    (as ``tifffile.memmap`` writes), so that a block reads its window of a frame through a memory
    map of that page alone; None for any other stack."""
    if stack.kind != "tiff" or stack.channels != 1 or np.dtype(stack.dtype).itemsize != 1:
        return None
    try:
        import tifffile

        with tifffile.TiffFile(stack.source) as tf:
            offsets = []
            for page in tf.pages:
                if page.compression != 1 or page.shape != (stack.height, stack.width) or page.dtype != stack.dtype:
                    return None
                if not page.is_contiguous:
                    return None
                offsets.append(int(page.dataoffsets[0]))
    except (ValueError, OSError, TypeError, AttributeError):
        return None
    return offsets


def _window(path, offset: int, shape, dtype, ys: slice, xs: slice) -> np.ndarray:
    """One frame's window read through a memory map of its page, unmapped at once (mapped pages
    count in the worker's resident memory, which Dask's memory limit watches)."""
    mm = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape)
    try:
        return np.array(mm[ys, xs])
    finally:
        del mm


def _block_slices(stack, ys: slice, xs: slice):
    """The stream input of one window of every frame of ``stack``."""
    from ..stream import _Arrived

    offsets = _page_offsets(stack)
    if offsets is not None:
        shape = (stack.height, stack.width)
        for sl in stack.slices:
            yield _Arrived(sl.z_um, [_window(stack.source, offsets[f.page], shape, stack.dtype, ys, xs)
                                     for f in sl.frames], [f.exposure_s for f in sl.frames], list(sl.frames))
        return
    for k, arrays in stack.iter_slices():
        sl = stack.slices[k]
        yield _Arrived(sl.z_um, [np.ascontiguousarray(a[ys, xs]) for a in arrays],
                       [f.exposure_s for f in sl.frames], list(sl.frames))


def reconstruct_block(yy: np.ndarray, xx: np.ndarray, source=None, options=None, log_white=None) -> np.ndarray:
    """The :data:`TILED_DTYPE` result of the window of ``source`` whose pixel rows and columns are
    ``yy`` and ``xx`` (a block of the coordinate grids, margins included); ``log_white``: the
    field's white (:func:`_field_constants`)."""
    from ..io import load_stack, to_gray
    from ..stream import reconstruct_stream

    ys = slice(int(yy.min()), int(yy.max()) + 1)
    xs = slice(int(xx.min()), int(xx.max()) + 1)
    with load_stack(source) as stack:
        rec = reconstruct_stream(_block_slices(stack, ys, xs), options, source=source, log_white=log_white)
    out = np.empty(yy.shape, TILED_DTYPE)
    out["depth"] = rec.depth
    out["reliability"] = rec.reliability
    aif = rec.all_in_focus
    out["all_in_focus"] = to_gray(aif) if aif.ndim == 3 else aif
    return out


def reconstruct_tiled(source, options=None, *, block: int = 512, response=None, client=None):
    """Reconstruct the stack ``source`` (a path) block by block (:func:`reconstruct_block` through
    ``map_overlap``, margin :func:`margin_px`, no padding at the field's edges), on ``client``'s
    cluster (None: dask's local threads).  ``response``: the curve (default calibrated here, once,
    from the whole field's calibration slices).  Returns ``(depth, reliability, all_in_focus)``."""
    import dask.array as da

    H, W, response, white = _field_constants(source, options, response)
    opts = tiled_options(options, response)
    m = margin_px(opts)
    yy, xx = da.meshgrid(da.arange(H, chunks=block, dtype=np.int32), da.arange(W, chunks=block, dtype=np.int32),
                         indexing="ij")
    res = da.map_overlap(reconstruct_block, yy, xx, depth=m, boundary="none", trim=True, dtype=TILED_DTYPE,
                         source=str(source), options=opts, log_white=white)
    arr = client.compute(res).result() if client is not None else res.compute()
    return arr["depth"], arr["reliability"], arr["all_in_focus"]


def _field_constants(source, options, response):
    """What every block must share, from the whole field: its size, the camera response (given, or
    calibrated once) and the fast preset's white (:class:`hdrsff.tonemap.local.StreamingLog` on the
    first slice's merged radiance, as the in-memory run sets it; None for single frames)."""
    from ..io import load_stack
    from ..merge import merge_bracket
    from ..response import Response
    from ..tonemap.local import StreamingLog

    with load_stack(source) as stack:
        hdr8 = stack.is_hdr and np.dtype(stack.dtype).itemsize == 1
        if isinstance(response, (str, Path)):
            response = Response.from_csv(response)
        if response is None and hdr8:
            response = _field_response(stack, options)
        white = None
        if stack.is_hdr:
            first = stack.slices[0]
            rad = merge_bracket(np.stack(stack.read_slice(0)), [f.exposure_s for f in first.frames],
                                response if hdr8 else None).radiance
            tm = StreamingLog()
            tm.push(rad)
            white = tm.white
        return stack.height, stack.width, response, white


def _field_response(stack, options):
    """The camera response from the whole field's calibration slices (as the batch calibrates)."""
    from ..response import calibrate
    from ..stages import calibration_slices

    idx = calibration_slices(stack.n_slices)
    method = "debevec" if options is None else options.response_method
    return calibrate([np.stack(stack.read_slice(k)) for k in idx],
                     [[f.exposure_s for f in stack.slices[k].frames] for k in idx], method=method)


def reconstruct_untiled(source, options=None, *, response=None):
    """The same reconstruction on the whole field at once, in memory: what the tiled path must equal."""
    H, W, response, white = _field_constants(source, options, response)
    yy, xx = np.meshgrid(np.arange(H, dtype=np.int32), np.arange(W, dtype=np.int32), indexing="ij")
    arr = reconstruct_block(yy, xx, str(source), tiled_options(options, response), log_white=white)
    return arr["depth"], arr["reliability"], arr["all_in_focus"]
