"""The "Measure" dock widget: the height profile along a line drawn with a Shapes layer, plotted,
with its ISO 21920-2 parameters (Ra, Rq, Rz: :func:`hdrsff.metrology.profile_parameters`) and, when
asked, the height of the step the line crosses (:func:`hdrsff.metrology.step_height`).

The line's ends are taken from the Shapes layer's world coordinates (µm) into the depth layer's
pixels, so a line drawn on any layer of the same scene measures the depth map under it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from magicgui.widgets import CheckBox, Container, Label

from . import _layers


@dataclass
class LineMeasure:
    """A profile: ``t_um`` along the line, ``heights_um`` (NaN off the map's finite values), its
    parameters and, when asked and found, the step height (else ``step_error`` says why)."""

    t_um: np.ndarray
    heights_um: np.ndarray
    parameters: dict
    step: dict | None = None
    step_error: str | None = None
    line: tuple = field(default=())

    def text(self) -> str:
        """The numbers in one short block."""
        p = self.parameters
        lines = [f"length {p['length_um']:.4g} µm",
                 f"Ra {p['Ra']:.4g} µm   Rq {p['Rq']:.4g} µm   Rz {p['Rz']:.4g} µm"]
        if self.step is not None:
            lines.append(f"step {self.step['height_um']:.4g} ± {self.step['uncertainty_um']:.2g} µm")
        elif self.step_error:
            lines.append(f"step: {self.step_error}")
        return "\n".join(lines)


def measure_line(depth, p0_rc, p1_rc, pixel_um: float, *, step: bool = False) -> LineMeasure:
    """The profile of ``depth`` from pixel ``p0_rc`` to ``p1_rc`` ((row, column), fractional
    allowed) sampled one pixel apart (:func:`hdrsff.metrology.profile`), and its parameters."""
    from ..metrology import profile, profile_parameters, step_height

    line = (float(p0_rc[1]), float(p0_rc[0]), float(p1_rc[1]), float(p1_rc[0]))  # (x0, y0, x1, y1)
    t, h = profile(depth, line, pixel_um)
    m = LineMeasure(t, h, profile_parameters(h, spacing_um=float(pixel_um)), line=line)
    if step:
        try:
            m.step = step_height(depth, line, pixel_um)
        except ValueError as e:
            m.step_error = str(e)
    return m


def line_in_pixels(shapes, depth_layer) -> tuple[np.ndarray, np.ndarray] | None:
    """The ends of the last line (or path) of a Shapes layer in the depth layer's pixels
    ((row, column) each), through world coordinates; None where the layer has no line."""
    kinds = list(getattr(shapes, "shape_type", []))
    idx = [i for i, k in enumerate(kinds) if k in ("line", "path")]
    if not idx:
        return None
    pts = np.asarray(shapes.data[idx[-1]], np.float64)[:, -2:]
    s_scale, s_shift = np.asarray(shapes.scale)[-2:], np.asarray(shapes.translate)[-2:]
    d_scale, d_shift = np.asarray(depth_layer.scale)[-2:], np.asarray(depth_layer.translate)[-2:]
    px = ((pts * s_scale + s_shift) - d_shift) / d_scale
    return px[0], px[-1]


class MeasureWidget(Container):
    """The profile of the depth layer along the last line drawn in a Shapes layer."""

    def __init__(self, napari_viewer):
        super().__init__(labels=False)
        self.viewer = napari_viewer
        self.step = CheckBox(text="step height across the line", value=False)
        self.result = Label(value="draw a line on a Shapes layer over the depth map")
        self.extend([self.step, self.result])
        self.measure: LineMeasure | None = None
        self._figure, self._axes, self._canvas = _plot_canvas()
        self.native.layout().addWidget(self._canvas)
        self.step.changed.connect(lambda *_: self.update())
        napari_viewer.layers.events.inserted.connect(self._watch)
        for layer in napari_viewer.layers:
            self._watch_layer(layer)

    def _watch(self, event):
        self._watch_layer(event.value)
        self.update()

    def _watch_layer(self, layer):
        if layer.__class__.__name__ == "Shapes":
            layer.events.data.connect(lambda *_: self.update())

    def _layer(self, kind: str, name: str | None = None):
        for layer in reversed(list(self.viewer.layers)):
            if layer.__class__.__name__ == kind and (name is None or layer.name == name):
                return layer
        return None

    def update(self) -> LineMeasure | None:
        """Measure the last line again (on a change of the Shapes layer or of the options)."""
        depth, shapes = self._layer("Image", _layers.DEPTH), self._layer("Shapes")
        if depth is None or shapes is None:
            return None
        ends = line_in_pixels(shapes, depth)
        if ends is None:
            return None
        try:
            m = measure_line(np.asarray(depth.data), ends[0], ends[1], float(depth.scale[-1]),
                             step=bool(self.step.value))
        except ValueError as e:
            self.result.value = str(e)
            return None
        self.measure = m
        self.result.value = m.text()
        self._draw(m)
        return m

    def _draw(self, m: LineMeasure):
        ax = self._axes
        ax.clear()
        ax.plot(m.t_um, m.heights_um, lw=1.2)
        ax.set_xlabel("along the line (µm)")
        ax.set_ylabel("height (µm)")
        self._figure.tight_layout()
        self._canvas.draw_idle()


def _plot_canvas():
    """A small matplotlib figure in a Qt canvas for the dock."""
    from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4, 2.6), dpi=90)
    ax = fig.add_subplot(111)
    canvas = FigureCanvasQTAgg(fig)
    canvas.setMinimumHeight(200)
    return fig, ax, canvas
