"""ReconstructOptions: one settings object shared by the CLI, the Python API and summary.json."""
from __future__ import annotations

import dataclasses
import inspect
import json
import subprocess
import sys

import pytest

from hdrsff.errors import HdrsffError
from hdrsff.options import ALIGN_STILL_PX, ReconstructOptions


def test_of_replaces_named_fields_and_refuses_unknown_names():
    o = ReconstructOptions.of(None, focus="TENG", window=7)
    assert (o.focus, o.window, o.median) == ("TENG", 7, 0)
    assert ReconstructOptions.of(o) is o
    assert o.replace(window=11).window == 11 and o.window == 7  # frozen: a copy
    with pytest.raises(TypeError, match="windw"):
        ReconstructOptions.of(None, windw=7)
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.window = 5


@pytest.mark.parametrize("kw, msg", [
    ({"window": 4}, "--window"), ({"window": 0}, "--window"), ({"aggregation": "gauss"}, "aggregation"),
    ({"interpolation": "cubic"}, "interpolation"), ({"median": -1}, "--median"), ({"median": 2.5}, "--median"),
    ({"threshold_db": float("nan")}, "--threshold-db"), ({"response_method": "guess"}, "response method"),
    ({"stream_depth": "slow"}, "--stream-depth"),
])
def test_checked_names_the_bad_option_in_one_line(kw, msg):
    with pytest.raises(HdrsffError, match=msg) as e:
        ReconstructOptions(**kw).checked()
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("kw, msg", [
    ({"method": "voxel"}, "method"), ({"focus": "NOPE"}, "NOPE"), ({"tonemap": "nope"}, "nope"),
    ({"align_model": "warp"}, "alignment model"), ({"align_still_px": -1.0}, "--align-still-px"),
])
def test_checked_batch_refuses_what_only_the_batch_reads(kw, msg):
    with pytest.raises(HdrsffError, match=msg):
        ReconstructOptions(**kw).checked_batch()
    if "align" in msg:  # not read without alignment
        ReconstructOptions(align=False, **kw).checked_batch()


def test_stream_refuses_the_options_it_does_not_have():
    with pytest.raises(HdrsffError, match="stack operator"):
        ReconstructOptions(focus="LAP3").checked_stream()
    ReconstructOptions(tonemap="FS-LTMO").stream_refusals()  # another name of local
    for kw, flag in (({"method": "quadtree"}, "--method"), ({"tonemap": "drago"}, "--tonemap"),
                     ({"grabcut": True}, "--grabcut"), ({"align_still_px": 1.0}, "--align-still-px")):
        with pytest.raises(HdrsffError, match=flag):
            ReconstructOptions(**kw).stream_refusals()
    with pytest.raises(HdrsffError, match="--save-radiance"):
        ReconstructOptions().stream_refusals(save_radiance=True)
    # the CLI says whether the option was given: the default value given explicitly is refused too
    with pytest.raises(HdrsffError, match="--align-still-px"):
        ReconstructOptions(align_still_px=ALIGN_STILL_PX).stream_refusals(align_still_px_given=True)


def test_defaults_are_those_of_the_cli():
    """The CLI builds its options from its own flags: a flag's default is the option's default."""
    from hdrsff import cli

    params = inspect.signature(cli.reconstruct).parameters
    o = ReconstructOptions()
    same = {"focus": "focus", "window": "window", "method": "method", "aggregation": "aggregation",
            "interpolation": "interpolation", "median": "median", "threshold_db": "threshold_db",
            "tonemap": "tonemap", "align": "align", "align_model": "align_model", "segment": "segment",
            "grabcut": "grabcut", "response_method": "response_method", "stream_depth": "stream_depth"}
    for field, flag in same.items():
        assert params[flag].default.default == getattr(o, field), field


def test_to_json_records_every_field():
    d = ReconstructOptions(response="curve.csv").to_json()
    assert set(d) == {f.name for f in dataclasses.fields(ReconstructOptions)}
    assert d["response"] == "curve.csv"
    json.dumps(d)  # JSON-ready
    assert ReconstructOptions(response=object()).to_json()["response"] == "given"


def test_cli_and_api_record_the_same_options(tmp_path):
    """``hdrsff reconstruct --focus TENG --window 7`` and ``reconstruct(path, focus="TENG", window=7)``
    record the same options in summary.json (the CLI's folder-bracket default aside)."""
    from hdrsff import pipeline
    from hdrsff.simulate import simulate, write_acquisition

    folder = write_acquisition(simulate("letter", height=48, width=64, n_slices=5, mode="auto", seed=0),
                               tmp_path / "acq")
    man = folder / "manifest.csv"
    r = subprocess.run([sys.executable, "-m", "hdrsff", "reconstruct", str(man), "--out", str(tmp_path / "cli"),
                        "-q", "--focus", "TENG", "--window", "7", "--no-report", "--no-mesh"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    cli_opts = json.loads((tmp_path / "cli" / "summary.json").read_text())["options"]
    rec = pipeline.reconstruct(man, focus="TENG", window=7, bracket=None, keep_radiance=False)
    pipeline.write_outputs(rec, tmp_path / "api", mesh=False, report=False)
    api_opts = json.loads((tmp_path / "api" / "summary.json").read_text())["options"]
    assert cli_opts == api_opts
    assert cli_opts["focus"] == "TENG" and cli_opts["window"] == 7
