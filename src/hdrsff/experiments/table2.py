"""The paper's Table 2: RMSE (eq. 6) of HDR-SFF after each registered tone mapper, with SML (the
paper's operator), on the simulator's specimens over several seeds, beside the plain-SFF baseline
of the same trials (``hdrsff experiment table2``).

Reference: ``shared/paper/hdr_sff_paper.txt``, "Experimental results", Table 2 (metal screw).
:func:`tonemapped_grey` tone-maps an HDR stage's radiance again with another tone mapper,
:func:`table2_records` computes the records, :func:`table2_rows` ranks the tone mappers and
:func:`table2_markdown` writes ``table2.md`` beside the paper's values (:data:`PAPER_TABLE2_MM`).
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from .summary import _per_seed_mean_over_specimens, _specimens_of, summarise
from .trials import EXPERIMENT_SPECIMENS, Settings, _seeds, _Ticks, _trials, depth_map, score

PAPER_TABLE2_MM: dict[str, tuple[str, float]] = {
    "local": ("OURs", 0.1368), "ashikhmin": ("AshikhminTMO", 0.2000), "drago": ("DragoTMO", 0.2225),
    "durand": ("DurandTMO", 0.1822), "ferwerda": ("FerwerdaTMO", 0.1917), "krawczyk": ("KrawczykTMO", 0.1853),
    "logarithmic": ("LogarithmicTMO", 0.1781), "mertens": ("MertensTMO", 0.1789), "global-sgb": ("GlobalSGB", 0.2377),
    "global-pow-sgb": ("GlobalPow SGB", 0.2064), "normalize": ("NormalizeTMO", 0.1787),
    "reinhard-bilateral": ("ReinhardBilTMO", 0.1841), "reinhard": ("ReinhardTMO", 0.1816),
    "schlick": ("SchlickTMO", 0.2311), "tumblin-rushmeier": ("TumblinRushmeierTMO", 0.1822),
    "ward-global": ("WardGlobalTMO", 0.1831), "ward-histogram": ("WardHistAdjTMO", 0.1789),
}
"""Paper Table 2 (metal screw, SML): registered tone-mapper name -> (the paper's name, RMSE in mm).
``none`` (focus on log radiance) is hdrsff's own and has no paper row."""

_ABSOLUTE_WARNING = ".*expects absolute luminance.*"


def tonemapped_grey(stack, hdr, name: str) -> np.ndarray:
    """The grey images SFF measures after tone mapper ``name``, reusing an HDR stage's radiance.

    Does what :func:`hdrsff.pipeline.hdr_stage` does after its merge (``tonemap_stack`` on the
    merged radiance; for a ``"bracket"`` operator -- Mertens -- on the LDR brackets re-read from
    ``stack``) and then :func:`hdrsff.pipeline.hdr_focus_images`, so the calibration and the
    merge are not repeated per tone mapper.  The test suite checks that the result equals
    ``load_focus_stack(stack, tonemap=name, response=hdr.response).grey``.
    """
    import warnings

    from ..pipeline import hdr_focus_images
    from ..tonemap import get as get_tonemapper
    from ..tonemap import tonemap_stack

    kw = {}
    if get_tonemapper(name).kind == "bracket":
        kw = {"brackets": np.stack([np.stack(frames) for _, frames in stack.iter_slices()]),
              "exposures_s": np.asarray(stack.exposures, np.float64)}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_ABSOLUTE_WARNING, category=UserWarning)
        display = tonemap_stack(hdr.radiance, name, **kw)
    grey, _ = hdr_focus_images(dataclasses.replace(hdr, display=display), name)
    return grey


def table2_records(specimens=EXPERIMENT_SPECIMENS, seeds=3, tonemappers=None, settings: Settings | None = None, *,
                   operator: str = "SML", workdir=None, progress=None) -> list[dict]:
    """RMSE of HDR-SFF after each tone mapper (Table 2), with ``operator`` (default SML, the paper's).

    Per specimen and seed: :func:`acquire` once, the HDR stage once (calibration, merge and the
    default tone mapper), then every other tone mapper on the same radiance
    (:func:`tonemapped_grey`) followed by the focus volume and depth.  A record with
    ``mode="normal"`` and ``tonemap=""`` holds the plain-SFF baseline of the same trial.

    Returns
    -------
    list of dict
        One record per (specimen, seed, tone mapper) with the fields of :func:`score` and
        ``specimen``, ``seed``, ``mode`` (``"hdr"``), ``tonemap``, ``operator``, ``seconds``
        (tone mapping + focus + depth).
    """
    from ..pipeline import DEFAULT_TONEMAP, load_focus_stack
    from ..tonemap import TONEMAPPERS
    from ..tonemap import get as get_tonemapper

    settings = settings or Settings()
    seeds = _seeds(seeds)
    tms = [get_tonemapper(t).name for t in (tonemappers or TONEMAPPERS)]
    op = str(operator).upper()
    ticks = _Ticks(progress, len(specimens) * len(seeds) * (2 + len(tms)))
    rows = []
    for spec, seed, trial in _trials(specimens, seeds, settings, workdir, ticks):
        t0 = time.perf_counter()
        fs = load_focus_stack(trial.hdr_stack, tonemap=DEFAULT_TONEMAP)
        t_default = time.perf_counter() - t0
        plain = load_focus_stack(trial.plain_stack).grey
        d = depth_map(plain, trial.z_um, op, window=settings.window, hdr=False)
        rows.append({"specimen": spec, "seed": seed, "mode": "normal", "tonemap": "", "operator": op,
                     **score(d, trial), "seconds": 0.0})
        ticks.advance()
        for tm in tms:
            ticks.show(f"{spec} seed {seed}: {tm}")
            t0 = time.perf_counter()
            grey = fs.grey if tm == DEFAULT_TONEMAP else tonemapped_grey(trial.hdr_stack, fs.hdr, tm)
            d = depth_map(grey, trial.z_um, op, window=settings.window)
            secs = time.perf_counter() - t0 + (t_default if tm == DEFAULT_TONEMAP else 0.0)
            rows.append({"specimen": spec, "seed": seed, "mode": "hdr", "tonemap": tm, "operator": op,
                         **score(d, trial), "seconds": secs})
            ticks.advance()
        ticks.show(f"{spec} seed {seed}: done")
    return rows


def table2_rows(records, value: str = "rmse_um") -> list[dict]:
    """``table2.csv``: ``tonemap``, the mean over seeds of ``value`` per specimen (µm by default),
    ``mean_steps`` (mean over specimens of the z-step RMSE), ``mean_mask_steps`` (the same over
    the specimen masks) and ``rank`` by ``mean_steps`` (plain-SFF baseline records are left out)."""
    hdr = [r for r in records if r["mode"] == "hdr"]
    st = summarise(hdr, ("tonemap", "specimen"), value)
    steps = summarise(hdr, ("tonemap", "specimen"), "rmse_steps")
    mask_steps = summarise(hdr, ("tonemap", "specimen"), "rmse_mask_steps")
    specs = _specimens_of(hdr)
    rows = []
    for tm in dict.fromkeys(r["tonemap"] for r in hdr):
        row = {"tonemap": tm}
        for s in specs:
            row[s] = st[(tm, s)].mean
        row["mean_steps"] = float(np.mean([steps[(tm, s)].mean for s in specs]))
        row["mean_mask_steps"] = float(np.mean([mask_steps[(tm, s)].mean for s in specs]))
        rows.append(row)
    order = sorted(range(len(rows)), key=lambda i: rows[i]["mean_steps"])
    for rank, i in enumerate(order, 1):
        rows[i]["rank"] = rank
    return [rows[i] for i in order]


def table2_markdown(records, settings: Settings | None = None, seconds: float | None = None) -> str:
    """The Markdown table of ``table2.md``: tone mappers ranked by the mean z-step RMSE over
    specimens (mean ± sd over seeds), per-specimen RMSE in µm, and the paper's value and rank."""
    hdr = [r for r in records if r["mode"] == "hdr"]
    base = [r for r in records if r["mode"] == "normal"]
    specs = _specimens_of(hdr)
    seeds = sorted({r["seed"] for r in hdr})
    op = hdr[0]["operator"] if hdr else "SML"
    st = summarise(hdr, ("tonemap", "specimen"), "rmse_um")
    overall = _per_seed_mean_over_specimens(hdr, "tonemap")
    rows = table2_rows(records)
    paper_rank = {k: i for i, k in enumerate(sorted(PAPER_TABLE2_MM, key=lambda k: PAPER_TABLE2_MM[k][1]), 1)}
    lines = [f"# Table 2: RMSE of the reconstruction after each tone mapper ({op})", ""]
    if settings is not None:
        lines.append(f"Settings: {settings.describe()}; seeds {', '.join(map(str, seeds))}.")
    if seconds is not None:
        lines.append(f"Run time: {seconds:.0f} s.")
    lines += ["Ranked by the mean over specimens of the whole-frame RMSE in z-steps; per-specimen columns in µm; "
              "mean ± sd over seeds. Paper: metal screw, mm (rank among its 17).", ""]
    overall_mask = _per_seed_mean_over_specimens(hdr, "tonemap", "rmse_mask_steps")
    head = ["rank", "tone mapper", "paper (mm)", "paper rank", *(f"{s} (µm)" for s in specs), "mean (z-steps)",
            "mean, mask (z-steps)", "rank, mask"]
    mask_rank = {r["tonemap"]: i for i, r in enumerate(sorted(rows, key=lambda r: r["mean_mask_steps"]), 1)}
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    best = {s: min(rows, key=lambda r: r[s])["tonemap"] for s in specs}
    for r in rows:
        tm = r["tonemap"]
        p = PAPER_TABLE2_MM.get(tm)
        name = tm if p is None else f"{tm} ({p[0]})"
        cells = [str(r["rank"]), name, f"{p[1]:.4f}" if p else "—", str(paper_rank[tm]) if p else "—"]
        for s in specs:
            c = st[(tm, s)].fmt(1)
            cells.append(f"**{c}**" if best[s] == tm else c)
        cells += [overall[tm].fmt(3), overall_mask[tm].fmt(3), str(mask_rank[tm])]
        lines.append("| " + " | ".join(cells) + " |")
    if base:
        sb = summarise(base, ("specimen",), "rmse_um")
        ob = _per_seed_mean_over_specimens(base, "mode")["normal"]
        obm = _per_seed_mean_over_specimens(base, "mode", "rmse_mask_steps")["normal"]
        cells = ["—", "*normal SFF (no HDR, auto exposure)*", "—", "—", *(sb[(s,)].fmt(1) for s in specs), ob.fmt(3),
                 obm.fmt(3), "—"]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)
