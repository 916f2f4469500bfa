"""Surface deviation
=================

Signed REG -> CAD surface-profile deviation per vertex (exact point-to-triangle,
positive along the CAD normals), with the vertices that overhang the CAD
boundary flagged ``off_edge`` and measured by their normal component only.
See docs/measure.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..geometry import closest_on_segment
from ..mesh import Mesh
from ..proximity import SurfaceQuery
from ._base import BoundaryModel

OVERHANG_RATIO = 0.1
"""An off-edge overhang must exceed this fraction of the vertex's normal offset."""


@dataclass
class SurfaceDeviation:
    """Signed REG -> CAD surface deviations.

    Attributes
    ----------
    deviation : ndarray, shape (n,)
        Signed surface deviation, mm (positive along the CAD normal). For
        ``off_edge`` vertices the normal component only.
    distance : ndarray, shape (n,)
        Unsigned distance to the CAD surface, mm.
    closest : ndarray, shape (n, 3)
        Closest CAD point of each vertex.
    faces : ndarray, shape (n,)
        CAD triangle holding the closest point.
    normals : ndarray, shape (n, 3)
        CAD face normal at the closest point.
    off_edge : ndarray of bool, shape (n,)
        Closest CAD point on the CAD boundary with the vertex overhanging it.
    """

    deviation: np.ndarray
    distance: np.ndarray
    closest: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    off_edge: np.ndarray


def surface_deviation(
    points: np.ndarray,
    cad: Mesh,
    *,
    cad_query: Optional[SurfaceQuery] = None,
    eps: Optional[float] = None,
    _boundary: Optional[BoundaryModel] = None,
) -> SurfaceDeviation:
    """Signed surface-profile deviation of points from the CAD surface.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        REG vertices, mm.
    cad : Mesh
        Nominal CAD mesh (its face normals define the sign).
    cad_query : SurfaceQuery, optional
        Prebuilt query on ``cad``.
    eps : float, optional
        Geometric zero, mm: a closest point within ``eps`` of a boundary
        feature is on the boundary and an overhang must exceed ``eps``.
        Default ``1e-6 * max(cad.size, 1)``.

    Returns
    -------
    SurfaceDeviation

    Notes
    -----
    A closest point is on the CAD boundary when it is within ``eps`` of a
    boundary edge or vertex of its own closest face; the vertex overhangs when
    the in-plane part of its offset along the outward boundary normal exceeds
    ``eps + OVERHANG_RATIO * |normal component|`` (why both tests suffice:
    docs/measure.md, "Surface profile").
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cq = cad_query if cad_query is not None else SurfaceQuery(cad)
    bm = _boundary if _boundary is not None else BoundaryModel(cad)
    tol = 1e-6 * max(cad.size, 1.0) if eps is None else float(eps)
    signed, cpq = cq.signed_distance(p)
    c, fi = cpq.points, cpq.faces
    nrm = bm.face_normals[fi]
    w = p - c
    wn = np.einsum("ij,ij->i", w, nrm)
    w_in = w - wn[:, None] * nrm

    # Nearest boundary feature of the closest face: an edge (outward normal of
    # that edge) or a vertex (averaged outward direction of its two edges).
    v = cad.vertices
    f = cad.faces[fi]
    q = len(p)
    best = np.full(q, np.inf)
    out_dir = np.zeros((q, 3))
    for k in range(3):
        eb = bm.edge_is_boundary[fi, k]
        if np.any(eb):
            cp, _ = closest_on_segment(c[eb], v[f[eb, k]], v[f[eb, (k + 1) % 3]])
            d = np.linalg.norm(cp - c[eb], axis=1)
            idx = np.nonzero(eb)[0]
            better = d < best[idx]
            best[idx[better]] = d[better]
            out_dir[idx[better]] = bm.edge_out[fi[idx[better]], k]
    for k in range(3):
        vb = bm.vertex_is_boundary[f[:, k]]
        if np.any(vb):
            idx = np.nonzero(vb)[0]
            d = np.linalg.norm(v[f[idx, k]] - c[idx], axis=1)
            # At a boundary vertex the point is also on its edges; the vertex
            # direction is the right one there, so it wins within eps.
            take = d <= tol
            best[idx[take]] = d[take]
            out_dir[idx[take]] = bm.vertex_out[f[idx[take], k]]
    on_boundary = best <= tol
    # An overhang below OVERHANG_RATIO * |normal offset| is a facet artefact,
    # not a contour error: a normal offset of a faceted curved sheet pokes out
    # of its boundary by about d * sin(half the facet angle). Full distance and
    # normal component then differ by < 0.5 % anyway.
    overhang = np.einsum("ij,ij->i", w_in, out_dir)
    off_edge = on_boundary & (overhang > tol + OVERHANG_RATIO * np.abs(wn))
    dev = np.where(off_edge, wn, signed)
    return SurfaceDeviation(dev, cpq.distance, c, fi, nrm, off_edge)
