"""Mesh input and output
=====================

:func:`read_mesh` turns a surface file into a :class:`~bofr_core.mesh.Mesh`
plus a :class:`ValidationReport`; :func:`write_mesh` writes one back.

Reading rules (units are millimetres):

* STL is a triangle soup: exactly coincident vertices are merged, in order of
  first occurrence.
* OFF, PLY, OBJ, VTK (legacy) and VTP keep the file's vertices *exactly* and in
  file order, so that every per-vertex result traces back to an input vertex.
  Unreferenced vertices are kept for the same reason.
* Polygons are fan-triangulated; degenerate and duplicate faces are dropped;
  every repair is reported as a warning.
* Bad input never crashes, hangs or exhausts memory: only regular files are
  opened; every count a header declares is checked against the bytes the file
  has before anything is allocated; the content decides the format (a PLY
  named ``.stl`` is read as PLY, with a warning); and anything that makes the
  file unusable raises :class:`~bofr_core.errors.InputError` naming the file,
  the line or byte where it can, what is wrong and what to do.

Writing is atomic (temporary file in the same directory + ``os.replace``), so
an interrupted write never leaves a half-written result in place.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..mesh import Mesh
from ._common import (MAX_COORD_MM, MAX_FILE_BYTES, MAX_SIZE_MM, MIN_SIZE_MM, READ_FORMATS,
                      WRITE_FORMATS, PathLike, ValidationReport)
from ._off_obj import _read_obj, _read_off
from ._ply import _read_ply
from ._source import EXTENSIONS, FORMAT_NAMES, _check_regular, _not_a_mesh, _read_bytes, _sniff, _stat
from ._stl import _is_binary_stl, _read_stl
from ._validate import _assemble
from ._vtk import _read_vtk
from ._vtp import _read_vtp
from ._write import write_mesh
from ._points import POINT_FORMATS, is_point_cloud, read_points, write_points  # point-cloud scans

__all__ = ["read_mesh", "write_mesh", "ValidationReport", "READ_FORMATS", "WRITE_FORMATS",
           "MIN_SIZE_MM", "MAX_SIZE_MM", "MAX_COORD_MM", "MAX_FILE_BYTES",
           "POINT_FORMATS", "is_point_cloud", "read_points", "write_points"]

_READERS = {"stl": _read_stl, "off": _read_off, "ply": _read_ply, "obj": _read_obj,
            "vtk": _read_vtk, "vtp": _read_vtp}


def read_mesh(path: PathLike) -> tuple[Mesh, ValidationReport]:
    """Read a triangulated surface in mm.

    Parameters
    ----------
    path : str or Path
        ``.stl`` (ASCII/binary), ``.off``, ``.ply`` (ASCII/binary), ``.obj``,
        ``.vtk`` (legacy POLYDATA or UNSTRUCTURED_GRID) or ``.vtp``. Content
        of one of these formats behind another of the extensions is read as
        what it is, with a warning.

    Returns
    -------
    mesh : Mesh
        Vertices (n, 3) float64, faces (m, 3) int64, ``name`` = file stem and
        ``point_data`` (arrays of shape (n,) or (n, 3)) found in PLY/VTK/VTP.
    report : ValidationReport

    Raises
    ------
    InputError
        Missing, unreadable or non-regular file (folder, FIFO, device), unknown
        extension, content that is not a mesh, malformed or truncated content,
        counts the file cannot hold, no vertices, no faces, non-finite or absurd
        coordinates, face indices out of range.
    """
    p = Path(path)
    st = _stat(p)
    _check_regular(p, st)  # before opening: a FIFO would block, /dev/zero never ends
    ext = p.suffix.lower()
    if ext not in READ_FORMATS:
        raise InputError(f"{p}: unknown mesh format '{p.suffix or '(no extension)'}'; "
                         f"BOFR reads {', '.join(READ_FORMATS)}: export the surface in one of them")
    data = _read_bytes(p, st)
    if not data.strip():
        raise InputError(f"{p}: the file is empty ({len(data)} bytes{', all blank' if data else ''}): "
                         "no vertices; export the mesh again")
    fmt = ext[1:]
    found = None if fmt == "stl" and _is_binary_stl(data) else _sniff(data)
    if found is not None and found.startswith(("!", "vtkxml:")):
        raise _not_a_mesh(p, found)
    if found is None or found == fmt:
        return _parse(p, data, fmt)
    name = FORMAT_NAMES[found]
    try:
        mesh, report = _parse(p, data, found)
    except InputError as e:
        rest = str(e)[len(str(p)):] if str(e).startswith(str(p)) else f": {e}"
        raise InputError(f"{p} (a {name} file named {p.suffix}){rest}") from None
    report.warnings.insert(0, f"this is a {name} file named {p.suffix}: it was read as {name}; "
                              f"rename it to {EXTENSIONS[found]}")
    return mesh, report


def _parse(p: Path, data: bytes, fmt: str) -> tuple[Mesh, ValidationReport]:
    # Quiet floating-point flags: NaN (even signalling), overflow to inf and the like in a
    # corrupt file are refused by _assemble in one message, not printed as numpy warnings.
    with np.errstate(all="ignore"):
        return _assemble(p, _READERS[fmt](p, data))
