"""Shared measurement pieces
=========================

The default tolerance, the outer contour of a sheet and the CAD boundary model
(outward in-plane directions of boundary edges and vertices) used by the
surface, hole and contour measurements.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from ..geometry import loop_perimeter, unit
from ..mesh import Mesh

DEFAULT_TOLERANCE_MM = 1.0
"""Overall profile tolerance range of the paper's aerospace parts (Section 3.2), mm."""


def outer_loop(mesh: Mesh) -> Optional[np.ndarray]:
    """The outer contour of a sheet: its boundary loop with the longest perimeter.

    Parameters
    ----------
    mesh : Mesh

    Returns
    -------
    ndarray of int64, shape (k,), or None
        Ordered vertex indices, None for a closed surface.
    """
    i = outer_index(mesh)
    return None if i is None else mesh.boundary_loops[i]


def outer_index(mesh: Mesh) -> Optional[int]:
    """Index in ``mesh.boundary_loops`` of the outer contour (longest perimeter)."""
    loops = mesh.boundary_loops
    if not loops:
        return None
    per = [loop_perimeter(mesh.vertices, lp) for lp in loops]
    return int(np.argmax(per))  # argmax: first of ties, deterministic


class BoundaryModel:
    """Boundary features of a mesh: which face edges/vertices are on the
    boundary and their outward in-plane directions.

    ``edge_out[f, k]`` is the unit outward normal (in the plane of face f,
    perpendicular to its edge k = (f[k], f[k+1])) for boundary edges, zero
    otherwise; ``vertex_out[i]`` is the normalised sum of the outward normals of
    the boundary edges at vertex i. ``edge_lookup`` maps a sorted boundary
    vertex pair to its ``(face, k)``.
    """

    def __init__(self, mesh: Mesh) -> None:
        v, f = mesh.vertices, mesh.faces
        m = len(f)
        he = mesh.half_edges.reshape(3, m, 2).transpose(1, 0, 2)  # (m, 3, 2): edge k of face i
        bhe = mesh.boundary_half_edges
        fb, kb = bhe.faces, bhe.slots
        self.edge_is_boundary = np.zeros((m, 3), dtype=bool)
        self.edge_is_boundary[fb, kb] = True
        self.face_normals = mesh.face_normals()
        a = v[he[:, :, 0]]
        b = v[he[:, :, 1]]
        third = v[f[:, [2, 0, 1]]]  # vertex opposite edge k
        out = unit(np.cross(b - a, self.face_normals[:, None, :]))
        # The third vertex is on the material side: flip normals that point to it
        # (robust to either face orientation).
        flip = np.einsum("ijk,ijk->ij", 0.5 * (a + b) - third, out) < 0
        out[flip] *= -1.0
        out[~self.edge_is_boundary] = 0.0
        self.edge_out = out
        vo = np.zeros_like(v)
        for k in range(2):  # face by face, so the sums add in a fixed order
            np.add.at(vo, he[:, :, k][self.edge_is_boundary], out[self.edge_is_boundary])
        self.vertex_is_boundary = np.zeros(len(v), dtype=bool)
        self.vertex_is_boundary[mesh.boundary_vertices] = True
        self.vertex_out = unit(vo)
        self.edge_lookup = {
            (int(min(i, j)), int(max(i, j))): (int(fi), int(ki))
            for fi, ki, (i, j) in zip(fb, kb, bhe.edges)
        }
