"""Defect identification
=====================

Steps #7 and #10 of the paper (Sections 2.5 and 2.7): once the flexible
registration has undone the free-state sag, the registered scan (REG: the
scan's faces with the registered vertices, in the CAD frame) is inspected like
a rigid part's scan in a conventional CAI tool (e.g. PolyWorks) against the
nominal CAD mesh.

What is measured
----------------
* **Surface profile** -- :func:`surface_deviation`: per REG vertex, the signed
  distance to the CAD surface (exact point-to-triangle), positive on the side
  the CAD normals point to. A REG vertex whose closest CAD point lies on the CAD
  boundary *and* that overhangs the boundary outward is flagged ``off_edge``:
  its distance is mostly in-plane (a contour error, measured by the contour
  profile below), so its surface deviation is the normal component only.
* **Outliers and defect regions** -- :func:`generalized_esd` (Rosner's
  generalised extreme Studentized deviate test, the many-outlier form of the
  Grubbs test the paper suggests) on the signed deviations, then
  :func:`defect_regions`: connected components of the REG mesh restricted to
  the flagged vertices. The test assumes normal inliers (scanner noise);
  registration residuals wider than the noise are flagged too, as expected.
* **Holes** -- :func:`measure_holes`: every CAD boundary loop except the outer
  contour (the loop with the longest perimeter) is a hole; the REG loop whose
  centroid is nearest (within a radius) is its measurement. Circles are fitted
  in the local tangent plane (Kasa fit refined by geometric least squares). The
  position deviation is the measured minus nominal centre projected onto the
  CAD tangent plane. Pass/fail follows ISO 1101 position: the tolerance is the
  *diameter* of the position zone, so a hole passes when
  ``2 * |deviation| <= position_tolerance``.
* **Contour profile** -- :func:`measure_contour`: every vertex of REG's outer
  boundary loop gets its signed in-plane distance to the CAD outer contour
  (in the CAD tangent plane at the closest contour point, positive outward =
  material added, negative = material missing). The CAD contour is split into
  zones at corners (turning angle above ``corner_angle``), plus user zones
  (:class:`Zone`). Where the CAD contour is curved, the nominal is the circular
  arc through its vertices rather than the mesh's chords. A zone passes when
  every point satisfies
  ``|dev| <= tolerance / 2`` (ISO profile: a zone of total width ``tolerance``
  centred on the nominal); its estimated defect amplitude is the median.

Scoring helpers for the paper's validation metrics (Eq. 8-9): :func:`mae`,
:func:`mae_summary`, :func:`sae`.

Everything is deterministic (no randomness; stable sorts and orderings).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Optional, Sequence, Union

import numpy as np
from scipy import stats
from scipy.optimize import least_squares
from scipy.sparse.csgraph import connected_components

from ..errors import InputError
from ..mesh import Mesh
from ..progress import CancelToken, Progress, ProgressCallback, check, emit
from ..proximity import SurfaceQuery

DEFAULT_TOLERANCE_MM = 1.0
"""Overall profile tolerance range of the paper's aerospace parts (Section 3.2), mm."""

OVERHANG_RATIO = 0.1
"""An off-edge overhang must exceed this fraction of the vertex's normal offset."""

STRAIGHT_ANGLE_DEG = 2.0
"""Contour vertices turning less than this (degrees) lie on straight edges."""
DEFAULT_CORNER_ANGLE_DEG = 30.0
"""Turning angle above which a CAD contour vertex is a corner (zone break), degrees."""


# =========================================================================== helpers
def _unit(v: np.ndarray) -> np.ndarray:
    """Row-normalised copy of ``v`` (zero rows stay zero)."""
    ln = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, ln, out=np.zeros_like(v, dtype=np.float64), where=ln > 0)


def _closest_on_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of segments [a, b] to p, row by row.

    Returns the points, shape (k, 3), and the segment parameters t in [0, 1], shape (k,).
    """
    ab = b - a
    l2 = np.einsum("ij,ij->i", ab, ab)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(l2 > 0, np.einsum("ij,ij->i", p - a, ab) / l2, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return a + ab * t[:, None], t


def _loop_perimeter(v: np.ndarray, loop: np.ndarray) -> float:
    """Perimeter of a closed vertex loop, mm."""
    p = v[loop]
    return float(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum())


def _loop_centroid(v: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """Length-weighted centroid of a closed polyline, shape (3,).

    Weighting by segment length makes it independent of how unevenly the loop
    is sampled (a raw vertex mean is not).
    """
    p = v[loop]
    q = np.roll(p, -1, axis=0)
    w = np.linalg.norm(q - p, axis=1)
    if w.sum() <= 0:
        return p.mean(axis=0)
    return ((p + q) * 0.5 * w[:, None]).sum(axis=0) / w.sum()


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
    i = _outer_index(mesh)
    return None if i is None else mesh.boundary_loops[i]


def _outer_index(mesh: Mesh) -> Optional[int]:
    """Index in ``mesh.boundary_loops`` of the outer contour (longest perimeter)."""
    loops = mesh.boundary_loops
    if not loops:
        return None
    per = [_loop_perimeter(mesh.vertices, lp) for lp in loops]
    return int(np.argmax(per))  # argmax: first of ties, deterministic


class _BoundaryModel:
    """Boundary features of a mesh: which face edges/vertices are on the
    boundary and their outward in-plane directions.

    ``edge_out[f, k]`` is the unit outward normal (in the plane of face f,
    perpendicular to its edge k = (f[k], f[k+1])) for boundary edges, zero
    otherwise; ``vertex_out[i]`` is the normalised sum of the outward normals of
    the boundary edges at vertex i.
    """

    def __init__(self, mesh: Mesh) -> None:
        v, f = mesh.vertices, mesh.faces
        m = len(f)
        he = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1)  # (m, 3, 2)
        key = np.sort(he.reshape(-1, 2), axis=1)
        _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        self.edge_is_boundary = (counts[inv.ravel()] == 1).reshape(m, 3)
        self.face_normals = mesh.face_normals()
        a = v[he[:, :, 0]]
        b = v[he[:, :, 1]]
        third = v[f[:, [2, 0, 1]]]  # vertex opposite edge k
        out = _unit(np.cross(b - a, self.face_normals[:, None, :]))
        # The third vertex is on the material side: flip normals that point to it
        # (robust to either face orientation).
        flip = np.einsum("ijk,ijk->ij", 0.5 * (a + b) - third, out) < 0
        out[flip] *= -1.0
        out[~self.edge_is_boundary] = 0.0
        self.edge_out = out
        vo = np.zeros_like(v)
        for k in range(2):
            np.add.at(vo, he[:, :, k][self.edge_is_boundary], out[self.edge_is_boundary])
        self.vertex_is_boundary = np.zeros(len(v), dtype=bool)
        self.vertex_is_boundary[he[self.edge_is_boundary].ravel()] = True
        self.vertex_out = _unit(vo)
        # Boundary half-edge lookup for contour segments: sorted key -> (face, k).
        fb, kb = np.nonzero(self.edge_is_boundary)
        self.edge_lookup = {
            (int(min(i, j)), int(max(i, j))): (int(fi), int(ki))
            for fi, ki, (i, j) in zip(fb, kb, he[fb, kb])
        }


# =========================================================================== surface profile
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
    _boundary: Optional[_BoundaryModel] = None,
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
    The closest point ``c`` of ``p`` lies on the CAD boundary iff it is within
    ``eps`` of a boundary edge or boundary vertex *of its own closest face*: on
    a manifold mesh any other boundary feature touching ``c`` is shared with
    that face, so this local test equals the global distance to the boundary.
    ``p`` overhangs when the in-plane part of ``p - c`` along the boundary's
    outward normal exceeds ``eps + OVERHANG_RATIO * |normal component|``: the
    ratio keeps the facet artefacts of curved sheets (a normal offset of a
    faceted convex sheet pokes out of its boundary by ``d sin(facet angle/2)``)
    surface vertices.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cq = cad_query if cad_query is not None else SurfaceQuery(cad)
    bm = _boundary if _boundary is not None else _BoundaryModel(cad)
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
            cp, _ = _closest_on_segment(c[eb], v[f[eb, k]], v[f[eb, (k + 1) % 3]])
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


# =========================================================================== ESD
def _esd_critical_values(n: int, r: int, alpha: float) -> np.ndarray:
    """Rosner's critical values lambda_1..lambda_r, shape (r,)."""
    i = np.arange(1, r + 1, dtype=np.float64)
    p = 1.0 - alpha / (2.0 * (n - i + 1.0))
    t = stats.t.ppf(p, n - i - 1.0)
    return (n - i) * t / np.sqrt((n - i - 1.0 + t**2) * (n - i + 1.0))


def generalized_esd(
    x: np.ndarray,
    *,
    alpha: float = 0.05,
    max_outliers: Optional[int] = None,
    max_outlier_fraction: float = 0.1,
) -> np.ndarray:
    """Generalised ESD many-outlier test (Rosner 1983), O(n log n).

    Parameters
    ----------
    x : ndarray, shape (n,)
        Samples (e.g. signed deviations, mm). Must be finite.
    alpha : float
        Significance level of the test (default 0.05).
    max_outliers : int, optional
        Upper bound ``r`` on the number of outliers; default
        ``floor(max_outlier_fraction * n)``. Clamped to ``n - 3``.
    max_outlier_fraction : float
        Used when ``max_outliers`` is None.

    Returns
    -------
    ndarray of int64, shape (k,)
        Indices into ``x`` of the ``k`` outliers, most extreme first.

    Notes
    -----
    Step i removes the sample farthest from the mean of the remaining ones and
    records ``R_i = max |x - mean| / sd`` (sample sd, ``ddof=1``). The critical
    value is ``lambda_i = (n-i) t / sqrt((n-i-1+t^2)(n-i+1))`` with ``t`` the
    ``1 - alpha / (2(n-i+1))`` quantile of Student's t with ``n-i-1`` degrees
    of freedom. The number of outliers is the largest ``i`` with
    ``R_i > lambda_i``.

    The farthest sample is always at one end of the remaining sorted range, so
    after one sort each step is O(1) with running sums of ``x`` and ``x^2``
    (centred on the median first, which keeps the running variance accurate).
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    n = x.size
    if not np.all(np.isfinite(x)):
        raise ValueError("generalized_esd needs finite samples")
    r = int(math.floor(max_outlier_fraction * n)) if max_outliers is None else int(max_outliers)
    r = min(r, n - 3)
    if r < 1:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(x, kind="stable")
    xs = x[order] - np.median(x)
    s1 = float(xs.sum())
    s2 = float(np.dot(xs, xs))
    lo, hi = 0, n - 1
    big_r = np.zeros(r)
    removed = np.empty(r, dtype=np.int64)
    steps = r
    for i in range(r):
        m = hi - lo + 1
        mean = s1 / m
        var = (s2 - s1 * mean) / (m - 1)
        d_lo = mean - xs[lo]
        d_hi = xs[hi] - mean
        if d_hi >= d_lo:
            j, dev = hi, d_hi
            hi -= 1
        else:
            j, dev = lo, d_lo
            lo += 1
        if var <= 0.0:  # all remaining samples equal: nothing more is extreme
            steps = i
            break
        big_r[i] = dev / math.sqrt(var)
        removed[i] = j
        s1 -= xs[j]
        s2 -= xs[j] * xs[j]
    if steps == 0:
        return np.zeros(0, dtype=np.int64)
    lam = _esd_critical_values(n, steps, alpha)
    above = np.nonzero(big_r[:steps] > lam)[0]
    k = int(above[-1]) + 1 if above.size else 0
    return order[removed[:k]].astype(np.int64)


# =========================================================================== regions
@dataclass
class DefectRegion:
    """A connected region of outlier vertices.

    Attributes
    ----------
    id : int
        Index in :attr:`DefectReport.regions` (0-based, ordered by decreasing
        ``|peak_deviation|``), the value in :attr:`DefectReport.region_id`.
    vertices : ndarray of int64, shape (k,)
        REG vertex indices, ascending.
    size : int
        Number of vertices.
    area : float
        Sum of the vertices' areas (one third of adjacent triangles), mm^2.
    peak_deviation : float
        Signed deviation at the vertex of largest ``|deviation|``, mm.
    peak_vertex : int
        That vertex.
    mean_deviation : float
        Area-weighted mean signed deviation, mm.
    location : ndarray, shape (3,)
        Position of the peak vertex, mm.
    centroid : ndarray, shape (3,)
        Area-weighted centroid, mm.
    radius : float
        Largest distance of a region vertex from the centroid, mm.
    max_strain, mean_strain : float or None
        Registration strain over the region when per-vertex strain is given
        (a high strain hints at a registration artefact rather than a defect).
    """

    id: int
    vertices: np.ndarray
    size: int
    area: float
    peak_deviation: float
    peak_vertex: int
    mean_deviation: float
    location: np.ndarray
    centroid: np.ndarray
    radius: float
    max_strain: Optional[float] = None
    mean_strain: Optional[float] = None


def defect_regions(
    mesh: Mesh,
    flagged: np.ndarray,
    deviation: np.ndarray,
    *,
    min_size: int = 3,
    vertex_strain: Optional[np.ndarray] = None,
    vertices: Optional[np.ndarray] = None,
) -> tuple[list[DefectRegion], np.ndarray]:
    """Group flagged vertices into connected defect regions.

    Parameters
    ----------
    mesh : Mesh
        REG connectivity (and positions unless ``vertices`` is given).
    flagged : ndarray of bool, shape (n,)
        Outlier mask.
    deviation : ndarray, shape (n,)
        Signed deviations, mm.
    min_size : int
        Regions with fewer vertices are dropped (isolated noise spikes).
    vertex_strain : ndarray, shape (n,), optional
        Per-vertex registration strain, summarised per region.
    vertices : ndarray, shape (n, 3), optional
        Positions to use instead of ``mesh.vertices``.

    Returns
    -------
    regions : list of DefectRegion
        Ordered by decreasing ``|peak_deviation|`` (ties: lowest vertex index).
    region_id : ndarray of int64, shape (n,)
        Region of each vertex, -1 for none.
    """
    v = mesh.vertices if vertices is None else np.asarray(vertices, dtype=np.float64)
    flagged = np.asarray(flagged, dtype=bool)
    dev = np.asarray(deviation, dtype=np.float64)
    n = mesh.n_vertices
    region_id = np.full(n, -1, dtype=np.int64)
    idx = np.nonzero(flagged)[0]
    if idx.size == 0:
        return [], region_id
    sub = mesh.adjacency[idx][:, idx]
    n_comp, labels = connected_components(sub, directed=False)
    areas = mesh.vertex_areas(v)
    found = []
    for c in range(n_comp):
        vid = idx[labels == c]
        if vid.size < min_size:
            continue
        a = areas[vid]
        wsum = a.sum()
        w = a / wsum if wsum > 0 else np.full(vid.size, 1.0 / vid.size)
        pk = int(vid[np.argmax(np.abs(dev[vid]))])
        cen = (v[vid] * w[:, None]).sum(axis=0)
        reg = DefectRegion(
            id=-1,
            vertices=vid,
            size=int(vid.size),
            area=float(wsum),
            peak_deviation=float(dev[pk]),
            peak_vertex=pk,
            mean_deviation=float(np.dot(w, dev[vid])),
            location=v[pk].copy(),
            centroid=cen,
            radius=float(np.linalg.norm(v[vid] - cen, axis=1).max()),
        )
        if vertex_strain is not None:
            s = np.asarray(vertex_strain, dtype=np.float64)[vid]
            reg.max_strain, reg.mean_strain = float(s.max()), float(s.mean())
        found.append(reg)
    found.sort(key=lambda r: (-abs(r.peak_deviation), int(r.vertices[0])))
    for i, r in enumerate(found):
        r.id = i
        region_id[r.vertices] = i
    return found, region_id


# =========================================================================== circles
@dataclass
class CircleFit:
    """A circle fitted in a local plane.

    Attributes
    ----------
    center : ndarray, shape (3,)
        Centre, mm, in the plane through the circle points' centroid.
    radius : float
        Radius, mm.
    normal : ndarray, shape (3,)
        Unit normal of the plane.
    rms : float
        RMS radial residual of the fitted points, mm.
    n_points : int
        Number of points on the circle.
    """

    center: np.ndarray
    radius: float
    normal: np.ndarray
    rms: float
    n_points: int


def fit_circle_2d(xy: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares circle through 2-D points.

    The algebraic Kasa fit (linear in centre and ``r^2 - |c|^2``) gives the
    start; a geometric fit (minimising radial residuals, Levenberg-Marquardt)
    makes it exact for points on a circle and unbiased for arcs.

    Parameters
    ----------
    xy : ndarray, shape (k, 2), k >= 3

    Returns
    -------
    center : ndarray, shape (2,)
    radius : float
    rms : float
        RMS of ``|xy - center| - radius``.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) < 3:
        raise ValueError("a circle fit needs at least 3 points")
    o = xy.mean(axis=0)  # centring conditions the Kasa system
    p = xy - o
    a = np.c_[2.0 * p, np.ones(len(p))]
    b = np.einsum("ij,ij->i", p, p)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    c0 = sol[:2]
    r0 = math.sqrt(max(sol[2] + c0 @ c0, 0.0))

    def res(x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p - x[:2], axis=1) - x[2]

    def jac(x: np.ndarray) -> np.ndarray:
        d = p - x[:2]
        ln = np.linalg.norm(d, axis=1)
        ln = np.where(ln > 0, ln, 1.0)
        return np.c_[-d / ln[:, None], -np.ones(len(p))]

    x0 = np.r_[c0, r0]
    if len(p) >= 3 and r0 > 0:
        sol = least_squares(res, x0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
        x = sol.x if np.all(np.isfinite(sol.x)) else x0
    else:
        x = x0
    rms = float(np.sqrt(np.mean(res(x) ** 2)))
    return x[:2] + o, float(abs(x[2])), rms


def _plane_frame(points: np.ndarray, ref_normal: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares plane of points: origin, u, v, normal (orthonormal, right-handed).

    The normal is oriented to agree with ``ref_normal`` when given.
    """
    o = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - o, full_matrices=False)
    n = vt[2]
    if ref_normal is not None and np.dot(n, ref_normal) < 0:
        n = -n
    e = np.eye(3)[int(np.argmin(np.abs(n)))]  # axis least aligned with n
    u = _unit(e - np.dot(e, n) * n)
    v = np.cross(n, u)
    return o, u, v, n


def fit_circle_3d(
    points: np.ndarray,
    plane_points: Optional[np.ndarray] = None,
    ref_normal: Optional[np.ndarray] = None,
) -> CircleFit:
    """Circle through 3-D points, fitted in their local tangent plane.

    Parameters
    ----------
    points : ndarray, shape (k, 3)
        Points on the circle (a hole's boundary loop).
    plane_points : ndarray, shape (j, 3), optional
        Points defining the plane (default ``points``); a ring of surface
        vertices around the hole steadies the plane on noisy scans.
    ref_normal : ndarray, shape (3,), optional
        Orientation of the plane normal.

    Returns
    -------
    CircleFit
    """
    pts = np.asarray(points, dtype=np.float64)
    pp = pts if plane_points is None else np.asarray(plane_points, dtype=np.float64)
    _, u, v, n = _plane_frame(pp, ref_normal)
    # The plane's orientation comes from the ring, its position from the
    # circle's own points: on a curved sheet the ring's centroid sits below
    # the hole's edge, and the centre belongs to the edge's plane.
    o = pts.mean(axis=0)
    d = pts - o
    c2, r, rms = fit_circle_2d(np.c_[d @ u, d @ v])
    return CircleFit(o + c2[0] * u + c2[1] * v, r, n, rms, len(pts))


def _ring(mesh: Mesh, seeds: np.ndarray, k: int) -> np.ndarray:
    """Vertices within ``k`` edges of ``seeds`` (seeds included), ascending."""
    mask = np.zeros(mesh.n_vertices, dtype=bool)
    mask[seeds] = True
    a = mesh.adjacency
    for _ in range(k):
        mask |= (a @ mask.astype(np.float64)) > 0
    return np.nonzero(mask)[0]


# =========================================================================== holes
@dataclass
class HoleResult:
    """Position measurement of one CAD hole.

    Attributes
    ----------
    name : str
        ``"H1"``, ``"H2"``, ... ordered by nominal centre (x, then y, then z).
    cad_loop : ndarray of int64
        CAD boundary loop of the hole.
    scan_loop : ndarray of int64 or None
        Matched REG boundary loop, None when missing.
    nominal_center : ndarray, shape (3,)
    nominal_radius : float
    normal : ndarray, shape (3,)
        CAD tangent-plane normal at the hole.
    measured_center : ndarray, shape (3,) or None
    radius : float or None
        Measured radius, mm.
    deviation_vector : ndarray, shape (3,) or None
        ``measured - nominal`` centre projected onto the CAD tangent plane, mm.
    deviation : float
        Its length (the hole's position defect amplitude), mm; NaN if missing.
    normal_offset : float
        Out-of-plane component of ``measured - nominal``, mm (not part of the
        position deviation).
    passed : bool
        ``2 * deviation <= position_tolerance`` (ISO position, diametral zone);
        False when missing.
    missing : bool
        No REG loop matched.
    fit_rms, nominal_fit_rms : float
        RMS radial residual of the measured / nominal circle fits, mm.
    """

    name: str
    cad_loop: np.ndarray
    scan_loop: Optional[np.ndarray]
    nominal_center: np.ndarray
    nominal_radius: float
    normal: np.ndarray
    measured_center: Optional[np.ndarray]
    radius: Optional[float]
    deviation_vector: Optional[np.ndarray]
    deviation: float
    normal_offset: float
    passed: bool
    missing: bool
    fit_rms: float
    nominal_fit_rms: float


def measure_holes(
    registered: Mesh,
    cad: Mesh,
    *,
    position_tolerance: float = DEFAULT_TOLERANCE_MM,
    match_radius: Optional[float] = None,
    ring: int = 2,
) -> list[HoleResult]:
    """Find the CAD holes, match them on REG and measure their position.

    Parameters
    ----------
    registered : Mesh
        REG (scan faces, registered vertices).
    cad : Mesh
        Nominal CAD mesh.
    position_tolerance : float
        Diameter of the ISO position tolerance zone, mm.
    match_radius : float, optional
        A REG loop matches a CAD hole when their centroids are closer than this;
        default ``max(nominal radius, position_tolerance)`` per hole.
    ring : int
        Rings of surface vertices around a loop used to fit its plane.

    Returns
    -------
    list of HoleResult

    Notes
    -----
    Holes are the CAD boundary loops except the outer contour (longest
    perimeter). Candidates on REG are its loops except its own outer contour,
    with a perimeter within a factor 2 of the CAD hole's (so a small scanning
    gap is not taken for a hole); pairs are matched greedily, nearest first,
    each REG loop at most once.
    """
    cv, rv = cad.vertices, registered.vertices
    c_outer = _outer_index(cad)
    if c_outer is None:
        return []
    c_holes = [lp for i, lp in enumerate(cad.boundary_loops) if i != c_outer and len(lp) >= 3]
    if not c_holes:
        return []
    cad_vn = cad.vertex_normals()
    nominal = []
    for lp in c_holes:
        ref = cad_vn[lp].sum(axis=0)
        fit = fit_circle_3d(cv[lp], cv[_ring(cad, lp, ring)], ref)
        nominal.append((lp, fit, _loop_perimeter(cv, lp)))
    nominal.sort(key=lambda t: tuple(np.round(t[1].center, 6)))

    r_outer = _outer_index(registered)
    r_loops = [lp for i, lp in enumerate(registered.boundary_loops) if i != r_outer and len(lp) >= 3]
    r_cent = np.array([_loop_centroid(rv, lp) for lp in r_loops]).reshape(-1, 3)
    r_per = np.array([_loop_perimeter(rv, lp) for lp in r_loops])

    pairs = []
    for hi_, (lp, fit, per) in enumerate(nominal):
        rad = max(fit.radius, position_tolerance) if match_radius is None else float(match_radius)
        if len(r_loops):
            d = np.linalg.norm(r_cent - fit.center, axis=1)
            ok = (d <= rad) & (r_per >= 0.5 * per) & (r_per <= 2.0 * per)
            pairs += [(float(d[j]), hi_, int(j)) for j in np.nonzero(ok)[0]]
    pairs.sort()
    match: dict[int, int] = {}
    used: set[int] = set()
    for _, hi_, j in pairs:
        if hi_ not in match and j not in used:
            match[hi_] = j
            used.add(j)

    out = []
    for hi_, (lp, fit, _) in enumerate(nominal):
        name = f"H{hi_ + 1}"
        n_cad = fit.normal
        if hi_ not in match:
            out.append(HoleResult(name, lp, None, fit.center, fit.radius, n_cad, None, None, None,
                                  float("nan"), float("nan"), False, True, float("nan"), fit.rms))
            continue
        slp = r_loops[match[hi_]]
        # Orient the REG plane by the CAD normal (REG's own normals could be
        # flipped if the scan faces are wound the other way).
        mfit = fit_circle_3d(rv[slp], rv[_ring(registered, slp, ring)], n_cad)
        d = mfit.center - fit.center
        dn = float(np.dot(d, n_cad))
        dvec = d - dn * n_cad
        dev = float(np.linalg.norm(dvec))
        out.append(HoleResult(name, lp, slp, fit.center, fit.radius, n_cad, mfit.center, mfit.radius, dvec,
                              dev, dn, bool(2.0 * dev <= position_tolerance), False, mfit.rms, fit.rms))
    return out


# =========================================================================== contour
@dataclass
class Zone:
    """A user-defined zone of the CAD outer contour.

    Give exactly one of ``vertex_ids``, ``arc_interval`` or ``polyline``.

    Attributes
    ----------
    name : str
    vertex_ids : sequence of int, optional
        CAD vertex indices on the outer contour; the zone is the contour
        segments whose two ends are both listed.
    arc_interval : (float, float), optional
        Arc length interval ``(s0, s1)`` in mm along the CAD outer contour,
        measured from :attr:`DefectReport.cad_contour` ``[0]`` (the contour
        vertex with the smallest x, then y, then z) in the contour's direction;
        ``s0 > s1`` wraps past the start. A segment belongs to the zone when its
        midpoint does.
    polyline : array_like, shape (k, 3) or (k, 2), optional
        Points along the wanted stretch of contour (e.g. picked in the GUI); the
        zone is the contour segments whose midpoints are within ``width`` of
        the polyline.
    width : float
        Capture distance for ``polyline``, mm.
    """

    name: str
    vertex_ids: Optional[Sequence[int]] = None
    arc_interval: Optional[tuple[float, float]] = None
    polyline: Optional[np.ndarray] = None
    width: float = 1.0


ZoneSpec = Union[Zone, tuple, dict]


def _coerce_zone(z: ZoneSpec) -> Zone:
    """A :class:`Zone` from a Zone, a ``(name, spec)`` tuple or a dict.

    In a tuple, an integer array is ``vertex_ids``, two floats are an
    ``arc_interval`` and a 2-D float array is a ``polyline``. A dict uses the
    :class:`Zone` field names (``"arc"`` is accepted for ``arc_interval``).
    """
    if isinstance(z, Zone):
        return z
    if isinstance(z, dict):
        d = dict(z)
        if "arc" in d:
            d["arc_interval"] = d.pop("arc")
        try:
            return Zone(**d)
        except TypeError as exc:
            raise InputError(f"contour zone {z!r}: {exc}") from exc
    if isinstance(z, (tuple, list)) and len(z) == 2 and isinstance(z[0], str):
        name, spec = z
        a = np.asarray(spec)
        if np.issubdtype(a.dtype, np.integer) and a.ndim == 1:
            return Zone(name, vertex_ids=a.tolist())
        if a.ndim == 1 and a.size == 2:
            return Zone(name, arc_interval=(float(a[0]), float(a[1])))
        if a.ndim == 2 and a.shape[1] in (2, 3):
            return Zone(name, polyline=a.astype(np.float64))
    raise InputError(
        f"contour zone {z!r} is not understood: give Zone(name, vertex_ids=...|arc_interval=(s0, s1)|"
        "polyline=points) or (name, spec)"
    )


@dataclass
class ZoneResult:
    """Contour profile statistics of one zone.

    Attributes
    ----------
    name : str
        ``"E1"``, ``"E2"``, ... for automatic zones (edges between corners,
        numbered along the contour from its start), the user's name otherwise.
    kind : str
        ``"auto"`` or ``"user"``.
    n_points : int
        REG outer-boundary vertices whose closest CAD contour point is in the zone.
    mean, median, min, max : float
        Signed in-plane deviations of those points, mm (NaN when empty). The
        median is the zone's estimated defect amplitude.
    passed : bool
        Every ``|dev| <= tolerance / 2``; False for an empty zone (nothing
        verifies it).
    scan_vertices : ndarray of int64
        Those REG vertices.
    segments : ndarray of int64
        CAD contour segments of the zone (segment i joins ``cad_contour[i]``
        and ``cad_contour[i + 1]``).
    length : float
        CAD contour length of the zone, mm.
    start, end : ndarray, shape (3,)
        First and last point of the zone along the contour.
    shape : str
        ``"line"`` or ``"arc"`` for automatic zones (see :func:`contour_breaks`),
        ``""`` for user zones.
    """

    name: str
    kind: str
    n_points: int
    mean: float
    median: float
    min: float
    max: float
    passed: bool
    scan_vertices: np.ndarray
    segments: np.ndarray
    length: float
    start: np.ndarray
    end: np.ndarray
    shape: str = ""


@dataclass
class ContourProfile:
    """Contour profile measurement.

    Attributes
    ----------
    cad_contour : ndarray of int64, shape (s,)
        CAD outer contour, ordered, starting at its lexicographically smallest vertex.
    corners : ndarray of int64
        Positions in ``cad_contour`` of the corners (zone breaks).
    scan_vertices : ndarray of int64, shape (q,)
        REG outer contour, ordered.
    deviation : ndarray, shape (q,)
        Signed in-plane deviation of each, mm (positive outward).
    closest : ndarray, shape (q, 3)
        Closest CAD contour point.
    segment : ndarray of int64, shape (q,)
        CAD contour segment each point is assigned to.
    zones : list of ZoneResult
        Automatic zones then user zones.
    """

    cad_contour: np.ndarray
    corners: np.ndarray
    scan_vertices: np.ndarray
    deviation: np.ndarray
    closest: np.ndarray
    segment: np.ndarray
    zones: list[ZoneResult]


def contour_corners(points: np.ndarray, angle_deg: float = DEFAULT_CORNER_ANGLE_DEG) -> np.ndarray:
    """Corners of a closed polyline: vertices turning by more than ``angle_deg``.

    Parameters
    ----------
    points : ndarray, shape (s, 3)
        Closed polyline (last point joins the first).

    Returns
    -------
    ndarray of int64
        Corner positions, ascending.
    """
    p = np.asarray(points, dtype=np.float64)
    t_out = _unit(np.roll(p, -1, axis=0) - p)
    t_in = np.roll(t_out, 1, axis=0)
    cosang = np.clip(np.einsum("ij,ij->i", t_in, t_out), -1.0, 1.0)
    return np.nonzero(np.degrees(np.arccos(cosang)) > angle_deg)[0].astype(np.int64)


def contour_breaks(points: np.ndarray, corner_angle: float = DEFAULT_CORNER_ANGLE_DEG,
                   straight_angle: float = STRAIGHT_ANGLE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Where a closed contour splits into edges: corners and line/arc changes.

    A segment is *curved* when both of its end vertices turn by more than
    ``straight_angle``; an edge is a maximal run of segments of one kind
    between corners. So a rectangle with filleted corners gives four lines and
    four arcs, as an inspector would name its features.

    Parameters
    ----------
    points : ndarray, shape (s, 3)
        Closed polyline (CAD outer contour, in order).

    Returns
    -------
    breaks : ndarray of int64
        Segment indices where a new edge starts, ascending.
    curved : ndarray of bool, shape (s,)
        Whether each segment ``i`` (points ``i`` -> ``i + 1``) is on an arc.
    """
    p = np.asarray(points, dtype=np.float64)
    t_out = _unit(np.roll(p, -1, axis=0) - p)
    t_in = np.roll(t_out, 1, axis=0)
    turn = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", t_in, t_out), -1.0, 1.0)))
    bends = turn > straight_angle
    curved = bends & np.roll(bends, -1)
    change = curved != np.roll(curved, 1)
    corner = turn > corner_angle
    return np.nonzero(change | corner)[0].astype(np.int64), curved


def _nearest_segments(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact nearest segment of each point (brute force, chunked): index and t."""
    ab = b - a
    l2 = np.einsum("ij,ij->i", ab, ab)
    l2 = np.where(l2 > 0, l2, 1.0)
    seg = np.empty(len(p), dtype=np.int64)
    tt = np.empty(len(p))
    chunk = max(1, 2_000_000 // max(len(a), 1))
    for s in range(0, len(p), chunk):
        ap = p[s : s + chunk, None, :] - a[None]
        t = np.clip(np.einsum("ijk,jk->ij", ap, ab) / l2, 0.0, 1.0)
        d2 = np.einsum("ijk,ijk->ij", ap - t[..., None] * ab, ap - t[..., None] * ab)
        j = np.argmin(d2, axis=1)
        seg[s : s + chunk] = j
        tt[s : s + chunk] = t[np.arange(len(j)), j]
    return seg, tt


def _segment_curvature(a: np.ndarray, seg_m: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Signed curvature of each closed-contour segment (1/mm, + = convex), 0 if straight.

    Vertex curvature is Menger's (the circle through a vertex and its two
    neighbours: ``2 sin(turn) / |p[i+1] - p[i-1]|``, exact for points on a
    circle) times the share of the turn that lies in the sheet (along the
    outward normal; the rest is the sheet's own bending), signed + when the
    contour turns inward (convex).
    A segment gets the smaller-magnitude curvature of its two ends when both
    bend the same way and neither is a corner, else 0: conservative, so a
    straight edge next to an arc or a corner stays straight.
    """
    prev, nxt = np.roll(a, 1, axis=0), np.roll(a, -1, axis=0)
    e1, e2 = a - prev, nxt - a
    l1, l2 = np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1)
    l3 = np.linalg.norm(nxt - prev, axis=1)
    area2 = np.linalg.norm(np.cross(e1, e2), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        kv = np.where(l1 * l2 * l3 > 0, 2.0 * area2 / (l1 * l2 * l3), 0.0)
    m_v = _unit(np.roll(seg_m, 1, axis=0) + seg_m)  # segment i-1 ends at vertex i
    dt = _unit(e2) - _unit(e1)
    turn = np.einsum("ij,ij->i", dt, m_v)
    # Keep the in-plane (geodesic) share of the turn only: a contour that
    # follows a curved sheet bends along the sheet normal too, and that is not
    # a curve of the contour within the sheet.
    ldt = np.linalg.norm(dt, axis=1)
    kv = -kv * np.divide(turn, ldt, out=np.zeros_like(turn), where=ldt > 0)  # + = convex (turns inward)
    kv[np.abs(turn) < 1e-12] = 0.0
    kv[corners] = 0.0
    ka, kb = kv, np.roll(kv, -1)
    same = (np.sign(ka) == np.sign(kb)) & (ka != 0)
    k = np.where(same, np.sign(ka) * np.minimum(np.abs(ka), np.abs(kb)), 0.0)
    seg_len = np.linalg.norm(nxt - a, axis=1)
    k[np.abs(k) * seg_len >= 1.9] = 0.0  # a half-circle or more per segment: no arc to trust
    return k


def _zone_stats(name: str, kind: str, segs: np.ndarray, point_seg: np.ndarray, dev: np.ndarray,
                scan_ids: np.ndarray, seg_len: np.ndarray, a: np.ndarray, b: np.ndarray,
                tolerance: float) -> ZoneResult:
    inz = np.isin(point_seg, segs)
    d = dev[inz]
    if d.size:
        mean, med, lo, hi = float(d.mean()), float(np.median(d)), float(d.min()), float(d.max())
        ok = bool(np.all(np.abs(d) <= 0.5 * tolerance))
    else:
        mean = med = lo = hi = float("nan")
        ok = False
    return ZoneResult(name, kind, int(d.size), mean, med, lo, hi, ok, scan_ids[inz], segs,
                      float(seg_len[segs].sum()), a[segs[0]].copy(), b[segs[-1]].copy())


def measure_contour(
    registered: Mesh,
    cad: Mesh,
    *,
    tolerance: float = DEFAULT_TOLERANCE_MM,
    zones: Optional[Iterable[ZoneSpec]] = None,
    corner_angle: float = DEFAULT_CORNER_ANGLE_DEG,
    arc_correction: bool = True,
    _boundary: Optional[_BoundaryModel] = None,
) -> Optional[ContourProfile]:
    """Contour profile of REG's outer boundary against the CAD outer contour.

    Parameters
    ----------
    registered : Mesh
        REG.
    cad : Mesh
        Nominal CAD mesh.
    tolerance : float
        Profile tolerance range, mm (a point passes when ``|dev| <= tolerance / 2``).
    zones : iterable of Zone (or ``(name, spec)`` tuples / dicts), optional
        User zones, reported after the automatic ones.
    corner_angle : float
        Turning angle (degrees) that splits the contour into automatic zones.
    arc_correction : bool
        Measure against circular arcs through the CAD contour vertices where
        the contour is curved, instead of against its chords (see Notes).

    Returns
    -------
    ContourProfile or None
        None when either mesh has no boundary.

    Notes
    -----
    For a REG contour vertex ``p`` with closest CAD contour point ``q`` on
    segment ``s``: ``n`` is the normal of the CAD face on ``s`` (the local
    tangent plane), ``m`` its outward in-plane normal, and the deviation is the
    in-plane part of ``p - q`` along ``m``. When ``q`` is a contour vertex
    (beyond a convex corner, inside a reflex one) the deviation is the in-plane
    distance, signed and assigned to whichever adjacent segment's ``m`` is more
    aligned with ``p - q`` -- so material added along one edge past a corner
    is counted on that edge, not on its neighbour.

    The CAD mesh samples a curved contour with chords, which cut inside a
    convex arc by up to ``L^2 / (8 rho)``. With ``arc_correction`` the nominal
    contour of a curved segment is the circle through its two ends with the
    segment's curvature (:func:`_segment_curvature`, conservative: straight
    edges, corners and inflections stay chords), and the deviation is the
    in-plane distance to that circle.
    """
    bm = _boundary if _boundary is not None else _BoundaryModel(cad)
    c_loop = outer_loop(cad)
    r_loop = outer_loop(registered)
    if c_loop is None or r_loop is None:
        return None
    cv = cad.vertices
    lex = np.lexsort((cv[c_loop, 2], cv[c_loop, 1], cv[c_loop, 0]))[0]
    c_loop = np.roll(c_loop, -int(lex))
    nxt = np.roll(c_loop, -1)
    a, b = cv[c_loop], cv[nxt]
    s_count = len(c_loop)
    fk = np.array([bm.edge_lookup.get((int(min(i, j)), int(max(i, j))), (-1, -1)) for i, j in zip(c_loop, nxt)])
    if np.any(fk[:, 0] < 0):  # cannot happen for a loop of boundary edges
        raise InputError(f"CAD mesh {cad.name!r}: outer contour is not made of boundary edges")
    seg_n = bm.face_normals[fk[:, 0]]
    seg_m = bm.edge_out[fk[:, 0], fk[:, 1]]
    seg_len = np.linalg.norm(b - a, axis=1)

    p = registered.vertices[r_loop]
    seg, t = _nearest_segments(p, a, b)
    q = a[seg] + (b[seg] - a[seg]) * t[:, None]
    w = p - q
    nn = seg_n[seg]
    w_in = w - np.einsum("ij,ij->i", w, nn)[:, None] * nn
    dev = np.einsum("ij,ij->i", w_in, seg_m[seg])
    # Closest point at a contour vertex: pick the better-aligned adjacent segment.
    eps_t = 1e-9
    at_v = (t <= eps_t) | (t >= 1.0 - eps_t)
    if np.any(at_v):
        k = np.where(t <= eps_t, seg, (seg + 1) % s_count)[at_v]
        s_prev, s_next = (k - 1) % s_count, k
        wi = w_in[at_v]
        d_prev = np.einsum("ij,ij->i", wi, seg_m[s_prev])
        d_next = np.einsum("ij,ij->i", wi, seg_m[s_next])
        use_next = d_next >= d_prev
        best = np.where(use_next, d_next, d_prev)
        dist = np.linalg.norm(wi, axis=1)
        dev[at_v] = np.where(best < 0, -dist, dist)
        seg[at_v] = np.where(use_next, s_next, s_prev)

    corners = contour_corners(a, corner_angle)
    if arc_correction:
        kappa = _segment_curvature(a, seg_m, corners)
        curved = kappa[seg] != 0.0
        if np.any(curved):
            # Distance to the circular arc through the segment's ends instead of
            # to its chord (the CAD mesh's chords cut inside convex arcs).
            j = seg[curved]
            nj, mj = seg_n[j], seg_m[j]
            wj = p[curved] - a[j]
            p_in = a[j] + wj - np.einsum("ij,ij->i", wj, nj)[:, None] * nj
            k = kappa[j]
            rho = 1.0 / np.abs(k)
            half = 0.5 * seg_len[j]
            centre = 0.5 * (a[j] + b[j]) - np.sign(k)[:, None] * mj * np.sqrt(rho**2 - half**2)[:, None]
            r_p = np.linalg.norm(p_in - centre, axis=1)
            dev[curved] = np.sign(k) * (r_p - rho)

    results: list[ZoneResult] = []
    breaks, seg_curved = contour_breaks(a, corner_angle)
    if len(breaks) <= 1:
        start = int(breaks[0]) if len(breaks) else 0
        groups = [("contour" if len(breaks) == 0 else "E1", np.roll(np.arange(s_count), -start))]
    else:
        groups = []
        for zi in range(len(breaks)):
            c0, c1 = int(breaks[zi]), int(breaks[(zi + 1) % len(breaks)])
            segs = np.arange(c0, c1) if c1 > c0 else np.r_[np.arange(c0, s_count), np.arange(0, c1)]
            groups.append((f"E{zi + 1}", segs))
    for name, segs in groups:
        zr = _zone_stats(name, "auto", segs.astype(np.int64), seg, dev, r_loop, seg_len, a, b, tolerance)
        zr.shape = "arc" if seg_curved[int(segs[0])] else "line"
        results.append(zr)

    if zones:
        arc = np.r_[0.0, np.cumsum(seg_len)]
        mid_s = 0.5 * (arc[:-1] + arc[1:])
        mid_p = 0.5 * (a + b)
        pos = {int(vid): i for i, vid in enumerate(c_loop)}
        for zs in zones:
            z = _coerce_zone(zs)
            given = [x is not None for x in (z.vertex_ids, z.arc_interval, z.polyline)]
            if sum(given) != 1:
                raise InputError(f"contour zone {z.name!r}: give exactly one of vertex_ids, arc_interval, polyline")
            if z.vertex_ids is not None:
                ids = {int(i) for i in z.vertex_ids}
                segs = np.array([i for i in range(s_count) if int(c_loop[i]) in ids and int(nxt[i]) in ids],
                                dtype=np.int64)
                missing = [i for i in ids if i not in pos]
                if missing and not segs.size:
                    raise InputError(f"contour zone {z.name!r}: vertices {missing[:5]} are not on the CAD outer contour")
            elif z.arc_interval is not None:
                s0, s1 = float(z.arc_interval[0]), float(z.arc_interval[1])
                inside = (mid_s >= s0) & (mid_s <= s1) if s0 <= s1 else (mid_s >= s0) | (mid_s <= s1)
                segs = np.nonzero(inside)[0].astype(np.int64)
            else:
                pl = np.asarray(z.polyline, dtype=np.float64)
                if pl.ndim != 2 or pl.shape[1] not in (2, 3) or len(pl) < 1:
                    raise InputError(f"contour zone {z.name!r}: polyline must be (k, 3) points")
                if pl.shape[1] == 2:
                    pl = np.c_[pl, np.zeros(len(pl))]
                pa, pb = (pl[:-1], pl[1:]) if len(pl) > 1 else (pl, pl)
                js, ts = _nearest_segments(mid_p, pa, pb)
                dd = np.linalg.norm(mid_p - (pa[js] + (pb[js] - pa[js]) * ts[:, None]), axis=1)
                segs = np.nonzero(dd <= z.width)[0].astype(np.int64)
            if segs.size == 0:
                raise InputError(f"contour zone {z.name!r} covers no segment of the CAD outer contour")
            # Keep contour order when the zone wraps past the start.
            if segs[0] == 0 and segs[-1] == s_count - 1 and segs.size < s_count:
                gap = np.nonzero(np.diff(segs) > 1)[0]
                if gap.size:
                    segs = np.r_[segs[gap[0] + 1 :], segs[: gap[0] + 1]]
            results.append(_zone_stats(z.name, "user", segs, seg, dev, r_loop, seg_len, a, b, tolerance))
    return ContourProfile(c_loop, corners, r_loop, dev, q, seg, results)


# =========================================================================== report
def _f(x: Any) -> Optional[float]:
    """JSON float: None for None / NaN / inf."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _vec(x: Optional[np.ndarray]) -> Optional[list[float]]:
    return None if x is None else [float(c) for c in np.asarray(x).ravel()]


def _mm(x: Optional[float], signed: bool = True) -> str:
    if x is None or not math.isfinite(x):
        return "n/a"
    return f"{x:+.3f}" if signed else f"{x:.3f}"


@dataclass
class DefectReport:
    """Everything :func:`identify_defects` measured.

    Attributes
    ----------
    deviation : ndarray, shape (n,)
        Signed surface deviation per REG vertex, mm (normal component for
        ``off_edge`` vertices).
    closest : ndarray, shape (n, 3)
        Closest CAD point per REG vertex.
    off_edge : ndarray of bool, shape (n,)
        REG vertices overhanging the CAD boundary.
    outlier : ndarray of bool, shape (n,)
        Flagged by the generalised ESD test.
    region_id : ndarray of int64, shape (n,)
        Defect region per vertex (index into ``regions``), -1 for none.
    holes : list of HoleResult
    contours : list of ZoneResult
    regions : list of DefectRegion
    contour_vertices : ndarray of int64, shape (q,)
        REG outer-boundary vertices, ordered (empty for a closed REG).
    contour_deviation : ndarray, shape (q,)
        Their signed in-plane contour deviation, mm (positive outward).
    cad_contour : ndarray of int64
        CAD outer contour (origin of user arc-length zones at index 0).
    tolerance, position_tolerance, alpha : float
        Settings used.
    """

    deviation: np.ndarray
    closest: np.ndarray
    off_edge: np.ndarray
    outlier: np.ndarray
    region_id: np.ndarray
    holes: list[HoleResult]
    contours: list[ZoneResult]
    regions: list[DefectRegion]
    contour_vertices: np.ndarray
    contour_deviation: np.ndarray
    cad_contour: np.ndarray
    tolerance: float
    position_tolerance: float
    alpha: float
    max_outlier_fraction: float = 0.1

    def surface_stats(self) -> dict[str, Any]:
        """Summary statistics of the surface deviation (JSON-ready)."""
        d = self.deviation
        has = d.size > 0
        return {
            "n_vertices": int(d.size),
            "mean": _f(d.mean()) if has else None,
            "std": _f(d.std(ddof=1)) if d.size > 1 else None,
            "rms": _f(np.sqrt(np.mean(d**2))) if has else None,
            "min": _f(d.min()) if has else None,
            "max": _f(d.max()) if has else None,
            "n_off_edge": int(np.count_nonzero(self.off_edge)),
            "n_outliers": int(np.count_nonzero(self.outlier)),
            "n_regions": len(self.regions),
            "alpha": float(self.alpha),
            "max_outlier_fraction": float(self.max_outlier_fraction),
            "tolerance": float(self.tolerance),
            "position_tolerance": float(self.position_tolerance),
        }

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: ``holes``, ``contours``, ``defect_regions``, ``surface``.

        Lengths in mm; NaN becomes None.
        """
        holes = [
            {
                "name": h.name,
                "nominal_center": _vec(h.nominal_center),
                "measured_center": _vec(h.measured_center),
                "radius": _f(h.radius),
                "nominal_radius": _f(h.nominal_radius),
                "deviation": _f(h.deviation),
                "deviation_vector": _vec(h.deviation_vector),
                "normal_offset": _f(h.normal_offset),
                "normal": _vec(h.normal),
                "pass": bool(h.passed),
                "missing": bool(h.missing),
                "fit_rms": _f(h.fit_rms),
            }
            for h in self.holes
        ]
        contours = [
            {
                "name": z.name,
                "kind": z.kind,
                "shape": z.shape,
                "n_points": int(z.n_points),
                "median": _f(z.median),
                "mean": _f(z.mean),
                "min": _f(z.min),
                "max": _f(z.max),
                "pass": bool(z.passed),
                "length": _f(z.length),
                "start": _vec(z.start),
                "end": _vec(z.end),
            }
            for z in self.contours
        ]
        regions = [
            {
                "id": int(r.id),
                "size": int(r.size),
                "area": _f(r.area),
                "peak_deviation": _f(r.peak_deviation),
                "mean_deviation": _f(r.mean_deviation),
                "location": _vec(r.location),
                "centroid": _vec(r.centroid),
                "radius": _f(r.radius),
                "max_strain": _f(r.max_strain),
                "mean_strain": _f(r.mean_strain),
            }
            for r in self.regions
        ]
        return {"holes": holes, "contours": contours, "defect_regions": regions, "surface": self.surface_stats()}

    def summary(self) -> str:
        """Readable multi-line report (mm with 3 decimals, µm for small values)."""
        s = self.surface_stats()
        lines = [
            f"Surface profile ({s['n_vertices']} vertices): mean {_mm(s['mean'])} mm, "
            f"std {_mm(s['std'], False)} mm ({(s['std'] or 0) * 1000:.1f} µm), "
            f"min {_mm(s['min'])} mm, max {_mm(s['max'])} mm; {s['n_off_edge']} off-edge",
            f"Outliers (generalised ESD, alpha={self.alpha:g}, at most "
            f"{100 * self.max_outlier_fraction:g} %): {s['n_outliers']} vertices, {len(self.regions)} region(s)",
        ]
        for r in self.regions:
            x, y, z = r.location
            lines.append(
                f"  R{r.id}: {r.size} vertices, {r.area:.1f} mm², peak {_mm(r.peak_deviation)} mm "
                f"at ({x:.3f}, {y:.3f}, {z:.3f}), mean {_mm(r.mean_deviation)} mm, radius {r.radius:.1f} mm"
                + (f", max strain {r.max_strain:.2e}" if r.max_strain is not None else "")
            )
        if self.holes:
            lines.append(f"Holes (position tolerance Ø{self.position_tolerance:.3f} mm: pass if 2|d| <= tol):")
            for h in self.holes:
                c = h.nominal_center
                if h.missing:
                    lines.append(f"  {h.name}: nominal ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) "
                                 f"r {h.nominal_radius:.3f} mm: MISSING on the scan  FAIL")
                    continue
                dv = h.deviation_vector
                lines.append(
                    f"  {h.name}: nominal ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) r {h.nominal_radius:.3f} -> "
                    f"{h.radius:.3f} mm; position deviation {h.deviation:.3f} mm ({1000 * h.deviation:.0f} µm) "
                    f"[{dv[0]:+.3f}, {dv[1]:+.3f}, {dv[2]:+.3f}]  {'PASS' if h.passed else 'FAIL'}"
                )
        if self.contours:
            lines.append(f"Contour zones (profile tolerance {self.tolerance:.3f} mm: pass if all |d| <= "
                         f"{0.5 * self.tolerance:.3f} mm; + = material added):")
            for z in self.contours:
                med = z.median
                lines.append(
                    f"  {z.name} ({z.shape or z.kind}, {z.length:.1f} mm, {z.n_points} pts): median {_mm(med)} mm"
                    + (f" ({1000 * med:.0f} µm)" if math.isfinite(med) else "")
                    + f", mean {_mm(z.mean)}, min {_mm(z.min)}, max {_mm(z.max)}  {'PASS' if z.passed else 'FAIL'}"
                )
        return "\n".join(lines)


def identify_defects(
    registered: Mesh,
    cad: Mesh,
    *,
    cad_query: Optional[SurfaceQuery] = None,
    tolerance: float = DEFAULT_TOLERANCE_MM,
    alpha: float = 0.05,
    max_outlier_fraction: float = 0.1,
    zones: Optional[Iterable[ZoneSpec]] = None,
    vertex_strain: Optional[np.ndarray] = None,
    position_tolerance: Optional[float] = None,
    min_region_size: int = 3,
    corner_angle: float = DEFAULT_CORNER_ANGLE_DEG,
    hole_match_radius: Optional[float] = None,
    arc_correction: bool = True,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
) -> DefectReport:
    """Inspect the registered scan against the CAD (paper steps #7 and #10).

    Parameters
    ----------
    registered : Mesh
        REG: the scan's faces with the registered vertices, CAD frame, mm.
    cad : Mesh
        Nominal CAD mesh.
    cad_query : SurfaceQuery, optional
        Prebuilt query on ``cad`` (e.g. the one the search used).
    tolerance : float
        Profile tolerance range, mm (paper: 1 mm).
    alpha : float
        Significance level of the ESD outlier test.
    max_outlier_fraction : float
        Upper bound of the ESD test as a fraction of the vertices.
    zones : iterable of Zone / (name, spec) / dict, optional
        User contour zones.
    vertex_strain : ndarray, shape (n,), optional
        Per-vertex registration strain, summarised per defect region.
    position_tolerance : float, optional
        Diameter of the hole position zone; default ``tolerance``.
    min_region_size : int
        Smallest defect region kept, in vertices.
    corner_angle : float
        Corner threshold of the automatic contour zones, degrees.
    hole_match_radius : float, optional
        See :func:`measure_holes`.
    arc_correction : bool
        See :func:`measure_contour`.
    progress, cancel : optional
        Progress callback and cancel token.

    Returns
    -------
    DefectReport
    """
    if registered.n_faces == 0 or cad.n_faces == 0:
        raise InputError("defect identification needs triangle meshes for both the registered scan and the CAD")
    if not np.all(np.isfinite(registered.vertices)):
        raise InputError(f"registered mesh {registered.name!r} has non-finite vertices")
    if vertex_strain is not None and np.shape(vertex_strain) != (registered.n_vertices,):
        raise InputError(f"vertex_strain has shape {np.shape(vertex_strain)}, expected ({registered.n_vertices},)")
    ptol = float(tolerance if position_tolerance is None else position_tolerance)
    total = 4.0
    emit(progress, Progress("defects", 0, total, "surface deviation"))
    bm = _BoundaryModel(cad)
    sd = surface_deviation(registered.vertices, cad, cad_query=cad_query, _boundary=bm)
    check(cancel)
    emit(progress, Progress("defects", 1, total, "outliers (generalised ESD)"))
    out_idx = generalized_esd(sd.deviation, alpha=alpha, max_outlier_fraction=max_outlier_fraction)
    outlier = np.zeros(registered.n_vertices, dtype=bool)
    outlier[out_idx] = True
    regions, region_id = defect_regions(registered, outlier, sd.deviation, min_size=min_region_size,
                                        vertex_strain=vertex_strain)
    check(cancel)
    emit(progress, Progress("defects", 2, total, "holes"))
    holes = measure_holes(registered, cad, position_tolerance=ptol, match_radius=hole_match_radius)
    check(cancel)
    emit(progress, Progress("defects", 3, total, "contour profile"))
    prof = measure_contour(registered, cad, tolerance=tolerance, zones=zones, corner_angle=corner_angle,
                           arc_correction=arc_correction, _boundary=bm)
    emit(progress, Progress("defects", 4, total, "done"))
    empty_i = np.zeros(0, dtype=np.int64)
    return DefectReport(
        deviation=sd.deviation,
        closest=sd.closest,
        off_edge=sd.off_edge,
        outlier=outlier,
        region_id=region_id,
        holes=holes,
        contours=prof.zones if prof else [],
        regions=regions,
        contour_vertices=prof.scan_vertices if prof else empty_i,
        contour_deviation=prof.deviation if prof else np.zeros(0),
        cad_contour=prof.cad_contour if prof else empty_i,
        tolerance=float(tolerance),
        position_tolerance=ptol,
        alpha=float(alpha),
        max_outlier_fraction=float(max_outlier_fraction),
    )


# =========================================================================== scoring (Eq. 8-9)
def mae(kda: np.ndarray, eda: np.ndarray, tol: float) -> np.ndarray:
    """Relative metrological algorithmic error (paper Eq. 8), per element.

    Parameters
    ----------
    kda, eda : array_like, shape (k,)
        Known and estimated defect amplitudes (same unit as ``tol``).
    tol : float
        Overall tolerance range of the part.

    Returns
    -------
    ndarray, shape (k,)
        ``|kda - eda| / tol`` (a fraction: 0.1 = 10 %).
    """
    k = np.asarray(kda, dtype=np.float64)
    e = np.asarray(eda, dtype=np.float64)
    if k.shape != e.shape:
        raise ValueError(f"kda shape {k.shape} != eda shape {e.shape}")
    if not tol > 0:
        raise ValueError("tol must be positive")
    return np.abs(k - e) / float(tol)


def mae_rating(value: float) -> str:
    """Paper's MAE category: < 10 % highly desirable, < 30 % acceptable, else unusable."""
    if value < 0.10:
        return "highly desirable"
    if value < 0.30:
        return "acceptable"
    return "unusable"


def mae_summary(kda: np.ndarray, eda: np.ndarray, tol: float) -> dict[str, Any]:
    """Mean and max of :func:`mae` and the rating of the max."""
    m = mae(kda, eda, tol)
    mx = float(m.max()) if m.size else float("nan")
    return {"mean": float(m.mean()) if m.size else float("nan"), "max": mx,
            "rating": mae_rating(mx) if m.size else "n/a"}


def sae(kda: np.ndarray, eda: np.ndarray) -> float:
    """Statistical algorithmic error (paper Eq. 9): 95th percentile of ``|kda - eda|``.

    The percentile uses linear interpolation between order statistics
    (``numpy.percentile``'s default).
    """
    k = np.asarray(kda, dtype=np.float64)
    e = np.asarray(eda, dtype=np.float64)
    if k.shape != e.shape:
        raise ValueError(f"kda shape {k.shape} != eda shape {e.shape}")
    if k.size == 0:
        raise ValueError("sae needs at least one value")
    return float(np.percentile(np.abs(k - e), 95.0))
