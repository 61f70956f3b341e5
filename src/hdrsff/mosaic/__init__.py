"""XY mosaics and batches of stacks on Dask: the tiles of a scan reconstructed as tasks, registered
from their overlaps, blended into one height map written as OME-Zarr.

* :mod:`.manifest` -- the mosaic manifest (``file,z_um,exposure_s,x_um,y_um``) grouped into tiles, or a
  folder of OME-TIFF stacks with their stage positions;
* :mod:`.tasks` -- the response calibrated once, one Dask task per tile, the client;
* :mod:`.register` -- phase correlation on the overlaps and the global least-squares placement;
* :mod:`.blend` -- per-tile z offsets and feathered, reliability-weighted blending;
* :mod:`.zarr_out` -- the OME-NGFF 0.5 multiscale output;
* :mod:`.run` -- :func:`run_mosaic`, what ``hdrsff mosaic`` runs.
"""
from __future__ import annotations

from .manifest import TileSpec, load_tile, read_mosaic, read_mosaic_manifest
from .run import MosaicResult, run_mosaic

__all__ = ["TileSpec", "read_mosaic", "read_mosaic_manifest", "load_tile", "run_mosaic", "MosaicResult"]
