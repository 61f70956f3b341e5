"""Per-tile reconstruction as Dask tasks, and the Dask client.

Every tile is one task (:func:`reconstruct_tile`): it rebuilds the tile's stack from its
:class:`~.manifest.TileSpec`, reconstructs it with the response calibrated once on the client
(:func:`calibrate_responses`, one curve per exposure bracket, scattered to every worker), and returns
a :class:`TileResult` (the height map, reliability and grey all-in-focus image).  A tile whose input
is bad returns a failed :class:`TileResult` naming the problem instead of raising, so that it is
skipped (and the mosaic marks its hole) rather than retried; any other exception is retried by Dask
(``retries``), and a task whose worker is lost is run again on another by the scheduler.

:func:`make_client` connects to a scheduler (``--scheduler ADDRESS``: a ``dask-scheduler``, a
dask-jobqueue or a cloud cluster) or starts a LocalCluster of ``n_workers`` single-threaded worker
processes (``--workers N``).
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import HdrsffError
from .manifest import TileSpec, load_tile

__all__ = ["TileResult", "reconstruct_tile", "calibrate_responses", "make_client", "close_client", "save_responses", "load_responses", "bracket_key", "run_tiles",
           "CALIBRATION_TILES"]

CALIBRATION_TILES = 3
"""Tiles (spread over the scan) whose calibration slices the shared response is fitted on."""


@dataclass
class TileResult:
    """What a tile's task returns: its arrays (float32, the tile's pixel grid) or its error."""

    name: str
    ok: bool
    depth: np.ndarray | None = None        # µm
    reliability: np.ndarray | None = None  # dB
    all_in_focus: np.ndarray | None = None  # grey, [0, 1]
    error: str | None = None
    summary: dict = field(default_factory=dict)
    seconds: float = 0.0


def bracket_key(stack) -> tuple:
    """The exposure setting of a stack: its sorted exposure times (9 significant digits), and its
    dtype (a 16-bit stack is linear and needs no curve)."""
    ex = sorted({float(f"{e:.9g}") for row in stack.exposures for e in row if e is not None})
    return (str(np.dtype(stack.dtype)), tuple(ex))


def _grey(img: np.ndarray) -> np.ndarray:
    from ..io import to_gray

    return np.asarray(to_gray(img) if img.ndim == 3 else img, np.float32)


def reconstruct_tile(spec: TileSpec, responses: dict, options=None) -> TileResult:
    """Reconstruct one tile (:func:`hdrsff.reconstruct`) with the shared response of its bracket.

    ``responses``: :func:`calibrate_responses`'s ``{bracket_key: Response or None}``; ``options``: a
    :class:`~hdrsff.options.ReconstructOptions`.  Bad input (an :class:`~hdrsff.errors.HdrsffError`)
    gives a failed result with the message, never an exception.
    """
    from ..options import ReconstructOptions
    from ..pipeline import reconstruct

    t0 = time.perf_counter()
    try:
        stack = load_tile(spec)
        key = bracket_key(stack)
        opts = ReconstructOptions.of(options, response=responses.get(key), keep_radiance=False)
        rec = reconstruct(stack, opts)
    except HdrsffError as e:
        return TileResult(spec.name, False, error=f"{spec.name} ({spec.rows}): {e}",
                          seconds=time.perf_counter() - t0)
    s = rec.summary()["result"]
    return TileResult(spec.name, True, depth=rec.depth.astype(np.float32),
                      reliability=rec.reliability.astype(np.float32), all_in_focus=_grey(rec.all_in_focus),
                      summary=dict(depth_um=s["depth_um"], reliable_fraction=s["reliable_fraction"],
                                   reliability_db_median=s["reliability_db_median"]),
                      seconds=time.perf_counter() - t0)


def _calibration_sample(n: int, k: int = CALIBRATION_TILES) -> list[int]:
    """Up to ``k`` indices spread evenly over ``n`` tiles (the first, the middle, the last...)."""
    return sorted(set(np.linspace(0, n - 1, min(k, n)).round().astype(int).tolist()))


def _nearest_members(members, targets):
    """For every target scan index, the member ``(index, ...)`` nearest to it, each at most once: a
    tile that cannot be read moves the sample to its neighbour, not every other sample."""
    left, out = list(members), []
    for t in targets:
        if not left:
            break
        m = min(left, key=lambda m: abs(m[0] - t))
        left.remove(m)
        out.append(m)
    return sorted(out, key=lambda m: m[0])


def save_responses(path, curves: dict) -> None:
    """The calibrated curves of :func:`calibrate_responses` in one ``.npz`` (``resume`` reuses them,
    so that a resumed tile is merged with the same curve as the tiles kept)."""
    from ..io import atomic_path

    arrays = {}
    for k, (key, r) in enumerate(curves.items()):
        arrays[f"key{k}"] = np.array(json.dumps([key[0], list(key[1])]))
        if r is not None:
            arrays[f"curve{k}"] = r.log_exposure
            arrays[f"method{k}"] = np.array(r.method)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def load_responses(path) -> dict | None:
    """The curves :func:`save_responses` wrote (None when there is no readable file)."""
    from ..response import Response

    try:
        with np.load(path) as z:
            out = {}
            for name in z.files:
                if name.startswith("key"):
                    k = name[3:]
                    dtype, ex = json.loads(str(z[name]))
                    out[(dtype, tuple(ex))] = (Response(z[f"curve{k}"], str(z[f"method{k}"]))
                                               if f"curve{k}" in z.files else None)
            return out
    except (OSError, ValueError, KeyError):
        return None


def calibrate_responses(specs, method: str = "debevec", response=None) -> tuple[dict, dict]:
    """One camera response per exposure setting (:func:`bracket_key`), calibrated once on the
    client from the calibration slices (:func:`hdrsff.stages.calibration_slices`) of up to
    :data:`CALIBRATION_TILES` tiles of that setting, those nearest to evenly spread scan positions.

    ``response``: a given curve (a CSV path or a Response) used for every 8-bit bracket instead.
    Returns ``({key: Response | None}, {key: [tile names used]})``; tiles whose stack cannot be
    read are left out here (their own task reports them).
    """
    from ..response import Response, calibrate
    from ..stages import calibration_slices

    groups: dict[tuple, list] = {}
    for i, spec in enumerate(specs):
        try:
            stack = load_tile(spec)
        except HdrsffError:
            continue
        groups.setdefault(bracket_key(stack), []).append((i, spec, stack))
    given = Response.from_csv(response) if isinstance(response, (str, Path)) else response
    targets = _calibration_sample(len(specs))
    curves, used = {}, {}
    for key, members in groups.items():
        dtype, ex = key
        if len(ex) < 2 or np.dtype(dtype).itemsize > 1:
            curves[key], used[key] = None, []
            continue
        if given is not None:
            curves[key], used[key] = given, []
            continue
        brackets, exposures, names = [], [], []
        for _, spec, stack in _nearest_members(members, targets):
            try:
                for k in calibration_slices(stack.n_slices):
                    brackets.append(np.stack(stack.read_slice(k)))
                    exposures.append([f.exposure_s for f in stack.slices[k].frames])
            except HdrsffError:
                continue
            names.append(spec.name)
        if not brackets:
            curves[key], used[key] = None, []
            continue
        try:
            curves[key] = calibrate(brackets, exposures, method=method)
        except ValueError as e:
            raise HdrsffError(f"camera response calibration failed on tiles {', '.join(names)}: {e}") from None
        used[key] = names
    return curves, used


def quiet_dask(level: int = logging.ERROR) -> None:
    """Dask's own loggers to ``level`` (its worker start/stop chatter is not the user's business)."""
    for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.worker",
                 "distributed.core", "distributed.http.proxy", "bokeh", "tornado"):
        logging.getLogger(name).setLevel(level)


def make_client(scheduler: str | None = None, n_workers: int | None = None, *, memory_limit="auto",
                processes: bool = True, pin: bool = True, log_level: int = logging.ERROR):
    """A ``dask.distributed`` Client: connected to ``scheduler`` (an address) or on a LocalCluster of
    ``n_workers`` (default 2) single-threaded worker processes with ``memory_limit`` each, pinned to
    cores of their own (``pin``, :class:`._plugin.PinCores`) where there are as many cores as workers.
    ``log_level``: Dask's logging (the command line: critical only, since a lost worker's task, which
    Dask reruns, and a failed tile are reported by hdrsff itself in one line)."""
    quiet_dask(log_level)
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise HdrsffError("mosaic and batch need Dask: pip install 'hdrsff[dask]'") from None
    if scheduler:
        try:
            return Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as e:
            raise HdrsffError(f"cannot connect to the Dask scheduler at {scheduler}: {e}") from None
    import dask

    # no MALLOC_TRIM_THRESHOLD_ (Dask's default for its workers): setting it turns off glibc's
    # dynamic mmap threshold, so that every large temporary array is fresh pages from the kernel
    # (a tile took 2-2.5x longer); nor the 1-thread BLAS/OpenMP settings, which the Nanny also
    # writes into this process's environment (for every later subprocess)
    key = "distributed.nanny.pre-spawn-environ"
    environ = dict(dask.config.get(key))
    dask.config.set({key: {k: None for k in environ}})
    try:
        cluster = LocalCluster(n_workers=int(n_workers or 2), threads_per_worker=1, processes=processes,
                               memory_limit=memory_limit, dashboard_address=":0", silence_logs=log_level)
    finally:
        dask.config.set({key: environ})
    client = Client(cluster)
    if pin and processes:
        from ._plugin import PinCores

        client.register_plugin(PinCores(int(n_workers or 2)))
    return client


def close_client(client) -> None:
    """Close ``client`` and the LocalCluster it started (a scheduler it connected to stays up)."""
    if client is None:
        return
    cluster = getattr(client, "cluster", None)
    client.close()
    if cluster is not None:
        cluster.close()


def run_tiles(client, fn, items, *args, retries: int = 2, on_done=None, **kwargs) -> list:
    """``[fn(item, *args, **kwargs) for item in items]`` as one Dask task per item (``retries`` on an
    exception; a lost worker's task is rescheduled), ``on_done(index, result)`` called as each
    finishes (None for a sequential run: ``client`` None runs them here, in order)."""
    results = [None] * len(items)
    if client is None:
        for i, it in enumerate(items):
            results[i] = fn(it, *args, **kwargs)
            if on_done:
                on_done(i, results[i])
        return results
    from dask.distributed import as_completed

    # a dict argument (the responses) is sent to every worker once, as one piece of data
    scattered = [client.scatter([a], broadcast=True)[0] if isinstance(a, dict) else a for a in args]
    futs = [client.submit(fn, it, *scattered, retries=retries, pure=False, **kwargs) for it in items]
    index = {f.key: i for i, f in enumerate(futs)}
    for fut in as_completed(futs):
        i = index[fut.key]
        results[i] = fut.result()
        if on_done:
            on_done(i, results[i])
        fut.release()
    return results
