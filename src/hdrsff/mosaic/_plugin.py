"""The Dask worker plugin of the LocalCluster that :func:`hdrsff.mosaic.tasks.make_client` starts
(its own module: it imports ``distributed``, which the rest of the package loads only when used)."""
from __future__ import annotations

import os

from distributed import WorkerPlugin

__all__ = ["PinCores"]


class PinCores(WorkerPlugin):
    """A Dask worker plugin that pins each worker process of a LocalCluster to cores of its own
    (worker ``i`` of ``n`` gets the ``i``-th share of the cores this process may use), so that the
    pipeline's own thread pools (:func:`hdrsff._threads.workers`, sized by the process's affinity)
    use that share instead of every worker starting threads for every core."""

    name = "hdrsff-pin-cores"

    def __init__(self, n_workers: int):
        self.n_workers = int(n_workers)
        self.cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []

    def setup(self, worker):
        if not self.cpus or self.n_workers > len(self.cpus):
            return
        tail = str(worker.name).rsplit("-", 1)[-1]
        i = int(tail) % self.n_workers if tail.isdigit() else 0
        share = self.cpus[i::self.n_workers]
        os.sched_setaffinity(0, set(share))
