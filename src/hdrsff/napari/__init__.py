"""hdrsff in napari: open a focal stack, reconstruct it with a click, look at the depth map, the
all-in-focus image and the 3-D surface, measure a height profile.

The plugin is declared to napari by ``napari.yaml`` (npe2, entry point ``napari.manifest``) and
installed with the ``napari`` extra (``pip install 'hdrsff[napari]'``):

* reader (:mod:`._reader`): a CSV manifest, a folder of frames, an OME-TIFF or OME-Zarr stack as an
  image layer (z and exposure axes, scaled in µm); an output folder of ``hdrsff reconstruct`` as
  its result layers;
* widget "Reconstruct" (:mod:`._widget`): the options of :class:`hdrsff.options.ReconstructOptions`,
  run in a thread worker with a progress bar and Cancel; "Save all outputs" as the CLI writes them;
* writer (:mod:`._writer`): the depth layer as the float32 height TIFF of formats.md;
* widget "Measure" (:mod:`._measure`): the height profile along a line of a Shapes layer, its Ra,
  Rq, Rz and step height (:mod:`hdrsff.metrology`).

``hdrsff view OUT_DIR`` opens an output folder (:mod:`._view`).  The layers themselves are built by
the pure functions of :mod:`._layers`.  ``napari`` is always
imported absolutely (this package's name does not shadow it).
"""
from __future__ import annotations
