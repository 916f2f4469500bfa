"""Simplification of over-sampled scans
=====================================

Real scans carry far more points than the registration needs (paper Section
2.6). A scan with more triangles than a threshold is simplified by quadric
edge collapse (``fast-simplification``, boundary kept) before the search; the
registration is then carried back to every vertex of the original scan by
:func:`carry_displacement` (or :class:`Carrier`, for many registrations of
the same mesh).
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
        already small enough). Boundaries are kept vertex for vertex (holes and
        contour are what we measure); the other vertices move to their
        quadric-optimal place, which averages the scanner noise (on the
        248,046-vertex over-sampled case A1 scan, 20,000 triangles: within
        44 um of the scan, 19 um at the 95th percentile). Deterministic.

    Notes
    -----
    ``fast-simplification`` (Fast-Quadric-Mesh-Simplification) replaced
    pymeshlab's quadric edge collapse here: 1.6 s instead of 17-28 s for
    493,000 -> 20,000 triangles, with the same boundary.
    """
    if mesh.n_faces <= max_triangles:
        return mesh
    import fast_simplification  # imported only when a scan needs it

    try:
        v, f = fast_simplification.simplify(np.ascontiguousarray(mesh.vertices, dtype=np.float64),
                                            np.ascontiguousarray(mesh.faces, dtype=np.int32),
                                            target_count=int(max_triangles), agg=7.0, preserve_border=True)
    except Exception as exc:  # the C++ extension raises plain RuntimeErrors / ValueErrors
        raise BofrError(f"simplifying the scan ({mesh.n_faces} triangles to {max_triangles}) failed: {exc}. "
                        "Check the scan for NaN coordinates or raise --max-scan-triangles") from exc
    f = np.asarray(f, dtype=np.int64).reshape(-1, 3)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    out = Mesh(np.asarray(v, dtype=np.float64).reshape(-1, 3), f, name=f"{mesh.name} (simplified)")
    used = np.unique(out.faces)
    if len(used) != out.n_vertices:  # drop vertices the collapse left unreferenced
        remap = -np.ones(out.n_vertices, dtype=np.int64)
        remap[used] = np.arange(len(used))
        out = Mesh(out.vertices[used], remap[out.faces], out.name)
    return out


class Carrier:
    """Carries registrations of a coarse mesh to fixed points near it.

    Each point takes the displacement of its closest point on ``coarse``,
    interpolated barycentrically in that triangle: the registration is a
    smooth field sampled at the coarse vertices. The projection is computed
    once, so carrying each of many registrations of ``coarse`` costs a
    gather.

    Parameters
    ----------
    coarse : Mesh
        The coarse mesh (rest positions), with faces.
    points : ndarray, shape (k, 3)
        Rest positions of the points to carry, mm.
    """

    def __init__(self, coarse: Mesh, points: np.ndarray) -> None:
        p = np.asarray(points, dtype=np.float64)
        cq = SurfaceQuery(coarse).closest(p)
        f = coarse.faces[cq.faces]
        a, b, c = (coarse.vertices[f[:, k]] for k in range(3))
        self.points = p
        self.rest = coarse.vertices
        self.corners = f
        self.bary = barycentric(cq.points, a, b, c)

    def __call__(self, coarse_registered: np.ndarray) -> np.ndarray:
        """Registered positions (k, 3) of the points for registered coarse vertices (n_coarse, 3)."""
        disp = np.asarray(coarse_registered, dtype=np.float64) - self.rest
        return self.points + np.einsum("ij,ijk->ik", self.bary, disp[self.corners])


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
    return Carrier(coarse, points)(coarse_registered)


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
