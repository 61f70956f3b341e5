"""Alignment accuracy and its effect on depth, on the simulator.

For each specimen and seed: a 512 x 384, 14-slice HDR stack with stage drift up to 10 px and
0.25 % magnification per slice, and the same stack without drift (both ``supersample=2``, see
:func:`hdrsff.simulate.simulate`).  Prints the largest corner error of the recovered maps over all
slices, the time of the whole reconstruction and of its alignment stage, and the depth RMSE
(z-steps, over the pixels every slice of the drifting stack covers) of: the still stack
unaligned, the still stack aligned, the drifting stack aligned.

    .venv/bin/python benchmarks/align_accuracy.py [--seeds 0 1 2] [--specimens screw dome]

``--still``: what leaving a small motion uncorrected costs (the tolerance of
:func:`hdrsff.align.align_if_moving`): stacks drifting by 0, 0.25, 0.5 and 1 px at most, and one
with 0.02 % magnification per slice, reconstructed with the alignment forced on and off; prints the
largest true corner motion, the motion the 256 px probe reads, what the defaults did, and both RMSEs.

``--independent``: independent_sim's drift scenes against their still twins (no true maps are given):
the largest corner error of the still twin forced through the alignment (truth: identity) and of the
drift scene against the same-focus near-truth (:func:`tests.test_align_accuracy.near_truth`), and
the depth RMSE (z-steps over the mask) of the still twin unaligned, of the drift scene at defaults,
and of the drift scene aligned with the near-truth maps (the floor better registration can reach).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import hdrsff
from hdrsff.align import corner_error, coverage_mask
from hdrsff.simulate.acquire import simulate, write_acquisition

H, W = 384, 512


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--specimens", nargs="+", default=["screw", "dome"])
    ap.add_argument("--still", action="store_true", help="the small-motion table instead")
    ap.add_argument("--independent", action="store_true", help="independent_sim's drift scenes instead")
    args = ap.parse_args()
    if args.still:
        return small_motion(args)
    if args.independent:
        return independent()
    print(f"{'specimen':8} {'seed':>4} {'corner px':>9} {'still':>7} {'still+al':>8} {'drift+al':>8} "
          f"{'ratio':>6} {'t_rec s':>7} {'t_align s':>9}")
    ratios = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.specimens:
            for seed in args.seeds:
                root = Path(tmp) / f"{name}{seed}"
                still = simulate(name, height=H, width=W, seed=seed, supersample=2)
                drift = simulate(name, height=H, width=W, seed=seed, drift_px=10, magnification=0.0025,
                                 supersample=2)
                write_acquisition(still, root / "still")
                write_acquisition(drift, root / "drift")
                truth = np.asarray(drift.params["slice_affine"])
                cov = coverage_mask(truth, (H, W))
                h = np.asarray(still.specimen.height_um, np.float64)
                dz = float(np.mean(np.diff(still.z_um)))

                def rmse(r):
                    return float(np.sqrt(np.mean((np.asarray(r.depth, np.float64) - h)[cov] ** 2)) / dz)

                a = rmse(hdrsff.reconstruct(root / "still" / "manifest.csv", align=False))
                b = rmse(hdrsff.reconstruct(root / "still" / "manifest.csv", align=True))
                t0 = time.perf_counter()
                rd = hdrsff.reconstruct(root / "drift" / "manifest.csv", align=True)
                t = time.perf_counter() - t0
                c = rmse(rd)
                err = max(corner_error(m, tm, (H, W)) for m, tm in zip(rd.alignment.matrices, truth))
                ratios.append(c / a)
                print(f"{name:8} {seed:4d} {err:9.3f} {a:7.4f} {b:8.4f} {c:8.4f} {c / a:6.3f} {t:7.2f} "
                      f"{rd.timings.get('align', 0.0):9.2f}", flush=True)
    print(f"worst drift / still ratio: {max(ratios):.3f}")


def small_motion(args) -> None:
    from hdrsff.align import STILL_PX

    print(f"{'specimen':8} {'seed':>4} {'drift':>5} {'mag':>6} {'true px':>7} {'probe px':>8} {'default':>8} "
          f"{'aligned':>7} {'not al.':>7} {'ratio':>6}   (tolerance {STILL_PX} px)")
    eye = np.eye(2, 3)
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.specimens:
            for seed in args.seeds:
                for d, mag in [(0.0, 0.0), (0.25, 0.0), (0.5, 0.0), (1.0, 0.0), (0.0, 0.0002)]:
                    acq = simulate(name, height=H, width=W, seed=seed, drift_px=d, magnification=mag, supersample=2)
                    root = Path(tmp) / f"{name}{seed}_{d}_{mag}"
                    write_acquisition(acq, root)
                    man = root / "manifest.csv"
                    h = np.asarray(acq.specimen.height_um, np.float64)
                    dz = float(np.mean(np.diff(acq.z_um)))
                    maps = acq.params.get("slice_affine")
                    true_px = 0.0 if maps is None else max(corner_error(m, eye, (H, W)) for m in maps)

                    def rmse(r):
                        return float(np.sqrt(np.mean((np.asarray(r.depth, np.float64) - h) ** 2)) / dz)

                    ra = hdrsff.reconstruct(man, align=True, align_still_px=None)
                    rn = hdrsff.reconstruct(man, align=False)
                    rd = hdrsff.reconstruct(man)
                    did = "aligned" if rd.alignment is not None else "left"
                    a, n = rmse(ra), rmse(rn)
                    print(f"{name:8} {seed:4d} {d:5.2f} {mag:6.4f} {true_px:7.3f} {rd.params['align_motion_px']:8.3f} "
                          f"{did:>8} {a:7.4f} {n:7.4f} {n / a:6.3f}", flush=True)


def independent() -> None:
    import importlib.util
    import json
    import warnings

    from hdrsff import align as al
    from hdrsff import io as hio
    from hdrsff.pipeline import load_focus_stack

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("_acc", root / "tests" / "test_align_accuracy.py")
    acc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(acc)
    data = root / ".." / "shared" / "data" / "independent_sim"
    print(f"{'scene':8} {'still px':>8} {'drift px':>8} {'t_align s':>9} {'still':>6} {'drift':>6} {'ratio':>6} "
          f"{'floor':>6} {'ratio':>6}")
    for name in ("chip", "letter"):
        rads = {}
        for s in (name, name + "_drift"):
            stack = hio.load_stack(data / s / "hdr.csv")
            rads[s] = load_focus_stack(stack).hdr.radiance
        ref = stack.reference_index
        truth, _ = acc.near_truth(rads[name], rads[name + "_drift"], ref)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", al.AlignmentWarning)
            a_s = al.estimate_alignment(rads[name], linear=rads[name], brightness=False, reference=ref)
            t0 = time.perf_counter()
            a_d = al.estimate_alignment(rads[name + "_drift"], linear=rads[name + "_drift"], brightness=False,
                                        reference=ref)
            t = time.perf_counter() - t0
        e_s = max(corner_error(m, np.eye(2, 3), a_s.shape) for m in a_s.matrices)
        e_d = max(corner_error(m, tm, a_d.shape) for m, tm in zip(a_d.matrices, truth))
        meta = json.load(open(data / name / "meta.json"))
        h = np.load(data / name / "truth.npy")
        mask = np.load(data / name / "mask.npy")

        def rmse(r):
            return float(np.sqrt(np.mean(((r.depth - h)[mask] / meta["z_step_um"]) ** 2)))

        still = rmse(hdrsff.reconstruct(data / name / "hdr.csv", align=False))
        drift = rmse(hdrsff.reconstruct(data / (name + "_drift") / "hdr.csv"))
        estimate = al.estimate_alignment

        def given(images, **kw):
            a = estimate(images, **kw)
            a.matrices = truth.copy()
            a.coverage = coverage_mask(truth, a.shape)
            return a

        al.estimate_alignment = given
        try:
            floor = rmse(hdrsff.reconstruct(data / (name + "_drift") / "hdr.csv", align_still_px=None))
        finally:
            al.estimate_alignment = estimate
        print(f"{name:8} {e_s:8.3f} {e_d:8.3f} {t:9.2f} {still:6.3f} {drift:6.3f} {drift / still:6.3f} "
              f"{floor:6.3f} {floor / still:6.3f}", flush=True)


if __name__ == "__main__":
    main()
