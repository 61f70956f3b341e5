"""Validation: the pipeline at its defaults (or given options) on every data set with exact truth.

``hdrsff experiment validate --out DIR`` (and ``make validate``) runs
:func:`hdrsff.pipeline.reconstruct` as a user would, on

* ``independent``: ``shared/data/independent_sim`` -- 8 scenes from a renderer that is not
  :mod:`hdrsff.simulate` (other optics, texture, response, noise and size), each as its exposure
  bracket (HDR-SFF, ``hdr.csv``) and as one auto-exposed frame per slice (plain SFF, ``ldr.csv``);
* ``simulator``: our own simulator's specimens (:data:`SIM_SPECIMENS`) over several seeds, HDR and
  plain, written to disk and read back, plus the widened acquisitions of
  :func:`hdrsff.simulate.cases` when the simulator provides them;
* ``wlsr``: the two WLSR stacks with reference depth (Cou & Guennebaud 2023), plain SFF.

Every record holds the error in z-steps (slices) against the truth over the scene's mask: RMSE,
median ``|e|``, 95th percentile of ``|e|``, bias (mean ``e``) and the *terrace* figure (the
largest ``|median e|`` over ten bins of the true surface's fractional position between two
slices, among pixels with ``|e| < 1``: the bias of the sub-slice peak model), whether the stack was
resampled by the alignment and why, and the seconds taken.  Nothing is tuned here: the table is
what decides whether a default holds on data we did not make.
"""
from __future__ import annotations

import csv
import json
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import HdrsffError

SETS: tuple[str, ...] = ("independent", "simulator", "wlsr")
INDEPENDENT_SCENES: tuple[str, ...] = ("screw", "letter", "chip", "dome", "letter_drift", "chip_drift",
                                       "chip_rgb8", "screw_linear16")
SIM_SPECIMENS: tuple[str, ...] = ("screw", "letter", "chip", "dome", "slanted", "sphere")
"""The simulator's specimens that are validated (``slanted`` and ``sphere`` are the slanted plane and
the spherical cap)."""
WLSR_STACKS: tuple[str, ...] = ("stack4", "stack6")
FRACTION_BINS = 10

FIELDS = ("set", "scene", "mode", "rmse", "median_abs", "p95_abs", "bias", "terrace", "resampled",
          "align_reason", "seconds", "response_stops")
RESPONSE_CODES = (32, 250)
"""The 8-bit values over which a recovered response is scored against the simulator's true curve."""


@dataclass
class Record:
    """One reconstruction scored against its truth (errors in z-steps)."""

    set: str
    scene: str
    mode: str  # "hdr" or "plain"
    rmse: float
    median_abs: float
    p95_abs: float
    bias: float
    terrace: float
    resampled: bool
    align_reason: str
    seconds: float
    response_stops: float | None = None  # RMS error of the recovered response (simulator, 8-bit HDR)

    def row(self) -> dict:
        return {k: getattr(self, k) for k in FIELDS}


def error_figures(index_err: np.ndarray, true_index: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """RMSE, median and 95th percentile of ``|e|``, bias and terrace of an index error map (slices).

    ``terrace``: the largest ``|median e|`` over :data:`FRACTION_BINS` bins of ``frac(true_index)``,
    among the pixels with ``|e| < 1`` (gross errors excluded) and bins of at least 50 pixels.
    """
    e = np.asarray(index_err, np.float64)
    t = np.asarray(true_index, np.float64)
    m = np.ones(e.shape, bool) if mask is None else np.asarray(mask, bool)
    m = m & np.isfinite(e) & np.isfinite(t)
    ev, tv = e[m], t[m]
    if ev.size == 0:
        raise ValueError("no pixel to score")
    a = np.abs(ev)
    fine = a < 1
    frac = np.mod(tv[fine], 1.0)
    bins = np.minimum((frac * FRACTION_BINS).astype(int), FRACTION_BINS - 1)
    worst = 0.0
    for b in range(FRACTION_BINS):
        sel = ev[fine][bins == b]
        if sel.size >= 50:
            worst = max(worst, abs(float(np.median(sel))))
    return {"rmse": float(np.sqrt(np.mean(ev * ev))), "median_abs": float(np.median(a)),
            "p95_abs": float(np.percentile(a, 95)), "bias": float(np.mean(ev)), "terrace": worst}


def _reconstruct(source, options: dict, **kw):
    from .pipeline import reconstruct

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the table records what matters; warnings would interleave
        t0 = time.perf_counter()
        rec = reconstruct(source, **{**options, **kw})
        return rec, time.perf_counter() - t0


def _record(set_, scene, mode, rec, secs, true_index, mask) -> Record:
    z = rec.stack.z.astype(np.float64)
    step = float(np.mean(np.diff(z)))
    est = (rec.depth.astype(np.float64) - z[0]) / step
    fig = error_figures(est - true_index, true_index, mask)
    p = rec.params
    return Record(set_, scene, mode, **fig, resampled=bool(p.get("align")),
                  align_reason=str(p.get("align_reason") or ("aligned" if p.get("align") else "")),
                  seconds=float(secs))


def independent_records(data_dir, options: dict | None = None, scenes=INDEPENDENT_SCENES, progress=None):
    """Records for ``independent_sim``'s scenes, HDR (``hdr.csv``) and plain (``ldr.csv``)."""
    root = Path(data_dir)
    out = []
    for scene in scenes:
        d = root / scene
        if not (d / "truth.npy").is_file():
            continue
        meta = json.loads((d / "meta.json").read_text())
        z0, step = float(meta["z_um"][0]), float(meta["z_step_um"])
        true_index = (np.load(d / "truth.npy").astype(np.float64) - z0) / step
        mask = np.load(d / "mask.npy").astype(bool)
        for mode, man in (("hdr", "hdr.csv"), ("plain", "ldr.csv")):
            _tick(progress, f"independent {scene} {mode}")
            rec, secs = _reconstruct(d / man, options or {})
            out.append(_record("independent", scene, mode, rec, secs, true_index, mask))
    return out


def simulator_records(options: dict | None = None, specimens=SIM_SPECIMENS, seeds=(0, 1, 2), settings=None,
                      cases: bool = True, progress=None, workdir=None):
    """Records for the simulator's specimens over ``seeds`` (and its widened cases, seed 0)."""
    from . import experiments as ex
    from . import simulate as sim

    settings = settings or ex.Settings()
    have = [s for s in specimens if s in getattr(sim, "ALL_SPECIMENS", sim.SPECIMENS)]
    out = []
    with tempfile.TemporaryDirectory(prefix="hdrsff-validate-", dir=workdir) as wd:
        for spec in have:
            for seed in seeds:
                _tick(progress, f"simulator {spec} seed {seed}")
                trial = ex.acquire(spec, seed, settings, wd)
                out += _trial_records("simulator", f"{spec}/s{seed}", trial, options or {})
        case_list = getattr(sim, "cases", None)
        if cases and case_list is not None:
            for name, kw in case_list().items():
                for spec in ("screw", "letter", "chip", "dome"):
                    _tick(progress, f"simulator case {name} {spec}")
                    trial = _acquire_case(spec, kw, settings, Path(wd) / name)
                    out += _trial_records("simulator", f"{name}/{spec}", trial, options or {})
    return out


def _acquire_case(spec, kw, settings, wd):
    """A :class:`hdrsff.experiments.Trial` for one widened case (``kw``: :func:`hdrsff.simulate.simulate`'s
    keywords), bracket and auto exposure from the same scene."""
    from . import io as hio
    from .experiments import Trial
    from .simulate import simulate, write_acquisition

    stacks, acq = {}, None
    for mode in ("bracket", "auto"):
        args = dict(height=settings.height, width=settings.width, n_slices=settings.n_slices, seed=0)
        args.update(kw)
        acq = simulate(spec, mode=mode, **args)
        folder = write_acquisition(acq, Path(wd) / f"{spec}-{mode}", overwrite=True)
        stacks[mode] = hio.load_stack(folder / "manifest.csv")
    z = stacks["bracket"].z.astype(np.float64)
    return Trial(specimen=spec, seed=0, hdr_stack=stacks["bracket"], plain_stack=stacks["auto"],
                 truth=acq.height_um.astype(np.float32), mask=acq.mask.astype(bool), z_um=z,
                 z_step_um=float(np.mean(np.diff(z))), pixel_um=float(acq.specimen.pixel_um),
                 camera=acq.camera)


def response_error(rec, camera) -> float | None:
    """RMS error (stops) of the response ``rec`` recovered, against ``camera``'s true curve over
    :data:`RESPONSE_CODES`; None where there is none to score (linear input, no camera)."""
    resp = None if rec.hdr is None else rec.hdr.response
    if resp is None or camera is None or getattr(camera, "max_code", 255) != 255:
        return None
    from .simulate.camera import response_error_stops

    codes = np.arange(RESPONSE_CODES[0], RESPONSE_CODES[1] + 1)
    codes = codes[codes > getattr(camera, "floor_code", -1)]
    # only the values the bracket holds: elsewhere the data say nothing of the curve (a plane of one albedo)
    seen = np.bincount(np.concatenate([np.asarray(f).ravel() for f in rec.hdr.thumbnail]), minlength=256)
    codes = codes[seen[codes] >= 20]
    if codes.size < 16:
        return None
    return response_error_stops(resp.lut().astype(np.float64), camera, codes=codes)


def _trial_records(set_, scene, trial, options):
    true_index = (trial.truth.astype(np.float64) - trial.z_um[0]) / trial.z_step_um
    out = []
    for mode, stack in (("hdr", trial.hdr_stack), ("plain", trial.plain_stack)):
        rec, secs = _reconstruct(stack, options)
        r = _record(set_, scene, mode, rec, secs, true_index, trial.mask)
        if mode == "hdr":
            r.response_stops = response_error(rec, trial.camera)
        out.append(r)
    return out


def wlsr_records(data_dir, options: dict | None = None, progress=None):
    """Records for the WLSR stacks (plain SFF; the reference covers the frame less a 20 px border)."""
    root = Path(data_dir)
    out = []
    for name in WLSR_STACKS:
        d = root / name
        if not (d / "reference_depth.npy").is_file():
            continue
        _tick(progress, f"wlsr {name}")
        ref = -np.load(d / "reference_depth.npy").astype(np.float64)
        rec, secs = _reconstruct(d, options or {}, z_step=1.0, pattern="image_*.jpg")
        h, w = ref.shape
        full = np.full(rec.depth.shape, np.nan)
        full[20:20 + h, 20:20 + w] = ref  # NaN outside: not scored
        out.append(_record("wlsr", name, "plain", rec, secs, full, None))
    return out


def _tick(progress, label):
    if progress is not None:
        progress(label)


@dataclass
class Validation:
    records: list
    options: dict
    seconds: float
    paths: list = field(default_factory=list)

    def find(self, set_, scene, mode) -> Record | None:
        return next((r for r in self.records if (r.set, r.scene, r.mode) == (set_, scene, mode)), None)


def run_validation(out_dir, *, sets=SETS, options: dict | None = None, data_dir=None, seeds=(0, 1, 2),
                   settings=None, cases: bool = True, progress=None, docs: Path | None = None,
                   scenes=INDEPENDENT_SCENES) -> Validation:
    """Run the validation on ``sets`` and write ``validation.csv`` and ``validation.md`` to ``out_dir``
    (and the Markdown to ``docs`` when given); ``scenes``: the independent scenes to run."""
    from . import io as hio

    unknown = [s for s in sets if s not in SETS]
    if unknown:
        raise HdrsffError(f"unknown validation set {unknown[0]!r}; choose from {', '.join(SETS)}")
    data = Path(data_dir) if data_dir is not None else Path.cwd().parent / "shared" / "data"
    options = dict(options or {})
    t0 = time.perf_counter()
    recs: list[Record] = []
    if "independent" in sets:
        src = data / "independent_sim"
        if not src.is_dir():
            raise HdrsffError(f"{src}: independent_sim data folder not found (pass --data)")
        recs += independent_records(src, options, scenes=scenes, progress=progress)
    if "simulator" in sets:
        recs += simulator_records(options, seeds=seeds, settings=settings, cases=cases, progress=progress)
    if "wlsr" in sets:
        src = data / "wlsr_synthetic_gt"
        if not src.is_dir():
            raise HdrsffError(f"{src}: WLSR data folder not found (pass --data)")
        recs += wlsr_records(src, options, progress=progress)
    val = Validation(recs, options, time.perf_counter() - t0)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with hio.atomic_path(out / "validation.csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(FIELDS))
            w.writeheader()
            for r in recs:
                w.writerow(r.row())
    md = markdown(val)
    with hio.atomic_path(out / "validation.md") as tmp:
        Path(tmp).write_text(md)
    val.paths = [out / "validation.csv", out / "validation.md"]
    if docs is not None:
        with hio.atomic_path(docs) as tmp:
            Path(tmp).write_text(md)
        val.paths.append(Path(docs))
    return val


def _pairs(val: Validation):
    """``(set, scene, hdr, plain)`` for every scene (plain only for WLSR)."""
    seen = []
    for r in val.records:
        key = (r.set, r.scene)
        if key not in seen:
            seen.append(key)
    for s, sc in seen:
        yield s, sc, val.find(s, sc, "hdr"), val.find(s, sc, "plain")


def markdown(val: Validation) -> str:
    """The validation table: per scene, HDR-SFF and plain SFF (z-steps over the truth's mask)."""
    opts = ", ".join(f"`{k}={v}`" for k, v in val.options.items()) or "defaults"
    lines = [
        "# Validation: accuracy on data with exact truth",
        "",
        f"`hdrsff experiment validate` with {opts}; {val.seconds:.0f} s.  Errors in z-steps (slices) against the",
        "truth over each scene's mask: RMSE, median and 95th percentile of |e|, bias (mean e), terrace (the",
        "largest |median e| over ten bins of the true surface's position between two slices, gross errors",
        "excluded).  `independent`: `shared/data/independent_sim` (another renderer); `simulator`: hdrsff.simulate",
        "(specimen/seed, or case/specimen for the widened acquisitions); `wlsr`: the WLSR stacks (plain SFF).",
        "`resampled`: whether the alignment resampled the HDR stack; `response`: RMS error in stops of the recovered",
        f"response against the simulator's true curve over the values {RESPONSE_CODES[0]}..{RESPONSE_CODES[1]}"
        " that the reference slice's bracket holds (8-bit simulated brackets).",
        "",
        "| set | scene | HDR RMSE | median | p95 | bias | terrace | plain RMSE | HDR < plain | resampled | response |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    wins = total = 0
    for s, sc, h, p in _pairs(val):
        main = h or p
        win = ""
        if h is not None and p is not None:
            total += 1
            wins += h.rmse < p.rmse
            win = "yes" if h.rmse < p.rmse else "**no**"
        lines.append(
            f"| {s} | {sc} | {'' if h is None else f'{h.rmse:.3f}'} | {main.median_abs:.3f} | {main.p95_abs:.3f} | "
            f"{main.bias:+.3f} | {main.terrace:.3f} | {'' if p is None else f'{p.rmse:.3f}'} | {win} | "
            f"{'yes' if main.resampled else 'no'} | "
            f"{'' if h is None or h.response_stops is None else f'{h.response_stops:.3f}'} |")
    lines += ["", f"HDR-SFF below plain SFF on {wins} of {total} scenes."]
    for s in SETS:
        hs = [r.rmse for r in val.records if r.set == s and r.mode == ("plain" if s == "wlsr" else "hdr")]
        if hs:
            lines.append(f"- {s}: mean RMSE {np.mean(hs):.3f} z-steps over {len(hs)} scenes")
    moved = [r for r in val.records if r.resampled]
    lines += ["", "Stacks the alignment resampled (every other stack was left on its grid):", ""]
    lines += [f"- {r.set} {r.scene} ({r.mode}): {r.align_reason}" for r in moved] or ["- none"]
    return "\n".join(lines) + "\n"


def parse_options(pairs) -> dict:
    """``["tonemap=logarithmic", "align=false"]`` -> ``{"tonemap": "logarithmic", "align": False}``
    (the fields of :class:`hdrsff.options.ReconstructOptions`; values as JSON where they parse, else strings)."""
    import dataclasses

    from .options import ReconstructOptions

    allowed = {f.name for f in dataclasses.fields(ReconstructOptions)}
    out = {}
    for p in pairs or ():
        if "=" not in p:
            raise HdrsffError(f"--set takes KEY=VALUE, got {p!r}")
        k, v = (t.strip() for t in p.split("=", 1))
        k = k.replace("-", "_")
        if k not in allowed:
            raise HdrsffError(f"--set: unknown option {k!r}; choose from {', '.join(sorted(allowed))}")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out
