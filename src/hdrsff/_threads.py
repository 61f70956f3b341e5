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


def parallel(fn, items, n_workers: int | None = None) -> None:
    """``fn(item)`` for every item, on up to ``n_workers`` threads (default :func:`workers`);
    exceptions propagate."""
    items = list(items)
    n = min(len(items), n_workers or workers())
    if n <= 1:
        for it in items:
            fn(it)
        return
    with ThreadPoolExecutor(n) as ex:
        for _ in ex.map(fn, items):
            pass
