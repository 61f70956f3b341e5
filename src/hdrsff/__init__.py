"""hdrsff: HDR shape-from-focus for optical microscopy.

The reconstruction is a list of small stages (:mod:`hdrsff.stages`; the stream's in
:mod:`hdrsff.stream`) run by one runner (:mod:`hdrsff.runner`), each stage calling modules of
pure functions over numpy arrays: :mod:`hdrsff.io` (stacks in), :mod:`hdrsff.response`,
:mod:`hdrsff.merge`, :mod:`hdrsff.align`, :mod:`hdrsff.tonemap`, :mod:`hdrsff.focus` (focus
measures, the depth estimate), :mod:`hdrsff.fusion`, :mod:`hdrsff.segment`, and
:mod:`hdrsff.outputs` (the result files).  :func:`reconstruct` (:mod:`hdrsff.pipeline`) runs them
all, with :class:`hdrsff.options.ReconstructOptions`.
"""
from __future__ import annotations

from ._version import __version__

__all__ = ["__version__", "reconstruct"]


def __getattr__(name):  # lazy: keep `import hdrsff` cheap for the CLI
    if name == "reconstruct":
        from .pipeline import reconstruct

        return reconstruct
    raise AttributeError(name)
