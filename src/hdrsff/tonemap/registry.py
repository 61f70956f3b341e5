"""The tone-mapping registry and the stack dispatcher :func:`tonemap_stack`.

Every operator is a function registered under a lower-case name (hyphens, e.g. ``"local"``,
``"reinhard-bilateral"``, ``"ward-global"``) with :func:`register`.  The registry records how the
operator must be called, so that :func:`tonemap_stack` can treat all of Table 2 of the paper
alike:

``kind``
    * ``"stack"`` -- statistics over the whole focal stack: ``func(x, *, mask=..., **params)``
      with ``x`` of shape (P, H, W) (or (P, H, W, 3), see ``channels``);
    * ``"frame"`` -- per-slice statistics (most HDR-Toolbox operators): ``func(x, **params)``
      with ``x`` one slice (H, W) (or (H, W, 3)); :func:`tonemap_stack` calls it slice by slice;
    * ``"bracket"`` -- works on the LDR exposure bracket itself rather than on radiance
      (Mertens exposure fusion): ``func(brackets, exposures_s, **params)`` with ``brackets``
      (P, E, H, W[, 3]) and ``exposures_s`` (P, E) in seconds, returning (P, H, W[, 3]).
``channels``
    * ``"luminance"`` -- ``func`` receives luminance ``L`` and returns the new *linear*
      luminance ``Y``; colour is put back by the dispatcher as ``Y (C/L)^s``
      (``shared/spec/hdr.md`` section 2.1);
    * ``"colour"`` -- ``func`` receives the radiance as given and handles colour itself.
``encoding``
    ``"gamma"`` (the output is linear; ``V = Y^(1/2.2)``), ``"rec709"`` (HT ``GammaDrago``) or
    ``"display"`` (already display-encoded).  :func:`tonemap_stack` can override it, because the
    paper does not say which encoding its Table 2 used (spec section 2.1).
``absolute``
    The operator assumes luminance in cd/m^2 (Ashikhmin, Ferwerda, Tumblin-Rushmeier, Ward):
    the dispatcher multiplies the relative radiance by ``radiance_scale`` first.

If ``func`` has a ``mask`` parameter it receives the foreground mask (statistics over the
specimen only, spec section 4.3); operators without one ignore it.  The remaining keyword-only
parameters with defaults are the operator's ``params``: :func:`tonemap_stack` passes user
keyword arguments through and rejects unknown ones.
"""
from __future__ import annotations

import inspect
import warnings
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Callable, Mapping

import numpy as np

from .primitives import as_mask, encode, luminance, restore_colour, synthesize_brackets

KINDS = ("stack", "frame", "bracket")
CHANNELS = ("luminance", "colour")
ENCODINGS = ("gamma", "rec709", "display")
DEFAULT = "local"


@dataclass(frozen=True)
class ToneMapper:
    """One registered tone-mapping operator (see the module docstring for the fields)."""

    name: str
    func: Callable[..., np.ndarray]
    kind: str
    channels: str
    encoding: str
    absolute: bool
    family: str
    summary: str
    params: Mapping[str, Any]
    uses_mask: bool
    aliases: tuple[str, ...] = field(default=())


_REGISTRY: dict[str, ToneMapper] = {}
_ALIASES: dict[str, str] = {}


def _key(name: str) -> str:
    return str(name).strip().lower().replace("_", "-").replace(" ", "-")


def _signature_params(func) -> tuple[dict[str, Any], bool]:
    sig = inspect.signature(func)
    params: dict[str, Any] = {}
    uses_mask = False
    for p in sig.parameters.values():
        if p.name == "mask":
            uses_mask = True
        elif p.kind is inspect.Parameter.KEYWORD_ONLY:
            if p.default is inspect.Parameter.empty:
                raise ValueError(f"{func.__name__}: keyword-only parameter {p.name!r} needs a default")
            params[p.name] = p.default
    return params, uses_mask


def register(name: str, *, kind: str = "stack", channels: str = "luminance", encoding: str = "gamma",
             absolute: bool = False, family: str = "", aliases: tuple[str, ...] = ()):
    """Decorator: register ``func`` as tone-mapping operator ``name``.

    Parameters
    ----------
    name : str
        Registered name (normalised to lower case, ``_`` -> ``-``).
    kind : {"stack", "frame", "bracket"}
        How statistics are taken and how ``func`` is called (module docstring).
    channels : {"luminance", "colour"}
        Whether ``func`` maps luminance (colour restored by the dispatcher) or handles colour.
    encoding : {"gamma", "rec709", "display"}
        Default display encoding of the operator's output.
    absolute : bool
        True where the operator needs absolute luminance (cd/m^2).
    family : str
        The module / family it belongs to (``"local"``, ``"basic"``, ...).
    aliases : tuple of str
        Other accepted names (e.g. the HDR-Toolbox function name).

    The first line of the function's docstring becomes the operator's ``summary``; its
    keyword-only parameters (all with defaults) become ``params``.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    if channels not in CHANNELS:
        raise ValueError(f"channels must be one of {CHANNELS}, not {channels!r}")
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {ENCODINGS}, not {encoding!r}")

    def deco(func):
        key = _key(name)
        if key in _REGISTRY or key in _ALIASES:
            raise ValueError(f"tone mapper {key!r} registered twice")
        params, uses_mask = _signature_params(func)
        doc = (func.__doc__ or "").strip().splitlines()
        alias_keys = tuple(_key(a) for a in aliases)
        for a in alias_keys:
            if a in _REGISTRY or a in _ALIASES:
                raise ValueError(f"tone-mapper alias {a!r} already taken")
        _REGISTRY[key] = ToneMapper(key, func, kind, channels, encoding, bool(absolute), family,
                                    doc[0] if doc else "", MappingProxyType(params), uses_mask, alias_keys)
        for a in alias_keys:
            _ALIASES[a] = key
        return func

    return deco


def unregister(name: str) -> None:
    """Remove an operator and its aliases (for tests and plug-ins); unknown names raise KeyError."""
    entry = get(name)
    del _REGISTRY[entry.name]
    for a in entry.aliases:
        _ALIASES.pop(a, None)


def get(name: str) -> ToneMapper:
    """The operator called ``name`` (case-insensitive, ``_`` = ``-``, aliases resolved).

    Raises
    ------
    KeyError
        For an unknown name; the message lists the known names.
    """
    key = _key(name)
    key = _ALIASES.get(key, key)
    try:
        return _REGISTRY[key]
    except KeyError:
        raise KeyError(f"unknown tone mapper {name!r}; known: {', '.join(names())}") from None


def names() -> tuple[str, ...]:
    """Registered operator names (not aliases), sorted."""
    return tuple(sorted(_REGISTRY))


def all_names() -> tuple[str, ...]:
    """Registered names and aliases, sorted."""
    return tuple(sorted(set(_REGISTRY) | set(_ALIASES)))


# --------------------------------------------------------------------------------------------
# The dispatcher
# --------------------------------------------------------------------------------------------
def _check_radiance(radiance) -> np.ndarray:
    rad = np.asarray(radiance)
    if not (rad.ndim == 3 or (rad.ndim == 4 and rad.shape[-1] == 3)):
        raise ValueError(f"radiance must be a (P, H, W) or (P, H, W, 3) stack, got shape {rad.shape}")
    if rad.shape[0] < 1 or rad.shape[1] < 1 or rad.shape[2] < 1:
        raise ValueError(f"radiance stack is empty: shape {rad.shape}")
    rad = np.ascontiguousarray(rad, dtype=np.float32)
    if not np.isfinite(rad).all():
        raise ValueError("radiance contains NaN or infinite values")
    return np.maximum(rad, 0) if (rad < 0).any() else rad  # never modify the caller's array


def _check_output(out, shape, name) -> np.ndarray:
    out = np.asarray(out, dtype=np.float32)
    if out.shape != tuple(shape):
        raise RuntimeError(f"tone mapper {name!r} returned shape {out.shape}, expected {tuple(shape)}")
    return out


def tonemap_stack(radiance, name: str = DEFAULT, *, mask=None, brackets=None, exposures_s=None,
                  encoding: str | None = None, display_gamma: float = 2.2, saturation: float = 1.0,
                  radiance_scale: float | None = None, **params) -> np.ndarray:
    """Tone-map a focal stack of HDR radiance maps into the display images SFF measures focus on.

    Parameters
    ----------
    radiance : ndarray, (P, H, W) or (P, H, W, 3)
        Relative radiance, one merged HDR map per slice (any global scale).  Negative values
        (noise) are clipped to 0; NaN or infinity is an error.  May be ``None`` for a
        ``"bracket"`` operator.
    name : str
        A registered operator (:data:`hdrsff.tonemap.TONEMAPPERS`); default ``"local"``
        (FS-LTMO, ``shared/spec/hdr.md`` section 2.6).
    mask : ndarray of bool, (H, W) or (P, H, W), optional
        Specimen (foreground) mask: operators that take statistics use only these pixels.
    brackets : ndarray, (P, E, H, W[, 3]), optional
        The LDR exposure brackets (values in [0, 1] or uint8), for ``"bracket"`` operators.
    exposures_s : array_like, (E,) or (P, E), optional
        Exposure times of ``brackets`` in seconds.
    encoding : {"gamma", "rec709", "display"}, optional
        Override the operator's display encoding.
    display_gamma : float
        Gamma of the ``"gamma"`` encoding (``V = Y^(1/display_gamma)``); 2.2 as HT ``GammaTMO``
        and FS-LTMO step 7.
    saturation : float
        Colour exponent ``s`` of ``out_c = Y (C_c/L)^s`` for luminance operators (1: keep
        colour ratios, as HT and FS-LTMO).
    radiance_scale : float, optional
        cd/m^2 per unit of relative radiance, for operators registered ``absolute=True``.  When
        omitted those operators see the relative radiance as if it were cd/m^2, with a warning.
    **params
        The operator's own parameters (``get(name).params`` lists them with their defaults).

    Returns
    -------
    V : ndarray, float32, (P, H, W) or (P, H, W, 3), display values in [0, 1], not quantised.
    """
    entry = get(name)
    unknown = sorted(set(params) - set(entry.params))
    if unknown:
        raise TypeError(f"tone mapper {entry.name!r} has no parameter(s) {', '.join(unknown)}; "
                        f"its parameters: {', '.join(entry.params) or '(none)'}")
    enc = entry.encoding if encoding is None else encoding
    if enc not in ENCODINGS:
        raise ValueError(f"unknown encoding {enc!r}; known: {', '.join(ENCODINGS)}")

    if entry.kind == "bracket":
        if brackets is None and radiance is not None:
            # radiance only: synthesise each slice's bracket (1 f-stop apart, gamma 2.2), as HT's MertensTMO does
            brackets, t_syn = synthesize_brackets(_check_radiance(radiance))
            exposures_s = np.broadcast_to(np.asarray(t_syn, np.float64), np.asarray(brackets).shape[:2])
        if brackets is None or exposures_s is None:
            raise ValueError(f"tone mapper {entry.name!r} fuses the exposure brackets: "
                             "pass brackets= and exposures_s=")
        br = np.asarray(brackets)
        if br.ndim not in (4, 5) or (br.ndim == 5 and br.shape[-1] != 3):
            raise ValueError(f"brackets must be (P, E, H, W) or (P, E, H, W, 3), got shape {br.shape}")
        t = np.asarray(exposures_s, dtype=np.float64)
        t = np.broadcast_to(t, br.shape[:2]) if t.ndim <= 1 else t
        if t.shape != br.shape[:2]:
            raise ValueError(f"exposures_s of shape {t.shape} does not match brackets {br.shape[:2]}")
        if not (np.isfinite(t).all() and (t > 0).all()):
            raise ValueError("exposures_s must be finite and positive (seconds)")
        out_shape = (br.shape[0],) + br.shape[2:]
        kw = dict(params)
        if entry.uses_mask:
            kw["mask"] = as_mask(mask, out_shape[:3])
        out = _check_output(entry.func(br, t, **kw), out_shape, entry.name)
        return encode(out, enc, display_gamma)

    rad = _check_radiance(radiance)
    if entry.absolute:
        if radiance_scale is None:
            warnings.warn(f"tone mapper {entry.name!r} expects absolute luminance (cd/m^2) but no radiance_scale "
                          "was given; the relative radiance is used as cd/m^2", UserWarning, stacklevel=2)
        else:
            if not (np.isfinite(radiance_scale) and radiance_scale > 0):
                raise ValueError(f"radiance_scale must be positive, got {radiance_scale}")
            rad = rad * np.float32(radiance_scale)
    colour = rad.ndim == 4
    lum = luminance(rad, colour=True) if colour else rad
    m = as_mask(mask, lum.shape)
    x = lum if entry.channels == "luminance" else rad

    if entry.kind == "stack":
        kw = dict(params)
        if entry.uses_mask:
            kw["mask"] = m
        out = _check_output(entry.func(x, **kw), x.shape, entry.name)
    else:  # frame: statistics per slice
        out = np.empty(x.shape, np.float32)
        for k in range(x.shape[0]):
            kw = dict(params)
            if entry.uses_mask:
                kw["mask"] = None if m is None else (m if m.ndim == 2 else m[k])
            out[k] = _check_output(entry.func(x[k], **kw), x.shape[1:], entry.name)

    if colour and entry.channels == "luminance":
        out = restore_colour(rad, lum, out, saturation)
    return encode(out, enc, display_gamma)
