"""The figures of the paper's experiments, as PNG files (matplotlib is imported on first use).

* :func:`plot_operator_bars` -- HDR-SFF and normal SFF RMSE per focus operator for one specimen:
  the bar plots of the paper's Figs. 7 and 8 (``table1`` and ``materials``);
* :func:`plot_tonemap_ranking` -- the tone mappers ranked by RMSE, beside Table 2 (``table2``);
* :func:`plot_depth_3d` -- 3-D views of depth maps beside the ground truth: the paper's Figs. 5, 6
  and 9 (``materials``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import io as hio
from .summary import _operators_of, _per_seed_mean_over_specimens, _specimens_of, summarise
from .table2 import table2_rows


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, dpi: int = 90) -> Path:
    plt = _plt()
    with hio.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return path


def plot_operator_bars(records, specimen: str, path, value: str = "rmse_um") -> Path:
    """Bar plot of HDR-SFF and normal SFF RMSE per operator for one specimen (the paper's Figs. 7, 8),
    mean over seeds with the sd as error bars."""
    plt = _plt()
    recs = [r for r in records if r["specimen"] == specimen]
    ops = _operators_of(recs)
    st = summarise(recs, ("operator", "mode"), value)
    x = np.arange(len(ops))
    fig, ax = plt.subplots(figsize=(10, 3.6), constrained_layout=True)
    for k, (mode, label, colour) in enumerate((("hdr", "HDR-SFF", "tab:blue"), ("normal", "normal SFF", "tab:orange"))):
        m = [st[(o, mode)].mean for o in ops]
        e = [st[(o, mode)].sd for o in ops]
        ax.bar(x + (k - 0.5) * 0.4, m, 0.4, yerr=e, label=label, color=colour, capsize=2)
    ax.set_xticks(x, ops, rotation=60, fontsize=8)
    unit = "z-steps" if value.endswith("steps") else "µm"
    ax.set_ylabel(f"RMSE ({unit})")
    n = len({r["seed"] for r in recs})
    zs = float(np.mean([r["z_step_um"] for r in recs]))
    ax.set_title(f"{specimen}: depth RMSE per focus operator (mean ± sd over {n} seed(s); z-step {zs:.1f} µm)",
                 fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, Path(path))


def plot_tonemap_ranking(records, path) -> Path:
    """Horizontal bars: mean z-step RMSE over specimens per tone mapper (± sd over seeds), with each
    specimen's value as a marker and the normal-SFF baseline as a dashed line."""
    plt = _plt()
    hdr = [r for r in records if r["mode"] == "hdr"]
    base = [r for r in records if r["mode"] == "normal"]
    rows = table2_rows(records)
    overall = _per_seed_mean_over_specimens(hdr, "tonemap")
    steps = summarise(hdr, ("tonemap", "specimen"), "rmse_steps")
    specs = _specimens_of(hdr)
    names = [r["tonemap"] for r in rows][::-1]
    y = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(7.5, 0.32 * len(names) + 1.4), constrained_layout=True)
    ax.barh(y, [overall[n].mean for n in names], xerr=[overall[n].sd for n in names], color="0.75",
            capsize=2, label="mean over specimens")
    for s, mk in zip(specs, "os^Dv<>"):
        ax.plot([steps[(n, s)].mean for n in names], y, mk, ms=4, label=s, ls="none")
    if base:
        b = _per_seed_mean_over_specimens(base, "mode")["normal"].mean
        ax.axvline(b, ls="--", color="tab:red", lw=1, label="normal SFF (mean)")
    ax.set_yticks(y, names, fontsize=8)
    ax.set_xlabel("RMSE (z-steps)")
    ax.set_title("Depth RMSE after each tone mapper (SML)", fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(axis="x", alpha=0.3)
    return _save(fig, Path(path))


def plot_depth_3d(depths: dict, truth: np.ndarray, path, *, pixel_um: float, title: str = "",
                  max_grid: int = 128) -> Path:
    """3-D views of depth maps beside the ground truth (the paper's Figs. 5, 6, 9).

    ``depths`` maps a panel title to a depth map (µm); the truth is the last panel.  The maps
    are subsampled by a stride so that the mesh has at most ``max_grid`` points per side; every
    panel has the truth's height range.
    """
    plt = _plt()
    panels = list(depths.items()) + [("ground truth", truth)]
    h, w = truth.shape
    st = max(1, int(np.ceil(max(h, w) / max_grid)))
    lo, hi = float(np.min(truth)), float(np.max(truth))
    pad = 0.1 * max(hi - lo, 1.0)
    fig = plt.figure(figsize=(4.2 * len(panels), 3.8), constrained_layout=True)
    for i, (name, d) in enumerate(panels, 1):
        ax = fig.add_subplot(1, len(panels), i, projection="3d")
        dd = np.clip(np.asarray(d, np.float32)[::st, ::st], lo - pad, hi + pad)
        yy, xx = np.mgrid[0:dd.shape[0], 0:dd.shape[1]] * (st * pixel_um)
        ax.plot_surface(xx, -yy, dd, cmap="viridis", vmin=lo, vmax=hi, rstride=1, cstride=1, linewidth=0,
                        antialiased=False)
        ax.set_zlim(lo - pad, hi + pad)
        ax.set_box_aspect((float(xx.max()), float(yy.max()), max(hi - lo, 1.0) * 1.5))
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("x (µm)", fontsize=7)
        ax.set_ylabel("y (µm)", fontsize=7)
        ax.set_zlabel("z (µm)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.locator_params(axis="z", nbins=4)
        ax.view_init(elev=40, azim=-60)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, Path(path))
