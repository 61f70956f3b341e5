"""The paper's Table 1 and the records of its Figs. 7 and 8: RMSE (eq. 6) of HDR-SFF and of normal
SFF for every Table 1 focus operator on the simulator's ``screw``, ``letter`` and ``chip``, over
several seeds (``hdrsff experiment table1``; ``materials`` uses the same records).

Reference: ``shared/paper/hdr_sff_paper.txt``, "Experimental results" -- Table 1 (metal screw),
Figs. 7 and 8 (the same for the plastic letter and the chip, bar plots only).
:func:`table1_records` computes the records, :func:`table1_rows` and :func:`table1_wins` summarise
them, :func:`table1_markdown` writes ``table1.md`` beside the paper's screw values
(:data:`PAPER_TABLE1_MM`).  Deliberate deviations from the paper: simulated specimens with exact
ground truth instead of the paper's hand-made one; the RMSE is reported in µm and in z-steps (the
paper's unit is "mm/pixel"), over the whole frame as eq. (6) and over the specimen mask; mean and
sample standard deviation over seeds instead of one run.
"""
from __future__ import annotations

import time

import numpy as np

from .summary import Stat, _operators_of, _specimens_of, summarise
from .trials import EXPERIMENT_SPECIMENS, Settings, _seeds, _Ticks, _trials, depth_map, score

TABLE1_OPERATORS: tuple[str, ...] = (
    "SML", "TENG", "WAVS", "LAPM", "LAP3", "SWML", "GDER", "SFRQ", "LAPD", "GLVM", "GLVA",
    "TENV", "GRAI", "WAVV", "BREN", "LAPE", "LAPV", "GRAS", "HISR", "GRAE", "SFIL", "GRA3",
)
"""The 22 focus operators of the paper's Table 1, in the paper's order (GRAI is hdrsff's GRAT)."""

PAPER_TABLE1_MM: dict[str, tuple[float, float]] = {
    "SML": (0.1368, 0.1608), "TENG": (0.1485, 0.3252), "WAVS": (0.1486, 0.1672), "LAPM": (0.1530, 0.1723),
    "LAP3": (0.1530, 0.1723), "SWML": (0.1538, 0.1759), "GDER": (0.1542, 0.3318), "SFRQ": (0.1543, 0.2638),
    "LAPD": (0.1553, 0.1697), "GLVM": (0.1560, 0.1670), "GLVA": (0.1574, 0.3384), "TENV": (0.1596, 0.2627),
    "GRAI": (0.1641, 0.3310), "WAVV": (0.1649, 0.1824), "BREN": (0.1712, 0.1960), "LAPE": (0.1720, 0.2183),
    "LAPV": (0.1723, 0.2162), "GRAS": (0.1746, 0.2531), "HISR": (0.1756, 0.3577), "GRAE": (0.1762, 0.1959),
    "SFIL": (0.2167, 0.4028), "GRA3": (0.2193, 0.3829),
}
"""Paper Table 1, metal screw: (HDR SFF, normal SFF) RMSE in mm (the paper writes "mm/pixel")."""

PAPER_Z_STEP_MM = 5.4 / 13
"""The paper's screw: 14 slices over a 5.4 mm scan, i.e. 0.415 mm between slices (taking the
range as first-to-last slice), to express its RMSE in z-steps."""


def table1_records(specimens=EXPERIMENT_SPECIMENS, seeds=3, operators=TABLE1_OPERATORS,
                   settings: Settings | None = None, *, workdir=None, progress=None, on_depth=None) -> list[dict]:
    """RMSE of HDR-SFF and of normal SFF for every operator, specimen and seed (Table 1, Figs. 7, 8).

    For each specimen and seed: :func:`acquire` once; the HDR stage (calibration, merge,
    tone mapping with the default ``local``) once through :func:`hdrsff.pipeline.load_focus_stack`;
    then each operator's focus volume and depth on the HDR focus images and on the auto-exposed
    frames.

    Parameters
    ----------
    specimens : sequence of str
        Simulator specimens (:data:`hdrsff.simulate.SPECIMENS`).
    seeds : int or sequence of int
        Repetitions: ``N`` means seeds ``0 .. N-1``.  A seed sets the texture and the noise.
    operators : sequence of str
        Focus operators (:data:`hdrsff.focus.OPERATORS` or aliases).
    settings : :class:`Settings`
    workdir : path, optional
        Where the acquisitions are written (default: a temporary folder, removed afterwards).
    progress : callable(done, total, label), optional
    on_depth : callable(trial, mode, operator, depth), optional
        Receives every depth map (``mode`` is ``"hdr"`` or ``"normal"``).

    Returns
    -------
    list of dict
        One record per (specimen, seed, mode, operator) with the fields of :func:`score` and
        ``specimen``, ``seed``, ``mode``, ``operator``, ``seconds`` (focus volume + depth).
    """
    settings = settings or Settings()
    seeds = _seeds(seeds)
    ops = [str(o).upper() for o in operators]
    ticks = _Ticks(progress, len(specimens) * len(seeds) * (2 + 2 * len(ops)))
    rows = []
    for spec, seed, trial in _trials(specimens, seeds, settings, workdir, ticks):
        from ..pipeline import load_focus_stack

        grey = {"hdr": load_focus_stack(trial.hdr_stack).grey,
                "normal": load_focus_stack(trial.plain_stack).grey}
        ticks.advance()
        for mode in ("hdr", "normal"):
            stack = trial.hdr_stack if mode == "hdr" else trial.plain_stack
            for op in ops:
                ticks.show(f"{spec} seed {seed}: {mode} {op}")
                t0 = time.perf_counter()
                d = depth_map(grey[mode], trial.z_um, op, window=settings.window, hdr=mode == "hdr")
                rows.append({"specimen": spec, "seed": seed, "mode": mode, "operator": op,
                             **score(d, trial), "seconds": time.perf_counter() - t0})
                if on_depth is not None:
                    on_depth(trial, mode, op, d)
                ticks.advance()
        ticks.show(f"{spec} seed {seed}: done")
    return rows


def table1_rows(records, value: str = "rmse_um") -> list[dict]:
    """``table1.csv``: ``operator``, then ``hdr_<specimen>`` and ``normal_<specimen>`` per
    specimen -- the mean over seeds of ``value`` (default the whole-frame RMSE in µm)."""
    st = summarise(records, ("operator", "specimen", "mode"), value)
    rows = []
    for op in _operators_of(records):
        row = {"operator": op}
        for s in _specimens_of(records):
            for mode in ("hdr", "normal"):
                row[f"{mode}_{s}"] = st[(op, s, mode)].mean
        rows.append(row)
    return rows


def table1_wins(records, value: str = "rmse_um") -> dict[tuple[str, str], tuple[bool, int, int]]:
    """Per (operator, specimen): (mean HDR < mean normal, seeds where HDR < normal, seeds)."""
    by_seed = {(r["operator"], r["specimen"], r["mode"], r["seed"]): r[value] for r in records}
    st = summarise(records, ("operator", "specimen", "mode"), value)
    out = {}
    for op in _operators_of(records):
        for s in _specimens_of(records):
            seeds = sorted({k[3] for k in by_seed if k[0] == op and k[1] == s})
            wins = sum(by_seed[(op, s, "hdr", k)] < by_seed[(op, s, "normal", k)] for k in seeds)
            out[(op, s)] = (st[(op, s, "hdr")].mean < st[(op, s, "normal")].mean, int(wins), len(seeds))
    return out


def _bold_pair(a: Stat, b: Stat, digits: int) -> tuple[str, str]:
    sa, sb = a.fmt(digits), b.fmt(digits)
    return (f"**{sa}**", sb) if a.mean < b.mean else (sa, f"**{sb}**")


def table1_markdown(records, settings: Settings | None = None, seconds: float | None = None,
                    title: str = "Table 1: HDR-SFF against normal SFF, every focus operator") -> str:
    """The Markdown tables of ``table1.md``: RMSE (µm and z-steps, whole frame and specimen mask),
    mean ± sd over seeds, the better of each HDR / normal pair in bold, the paper's screw values."""
    specs = _specimens_of(records)
    ops = _operators_of(records)
    seeds = sorted({r["seed"] for r in records})
    z_steps = {s: float(np.mean([r["z_step_um"] for r in records if r["specimen"] == s])) for s in specs}
    lines = [f"# {title}", ""]
    if settings is not None:
        lines.append(f"Settings: {settings.describe()}; seeds {', '.join(map(str, seeds))}.")
    lines.append("Slice spacing: " + ", ".join(f"{s} {z_steps[s]:.2f} µm" for s in specs) + ".")
    if seconds is not None:
        lines.append(f"Run time: {seconds:.0f} s.")
    lines += ["", "## Where HDR-SFF beats normal SFF (lower mean RMSE over seeds)", "",
              "| specimen | operators, whole frame | operators, specimen mask | runs (operator x seed), whole frame |",
              "|---|---|---|---|"]
    w_all, w_mask = table1_wins(records, "rmse_um"), table1_wins(records, "rmse_mask_um")
    for s in specs:
        a = sum(w_all[(o, s)][0] for o in ops)
        m = sum(w_mask[(o, s)][0] for o in ops)
        k = sum(w_all[(o, s)][1] for o in ops)
        n = sum(w_all[(o, s)][2] for o in ops)
        lines.append(f"| {s} | {a}/{len(ops)} | {m}/{len(ops)} | {k}/{n} |")
    lines.append("")
    for value, digits, title in (
        ("rmse_um", 1, "RMSE over the whole frame (eq. 6), µm, mean ± sd over seeds"),
        ("rmse_steps", 3, "RMSE over the whole frame, z-steps (paper's screw converted with 0.415 mm per step)"),
        ("rmse_mask_steps", 3, "RMSE over the specimen mask only, z-steps"),
    ):
        st = summarise(records, ("operator", "specimen", "mode"), value)
        wins = table1_wins(records, value)
        paper = value == "rmse_steps" and "screw" in specs
        lines += [f"## {title}", ""]
        head = ["operator"]
        if paper:
            head += ["paper HDR", "paper normal"]
        for s in specs:
            head += [f"{s} HDR", f"{s} normal"]
        head += ["HDR better (specimens; seeds)"]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        for op in ops:
            cells = [op]
            if paper:
                p = PAPER_TABLE1_MM.get(op) or PAPER_TABLE1_MM.get("GRAI" if op == "GRAT" else op)
                cells += [f"{p[0] / PAPER_Z_STEP_MM:.3f}", f"{p[1] / PAPER_Z_STEP_MM:.3f}"] if p else ["", ""]
            n_spec = n_seed = tot_seed = 0
            for s in specs:
                cells += list(_bold_pair(st[(op, s, "hdr")], st[(op, s, "normal")], digits))
                w, k, n = wins[(op, s)]
                n_spec += w
                n_seed += k
                tot_seed += n
            cells.append(f"{n_spec}/{len(specs)}; {n_seed}/{tot_seed}")
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)
