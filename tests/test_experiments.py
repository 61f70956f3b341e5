"""The paper's experiments (``hdrsff experiment table1 | table2 | materials``) on small runs.

The numbers they write are checked against an independent recomputation through the product
path: simulate, write the acquisition, ``hdrsff.pipeline.reconstruct`` the manifest, and eq. (6)
by numpy on the truth the simulator wrote.  The simulated stacks have no stage drift, and the
experiments measure focus on them as acquired, so ``reconstruct`` runs with ``align=False``.
"""
from __future__ import annotations

import csv
import subprocess
import sys

import cv2
import numpy as np
import pytest
import tifffile

from hdrsff import cli, experiments, pipeline
from hdrsff import io as hio
from hdrsff.simulate import simulate, write_acquisition

W, H = 128, 96
SPECIMENS = ("screw", "chip")
OPERATORS = ("SML", "LAPD", "GRAI")
TONEMAPPERS = ("local", "mertens", "reinhard")


def _read_csv(path):
    with open(path, newline="") as fh:
        r = csv.DictReader(fh)
        return r.fieldnames, list(r)


def _reconstruct(manifest, **kw):
    return pipeline.reconstruct(manifest, align=False, segment=False, **kw)


def _truth_rmse(manifest_dir, depth) -> float:
    truth = tifffile.imread(manifest_dir / "truth" / "height_um.tiff").astype(np.float64)
    return float(np.sqrt(np.mean((truth - depth.astype(np.float64)) ** 2)))


@pytest.fixture(scope="module")
def acquisitions(tmp_path_factory):
    """Independent acquisitions of the specimens at the experiments' settings (seed 0)."""
    root = tmp_path_factory.mktemp("acq")
    out = {}
    for spec in ("screw", "chip", "letter"):
        for mode in ("bracket", "auto"):
            acq = simulate(spec, height=H, width=W, n_slices=14, mode=mode, seed=0)
            out[(spec, mode)] = write_acquisition(acq, root / f"{spec}-{mode}")
    return out


@pytest.fixture(scope="module")
def table1(tmp_path_factory):
    out = tmp_path_factory.mktemp("table1")
    with pytest.raises(SystemExit) as e:
        cli.main(["experiment", "table1", "--specimens", ",".join(SPECIMENS), "--seeds", "1", "--width", str(W),
                  "--height", str(H), "--operators", ",".join(OPERATORS), "--out", str(out), "-q"])
    assert e.value.code == 0
    return out


def test_table1_csv_has_exactly_the_required_columns(table1):
    fields, rows = _read_csv(table1 / "table1.csv")
    assert fields == ["operator", "hdr_screw", "normal_screw", "hdr_chip", "normal_chip"]
    assert [r["operator"] for r in rows] == list(OPERATORS)
    for name in ("table1.md", "table1_runs.csv", "table1_screw.png", "table1_chip.png"):
        assert (table1 / name).is_file(), name
    img = cv2.imread(str(table1 / "table1_chip.png"))
    assert img is not None and img.shape[1] > 400
    _, runs = _read_csv(table1 / "table1_runs.csv")
    assert len(runs) == len(SPECIMENS) * 2 * len(OPERATORS)  # one seed


@pytest.mark.parametrize("column, operator, mode", [("hdr_chip", "LAPD", "bracket"), ("normal_screw", "GRAI", "auto")])
def test_table1_cell_equals_an_independent_reconstruction(table1, acquisitions, column, operator, mode):
    _, rows = _read_csv(table1 / "table1.csv")
    cell = float(next(r for r in rows if r["operator"] == operator)[column])
    folder = acquisitions[(column.split("_")[1], mode)]
    rec = _reconstruct(folder / "manifest.csv", focus=operator)
    assert cell == pytest.approx(_truth_rmse(folder, rec.depth), abs=2e-6)


def test_table1_markdown_reports_seeds_paper_and_the_better_of_each_pair(table1):
    md = (table1 / "table1.md").read_text()
    _, rows = _read_csv(table1 / "table1.csv")
    sml = next(r for r in rows if r["operator"] == "SML")
    h, n = float(sml["hdr_screw"]), float(sml["normal_screw"])
    line = next(l for l in md.splitlines() if l.startswith("| SML |"))  # first table: µm
    cells = [c.strip() for c in line.strip("|").split("|")]
    better = cells[1] if h < n else cells[2]
    assert better == f"**{min(h, n):.1f}**"
    # the paper's screw in z-steps: 0.1368 mm / (5.4 mm / 13)
    steps_line = [l for l in md.splitlines() if l.startswith("| SML |")][1]
    assert f"{0.1368 / (5.4 / 13):.3f}" in steps_line


@pytest.fixture(scope="module")
def table2(tmp_path_factory):
    out = tmp_path_factory.mktemp("table2")
    res = experiments.run_experiment("table2", out, specimens=["letter"], seeds=1,
                                     settings=experiments.Settings(width=W, height=H), tonemappers=list(TONEMAPPERS))
    return out, res


def test_table2_columns_ranking_and_cells(table2, acquisitions):
    out, res = table2
    fields, rows = _read_csv(out / "table2.csv")
    assert fields == ["tonemap", "letter", "mean_steps", "mean_mask_steps", "rank"]
    assert sorted(r["tonemap"] for r in rows) == sorted(TONEMAPPERS)
    assert [int(r["rank"]) for r in rows] == [1, 2, 3]
    assert [float(r["mean_steps"]) for r in rows] == sorted(float(r["mean_steps"]) for r in rows)
    folder = acquisitions[("letter", "bracket")]
    z = hio.load_stack(folder / "manifest.csv").z
    for tm in ("mertens", "reinhard"):  # tone-mapped from the shared HDR stage, not by reconstruct
        rec = _reconstruct(folder / "manifest.csv", tonemap=tm)
        cell = float(next(r for r in rows if r["tonemap"] == tm)["letter"])
        truth = _truth_rmse(folder, rec.depth)
        assert cell == pytest.approx(truth, abs=2e-6), tm
        mean_steps = float(next(r for r in rows if r["tonemap"] == tm)["mean_steps"])
        assert mean_steps == pytest.approx(truth / np.mean(np.diff(z)), rel=1e-5)
    assert (out / "table2.png").is_file() and (out / "table2.md").is_file()
    # the plain-SFF baseline is in the records and the Markdown, not in the CSV
    base = [r for r in res.records if r["mode"] == "normal"]
    rec = _reconstruct(acquisitions[("letter", "auto")] / "manifest.csv")
    assert base[0]["rmse_um"] == pytest.approx(_truth_rmse(acquisitions[("letter", "auto")], rec.depth), abs=2e-6)
    assert "normal SFF" in res.markdown


def test_tonemapped_grey_equals_the_pipeline_with_that_tonemapper(acquisitions):
    stack = hio.load_stack(acquisitions[("chip", "bracket")] / "manifest.csv")
    fs = pipeline.load_focus_stack(stack)
    for tm in ("mertens", "drago"):
        mine = experiments.tonemapped_grey(stack, fs.hdr, tm)
        ref = pipeline.load_focus_stack(stack, tonemap=tm, response=fs.hdr.response).grey
        np.testing.assert_array_equal(mine, ref)


def test_materials_writes_bars_and_3d_views(tmp_path):
    res = experiments.run_experiment("materials", tmp_path, specimens=["letter"], seeds=1,
                                     settings=experiments.Settings(width=W, height=H), operators=["SML", "LAPD"])
    for name in ("materials.csv", "materials.md", "materials_letter_bars.png", "materials_letter_3d.png"):
        assert (tmp_path / name).is_file(), name
    img = cv2.imread(str(tmp_path / "materials_letter_3d.png"))
    assert img is not None and img.shape[1] > 3 * img.shape[0] / 2  # three panels side by side
    fields, _ = _read_csv(tmp_path / "materials.csv")
    assert fields == ["operator", "hdr_letter", "normal_letter"]


def test_summaries_by_hand():
    st = experiments.Stat.of([1.0, 2.0, 3.0])
    assert (st.mean, st.sd, st.n) == (2.0, 1.0, 3)
    assert experiments.Stat.of([4.0]).sd == 0.0
    recs = []
    # operator A: HDR better on both seeds; B: HDR better on the mean but on one seed only
    for op, hdr, normal in (("A", (1.0, 2.0), (3.0, 4.0)), ("B", (1.0, 5.0), (2.0, 4.5))):
        for seed in (0, 1):
            recs.append({"specimen": "s", "seed": seed, "mode": "hdr", "operator": op, "rmse_um": hdr[seed]})
            recs.append({"specimen": "s", "seed": seed, "mode": "normal", "operator": op, "rmse_um": normal[seed]})
    wins = experiments.table1_wins(recs)
    assert wins[("A", "s")] == (True, 2, 2)
    assert wins[("B", "s")] == (True, 1, 2)  # means 3.0 vs 3.25, but seed 1 has 5.0 vs 4.5
    rows = experiments.table1_rows(recs)
    assert rows == [{"operator": "A", "hdr_s": 1.5, "normal_s": 3.5}, {"operator": "B", "hdr_s": 3.0, "normal_s": 3.25}]


def test_option_parsing():
    assert experiments.parse_seeds("3") == [0, 1, 2]
    assert experiments.parse_seeds("4, 7") == [4, 7]
    for bad in ("0", "x", "1,1", "-1,2"):
        with pytest.raises(experiments.HdrsffError):
            experiments.parse_seeds(bad)
    s = experiments.make_settings("small")
    assert (s.width, s.height, s.n_slices) == (128, 96, 14)
    s = experiments.make_settings("default", width=200)
    assert (s.width, s.height) == (200, 384)
    assert experiments.parse_list(" screw, chip ") == ["screw", "chip"]


def test_cli_experiment_errors_are_one_line():
    exe = [sys.executable, "-m", "hdrsff", "experiment"]
    for args, needle in ((["table9"], "table9"), (["table1", "--specimens", "bolt"], "bolt"),
                         (["table1", "--operators", "NOPE", "--size", "small"], "NOPE")):
        r = subprocess.run(exe + args, capture_output=True, text=True)
        assert r.returncode != 0
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr, r.stderr


def test_reconstruct_re_picks_halo_peaks_on_hdr_stacks_with_ramp_sensitive_operators(acquisitions):
    """The halo re-pick (``hdrsff.focus.depth.halo_repick``) runs on HDR focus images with an operator
    that responds to a smooth ramp; on single auto-exposed frames its peaks were mostly wrong, and the
    Laplacians (the default SML) have no ramp peaks to replace: ``reconstruct`` leaves it off there."""
    hdr = _reconstruct(acquisitions[("chip", "bracket")] / "manifest.csv", focus="GRA3")
    plain = _reconstruct(acquisitions[("chip", "auto")] / "manifest.csv", focus="GRA3")
    sml = _reconstruct(acquisitions[("chip", "bracket")] / "manifest.csv")
    assert hdr.result.repicked is not None and hdr.result.repicked.mean() > 0.01
    assert plain.result.repicked is None and sml.result.repicked is None
