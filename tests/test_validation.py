"""The validation harness: its error figures, its options, and one independent scene end to end."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hdrsff import validation as V
from hdrsff.errors import HdrsffError

INDEPENDENT = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "independent_sim"


def test_error_figures_match_their_definitions():
    rng = np.random.default_rng(0)
    true_index = np.linspace(0, 6, 200 * 300).reshape(200, 300)
    e = rng.normal(0.0, 0.1, true_index.shape)
    e[:5] = 4.0  # a band of gross errors
    mask = np.ones(e.shape, bool)
    mask[:, :10] = False
    f = V.error_figures(e, true_index, mask)
    ev = e[mask]
    assert f["rmse"] == pytest.approx(np.sqrt(np.mean(ev ** 2)))
    assert f["median_abs"] == pytest.approx(np.median(np.abs(ev)))
    assert f["p95_abs"] == pytest.approx(np.percentile(np.abs(ev), 95))
    assert f["bias"] == pytest.approx(ev.mean())
    assert f["terrace"] < 0.02  # unbiased noise: no fraction bin is off


def test_terrace_measures_a_fraction_dependent_bias():
    true_index = np.linspace(0, 8, 400 * 400).reshape(400, 400)
    frac = np.mod(true_index, 1.0)
    e = 0.1 * np.sin(2 * np.pi * frac)  # the peak model pulls towards the nearer slice
    f = V.error_figures(e, true_index)
    assert f["terrace"] == pytest.approx(0.1 * np.sin(2 * np.pi * 0.25), abs=0.01)
    assert abs(f["bias"]) < 1e-3  # a terrace averages out: the bias alone would not show it


def test_options_are_reconstruct_keywords():
    assert V.parse_options(["tonemap=logarithmic", "align=false", "window=7"]) == {
        "tonemap": "logarithmic", "align": False, "window": 7}
    with pytest.raises(HdrsffError, match="unknown option 'colour'"):
        V.parse_options(["colour=red"])
    with pytest.raises(HdrsffError, match="KEY=VALUE"):
        V.parse_options(["tonemap"])


def test_an_independent_scene_scored_as_the_truth_says(tmp_path):
    if not (INDEPENDENT / "screw" / "truth.npy").is_file():
        pytest.skip("independent_sim not found")
    val = V.run_validation(tmp_path / "out", sets=("independent",), data_dir=INDEPENDENT.parent,
                           options={"segment": False}, scenes=("screw",), docs=tmp_path / "validation.md")
    hdr, plain = val.records
    assert (hdr.scene, hdr.mode, plain.mode) == ("screw", "hdr", "plain")
    # the same figure computed directly from the reconstruction
    from hdrsff.pipeline import reconstruct

    meta = json.loads((INDEPENDENT / "screw" / "meta.json").read_text())
    rec = reconstruct(INDEPENDENT / "screw" / "hdr.csv", segment=False)
    m = np.load(INDEPENDENT / "screw" / "mask.npy")
    e = (rec.depth - np.load(INDEPENDENT / "screw" / "truth.npy"))[m] / meta["z_step_um"]
    assert hdr.rmse == pytest.approx(float(np.sqrt(np.mean(e ** 2))), rel=1e-6)
    # a bracket holds every frame a plain camera takes: HDR-SFF must be the more accurate
    assert hdr.rmse < plain.rmse
    rows = (tmp_path / "out" / "validation.csv").read_text().splitlines()
    assert rows[0].split(",")[:3] == ["set", "scene", "mode"] and len(rows) == 3
    md = (tmp_path / "validation.md").read_text()
    assert md == (tmp_path / "out" / "validation.md").read_text()
    assert "| independent | screw |" in md and "HDR-SFF below plain SFF on 1 of 1 scenes" in md
