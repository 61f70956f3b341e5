"""Timeline of a streaming reconstruction, slice by slice (used by ``bench_follow.py --timeline``).

Run: ``python benchmarks/trace_stream.py LOG [hdrsff arguments...]``, e.g. ``... LOG reconstruct M.csv --out D --follow``.

Runs the ``hdrsff`` command in this process with the stream's stage functions wrapped: each call's start and end
(wall clock, ``time.time()``) is appended to LOG as ``<seconds> <event> <start|end>``, the arrival of slice ``k``
as ``<seconds> arrived <k>``.  Events: ``merge_bracket``, ``PairRegistrar.push`` (registration),
``StreamingLocal.push`` / ``finish`` (tone mapping), ``aggregate_slice`` (focus maps), ``StreamingDepth.push``
(running state), ``StreamingDepth.result``, ``fill_unreliable``, ``write_outputs``.  Nothing of the product is
changed but the timing.
"""
from __future__ import annotations

import atexit
import functools
import sys
import time


def main() -> None:
    log_path = sys.argv[1]
    events: list[tuple[float, str]] = []

    import hdrsff.align as al
    import hdrsff.focus.aggregate as ag
    import hdrsff.focus.depth as dp
    import hdrsff.focus.fill as fl
    import hdrsff.merge as mg
    import hdrsff.pipeline as pl
    import hdrsff.stream as st
    import hdrsff.tonemap.local as lo

    def wrap(owner, name):
        fn = getattr(owner, name)
        label = getattr(fn, "__qualname__", name)

        @functools.wraps(fn)
        def timed(*a, **k):
            events.append((time.time(), f"{label} start"))
            try:
                return fn(*a, **k)
            finally:
                events.append((time.time(), f"{label} end"))

        setattr(owner, name, timed)

    # aggregate_slice and fill_unreliable live in hdrsff.focus.aggregate / .fill and are imported into
    # hdrsff.focus.depth too: both names are wrapped, for the callers that look them up in either
    for owner, name in ((mg, "merge_bracket"), (al.PairRegistrar, "push"), (lo.StreamingLocal, "push"),
                        (lo.StreamingLocal, "finish"), (ag, "aggregate_slice"), (dp, "aggregate_slice"),
                        (st.StreamingDepth, "push"), (st.StreamingDepth, "result"), (fl, "fill_unreliable"),
                        (dp, "fill_unreliable"), (pl, "write_outputs")):
        wrap(owner, name)
    follow = st.follow

    def traced_follow(*a, **k):
        for i, item in enumerate(follow(*a, **k)):
            events.append((time.time(), f"arrived {i}"))
            yield item

    st.follow = traced_follow

    def dump():
        with open(log_path, "w") as fh:
            fh.writelines(f"{t:.4f} {e}\n" for t, e in events)

    atexit.register(dump)
    from hdrsff.cli import main as cli_main

    sys.argv = ["hdrsff"] + sys.argv[2:]
    try:
        cli_main()
    except SystemExit as e:
        if e.code not in (0, None):
            raise


STAGES = ("merge_bracket", "PairRegistrar.push", "StreamingLocal.push", "aggregate_slice", "StreamingDepth.push")


def table(log_path: str, t0: float) -> str:
    """The per-slice timeline of LOG, seconds relative to ``t0`` (e.g. the last frame's time)."""
    arrived: dict[int, float] = {}
    calls: dict[tuple[str, str], list[float]] = {}
    for line in open(log_path):
        t, *rest = line.split()
        if rest[0] == "arrived":
            arrived[int(rest[1])] = float(t) - t0
        else:
            calls.setdefault((rest[0], rest[1]), []).append(float(t) - t0)
    head = ["slice", "arrived", "merge", "register", "tone map (push)", "focus maps", "depth state"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for k in sorted(arrived):
        cells = [str(k), f"{arrived[k]:+.2f}"]
        for name in STAGES:
            s, e = calls.get((name, "start"), []), calls.get((name, "end"), [])
            # the merge runs two slices at a time: its calls are matched by order of start
            cells.append(f"{s[k]:+.2f}..{e[k]:+.2f}" if k < len(s) and k < len(e) else "")
        rows.append("| " + " | ".join(cells) + " |")
    tail = []
    for name in ("StreamingLocal.finish", "StreamingDepth.result", "fill_unreliable", "write_outputs"):
        s, e = calls.get((name, "start"), []), calls.get((name, "end"), [])
        if s and e:
            tail.append(f"{name} {s[-1]:+.2f}..{e[-1]:+.2f}")
    return "\n".join(rows) + "\n" + "; ".join(tail)


if __name__ == "__main__":
    main()
