"""``hdrsff experiment table1 | table2 | materials``: run one of the paper's experiments on the
simulator and write its files.

:func:`run_experiment` runs Table 1 (:mod:`.table1`), Table 2 (:mod:`.table2`) or the materials
figures (Table 1's records with the bar plots of Figs. 7 and 8 and the 3-D views of Figs. 5, 6
and 9, :mod:`.plots`) and writes the CSV (:func:`write_csv`), Markdown and PNG files.
:data:`EXPERIMENTS` names every experiment of the command line (``wlsr``: :mod:`.wlsr`;
``validate``: :mod:`hdrsff.validation`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import io as hio
from ..errors import HdrsffError
from .plots import plot_depth_3d, plot_operator_bars, plot_tonemap_ranking
from .table1 import TABLE1_OPERATORS, table1_markdown, table1_records, table1_rows
from .table2 import table2_markdown, table2_records, table2_rows
from .trials import EXPERIMENT_SPECIMENS, Settings, _seeds

EXPERIMENTS: tuple[str, ...] = ("table1", "table2", "materials", "wlsr", "validate")


def write_csv(path, rows: list[dict], fieldnames=None) -> Path:
    """Write dict rows as CSV (floats with 6 decimals), atomically."""
    import csv

    path = Path(path)
    fields = list(fieldnames or (rows[0] if rows else []))
    with hio.atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
            w.writeheader()
            for r in rows:
                w.writerow({k: (f"{v:.6f}" if isinstance(v, float) else v) for k, v in r.items() if k in fields})
    return path


def _write_text(path, text: str) -> Path:
    path = Path(path)
    with hio.atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return path


@dataclass
class ExperimentResult:
    """What :func:`run_experiment` wrote: ``paths`` (name -> file), the ``markdown`` it wrote,
    the raw ``records`` and the wall-clock ``seconds``."""

    name: str
    paths: dict
    markdown: str
    records: list
    seconds: float


def run_experiment(name: str, out_dir, *, specimens=None, seeds=3, settings: Settings | None = None,
                   operators=None, tonemappers=None, progress=None, workdir=None) -> ExperimentResult:
    """Run experiment ``name`` (``table1``, ``table2`` or ``materials``) and write its files to ``out_dir``.

    * ``table1``: ``table1.csv`` (``operator``, ``hdr_<specimen>``, ``normal_<specimen>``: mean
      whole-frame RMSE in µm over seeds), ``table1_runs.csv`` (every seed, every metric),
      ``table1.md`` and ``table1_<specimen>.png`` (bar plots).
    * ``table2``: ``table2.csv`` (``tonemap``, per specimen the mean RMSE in µm, ``mean_steps``,
      ``mean_mask_steps``, ``rank``), ``table2_runs.csv``, ``table2.md``, ``table2.png``.
    * ``materials``: ``materials.csv`` / ``materials_runs.csv`` / ``materials.md`` (Table 1's
      layout), ``materials_<specimen>_bars.png`` (Figs. 7, 8) and ``materials_<specimen>_3d.png``
      (HDR-SFF, normal SFF and ground truth with SML, first seed: Figs. 5, 6, 9).

    ``specimens`` default :data:`EXPERIMENT_SPECIMENS`; ``seeds`` an int (count) or seeds;
    ``operators`` default :data:`TABLE1_OPERATORS`; ``tonemappers`` default every registered one.
    """
    if name not in ("table1", "table2", "materials"):
        raise HdrsffError(f"unknown experiment {name!r}; available: {', '.join(EXPERIMENTS)}")
    settings = settings or Settings()
    specimens = list(specimens or EXPERIMENT_SPECIMENS)
    _check_names(specimens, operators, tonemappers)
    out = Path(out_dir)
    t0 = time.perf_counter()
    paths = {}
    if name == "table2":
        recs = table2_records(specimens, seeds, tonemappers, settings, workdir=workdir, progress=progress)
        secs = time.perf_counter() - t0
        md = table2_markdown(recs, settings, secs)
        rows = table2_rows(recs)
        paths["csv"] = write_csv(out / "table2.csv", rows, ["tonemap", *specimens, "mean_steps", "mean_mask_steps",
                                                             "rank"])
        paths["runs"] = write_csv(out / "table2_runs.csv", recs, _RUN_FIELDS_T2)
        paths["md"] = _write_text(out / "table2.md", md)
        paths["png"] = plot_tonemap_ranking(recs, out / "table2.png")
        return ExperimentResult(name, paths, md, recs, secs)

    ops = list(operators or TABLE1_OPERATORS)
    keep = {}

    def on_depth(trial, mode, op, depth):
        if name == "materials" and op == ops[0] and trial.seed == _seeds(seeds)[0]:
            keep.setdefault(trial.specimen, {"trial": trial})[mode] = depth

    recs = table1_records(specimens, seeds, ops, settings, workdir=workdir, progress=progress, on_depth=on_depth)
    secs = time.perf_counter() - t0
    md = table1_markdown(recs, settings, secs, **(
        {"title": "Materials (Figs. 5-9): HDR-SFF against normal SFF per specimen"} if name == "materials" else {}))
    cols = ["operator"] + [f"{m}_{s}" for s in specimens for m in ("hdr", "normal")]
    paths["csv"] = write_csv(out / f"{name}.csv", table1_rows(recs), cols)
    paths["runs"] = write_csv(out / f"{name}_runs.csv", recs, _RUN_FIELDS_T1)
    paths["md"] = _write_text(out / f"{name}.md", md)
    for s in specimens:
        suffix = "_bars" if name == "materials" else ""
        paths[f"png_{s}"] = plot_operator_bars(recs, s, out / f"{name}_{s}{suffix}.png")
    if name == "materials":
        for s, k in keep.items():
            tr = k["trial"]
            r = {m: np.sqrt(np.mean((k[m] - tr.truth) ** 2)) for m in ("hdr", "normal")}
            paths[f"png3d_{s}"] = plot_depth_3d(
                {f"HDR-SFF (RMSE {r['hdr']:.1f} µm)": k["hdr"], f"without HDR (RMSE {r['normal']:.1f} µm)": k["normal"]},
                tr.truth, out / f"materials_{s}_3d.png", pixel_um=tr.pixel_um,
                title=f"{s}, {ops[0]}, seed {tr.seed}")
    return ExperimentResult(name, paths, md, recs, secs)


_RUN_FIELDS = ["rmse_um", "rmse_steps", "rmse_mask_um", "rmse_mask_steps", "mae_um", "bias_um", "p95_um",
               "z_step_um", "seconds"]
_RUN_FIELDS_T1 = ["specimen", "seed", "mode", "operator", *_RUN_FIELDS]
_RUN_FIELDS_T2 = ["specimen", "seed", "mode", "tonemap", "operator", *_RUN_FIELDS]


def _check_names(specimens, operators, tonemappers):
    from ..focus import get_operator
    from ..simulate import SPECIMENS
    from ..tonemap import get as get_tonemapper

    for s in specimens:
        if s not in SPECIMENS:
            raise HdrsffError(f"unknown specimen {s!r}; choose from {', '.join(SPECIMENS)}")
    for o in operators or ():
        try:
            get_operator(o)
        except KeyError as e:
            raise HdrsffError(str(e.args[0])) from None
    for t in tonemappers or ():
        try:
            get_tonemapper(t)
        except KeyError as e:
            raise HdrsffError(str(e.args[0])) from None
