"""hdrsff acquire: a z x exposure capture through Micro-Manager (pymmcore-plus) on the demo devices and
on the simulated specimen microscope; every capture runs in a subprocess (Micro-Manager's teardown can
take the interpreter down) and the test asserts on the files it wrote."""
from __future__ import annotations

import csv
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytest.importorskip("pymmcore_plus")
pytest.importorskip("mm_test_adapters")

CLI = [sys.executable, "-m", "hdrsff"]


def _run(args, **kw):
    return subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=300, **kw)


def _python(code, *args, timeout=120):
    """Run a Python snippet in a subprocess (Micro-Manager inside), assert it exits 0, return its stdout."""
    p = subprocess.run([sys.executable, "-c", code, *[str(a) for a in args]], capture_output=True, text=True,
                       timeout=timeout)
    assert p.returncode == 0, p.stderr[-3000:]
    return p.stdout


def _manifest(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_demo_config_writes_33_frames_that_reconstruct_reads(tmp_path):
    out = tmp_path / "acq"
    p = _run(["acquire", "--config", "demo", "--z", "-10:10:2", "--exposures", "5,20,80", "--out", out, "-q"])
    assert p.returncode == 0, p.stderr
    rows = _manifest(out / "manifest.csv")
    assert len(rows) == 33 and len(list((out / "frames").glob("*.tif"))) == 33
    info = json.loads((out / "acquisition.json").read_text())
    assert info["complete"] and info["camera"] == "Camera" and info["focus"] == "Z" and info["bit_depth"] == 16
    import useq

    seq = useq.MDASequence.model_validate(info["useq_sequence"])  # the plan, as useq-schema reads it
    assert list(seq.z_plan) == pytest.approx(list(np.arange(-10, 11, 2.0)))
    # the manifest's z is the stage's read-back, recorded per frame; the exposure the camera reports (s)
    assert [float(r["z_um"]) for r in rows] == pytest.approx([f["z_um"] for f in info["frames"]], abs=1e-5)
    assert sorted({float(r["z_um"]) for r in rows}) == pytest.approx(list(np.arange(-10, 11, 2.0)), abs=0.05)
    assert [float(r["exposure_s"]) for r in rows[:3]] == pytest.approx([0.005, 0.02, 0.08])
    i = _run(["info", out / "manifest.csv"])
    assert i.returncode == 0 and json.loads(i.stdout)["n_frames"] == 33
    r = _run(["reconstruct", out / "manifest.csv", "--out", tmp_path / "rec", "-q", "--no-mesh", "--no-report"])
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "rec" / "depth.tiff").is_file()
    # an acquisition already there is not overwritten
    again = _run(["acquire", "--config", "demo", "--z", "-1:1:1", "--exposures", "5", "--out", out, "-q"])
    assert again.returncode != 0 and "already there" in again.stderr and "Traceback" not in again.stderr
    assert len(_manifest(out / "manifest.csv")) == 33


_COMPARE = textwrap.dedent('''
    import json, sys, warnings
    import numpy as np
    warnings.simplefilter("ignore")
    from hdrsff.acquire import capture, open_core
    from hdrsff.pipeline import reconstruct
    from hdrsff.simulate import DEFAULT_EXPOSURES_S, simulate, write_acquisition
    spec, out = sys.argv[1], sys.argv[2]
    acq = simulate(spec, height=192, width=256, n_slices=14)
    sim = reconstruct(write_acquisition(acq, out + "/sim") / "manifest.csv")
    core = open_core("simulated:" + spec + "@256x192")
    man = capture(core, list(acq.z_um), [t * 1000 for t in DEFAULT_EXPOSURES_S], out + "/acq", config="simulated")
    got = reconstruct(man)
    step = float(np.mean(np.diff(acq.z_um)))
    rmse = lambda r: float(np.sqrt(np.mean(((r.depth - acq.specimen.height_um)[acq.mask] / step) ** 2)))
    assert np.array_equal(core.hdrsff_microscope.specimen.height_um, acq.specimen.height_um)
    print(json.dumps({"simulate": rmse(sim), "acquire": rmse(got)}))
''')


@pytest.mark.parametrize("spec", ["screw", "chip"])
def test_simulated_microscope_capture_reconstructs_as_the_simulator(tmp_path, spec):
    """The same specimen, z positions and bracket: the captured stack's depth RMSE is within 5 % of
    `simulate` + `reconstruct` (the frames differ by their noise draws only)."""
    p = subprocess.run([sys.executable, "-c", _COMPARE, spec, str(tmp_path)], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got["acquire"] <= 1.05 * got["simulate"], got


_LAG = textwrap.dedent('''
    import sys
    from hdrsff.acquire import capture, open_core
    from hdrsff.errors import HdrsffError
    core = open_core("simulated:dome@64x48")
    dev = core.hdrsff_stage
    real = dev.set_position_um
    dev.set_position_um = lambda v: real(min(v, 20.0))  # a stage that stops at 20 um
    try:
        capture(core, [0.0, 10.0, 20.0, 30.0, 40.0], [1, 4], sys.argv[1])
    except HdrsffError as e:
        print("ERROR", e)
''')


def test_a_stage_that_does_not_reach_its_target_stops_the_capture_and_keeps_the_brackets(tmp_path):
    out = _python(_LAG, tmp_path / "acq")
    assert "ERROR Z: the stage did not reach z = 30 um (it reports 20 um)" in out
    rows = _manifest(tmp_path / "acq" / "manifest.csv")
    assert len(rows) == 6 and sorted({float(r["z_um"]) for r in rows}) == [0.0, 10.0, 20.0]  # complete brackets
    info = json.loads((tmp_path / "acq" / "acquisition.json").read_text())
    assert info["complete"] is False and len(info["frames"]) == 6


@pytest.mark.parametrize("args, message", [
    (["--config", "/no/such.cfg", "--z", "0:2:1"], "/no/such.cfg: no such Micro-Manager configuration file"),
    (["--config", "simulated:nothing", "--z", "0:2:1"], "no simulated specimen 'nothing'"),
    (["--config", "demo", "--z", "0:2:0"], "STEP must be non-zero"),
    (["--config", "demo", "--z", "0:1:1"], "at least 3"),
])
def test_bad_input_is_one_line_and_a_nonzero_exit(tmp_path, args, message):
    p = _run(["acquire", *args, "--exposures", "5", "--out", tmp_path / "acq", "-q"])
    assert p.returncode != 0
    assert message in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


_INTERRUPT = textwrap.dedent('''
    import csv, json, sys
    from hdrsff.acquire import capture, open_core
    out = sys.argv[1]
    plan, ex = [0.0, 5.0, 10.0, 15.0, 20.0], [1, 4, 16]

    def rows(d):
        with open(d + "/manifest.csv", newline="") as fh:
            return [tuple(r.values()) for r in csv.DictReader(fh)]

    capture(open_core("simulated:dome@64x48"), plan, ex, out + "/whole")

    def stop_at_7(done, total):  # Ctrl-C in the middle of the third bracket
        if done == 7:
            raise KeyboardInterrupt
    try:
        capture(open_core("simulated:dome@64x48"), plan, ex, out + "/cut", progress=stop_at_7)
    except KeyboardInterrupt:
        pass
    cut = rows(out + "/cut")
    info = json.loads(open(out + "/cut/acquisition.json").read())
    capture(open_core("simulated:dome@64x48"), plan, ex, out + "/cut", resume=True)
    done = json.loads(open(out + "/cut/acquisition.json").read())
    print(json.dumps({"cut": len(cut), "complete_after_cut": info["complete"], "same": rows(out + "/cut") == rows(out + "/whole"),
                      "complete": done["complete"], "frames": len(done["frames"])}))
''')


def test_an_interrupted_capture_resumes_to_the_manifest_of_an_uninterrupted_one(tmp_path):
    p = subprocess.run([sys.executable, "-c", _INTERRUPT, str(tmp_path)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got == {"cut": 6, "complete_after_cut": False, "same": True, "complete": True, "frames": 15}


def test_ctrl_c_stops_cleanly_and_resume_finishes(tmp_path):
    import signal
    import time

    args = ["acquire", "--config", "simulated:dome@64x48", "--z", "0:90:10", "--exposures", "1,4",
            "--settle-ms", "150", "-q"]
    proc = subprocess.Popen(CLI + args + ["--out", str(tmp_path / "cut")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    man = tmp_path / "cut" / "manifest.csv"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 60:  # until two brackets are in the manifest
        if man.exists() and len(_manifest(man)) >= 4:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "--resume continues" in stderr and "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1
    n = len(_manifest(man))
    assert 4 <= n < 20 and n % 2 == 0  # whole brackets only
    again = _run(args + ["--out", tmp_path / "cut", "--resume"])
    assert again.returncode == 0, again.stderr
    whole = _run(args + ["--out", tmp_path / "whole"])
    assert whole.returncode == 0, whole.stderr
    assert _manifest(man) == _manifest(tmp_path / "whole" / "manifest.csv")
    assert json.loads((tmp_path / "cut" / "acquisition.json").read_text())["complete"] is True


@pytest.mark.parametrize("spec, size", [("chip", "256x192"), ("letter", "512x384")])
def test_reconstruct_while_capturing(tmp_path, spec, size):
    """--reconstruct: the reconstruction follows the manifest as the brackets complete and writes its
    outputs when the stage stops; on the simulated chip and letter its depth is within 5 % of
    simulate + reconstruct of the same specimen, z positions and bracket (the letter needs the
    streaming tone mapping's first look over the first 5 slices: from the first slice alone, x1.10)."""
    code = textwrap.dedent('''
        import json, subprocess, sys, warnings
        import numpy as np, tifffile
        warnings.simplefilter("ignore")
        from hdrsff.pipeline import reconstruct
        from hdrsff.simulate import DEFAULT_EXPOSURES_S, simulate, write_acquisition
        out, spec, size = sys.argv[1], sys.argv[2], sys.argv[3]
        w, h = (int(v) for v in size.split("x"))
        acq = simulate(spec, height=h, width=w, n_slices=14)
        sim = reconstruct(write_acquisition(acq, out + "/sim") / "manifest.csv")
        z = acq.z_um
        p = subprocess.run([sys.executable, "-m", "hdrsff", "acquire", "--config", f"simulated:{spec}@{size}",
                            "--z", f"{z[0]}:{z[-1]}:{(z[-1] - z[0]) / 13}", "--exposures",
                            ",".join(str(t * 1000) for t in DEFAULT_EXPOSURES_S), "--out", out + "/acq",
                            "--reconstruct"], capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        depth = tifffile.imread(out + "/acq/reconstruction/depth.tiff")
        step = float(np.mean(np.diff(z)))
        rmse = lambda d: float(np.sqrt(np.mean(((d - acq.specimen.height_um)[acq.mask] / step) ** 2)))
        print(json.dumps({"simulate": rmse(sim.depth), "acquire": rmse(depth), "stdout": p.stdout}))
    ''')
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path), spec, size], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert "after the last frame" in got["stdout"]
    assert got["acquire"] <= 1.05 * got["simulate"], got


def test_z_plan():
    from hdrsff.acquire import z_plan

    assert z_plan("-10:10:2") == [float(v) for v in range(-10, 11, 2)]
    assert z_plan("10:-10:-5") == [10.0, 5.0, 0.0, -5.0, -10.0]
    assert len(z_plan("-0.8:360.3:27.78")) == 14  # STOP within 1 % of a step of the grid counts
    assert z_plan("0:1:0.4") == [0.0, 0.4, 0.8]
    assert z_plan(z_range_um=4.0, z_step_um=1.0, current_um=100.0) == [98.0, 99.0, 100.0, 101.0, 102.0]


_BRACKETS = textwrap.dedent('''
    import json, sys, warnings
    import numpy as np
    warnings.simplefilter("ignore")
    from hdrsff.acquire import auto_bracket, capture, open_core
    from hdrsff.pipeline import reconstruct
    out = sys.argv[1]
    core = open_core("simulated:chip@256x192")
    mic = core.hdrsff_microscope
    lo, hi = mic.z_range_um
    z = list(np.round(np.linspace(lo, hi, 14), 3))
    step, h, m = z[1] - z[0], mic.specimen.height_um, mic.specimen.mask

    def rmse(ex, tag):
        r = reconstruct(capture(core, z, ex, out + "/" + tag))
        return float(np.sqrt(np.mean(((r.depth - h)[m] / step) ** 2)))

    auto, rec = auto_bracket(core, z[len(z) // 2])
    fixed = {sh: rmse([0.625 * 4 ** k * 2.0 ** sh for k in range(5)], f"f{sh}") for sh in (-2, -1, 0, 1, 2)}
    print(json.dumps({"auto": rmse(auto, "auto"), "n": len(auto), "fixed": fixed}))
''')


def test_auto_bracket_on_the_chip_is_within_10_percent_of_the_best_fixed_5_exposure_bracket(tmp_path):
    """Fixed 5-exposure brackets 2 stops apart, placed from 2 stops shorter to 2 stops longer than the
    simulator's default: the auto bracket's depth RMSE is within 10 % of the best, with no more frames."""
    p = subprocess.run([sys.executable, "-c", _BRACKETS, str(tmp_path)], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got["n"] <= 5
    assert got["auto"] <= 1.10 * min(got["fixed"].values()), got


def test_calibrate_from_a_live_bracket(tmp_path):
    """hdrsff calibrate --config: a bracket snapped on the simulated microscope (the auto bracket at the
    stage's z) gives the camera's response within 0.03 stops RMS over the values 32..250 (measured
    0.019); a 16-bit camera needs none and is told so in one line."""
    from hdrsff.response import Response
    from hdrsff.simulate.camera import Camera, response_error_stops

    p = _run(["calibrate", "--config", "simulated:chip", "--out", tmp_path / "response.csv"])
    assert p.returncode == 0, p.stderr
    resp = Response.from_csv(tmp_path / "response.csv")
    err = response_error_stops(resp.lut().astype(np.float64), Camera(), codes=np.arange(32, 251))
    assert err <= 0.03, err
    d = _run(["calibrate", "--config", "demo", "--out", tmp_path / "r16.csv"])
    assert d.returncode == 2 and "16-bit" in d.stderr and len(d.stderr.strip().splitlines()) == 1


_CAMERA_FAILS = textwrap.dedent('''
    import sys
    from hdrsff.acquire import capture, open_core
    from hdrsff.errors import HdrsffError
    core = open_core("simulated:dome@64x48")
    mic, real, n = core.hdrsff_microscope, core.hdrsff_microscope.frame, [0]

    def frame(z, t):  # the sixth frame never comes
        n[0] += 1
        if n[0] > 5:
            raise TimeoutError("camera timed out after 5000 ms")
        return real(z, t)
    mic.frame = frame
    try:
        capture(core, [0.0, 10.0, 20.0, 30.0], [1, 4], sys.argv[1])
    except HdrsffError as e:
        print("ERROR", e)
''')


def test_a_camera_that_fails_stops_the_capture_in_one_line_and_keeps_the_brackets(tmp_path):
    out = _python(_CAMERA_FAILS, tmp_path / "acq")
    assert "ERROR Camera: the camera did not deliver a frame at z = 20 um, 4 ms (camera timed out" in out
    assert len(_manifest(tmp_path / "acq" / "manifest.csv")) == 4  # the two complete brackets


def test_a_configuration_whose_device_does_not_load_is_one_line(tmp_path):
    cfg = tmp_path / "broken.cfg"
    cfg.write_text("Device,Camera,NoSuchAdapter,NoSuchCamera\nProperty,Core,Initialize,1\n")
    p = _run(["acquire", "--config", cfg, "--z", "0:2:1", "--exposures", "5", "--out", tmp_path / "acq", "-q"])
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert f"{cfg}: the configuration did not load" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "acq").exists()


_DISK_FULL = textwrap.dedent('''
    import errno, sys
    import tifffile
    from hdrsff.acquire import capture, open_core
    from hdrsff.errors import HdrsffError
    real, n = tifffile.imwrite, [0]

    def imwrite(path, data, **kw):  # the disk fills up at the fifth frame
        n[0] += 1
        if n[0] == 5:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data, **kw)
    tifffile.imwrite = imwrite
    try:
        capture(open_core("simulated:dome@64x48"), [0.0, 10.0, 20.0], [1, 4], sys.argv[1])
    except HdrsffError as e:
        print("ERROR", e)
''')


def test_a_full_disk_stops_the_capture_in_one_line_and_keeps_the_brackets(tmp_path):
    out = _python(_DISK_FULL, tmp_path / "acq")
    assert "z002_e0.tif: cannot write the frame (No space left on device)" in out
    assert len(_manifest(tmp_path / "acq" / "manifest.csv")) == 4
