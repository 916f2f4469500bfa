"""Shared pieces of the mesh readers
=================================

The report of what a read found, the parsed-file record every reader
returns, and the small parsing helpers they share. Every helper that can
fail raises :class:`~bofr_core.errors.InputError` naming the file, the line
or byte offset, what is wrong and what to do.
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ..errors import InputError

PathLike = Union[str, os.PathLike]

READ_FORMATS = (".stl", ".off", ".ply", ".obj", ".vtk", ".vtp")
WRITE_FORMATS = (".ply", ".stl", ".off")
MIN_SIZE_MM = 5.0  # smaller parts are most likely in metres or inches
MAX_SIZE_MM = 20_000.0  # larger parts are most likely in micrometres
#: Beyond this no length unit makes a coordinate a real part (1e12 mm is a
#: million km); refusing earlier also keeps squares and cross products finite.
MAX_COORD_MM = 1e12
#: Largest file read at all: far beyond any scan BOFR can inspect, and a guard
#: against "regular" files such as /proc/kcore that claim terabytes.
MAX_FILE_BYTES = 4 << 30

EXPORT_AGAIN = "the file is corrupt or truncated: copy or export it again"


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


def _show(text: Union[str, bytes], limit: int = 40) -> str:
    """File content quoted in a message: printable ASCII only, at most ``limit`` characters.

    A message is one line on a terminal, so control bytes and long runs of
    binary never reach it.
    """
    if isinstance(text, bytes):
        text = text.decode("latin-1")
    out = "".join(c if " " <= c <= "~" else "?" for c in text[:limit])
    return out + ("..." if len(text) > limit else "")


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
        raise InputError(f"{p}, line {ln}: cannot read {what} from '{_show(' '.join(toks))}'; "
                         "the file is malformed: re-export it") from None


def _polys(p: Path, counts: list[int], flat: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Polygon sizes (m,) and flat vertex indices as int64.

    Raises
    ------
    InputError
        An index beyond int64 (e.g. 2**63 or 10**30 in a text file), which can
        only be corruption; smaller out-of-range indices are reported later,
        with the number of vertices.
    """
    try:
        return np.asarray(counts, dtype=np.int64), np.asarray(flat, dtype=np.int64)
    except OverflowError:
        at = next(i for i, v in enumerate(flat) if not -2 ** 63 <= v < 2 ** 63)
        face = int(np.searchsorted(np.cumsum(counts), at, side="right"))
        raise InputError(f"{p}: face {face} refers to vertex {_show(str(flat[at]))}, a number beyond "
                         f"any mesh; {EXPORT_AGAIN}") from None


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


def _too_many(p: Path, where: str, declared: str, need: int, have: int) -> InputError:
    """The error for a header that declares more data than the file can hold.

    Checked before anything is allocated, so that a corrupt count (2**31
    vertices in a 2 kB file) is refused at once instead of exhausting memory.
    """
    return InputError(f"{p}{where}: the header declares {declared}, which needs at least {need} bytes, "
                      f"but the file has only {have} bytes there: the header is corrupt or the file "
                      "truncated; copy or export it again")
