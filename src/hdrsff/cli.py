"""The ``hdrsff`` command line: a thin layer over :mod:`hdrsff.pipeline`.

Errors in the user's input end in one line on stderr naming the file (and row) and the
problem, with a non-zero exit status and no traceback.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.markup import escape

from .errors import HdrsffError

MIN_SLICES = 3  # hdrsff.io.MIN_SLICES (the same number; importing io here would load NumPy for `--help`)

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="HDR shape-from-focus for optical microscopy.",
    pretty_exceptions_enable=False,
)
err = Console(stderr=True, highlight=False)
out = Console(highlight=False)


@app.command()
def reconstruct(
    stack: Path = typer.Argument(..., help="CSV manifest, folder of images, or multi-page TIFF."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="Output folder (created if needed)."),
    focus: str = typer.Option("SML", "--focus", help="Focus-measure operator (see `hdrsff operators`)."),
    window: int = typer.Option(9, "--window", help="Focus-measure window side in pixels (odd)."),
    method: str = typer.Option("pixel", "--method", help="Depth method: pixel | quadtree."),
    aggregation: str = typer.Option("edge", "--aggregation", help="Focus window: edge (edge-aware) | box."),
    interpolation: str = typer.Option("gauss", "--interp", help="Sub-slice interpolation: gauss | parabola | none."),
    median: int = typer.Option(0, "--median", help="Median filter side for the depth map (0 = off)."),
    threshold_db: Optional[float] = typer.Option(None, "--threshold-db", help="Reliability threshold in dB."),
    z_step: Optional[float] = typer.Option(None, "--z-step", help="Slice spacing in micrometres (folder/TIFF input)."),
    glob: Optional[str] = typer.Option(None, "--glob", help="Folder input: only images matching this pattern."),
    bracket: Optional[int] = typer.Option(None, "--bracket", help="Folder input: N consecutive images per z (EXIF exposures); default: the cycle the EXIF exposure times repeat, else 1."),
    align: bool = typer.Option(True, "--align/--no-align", help="Register the slices onto the middle one (stage drift, focus breathing); --no-align for a stack known to be registered."),
    segment: bool = typer.Option(True, "--segment/--no-segment", help="Segment the specimen (mask.png)."),
    grabcut: bool = typer.Option(False, "--grabcut", help="Refine the specimen mask with GrabCut."),
    align_model: str = typer.Option("similarity", "--align-model", help="translation | scale | similarity | affine."),
    align_still_px: Optional[float] = typer.Option(None, "--align-still-px", help="A stack that a quick registration (at 256 px) finds moving by no more than this many pixels is not resampled (default 0.2); 0 = always align."),
    tonemap: str = typer.Option("local", "--tonemap", help="Tone mapper for HDR brackets (see `hdrsff tonemappers`)."),
    response: Optional[Path] = typer.Option(None, "--response", help="Saved response curve CSV (skip calibration)."),
    response_method: str = typer.Option("debevec", "--response-method", help="debevec | robertson | mitsunaga | slope (brackets 3 stops apart) | auto (slope unless it misfits the data)."),
    save_radiance: bool = typer.Option(False, "--save-radiance", help="Also write the merged radiance (HDR input)."),
    save_tonemapped: bool = typer.Option(False, "--save-tonemapped", help="Also write the 8-bit tone-mapped slices."),
    pixel_size: Optional[float] = typer.Option(None, "--pixel-size", help="Pixel size on the specimen in micrometres (mesh, x3p, report); default: the stack's metadata (OME PhysicalSizeX, ImageJ resolution, OME-Zarr scale), else 1."),
    mesh_format: str = typer.Option("ply", "--mesh-format", help="Surface mesh format: ply | stl | obj."),
    no_mesh: bool = typer.Option(False, "--no-mesh", help="Do not write the surface mesh."),
    x3p: bool = typer.Option(False, "--x3p", help="Also write surface.x3p (ISO 5436-2) for metrology software."),
    no_report: bool = typer.Option(False, "--no-report", help="Do not write report.html."),
    measure_surface: bool = typer.Option(False, "--measure", help="Add the specimen's ISO 25178-2 parameters (Sa, Sq, Sp, Sv, Sz, Ssk, Sku, Sdq, Sdr; its plane removed) to summary.json and report.html."),
    report_viewer: str = typer.Option("builtin", "--report-viewer", help="What draws report.html's plots: builtin (a small WebGL/SVG viewer inlined, ~17 kB) | plotly (plotly.js inlined, ~4.8 MB more: hover read-outs, zoom boxes, image export)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    fast: bool = typer.Option(False, "--fast", help="The fastest reconstruction that is still more accurate than the OpenCV pipeline: streamed, focus on the log of the merged luminance in the operator's box, the three-point running peak, no registration, segmentation, mesh or report (docs/performance.md)."),
    follow: bool = typer.Option(False, "--follow", help="Process the slices as they are written (a growing manifest, or a folder with --z-step) and finish when --slices have arrived or nothing new came for --follow-timeout s. Implies --stream."),
    stream: bool = typer.Option(False, "--stream", help="Streaming reconstruction: every slice processed once as it is read, memory independent of the number of slices (no segmentation; see --stream-depth). It takes --aggregation, --interp, --median, --threshold-db and --response-method, and refuses the options it does not have (--method quadtree, --tonemap other than local, --grabcut, --align-still-px, --save-radiance, --save-tonemapped)."),
    stream_depth: str = typer.Option("running", "--stream-depth", help="--stream/--follow: running (per-pixel running state, memory independent of the number of slices: the batch's adaptive peak fit, reliability and bimodality test on 5 neighbours kept on each side) | fast (the running state with the three-point fit and the peak-to-mean reliability: least work, less accurate) | batch (the focus maps kept, then the batch depth estimator and segmentation: about the defaults' accuracy, ~1 s more after the last slice, memory growing with the slices)."),
    slices: Optional[int] = typer.Option(None, "--slices", help="--follow: number of slices to expect."),
    follow_timeout: float = typer.Option(10.0, "--follow-timeout", help="--follow: seconds without a new image that end the stack."),
):
    """Reconstruct depth, reliability and the all-in-focus image from a focal stack."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from . import pipeline

    from .options import ReconstructOptions

    if out_dir.exists() and not out_dir.is_dir():
        raise HdrsffError(f"{out_dir}: exists and is not a folder (--out must be a folder)")
    # the options of the outputs and of --follow, checked before the stack is read (not after the work)
    if mesh_format not in ("ply", "stl", "obj"):
        raise HdrsffError(f"--mesh-format must be ply, stl or obj, not {mesh_format!r}")
    if report_viewer not in ("builtin", "plotly"):
        raise HdrsffError(f"--report-viewer must be builtin or plotly, not {report_viewer!r}")
    if pixel_size is not None and not 0 < pixel_size < float("inf"):
        raise HdrsffError(f"--pixel-size must be a positive number of micrometres, got {pixel_size}")
    if slices is not None and slices < MIN_SLICES:
        raise HdrsffError(f"--slices must be at least {MIN_SLICES} (shape from focus needs {MIN_SLICES}), got {slices}")
    if not 0 < follow_timeout < float("inf"):
        raise HdrsffError(f"--follow-timeout must be a positive number of seconds, got {follow_timeout}")
    streaming = follow or stream or fast
    if fast:  # what the fast preset does not write
        no_mesh = no_report = True
    opts = ReconstructOptions(
        focus=focus, window=window, method=method, aggregation=aggregation, interpolation=interpolation,
        median=median, threshold_db=threshold_db, z_step=z_step, pattern=glob,
        bracket=(bracket or 1) if follow else bracket, tonemap=tonemap, align=align, align_model=align_model,
        segment=segment, grabcut=grabcut, response=response, response_method=response_method,
        keep_radiance=save_radiance, stream_depth=stream_depth,
        **({} if align_still_px is None else {"align_still_px": align_still_px or None}),
    )
    if fast:
        opts = opts.fast_preset()
    if streaming:
        opts.stream_refusals(save_radiance=save_radiance, save_tonemapped=save_tonemapped,
                             align_still_px_given=align_still_px is not None)
        opts.checked_stream()
    else:
        opts.checked_batch()
    _preload(report=not no_report, mesh=not no_mesh and mesh_format != "ply")
    with Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=err, transient=True, disable=quiet or not err.is_terminal,  # no bar (and no blank line) in logs
    ) as bar:
        task = bar.add_task("reading + focus", total=None)

        def progress(stage, done, total):
            bar.update(task, description=stage, completed=done, total=total)

        if streaming:
            from . import stream as streams
            from .response import Response

            if response is not None:
                opts = opts.replace(response=Response.from_csv(response))
            if follow:
                src = streams.follow(stack, z_step=z_step, bracket=opts.bracket, pattern=glob, slices=slices,
                                     timeout_s=follow_timeout)
                rec = streams.reconstruct_stream(src, opts, progress=progress, source=stack)
            else:
                rec = streams.reconstruct_stack(stack, opts, progress=progress)
        else:
            rec = pipeline.reconstruct(stack, opts, progress=progress)
        bar.update(task, description="writing")
        paths = pipeline.write_outputs(rec, out_dir, save_radiance=save_radiance, save_tonemapped=save_tonemapped,
                                       mesh=not no_mesh, mesh_format=mesh_format, pixel_size_um=pixel_size,
                                       report=not no_report, x3p=x3p, report_viewer=report_viewer,
                                       measure=measure_surface)
    if not quiet:
        s = rec.summary()["result"]
        out.print(
            f"depth {s['depth_um']['min']:.2f} .. {s['depth_um']['max']:.2f} µm, "
            f"{100 * s['reliable_fraction']:.1f} % reliable; wrote {len(paths)} files to {out_dir}"
        )


def _preload(*, report: bool, mesh: bool) -> None:
    """Import the output libraries (tifffile for depth.tiff; matplotlib, whose colour maps and tick
    locator the report uses; trimesh for STL/OBJ) in a background thread while the stack is processed: their imports take
    ~0.2-0.6 s each and the compute stages spend most of their time in NumPy / OpenCV code that
    releases the GIL.  (plotly.js is read from the plotly package's files: no import.)"""
    import threading

    mods = ["tifffile"] + (["matplotlib"] if report else []) + (["trimesh"] if mesh else [])
    if not mods:
        return

    def load():
        import importlib

        for m in mods:
            try:
                importlib.import_module(m)
            except Exception:  # noqa: BLE001 - the stage that needs it reports the problem
                pass

    threading.Thread(target=load, name="hdrsff-preload", daemon=True).start()


@app.command()
def info(
    stack: Path = typer.Argument(..., help="CSV manifest, folder of images, or multi-page TIFF."),
    z_step: Optional[float] = typer.Option(None, "--z-step", help="Slice spacing in micrometres (folder/TIFF input)."),
    glob: Optional[str] = typer.Option(None, "--glob", help="Folder input: only images matching this pattern."),
    bracket: Optional[int] = typer.Option(None, "--bracket", help="Folder input: N consecutive images per z (EXIF exposures); default: the cycle the EXIF exposure times repeat, else 1."),
):
    """Print what a stack holds (slices, exposures, size, bit depth) without processing it."""
    import json

    from . import io as hio

    kw = {"pattern": glob} if glob else {}
    if bracket != 1:
        kw["bracket"] = bracket
    st = hio.load_stack(stack, z_step=z_step, **kw)
    out.print(json.dumps(st.summary(), indent=2, default=str), markup=False, highlight=False, soft_wrap=True)


@app.command()
def experiment(
    name: str = typer.Argument(..., help="Experiment: table1 | table2 | materials | wlsr | validate."),
    out_dir: Path = typer.Option(Path("experiment-out"), "--out", "-o", help="Output folder."),
    data: Optional[Path] = typer.Option(None, "--data", help="wlsr: folder holding the data (default ../shared/data)."),
    specimens: Optional[str] = typer.Option(None, "--specimens", help="Comma-separated specimens (default screw,letter,chip)."),
    seeds: str = typer.Option("3", "--seeds", help="Repetitions: N (seeds 0..N-1) or comma-separated seeds."),
    size: str = typer.Option("default", "--size", help="Image size: small (128x96) | default (512x384) | large (1024x768)."),
    width: Optional[int] = typer.Option(None, "--width", help="Image width in pixels (overrides --size)."),
    height: Optional[int] = typer.Option(None, "--height", help="Image height in pixels (overrides --size)."),
    slices: int = typer.Option(14, "--slices", help="Number of z positions over the specimen's height."),
    operators: Optional[str] = typer.Option(None, "--operators", help="table1/materials: comma-separated focus operators (default Table 1's 22)."),
    tonemappers: Optional[str] = typer.Option(None, "--tonemappers", help="table2: comma-separated tone mappers (default all)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, no table on the terminal."),
    sets: Optional[str] = typer.Option(None, "--sets", help="validate: comma-separated data sets (default independent,simulator,wlsr)."),
    option: Optional[list[str]] = typer.Option(None, "--set", help="validate: a reconstruct option KEY=VALUE (repeatable), e.g. --set tonemap=logarithmic --set align=false."),
    docs: Optional[Path] = typer.Option(None, "--docs", help="validate: also write the Markdown table to this file (make validate: docs/validation.md)."),
    cases: bool = typer.Option(True, "--cases/--no-cases", help="validate: include the simulator's widened acquisitions."),
):
    """Run one of the accuracy experiments and write its tables (CSV, Markdown) and plots (PNG)."""
    import csv

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from . import experiments
    from . import io as hio

    if name == "validate":
        from . import validation

        chosen = tuple(experiments.parse_list(sets) or validation.SETS)
        opts = validation.parse_options(option)
        settings = experiments.make_settings(size, width, height, slices)
        with Progress(TextColumn("[bold]{task.description}"), TimeElapsedColumn(), console=err, transient=True,
                      disable=quiet or not err.is_terminal) as bar:
            task = bar.add_task("validate", total=None)
            val = validation.run_validation(out_dir, sets=chosen, options=opts, data_dir=data,
                                            seeds=experiments.parse_seeds(seeds), settings=settings, cases=cases,
                                            progress=lambda label: bar.update(task, description=label), docs=docs)
        if not quiet:
            out.print(validation.markdown(val), markup=False, soft_wrap=True)
            out.print(f"wrote {len(val.paths)} files in {val.seconds:.0f} s")
        return
    if name not in experiments.EXPERIMENTS:
        raise HdrsffError(f"unknown experiment {name!r}; available: {', '.join(experiments.EXPERIMENTS)}")
    if name != "wlsr":
        settings = experiments.make_settings(size, width, height, slices)
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=err, transient=True, disable=quiet or not err.is_terminal) as bar:
            task = bar.add_task(name, total=None)
            res = experiments.run_experiment(
                name, out_dir, specimens=experiments.parse_list(specimens), seeds=experiments.parse_seeds(seeds),
                settings=settings, operators=experiments.parse_list(operators),
                tonemappers=experiments.parse_list(tonemappers),
                progress=lambda d, t, label: bar.update(task, completed=d, total=t, description=label))
        if not quiet:
            out.print(res.markdown, markup=False, soft_wrap=True)
            out.print(f"wrote {len(res.paths)} files to {out_dir} in {res.seconds:.0f} s")
        return
    root = data or (Path.cwd().parent / "shared" / "data")
    src = root / "wlsr_synthetic_gt"
    if not src.is_dir():
        raise HdrsffError(f"{src}: WLSR data folder not found (pass --data)")
    with Progress(console=err, transient=True) as bar:
        task = bar.add_task("operators", total=None)
        rows = experiments.wlsr_operator_table(src, progress=lambda d, t: bar.update(task, completed=d, total=t))
    out_dir.mkdir(parents=True, exist_ok=True)
    with hio.atomic_path(out_dir / "wlsr_operators.csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    md = experiments.wlsr_markdown(rows)
    with hio.atomic_path(out_dir / "wlsr_operators.md") as tmp:
        Path(tmp).write_text(md)
    out.print(md)


@app.command()
def acquire(
    config: str = typer.Option(..., "--config", help="Micro-Manager configuration: a .cfg file, demo (Micro-Manager's demo devices) or simulated:NAME[@WxH] (the simulator's specimen NAME under a Python camera and Z stage)."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="Folder for frames/, manifest.csv and acquisition.json."),
    exposures: Optional[str] = typer.Option(None, "--exposures", help="The bracket: comma-separated exposure times in milliseconds (as Micro-Manager sets them), e.g. 2,8,32."),
    auto_bracket: bool = typer.Option(False, "--auto-bracket", help="Instead of --exposures: a quick sweep at the middle z picks the bracket (2 stops apart, from the longest exposure that does not clip to the last that still brings pixels into range); printed and recorded in acquisition.json."),
    z: Optional[str] = typer.Option(None, "--z", help="z positions START:STOP:STEP in micrometres (both ends included), e.g. -10:10:2."),
    z_range: Optional[float] = typer.Option(None, "--z-range", help="Instead of --z: a z range in micrometres centred on the stage's current position."),
    z_step: Optional[float] = typer.Option(None, "--z-step", help="With --z-range: the z step in micrometres."),
    settle_ms: float = typer.Option(0.0, "--settle-ms", help="Wait after each stage move, milliseconds."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an acquisition already in --out."),
    resume: bool = typer.Option(False, "--resume", help="Continue the interrupted acquisition in --out (the same --z and --exposures) after its last complete bracket."),
    reconstruct: bool = typer.Option(False, "--reconstruct", help="Reconstruct while capturing: the streaming reconstruction takes each slice as its bracket completes and writes OUT/reconstruction/ (the outputs of hdrsff reconstruct --stream) when the stage stops."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
):
    """Capture a focal stack with an exposure bracket at every z through Micro-Manager (pymmcore-plus)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from .acquire import capture, open_core, z_plan

    if (exposures is None) == (not auto_bracket):
        raise HdrsffError("give either --exposures MS,... or --auto-bracket")
    times = None
    if exposures is not None:
        times = _milliseconds(exposures)
    if not 0 <= settle_ms < float("inf"):
        raise HdrsffError(f"--settle-ms must be a non-negative number of milliseconds, got {settle_ms}")
    if z is not None and (z_range is not None or z_step is not None):
        raise HdrsffError("give either --z or --z-range with --z-step, not both")
    if z is not None:
        plan = z_plan(z)  # checked before the devices load (seconds)
    core = open_core(config)
    if z is None:
        focus = core.getFocusDevice()
        plan = z_plan(z_range_um=z_range, z_step_um=z_step, current_um=float(core.getPosition(focus)) if focus else 0.0)
    chosen = None
    if auto_bracket:
        from .acquire.bracket import auto_bracket as choose_bracket

        if resume:
            raise HdrsffError("--resume continues with the acquisition's own bracket: give its --exposures")
        times, chosen = choose_bracket(core, plan[len(plan) // 2])
        if not quiet:
            out.print(escape(f"auto bracket at z = {plan[len(plan) // 2]:g} um: "
                             f"{', '.join(f'{t:g}' for t in times)} ms ({100 * chosen['covered']:.1f} % of the "
                             f"pixels in range)"), soft_wrap=True)
    if reconstruct and resume:
        raise HdrsffError("--reconstruct follows a capture from its start: reconstruct a resumed one afterwards "
                          "(hdrsff reconstruct OUT/manifest.csv)")
    recon = _FollowReconstruction(out_dir / "reconstruction", len(plan)) if reconstruct else None
    done = [0]
    try:
        with Progress(TextColumn("[bold]capturing"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=err, transient=True, disable=quiet or not err.is_terminal) as bar:
            task = bar.add_task("capture", total=len(plan) * len(times))

            def progress(n, total):
                done[0] = n
                bar.update(task, completed=n)

            manifest = capture(core, plan, times, out_dir, config=config, settle_s=settle_ms / 1000.0,
                               overwrite=overwrite, resume=resume, progress=progress,
                               started=None if recon is None else recon.start, extra={"auto_bracket": chosen})
    except KeyboardInterrupt:
        n = done[0] // len(times)
        err.print(escape(f"interrupted: {n} of {len(plan)} z positions captured, their brackets in "
                         f"{out_dir / 'manifest.csv'}; --resume continues"), soft_wrap=True)
        raise typer.Exit(130) from None
    t_last = time.time()
    if not quiet:
        out.print(escape(f"{len(plan) * len(times)} frames at {len(plan)} z positions ({plan[0]:g} .. {plan[-1]:g} um) "
                         f"x {len(times)} exposures -> {manifest}"), soft_wrap=True)
    if recon is not None:
        paths = recon.finish()
        if not quiet:
            out.print(escape(f"reconstruction -> {paths['depth'].parent} (depth.tiff written "
                             f"{paths['depth'].stat().st_mtime - t_last:.2f} s after the last frame, all outputs "
                             f"{time.time() - t_last:.2f} s)"), soft_wrap=True)


def _milliseconds(text: str) -> list[float]:
    """``--exposures`` as a list of milliseconds."""
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise HdrsffError(f"--exposures {text!r}: expected comma-separated milliseconds, e.g. 2,8,32") from None


class _FollowReconstruction:
    """``acquire --reconstruct``: the streaming reconstruction of the manifest as the capture writes it
    (:func:`hdrsff.stream.follow`), on a thread of its own, then its outputs."""

    def __init__(self, out_dir: Path, n_slices: int):
        self.out_dir, self.n, self.thread, self.result, self.error = out_dir, n_slices, None, None, None

    def start(self, manifest: Path) -> None:
        import threading

        def work():
            try:
                from . import stream as streams
                from .options import ReconstructOptions

                # the batch depth estimator on the kept focus maps: the accuracy of hdrsff reconstruct
                opts = ReconstructOptions(stream_depth="batch")
                opts.checked_stream()
                src = streams.follow(manifest, slices=self.n, timeout_s=30.0)
                self.result = streams.reconstruct_stream(src, opts, source=manifest)
            except BaseException as e:  # noqa: BLE001 - reported by finish()
                self.error = e

        self.thread = threading.Thread(target=work, name="hdrsff-follow", daemon=True)
        self.thread.start()

    def finish(self):
        from . import pipeline

        self.thread.join()
        if self.error is not None:
            raise self.error
        return pipeline.write_outputs(self.result, self.out_dir)


@app.command()
def measure(
    depth: Path = typer.Argument(..., help="Height map: a float TIFF in micrometres (depth.tiff)."),
    pixel_size: Optional[float] = typer.Option(None, "--pixel-size", help="Pixel size in micrometres; default: the TIFF's resolution tags (depth.tiff carries them), else summary.json beside it."),
    mask: Optional[List[Path]] = typer.Option(None, "--mask", help="Pixels that count (non-zero): mask.png (the specimen), reliable.png (the pixels whose depth was measured, not filled); repeat to take the pixels in all of them."),
    reliability: Optional[Path] = typer.Option(None, "--reliability", help="reliability.tiff: with --min-db, leave out the pixels below it."),
    min_db: Optional[float] = typer.Option(None, "--min-db", help="With --reliability: the least reliability (dB) of a pixel that counts."),
    form: str = typer.Option("plane", "--form", help="Form removal: none | plane | poly2 | poly3 | sphere | cylinder."),
    s_filter: Optional[float] = typer.Option(None, "--s-filter", help="S-filter nesting index, micrometres (ISO 16610-61 Gaussian: removes the smaller scales)."),
    l_filter: Optional[float] = typer.Option(None, "--l-filter", help="L-filter nesting index, micrometres (removes the longer wavelengths)."),
    profile_line: Optional[str] = typer.Option(None, "--profile", help="Profile parameters (Ra, Rq, Rp, Rv, Rz, Rsk, Rku) along a line x0,y0,x1,y1 (pixels)."),
    profile_cutoff: Optional[float] = typer.Option(None, "--profile-cutoff", help="With --profile: the profile Gaussian filter's cut-off, micrometres (waviness removed; Rz over 5 sampling lengths)."),
    step: Optional[str] = typer.Option(None, "--step", help="Step height along a line x0,y0,x1,y1 (pixels) that crosses one edge: both levels fitted by one line with a step (the transition left out)."),
    step_masks: Optional[str] = typer.Option(None, "--step-masks", help="Step height between two regions LOWER.png,UPPER.png (non-zero = in), with one shared plane."),
    spatial: bool = typer.Option(False, "--spatial", help="Also Sal and Str (the autocorrelation's fastest decay to 0.2 and its ratio to the slowest)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the parameters as JSON."),
):
    """ISO 25178-2 areal parameters of a height map (Sa, Sq, Sp, Sv, Sz, Ssk, Sku, Sdq, Sdr, Sk, Spk, Svk,
    Smr1, Smr2) after form removal and the Gaussian S- and L-filters; profile parameters along a line;
    step heights along a line or between two regions."""
    import json

    import numpy as np

    from . import metrics, metrology

    z = metrics.read_height_map(depth, "height map")
    if z.ndim != 2:
        raise HdrsffError(f"{depth}: a height map is one 2-D image")
    px, px_from = pixel_size, "--pixel-size"
    if px is None:
        px, px_from = _pixel_size_of(depth)
    if not (px and 0 < px < float("inf")):
        raise HdrsffError(f"--pixel-size must be a positive number of micrometres, got {px}")
    if form not in metrology.FORMS:
        raise HdrsffError(f"--form must be one of {', '.join(metrology.FORMS)}, not {form!r}")
    for name, v in (("--s-filter", s_filter), ("--l-filter", l_filter)):
        if v is not None and not 0 < v < float("inf"):
            raise HdrsffError(f"{name} must be a positive number of micrometres, got {v}")
    if (reliability is None) != (min_db is None):
        raise HdrsffError("--reliability and --min-db go together")
    m = np.ones(z.shape, bool)
    for mask_path in mask or []:
        mk = metrics.read_mask(mask_path)
        if mk.shape != z.shape:
            raise HdrsffError(f"{mask_path}: the mask is {mk.shape[1]} x {mk.shape[0]}, the height map "
                              f"{z.shape[1]} x {z.shape[0]}")
        m &= mk
    if reliability is not None:
        r = metrics.read_height_map(reliability, "reliability map")
        if r.shape != z.shape:
            raise HdrsffError(f"{reliability}: the reliability map's size differs from the height map's")
        m &= r >= float(min_db)
    try:
        res = metrology.measure(z, px, m, form=form, s_cutoff_um=s_filter, l_cutoff_um=l_filter, spatial=spatial)
    except ValueError as e:
        raise HdrsffError(f"{depth}: {e}") from None
    res["pixel_size_from"] = px_from
    def _line(opt, text):
        try:
            v = [float(q) for q in text.split(",")]
            if len(v) != 4:
                raise ValueError
            return v
        except ValueError:
            raise HdrsffError(f"{opt} {text!r}: expected x0,y0,x1,y1 in pixels") from None

    if profile_line is not None:
        try:
            _, heights = metrology.profile(np.where(m, z, np.nan), _line("--profile", profile_line), px)
            res["profile"] = metrology.profile_parameters(heights, px, profile_cutoff)
        except ValueError as e:
            raise HdrsffError(f"--profile {profile_line}: {e}") from None
    elif profile_cutoff is not None:
        raise HdrsffError("--profile-cutoff goes with --profile")
    steps = {}
    if step is not None:
        try:
            steps["line"] = metrology.step_height(np.where(m, z, np.nan), _line("--step", step), px)
        except ValueError as e:
            raise HdrsffError(f"--step {step}: {e}") from None
    if step_masks is not None:
        parts = step_masks.split(",")
        if len(parts) != 2:
            raise HdrsffError(f"--step-masks {step_masks!r}: expected LOWER.png,UPPER.png")
        lo, up = (metrics.read_mask(Path(q)) for q in parts)
        if lo.shape != z.shape or up.shape != z.shape:
            raise HdrsffError(f"--step-masks: the masks must be {z.shape[1]} x {z.shape[0]}, like the height map")
        try:
            steps["regions"] = metrology.step_height_areal(z, lo & m, up & m, px)
        except ValueError as e:
            raise HdrsffError(f"--step-masks {step_masks}: {e}") from None
    if steps:
        res["step_height"] = steps
    from rich.table import Table

    units = dict(metrology.UNITS)
    t = Table(title=str(depth), caption=f"form {form}, S-filter {s_filter or '-'} µm, L-filter {l_filter or '-'} µm, "
                                       f"pixel {px:g} µm ({px_from}), {100 * res['fraction_used']:.1f} % of the pixels")
    t.add_column("parameter")
    t.add_column("value", justify="right")
    t.add_column("unit")
    if spatial:
        units.update(metrology.SPATIAL_UNITS)
    for k, u in units.items():
        t.add_row(k, f"{res[k]:.5g}", u)
    if "profile" in res:
        for k in ("Ra", "Rq", "Rp", "Rv", "Rz", "Rsk", "Rku"):
            t.add_row(f"{k} (profile)", f"{res['profile'][k]:.5g}", "" if k in ("Rsk", "Rku") else "µm")
    for name, st in steps.items():
        t.add_row(f"step ({name})", f"{st['height_um']:.5g} ± {st['uncertainty_um']:.2g}", "µm")
    out.print(t)
    if json_out is not None:
        try:
            json_out.write_text(json.dumps(res, indent=1))
        except OSError as e:
            raise HdrsffError(f"{json_out}: cannot write ({e.strerror or e})") from None


def _pixel_size_of(path: Path) -> tuple[float | None, str | None]:
    """The pixel size (um) a height TIFF carries (X/YResolution in pixels per cm or inch), else the
    summary.json beside it; ``(None, None)`` where neither says."""
    import json

    try:
        import tifffile

        with tifffile.TiffFile(path) as tif:
            tags = tif.pages[0].tags
            xr, unit = tags.get("XResolution"), tags.get("ResolutionUnit")
            if xr is not None and unit is not None and int(unit.value) in (2, 3):
                num, den = xr.value
                if num:
                    return (1e4 if int(unit.value) == 3 else 25400.0) * den / num, "TIFF resolution"
    except Exception:  # noqa: BLE001 - not a TIFF, or no tags: look further
        pass
    summ = path.parent / "summary.json"
    try:
        v = json.loads(summ.read_text())["parameters"]["pixel_size_um"]
        return float(v), "summary.json"
    except (OSError, ValueError, KeyError, TypeError):
        return None, None


@app.command()
def view(out_dir: Path = typer.Argument(..., help="Output folder of `hdrsff reconstruct`.")):
    """Open an output folder in napari: depth, all-in-focus, reliability, mask, the 3-D surface."""
    try:
        import napari  # noqa: F401 - the extra's presence

        from .napari._view import view as open_in_napari
    except ImportError:
        err.print("hdrsff view needs the napari extra: pip install 'hdrsff[napari]'", markup=False)
        raise typer.Exit(1)
    open_in_napari(out_dir)


@app.command()
def calibrate(
    stack: Optional[Path] = typer.Argument(None, help="CSV manifest (or folder) with exposure brackets; or --config for a live bracket."),
    out_csv: Path = typer.Option(..., "--out", "-o", help="Response CSV to write (a PNG plot goes beside it)."),
    method: str = typer.Option("debevec", "--method", help="debevec | robertson | mitsunaga | slope (brackets 3 stops apart) | auto (slope unless it misfits the data)."),
    z_step: Optional[float] = typer.Option(None, "--z-step", help="Slice spacing in micrometres (folder/TIFF input; "
                                           "not needed: calibration does not use z)."),
    glob: Optional[str] = typer.Option(None, "--glob", help="Folder input: only images matching this pattern."),
    bracket: Optional[int] = typer.Option(None, "--bracket", help="Folder input: N consecutive images per z (EXIF exposures); default: the cycle the EXIF exposure times repeat, else 1."),
    config: Optional[str] = typer.Option(None, "--config", help="Instead of a stack: a live bracket from this Micro-Manager configuration (as hdrsff acquire --config), at the stage's current z."),
    exposures: Optional[str] = typer.Option(None, "--exposures", help="With --config: the bracket in milliseconds; default: chosen by a quick sweep (as acquire --auto-bracket)."),
):
    """Recover the camera response curve from the exposure brackets of a stack (one bracket is enough),
    or from a bracket snapped live through Micro-Manager (--config)."""
    import numpy as np

    from . import io as hio
    from .pipeline import _calibration_slices
    from .response import calibrate as calibrate_response

    if (stack is None) == (config is None):
        raise HdrsffError("give a stack (manifest or folder) or --config for a live bracket")
    if config is not None:
        brackets, times = _live_bracket(config, exposures)
        try:
            resp = calibrate_response(brackets, times, method=method)
        except ValueError as e:
            raise HdrsffError(f"{config}: calibration failed: {e}") from None
        _write_response(resp, out_csv)
        return
    if exposures is not None:
        raise HdrsffError("--exposures goes with --config (a stack's exposures are in its manifest)")

    kw = {"pattern": glob} if glob else {}
    if bracket != 1:
        kw["bracket"] = bracket
    if z_step is None and _needs_step(stack):
        z_step = 1.0  # a folder or TIFF gets its z from a step; the calibration does not use z
    st = hio.load_stack(stack, z_step=z_step, min_slices=1, **kw)
    if not st.is_hdr:
        raise HdrsffError(f"{stack}: no exposure brackets (one image per slice): nothing to calibrate")
    if np.dtype(st.dtype) != np.uint8:
        raise HdrsffError(f"{stack}: response calibration needs 8-bit images (16-bit input is taken as linear)")
    idx = [i for i in _calibration_slices(st.n_slices) if len(st.slices[i].frames) > 1]
    brackets = [np.stack(st.read_slice(i)) for i in idx]
    exposures = [[f.exposure_s for f in st.slices[i].frames] for i in idx]
    try:
        resp = calibrate_response(brackets, exposures, method=method)
    except ValueError as e:
        raise HdrsffError(f"{stack}: calibration failed: {e}") from None
    _write_response(resp, out_csv)


def _write_response(resp, out_csv: Path) -> None:
    try:
        out_csv.parent.mkdir(parents=True, exist_ok=True)
        resp.to_csv(out_csv)
        resp.plot(out_csv.with_suffix(".png"))
    except OSError as e:
        raise HdrsffError(f"{out_csv}: cannot write the response curve ({e.strerror or e})") from None
    out.print(f"wrote {out_csv} and {out_csv.with_suffix('.png')} ({resp.method}, {resp.channels} channel(s))")


def _live_bracket(config: str, exposures: Optional[str]):
    """``([bracket], [exposures_s])``: one bracket snapped through Micro-Manager at the stage's z."""
    import numpy as np

    from .acquire import auto_bracket, open_core

    core = open_core(config)
    if int(core.getImageBitDepth()) > 8:
        raise HdrsffError(f"{config}: the camera gives {core.getImageBitDepth()}-bit images, merged as linear "
                          f"data: no response curve is needed")
    focus = core.getFocusDevice()
    z = float(core.getPosition(focus)) if focus else 0.0
    if exposures is None:
        times, _ = auto_bracket(core, z)
    else:
        times = _milliseconds(exposures)
    if len(times) < 2:
        raise HdrsffError(f"{config}: a response needs a bracket of at least 2 exposures, got {times}")
    frames, seconds = [], []
    for t in times:
        core.setExposure(t)
        seconds.append(float(core.getExposure()) / 1000.0)  # what the camera set, ms -> s
        frames.append(np.asarray(core.snap()))
    return [np.stack(frames)], [seconds]


def _needs_step(path: Path) -> bool:
    """Whether ``path`` is a stack whose z positions come from ``--z-step``: a folder of images
    without a manifest, or a TIFF (whose metadata may give its step, or not)."""
    if path.is_dir():
        return not (path / "manifest.csv").is_file()
    return path.suffix.lower() in (".tif", ".tiff")


@app.command()
def simulate(
    scene: str = typer.Argument(..., help="Specimen: screw | letter | chip | dome | slanted | sphere."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="Folder to write (manifest.csv, frames/, truth/)."),
    mode: str = typer.Option("bracket", "--mode", help="bracket (HDR: every exposure at every z) | auto (plain SFF)."),
    width: int = typer.Option(512, "--width", help="Image width, pixels."),
    height: int = typer.Option(384, "--height", help="Image height, pixels."),
    slices: int = typer.Option(14, "--slices", help="Number of z positions."),
    exposures: Optional[str] = typer.Option(None, "--exposures", help="Comma-separated exposure times, seconds."),
    noise: float = typer.Option(1.0, "--noise", help="Noise scale (0 = noiseless, 1 = physical)."),
    colour: bool = typer.Option(False, "--colour/--grey", help="RGB frames."),
    seed: int = typer.Option(0, "--seed", help="Random seed (texture and noise)."),
    drift: float = typer.Option(0.0, "--drift", help="Largest random-walk stage drift, pixels."),
    magnification: float = typer.Option(0.0, "--magnification", help="Magnification change per slice (0.0025 = 0.25 %)."),
    supersample: int = typer.Option(1, "--supersample", help="Render the optics N times finer and integrate each camera pixel (use 2 for drift studies: the drift then does not resample the camera image)."),
    case: Optional[str] = typer.Option(None, "--case", help="A named widened setting (hdrsff.simulate.cases()): bracket4_3stops, s_curve_black, ring_light, pillbox, textureless, vignette_prnu, ..."),
    n_exposures: Optional[int] = typer.Option(None, "--n-exposures", help="Bracket of N exposures (from the shortest default one up), instead of --exposures."),
    stops: Optional[float] = typer.Option(None, "--stops", help="Bracket spacing in stops (default 2)."),
    response: str = typer.Option("gamma", "--response", help="Camera response: gamma | s_curve | knee | linear."),
    black_level: float = typer.Option(0.0, "--black-level", help="Pedestal added to every code, DN."),
    bits: int = typer.Option(8, "--bits", help="Output bit depth: 8, 10, 12, 14 or 16 (above 8: 16-bit PNG, codes left-justified)."),
    vignetting: float = typer.Option(0.0, "--vignetting", help="cos^4 vignetting: irradiance lost at the corners (0.4 = corners at 60 %)."),
    prnu: float = typer.Option(0.0, "--prnu", help="Pixel gain non-uniformity, rms (0.01 = 1 %)."),
    light: str = typer.Option("coaxial", "--light", help="Illumination: coaxial | ring."),
    ring_angle: float = typer.Option(35.0, "--ring-angle", help="Ring light: angle of its light from the optical axis, degrees."),
    psf: str = typer.Option("gaussian", "--psf", help="Defocus PSF: gaussian | pillbox."),
    textureless: bool = typer.Option(False, "--textureless/--textured", help="Give the specimen a textureless patch."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output folder."),
):
    """Simulate a microscope acquisition of a specimen, with its ground truth."""
    from . import simulate as sim

    if scene not in sim.ALL_SPECIMENS:
        raise HdrsffError(f"unknown scene {scene!r}; choose one of {', '.join(sim.ALL_SPECIMENS)}")
    if mode not in ("bracket", "auto"):
        raise HdrsffError(f"--mode must be bracket or auto, not {mode!r}")
    kw = {}
    if exposures:
        try:
            kw["exposures"] = tuple(float(x) for x in exposures.split(","))
        except ValueError:
            raise HdrsffError(f"--exposures must be comma-separated numbers, got {exposures!r}") from None
        if any(not (t > 0) for t in kw["exposures"]):
            raise HdrsffError("--exposures must all be positive")
    if slices < 3:
        raise HdrsffError("--slices must be at least 3")
    if supersample < 1:
        raise HdrsffError("--supersample must be a positive integer")
    widened = dict(n_exposures=n_exposures, stops=stops, response=response, black_level=black_level, bits=bits,
                   vignetting=vignetting, prnu=prnu, light=light, ring_angle_deg=ring_angle, psf=psf,
                   textureless=textureless or None)
    defaults = dict(n_exposures=None, stops=None, response="gamma", black_level=0.0, bits=8, vignetting=0.0,
                    prnu=0.0, light="coaxial", ring_angle_deg=35.0, psf="gaussian", textureless=None)
    widened = {k: v for k, v in widened.items() if v != defaults[k]}
    if case is not None:
        named = sim.cases(extra=True)
        if case not in named:
            raise HdrsffError(f"unknown case {case!r}; choose one of {', '.join(named)}")
        clash = sorted(k for k in widened if k in named[case] and widened[k] != named[case][k])
        if clash:
            raise HdrsffError(f"--case {case} sets {', '.join(clash)} itself")
        widened = {**named[case], **widened}
    if "exposures" in kw and ("n_exposures" in widened or "stops" in widened):
        raise HdrsffError("give either --exposures or --n-exposures/--stops")
    kw.update(widened)
    if out_dir.exists() and not out_dir.is_dir():
        raise HdrsffError(f"{out_dir}: exists and is not a folder")
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:  # before the simulation, which takes a while
        raise HdrsffError(f"{out_dir}: folder exists and is not empty (use --overwrite)")
    try:
        acq = sim.simulate(scene, height=height, width=width, n_slices=slices, mode=mode, noise=noise,
                           colour=colour, seed=seed, drift_px=drift, magnification=magnification,
                           supersample=supersample, **kw)
    except ValueError as e:  # a parameter the simulator cannot take (its message names it)
        raise HdrsffError(f"simulate {scene}: {e}") from None
    try:
        folder = sim.write_acquisition(acq, out_dir, overwrite=overwrite)
    except OSError as e:
        raise HdrsffError(f"{out_dir}: cannot write the acquisition ({e.strerror or e})") from None
    out.print(f"wrote {folder / 'manifest.csv'} ({slices} slices x {acq.n_exposures} exposure(s)) and truth/")


@app.command()
def tonemappers():
    """List the tone-mapping operators."""
    from . import tonemap

    for name in tonemap.registry.names():
        tm = tonemap.get(name)
        out.print(f"{name:20s} {tm.kind:8s} {tm.summary}", soft_wrap=True)


@app.command()
def operators():
    """List the focus-measure operators."""
    from .focus import registry

    for name in registry.names():
        op = registry.get(name)
        alias = f" (alias {', '.join(op.aliases)})" if op.aliases else ""
        out.print(f"{name:5s} {op.family:10s} {op.kind:5s} {op.summary}{alias}", soft_wrap=True)


@app.command()
def evaluate(
    depth: Path = typer.Argument(..., help="Depth map to score: float TIFF in micrometres (e.g. depth.tiff of reconstruct)."),
    truth: Path = typer.Option(..., "--truth", help="Reference height map in micrometres, same pixel grid (TIFF)."),
    mask: Optional[Path] = typer.Option(None, "--mask", help="Evaluate only where this image is non-zero (PNG)."),
    z_step: Optional[float] = typer.Option(None, "--z-step", help="Slice spacing in µm (default: summary.json beside DEPTH)."),
    error_map: Optional[Path] = typer.Option(None, "--error-map", help="Error map PNG to write (default DEPTH_error.png)."),
    remove_offset: bool = typer.Option(False, "--remove-offset", help="Subtract the mean error first (reference with another zero)."),
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
):
    """Score a depth map against a reference surface: RMSE (paper eq. 6), MAE, bias, 95th-percentile error."""
    import json

    from . import metrics

    d = metrics.read_height_map(depth, "depth map")
    t = metrics.read_height_map(truth, "reference height map")
    m = metrics.read_mask(mask) if mask is not None else None
    if d.shape != t.shape:
        raise HdrsffError(f"{truth}: {t.shape[1]}x{t.shape[0]} pixels, but the depth map {depth} is {d.shape[1]}x{d.shape[0]}")
    if m is not None and m.shape != d.shape:
        raise HdrsffError(f"{mask}: {m.shape[1]}x{m.shape[0]} pixels, but the depth map {depth} is {d.shape[1]}x{d.shape[0]}")
    if z_step is None:
        summary = depth.parent / "summary.json"
        try:
            z_step = json.loads(summary.read_text())["input"]["z_um"]["step"] if summary.is_file() else None
        except (OSError, ValueError, KeyError, TypeError):
            z_step = None
    if z_step is not None and not (z_step > 0):
        raise HdrsffError(f"--z-step must be positive, got {z_step}")
    try:
        stats = metrics.error_stats(d, t, m, z_step_um=z_step, remove_offset=remove_offset)
    except ValueError as e:
        raise HdrsffError(f"{depth}: {e}") from None
    png = error_map or depth.with_name(depth.stem + "_error.png")
    steps = stats.in_steps()
    try:
        metrics.write_error_map(png, d, t, m, z_step_um=z_step, offset_um=stats.offset_removed_um,
                                title=f"{depth.name} − {truth.name}: RMSE {stats.rmse_um:.3f} µm")
    except OSError as e:
        raise HdrsffError(f"{png}: cannot write the error map ({e.strerror or e})") from None
    if as_json:
        out.print(json.dumps({**stats.as_dict(), "error_map": str(png)}, indent=2), markup=False, soft_wrap=True)
        return
    n_all = d.size
    out.print(f"{stats.n_pixels} of {n_all} pixels evaluated"
              + (f" ({stats.n_missing} without depth left out)" if stats.n_missing else "")
              + (f"; offset {stats.offset_removed_um:.4f} µm removed" if remove_offset else ""), markup=False)
    out.print(f"{'':6s} {'µm':>12s} {'z-steps':>10s}", markup=False)
    for key, label in (("rmse", "RMSE"), ("mae", "MAE"), ("bias", "bias"), ("p95", "P95")):
        um = getattr(stats, f"{key}_um")
        st = f"{steps[key]:10.4f}" if steps else f"{'—':>10s}"
        out.print(f"{label:6s} {um:12.4f} {st}", markup=False)
    if not steps:
        out.print("(no z-step: pass --z-step UM for errors in z-steps)", markup=False)
    out.print(f"error map: {png}", markup=False)


# ---- mosaics and batches on Dask (hdrsff.mosaic) ------------------------------------------------
def _dask_client(scheduler: Optional[str], workers: Optional[int]):
    """The Dask client of --scheduler / --workers (None: --workers 0, every task in this process)."""
    if not scheduler and workers == 0:
        return None
    import logging

    from .mosaic.tasks import make_client

    return make_client(scheduler, workers, log_level=logging.CRITICAL)


def _tile_options(focus: str, window: int, response_method: str):
    from .options import ReconstructOptions

    return ReconstructOptions(focus=focus, window=window, response_method=response_method).checked_batch()


@app.command()
def mosaic(
    manifest: Path = typer.Argument(..., help="Mosaic manifest (file,z_um,exposure_s,x_um,y_um: one tile per stage position), or a folder of OME-TIFF / OME-Zarr stacks with Plane PositionX/PositionY."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="Output folder: mosaic.ome.zarr, summary.json, report.html, tiles/."),
    pixel_um: Optional[float] = typer.Option(None, "--pixel-size", "--pixel-um", help="Pixel size on the specimen in micrometres (as reconstruct --pixel-size); default: the stacks' metadata."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Address of a running Dask scheduler (tcp://host:8786)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Start a LocalCluster of N worker processes (default 2; 0: no Dask, tiles in turn)."),
    focus: str = typer.Option("SML", "--focus", help="Focus-measure operator."),
    window: int = typer.Option(9, "--window", help="Focus-measure window side in pixels (odd)."),
    response: Optional[Path] = typer.Option(None, "--response", help="Saved response curve CSV (skip calibration)."),
    response_method: str = typer.Option("debevec", "--response-method", help="Response calibration method."),
    max_shift: int = typer.Option(12, "--max-shift", help="Largest stage error between neighbours (px) the registration searches."),
    resume: bool = typer.Option(False, "--resume", help="Reuse the tiles an earlier run in --out finished."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Recompute every tile and replace the outputs in --out."),
):
    """Reconstruct an XY mosaic: every tile a Dask task, registered, blended, written as OME-Zarr."""
    from .mosaic import run_mosaic
    from .mosaic.tasks import close_client

    opts = _tile_options(focus, window, response_method)
    client = _dask_client(scheduler, workers)
    try:
        r = run_mosaic(manifest, out_dir, pixel_um=pixel_um, client=client, options=opts, resume=resume,
                       overwrite=overwrite, response=response, max_shift_px=max_shift)
    finally:
        close_client(client)
    s = r.summary
    seam = s["seams"]["step_rms_um"]
    n_ok = len(s["tiles"]) - len(s["failed_tiles"])
    out.print(f"{n_ok} of {len(s['tiles'])} tiles -> {escape(str(out_dir / 'mosaic.ome.zarr'))} ({s['field_px'][1]} x "
              f"{s['field_px'][0]} px); seam step RMS "
              f"{'n/a' if seam is None else f'{seam:.3g} um'}; {s['timings_s']['total']:.1f} s", soft_wrap=True)
    for e in s["errors"]:
        err.print(f"skipped: {escape(e)}", soft_wrap=True)


@app.command()
def batch(
    manifests: List[Path] = typer.Argument(..., help="Stacks (manifests, folders, TIFF, OME-Zarr): one task each."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="Output folder: <name>/ per stack and summary.csv."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Address of a running Dask scheduler."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Start a LocalCluster of N worker processes (default 2; 0: no Dask)."),
    focus: str = typer.Option("SML", "--focus", help="Focus-measure operator."),
    window: int = typer.Option(9, "--window", help="Focus-measure window side in pixels (odd)."),
    response_method: str = typer.Option("debevec", "--response-method", help="Response calibration method."),
    report: bool = typer.Option(False, "--report", help="Also write each stack's report.html."),
    resume: bool = typer.Option(False, "--resume", help="Skip the stacks an earlier run in --out finished."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Recompute every stack in --out."),
):
    """Reconstruct many stacks, one Dask task each, with a CSV of their summaries."""
    from .mosaic.batch import run_batch
    from .mosaic.tasks import close_client

    opts = _tile_options(focus, window, response_method)
    client = _dask_client(scheduler, workers)
    try:
        rows = run_batch([str(m) for m in manifests], out_dir, client=client, options=opts, resume=resume,
                         overwrite=overwrite, report=report)
    finally:
        close_client(client)
    bad = [r for r in rows if str(r["ok"]) != "True"]
    out.print(f"{len(rows) - len(bad)} of {len(rows)} stacks -> {escape(str(out_dir / 'summary.csv'))}", soft_wrap=True)
    for r in bad:
        err.print(f"failed: {escape(r['error'])}", soft_wrap=True)
    if bad:
        raise typer.Exit(1 if len(bad) == len(rows) else 0)


def main(argv=None):
    """Console entry point: run the typer app, turning user errors into one line."""
    import warnings

    # a warning prints as one line, "Category: message", without the source line Python adds
    warnings.formatwarning = lambda message, category, *_, **__: f"{category.__name__}: {message}\n"
    try:
        rc = app(args=argv, standalone_mode=False)  # a command's typer.Exit(code) comes back as its code
        if isinstance(rc, int) and rc:
            sys.exit(rc)
    except HdrsffError as e:
        err.print(f"[bold red]error:[/] {escape(str(e))}", soft_wrap=True)
        sys.exit(2)
    except OSError as e:  # the system refused a file (permissions, a full disk, a file where a folder should be)
        where = f"{e.filename}: " if e.filename else ""
        err.print(f"[bold red]error:[/] {escape(where + str(e.strerror or e))}", soft_wrap=True)
        sys.exit(2)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        err.print("interrupted")
        sys.exit(130)
    except Exception as e:  # click usage errors and the like
        if isinstance(e, _click_exception()):
            e.show()
            sys.exit(e.exit_code)
        if isinstance(e, typer.Abort):
            sys.exit(1)
        raise
    sys.exit(0)


def run() -> None:
    """The ``hdrsff`` command (console script and ``python -m hdrsff``): :func:`main`, then the
    process ends at once with its exit status once stdout and stderr are flushed.

    Every output is written, closed and renamed into place before :func:`main` returns; what is
    skipped is the interpreter's teardown of the modules a run imports (NumPy, OpenCV, SciPy,
    plotly: 0.14 s, measured on ``reconstruct`` of the 70-frame benchmark).  An unexpected error
    still goes through the normal exit (its traceback)."""
    _cap_malloc_arenas()
    try:
        main()
        code = 0
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            code = int(e.code or 0)
        else:  # sys.exit("message"): what the interpreter does with it
            print(e.code, file=sys.stderr)
            code = 1
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can be said
            pass
    os._exit(code)


def _cap_malloc_arenas() -> None:
    """Limit glibc's malloc to one arena per worker thread (``mallopt(M_ARENA_MAX, workers())``),
    unless ``MALLOC_ARENA_MAX`` is set.  The stages start short-lived thread pools; glibc gives
    each concurrent thread an arena of its own, and every arena keeps the large arrays it freed:
    peak memory rose by ~70 MB at 70 frames and ~150 MB at 2 MP, and the fresh pages cost time
    (measured: 498-531 -> 424-461 MB, wall -6 %).  Only for the ``hdrsff`` command: a process that
    imports the library keeps its own allocator settings.  Nothing happens off glibc."""
    if os.environ.get("MALLOC_ARENA_MAX") or not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        from ._threads import workers

        libc = ctypes.CDLL(None)
        libc.mallopt(ctypes.c_int(-8), ctypes.c_int(max(2, workers())))  # -8: M_ARENA_MAX (malloc.h)
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        pass


def _click_exception() -> tuple:
    """The ``ClickException`` classes (usage errors: an unknown option, a missing argument): the copy
    that typer >= 0.20 carries instead of depending on click, and click's own where it is installed
    (napari and Dask bring it): typer raises the one it uses."""
    import importlib

    found = []
    for name in ("typer._click.exceptions", "click.exceptions"):
        try:
            found.append(importlib.import_module(name).ClickException)
        except (ImportError, AttributeError):
            pass
    return tuple(found)


if __name__ == "__main__":
    run()
