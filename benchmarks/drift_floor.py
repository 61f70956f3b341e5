"""How close can a drifting stack come to its still twin?  ``independent_sim``'s drift scenes.

The accuracy target asks a drifting stack (``letter_drift``, ``chip_drift``) to end within 10 % of
its still twin (``letter``, ``chip``: the same scene, camera and bracket, without the motion).  This
script measures what the drift scenes themselves allow, three ways:

1. **sharpness of the frames**: the Laplacian energy of each drift frame over its still twin's
   frame (same slice, same bracket position).  Defocus is the same in both, so a stage that moves
   under a camera leaves the ratio at 1; a renderer that moves its rendered image by resampling
   blurs it by the sub-pixel phase of the shift, and the ratio falls below 1 by slice;
2. **registration given**: the pipeline at its defaults, with the registration replaced by the one
   ECC (OpenCV ``findTransformECC``, affine) finds between every drift frame and its still twin
   (what the registration would be with the still stack to compare against);
3. **the still twin moved by us**: the still frames warped (bilinear, as a renderer moves an image; Lanczos
   rings at the chip's clipped highlights and breaks its brackets) by the registration the pipeline found
   on the drift scene, then reconstructed at defaults: the loss of one resampling of the data.

Run: ``.venv/bin/python benchmarks/drift_floor.py [--scenes letter,chip]`` (about 1 minute).
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
import warnings
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "independent_sim"


def _frames(scene: Path) -> dict:
    """``{slice: [frame path by increasing exposure]}`` of a scene's ``hdr.csv``."""
    rows = list(csv.DictReader(open(scene / "hdr.csv")))
    zs = sorted({float(r["z_um"]) for r in rows})
    out: dict = {}
    for r in sorted(rows, key=lambda r: float(r["exposure_s"])):
        out.setdefault(zs.index(float(r["z_um"])), []).append(scene / r["file"])
    return out


def _rmse(rec, scene: Path) -> float:
    meta = json.loads((scene / "meta.json").read_text())
    e = (rec.depth - np.load(scene / "truth.npy")) / float(meta["z_step_um"])
    m = np.load(scene / "mask.npy")
    return float(np.sqrt(np.mean(e[m] ** 2)))


def _grey(path: Path) -> np.ndarray:
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32)
    return im.mean(axis=2) if im.ndim == 3 else im


def _ecc(template: np.ndarray, image: np.ndarray) -> np.ndarray:
    """The affine ``M`` with ``image(M x) ~ template(x)``."""
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-7)
    _, m = cv2.findTransformECC(template, image, np.eye(2, 3, dtype=np.float32), cv2.MOTION_AFFINE, crit, None, 5)
    return m.astype(np.float64)


def _h(m: np.ndarray) -> np.ndarray:
    return np.vstack([m, [0.0, 0.0, 1.0]])


def floor(still: Path, drift: Path) -> dict:
    import hdrsff.align as align_pkg
    from hdrsff.pipeline import reconstruct

    fs, fd = _frames(still), _frames(drift)
    mid = len(fs[0]) // 2
    lap = lambda a: float(np.mean(cv2.Laplacian(a, cv2.CV_32F)[20:-20, 20:-20] ** 2))  # noqa: E731
    ratio = [lap(_grey(fd[k][mid])) / lap(_grey(fs[k][mid])) for k in sorted(fs)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec_still, rec_drift = reconstruct(still / "hdr.csv"), reconstruct(drift / "hdr.csv")
        found = rec_drift.alignment.matrices.copy()
        # 2. the registration from the still twin: W_k maps still -> drift_k; onto the reference slice
        w = [_ecc(_grey(fs[k][mid]), _grey(fd[k][mid])) for k in sorted(fs)]
        ref = rec_drift.alignment.reference
        given = np.array([(_h(w[k]) @ np.linalg.inv(_h(w[ref])))[:2] for k in range(len(w))])
        orig = align_pkg.align_if_moving

        def with_given(images, **kw):
            al, px = orig(images, **kw)
            if al is not None:
                al.matrices = given.copy()
            return al, px

        align_pkg.align_if_moving = with_given
        try:
            rec_given = reconstruct(drift / "hdr.csv")
        finally:
            align_pkg.align_if_moving = orig
        # 3. the still frames moved by the registration found on the drift scene
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            rows = list(csv.DictReader(open(still / "hdr.csv")))
            zs = sorted({float(r["z_um"]) for r in rows})
            with open(tmp / "hdr.csv", "w") as f:
                f.write("file,z_um,exposure_s\n")
                for i, r in enumerate(rows):
                    k = zs.index(float(r["z_um"]))
                    im = cv2.imread(str(still / r["file"]), cv2.IMREAD_UNCHANGED)
                    moved = cv2.warpAffine(im.astype(np.float32), found[k].astype(np.float32),
                                           (im.shape[1], im.shape[0]), flags=cv2.INTER_LINEAR,
                                           borderMode=cv2.BORDER_REFLECT)
                    info = np.iinfo(im.dtype)
                    cv2.imwrite(str(tmp / f"f{i:03d}.png"), np.clip(np.round(moved), info.min, info.max).astype(im.dtype))
                    f.write(f"f{i:03d}.png,{r['z_um']},{r['exposure_s']}\n")
            rec_moved = reconstruct(tmp / "hdr.csv")
            moved_rmse = _rmse(rec_moved, still)
    return {"still": _rmse(rec_still, still), "drift": _rmse(rec_drift, drift), "given": _rmse(rec_given, drift),
            "moved": moved_rmse, "sharpness": ratio}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="letter,chip", help="still scenes whose *_drift twin exists")
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        print(f"{DATA}: not found (shared/data/independent_sim)", file=sys.stderr)
        return 1
    print("RMSE in z-steps over the mask; ratios to the still twin in brackets")
    print(f"{'scene':8s} {'still':>6s} {'drift':>14s} {'registration given':>20s} {'still moved by us':>19s}  "
          "drift/still sharpness per slice (min..max)")
    for name in args.scenes.split(","):
        r = floor(DATA / name, DATA / f"{name}_drift")
        s = r["still"]
        sh = r["sharpness"]
        print(f"{name:8s} {s:6.3f} {r['drift']:6.3f} (x{r['drift'] / s:.2f}) {r['given']:11.3f} (x{r['given'] / s:.2f}) "
              f"{r['moved']:10.3f} (x{r['moved'] / s:.2f})  {min(sh):.2f}..{max(sh):.2f}: "
              + " ".join(f"{v:.2f}" for v in sh))
    return 0


if __name__ == "__main__":
    sys.exit(main())
