"""Thin-sheet contour
=================

The CAD contour the thin-sheet registrar's boundary term pulls the scan's
boundary onto: every CAD boundary edge with the circular arc its loop's
vertices sample there (a mesh CAD's curved edges are chords, up to its
export's chord tolerance inside a convex arc and outside a hole), and the
signed in-plane distance of points to those arcs (the rule:
:mod:`bofr_core.contour_arcs`). See docs/registration-sheet.md, "The contour
and the chords".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

# The arcs' rule is shared with the contour measurement (bofr_core.measure.contours); re-exported here.
from ..contour_arcs import AGREE_ABS_MM, AGREE_REL, CORNER_ANGLE_DEG, arc_distance, edge_curvature  # noqa: F401
from ..geometry import closest_on_segments, unit


@dataclass(frozen=True, eq=False)
class SheetContour:
    """The CAD's boundary edges (every loop: outer contour and holes) and their arcs.

    Built once per CAD by :meth:`of`; :meth:`distance` gives the boundary
    term's residuals.
    """

    s0: np.ndarray  # (s, 3) half-edge start points
    s1: np.ndarray  # (s, 3) end points
    mid: np.ndarray  # (s, 3) chord mid-points
    t: np.ndarray  # (s, 3) unit tangents
    m: np.ndarray  # (s, 3) in-plane outward unit normals (faces are on the left of their half-edges)
    half: np.ndarray  # (s,) half chord lengths, mm
    k: np.ndarray  # (s,) curvature of each edge's arc, 1/mm (+ convex, 0: a line)
    tree: cKDTree  # of the mid-points
    half_max: float

    @classmethod
    def of(cls, vertices: np.ndarray, face_normals: np.ndarray, seg: np.ndarray, seg_face: np.ndarray
           ) -> "SheetContour":
        """From the CAD's vertices (n, 3), face normals (f, 3) and boundary half-edges (s, 2) with their faces (s,)."""
        s0, s1 = vertices[seg[:, 0]], vertices[seg[:, 1]]
        d = s1 - s0
        dl = np.linalg.norm(d, axis=1)
        t = d / np.maximum(dl, 1e-300)[:, None]
        m = unit(np.cross(t, face_normals[seg_face]))
        mid = 0.5 * (s0 + s1)
        k = edge_curvature(s0, s1, m, seg)
        return cls(s0, s1, mid, t, m, 0.5 * dl, k, cKDTree(mid), float(0.5 * dl.max()))

    def distance(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed in-plane distance (q,) of points ``x`` (q, 3) to the arc of their nearest edge,
        the arc's outward normal (q, 3) and closest point (q, 3) there (:func:`arc_distance`)."""
        _, _, si = closest_on_segments(x, self.s0, self.s1, self.tree, self.half_max)
        return arc_distance(x, self.mid[si], self.t[si], self.m[si], self.half[si], self.k[si])
