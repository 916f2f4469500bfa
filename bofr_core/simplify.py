"""Simplification of over-sampled scans
=====================================

Real scans carry far more points than the registration needs (paper Section
2.6). A scan with more triangles than a threshold is simplified with
pymeshlab's quadric edge collapse (boundary and normals preserved) before the
search; the selected registration is then carried back to every vertex of the
original scan by :func:`carry_displacement`.
"""
from __future__ import annotations

import numpy as np

from .errors import BofrError
from .mesh import Mesh
from .proximity import SurfaceQuery

DEFAULT_MAX_SCAN_TRIANGLES = 20_000
"""Scans with more triangles than this are simplified before the search."""


def simplify(mesh: Mesh, max_triangles: int) -> Mesh:
    """Quadric edge collapse down to ``max_triangles`` triangles.

    Parameters
    ----------
    mesh : Mesh
        The scan.
    max_triangles : int
        Target triangle count.

    Returns
    -------
    Mesh
        A new, simplified mesh (the input is returned unchanged when it is
        already small enough). Boundaries are preserved (holes and contour are
        what we measure), vertices stay on the original surface.
    """
    if mesh.n_faces <= max_triangles:
        return mesh
    import pymeshlab  # heavy: imported only when a scan needs it

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=mesh.vertices, face_matrix=mesh.faces.astype(np.int32)))
    try:
        ms.meshing_decimation_quadric_edge_collapse(
            targetfacenum=int(max_triangles),
            preserveboundary=True,
            boundaryweight=2.0,
            preservenormal=True,
            preservetopology=True,
            optimalplacement=False,  # keep vertices on the scanned surface
            planarquadric=True,
            autoclean=True,
        )
    except Exception as exc:  # pymeshlab raises its own PyMeshLabException
        raise BofrError(f"simplifying the scan with pymeshlab failed: {exc}") from exc
    m = ms.current_mesh()
    out = Mesh(np.asarray(m.vertex_matrix(), dtype=np.float64), np.asarray(m.face_matrix(), dtype=np.int64),
               name=f"{mesh.name} (simplified)")
    used = np.unique(out.faces)
    if len(used) != out.n_vertices:  # drop vertices the collapse left unreferenced
        remap = -np.ones(out.n_vertices, dtype=np.int64)
        remap[used] = np.arange(len(used))
        out = Mesh(out.vertices[used], remap[out.faces], out.name)
    return out


def carry_displacement(coarse: Mesh, coarse_registered: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Carry a coarse mesh's registration to arbitrary points near it.

    Each point takes the displacement of its closest point on ``coarse``,
    interpolated barycentrically in that triangle: the registration is a smooth
    field, sampled at the coarse vertices.

    Parameters
    ----------
    coarse : Mesh
        The simplified scan (pre-aligned positions), with faces.
    coarse_registered : ndarray, shape (n_coarse, 3)
        Its registered vertices, mm.
    points : ndarray, shape (k, 3)
        Pre-aligned positions of the full-resolution scan's vertices, mm.

    Returns
    -------
    ndarray, shape (k, 3)
        Registered positions of ``points``, mm.
    """
    p = np.asarray(points, dtype=np.float64)
    cq = SurfaceQuery(coarse).closest(p)
    f = coarse.faces[cq.faces]
    a, b, c = (coarse.vertices[f[:, k]] for k in range(3))
    bary = barycentric(cq.points, a, b, c)
    disp = np.asarray(coarse_registered) - coarse.vertices
    d = np.einsum("ij,ijk->ik", bary, disp[f])
    return p + d


def barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of points in their triangles, shape (k, 3).

    Degenerate triangles give (1, 0, 0).
    """
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-300
    v = np.where(ok, (d11 * d20 - d01 * d21) / np.where(ok, den, 1.0), 0.0)
    w = np.where(ok, (d00 * d21 - d01 * d20) / np.where(ok, den, 1.0), 0.0)
    return np.c_[1.0 - v - w, v, w]
