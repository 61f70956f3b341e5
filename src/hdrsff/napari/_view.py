"""``hdrsff view OUT_DIR``: an output folder of ``hdrsff reconstruct`` in napari, with the
Reconstruct and Measure docks, and the 3-D view of the surface."""
from __future__ import annotations

from . import _layers


def show_outputs(viewer, out_dir) -> list:
    """Add the result layers of ``out_dir`` (:func:`hdrsff.napari._layers.folder_layers`) to
    ``viewer``; returns the layers added."""
    added = []
    for data, kwargs, kind in _layers.folder_layers(out_dir):
        added.append(getattr(viewer, f"add_{kind}")(data, **kwargs))
    return added


def show_3d(viewer, *, angles=(0.0, -20.0, -40.0)) -> None:
    """The surface in 3-D, seen obliquely (``angles``: napari's camera angles; (0, 0, 0) looks
    straight down on it): the flat image layers hidden (in 3-D they would be a plane through the
    surface), the camera fitted to the scene."""
    viewer.dims.ndisplay = 3
    for layer in viewer.layers:
        layer.visible = layer.name == _layers.SURFACE
    viewer.reset_view()
    viewer.scene.camera.angles = angles


def view(out_dir) -> None:
    """Open ``out_dir`` in a napari window (blocks until it is closed)."""
    import napari

    from ._measure import MeasureWidget

    layers = _layers.folder_layers(out_dir)  # a bad folder is a one-line error before any window
    viewer = napari.Viewer(title=f"hdrsff: {out_dir}")
    for data, kwargs, kind in layers:
        getattr(viewer, f"add_{kind}")(data, **kwargs)
    viewer.window.add_dock_widget(MeasureWidget(viewer), name="Measure", area="right")
    napari.run()
