"""The one runner of the reconstruction: a list of stages over slices.

A stage (:class:`Stage`) takes one slice at a time (:meth:`Stage.push`, which returns what it passes
on to the next stage) and ends (:meth:`Stage.finish`, which returns its last outputs); a stage that
needs the whole stack says so (``whole_stack = True``) and does its work in ``finish``, once every
stage before it has ended.  The stages share one :class:`Work`, where each leaves what later ones
read (the stack, the response, the radiance, the focus volume, the depth ...).

:func:`run` feeds the slices through the stages in order, either in the caller's thread, one stage
after the other (the batch reconstruction, :func:`hdrsff.pipeline.reconstruct`, over a complete
stack), or with every per-slice stage on threads of its own (``threaded=True``: the stream,
:func:`hdrsff.stream.reconstruct_stream`, slices flowing as they arrive: one is merged while the
one before it is tone-mapped and the one before that measured).  A stage with ``background =
True`` runs on a thread of its own while the stages after it run, and is waited for at the end.
"""
from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator

__all__ = ["Stage", "Work", "Timer", "run"]


class Stage:
    """One step of a reconstruction.

    Attributes
    ----------
    name : str
        What it does, in a word (the key of its time in ``summary.json``'s ``timings_s`` where it
        times itself as a whole).
    whole_stack : bool
        True: it needs every slice at once (it runs in :meth:`finish`, after the stages before it).
    threads : int
        Streaming: how many slices it works on at once (0: in the runner's own thread, for a stage
        that folds the slices into one state).
    background : bool
        A whole-stack stage that runs on a thread of its own beside the stages after it.
    """

    name = ""
    whole_stack = False
    threads = 1
    background = False

    def push(self, work: "Work", item) -> list:
        """Take one slice's item; return the items for the next stage (any number)."""
        return [item]

    def finish(self, work: "Work") -> list:
        """The input has ended: do what is left and return the last items."""
        return []

    def abort(self, work: "Work") -> None:
        """The run stops on an exception (an error, or a progress callback's
        :class:`hdrsff.errors.Cancelled`): stop any thread this stage left running."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Timer:
    """Seconds per stage, summed over the stage's calls (from any thread)."""

    def __init__(self):
        self.t: dict[str, float] = {}
        self._lock = threading.Lock()

    @contextmanager
    def __call__(self, name):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)

    def add(self, name: str, seconds: float) -> None:
        with self._lock:
            self.t[name] = self.t.get(name, 0.0) + seconds


def _no_progress(*_a, **_k):
    return None


class Work:
    """What the stages of one reconstruction share: its options, the timer, the progress callback,
    and every product a stage leaves for the later ones (as attributes named by the stage that
    writes them)."""

    def __init__(self, options, progress: Callable[[str, int, int], None] | None = None):
        self.options = options
        self.progress = progress or _no_progress
        self.timer = Timer()
        self.background: list = []  # (stage, future) of the background stages


def run(stages: Iterable[Stage], work: Work, items: Iterable = (), *, threaded: bool = False) -> Work:
    """Feed ``items`` through ``stages`` in order and return ``work`` once every stage has finished.

    ``threaded=False``: in this thread, each item through the stages one after the other.
    ``threaded=True``: every per-slice stage (``whole_stack`` False, ``threads >= 1``) on
    ``threads`` threads of its own, the items kept in order; whole-stack stages, and per-slice
    stages with ``threads = 0``, in this thread.  An exception in any stage is raised here, once
    every stage's :meth:`Stage.abort` has stopped its threads.  In this thread, ``work.progress(name,
    k, n)`` is called as whole-stack stage ``k`` of ``n`` starts: the progress of a batch run, and
    the point where a callback's :class:`hdrsff.errors.Cancelled` stops it between stages.
    """
    stages = list(stages)
    flow: Iterator = iter(items)
    pool = None
    try:
        for k, st in enumerate(stages):
            if st.background:
                flow = _drained(flow)
                if pool is None:
                    pool = ThreadPoolExecutor(2, thread_name_prefix="hdrsff-background")
                work.background.append((st, pool.submit(st.finish, work)))
            elif threaded and not st.whole_stack and st.threads >= 1:
                flow = _on_threads(st, work, flow)
            else:
                flow = _inline(st, work, flow, k, len(stages))
        for _ in flow:
            pass
        for _st, fut in work.background:
            fut.result()
    except BaseException:
        for st in stages:
            st.abort(work)
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True)
    return work


def _drained(flow: Iterator) -> Iterator:
    for _ in flow:
        pass
    return iter(())


def _inline(st: Stage, work: Work, flow: Iterator, k: int, n: int) -> Iterator:
    if st.whole_stack:
        for _ in flow:  # every earlier stage ends before this one starts
            pass
        work.progress(st.name or type(st).__name__.lower(), k, n)
    else:
        for item in flow:
            yield from st.push(work, item)
    yield from st.finish(work)


def _on_threads(st: Stage, work: Work, flow: Iterator) -> Iterator:
    if st.threads == 1:
        return _thread(flow, lambda it: st.push(work, it), lambda: st.finish(work))
    return _pool(flow, lambda it: st.push(work, it), lambda: st.finish(work), st.threads)


@dataclass
class _Failed:
    error: BaseException


def _thread(items: Iterable, fn: Callable | None = None, finish: Callable | None = None,
            maxsize: int = 2) -> Iterator:
    """``fn(item)`` -> list of outputs for each input, on a thread of its own (``None``: the items
    passed through, e.g. to pull a reading generator in the background), then ``finish()`` -> the
    last outputs.  Yields the outputs in order; an exception on the thread is raised here."""
    q: queue.Queue = queue.Queue(maxsize=maxsize)
    end = object()

    def work():
        try:
            for it in items:
                for out in ([it] if fn is None else fn(it)):
                    q.put(out)
            if finish is not None:
                for out in finish():
                    q.put(out)
            q.put(end)
        except BaseException as e:  # noqa: BLE001 - re-raised in the consumer
            q.put(_Failed(e))

    threading.Thread(target=work, name="hdrsff-stage", daemon=True).start()
    while True:
        out = q.get()
        if out is end:
            return
        if isinstance(out, _Failed):
            raise out.error
        yield out


def _pool(items: Iterable, fn: Callable, finish: Callable | None, workers: int) -> Iterator:
    """:func:`_thread` with ``fn`` on ``workers`` threads at once; outputs stay in input order, each
    passed on as soon as it and the ones before it are done (the inputs are submitted as they
    arrive, at most ``workers`` ahead of the output)."""
    ex = ThreadPoolExecutor(workers, thread_name_prefix="hdrsff-stage")
    futures = _thread(items, lambda it: [ex.submit(fn, it)], maxsize=workers)

    def results():
        try:
            for fut in futures:
                yield from fut.result()
            if finish is not None:
                yield from finish()
        finally:
            ex.shutdown(wait=False, cancel_futures=True)

    return _thread(results(), None)
