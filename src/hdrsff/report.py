"""The self-contained HTML report of a reconstruction (``report.html``, ``formats.md`` "Reconstruction outputs").

:func:`write_report` writes one HTML file that opens offline: every picture is an inline base64 PNG
(``cv2.imencode``), the plots are drawn by the built-in viewer (``report_viewer.js``, inlined, ~17 kB:
the 3-D surface with WebGL, the line charts as SVG) or, with ``viewer="plotly"``, by the plotly.js
bundle of the installed ``plotly`` package (``plotly.offline.get_plotlyjs()``, ~4.8 MB), and nothing is
fetched from the network.
The page shows, in order:

1. a header: the input (number of slices, image size, z range and step, exposures), the result
   (depth range, reliable / specimen fractions) and the full ``summary`` as JSON;
2. the depth map (viridis) with a colour bar in micrometres and the lines of the height profiles,
   and the all-in-focus image;
3. the reliability map (dB, magma) with its colour bar and the reliability threshold when the
   parameters name one, and the specimen mask;
4. an interactive 3-D surface (a ``surface`` figure, decimated by a stride, textured with the
   all-in-focus grey), in true micrometres laterally, with a documented vertical exaggeration;
5. the height profiles along the middle row and the middle column (line chart, micrometres);
6. for HDR input, the camera response ``log2 exposure = g(z)/ln 2`` against the 8-bit value ``z``,
   per channel, and the thumbnails of one slice's exposure bracket;
7. a table of every parameter and a table of the timings per stage.

Display choices (deliberate, all stated on the page):

* **Colour range of the depth map** -- the 0.5 and 99.5 percentiles of the finite depths of the
  specimen pixels (all pixels when there is no mask): a few outliers of shape from focus (steep
  edges, textureless patches) would otherwise squeeze the colour scale.  Depths outside the range
  take the end colours; the true minimum and maximum are printed under the map.  The 3-D surface
  is clipped to the same range for the same reason (the data in ``depth.tiff`` are untouched).
* **Colour maps** -- matplotlib's 256-entry LUTs, indexed exactly like ``Colormap.__call__`` with a
  ``Normalize(vmin, vmax)`` (``floor(256 * t)``, clipped to 0..255), so a pixel's colour is what
  ``matplotlib.colormaps[name](Normalize(vmin, vmax)(v), bytes=True)`` gives (:func:`colorize`).
* **Reliability** -- Pertuz, Puig & Garcia (IMAVIS 2013) ``R`` in dB as computed by
  :func:`hdrsff.focus.reliability.reliability`; colour range 0 .. its 99.5 percentile.
* **3-D surface** -- sampled every ``s``-th pixel in both directions (the pixel at the centre of
  each ``s x s`` block), ``s`` the smallest stride giving at most ``max_surface_points`` vertices
  (:func:`surface_stride`); the texture is the all-in-focus luminance box-averaged over the block
  (no aliasing of fine texture).  Pixels outside the mask are left out (NaN: holes in the surface).
  x = column x ``pixel_size_um``, y = row x ``pixel_size_um``, with the y axis reversed so that the
  view from above is the image as shown in 2-D; z = depth in micrometres.  The box aspect is the
  true micrometre extent of x and y and ``z_exaggeration`` times the true z extent; by default the
  exaggeration is 1 unless the relief is lower than a fifth of the lateral extent, in which case it is
  the 1-2-5 number that brings it to about a fifth (:func:`auto_z_exaggeration`).  The axis labels
  are true micrometres whatever the exaggeration.
* **Picture size** -- maps larger than 1280 pixels on their long side are shrunk for the page: the
  *values* (depth, reliability, image, mask fraction) are area-averaged, then colour-mapped (a block
  holding a NaN depth shows grey).  When the page would still be larger than ``max_bytes`` (20 MB),
  the picture side and the number of surface vertices are multiplied by 0.7 until it fits.

Every embedded figure is a ``<script type="application/json" data-plot=ID>`` element holding a figure
in plotly's format (``{data, layout}``, arrays as typed arrays), which both viewers draw; each plot is
marked ``data-rendered="1"`` (with its page bounding box in ``data-bbox``) once drawn, which lets a
headless browser check the page.
"""
from __future__ import annotations

import base64
import contextvars
import functools
import datetime as _dt
import html
import json
import math
import os
from pathlib import Path

import numpy as np

from .errors import HdrsffError

__all__ = [
    "write_report",
    "report_html",
    "colorize",
    "colorbar_ticks",
    "surface_stride",
    "auto_z_exaggeration",
    "DEPTH_CMAP",
    "RELIABILITY_CMAP",
    "MAX_BYTES",
]

#: Colour map of the depth map and of the depth colour bar (matplotlib name).
DEPTH_CMAP = "viridis"
#: Colour map of the reliability map (matplotlib name).
RELIABILITY_CMAP = "magma"
#: The report must stay below this size (bytes): pictures and surface are shrunk until it does.
MAX_BYTES = 20_000_000
VIEWERS = ("builtin", "plotly")
"""How the page draws its plots: ``"builtin"`` (``report_viewer.js``, ~17 kB: a WebGL height field and SVG
line charts) or ``"plotly"`` (plotly.js inlined, ~4.8 MB: plotly's full interactive figures)."""

_MAX_IMAGE_SIDE = 1280  # pictures larger than this (long side, pixels) are area-averaged down
_ROBUST_PERCENTILES = (0.5, 99.5)
_BAD_RGB = (128, 128, 128)  # colour of non-finite values
_CHANNEL_COLOURS = ("#d62728", "#2ca02c", "#1f77b4")
_CHANNEL_NAMES = ("R", "G", "B")
_THUMB_SIDE = 220  # long side of a bracket thumbnail, pixels
_LUMA = np.array([0.2989, 0.5870, 0.1140], np.float32)  # same weights as hdrsff.io.to_gray


# --------------------------------------------------------------------------------------------
# small pure helpers
# --------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=16)
def _lut(cmap: str) -> np.ndarray:
    """(256, 3) uint8 RGB look-up table of a matplotlib colour map (read-only, cached)."""
    import matplotlib

    lut = np.asarray(matplotlib.colormaps[cmap](np.arange(256), bytes=True)[:, :3], np.uint8)
    lut.flags.writeable = False
    return lut


def colorize(values, vmin: float, vmax: float, cmap: str = DEPTH_CMAP, bad=_BAD_RGB) -> np.ndarray:
    """Colour-map a 2-D array: ``(H, W)`` values -> ``(H, W, 3)`` uint8 RGB.

    The index into the 256-entry LUT of ``cmap`` is ``floor(256 * (v - vmin) / (vmax - vmin))``
    clipped to 0..255 -- matplotlib's ``Colormap.__call__`` on ``Normalize(vmin, vmax)(v)`` -- so the
    result equals ``matplotlib.colormaps[cmap](Normalize(vmin, vmax)(v), bytes=True)[..., :3]``
    (values outside the range take the end colours).  Non-finite values get the colour ``bad``.

    Parameters
    ----------
    values : (H, W) array_like
        Any unit (micrometres for depth, dB for reliability).
    vmin, vmax : float
        The values of the first and the last colour, in the unit of ``values``; ``vmax > vmin``.
    cmap : str
        A matplotlib colour-map name.
    bad : 3 ints
        RGB colour of NaN / inf.
    """
    v = np.asarray(values, np.float32)
    if not vmax > vmin:
        raise ValueError(f"vmax ({vmax}) must be greater than vmin ({vmin})")
    t = (v - np.float32(vmin)) * np.float32(1.0 / (vmax - vmin))
    finite = np.isfinite(t)
    idx = np.clip(np.floor(np.where(finite, t, 0.0) * 256.0), 0, 255).astype(np.uint8)
    if idx.ndim == 2:  # the gather lut[idx] as one cv2.LUT over the three channels
        import cv2

        out = cv2.LUT(cv2.merge([idx, idx, idx]), np.ascontiguousarray(_lut(cmap).reshape(256, 1, 3)))
    else:
        out = _lut(cmap)[idx]
    out[~finite] = np.asarray(bad, np.uint8)
    return out


def _nice_125(x: float) -> float:
    """The number of the 1-2-5 series (1, 2, 5, 10, 20, ...) nearest to ``x > 0`` (in log)."""
    k = math.floor(math.log10(x))
    best = min((m * 10.0 ** e for e in (k - 1, k, k + 1) for m in (1, 2, 5)),
               key=lambda c: abs(math.log(c / x)))
    return best


def auto_z_exaggeration(lateral_um: float, relief_um: float, min_ratio: float = 0.2) -> float:
    """The vertical exaggeration of the 3-D view: 1 unless the relief is flat compared with the field.

    When ``relief_um < min_ratio * lateral_um`` the exaggeration is the 1-2-5 number nearest to
    ``min_ratio * lateral_um / relief_um`` (so the box is about ``min_ratio`` as high as it is wide);
    otherwise 1 (true proportions).  A zero relief gives 1.

    Parameters
    ----------
    lateral_um : float
        Largest lateral extent of the field (micrometres).
    relief_um : float
        Height range shown (micrometres).
    min_ratio : float
        Smallest ratio of box height to box width left unexaggerated.
    """
    if not (relief_um > 0 and lateral_um > 0) or relief_um >= min_ratio * lateral_um:
        return 1.0
    return max(1.0, _nice_125(min_ratio * lateral_um / relief_um))


def surface_stride(height: int, width: int, max_points: int) -> int:
    """Smallest stride ``s >= 1`` with ``ceil(H/s) * ceil(W/s) <= max_points`` (vertices of the 3-D surface)."""
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    s = max(1, math.floor(math.sqrt(height * width / max_points)))
    while math.ceil(height / s) * math.ceil(width / s) > max_points:
        s += 1
    while s > 1 and math.ceil(height / (s - 1)) * math.ceil(width / (s - 1)) <= max_points:
        s -= 1
    return s


def colorbar_ticks(vmin: float, vmax: float, nbins: int = 6) -> tuple[np.ndarray, list[str]]:
    """Tick values (matplotlib ``MaxNLocator``, steps 1, 2, 2.5, 5, 10) inside ``[vmin, vmax]`` and labels.

    Labels use the fewest decimals that represent every tick exactly (to 1e-6 of the spacing).
    """
    from matplotlib.ticker import MaxNLocator

    t = MaxNLocator(nbins=nbins, steps=[1, 2, 2.5, 5, 10]).tick_values(vmin, vmax)
    span = vmax - vmin
    t = t[(t >= vmin - 1e-9 * span) & (t <= vmax + 1e-9 * span)]
    step = float(np.min(np.diff(t))) if t.size > 1 else max(abs(span), 1e-12)
    dec = 0
    while dec < 10 and np.any(np.abs(np.round(t, dec) - t) > 1e-6 * step):
        dec += 1
    labels = [f"{x:.{dec}f}" for x in np.round(t, dec) + 0.0]  # + 0.0: no "-0"
    return t, labels


def _robust_range(values, where=None, percentiles=_ROBUST_PERCENTILES, floor=None):
    """(lo, hi) percentiles of the finite values (inside ``where``); widened when degenerate."""
    v = np.asarray(values, np.float32)
    sel = np.isfinite(v) if where is None else (np.isfinite(v) & where)
    if not sel.any():
        sel = np.isfinite(v)
    if not sel.any():
        return 0.0, 1.0
    lo, hi = (float(x) for x in np.percentile(v[sel], percentiles))
    if floor is not None:
        lo = floor
    if not hi > lo:
        half = max(abs(lo) * 1e-3, 0.5 if floor is None else 1.0)
        lo, hi = (lo, lo + 2 * half) if floor is not None else (lo - half, hi + half)
    return lo, hi


def _to_u8(img) -> np.ndarray:
    """An image (uint8, uint16 or float in [0, 1]) as uint8, channels kept."""
    a = np.asarray(img)
    if a.dtype == np.uint8:
        return a
    if a.dtype == np.uint16:
        return (a >> 8).astype(np.uint8)
    if np.issubdtype(a.dtype, np.integer):
        return np.clip(a, 0, 255).astype(np.uint8)
    f = np.nan_to_num(a.astype(np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    return np.clip(np.rint(f * 255.0), 0, 255).astype(np.uint8)


def _grey(img) -> np.ndarray:
    """float32 luminance in [0, 1] of an (H, W) or (H, W, 3) RGB image in [0, 1]."""
    a = np.nan_to_num(np.asarray(img, np.float32), nan=0.0)
    if a.ndim == 3:
        a = a[..., :3] @ _LUMA if a.shape[2] >= 3 else a[..., 0]
    return np.clip(a, 0.0, 1.0)


def _shrink(img: np.ndarray, max_side: int) -> np.ndarray:
    """Area-average an image down so that its long side is at most ``max_side``."""
    import cv2

    h, w = img.shape[:2]
    f = max_side / max(h, w)
    if f >= 1.0:
        return img
    size = (max(1, round(w * f)), max(1, round(h * f)))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def _encode_png(a: np.ndarray) -> str:
    import cv2

    # fast: the page is large anyway (run-length strategy: ~15 % faster and smaller than the default here)
    ok, buf = cv2.imencode(".png", a, [cv2.IMWRITE_PNG_COMPRESSION, 1,
                                       cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE])
    if not ok:
        raise HdrsffError("report: cannot encode a picture as PNG")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


_PENDING: "contextvars.ContextVar[list | None]" = contextvars.ContextVar("hdrsff_report_png", default=None)
_PLOTLY: "contextvars.ContextVar[bool]" = contextvars.ContextVar("hdrsff_report_plotly", default=False)
"""Whether the page being rendered draws its plots with plotly.js (``viewer="plotly"``), which then
also gets plotly's layout template."""


def _png_uri(img: np.ndarray) -> str:
    """``data:image/png;base64,...`` of a uint8 grey or RGB image.

    While :func:`_encoded` collects, the picture is encoded on a thread (OpenCV releases the
    GIL) and a placeholder returned, replaced by the data URI when the page is complete."""
    import cv2

    a = np.ascontiguousarray(img)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    pending = _PENDING.get()
    if pending is None:
        return _encode_png(a)
    pool, jobs = pending
    token = f"\x00png{len(jobs)}\x00"
    jobs.append((token, pool.submit(_encode_png, a)))
    return token


def _encoded(render, *args) -> str:
    """``render(*args)`` with its pictures encoded in parallel (:func:`_png_uri`)."""
    from concurrent.futures import ThreadPoolExecutor

    from ._threads import workers

    with ThreadPoolExecutor(workers()) as pool:
        jobs: list = []
        reset = _PENDING.set((pool, jobs))
        try:
            page = render(*args)
        finally:
            _PENDING.reset(reset)
        uri = [fut.result() for _, fut in jobs]
    if not uri:
        return page
    # one split of the page at the placeholders ("\x00png<i>\x00": <i> indexes the pictures)
    parts = page.split("\x00png")
    out = [parts[0]]
    for part in parts[1:]:
        num, sep, rest = part.partition("\x00")
        if sep and num.isdigit() and int(num) < len(uri):
            out += [uri[int(num)], rest]
        else:  # not a placeholder
            out += ["\x00png", part]
    return "".join(out)


def _fmt(x, digits: int = 4) -> str:
    if x is None:
        return "&ndash;"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        return f"{float(x):.{digits}g}"
    return html.escape(str(x))


def _flatten(d, prefix="") -> list[tuple[str, object]]:
    """Nested dicts as ``[("a.b", value), ...]`` in insertion order."""
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.extend(_flatten(v, key + "."))
        else:
            out.append((key, v))
    return out


def _value_html(v) -> str:
    if isinstance(v, (list, tuple, np.ndarray)):
        return html.escape(json.dumps(np.asarray(v).tolist() if isinstance(v, np.ndarray) else list(v),
                                      default=str))
    if isinstance(v, dict):
        return html.escape(json.dumps(v, default=str))
    return _fmt(v, 6)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


# --------------------------------------------------------------------------------------------
# page pieces
# --------------------------------------------------------------------------------------------
def _colorbar_svg(vmin, vmax, cmap, unit, marker=None, marker_label="") -> str:
    """A horizontal colour bar (SVG gradient from the LUT, ticks in ``unit``), scalable to the figure width."""
    lut = _lut(cmap)
    W, x0, x1, bar_y, bar_h = 600.0, 12.0, 588.0, 6.0, 18.0
    stops = "".join(
        f'<stop offset="{i / 63:.4f}" stop-color="#{c[0]:02x}{c[1]:02x}{c[2]:02x}"/>'
        for i, c in enumerate(lut[np.round(np.linspace(0, 255, 64)).astype(int)])
    )
    gid = f"g{cmap}{abs(hash((vmin, vmax, cmap))) % 10**8}"
    parts = [
        f'<svg class="cbar" viewBox="0 0 {W:.0f} 62" role="img" aria-label="colour bar {html.escape(unit)}" '
        f'data-vmin="{float(vmin)!r}" data-vmax="{float(vmax)!r}" data-cmap="{cmap}">',
        f'<defs><linearGradient id="{gid}" x1="0" x2="1" y1="0" y2="0">{stops}</linearGradient></defs>',
        f'<rect x="{x0}" y="{bar_y}" width="{x1 - x0}" height="{bar_h}" fill="url(#{gid})" stroke="#444" '
        'stroke-width="0.6"/>',
    ]
    ticks, labels = colorbar_ticks(vmin, vmax)
    for t, lab in zip(ticks, labels):
        x = x0 + (t - vmin) / (vmax - vmin) * (x1 - x0)
        parts.append(f'<line x1="{x:.2f}" x2="{x:.2f}" y1="{bar_y + bar_h}" y2="{bar_y + bar_h + 5}" '
                     'stroke="#222" stroke-width="1"/>')
        parts.append(f'<text class="tick" x="{x:.2f}" y="{bar_y + bar_h + 18}" data-value="{float(t)!r}" '
                     f'text-anchor="middle">{lab}</text>')
    if marker is not None and vmin <= marker <= vmax:
        x = x0 + (marker - vmin) / (vmax - vmin) * (x1 - x0)
        parts.append(f'<line x1="{x:.2f}" x2="{x:.2f}" y1="{bar_y - 4}" y2="{bar_y + bar_h + 2}" '
                     'stroke="#00e5ff" stroke-width="2.5"/>')
        parts.append(f'<text x="{x:.2f}" y="{bar_y + bar_h + 34}" text-anchor="middle" '
                     f'fill="#007a8a">{html.escape(marker_label)}</text>')
    parts.append(f'<text x="{W - 4}" y="{bar_y + bar_h + 34}" text-anchor="end" class="unit">'
                 f'{html.escape(unit)}</text></svg>')
    return "".join(parts)


def _picture(img_u8, pid, caption_html, overlay_svg="", cbar_svg="", alt="") -> str:
    h, w = img_u8.shape[:2]
    cls = "pix" if max(h, w) < 600 else ""
    return (
        f'<figure class="panel"><div class="imgwrap"><img id="{pid}" class="{cls}" src="{_png_uri(img_u8)}" '
        f'width="{w}" height="{h}" alt="{html.escape(alt)}">{overlay_svg}</div>{cbar_svg}'
        f"<figcaption>{caption_html}</figcaption></figure>"
    )


def _json_safe(obj):
    """Non-finite floats as null (JSON has no NaN; plotly.js reads null as a gap)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def _plot_block(pid: str, fig, height: int) -> str:
    payload = json.dumps(_json_safe(fig), separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    return (
        f'<div id="{pid}" class="plot" style="height:{height}px"></div>'
        f'<script type="application/json" data-plot="{pid}">{payload}</script>'
    )


_LOADER = """
(function () {
  var cfg = {displaylogo: false, responsive: true, scrollZoom: false,
             toImageButtonOptions: {format: 'png', scale: 2}};
  function mark(gd) {
    var r = gd.getBoundingClientRect();
    gd.setAttribute('data-bbox', [r.left + window.scrollX, r.top + window.scrollY, r.width, r.height]
      .map(Math.round).join(','));
    gd.setAttribute('data-rendered', '1');
  }
  var nodes = document.querySelectorAll('script[type="application/json"][data-plot]');
  if (typeof Plotly === 'undefined') {
    nodes.forEach(function (n) {
      document.getElementById(n.getAttribute('data-plot')).textContent = 'plotly.js failed to load';
    });
    return;
  }
  nodes.forEach(function (n) {
    var gd = document.getElementById(n.getAttribute('data-plot'));
    try {
      var fig = JSON.parse(n.textContent);
      Plotly.newPlot(gd, fig.data, fig.layout, cfg).then(function () {
        window.requestAnimationFrame(function () { mark(gd); });
      }, function (err) { gd.setAttribute('data-error', String(err)); });
    } catch (err) { gd.setAttribute('data-error', String(err)); gd.textContent = 'plot failed: ' + err; }
  });
})();
"""

_CSS = """
:root { --fg: #1d2125; --muted: #5b6470; --line: #d9dde3; --bg: #ffffff; --card: #f6f7f9; }
* { box-sizing: border-box; }
body { margin: 0; font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif;
       color: var(--fg); background: var(--bg); }
main { max-width: 1240px; margin: 0 auto; padding: 18px 22px 40px; }
h1 { font-size: 22px; margin: 4px 0 2px; }
h2 { font-size: 17px; margin: 26px 0 8px; padding-bottom: 4px; border-bottom: 1px solid var(--line); }
.sub { color: var(--muted); margin: 0 0 10px; }
.facts { display: grid; grid-template-columns: repeat(auto-fill, minmax(190px, 1fr)); gap: 6px 14px;
         background: var(--card); border: 1px solid var(--line); border-radius: 6px; padding: 10px 14px; }
.facts div { overflow-wrap: anywhere; min-width: 0; }
.facts div span { display: block; color: var(--muted); font-size: 12px; }
.grid2 { display: grid; grid-template-columns: 1fr 1fr; gap: 18px; }
.panel { margin: 0; }
.imgwrap { position: relative; line-height: 0; }
.imgwrap img { width: 100%; height: auto; display: block; border: 1px solid var(--line); }
.imgwrap img.pix { image-rendering: pixelated; }
.imgwrap svg.overlay { position: absolute; left: 0; top: 0; width: 100%; height: 100%; pointer-events: none; }
svg.cbar { width: 100%; height: auto; display: block; font-size: 13px; }
svg.cbar .unit { fill: var(--muted); }
figcaption { color: var(--muted); font-size: 12.5px; margin-top: 2px; }
.plot { width: 100%; border: 1px solid var(--line); border-radius: 4px; }
table { border-collapse: collapse; font-size: 13px; }
th, td { text-align: left; padding: 3px 12px 3px 4px; border-bottom: 1px solid var(--line); vertical-align: top; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
td code, .facts code { font-size: 12.5px; }
.bar { display: inline-block; height: 9px; background: #4c78a8; border-radius: 2px; }
.thumbs { display: flex; flex-wrap: wrap; gap: 12px; }
.thumbs figure { margin: 0; }
.thumbs img { display: block; border: 1px solid var(--line); }
details pre { background: var(--card); padding: 10px; overflow: auto; font-size: 12px; }
.note { color: var(--muted); font-size: 12.5px; }
"""


def _header_facts(minmax, shape, z_um, summary, mask, reliable_frac, version) -> str:
    inp = summary.get("input", {}) if isinstance(summary, dict) else {}
    if not isinstance(inp, dict):
        inp = {}
    H, W = shape
    facts = []

    def add(label, value):
        facts.append(f"<div><span>{label}</span>{value}</div>")  # labels are literals of this module

    if inp.get("source") is not None:
        add("source", f"<code>{html.escape(str(inp['source']))}</code>")
    n_slices = len(z_um) if z_um is not None else inp.get("n_slices")
    if n_slices is not None:
        add("slices", _fmt(n_slices))
    if inp.get("n_frames") is not None:
        add("frames", _fmt(inp["n_frames"]))
    size = f"{W} &times; {H} px"
    if inp.get("channels") is not None:
        size += f", {_fmt(inp['channels'])} ch"
    if inp.get("bit_depth") is not None:
        size += f", {_fmt(inp['bit_depth'])} bit"
    add("image size (W &times; H)", size)
    if z_um is not None and len(z_um):
        z = np.sort(np.asarray(z_um, np.float64))
        step = float(np.median(np.diff(z))) if z.size > 1 else None
        add("z range (&micro;m)", f"{z[0]:.4g} &hellip; {z[-1]:.4g}"
            + (f" (step {step:.4g})" if step is not None else ""))
    elif isinstance(inp.get("z_um"), dict) and inp["z_um"].get("min") is not None:
        zi = inp["z_um"]
        add("z range (&micro;m)", f"{_fmt(zi['min'])} &hellip; {_fmt(zi['max'])}"
            + (f" (step {_fmt(zi.get('step'))})" if zi.get("step") is not None else ""))
    if inp.get("is_hdr") is not None:
        add("HDR (exposure brackets)", _fmt(bool(inp["is_hdr"])))
    ex = inp.get("distinct_exposures_s") or inp.get("exposures_s")
    if ex:
        add("exposures (s)", ", ".join(_fmt(e) for e in ex))
    if minmax is not None:
        add("depth min / max (&micro;m)", f"{minmax[0]:.4g} / {minmax[1]:.4g}")
    if reliable_frac is not None:
        add("reliable pixels", f"{100 * reliable_frac:.1f} %")
    if mask is not None:
        add("specimen (mask)", f"{100 * float(mask.mean()):.1f} %")
    add("hdrsff", html.escape(str(summary.get("hdrsff_version", version)) if isinstance(summary, dict)
                              else str(version)))
    return '<div class="facts">' + "".join(facts) + "</div>"


_SHORT = {"float32": "f4", "float64": "f8", "uint8": "u1", "int8": "i1", "uint16": "u2", "int16": "i2",
          "uint32": "u4", "int32": "i4"}


def _typed(a) -> dict:
    """A NumPy array as a plotly.js typed array (``{dtype, bdata, shape}``, base64 of the raw
    little-endian bytes): what plotly.py writes for array data, without building graph objects."""
    a = np.ascontiguousarray(a)
    if a.dtype.str[0] == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    out = {"dtype": _SHORT[a.dtype.name], "bdata": base64.b64encode(a.tobytes()).decode("ascii")}
    if a.ndim > 1:
        out["shape"] = ", ".join(str(n) for n in a.shape)
    return out


_TEMPLATE: dict = {}


def _plotly_dir() -> str:
    """The installed ``plotly`` package's folder, found without importing plotly (~40 ms)."""
    import importlib.util

    spec = importlib.util.find_spec("plotly")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("the report needs the plotly package (pip install plotly)")
    return list(spec.submodule_search_locations)[0]


def _template() -> dict:
    """plotly's "plotly_white" template as a plain dict (read from plotly's package data; the
    figures below are plain dicts handed to plotly.js, so plotly.py's template names do not apply)."""
    if not _TEMPLATE:
        path = os.path.join(_plotly_dir(), "package_data", "templates", "plotly_white.json")
        try:
            with open(path, encoding="utf-8") as f:
                _TEMPLATE.update(json.load(f))
        except OSError:  # another layout of the package: ask plotly.io
            import plotly.io as pio

            _TEMPLATE.update(pio.templates["plotly_white"].to_plotly_json())
    return _TEMPLATE


def _surface_figure(depth, grey, mask, s, pixel_size_um, zlim, z_exaggeration):
    import cv2

    H, W = depth.shape
    o = s // 2
    rows = np.arange(o, H, s) if o < H else np.array([0])
    cols = np.arange(o, W, s) if o < W else np.array([0])
    z = depth[np.ix_(rows, cols)].astype(np.float32)
    z = np.clip(z, np.float32(zlim[0]), np.float32(zlim[1]))  # NaN stays NaN
    if mask is not None:
        z[~mask[np.ix_(rows, cols)]] = np.nan
    tex = cv2.blur(grey, (s, s), borderType=cv2.BORDER_REFLECT) if s > 1 else grey
    tex = np.rint(tex[np.ix_(rows, cols)] * 255.0).astype(np.uint8)
    x = (cols * pixel_size_um).astype(np.float32)
    y = (rows * pixel_size_um).astype(np.float32)
    fz = z[np.isfinite(z)]
    z0, z1 = (float(fz.min()), float(fz.max())) if fz.size else (float(zlim[0]), float(zlim[1]))
    lx, ly = max((W - 1) * pixel_size_um, pixel_size_um), max((H - 1) * pixel_size_um, pixel_size_um)
    relief = z1 - z0
    e = float(z_exaggeration) if z_exaggeration is not None else auto_z_exaggeration(max(lx, ly), relief)
    m = max(lx, ly)
    az = max(e * relief / m, 0.02)
    fig = {
        "data": [dict(
            type="surface", x=_typed(x), y=_typed(y), **_surface_z(z), surfacecolor=_typed(tex), cmin=0, cmax=255,
            colorscale=[[0.0, "rgb(0,0,0)"], [1.0, "rgb(255,255,255)"]], showscale=False,
            lighting=dict(ambient=0.8, diffuse=0.45, specular=0.05, roughness=0.9, fresnel=0.1),
            lightposition=dict(x=-5e4, y=-5e4, z=1e5),
            hovertemplate="x %{x:.1f} µm<br>y %{y:.1f} µm<br>z %{z:.3f} µm<extra></extra>",
            name="surface",
        )],
        "layout": dict(
            **_layout_template(), margin=dict(l=0, r=0, t=36, b=0),
            title=dict(text=f"vertical exaggeration ×{e:g}, stride {s} px "
                            f"({len(cols)} × {len(rows)} vertices)", x=0.02, font=dict(size=13)),
            scene=dict(
                xaxis=dict(title=dict(text="x (µm)")),
                yaxis=dict(title=dict(text="y (µm)"), autorange="reversed"),
                zaxis=dict(title=dict(text="z (µm)"), nticks=6),
                aspectmode="manual", aspectratio=dict(x=lx / m, y=ly / m, z=az),
                camera=dict(eye=dict(x=0.8, y=-0.95, z=0.68)),
            ),
        ),
    }
    info = dict(stride=s, exaggeration=e, n_x=len(cols), n_y=len(rows), relief=relief)
    return fig, info


def _layout_template() -> dict:
    """``{"template": plotly_white}`` for a page drawn by plotly.js; nothing for the built-in viewer."""
    return {"template": _template()} if _PLOTLY.get() else {}


Z_LEVELS = 65535
"""The built-in viewer's heights: 16-bit levels over the surface's range (65535 = no depth), half the
bytes of float32; the step is the relief / 65534 (0.6 nm for a 40 um relief)."""


def _surface_z(z: np.ndarray) -> dict:
    """The surface trace's heights: float32 (``z``) for plotly.js; for the built-in viewer 16-bit levels
    (``z``, uint16) with ``zscale = [offset, step]`` (height = offset + level * step, NaN at
    :data:`Z_LEVELS`)."""
    if _PLOTLY.get():
        return {"z": _typed(z)}
    fin = np.isfinite(z)
    lo, hi = (float(z[fin].min()), float(z[fin].max())) if fin.any() else (0.0, 0.0)
    step = (hi - lo) / (Z_LEVELS - 1) if hi > lo else 1.0
    q = np.full(z.shape, Z_LEVELS, np.uint16)
    q[fin] = np.clip(np.rint((z[fin] - lo) / step), 0, Z_LEVELS - 1).astype(np.uint16)
    return {"z": _typed(q), "zscale": [lo, step]}


def _line_layout(**axes) -> dict:
    return dict(**_layout_template(), margin=dict(l=60, r=16, t=20, b=46),
                legend=dict(orientation="h", y=1.08, x=0), **axes)


def _profile_figure(depth, mask, pixel_size_um):
    H, W = depth.shape
    r, c = H // 2, W // 2
    data = []
    for name, prof, inside, colour in (
        (f"row {r} (along x)", depth[r, :], None if mask is None else mask[r, :], "#1f77b4"),
        (f"column {c} (along y)", depth[:, c], None if mask is None else mask[:, c], "#ff7f0e"),
    ):
        pos = (np.arange(prof.size) * pixel_size_um).astype(np.float32)
        p = prof.astype(np.float32)
        if inside is not None and not inside.all():
            data.append(dict(type="scatter", x=_typed(pos), y=_typed(p), mode="lines", name=f"{name}, background",
                             line=dict(color=colour, width=1, dash="dot"), opacity=0.45))
            p = np.where(inside, p, np.float32(np.nan))
        data.append(dict(type="scatter", x=_typed(pos), y=_typed(p), mode="lines", name=name,
                         line=dict(color=colour, width=2), connectgaps=False))
    fig = {"data": data, "layout": _line_layout(xaxis=dict(title=dict(text="position along the line (µm)")),
                                                yaxis=dict(title=dict(text="depth z (µm)")))}
    return fig, (r, c)


def _response_figure(log_exposure):
    g2 = np.asarray(log_exposure, np.float64) / math.log(2.0)
    if g2.ndim == 1:
        g2 = g2[:, None]
    v = np.arange(g2.shape[0], dtype=np.int32)
    data = []
    for ch in range(g2.shape[1]):
        name = "grey" if g2.shape[1] == 1 else _CHANNEL_NAMES[ch]
        colour = "#222222" if g2.shape[1] == 1 else _CHANNEL_COLOURS[ch]
        data.append(dict(type="scatter", x=_typed(v), y=_typed(g2[:, ch].astype(np.float32)), mode="lines",
                         name=name, line=dict(color=colour, width=2)))
    return {"data": data,
            "layout": _line_layout(xaxis=dict(title=dict(text="pixel value z"), range=[0, g2.shape[0] - 1]),
                                   yaxis=dict(title=dict(text="log2 relative exposure g(z)/ln 2")))}


def _table(rows, head, cls="") -> str:
    th = "".join(f"<th>{h}</th>" for h in head)
    body = "".join("<tr>" + "".join(rows_i) + "</tr>" for rows_i in rows)
    return f'<table class="{cls}"><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>'


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------
def report_html(*, depth_um, all_in_focus, reliability=None, mask=None, z_um=None, params=None, timings=None,
                summary=None, response=None, bracket=None, exposures_s=None, title="hdrsff reconstruction",
                pixel_size_um=1.0, max_surface_points=250_000, z_exaggeration=None,
                max_bytes=MAX_BYTES, template: bool = False, viewer: str = "builtin") -> str:
    """The report page as a string (see :func:`write_report`, which writes it to a file).
    ``template``: see :func:`report_template`; ``viewer``: see :func:`write_report`."""
    if viewer not in VIEWERS:
        raise ValueError(f"viewer must be one of {', '.join(VIEWERS)}, not {viewer!r}")
    token = _PLOTLY.set(viewer == "plotly")
    try:
        return _report_html(depth_um=depth_um, all_in_focus=all_in_focus, reliability=reliability, mask=mask,
                            z_um=z_um, params=params, timings=timings, summary=summary, response=response,
                            bracket=bracket, exposures_s=exposures_s, title=title, pixel_size_um=pixel_size_um,
                            max_surface_points=max_surface_points, z_exaggeration=z_exaggeration,
                            max_bytes=max_bytes, template=template)
    finally:
        _PLOTLY.reset(token)


def _report_html(*, depth_um, all_in_focus, reliability, mask, z_um, params, timings, summary, response, bracket,
                 exposures_s, title, pixel_size_um, max_surface_points, z_exaggeration, max_bytes,
                 template: bool) -> str:
    depth = np.asarray(depth_um, np.float32)
    if depth.ndim != 2 or depth.size == 0:
        raise ValueError(f"depth_um must be a non-empty 2-D array, got shape {depth.shape}")
    H, W = depth.shape
    aif = np.asarray(all_in_focus)
    if aif.ndim == 3 and aif.shape[2] == 1:
        aif = aif[..., 0]
    if aif.shape[:2] != (H, W) or aif.ndim not in (2, 3) or (aif.ndim == 3 and aif.shape[2] not in (3, 4)):
        raise ValueError(f"all_in_focus must be (H, W) or (H, W, 3) with (H, W) = {(H, W)}, got {aif.shape}")
    aif = aif[..., :3] if aif.ndim == 3 else aif
    if np.issubdtype(aif.dtype, np.integer):
        aif = aif.astype(np.float32) / float(np.iinfo(aif.dtype).max)
    aif = np.asarray(aif, np.float32)
    rel = None if reliability is None else np.asarray(reliability, np.float32)
    if rel is not None and rel.shape != (H, W):
        raise ValueError(f"reliability must have shape {(H, W)}, got {rel.shape}")
    msk = None if mask is None else np.asarray(mask).astype(bool)
    if msk is not None and msk.shape != (H, W):
        raise ValueError(f"mask must have shape {(H, W)}, got {msk.shape}")
    if not (pixel_size_um > 0 and math.isfinite(pixel_size_um)):
        raise ValueError(f"pixel_size_um must be a positive number, got {pixel_size_um}")
    if z_exaggeration is not None and not z_exaggeration > 0:
        raise ValueError(f"z_exaggeration must be positive, got {z_exaggeration}")
    summary = dict(summary) if summary else {}
    if params is None and isinstance(summary.get("parameters"), dict):
        params = summary["parameters"]
    if timings is None and isinstance(summary.get("timings_s"), dict):
        timings = summary["timings_s"]
    params = dict(params or {})
    timings = dict(timings or {})
    if bracket is not None and exposures_s is not None and len(exposures_s) != len(bracket):
        raise ValueError(f"exposures_s has {len(exposures_s)} values for {len(bracket)} bracket images")

    # full-resolution statistics, computed once (the size loop below only re-renders)
    inside = msk if (msk is not None and msk.any()) else None
    fin = depth[np.isfinite(depth)]
    thr = params.get("threshold_db")
    if not isinstance(thr, (int, float, np.floating, np.integer)) or isinstance(thr, bool):
        thr = None
    res = summary.get("result") if isinstance(summary.get("result"), dict) else {}
    reliable_frac = None
    if isinstance(res.get("reliable_fraction"), (int, float)):
        reliable_frac = float(res["reliable_fraction"])
    elif rel is not None and thr is not None:
        reliable_frac = float(np.mean(rel >= thr))
    ctx = dict(
        grey=_grey(aif),
        inside=inside,
        depth_range=_robust_range(depth, inside),
        depth_minmax=(float(fin.min()), float(fin.max())) if fin.size else None,
        depth_all_finite=fin.size == depth.size,
        rel_range=None if rel is None else _robust_range(rel, None, (0.0, _ROBUST_PERCENTILES[1]), floor=0.0),
        threshold=None if thr is None else float(thr),
        reliable_frac=reliable_frac,
    )
    del fin
    max_side, n_surf = _MAX_IMAGE_SIDE, int(max_surface_points)
    late = _late_sections(timings, summary)
    while True:
        page = _encoded(_render, depth, aif, rel, msk, z_um, params, timings, summary, response, bracket,
                        exposures_s, title, float(pixel_size_um), n_surf, z_exaggeration, max_side, ctx)
        # a template reserves the late sections' share twice: finish_report's may be a little longer
        size = len(page.encode("utf-8")) + (2 if template else 1) * len(late.encode("utf-8"))
        if size <= max_bytes or (max_side <= 160 and n_surf <= 2000):
            return page if template else page.replace(_LATE, late, 1)
        max_side, n_surf = max(160, int(max_side * 0.7)), max(2000, int(n_surf * 0.7))


def report_template(**kw) -> str:
    """:func:`report_html` (same arguments) without its timings and summary sections: a page for
    :func:`finish_report` to complete once those are known.  ``write_outputs`` renders it while the
    other outputs are written, and times them into the finished page."""
    return report_html(**kw, template=True)


def finish_report(template: str, timings=None, summary=None) -> str:
    """The page of :func:`report_template` with its timings and summary.json sections."""
    summary = dict(summary) if summary else {}
    if timings is None and isinstance(summary.get("timings_s"), dict):
        timings = summary["timings_s"]
    head, sep, tail = template.rpartition(_LATE)  # near the end of the page: found from there
    if not sep:
        raise ValueError("not a report template: it has no place for the timings and summary")
    return head + _late_sections(dict(timings or {}), summary) + tail


def write_page(path, page: str) -> Path:
    """Write a report page atomically (:func:`hdrsff.io.atomic_path`); returns the path."""
    from .io import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        try:
            tmp.write_bytes(page.encode("utf-8"))
        except OSError as err:
            raise HdrsffError(f"{path}: cannot write the report ({err.strerror or err})") from None
    return path


@functools.lru_cache(maxsize=1)
def _viewer_js() -> str:
    """The built-in viewer (``report_viewer.js``, ~17 kB), safe to inline in a ``<script>`` element."""
    return (Path(__file__).with_name("report_viewer.js").read_text(encoding="utf-8")
            .replace("</script", "<\\/script"))


@functools.lru_cache(maxsize=1)
def _plotly_js() -> str:
    """plotly.js (~4.8 MB), safe to inline in a ``<script>`` element; read once per process.

    The file ``plotly.offline.get_plotlyjs()`` returns, read directly (importing plotly.offline
    costs ~50 ms); through plotly.offline if the package is laid out otherwise."""
    try:
        with open(os.path.join(_plotly_dir(), "package_data", "plotly.min.js"), encoding="utf-8") as f:
            js = f.read()
    except OSError:
        import plotly.offline

        js = plotly.offline.get_plotlyjs()
    return js.replace("</script", "<\\/script")


def _render(depth, aif, rel, msk, z_um, params, timings, summary, response, bracket, exposures_s,
            title, px, max_surface_points, z_exaggeration, max_side, ctx) -> str:
    from ._version import __version__

    H, W = depth.shape
    grey, inside, thr, reliable_frac = ctx["grey"], ctx["inside"], ctx["threshold"], ctx["reliable_frac"]
    vmin, vmax = ctx["depth_range"]
    minmax = ctx["depth_minmax"]

    # ---- pictures (values area-averaged down first, then colour-mapped) ---------------------
    shrink = max(H, W) > max_side
    depth_rgb = colorize(_shrink(depth, max_side), vmin, vmax, DEPTH_CMAP)
    r_row, c_col = H // 2, W // 2
    overlay = (
        f'<svg class="overlay" viewBox="0 0 {W} {H}" preserveAspectRatio="none">'
        f'<line x1="0" x2="{W}" y1="{r_row + 0.5}" y2="{r_row + 0.5}" stroke="#fff" stroke-width="1.5" '
        f'stroke-dasharray="6 4" vector-effect="non-scaling-stroke"/>'
        f'<line y1="0" y2="{H}" x1="{c_col + 0.5}" x2="{c_col + 0.5}" stroke="#fff" stroke-width="1.5" '
        f'stroke-dasharray="6 4" vector-effect="non-scaling-stroke"/></svg>'
    )
    note_shrunk = f" Shown shrunk to {depth_rgb.shape[1]} &times; {depth_rgb.shape[0]} px." if shrink else ""
    depth_cap = (
        f"Depth (&micro;m), {DEPTH_CMAP}; colour range {vmin:.4g} &hellip; {vmax:.4g} &micro;m = the "
        f"{_ROBUST_PERCENTILES[0]:g}&ndash;{_ROBUST_PERCENTILES[1]:g} percentiles of the "
        f"{'specimen' if inside is not None else 'finite'} depths"
        + (f"; true min / max {minmax[0]:.4g} / {minmax[1]:.4g} &micro;m" if minmax else "")
        + ("; grey = no depth" if not ctx["depth_all_finite"] else "")
        + f". Dashed: the profile lines (row {r_row}, column {c_col})." + note_shrunk
    )
    pics = [
        _picture(depth_rgb, "img-depth", depth_cap, overlay, _colorbar_svg(vmin, vmax, DEPTH_CMAP, "depth (µm)"),
                 alt="depth map"),
        _picture(_to_u8(_shrink(aif, max_side)), "img-aif",
                 "All-in-focus image" + (" (luminance)" if aif.ndim == 2 else " (RGB)") + "." + note_shrunk,
                 alt="all-in-focus image"),
    ]
    rel_pics = []
    if rel is not None:
        r0, r1 = ctx["rel_range"]
        rel_cap = (f"Reliability R (dB, Pertuz et al. 2013), {RELIABILITY_CMAP}; colour range 0 &hellip; "
                   f"{r1:.3g} dB (the {_ROBUST_PERCENTILES[1]:g} percentile)"
                   + (f"; threshold {thr:g} dB (cyan mark)" if thr is not None else "")
                   + (f"; {100 * reliable_frac:.1f} % of the pixels reliable" if reliable_frac is not None else "")
                   + "." + note_shrunk)
        rel_pics.append(_picture(colorize(_shrink(rel, max_side), r0, r1, RELIABILITY_CMAP), "img-reliability",
                                 rel_cap, cbar_svg=_colorbar_svg(r0, r1, RELIABILITY_CMAP, "reliability (dB)",
                                                                 thr, "threshold"),
                                 alt="reliability map"))
    if msk is not None:
        mimg = np.rint(40.0 + 195.0 * _shrink(msk.astype(np.float32), max_side)).astype(np.uint8)
        rel_pics.append(_picture(mimg, "img-mask",
                                 f"Specimen mask: light = specimen ({100 * float(msk.mean()):.1f} % of the "
                                 f"pixels), dark = background (left out of the 3-D surface and drawn dotted "
                                 f"in the profiles)." + note_shrunk, alt="specimen mask"))

    # ---- plots ------------------------------------------------------------------------------
    s = surface_stride(H, W, max_surface_points)
    sfig, sinfo = _surface_figure(depth, grey, msk, s, px, (vmin, vmax), z_exaggeration)
    pfig, _ = _profile_figure(depth, msk, px)
    vertices = "Every pixel" if s == 1 else f"Every {s}-th pixel"

    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(title)}</title>",
        f"<style>{_CSS}</style>",
        *(["<script>" + _plotly_js() + "</script>"] if _PLOTLY.get() else []),
        "</head><body><main>",
        f"<h1>{html.escape(title)}</h1>",
        f'<p class="sub">hdrsff report &middot; generated {_dt.datetime.now().isoformat(timespec="seconds")} '
        f"&middot; pixel size {px:g} &micro;m</p>",
        _header_facts(minmax, depth.shape, z_um, summary, msk, reliable_frac, __version__),
        '<section id="maps"><h2>Depth map and all-in-focus image</h2>',
        '<div class="grid2">' + "".join(pics) + "</div></section>",
    ]
    if rel_pics:
        parts += ['<section id="reliability"><h2>Reliability and specimen mask</h2>',
                  '<div class="grid2">' + "".join(rel_pics) + "</div></section>"]
    parts += [
        '<section id="surface"><h2>3-D surface</h2>',
        _plot_block("plot-surface", sfig, 640),
        '<p class="note">Drag to rotate, double-click to reset the view; x and y in true micrometres '
        f"(pixel size {px:g} &micro;m, image rows downward as in the 2-D maps); z = depth in &micro;m, "
        f"drawn ×{sinfo['exaggeration']:g} (vertical exaggeration{', automatic' if z_exaggeration is None else ''}; "
        f"the axis labels are true &micro;m). {vertices} is a vertex ({sinfo['n_x']} × {sinfo['n_y']}); "
        "z clipped to the depth map's colour range; texture = all-in-focus luminance"
        + ("; background pixels left out" if msk is not None else "") + ".</p></section>",
        '<section id="profiles"><h2>Height profiles</h2>',
        _plot_block("plot-profile", pfig, 380),
        f'<p class="note">Depth along the middle row ({r_row}) and the middle column ({c_col}), the dashed lines '
        "of the depth map; position in micrometres from the image's left / top edge.</p></section>",
    ]
    if response is not None or bracket is not None:
        parts.append('<section id="hdr"><h2>HDR input</h2>')
        if response is not None:
            g = getattr(response, "log_exposure", response)
            method = getattr(response, "method", None)
            parts.append(_plot_block("plot-response", _response_figure(g), 380))
            parts.append('<p class="note">Camera response' + (f" ({html.escape(str(method))})" if method else "")
                         + ": log2 of the relative exposure E&middot;t that gives each 8-bit value, per "
                         "channel (any global offset; g(128) = 0 by the calibration's convention).</p>")
        if bracket is not None:
            thumbs = []
            times = None if exposures_s is None else [float(t) for t in exposures_s]
            for i, img in enumerate(bracket):
                tb = _shrink(_to_u8(img), _THUMB_SIDE)
                if tb.ndim == 3:
                    tb = tb[..., :3] if tb.shape[2] >= 3 else tb[..., 0]
                lab = f"#{i}"
                if times is not None:
                    lab += f": {times[i]:.4g} s"
                    if min(times) > 0:
                        lab += f" (×{times[i] / min(times):.3g})"
                thumbs.append(f'<figure><img src="{_png_uri(tb)}" width="{tb.shape[1]}" height="{tb.shape[0]}" '
                              f'alt="bracket {i}"><figcaption>{html.escape(lab)}</figcaption></figure>')
            parts.append("<h3>Exposure bracket of one slice</h3>" '<div class="thumbs">' + "".join(thumbs)
                         + "</div>")
        parts.append("</section>")

    metro = summary.get("metrology") if isinstance(summary, dict) else None
    if isinstance(metro, dict):
        from .metrology import UNITS as units

        mrow = [[f"<td>{k}</td>", f'<td class="num">{float(metro[k]):.5g}</td>', f"<td>{u}</td>"]
                for k, u in units.items() if isinstance(metro.get(k), (int, float))]
        parts += ['<section id="metrology"><h2>Surface parameters</h2>', _table(mrow, ["parameter", "value", "unit"],
                                                                                 "metrology"),
                  f'<p class="note">ISO 25178-2, of the specimen pixels ({100 * float(metro.get("fraction_used", 0)):.1f} % '
                  f'of the frame), form removed: {html.escape(str(metro.get("form")))}; no S- or L-filter '
                  "(hdrsff measure depth.tiff applies them).</p>"]
        curve = metro.get("material_ratio_curve")
        if isinstance(curve, dict) and curve.get("mr_percent"):
            fig = {"data": [dict(type="scatter", x=_typed(np.asarray(curve["mr_percent"], np.float32)),
                                 y=_typed(np.asarray(curve["height_um"], np.float32)), mode="lines",
                                 name="material ratio curve", line=dict(color="#1f77b4", width=2))],
                   "layout": _line_layout(xaxis=dict(title=dict(text="material ratio (%)"), range=[0, 100]),
                                          yaxis=dict(title=dict(text="height about the mean (µm)")))}
            parts += [_plot_block("plot-material-ratio", fig, 320),
                      f'<p class="note">Material ratio (Abbott-Firestone) curve: the height at each share of the '
                      f'area from the top; Sk {float(metro.get("Sk", 0)):.4g} &micro;m between Smr1 '
                      f'{float(metro.get("Smr1", 0)):.3g} % and Smr2 {float(metro.get("Smr2", 0)):.3g} %.</p>']
        parts.append("</section>")
    prow = [[f"<td><code>{html.escape(k)}</code></td>", f"<td>{_value_html(v)}</td>"] for k, v in _flatten(params)]
    parts += ['<section id="parameters"><h2>Parameters</h2>',
              _table(prow, ["parameter", "value"], "params") if prow else '<p class="note">none given</p>',
              "</section>"]
    parts.append(_LATE)  # the timings and summary.json: report_html / finish_report put them in
    parts += ["</main>", f"<script>{_LOADER if _PLOTLY.get() else _viewer_js()}</script>", "</body></html>"]
    return "\n".join(parts)


_LATE = "\x00late\x00"


def _late_sections(timings, summary) -> str:
    """The timings and summary.json sections of the page (the last to be known: the outputs are
    timed while the rest of the page is rendered, :func:`report_template`)."""
    parts: list = []
    if timings:
        tvals = [(str(k), float(v)) for k, v in timings.items()]
        total = sum(v for _, v in tvals)
        tmax = max((v for _, v in tvals), default=0.0) or 1.0
        trow = [[f"<td>{html.escape(k)}</td>", f'<td class="num">{v:.3f}</td>',
                 f'<td class="num">{100 * v / total if total > 0 else 0:.1f} %</td>',
                 f'<td><span class="bar" style="width:{200 * v / tmax:.0f}px"></span></td>'] for k, v in tvals]
        trow.append(["<td><b>total</b></td>", f'<td class="num"><b>{total:.3f}</b></td>', "<td></td>", "<td></td>"])
        parts += ['<section id="timings"><h2>Timings</h2>',
                  _table(trow, ["stage", "seconds", "share", ""], "timings"), "</section>"]
    else:
        parts += ['<section id="timings"><h2>Timings</h2><p class="note">none given</p></section>']
    if summary:
        parts += ['<section id="summary"><h2>Summary</h2><details><summary>summary.json</summary><pre>',
                  html.escape(json.dumps(summary, indent=2, default=_json_default)), "</pre></details></section>"]
    return "\n".join(parts)


def write_report(path, *, depth_um, all_in_focus, reliability=None, mask=None, z_um=None, params=None, timings=None,
                 summary=None, response=None, bracket=None, exposures_s=None, title="hdrsff reconstruction",
                 pixel_size_um=1.0, max_surface_points=250_000, z_exaggeration=None, viewer: str = "builtin") -> Path:
    """Write the self-contained HTML report of a reconstruction; returns the path written.

    The file opens offline in any browser (no network access: the viewer and every picture are
    inlined) and stays below :data:`MAX_BYTES` (20 MB).  It is written atomically
    (:func:`hdrsff.io.atomic_path`): an existing report is replaced only once the new one is complete.
    The display choices (colour ranges, decimation, vertical exaggeration) are described in the
    module docstring and printed on the page.

    Parameters
    ----------
    path : str or Path
        Destination, e.g. ``out/report.html``; its folder is created if needed.
    depth_um : (H, W) float array
        Depth / height map in micrometres (NaN allowed: drawn grey, left out of the surface).
    all_in_focus : (H, W) or (H, W, 3) array
        The all-in-focus image, float in [0, 1] (values outside are clipped) or an integer image;
        RGB order for colour.
    reliability : (H, W) float array, optional
        Reliability of the depth in dB (Pertuz et al. 2013, :func:`hdrsff.focus.reliability.reliability`).
    mask : (H, W) bool array, optional
        Specimen (True) / background mask.
    z_um : (P,) array, optional
        Slice positions in micrometres (number of slices and z range in the header).
    params : dict, optional
        Every parameter of the run (nested dicts are shown with dotted keys); defaults to
        ``summary["parameters"]``.
    timings : dict, optional
        Seconds per stage; defaults to ``summary["timings_s"]``.
    summary : dict, optional
        The ``summary.json`` content (:meth:`hdrsff.pipeline.Reconstruction.summary`): its ``input``
        fills the header and the whole of it is shown as JSON.
    response : :class:`hdrsff.response.Response` or (256, C) array, optional
        The camera response (``.log_exposure``, natural log of relative exposure per 8-bit value).
    bracket : list of images, optional
        One slice's exposure bracket (uint8 grey or RGB); shown as thumbnails.
    exposures_s : sequence of float, optional
        Exposure time of each bracket image, seconds.
    title : str
        Page title.
    pixel_size_um : float
        Lateral size of a pixel in micrometres (x, y of the surface and the profiles).
    max_surface_points : int
        Largest number of vertices of the 3-D surface (the stride is :func:`surface_stride`).
    z_exaggeration : float, optional
        Vertical exaggeration of the 3-D view; ``None`` chooses it (:func:`auto_z_exaggeration`).
    viewer : {"builtin", "plotly"}
        What draws the plots (:data:`VIEWERS`): the built-in viewer (default; ``make demo``'s
        512 x 384 page is then 1.7 MB, a 1024 x 768 one 4.0 MB, most of it the pictures) or plotly.js
        inlined (~4.8 MB more, and float32 heights; plotly's hover read-outs, zoom boxes and image
        export).

    Raises
    ------
    ValueError
        Arrays of inconsistent shapes or invalid options.
    HdrsffError
        The file cannot be written.
    """
    page = report_html(depth_um=depth_um, all_in_focus=all_in_focus, reliability=reliability, mask=mask,
                       z_um=z_um, params=params, timings=timings, summary=summary, response=response,
                       bracket=bracket, exposures_s=exposures_s, title=title, pixel_size_um=pixel_size_um,
                       max_surface_points=max_surface_points, z_exaggeration=z_exaggeration, viewer=viewer)
    return write_page(path, page)
