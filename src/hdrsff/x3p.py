"""ISO 5436-2 / ISO 25178-72 X3P height maps: writer and reader.

X3P is the exchange format of areal surface metrology (MountainsMap, Gwyddion, openGPS, x3ptools,
the x3pio package, ...).  A file is a zip container with the standard layout::

    main.xml           the XML record (namespace http://www.opengps.eu/2008/ISO5436_2)
    md5checksum.hex    MD5 of main.xml, as md5sum writes it: "<hex digest> *main.xml"
    bindata/data.bin   the heights, binary, little-endian, x fastest

``main.xml`` holds four records (ISO 25178-72:2017, clause 5; element order as in its schema
``ISO5436_2.xsd``; only the root element is namespace-qualified):

* ``Record1``: ``Revision`` ("ISO5436 - 2000", the text of ISO 25178-72:2017 that every x3p
  reader knows), ``FeatureType`` ``SUR`` (a surface on a regular grid) and ``Axes``: ``CX`` and
  ``CY`` incremental (``AxisType`` ``I``) whose ``Increment`` is the pixel size **in metres**
  (x3p stores SI units), ``CZ`` absolute (``A``) with ``DataType`` ``D``, ``Increment`` 1 and
  ``Offset`` 0, so a stored number *is* the height in metres.
* ``Record2``: the metadata -- ``Date``, ``Creator``, ``Instrument`` (``Manufacturer``,
  ``Model``, ``Serial``, ``Version``), ``CalibrationDate``, ``ProbingSystem`` (``Type``,
  ``Identification``), ``Comment``.
* ``Record3``: ``MatrixDimension`` (``SizeX`` = width, ``SizeY`` = height, ``SizeZ`` = 1) and a
  ``DataLink`` to ``bindata/data.bin`` with its ``MD5ChecksumPointData``.
* ``Record4``: ``ChecksumFile`` naming ``md5checksum.hex``.

Choices (deliberate, documented here once):

* **float64 'D' heights in metres.**  The heights arrive as float32 micrometres.  Stored as
  float64 metres (``z_um * 1e-6``, one float64 rounding) they are read back exactly to float32
  (``z_m * 1e6`` is within 2^-52 relative of the float32 value, far inside half a float32 ulp).
  A float32 'F' axis in metres would itself round every value a second time and break the
  exact round trip; a float32 axis in micrometres with ``Increment`` 1e-6 would be exact too,
  but older readers ignore the increment of a floating-point axis and would show heights a
  million times too large.  'D' costs 8 bytes a point.
* **Invalid points are NaN** (the masked background and any non-finite height): the standard's
  rule for floating-point data when no ``ValidPointsLink`` is given, so no ``valid.bin`` is
  written.
* **y axis up.**  ISO 25178 uses a right-handed frame with z up; the first stored row is at
  y = 0 and y grows with the row index in the file, which viewers draw from the bottom up (the
  convention of ISO 25178-72:2017/Amd 1:2020 and x3ptools' ``x3p_flip_y`` note).  The image's
  row 0 is its *top*, so the file stores the image rows bottom first (``flipud``): a viewer
  shows the surface the right way up, not mirrored, and :func:`read_x3p` flips back.
* ``CalibrationDate`` is required by the schema of the "ISO5436 - 2000" revision; without a
  ``calibration_date`` in ``meta`` the creation date is written there (a schema placeholder,
  not a claim of calibration).

Writing is atomic (:func:`hdrsff.io.atomic_path`).  :func:`read_x3p` is our own reader for the
round trip; it also reads other writers' surfaces (integer 'I'/'L' axes with their increment and
offset, a ``ValidPointsLink`` bit mask, namespace-qualified or plain elements), but not the
``DataList`` (heights as XML text) variant nor point clouds.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import math
import re
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np

from .errors import HdrsffError, InputError
from .io import atomic_path

__all__ = ["write_x3p", "read_x3p", "X3P_NAMESPACE", "META_KEYS"]

#: Namespace of the root element ``ISO5436_2``.
X3P_NAMESPACE = "http://www.opengps.eu/2008/ISO5436_2"
_XSI = "http://www.w3.org/2001/XMLSchema-instance"
_REVISION = "ISO5436 - 2000"
_MAIN = "main.xml"
_DATA = "bindata/data.bin"
_CHECKSUM = "md5checksum.hex"
_UM_PER_M = 1e6
#: x3p DataType letters -> little-endian numpy dtypes.
_DTYPES = {"I": np.dtype("<i2"), "L": np.dtype("<i4"), "F": np.dtype("<f4"), "D": np.dtype("<f8")}
_PROBING_TYPES = ("Contacting", "NonContacting", "Software")

#: Keys accepted in ``meta`` by :func:`write_x3p` (and returned by :func:`read_x3p`).
META_KEYS = ("date", "creator", "manufacturer", "model", "serial", "version", "calibration_date",
             "probing_type", "probing_id", "comment")


# --------------------------------------------------------------------------------------------
# writer
# --------------------------------------------------------------------------------------------
def write_x3p(path, height_um, *, pixel_size_um: float = 1.0, mask=None, meta: dict | None = None) -> Path:
    """Write a height map as an ISO 5436-2 (ISO 25178-72) X3P file, atomically.

    Parameters
    ----------
    path : str or Path
        Destination, normally ``*.x3p``.
    height_um : (H, W) array_like of float
        Heights in micrometres on the image grid (row 0 = top of the image).  Stored as float64
        metres; non-finite values are stored as NaN (invalid points).
    pixel_size_um : float
        Pixel pitch in micrometres, the same along x and y; written as the ``Increment`` of the
        incremental CX and CY axes in metres.
    mask : (H, W) array_like of bool, optional
        Specimen mask (True / non-zero = valid).  Points outside it are stored as NaN.
    meta : dict, optional
        ``Record2`` fields, each optional (keys in :data:`META_KEYS`): ``date`` and
        ``calibration_date`` (:class:`datetime.datetime` or ISO 8601 text, a value without a
        time zone taken as UTC; ``date`` defaults to now, ``calibration_date`` to ``date``),
        ``creator`` (default ``"hdrsff"``), ``manufacturer``, ``model``, ``serial``,
        ``version`` (the instrument; defaults name the software), ``probing_type``
        (``"NonContacting"`` by default, or ``"Contacting"`` / ``"Software"``), ``probing_id``
        (e.g. the objective), ``comment`` (free text).  An unknown key is a ValueError.

    Returns
    -------
    Path
        ``path``.

    Notes
    -----
    Layout, axes, units and the y-axis orientation are described in the module docstring
    (ISO 25178-72:2017 clause 5 and its schema; data order "x fastest, then y, then z").
    """
    h = np.asarray(height_um)
    if h.ndim != 2 or h.shape[0] < 1 or h.shape[1] < 1:
        raise ValueError(f"write_x3p expects a non-empty (H, W) height map, got shape {h.shape}")
    if h.dtype.kind not in "fiu":
        raise TypeError(f"write_x3p expects real heights, not {h.dtype}")
    px = float(pixel_size_um)
    if not (math.isfinite(px) and px > 0):
        raise ValueError(f"pixel_size_um must be positive, got {pixel_size_um!r}")
    z_m = h.astype(np.float64) * (1.0 / _UM_PER_M)  # x * 1e-6: one rounding, float64
    z_m[~np.isfinite(z_m)] = np.nan
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != h.shape:
            raise ValueError(f"mask shape {m.shape} does not match the height map {h.shape}")
        z_m[m == 0] = np.nan
    # bottom row first (y up), x fastest, little-endian float64
    data = np.ascontiguousarray(z_m[::-1], dtype="<f8").tobytes()
    data_md5 = hashlib.md5(data, usedforsecurity=False).hexdigest()

    record2 = _record2(meta)
    main = _main_xml(width=h.shape[1], height=h.shape[0], increment_m=px / _UM_PER_M, record2=record2,
                     data_md5=data_md5)
    main_md5 = hashlib.md5(main, usedforsecurity=False).hexdigest()

    path = Path(path)
    with atomic_path(path) as tmp:
        try:
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
                zf.writestr(_MAIN, main)
                zf.writestr(_CHECKSUM, f"{main_md5} *{_MAIN}\n".encode("ascii"))
                zf.writestr(_DATA, data)
        except OSError as err:
            raise HdrsffError(f"{path}: cannot write ({err.strerror or err})") from None
    return path


def _text(parent: ET.Element, tag: str, text: str | None = None) -> ET.Element:
    el = ET.SubElement(parent, tag)
    if text is not None:
        el.text = text
    return el


def _real(x: float) -> str:
    return repr(float(x))  # shortest text that round-trips the float64 (xsd:double lexical form)


def _main_xml(*, width: int, height: int, increment_m: float, record2: dict, data_md5: str) -> bytes:
    root = ET.Element(f"{{{X3P_NAMESPACE}}}ISO5436_2")
    root.set(f"{{{_XSI}}}schemaLocation", f"{X3P_NAMESPACE} {X3P_NAMESPACE}/ISO5436_2.xsd")

    r1 = _text(root, "Record1")
    _text(r1, "Revision", _REVISION)
    _text(r1, "FeatureType", "SUR")
    axes = _text(r1, "Axes")
    for name, kind, dtype, inc in (("CX", "I", "D", increment_m), ("CY", "I", "D", increment_m),
                                   ("CZ", "A", "D", 1.0)):
        ax = _text(axes, name)
        _text(ax, "AxisType", kind)
        _text(ax, "DataType", dtype)
        _text(ax, "Increment", _real(inc))
        _text(ax, "Offset", _real(0.0))

    r2 = _text(root, "Record2")
    _text(r2, "Date", record2["date"])
    _text(r2, "Creator", record2["creator"])
    inst = _text(r2, "Instrument")
    for key, tag in (("manufacturer", "Manufacturer"), ("model", "Model"), ("serial", "Serial"),
                     ("version", "Version")):
        _text(inst, tag, record2[key])
    _text(r2, "CalibrationDate", record2["calibration_date"])
    probe = _text(r2, "ProbingSystem")
    _text(probe, "Type", record2["probing_type"])
    _text(probe, "Identification", record2["probing_id"])
    if record2["comment"]:
        _text(r2, "Comment", record2["comment"])

    r3 = _text(root, "Record3")
    dim = _text(r3, "MatrixDimension")
    _text(dim, "SizeX", str(int(width)))
    _text(dim, "SizeY", str(int(height)))
    _text(dim, "SizeZ", "1")
    link = _text(r3, "DataLink")
    _text(link, "PointDataLink", _DATA)
    _text(link, "MD5ChecksumPointData", data_md5)

    r4 = _text(root, "Record4")
    _text(r4, "ChecksumFile", _CHECKSUM)

    ET.register_namespace("p", X3P_NAMESPACE)
    ET.register_namespace("xsi", _XSI)
    ET.indent(root, space="  ")
    body = ET.tostring(root, encoding="unicode")
    return ('<?xml version="1.0" encoding="UTF-8"?>\n' + body + "\n").encode("utf-8")


def _token(value) -> str:
    """xsd:token: no line breaks or tabs, single spaces, no leading or trailing space."""
    if not isinstance(value, str):
        value = str(value)
    return " ".join(value.split())


def _datetime(value, what: str) -> str:
    """xsd:dateTime with a time zone: a datetime (naive = UTC) or ISO 8601 text."""
    if isinstance(value, str):
        try:
            value = _dt.datetime.fromisoformat(value.strip())
        except ValueError:
            raise ValueError(f"meta[{what!r}] is not an ISO 8601 date and time: {value!r}") from None
    elif isinstance(value, _dt.date) and not isinstance(value, _dt.datetime):
        value = _dt.datetime(value.year, value.month, value.day)
    if not isinstance(value, _dt.datetime):
        raise TypeError(f"meta[{what!r}] must be a datetime or ISO 8601 text, not {type(value).__name__}")
    if value.utcoffset() is None:
        value = value.replace(tzinfo=_dt.timezone.utc)
    return value.isoformat(timespec="milliseconds")


def _record2(meta: dict | None) -> dict:
    from ._version import __version__

    meta = dict(meta or {})
    unknown = sorted(set(meta) - set(META_KEYS))
    if unknown:
        raise ValueError(f"write_x3p: unknown meta key(s) {unknown}; accepted: {', '.join(META_KEYS)}")
    now = _dt.datetime.now(_dt.timezone.utc)
    date = _datetime(meta.get("date") or now, "date")
    cal = meta.get("calibration_date")
    probing = _token(meta.get("probing_type") or "NonContacting")
    if probing not in _PROBING_TYPES:
        raise ValueError(f"meta['probing_type'] must be one of {_PROBING_TYPES}, got {probing!r}")
    comment = meta.get("comment")
    if comment is not None:
        comment = str(comment)
        if re.search(r"[\x00-\x08\x0b\x0c\x0e-\x1f]", comment):
            raise ValueError("meta['comment'] holds control characters that XML cannot carry")
    return {
        "date": date,
        "creator": _token(meta.get("creator") or "hdrsff"),
        "manufacturer": _token(meta.get("manufacturer") or "unknown"),
        "model": _token(meta.get("model") or "optical microscope, shape from focus"),
        "serial": _token(meta.get("serial") or "unknown"),
        "version": _token(meta.get("version") or f"hdrsff {__version__}"),
        "calibration_date": date if cal is None else _datetime(cal, "calibration_date"),
        "probing_type": probing,
        "probing_id": _token(meta.get("probing_id") or f"shape from focus, hdrsff {__version__}"),
        "comment": comment,
    }


# --------------------------------------------------------------------------------------------
# reader
# --------------------------------------------------------------------------------------------
def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _child(el: ET.Element | None, name: str) -> ET.Element | None:
    if el is None:
        return None
    for c in el:
        if _local(c.tag) == name:
            return c
    return None


def _find(el: ET.Element | None, *names: str) -> ET.Element | None:
    for name in names:
        el = _child(el, name)
    return el


def _get(el: ET.Element | None, *names: str, default: str | None = None) -> str | None:
    found = _find(el, *names)
    if found is None or found.text is None:
        return default
    return found.text.strip()


def read_x3p(path) -> tuple[np.ndarray, float, dict]:
    """Read an X3P surface written by :func:`write_x3p` (or another writer's regular-grid surface).

    Parameters
    ----------
    path : str or Path
        The ``.x3p`` file.

    Returns
    -------
    height_um : (H, W) float32 ndarray
        Heights in micrometres on the image grid (row 0 = top: the file's bottom-first rows are
        flipped back, see the module docstring); invalid points are NaN.
    pixel_size_um : float
        The CX increment in micrometres, rounded to 15 significant digits (so a pitch written as
        a decimal, e.g. 0.65 um, comes back as that decimal despite the metre conversion).
    meta : dict
        The ``Record2`` fields under the keys of :data:`META_KEYS` (text as stored; absent ones
        omitted), plus ``revision``, ``pixel_size_x_um``, ``pixel_size_y_um``, ``offset_um``
        (x, y, z offsets of the axes).

    Raises
    ------
    InputError
        When the file is not a readable zip, lacks ``main.xml`` or its data file, is not a
        binary regular-grid surface, or a stored MD5 checksum (of ``main.xml`` or of the data)
        does not match.  The z values are converted as ``value * Increment + Offset`` metres.
    """
    path = Path(path)
    try:
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (OSError, zipfile.BadZipFile) as err:
        raise InputError(path, f"not an x3p file (not a readable zip: {err})") from None
    with zf:
        names = set(zf.namelist())

        def member(name: str) -> bytes:
            name = name.replace("\\", "/")
            if name.startswith("./"):
                name = name[2:]
            if name not in names:
                raise InputError(path, f"x3p container lacks {name!r}")
            return zf.read(name)

        main = member(_MAIN)
        try:
            root = ET.fromstring(main)
        except ET.ParseError as err:
            raise InputError(path, f"main.xml is not XML ({err})") from None
        if _local(root.tag) != "ISO5436_2":
            raise InputError(path, f"main.xml root is {_local(root.tag)!r}, not ISO5436_2")

        checksum_file = _get(root, "Record4", "ChecksumFile")
        if checksum_file and checksum_file.replace("\\", "/") in names:
            stated = zf.read(checksum_file.replace("\\", "/")).decode("ascii", "replace").split()
            if stated and re.fullmatch(r"[0-9a-fA-F]{32}", stated[0]):
                if stated[0].lower() != hashlib.md5(main, usedforsecurity=False).hexdigest():
                    raise InputError(path, "MD5 checksum of main.xml does not match md5checksum.hex")

        r1 = _child(root, "Record1")
        if r1 is None:
            raise InputError(path, "main.xml has no Record1")
        feature = _get(r1, "FeatureType", default="SUR")
        if feature not in ("SUR", "PRF"):
            raise InputError(path, f"FeatureType {feature!r} is not a surface (SUR)")
        axes = {}
        for name in ("CX", "CY", "CZ"):
            ax = _find(r1, "Axes", name)
            if ax is None:
                raise InputError(path, f"main.xml has no axis {name}")
            try:
                axes[name] = {
                    "type": _get(ax, "AxisType", default="I"),
                    "dtype": _get(ax, "DataType", default="D"),
                    "inc": float(_get(ax, "Increment", default="1") or 1.0),
                    "off": float(_get(ax, "Offset", default="0") or 0.0),
                }
            except ValueError as err:
                raise InputError(path, f"axis {name}: {err}") from None
        if axes["CX"]["type"] != "I" or axes["CY"]["type"] != "I":
            raise InputError(path, "only surfaces with incremental CX and CY axes are supported")
        if axes["CZ"]["type"] != "A" or axes["CZ"]["dtype"] not in _DTYPES:
            raise InputError(path, f"CZ must be an absolute axis of type I, L, F or D, "
                                   f"got {axes['CZ']['type']!r} {axes['CZ']['dtype']!r}")

        r3 = _child(root, "Record3")
        try:
            sx, sy, sz = (int(_get(r3, "MatrixDimension", k, default="")) for k in ("SizeX", "SizeY", "SizeZ"))
        except ValueError:
            raise InputError(path, "Record3 has no valid MatrixDimension") from None
        if sz != 1:
            raise InputError(path, f"SizeZ = {sz}: only single-layer surfaces are supported")
        link = _find(r3, "DataLink")
        if link is None:
            raise InputError(path, "Record3 has no DataLink (XML DataList surfaces are not supported)")
        data_name = _get(link, "PointDataLink")
        if not data_name:
            raise InputError(path, "DataLink has no PointDataLink")
        data = member(data_name)
        dt = _DTYPES[axes["CZ"]["dtype"]]
        if len(data) != sx * sy * dt.itemsize:
            raise InputError(path, f"{data_name} holds {len(data)} bytes, expected {sx} x {sy} x {dt.itemsize}")
        md5 = _get(link, "MD5ChecksumPointData")
        if md5 and re.fullmatch(r"[0-9a-fA-F]{32}", md5):
            if md5.lower() != hashlib.md5(data, usedforsecurity=False).hexdigest():
                raise InputError(path, f"MD5 checksum of {data_name} does not match main.xml")
        raw = np.frombuffer(data, dtype=dt).reshape(sy, sx)
        z_m = raw.astype(np.float64) * axes["CZ"]["inc"] + axes["CZ"]["off"]
        valid_name = _get(link, "ValidPointsLink")
        if valid_name:
            bits = np.frombuffer(member(valid_name), dtype=np.uint8)
            valid = np.unpackbits(bits, bitorder="little")[: sx * sy]
            if valid.size != sx * sy:
                raise InputError(path, f"{valid_name} is too short for {sx} x {sy} points")
            z_m[valid.reshape(sy, sx) == 0] = np.nan
        z_m[~np.isfinite(z_m)] = np.nan

    height_um = (z_m[::-1] * _UM_PER_M).astype(np.float32)
    px_x = float(f"{axes['CX']['inc'] * _UM_PER_M:.15g}")
    px_y = float(f"{axes['CY']['inc'] * _UM_PER_M:.15g}")
    meta: dict = {"revision": _get(r1, "Revision", default="")}
    r2 = _child(root, "Record2")
    for key, names_ in (("date", ("Date",)), ("creator", ("Creator",)),
                        ("manufacturer", ("Instrument", "Manufacturer")), ("model", ("Instrument", "Model")),
                        ("serial", ("Instrument", "Serial")), ("version", ("Instrument", "Version")),
                        ("calibration_date", ("CalibrationDate",)), ("probing_type", ("ProbingSystem", "Type")),
                        ("probing_id", ("ProbingSystem", "Identification")), ("comment", ("Comment",))):
        value = _get(r2, *names_)
        if value is not None:
            meta[key] = value
    meta["pixel_size_x_um"] = px_x
    meta["pixel_size_y_um"] = px_y
    meta["offset_um"] = tuple(float(f"{axes[n]['off'] * _UM_PER_M:.15g}") for n in ("CX", "CY", "CZ"))
    return height_um, px_x, meta
