"""Mesh writers
============

:func:`write_mesh` writes PLY (binary, float64, with per-vertex properties),
STL (binary, float32) or OFF (ASCII, exact float64), always atomically
(temporary file in the same directory + ``os.replace``), so an interrupted
write never leaves a half-written result in place.
"""
from __future__ import annotations

import re
import struct
from pathlib import Path
from typing import Mapping, Optional

import numpy as np

from ..errors import InputError
from ..files import atomic_write_bytes
from ..mesh import Mesh
from ._common import WRITE_FORMATS, PathLike
from ._stl import _STL_DTYPE


def write_mesh(path: PathLike, mesh: Mesh, point_data: Optional[Mapping[str, np.ndarray]] = None,
               *, comment: str = "") -> None:
    """Write a mesh atomically as PLY, STL or OFF (chosen by the extension).

    Parameters
    ----------
    path : str or Path
        ``.ply`` (binary little endian, float64 coordinates, per-vertex
        ``double`` properties), ``.stl`` (binary, float32) or ``.off`` (ASCII,
        exact float64).
    mesh : Mesh
        Vertices (n, 3) and faces (m, 3).
    point_data : mapping of str to ndarray, optional
        Per-vertex arrays of shape (n,) or (n, 3), written to PLY only (an (n, 3)
        array ``k`` becomes properties ``k_x k_y k_z``). None writes
        ``mesh.point_data``; pass ``{}`` to write none.
    comment : str
        Free text stored in the file header (PLY/OFF comment lines, STL header).

    Raises
    ------
    InputError
        Unknown extension, or the file cannot be written (the old file, if any,
        is left unchanged).
    ValueError
        Badly shaped or badly named point data.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in WRITE_FORMATS:
        raise InputError(f"{p}: cannot write '{p.suffix or '(no extension)'}' files; "
                         f"BOFR writes {', '.join(WRITE_FORMATS)}")
    if ext == ".ply":
        pdata = mesh.point_data if point_data is None else point_data
        data = _ply_bytes(mesh, _check_point_data(pdata, mesh.n_vertices), comment)
    elif ext == ".stl":
        data = _stl_bytes(mesh, comment)
    else:
        data = _off_bytes(mesh, comment)
    atomic_write_bytes(p, data)


def _comment_lines(comment: str) -> list[str]:
    return [s.strip() for s in comment.splitlines() if s.strip()]


def _check_point_data(point_data: Mapping[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for key, arr in point_data.items():
        a = np.asarray(arr, dtype=np.float64)
        if not re.fullmatch(r"[A-Za-z_][\w.\-]*", str(key)) or key in ("x", "y", "z"):
            raise ValueError(f"point data name {key!r} is not a valid PLY property name")
        if a.shape not in ((n,), (n, 3)):
            raise ValueError(f"point data {key!r} has shape {a.shape}; expected ({n},) or ({n}, 3)")
        out[str(key)] = a
    names = [k + s for k, a in out.items() for s in (("_x", "_y", "_z") if a.ndim == 2 else ("",))]
    if len(set(names)) != len(names):
        raise ValueError(f"point data names collide once expanded: {names}")
    return out


def _ply_bytes(mesh: Mesh, point_data: dict[str, np.ndarray], comment: str) -> bytes:
    n, m = mesh.n_vertices, mesh.n_faces
    cols = [("x", mesh.vertices[:, 0]), ("y", mesh.vertices[:, 1]), ("z", mesh.vertices[:, 2])]
    for key, a in point_data.items():
        cols += [(key, a)] if a.ndim == 1 else [(key + s, a[:, j]) for j, s in enumerate(("_x", "_y", "_z"))]
    head = ["ply", "format binary_little_endian 1.0", "comment units mm"]
    head += [f"comment {s}" for s in _comment_lines(comment)]
    head += [f"element vertex {n}"] + [f"property double {name}" for name, _ in cols]
    head += [f"element face {m}", "property list uchar int vertex_indices", "end_header"]
    vrec = np.empty(n, dtype=[(f"f{i}", "<f8") for i in range(len(cols))])
    for i, (_, a) in enumerate(cols):
        vrec[f"f{i}"] = a
    frec = np.empty(m, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    frec["n"] = 3
    frec["i"] = mesh.faces
    text = ("\n".join(head) + "\n").encode("ascii", errors="replace")
    return text + vrec.tobytes() + frec.tobytes()


def _stl_bytes(mesh: Mesh, comment: str) -> bytes:
    header = " ".join(["BOFR Inspect, units mm"] + _comment_lines(comment))
    rec = np.zeros(mesh.n_faces, dtype=_STL_DTYPE)
    rec["n"] = mesh.face_normals()
    rec["v"] = mesh.vertices[mesh.faces]
    return (header.encode("ascii", errors="replace")[:80].ljust(80, b"\0")
            + struct.pack("<I", mesh.n_faces) + rec.tobytes())


def _off_bytes(mesh: Mesh, comment: str) -> bytes:
    # repr() is the shortest string that round-trips a float64 exactly.
    lines = ["OFF", "# units: mm"] + [f"# {s}" for s in _comment_lines(comment)]
    lines.append(f"{mesh.n_vertices} {mesh.n_faces} 0")
    lines += [f"{x!r} {y!r} {z!r}" for x, y, z in mesh.vertices.tolist()]
    lines += [f"3 {a} {b} {c}" for a, b, c in mesh.faces.tolist()]
    return ("\n".join(lines) + "\n").encode("utf-8")
