"""The WLSR operator table: ``docs/wlsr_operators.md``, written by ``hdrsff experiment wlsr``.

:func:`wlsr_operator_table` -- depth RMSE (in slices) of every focus operator on the two WLSR
synthetic stacks with reference depth (Cou & Guennebaud 2023), argmax and hdrsff's default depth
estimation, with the fraction of spikes (:func:`spike_fraction`) and the focus-volume time;
:func:`wlsr_markdown` -- its Markdown table.  It reproduces no table of the HDR-SFF paper: it ranks
the operators on independent stacks with a reference depth.

The WLSR reference convention (``shared/data/wlsr_synthetic_gt/SOURCE.md``):
``-reference_depth[r, c]`` is the 0-based index of the in-focus slice at image pixel
``(r + 20, c + 20)``.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .. import io as hio
from ..focus import OPERATORS, focus_volume
from ..focus.depth import estimate_depth

WLSR_STACKS = ("stack4", "stack6")
WLSR_OFFSET = 20


def load_wlsr(stack_dir) -> tuple[np.ndarray, np.ndarray]:
    """Load one WLSR stack: grey slices (P, H, W) float32 in [0, 1] and the reference index map."""
    d = Path(stack_dir)
    stack = hio.read_folder(d, z_step=1.0, pattern="image_*.jpg")
    grey = np.stack([hio.to_gray(frames[0]) for _, frames in stack.iter_slices()])
    ref = -np.load(d / "reference_depth.npy").astype(np.float32)
    return grey, ref


def rmse_vs_reference(depth_index: np.ndarray, ref: np.ndarray, offset: int = WLSR_OFFSET) -> float:
    """RMSE (slices) of a full-frame depth-index map against a WLSR reference map."""
    h, w = ref.shape
    est = depth_index[offset:offset + h, offset:offset + w]
    return float(np.sqrt(np.mean((est - ref) ** 2)))


def spike_fraction(depth: np.ndarray, limit: float = 2.0, size: int = 5) -> float:
    """Fraction of pixels further than ``limit`` from the median of their ``size`` x ``size`` neighbourhood."""
    from scipy.ndimage import median_filter

    med = median_filter(depth.astype(np.float32), size=size, mode="nearest")
    return float(np.mean(np.abs(depth - med) > limit))


def wlsr_operator_table(data_dir, operators=None, window: int = 9, progress=None) -> list[dict]:
    """Depth RMSE of each operator on the WLSR stacks, argmax and hdrsff's default depth estimation.

    Returns one dict per operator: ``operator``, ``<stack>_argmax``, ``<stack>_rmse``,
    ``<stack>_spikes`` for each stack, and ``seconds`` (focus volume time over both stacks).
    """
    data_dir = Path(data_dir)
    stacks = {s: load_wlsr(data_dir / s) for s in WLSR_STACKS}
    z = np.arange(next(iter(stacks.values()))[0].shape[0], dtype=np.float64)
    rows = []
    for i, op in enumerate(operators or OPERATORS):
        row = {"operator": op}
        t = 0.0
        for s, (grey, ref) in stacks.items():
            t0 = time.perf_counter()
            vol = focus_volume(grey, op, window)
            t += time.perf_counter() - t0
            res = estimate_depth(vol, z, window=window, guide=grey[grey.shape[0] // 2])
            row[f"{s}_argmax"] = rmse_vs_reference(res.index.astype(np.float32), ref)
            row[f"{s}_rmse"] = rmse_vs_reference(res.depth, ref)
            row[f"{s}_spikes"] = spike_fraction(res.depth)
        row["seconds"] = t
        rows.append(row)
        if progress:
            progress(i + 1, len(operators or OPERATORS))
    return rows


def wlsr_markdown(rows: list[dict]) -> str:
    head = ("| operator | stack4 argmax | stack4 hdrsff | stack6 argmax | stack6 hdrsff | spikes (max) |"
            " focus time (s, 82 slices) |\n|---|---|---|---|---|---|---|\n")
    body = "".join(
        f"| {r['operator']} | {r['stack4_argmax']:.3f} | **{r['stack4_rmse']:.3f}** | {r['stack6_argmax']:.3f} | "
        f"**{r['stack6_rmse']:.3f}** | {100 * max(r['stack4_spikes'], r['stack6_spikes']):.2f} % | {r['seconds']:.2f} |\n"
        for r in sorted(rows, key=lambda r: r["stack4_rmse"] + r["stack6_rmse"])
    )
    return head + body
