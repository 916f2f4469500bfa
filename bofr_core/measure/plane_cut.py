"""Plane cuts
==========

The segments where a plane cuts a triangle mesh, chained along the mesh edges
they cross into polylines, and trimmed to a span: the geometry of
:mod:`bofr_core.measure.sections`. CAD frame, mm; deterministic.
"""
from __future__ import annotations

import numpy as np


def plane_cut(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray,
              normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments where a plane cuts a triangle mesh.

    A vertex on the plane counts as on its positive side (a symbolic shift),
    so a plane through vertices and edges still gives one segment per cut
    face and chains that meet at the mesh edges.

    Returns
    -------
    segments : ndarray, shape (k, 2, 3)
    faces : ndarray of int64, shape (k,)
        The face of each segment.
    edges : ndarray of int64, shape (k, 2)
        The mesh edge (key ``i * n + j``, ``i < j``) each end lies on.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    d = (v - origin) @ normal
    pos = d >= 0
    sp = pos[f]
    cut = np.flatnonzero(sp.any(axis=1) & ~sp.all(axis=1))
    k = len(cut)
    if k == 0:
        return np.zeros((0, 2, 3)), np.zeros(0, dtype=np.int64), np.zeros((0, 2), dtype=np.int64)
    fc = f[cut]
    a, b = fc, np.roll(fc, -1, axis=1)  # edges (0,1), (1,2), (2,0)
    crosses = pos[a] != pos[b]  # exactly two per cut face
    da, db = d[a], d[b]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, da / (da - db), 0.0)
    pts = v[a] + (v[b] - v[a]) * t[..., None]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key = lo * len(v) + hi
    order = np.argsort(~crosses, axis=1, kind="stable")[:, :2]
    rows = np.arange(k)[:, None]
    return pts[rows, order], cut, key[rows, order]


def chain_segments(edges: np.ndarray) -> list[list[tuple[int, bool]]]:
    """Chains of segments that share mesh edges: per chain, ``(segment,
    reversed)`` in walking order; open chains (ends on a mesh boundary) first."""
    use: dict[int, list[int]] = {}
    for s, (e0, e1) in enumerate(edges.tolist()):
        use.setdefault(e0, []).append(s)
        use.setdefault(e1, []).append(s)
    done = np.zeros(len(edges), dtype=bool)
    chains = []
    starts = [s for s, (e0, e1) in enumerate(edges.tolist()) if len(use[e0]) == 1 or len(use[e1]) == 1]
    for s0 in starts + list(range(len(edges))):
        if done[s0]:
            continue
        rev = len(use[int(edges[s0, 0])]) != 1 and len(use[int(edges[s0, 1])]) == 1
        chain, s = [], s0
        while s is not None and not done[s]:
            done[s] = True
            chain.append((s, rev))
            exit_edge = int(edges[s, 0] if rev else edges[s, 1])
            nxt = [x for x in use[exit_edge] if not done[x]]
            s = nxt[0] if nxt else None
            if s is not None:
                rev = int(edges[s, 1]) == exit_edge
        chains.append(chain)
    return chains


def polylines(segments: np.ndarray, edges: np.ndarray, faces: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Chained cut segments as (points (p+1, 3), face per piece (p,))."""
    out = []
    for chain in chain_segments(edges):
        pts = [segments[s, 1 if r else 0] for s, r in chain[:1]]
        pts += [segments[s, 0 if r else 1] for s, r in chain]
        out.append((np.array(pts), np.array([faces[s] for s, _ in chain], dtype=np.int64)))
    return out


def clip_segments(segments: np.ndarray, faces: np.ndarray, edges: np.ndarray, u: np.ndarray, origin: np.ndarray,
                  lo: float, hi: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut segments trimmed to ``lo <= (p - origin) . u <= hi`` (a trimmed
    end gets a fresh key: the chain ends there)."""
    pu = (segments - origin) @ u
    keep = (pu.max(axis=1) >= lo) & (pu.min(axis=1) <= hi)
    seg, fc, ed, pu = segments[keep].copy(), faces[keep], edges[keep].copy(), pu[keep]
    fresh = -1
    for i in range(len(seg)):
        for end in (0, 1):
            x = pu[i, end]
            if lo <= x <= hi:
                continue
            lim, other = (lo if x < lo else hi), pu[i, 1 - end]
            t = (lim - other) / (x - other) if x != other else 1.0
            seg[i, end] = seg[i, 1 - end] + (seg[i, end] - seg[i, 1 - end]) * t
            ed[i, end] = fresh
            fresh -= 1
    return seg, fc, ed


__all__ = ["plane_cut", "chain_segments", "polylines", "clip_segments"]
