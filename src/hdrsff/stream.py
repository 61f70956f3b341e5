"""Streaming reconstruction: every slice processed once, as it arrives.

:func:`reconstruct_stream` runs its stages through :func:`hdrsff.runner.run` with every per-slice
stage on threads of its own, over an iterator of slices (:func:`follow` watching an acquisition
that is still being written, ``hdrsff reconstruct --follow``; :func:`stack_slices` over a complete
stack, ``--stream``).  What is kept between slices does not grow with their number: the running
state of the per-pixel focus maximum (:class:`StreamingDepth`), three display images for the
all-in-focus image, the few slices the tone mapper's look-ahead holds, and the previous slice's
radiance for the registration.  Each stage against its batch counterpart (:mod:`hdrsff.stages`):

==================  =======================================  =============================================
stage               stream                                   batch
==================  =======================================  =============================================
calibrate, merge    the response from the first bracket      from up to 6 brackets spread over z
register            slice to slice, maps composed            every slice to the reference, and a
                                                             stack-wide magnification fit
tone-map            FS-LTMO statistics from a first look at  the whole stack's statistics
                    the first 5 slices (the look-ahead's),
                    refined; a short look-ahead along z
focus               the same per-slice measure and edge-aware aggregation
depth               the running state: the batch's peak fit  the whole focus curve: also the end and
                    on 5 samples each side of the maximum,   floor gates and the halo re-pick
                    reliability over +-3 slices, the halo
                    gate, the same fill
segment             none (the whole frame) unless            the specimen mask
                    ``stream_depth="batch"``
==================  =======================================  =============================================

``stream_depth="fast"`` keeps one sample on each side of the maximum (the three-point fit, the
peak-to-mean reliability); ``stream_depth="batch"`` keeps the focus maps and runs the batch
estimator and segmentation on them.  The outputs are on the reference (middle) slice's grid as
formats.md requires.  ``benchmarks/bench_hdr.py`` measures both against each other.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np

from . import io as hio
from ._threads import pmap
from .errors import HdrsffError, InputError
from .focus.running import RELIABILITY_HALF, AdaptiveFit, StreamingDepth  # noqa: F401  (re-exported)
from .options import ALIGN_STILL_PX, STREAM_DEPTHS  # noqa: F401  (STREAM_DEPTHS re-exported)
from .runner import Stage

__all__ = ["StreamingDepth", "reconstruct_stream", "reconstruct_stack", "follow", "stack_slices"]


@dataclass
class _Arrived:
    z_um: float
    frames: list  # arrays, shortest exposure first
    exposures_s: list
    sources: list  # hio.Frame per image


def stack_slices(stack: "hio.Stack") -> Iterator[_Arrived]:
    """The slices of a complete stack, decoded a few ahead in worker threads, as the stream input."""
    for k, arrays in stack.iter_slices():
        sl = stack.slices[k]
        yield _Arrived(sl.z_um, arrays, [f.exposure_s for f in sl.frames], list(sl.frames))


def reconstruct_stack(source, options: "ReconstructOptions | None" = None, *, progress=None, **overrides):
    """:func:`reconstruct_stream` over a complete stack: ``source`` as :func:`hdrsff.reconstruct` takes it
    (a path, read with the options' ``z_step``, ``pattern`` and ``bracket``, or a :class:`hdrsff.io.Stack`),
    its slices decoded a few ahead (:func:`stack_slices`); the result keeps the input's pixel size."""
    from .options import ReconstructOptions
    from .stages import open_stack

    opts = ReconstructOptions.of(options, **overrides).checked_stream()
    stack = open_stack(source, opts)
    rec = reconstruct_stream(stack_slices(stack), opts, progress=progress,
                             source=stack.source if isinstance(source, hio.Stack) else source)
    rec.stack.pixel_size_um, rec.stack.pixel_size_from = stack.pixel_size_um, stack.pixel_size_from
    return rec


def follow(source, *, z_step: float | None = None, bracket: int = 1, pattern: str | None = None,
           slices: int | None = None, timeout_s: float = 10.0, poll_s: float = 0.02) -> Iterator[_Arrived]:
    """Watch an acquisition that is still being written and yield each slice once it is complete.

    ``source`` is a CSV manifest (formats.md) that grows by rows, or a folder of images (natural
    name order, ``bracket`` consecutive images per z, exposures from EXIF, ``z_step`` apart).  A
    slice is complete when its frames exist, their size has not changed over one poll, and (for a
    manifest) a row of a later z has appeared -- or, for the last slice, when it is slice number
    ``slices`` and has as many frames as the first slice, or nothing new has appeared for
    ``timeout_s`` seconds.  Raises
    :class:`hdrsff.errors.HdrsffError` (one line) for a malformed row or an unreadable image.
    """
    src = Path(source)
    if hio.is_zarr(src):
        raise HdrsffError(f"{src}: an OME-Zarr is not followed as it is written; read it with --stream")
    seen = 0  # slices yielded
    idle_since = time.monotonic()
    sizes: dict[Path, int] = {}
    first_count = 0  # frames of the first slice

    def stable(paths) -> bool:
        ok = True
        for p in paths:
            try:
                s = p.stat().st_size
            except OSError:
                return False
            if s == 0 or sizes.get(p) != s:
                ok = False
            sizes[p] = s
        return ok

    while True:
        groups = _follow_groups(src, z_step=z_step, bracket=bracket, pattern=pattern)
        done_all = slices is not None and seen >= slices
        if done_all:
            return
        progressed = False
        while seen < len(groups):
            z, frames, last_known = groups[seen]
            # the last slice has no later row to mark it complete: it needs as many frames as the first
            # slice (an acquisition program may append each frame's row as soon as the frame is written)
            need = max(bracket, first_count or 1)
            final = not last_known or (slices is not None and seen == slices - 1 and len(frames) >= need)
            idle = time.monotonic() - idle_since > timeout_s
            if not (final or idle) or not stable([f.source for f in frames]):
                break
            try:
                arrays = pmap(hio.read_image, [f.source for f in frames], 2)  # the bracket decoded two at a time
            except InputError:
                # a file whose writer paused for longer than a poll is not complete yet: retried at the
                # next polls; the error only once nothing has changed for timeout_s
                if time.monotonic() - idle_since > timeout_s:
                    raise
                break
            order = np.argsort([f.exposure_s if f.exposure_s is not None else 0 for f in frames], kind="stable")
            frames = [frames[i] for i in order]
            arrays = [arrays[i] for i in order]
            yield _Arrived(z, arrays, [f.exposure_s for f in frames], frames)
            if seen == 0:
                first_count = len(frames)
            seen += 1
            progressed = True
            idle_since = time.monotonic()
            if slices is not None and seen >= slices:
                return
        if not progressed and time.monotonic() - idle_since > timeout_s:
            if seen == 0:
                raise HdrsffError(f"{src}: no complete slice appeared within {timeout_s:g} s (--follow)")
            return
        time.sleep(poll_s)


def _follow_groups(src: Path, *, z_step, bracket, pattern):
    """``[(z, [Frame], more_may_come)]`` of what the source holds now, in acquisition order."""
    if src.suffix.lower() == ".csv":
        if not src.is_file():
            return []
        text = src.read_text(encoding="utf-8", errors="replace")
        lines = text.splitlines()
        if not text.endswith("\n") and lines:
            lines = lines[:-1]  # a row still being written
        if len(lines) < 2:
            return []
        import csv
        import io as _io

        rows = list(csv.reader(_io.StringIO("\n".join(lines))))
        head = [h.strip().lower() for h in rows[0]]
        for col in ("file", "z_um"):
            if col not in head:
                raise HdrsffError(f"{src}: manifest header must have a '{col}' column (formats.md)")
        fi, zi = head.index("file"), head.index("z_um")
        ei = head.index("exposure_s") if "exposure_s" in head else None
        groups: list = []
        for n, row in enumerate(rows[1:], start=2):
            if not row or all(not c.strip() for c in row):
                continue
            try:
                z = float(row[zi])
                e = float(row[ei]) if ei is not None and row[ei].strip() else None
            except (ValueError, IndexError):
                raise HdrsffError(f"{src}, row {n}: z_um / exposure_s is not a number") from None
            fr = hio.Frame(src.parent / row[fi].strip(), None, n, z, e)
            if groups and groups[-1][0] == z:
                groups[-1][1].append(fr)
            else:
                groups.append((z, [fr]))
        return [(z, fr, i == len(groups) - 1) for i, (z, fr) in enumerate(groups)]
    if not src.is_dir():
        raise HdrsffError(f"{src}: --follow needs a manifest (.csv) or a folder")
    if z_step is None:
        raise HdrsffError(f"{src}: a folder needs --z-step (micrometres between slices)")
    import fnmatch

    names = sorted((p for p in src.iterdir() if p.is_file() and not p.name.startswith(".")
                    and p.suffix.lower() in hio.IMAGE_SUFFIXES and (pattern is None or fnmatch.fnmatch(p.name, pattern))),
                   key=lambda p: hio._natural_key(p.name))
    groups = []
    for i in range(0, len(names), bracket):
        chunk = names[i:i + bracket]
        z = (i // bracket) * float(z_step)
        frames = []
        for p in chunk:
            e = None
            if bracket > 1:
                try:
                    e = hio._image_header(p, want_exposure=True).exposure_s
                except Exception:  # noqa: BLE001 - a file still being written; retried at the next poll
                    e = None
            frames.append(hio.Frame(p, None, None, z, e))
        complete = len(chunk) == bracket
        groups.append((z, frames, not complete or i + bracket >= len(names)))
    return [g for g in groups if len(g[1]) == bracket or g[2]]


def reconstruct_stream(slices: Iterable, options: "ReconstructOptions | None" = None, *, progress=None, source=None,
                       log_white: float | None = None, **overrides):
    """Depth, reliability and the all-in-focus image from slices that arrive one at a time.

    Parameters
    ----------
    slices : iterable of ``_Arrived`` (:func:`follow`, :func:`stack_slices`)
        In increasing or decreasing z; each with its frames (one, or an exposure bracket).
    options : hdrsff.options.ReconstructOptions, optional
        The options (default: the defaults); ``overrides`` replace any of its fields by name, and
        ``depth=`` is ``stream_depth``.  Read here: ``focus`` (a per-pixel measure of
        :data:`hdrsff.focus.aggregate.POINT_OPERATORS`, or any operator but the stack ones, then
        evaluated with its own 3 x 3 support), ``window``, ``aggregation`` (``"edge"``: the
        edge-aware aggregation, :func:`hdrsff.focus.aggregate.aggregate_slice`; ``"box"``: the
        operator as defined), ``interpolation``, ``median``, ``threshold_db`` (Pertuz's reliability,
        default ``estimate_depth``'s adaptive threshold; with ``stream_depth="fast"`` the
        peak-to-mean ratio, default :data:`_PEAK_RATIO_DB`), ``segment`` (``stream_depth="batch"``
        only), ``response`` (a :class:`hdrsff.response.Response`; default calibrated on the first
        slice's bracket by ``response_method``), ``align`` / ``align_model`` (every slice
        registered to the previous one, and the maps composed) and ``stream_depth``:

        * ``"running"`` (default): the per-pixel running state, memory independent of the number
          of slices; the peak fitted as the batch estimator fits it, on the ``AUTO_HMAX``
          neighbours kept on each side of every pixel's maximum, with Pertuz's reliability from
          that fit, its adaptive threshold and the batch's fill
          (:meth:`StreamingDepth.result_adaptive`; needs equally spaced slices, else as
          ``"fast"``; ``interpolation="parabola"`` too).
        * ``"fast"``: the running state with one neighbour on each side, the three-point fit and
          the peak-to-mean reliability (:meth:`StreamingDepth.result`): less work per slice and
          ~0.5 s less after the last one at 1024 x 768, less accurate.
        * ``"batch"``: every slice's focus map and focus image are kept (two float32 stacks) and,
          once the last slice is in, the batch estimator :func:`hdrsff.focus.depth.estimate_depth`
          runs on them with the pipeline's settings (adaptive peak fit, Pertuz's reliability, the
          end, bimodality, floor and halo gates, the halo re-pick, the fill) and the specimen is
          segmented (:func:`hdrsff.segment.segment_specimen`, beside it): close to the batch
          defaults' accuracy from the streamed slices, for memory that grows with the number of
          slices and ~1 s more after the last one on two cores.  FS-LTMO then keeps its first
          look's statistics (one mapping for the stack: the halo test compares window means
          across z).  The all-in-focus image is still blended at the running peak.
    progress : callable(stage, done, total), optional
    source : path, optional
        What the slices came from (for ``summary.json``).
    log_white : float, optional
        The fast preset's white luminance (:class:`hdrsff.tonemap.local.StreamingLog`), instead of
        the first slice's: the blocks of one field (:mod:`hdrsff.mosaic.tiled`) share the field's.

    Returns
    -------
    hdrsff.pipeline.Reconstruction (``result`` holds the streaming estimates; ``alignment``
    the composed maps onto the reference grid).

    Notes
    -----
    A pixel is reliable when its peak-to-mean ratio reaches ``_PEAK_RATIO_DB`` and (three slices
    or more) the halo test of the batch depth estimation does not mark it
    (:class:`hdrsff.focus.gates.HaloState`, folded as the slices arrive, its window statistics
    registered like the focus maps); unreliable pixels are refilled as in the batch.  The batch's
    re-pick of halo peaks (:func:`hdrsff.focus.gates.halo_repick`) is not done: it needs the whole
    focus curve and the window means of every slice, which the running state does not keep.
    """
    from .options import ReconstructOptions
    from .runner import Work, run

    if "depth" in overrides:
        overrides["stream_depth"] = overrides.pop("depth")
    opts = ReconstructOptions.of(options, **overrides).checked_stream()
    work = Work(opts, progress)
    work.source = source
    work.log_white = log_white
    _stream_state(work)
    run([
        Arrive(),        # each slice numbered as it arrives (the reading pulled on a thread of its own)
        MergeSlice(),    # its bracket -> radiance (the response calibrated on the first bracket)
        ChainRegister(),  # registered to the slice before it (a still stack stays unresampled)
        ToneMapSlice(),  # the streaming FS-LTMO: display and focus images, a short look-ahead
        FocusMap(),      # its focus map and halo statistics, onto the first slice's grid
        FoldDepth(),     # folded into the running depth state and the all-in-focus images
        StreamDepth(),   # after the last slice: the peak fit, reliability, gates and fill
        OntoReference(),  # onto the reference (middle) slice's grid
    ], work, slices, threaded=True)
    return _stream_reconstruction(work)


class Arrive(Stage):
    """Numbers each slice as it arrives; on a thread of its own, it pulls the reading (or the
    following of a folder) ahead of the merge."""

    name = "read"

    def __init__(self):
        self.n = 0

    def push(self, work, item):
        k, self.n = self.n, self.n + 1
        return [(k, item)]


class MergeSlice(Stage):
    """One slice's bracket merged into radiance (:func:`hdrsff.merge.merge_bracket`), two slices at
    once; the response is calibrated on the first slice's bracket unless given (16-bit input is
    linear).  A slice of one frame passes as its colour and grey images (plain SFF).  Checks that
    every frame has the first one's size and type.  Leaves ``geom`` (the first frame's shape,
    dtype, channels) and ``response``."""

    name = "merge"
    threads = 2

    def __init__(self):
        import threading

        self.calibrated = threading.Event()

    def push(self, work, item):
        from .merge import merge_bracket
        from .response import Response, calibrate

        k, sl = item
        frames = sl.frames
        if k == 0:
            first = np.asarray(frames[0])
            work.geom = dict(shape=first.shape[:2], dtype=first.dtype, channels=1 if first.ndim == 2 else first.shape[2],
                             linear16=np.dtype(first.dtype).itemsize > 1)
            r = work.options.response
            work.response = Response.from_csv(r) if isinstance(r, (str, Path)) else r
        else:
            self.calibrated.wait()
        geom = work.geom
        try:
            for a in frames:
                a = np.asarray(a)
                if a.shape[:2] != tuple(geom["shape"]) or a.dtype != geom["dtype"] or \
                        (1 if a.ndim == 2 else a.shape[2]) != geom["channels"]:
                    raise HdrsffError(f"{sl.sources[0].source}: frame size/type differs from the first slice's")
            with work.timer("merge"):
                if len(frames) > 1:
                    if any(e is None for e in sl.exposures_s):
                        raise HdrsffError(f"{sl.sources[0].source}: no exposure time for an image of the "
                                          f"bracket at z={sl.z_um:g} um")
                    br = np.stack(frames)
                    if k == 0 and work.response is None and not geom["linear16"]:
                        try:
                            work.response = calibrate([br], [sl.exposures_s], work.options.response_method)
                        except ValueError as e:
                            raise HdrsffError(f"{sl.sources[0].source}: camera response calibration "
                                              f"failed: {e}") from None
                    self.calibrated.set()
                    if work.response is None and not geom["linear16"]:
                        raise HdrsffError(f"{sl.sources[0].source}: an exposure bracket after single frames")
                    rad = merge_bracket(br, sl.exposures_s, None if geom["linear16"] else work.response).radiance
                    return [(k, sl, rad, None)]
                self.calibrated.set()
                # one frame per slice (plain SFF): no merge, no tone mapping
                return [(k, sl, None, (hio.to_float(frames[0]), hio.to_gray(frames[0])))]
        finally:
            self.calibrated.set()


class ChainRegister(Stage):
    """Each slice registered to the one before it (:class:`hdrsff.align.PairRegistrar` on the
    radiance, or on the grey images made linear, at :data:`STREAM_REGISTRATION_SIZE` px), the maps
    composed into slice 0's grid -> slice k; a still stack is not resampled (the chain is used from
    the slice it is found moving at).  Leaves ``registrar``."""

    name = "register"

    def __init__(self):
        self.prev_map = np.eye(2, 3)  # slice-0 grid -> the last slice, as used
        self.raw_map = np.eye(2, 3)  # the same as registered
        self.registrar = None

    def push(self, work, item):
        o = work.options
        if not o.align:  # nothing to register (and the alignment package not imported)
            k, sl, rad, plain = item
            return [(k, sl, rad, plain, self.prev_map.copy(), None)]
        from .align import PairRegistrar

        if self.registrar is None:
            # registration at <= 256 px: 3-4x cheaper than the batch's 512 px for the same depth
            # (drifting screw, 512 x 384, drift 10 px + 0.25 %/slice: depth RMSE 0.358 vs 0.366 z-steps
            # over the covered pixels, largest corner error 0.90 vs 0.79 px -- the chain has no
            # stack-wide magnification fit either way)
            work.registrar = self.registrar = PairRegistrar(model=o.align_model, max_size=STREAM_REGISTRATION_SIZE,
                                                            still_px=ALIGN_STILL_PX)
        k, sl, rad, plain = item
        with work.timer("register"):
            lin = rad if rad is not None else np.power(plain[1], np.float32(2.2))
            m, info = self.registrar.push(lin) if o.align else (None, None)
            if m is not None:
                self.raw_map = (np.vstack([m, [0, 0, 1]]) @ np.vstack([self.raw_map, [0, 0, 1]]))[:2]
                self.prev_map = self.raw_map if self.registrar.moving else np.eye(2, 3)
                info = {"slice": k, "neighbour": k - 1,
                        **{a: b for a, b in info.items() if a in ("method", "cc", "note")}}
        return [(k, sl, rad, plain, self.prev_map.copy(), info)]


class ToneMapSlice(Stage):
    """The streaming FS-LTMO (:class:`hdrsff.tonemap.local.StreamingLocal`): the stack statistics
    from a first look at the first slices that the z look-ahead holds back anyway (5), refined as
    slices arrive (not with ``stream_depth="batch"``), the base smoothed along z over the
    look-ahead; it gives each slice's display and log-encoded focus images (the fast preset:
    the log of the luminance, :class:`hdrsff.tonemap.local.StreamingLog`).  Single frames pass
    untouched."""

    name = "tonemap"

    def __init__(self):
        self.tm = None
        self.meta: dict = {}
        self.early: list = []  # the first slices' radiance, held until the first look is complete

    def _start(self, work):
        from .tonemap.local import StreamingLocal, StreamingLog

        if work.options.fast:  # the fast preset: the log of the luminance
            self.tm = StreamingLog()
            self.tm.white = getattr(work, "log_white", None)
            return
        # the first look: the slices that the z-smoothing's look-ahead holds back anyway before the
        # first slice comes out (its `delay`, 4 slices), so the statistics see 5 slices at no latency.
        # stream_depth="batch": one mapping for the whole stack (the first look's statistics, not
        # refined as slices arrive): the batch estimator's halo test compares the focus images'
        # window means across z, which a mapping that changes from slice to slice shifts (screw,
        # 70 frames: depth RMSE 1.953 refined -> 1.758 z-steps; the running state's 2.881 -> 2.874)
        self.tm = StreamingLocal(self.early, focus=True, refine=work.options.stream_depth != "batch")

    def push(self, work, item):
        from .tonemap.local import DEFAULTS, z_taps

        k, sl, rad, plain, m_k, info = item
        self.meta[k] = (sl, m_k, info)
        if plain is not None:
            return [(k, *self.meta.pop(k), *plain)]
        with work.timer("tonemap"):
            if self.tm is None:
                self.early.append(rad)
                if not work.options.fast and len(self.early) <= z_taps(DEFAULTS["sigma_z"], DEFAULTS["truncate"]):
                    return []
                self._start(work)
                out = [o for r in self.early for o in self.tm.push(r)]
                self.early = []
            else:
                out = self.tm.push(rad)
        return [(j, *self.meta.pop(j), v, g) for j, v, g in out]

    def finish(self, work):
        if self.tm is None and self.early:  # fewer slices than the first look wants
            self._start(work)
            out = [o for r in self.early for o in self.tm.push(r)]
            self.early = []
        else:
            out = []
        if self.tm is None:
            return out
        with work.timer("tonemap"):
            out += self.tm.finish()
        return [(j, *self.meta.pop(j), v, g) for j, v, g in out]


class FocusMap(Stage):
    """One slice's focus map and halo statistics on its own grid, then with its display image onto
    slice 0's grid; on several threads (the next slices' are computed while the last ones are
    folded into the running state).  ``stream_depth="batch"`` keeps the focus image too."""

    name = "focus"

    def __init__(self):
        from ._threads import workers

        self.threads = workers()

    def push(self, work, item):
        from .focus.aggregate import focus_map

        o = work.options
        op = o.operator()
        keep = o.stream_depth == "batch"
        k, sl, m_k, info, display, focus_img = item
        with work.timer("focus"):
            f = focus_map(focus_img, op.name, o.window, o.aggregation)  # the batch's map of this slice
            # the halo test's window statistics, own grid (stream_depth="batch": the batch estimator's;
            # the fast preset has no halo test)
            hm, hs = (None, None) if keep or o.fast else work.halo_state.statistics(focus_img)
        if o.align and k > 0 and not _identity(m_k):
            from .align import warp_slice

            with work.timer("align"):
                shp = work.geom["shape"]
                f = warp_slice(f, m_k, shp, interpolation=cv2.INTER_LINEAR, clip=False)
                if not keep:
                    hm = warp_slice(hm, m_k, shp, interpolation=cv2.INTER_LINEAR, clip=False)
                    hs = warp_slice(hs, m_k, shp, interpolation=cv2.INTER_LINEAR, clip=False)
                display = warp_slice(display, m_k, shp, interpolation=cv2.INTER_CUBIC)
        return [(k, sl, m_k, info, display, f, hm, hs, focus_img if keep else None)]


class FoldDepth(Stage):
    """Each slice's focus map folded into the running depth state (:class:`StreamingDepth`) and the
    halo gate's state (:class:`hdrsff.focus.gates.HaloState`), in this thread, in order; the display
    images at every pixel's running peak and its two neighbours kept for the all-in-focus image.
    Leaves ``state``, ``halo_state``, ``arrived``, ``maps`` (slice-0 grid -> slice k), ``pairs``,
    the displays, and with ``stream_depth="batch"`` the kept focus maps and images."""

    name = "depth"
    threads = 0

    def __init__(self):
        self.started = False

    def push(self, work, item):
        j, sl, m_j, info, v, f, hm, hs, img = item
        work.arrived.append(sl)
        work.maps.append(m_j)
        if info is not None:
            work.pairs.append(info)
        k = len(work.arrived) - 1
        with work.timer("depth"):
            state = work.state
            was_prev = state.index == k - 1 if k > 0 else None
            new = state.push(f, sl.z_um)
            if hm is not None:
                work.halo_state.fold(hm, hs, new)
            d3 = v if v.ndim == 3 else v[..., None]
            if k == 0:
                work.disp_best, work.disp_before, work.disp_after = d3.copy(), d3.copy(), d3.copy()
            else:
                np.copyto(work.disp_after, d3, where=was_prev[..., None])
                np.copyto(work.disp_before, work.disp_last, where=new[..., None])
                np.copyto(work.disp_best, d3, where=new[..., None])
                np.copyto(work.disp_after, d3, where=new[..., None])
            work.disp_last = d3
        if work.options.stream_depth == "batch":
            work.kept_maps.append(f)
            work.kept_images.append(img)
        work.progress("streaming", k + 1, k + 1)
        return []

    def finish(self, work):
        work.state.ring.clear()  # the last maps, kept for the next slice's neighbours: no slice comes
        return []


def _stream_state(work) -> None:
    """The running states the stream's stages fold into (before the first slice)."""
    from .focus.gates import HaloState

    mode = work.options.stream_depth
    work.state = StreamingDepth(keep=None if mode == "running" else 1)
    work.halo_state = HaloState(work.options.window)  # the batch depth's halo gate, folded slice by slice
    work.arrived, work.maps, work.pairs, work.kept_maps, work.kept_images = [], [], [], [], []


class StreamDepth(Stage):
    """After the last slice: the peak fit and reliability from the running state
    (:meth:`StreamingDepth.result_adaptive`, or the three-point :meth:`StreamingDepth.result`), the
    threshold, the halo gate and the fill (:func:`hdrsff.focus.fill.fill_unreliable`); with
    ``stream_depth="batch"`` the batch estimator on the kept maps instead (:func:`_batch_depth`).
    The all-in-focus image is blended at the running peak.  On slice 0's grid, in arrival order.
    Leaves ``depth0``, ``rel``, ``reliable``, ``sub``, ``idx``, ``fit_sigma``, ``batch``, ``mask0``,
    ``aif``, ``threshold``, ``adaptive``."""

    name = "depth"
    whole_stack = True

    def finish(self, work):
        from .focus.zaxis import index_to_z
        from .focus.depth import fill_depth
        from .focus.fill import FILL_SIGMA_RANGE, fill_unreliable
        from .focus.reliability import _adaptive_threshold

        o, state, source = work.options, work.state, work.source
        n = len(work.arrived)
        if n == 0:
            raise HdrsffError(f"{source}: no slice arrived")
        if n < hio.MIN_SLICES:
            raise HdrsffError(f"{source}: only {n} slice(s) arrived; shape from focus needs at least {hio.MIN_SLICES}")
        z = work.z = np.array([a.z_um for a in work.arrived], np.float64)
        if n > 1 and not (np.all(np.diff(z) > 0) or np.all(np.diff(z) < 0)):
            raise HdrsffError(f"{source}: streaming needs the slices in increasing (or decreasing) z order")
        keep = o.stream_depth == "batch"
        with work.timer("depth"):
            work.adaptive, work.fit_sigma, work.batch, work.mask0 = False, None, None, None
            if o.stream_depth == "running" and o.interpolation != "parabola" and state.adaptive():
                work.adaptive = True
                fit = state.result_adaptive(o.interpolation, o.window)
                sub, rel, idx, valid, work.fit_sigma = fit.subslice, fit.reliability, fit.index, fit.valid, fit.sigma
            else:
                sub, rel, idx = state.result("gauss" if keep else o.interpolation, equalise=not o.fast)
            # all-in-focus: the display at the peak, blended with its neighbour towards the sub-slice peak
            t = (sub - idx.astype(np.float32))[..., None]
            b, bf, af = work.disp_best, work.disp_before, work.disp_after
            aif = np.where(t >= 0, b * (1 - t) + af * t, b * (1 + t) - bf * t)
            work.aif = np.clip(aif, 0, 1).astype(np.float32)
            guide = b.mean(axis=-1)
            if keep:  # the batch estimator on the kept slices (slice-0 grid)
                hdr = any(len(a.frames) > 1 for a in work.arrived)
                work.batch, work.mask0 = _batch_depth(work.kept_maps, work.kept_images, work.maps if o.align else None,
                                                      z, o.operator().name, o.window, guide, hdr,
                                                      interpolation=o.interpolation, median=int(o.median),
                                                      threshold_db=o.threshold_db, segment=o.segment)
                work.kept_maps.clear()
                work.kept_images.clear()
                bt = work.batch
                depth0, rel, reliable, sub, idx = bt.depth, bt.reliability, bt.reliable, bt.subslice, bt.index
                work.threshold = bt.threshold_db
            else:
                if work.adaptive:  # Pertuz's reliability, the batch's adaptive threshold and fill
                    thr = _adaptive_threshold(rel, valid, o.threshold_db)
                    reliable = valid & (rel >= np.float32(thr)) & ~fit.bimodal
                else:
                    thr = _PEAK_RATIO_DB if o.threshold_db is None else float(o.threshold_db)
                    reliable = rel >= np.float32(thr)
                    if o.fast:  # isolated reliable pixels are the noise peaks of a textureless patch
                        frac = cv2.blur(reliable.astype(np.float32), (_FAST_SUPPORT_PX, _FAST_SUPPORT_PX))
                        reliable &= frac >= np.float32(_FAST_SUPPORT_FRACTION)
                if n >= 3 and not o.fast:  # peaks that are a brighter neighbour's defocused edge (gates.halo)
                    reliable &= ~work.halo_state.result()
                depth0 = index_to_z(sub, z)  # the fractional index runs along the arrival order
                if work.adaptive and not o.fast:  # the batch's fill, the gated pixels voting
                    depth0 = fill_depth(depth0, reliable, rel, thr, z, guide, median=int(o.median))
                else:
                    depth0 = fill_unreliable(depth0, reliable, None if o.fast else guide, median=int(o.median),
                                             **({"sigma_range": FILL_SIGMA_RANGE} if work.adaptive else {}))
                work.threshold = thr
        work.depth0, work.rel, work.reliable, work.sub, work.idx = depth0, rel, reliable, sub, idx
        return []


class OntoReference(Stage):
    """The maps of :class:`StreamDepth`, on slice 0's grid, resampled onto the reference (middle)
    slice's grid as formats.md requires (where the stack moved), with the pixels some slice never
    covers marked unreliable.  Leaves ``result`` (:class:`hdrsff.focus.depth.DepthResult`),
    ``mask``, ``all_in_focus`` and ``alignment``."""

    name = "align"
    whole_stack = True

    def finish(self, work):
        from .focus.depth import DepthResult

        o, geom = work.options, work.geom
        shape, channels = geom["shape"], geom["channels"]
        P = len(work.arrived)
        ref = P // 2
        mats = np.stack(work.maps)
        moved = o.align and not all(_identity(m) for m in mats)  # a still stack is not resampled
        if moved:
            from .align import Alignment, coverage_mask, unwarp_slice
        to_ref = np.linalg.inv(np.vstack([mats[ref], [0, 0, 1]]))
        ref_maps = np.stack([(np.vstack([m, [0, 0, 1]]) @ to_ref)[:2] for m in mats])  # ref grid -> slice k
        batch = work.batch
        with work.timer("align"):
            def onto_ref(img, interp):
                return unwarp_slice(img, mats[ref], shape, interpolation=interp) if moved and ref > 0 else img

            depth = onto_ref(work.depth0, cv2.INTER_LINEAR)
            rel = onto_ref(work.rel, cv2.INTER_LINEAR)
            aif = np.clip(onto_ref(work.aif, cv2.INTER_CUBIC), 0, 1)
            if aif.ndim == 2:
                aif = aif[..., None]
            reliable = onto_ref(work.reliable.astype(np.float32), cv2.INTER_LINEAR) > 0.5
            sub_r = onto_ref(work.sub, cv2.INTER_LINEAR)
            idx_r = np.rint(onto_ref(work.idx.astype(np.float32), cv2.INTER_NEAREST)).astype(np.int32)
        if channels == 1:
            aif = aif[..., 0]
        cov = coverage_mask(ref_maps, shape) if moved else np.ones(shape, bool)
        reliable &= cov
        work.mask = np.ones(shape, bool) if work.mask0 is None else \
            onto_ref(work.mask0.astype(np.float32), cv2.INTER_NEAREST) > 0.5
        sigma = (onto_ref(batch.sigma, cv2.INTER_LINEAR) if batch is not None else
                 np.ones(shape, np.float32) if work.fit_sigma is None else onto_ref(work.fit_sigma, cv2.INTER_LINEAR))
        work.result = DepthResult(depth=depth.astype(np.float32), index=idx_r, subslice=sub_r.astype(np.float32),
                                  reliability=rel.astype(np.float32), reliable=reliable,
                                  peak=onto_ref(work.state.best if batch is None else batch.peak, cv2.INTER_LINEAR),
                                  sigma=sigma, z=work.z.astype(np.float32), threshold_db=work.threshold)
        work.all_in_focus = aif.astype(np.float32)
        work.alignment = None
        if moved and P > 1:
            scale = np.array([float(np.sqrt(abs(np.linalg.det(m[:, :2])))) for m in ref_maps])
            c = np.array([(shape[1] - 1) / 2.0, (shape[0] - 1) / 2.0, 1.0])
            shift = np.array([m @ c - c[:2] for m in ref_maps])
            work.alignment = Alignment(ref_maps, ref, cov, scale, shift, np.ones(P), o.align_model, work.pairs, [], 1.0)
        return []


def _stream_reconstruction(work):
    """The :class:`hdrsff.pipeline.Reconstruction` of a streaming run, with the parameters it used."""
    from .result import Reconstruction

    o, geom, result, batch = work.options, work.geom, work.result, work.batch
    P = len(work.arrived)
    st = hio.Stack(Path(work.source) if work.source is not None else Path("."),
                   [hio.Slice(a.z_um, list(a.sources)) for a in work.arrived], int(geom["shape"][0]),
                   int(geom["shape"][1]), int(geom["channels"]), np.dtype(geom["dtype"]), kind="follow",
                   z_from="stream")
    adaptive, interpolation = work.adaptive, o.interpolation
    params = {
        "mode": "stream", "focus": o.operator().name, "window": int(o.window), "depth": o.stream_depth,
        "method": ("pixel (streaming, batch estimator)" if batch is not None else
                   "pixel (streaming, adaptive fit)" if adaptive else "pixel (streaming, 3-point)"),
        "aggregation": o.aggregation,
        "interpolation": ({"gauss": "gauss3P", "parabola": "parabola3P", "none": "none"}[interpolation]
                          if batch is None and not adaptive else interpolation),
        "median": int(o.median),
        "reliability": ("Pertuz (dB)" if batch is not None else
                        f"Pertuz (dB, +-{RELIABILITY_HALF} slices)" if adaptive else "peak-to-mean (dB)"),
        "threshold_db": result.threshold_db, "segment": batch is not None and bool(o.segment),
        "response_method": None if o.response is not None else str(o.response_method).lower(),
        "align": work.alignment is not None,
        "align_model": o.align_model if work.alignment is not None else None,
        "align_reason": work.registrar.reason if o.align and P > 1 else None,
        "hdr": any(len(a.frames) > 1 for a in work.arrived),
        "tonemap": "log (fast)" if o.fast else "local (streaming)", "reference_slice": int(P // 2), "fast": o.fast,
    }
    return Reconstruction(depth=result.depth, reliability=result.reliability, mask=work.mask,
                          all_in_focus=work.all_in_focus, result=result, stack=st, params=params,
                          timings=work.timer.t, hdr=None, alignment=work.alignment, options=o)


def _identity(m) -> bool:
    return bool(np.array_equal(np.asarray(m), np.eye(2, 3)))


def _batch_depth(fmaps, images, maps, z, op_name: str, window: int, guide, hdr: bool, *, interpolation="gauss",
                 median=0, threshold_db=None, segment=True):
    """``reconstruct_stream(depth="batch")``: :func:`hdrsff.focus.depth.estimate_depth` with the pipeline's
    settings on the kept focus maps (slice-0 grid) and focus images (each slice's own grid, registered by
    ``maps``, slice-0 grid -> slice k, or None), and the specimen mask (None without ``segment``); index and
    sub-slice in arrival order."""
    from .align import warp_slice
    from .focus.depth import estimate_depth
    from .focus.gates import operator_degree, repick_drift_for
    from .segment import segment_specimen

    p = len(fmaps)
    order = np.arange(p)[::-1] if p > 1 and z[0] > z[-1] else np.arange(p)  # the estimator wants z increasing
    vol = np.stack([fmaps[k] for k in order])
    imgs = np.stack([images[k] for k in order])
    shape = vol.shape[1:]
    to_ref = None
    if maps is not None:
        mats = [maps[k] for k in order]

        def to_ref(k, m):  # the halo test's window statistics onto the slice-0 grid, as the focus maps
            return m if np.allclose(mats[k], np.eye(2, 3)) else \
                warp_slice(m, mats[k], shape, interpolation=cv2.INTER_LINEAR, clip=False)

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1, thread_name_prefix="hdrsff-segment") as ex:  # it reads the volume only
        seg = ex.submit(segment_specimen, vol, window=window, support="border") if segment else None
        kw = {} if threshold_db is None else {"threshold_db": float(threshold_db)}
        res = estimate_depth(vol, z[order], window=window, guide=guide, images=imgs, degree=operator_degree(op_name),
                             images_to_ref=to_ref, repick_drift=repick_drift_for(op_name, hdr=hdr),
                             interpolation=interpolation, median=median, **kw)
        del imgs
        mask = seg.result() if seg is not None else None
    if order[0] != 0:  # back to the arrival order
        res.index = (p - 1 - res.index).astype(np.int32)
        res.subslice = (np.float32(p - 1) - res.subslice).astype(np.float32)
    return res, mask


STREAM_REGISTRATION_SIZE = 256
"""Working size (px, longer side) of the stream's slice-to-slice registration."""

_PEAK_RATIO_DB = 3.0
"""Pixels whose focus peak is less than this far (dB) above the curve's mean are refilled from
reliable neighbours (a flat curve: no texture, or saturated in every exposure)."""

_FAST_SUPPORT_PX = 9
_FAST_SUPPORT_FRACTION = 0.5
"""The fast preset keeps a reliable pixel only where at least this fraction of the ``_FAST_SUPPORT_PX``
square around it is reliable too: the peak-to-mean test passes scattered noise peaks in a textureless
background, which the fill would otherwise spread (benchmark stack, 1024 x 768: depth RMSE 2.52 -> 2.02
z-steps; independent_sim unchanged but dome 0.617 -> 0.659; docs/performance.md)."""
