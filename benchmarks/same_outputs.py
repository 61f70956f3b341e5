"""Do two versions of hdrsff write the same outputs?  A check for refactors.

Run: ``.venv/bin/python benchmarks/same_outputs.py run DIR [--src SRC]`` writes, with the hdrsff
found first on ``SRC`` (default: this checkout's ``src``), the outputs of ``hdrsff reconstruct`` and of
``hdrsff reconstruct --stream`` on

* the demo stacks (``make demo``'s 512 x 384 screw, bracketed and auto-exposed),
* the benchmark stack (``benchmarks/bench_hdr.py``'s 1024 x 768 x 14 x 5 screw),
* every scene of ``../shared/data/independent_sim`` (its HDR and its plain manifest),

and ``.venv/bin/python benchmarks/same_outputs.py compare DIR_A DIR_B`` compares two such runs:
``depth.tiff`` within ``--tol`` z-steps (default 1e-4), ``reliability.tiff`` within 1e-4 dB (its float
sums may round otherwise where a reduction's order moves), every other deterministic file byte for byte,
``summary.json`` with its timings and the input's path left out (a key that only ``DIR_B`` has is named, not compared).  ``report.html`` holds the timings and is not compared.
It prints one line per output that differs and exits 1 if any does.
``.venv/bin/python benchmarks/same_outputs.py time DIR --src-a SRC_A [--src-b SRC_B] [--repeat 5]`` times
the two versions, alternated as whole processes, on the benchmark stack that ``run`` wrote into
``DIR/_stacks``, batch and ``--stream``: the median wall time of each and their ratio B / A.

To check a refactor: ``git worktree add /tmp/before HEAD`` before it, then
``same_outputs.py run /tmp/out-before --src /tmp/before/src``, ``same_outputs.py run /tmp/out-after``
and ``same_outputs.py compare /tmp/out-before /tmp/out-after``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
INDEPENDENT = ROOT.parent / "shared" / "data" / "independent_sim"
BYTES = ("mask.png", "all_in_focus.png", "surface.ply")


def _stacks(work: Path, env: dict) -> dict[str, Path]:
    """name -> manifest of every stack the check runs on (the simulated ones written into ``work``)."""
    code = (
        "import sys; from pathlib import Path; from hdrsff.simulate import simulate, write_acquisition\n"
        "w = Path(sys.argv[1])\n"
        "for name, kw in (('demo_hdr', dict(height=384, width=512, mode='bracket')),\n"
        "                 ('demo_plain', dict(height=384, width=512, mode='auto')),\n"
        "                 ('bench', dict(height=768, width=1024, mode='bracket'))):\n"
        "    if not (w / name / 'manifest.csv').exists():\n"
        "        write_acquisition(simulate('screw', n_slices=14, seed=0, **kw), w / name)\n"
    )
    subprocess.run([sys.executable, "-c", code, str(work)], check=True, env=env)
    stacks = {name: work / name / "manifest.csv" for name in ("demo_hdr", "demo_plain", "bench")}
    if INDEPENDENT.is_dir():
        for scene in sorted(p for p in INDEPENDENT.iterdir() if (p / "hdr.csv").exists()):
            stacks[f"{scene.name}_hdr"] = scene / "hdr.csv"
            stacks[f"{scene.name}_plain"] = scene / "ldr.csv"
    return stacks


def run(out: Path, src: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(src))
    where = subprocess.run([sys.executable, "-c", "import hdrsff; print(hdrsff.__file__)"], env=env,
                           check=True, capture_output=True, text=True).stdout.strip()
    print(f"hdrsff from {where}")
    out.mkdir(parents=True, exist_ok=True)
    stacks = _stacks(out / "_stacks", env)
    for name, manifest in stacks.items():
        for mode, extra in (("batch", []), ("stream", ["--stream"])):
            target = out / f"{name}-{mode}"
            subprocess.run([sys.executable, "-m", "hdrsff", "reconstruct", str(manifest), "--out", str(target),
                            "--quiet"] + extra, check=True, env=env)
            print(f"{name:24s} {mode:6s} -> {target}")


def _tiff(p: Path) -> np.ndarray:
    import tifffile

    return tifffile.imread(p).astype(np.float64)


def _summary(p: Path) -> dict:
    d = json.loads(p.read_text())
    d.pop("timings_s", None)
    d.get("input", {}).pop("source", None)  # where the run's simulated stacks were written
    return d


def compare(a: Path, b: Path, tol: float) -> int:
    bad = 0
    added: set = set()
    runs = sorted(p.name for p in a.iterdir() if p.is_dir() and not p.name.startswith("_"))
    for name in runs:
        pa, pb = a / name, b / name
        if not pb.is_dir():
            print(f"{name}: missing in {b}")
            bad += 1
            continue
        step = float(json.loads((pa / "summary.json").read_text())["input"]["z_um"]["step"] or 1.0)
        da, db = _tiff(pa / "depth.tiff"), _tiff(pb / "depth.tiff")
        err = np.abs(da - db).max() / step if da.shape == db.shape else np.inf
        notes = []
        if err > tol:
            notes.append(f"depth differs by {err:.3g} z-steps")
        ra, rb = _tiff(pa / "reliability.tiff"), _tiff(pb / "reliability.tiff")
        rerr = np.abs(ra - rb).max() if ra.shape == rb.shape else np.inf
        if rerr > 1e-4:
            notes.append(f"reliability differs by {rerr:.3g} dB")
        for f in BYTES:
            if (pa / f).exists() and (pa / f).read_bytes() != (pb / f).read_bytes():
                notes.append(f"{f} differs")
        sa, sb = _summary(pa / "summary.json"), _summary(pb / "summary.json")
        for key in sorted(set(sa) | set(sb)):
            if key not in sa:
                added.add(key)
            elif sa.get(key) != sb.get(key):
                notes.append(f"summary.json[{key!r}] differs")
        if notes:
            bad += 1
            print(f"{name}: " + "; ".join(notes))
    if added:
        print(f"summary.json of {b} adds {', '.join(sorted(added))} (not compared)")
    print(f"{len(runs) - bad} of {len(runs)} runs identical (depth within {tol:g} z-steps)")
    return 1 if bad else 0


def timing(out: Path, src_a: Path, src_b: Path, repeat: int) -> None:
    import statistics
    import time

    manifest = out / "_stacks" / "bench" / "manifest.csv"
    if not manifest.exists():
        raise SystemExit(f"{manifest}: missing; run `same_outputs.py run {out}` first")
    for src in (src_a, src_b):
        subprocess.run([sys.executable, "-m", "compileall", "-q", str(src)], check=True, stdout=subprocess.DEVNULL)
    secs: dict = {}
    for _ in range(repeat):
        for mode, extra in (("batch", []), ("stream", ["--stream"])):
            for label, src in (("A", src_a), ("B", src_b)):
                env = dict(os.environ, PYTHONPATH=str(src))
                t0 = time.perf_counter()
                subprocess.run([sys.executable, "-m", "hdrsff", "reconstruct", str(manifest), "--out",
                                str(out / f"_time_{label}_{mode}"), "--quiet"] + extra, check=True, env=env)
                secs.setdefault((mode, label), []).append(time.perf_counter() - t0)
    print(f"A = {src_a}\nB = {src_b}\n{manifest} (median of {repeat}, alternated)")
    for mode in ("batch", "stream"):
        a, b = statistics.median(secs[(mode, "A")]), statistics.median(secs[(mode, "B")])
        lo_a, lo_b = min(secs[(mode, "A")]), min(secs[(mode, "B")])
        print(f"{mode:6s}  A {a:6.2f} s   B {b:6.2f} s   B / A {b / a:5.3f}   (fastest: {lo_a:.2f} / {lo_b:.2f} s)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("out", type=Path)
    r.add_argument("--src", type=Path, default=ROOT / "src")
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    c.add_argument("--tol", type=float, default=1e-4)
    t = sub.add_parser("time")
    t.add_argument("out", type=Path)
    t.add_argument("--src-a", type=Path, required=True)
    t.add_argument("--src-b", type=Path, default=ROOT / "src")
    t.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    if args.cmd == "time":
        timing(args.out, args.src_a.resolve(), args.src_b.resolve(), args.repeat)
        return 0
    if args.cmd == "run":
        run(args.out, args.src.resolve())
        return 0
    return compare(args.a, args.b, args.tol)


if __name__ == "__main__":
    sys.exit(main())
