"""Doubly curved nominals
======================

Non-developable nominal shapes (a spherical dome and a saddle, graph
surfaces over the sheet's flat domain) and their *elastic* free state: a
smooth normal sag that carries membrane strain, as an FE solution of a curved
skin under load does (docs/synthetic.md, "Doubly curved cases").
"""
from __future__ import annotations

from typing import Any, Optional

import numpy as np

from .designs import CAD_CHORD_TOL_DOUBLY_MM, Design
from .sheet import Boundary, Sheet


class GraphEmbedding:
    """The nominal surface ``(u, v) -> (u, v, f(u, v))`` and its offsets along the unit normal.

    ``kind`` is ``"sphere"`` (a dome of radius ``radius``: ``f = sqrt(R^2 - r^2)
    - R``) or ``"saddle"`` (``f = (x^2 - y^2) / (2 R)``), both centred on
    ``centre`` (u, v) with ``f = 0`` and a horizontal tangent plane there.
    Same interface as :class:`~.bending.Embedding` (``map``, ``push``).
    """

    flat = False

    def __init__(self, kind: str, radius: float, centre: np.ndarray) -> None:
        if kind not in ("sphere", "saddle"):
            raise ValueError(f"unknown surface {kind!r}")
        self.kind = kind
        self.radius = float(radius)
        self.centre = np.asarray(centre, float)

    def height(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """f and its two partial derivatives at uv (k, 2), each shape (k,)."""
        x, y = (np.asarray(uv, float) - self.centre).T
        R = self.radius
        if self.kind == "sphere":
            root = np.sqrt(R * R - x * x - y * y)
            return root - R, -x / root, -y / root
        return (x * x - y * y) / (2.0 * R), x / R, -y / R

    def normals(self, uv: np.ndarray) -> np.ndarray:
        """Unit normals (k, 3), upward (+z side)."""
        _, fu, fv = self.height(uv)
        n = np.c_[-fu, -fv, np.ones(len(fu))]
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def map(self, uv: np.ndarray, n: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
        """3D points and unit normals of sheet points (offset ``n`` along the normal), (k, 3) each."""
        uv = np.asarray(uv, float)
        f, _, _ = self.height(uv)
        nrm = self.normals(uv)
        pts = np.c_[uv, f]
        if n is not None:
            pts = pts + np.asarray(n, float)[:, None] * nrm
        return pts, nrm

    def push(self, uv: np.ndarray, w: np.ndarray) -> np.ndarray:
        """3D tangent vectors of in-plane directions w (k, 2) at uv (k, 2), shape (k, 3) (not unit)."""
        uv = np.atleast_2d(np.asarray(uv, float))
        w = np.atleast_2d(np.asarray(w, float))
        _, fu, fv = self.height(uv)
        return np.c_[w, fu * w[:, 0] + fv * w[:, 1]]


class ElasticFreeState:
    """Free state ``x(u, v, n) = X(u, v) + (n + w(u, v)) N(u, v)`` of a doubly curved nominal.

    ``w = -scale * sin(pi u') sin(pi v')`` (u', v' the sheet's bounding box
    mapped to [0, 1]): a downward sag, zero on the box edges, largest in the
    middle. A normal displacement of a surface with curvatures ``k1, k2``
    stretches it by ``w k1`` and ``w k2`` (plus ``|grad w|^2 / 2``): the free
    state is elastic, not isometric. ``map`` returns the nominal normals (the
    direction every offset, noise included, was applied along).
    """

    flat = False

    def __init__(self, nominal: GraphEmbedding, lo: np.ndarray, hi: np.ndarray, scale: float) -> None:
        self.nominal = nominal
        self.lo = np.asarray(lo, float)
        self.hi = np.asarray(hi, float)
        self.scale = float(scale)

    def shape(self, uv: np.ndarray) -> np.ndarray:
        """The unit sag profile at uv (k, 2), in [0, 1], shape (k,)."""
        t = (np.asarray(uv, float) - self.lo) / (self.hi - self.lo)
        return np.sin(np.pi * np.clip(t[:, 0], 0, 1)) * np.sin(np.pi * np.clip(t[:, 1], 0, 1))

    def map(self, uv: np.ndarray, n: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
        uv = np.asarray(uv, float)
        off = -self.scale * self.shape(uv)
        if n is not None:
            off = off + np.asarray(n, float)
        return self.nominal.map(uv, off)

    def push(self, uv: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Tangents of the nominal (the sag's own slope is below 1e-2)."""
        return self.nominal.push(uv, w)


class SurfaceBender:
    """The :class:`~.bending.Bender` of a doubly curved design: nominal surface and elastic free state."""

    def __init__(self, design: Design, uv_extent: np.ndarray) -> None:
        self.design = design
        kind, radius = design.surface
        self.lo, self.hi = uv_extent.min(axis=0), uv_extent.max(axis=0)
        self.phi = 0.0
        self.nominal = GraphEmbedding(kind, radius, 0.5 * (self.lo + self.hi))

    def free(self, scale: float) -> ElasticFreeState:
        return ElasticFreeState(self.nominal, self.lo, self.hi, scale)

    def solve(self, uv: np.ndarray, n: np.ndarray, target: float) -> tuple[ElasticFreeState, float, float]:
        """Sag scale whose largest normal displacement over the points equals ``target`` (mm)."""
        peak = float(self.free(1.0).shape(uv).max())
        scale = target / peak
        return self.free(scale), scale, target


def cad_mesh_doubly(design: Design, sheet: Sheet, bender: SurfaceBender) -> tuple["Mesh", Boundary, dict]:
    """CAD mesh of a doubly curved design whose flat facets stay within CAD_CHORD_TOL_DOUBLY_MM of the surface.

    A flat triangle of circumradius ``rho`` on a surface of curvature ``k``
    misses it by up to ``k rho^2 / 2`` (at the circumcentre; quadratic
    interpolation error), so the spacing starts from ``rho = 0.8 h``
    (Triangle's 30-degree meshes) and shrinks until the measured largest gap
    (:func:`facet_gap`) is within the tolerance.
    """
    from ..mesh import Mesh
    from .meshing import _triangulate

    kappa = 1.0 / bender.nominal.radius
    h = np.sqrt(2.0 * CAD_CHORD_TOL_DOUBLY_MM / kappa) / 0.8
    for _ in range(20):
        uv, tri, b = _triangulate(sheet, h)
        gap = facet_gap(uv, tri, bender.nominal)
        if gap <= CAD_CHORD_TOL_DOUBLY_MM:
            break
        h *= 0.97
    v, _ = bender.nominal.map(uv)
    how = dict(cad_spacing_mm=h, cad_chord_tol_mm=CAD_CHORD_TOL_DOUBLY_MM, cad_max_chord_mm=gap)
    return Mesh(v, tri, f"{design.name}_cad"), b, how


def facet_gap(uv: np.ndarray, tri: np.ndarray, emb: GraphEmbedding) -> float:
    """Largest distance (mm) between a flat facet and the surface, measured along the
    surface normal on a barycentric grid of 21 points per facet (spacing 1/5)."""
    p, _ = emb.map(uv)
    worst = 0.0
    grid = [(i / 5, j / 5, 1 - (i + j) / 5) for i in range(6) for j in range(6 - i)]
    for bary in grid:
        w = np.asarray(bary)
        q_uv = np.einsum("k,tkj->tj", w, uv[tri])
        flat = np.einsum("k,tkj->tj", w, p[tri])
        surf, nrm = emb.map(q_uv)
        worst = max(worst, float(np.abs(np.einsum("ij,ij->i", flat - surf, nrm)).max()))
    return worst


def metric_factor(emb: GraphEmbedding, uv: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Length in 3D of the unit in-plane directions w (k, 2) at uv (k, 2), shape (k,)."""
    w = np.atleast_2d(np.asarray(w, float))
    w = w / np.linalg.norm(w, axis=1, keepdims=True)
    return np.linalg.norm(emb.push(uv, w), axis=1)


def exact_curved_truth(st: Any, defects: list, kda: np.ndarray) -> None:
    """Make the hole and contour amplitudes exact on a doubly curved nominal (in place).

    The designs give shifts and offsets in the flat sheet domain; on a graph
    surface a step ``w`` in the domain is ``|push(w)|`` long in 3D (up to
    0.7 % longer at the panels' edges here). Holes get the tangential part of
    the 3D centre shift, zones the median 3D length of their offset, contour
    vertices their own; directions are made unit.
    """
    from .contour import normal_out

    emb = st.bender.nominal
    for df in defects:
        p = df.params
        if df.kind == "hole":
            shift = np.asarray(p["manufactured_centre"]) - np.asarray(p["centre"])
            n = np.asarray(p["normal"])
            tang = float(np.linalg.norm(shift - (shift @ n) * n)) if p["shift_mm"] else 0.0
            df.amplitude_mm = p["shift_mm"] = tang
            p["direction"] = p["direction"] / np.linalg.norm(p["direction"])
            j = [h.zone for h in st.design.holes].index(df.zone)
            kda[st.loop == j + 1] = tang
        elif df.kind == "contour":
            seg = st.nominal_sheet.segs[p["edge"]]
            sk = np.linspace(p["s_start"], p["s_end"], len(p["polyline_uv"]))
            factor = float(np.median(metric_factor(emb, p["polyline_uv"], normal_out(seg, sk))))
            df.amplitude_mm = abs(p["offset_mm"]) * factor
            p["offset_mm"] = p["offset_mm"] * factor
            p["offset_directions"] = p["offset_directions"] / np.linalg.norm(p["offset_directions"], axis=1,
                                                                               keepdims=True)
            p["direction"] = p["direction"] / np.linalg.norm(p["direction"])
    on = np.flatnonzero(st.loop == 0)
    for k in np.unique(st.seg[on]):
        sel = on[st.seg[on] == k]
        seg = st.nominal_sheet.segs[int(k)]
        off = np.abs(st.man_sheet.offset(int(k), st.s[sel]))
        moved = off > 0
        if moved.any():
            f = metric_factor(emb, seg.point(st.s[sel][moved]), normal_out(seg, st.s[sel][moved]))
            kda[sel[moved]] = np.maximum(off[moved] * f, np.abs(st.man_sheet.dent_height(st.uv[sel[moved]])))
