"""Tests of the self-contained HTML report (hdrsff.report).

The page is checked as data: pictures and plots are decoded back from the HTML and compared with
the arrays they show (independent references: matplotlib's colour maps, numpy percentiles,
scipy's box filter); then, where Debian's ``chromium`` is installed, the page is opened headless,
offline (a dead proxy), and the DOM and a screenshot prove that plotly drew the 3-D surface.

Set ``HDRSFF_UPDATE_DOCS_IMG=1`` to also save the screenshot as ``docs/img/report_screenshot.png``.
"""
from __future__ import annotations

import base64
import json
import math
import os
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("plotly")

from hdrsff.errors import HdrsffError  # noqa: E402
from hdrsff.report import (  # noqa: E402
    DEPTH_CMAP,
    MAX_BYTES,
    auto_z_exaggeration,
    colorbar_ticks,
    colorize,
    report_html,
    surface_stride,
    write_report,
)

REPO = Path(__file__).resolve().parents[1]
DOCS_SCREENSHOT = REPO / "docs" / "img" / "report_screenshot.png"
H, W = 120, 160
PX = 2.0  # um per pixel


# --------------------------------------------------------------------------------------------
# a synthetic reconstruction: a textured dome (radius 50 px, 40 um high) on a plane
# --------------------------------------------------------------------------------------------
class _Resp:  # duck-typed hdrsff.response.Response
    method = "debevec"

    def __init__(self):
        v = np.arange(256, dtype=np.float64)
        base = np.log((v + 1.0) / 129.0)
        self.log_exposure = np.stack([base * k for k in (1.0, 1.1, 0.9)], axis=1)


@pytest.fixture(scope="module")
def scene():
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    r2 = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / 50.0**2
    depth = (np.where(r2 < 1, 40.0 * np.sqrt(np.clip(1 - r2, 0, 1)), 0.0) - 20.0).astype(np.float32)
    rng = np.random.default_rng(0)
    tex = np.clip(0.5 + 0.25 * np.sin(xx / 3) * np.cos(yy / 4) + 0.1 * rng.standard_normal((H, W)), 0, 1)
    aif = np.stack([tex, 0.9 * tex, 0.7 * tex], axis=-1).astype(np.float32)
    rel = (20.0 * np.exp(-r2) + rng.random((H, W))).astype(np.float32)
    mask = r2 < 1.1
    bracket = [(np.clip(tex * k, 0, 1) * 255).astype(np.uint8) for k in (0.5, 1.0, 2.0)]
    return dict(
        depth_um=depth, all_in_focus=aif, reliability=rel, mask=mask, z_um=np.linspace(-25.0, 25.0, 26),
        params={"focus": "SML", "window": 9, "method": "pixel", "threshold_db": 6.0, "median": 0,
                "merge": {"weight": "hat", "exposures_s": [0.01, 0.02, 0.04]}},
        timings={"load": 0.125, "merge": 0.75, "focus": 1.5, "depth": 0.5, "fusion": 0.25},
        summary={"input": {"source": "stack/manifest.csv", "n_slices": 26, "n_frames": 78, "is_hdr": True,
                           "channels": 3, "bit_depth": 8}},
        response=_Resp(), bracket=bracket, exposures_s=[0.01, 0.02, 0.04], pixel_size_um=PX,
        title="synthetic dome (tests/test_report.py)",
    )


@pytest.fixture(scope="module")
def page(scene):
    return report_html(**scene)


class _Doc(HTMLParser):
    """Elements of a page: every start tag with its attributes, its ancestors' ids and classes, and text."""

    VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}

    def __init__(self, text):
        super().__init__(convert_charrefs=True)
        self.stack, self.elements, self.visible_text = [], [], []
        self.feed(text)

    def _ancestry(self):
        return [(t, a.get("id"), a.get("class", "")) for t, a in self.stack]

    def handle_starttag(self, tag, attrs):
        a = {k: (v or "") for k, v in attrs}
        self.elements.append((tag, a, self._ancestry()))
        if tag not in self.VOID:
            self.stack.append((tag, a))

    def handle_startendtag(self, tag, attrs):
        self.elements.append((tag, {k: (v or "") for k, v in attrs}, self._ancestry()))

    def handle_endtag(self, tag):
        for i in range(len(self.stack) - 1, -1, -1):
            if self.stack[i][0] == tag:
                del self.stack[i:]
                break

    def handle_data(self, data):
        if not any(t in ("script", "style") for t, _ in self.stack):
            self.visible_text.append(data)

    def by_id(self, ident):
        return next(a for t, a, _ in self.elements if a.get("id") == ident)

    def inside(self, ident):
        """(tag, attrs) of every element below the element with id ``ident``."""
        return [(t, a) for t, a, anc in self.elements if any(i == ident for _, i, _ in anc)]


def _figure(page_text, pid):
    m = re.search(rf'<script type="application/json" data-plot="{pid}">(.*?)</script>', page_text, re.S)
    assert m, f"no figure {pid}"
    return json.loads(m.group(1))  # "<\/" is a valid JSON escape


def _arr(obj):
    """A plotly array: plain list or typed array {dtype, bdata, shape}."""
    if isinstance(obj, dict) and "bdata" in obj:
        a = np.frombuffer(base64.b64decode(obj["bdata"]), dtype=np.dtype(obj["dtype"]))
        if "shape" in obj:
            a = a.reshape([int(s) for s in str(obj["shape"]).split(",")])
        return a
    return np.asarray(obj, dtype=np.float64)


def _heights(trace):
    """The surface trace's heights (um): float32, or the built-in viewer's 16-bit levels decoded
    (``offset + level * step``, NaN at 65535); also the step (0 for float32)."""
    z = _arr(trace["z"])
    if "zscale" not in trace:
        return z, 0.0
    off, step = trace["zscale"]
    assert z.dtype == np.uint16
    return np.where(z == 65535, np.nan, off + z.astype(np.float64) * step), float(step)


def _data_uri_image(src):
    assert src.startswith("data:image/png;base64,")
    img = cv2.imdecode(np.frombuffer(base64.b64decode(src.split(",", 1)[1]), np.uint8), cv2.IMREAD_UNCHANGED)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img


# --------------------------------------------------------------------------------------------
# helpers against independent references / hand calculations
# --------------------------------------------------------------------------------------------
def test_colorize_equals_matplotlib():
    import matplotlib
    from matplotlib.colors import Normalize

    rng = np.random.default_rng(3)
    v = rng.uniform(-5, 15, (40, 50)).astype(np.float32)  # beyond both ends of the range
    v[0, :5] = [np.nan, np.inf, -np.inf, 0.0, 10.0]
    out = colorize(v, 0.0, 10.0, "viridis")
    ref = matplotlib.colormaps["viridis"](Normalize(0.0, 10.0)(v.astype(np.float64)), bytes=True)[..., :3]
    fin = np.isfinite(v)
    assert np.array_equal(out[fin], ref[fin])
    assert (out[~fin] == 128).all()
    with pytest.raises(ValueError):
        colorize(v, 1.0, 1.0)


@pytest.mark.parametrize("h,w,n", [(120, 160, 250_000), (120, 160, 3000), (3000, 4000, 250_000),
                                   (1, 5000, 100), (997, 1013, 12345)])
def test_surface_stride_is_the_smallest_that_fits(h, w, n):
    s = surface_stride(h, w, n)
    assert math.ceil(h / s) * math.ceil(w / s) <= n
    assert s == 1 or math.ceil(h / (s - 1)) * math.ceil(w / (s - 1)) > n


def test_auto_z_exaggeration_hand_values():
    assert auto_z_exaggeration(1000.0, 300.0) == 1.0  # relief > 1/5 of the field: true proportions
    assert auto_z_exaggeration(1000.0, 10.0) == 20.0  # 0.2*1000/10 = 20 exactly
    assert auto_z_exaggeration(1000.0, 7.0) == 20.0  # 28.6: nearer 20 than 50 in log
    assert auto_z_exaggeration(1000.0, 3.0) == 50.0  # 66.7 -> 50 (log distance 0.29 vs 0.41 to 100)
    assert auto_z_exaggeration(1000.0, 0.0) == 1.0


def test_colorbar_ticks_labels_are_exact():
    t, lab = colorbar_ticks(-20.0, 19.9)
    assert t.min() >= -20.0 and t.max() <= 19.9 and len(t) >= 3
    assert np.allclose([float(x) for x in lab], t)
    t, lab = colorbar_ticks(0.0, 0.73)
    assert all(abs(float(x) - v) < 1e-9 for x, v in zip(lab, t)) and len(set(lab)) == len(lab)


# --------------------------------------------------------------------------------------------
# the page as data
# --------------------------------------------------------------------------------------------
def test_page_is_self_contained_and_lists_every_parameter(page, scene):
    assert len(page.encode("utf-8")) < 20_000_000
    doc = _Doc(page)
    for tag, a, _ in doc.elements:
        assert not (tag == "script" and "src" in a), "external script"
        assert tag not in ("link", "iframe", "object", "embed"), f"<{tag}> may load a resource"
        for key in ("src", "href", "xlink:href", "srcset", "poster", "data"):
            if key in a and tag != "object":
                assert a[key].startswith(("data:", "#")), f"<{tag} {key}={a[key][:60]!r}> is not inline"
    styles = re.findall(r"<style>(.*?)</style>", page, re.S)
    assert styles and not any(re.search(r"url\(|@import", s) for s in styles)
    # every parameter (nested ones dotted) in the parameter table
    table = re.search(r'<table class="params">(.*?)</table>', page, re.S).group(1)
    rows = dict(re.findall(r"<tr><td><code>(.*?)</code></td><td>(.*?)</td></tr>", table))
    expected = {"focus", "window", "method", "threshold_db", "median", "merge.weight", "merge.exposures_s"}
    assert set(rows) == expected
    assert rows["focus"] == "SML" and rows["window"] == "9" and rows["threshold_db"] == "6"
    assert json.loads(rows["merge.exposures_s"]) == [0.01, 0.02, 0.04]
    # timings: one row per stage, in seconds, and the total
    table = re.search(r'<table class="timings">(.*?)</table>', page, re.S).group(1)
    trows = re.findall(r"<tr><td>(?:<b>)?(.*?)(?:</b>)?</td><td class=\"num\">(?:<b>)?([0-9.]+)", table)
    got = {k: float(v) for k, v in trows}
    for k, v in scene["timings"].items():
        assert got[k] == pytest.approx(v, abs=5e-4)
    assert got["total"] == pytest.approx(sum(scene["timings"].values()), abs=5e-4)
    # the header names the slices and the input
    text = " ".join(doc.visible_text)
    assert "stack/manifest.csv" in text and "-25 … 25 (step 2)" in text
    # the bracket thumbnails, labelled with their exposures
    thumbs = [a for t, a, anc in doc.elements if t == "img" and a.get("alt", "").startswith("bracket")]
    assert len(thumbs) == 3 and "0.04 s (×4)" in text
    assert _data_uri_image(thumbs[0]["src"]).shape == (H, W)


def test_depth_picture_and_colour_bar_encode_the_depth(page, scene):
    import matplotlib

    doc = _Doc(page)
    rgb = _data_uri_image(doc.by_id("img-depth")["src"])
    assert rgb.shape == (H, W, 3)
    cbar = next(a for t, a, _ in doc.elements if t == "svg" and a.get("data-cmap") == DEPTH_CMAP)
    vmin, vmax = float(cbar["data-vmin"]), float(cbar["data-vmax"])
    depth, mask = scene["depth_um"], scene["mask"]
    lo, hi = np.percentile(depth[mask], [0.5, 99.5])  # the documented colour range
    assert (vmin, vmax) == pytest.approx((lo, hi), rel=1e-5, abs=1e-5)
    # invert the colour map: every pixel's colour is a LUT entry i (8-bit viridis repeats two colours:
    # then i is one of two neighbours), and the (range-clipped) depth lies in that entry's interval
    # [vmin + i*step, vmin + (i+1)*step] of the colour bar
    lut = matplotlib.colormaps[DEPTH_CMAP](np.arange(256), bytes=True)[:, :3].astype(np.int32)
    key = lambda c: (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]  # noqa: E731
    first, last = {}, {}
    for i, k in enumerate(key(lut).tolist()):
        first.setdefault(k, i)
        last[k] = i
    assert len(first) >= 250 and all(last[k] - first[k] <= 1 for k in first)
    k = key(rgb.astype(np.int32))
    i0, i1 = np.vectorize(first.__getitem__)(k), np.vectorize(last.__getitem__)(k)
    step = (vmax - vmin) / 256
    d = np.clip(depth, vmin, vmax)
    assert (d >= vmin + i0 * step - 1e-4).all() and (d <= vmin + (i1 + 1) * step + 1e-4).all()
    # colour-bar ticks: labels are their values, placed linearly across the gradient
    svg = re.search(r'<svg class="cbar"[^>]*data-cmap="viridis">(.*?)</svg>', page, re.S).group(1)
    rect = re.search(r'<rect x="([0-9.]+)" y="[0-9.]+" width="([0-9.]+)"', svg)
    x0, width = float(rect.group(1)), float(rect.group(2))
    ticks = re.findall(r'<text class="tick" x="([0-9.]+)" y="[0-9.]+" data-value="([-0-9.e]+)"[^>]*>([^<]+)<', svg)
    assert len(ticks) >= 3
    for x, val, lab in ticks:
        assert float(lab) == pytest.approx(float(val), abs=1e-9)
        assert vmin <= float(val) <= vmax
        assert float(x) == pytest.approx(x0 + (float(val) - vmin) / (vmax - vmin) * width, abs=0.01)


def test_surface_is_decimated_depth_in_true_micrometres(scene):
    from scipy.ndimage import uniform_filter

    text = report_html(**{**scene, "max_surface_points": 3000})
    fig = _figure(text, "plot-surface")
    (tr,) = fig["data"]
    assert tr["type"] == "surface"
    s = surface_stride(H, W, 3000)
    assert s == 3  # hand: stride 2 gives 60*80 = 4800 > 3000, stride 3 gives 40*54 = 2160
    rows, cols = np.arange(s // 2, H, s), np.arange(s // 2, W, s)
    z, step = _heights(tr)
    assert z.shape == (rows.size, cols.size) and z.size <= 3000
    depth, mask = scene["depth_um"], scene["mask"]
    lo, hi = np.percentile(depth[mask], [0.5, 99.5])
    want = np.clip(depth[np.ix_(rows, cols)], lo, hi)
    inside = mask[np.ix_(rows, cols)]
    assert np.isnan(z[~inside]).all()
    # 16-bit levels over the relief: within half a level (+ float32 rounding) of the depth
    assert 0 < step <= (want[inside].max() - want[inside].min()) / 65534 * (1 + 1e-9)
    assert np.abs(z[inside] - want[inside]).max() <= 0.5 * step + 1e-4
    zp = _arr(_figure(report_html(**{**scene, "max_surface_points": 3000}, viewer="plotly"),
                      "plot-surface")["data"][0]["z"])  # plotly.js gets float32 heights
    assert zp.dtype == np.float32 and np.allclose(zp[inside], want[inside], atol=1e-4)
    assert np.allclose(_arr(tr["x"]), cols * PX) and np.allclose(_arr(tr["y"]), rows * PX)
    # texture: the all-in-focus luminance box-averaged over the s x s block of each vertex
    aif = scene["all_in_focus"]
    grey = aif @ np.array([0.2989, 0.5870, 0.1140], np.float32)
    tex = uniform_filter(grey.astype(np.float64), size=s, mode="reflect")[np.ix_(rows, cols)] * 255
    assert np.abs(_arr(tr["surfacecolor"]).astype(np.float64) - tex).max() <= 1.0
    # aspect: x, y in true micrometres; z exaggerated by the documented rule (hand: relief 39.9 um on
    # a 318 um field -> 0.2*318/39.9 = 1.59 -> x2)
    scene3d = fig["layout"]["scene"]
    ar = scene3d["aspectratio"]
    lx, ly = (W - 1) * PX, (H - 1) * PX
    relief = float(np.nanmax(z) - np.nanmin(z))
    e = auto_z_exaggeration(lx, relief)
    assert e == 2.0
    assert ar["x"] == pytest.approx(1.0) and ar["y"] == pytest.approx(ly / lx)
    assert ar["z"] == pytest.approx(e * relief / lx, rel=1e-4)
    assert scene3d["yaxis"]["autorange"] == "reversed"  # rows run downward, as in the 2-D maps
    assert "×2" in fig["layout"]["title"]["text"]
    # an explicit exaggeration is used as given
    fig5 = _figure(report_html(**{**scene, "max_surface_points": 3000, "z_exaggeration": 5.0}), "plot-surface")
    assert fig5["layout"]["scene"]["aspectratio"]["z"] == pytest.approx(5.0 * relief / lx, rel=1e-4)


def test_profiles_and_response_curve(page, scene):
    fig = _figure(page, "plot-profile")
    traces = {t["name"]: t for t in fig["data"]}
    depth, mask = scene["depth_um"], scene["mask"]
    row = traces[f"row {H // 2} (along x)"]
    y = _arr(row["y"])
    assert np.allclose(_arr(row["x"]), np.arange(W) * PX)
    assert np.isnan(y[~mask[H // 2]]).all() and np.allclose(y[mask[H // 2]], depth[H // 2][mask[H // 2]])
    col = traces[f"column {W // 2} (along y)"]
    yc = _arr(col["y"])
    assert np.allclose(_arr(col["x"]), np.arange(H) * PX)
    assert np.allclose(yc[mask[:, W // 2]], depth[:, W // 2][mask[:, W // 2]])
    bg = traces[f"row {H // 2} (along x), background"]  # the full line, dotted
    assert np.allclose(_arr(bg["y"]), depth[H // 2])
    resp = _figure(page, "plot-response")
    g2 = scene["response"].log_exposure / np.log(2.0)
    assert [t["name"] for t in resp["data"]] == ["R", "G", "B"]
    for c, t in enumerate(resp["data"]):
        assert np.allclose(_arr(t["x"]), np.arange(256))
        assert np.allclose(_arr(t["y"]), g2[:, c], atol=1e-5)


def test_grey_input_without_optional_parts(scene):
    text = report_html(depth_um=scene["depth_um"], all_in_focus=scene["all_in_focus"][..., 0],
                       title="a <b>bold</b> & odd title")
    doc = _Doc(text)
    assert "<title>a &lt;b&gt;bold&lt;/b&gt; &amp; odd title</title>" in text
    assert not any(t == "b" for t, _, _ in doc.elements)
    ids = {a.get("id") for _, a, _ in doc.elements}
    assert {"img-depth", "img-aif", "plot-surface", "plot-profile"} <= ids
    assert not ({"img-reliability", "img-mask", "plot-response"} & ids)
    aif = _data_uri_image(doc.by_id("img-aif")["src"])
    assert aif.shape == (H, W)
    want = np.rint(np.clip(scene["all_in_focus"][..., 0], 0, 1) * 255)
    assert np.abs(aif.astype(np.float64) - want).max() <= 0.5
    z, _ = _heights(_figure(text, "plot-surface")["data"][0])
    assert z.shape == (H, W) and np.isfinite(z).all()  # no mask: nothing left out, stride 1


def test_page_size_is_bounded():
    """Incompressible maps (noise): the page shrinks its pictures and surface until it fits."""
    rng = np.random.default_rng(7)
    h, w = 700, 900
    kw = dict(depth_um=rng.random((h, w), dtype=np.float32) * 50, all_in_focus=rng.random((h, w, 3), dtype=np.float32),
              reliability=rng.random((h, w), dtype=np.float32) * 20, mask=rng.random((h, w)) < 0.5)
    limit = 8_000_000
    text = report_html(**kw, max_bytes=limit)
    assert len(text.encode("utf-8")) <= limit
    img = _data_uri_image(_Doc(text).by_id("img-depth")["src"])
    assert max(img.shape[:2]) < w  # shrunk, aspect kept
    assert img.shape[1] / img.shape[0] == pytest.approx(w / h, rel=0.01)
    assert MAX_BYTES == 20_000_000


def test_write_is_atomic(tmp_path, scene):
    out = tmp_path / "out" / "report.html"
    assert write_report(out, **scene) == out
    before = out.read_bytes()
    assert before.startswith(b"<!DOCTYPE html>")
    with pytest.raises(ValueError, match="mask"):
        write_report(out, **{**scene, "mask": np.ones((3, 3), bool)})
    assert out.read_bytes() == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["report.html"]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(HdrsffError):
        write_report(blocker / "report.html", **scene)


# --------------------------------------------------------------------------------------------
# headless Chromium: the page renders offline and the 3-D plot is drawn
# --------------------------------------------------------------------------------------------
def _chromium():
    for name in ("/usr/bin/chromium", "chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.mark.parametrize("viewer", ["builtin", "plotly"])
def test_report_renders_in_headless_chromium(tmp_path, scene, viewer):
    exe = _chromium()
    if exe is None:
        pytest.skip("Chromium not found (Debian: apt-get install -y chromium; .ci/run installs it): "
                    "the rendering test of report.html is skipped")
    report = write_report(tmp_path / "report.html", **scene, viewer=viewer)
    shot = tmp_path / "screenshot.png"
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--disable-extensions", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
           "--proxy-server=127.0.0.1:9", "--proxy-bypass-list=<-loopback>",  # offline: any fetch fails
           f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1280,2400", "--hide-scrollbars",
           "--virtual-time-budget=10000", f"--screenshot={shot}", "--dump-dom", report.resolve().as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=90, env={**os.environ, "LANG": "C.UTF-8"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = _Doc(proc.stdout)
    for pid in ("plot-surface", "plot-profile", "plot-response"):
        a = doc.by_id(pid)
        assert a.get("data-rendered") == "1", f"{pid} not drawn: {a.get('data-error', '')}"
    below = doc.inside("plot-surface")
    classes = " ".join(a.get("class", "") for _, a in below)
    if viewer == "plotly":
        assert "gl-container" in classes and "main-svg" in classes
        assert "WebGL is not supported" not in " ".join(doc.visible_text)
        line_class = "js-line"
    else:
        assert "hv-gl" in classes
        line_class = "hv-line"
    assert any(t == "canvas" for t, _ in below), "no WebGL canvas in the 3-D plot"
    assert any(t == "path" and line_class in a.get("class", "") for t, a in doc.inside("plot-profile"))
    if viewer == "builtin":  # the masked row profile: one pen-down per run of specimen pixels (gaps not joined)
        paths = [a["d"] for t, a in doc.inside("plot-profile") if t == "path" and line_class in a.get("class", "")]
        row = scene["mask"][H // 2]
        runs = int(row[0]) + int(np.count_nonzero(row[1:] & ~row[:-1]))
        assert paths[1].count("M") == runs and paths[1].count("L") == int(row.sum()) - runs
        assert paths[0].count("M") == 1  # the dotted background line is whole

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2400, 1280)
    x, y, w, h = (int(v) for v in doc.by_id("plot-surface")["data-bbox"].split(","))
    assert y + h <= img.shape[0], "the 3-D plot is below the screenshot"
    g = cv2.cvtColor(img[y:y + h, x:x + w], cv2.COLOR_BGR2GRAY).astype(np.float32)
    centre = g[int(0.3 * h):int(0.7 * h), int(0.3 * w):int(0.7 * w)]
    # the textured surface fills the centre of the scene (an empty or failed scene is white there)
    assert (centre < 160).mean() > 0.2 and centre.std() > 25, ((centre < 160).mean(), centre.std())
    # the depth map (first picture) is on the page too
    assert img[:y].std() > 20

    small = cv2.resize(img, (img.shape[1] * 3 // 5, img.shape[0] * 3 // 5), interpolation=cv2.INTER_AREA)
    ok, png = cv2.imencode(".png", small, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    assert ok and len(png) < 1_000_000
    (tmp_path / "report_screenshot.png").write_bytes(png.tobytes())
    if os.environ.get("HDRSFF_UPDATE_DOCS_IMG") == "1" and viewer == "builtin":
        DOCS_SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
        DOCS_SCREENSHOT.write_bytes(png.tobytes())


def test_template_finished_later_equals_the_page(scene):
    """write_outputs renders the page while the files are written and puts the timings and
    summary.json in afterwards (report_template + finish_report): the same page as report_html
    given those timings and that summary at once."""
    from hdrsff.report import finish_report, report_template

    early = dict(scene, timings={"load": 0.1}, summary={"input": scene["summary"]["input"]})
    late_timings = dict(scene["timings"], write=0.3, mesh=0.2)
    late_summary = dict(scene["summary"], timings_s=late_timings, outputs={"depth": "depth.tiff"})
    template = report_template(**early)
    assert "\x00" not in finish_report(template, late_timings, late_summary)
    got = finish_report(template, late_timings, late_summary)
    want = report_html(**dict(scene, timings=late_timings, summary=late_summary))
    stamp = re.compile(r"generated [0-9T:-]+")
    assert stamp.sub("", got) == stamp.sub("", want)
    assert "&quot;mesh&quot;: 0.2" in got and "<td>write</td>" in got
