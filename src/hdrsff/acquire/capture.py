"""The capture: at every z of the plan one stage move, then the exposure bracket; files that
``hdrsff reconstruct`` reads.

:func:`capture` writes into ``out_dir``

* ``frames/zNNN_eK.tif``: every frame as the camera gives it (uint8 or uint16 TIFF);
* ``manifest.csv`` (``file,z_um,exposure_s``, ``shared/spec/formats.md``): z as **read back from the
  stage** after the move, the exposure as the camera reports it after it was set (ms -> s); a z's
  rows are appended, and flushed to disk, once its whole bracket is written, so an interrupted
  capture leaves a manifest of complete brackets;
* ``acquisition.json``: the configuration, the devices, pixel size (the configuration's pixel-size
  calibration), binning, bit depth, image size, the plan (z targets, exposures; also as a
  useq-schema ``MDASequence``) and a timestamp of every frame.
"""
from __future__ import annotations

import csv
import datetime as _dt
import json
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import HdrsffError

__all__ = ["capture", "z_plan", "Z_TOLERANCE_UM"]

Z_TOLERANCE_UM = 0.05
"""Largest difference (um) between a z target and the position the stage reports after the move
(at least this; 5 % of the z step when that is larger)."""


def z_plan(spec: str | None = None, *, z_range_um: float | None = None, z_step_um: float | None = None,
           current_um: float | None = None) -> list[float]:
    """The z positions (um) of ``START:STOP:STEP`` (``START + k STEP``, STOP included where it lies within 1 %
    of a step of the grid), or
    of ``z_range_um`` / ``z_step_um`` centred on ``current_um``."""
    if spec is not None:
        try:
            a, b, s = (float(v) for v in str(spec).split(":"))
        except ValueError:
            raise HdrsffError(f"--z {spec!r}: expected START:STOP:STEP in micrometres, e.g. -10:10:2") from None
        if not (np.isfinite([a, b, s]).all() and s != 0 and (b - a) / s >= 0):
            raise HdrsffError(f"--z {spec!r}: STEP must be non-zero and go from START towards STOP")
        n = int(np.floor((b - a) / s + 0.01)) + 1  # STOP counts when within 1 % of a step of the grid
    else:
        if z_range_um is None or z_step_um is None:
            raise HdrsffError("give --z START:STOP:STEP, or --z-range and --z-step")
        if not (z_range_um > 0 and z_step_um > 0):
            raise HdrsffError(f"--z-range and --z-step must be positive micrometres, got {z_range_um}, {z_step_um}")
        n = int(np.floor(z_range_um / z_step_um + 1e-9)) + 1
        s = float(z_step_um)
        a = float(current_um or 0.0) - (n - 1) * s / 2.0
    if n < 3:
        raise HdrsffError(f"the z plan has {n} position(s): shape from focus needs at least 3")
    return [round(a + k * s, 6) for k in range(n)]


def _exposures_ms(values) -> list[float]:
    out = [float(v) for v in values]
    if not out or any(not (np.isfinite(v) and v > 0) for v in out):
        raise HdrsffError(f"exposures must be positive milliseconds, got {values}")
    if len(set(out)) != len(out):
        raise HdrsffError(f"exposures must be distinct, got {values}")
    return out


def _prop(core, dev, name):
    try:
        return core.getProperty(dev, name) if core.hasProperty(dev, name) else None
    except Exception:  # noqa: BLE001 - an optional fact about the camera
        return None


def _resumed(out: Path, z_um, exposures_ms) -> tuple[int, list]:
    """``(complete brackets, their frame records)`` of the interrupted acquisition in ``out``, whose
    plan must be the one given."""
    manifest, meta = out / "manifest.csv", out / "acquisition.json"
    try:
        info = json.loads(meta.read_text())
        with open(manifest, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, ValueError) as e:
        raise HdrsffError(f"{out}: nothing to resume ({e.__class__.__name__}: {e})") from None
    if [round(float(z), 6) for z in info.get("z_targets_um", [])] != [round(z, 6) for z in z_um] or \
            [float(e) for e in info.get("exposures_ms", [])] != exposures_ms:
        raise HdrsffError(f"{meta}: the acquisition there has another plan (z or exposures); resume it with its own")
    n = len(rows) // len(exposures_ms)
    if len(rows) != n * len(exposures_ms):
        raise HdrsffError(f"{manifest}: {len(rows)} rows are not whole brackets of {len(exposures_ms)}")
    return n, list(info.get("frames", []))[:len(rows)]


def capture(core, z_um, exposures_ms, out_dir, *, config: str = "", settle_s: float = 0.0,
            overwrite: bool = False, resume: bool = False, progress: Callable[[int, int], None] | None = None,
            started: Callable[[Path], None] | None = None, extra: dict | None = None) -> Path:
    """Capture the bracket ``exposures_ms`` (milliseconds) at every z of ``z_um`` (micrometres) with
    ``core`` (:func:`hdrsff.acquire.open_core`) into ``out_dir``; returns the manifest's path.

    ``settle_s``: wait after each stage move.  ``overwrite``: replace an acquisition already in
    ``out_dir`` (refused otherwise: nothing a user has is overwritten).  ``resume``: continue the
    interrupted acquisition in ``out_dir`` (same plan) after its last complete bracket.
    ``progress(done, total)`` after each frame; ``started(manifest)`` once the manifest exists (a
    reader can follow it from then on); ``extra``: more entries for ``acquisition.json`` (e.g. the
    :func:`~hdrsff.acquire.bracket.auto_bracket` record).  A stage that does not reach its target
    (:data:`Z_TOLERANCE_UM`), a camera that fails to snap or a file that cannot be written stop the
    capture with one :class:`~hdrsff.errors.HdrsffError`, and an interrupt (Ctrl-C) stops it too; the
    brackets completed so far stay in the manifest, and ``acquisition.json`` says ``"complete": false``.
    """
    z_um = [float(z) for z in z_um]
    exposures_ms = _exposures_ms(exposures_ms)
    out = Path(out_dir)
    manifest = out / "manifest.csv"
    if resume and overwrite:
        raise HdrsffError("give either resume or overwrite, not both")
    if manifest.exists() and not (overwrite or resume):
        raise HdrsffError(f"{manifest}: an acquisition is already there (choose another --out, --resume or "
                          f"--overwrite)")
    first, kept = _resumed(out, z_um, exposures_ms) if resume else (0, [])
    cam, focus = core.getCameraDevice(), core.getFocusDevice()
    if not cam:
        raise HdrsffError(f"{config or 'configuration'}: no camera device is set")
    if not focus:
        raise HdrsffError(f"{config or 'configuration'}: no focus (Z) stage is set")
    frames = out / "frames"
    try:
        frames.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise HdrsffError(f"{out}: cannot create the output folder ({e.strerror or e})") from None
    import tifffile

    step = abs(z_um[1] - z_um[0]) if len(z_um) > 1 else 0.0
    tol = max(Z_TOLERANCE_UM, 0.05 * step)
    info = {
        "config": str(config), "camera": cam, "focus": focus,
        "camera_library": _prop(core, cam, "Description") or core.getDeviceLibrary(cam),
        "pixel_size_um": float(core.getPixelSizeUm()) or None,
        "binning": _prop(core, cam, "Binning"), "bit_depth": int(core.getImageBitDepth()),
        "image_size": [int(core.getImageWidth()), int(core.getImageHeight())],
        "z_targets_um": z_um, "exposures_ms": exposures_ms, "settle_s": float(settle_s),
        "started": _dt.datetime.now().isoformat(timespec="milliseconds"), "frames": kept,
    }
    info["useq_sequence"] = _useq_plan(z_um, exposures_ms)
    info.update({k: v for k, v in (extra or {}).items() if v is not None})
    if resume:
        info["resumed_at_z_index"] = first
    total, done = len(z_um) * len(exposures_ms), first * len(exposures_ms)
    with open(manifest, "a" if resume else "w", newline="") as fh:
        w = csv.writer(fh)
        if not resume:
            w.writerow(["file", "z_um", "exposure_s"])
        fh.flush()
        info["complete"] = False
        _write_json(out / "acquisition.json", info)  # the plan is on disk before the first frame: resumable
        if started is not None:
            started(manifest)
        try:
            for k, z in enumerate(z_um):
                if k < first:
                    continue
                try:
                    core.setPosition(focus, z)
                    core.waitForDevice(focus)
                except RuntimeError as e:
                    raise HdrsffError(f"{focus}: the stage did not move to z = {z:g} um ({' '.join(str(e).split())})") \
                        from None
                if settle_s > 0:
                    time.sleep(settle_s)
                z_read = float(core.getPosition(focus))
                if abs(z_read - z) > tol:
                    raise HdrsffError(f"{focus}: the stage did not reach z = {z:g} um (it reports {z_read:g} um)")
                rows = []
                for j, e_ms in enumerate(exposures_ms):
                    core.setExposure(e_ms)
                    e_set = float(core.getExposure())
                    try:
                        img = np.asarray(core.snap())
                    except Exception as e:  # noqa: BLE001 - a C++ adapter raises RuntimeError, a Python device anything
                        raise HdrsffError(f"{cam}: the camera did not deliver a frame at z = {z_read:g} um, "
                                          f"{e_set:g} ms ({' '.join(str(e).split())})") from None
                    name = f"z{k:03d}_e{j}.tif"
                    try:
                        tifffile.imwrite(frames / name, img)
                    except OSError as e:
                        raise HdrsffError(f"{frames / name}: cannot write the frame ({e.strerror or e})") from None
                    rows.append([f"frames/{name}", f"{z_read:.6g}", f"{e_set / 1000.0:.9g}"])
                    info["frames"].append({"file": f"frames/{name}", "z_um": z_read, "exposure_ms": e_set,
                                           "time": _dt.datetime.now().isoformat(timespec="milliseconds")})
                    done += 1
                    if progress is not None:
                        progress(done, total)
                w.writerows(rows)  # a z's rows once its whole bracket is on disk
                fh.flush()
                os.fsync(fh.fileno())
                _write_json(out / "acquisition.json", info)
        finally:
            info["finished"] = _dt.datetime.now().isoformat(timespec="milliseconds")
            info["complete"] = done == total
            _write_json(out / "acquisition.json", info)
    return manifest


def _useq_plan(z_um, exposures_ms) -> dict | None:
    """The plan as a useq-schema ``MDASequence`` (absolute z positions; the bracket, which useq has no
    axis for, in its metadata), for tools that read Micro-Manager acquisition plans."""
    try:
        import useq
    except ImportError:
        return None
    seq = useq.MDASequence(z_plan=useq.ZAbsolutePositions(absolute=list(z_um)),
                           metadata={"hdrsff_bracket_ms": list(exposures_ms)})
    return json.loads(seq.model_dump_json(exclude_defaults=True))


def _write_json(path: Path, info: dict) -> None:
    tmp = path.with_name(path.name + ".part")
    try:
        tmp.write_text(json.dumps(info, indent=1))
        os.replace(tmp, path)
    except OSError as e:
        raise HdrsffError(f"{path}: cannot write ({e.strerror or e})") from None
