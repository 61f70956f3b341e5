"""Alignment accuracy where defocus looks like motion: independent_sim's chip (a renderer that is
not ours; bright pads, bond fingers and height steps whose blurred appearance changes with focus).

No true transforms are given, but ``chip`` and ``chip_drift`` are one scene with and without
drift, so

* the still ``chip`` forced through :func:`hdrsff.align.estimate_alignment` must give the identity;
* slice ``k`` of ``chip_drift`` registered to slice ``k`` of ``chip`` -- the same focus, so no
  defocus difference -- gives a near-truth of the drift maps (:func:`near_truth`), against which
  the alignment of ``chip_drift`` by neighbouring slices is scored.

Before the pair fits were weighted by their tile-clustered variance in the stack-wide fit of the
magnification, the pairs next to the reference read 1.1-1.5 % of scale per slice step (true:
0 / 0.25 %) and kept it: 5.5 px at the corners on the still chip, 7.4 px off the near-truth on
chip_drift.  Measured now: 0.26 px and 0.48 px (``benchmarks/align_accuracy.py --independent``).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from hdrsff import align as al

IND = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "independent_sim"


def _radiance(scene):
    from hdrsff import io as hio
    from hdrsff.pipeline import load_focus_stack

    stack = hio.load_stack(IND / scene / "hdr.csv")
    return load_focus_stack(stack).hdr.radiance, stack.reference_index


def _band(x, s1, s2):
    lg = np.log(x + np.float32(1e-2 * float(x.mean()))).astype(np.float32)
    return (cv2.GaussianBlur(lg, (0, 0), s1) - cv2.GaussianBlur(lg, (0, 0), s2)).astype(np.float32)


def near_truth(still, drift, ref):
    """Maps from the drift stack's reference grid to each of its slices, from same-focus pairs.

    Slice ``k`` of the drift stack is registered to slice ``k`` of the still one (similarity,
    Gauss-Newton on band-passed log radiance, three bands coarse to fine, each slice started from
    its neighbour's result towards the reference); ``D_k`` maps the still grid to drift slice
    ``k``, and the alignment's map is ``D_k o D_ref^-1``.  The residual of the reference pair
    (``D_ref`` against the identity) is 0.04 px at the corners on chip.
    """
    p = len(still)
    d_ = [None] * p

    def fit(k, init):
        m = init
        for s1, s2 in ((2.0, 8.0), (1.0, 6.0), (0.7, 6.0)):
            m, _ = al._lk(_band(still[k], s1, s2), _band(drift[k], s1, s2), m, model="similarity",
                          iterations=40, tol=1e-3, border=8)
        return m

    shift, _ = al._phase_shift(np.log(still[ref] + 1e-2), np.log(drift[ref] + 1e-2))
    d_[ref] = fit(ref, np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]]]))
    for k in list(range(ref + 1, p)) + list(range(ref - 1, -1, -1)):
        d_[k] = fit(k, d_[k - 1] if k > ref else d_[k + 1])
    inv_ref = np.linalg.inv(al._h(d_[ref]))
    return np.array([(al._h(d) @ inv_ref)[:2] for d in d_]), d_[ref]


@pytest.fixture(scope="module")
def chip():
    if not (IND / "chip" / "hdr.csv").is_file() or not (IND / "chip_drift" / "hdr.csv").is_file():
        pytest.skip(f"independent_sim not found at {IND}")
    still, ref = _radiance("chip")
    drift, _ = _radiance("chip_drift")
    return still, drift, ref


def _align(rad, ref):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a = al.estimate_alignment(rad, linear=rad, brightness=False, reference=ref)
    return a, caught


def test_still_chip_forced_through_alignment_is_identity(chip):
    still, _, ref = chip
    a, caught = _align(still, ref)
    eye = np.eye(2, 3)
    err = max(al.corner_error(m, eye, a.shape) for m in a.matrices)
    assert err <= 0.35, f"{err:.3f} px (was 5.5 px)"  # measured 0.26 px
    assert np.abs(a.scale - 1).max() <= 1e-3, a.scale
    assert not caught, [str(w.message) for w in caught]


def test_chip_drift_maps_match_the_same_focus_near_truth(chip):
    still, drift, ref = chip
    truth, d_ref = near_truth(still, drift, ref)
    # the two stacks share the reference grid (their truth.npy is the same): D_ref ~ identity
    assert al.corner_error(d_ref, np.eye(2, 3), still.shape[1:]) <= 0.1
    a, caught = _align(drift, ref)
    err = [al.corner_error(m, t, a.shape) for m, t in zip(a.matrices, truth)]
    assert max(err) <= 0.6, f"{np.round(err, 2)} (was up to 7.4 px)"  # measured 0.48 px
    # the magnification per slice step (least-squares slope of log scale over the slices) agrees
    # with the near-truth's (0.245 %) to 3e-4 (measured 1.9e-4; it was 2.7e-3 at slices 3-9)
    k = np.arange(len(truth)) - ref
    true_scale = np.array([al._scale_of(t) for t in truth])
    slope = float(np.sum(k * np.log(a.scale)) / np.sum(k * k))
    slope_true = float(np.sum(k * np.log(true_scale)) / np.sum(k * k))
    assert abs(slope - slope_true) <= 3e-4, (slope, slope_true)
    assert np.abs(np.log(a.scale) - slope_true * k).max() <= 2e-3, a.scale
    assert not caught, [str(w.message) for w in caught]


def test_fallback_warning_is_one_line():
    """Pairs that fall back are reported together, on one line."""
    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur(rng.random((160, 200)).astype(np.float32), (0, 0), 1.5) + np.float32(0.2)
    blank = np.full_like(tex, 0.5)
    stack = np.stack([blank, tex, tex, tex, blank]) + rng.normal(0, 1e-4, (5,) + tex.shape).astype(np.float32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a = al.estimate_alignment(stack, reference=2)
    msgs = [str(w.message) for w in caught if issubclass(w.category, al.AlignmentWarning)]
    assert len(a.notes) == 2  # one note per pair in Alignment.notes ...
    assert len(msgs) == 1 and "\n" not in msgs[0], msgs  # ... one warning line for all
    assert msgs[0].startswith("alignment: slices 0, 4: "), msgs
