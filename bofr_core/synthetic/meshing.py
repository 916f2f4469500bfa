"""Meshing
=======

Triangle (Shewchuk) meshes of a sheet: isotropic at a vertex-count target,
or, for a curved CAD, anisotropic so that every flat facet stays within
``CAD_CHORD_TOL_MM`` of the cylinder (docs/synthetic.md).
"""
from __future__ import annotations

import numpy as np
import triangle

from ..mesh import Mesh
from .bending import Bender
from .designs import CAD_CHORD_TOL_MM, CAD_MAX_ASPECT, Design
from .sheet import Boundary, Sheet


def _triangulate(sheet: Sheet, h: float) -> tuple[np.ndarray, np.ndarray, Boundary]:
    """Triangle mesh of a sheet with boundary spacing h and matching area bound."""
    b = sheet.boundary(h)
    segs = []
    for start, cnt in b.loops:
        i = start + np.arange(cnt)
        segs.append(np.c_[i, start + (np.arange(cnt) + 1) % cnt])
    # Triangle's mean triangle area comes out at ~0.63 of the bound: 1.55 makes
    # the interior edges about as long as the boundary spacing.
    amax = 1.55 * np.sqrt(3.0) / 4.0 * h * h
    res = triangle.triangulate(dict(vertices=b.points, segments=np.vstack(segs),
                                    holes=np.asarray(sheet.hole_centres)), f"pq30a{amax:.10g}YQ")
    uv, tri = res["vertices"], res["triangles"].astype(np.int64)
    if len(uv) < len(b.points) or np.abs(uv[: len(b.points)] - b.points).max() > 1e-9:
        raise RuntimeError("Triangle did not keep the boundary vertices in order")
    e1, e2 = uv[tri[:, 1]] - uv[tri[:, 0]], uv[tri[:, 2]] - uv[tri[:, 0]]
    flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0  # make every triangle CCW (normal +n)
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return uv, tri, b


def mesh_sheet(sheet: Sheet, n_target: int) -> tuple[np.ndarray, np.ndarray, Boundary, float]:
    """Triangulate with the spacing calibrated to give about n_target vertices."""
    area = sheet.area()
    h = np.sqrt(2.0 * area / (np.sqrt(3.0) * n_target))
    best = None
    for _ in range(8):
        uv, tri, b = _triangulate(sheet, h)
        err = len(uv) / n_target - 1.0
        if best is None or abs(err) < abs(best[0]):
            best = (err, uv, tri, b, h)
        if abs(err) < 0.004:
            break
        h *= np.sqrt(len(uv) / n_target)
    _, uv, tri, b, h = best
    return uv, tri, b, h


def _metric_boundary(sheet: Sheet, d2: np.ndarray, hd: float, hp: float) -> Boundary:
    """Boundary samples for an anisotropic mesh: spacing ``hd`` along ``d2``, ``hp`` across.

    A boundary piece with unit tangent ``tau`` gets the spacing
    ``1 / sqrt((tau.d / hd)^2 + (tau.p / hp)^2)`` (unit length in the scaled
    plane ``(uv.d / hd, uv.p / hp)``), at most the in-plane chord spacing on
    arcs (as :meth:`Sheet.boundary`), and straight pieces grade from their
    neighbours' end spacings (growth 0.25 per mm) so that no sliver appears in
    the scaled plane. Holes get at least 16 points, placed at equal steps of
    that spacing in angle.
    """
    p2 = np.array([-d2[1], d2[0]])

    def dens(tau: np.ndarray) -> np.ndarray:  # points per mm along the tangents (k, 2)
        return np.sqrt((tau @ d2 / hd) ** 2 + (tau @ p2 / hp) ** 2)

    def place(x: np.ndarray, spacing: np.ndarray, n_min: int = 1) -> np.ndarray:
        w = np.concatenate([[0.0], np.cumsum(0.5 * (1 / spacing[1:] + 1 / spacing[:-1]) * np.diff(x))])
        n = max(n_min, int(round(w[-1])))
        return np.interp(w[-1] * np.arange(n) / n, w, x)

    segs = sheet.segs
    nseg = len(segs)
    grids, sp = [], []
    for sg in segs:  # spacing (mm) on a fine grid of each piece, before grading
        x = np.linspace(0.0, sg.length, 4001)
        q = 1.0 / dens(sg.tangent(x))
        if sg.kind == "arc":
            q = np.minimum(q, sg.spacing(np.inf))
        grids.append(x)
        sp.append(q)
    pts, loop, seg, s, loops = [], [], [], [], []
    for k, sg in enumerate(segs):
        x, q = grids[k], sp[k]
        if sg.kind == "line":
            q = np.minimum(q, np.minimum(sp[k - 1][-1] + 0.25 * x, sp[(k + 1) % nseg][0] + 0.25 * (sg.length - x)))
        sk = place(x, q)
        pts.append(sheet.contour_point(k, sk))
        loop.append(np.zeros(len(sk), int))
        seg.append(np.full(len(sk), k))
        s.append(sk)
    start = sum(len(a) for a in pts)
    loops.append((0, start))
    for j, hs in enumerate(sheet.design.holes):
        ang = np.linspace(0.0, 2 * np.pi, 4001)
        q = 1.0 / (hs.radius * dens(np.c_[-np.sin(ang), np.cos(ang)]))  # spacing in radians
        a = place(ang, q, 16)
        pts.append(sheet.hole_point(j, a))
        loop.append(np.full(len(a), j + 1))
        seg.append(np.full(len(a), -1))
        s.append(a)
        loops.append((start, len(a)))
        start += len(a)
    return Boundary(np.vstack(pts), np.concatenate(loop), np.concatenate(seg), np.concatenate(s), loops)


def _triangulate_metric(sheet: Sheet, d2: np.ndarray, hd: float, hp: float) -> tuple[np.ndarray, np.ndarray, Boundary]:
    """Triangle mesh with spacing ``hd`` along ``d2`` and ``hp`` across (quality mesh of the scaled plane)."""
    b = _metric_boundary(sheet, d2, hd, hp)
    p2 = np.array([-d2[1], d2[0]])
    M = np.array([d2 / hd, p2 / hp])  # uv -> scaled plane, positive determinant: orientation kept
    segs = []
    for start, cnt in b.loops:
        i = start + np.arange(cnt)
        segs.append(np.c_[i, start + (np.arange(cnt) + 1) % cnt])
    amax = 1.55 * np.sqrt(3.0) / 4.0  # unit spacing in the scaled plane (see _triangulate)
    res = triangle.triangulate(dict(vertices=b.points @ M.T, segments=np.vstack(segs),
                                    holes=np.asarray(sheet.hole_centres) @ M.T), f"pq30a{amax:.10g}YQ")
    uv = np.linalg.solve(M, res["vertices"].T).T
    tri = res["triangles"].astype(np.int64)
    nb = len(b.points)
    if len(uv) < nb or np.abs(uv[:nb] - b.points).max() > 1e-6:
        raise RuntimeError("Triangle did not keep the boundary vertices in order")
    uv[:nb] = b.points  # exactly on the true curves
    e1, e2 = uv[tri[:, 1]] - uv[tri[:, 0]], uv[tri[:, 2]] - uv[tri[:, 0]]
    flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return uv, tri, b


def _mesh_curved_cad(sheet: Sheet, n_target: int, d2: np.ndarray, radius: float
                     ) -> tuple[np.ndarray, np.ndarray, Boundary, tuple[float, float]]:
    """CAD mesh of a sheet curved along ``d2`` (radius ``radius``), facets within CAD_CHORD_TOL_MM.

    A flat facet whose extent along the curved direction is ``w`` lies at most
    ``w^2 / (8 R)`` inside the cylinder (linear interpolation of ``u^2 / 2R``
    errs by the barycentric variance of ``u`` over ``2R``), so every
    triangle's extent along ``d2`` is kept below ``w_max = sqrt(8 R
    CAD_CHORD_TOL_MM)``. Along the straight generators the spacing is the one
    that gives about ``n_target`` vertices, at most CAD_MAX_ASPECT times the
    spacing across them (long slivers make every closest-point query slower);
    when that cap binds, the count ends above ``n_target``.

    Returns
    -------
    uv, triangles, boundary
        As :func:`mesh_sheet`.
    spacings : (float, float)
        Spacing across and along the generators, mm.
    """
    w_max = float(np.sqrt(8.0 * radius * CAD_CHORD_TOL_MM))
    area = sheet.area()
    hd = w_max / 1.6  # Triangle's triangles reach ~1.5 spacings along any direction
    count_scale = 1.0
    best = None
    for _ in range(16):
        hp = min(max(hd, count_scale * area / (np.sqrt(3.0) / 2.0 * hd * n_target)), CAD_MAX_ASPECT * hd)
        uv, tri, b = _triangulate_metric(sheet, d2, hd, hp)
        w = float(np.ptp((uv @ d2)[tri], axis=1).max())
        err = len(uv) / n_target - 1.0
        if w <= w_max and (best is None or abs(err) < abs(best[0])):
            best = (err, uv, tri, b, (hd, hp))
        if w <= w_max and abs(err) < 0.01:
            break
        count_scale *= len(uv) / n_target
        hd *= min(1.03, 0.99 * w_max / w)  # widest facets just within the tolerance
    if best is None:
        raise RuntimeError("no CAD mesh within the chord tolerance")
    _, uv, tri, b, h = best
    return uv, tri, b, h


def cad_mesh(design: Design, sheet: Sheet, bender: Bender) -> tuple[Mesh, Boundary, dict]:
    """Nominal CAD mesh, its boundary samples and how it was meshed (for ``info``)."""
    if design.radius is None:
        uv, tri, b, h = mesh_sheet(sheet, design.n_cad)
        how = dict(cad_spacing_mm=h)
    else:
        d2 = np.array([np.cos(np.deg2rad(bender.phi)), np.sin(np.deg2rad(bender.phi))])
        uv, tri, b, (hd, hp) = _mesh_curved_cad(sheet, design.n_cad, d2, design.radius)
        w = float(np.ptp((uv @ d2)[tri], axis=1).max())
        how = dict(cad_spacing_mm=hd, cad_spacing_along_generators_mm=hp, cad_chord_tol_mm=CAD_CHORD_TOL_MM,
                   cad_max_chord_mm=w * w / (8.0 * design.radius))
    v, _ = bender.nominal.map(uv)
    return Mesh(v, tri, f"{design.name}_cad"), b, how
