"""Proximity
=========

Exact closest points on a triangle mesh, vectorised.

:class:`SurfaceQuery` answers "which point of this surface is nearest to each
of these points" exactly (point-to-triangle, not point-to-vertex), which the
paper's Hausdorff distance (Eq. 1-2) and QoS (Eq. 7) require.

How it stays exact and fast: a KD-tree over triangle centroids proposes the
``k`` nearest triangles for each query point; the exact distance to each
candidate is computed in numpy (Ericson's region test). A triangle that is not
among the candidates cannot be closer than ``d_k - r_max`` (``d_k``: distance to
the k-th centroid, ``r_max``: largest centroid-to-vertex radius), so when the
best distance found is below that bound the answer is proven; the few points
that fail the proof are re-queried with four times as many candidates until
they pass (at worst against every triangle).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from .mesh import Mesh


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest point of triangle (a, b, c) to p, row by row.

    Parameters
    ----------
    p, a, b, c : ndarray, shape (k, 3)
        Query points and triangle corners.

    Returns
    -------
    ndarray, shape (k, 3)
        The closest point on each triangle (Ericson, Real-Time Collision
        Detection, 5.1.5), robust for degenerate triangles.
    """
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)

    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
    out = a + ab * v[:, None] + ac * w[:, None]  # interior (face region)
    done = ~np.isfinite(v) | ~np.isfinite(w)
    out[done] = a[done]  # degenerate: fixed below by edge/vertex regions where applicable
    done[:] = False

    def take(mask: np.ndarray, value: np.ndarray) -> None:
        m = mask & ~done
        out[m] = value[m]
        done[m] = True

    with np.errstate(divide="ignore", invalid="ignore"):
        take((d1 <= 0) & (d2 <= 0), a)  # vertex a
        take((d3 >= 0) & (d4 <= d3), b)  # vertex b
        t = d1 / (d1 - d3)
        take((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * t[:, None])  # edge ab
        take((d6 >= 0) & (d5 <= d6), c)  # vertex c
        t = d2 / (d2 - d6)
        take((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * t[:, None])  # edge ac
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        take((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), b + (c - b) * t[:, None])  # edge bc
    # Degenerate triangles whose barycentrics were not finite and fell in no
    # region: fall back to the nearest of the three corners.
    bad = ~done & ~np.all(np.isfinite(out), axis=1)
    if np.any(bad):
        corners = np.stack([a[bad], b[bad], c[bad]], axis=1)
        k = np.argmin(np.linalg.norm(corners - p[bad, None, :], axis=2), axis=1)
        out[bad] = corners[np.arange(len(k)), k]
    return out


@dataclass
class ClosestPoints:
    """Result of a closest-point query.

    Attributes
    ----------
    distance : ndarray, shape (k,)
        Unsigned distance to the surface, mm.
    points : ndarray, shape (k, 3)
        Closest surface points, mm.
    faces : ndarray, shape (k,)
        Index of the triangle holding each closest point.
    """

    distance: np.ndarray
    points: np.ndarray
    faces: np.ndarray


class SurfaceQuery:
    """Exact point-to-surface queries on a fixed triangle mesh.

    Parameters
    ----------
    mesh : Mesh
        The surface (e.g. the CAD). Its vertices are copied: later changes to
        the mesh do not affect the query.
    vertices : ndarray, shape (n, 3), optional
        Use these vertex positions with ``mesh.faces`` instead of ``mesh.vertices``.
    k : int
        Candidate triangles per point before the exactness check.
    """

    def __init__(self, mesh: Mesh, vertices: Optional[np.ndarray] = None, k: int = 8) -> None:
        v = np.array(mesh.vertices if vertices is None else vertices, dtype=np.float64)
        f = mesh.faces
        if len(f) == 0:
            raise ValueError("SurfaceQuery needs a mesh with triangles")
        self.faces = f
        self.a, self.b, self.c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        self.centroids = (self.a + self.b + self.c) / 3.0
        self.r_max = float(
            np.max(np.linalg.norm(np.stack([self.a, self.b, self.c]) - self.centroids[None], axis=2))
        )
        self.tree = cKDTree(self.centroids)
        self.k = int(min(k, len(f)))
        self.face_normals = mesh.face_normals(v)

    def closest(self, points: np.ndarray) -> ClosestPoints:
        """Exact closest surface points.

        Parameters
        ----------
        points : ndarray, shape (q, 3)

        Returns
        -------
        ClosestPoints
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        q = len(p)
        best_d = np.empty(q)
        best_p = np.empty((q, 3))
        best_f = np.empty(q, dtype=np.int64)
        todo = np.arange(q)
        k = self.k
        n_faces = len(self.faces)
        # Escalate the candidate count for the points whose answer is not yet
        # proven (far from the surface, or near long triangles).
        while len(todo):
            d, cp, f, bound = self._candidates(p[todo], k)
            proven = (d <= bound) | (k >= n_faces)
            done = todo[proven]
            best_d[done], best_p[done], best_f[done] = d[proven], cp[proven], f[proven]
            todo = todo[~proven]
            if k >= n_faces:
                break
            k = min(4 * k, n_faces)
        return ClosestPoints(best_d, best_p, best_f)

    def _candidates(self, p: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Best of the k nearest-centroid triangles, and the bound that proves it."""
        q = len(p)
        dk, ik = self.tree.query(p, k=k)
        dk = dk.reshape(q, k)
        ik = ik.reshape(q, k)
        pr = np.repeat(p, k, axis=0)
        flat = ik.ravel()
        cp = closest_point_on_triangles(pr, self.a[flat], self.b[flat], self.c[flat])
        d = np.linalg.norm(cp - pr, axis=1).reshape(q, k)
        j = np.argmin(d, axis=1)
        rows = np.arange(q)
        # A triangle not among the candidates has its centroid farther than
        # dk[:, -1], hence every one of its points farther than dk[:, -1] - r_max.
        bound = dk[:, -1] - self.r_max
        return d[rows, j], cp.reshape(q, k, 3)[rows, j], ik[rows, j], bound

    def signed_distance(self, points: np.ndarray, normals: Optional[np.ndarray] = None) -> tuple[np.ndarray, ClosestPoints]:
        """Signed distance along the surface normal at the closest point.

        The sign is that of ``(p - closest) . n`` with ``n`` the normal of the
        closest triangle (or the supplied per-face ``normals``, shape (m, 3)),
        i.e. positive on the side the surface's normals point to.

        Returns
        -------
        signed : ndarray, shape (q,)
        closest : ClosestPoints
        """
        cpq = self.closest(points)
        n = (self.face_normals if normals is None else normals)[cpq.faces]
        s = np.einsum("ij,ij->i", np.asarray(points, dtype=np.float64).reshape(-1, 3) - cpq.points, n)
        sign = np.where(s < 0, -1.0, 1.0)
        return sign * cpq.distance, cpq
