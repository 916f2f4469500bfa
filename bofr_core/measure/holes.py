"""Holes
=====

Circle fits in a local tangent plane (Kasa start, geometric least squares) and
the hole position measurement: CAD holes matched to REG boundary loops, the
centre deviation projected onto the CAD tangent plane, ISO 1101 pass/fail.
See docs/measure.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from scipy.optimize import least_squares

from ..errors import InputError
from ..geometry import loop_centroid, loop_perimeter, plane_frame
from ..mesh import Mesh
from ._base import DEFAULT_TOLERANCE_MM, outer_index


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
        raise InputError(f"fit_circle_2d: a circle fit needs at least 3 points, got {len(xy)}")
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
    _, u, v, n = plane_frame(pp, ref_normal)
    # The plane's orientation comes from the ring, its position from the
    # circle's own points: on a curved sheet the ring's centroid sits below
    # the hole's edge, and the centre belongs to the edge's plane.
    o = pts.mean(axis=0)
    d = pts - o
    c2, r, rms = fit_circle_2d(np.c_[d @ u, d @ v])
    return CircleFit(o + c2[0] * u + c2[1] * v, r, n, rms, len(pts))


@dataclass(frozen=True)
class NominalHole:
    """A nominal hole given exactly (e.g. from the B-rep, :mod:`bofr_core.brep`)
    instead of circle-fitted to the CAD mesh's boundary loop.

    Attributes
    ----------
    center : ndarray, shape (3,)
        Centre, mm.
    radius : float
        Radius, mm.
    axis : ndarray, shape (3,)
        Unit axis (the normal of the plane the position is measured in).
    loop : ndarray of int64, optional
        The hole's boundary loop on the CAD mesh (for display), ordered.
    source : str
        Where it came from, recorded with the result (``"brep"``).
    """

    center: np.ndarray
    radius: float
    axis: np.ndarray
    loop: Optional[np.ndarray] = None
    source: str = "brep"


def _ring(mesh: Mesh, seeds: np.ndarray, k: int) -> np.ndarray:
    """Vertices within ``k`` edges of ``seeds`` (seeds included), ascending."""
    mask = np.zeros(mesh.n_vertices, dtype=bool)
    mask[seeds] = True
    a = mesh.adjacency
    for _ in range(k):
        mask |= (a @ mask.astype(np.float64)) > 0
    return np.nonzero(mask)[0]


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
    source : str
        Where the nominal came from: ``"mesh"`` (fitted to the CAD mesh's
        loop) or that of the :class:`NominalHole` (``"brep"``).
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
    source: str = "mesh"


def measure_holes(
    registered: Mesh,
    cad: Mesh,
    *,
    position_tolerance: float = DEFAULT_TOLERANCE_MM,
    match_radius: Optional[float] = None,
    ring: int = 2,
    nominal_holes: Optional[Sequence[NominalHole]] = None,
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
    nominal_holes : sequence of NominalHole, optional
        The nominal holes, exactly: then no CAD loop is fitted, and each
        position is measured in the plane normal to the given axis.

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
    if nominal_holes is not None:
        nominal = [(np.zeros(0, np.int64) if h.loop is None else np.asarray(h.loop, dtype=np.int64),
                    CircleFit(np.asarray(h.center, dtype=np.float64), float(h.radius),
                              np.asarray(h.axis, dtype=np.float64), 0.0, 0 if h.loop is None else len(h.loop)),
                    2.0 * math.pi * float(h.radius), h.source) for h in nominal_holes]
        if not nominal:
            return []
    else:
        c_outer = outer_index(cad)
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
            nominal.append((lp, fit, loop_perimeter(cv, lp), "mesh"))
    nominal.sort(key=lambda t: tuple(np.round(t[1].center, 6)))

    r_outer = outer_index(registered)
    r_loops = [lp for i, lp in enumerate(registered.boundary_loops) if i != r_outer and len(lp) >= 3]
    r_cent = np.array([loop_centroid(rv, lp) for lp in r_loops]).reshape(-1, 3)
    r_per = np.array([loop_perimeter(rv, lp) for lp in r_loops])

    pairs = []
    for hi_, (lp, fit, per, _) in enumerate(nominal):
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
    for hi_, (lp, fit, _, src) in enumerate(nominal):
        name = f"H{hi_ + 1}"
        n_cad = fit.normal
        if hi_ not in match:
            out.append(HoleResult(name, lp, None, fit.center, fit.radius, n_cad, None, None, None,
                                  float("nan"), float("nan"), False, True, float("nan"), fit.rms, src))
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
                              dev, dn, bool(2.0 * dev <= position_tolerance), False, mfit.rms, fit.rms, src))
    return out
