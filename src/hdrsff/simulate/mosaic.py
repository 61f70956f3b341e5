"""Simulated XY mosaics: one large specimen scanned as a grid of overlapping stage positions.

:func:`simulate_mosaic` builds one specimen over the whole scanned area
(:func:`~.specimens.make_specimen`) and renders every stage position as its own bracketed focal stack
through the same microscope and camera as a single field (:func:`~.acquire.simulate`, given the
tile's crop of the specimen).  What a real scan adds is modelled with exact truth:

* the grid overlap (``overlap``, a fraction of the tile);
* a random stage position error per tile (integer pixels, each axis uniform in
  ``[-stage_error_px, stage_error_px]``): the tile's true position differs from the commanded one
  that its manifest rows record;
* a drift of the stage's z reference, linear in the scan order, ``z_drift_slices`` focus steps from
  the first tile to the last: a tile whose reference has drifted by ``d`` records ``z`` where the
  focal plane really is at ``z + d``, so it sees the surface at ``height - d``.

Each tile is rendered from a crop padded by the largest defocus blur, then cut to the tile, so that
the overlap of two tiles holds the same light (no border effect of the blur at a tile's edge).
:func:`write_mosaic` writes every tile as :func:`~.acquire.write_acquisition` does, one mosaic
manifest ``file,z_um,exposure_s,x_um,y_um`` over all of them, and the mosaic's truth.
"""
from __future__ import annotations

import csv
import json
import shutil
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .acquire import DEFAULT_EXPOSURES_S, Acquisition, simulate
from .specimens import Specimen, make_specimen

__all__ = ["MosaicAcquisition", "simulate_mosaic", "write_mosaic", "mosaic_layout", "crop_specimen"]


@dataclass
class MosaicAcquisition:
    """A simulated mosaic: its tiles, where they really are, and the truth of the whole field.

    Attributes
    ----------
    tiles : the :class:`~.acquire.Acquisition` of every tile, in scan (row-major) order.
    grid : (rows, cols).
    nominal_px : (N, 2) commanded (y, x) position of every tile's top-left pixel on the field grid.
    true_px : (N, 2) its true position (nominal + stage error), integer pixels.
    z_drift_um : (N,) drift of the z reference of every tile (µm): the tile sees ``height - drift``.
    specimen : the :class:`~.specimens.Specimen` of the whole field (its true height map).
    z_step_um : the focus step of the tiles' stacks.
    pixel_um : pixel size (µm).
    """

    tiles: list[Acquisition]
    grid: tuple[int, int]
    nominal_px: np.ndarray
    true_px: np.ndarray
    z_drift_um: np.ndarray
    specimen: Specimen
    z_step_um: float
    pixel_um: float
    params: dict = field(default_factory=dict)

    @property
    def tile_shape(self) -> tuple[int, int]:
        return self.tiles[0].specimen.shape

    def tile_name(self, k: int) -> str:
        r, c = divmod(k, self.grid[1])
        return f"tile_r{r}_c{c}"


def mosaic_layout(grid, tile_shape, overlap: float, stage_error_px: int, seed: int):
    """Commanded and true top-left (y, x) pixels of a ``grid`` of tiles overlapping by ``overlap``.

    The pitch is ``round(tile * (1 - overlap))``; the true positions add an integer stage error,
    each axis uniform in ``[-stage_error_px, stage_error_px]``, shifted so that no tile leaves the
    field (the field is the bounding box of the true positions).  Returns
    ``(nominal, true, field_shape)``.
    """
    rows, cols = (int(v) for v in grid)
    th, tw = (int(v) for v in tile_shape)
    pitch = np.array([round(th * (1 - overlap)), round(tw * (1 - overlap))], int)
    rr, cc = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    nominal = np.stack([rr.ravel(), cc.ravel()], 1) * pitch
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EA1]))
    err = rng.integers(-int(stage_error_px), int(stage_error_px) + 1, size=nominal.shape)
    true = nominal + err
    lo = true.min(0)
    nominal, true = nominal - lo, true - lo
    shape = tuple(int(v) for v in true.max(0) + (th, tw))
    return nominal, true, shape


def crop_specimen(spec: Specimen, y0: int, x0: int, h: int, w: int, dz_um: float = 0.0) -> Specimen:
    """The part ``[y0:y0+h, x0:x0+w]`` of ``spec``, its heights lowered by ``dz_um``."""
    sl = np.s_[y0:y0 + h, x0:x0 + w]

    def cut(a):
        return None if a is None else np.ascontiguousarray(a[sl])

    return replace(spec, height_um=(spec.height_um[sl] - np.float32(dz_um)).astype(np.float32),
                   albedo=cut(spec.albedo), specular=cut(spec.specular), roughness=cut(spec.roughness),
                   mask=cut(spec.mask), material=cut(spec.material), textureless=cut(spec.textureless))


def _cut_acquisition(acq: Acquisition, spec: Specimen, pad: int) -> Acquisition:
    """``acq`` rendered on a crop padded by ``pad`` pixels, cut down to its centre ``spec``."""
    H, W = spec.shape
    sl = np.s_[pad:pad + H, pad:pad + W]
    frames = [[np.ascontiguousarray(f[sl]) for f in row] for row in acq.frames]
    params = dict(acq.params, height=H, width=W, render_pad_px=pad)
    return replace(acq, frames=frames, radiance=np.ascontiguousarray(acq.radiance[:, pad:pad + H, pad:pad + W]),
                   specimen=spec, params=params,
                   vignetting=None if acq.vignetting is None else acq.vignetting[sl],
                   pixel_gain=None if acq.pixel_gain is None else acq.pixel_gain[sl])


def simulate_mosaic(name: str = "screw", *, grid=(4, 4), tile_height: int = 72, tile_width: int = 96,
                    overlap: float = 0.10, stage_error_px: int = 5, z_drift_slices: float = 1.0,
                    n_slices: int = 8, exposures=DEFAULT_EXPOSURES_S, max_blur_px: float = 4.0,
                    noise: float = 1.0, seed: int = 0, pixel_um: float = 4.0,
                    relief_um: float | None = None) -> MosaicAcquisition:
    """Simulate a ``grid`` mosaic of ``tile_height`` x ``tile_width`` bracketed focal stacks.

    Every tile has the same focus sweep (the height range of the whole specimen, ``n_slices``
    slices), the same bracket ``exposures`` and the same lamp (set on the first tile as
    :func:`~.acquire.simulate` does), and its own camera noise (seed ``seed + 1 + k``).  See the
    module docstring for the stage errors and the z drift.
    """
    nominal, true, (FH, FW) = mosaic_layout(grid, (tile_height, tile_width), overlap, stage_error_px, seed)
    n = len(true)
    spec = make_specimen(name, height=FH, width=FW, seed=seed, pixel_um=pixel_um, relief_um=relief_um)
    z_lo, z_hi = float(spec.height_um.min()), float(spec.height_um.max())
    step = (z_hi - z_lo) / (n_slices - 1)
    drift = (np.linspace(0.0, float(z_drift_slices) * step, n) if n > 1 else np.zeros(1)).astype(np.float64)
    kappa = float(max_blur_px) / max(z_hi - z_lo, 1e-9)
    pad = int(np.ceil(3 * max_blur_px)) + 2
    padded = replace(spec, **{k: np.pad(getattr(spec, k), pad, mode="reflect")
                              for k in ("height_um", "albedo", "specular", "roughness", "mask")},
                     material=None if spec.material is None else np.pad(spec.material, pad, mode="reflect"),
                     textureless=None if spec.textureless is None else np.pad(spec.textureless, pad, mode="reflect"))
    tiles, irradiance = [], None
    for k in range(n):
        y, x = (int(v) for v in true[k])
        big = crop_specimen(padded, y, x, tile_height + 2 * pad, tile_width + 2 * pad, drift[k])
        acq = simulate(name, specimen=big, n_slices=n_slices, exposures=exposures, noise=noise, seed=seed + 1 + k,
                       z_range_um=(z_lo, z_hi), kappa_px_per_um=kappa, irradiance=irradiance)
        irradiance = acq.params["irradiance"]
        tiles.append(_cut_acquisition(acq, crop_specimen(spec, y, x, tile_height, tile_width, drift[k]), pad))
    params = dict(specimen=name, grid=list(grid), tile_height=tile_height, tile_width=tile_width, overlap=overlap,
                  stage_error_px=stage_error_px, z_drift_slices=z_drift_slices, n_slices=n_slices,
                  exposures_s=[float(t) for t in exposures], seed=seed, pixel_um=pixel_um, field=[FH, FW],
                  max_blur_px=max_blur_px, noise=noise)
    return MosaicAcquisition(tiles=tiles, grid=tuple(grid), nominal_px=nominal, true_px=true, z_drift_um=drift,
                             specimen=spec, z_step_um=step, pixel_um=float(pixel_um), params=params)


def write_mosaic(mos: MosaicAcquisition, out_dir) -> Path:
    """Write ``mos``: ``tiles/<name>/`` per tile (frames and truth, :func:`~.acquire.write_acquisition`),
    ``manifest.csv`` (``file,z_um,exposure_s,x_um,y_um``, the commanded stage positions) and
    ``truth/`` (``height_um.tiff`` of the field, ``mosaic.json``: true positions and drifts).
    Written to a temporary folder renamed into place; an existing ``out_dir`` is an error."""
    import tifffile

    from ..errors import HdrsffError
    from ..io.write import replace_folder
    from .acquire import write_acquisition

    out = Path(out_dir)
    if out.exists():
        raise HdrsffError(f"{out}: exists")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        rows = []
        for k, acq in enumerate(mos.tiles):
            name = mos.tile_name(k)
            write_acquisition(acq, tmp / "tiles" / name)
            y_um, x_um = (float(v) * mos.pixel_um for v in mos.nominal_px[k])
            with open(tmp / "tiles" / name / "manifest.csv", newline="") as fh:
                for r in list(csv.DictReader(fh)):
                    rows.append((f"tiles/{name}/{r['file']}", r["z_um"], r["exposure_s"], f"{x_um:.3f}", f"{y_um:.3f}"))
        with open(tmp / "manifest.csv", "w", newline="") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(["file", "z_um", "exposure_s", "x_um", "y_um"])
            w.writerows(rows)
        (tmp / "truth").mkdir()
        tifffile.imwrite(tmp / "truth" / "height_um.tiff", mos.specimen.height_um.astype(np.float32))
        truth = dict(mos.params, tiles=[mos.tile_name(k) for k in range(len(mos.tiles))],
                     nominal_px=mos.nominal_px.tolist(), true_px=mos.true_px.tolist(),
                     z_drift_um=mos.z_drift_um.tolist(), z_step_um=mos.z_step_um)
        (tmp / "truth" / "mosaic.json").write_text(json.dumps(truth, indent=1))
        replace_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
