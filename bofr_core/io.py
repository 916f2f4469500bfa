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
  every repair is reported as a warning. Anything that makes the file unusable
  raises :class:`~bofr_core.errors.InputError` naming the file.

Writing is atomic (temporary file in the same directory + ``os.replace``), so
an interrupted write never leaves a half-written result in place.
"""
from __future__ import annotations

import os
import re
import struct
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator, Mapping, Optional, Union

import numpy as np

from .errors import InputError
from .files import atomic_write_bytes
from .mesh import Mesh

PathLike = Union[str, os.PathLike]

READ_FORMATS = (".stl", ".off", ".ply", ".obj", ".vtk", ".vtp")
WRITE_FORMATS = (".ply", ".stl", ".off")
MIN_SIZE_MM = 5.0  # smaller parts are most likely in metres or inches
MAX_SIZE_MM = 20_000.0  # larger parts are most likely in micrometres


@dataclass
class ValidationReport:
    """What :func:`read_mesh` found and repaired in a file.

    Attributes
    ----------
    path, format : str
        The file read and its detected format (e.g. ``"ply-binary-le"``).
    n_vertices, n_faces : int
        Size of the returned mesh (after repairs).
    warnings : list of str
        Human-readable messages, one per kind of problem.
    degenerate_faces, unreferenced_vertices, nonmanifold_edges, duplicate_faces,
    polygons_triangulated, ignored_cells : int
        Counts behind the warnings.
    bbox_diagonal_mm : float
        Diagonal of the vertex bounding box, mm.
    """

    path: str
    format: str
    n_vertices: int = 0
    n_faces: int = 0
    warnings: list[str] = field(default_factory=list)
    degenerate_faces: int = 0
    unreferenced_vertices: int = 0
    nonmanifold_edges: int = 0
    duplicate_faces: int = 0
    polygons_triangulated: int = 0
    ignored_cells: int = 0
    bbox_diagonal_mm: float = 0.0

    def to_dict(self) -> dict:
        """JSON-serialisable copy of the report."""
        return asdict(self)


@dataclass
class _Raw:
    """A parsed file before validation: vertices and polygons as (counts, flat)."""

    fmt: str
    vertices: np.ndarray
    counts: np.ndarray
    flat: np.ndarray
    point_data: dict = field(default_factory=dict)
    ignored_cells: int = 0


# =============================================================== reading
def read_mesh(path: PathLike) -> tuple[Mesh, ValidationReport]:
    """Read a triangulated surface in mm.

    Parameters
    ----------
    path : str or Path
        ``.stl`` (ASCII/binary), ``.off``, ``.ply`` (ASCII/binary), ``.obj``,
        ``.vtk`` (legacy POLYDATA or UNSTRUCTURED_GRID) or ``.vtp``.

    Returns
    -------
    mesh : Mesh
        Vertices (n, 3) float64, faces (m, 3) int64, ``name`` = file stem and
        ``point_data`` (arrays of shape (n,) or (n, 3)) found in PLY/VTK/VTP.
    report : ValidationReport

    Raises
    ------
    InputError
        Missing/unreadable file, unknown extension, malformed or truncated
        content, no vertices, no triangles, non-finite coordinates, face
        indices out of range.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: file not found; check the path and the file name")
    if p.is_dir():
        raise InputError(f"{p}: is a folder, not a mesh file; choose a file inside it")
    ext = p.suffix.lower()
    if ext not in READ_FORMATS:
        raise InputError(f"{p}: unknown mesh format '{p.suffix or '(no extension)'}'; "
                         f"BOFR reads {', '.join(READ_FORMATS)}: export the surface in one of them")
    try:
        with open(p, "rb") as f:
            data = f.read() if ext not in (".vtk", ".vtp") else f.read(4096)
    except OSError as e:
        raise InputError(f"{p}: cannot read the file ({e.strerror}); check its permissions") from e
    if ext == ".vtk" or ext == ".vtp":
        raw = _read_vtk(p, data)
    else:
        raw = {".stl": _read_stl, ".off": _read_off, ".ply": _read_ply, ".obj": _read_obj}[ext](p, data)
    return _assemble(p, raw)


def _assemble(p: Path, raw: _Raw) -> tuple[Mesh, ValidationReport]:
    """Check and repair a parsed file; build the mesh and its report."""
    v, counts, flat = raw.vertices, raw.counts.astype(np.int64), raw.flat.astype(np.int64)
    n = len(v)
    rep = ValidationReport(path=str(p), format=raw.fmt, ignored_cells=raw.ignored_cells)
    if n == 0:
        raise InputError(f"{p}: the file contains no vertices (empty mesh); re-export the surface")
    bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
    if len(bad):
        raise InputError(f"{p}: {len(bad)} vertices have NaN or infinite coordinates "
                         f"(first: vertex {bad[0]}); repair or re-export the mesh")
    if len(counts) == 0:
        raise InputError(f"{p}: has {n} points but no triangles; BOFR needs a triangulated surface: "
                         "mesh it first, e.g. with MeshLab's surface reconstruction")
    oob = np.flatnonzero((flat < 0) | (flat >= n))
    if len(oob):
        face = int(np.searchsorted(np.cumsum(counts), oob[0], side="right"))
        raise InputError(f"{p}: {len(oob)} face indices are out of range (first: face {face} refers "
                         f"to vertex {flat[oob[0]]}, but the vertices are numbered 0..{n - 1}); "
                         "the file is corrupt: re-export it")
    tris, rep.polygons_triangulated, short = _fan(counts, flat)
    if rep.polygons_triangulated:
        rep.warnings.append(f"{rep.polygons_triangulated} polygons with more than 3 vertices were "
                            "fan-triangulated")
    if raw.ignored_cells:
        rep.warnings.append(f"{raw.ignored_cells} line or point cells were ignored "
                            "(only triangles and polygons are used)")

    a, b, c = v[tris[:, 0]], v[tris[:, 1]], v[tris[:, 2]]
    twice_area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest2 = np.max([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)], axis=0)
    # Relative test: the triangle is flat to round-off (covers repeated indices too).
    degenerate = twice_area <= 1e-12 * longest2
    rep.degenerate_faces = int(degenerate.sum()) + short
    tris = tris[~degenerate]
    if rep.degenerate_faces:
        rep.warnings.append(f"{rep.degenerate_faces} degenerate faces (repeated vertex or zero area) "
                            "were dropped")
    if len(tris) == 0:
        raise InputError(f"{p}: all {len(counts)} faces are degenerate (zero area); "
                         "BOFR needs a triangulated surface: re-export or re-mesh it")
    first, _ = _unique_rows(np.sort(tris, axis=1), n)
    rep.duplicate_faces = len(tris) - len(first)
    if rep.duplicate_faces:
        tris = tris[np.sort(first)]
        rep.warnings.append(f"{rep.duplicate_faces} duplicate faces (same three vertices) were dropped")

    edges = np.sort(np.vstack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    _, inv = _unique_rows(edges, n)
    rep.nonmanifold_edges = int((np.bincount(inv) > 2).sum())
    if rep.nonmanifold_edges:
        rep.warnings.append(f"{rep.nonmanifold_edges} non-manifold edges (shared by more than two "
                            "faces); results near them may be unreliable")
    rep.unreferenced_vertices = int((np.bincount(tris.ravel(), minlength=n) == 0).sum())
    if rep.unreferenced_vertices:
        rep.warnings.append(f"{rep.unreferenced_vertices} vertices are not used by any face; they were "
                            "kept so that vertex numbers match the file")

    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    rep.bbox_diagonal_mm = diag
    if diag < MIN_SIZE_MM:
        rep.warnings.append(f"the part is only {diag:.4g} mm across: is the file in metres or inches? "
                            "BOFR expects millimetres")
    elif diag > MAX_SIZE_MM:
        rep.warnings.append(f"the part is {diag:.4g} mm across: is the file in micrometres? "
                            "BOFR expects millimetres")
    mesh = Mesh(v, tris, name=p.stem, point_data=raw.point_data)
    rep.n_vertices, rep.n_faces = mesh.n_vertices, mesh.n_faces
    return mesh, rep


def _fan(counts: np.ndarray, flat: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Fan-triangulate polygons given as counts (m,) and flat indices.

    Returns triangles (t, 3), the number of polygons with > 3 vertices and the
    number with < 3 (which produce no triangle).
    """
    if np.all(counts == 3):
        return flat.reshape(-1, 3), 0, 0
    starts = np.cumsum(counts) - counts
    ntri = np.maximum(counts - 2, 0)
    poly = np.repeat(np.arange(len(counts)), ntri)
    j = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    s = starts[poly]
    tris = np.column_stack([flat[s], flat[s + j], flat[s + j + 1]])
    return tris, int((counts > 3).sum()), int((counts < 3).sum())


def _unique_rows(a: np.ndarray, n: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """First-occurrence indices and inverse of the unique rows of a 2-D array.

    Rows of indices below ``n`` are packed into one int64 when they fit (much
    faster to sort); otherwise rows are compared as raw bytes.
    """
    a = np.ascontiguousarray(a)
    if n and a.dtype.kind == "i" and float(n) ** a.shape[1] < 2.0 ** 62:
        key = np.zeros(len(a), dtype=np.int64)
        for j in range(a.shape[1]):
            key = key * n + a[:, j]
    else:
        key = a.view(np.dtype((np.void, a.dtype.itemsize * a.shape[1]))).ravel()
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    return first, inv.ravel()


def _text_lines(data: bytes) -> list[str]:
    # latin-1 never fails; split on \n only (str.splitlines also splits on \x0c etc.).
    return data.decode("latin-1").split("\n")


def _nums(p: Path, ln: int, toks: list[str], what: str, kind: type = float, need: int = 0) -> list:
    """Parse tokens of line ``ln`` as numbers (at least ``need`` of them) or raise InputError."""
    try:
        if len(toks) < need:
            raise ValueError
        return [kind(t) for t in toks]
    except ValueError:
        raise InputError(f"{p}, line {ln}: cannot read {what} from '{' '.join(toks)}'; "
                         "the file is malformed: re-export it") from None


def _polys(counts: list[int], flat: list[int]) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(counts, dtype=np.int64), np.asarray(flat, dtype=np.int64)


def _block(lines: list[str], count: int, ncols: int, dtype: type, lead: int = 0) -> Optional[np.ndarray]:
    """``count`` lines of exactly ``ncols`` numbers each, parsed at numpy speed; None if irregular.

    With ``lead``, every row must start with that value (a list length), which is dropped.
    Any irregularity (comments, blank lines, bad numbers) returns None so that the
    caller falls back to its line-by-line parser, which reports the line at fault.
    """
    joined = " ".join(lines)
    if len(lines) != count or "#" in joined or not all(s.strip() for s in lines):
        return None
    try:
        a = np.array(joined.split(), dtype=dtype)
    except (ValueError, OverflowError):
        return None
    if a.size != ncols * len(lines):
        return None
    a = a.reshape(len(lines), ncols)
    if lead:
        if not np.all(a[:, 0] == lead):
            return None
        a = a[:, 1:]
    return a


# --------------------------------------------------------------- STL
_STL_DTYPE = np.dtype([("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("a", "<u2")])


def _read_stl(p: Path, data: bytes) -> _Raw:
    n = struct.unpack_from("<I", data, 80)[0] if len(data) >= 84 else -1
    if n >= 0 and len(data) == 84 + 50 * n:  # binary, even if the header says "solid"
        soup = np.frombuffer(data, _STL_DTYPE, n, 84)["v"].reshape(-1, 3)
        fmt, counts = "stl-binary", np.full(n, 3, dtype=np.int64)
    elif data.lstrip()[:5].lower() == b"solid":
        soup, counts = _read_stl_ascii(p, data)
        fmt = "stl-ascii"
    elif n < 0:
        raise InputError(f"{p}: only {len(data)} bytes: too short for a binary STL (84-byte header) "
                         "and not an ASCII STL ('solid ...'); re-export it")
    else:
        raise InputError(f"{p}: the binary STL header announces {n} triangles ({84 + 50 * n} bytes) "
                         f"but the file has {len(data)} bytes: it is truncated or corrupt; "
                         "copy or export it again")
    # Merge exactly coincident vertices in first-occurrence order; +0 turns -0.0 into 0.0.
    soup = np.ascontiguousarray(soup + 0)
    first, inv = _unique_rows(soup)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return _Raw(fmt, soup[first[order]].astype(np.float64), counts, rank[inv])


def _read_stl_ascii(p: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    verts: list[list[float]] = []
    counts: list[int] = []
    cur, last = 0, 0
    for ln, line in enumerate(_text_lines(data), 1):
        t = line.split()
        if not t:
            continue
        last, kw = ln, t[0].lower()
        if kw == "vertex":
            verts.append(_nums(p, ln, t[1:4], "3 vertex coordinates", need=3))
            cur += 1
        elif kw == "endloop":
            counts.append(cur)
            cur = 0
        elif kw not in ("solid", "endsolid", "facet", "outer", "endfacet"):
            raise InputError(f"{p}, line {ln}: unexpected '{t[0][:40]}' in an ASCII STL; the file is "
                             "malformed (or a truncated binary STL whose header starts with 'solid')")
    if cur:
        raise InputError(f"{p}, line {last}: the file ends inside a facet: it is truncated; export it again")
    soup = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    return soup, np.asarray(counts, dtype=np.int64)


# --------------------------------------------------------------- OFF
def _read_off(p: Path, data: bytes) -> _Raw:
    lines = _text_lines(data)
    head: list[tuple[int, list[str]]] = []  # the first meaningful rows: magic and counts
    k = 0
    while k < len(lines) and not (len(head) == 2 or (head and len(head[0][1]) > 1)):
        t = lines[k].split("#", 1)[0].split()
        k += 1
        if t:
            head.append((k, t))
    if not head:
        raise InputError(f"{p}: the file contains no vertices (empty mesh); re-export the surface")
    (cl, rest), k = head[0], head[0][0]
    if re.fullmatch(r"[A-Z]*OFF", rest[0]):
        if any(t.upper() == "BINARY" for t in rest[1:]):
            raise InputError(f"{p}: binary OFF is not supported; save it as ASCII OFF, PLY or STL")
        rest = rest[1:]
        if not rest:
            if len(head) < 2:
                raise InputError(f"{p}: missing the 'vertices faces edges' counts after the OFF header")
            (cl, rest), k = head[1], head[1][0]
    if len(rest) < 2:
        raise InputError(f"{p}, line {cl}: expected the counts 'vertices faces [edges]', got "
                         f"'{' '.join(rest)}'")
    nv, nf = _nums(p, cl, rest[:2], "the vertex and face counts", int)
    if nv < 0 or nf < 0:
        raise InputError(f"{p}, line {cl}: negative vertex or face count; the file is corrupt")
    v = _block(lines[k:k + nv], nv, 3, np.float64)
    f = None if v is None else _block(lines[k + nv:k + nv + nf], nf, 4, np.int64, lead=3)
    if f is not None:  # the common case, parsed at numpy speed
        return _Raw("off", v, np.full(nf, 3, dtype=np.int64), f.ravel())
    # General case (comments, colours, polygons, errors), line by line.
    rows = [(ln, s.split("#", 1)[0].split()) for ln, s in enumerate(lines[k:], k + 1)]
    rows = [(ln, t) for ln, t in rows if t]
    if len(rows) < nv + nf:
        got = min(len(rows), nv)
        what = f"{got} of the {nv} vertices" if got < nv else f"{len(rows) - nv} of the {nf} faces"
        raise InputError(f"{p}: the file ends after {what} its header promises: it is truncated")
    verts = []
    for ln, t in rows[:nv]:
        verts.append(_nums(p, ln, t[:3], "3 vertex coordinates", need=3))
    counts: list[int] = []
    flat: list[int] = []
    for ln, t in rows[nv:nv + nf]:
        c = _nums(p, ln, t[:1], "the face size", int)[0]
        if len(t) < c + 1 or c < 0:
            raise InputError(f"{p}, line {ln}: face announces {c} vertices, got '{' '.join(t)}'")
        counts.append(c)
        flat += _nums(p, ln, t[1:c + 1], "face vertex indices", int)  # extra tokens are colours
    return _Raw("off", np.asarray(verts, dtype=np.float64).reshape(-1, 3), *_polys(counts, flat))


# --------------------------------------------------------------- OBJ
def _read_obj(p: Path, data: bytes) -> _Raw:
    verts: list[list[float]] = []
    counts: list[int] = []
    flat: list[int] = []
    ignored = 0
    for ln, line in enumerate(_text_lines(data), 1):
        t = line.split("#", 1)[0].split()
        if not t:
            continue
        if t[0] == "v":
            verts.append(_nums(p, ln, t[1:4], "3 vertex coordinates", need=3))
        elif t[0] == "f":
            idx = _nums(p, ln, [s.split("/", 1)[0] for s in t[1:]], "face vertex indices", int)
            if 0 in idx:
                raise InputError(f"{p}, line {ln}: OBJ vertex indices start at 1, got 0; "
                                 "the file is malformed")
            # OBJ is 1-based; negative indices count back from the last vertex read.
            flat += [i - 1 if i > 0 else len(verts) + i for i in idx]
            counts.append(len(idx))
        elif t[0] in ("l", "p"):
            ignored += 1
    return _Raw("obj", np.asarray(verts, dtype=np.float64).reshape(-1, 3), *_polys(counts, flat),
                ignored_cells=ignored)


# --------------------------------------------------------------- PLY
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4",
              "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply(p: Path, data: bytes) -> _Raw:
    if not data.startswith(b"ply"):
        raise InputError(f"{p}: not a PLY file (it does not start with 'ply'); check the extension")
    end = data.find(b"end_header")
    if end < 0:
        raise InputError(f"{p}: the PLY header has no 'end_header' line: truncated or not a PLY file")
    nl = data.find(b"\n", end)
    body = len(data) if nl < 0 else nl + 1
    fmt = None
    elements: list[tuple[str, int, list[tuple]]] = []  # (name, count, [(prop, dtype[, list dtype])])
    for ln, line in enumerate(_text_lines(data[:end]), 1):
        t = line.split()
        if not t or t[0] in ("ply", "comment", "obj_info"):
            continue
        try:
            if t[0] == "format":
                fmt = {"ascii": "ply-ascii", "binary_little_endian": "ply-binary-le",
                       "binary_big_endian": "ply-binary-be"}[t[1]]
            elif t[0] == "element":
                elements.append((t[1], int(t[2]), []))
            elif t[0] == "property" and t[1] == "list":
                elements[-1][2].append((t[4], _PLY_TYPES[t[2]], _PLY_TYPES[t[3]]))
            elif t[0] == "property":
                elements[-1][2].append((t[2], _PLY_TYPES[t[1]]))
            else:
                raise ValueError
        except (IndexError, KeyError, ValueError):
            raise InputError(f"{p}, line {ln}: malformed PLY header line '{line.strip()}'; "
                             "the file is corrupt: re-export it") from None
    if fmt is None:
        raise InputError(f"{p}: the PLY header has no 'format' line; the file is corrupt")
    if fmt == "ply-ascii":
        values = _ply_ascii(p, data, body, elements, ln + 1)
    else:
        bo = "<" if fmt == "ply-binary-le" else ">"
        values, pos = {}, body
        for el in elements:
            values[el[0]], pos = _ply_binary_element(p, data, pos, el, bo)
    vert = values.get("vertex", {})
    if not all(isinstance(vert.get(c), np.ndarray) for c in "xyz"):
        raise InputError(f"{p}: no 'vertex' element with x, y, z properties; not a mesh PLY")
    v = np.column_stack([vert["x"], vert["y"], vert["z"]]).astype(np.float64)
    face = values.get("face", {})
    lists = [face[k] for k in ("vertex_indices", "vertex_index") if isinstance(face.get(k), tuple)]
    lists += [val for val in face.values() if isinstance(val, tuple)]  # any other list name
    counts, flat = lists[0] if lists else _polys([], [])
    return _Raw(fmt, v, counts, flat, _ply_point_data(vert))


def _ply_point_data(vert: dict) -> dict:
    """Extra scalar vertex properties; ``k_x, k_y, k_z`` triples become one (n, 3) array ``k``."""
    names = [k for k, a in vert.items() if isinstance(a, np.ndarray) and k not in ("x", "y", "z")]
    out, i = {}, 0
    while i < len(names):
        base = names[i][:-2]
        if names[i].endswith("_x") and names[i + 1:i + 3] == [base + "_y", base + "_z"]:
            out[base] = np.column_stack([vert[base + s] for s in ("_x", "_y", "_z")]).astype(np.float64)
            i += 3
        else:
            out[names[i]] = np.asarray(vert[names[i]], dtype=np.float64)
            i += 1
    return out


def _truncated(p: Path, name: str, count: int, done: int) -> InputError:
    return InputError(f"{p}: truncated: the PLY header promises {count} '{name}' elements but the file "
                      f"ends after {done} of them; copy or export the file again")


def _ply_binary_element(p: Path, buf: bytes, pos: int, el: tuple, bo: str) -> tuple[dict, int]:
    """Read one binary element; returns {prop: array or (counts, flat)} and the new position."""
    name, count, props = el
    if count == 0:
        return {pr[0]: np.zeros(0) if len(pr) == 2 else _polys([], []) for pr in props}, pos
    if all(len(pr) == 2 for pr in props):
        dt = np.dtype([(f"f{i}", bo + pr[1]) for i, pr in enumerate(props)])
        if pos + dt.itemsize * count > len(buf):
            raise _truncated(p, name, count, (len(buf) - pos) // max(dt.itemsize, 1))
        rec = np.frombuffer(buf, dt, count, pos)
        return {pr[0]: rec[f"f{i}"] for i, pr in enumerate(props)}, pos + dt.itemsize * count
    # Fast path: every record has the same list lengths as the first (e.g. all triangles).
    fields, q = [], pos
    for i, pr in enumerate(props):
        if len(pr) == 2:
            fields.append((f"f{i}", bo + pr[1]))
            q += np.dtype(pr[1]).itemsize
        else:
            if q + np.dtype(pr[1]).itemsize > len(buf):
                raise _truncated(p, name, count, 0)
            c = int(np.frombuffer(buf, bo + pr[1], 1, q)[0])
            fields += [(f"n{i}", bo + pr[1]), (f"f{i}", bo + pr[2], (max(c, 0),))]
            q += np.dtype(pr[1]).itemsize + max(c, 0) * np.dtype(pr[2]).itemsize
    dt = np.dtype(fields)
    if count and pos + dt.itemsize * count <= len(buf):
        rec = np.frombuffer(buf, dt, count, pos)
        if all(np.all(rec[f"n{i}"] == rec[f"n{i}"][0]) for i, pr in enumerate(props) if len(pr) == 3):
            out = {pr[0]: rec[f"f{i}"] if len(pr) == 2 else
                   (rec[f"n{i}"].astype(np.int64), rec[f"f{i}"].astype(np.int64).ravel())
                   for i, pr in enumerate(props)}
            return out, pos + dt.itemsize * count
    # Slow path: variable-length lists, record by record.
    cols: list[list] = [[] for _ in props]
    flats: list[list] = [[] for _ in props]
    codes = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}
    for r in range(count):
        for i, pr in enumerate(props):
            s = struct.Struct(bo + codes[pr[1]])
            if pos + s.size > len(buf):
                raise _truncated(p, name, count, r)
            val = s.unpack_from(buf, pos)[0]
            pos += s.size
            cols[i].append(val)
            if len(pr) == 3:
                if val < 0:
                    raise InputError(f"{p}: negative list length in '{name}' element {r}; corrupt file")
                s = struct.Struct(f"{bo}{val}{codes[pr[2]]}")
                if pos + s.size > len(buf):
                    raise _truncated(p, name, count, r)
                flats[i] += s.unpack_from(buf, pos)
                pos += s.size
    out = {pr[0]: np.asarray(cols[i], dtype=pr[1]) if len(pr) == 2 else _polys(cols[i], flats[i])
           for i, pr in enumerate(props)}
    return out, pos


def _ply_ascii(p: Path, data: bytes, body: int, elements: list, first_line: int) -> dict:
    lines = _text_lines(data[body:])
    k, values = 0, {}
    for name, count, props in elements:
        fast = None
        if all(len(pr) == 2 for pr in props):
            fast = _block(lines[k:k + count], count, len(props), np.float64)
            if fast is not None:
                values[name] = {pr[0]: fast[:, i] for i, pr in enumerate(props)}
        elif len(props) == 1:  # a face element of triangles only
            fast = _block(lines[k:k + count], count, 4, np.int64, lead=3)
            if fast is not None:
                values[name] = {props[0][0]: (np.full(count, 3, dtype=np.int64), fast.ravel())}
        if fast is not None:
            k += count
            continue
        cols: list[list] = [[] for _ in props]
        flats: list[list] = [[] for _ in props]
        for r in range(count):
            while k < len(lines) and not lines[k].split():
                k += 1
            if k >= len(lines):
                raise InputError(f"{p}: the file ends after {r} of the {count} '{name}' elements its "
                                 "header promises: it is truncated")
            ln, t, j = first_line + k, lines[k].split(), 0
            k += 1
            for i, pr in enumerate(props):
                if j >= len(t):
                    raise InputError(f"{p}, line {ln}: too few values for a '{name}' element")
                if len(pr) == 2:
                    cols[i].append(_nums(p, ln, t[j:j + 1], f"'{pr[0]}'")[0])
                    j += 1
                else:
                    c = _nums(p, ln, t[j:j + 1], "a list length", int)[0]
                    if c < 0 or j + 1 + c > len(t):
                        raise InputError(f"{p}, line {ln}: list announces {c} values, got "
                                         f"'{lines[k - 1].strip()}'")
                    cols[i].append(c)
                    flats[i] += _nums(p, ln, t[j + 1:j + 1 + c], f"'{pr[0]}' values", int)
                    j += 1 + c
        values[name] = {pr[0]: np.asarray(cols[i], dtype=np.float64) if len(pr) == 2
                        else _polys(cols[i], flats[i]) for i, pr in enumerate(props)}
    return values


# --------------------------------------------------------------- VTK / VTP
@contextmanager
def _vtk_messages() -> Iterator[list[str]]:
    """Collect VTK error messages (instead of printing them) while reading."""
    from vtkmodules.vtkCommonCore import VTK_STRING, vtkCommand, vtkLogger, vtkOutputWindow

    msgs: list[str] = []

    def on_message(obj, event, text=None):
        lines = [s for s in str(text or "").splitlines() if s.strip()]
        # Legacy readers report some read failures as warnings ("Error reading binary data!").
        if event == "ErrorEvent" or "error" in str(text).lower():
            msgs.append(lines[1] if len(lines) > 1 else " ".join(lines))

    on_message.CallDataType = VTK_STRING
    win = vtkOutputWindow.GetInstance()
    tags = [win.AddObserver(ev, on_message) for ev in (vtkCommand.ErrorEvent, vtkCommand.WarningEvent)]
    verbosity = vtkLogger.GetCurrentVerbosityCutoff()
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)
    try:
        yield msgs
    finally:
        vtkLogger.SetStderrVerbosity(verbosity)
        for tag in tags:
            win.RemoveObserver(tag)


def _cells(ca) -> tuple[np.ndarray, np.ndarray]:
    """(counts, flat) of a vtkCellArray."""
    from vtkmodules.util.numpy_support import vtk_to_numpy

    off = vtk_to_numpy(ca.GetOffsetsArray()).astype(np.int64)
    conn = vtk_to_numpy(ca.GetConnectivityArray()).astype(np.int64)
    return np.diff(off), conn


def _strips(counts: np.ndarray, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangle strips to triangles (alternating orientation)."""
    tris, s = [], 0
    for c in counts:
        ids = flat[s:s + c]
        tris += [(ids[i], ids[i + 1], ids[i + 2]) if i % 2 == 0 else (ids[i + 1], ids[i], ids[i + 2])
                 for i in range(c - 2)]
        s += c
    return np.full(len(tris), 3, dtype=np.int64), np.asarray(tris, dtype=np.int64).ravel()


def _read_vtk(p: Path, head: bytes) -> _Raw:
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOLegacy import vtkPolyDataReader, vtkUnstructuredGridReader
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    if p.suffix.lower() == ".vtp":
        reader, fmt = vtkXMLPolyDataReader(), "vtp"
    else:
        if not head.startswith(b"# vtk DataFile"):
            raise InputError(f"{p}: not a legacy VTK file (no '# vtk DataFile' header); re-export it")
        m = re.search(rb"DATASET\s+(\w+)", head)
        kind = m.group(1).decode().upper() if m else "(none)"
        if kind not in ("POLYDATA", "UNSTRUCTURED_GRID"):
            raise InputError(f"{p}: the VTK dataset is {kind}; BOFR reads POLYDATA or UNSTRUCTURED_GRID "
                             "surfaces: extract the surface first (e.g. ParaView 'Extract Surface')")
        reader = vtkPolyDataReader() if kind == "POLYDATA" else vtkUnstructuredGridReader()
        fmt = "vtk"
    with _vtk_messages() as msgs:
        reader.SetFileName(str(p))
        reader.Update()
    if msgs:
        raise InputError(f"{p}: VTK could not read the file ({msgs[0]}); it is corrupt or truncated: "
                         "export it again")
    ds = reader.GetOutput()
    pts = ds.GetPoints()
    v = np.zeros((0, 3)) if pts is None else vtk_to_numpy(pts.GetData()).astype(np.float64).reshape(-1, 3)
    if fmt == "vtp" or kind == "POLYDATA":
        counts, flat = _cells(ds.GetPolys())
        sc, sf = _strips(*_cells(ds.GetStrips()))
        counts, flat = np.r_[counts, sc], np.r_[flat, sf]
        ignored = ds.GetVerts().GetNumberOfCells() + ds.GetLines().GetNumberOfCells()
    else:
        counts, flat = _cells(ds.GetCells())
        try:
            types = ds.GetCellTypes()  # VTK >= 9.6
        except TypeError:
            types = ds.GetCellTypesArray()
        types = vtk_to_numpy(types).astype(np.int64)
        surface = np.isin(types, (5, 7, 9))  # triangle, polygon, quad
        other = ~surface & ~np.isin(types, (1, 2, 3, 4))  # vertex/line cells are ignored
        if other.any():
            raise InputError(f"{p}: contains {int(other.sum())} cells that are not triangles or polygons "
                             f"(VTK cell type {types[other][0]}); extract the surface as triangles first")
        ignored = int((~surface).sum())
        keep = np.repeat(surface, counts)
        counts, flat = counts[surface], flat[keep]
    point_data = {}
    pd = ds.GetPointData()
    for i in range(pd.GetNumberOfArrays()):
        arr = pd.GetArray(i)
        if arr is None or not arr.GetName() or arr.GetNumberOfComponents() not in (1, 3):
            continue
        a = vtk_to_numpy(arr).astype(np.float64)
        if len(a) == len(v):
            point_data[arr.GetName()] = a
    return _Raw(fmt, v, counts, flat, point_data, ignored)


# =============================================================== writing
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
