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


def row_blocks(h: int, min_rows: int = 128) -> list[slice]:
    """Image rows ``0..h`` cut into up to :func:`workers` contiguous blocks of at least ``min_rows``
    rows (one block when ``h`` is small): for per-pixel work spread over the threads."""
    n = min(workers(), max(1, h // min_rows))
    edges = [round(i * h / n) for i in range(n + 1)]
    return [slice(edges[i], edges[i + 1]) for i in range(n)]


def parallel(fn, items, n_workers: int | None = None) -> None:
    """``fn(item)`` for every item, on up to ``n_workers`` threads (default :func:`workers`)."""
    pmap(fn, items, n_workers)
