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

__all__ = ["MosaicAcquisition", "simulate_mosaic", "write_mosaic", "mosaic_layout", "crop_specimen",
           "render_field_blocks"]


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


class _Renderer:
    """Renders crops of one specimen as focal stacks that agree where they overlap: the same focus
    sweep (the whole specimen's height range), blur growth and lamp (set on the first crop) for all,
    each crop rendered on a margin of the largest blur then cut (:func:`_cut_acquisition`)."""

    def __init__(self, spec: Specimen, n_slices: int, exposures, max_blur_px: float, noise: float):
        self.spec, self.n_slices, self.exposures, self.noise = spec, int(n_slices), exposures, float(noise)
        self.z_lo, self.z_hi = float(spec.height_um.min()), float(spec.height_um.max())
        self.z_step_um = (self.z_hi - self.z_lo) / (self.n_slices - 1)
        self.kappa = float(max_blur_px) / max(self.z_hi - self.z_lo, 1e-9)
        self.pad = pad = int(np.ceil(3 * max_blur_px)) + 2
        self.padded = replace(spec, **{k: np.pad(getattr(spec, k), pad, mode="reflect")
                                       for k in ("height_um", "albedo", "specular", "roughness", "mask")},
                              material=None if spec.material is None else np.pad(spec.material, pad, mode="reflect"),
                              textureless=None if spec.textureless is None else
                              np.pad(spec.textureless, pad, mode="reflect"))
        self.irradiance = None

    def __call__(self, y: int, x: int, h: int, w: int, dz_um: float = 0.0, seed: int = 0) -> Acquisition:
        """The stack of the crop ``[y:y+h, x:x+w]``, its surface lowered by ``dz_um`` (a drifted z
        reference), camera noise seeded by ``seed``."""
        p = self.pad
        big = crop_specimen(self.padded, y, x, h + 2 * p, w + 2 * p, dz_um)
        acq = simulate(self.spec.name, specimen=big, n_slices=self.n_slices, exposures=self.exposures,
                       noise=self.noise, seed=seed, z_range_um=(self.z_lo, self.z_hi), kappa_px_per_um=self.kappa,
                       irradiance=self.irradiance)
        self.irradiance = acq.params["irradiance"]
        return _cut_acquisition(acq, crop_specimen(self.spec, y, x, h, w, dz_um), p)


def render_field_blocks(name: str = "screw", *, height: int, width: int, block: int = 1024, n_slices: int = 60,
                        exposures=DEFAULT_EXPOSURES_S, max_blur_px: float = 8.0, noise: float = 1.0, seed: int = 0,
                        pixel_um: float = 2.0):
    """One field too large to render at once (e.g. 20 MP x 60 slices), as blocks: yields
    ``(y, x, Acquisition)`` of every ``block`` x ``block`` part in raster order (the same sweep and
    lamp for all, each block's noise its own).  The first item is ``(None, None, z_um)``: the focus
    positions, for a writer that lays out the file before the first block."""
    spec = make_specimen(name, height=height, width=width, seed=seed, pixel_um=pixel_um)
    render = _Renderer(spec, n_slices, exposures, max_blur_px, noise)
    yield None, None, np.round(np.linspace(render.z_lo, render.z_hi, n_slices), 3)
    k = 0
    for y in range(0, height, block):
        for x in range(0, width, block):
            yield y, x, render(y, x, min(block, height - y), min(block, width - x), 0.0, seed + 1 + k)
            k += 1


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
    render = _Renderer(spec, n_slices, exposures, max_blur_px, noise)
    step = render.z_step_um
    drift = (np.linspace(0.0, float(z_drift_slices) * step, n) if n > 1 else np.zeros(1)).astype(np.float64)
    tiles = [render(int(true[k][0]), int(true[k][1]), tile_height, tile_width, drift[k], seed + 1 + k)
             for k in range(n)]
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
