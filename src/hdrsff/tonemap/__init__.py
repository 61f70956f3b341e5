"""Tone mapping: HDR radiance stacks to the display images SFF measures focus on.

Public API:

* :data:`TONEMAPPERS` -- the registered operator names;
* :func:`tonemap_stack` -- tone-map a (P, H, W[, 3]) radiance stack with any operator;
* :func:`register`, :func:`get` -- the registry (:mod:`.registry` documents its fields:
  ``kind`` stack / frame / bracket, ``channels``, ``encoding``, ``absolute``, ``params``);
* :func:`local_tonemap`, :class:`StreamingLocal` -- FS-LTMO (``shared/spec/hdr.md`` section
  2.6), the default ``"local"`` operator, offline and streaming;
* helpers :func:`luminance`, :func:`guided_filter`, :func:`gamma_encode`.

Modules, lowest first (each imports only modules above it in this list):

* :mod:`.primitives` -- luminance, colour restoration, display encodings, the guided filter,
  stack statistics, synthetic brackets; imports nothing of the package;
* :mod:`._ht` -- HDR-Toolbox statistics shared by the global and local operators;
* :mod:`.registry` -- :func:`register`, :func:`get` and the dispatcher :func:`tonemap_stack`;
* the operator families, which register themselves on import: :mod:`.basic` (``none``: log
  radiance; it also re-exports the primitives), :mod:`.local` (``local``), :mod:`.global_ops`,
  :mod:`.local_ops` and :mod:`.fusion` (``mertens``).
"""
from __future__ import annotations

from . import primitives, registry  # noqa: F401
from . import basic, local, global_ops, local_ops, fusion  # noqa: F401  (register the operators)
from .basic import none_tonemap
from .primitives import gamma_encode, guided_filter, luminance, rec709_encode, restore_colour
from .local import LocalStats, StreamingLocal, fs_ltmo_decompose, local_tonemap
from .registry import DEFAULT, ToneMapper, get, register, tonemap_stack

TONEMAPPERS: tuple[str, ...] = registry.names()
"""Names of the registered tone-mapping operators (aliases such as ``fs-ltmo`` are accepted too)."""


__all__ = [
    "TONEMAPPERS", "DEFAULT", "tonemap_stack", "register", "get", "ToneMapper",
    "local_tonemap", "fs_ltmo_decompose", "LocalStats", "StreamingLocal", "none_tonemap",
    "luminance", "guided_filter", "gamma_encode", "rec709_encode", "restore_colour",
]
