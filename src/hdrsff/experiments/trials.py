"""The trial shared by the paper's experiments (Table 1, Table 2, the materials figures 5-9).

The paper's experiments (``shared/paper/hdr_sff_paper.txt``, "Experimental results") run here on
simulated acquisitions: :func:`acquire` simulates one specimen and seed twice from the same scene
(exposure brackets for HDR-SFF, one auto-exposed frame per slice for normal SFF), writes both to
disk and reads them back with :func:`hdrsff.io.load_stack` into a :class:`Trial`, so the real
input path is exercised.  The simulated stacks have no stage drift (like the paper's motorised
stage), so the slices are measured as acquired: no slice alignment (``reconstruct(...,
align=False)`` gives the same depth maps).  The tables take the focus images from
:func:`hdrsff.pipeline.load_focus_stack`, and :func:`depth_map` measures focus and estimates depth
exactly as :func:`hdrsff.pipeline.reconstruct` does, so improvements to the pipeline flow into the
tables; :func:`score` is the paper's eq. (6) (:func:`hdrsff.metrics.rmse`) over the whole frame and over
the specimen mask, in µm and in z-steps.  :class:`Settings` holds the acquisition and focus
settings; ``_trials`` yields the trial of every specimen and seed to the tables, with their
progress (``_Ticks``).
"""
from __future__ import annotations

import contextlib
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import io as hio
from ..focus.depth import estimate_depth
from ..simulate.acquire import DEFAULT_EXPOSURES_S

EXPERIMENT_SPECIMENS: tuple[str, ...] = ("screw", "letter", "chip")
"""The paper's specimens: metal screw (Table 1, Fig. 5), plastic letter (Figs. 6, 7), chip (Figs. 8, 9)."""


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
    from ..simulate import simulate, write_acquisition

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


def depth_map(grey: np.ndarray, z_um, operator: str, *, window: int = 9, hdr: bool = True):
    """Depth (µm) of a grey stack with ``operator``: the pipeline's focus volume
    (:func:`hdrsff.pipeline.focus_volume_of`) then :func:`estimate_depth`, with the defaults, the
    fill's guide (each pixel at its sharpest slice), the focus images (for the halo gate) and the operator's
    homogeneity degree (for the peak floor, :func:`hdrsff.focus.gates.operator_degree`), as
    :func:`hdrsff.pipeline.reconstruct` passes them, with the halo re-pick where ``reconstruct`` makes
    it (:func:`hdrsff.focus.gates.repick_drift_for`: HDR focus images and an operator that responds to
    a smooth ramp; ``hdr=False`` for a single-exposure stack)."""
    from ..focus.gates import operator_degree, repick_drift_for
    from ..fusion import sharpest_slice_image
    from ..pipeline import focus_volume_of

    vol = focus_volume_of(grey, operator, window)
    guide = sharpest_slice_image(grey, vol)
    return estimate_depth(vol, np.asarray(z_um, np.float64), window=window, guide=guide, images=grey,
                          degree=operator_degree(operator), repick_drift=repick_drift_for(operator, hdr)).depth


def score(depth: np.ndarray, trial: Trial) -> dict:
    """Eq. (6) RMSE over the whole frame and over the specimen mask, in µm and in z-steps,
    and the whole-frame MAE, bias and 95th-percentile error (µm)."""
    from .. import metrics

    s = metrics.error_stats(depth, trial.truth, z_step_um=trial.z_step_um)
    rm = metrics.rmse(depth, trial.truth, trial.mask)
    return {"rmse_um": s.rmse_um, "rmse_steps": s.rmse_um / trial.z_step_um,
            "rmse_mask_um": rm, "rmse_mask_steps": rm / trial.z_step_um,
            "mae_um": s.mae_um, "bias_um": s.bias_um, "p95_um": s.p95_um, "z_step_um": trial.z_step_um}


def _seeds(seeds) -> list[int]:
    if isinstance(seeds, (int, np.integer)):
        return list(range(int(seeds)))
    return [int(s) for s in seeds]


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
