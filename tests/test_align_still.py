"""Alignment only where there is motion: the still test of :func:`hdrsff.align.align_if_moving`
(:func:`hdrsff.align.motion.motion_test`) tells defocus change from drift.

* still stacks -- independent_sim's still scenes (a renderer that is not ours), the simulator's
  specimens at default parameters, a synthetic stack of one image blurred more and more -- are not
  resampled, and emit no warning;
* drifting stacks -- independent_sim's letter_drift, the simulator's drift option, a 1.5 px shift
  of half a stack -- are detected and aligned.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from hdrsff import align as al
from hdrsff.align import Z_MOVING

IND = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "independent_sim"


def _radiance(manifest):
    """The merged radiance of an HDR manifest (what the pipeline registers), reference index."""
    from hdrsff import io as hio
    from hdrsff.pipeline import load_focus_stack

    stack = hio.load_stack(manifest)
    fs = load_focus_stack(stack)
    return fs.hdr.radiance, stack.reference_index


def _probe(images, linear=None, reference=None):
    report = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a, motion = al.align_if_moving(images, linear=linear, brightness=False, reference=reference, report=report)
    return a, motion, report, caught


@pytest.mark.parametrize("scene", ["chip", "letter", "screw_linear16"])
def test_independent_still_scenes_are_not_resampled(scene):
    """The three where the quick registration read most motion (8.2, 1.4 and 52 px before the test:
    chip's pads and steps, letter's bevel highlight, screw_linear16's periodic thread)."""
    if not (IND / scene / "hdr.csv").is_file():
        pytest.skip(f"independent_sim not found at {IND}")
    rad, ref = _radiance(IND / scene / "hdr.csv")
    a, motion, report, caught = _probe(rad, rad, ref)
    assert a is None, report
    assert report["reason"].startswith("still"), report
    assert not caught, [str(w.message) for w in caught]
    assert motion < 10.0  # screw_linear16's thread no longer aliases by a period (46 px)


def test_independent_drift_scene_is_aligned():
    if not (IND / "letter_drift" / "hdr.csv").is_file():
        pytest.skip(f"independent_sim not found at {IND}")
    rad, ref = _radiance(IND / "letter_drift" / "hdr.csv")
    a, motion, report, _ = _probe(rad, rad, ref)
    assert a is not None and report["reason"].startswith("moving"), report
    assert motion > 5.0 and report["z"] > 2 * Z_MOVING


@pytest.fixture(scope="module")
def sim_stacks(tmp_path_factory):
    """Radiance of simulator stacks: still chip and letter (seed 1, default parameters) and a
    drifting screw (10 px, 0.25 %/slice), with its true maps."""
    from hdrsff.simulate.acquire import simulate, write_acquisition

    root = tmp_path_factory.mktemp("align_still")
    out = {}
    for tag, name, kw in (("chip", "chip", {}), ("letter", "letter", {}),
                          ("drift", "screw", {"drift_px": 10.0, "magnification": 0.0025, "supersample": 2})):
        acq = simulate(name, seed=1, **kw)
        write_acquisition(acq, root / tag)
        rad, ref = _radiance(root / tag / "manifest.csv")
        out[tag] = (rad, ref, acq.params.get("slice_affine"))
    return out


@pytest.mark.parametrize("tag", ["chip", "letter"])
def test_simulator_still_stacks_are_not_resampled(sim_stacks, tag):
    rad, ref, _ = sim_stacks[tag]
    a, _, report, caught = _probe(rad, rad, ref)
    assert a is None, report
    assert not caught, [str(w.message) for w in caught]


def test_simulator_drift_is_detected_and_aligned(sim_stacks):
    rad, ref, truth = sim_stacks["drift"]
    a, motion, report, _ = _probe(rad, rad, ref)
    assert a is not None, report
    truth = np.asarray(truth, np.float64)
    err = max(al.corner_error(m, t, a.shape) for m, t in zip(a.matrices, truth))
    assert err <= 0.2, err  # the full alignment, as tests/test_align_sim.py requires of it
    moving = max(al.corner_error(t, np.eye(2, 3), a.shape) for t in truth)
    assert motion == pytest.approx(moving, abs=0.2)


def _blurred_stack(n=9, shape=(300, 400), seed=1):
    """One texture blurred more and more away from the middle slice (sigma 0.3 .. 2.7 px), noise 0.3 %."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 1.2) + np.float32(0.2)
    ref = n // 2
    stack = np.stack([cv2.GaussianBlur(tex, (0, 0), 0.3 + 0.6 * abs(k - ref)) for k in range(n)])
    return stack + rng.normal(0.0, 0.003, stack.shape).astype(np.float32), ref


def test_pure_blur_change_is_not_resampled():
    stack, ref = _blurred_stack()
    a, motion, report, caught = _probe(stack, reference=ref)
    assert a is None and motion < 0.2, report
    assert not caught


def test_a_small_real_shift_is_detected():
    """The same blurred stack, its upper half shifted by 1.5 px: detected, aligned to 0.2 px."""
    stack, ref = _blurred_stack()
    h, w = stack.shape[1:]
    shift = np.float32([[1, 0, 1.5], [0, 1, 0]])  # slice(x) = unshifted(x - 1.5)
    moved = stack.copy()
    for k in range(ref + 1, len(stack)):
        moved[k] = cv2.warpAffine(stack[k], shift, (w, h), flags=cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REFLECT)
    a, motion, report, _ = _probe(moved, reference=ref)
    assert a is not None and report["reason"].startswith("moving"), report
    truth = np.stack([np.array([[1.0, 0.0, 1.5 if k > ref else 0.0], [0.0, 1.0, 0.0]]) for k in range(len(stack))])
    assert max(al.corner_error(m, t, (h, w)) for m, t in zip(a.matrices, truth)) <= 0.2
