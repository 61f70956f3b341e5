"""Writing a reconstruction's outputs: the files of ``shared/spec/formats.md``.

:func:`write_outputs` writes depth.tiff, reliability.tiff, mask.png, all_in_focus.png, the surface
mesh, summary.json and report.html (each to a temporary name, renamed when complete, so an existing
result is never left half-overwritten), and on request the merged radiance and the tone-mapped
slices.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import io as hio
from .errors import HdrsffError


def _rounded(timings: dict) -> dict:
    return {k: round(v, 4) for k, v in dict(timings).items()}


def _to_uint(img: np.ndarray, bits: int) -> np.ndarray:
    vmax = (1 << bits) - 1
    out = np.clip(np.rint(np.asarray(img, np.float32) * vmax), 0, vmax)
    return out.astype(np.uint16 if bits > 8 else np.uint8)


def _write_hdr_extras(rec, out: Path, save_radiance: bool, save_tonemapped: bool) -> dict:
    import cv2

    paths = {}
    hdr = rec.hdr
    if hdr is None:
        return paths
    if save_radiance:
        if hdr.radiance is None:
            raise HdrsffError("save_radiance: the radiance was not kept (reconstruct(..., keep_radiance=True))")
        paths["radiance"] = out / "radiance.tiff"
        if hdr.alignment is not None:  # hdr.radiance is on each slice's own grid
            from .align import apply_alignment

            hdr.radiance = apply_alignment(hdr.radiance, hdr.alignment)
            hdr.saturated = apply_alignment(hdr.saturated.view(np.uint8), hdr.alignment, interpolation=0).astype(bool)
            hdr.alignment = None
        hio.write_tiff_stack(paths["radiance"], hdr.radiance,
                             description="hdrsff relative radiance per slice (z, y, x[, c])")
        d = out / "radiance"
        d.mkdir(exist_ok=True)
        for k, r in enumerate(hdr.radiance):
            rgb = np.dstack([r, r, r]) if r.ndim == 2 else r
            target = d / f"slice_{k:03d}.hdr"
            with hio.atomic_path(target) as tmp:
                if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[..., ::-1], np.float32)):
                    raise OSError(f"OpenCV could not write {target}")
        paths["radiance_hdr"] = d
    if save_tonemapped:
        d = out / "tonemapped"
        d.mkdir(exist_ok=True)
        for k, v in enumerate(hdr.display):
            hio.write_png(d / f"slice_{k:03d}.png", _to_uint(v, 8))
        paths["tonemapped"] = d
    return paths


MESH_FACES = 2_000_000
"""Largest surface mesh written by default (faces); denser depth maps are subsampled by stride."""


def write_outputs(rec, out_dir, *, save_radiance: bool = False,
                  save_tonemapped: bool = False, mesh: bool = True, mesh_format: str = "ply",
                  pixel_size_um: float | None = None, report: bool = True, x3p: bool = False,
                  max_faces: int | None = MESH_FACES, report_viewer: str = "builtin",
                  measure: bool = False) -> dict[str, Path]:
    """Write the reconstruction outputs of ``formats.md`` into ``out_dir``.

    Each file is written under a temporary name and renamed when complete, so an existing
    result is never left half-overwritten.  For HDR input, ``save_radiance`` also writes the
    merged radiance (``radiance.tiff``, float32 multi-page, and ``radiance/slice_NNN.hdr``,
    Radiance RGBE) and ``save_tonemapped`` the 8-bit slices SFF measured
    (``tonemapped/slice_NNN.png``).  ``mesh`` writes ``surface.<mesh_format>`` (ply, stl or obj;
    x, y, z in micrometres with ``pixel_size_um`` per pixel, coloured by the all-in-focus image,
    background masked out), ``x3p`` writes ``surface.x3p`` (ISO 5436-2) and ``report`` the
    self-contained ``report.html`` (its plots drawn by ``report_viewer``: ``"builtin"`` or ``"plotly"``,
    :data:`hdrsff.report.VIEWERS`); ``measure`` adds the specimen's ISO 25178-2 parameters
    (:func:`hdrsff.metrology.measure`, its plane removed) to ``summary.json`` and the report.
    ``pixel_size_um`` None: the stack's own (its metadata:
    :attr:`hdrsff.io.Stack.pixel_size_um`), else 1; ``params`` records it and where it came from.
    Returns the paths written.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise HdrsffError(f"{out}: cannot create the output folder ({e.strerror or e})") from None
    t0 = time.perf_counter()
    paths = {
        "depth": out / "depth.tiff",
        "reliability": out / "reliability.tiff",
        "mask": out / "mask.png",
        "reliable": out / "reliable.png",
        "all_in_focus": out / "all_in_focus.png",
        "summary": out / "summary.json",
    }
    bits = 16 if (rec.params.get("hdr") or np.dtype(rec.stack.dtype).itemsize > 1) else 8
    try:
        from concurrent.futures import ThreadPoolExecutor

        from ._threads import workers
        from .surface import write_height_tiff

        if pixel_size_um is not None:
            rec.params["pixel_size_from"] = "given"
        elif getattr(rec.stack, "pixel_size_um", None):
            pixel_size_um = rec.stack.pixel_size_um
            rec.params["pixel_size_from"] = rec.stack.pixel_size_from
        else:
            pixel_size_um = 1.0
            rec.params["pixel_size_from"] = "default (1 um: the stack's metadata gives none)"
        rec.params["pixel_size_um"] = pixel_size_um = float(pixel_size_um)

        def write_mesh_file():
            from .surface import mesh_arrays, write_mesh, write_surface_ply

            t1 = time.perf_counter()
            kw = dict(pixel_size_um=pixel_size_um, colour=rec.all_in_focus, mask=rec.mask, decimate=max_faces)
            target = out / f"surface.{mesh_format}"
            if mesh_format == "ply":  # NumPy writer: no trimesh import on the default path
                done = write_surface_ply(target, rec.depth, **kw)
            else:
                done = write_mesh(mesh_arrays(rec.depth, **kw).to_trimesh(), target, format=mesh_format)
            rec.timings["mesh"] = time.perf_counter() - t1
            return {"surface": done}

        def write_x3p_file():
            from .surface import write_x3p

            return {"x3p": write_x3p(out / "surface.x3p", rec.depth, pixel_size_um=pixel_size_um, mask=rec.mask)}

        early = dict(rec.timings)  # before the jobs time themselves in
        metro = None
        if measure:  # ISO 25178-2 parameters of the specimen's surface, its plane removed
            from .metrology import measure as measure_surface

            t1 = time.perf_counter()
            try:
                metro = measure_surface(rec.depth, pixel_size_um, rec.mask, form="plane", curve_points=101)
            except ValueError:  # no specimen pixel to measure
                metro = None
            rec.timings["measure"] = time.perf_counter() - t1

        def report_page():
            # rendered while the files are written (its timings and summary sections are put in
            # once those are known, hdrsff.report.finish_report); the summary's statistics are
            # computed here, once
            from .report import report_template

            t1 = time.perf_counter()
            summary = rec.summary(early)
            if metro is not None:
                summary["metrology"] = metro
            hdr = rec.hdr
            page = report_template(
                depth_um=rec.depth, all_in_focus=rec.all_in_focus, reliability=rec.reliability, mask=rec.mask,
                z_um=rec.stack.z, params=rec.params, timings=early, summary=summary,
                pixel_size_um=pixel_size_um, response=None if hdr is None else hdr.response,
                bracket=None if hdr is None else hdr.thumbnail,
                exposures_s=None if hdr is None else hdr.exposures_s[rec.stack.reference_index],
                viewer=report_viewer,
            )
            return page, summary, time.perf_counter() - t1

        # the files are independent, and their encoders (zlib, PNG, NumPy) release the GIL: write them at
        # once -- the report page on one thread, the maps (depth.tiff first: what a user waits for) and
        # then the mesh on the other
        jobs = [
            lambda: write_height_tiff(paths["depth"], rec.depth, pixel_size_um),  # float32 um, with the pixel size
            lambda: hio.write_tiff(paths["reliability"], rec.reliability, description="hdrsff reliability (dB)"),
            lambda: hio.write_png(paths["mask"], np.where(rec.mask, 255, 0).astype(np.uint8)),
            # the pixels whose depth passed every test (the reliability threshold and the gates); the others
            # were filled: for measurements on measured pixels only (hdrsff measure --mask reliable.png)
            lambda: hio.write_png(paths["reliable"], np.where(rec.result.reliable, 255, 0).astype(np.uint8)),
            lambda: hio.write_png(paths["all_in_focus"], _to_uint(rec.all_in_focus, bits)),
            lambda: _write_hdr_extras(rec, out, save_radiance, save_tonemapped),
        ] + ([write_mesh_file] if mesh else []) + ([write_x3p_file] if x3p else [])
        with ThreadPoolExecutor(workers()) as ex:
            page_job = ex.submit(report_page) if report else None
            futures = [ex.submit(job) for job in jobs]
            for fut in futures:
                got = fut.result()
                if isinstance(got, dict):
                    paths.update(got)
            rec.timings["write"] = time.perf_counter() - t0
            if page_job is not None:
                page, summary, secs = page_job.result()  # its statistics; the timings as they are now
                summary["timings_s"] = _rounded(rec.timings)
            else:
                summary = rec.summary()
                if metro is not None:
                    summary["metrology"] = metro
            summary["outputs"] = {k: p.name for k, p in paths.items()}
            if rec.hdr is not None and rec.hdr.response is not None:
                summary["response_log_exposure"] = rec.hdr.response.log_exposure.tolist()
            hio.write_json(paths["summary"], summary)
            if page_job is not None:
                from .report import finish_report, write_page

                t1 = time.perf_counter()
                paths["report"] = write_page(out / "report.html", finish_report(page, rec.timings, summary))
                rec.timings["report"] = secs + time.perf_counter() - t1
    except OSError as e:
        raise HdrsffError(f"{out}: cannot write outputs ({e.strerror or e})") from None
    return paths
