"""The "Reconstruct" dock widget: the options of :class:`hdrsff.options.ReconstructOptions`, Run in
a thread worker (the viewer stays live), a progress bar fed by the pipeline's progress callback,
Cancel, and "Save all outputs" as ``hdrsff reconstruct`` writes them.

The reconstruction runs :func:`hdrsff.pipeline.reconstruct` on the stack the selected layer was
read from; its arrays become the layers of :func:`hdrsff.napari._layers.reconstruction_layers`
unchanged.  Cancel makes the progress callback raise :class:`hdrsff.errors.Cancelled`, which the
runner lets through once its threads have stopped: no layer is added and nothing is written.
Errors are one-line notifications, never a traceback.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

from magicgui.widgets import CheckBox, ComboBox, Container, FloatSpinBox, Label, ProgressBar, PushButton, SpinBox
from qtpy.QtCore import QObject, Signal

from . import _layers
from ..align import MODELS
from ..errors import Cancelled, HdrsffError
from ..focus import OPERATORS
from ..options import METHODS, ReconstructOptions
from ..tonemap import TONEMAPPERS

DEFAULTS = ReconstructOptions()


@dataclass
class Outcome:
    """What a run ended with: ``rec`` (done), ``cancelled``, or ``error`` (its one-line message)."""

    rec: object = None
    cancelled: bool = False
    error: str | None = None


def run_reconstruction(source: str, z_step: float | None, options: ReconstructOptions, progress) -> Outcome:
    """:func:`hdrsff.pipeline.reconstruct` of ``source`` (a folder or TIFF without z metadata: the
    z step given, else the reader's assumed one), as an :class:`Outcome` rather than an exception."""
    from ..pipeline import reconstruct
    from ._reader import open_stack

    try:
        stack, _assumed = open_stack(Path(source), z_step)
        return Outcome(rec=reconstruct(stack, options, progress=progress))
    except Cancelled:
        return Outcome(cancelled=True)
    except HdrsffError as e:
        return Outcome(error=str(e))


def save_outputs(rec, out_dir, pixel_size_um: float | None = None) -> dict:
    """The output folder of ``hdrsff reconstruct`` (:func:`hdrsff.outputs.write_outputs`, as the CLI
    calls it at its defaults; ``pixel_size_um``: its ``--pixel-size``)."""
    from ..outputs import write_outputs

    return write_outputs(rec, out_dir, pixel_size_um=pixel_size_um)


class _Bridge(QObject):
    """Carries the worker thread's progress to the widget in the GUI thread (a queued signal)."""

    progressed = Signal(str, int, int)


class ReconstructWidget(Container):
    """Reconstruct the selected stack layer with the chosen options; the results as layers."""

    def __init__(self, napari_viewer):
        super().__init__(labels=True)
        self.viewer = napari_viewer
        self.stack = ComboBox(label="stack", choices=self._stack_layers)
        self.focus = ComboBox(label="focus operator", choices=OPERATORS, value=DEFAULTS.focus)
        self.window = SpinBox(label="window (px)", min=1, max=101, step=2, value=DEFAULTS.window)
        self.tonemap = ComboBox(label="tone mapper", choices=TONEMAPPERS, value=DEFAULTS.tonemap)
        self.method = ComboBox(label="method", choices=METHODS, value=DEFAULTS.method)
        self.align = CheckBox(text="align the slices", value=DEFAULTS.align)
        self.align_model = ComboBox(label="alignment model", choices=MODELS, value=DEFAULTS.align_model)
        self.segment = CheckBox(text="segment the specimen", value=DEFAULTS.segment)
        self.grabcut = CheckBox(text="refine the mask with GrabCut", value=DEFAULTS.grabcut)
        self.z_step = FloatSpinBox(label="z step (µm, 0: the files')", min=0.0, max=1e6, step=0.1, value=0.0)
        self.pixel_size = FloatSpinBox(label="pixel size (µm, 0: the files')", min=0.0, max=1e4, step=0.01,
                                       value=0.0)
        self.run_button = PushButton(text="Run")
        self.cancel_button = PushButton(text="Cancel", enabled=False)
        self.progress = ProgressBar(label="progress", min=0, max=1, value=0)
        self.status = Label(value="")
        self.save_button = PushButton(text="Save all outputs…", enabled=False)
        self.extend([self.stack, self.focus, self.window, self.tonemap, self.method, self.align, self.align_model,
                     self.segment, self.grabcut, self.z_step, self.pixel_size, self.run_button, self.cancel_button,
                     self.progress, self.status, self.save_button])
        self.run_button.changed.connect(self.run)
        self.cancel_button.changed.connect(self.cancel)
        self.save_button.changed.connect(self._ask_save)
        self._bridge = _Bridge()
        self._bridge.progressed.connect(self._progressed)
        self._stop = threading.Event()
        self.worker = None
        self.rec = None
        for ev in (napari_viewer.layers.events.inserted, napari_viewer.layers.events.removed):
            ev.connect(lambda _e: self.stack.reset_choices())

    # ---- options -------------------------------------------------------------------------
    def _stack_layers(self, _widget=None) -> list:
        return [(ly.name, ly) for ly in self.viewer.layers if "hdrsff_source" in getattr(ly, "metadata", {})]

    def options(self) -> ReconstructOptions:
        """The options chosen (those the widget does not show: their defaults; the radiance is not
        kept, as the CLI without --save-radiance)."""
        return ReconstructOptions(focus=self.focus.value, window=int(self.window.value), tonemap=self.tonemap.value,
                                  method=self.method.value, align=bool(self.align.value),
                                  align_model=self.align_model.value, segment=bool(self.segment.value),
                                  grabcut=bool(self.grabcut.value), keep_radiance=False)

    # ---- run -----------------------------------------------------------------------------
    def run(self, *_):
        """Start the reconstruction of the selected stack in a thread worker (returned)."""
        from napari.qt.threading import create_worker
        from napari.utils.notifications import show_error

        layer = self.stack.value
        if layer is None:
            show_error("Reconstruct: open a stack first (a manifest, a folder of frames, an OME-TIFF or OME-Zarr)")
            return None
        try:
            opts = self.options().checked_batch()
        except HdrsffError as e:
            show_error(str(e))
            return None
        self._stop = stop = threading.Event()
        emit = self._bridge.progressed.emit

        def progress(stage, done, total):
            if stop.is_set():
                raise Cancelled()
            emit(str(stage), int(done), int(total))

        z_step = float(self.z_step.value) or None
        self.worker = create_worker(run_reconstruction, layer.metadata["hdrsff_source"], z_step, opts, progress,
                                    _start_thread=False)
        self.worker.returned.connect(self._finished)
        self.worker.errored.connect(self._crashed)  # napari notifies the error itself
        self._busy(True, "reconstructing…")
        self.worker.start()
        return self.worker

    def cancel(self, *_):
        """Stop the running reconstruction at its next progress call (no layers, nothing written)."""
        self._stop.set()
        self.status.value = "cancelling…"

    def _progressed(self, stage: str, done: int, total: int):
        self.progress.max = max(int(total), 1)
        self.progress.value = min(int(done), self.progress.max)
        self.status.value = f"{stage} {done}/{total}"

    def _busy(self, busy: bool, text: str):
        self.run_button.enabled = not busy
        self.cancel_button.enabled = busy
        self.save_button.enabled = not busy and self.rec is not None
        self.status.value = text

    def _finished(self, outcome: Outcome):
        from napari.utils.notifications import show_error

        if outcome.error:
            show_error(outcome.error)
            self._busy(False, "failed")
        elif outcome.cancelled:
            self._busy(False, "cancelled")
        else:
            self.rec = outcome.rec
            self.show_result(outcome.rec)
            self.progress.value = self.progress.max
            self._busy(False, "done")

    def _crashed(self, _error):
        self._busy(False, "failed")

    def show_result(self, rec):
        """The reconstruction's layers, replacing those of an earlier run."""
        for data, kwargs, kind in _layers.reconstruction_layers(rec, self.pixel_size_um()):
            name = kwargs["name"]
            if name in self.viewer.layers:
                self.viewer.layers.remove(name)
            getattr(self.viewer, f"add_{kind}")(data, **kwargs)

    def pixel_size_um(self) -> float | None:
        """The pixel size given (µm), or None: the stack's metadata's (else 1 µm)."""
        return float(self.pixel_size.value) or None

    # ---- save ----------------------------------------------------------------------------
    def _ask_save(self, *_):
        from qtpy.QtWidgets import QFileDialog

        folder = QFileDialog.getExistingDirectory(self.native, "Save all outputs into a folder")
        if folder:
            self.save(folder)

    def save(self, out_dir):
        """Write the last reconstruction's output folder as the CLI does, in a thread worker (returned)."""
        from napari.qt.threading import create_worker

        rec, px = self.rec, self.pixel_size_um()

        def work():
            try:
                save_outputs(rec, out_dir, px)
                return None
            except HdrsffError as e:
                return str(e)

        worker = create_worker(work, _start_thread=False)
        worker.returned.connect(self._saved)
        worker.errored.connect(self._crashed)
        self._busy(True, f"writing {out_dir}…")
        self.cancel_button.enabled = False
        worker.start()
        return worker

    def _saved(self, error: str | None):
        from napari.utils.notifications import show_error

        if error:
            show_error(error)
        self._busy(False, "failed" if error else "saved")
