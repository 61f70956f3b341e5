"""Named "widened" acquisition settings: what users acquire beyond the simulator's defaults.

:func:`cases` returns the settings as keyword arguments of :func:`~.acquire.simulate`; each case
changes one thing against the default acquisition (5 exposures 2 stops apart, sRGB-gamma 8-bit
camera without pedestal, coaxial light, Gaussian defocus, textured everywhere, no vignetting):

==================  ==============================================================================
bracket4_3stops     4 exposures 3 stops apart (a sparser bracket spanning 9 stops)
s_curve_black       S-shaped response (logistic in log exposure) above a 12 DN black level
ring_light          ring light at 35° instead of coaxial light: flat polished parts go dark,
                    slopes of ~17° light up
pillbox             uniform-disc (geometric optics) defocus PSF instead of the Gaussian
textureless         a textureless patch (box :data:`~.specimens.DEFAULT_TEXTURELESS_BOX`)
vignette_prnu       cos^4 vignetting (corners at 60 %) and 1 % pixel gain non-uniformity
------------------  ------------------------------------------------------------------------------
(``extra=True``)
bracket7_1stop      7 exposures 1 stop apart (a dense bracket spanning 6 stops)
knee_black          linear response with a knee, 8 DN black level
linear16            16-bit linear raw-like output with a 256 DN pedestal
==================  ==============================================================================

Every case works in both modes: ``mode="bracket"`` (HDR-SFF) and ``mode="auto"`` (plain SFF, one
auto-exposed frame per slice), which with the same seed see the same specimen, radiance and pixel
gain. :func:`simulate_case` builds one of them; :func:`write_case` writes both.

>>> from hdrsff.simulate import cases, write_case
>>> for name in cases():                                                  # doctest: +SKIP
...     hdr, plain = write_case(name, "screw", f"out/{name}/screw", height=384, width=512)
"""
from __future__ import annotations

from pathlib import Path

from .acquire import Acquisition, simulate, write_acquisition

__all__ = ["CASES", "EXTRA_CASES", "cases", "simulate_case", "write_case"]

CASES: dict[str, dict] = {
    "bracket4_3stops": dict(n_exposures=4, stops=3.0),
    "s_curve_black": dict(response="s_curve", black_level=12.0),
    "ring_light": dict(light="ring", ring_angle_deg=35.0),
    "pillbox": dict(psf="pillbox"),
    "textureless": dict(textureless=True),
    "vignette_prnu": dict(vignetting=0.4, prnu=0.01),
}
"""The widened settings by name (see the module docstring); use :func:`cases` for a copy."""

EXTRA_CASES: dict[str, dict] = {
    "bracket7_1stop": dict(n_exposures=7, stops=1.0),
    "knee_black": dict(response="knee", black_level=8.0),
    "linear16": dict(response="linear", bits=16, black_level=256.0),
}
"""Further settings, returned by ``cases(extra=True)``."""


def cases(extra: bool = False) -> dict[str, dict]:
    """The named widened acquisition settings: ``{name: simulate keyword arguments}``, a fresh copy.

    ``bracket4_3stops``, ``s_curve_black``, ``ring_light``, ``pillbox``, ``textureless`` and
    ``vignette_prnu``; with ``extra`` also ``bracket7_1stop``, ``knee_black`` and ``linear16``.
    Pass one to :func:`~.acquire.simulate` as ``simulate(specimen, mode=..., **cases()[name])``;
    ``mode="bracket"`` gives the HDR acquisition and ``mode="auto"`` its plain-SFF counterpart.
    """
    chosen = {**CASES, **EXTRA_CASES} if extra else CASES
    return {k: dict(v) for k, v in chosen.items()}


def simulate_case(case: str, specimen: str = "screw", *, mode: str = "bracket", **kw) -> Acquisition:
    """Simulate ``specimen`` under the named ``case`` (a key of :func:`cases`) in ``mode``
    (``"bracket"``: HDR-SFF, ``"auto"``: plain SFF); ``kw`` (size, seed, slices ...) go to
    :func:`~.acquire.simulate` and may not repeat the case's own settings."""
    every = cases(extra=True)
    if case not in every:
        raise ValueError(f"unknown case {case!r}; choose one of {', '.join(every)}")
    settings = every[case]
    clash = sorted(set(settings) & set(kw))
    if clash:
        raise ValueError(f"case {case!r} sets {', '.join(clash)} itself")
    return simulate(specimen, mode=mode, **settings, **kw)


def write_case(case: str, specimen: str, out_dir, *, overwrite: bool = False, **kw) -> tuple[Path, Path]:
    """Write both acquisitions of a case: ``out_dir/hdr`` (the bracket) and ``out_dir/plain`` (one
    auto-exposed frame per slice), each with its ``manifest.csv`` and ``truth/``
    (:func:`~.acquire.write_acquisition`). Returns the two manifest paths (hdr, plain)."""
    out = Path(out_dir)
    paths = []
    for mode, sub in (("bracket", "hdr"), ("auto", "plain")):
        acq = simulate_case(case, specimen, mode=mode, **kw)
        paths.append(write_acquisition(acq, out / sub, overwrite=overwrite) / "manifest.csv")
        del acq
    return paths[0], paths[1]
