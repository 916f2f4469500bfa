"""Contour arcs
============

The circular arcs a mesh's boundary polylines sample: a mesh CAD's curved
contour edges (fillets, bulges, hole circles) are chords, their middles up
to the export's chord tolerance inside a convex arc and outside a hole.
:func:`edge_curvature` gives every boundary edge the curvature of the arc
it is a chord of (0: a line), :func:`arc_distance` the signed in-plane
distance of points to those arcs. One rule for the thin-sheet registrar's
boundary term (:mod:`bofr_core.registration._sheet_contour`) and the
contour measurement (:mod:`bofr_core.measure.contours`). See
docs/registration-sheet.md, "The contour and the chords", and
docs/measure.md, "Contour profile".
"""
from __future__ import annotations

import numpy as np

from .geometry import unit

__all__ = ["CORNER_ANGLE_DEG", "AGREE_REL", "AGREE_ABS_MM", "loop_neighbours", "vertex_curvature",
           "edge_curvature", "arc_distance"]

CORNER_ANGLE_DEG = 30.0
"""A loop vertex turning by more than this (degrees) is a corner: no arc runs through it
(also :data:`bofr_core.measure.contours.DEFAULT_CORNER_ANGLE_DEG`)."""
AGREE_REL = 0.1
"""Two curvatures describe the same arc over an edge when their sagittas over it differ by at most
this fraction of the larger one ..."""
AGREE_ABS_MM = 5e-4
"""... or by at most this (mm): a CAD written in single precision (STL, most PLY) has its vertices
rounded by up to ~3e-5 mm at 500 mm, and a straight edge's neighbours then see a spurious
sagitta of that order, far below this."""


def loop_neighbours(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Previous and next half-edge of every boundary half-edge.

    Parameters
    ----------
    seg : ndarray of int64, shape (s, 2)
        Half-edges as (start, end) vertex indices, chained into loops.

    Returns
    -------
    prv, nxt : ndarray of int64, shape (s,)
        -1 where a vertex starts or ends more than one half-edge (loops
        touching there: no neighbour to trust).
    """
    s = len(seg)
    nxt = np.full(s, -1, dtype=np.int64)
    prv = np.full(s, -1, dtype=np.int64)
    if not s:
        return prv, nxt
    starts, first, s_count = np.unique(seg[:, 0], return_index=True, return_counts=True)
    ends, e_count = np.unique(seg[:, 1], return_counts=True)
    v = seg[:, 1]
    pos = np.minimum(np.searchsorted(starts, v), len(starts) - 1)
    ok = (starts[pos] == v) & (s_count[pos] == 1) & (e_count[np.searchsorted(ends, v)] == 1)
    j = np.flatnonzero(ok)
    nxt[j] = first[pos[j]]
    prv[nxt[j]] = j
    return prv, nxt


def vertex_curvature(s0: np.ndarray, s1: np.ndarray, m: np.ndarray, prv: np.ndarray,
                     corner_angle_deg: float = CORNER_ANGLE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Signed in-plane curvature at the start vertex of every half-edge, and whether it is usable.

    Menger curvature of (previous start, start, end), its in-plane share
    (the turn along the outward normals ``m``; a contour that follows a
    curved sheet also bends along the sheet's normal, which is no curve of the
    contour), + where the contour turns away from ``m`` (a convex arc; holes
    are concave). Not usable at corners (a turn over ``corner_angle_deg``)
    and where the loop has no previous half-edge.

    Parameters
    ----------
    s0, s1 : ndarray, shape (s, 3)
        Half-edge start and end points.
    m : ndarray, shape (s, 3)
        In-plane outward unit normal of each half-edge.
    prv : ndarray of int64, shape (s,)
        Previous half-edge in the loop, -1 if none.
    corner_angle_deg : float
        Turning angle above which a vertex is a corner, degrees.

    Returns
    -------
    kappa : ndarray, shape (s,)
        1/mm (0 where not usable).
    usable : ndarray of bool, shape (s,)
    """
    has = prv >= 0
    p = np.where(has[:, None], s0[np.maximum(prv, 0)], s0)
    e1, e2 = s0 - p, s1 - s0
    l1, l2 = np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1)
    l3 = np.linalg.norm(s1 - p, axis=1)
    area2 = np.linalg.norm(np.cross(e1, e2), axis=1)
    den = l1 * l2 * l3
    menger = np.divide(2.0 * area2, den, out=np.zeros_like(den), where=den > 0)
    dt = unit(e2) - unit(e1)
    ldt = np.linalg.norm(dt, axis=1)
    m_v = unit(np.where(has[:, None], m[np.maximum(prv, 0)], m) + m)
    turn = np.einsum("ij,ij->i", dt, m_v)
    kappa = -menger * np.divide(turn, ldt, out=np.zeros_like(turn), where=ldt > 0)
    cos_turn = np.einsum("ij,ij->i", unit(e1), unit(e2))
    usable = has & (den > 0) & (cos_turn > np.cos(np.radians(corner_angle_deg)))
    return np.where(usable, kappa, 0.0), usable


def edge_curvature(s0: np.ndarray, s1: np.ndarray, m: np.ndarray, seg: np.ndarray,
                   corner_angle_deg: float = CORNER_ANGLE_DEG) -> np.ndarray:
    """Signed in-plane curvature (s,) of the arc each boundary edge is a chord of (0: a line).

    Each end vertex of an edge gives the circle through it and its two
    neighbours. On an arc both agree and the edge takes their mean; where a
    line meets an arc (or two arcs meet) the shared vertex's circle mixes the
    two, and the edge takes the end whose circle its own outer neighbour
    confirms (the same curvature one vertex further on); next to a corner,
    the other end's if confirmed. Otherwise the smaller curvature of two
    bending the same way (never more sagitta than both ends see), else 0.
    So the edges of lines, fillets, bulges and hole circles each get their
    own primitive's curvature; an arc of one or two edges may get less.

    Parameters
    ----------
    s0, s1 : ndarray, shape (s, 3)
        Boundary half-edge start and end points (faces on their left).
    m : ndarray, shape (s, 3)
        In-plane outward unit normals.
    seg : ndarray of int64, shape (s, 2)
        The half-edges' vertex indices (their loops).
    corner_angle_deg : float
        Turning angle above which a vertex is a corner, degrees.

    Returns
    -------
    ndarray, shape (s,)
        1/mm, + convex (the arc bulges along ``m``).
    """
    prv, nxt = loop_neighbours(seg)
    kv, ok = vertex_curvature(s0, s1, m, prv, corner_angle_deg)
    L2 = np.einsum("ij,ij->i", s1 - s0, s1 - s0)

    def pick(i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Curvature at the start of half-edge ``i`` (-1: none) and whether it is usable."""
        return np.where(i >= 0, kv[np.maximum(i, 0)], 0.0), (i >= 0) & ok[np.maximum(i, 0)]

    def agree(ka: np.ndarray, kb: np.ndarray) -> np.ndarray:
        """Same arc over the edge: sagittas ``k L^2 / 8`` close (AGREE_REL, AGREE_ABS_MM)."""
        sa, sb = ka * L2 / 8.0, kb * L2 / 8.0
        return np.abs(sa - sb) <= AGREE_REL * np.maximum(np.abs(sa), np.abs(sb)) + AGREE_ABS_MM

    ka, oka = kv, ok
    kb, okb = pick(nxt)
    kpa, okpa = pick(prv)
    nn = np.where(nxt >= 0, nxt[np.maximum(nxt, 0)], -1)
    knb, oknb = pick(nn)
    a_conf = oka & okpa & agree(ka, kpa)  # start vertex's circle confirmed one vertex back
    b_conf = okb & oknb & agree(kb, knb)  # end vertex's circle confirmed one vertex on
    same = (np.sign(ka) == np.sign(kb)) & oka & okb
    k = np.where(same, np.sign(ka) * np.minimum(np.abs(ka), np.abs(kb)), 0.0)
    k = np.where(a_conf & ~b_conf, ka, k)
    k = np.where(b_conf & ~a_conf, kb, k)
    k = np.where(oka & okb & agree(ka, kb), 0.5 * (ka + kb), k)
    k[np.abs(k) * np.sqrt(L2) >= 1.9] = 0.0  # half a circle or more per edge: no arc to trust
    return k


def arc_distance(x: np.ndarray, mid: np.ndarray, t: np.ndarray, m: np.ndarray, half: np.ndarray,
                 k: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed in-plane distance of points to the arcs of their edges, and the arcs' normals there.

    In each edge's plane (tangent ``t``, outward normal ``m``; the part of
    ``x - mid`` along the sheet's normal is left out, as for a chord), with
    ``(u, w)`` the point's coordinates from the chord's mid-point and ``g =
    sqrt(1 - (k half)^2)``: distance ``(k (u^2 + w^2 - half^2) + 2 w g) /
    (1 + sqrt((k u)^2 + (k w + g)^2))`` (the circle through the chord's ends
    of curvature ``k``; no cancellation as ``k -> 0``, where it is ``w``, the
    chord's), normal along ``k u t + (k w + g) m``.

    Parameters
    ----------
    x : ndarray, shape (q, 3)
        Points.
    mid, t, m : ndarray, shape (q, 3)
        Each point's edge: chord mid-point, unit tangent, in-plane outward unit normal.
    half : ndarray, shape (q,)
        Half the chord length, mm.
    k : ndarray, shape (q,)
        Signed curvature of the edge's arc (:func:`edge_curvature`), 1/mm.

    Returns
    -------
    dist : ndarray, shape (q,)
        Signed in-plane distance, mm (+ outward).
    normal : ndarray, shape (q, 3)
        The arc's in-plane outward unit normal at the closest point.
    closest : ndarray, shape (q, 3)
        The closest point of the arc, in the edge's plane.
    """
    r = x - mid
    u = np.einsum("ij,ij->i", r, t)
    w = np.einsum("ij,ij->i", r, m)
    g = np.sqrt(np.maximum(1.0 - (k * half) ** 2, 0.0))
    nu, nw = k * u, k * w + g
    ln = np.sqrt(nu * nu + nw * nw)
    dist = (k * (u * u + w * w - half * half) + 2.0 * w * g) / (1.0 + ln)
    nu, nw = nu / ln, nw / ln
    normal = nu[:, None] * t + nw[:, None] * m
    closest = mid + (u - dist * nu)[:, None] * t + (w - dist * nw)[:, None] * m
    return dist, normal, closest
