"""Nominal features of a B-rep
===========================

:class:`BrepFeatures`: the holes (centre, radius, axis from the exact edges)
and the outer contour's edges (lines, arcs with their circles, other curves)
of the inspected face set, tied to its tessellation's vertex ids, and their
forms for the measurement (:mod:`bofr_core.measure`).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Optional, Sequence

import numpy as np

from ..geometry import unit
from ..mesh import Mesh
from .kernel import curve_samples, groups, max_curvature, normal_at

if TYPE_CHECKING:
    from ..measure.contours import Zone
    from ..measure.holes import NominalHole


@dataclass(frozen=True)
class BrepHole:
    """A nominal hole from the B-rep.

    Attributes
    ----------
    center, radius, axis
        Centre (3,) and radius, mm; unit axis (3,), oriented like the
        tessellation's normals.
    kind : str
        ``"circle"`` (every edge of the loop is an arc of one circle: exact) or
        ``"fitted"`` (a circle fitted, in the surface's tangent plane, to points
        sampled on the exact edges, e.g. a hole drilled through a curved skin).
    fit_rms : float
        RMS radial residual of that fit, mm (0 to round-off for ``"circle"``).
    curves : tuple of int
        The B-rep edges (gmsh curve tags) of the hole's loop.
    vertex_ids : ndarray of int64
        The hole's boundary loop on the tessellation, ordered.
    """

    center: np.ndarray
    radius: float
    axis: np.ndarray
    kind: str
    fit_rms: float
    curves: tuple[int, ...]
    vertex_ids: np.ndarray


@dataclass(frozen=True)
class BrepEdge:
    """One B-rep edge of the outer contour (one contour zone).

    Attributes
    ----------
    curve : int
        gmsh curve tag.
    shape : str
        ``"line"``, ``"arc"`` (planar, constant curvature) or ``"curve"``.
    length : float
        Exact length, mm.
    start, end : ndarray, shape (3,)
        End points, mm.
    vertex_ids : ndarray of int64
        Tessellation vertices on the edge, its end points included.
    center, axis : ndarray, shape (3,), or None
        Centre and unit plane normal of an arc.
    radius : float or None
        Radius of an arc, mm.
    """

    curve: int
    shape: str
    length: float
    start: np.ndarray
    end: np.ndarray
    vertex_ids: np.ndarray
    center: Optional[np.ndarray] = None
    radius: Optional[float] = None
    axis: Optional[np.ndarray] = None


@dataclass(frozen=True)
class BrepFeatures:
    """Nominal features of a B-rep part: its holes and its outer contour edges."""

    holes: tuple[BrepHole, ...]
    edges: tuple[BrepEdge, ...]
    source: str = "brep"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (kept in ``result.json`` so a reopened session measures the same)."""
        from ..files import jsonable

        return jsonable({"source": self.source, "holes": [asdict(h) for h in self.holes],
                         "edges": [asdict(e) for e in self.edges]})

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "BrepFeatures":
        """Inverse of :meth:`to_dict`."""
        def arr(x: Any, dtype: Any = np.float64) -> Optional[np.ndarray]:
            return None if x is None else np.asarray(x, dtype=dtype)

        holes = tuple(BrepHole(arr(h["center"]), float(h["radius"]), arr(h["axis"]), str(h["kind"]),
                               float(h["fit_rms"] or 0.0), tuple(int(c) for c in h["curves"]),
                               arr(h["vertex_ids"], np.int64)) for h in d.get("holes", []))
        edges = tuple(BrepEdge(int(e["curve"]), str(e["shape"]), float(e["length"]), arr(e["start"]), arr(e["end"]),
                               arr(e["vertex_ids"], np.int64), arr(e.get("center")),
                               None if e.get("radius") is None else float(e["radius"]), arr(e.get("axis")))
                      for e in d.get("edges", []))
        return cls(holes, edges, str(d.get("source", "brep")))

    def nominal_holes(self) -> list[NominalHole]:
        """The holes as :class:`~bofr_core.measure.holes.NominalHole` (for ``measure_holes(nominal=...)``)."""
        from ..measure.holes import NominalHole

        return [NominalHole(h.center, h.radius, h.axis, loop=h.vertex_ids, source=self.source) for h in self.holes]

    def nominal_zones(self) -> list[Zone]:
        """One :class:`~bofr_core.measure.contours.Zone` per contour edge (named by the measurement)."""
        from ..measure.contours import Zone

        return [Zone(f"edge {e.curve}", vertex_ids=e.vertex_ids.tolist(), shape=e.shape, center=e.center,
                     radius=e.radius, axis=e.axis, source=self.source) for e in self.edges]


def nominal_specs(features: Optional[dict[str, Any]]) -> tuple[Optional[list], Optional[list]]:
    """``(nominal_holes, nominal_zones)`` for the measurement from a features
    dict (:meth:`BrepFeatures.to_dict`), ``(None, None)`` for a mesh CAD."""
    if not features:
        return None, None
    f = BrepFeatures.from_dict(features)
    return f.nominal_holes(), (f.nominal_zones() or None)


def _loops(gmsh: Any, curves: Sequence[int]) -> list[list[int]]:
    """Boundary curves chained into closed loops through their end points."""
    by_point: dict[int, list[int]] = {}
    for c in curves:
        for v in sorted({int(v) for v in gmsh.model.getAdjacencies(1, c)[1]}):
            by_point.setdefault(v, []).append(c)
    return groups(curves, [(cs[0], c) for cs in by_point.values() for c in cs[1:]])


def _chain(gmsh: Any, loop: list[int]) -> list[int]:
    """The curves of a loop in the order they join, from the smallest tag."""
    ends = {c: [int(v) for v in gmsh.model.getAdjacencies(1, c)[1]] for c in loop}
    order, left = [loop[0]], set(loop[1:])
    tail = ends[loop[0]][-1] if ends[loop[0]] else None
    while left:
        nxt = next((c for c in sorted(left) if tail in ends[c]), None)
        if nxt is None:
            order += sorted(left)
            break
        order.append(nxt)
        left.discard(nxt)
        e = ends[nxt]
        tail = e[0] if len(e) > 1 and e[-1] == tail else e[-1]
    return order


def _fit_in_plane(pts: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Circle fitted to ``pts`` (k, 3) in the plane normal to ``n`` through their centroid."""
    from ..measure.holes import fit_circle_2d

    o = pts.mean(axis=0)
    u = unit(np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])[None])[0]
    v = np.cross(n, u)
    d = pts - o
    c2, r, rms = fit_circle_2d(np.c_[d @ u, d @ v])
    return o + c2[0] * u + c2[1] * v, r, rms


def _curve_shape(gmsh: Any, c: int, length: float) -> tuple[str, Optional[np.ndarray], Optional[float],
                                                           Optional[np.ndarray]]:
    """``(shape, centre, radius, axis)`` of a curve from exact samples."""
    if max_curvature(gmsh, 1, c) * max(length, 1e-12) < 1e-9:
        return "line", None, None, None
    pts = curve_samples(gmsh, c, 129)
    from ..geometry import plane_frame

    _, _, _, n = plane_frame(pts)
    flat = float(np.abs((pts - pts.mean(axis=0)) @ n).max())
    centre, r, rms = _fit_in_plane(pts, n)
    if flat <= 1e-7 * max(r, 1.0) and rms <= 1e-7 * max(r, 1.0):
        return "arc", centre, float(r), n
    return "curve", None, None, None


def extract(gmsh: Any, mesh: Mesh, tags: np.ndarray, faces: Sequence[int]) -> tuple[BrepFeatures, list[str]]:
    """Holes and outer contour edges of the face set, tied to the mesh's vertex indices."""
    warnings: list[str] = []
    index = {int(t): i for i, t in enumerate(tags.tolist())}
    bcurves = sorted({t for _, t in gmsh.model.getBoundary([(2, f) for f in faces], combined=True, oriented=False)})
    length = {c: float(gmsh.model.occ.getMass(1, c)) for c in bcurves}
    bcurves = [c for c in bcurves if length[c] > 1e-9]  # degenerate edges (poles) bound nothing
    on_curve: dict[int, np.ndarray] = {}
    for c in bcurves:
        n, _, _ = gmsh.model.mesh.getNodes(1, c, includeBoundary=True)
        on_curve[c] = np.array(sorted({index[int(t)] for t in n if int(t) in index}), dtype=np.int64)
    loops = _loops(gmsh, bcurves)
    if not loops:
        return BrepFeatures((), ()), warnings
    per = [sum(length[c] for c in lp) for lp in loops]
    outer = int(np.argmax(per))
    vn = mesh.vertex_normals()
    mesh_loops = mesh.boundary_loops

    def mesh_loop(ids: np.ndarray) -> np.ndarray:
        s = set(ids.tolist())
        best = max(mesh_loops, key=lambda lp: len(s.intersection(lp.tolist())), default=np.zeros(0, np.int64))
        return np.asarray(best, dtype=np.int64)

    edges = []
    for c in _chain(gmsh, loops[outer]):
        shape, centre, r, ax = _curve_shape(gmsh, c, length[c])
        if ax is not None:
            ax = ax if float(vn[on_curve[c]].sum(axis=0) @ ax) >= 0 else -ax
        ends = curve_samples(gmsh, c, 2)
        edges.append(BrepEdge(c, shape, length[c], ends[0], ends[-1], on_curve[c], centre, r, ax))
    holes = []
    for i, lp in enumerate(loops):
        if i == outer:
            continue
        shapes = [_curve_shape(gmsh, c, length[c]) for c in lp]
        ids = np.unique(np.concatenate([on_curve[c] for c in lp]))
        ref = vn[ids].sum(axis=0)
        arcs = [s for s in shapes if s[0] == "arc"]
        step = per[i] / 720.0
        pts = np.vstack([curve_samples(gmsh, c, max(16, int(math.ceil(length[c] / step)))) for c in lp])
        if len(arcs) == len(lp) and all(np.linalg.norm(a[1] - arcs[0][1]) < 1e-6 and abs(a[2] - arcs[0][2]) < 1e-6
                                        for a in arcs):
            centre, r, ax, kind = arcs[0][1], float(arcs[0][2]), arcs[0][3], "circle"
            rms = float(np.sqrt(np.mean((np.linalg.norm(pts - centre, axis=1) - r) ** 2)))
        else:  # e.g. drilled through a curved skin: fit in the surface's tangent plane at the hole
            f = next(int(g) for g in gmsh.model.getAdjacencies(1, lp[0])[0] if int(g) in set(faces))
            cp = np.asarray(gmsh.model.getClosestPoint(2, f, pts.mean(axis=0).tolist())[0])
            ax = normal_at(gmsh, f, cp[None])[0]
            centre, r, rms = _fit_in_plane(pts, ax)
            kind = "fitted"
            if rms > 0.01 * r:
                warnings.append(f"inner loop of edges {lp} is not circular (RMS {rms:.3f} mm from its best circle, "
                                f"radius {r:.3f} mm); measured as a hole at its best-fit centre")
        ax = ax if float(ref @ ax) >= 0 else -ax
        holes.append(BrepHole(np.asarray(centre, float), float(r), np.asarray(ax, float), kind, float(rms),
                              tuple(lp), mesh_loop(ids)))
    return BrepFeatures(tuple(holes), tuple(edges)), warnings
