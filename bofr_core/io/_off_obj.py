"""OFF and OBJ readers
===================

Both keep the file's vertices exactly and in file order. OFF (ASCII, with or
without the ``OFF`` magic line, colours allowed) is parsed at numpy speed when
it is regular, line by line otherwise; OBJ reads ``v`` and ``f`` records and
counts ``l``/``p`` records as ignored cells.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from ._common import _block, _nums, _polys, _Raw, _show, _text_lines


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
                         f"'{_show(' '.join(rest))}'")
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
        raise InputError(f"{p}: the file ends after {what} its header promises: it is truncated "
                         "(or its counts are wrong); copy or export it again")
    verts = []
    for ln, t in rows[:nv]:
        verts.append(_nums(p, ln, t[:3], "3 vertex coordinates", need=3))
    counts: list[int] = []
    flat: list[int] = []
    for ln, t in rows[nv:nv + nf]:
        c = _nums(p, ln, t[:1], "the face size", int)[0]
        if len(t) < c + 1 or c < 0:
            raise InputError(f"{p}, line {ln}: face announces {_show(str(c))} vertices, got "
                             f"'{_show(' '.join(t))}'")
        counts.append(c)
        flat += _nums(p, ln, t[1:c + 1], "face vertex indices", int)  # extra tokens are colours
    return _Raw("off", np.asarray(verts, dtype=np.float64).reshape(-1, 3), *_polys(p, counts, flat))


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
    return _Raw("obj", np.asarray(verts, dtype=np.float64).reshape(-1, 3), *_polys(p, counts, flat),
                ignored_cells=ignored)
