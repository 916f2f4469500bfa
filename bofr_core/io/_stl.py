"""STL reader
==========

Binary and ASCII STL. STL is a triangle soup: exactly coincident vertices are
merged, in order of first occurrence.
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..errors import InputError
from ._common import _nums, _Raw, _show, _text_lines
from ._validate import _unique_rows

_STL_DTYPE = np.dtype([("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("a", "<u2")])


def _is_binary_stl(data: bytes) -> bool:
    """True if the size is exactly that of a binary STL announcing its triangle count."""
    return len(data) >= 84 and len(data) == 84 + 50 * struct.unpack_from("<I", data, 80)[0]


def _read_stl(p: Path, data: bytes) -> _Raw:
    n = struct.unpack_from("<I", data, 80)[0] if len(data) >= 84 else -1
    if _is_binary_stl(data):  # binary, even if the header says "solid"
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
            raise InputError(f"{p}, line {ln}: unexpected '{_show(t[0])}' in an ASCII STL; the file is "
                             "malformed (or a truncated binary STL whose header starts with 'solid')")
    if cur:
        raise InputError(f"{p}, line {last}: the file ends inside a facet: it is truncated; export it again")
    soup = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    return soup, np.asarray(counts, dtype=np.int64)
