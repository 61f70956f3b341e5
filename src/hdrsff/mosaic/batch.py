"""``hdrsff batch``: many focal stacks (specimens of an inspection line), one Dask task each, one CSV.

Every stack is reconstructed and its outputs written by the task (:func:`reconstruct_one`:
:func:`hdrsff.reconstruct` then :func:`hdrsff.outputs.write_outputs` into ``OUT/<name>/``; the
workers need the input and output folders on a shared file system, as a cluster's do), which
returns one row of ``summary.csv``.  A stack that fails on bad input gives a row with its error and
the others go on; ``resume`` skips the stacks whose ``OUT/<name>/summary.json`` exists.
"""
from __future__ import annotations

import csv
import time
from pathlib import Path

from ..errors import HdrsffError
from ..io import atomic_path

__all__ = ["stack_names", "reconstruct_one", "run_batch", "COLUMNS"]

COLUMNS = ("name", "source", "ok", "error", "depth_min_um", "depth_max_um", "depth_mean_um", "reliable_fraction",
           "reliability_db_median", "mask_fraction", "seconds")


def stack_names(paths) -> list[str]:
    """A distinct output name per stack: a ``manifest.csv``'s folder name, else the file's stem
    (``_2``, ``_3``... added to repeats)."""
    names, seen = [], {}
    for p in map(Path, paths):
        base = p.parent.name if p.name.lower() == "manifest.csv" and p.parent.name else p.stem
        k = seen.get(base, 0) + 1
        seen[base] = k
        names.append(base if k == 1 else f"{base}_{k}")
    return names


def reconstruct_one(item: tuple[str, str, str], options=None, report: bool = False) -> dict:
    """Reconstruct the stack ``item = (name, source, out_dir)`` and write its outputs (no mesh;
    ``report``: report.html); returns its summary row (bad input: the row names the error)."""
    from ..outputs import write_outputs
    from ..pipeline import reconstruct

    name, source, out_dir = item
    t0 = time.perf_counter()
    try:
        rec = reconstruct(source, options)
        write_outputs(rec, out_dir, mesh=False, report=report)
    except HdrsffError as e:
        return dict(name=name, source=source, ok=False, error=str(e), seconds=round(time.perf_counter() - t0, 3))
    s = rec.summary()["result"]
    return dict(name=name, source=source, ok=True, error="", depth_min_um=s["depth_um"]["min"],
                depth_max_um=s["depth_um"]["max"], depth_mean_um=s["depth_um"]["mean"],
                reliable_fraction=s["reliable_fraction"], reliability_db_median=s["reliability_db_median"],
                mask_fraction=s["mask_fraction"], seconds=round(time.perf_counter() - t0, 3))


def run_batch(sources, out, *, client=None, options=None, resume: bool = False, overwrite: bool = False,
              report: bool = False, on_done=None) -> list[dict]:
    """Reconstruct every stack of ``sources`` into ``out/<name>/`` as one task each (``client``
    None: here, in turn) and write ``out/summary.csv`` (:data:`COLUMNS`, in the order given).
    Returns the rows."""
    from .run import prepare_out
    from .tasks import run_tiles

    out = prepare_out(out, resume=resume, overwrite=overwrite)
    names = stack_names(sources)
    items = [(n, str(s), str(out / n)) for n, s in zip(names, sources)]
    rows: list[dict | None] = [None] * len(items)
    old = _read_rows(out / "summary.csv") if resume else {}
    todo = []
    for i, it in enumerate(items):
        prev = old.get(it[0])
        if prev is not None and prev.get("ok") == "True" and (out / it[0] / "summary.json").is_file():
            rows[i] = prev
        else:
            todo.append(i)

    def done(j, row):
        rows[todo[j]] = row
        if on_done:
            on_done(todo[j], row)

    run_tiles(client, reconstruct_one, [items[i] for i in todo], options, report, on_done=done)
    with atomic_path(out / "summary.csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=COLUMNS, lineterminator="\n", extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
    return rows


def _read_rows(path: Path) -> dict:
    """The rows of an earlier ``summary.csv`` by name ({} when absent)."""
    if not path.is_file():
        return {}
    with open(path, newline="") as fh:
        return {r["name"]: r for r in csv.DictReader(fh)}
