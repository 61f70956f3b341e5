"""The log-slope calibration: :func:`calibrate_slope`.

Debevec & Malik's system (:mod:`hdrsff.response.debevec`) with the curve parametrised by its log slope
as a smooth P-spline (:mod:`hdrsff.response.logslope`), for brackets whose exposures barely overlap.
"""
from __future__ import annotations

from .curve import Response
from .debevec import calibrate_debevec


def calibrate_slope(stacks, exposures_s, **kw) -> Response:
    """:func:`calibrate_debevec` with ``model="slope"``: the curve's log slope as a smooth spline.

    For brackets whose exposures barely overlap (3 stops apart), where Debevec's curve waves with
    the bracket spacing; not for cameras whose response has a sharp knee (see ``docs/response.md``).
    """
    resp = calibrate_debevec(stacks, exposures_s, model="slope", **kw)
    resp.method = "slope"
    return resp


def calibrate_auto(stacks, exposures_s, **kw) -> Response:
    """:func:`calibrate_debevec` with ``model="auto"``: the log-slope curve where it fits the data, else
    Debevec's (:data:`hdrsff.response.debevec.LACK_OF_FIT`); ``Response.method`` says which."""
    return calibrate_debevec(stacks, exposures_s, model="auto", **kw)
