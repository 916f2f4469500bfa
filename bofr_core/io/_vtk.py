"""Legacy VTK reader
=================

POLYDATA and UNSTRUCTURED_GRID surfaces of the legacy ``.vtk`` format (ASCII
or big-endian BINARY, cell arrays before and from file version 5.1), parsed
here rather than by VTK: VTK's legacy reader trusts the counts and cell sizes
in the file and can crash the whole process on a corrupt one. Every count is
checked against the bytes left before anything is allocated.

The rules follow ``vtkDataReader``: keywords and type names are
case-insensitive prefixes; of the point data the first SCALARS (or
COLOR_SCALARS), VECTORS, NORMALS, ... of each kind is kept, and every FIELD
array; cell data is read past and dropped.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from ..errors import InputError
from ._common import EXPORT_AGAIN, _Raw, _show, _too_many

_WORD = re.compile(rb"\S+")
_BLANKS = re.compile(rb"[ \r\n]*")
_INT = re.compile(r"[+-]?\d+")
# Type names in vtkDataReader::ReadArray's order: (name, dtype in a binary file, prefix match).
_TYPES = (("bit", "bit", True), ("char", "i1", False), ("signed_char", "i1", False),
          ("unsigned_char", "u1", True), ("short", ">i2", True), ("unsigned_short", ">u2", True),
          ("vtkidtype", ">i4", True), ("int", ">i4", True), ("unsigned_int", ">u4", True),
          ("long", ">i8", True), ("unsigned_long", ">u8", True), ("vtktypeint64", ">i8", True),
          ("vtktypeuint64", ">u8", True), ("float", ">f4", True), ("double", ">f8", True),
          ("string", "str", True), ("utf8_string", "str", True))
#: Point attributes with one kept array each (COLOR_SCALARS share the scalars' slot), and
#: their number of components; None: read from the header.
_ATTRIBUTES = (("scalars", "scalars", None), ("color_scalars", "scalars", None),
               ("vectors", "vectors", 3), ("normals", "normals", 3), ("tensors6", "tensors", 6),
               ("tensors", "tensors", 9), ("texture_coordinates", "tcoords", None),
               ("global_ids", "global_ids", 1), ("pedigree_ids", "pedigree_ids", 1),
               ("edge_flags", "edge_flags", 1))


def _decode(name: str) -> str:
    """A name with VTK's %XX escapes decoded."""
    return re.sub(r"%([0-9A-Fa-f]{2})", lambda m: chr(int(m.group(1), 16)), name)


class _Cursor:
    """A position in the bytes of a legacy VTK file, reading words, counts and arrays."""

    def __init__(self, p: Path, data: bytes) -> None:
        self.p, self.data, self.pos, self.binary = p, data, 0, False

    def fail(self, what: str, fix: str = EXPORT_AGAIN) -> InputError:
        return InputError(f"{self.p}, byte {self.pos}: {what}; {fix}")

    def line(self) -> str:
        end = self.data.find(b"\n", self.pos)
        end = len(self.data) if end < 0 else end
        out, self.pos = self.data[self.pos:end], min(end + 1, len(self.data))
        return out.rstrip(b"\r").decode("latin-1")

    def next_word(self) -> Optional[str]:
        m = _WORD.search(self.data, self.pos)
        if m is None:
            return None
        self.pos = m.end()
        return m.group().decode("latin-1")

    def word(self, what: str) -> str:
        w = self.next_word()
        if w is None:
            raise self.fail(f"the file ends where {what} should be")
        return w

    def count(self, what: str) -> int:
        w = self.word(what)
        if not _INT.fullmatch(w) or int(w) < 0:
            raise self.fail(f"expected {what} (a whole number >= 0), got '{_show(w)}'")
        return int(w)

    def values(self, vtype: str, count: int, what: str) -> Optional[np.ndarray]:
        """``count`` values of VTK type ``vtype``, flat; None for bit and string arrays (skipped)."""
        t = vtype.lower()
        dt = next((d for name, d, prefix in _TYPES if t.startswith(name) if prefix or t == name), None)
        if dt is None:
            raise self.fail(f"unsupported data type '{_show(vtype)}' for {what}")
        if count == 0:  # VTK reads nothing, not even the end of the line
            return None if dt in ("str", "bit") else np.zeros(0, dt)
        if dt == "str":
            self._skip_strings(count, what)
            return None
        start, a = self.pos, None
        if self.binary:
            nl = self.data.find(b"\n", self.pos)
            start = len(self.data) if nl < 0 else nl + 1
            nbytes = (count + 7) // 8 if dt == "bit" else count * np.dtype(dt).itemsize
            if start + nbytes > len(self.data):
                raise _too_many(self.p, f", byte {start}", f"{count} {what}", nbytes, len(self.data) - start)
            if dt != "bit":
                a = np.frombuffer(self.data, dt, count, start)
            self.pos = start + nbytes
        else:
            toks, end = self._tokens(start, count)
            if len(toks) < count:
                raise self.fail(f"the file ends after {len(toks)} of the {count} {what}")
            kind = np.float64 if dt[-2] == "f" else np.int64
            try:
                a = np.array(toks, dtype=kind)
            except (ValueError, OverflowError):
                raise InputError(f"{self.p}, byte {start}: cannot read {what}: "
                                 f"'{_show(_bad_token(toks, kind))}' is not a number; {EXPORT_AGAIN}") from None
            if dt == "bit":
                a = None
            elif dt[-2:] == "f4":
                with np.errstate(over="ignore"):  # beyond float32: inf, refused later as such
                    a = a.astype(np.float32)  # VTK parses "float" data as float32
            self.pos = end
        self._skip_metadata()
        return a

    def _tokens(self, start: int, count: int) -> tuple[list[bytes], int]:
        """Up to ``count`` words from ``start`` and where they end.

        Split from a window that grows as needed, never from a copy of the rest
        of the file (which would make a file of many small arrays quadratic).
        """
        count = min(count, len(self.data))  # no more words than bytes (and a count C can take)
        width = 64 + 24 * count
        while True:
            end = min(len(self.data), start + width)
            parts = self.data[start:end].split(None, count)
            if len(parts) > count:  # the words are complete: a separator follows the last one
                return parts[:count], end - len(parts[count])
            if end == len(self.data):
                return parts, end
            width *= 2

    def _skip_strings(self, count: int, what: str) -> None:
        if not self.binary:
            self.line()  # the rest of the header line; then one string per line
            for _ in range(count):
                if self.pos >= len(self.data):
                    raise self.fail(f"the file ends inside the {count} {what}")
                self.line()
            return
        self.line()
        for _ in range(count):  # VTK's length prefixes: the first byte's top two bits give the width
            if self.pos >= len(self.data):
                raise self.fail(f"the file ends inside the {count} {what}")
            b = self.data[self.pos]
            width = {3: 1, 2: 2, 1: 4, 0: 8}[b >> 6]
            head = self.data[self.pos:self.pos + width]
            n = int.from_bytes(head, "big") & ((1 << (8 * width - 2)) - 1 if width < 8 else -1)
            self.pos += width + n
            if self.pos > len(self.data):
                raise self.fail(f"the file ends inside the {count} {what}")

    def _skip_metadata(self) -> None:
        """Skip an array's METADATA block (lines up to an empty one), as VTK does."""
        q = _BLANKS.match(self.data, self.pos).end()
        if self.data[q:q + 8].lower() != b"metadata":
            return
        self.pos = q
        self.line()
        while self.pos < len(self.data) and self.line() != "":
            pass

    def cells(self, major: int, what: str) -> tuple[np.ndarray, np.ndarray]:
        """(counts, flat) of a cell section whose keyword was just read."""
        at = self.pos
        if major < 5:
            ncells, size = self.count(f"the number of {what}"), self.count(f"the {what} size")
            data = self.values("int", size, f"{what} values")
            return _legacy_cells(self.p, at, what, ncells, np.zeros(0, np.int64) if data is None
                                 else data.astype(np.int64))
        n_off, n_conn = self.count(f"the number of {what} offsets"), self.count(f"the {what} size")
        if n_off < 1:  # VTK reads no OFFSETS/CONNECTIVITY then
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        off, conn = self._cell_array("offsets", n_off, what), self._cell_array("connectivity", n_conn, what)
        if off[0] != 0 or np.any(off[1:] < off[:-1]) or off[-1] != n_conn:  # no subtraction: no overflow
            raise InputError(f"{self.p}, byte {at}: the {what} offsets ({off[0]}..{off[-1]}) do not match "
                             f"their {n_conn} connectivity entries; {EXPORT_AGAIN}")
        return np.diff(off), conn

    def _cell_array(self, key: str, n: int, what: str) -> np.ndarray:
        if self.word(key.upper()).lower() != key:
            raise self.fail(f"expected {key.upper()} in the {what} section")
        a = self.values(self.word(f"the {key} data type"), n, f"{what} {key}")
        if a is None or a.dtype.kind not in "iu":
            raise self.fail(f"the {what} {key} must be integers")
        return a.astype(np.int64)

    def fields(self) -> Iterator[tuple[str, np.ndarray, int]]:
        """The arrays (name, flat values, components) of a FIELD section."""
        self.word("the field name")
        for _ in range(self.count("the number of field arrays")):
            name = self.word("a field array name")
            if name == "NULL_ARRAY":
                continue
            ncomp, ntuples = self.count("the number of components"), self.count("the number of tuples")
            a = self.values(self.word("the array's data type"), ncomp * ntuples, f"values of '{_show(name)}'")
            yield _decode(name), a, ncomp


def _bad_token(toks: list[bytes], kind: type) -> bytes:
    """The first token that does not parse as ``kind`` (float64 or int64)."""
    for s in toks:
        try:
            if kind is np.float64:
                float(s)
            elif not (_INT.fullmatch(s.decode("latin-1")) and -2 ** 63 <= int(s) < 2 ** 63):
                return s
        except ValueError:
            return s
    return toks[0]


def _legacy_cells(p: Path, at: int, what: str, ncells: int, data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cells stored as [n, i_1..i_n, n, ...] (file versions before 5.1), checked against their count."""
    size = len(data)
    fail = f"{p}, byte {at}: the {what} header declares {ncells} cells in {size} values"
    if ncells > size:
        raise InputError(f"{fail}, more cells than values; {EXPORT_AGAIN}")
    if ncells and size % ncells == 0 and np.all(data[::size // ncells] == size // ncells - 1):
        k = size // ncells  # all cells of one size (e.g. triangles): no walk needed
        return np.full(ncells, k - 1, np.int64), data.reshape(ncells, k)[:, 1:].ravel()
    vals, counts, i = data.tolist(), [], 0
    for c in range(ncells):
        k = vals[i] if i < size else -1
        if k < 0 or i + 1 + k > size:
            raise InputError(f"{fail}, but cell {c} (size {k}) runs past them; {EXPORT_AGAIN}")
        counts.append(k)
        i += 1 + k
    if i != size:
        raise InputError(f"{fail}, but the cells use {i} of them; {EXPORT_AGAIN}")
    counts_a = np.asarray(counts, dtype=np.int64)
    is_count = np.zeros(size, bool)
    is_count[np.cumsum(counts_a + 1) - counts_a - 1] = True
    return counts_a, data[~is_count]


def _strips(counts: np.ndarray, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangle strips (counts (m,), flat indices) to triangles, every other one flipped so
    that all keep the strip's orientation: (i, i+1, i+2), then (i+2, i+1, i+3) as (i+1, i, i+2)..."""
    ntri = np.maximum(counts - 2, 0)
    j = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri)  # triangle j of its strip
    s = np.repeat(np.cumsum(counts) - counts, ntri) + j
    odd = j % 2 == 1
    a, b = flat[s], flat[s + 1]
    tris = np.column_stack([np.where(odd, b, a), np.where(odd, a, b), flat[s + 2]])
    return np.full(len(tris), 3, dtype=np.int64), tris.astype(np.int64).ravel()


def _point_data(arrays: dict, n: int) -> dict:
    """Named numeric arrays with 1 or 3 components and one tuple per point, as float64."""
    return {name: a.astype(np.float64).reshape((n,) if ncomp == 1 else (n, 3))
            for name, (a, ncomp) in arrays.items()
            if name and a is not None and ncomp in (1, 3) and a.size == n * ncomp}


def _attributes(c: _Cursor, n: int, npts: int, point: bool) -> dict:
    """Read POINT_DATA/CELL_DATA sections to the end of the file; the kept point arrays."""
    arrays: dict = {}
    taken: set = set()
    while (w := c.next_word()) is not None:
        k = w.lower()
        spec = next((s for s in _ATTRIBUTES if k.startswith(s[0])), None)
        if spec is not None:
            name = _decode(c.word("the array name"))
            a, ncomp = _attribute(c, spec[0], spec[2], n)
            if point and spec[1] not in taken:
                taken.add(spec[1])
                arrays[name] = (a, ncomp)
        elif k.startswith("lookup_table"):
            c.word("the table name")
            size = c.count("the table size")
            c.values("unsigned_char" if c.binary else "float", 4 * size, "lookup table values")
        elif k.startswith("field"):
            for name, a, ncomp in c.fields():
                if point:
                    arrays[name] = (a, ncomp)
        elif k.startswith("cell_data" if point else "point_data"):
            point, n = not point, c.count("the number of values")
        else:
            raise c.fail(f"unsupported {'point' if point else 'cell'} data keyword '{_show(w)}'")
    return _point_data(arrays, npts)


def _attribute(c: _Cursor, key: str, ncomp: Optional[int], n: int) -> tuple[Optional[np.ndarray], int]:
    """The values of one attribute array (its name already read) and its number of components."""
    if key == "color_scalars":
        ncomp = c.count("the number of colour components")
        if c.binary:
            return c.values("unsigned_char", n * ncomp, "colour values"), ncomp
        f = c.values("float", n * ncomp, "colour values")
        if f is None:
            return None, ncomp
        with np.errstate(invalid="ignore"):  # NaN colours: any byte (VTK's cast is undefined too)
            return np.clip(255.0 * f.astype(np.float64) + 0.5, 0, 255).astype(np.uint8), ncomp
    if key == "texture_coordinates":
        ncomp = c.count("the texture dimension")
        if not 1 <= ncomp <= 3:
            raise c.fail(f"texture coordinates of dimension {ncomp} (VTK allows 1 to 3)")
    vtype = c.word("the data type")
    if key == "scalars":
        ncomp, k = 1, c.word("LOOKUP_TABLE")
        if k.lower() != "lookup_table":
            m = _INT.match(k)  # VTK's atoi
            if not m or int(m.group()) < 1:
                raise c.fail(f"expected the number of components or LOOKUP_TABLE, got '{_show(k)}'")
            ncomp, k = int(m.group()), c.word("LOOKUP_TABLE")
        if k.lower() != "lookup_table":
            raise c.fail("SCALARS must be followed by LOOKUP_TABLE (e.g. 'LOOKUP_TABLE default')")
        c.word("the lookup table name")
    return c.values(vtype, n * ncomp, "attribute values"), ncomp


def _read_vtk(p: Path, data: bytes) -> _Raw:
    c = _Cursor(p, data)
    first = c.line()
    if not first.startswith("# vtk DataFile"):
        raise InputError(f"{p}: not a legacy VTK file (no '# vtk DataFile' header); re-export it")
    m = re.match(r"\s*(\d+)\.(\d+)", first[22:])
    major = int(m.group(1)) if m else 0
    c.line()  # the title
    mode = c.word("ASCII or BINARY").lower()
    if not mode.startswith(("ascii", "binary")):
        raise c.fail(f"expected ASCII or BINARY, got '{_show(mode)}'")
    c.binary = mode.startswith("binary")
    kw = c.next_word()
    kind = c.word("the dataset type").upper() if kw and kw.lower().startswith("dataset") else "(none)"
    if not kind.startswith(("POLYDATA", "UNSTRUCTURED_GRID")):
        raise InputError(f"{p}: the VTK dataset is {_show(kind)}; BOFR reads POLYDATA or UNSTRUCTURED_GRID "
                         "surfaces: extract the surface first (e.g. ParaView 'Extract Surface')")
    poly = kind.startswith("POLYDATA")
    sections = ("vertices", "lines", "polygons", "triangle_strips") if poly else ("cells",)
    pts, cells, types, point_data = None, {}, None, {}
    while (w := c.next_word()) is not None:
        k = w.lower()
        sec = next((s for s in sections if k.startswith(s)), None)
        if k.startswith("field"):
            for _ in c.fields():  # field data of the whole dataset: not used
                pass
        elif k.startswith("points"):
            n = c.count("the number of points")
            pts = c.values(c.word("the points' data type"), 3 * n, f"coordinates of the {n} POINTS")
            if pts is None:
                raise c.fail("the point coordinates must be numbers")
        elif sec is not None:
            cells[sec] = c.cells(major, sec.upper())
        elif not poly and k.startswith("cell_types"):
            types = c.values("int", c.count("the number of cell types"), "cell types")
        elif k.startswith(("cell_data", "point_data")):
            npts = 0 if pts is None else len(pts) // 3
            n = c.count("the number of values")
            have = npts if k.startswith("point_data") else sum(len(cs[0]) for cs in cells.values())
            if n != have:
                raise c.fail(f"{w.upper()} announces {n} values for {have} "
                             f"{'points' if k.startswith('point') else 'cells'}")
            point_data = _attributes(c, n, npts, point=k.startswith("point_data"))
            break
        else:
            raise c.fail(f"unknown keyword '{_show(w)}' in a VTK {kind}")
    v = np.zeros((0, 3)) if pts is None else pts.astype(np.float64).reshape(-1, 3)
    return _surface(p, v, cells, types, point_data, poly)


def _surface(p: Path, v: np.ndarray, cells: dict, types: Optional[np.ndarray], point_data: dict,
             poly: bool) -> _Raw:
    """The triangles and polygons of the cells read, the rest counted as ignored."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if poly:
        counts, flat = cells.get("polygons", empty)
        sc, sf = _strips(*cells.get("triangle_strips", empty))
        ignored = len(cells.get("vertices", empty)[0]) + len(cells.get("lines", empty)[0])
        return _Raw("vtk", v, np.r_[counts, sc], np.r_[flat, sf], point_data, ignored)
    counts, flat = cells.get("cells", empty)
    if types is None or "cells" not in cells:
        return _Raw("vtk", v, *empty, point_data)
    types = types.astype(np.int64)
    if len(types) != len(counts):
        raise InputError(f"{p}: CELL_TYPES lists {len(types)} types for {len(counts)} cells; {EXPORT_AGAIN}")
    surface = np.isin(types, (5, 7, 9))  # triangle, polygon, quad
    other = ~surface & ~np.isin(types, (1, 2, 3, 4))  # vertex/line cells are ignored
    if other.any():
        raise InputError(f"{p}: contains {int(other.sum())} cells that are not triangles or polygons "
                         f"(VTK cell type {types[other][0]}); extract the surface as triangles first")
    keep = np.repeat(surface, counts)
    return _Raw("vtk", v, counts[surface], flat[keep], point_data, int((~surface).sum()))
