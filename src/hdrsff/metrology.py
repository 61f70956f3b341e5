"""Surface metrology on a height map: form removal, the areal Gaussian filter, ISO 25178-2 parameters.

Pure functions on a height map ``z`` (micrometres, (H, W)), its pixel size (micrometres) and an
optional mask of the pixels that count (the specimen, the reliable pixels):

* :func:`remove_form` -- the F-operator: subtract the least-squares plane, a polynomial of total
  degree ``n`` in x and y, or a sphere, fitted to the masked pixels;
* :func:`gaussian_filter` -- the areal Gaussian filter of ISO 16610-61, weighting function
  ``s(x, y) = 1 / (alpha^2 lc^2) exp(-pi (x^2 + y^2) / (alpha lc)^2)``, ``alpha = sqrt(ln 2 / pi)``,
  so that a sinusoid of wavelength ``lc`` (the nesting index) keeps 50 % of its amplitude; as a
  Gaussian ``sigma = lc sqrt(ln 2) / (pi sqrt 2)``.  Edges and masked pixels are handled by
  normalised convolution (the weights renormalised over the valid pixels, an end-effect correction
  of ISO 16610-28) or by reflection; :func:`s_filter` keeps the low-pass (removes the small scales),
  :func:`l_filter` the high-pass (removes the long wavelengths);
* :func:`height_parameters` -- ISO 25178-2 Sa, Sq, Sp, Sv, Sz, Ssk, Sku of the scale-limited surface
  (its mean over the evaluation area removed);
* :func:`hybrid_parameters` -- Sdq (root mean square gradient: forward differences, each direction
  averaged over its own differences) and Sdr (developed interfacial area ratio, %: every cell split
  into two triangles along each diagonal and the two areas averaged, ISO 25178-2:2021 Annex D,
  eq. D.15);
* :func:`measure` -- the height, hybrid and functional parameters after the form removal and the
  filters, with the fraction of the pixels used;
* :func:`profile` -- the heights along a line, and :func:`step_height` -- the height of the step
  that a line crosses, ISO 5436-1 type A style: the two levels on either side of the edge (the
  transition zone left out) fitted by one least-squares line with a step, ``z = a + b t + h [t >
  t_edge]`` (a shared slope: tilt does not bias ``h``), with the standard uncertainty of ``h`` from
  the fit's residual scatter; :func:`step_height_areal` does the same between two masked regions
  with a shared plane;
* :func:`material_ratio_curve` (the Abbott-Firestone curve: the height at each material ratio, from
  the top), :func:`material_ratio` ``Smr(c)`` and :func:`functional_parameters` Sk, Spk, Svk, Smr1,
  Smr2 (ISO 25178-2 Annex B.1 / ISO 13565-2: the 40 % window of the curve whose secant is the
  least steep, the least-squares line over that window as the equivalent straight line, the
  reduced peak and dale heights as the heights of triangles of the peak and dale areas);
* :func:`autocorrelation` (the unbiased linear estimate: each lag divided by its number of
  overlapping pixels) and :func:`spatial_parameters` Sal and Str (ISO 25178-2: the distance of the
  fastest decay of the autocorrelation to ``s`` = :data:`ACF_THRESHOLD` of its peak, and that over the
  slowest; the decay length along every direction from the centre to the edge of the region around
  the centre where it stays above ``s``, the crossing interpolated along the ray);
* :func:`profile_parameters` -- ISO 21920-2 / ISO 4287 Ra, Rq, Rp, Rv, Rz, Rsk, Rku of a profile: its
  least-squares line removed, then (with ``cutoff_um``) its waviness by the profile Gaussian filter
  (the same weighting function in one dimension, normalised at the ends; half a cut-off left out at
  each end where the profile is longer than two), Rz the mean of the
  peak-to-valley heights of the :data:`SAMPLING_LENGTHS` sampling lengths of ``cutoff_um`` (as many
  whole ones as the profile holds, at least one).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["FORMS", "remove_form", "gaussian_sigma_px", "gaussian_filter", "s_filter", "l_filter",
           "height_parameters", "hybrid_parameters", "measure", "profile", "step_height", "step_height_areal",
           "STEP_MARGIN", "profile_parameters", "SAMPLING_LENGTHS", "material_ratio_curve", "material_ratio",
           "functional_parameters", "EQUIVALENT_LINE_WIDTH", "UNITS", "SPATIAL_UNITS", "autocorrelation", "spatial_parameters", "ACF_THRESHOLD"]

FORMS = ("none", "plane", "poly2", "poly3", "sphere", "cylinder")
_ALPHA = math.sqrt(math.log(2.0) / math.pi)


def _valid(z: np.ndarray, mask) -> np.ndarray:
    m = np.isfinite(z)
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != z.shape:
            raise ValueError(f"mask {mask.shape} must have the height map's shape {z.shape}")
        m &= mask
    return m


def _coords(shape, pixel_um: float):
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    # centred and scaled to ~[-1, 1]: a well-conditioned polynomial basis
    cx, cy, s = (w - 1) / 2.0, (h - 1) / 2.0, max(h, w) / 2.0
    return (xx - cx) / s, (yy - cy) / s, s * pixel_um


def remove_form(z, pixel_um: float = 1.0, form: str = "plane", mask=None) -> tuple[np.ndarray, np.ndarray]:
    """``(residual, form_surface)``: ``z`` less its form fitted by least squares to the valid pixels.

    ``form``: ``"none"``, ``"plane"``, ``"poly2"`` / ``"poly3"`` (all monomials ``x^i y^j``,
    ``i + j <= n``), ``"sphere"`` (the algebraic sphere ``x^2 + y^2 + z^2 + a x + b y + c z + d = 0``
    in micrometres, evaluated on the side of its centre that the data lie on) or ``"cylinder"`` (the
    algebraic circle ``u^2 + z^2 + a u + c z + d = 0`` across an axis along x or along y, ``u`` the
    other coordinate, whichever fits the better; a machined shaft or a bend under the objective).  Invalid pixels (NaN,
    outside ``mask``) get the form too and stay NaN in the residual.
    """
    z = np.asarray(z, np.float64)
    if z.ndim != 2:
        raise ValueError(f"the height map must be 2-D, got shape {z.shape}")
    if form not in FORMS:
        raise ValueError(f"form must be one of {', '.join(FORMS)}, not {form!r}")
    m = _valid(z, mask)
    if form == "none" or not m.any():
        return z.copy(), np.zeros_like(z)
    x, y, scale = _coords(z.shape, float(pixel_um))
    if form == "cylinder":
        best = None
        for u in (y * scale, x * scale):  # axis along x (the circle in y, z), then along y
            A = np.stack([u[m], z[m], np.ones(m.sum())], axis=1)
            (a, c, d), *_ = np.linalg.lstsq(A, -(u[m] ** 2 + z[m] ** 2), rcond=None)
            u0, z0 = -a / 2, -c / 2
            r2 = u0 * u0 + z0 * z0 - d
            side = 1.0 if np.median(z[m]) >= z0 else -1.0
            f = z0 + side * np.sqrt(np.maximum(r2 - (u - u0) ** 2, 0.0))
            err = float(np.mean((z[m] - f[m]) ** 2))
            if best is None or err < best[0]:
                best = (err, f)
        fit = best[1]
    elif form == "sphere":
        X, Y = x * scale, y * scale  # micrometres
        A = np.stack([X[m], Y[m], z[m], np.ones(m.sum())], axis=1)
        rhs = -(X[m] ** 2 + Y[m] ** 2 + z[m] ** 2)
        (a, b, c, d), *_ = np.linalg.lstsq(A, rhs, rcond=None)
        x0, y0, z0 = -a / 2, -b / 2, -c / 2
        r2 = x0 * x0 + y0 * y0 + z0 * z0 - d
        side = 1.0 if np.median(z[m]) >= z0 else -1.0
        under = np.maximum(r2 - (X - x0) ** 2 - (Y - y0) ** 2, 0.0)
        fit = z0 + side * np.sqrt(under)
    else:
        deg = {"plane": 1, "poly2": 2, "poly3": 3}[form]
        terms = [(i, j) for n in range(deg + 1) for i in range(n + 1) for j in [n - i]]
        A = np.stack([x[m] ** i * y[m] ** j for i, j in terms], axis=1)
        coef, *_ = np.linalg.lstsq(A, z[m], rcond=None)
        fit = sum(c * x ** i * y ** j for c, (i, j) in zip(coef, terms))
    res = z - fit
    res[~m] = np.nan
    return res, fit


def gaussian_sigma_px(cutoff_um: float, pixel_um: float) -> float:
    """The Gaussian sigma (pixels) of the ISO 16610-61 filter of nesting index ``cutoff_um``."""
    return float(cutoff_um) / float(pixel_um) * _ALPHA / math.sqrt(2.0 * math.pi)


def gaussian_filter(z, cutoff_um: float, pixel_um: float = 1.0, mask=None, *, edge: str = "normalised") -> np.ndarray:
    """The mean line (surface) of the areal Gaussian filter (module docstring); NaN stays NaN.

    ``edge="normalised"``: normalised convolution over the valid pixels (no data is invented
    beyond the edge or in holes); ``"reflect"``: the surface mirrored at the frame's edges (holes
    must then be absent)."""
    z = np.asarray(z, np.float64)
    if not cutoff_um > 0:
        raise ValueError(f"the nesting index must be positive micrometres, got {cutoff_um}")
    sigma = gaussian_sigma_px(cutoff_um, pixel_um)
    m = _valid(z, mask)
    k = int(math.ceil(4.0 * sigma)) * 2 + 1
    if edge == "reflect":
        if not m.all():
            raise ValueError("edge='reflect' needs a height map without missing or masked pixels")
        return cv2.GaussianBlur(z, (k, k), sigma, borderType=cv2.BORDER_REFLECT)
    if edge != "normalised":
        raise ValueError(f"edge must be 'normalised' or 'reflect', not {edge!r}")
    out = _normalised_blur(z, m, sigma, (k, k))
    out[~m] = np.nan
    return out


def _normalised_blur(values: np.ndarray, valid: np.ndarray, sigma: float, ksize) -> np.ndarray:
    """Gaussian blur over the ``valid`` samples only: the blurred values over the blurred weights."""
    num = cv2.GaussianBlur(np.where(valid, values, 0.0), ksize, sigma, borderType=cv2.BORDER_CONSTANT)
    den = cv2.GaussianBlur(valid.astype(np.float64), ksize, sigma, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den


def s_filter(z, cutoff_um: float, pixel_um: float = 1.0, mask=None, **kw) -> np.ndarray:
    """The S-filter: the surface without its scales below ``cutoff_um`` (the Gaussian's mean surface)."""
    return gaussian_filter(z, cutoff_um, pixel_um, mask, **kw)


def l_filter(z, cutoff_um: float, pixel_um: float = 1.0, mask=None, **kw) -> np.ndarray:
    """The L-filter: the surface less its wavelengths above ``cutoff_um`` (``z`` minus the mean surface)."""
    return np.asarray(z, np.float64) - gaussian_filter(z, cutoff_um, pixel_um, mask, **kw)


def height_parameters(z, mask=None) -> dict:
    """ISO 25178-2 height parameters of the valid pixels, about their mean: Sa, Sq, Sp, Sv, Sz (um)
    and Ssk, Sku (dimensionless)."""
    z = np.asarray(z, np.float64)
    v = z[_valid(z, mask)]
    if v.size == 0:
        raise ValueError("no valid pixel to measure")
    c = v - v.mean()
    sq = math.sqrt(float(np.mean(c * c)))
    sp, sv = float(c.max()), float(-c.min())
    return {"Sa": float(np.mean(np.abs(c))), "Sq": sq, "Sp": sp, "Sv": sv, "Sz": sp + sv,
            "Ssk": float(np.mean(c ** 3)) / sq ** 3 if sq > 0 else 0.0,
            "Sku": float(np.mean(c ** 4)) / sq ** 4 if sq > 0 else 0.0}


def hybrid_parameters(z, pixel_um: float = 1.0, mask=None) -> dict:
    """Sdq (dimensionless) and Sdr (%) of the valid pixels (module docstring): a difference counts
    where both of its pixels are valid, a cell where its four corners are."""
    z = np.asarray(z, np.float64)
    m = _valid(z, mask)
    d = float(pixel_um)
    dzx, dzy = np.diff(z, axis=1), np.diff(z, axis=0)
    mx, my = m[:, 1:] & m[:, :-1], m[1:, :] & m[:-1, :]
    if not (mx.any() and my.any()):
        raise ValueError("too few valid neighbours for the gradient parameters")
    sdq = math.sqrt(float(np.mean(dzx[mx] ** 2)) + float(np.mean(dzy[my] ** 2))) / d
    # a cell's area: its four corner triangles (one x edge and one y edge each) halved
    ex0, ex1 = dzx[:-1, :], dzx[1:, :]  # the cell's lower and upper x edges
    ey0, ey1 = dzy[:, :-1], dzy[:, 1:]  # its left and right y edges
    dd = d * d
    area = 0.25 * sum(np.sqrt((d * ex) ** 2 + (d * ey) ** 2 + dd * dd)
                      for ex, ey in ((ex0, ey0), (ex0, ey1), (ex1, ey0), (ex1, ey1)))
    cells = m[:-1, :-1] & m[:-1, 1:] & m[1:, :-1] & m[1:, 1:]
    if not cells.any():
        raise ValueError("no cell with four valid corners for Sdr")
    sdr = (float(area[cells].sum()) / (cells.sum() * dd) - 1.0) * 100.0
    return {"Sdq": sdq, "Sdr": sdr}


UNITS = {"Sa": "µm", "Sq": "µm", "Sp": "µm", "Sv": "µm", "Sz": "µm", "Ssk": "", "Sku": "", "Sdq": "", "Sdr": "%",
         "Sk": "µm", "Spk": "µm", "Svk": "µm", "Smr1": "%", "Smr2": "%"}
"""The parameters of :func:`measure` and their units, in the order the tables list them (with ``spatial``
also :data:`SPATIAL_UNITS`)."""
SPATIAL_UNITS = {"Sal": "µm", "Str": ""}


def measure(z, pixel_um: float = 1.0, mask=None, *, form: str = "plane", s_cutoff_um: float | None = None,
            l_cutoff_um: float | None = None, edge: str = "normalised", spatial: bool = False,
            curve_points: int | None = None) -> dict:
    """The parameters of the scale-limited surface: ``z`` with its ``form`` removed, then the S-filter
    (``s_cutoff_um``) and the L-filter (``l_cutoff_um``) where given; the height, hybrid and functional
    parameters (and with ``spatial`` Sal and Str: an autocorrelation of twice the map's size, 0.3 s at
    1024 x 768), the fraction of the pixels used, and the settings; with ``curve_points`` also the
    material ratio curve at that many ratios (``material_ratio_curve``: ``mr_percent``, ``height_um``)."""
    z = np.asarray(z, np.float64)
    m = _valid(z, mask)
    res, _ = remove_form(z, pixel_um, form, m)
    if s_cutoff_um:
        res = s_filter(res, s_cutoff_um, pixel_um, m, edge=edge)
    if l_cutoff_um:
        res = l_filter(res, l_cutoff_um, pixel_um, m, edge=edge)
    out = {**height_parameters(res, m), **hybrid_parameters(res, pixel_um, m), **functional_parameters(res, m)}
    if spatial:
        out.update(spatial_parameters(res, pixel_um, m))
    if curve_points:
        mr, hc = material_ratio_curve(res, m, n=curve_points)
        out["material_ratio_curve"] = {"mr_percent": mr.round(3).tolist(), "height_um": hc.round(5).tolist()}
    out.update(fraction_used=float(m.mean()), form=form, s_filter_um=s_cutoff_um, l_filter_um=l_cutoff_um,
               pixel_size_um=float(pixel_um))
    return out


def profile(z, line, pixel_um: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``(t_um, heights)`` along ``line = (x0, y0, x1, y1)`` (pixels, column/row): samples one pixel
    apart, bilinear; NaN where a sample's neighbours are not all finite or it lies outside the map."""
    z = np.asarray(z, np.float64)
    x0, y0, x1, y1 = (float(v) for v in line)
    length = math.hypot(x1 - x0, y1 - y0)
    if length < 2:
        raise ValueError(f"the line {line} is shorter than 2 pixels")
    n = int(math.floor(length)) + 1
    t = np.linspace(0.0, 1.0, n)
    xs, ys = x0 + t * (x1 - x0), y0 + t * (y1 - y0)
    h, w = z.shape
    if xs.min() < 0 or ys.min() < 0 or xs.max() > w - 1 or ys.max() > h - 1:
        raise ValueError(f"the line {line} leaves the {w} x {h} map")
    out = cv2.remap(z.astype(np.float32), xs.astype(np.float32)[None], ys.astype(np.float32)[None],
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0].astype(np.float64)
    return t * length * float(pixel_um), out


STEP_MARGIN = 0.15
"""Of the line's length, the part on either side of the edge left out of the step height's fit (the
transition: the edge's defocus blur, the shape from focus's spread across it)."""


def step_height(z, line, pixel_um: float = 1.0, *, margin: float = STEP_MARGIN) -> dict:
    """The step a line crosses (module docstring): ``{"height_um", "uncertainty_um", "edge_um",
    "slope", "n_lower", "n_upper", "residual_um"}``; ``height_um`` > 0 where the heights rise along
    the line.  The edge is where the profile's smoothed slope is largest."""
    t, p = profile(z, line, pixel_um)
    ok = np.isfinite(p)
    if ok.sum() < 8:
        raise ValueError("fewer than 8 valid samples along the line")
    pf = np.where(ok, p, np.interp(np.arange(p.size), np.flatnonzero(ok), p[ok]))
    g = np.abs(np.gradient(cv2.GaussianBlur(pf[None], (0, 0), 1.5)[0]))
    e = int(np.argmax(g))
    m = max(3, int(round(margin * p.size)))
    lower = ok & (np.arange(p.size) < e - m)
    upper = ok & (np.arange(p.size) > e + m)
    if lower.sum() < 3 or upper.sum() < 3:
        raise ValueError("the edge is too near an end of the line: extend the line across it")
    use = lower | upper
    coef, u, rms = _fit_step(np.stack([np.ones(use.sum()), t[use]], axis=1), upper[use], p[use])
    return {"height_um": float(coef[-1]), "uncertainty_um": u, "edge_um": float(t[e]), "slope": float(coef[1]),
            "n_lower": int(lower.sum()), "n_upper": int(upper.sum()), "residual_um": rms}


def _fit_step(base: np.ndarray, upper: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least squares of ``values`` on the columns of ``base`` plus a step (1 on ``upper``): the
    coefficients (the step last), the step's standard uncertainty and the residual's rms."""
    X = np.column_stack([base, upper.astype(np.float64)])
    coef, *_ = np.linalg.lstsq(X, values, rcond=None)
    res = values - X @ coef
    s2 = float(res @ res) / max(len(values) - X.shape[1], 1)
    cov = s2 * np.linalg.inv(X.T @ X)
    return coef, float(math.sqrt(cov[-1, -1])), float(math.sqrt(s2))


def step_height_areal(z, lower, upper, pixel_um: float = 1.0) -> dict:
    """The height of region ``upper`` above region ``lower`` (two bool masks) with one shared
    least-squares plane: ``{"height_um", "uncertainty_um", "n_lower", "n_upper", "residual_um"}``."""
    z = np.asarray(z, np.float64)
    lo, up = _valid(z, lower), _valid(z, upper)
    if (lo & up).any():
        raise ValueError("the two regions overlap")
    if lo.sum() < 3 or up.sum() < 3:
        raise ValueError("each region needs at least 3 valid pixels")
    x, y, _ = _coords(z.shape, pixel_um)
    use = lo | up
    coef, u, rms = _fit_step(np.stack([np.ones(use.sum()), x[use], y[use]], axis=1), up[use], z[use])
    return {"height_um": float(coef[-1]), "uncertainty_um": u, "n_lower": int(lo.sum()), "n_upper": int(up.sum()),
            "residual_um": rms}


SAMPLING_LENGTHS = 5
"""Sampling lengths of Rz (ISO 21920-3's default evaluation length: 5 cut-offs)."""


def profile_parameters(heights, spacing_um: float = 1.0, cutoff_um: float | None = None) -> dict:
    """ISO 21920-2 / 4287 parameters of a profile (module docstring): Ra, Rq, Rp, Rv, Rz (um), Rsk,
    Rku; NaN samples are left out of the line fit and the filter."""
    p = np.asarray(heights, np.float64).ravel()
    ok = np.isfinite(p)
    if ok.sum() < 4:
        raise ValueError("fewer than 4 valid samples in the profile")
    t = np.arange(p.size) * float(spacing_um)
    a, b = np.polyfit(t[ok], p[ok], 1)
    r = p - (a * t + b)
    if cutoff_um:
        sigma = gaussian_sigma_px(cutoff_um, spacing_um)
        k = int(math.ceil(4.0 * sigma)) * 2 + 1
        r = r - _normalised_blur(r[None], ok[None], sigma, (k, 1))[0]
        trim = int(round(0.5 * cutoff_um / spacing_um))  # run-in and run-out: half a cut-off each
        if p.size > 4 * trim:
            r, ok, p = r[trim:p.size - trim], ok[trim:p.size - trim], p[trim:p.size - trim]
    v = r[ok]
    v = v - v.mean()
    rq = math.sqrt(float(np.mean(v * v)))
    if cutoff_um:
        n_len = max(1, min(SAMPLING_LENGTHS, int(p.size * spacing_um // cutoff_um)))
        per = p.size // n_len
        rz = float(np.mean([np.nanmax(r[i * per:(i + 1) * per]) - np.nanmin(r[i * per:(i + 1) * per])
                            for i in range(n_len)]))
    else:
        n_len, rz = 1, float(v.max() - v.min())
    return {"Ra": float(np.mean(np.abs(v))), "Rq": rq, "Rp": float(v.max()), "Rv": float(-v.min()), "Rz": rz,
            "Rsk": float(np.mean(v ** 3)) / rq ** 3 if rq > 0 else 0.0,
            "Rku": float(np.mean(v ** 4)) / rq ** 4 if rq > 0 else 0.0,
            "sampling_lengths": n_len, "cutoff_um": cutoff_um, "length_um": float(p.size * spacing_um)}


EQUIVALENT_LINE_WIDTH = 40.0
"""Width (material ratio, %) of the central region of the material ratio curve (ISO 25178-2 B.1)."""


def material_ratio_curve(z, mask=None, n: int = 10_000) -> tuple[np.ndarray, np.ndarray]:
    """``(mr_percent, height_um)``: the height at ``n`` material ratios equally spaced from 0 % (the
    highest point) to 100 % (the lowest) -- the quantiles of the valid heights, about their mean."""
    z = np.asarray(z, np.float64)
    v = z[_valid(z, mask)]
    if v.size == 0:
        raise ValueError("no valid pixel to measure")
    v = v - v.mean()
    mr = np.linspace(0.0, 100.0, int(n))
    return mr, np.quantile(v, 1.0 - mr / 100.0)


def material_ratio(z, c_um: float, mask=None) -> float:
    """``Smr(c)``, %: the share of the valid area at or above height ``c_um`` (about the mean)."""
    z = np.asarray(z, np.float64)
    v = z[_valid(z, mask)]
    return float(np.mean(v - v.mean() >= c_um) * 100.0)


def functional_parameters(z, mask=None) -> dict:
    """Sk, Spk, Svk (um) and Smr1, Smr2 (%) of the valid heights (module docstring)."""
    mr, h = material_ratio_curve(z, mask)
    w = EQUIVALENT_LINE_WIDTH
    starts = mr[mr <= 100.0 - w + 1e-12]
    secant = (np.interp(starts + w, mr, h) - h[:starts.size]) / w  # negative: the curve falls
    i0 = int(np.argmax(secant))  # the least steep; the first such window on ties
    inside = (mr >= mr[i0] - 1e-12) & (mr <= mr[i0] + w + 1e-12)
    slope, top = np.polyfit(mr[inside], h[inside], 1)
    bottom = top + slope * 100.0
    # the curve falls with mr: heights in increasing order for the interpolation
    smr1 = float(np.interp(top, h[::-1], mr[::-1]))
    smr2 = float(np.interp(bottom, h[::-1], mr[::-1]))
    peak = mr <= smr1
    dale = mr >= smr2
    a1 = float(np.trapezoid(np.clip(h[peak] - top, 0, None), mr[peak])) if peak.sum() > 1 else 0.0
    a2 = float(np.trapezoid(np.clip(bottom - h[dale], 0, None), mr[dale])) if dale.sum() > 1 else 0.0
    return {"Sk": float(top - bottom), "Spk": 2.0 * a1 / smr1 if smr1 > 0 and a1 > 0 else 0.0,
            "Svk": 2.0 * a2 / (100.0 - smr2) if smr2 < 100 and a2 > 0 else 0.0, "Smr1": smr1, "Smr2": smr2}


ACF_THRESHOLD = 0.2
"""``s`` of Sal and Str (ISO 25178-3's default)."""


def autocorrelation(z, mask=None) -> np.ndarray:
    """The autocorrelation of the valid heights about their mean, (2H - 1, 2W - 1), lag (0, 0) at the
    centre; each lag divided by its number of overlapping valid pixels (NaN where none)."""
    z = np.asarray(z, np.float64)
    m = _valid(z, mask)
    c = np.where(m, z - z[m].mean(), 0.0)
    h, w = z.shape
    fh, fw = cv2.getOptimalDFTSize(2 * h - 1), cv2.getOptimalDFTSize(2 * w - 1)
    f = np.fft.rfft2(c, (fh, fw))
    raw = np.fft.irfft2(f * np.conj(f), (fh, fw))
    # circular lags -> centred (2h - 1, 2w - 1): rows -(h-1)..(h-1), columns likewise
    ri = np.r_[fh - (h - 1):fh, 0:h]
    ci = np.r_[fw - (w - 1):fw, 0:w]
    raw = raw[np.ix_(ri, ci)]
    if m.all():  # the overlap of a full frame at lag (ly, lx): (h - |ly|)(w - |lx|)
        cnt = np.outer(h - np.abs(np.arange(-(h - 1), h)), w - np.abs(np.arange(-(w - 1), w))).astype(np.float64)
    else:
        g = np.fft.rfft2(m.astype(np.float64), (fh, fw))
        cnt = np.rint(np.fft.irfft2(g * np.conj(g), (fh, fw))[np.ix_(ri, ci)])
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0.5, raw / np.maximum(cnt, 1.0), np.nan)


def spatial_parameters(z, pixel_um: float = 1.0, mask=None, s: float = ACF_THRESHOLD) -> dict:
    """Sal (um) and Str of the valid heights (module docstring); Str is NaN where the region around the
    centre reaches the edge of the autocorrelation (the slowest decay lies beyond the field), Sal NaN
    where the autocorrelation does not fall to ``s`` at all."""
    import scipy.ndimage as ndi

    acf = autocorrelation(z, mask)
    h, w = acf.shape
    cy, cx = h // 2, w // 2
    thr = float(s) * acf[cy, cx]
    above = np.nan_to_num(acf, nan=-np.inf) > thr
    lab, _ = ndi.label(above)
    region = lab == lab[cy, cx]
    edge = ndi.binary_dilation(region) & ~region
    pts = np.argwhere(edge)
    if pts.size == 0:
        return {"Sal": float("nan"), "Str": float("nan")}
    touches = bool(region[0].any() or region[-1].any() or region[:, 0].any() or region[:, -1].any())
    # along each ray from the centre to an edge pixel: the first crossing of the threshold
    n = 256
    t = np.linspace(0.0, 1.0, n, dtype=np.float32)
    ys = (cy + (pts[:, 0] - cy)[:, None] * t[None]).astype(np.float32)
    xs = (cx + (pts[:, 1] - cx)[:, None] * t[None]).astype(np.float32)
    vals = cv2.remap(np.nan_to_num(acf, nan=0.0).astype(np.float32), xs, ys, cv2.INTER_LINEAR)
    below = vals <= thr
    first = np.where(below.any(axis=1), below.argmax(axis=1), n - 1)
    j0 = np.maximum(first - 1, 0)
    v0, v1 = vals[np.arange(len(pts)), j0], vals[np.arange(len(pts)), first]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(v0 != v1, (v0 - thr) / (v0 - v1), 0.0)
    tcross = (t[j0] + np.clip(frac, 0, 1) * (t[first] - t[j0])).astype(np.float64)
    dist = np.hypot(pts[:, 0] - cy, pts[:, 1] - cx) * float(pixel_um) * tcross
    sal = float(dist.min())
    return {"Sal": sal, "Str": float("nan") if touches else sal / float(dist.max())}
