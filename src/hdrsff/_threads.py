"""A small thread pool for per-slice work (OpenCV and large NumPy operations release the GIL)."""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor


def workers() -> int:
    """Threads for per-slice work: the CPUs this process may use, at most 4."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(4, n))


def pmap(fn, items, n_workers: int | None = None) -> list:
    """``[fn(item) for item in items]`` on up to ``n_workers`` threads (default :func:`workers`),
    in order; exceptions propagate."""
    items = list(items)
    n = min(len(items), n_workers or workers())
    if n <= 1:
        return [fn(it) for it in items]
    with ThreadPoolExecutor(n) as ex:
        return list(ex.map(fn, items))


def parallel(fn, items, n_workers: int | None = None) -> None:
    """``fn(item)`` for every item, on up to ``n_workers`` threads (default :func:`workers`)."""
    pmap(fn, items, n_workers)
