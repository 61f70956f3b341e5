"""Specimens for the microscope simulator: height, material and texture maps.

Every specimen is built in physical units on a field of view of (by default) 1024 x 768 µm, so
that a 512 x 384 image has 2 µm pixels and a 1024 x 768 image 1 µm pixels: the *same* object seen
by a camera of higher resolution. Heights are in micrometres. A scene is the union of solids
seen from above, so where parts overlap the height map is their pointwise maximum.

Specimens (the paper's reference specimens, scaled to a microscope's field):

* ``screw`` -- a miniature steel screw (major diameter 720 µm, pitch 200 µm, helical 60° thread
  with crests and roots rolled flat to P/4 each, so 0.433 P deep) lying in a V-block whose top
  face is level with the screw axis. Flat crests and roots on top of the cylinder mirror the
  coaxial light; the 60° flanks and the cylinder's sides go dark. Turning marks run round the
  thread. Heights 0 (V-block) to 360 µm.
* ``letter`` -- a raised glossy black plastic letter "d" (embossed 140 µm, steep rounded
  shoulders, slightly crowned top) on a printed matte card tilted by about 1.9°; the card (with
  its half-tone print) is the background. Heights 0 to ~170 µm.
* ``chip`` -- a decapsulated IC: the corner of a polished silicon die (top 180 µm, upper left)
  with aluminium circuitry and recessed bond pads, satin copper lead fingers (60 µm) on black
  mould compound (0 µm, the background). Sharp vertical steps at every edge. (Bond wires are
  left out: 25 µm wires hanging over other surfaces are below what a 9 px focus window can
  resolve, and would dominate any depth error.)
* ``dome`` -- a smooth lapped-steel half-ellipsoid (height 200 µm, base radius 340 µm) on the
  black anodised stage.

Extra specimens (:data:`EXTRA_SPECIMENS`; not in :data:`SPECIMENS`, the paper's reference set):

* ``slanted`` -- a tilted flat of matte ground ceramic (slopes 0.15 along x and 0.03 along y,
  ~176 µm over the field, so it spans every slice of the default sweep) with a fine, broadband
  albedo texture and no micro-relief: the truth is exactly the plane, every fractional position
  between two slices occurs, and the sub-slice peak bias can be measured against it.
* ``sphere`` -- a satin steel ball seen as a spherical cap (sphere radius 450 µm, cap height
  180 µm, base radius 360 µm) on the black anodised stage: a smooth, doubly curved surface whose
  radiance falls by decades from the top to the rim.

Textureless patches (``make_specimen(..., textureless=...)``): inside a box of the field every map
is set to its material's base value (no albedo, specular or roughness texture) and the
micro-relief is removed, so shape-from-focus has no support there; the truth (height map, with
the relief removed there) stays exact. :attr:`Specimen.textureless` marks the patch.

Texture exists on every surface (turning marks, plastic grain and print half-tone, die patterning,
lapping marks): it modulates the diffuse albedo, the specular strength, the roughness, and the
surface itself through a micro-relief (0.05-0.2 µm rms, at most ~1 µm, far below a slice
spacing) whose slopes scatter the specular reflection -- which is what makes bright metal
textured, and what an HDR merge can reveal where a single exposure clips.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = ["SPECIMENS", "EXTRA_SPECIMENS", "ALL_SPECIMENS", "MATERIALS", "Specimen", "make_specimen",
           "default_pixel_um", "DEFAULT_TEXTURELESS_BOX"]

SPECIMENS: tuple[str, ...] = ("screw", "letter", "chip", "dome")
"""The paper's reference specimens."""

EXTRA_SPECIMENS: tuple[str, ...] = ("slanted", "sphere")
"""Specimens with a simple exact geometry, for measuring biases (slanted plane) and smooth HDR (sphere)."""

ALL_SPECIMENS: tuple[str, ...] = SPECIMENS + EXTRA_SPECIMENS

DEFAULT_TEXTURELESS_BOX = (0.55, 0.25, 0.85, 0.75)
"""``textureless=True``: the box (x0, y0, x1, y1), as fractions of the image width and height."""

REFERENCE_FIELD_UM = (1024.0, 768.0)
"""Field of view (width, height) in µm that the specimens are designed for."""

# name: (diffuse albedo, specular strength ks, roughness m (rms slope), diffuse RGB tint, specular RGB tint)
# ks folds the Fresnel reflectance at normal incidence in; albedo is the Lambertian reflectance.
MATERIALS: dict[str, tuple[float, float, float, tuple, tuple]] = {
    "steel":       (0.004, 0.60, 0.15, (0.95, 1.00, 1.05), (0.98, 1.00, 1.02)),
    "lapped_steel": (0.004, 0.60, 0.15, (0.95, 1.00, 1.05), (0.98, 1.00, 1.02)),
    "anodised":    (0.030, 0.04, 0.30, (0.90, 0.95, 1.15), (1.00, 1.00, 1.00)),
    "black_plastic": (0.015, 0.05, 0.020, (1.00, 1.00, 1.00), (1.00, 1.00, 1.00)),
    "card":        (0.400, 0.04, 0.300, (1.00, 1.00, 1.00), (1.00, 1.00, 1.00)),
    "mould":       (0.015, 0.02, 0.40, (1.00, 1.00, 1.00), (1.00, 1.00, 1.00)),
    "silicon":     (0.080, 0.33, 0.025, (0.80, 0.95, 1.25), (0.95, 1.00, 1.05)),
    "aluminium":   (0.060, 0.85, 0.035, (1.00, 1.00, 1.00), (1.00, 1.00, 1.00)),
    "copper":      (0.050, 0.50, 0.30, (1.35, 0.90, 0.70), (1.30, 0.95, 0.75)),
    "ceramic":     (0.450, 0.03, 0.30, (1.00, 0.98, 0.95), (1.00, 1.00, 1.00)),
    "satin_steel": (0.006, 0.60, 0.20, (0.95, 1.00, 1.05), (0.98, 1.00, 1.02)),
}
_MATERIAL_NAMES = tuple(MATERIALS)


@dataclass
class Specimen:
    """A specimen on the pixel grid; all maps are (H, W).

    Attributes
    ----------
    name : str
    height_um : float32 true surface height in µm (macro shape plus the sub-micrometre micro-relief).
    albedo : float32 diffuse (Lambertian) reflectance, textured.
    specular : float32 specular strength ks (Fresnel reflectance at normal incidence), textured.
    roughness : float32 rms micro-facet slope m of the specular lobe (Beckmann), textured.
    mask : bool, True on the specimen (foreground); the background is the stage / card / mould.
    pixel_um : pixel size in µm (object space).
    material : uint8 index into ``materials`` per pixel.
    materials : names of the materials (keys of :data:`MATERIALS`).
    params : the geometry parameters (for ``scene.json``).
    textureless : bool (H, W), True inside a textureless patch; None when there is none.
    """

    name: str
    height_um: np.ndarray
    albedo: np.ndarray
    specular: np.ndarray
    roughness: np.ndarray
    mask: np.ndarray
    pixel_um: float = 2.0
    material: np.ndarray | None = None
    materials: tuple = _MATERIAL_NAMES
    params: dict = field(default_factory=dict)
    textureless: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.height_um.shape

    def tints(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel diffuse and specular RGB tints (H, W, 3) float32 from the material map."""
        diff = np.array([MATERIALS[n][3] for n in self.materials], dtype=np.float32)
        spec = np.array([MATERIALS[n][4] for n in self.materials], dtype=np.float32)
        mat = np.zeros(self.shape, np.uint8) if self.material is None else self.material
        return diff[mat], spec[mat]


def default_pixel_um(width: int) -> float:
    """Pixel size (µm) that keeps the reference 1024 µm field width: 2 µm at 512 px."""
    return REFERENCE_FIELD_UM[0] / float(width)


# ---------------------------------------------------------------------------------------------
# texture helpers
# ---------------------------------------------------------------------------------------------
def _field(rng, shape, sigma_y_px: float, sigma_x_px: float | None = None) -> np.ndarray:
    """Zero-mean, unit-variance Gaussian random field with a Gaussian correlation (px)."""
    sigma_x_px = sigma_y_px if sigma_x_px is None else sigma_x_px
    f = rng.standard_normal(shape, dtype=np.float32)
    if max(sigma_x_px, sigma_y_px) > 0.3:
        sx, sy = max(sigma_x_px, 0.3), max(sigma_y_px, 0.3)
        kx = 2 * int(np.ceil(3.5 * sx)) + 1
        ky = 2 * int(np.ceil(3.5 * sy)) + 1
        f = cv2.GaussianBlur(f, (kx, ky), sigmaX=sx, sigmaY=sy, borderType=cv2.BORDER_REFLECT)
    f -= f.mean(dtype=np.float64)
    s = f.std(dtype=np.float64)
    return (f / (s if s > 0 else 1.0)).astype(np.float32)


def _micro_relief(rng, shape, pixel_um, sigma_y_um, sigma_x_um, slope_rms) -> np.ndarray:
    """A random micro-relief (µm) whose rms slope |grad h| equals ``slope_rms``."""
    f = _field(rng, shape, sigma_y_um / pixel_um, sigma_x_um / pixel_um)
    gy, gx = np.gradient(f, pixel_um)
    s = float(np.sqrt(np.mean(gx * gx + gy * gy, dtype=np.float64)))
    return (f * (slope_rms / max(s, 1e-12))).astype(np.float32)


def _modulate(base: float, noise: np.ndarray, depth: float) -> np.ndarray:
    """base * exp(depth * noise): a positive, log-normal texture around ``base``."""
    return (base * np.exp(np.float32(depth) * noise)).astype(np.float32)


def _grid(height, width, pixel_um):
    x = (np.arange(width, dtype=np.float32) - (width - 1) / 2.0) * np.float32(pixel_um)
    y = (np.arange(height, dtype=np.float32) - (height - 1) / 2.0) * np.float32(pixel_um)
    return np.meshgrid(x, y)


class _Maps:
    """Accumulates per-material maps."""

    def __init__(self, shape):
        self.albedo = np.zeros(shape, np.float32)
        self.specular = np.zeros(shape, np.float32)
        self.roughness = np.ones(shape, np.float32)
        self.material = np.zeros(shape, np.uint8)
        self.relief = np.zeros(shape, np.float32)

    def paint(self, where, name, *, albedo_tex=None, spec_tex=None, rough_tex=None, relief=None,
              albedo_scale=None):
        a, ks, m, _, _ = MATERIALS[name]
        where = np.asarray(where, bool)
        alb = np.full(where.shape, a, np.float32) if albedo_tex is None else a * albedo_tex
        if albedo_scale is not None:
            alb = alb * albedo_scale
        self.albedo[where] = np.clip(alb, 0.0, 0.98)[where]
        sp = np.full(where.shape, ks, np.float32) if spec_tex is None else ks * spec_tex
        self.specular[where] = np.clip(sp, 0.0, 0.98)[where]
        ro = np.full(where.shape, m, np.float32) if rough_tex is None else m * rough_tex
        self.roughness[where] = np.clip(ro, 0.005, 1.0)[where]
        self.material[where] = _MATERIAL_NAMES.index(name)
        if relief is not None:
            self.relief[where] = relief[where]


# ---------------------------------------------------------------------------------------------
# the specimens
# ---------------------------------------------------------------------------------------------
def _screw(rng, X, Y, p, s):
    R = 360.0 * s                      # major radius (µm)
    P = 200.0 * s                      # pitch
    crest = P / 4.0                    # rolled thread: flattened crest and root, P/4 each
    d = (P / 4.0) * np.tan(np.radians(60.0))   # depth for 60° flanks (0.433 P)
    flank = d / np.tan(np.radians(60.0))
    r_root = R - d
    # helix: the thread advances one pitch per turn; phi is the angle round the axis seen from above
    phi = np.arcsin(np.clip(Y / R, -1.0, 1.0))
    u = np.mod(X - P * phi / (2.0 * np.pi) + crest / 2.0, P)      # 0 .. P, crest at u in [0, crest)
    r = np.full(X.shape, r_root, np.float32)
    r = np.where(u < crest, R, r)
    down = (u >= crest) & (u < crest + flank)
    r = np.where(down, R - (u - crest) * np.tan(np.radians(60.0)), r)
    up0 = P - flank
    up = u >= up0
    r = np.where(up, r_root + (u - up0) * np.tan(np.radians(60.0)), r)
    r = r.astype(np.float32)
    inside = np.abs(Y) < r
    h_screw = np.sqrt(np.maximum(r * r - Y * Y, 0.0)).astype(np.float32)
    mask = inside & (h_screw > 0.0)
    height = np.where(mask, h_screw, 0.0).astype(np.float32)

    maps = _Maps(X.shape)
    # V-block: black anodised aluminium, isotropic grain
    g = _field(rng, X.shape, 3.0 / p)
    maps.paint(~mask, "anodised", albedo_tex=np.exp(0.35 * g), rough_tex=np.exp(0.2 * g),
               relief=_micro_relief(rng, X.shape, p, 3.0, 3.0, 0.05))
    # steel: turning / rolling marks run round the thread (along the helix, i.e. mostly along y)
    marks = _field(rng, X.shape, 25.0 / p, 1.2 / p)
    fine = _field(rng, X.shape, 2.0 / p)
    tex = 0.8 * marks + 0.6 * fine
    relief = _micro_relief(rng, X.shape, p, 25.0, 1.5, 0.035) + _micro_relief(rng, X.shape, p, 2.0, 2.0, 0.02)
    maps.paint(mask, "steel", albedo_tex=np.exp(0.35 * tex), spec_tex=np.exp(0.25 * tex),
               rough_tex=np.exp(-0.25 * marks), relief=relief)
    params = dict(major_radius_um=R, pitch_um=P, thread_depth_um=d, flank_angle_deg=30.0,
                  crest_width_um=crest, axis_height_um=0.0, stage_height_um=0.0)
    return height, mask, maps, params


def _glyph_distance(shape, p, s, text="d"):
    """Distance (µm) from the inside of a rendered glyph to its outline; 0 outside."""
    H, W = shape
    up = 4                                            # render at 4x for smooth outlines
    font, scale, thick = cv2.FONT_HERSHEY_DUPLEX, 10.0, 28
    (tw, th), base = cv2.getTextSize(text, font, scale, thick)
    canvas = np.zeros((th + base + 4 * thick, tw + 4 * thick), np.uint8)
    cv2.putText(canvas, text, (2 * thick, th + 2 * thick), font, scale, 255, thick, cv2.LINE_8)
    ys, xs = np.nonzero(canvas)
    glyph = canvas[ys.min():ys.max() + 1, xs.min():xs.max() + 1]
    target_h_px = 600.0 * s / p * up                  # glyph 600 µm tall
    k = target_h_px / glyph.shape[0]
    gw, gh = max(1, int(round(glyph.shape[1] * k))), max(1, int(round(glyph.shape[0] * k)))
    glyph = cv2.resize(glyph, (gw, gh), interpolation=cv2.INTER_LINEAR)
    big = np.zeros((H * up, W * up), np.uint8)
    oy, ox = (H * up - gh) // 2, (W * up - gw) // 2 + int(round(40.0 * s / p * up))
    y0, x0 = max(oy, 0), max(ox, 0)
    y1, x1 = min(oy + gh, H * up), min(ox + gw, W * up)
    big[y0:y1, x0:x1] = glyph[y0 - oy:y1 - oy, x0 - ox:x1 - ox]
    binary = (big > 127).astype(np.uint8)
    dist = cv2.distanceTransform(binary, cv2.DIST_L2, 5) * (p / up)   # µm
    return cv2.resize(dist, (W, H), interpolation=cv2.INTER_AREA)


def _letter(rng, X, Y, p, s):
    H = 140.0 * s                        # emboss height
    w = 30.0 * s                         # width of the rounded shoulder
    crown, crown_w = 1.2 * s, 30.0 * s   # slightly crowned (convex) top of the strokes
    tilt_x, tilt_y = 0.030, -0.012       # card tilt (slopes): about 1.9 degrees
    card = (60.0 * s + tilt_x * X + tilt_y * Y).astype(np.float32)
    card -= card.min()
    dist = _glyph_distance(X.shape, p, s)
    t = np.clip(dist / w, 0.0, 1.0)
    t2 = np.clip((dist - w) / crown_w, 0.0, 1.0)
    bump = (H * np.sin(0.5 * np.pi * t) + crown * (1.0 - (1.0 - t2) ** 2)).astype(np.float32)
    mask = bump > 0.5
    height = card + bump

    maps = _Maps(X.shape)
    # card print: a half-tone screen (period 60 µm at 15°) under a printed pattern, plastic grain
    ang = np.radians(15.0)
    xr, yr = X * np.cos(ang) + Y * np.sin(ang), -X * np.sin(ang) + Y * np.cos(ang)
    period = 60.0 * s
    design = 0.5 + 0.35 * np.sin(2 * np.pi * X / (700.0 * s)) * np.cos(2 * np.pi * Y / (520.0 * s))
    cell = np.cos(2 * np.pi * xr / period) * np.cos(2 * np.pi * yr / period)
    ink = (cell > (1.0 - 2.0 * design)).astype(np.float32)            # dot area grows with the tone
    ink = cv2.GaussianBlur(ink, (0, 0), max(0.6, 2.0 / p))
    grain = _field(rng, X.shape, 1.5 / p)
    card_alb = (0.08 + 1.6 * (1.0 - ink)) * np.exp(0.15 * grain)      # x 0.4 -> 0.03 .. 0.7
    maps.paint(~mask, "card", albedo_tex=card_alb, spec_tex=np.exp(0.1 * grain),
               relief=_micro_relief(rng, X.shape, p, 4.0, 4.0, 0.02))
    # letter: glossy black plastic with moulding grain and fine polishing scratches
    g1 = _field(rng, X.shape, 1.5 / p)
    g2 = _field(rng, X.shape, 12.0 / p, 1.0 / p)
    tex = 0.7 * g1 + 0.7 * g2
    maps.paint(mask, "black_plastic", albedo_tex=np.exp(0.4 * tex), spec_tex=np.exp(0.2 * tex),
               rough_tex=np.exp(0.2 * g1),
               relief=(_micro_relief(rng, X.shape, p, 2.0, 2.0, 0.012)
                       + _micro_relief(rng, X.shape, p, 12.0, 1.0, 0.010)))
    params = dict(glyph="d", emboss_height_um=H, shoulder_um=w, card_tilt_x=tilt_x, card_tilt_y=tilt_y,
                  glyph_height_um=600.0 * s)
    return height, mask, maps, params


def _chip(rng, X, Y, p, s):
    """A die corner (top left of the field) with bond pads, and copper lead fingers on mould compound."""
    h_lead, h_die = 60.0 * s, 180.0 * s
    die_x1, die_y1 = -70.0 * s, 190.0 * s             # right and bottom edges of the die (µm)
    die = (X < die_x1) & (Y < die_y1)
    finger_w, gap = 50.0 * s, 60.0 * s
    right_y = np.arange(-3, 2) * 105.0 * s + 10.0 * s   # fingers leaving to the right
    bottom_x = np.arange(-4, 0) * 105.0 * s - 40.0 * s  # fingers leaving downwards
    leads = np.zeros(X.shape, bool)
    for c in right_y:
        leads |= (np.abs(Y - c) < finger_w / 2) & (X > die_x1 + gap)
    for c in bottom_x:
        leads |= (np.abs(X - c) < finger_w / 2) & (Y > die_y1 + gap)
    height = np.zeros(X.shape, np.float32)
    height[leads] = h_lead
    height[die] = h_die

    maps = _Maps(X.shape)
    # mould compound: black epoxy with silica filler (bright-ish specks)
    g = _field(rng, X.shape, 1.5 / p)
    filler = _field(rng, X.shape, 4.0 / p)
    maps.paint(np.ones(X.shape, bool), "mould", albedo_tex=np.exp(0.3 * g + 0.3 * filler),
               relief=_micro_relief(rng, X.shape, p, 4.0, 4.0, 0.06))
    # lead fingers: etched, lightly oxidised copper leadframe (satin)
    gl = _field(rng, X.shape, 2.0 / p)
    gs = _field(rng, X.shape, 1.0 / p, 15.0 / p)       # stamping marks
    maps.paint(leads, "copper", albedo_tex=np.exp(0.3 * gl), spec_tex=np.exp(0.2 * gl + 0.2 * gs),
               rough_tex=np.exp(0.25 * gl), relief=_micro_relief(rng, X.shape, p, 2.0, 2.0, 0.05))
    # die: silicon under passivation, aluminium circuitry (Manhattan rectangles), seal ring, bond pads
    x_lo, y_lo = float(X.min()), float(Y.min())
    circuit = np.zeros(X.shape, np.float32)
    area = (die_x1 - x_lo) * (die_y1 - y_lo)
    n_rect = max(20, int(area / 2200.0))
    xs = rng.uniform(x_lo, die_x1 - 90 * s, n_rect)
    ys = rng.uniform(y_lo, die_y1 - 90 * s, n_rect)
    horiz = rng.random(n_rect) < 0.5
    lengths = rng.uniform(20, 140, n_rect) * s
    widths = rng.choice([3.0, 4.0, 6.0, 10.0], n_rect) * s
    H, W = X.shape

    def to_px(u, v):
        return int(round(u / p + (W - 1) / 2.0)), int(round(v / p + (H - 1) / 2.0))

    for x0, y0, hz, L, Wd in zip(xs, ys, horiz, lengths, widths):
        cv2.rectangle(circuit, to_px(x0, y0), to_px(x0 + (L if hz else Wd), y0 + (Wd if hz else L)), 1.0, thickness=-1)
    ring = die & ~((X < die_x1 - 12 * s) & (Y < die_y1 - 12 * s))
    pad_size = 50.0 * s
    pairs = []                                         # (pad centre, facing finger end), µm
    for c in right_y:
        pairs.append(((die_x1 - 40 * s, c), (die_x1 + gap + 110 * s, c)))
    for c in bottom_x:
        pairs.append(((c, die_y1 - 40 * s), (c, die_y1 + gap + 95 * s)))
    pads = np.zeros(X.shape, bool)
    for (px_, py_), _ in pairs:
        pads |= (np.abs(X - px_) < pad_size / 2) & (np.abs(Y - py_) < pad_size / 2)
    metal = die & ((circuit > 0.5) | ring) & ~pads
    si = die & ~metal & ~pads
    gd = _field(rng, X.shape, 1.0 / p)
    gp = _field(rng, X.shape, 6.0 / p)
    maps.paint(si, "silicon", albedo_tex=np.exp(0.3 * gd + 0.3 * gp), spec_tex=np.exp(0.15 * gp),
               relief=_micro_relief(rng, X.shape, p, 1.5, 1.5, 0.012))
    maps.paint(metal, "aluminium", albedo_tex=np.exp(0.3 * gd), spec_tex=np.exp(0.15 * gd),
               rough_tex=np.exp(0.3 * gd), relief=_micro_relief(rng, X.shape, p, 1.0, 1.0, 0.02))
    gpad = _field(rng, X.shape, 1.0 / p)               # probe marks and grain on the pads
    maps.paint(pads, "aluminium", albedo_tex=np.exp(0.4 * gpad), spec_tex=np.exp(0.25 * gpad),
               rough_tex=np.exp(0.5 * gpad), relief=_micro_relief(rng, X.shape, p, 1.5, 1.5, 0.03))
    # die surface steps: metal lines stand 1 µm proud of the passivation, pads are 1.5 µm recessed
    height = height + np.where(metal, 1.0 * s, 0.0).astype(np.float32) - np.where(pads, 1.5 * s, 0.0).astype(np.float32)

    mask = die | leads
    params = dict(die_edges_um=(die_x1, die_y1), die_top_um=h_die, lead_height_um=h_lead, n_pads=len(pairs))
    return height, mask, maps, params


def _round_on_stage(rng, shape, p, mask, material, *, coarse_um, rough):
    """The materials of a round metal part on the black anodised stage: the stage outside ``mask``, and
    ``material`` with a fine (1.5 um) and a coarse (``coarse_um``) texture and micro-relief inside it."""
    maps = _Maps(shape)
    g = _field(rng, shape, 3.0 / p)
    maps.paint(~mask, "anodised", albedo_tex=np.exp(0.35 * g), rough_tex=np.exp(0.2 * g),
               relief=_micro_relief(rng, shape, p, 3.0, 3.0, 0.05))
    g1 = _field(rng, shape, 1.5 / p)
    g2 = _field(rng, shape, coarse_um / p)
    tex = 0.7 * g1 + 0.7 * g2
    maps.paint(mask, material, albedo_tex=np.exp(0.4 * tex), spec_tex=np.exp(0.25 * tex),
               rough_tex=np.exp(rough * g2),
               relief=_micro_relief(rng, shape, p, 1.5, 1.5, 0.03)
               + _micro_relief(rng, shape, p, coarse_um, coarse_um, 0.02))
    return maps


def _dome(rng, X, Y, p, s):
    a, hc = 340.0 * s, 200.0 * s                     # base radius, height: a half-ellipsoid
    rho2 = (X * X + Y * Y) / (a * a)
    cap = hc * np.sqrt(np.maximum(1.0 - rho2, 0.0))
    mask = rho2 < 1.0
    height = np.where(mask, cap, 0.0).astype(np.float32)
    maps = _round_on_stage(rng, X.shape, p, mask, "lapped_steel", coarse_um=5.0, rough=0.25)
    params = dict(base_radius_um=a, height_um=hc, shape="half-ellipsoid h = hc sqrt(1 - r^2/a^2)")
    return height, mask, maps, params


def _slanted(rng, X, Y, p, s):
    """A tilted matte ceramic flat covering the whole field, fine albedo texture, no relief."""
    sx, sy = 0.15, 0.03                                # slopes (dh/dx, dh/dy)
    height = (sx * X + sy * Y).astype(np.float32)
    height -= height.min()
    mask = np.ones(X.shape, bool)
    maps = _Maps(X.shape)
    g1 = _field(rng, X.shape, 1.0 / p)                 # grinding grain, ~1 µm: broadband at 2 µm pixels
    g2 = _field(rng, X.shape, 4.0 / p)
    tex = 0.8 * g1 + 0.6 * g2
    maps.paint(mask, "ceramic", albedo_tex=np.exp(0.45 * tex), spec_tex=np.exp(0.2 * g1))
    params = dict(slope_x=sx, slope_y=sy, plane="h = slope_x x + slope_y y + c (x, y in µm from the image centre)")
    return height, mask, maps, params


def _sphere(rng, X, Y, p, s):
    """A satin steel ball, seen as a spherical cap, on the black anodised stage."""
    R, hc = 450.0 * s, 180.0 * s                       # sphere radius, cap height
    a = float(np.sqrt(2.0 * R * hc - hc * hc))         # base radius of the cap
    r2 = X * X + Y * Y
    mask = r2 < a * a
    cap = np.sqrt(np.maximum(R * R - r2, 0.0)) - (R - hc)
    height = np.where(mask, np.maximum(cap, 0.0), 0.0).astype(np.float32)
    maps = _round_on_stage(rng, X.shape, p, mask, "satin_steel", coarse_um=6.0, rough=0.2)
    params = dict(sphere_radius_um=R, cap_height_um=hc, base_radius_um=a,
                  shape="h = sqrt(R^2 - r^2) - (R - hc) for r < base radius")
    return height, mask, maps, params


_BUILDERS = {"screw": _screw, "letter": _letter, "chip": _chip, "dome": _dome, "slanted": _slanted,
             "sphere": _sphere}


def _textureless_box(textureless, shape):
    """The patch mask for ``textureless`` (None/False, True, or a fractional box (x0, y0, x1, y1))."""
    if textureless is None or textureless is False:
        return None
    box = DEFAULT_TEXTURELESS_BOX if textureless is True else tuple(float(v) for v in textureless)
    if len(box) != 4 or not all(0.0 <= v <= 1.0 for v in box) or not (box[0] < box[2] and box[1] < box[3]):
        raise ValueError(f"textureless must be True or a box (x0, y0, x1, y1) of fractions in [0, 1] with "
                         f"x0 < x1 and y0 < y1, got {textureless!r}")
    H, W = shape
    x = (np.arange(W) + 0.5) / W
    y = (np.arange(H) + 0.5) / H
    m = ((x >= box[0]) & (x < box[2]))[None, :] & ((y >= box[1]) & (y < box[3]))[:, None]
    if not m.any():
        raise ValueError(f"textureless box {box} covers no pixel")
    return m


def make_specimen(name: str = "screw", *, height: int = 384, width: int = 512, seed: int = 0,
                  relief_um: float | None = None, pixel_um: float | None = None, textureless=None) -> Specimen:
    """Build specimen ``name`` on a ``height`` x ``width`` pixel grid.

    Parameters
    ----------
    name : one of :data:`ALL_SPECIMENS` (:data:`SPECIMENS` or :data:`EXTRA_SPECIMENS`).
    height, width : image size in pixels.
    seed : seed of the random texture (the macro geometry is fixed; the chip's circuit pattern
        counts as texture).
    relief_um : if given, the macro height map is rescaled about its minimum so that it spans
        ``relief_um`` µm (slopes scale with it); by default each specimen has its natural size
        (screw 360 µm, letter ~170 µm, chip 180 µm, dome 200 µm, at the reference field).
    pixel_um : pixel size in µm; default :func:`default_pixel_um` (1024 µm field width).
        The specimen geometry scales with the field of view (relative to 1024 x 768 µm).
    textureless : None (default), True (the box :data:`DEFAULT_TEXTURELESS_BOX`) or a box
        (x0, y0, x1, y1) in fractions of the image: inside it, every material map takes its
        material's base value and the micro-relief is removed (see the module docstring).
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown specimen {name!r}; choose one of {', '.join(ALL_SPECIMENS)}")
    height, width = int(height), int(width)
    if height < 16 or width < 16:
        raise ValueError(f"image too small: {height} x {width} (at least 16 x 16)")
    p = float(default_pixel_um(width) if pixel_um is None else pixel_um)
    if not p > 0:
        raise ValueError(f"pixel_um must be > 0, got {p}")
    s = min(width * p / REFERENCE_FIELD_UM[0], height * p / REFERENCE_FIELD_UM[1])
    ss = np.random.SeedSequence([int(seed), 0x5BEC, ALL_SPECIMENS.index(name)])
    rng = np.random.default_rng(ss)
    X, Y = _grid(height, width, p)
    h, mask, maps, params = _BUILDERS[name](rng, X, Y, p, s)
    h = h.astype(np.float32)
    if relief_um is not None:
        if not relief_um > 0:
            raise ValueError(f"relief_um must be > 0, got {relief_um}")
        lo, hi = float(h.min()), float(h.max())
        h = (lo + (h - lo) * (relief_um / max(hi - lo, 1e-9))).astype(np.float32)
    patch = _textureless_box(textureless, (height, width))
    if patch is not None:
        # base (untextured) value of each pixel's material; no micro-relief: the patch is smooth
        base = np.array([MATERIALS[n][:3] for n in _MATERIAL_NAMES], dtype=np.float32)[maps.material]
        for k, arr in enumerate((maps.albedo, maps.specular, maps.roughness)):
            arr[patch] = base[..., k][patch]
        maps.relief[patch] = 0.0
        params = dict(params, textureless_box=DEFAULT_TEXTURELESS_BOX if textureless is True else
                      tuple(float(v) for v in textureless), textureless_fraction=float(patch.mean()))
    h = h + maps.relief
    params = dict(params, field_um=(width * p, height * p), scale=s, relief_um=relief_um)
    return Specimen(name=name, height_um=h.astype(np.float32), albedo=maps.albedo, specular=maps.specular,
                    roughness=maps.roughness, mask=np.asarray(mask, bool), pixel_um=p,
                    material=maps.material, params=params, textureless=patch)
