"""``hdrsff mosaic``: reconstruct every tile as a Dask task, register, blend, write OME-Zarr and a report.

:func:`run_mosaic` chains :mod:`.manifest` (the tiles), :mod:`.tasks` (the response calibrated once,
one task per tile), :mod:`.register` (XY from the overlaps), :mod:`.blend` (z offsets, feathered
reliability-weighted blending) and :mod:`.zarr_out`.  Each finished tile is kept in ``OUT/tiles/``
(``<name>.npz``, written atomically) as it arrives, so that ``resume`` reuses it; a tile that fails
on bad input is skipped, named in the summary and left as a hole.
"""
from __future__ import annotations

import html
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import HdrsffError
from ..io import atomic_path, write_json
from .blend import (blend_tiles, edge_overlaps, feather, fit_z_offsets, integer_positions, overlap_differences,
                    reliability_weight, seam_steps)
from .manifest import TileSpec, load_tile, read_mosaic
from .register import register_tiles
from .tasks import TileResult, calibrate_responses, load_responses, reconstruct_tile, run_tiles, save_responses
from .zarr_out import write_ome_zarr

__all__ = ["MosaicResult", "run_mosaic", "prepare_out", "MAX_SHIFT_PX"]

MAX_SHIFT_PX = 12
"""Default largest stage error (pixels, per axis, between two neighbours) the registration searches."""


@dataclass
class MosaicResult:
    """The blended field maps (float32; height NaN in holes), per-tile placement, and the summary."""

    height: np.ndarray
    all_in_focus: np.ndarray
    reliability: np.ndarray
    coverage: np.ndarray
    positions: np.ndarray  # (N, 2) registered float (y, x) pixels, field coordinates
    placed: np.ndarray     # (N, 2) integer pixels where each tile was blended
    offsets_um: np.ndarray
    tiles: list = field(default_factory=list)  # TileResult per tile
    summary: dict = field(default_factory=dict)


def prepare_out(out, *, resume: bool = False, overwrite: bool = False) -> Path:
    """The output folder, created; an existing non-empty one is refused unless ``resume`` (reuse its
    finished tiles) or ``overwrite`` (recompute and replace)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise HdrsffError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (resume or overwrite):
        raise HdrsffError(f"{out}: folder exists and is not empty (use --resume to reuse its finished tiles, "
                          f"or --overwrite)")
    try:
        (out / "tiles").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise HdrsffError(f"{out}: cannot create the output folder ({e.strerror or e})") from None
    return out


def _save_tile(out: Path, spec: TileSpec, r: TileResult) -> None:
    """A finished tile's arrays in ``out/tiles/<name>.npz`` (atomically), with its manifest rows."""
    with atomic_path(out / "tiles" / f"{spec.name}.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, depth=r.depth, reliability=r.reliability, all_in_focus=r.all_in_focus,
                     lines=np.asarray(spec.lines), summary=json.dumps(r.summary), seconds=r.seconds)


def _load_tile_cache(out: Path, spec: TileSpec) -> TileResult | None:
    """The tile kept by an earlier run (None when absent, unreadable or of other manifest rows)."""
    p = out / "tiles" / f"{spec.name}.npz"
    if not p.is_file():
        return None
    try:
        with np.load(p) as z:
            if tuple(z["lines"].tolist()) != spec.lines:
                return None
            return TileResult(spec.name, True, depth=z["depth"], reliability=z["reliability"],
                              all_in_focus=z["all_in_focus"], summary=json.loads(str(z["summary"])),
                              seconds=float(z["seconds"]))
    except (OSError, ValueError, KeyError):
        return None


def _stage_pixels(specs, pixel_um: float) -> np.ndarray:
    """The commanded top-left (y, x) of every tile in whole pixels, the first row/column at 0."""
    yx = np.array([[s.y_um, s.x_um] for s in specs], np.float64) / float(pixel_um)
    return np.rint(yx - yx.min(0)).astype(int)


def _first_stack(specs):
    for s in specs:
        try:
            return load_tile(s)
        except HdrsffError:
            continue
    raise HdrsffError(f"{specs[0].manifest}: no tile of the mosaic could be read")


def run_mosaic(manifest, out, *, pixel_um: float | None = None, client=None, options=None, resume: bool = False,
               overwrite: bool = False, response=None, response_method: str = "debevec",
               max_shift_px: int = MAX_SHIFT_PX, on_tile=None, report: bool = True) -> MosaicResult:
    """Reconstruct the mosaic of ``manifest`` (a CSV mosaic manifest or a folder of OME-TIFF stacks,
    :func:`~.manifest.read_mosaic`) into ``out`` (see the module docstring).

    ``pixel_um``: the pixel size on the specimen (µm; default the stacks' metadata); ``client``: a
    Dask client (None: every tile here, in turn); ``options``: the
    :class:`~hdrsff.options.ReconstructOptions` of every tile; ``on_tile(index, TileResult)``: called
    as each tile finishes.
    """
    t0 = time.perf_counter()
    specs = read_mosaic(manifest)
    out = prepare_out(out, resume=resume, overwrite=overwrite)
    first = _first_stack(specs)
    pixel_um = float(pixel_um or first.pixel_size_um or 0) or None
    if pixel_um is None:
        raise HdrsffError(f"{manifest}: the stacks give no pixel size: give it with --pixel-size UM")
    z_step = float(np.median(np.diff(first.z)))
    shape = (first.height, first.width)
    results: list[TileResult | None] = [None] * len(specs)
    if resume:
        for i, s in enumerate(specs):
            results[i] = _load_tile_cache(out, s)
    todo = [i for i, r in enumerate(results) if r is None]
    t_cal = time.perf_counter()
    saved = load_responses(out / "tiles" / "responses.npz") if resume else None
    if saved is not None:
        responses, used = saved, {}
    else:
        responses, used = calibrate_responses(specs, response_method, response)
        save_responses(out / "tiles" / "responses.npz", responses)
    t_cal = time.perf_counter() - t_cal

    def done(j, r):
        i = todo[j]
        if r.ok and r.depth.shape != shape:
            r = TileResult(r.name, False, error=f"{r.name} ({specs[i].rows}): {r.depth.shape[1]} x {r.depth.shape[0]} "
                                                f"px, but the mosaic's tiles are {shape[1]} x {shape[0]}")
        if r.ok:
            _save_tile(out, specs[i], r)
        results[i] = r
        if on_tile:
            on_tile(i, r)

    t_rec = time.perf_counter()
    run_tiles(client, reconstruct_tile, [specs[i] for i in todo], responses, options, on_done=done)
    t_rec = time.perf_counter() - t_rec

    t_st = time.perf_counter()
    nominal = _stage_pixels(specs, pixel_um)
    ok = [r.ok for r in results]
    if not any(ok):
        raise HdrsffError(f"{manifest}: every tile failed; the first: {results[0].error}")
    aif = [r.all_in_focus if r.ok else None for r in results]
    positions, pairs = register_tiles(aif, nominal, max_shift=max_shift_px)
    ip, _ = integer_positions(positions)
    tiles = [dict(depth=r.depth, reliability=r.reliability, all_in_focus=r.all_in_focus) if r.ok else None
             for r in results]
    weights = [feather(shape) * reliability_weight(t["reliability"]) if t else None for t in tiles]
    diffs = overlap_differences([t["depth"] if t else None for t in tiles], weights, ip, shape)
    offsets = fit_z_offsets(len(specs), diffs, present=ok)
    steps = seam_steps(diffs, offsets)[edge_overlaps(diffs, ip, shape)] if diffs else np.zeros(0)
    field_shape = tuple(int(v) for v in ip.max(0) + shape)
    height, all_in_focus, reliability, coverage = blend_tiles(tiles, ip, offsets, field_shape)
    t_st = time.perf_counter() - t_st

    summary = _summary(specs, results, nominal, positions, ip, offsets, pairs, diffs, steps, z_step, pixel_um,
                       field_shape, height, responses, used,
                       dict(calibrate=t_cal, tiles=t_rec, stitch=t_st))
    t_w = time.perf_counter()
    write_ome_zarr(out / "mosaic.ome.zarr", {"height": height, "all_in_focus": all_in_focus,
                                             "reliability": reliability}, pixel_um,
                   attrs=dict(units=dict(height="micrometer", reliability="dB"), failed_tiles=summary["failed_tiles"]))
    summary["timings_s"]["write"] = round(time.perf_counter() - t_w, 3)
    summary["timings_s"]["total"] = round(time.perf_counter() - t0, 3)
    write_json(out / "summary.json", summary)
    if report:
        _write_report(out / "report.html", summary, height, all_in_focus, ip, shape, specs, ok)
    return MosaicResult(height, all_in_focus, reliability, coverage, positions, ip, offsets, results, summary)


def _summary(specs, results, nominal, positions, ip, offsets, pairs, diffs, steps, z_step, pixel_um, field_shape,
             height, responses, used, timings) -> dict:
    """The content of the mosaic's ``summary.json``."""
    from .._version import __version__

    rms = float(np.sqrt(np.mean(steps ** 2))) if len(steps) else None
    return {
        "hdrsff_version": __version__,
        "manifest": str(specs[0].manifest),
        "field_px": list(field_shape),
        "pixel_um": pixel_um,
        "z_step_um": z_step,
        "tiles": [{
            "name": s.name, "x_um": s.x_um, "y_um": s.y_um, "ok": r.ok, "error": r.error,
            "nominal_px": nominal[i].tolist(), "registered_px": [round(float(v), 3) for v in positions[i]],
            "placed_px": ip[i].tolist(), "z_offset_um": round(float(offsets[i]), 4),
            "seconds": round(r.seconds, 3), **({"result": r.summary} if r.ok else {}),
        } for i, (s, r) in enumerate(zip(specs, results))],
        "failed_tiles": [r.name for r in results if not r.ok],
        "errors": [r.error for r in results if not r.ok],
        "registration": [{"a": specs[p.a].name, "b": specs[p.b].name, "shift_px": [round(p.dy, 3), round(p.dx, 3)],
                          "ncc": round(p.ncc, 4), "used": p.used} for p in pairs],
        "seams": {"overlaps": len(diffs), "side_overlaps": len(steps), "step_rms_um": rms,
                  "step_rms_z_steps": None if rms is None else rms / z_step,
                  "step_max_um": float(np.max(np.abs(steps))) if len(steps) else None},
        "hole_fraction": float(np.isnan(height).mean()),
        "responses": [{"bracket_s": list(k[1]), "dtype": k[0], "calibrated_on": used.get(k, []),
                       "method": None if v is None else v.method} for k, v in responses.items()],
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }


def _write_report(path: Path, summary: dict, height, aif, ip, shape, specs, ok) -> None:
    """A self-contained ``report.html``: the height map and all-in-focus image with the tile outlines
    (failed tiles in red), the seams, the failed tiles and the per-tile table."""
    from ..report import _png_uri, colorize

    finite = height[np.isfinite(height)]
    lo, hi = (np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0))
    hi = max(float(hi), float(lo) + 1e-6)
    H, W = height.shape
    rects = "".join(
        f'<rect x="{x}" y="{y}" width="{shape[1]}" height="{shape[0]}" fill="none" '
        f'stroke="{"#0f0" if good else "#f00"}" stroke-width="{max(1, W // 400)}"/>'
        for (y, x), good in zip(ip.tolist(), ok))

    def pic(img, title):
        return (f'<figure><figcaption>{title}</figcaption><svg viewBox="0 0 {W} {H}" width="{min(W, 800)}">'
                f'<image href="{img}" width="{W}" height="{H}"/>{rects}</svg></figure>')

    seams = summary["seams"]
    rows = "".join(f"<tr><td>{html.escape(t['name'])}</td><td>{t['x_um']:g}</td><td>{t['y_um']:g}</td>"
                   f"<td>{'ok' if t['ok'] else html.escape(t['error'] or 'failed')}</td>"
                   f"<td>{t['registered_px'][0]:.2f}, {t['registered_px'][1]:.2f}</td>"
                   f"<td>{t['z_offset_um']:.3f}</td><td>{t['seconds']:.2f}</td></tr>" for t in summary["tiles"])
    text = (f"<!doctype html><meta charset='utf-8'><title>hdrsff mosaic</title><body style='font-family:sans-serif'>"
            f"<h1>Mosaic: {len(specs)} tiles, {W} x {H} px at {summary['pixel_um']:g} µm</h1>"
            f"<p>Seam step RMS {seams['step_rms_um'] if seams['step_rms_um'] is None else round(seams['step_rms_um'], 3)} µm "
            f"over the {seams['side_overlaps']} side overlaps; failed tiles: {html.escape(', '.join(summary['failed_tiles']) or 'none')}; "
            f"holes {100 * summary['hole_fraction']:.2f} % of the field.</p>"
            f"{pic(_png_uri(colorize(height, float(lo), float(hi))), f'Height {lo:.1f} .. {hi:.1f} µm')}"
            f"{pic(_png_uri((np.clip(aif, 0, 1) * 255).astype(np.uint8)), 'All-in-focus')}"
            f"<table border=1 cellspacing=0><tr><th>tile</th><th>x µm</th><th>y µm</th><th>status</th>"
            f"<th>registered (y, x) px</th><th>z offset µm</th><th>s</th></tr>{rows}</table></body>")
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
