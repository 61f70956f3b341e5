"""Experiments: the accuracy tables behind the docs and the paper's claims.

* :func:`wlsr_operator_table` -- depth RMSE (in slices) of every focus operator on the two
  WLSR synthetic stacks with reference depth (Cou & Guennebaud 2023), written to
  ``docs/wlsr_operators.md`` by ``hdrsff experiment wlsr``.
* :func:`table1_records` / ``hdrsff experiment table1`` -- the paper's Table 1 (and Figs. 7, 8):
  RMSE (eq. 6) of HDR-SFF and of normal SFF for every Table 1 operator on the simulator's
  ``screw``, ``letter`` and ``chip``, over several seeds.
* :func:`table2_records` / ``hdrsff experiment table2`` -- the paper's Table 2: RMSE after each
  registered tone mapper (SML).
* ``hdrsff experiment materials`` -- the bar plots of Figs. 7 and 8 and the 3-D views of
  Figs. 5, 6 and 9.

The paper's experiments (``shared/paper/hdr_sff_paper.txt``, "Experimental results") run on
simulated acquisitions (:func:`hdrsff.simulate.simulate`) written to disk and read back with
:func:`hdrsff.io.load_stack`, so the real input path is exercised; the HDR focus images come from
:func:`hdrsff.pipeline.load_focus_stack` and the depth from :func:`hdrsff.focus.focus_volume` and
:func:`hdrsff.focus.depth.estimate_depth` exactly as :func:`hdrsff.pipeline.reconstruct` does,
so improvements to the pipeline flow into the tables.  The simulated stacks have no stage drift
(like the paper's motorised stage), so the slices are measured as acquired: no slice alignment
(``reconstruct(..., align=False)`` gives the same depth maps).  Deliberate deviations from the paper:
simulated specimens with exact ground truth instead of the paper's hand-made one; the RMSE is
reported in µm and in z-steps (the paper's unit is "mm/pixel"), over the whole frame as eq. (6)
and over the specimen mask; mean and sample standard deviation over seeds instead of one run.

The WLSR reference convention (``shared/data/wlsr_synthetic_gt/SOURCE.md``):
``-reference_depth[r, c]`` is the 0-based index of the in-focus slice at image pixel
``(r + 20, c + 20)``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import io as hio
from .errors import HdrsffError
from .focus import OPERATORS, focus_volume
from .focus.depth import estimate_depth
from .simulate.acquire import DEFAULT_EXPOSURES_S

WLSR_STACKS = ("stack4", "stack6")
WLSR_OFFSET = 20


def load_wlsr(stack_dir) -> tuple[np.ndarray, np.ndarray]:
    """Load one WLSR stack: grey slices (P, H, W) float32 in [0, 1] and the reference index map."""
    d = Path(stack_dir)
    stack = hio.read_folder(d, z_step=1.0, pattern="image_*.jpg")
    grey = np.stack([hio.to_gray(frames[0]) for _, frames in stack.iter_slices()])
    ref = -np.load(d / "reference_depth.npy").astype(np.float32)
    return grey, ref


def rmse_vs_reference(depth_index: np.ndarray, ref: np.ndarray, offset: int = WLSR_OFFSET) -> float:
    """RMSE (slices) of a full-frame depth-index map against a WLSR reference map."""
    h, w = ref.shape
    est = depth_index[offset:offset + h, offset:offset + w]
    return float(np.sqrt(np.mean((est - ref) ** 2)))


def spike_fraction(depth: np.ndarray, limit: float = 2.0, size: int = 5) -> float:
    """Fraction of pixels further than ``limit`` from the median of their ``size`` x ``size`` neighbourhood."""
    from scipy.ndimage import median_filter

    med = median_filter(depth.astype(np.float32), size=size, mode="nearest")
    return float(np.mean(np.abs(depth - med) > limit))


def wlsr_operator_table(data_dir, operators=None, window: int = 9, progress=None) -> list[dict]:
    """Depth RMSE of each operator on the WLSR stacks, argmax and hdrsff's default depth estimation.

    Returns one dict per operator: ``operator``, ``<stack>_argmax``, ``<stack>_rmse``,
    ``<stack>_spikes`` for each stack, and ``seconds`` (focus volume time over both stacks).
    """
    data_dir = Path(data_dir)
    stacks = {s: load_wlsr(data_dir / s) for s in WLSR_STACKS}
    z = np.arange(next(iter(stacks.values()))[0].shape[0], dtype=np.float64)
    rows = []
    for i, op in enumerate(operators or OPERATORS):
        row = {"operator": op}
        t = 0.0
        for s, (grey, ref) in stacks.items():
            t0 = time.perf_counter()
            vol = focus_volume(grey, op, window)
            t += time.perf_counter() - t0
            res = estimate_depth(vol, z, window=window, guide=grey[grey.shape[0] // 2])
            row[f"{s}_argmax"] = rmse_vs_reference(res.index.astype(np.float32), ref)
            row[f"{s}_rmse"] = rmse_vs_reference(res.depth, ref)
            row[f"{s}_spikes"] = spike_fraction(res.depth)
        row["seconds"] = t
        rows.append(row)
        if progress:
            progress(i + 1, len(operators or OPERATORS))
    return rows


def wlsr_markdown(rows: list[dict]) -> str:
    head = ("| operator | stack4 argmax | stack4 hdrsff | stack6 argmax | stack6 hdrsff | spikes (max) |"
            " focus time (s, 82 slices) |\n|---|---|---|---|---|---|---|\n")
    body = "".join(
        f"| {r['operator']} | {r['stack4_argmax']:.3f} | **{r['stack4_rmse']:.3f}** | {r['stack6_argmax']:.3f} | "
        f"**{r['stack6_rmse']:.3f}** | {100 * max(r['stack4_spikes'], r['stack6_spikes']):.2f} % | {r['seconds']:.2f} |\n"
        for r in sorted(rows, key=lambda r: r["stack4_rmse"] + r["stack6_rmse"])
    )
    return head + body


# =============================================================================================
# The paper's experiments on the simulator's specimens: Table 1, Table 2, the materials figures
# =============================================================================================
#
# Reference: shared/paper/hdr_sff_paper.txt, section "Experimental results" -- Table 1 (RMSE of
# HDR-SFF and normal SFF per focus operator, metal screw), Figs. 7 and 8 (the same for the
# plastic letter and the chip, bar plots only), Figs. 5, 6 and 9 (3-D views of the depth maps),
# Table 2 (RMSE after each tone mapper).  The metric is eq. (6), :func:`hdrsff.metrics.rmse`.

TABLE1_OPERATORS: tuple[str, ...] = (
    "SML", "TENG", "WAVS", "LAPM", "LAP3", "SWML", "GDER", "SFRQ", "LAPD", "GLVM", "GLVA",
    "TENV", "GRAI", "WAVV", "BREN", "LAPE", "LAPV", "GRAS", "HISR", "GRAE", "SFIL", "GRA3",
)
"""The 22 focus operators of the paper's Table 1, in the paper's order (GRAI is hdrsff's GRAT)."""

EXPERIMENT_SPECIMENS: tuple[str, ...] = ("screw", "letter", "chip")
"""The paper's specimens: metal screw (Table 1, Fig. 5), plastic letter (Figs. 6, 7), chip (Figs. 8, 9)."""

PAPER_TABLE1_MM: dict[str, tuple[float, float]] = {
    "SML": (0.1368, 0.1608), "TENG": (0.1485, 0.3252), "WAVS": (0.1486, 0.1672), "LAPM": (0.1530, 0.1723),
    "LAP3": (0.1530, 0.1723), "SWML": (0.1538, 0.1759), "GDER": (0.1542, 0.3318), "SFRQ": (0.1543, 0.2638),
    "LAPD": (0.1553, 0.1697), "GLVM": (0.1560, 0.1670), "GLVA": (0.1574, 0.3384), "TENV": (0.1596, 0.2627),
    "GRAI": (0.1641, 0.3310), "WAVV": (0.1649, 0.1824), "BREN": (0.1712, 0.1960), "LAPE": (0.1720, 0.2183),
    "LAPV": (0.1723, 0.2162), "GRAS": (0.1746, 0.2531), "HISR": (0.1756, 0.3577), "GRAE": (0.1762, 0.1959),
    "SFIL": (0.2167, 0.4028), "GRA3": (0.2193, 0.3829),
}
"""Paper Table 1, metal screw: (HDR SFF, normal SFF) RMSE in mm (the paper writes "mm/pixel")."""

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

PAPER_Z_STEP_MM = 5.4 / 13
"""The paper's screw: 14 slices over a 5.4 mm scan, i.e. 0.415 mm between slices (taking the
range as first-to-last slice), to express its RMSE in z-steps."""

SIZES: dict[str, tuple[int, int]] = {"small": (128, 96), "default": (512, 384), "large": (1024, 768)}
"""Named image sizes (width, height) in pixels; the field of view is always 1024 x 768 µm."""

EXPERIMENTS: tuple[str, ...] = ("table1", "table2", "materials", "wlsr", "validate")

_ABSOLUTE_WARNING = ".*expects absolute luminance.*"


@dataclass(frozen=True)
class Settings:
    """Acquisition and reconstruction settings shared by the experiments (paper-like defaults).

    ``width`` x ``height`` pixels (field of view 1024 x 768 µm), ``n_slices`` focus positions
    over the specimen's height, the 5-exposure bracket of the simulator
    (:data:`hdrsff.simulate.DEFAULT_EXPOSURES_S`, two stops apart) for HDR-SFF and one
    auto-exposed frame per slice for plain SFF, ``noise`` scale of the camera noise, and the
    focus ``window`` (pixels) of both the focus measure and the depth reliability.
    """

    width: int = 512
    height: int = 384
    n_slices: int = 14
    exposures: tuple = DEFAULT_EXPOSURES_S
    noise: float = 1.0
    window: int = 9

    def describe(self) -> str:
        ex = ", ".join(f"{1e3 * t:g}" for t in self.exposures)
        return (f"{self.width}x{self.height} px, {self.n_slices} slices over the specimen's height, "
                f"bracket of {len(self.exposures)} exposures ({ex} ms) for HDR-SFF, one auto-exposed frame per "
                f"slice for normal SFF, camera noise x{self.noise:g}, focus window {self.window} px")


@dataclass
class Trial:
    """One specimen and seed: both acquisitions, loaded back from disk, and the ground truth.

    ``hdr_stack`` (exposure brackets) and ``plain_stack`` (auto exposure) are
    :class:`hdrsff.io.Stack` objects read from the manifests :func:`write_acquisition` wrote;
    ``truth`` is the true height map (µm), ``mask`` the specimen, ``z_step_um`` the slice
    spacing, ``pixel_um`` the pixel size.
    """

    specimen: str
    seed: int
    hdr_stack: "hio.Stack"
    plain_stack: "hio.Stack"
    truth: np.ndarray
    mask: np.ndarray
    z_um: np.ndarray
    z_step_um: float
    pixel_um: float
    camera: object = None  # the simulator's Camera (its true response curve), when known


def acquire(specimen: str, seed: int, settings: Settings, workdir) -> Trial:
    """Simulate ``specimen`` twice (``mode="bracket"`` and ``mode="auto"``, same seed, hence the
    same scene and per-slice radiance), write both acquisitions under ``workdir`` as a user's
    microscope would, and read them back with :func:`hdrsff.io.load_stack`."""
    from .simulate import simulate, write_acquisition

    workdir = Path(workdir)
    stacks = {}
    acq = None
    for mode in ("bracket", "auto"):
        acq = simulate(specimen, height=settings.height, width=settings.width, n_slices=settings.n_slices,
                       exposures=settings.exposures, mode=mode, noise=settings.noise, seed=seed)
        folder = write_acquisition(acq, workdir / f"{specimen}-seed{seed}-{mode}", overwrite=True)
        stacks[mode] = hio.load_stack(folder / "manifest.csv")
    z = stacks["bracket"].z.astype(np.float64)
    return Trial(specimen=specimen, seed=int(seed), hdr_stack=stacks["bracket"], plain_stack=stacks["auto"],
                 truth=acq.height_um.astype(np.float32), mask=acq.mask.astype(bool), z_um=z,
                 z_step_um=float(np.mean(np.diff(z))), pixel_um=float(acq.specimen.pixel_um),
                 camera=getattr(acq, "camera", None))


def tonemapped_grey(stack, hdr, name: str) -> np.ndarray:
    """The grey images SFF measures after tone mapper ``name``, reusing an HDR stage's radiance.

    Does what :func:`hdrsff.pipeline.hdr_stage` does after its merge (``tonemap_stack`` on the
    merged radiance; for a ``"bracket"`` operator -- Mertens -- on the LDR brackets re-read from
    ``stack``) and then :func:`hdrsff.pipeline.hdr_focus_images`, so the calibration and the
    merge are not repeated per tone mapper.  The test suite checks that the result equals
    ``load_focus_stack(stack, tonemap=name, response=hdr.response).grey``.
    """
    import warnings

    from .pipeline import hdr_focus_images
    from .tonemap import get as get_tonemapper
    from .tonemap import tonemap_stack

    kw = {}
    if get_tonemapper(name).kind == "bracket":
        kw = {"brackets": np.stack([np.stack(frames) for _, frames in stack.iter_slices()]),
              "exposures_s": np.asarray(stack.exposures, np.float64)}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_ABSOLUTE_WARNING, category=UserWarning)
        display = tonemap_stack(hdr.radiance, name, **kw)
    grey, _ = hdr_focus_images(dataclasses.replace(hdr, display=display), name)
    return grey


def depth_map(grey: np.ndarray, z_um, operator: str, *, window: int = 9, hdr: bool = True):
    """Depth (µm) of a grey stack with ``operator``: the pipeline's focus volume
    (:func:`hdrsff.pipeline.focus_volume_of`) then :func:`estimate_depth`, with the defaults, the
    fill's guide (each pixel at its sharpest slice), the focus images (for the halo gate) and the operator's
    homogeneity degree (for the peak floor, :func:`hdrsff.focus.gates.operator_degree`), as
    :func:`hdrsff.pipeline.reconstruct` passes them, with the halo re-pick where ``reconstruct`` makes
    it (:func:`hdrsff.focus.gates.repick_drift_for`: HDR focus images and an operator that responds to
    a smooth ramp; ``hdr=False`` for a single-exposure stack)."""
    from .focus.gates import operator_degree, repick_drift_for
    from .fusion import sharpest_slice_image
    from .pipeline import focus_volume_of

    vol = focus_volume_of(grey, operator, window)
    guide = sharpest_slice_image(grey, vol)
    return estimate_depth(vol, np.asarray(z_um, np.float64), window=window, guide=guide, images=grey,
                          degree=operator_degree(operator), repick_drift=repick_drift_for(operator, hdr)).depth


def score(depth: np.ndarray, trial: Trial) -> dict:
    """Eq. (6) RMSE over the whole frame and over the specimen mask, in µm and in z-steps,
    and the whole-frame MAE, bias and 95th-percentile error (µm)."""
    from . import metrics

    s = metrics.error_stats(depth, trial.truth, z_step_um=trial.z_step_um)
    rm = metrics.rmse(depth, trial.truth, trial.mask)
    return {"rmse_um": s.rmse_um, "rmse_steps": s.rmse_um / trial.z_step_um,
            "rmse_mask_um": rm, "rmse_mask_steps": rm / trial.z_step_um,
            "mae_um": s.mae_um, "bias_um": s.bias_um, "p95_um": s.p95_um, "z_step_um": trial.z_step_um}


def _seeds(seeds) -> list[int]:
    if isinstance(seeds, (int, np.integer)):
        return list(range(int(seeds)))
    return [int(s) for s in seeds]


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
        from .pipeline import load_focus_stack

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
    from .pipeline import DEFAULT_TONEMAP, load_focus_stack
    from .tonemap import TONEMAPPERS
    from .tonemap import get as get_tonemapper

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


class _Ticks:
    """Progress of an experiment: ``show(label)`` reports ``(done, total, label)``, ``advance()`` counts."""

    def __init__(self, progress, total: int):
        self.progress, self.total, self.done = progress, int(total), 0

    def show(self, label: str) -> None:
        _tick(self.progress, self.done, self.total, label)

    def advance(self) -> None:
        self.done += 1


def _trials(specimens, seeds, settings, workdir, ticks: _Ticks):
    """``(specimen, seed, trial)`` for every specimen and seed, simulated into ``workdir`` (a temporary
    folder by default); reports "simulating" and "HDR stage" (the caller advances past the latter)."""
    with _workdir(workdir) as wd:
        for spec in specimens:
            for seed in seeds:
                ticks.show(f"{spec} seed {seed}: simulating")
                trial = acquire(spec, seed, settings, wd)
                ticks.advance()
                ticks.show(f"{spec} seed {seed}: HDR stage")
                yield spec, seed, trial


@contextlib.contextmanager
def _workdir(workdir):
    if workdir is not None:
        Path(workdir).mkdir(parents=True, exist_ok=True)
        yield Path(workdir)
        return
    with tempfile.TemporaryDirectory(prefix="hdrsff-experiment-") as d:
        yield Path(d)


def _tick(progress, done, total, label):
    if progress is not None:
        progress(done, total, label)


# ---------------------------------------------------------------------------------------------
# summaries
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Stat:
    """Mean and spread over seeds: ``mean``, ``sd`` (sample standard deviation, ddof=1; 0 for
    one seed), ``n`` and the ``values`` themselves (seed order)."""

    mean: float
    sd: float
    n: int
    values: tuple

    @classmethod
    def of(cls, values) -> "Stat":
        v = np.asarray(list(values), np.float64)
        return cls(float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size), tuple(v.tolist()))

    def fmt(self, digits: int = 1) -> str:
        return f"{self.mean:.{digits}f} ± {self.sd:.{digits}f}" if self.n > 1 else f"{self.mean:.{digits}f}"


def summarise(records, by: tuple[str, ...], value: str = "rmse_um") -> dict[tuple, Stat]:
    """Group ``records`` by the fields ``by`` and summarise ``value`` over the rest (the seeds)."""
    groups: dict[tuple, list] = {}
    for r in records:
        groups.setdefault(tuple(r[k] for k in by), []).append(r[value])
    return {k: Stat.of(v) for k, v in groups.items()}


def _specimens_of(records) -> list[str]:
    return list(dict.fromkeys(r["specimen"] for r in records))


def _operators_of(records) -> list[str]:
    return list(dict.fromkeys(r["operator"] for r in records))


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


def _per_seed_mean_over_specimens(records, key: str, value: str = "rmse_steps") -> dict[str, Stat]:
    """For each ``key`` value: per seed the mean over specimens of ``value``, then a Stat over seeds."""
    acc: dict[tuple, list] = {}
    for r in records:
        acc.setdefault((r[key], r["seed"]), []).append(r[value])
    per: dict[str, list] = {}
    for (k, _seed), v in acc.items():
        per.setdefault(k, []).append(float(np.mean(v)))
    return {k: Stat.of(v) for k, v in per.items()}


# ---------------------------------------------------------------------------------------------
# Markdown
# ---------------------------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, dpi: int = 90) -> Path:
    plt = _plt()
    with hio.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return path


def plot_operator_bars(records, specimen: str, path, value: str = "rmse_um") -> Path:
    """Bar plot of HDR-SFF and normal SFF RMSE per operator for one specimen (the paper's Figs. 7, 8),
    mean over seeds with the sd as error bars."""
    plt = _plt()
    recs = [r for r in records if r["specimen"] == specimen]
    ops = _operators_of(recs)
    st = summarise(recs, ("operator", "mode"), value)
    x = np.arange(len(ops))
    fig, ax = plt.subplots(figsize=(10, 3.6), constrained_layout=True)
    for k, (mode, label, colour) in enumerate((("hdr", "HDR-SFF", "tab:blue"), ("normal", "normal SFF", "tab:orange"))):
        m = [st[(o, mode)].mean for o in ops]
        e = [st[(o, mode)].sd for o in ops]
        ax.bar(x + (k - 0.5) * 0.4, m, 0.4, yerr=e, label=label, color=colour, capsize=2)
    ax.set_xticks(x, ops, rotation=60, fontsize=8)
    unit = "z-steps" if value.endswith("steps") else "µm"
    ax.set_ylabel(f"RMSE ({unit})")
    n = len({r["seed"] for r in recs})
    zs = float(np.mean([r["z_step_um"] for r in recs]))
    ax.set_title(f"{specimen}: depth RMSE per focus operator (mean ± sd over {n} seed(s); z-step {zs:.1f} µm)",
                 fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, Path(path))


def plot_tonemap_ranking(records, path) -> Path:
    """Horizontal bars: mean z-step RMSE over specimens per tone mapper (± sd over seeds), with each
    specimen's value as a marker and the normal-SFF baseline as a dashed line."""
    plt = _plt()
    hdr = [r for r in records if r["mode"] == "hdr"]
    base = [r for r in records if r["mode"] == "normal"]
    rows = table2_rows(records)
    overall = _per_seed_mean_over_specimens(hdr, "tonemap")
    steps = summarise(hdr, ("tonemap", "specimen"), "rmse_steps")
    specs = _specimens_of(hdr)
    names = [r["tonemap"] for r in rows][::-1]
    y = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(7.5, 0.32 * len(names) + 1.4), constrained_layout=True)
    ax.barh(y, [overall[n].mean for n in names], xerr=[overall[n].sd for n in names], color="0.75",
            capsize=2, label="mean over specimens")
    for s, mk in zip(specs, "os^Dv<>"):
        ax.plot([steps[(n, s)].mean for n in names], y, mk, ms=4, label=s, ls="none")
    if base:
        b = _per_seed_mean_over_specimens(base, "mode")["normal"].mean
        ax.axvline(b, ls="--", color="tab:red", lw=1, label="normal SFF (mean)")
    ax.set_yticks(y, names, fontsize=8)
    ax.set_xlabel("RMSE (z-steps)")
    ax.set_title("Depth RMSE after each tone mapper (SML)", fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(axis="x", alpha=0.3)
    return _save(fig, Path(path))


def plot_depth_3d(depths: dict, truth: np.ndarray, path, *, pixel_um: float, title: str = "",
                  max_grid: int = 128) -> Path:
    """3-D views of depth maps beside the ground truth (the paper's Figs. 5, 6, 9).

    ``depths`` maps a panel title to a depth map (µm); the truth is the last panel.  The maps
    are subsampled by a stride so that the mesh has at most ``max_grid`` points per side; every
    panel has the truth's height range.
    """
    plt = _plt()
    panels = list(depths.items()) + [("ground truth", truth)]
    h, w = truth.shape
    st = max(1, int(np.ceil(max(h, w) / max_grid)))
    lo, hi = float(np.min(truth)), float(np.max(truth))
    pad = 0.1 * max(hi - lo, 1.0)
    fig = plt.figure(figsize=(4.2 * len(panels), 3.8), constrained_layout=True)
    for i, (name, d) in enumerate(panels, 1):
        ax = fig.add_subplot(1, len(panels), i, projection="3d")
        dd = np.clip(np.asarray(d, np.float32)[::st, ::st], lo - pad, hi + pad)
        yy, xx = np.mgrid[0:dd.shape[0], 0:dd.shape[1]] * (st * pixel_um)
        ax.plot_surface(xx, -yy, dd, cmap="viridis", vmin=lo, vmax=hi, rstride=1, cstride=1, linewidth=0,
                        antialiased=False)
        ax.set_zlim(lo - pad, hi + pad)
        ax.set_box_aspect((float(xx.max()), float(yy.max()), max(hi - lo, 1.0) * 1.5))
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("x (µm)", fontsize=7)
        ax.set_ylabel("y (µm)", fontsize=7)
        ax.set_zlabel("z (µm)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.locator_params(axis="z", nbins=4)
        ax.view_init(elev=40, azim=-60)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, Path(path))


# ---------------------------------------------------------------------------------------------
# files and the one-command runner
# ---------------------------------------------------------------------------------------------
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
    from .focus import get_operator
    from .simulate import SPECIMENS
    from .tonemap import get as get_tonemapper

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


# ---------------------------------------------------------------------------------------------
# option parsing shared by the command line
# ---------------------------------------------------------------------------------------------
def parse_list(text: str | None) -> list[str] | None:
    """``"a, b,c"`` -> ``["a", "b", "c"]``; None or empty -> None (the default)."""
    if text is None or not str(text).strip():
        return None
    return [t.strip() for t in str(text).split(",") if t.strip()]


def parse_seeds(text) -> list[int]:
    """``--seeds``: ``"N"`` means seeds ``0 .. N-1``; ``"4,7,9"`` names them."""
    s = str(text).strip()
    try:
        if "," in s:
            seeds = [int(t) for t in s.split(",") if t.strip()]
        else:
            n = int(s)
            if n < 1:
                raise HdrsffError(f"--seeds must be at least 1, got {n}")
            seeds = list(range(n))
    except ValueError:
        raise HdrsffError(f"--seeds must be a count or comma-separated integers, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise HdrsffError(f"--seeds must name distinct non-negative integers, got {text!r}")
    return seeds


def make_settings(size: str = "default", width: int | None = None, height: int | None = None,
                  slices: int = 14) -> Settings:
    """Settings from ``--size`` (:data:`SIZES`), overridden by ``--width`` / ``--height``."""
    if size not in SIZES:
        raise HdrsffError(f"--size must be one of {', '.join(SIZES)}, not {size!r}")
    w, h = SIZES[size]
    w, h = int(width or w), int(height or h)
    if w < 32 or h < 32:
        raise HdrsffError(f"--width and --height must be at least 32 pixels, got {w}x{h}")
    if slices < 3:
        raise HdrsffError(f"--slices must be at least 3, got {slices}")
    return Settings(width=w, height=h, n_slices=int(slices))
