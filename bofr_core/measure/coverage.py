"""Scan coverage
=============

Where the registered scan (REG) is present over the CAD. REG's boundary
edges are either the part's own edge (within :data:`EDGE_BAND_MM` of the CAD
boundary in-plane and running along it: the outer contour and the holes,
with their contour and hole defects) or a *cut*: the rim of an occlusion (a
patch the scanner did not see) or of an exclusion (clutter, vertices left
out by hand). A CAD point whose closest REG point lies on a cut, farther
than a few noise levels, is *not covered*: its distance measures the missing
scan, not the part. :func:`scan_edges` classifies the edges,
:func:`cad_coverage` the CAD vertices. See docs/measure.md, "Coverage".
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from scipy.spatial import cKDTree

from ..geometry import closest_on_segment, closest_on_segments, unit
from ..mesh import Mesh
from ..proximity import ClosestPoints

EDGE_BAND_MM = 5.0
"""A REG boundary edge is the part's own edge within this in-plane distance of
the CAD boundary (the isolation's outline threshold, docs/isolate.md), mm."""
EDGE_ALIGN = 0.6
"""... and when its outward direction is within ~53 deg of the CAD boundary's
(cosine): an occlusion's rim meets the contour across it, not along it."""
REACH_BANDS = 20.0
"""... and no farther than this many bands from the CAD boundary in space (a
sag left by the registration, or of the scan as aligned: up to 100 mm)."""
NOISE_LEVELS = 3.0
"""A CAD point within this many noise levels of the scan is covered, whatever the edge."""


@dataclass(frozen=True)
class ScanEdges:
    """REG's boundary edges, classified.

    Attributes
    ----------
    edges : ndarray of int64, shape (b, 2)
        Boundary edges as their faces run them.
    faces, slots : ndarray of int64, shape (b,)
        The face of each and the edge's slot in it.
    part : ndarray of bool, shape (b,)
        The part's own edge (else a cut: occlusion or exclusion).
    vertex_cut : ndarray of bool, shape (n,)
        Vertices on at least one cut edge.
    """

    edges: np.ndarray
    faces: np.ndarray
    slots: np.ndarray
    part: np.ndarray
    vertex_cut: np.ndarray

    @property
    def any_cut(self) -> bool:
        """Whether any boundary edge is a cut."""
        return bool(self.part.size) and not bool(self.part.all())


@dataclass(frozen=True)
class Coverage:
    """Which CAD vertices the registered scan covers.

    Attributes
    ----------
    covered : ndarray of bool, shape (n_cad,)
    fraction : float
        Covered share of the CAD's area (vertex areas), 1.0 when every vertex is covered.
    """

    covered: np.ndarray
    fraction: float

    @classmethod
    def full(cls, n: int) -> "Coverage":
        """Every one of ``n`` CAD vertices covered."""
        return cls(np.ones(n, dtype=bool), 1.0)


def _edge_frames(v: np.ndarray, faces: np.ndarray, edges: np.ndarray, fb: np.ndarray,
                 kb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ends ``a``, ``b``, unit outward in-plane normal and face normal of boundary edges, each (b, 3)."""
    a, b = v[edges[:, 0]], v[edges[:, 1]]
    third = v[faces[fb, (kb + 2) % 3]]
    fn = unit(np.cross(v[faces[fb, 1]] - v[faces[fb, 0]], v[faces[fb, 2]] - v[faces[fb, 0]]))
    out = unit(np.cross(b - a, fn))
    # The third vertex is on the material side (robust to either face orientation).
    flip = np.einsum("ij,ij->i", 0.5 * (a + b) - third, out) < 0
    out[flip] *= -1.0
    return a, b, out, fn


def _along_cad_edge(v: np.ndarray, faces: np.ndarray, e: np.ndarray, fb: np.ndarray, kb: np.ndarray,
                    cad: Mesh, band: float) -> np.ndarray:
    """Which boundary edges ``e`` of the mesh at positions ``v`` run along the CAD boundary, shape (b,) bool."""
    cb = cad.boundary_half_edges
    if not len(cb.edges):  # a closed CAD has no edge to follow: every scan edge is a cut
        return np.zeros(len(e), dtype=bool)
    a, b, out, _ = _edge_frames(v, faces, e, fb, kb)
    ce = np.asarray(cb.edges)
    ca, cbb, c_out, c_n = _edge_frames(cad.vertices, cad.faces, ce, np.asarray(cb.faces), np.asarray(cb.slots))
    mid = 0.5 * (a + b)
    tree = cKDTree(0.5 * (ca + cbb))
    half_max = float(0.5 * np.linalg.norm(cbb - ca, axis=1).max())
    d3, _, _ = closest_on_segments(mid, ca, cbb, tree=tree, half_max=half_max)
    # Every CAD boundary edge that may be within the band in-plane: the
    # nearest one plus the band (the normal offset, a sag the registration
    # left, is in the nearest distance too); farther than REACH_BANDS bands
    # in space, a cut (and the candidate pairs stay few).
    cand = np.flatnonzero(d3 <= REACH_BANDS * band)
    near = tree.query_ball_point(mid[cand], d3[cand] + band + half_max) if cand.size else []
    rows = np.repeat(cand, [len(x) for x in near])
    cols = np.fromiter((j for x in near for j in x), dtype=np.int64, count=len(rows))
    cp, _ = closest_on_segment(mid[rows], ca[cols], cbb[cols])
    w = cp - mid[rows]
    nn = c_n[cols]
    d_in = np.linalg.norm(w - np.einsum("ij,ij->i", w, nn)[:, None] * nn, axis=1)
    along = (d_in <= band) & (np.einsum("ij,ij->i", out[rows], c_out[cols]) >= EDGE_ALIGN)
    return np.bincount(rows[along], minlength=len(mid)) > 0


def scan_edges(reg: Mesh, cad: Mesh, *, vertices: Optional[np.ndarray] = None,
               also: Optional[np.ndarray] = None, band: float = EDGE_BAND_MM) -> ScanEdges:
    """Classify REG's boundary edges: the part's own edge or a cut.

    Parameters
    ----------
    reg : Mesh
        The registered scan's connectivity (and positions, unless ``vertices``).
    cad : Mesh
        The nominal CAD mesh.
    vertices : ndarray, shape (n, 3), optional
        Registered positions to use instead of ``reg.vertices``.
    also : ndarray, shape (n, 3), optional
        Other positions of the same scan (the scan as rigidly aligned, before
        registration): an edge that runs along the CAD boundary in either is
        the part's own.
    band : float
        :data:`EDGE_BAND_MM`.

    Returns
    -------
    ScanEdges

    Notes
    -----
    An edge is the part's own when some CAD boundary edge (any loop) is
    within ``band`` of its midpoint in-plane (the component along the CAD
    normal, a sag the registration left, does not count) with an outward
    direction that agrees with the edge's (cosine at least
    :data:`EDGE_ALIGN`). Some, not the nearest: near a corner the nearest CAD
    edge may be the perpendicular side. ``also``: a poor registration in a
    parameter search (a CPD evaluation distorting the sheet by millimetres)
    can pull the part's own edge away from the CAD's; the scan as aligned
    still shows it along it, so no evaluation of a scan without cuts finds one.
    """
    v = reg.vertices if vertices is None else np.asarray(vertices, dtype=np.float64)
    bhe = reg.boundary_half_edges
    e, fb, kb = np.asarray(bhe.edges), np.asarray(bhe.faces), np.asarray(bhe.slots)
    cut_v = np.zeros(len(v), dtype=bool)
    if not len(e):
        return ScanEdges(e, fb, kb, np.ones(0, dtype=bool), cut_v)
    part = _along_cad_edge(v, reg.faces, e, fb, kb, cad, band)
    if also is not None and not part.all():
        part |= _along_cad_edge(np.asarray(also, dtype=np.float64), reg.faces, e, fb, kb, cad, band)
    cut_v[e[~part].ravel()] = True
    return ScanEdges(e, fb, kb, part, cut_v)


def cad_coverage(reg: Mesh, cad: Mesh, closest: ClosestPoints, *, vertices: Optional[np.ndarray] = None,
                 noise: float = 0.025, edges: Optional[ScanEdges] = None,
                 band: float = EDGE_BAND_MM) -> Coverage:
    """Which CAD vertices the registered scan covers.

    Parameters
    ----------
    reg, cad, vertices, band
        As in :func:`scan_edges`; ``reg.vertices`` are its ``also`` (the
        scan as aligned, in the search and in :func:`bofr_core.criteria.evaluate`).
    closest : ClosestPoints
        Closest REG point of every CAD vertex (a :class:`~bofr_core.proximity.SurfaceQuery` on REG).
    noise : float
        Scanner noise, mm: within :data:`NOISE_LEVELS` of it a CAD vertex is covered.
    edges : ScanEdges, optional
        :func:`scan_edges` of the same REG, when already computed.

    Returns
    -------
    Coverage
        A CAD vertex is not covered when its closest REG point is on a cut
        edge or a cut vertex (within ``1e-6 * cad.size``) and farther than
        ``NOISE_LEVELS * noise``. Without cuts every vertex is covered.
    """
    n = cad.n_vertices
    v = reg.vertices if vertices is None else np.asarray(vertices, dtype=np.float64)
    ed = edges if edges is not None else scan_edges(reg, cad, vertices=v, band=band,
                                                    also=None if v is reg.vertices else reg.vertices)
    if not ed.any_cut:
        return Coverage.full(n)
    far = np.flatnonzero(np.asarray(closest.distance) > NOISE_LEVELS * float(noise))
    if not far.size:
        return Coverage.full(n)
    eps = 1e-6 * max(cad.size, 1.0)
    r = np.asarray(closest.points)[far]
    f = reg.faces[np.asarray(closest.faces)[far]]
    edge_id = np.full((reg.n_faces, 3), -1, dtype=np.int64)
    edge_id[ed.faces, ed.slots] = np.arange(len(ed.edges))
    eid = edge_id[np.asarray(closest.faces)[far]]
    on_cut = np.zeros(len(far), dtype=bool)
    for k in range(3):
        cut_edge = eid[:, k] >= 0
        cut_edge[cut_edge] = ~ed.part[eid[cut_edge, k]]
        if np.any(cut_edge):
            cp, _ = closest_on_segment(r[cut_edge], v[f[cut_edge, k]], v[f[cut_edge, (k + 1) % 3]])
            on_cut[np.flatnonzero(cut_edge)[np.linalg.norm(cp - r[cut_edge], axis=1) <= eps]] = True
        at_cut = ed.vertex_cut[f[:, k]] & (np.linalg.norm(v[f[:, k]] - r, axis=1) <= eps)
        on_cut |= at_cut
    covered = np.ones(n, dtype=bool)
    covered[far[on_cut]] = False
    if covered.all():
        return Coverage.full(n)
    area = cad.vertex_areas()
    total = float(area.sum())
    return Coverage(covered, float(area[covered].sum() / total) if total > 0 else float(covered.mean()))
