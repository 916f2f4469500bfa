"""PLY reader
==========

ASCII and binary (both byte orders) PLY. Vertices are kept exactly and in file
order; extra scalar vertex properties become point data (``k_x, k_y, k_z``
triples one (n, 3) array ``k``). The header's element counts are checked
against the bytes that follow it before anything is allocated.
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..errors import InputError
from ._common import _block, _nums, _polys, _Raw, _show, _text_lines

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4",
              "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_CODES = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}


def _read_ply(p: Path, data: bytes) -> _Raw:
    if not data.startswith(b"ply"):
        raise InputError(f"{p}: not a PLY file (it does not start with 'ply'); check the extension")
    end = data.find(b"end_header")
    if end < 0:
        raise InputError(f"{p}: the PLY header has no 'end_header' line: truncated or not a PLY file")
    nl = data.find(b"\n", end)
    body = len(data) if nl < 0 else nl + 1
    fmt, elements, ln = _ply_header(p, data[:end])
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
    # Vertex index lists by their usual names first, then any other integer list.
    lists = [face[k] for k in ("vertex_indices", "vertex_index") if _is_index_list(face.get(k))]
    lists += [val for val in face.values() if _is_index_list(val)]
    counts, flat = lists[0] if lists else (np.zeros(0, np.int64), np.zeros(0, np.int64))
    return _Raw(fmt, v, counts, flat, _ply_point_data(vert))


def _is_index_list(val: object) -> bool:
    return isinstance(val, tuple) and val[1].dtype.kind in "iu"


def _ply_header(p: Path, head: bytes) -> tuple[str, list, int]:
    """Format, elements [(name, count, [(prop, dtype[, list dtype])])] and the last header line."""
    fmt = None
    elements: list[tuple[str, int, list[tuple]]] = []
    ln = 0
    for ln, line in enumerate(_text_lines(head), 1):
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
                if _PLY_TYPES[t[2]][0] not in "iu":
                    raise InputError(f"{p}, line {ln}: the PLY list '{_show(t[4])}' has a non-integer "
                                     f"length type '{_show(t[2])}'; the header is corrupt: re-export it")
                elements[-1][2].append((t[4], _PLY_TYPES[t[2]], _PLY_TYPES[t[3]]))
            elif t[0] == "property":
                elements[-1][2].append((t[2], _PLY_TYPES[t[1]]))
            else:
                raise ValueError
        except (IndexError, KeyError, ValueError):
            raise InputError(f"{p}, line {ln}: malformed PLY header line '{_show(line.strip())}'; "
                             "the file is corrupt: re-export it") from None
        if t[0] == "element" and elements[-1][1] < 0:
            raise InputError(f"{p}, line {ln}: the PLY header declares a negative number of "
                             f"'{_show(t[1])}' elements ({_show(t[2])}); the file is corrupt: re-export it")
    if fmt is None:
        raise InputError(f"{p}: the PLY header has no 'format' line; the file is corrupt")
    for name, count, props in elements:
        if count and not props:
            raise InputError(f"{p}: the PLY element '{_show(name)}' has no properties; "
                             "the header is corrupt: re-export it")
    return fmt, elements, ln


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
    return InputError(f"{p}: truncated: the PLY header promises {count} '{_show(name)}' elements but the "
                      f"file ends after {done} of them (a truncated file or a corrupt header); "
                      "copy or export the file again")


def _list_values(p: Path, counts: list, items: list, item_type: str) -> tuple[np.ndarray, np.ndarray]:
    """List lengths and flat values: int64 for integer lists (vertex indices), float64 otherwise."""
    if item_type[0] in "iu":
        return _polys(p, counts, items)
    return np.asarray(counts, dtype=np.int64), np.asarray(items, dtype=np.float64)


def _ply_binary_element(p: Path, buf: bytes, pos: int, el: tuple, bo: str) -> tuple[dict, int]:
    """Read one binary element; returns {prop: array or (counts, flat)} and the new position."""
    name, count, props = el
    if count == 0:
        return {pr[0]: np.zeros(0) if len(pr) == 2 else
                (np.zeros(0, np.int64), np.zeros(0, pr[2])) for pr in props}, pos
    if all(len(pr) == 2 for pr in props):
        dt = np.dtype([(f"f{i}", bo + pr[1]) for i, pr in enumerate(props)])
        if pos + dt.itemsize * count > len(buf):
            raise _truncated(p, name, count, (len(buf) - pos) // max(dt.itemsize, 1))
        rec = np.frombuffer(buf, dt, count, pos)
        return {pr[0]: rec[f"f{i}"] for i, pr in enumerate(props)}, pos + dt.itemsize * count
    # Fast path: every record has the same list lengths as the first (e.g. all triangles).
    fields, q, fits = [], pos, True
    for i, pr in enumerate(props):
        if len(pr) == 2:
            fields.append((f"f{i}", bo + pr[1]))
            q += np.dtype(pr[1]).itemsize
        else:
            if q + np.dtype(pr[1]).itemsize > len(buf):
                raise _truncated(p, name, count, 0)
            c = int(np.frombuffer(buf, bo + pr[1], 1, q)[0])
            q += np.dtype(pr[1]).itemsize + max(c, 0) * np.dtype(pr[2]).itemsize
            fits = fits and c >= 0 and q <= len(buf)  # an absurd first length: the slow path says so
            fields += [(f"n{i}", bo + pr[1]), (f"f{i}", bo + pr[2], (max(c, 0) if fits else 0,))]
    dt = np.dtype(fields)
    if fits and pos + dt.itemsize * count <= len(buf):
        rec = np.frombuffer(buf, dt, count, pos)
        if all(np.all(rec[f"n{i}"] == rec[f"n{i}"][0]) for i, pr in enumerate(props) if len(pr) == 3):
            out = {pr[0]: rec[f"f{i}"] if len(pr) == 2 else
                   (rec[f"n{i}"].astype(np.int64), _fixed_list(rec[f"f{i}"], pr[2]))
                   for i, pr in enumerate(props)}
            return out, pos + dt.itemsize * count
    # Slow path: variable-length lists, record by record.
    cols: list[list] = [[] for _ in props]
    flats: list[list] = [[] for _ in props]
    for r in range(count):
        for i, pr in enumerate(props):
            s = struct.Struct(bo + _CODES[pr[1]])
            if pos + s.size > len(buf):
                raise _truncated(p, name, count, r)
            val = s.unpack_from(buf, pos)[0]
            pos += s.size
            cols[i].append(val)
            if len(pr) == 3:
                if val < 0:
                    raise InputError(f"{p}, byte {pos - s.size}: negative list length in '{_show(name)}' "
                                     f"element {r}; the file is corrupt: copy or export it again")
                if pos + val * np.dtype(pr[2]).itemsize > len(buf):
                    raise _truncated(p, name, count, r)
                s = struct.Struct(f"{bo}{val}{_CODES[pr[2]]}")
                flats[i] += s.unpack_from(buf, pos)
                pos += s.size
    out = {pr[0]: np.asarray(cols[i], dtype=pr[1]) if len(pr) == 2 else
           _list_values(p, cols[i], flats[i], pr[2]) for i, pr in enumerate(props)}
    return out, pos


def _fixed_list(a: np.ndarray, item_type: str) -> np.ndarray:
    return (a.astype(np.int64) if item_type[0] in "iu" else a.astype(np.float64)).ravel()


def _ply_ascii(p: Path, data: bytes, body: int, elements: list, first_line: int) -> dict:
    lines = _text_lines(data[body:])
    k, values = 0, {}
    for name, count, props in elements:
        fast = None
        if all(len(pr) == 2 for pr in props):
            fast = _block(lines[k:k + count], count, len(props), np.float64)
            if fast is not None:
                values[name] = {pr[0]: fast[:, i] for i, pr in enumerate(props)}
        elif len(props) == 1 and props[0][2][0] in "iu":  # a face element of triangles only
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
                raise InputError(f"{p}: the file ends after {r} of the {count} '{_show(name)}' elements "
                                 "its header promises: it is truncated (or its header corrupt); "
                                 "copy or export it again")
            ln, t, j = first_line + k, lines[k].split(), 0
            k += 1
            for i, pr in enumerate(props):
                if j >= len(t):
                    raise InputError(f"{p}, line {ln}: too few values for a '{_show(name)}' element")
                if len(pr) == 2:
                    cols[i].append(_nums(p, ln, t[j:j + 1], f"'{_show(pr[0])}'")[0])
                    j += 1
                else:
                    c = _nums(p, ln, t[j:j + 1], "a list length", int)[0]
                    if c < 0 or j + 1 + c > len(t):
                        raise InputError(f"{p}, line {ln}: list announces {_show(str(c))} values, got "
                                         f"'{_show(lines[k - 1].strip())}'")
                    cols[i].append(c)
                    kind = int if pr[2][0] in "iu" else float
                    flats[i] += _nums(p, ln, t[j + 1:j + 1 + c], f"'{_show(pr[0])}' values", kind)
                    j += 1 + c
        values[name] = {pr[0]: np.asarray(cols[i], dtype=np.float64) if len(pr) == 2
                        else _list_values(p, cols[i], flats[i], pr[2]) for i, pr in enumerate(props)}
    return values
