"""Point clouds
============

Scans with no faces: the text formats scanners export (``.xyz``, ``.asc``,
``.pts``, ``.txt``: ``x y z [nx ny nz]`` per line, comments and headers
tolerated; :func:`read_point_text`), a PLY with vertices and no faces
(:func:`read_point_ply`), and writing both (:func:`write_points`). Points are
kept exactly and in file order: meshing them (``bofr_core.pointcloud``) keeps
every point as a vertex, so per-vertex results map 1:1 to the file's lines.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import InputError
from ..files import atomic_write_bytes, atomic_write_text
from ._common import MAX_COORD_MM, PathLike
from ._ply import _read_ply
from ._source import _check_regular, _read_bytes, _stat

POINT_FORMATS = (".xyz", ".asc", ".pts", ".txt")
"""Text point-cloud extensions (``x y z [nx ny nz]`` per line)."""

_COMMENT = re.compile(rb"^\s*(#|//|;|!|%)")
_SEPARATORS = re.compile(rb"[,;\t]")
_UNIT_TOL = 1e-2  # columns 4-6 are normals when every one is a unit vector to this


def is_point_cloud(path: PathLike) -> bool:
    """Whether ``path`` is a point cloud: a text point format, or a PLY whose header has no faces.

    Only the first 64 kB of a PLY are read; a missing file is not a point
    cloud (the mesh reader then names the problem).
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext in POINT_FORMATS:
        return True
    if ext != ".ply" or not p.is_file():
        return False
    try:
        with open(p, "rb") as fh:
            head = fh.read(65536)
    except OSError:
        return False
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return False
    counts = re.findall(rb"^element\s+face\s+(\d+)", head[:end], flags=re.M)
    return not counts or all(int(c) == 0 for c in counts)


def read_point_text(path: PathLike) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Read a text point cloud: one point per line, ``x y z`` then optional columns.

    Separators may be spaces, tabs, commas or semicolons. Lines starting with
    ``#``, ``//``, ``;``, ``!`` or ``%`` are comments; non-numeric lines before
    the first point are a header (column names; a PTS file's point count);
    blank lines are skipped. Columns 4-6 are taken as normals when every row
    has them and they are unit vectors (a PTS file's intensity and colours
    are not); other extra columns are ignored.

    Parameters
    ----------
    path : str or Path
        ``.xyz``, ``.asc``, ``.pts`` or ``.txt``, mm.

    Returns
    -------
    points : ndarray, shape (n, 3), float64
        In file order.
    normals : ndarray, shape (n, 3) or None

    Raises
    ------
    InputError
        Missing or unreadable file, no points, a line with fewer than three
        numbers, text after the first point that is not a point, non-finite
        or absurd coordinates.
    """
    p = Path(path)
    st = _stat(p)
    _check_regular(p, st)
    data = _read_bytes(p, st)
    rows: list[list[bytes]] = []
    first_line: list[int] = []
    for ln, raw in enumerate(data.splitlines(), 1):
        if not raw.strip() or _COMMENT.match(raw):
            continue
        toks = _SEPARATORS.sub(b" ", raw).split()
        if not _numeric(toks[0]) or len(toks) < 3 or not all(_numeric(t) for t in toks[:3]):
            if not rows:  # a header line (column names, a count)
                continue
            shown = raw.strip()[:60].decode("utf-8", "replace")
            raise InputError(f"{p}, line {ln}: '{shown}' is not a point (x y z [nx ny nz]); every line after "
                             "the header must hold at least three numbers: fix or remove that line")
        rows.append(toks)
        first_line.append(ln)
    if not rows:
        raise InputError(f"{p}: no points found (expected lines of 'x y z [nx ny nz]' in mm); "
                         "export the scan's points as text, one point per line")
    width = min(len(r) for r in rows)
    try:
        table = np.array([r[:width] for r in rows], dtype=np.float64) if width <= 6 else \
            np.array([r[:6] for r in rows], dtype=np.float64)
    except ValueError:
        bad = next(i for i, r in enumerate(rows) if not all(_numeric(t) for t in r[: min(width, 6)]))
        raise InputError(f"{p}, line {first_line[bad]}: a column holds something that is not a number; "
                         "fix or remove that line") from None
    points = np.ascontiguousarray(table[:, :3])
    _check_points(p, points, first_line)
    normals = None
    if table.shape[1] >= 6:
        nrm = table[:, 3:6]
        if np.all(np.isfinite(nrm)) and np.all(np.abs(np.linalg.norm(nrm, axis=1) - 1.0) < _UNIT_TOL):
            normals = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    return points, normals


def read_point_ply(path: PathLike) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Read a PLY point cloud (a vertex element, no faces): points (n, 3) and normals (n, 3) or None.

    Normals are the ``nx ny nz`` properties when present. A PLY with faces is
    refused (read it as a mesh).
    """
    p = Path(path)
    st = _stat(p)
    _check_regular(p, st)
    raw = _read_ply(p, _read_bytes(p, st))
    if len(raw.counts):
        raise InputError(f"{p}: has {len(raw.counts)} faces, so it is a mesh, not a point cloud; read it as a mesh")
    points = np.ascontiguousarray(raw.vertices, dtype=np.float64)
    _check_points(p, points, None)
    normals = None
    nd = raw.point_data
    if all(k in nd for k in ("nx", "ny", "nz")):
        normals = np.column_stack([nd["nx"], nd["ny"], nd["nz"]]).astype(np.float64)
    elif isinstance(nd.get("n"), np.ndarray) and nd["n"].ndim == 2:
        normals = np.asarray(nd["n"], np.float64)
    if normals is not None:
        ln = np.linalg.norm(normals, axis=1)
        normals = normals / ln[:, None] if np.all(np.isfinite(ln)) and np.all(ln > 0.5) else None
    return points, normals


def read_points(path: PathLike) -> tuple[np.ndarray, Optional[np.ndarray], str]:
    """Read any point cloud: ``(points (n, 3), normals (n, 3) or None, format)``.

    ``format`` is ``"ply-points"`` or ``"text-points"``; anything that is not
    a point cloud (see :func:`is_point_cloud`) raises InputError.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext in POINT_FORMATS:
        pts, nrm = read_point_text(p)
        return pts, nrm, "text-points"
    if ext == ".ply":
        pts, nrm = read_point_ply(p)
        return pts, nrm, "ply-points"
    raise InputError(f"{p}: '{p.suffix or '(no extension)'}' is not a point-cloud format; point clouds are read "
                     f"from a PLY without faces or from {', '.join(POINT_FORMATS)} text (x y z [nx ny nz] per line)")


def write_points(path: PathLike, points: np.ndarray, normals: Optional[np.ndarray] = None, *,
                 comment: str = "") -> None:
    """Write a point cloud atomically: ``.ply`` (binary, float64, no faces) or text (``.xyz`` ...).

    Text lines are ``x y z [nx ny nz]`` with 17 significant digits (every
    float64 reads back exactly), after ``#`` comment lines; ``units mm`` is
    always among them.
    """
    p = Path(path)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cols = pts if normals is None else np.c_[pts, np.asarray(normals, np.float64).reshape(-1, 3)]
    notes = ["units mm"] + [s.strip() for s in comment.splitlines() if s.strip()]
    ext = p.suffix.lower()
    if ext == ".ply":
        names = ["x", "y", "z"] + ([] if normals is None else ["nx", "ny", "nz"])
        head = ["ply", "format binary_little_endian 1.0"] + [f"comment {s}" for s in notes]
        head += [f"element vertex {len(pts)}"] + [f"property double {k}" for k in names] + ["end_header"]
        body = np.ascontiguousarray(cols, dtype="<f8").tobytes()
        atomic_write_bytes(p, ("\n".join(head) + "\n").encode("ascii", errors="replace") + body)
    elif ext in POINT_FORMATS:
        lines = [f"# {s}" for s in notes]
        lines += [" ".join(repr(float(x)) for x in row) for row in cols]
        atomic_write_text(p, "\n".join(lines) + "\n")
    else:
        raise InputError(f"{p}: cannot write a point cloud as '{p.suffix or '(no extension)'}'; "
                         f"use .ply or one of {', '.join(POINT_FORMATS)}")


def _numeric(tok: bytes) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _check_points(p: Path, points: np.ndarray, lines: Optional[list[int]]) -> None:
    bad = np.flatnonzero(~np.isfinite(points).all(axis=1) | (np.abs(points) > MAX_COORD_MM).any(axis=1))
    if len(bad):
        where = f"line {lines[bad[0]]}" if lines is not None else f"point {bad[0]}"
        raise InputError(f"{p}: {len(bad)} points have NaN, infinite or absurd coordinates (first: {where}); "
                         "repair or export the scan again")
