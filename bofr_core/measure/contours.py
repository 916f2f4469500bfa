"""Contour profile
===============

Signed in-plane deviation of REG's outer boundary from the CAD outer contour,
per zone: automatic zones between corners and line/arc changes, plus user
zones (:class:`Zone`). Curved CAD contours are measured against circular arcs
rather than the mesh's chords. See docs/measure.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional, Sequence, Union

import numpy as np

from ..errors import InputError
from ..geometry import nearest_segment, unit
from ..mesh import Mesh
from ._base import DEFAULT_TOLERANCE_MM, BoundaryModel, outer_loop

STRAIGHT_ANGLE_DEG = 2.0
"""Contour vertices turning less than this (degrees) lie on straight edges."""
DEFAULT_CORNER_ANGLE_DEG = 30.0
"""Turning angle above which a CAD contour vertex is a corner (zone break), degrees."""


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
    shape, center, radius, axis, source
        Set on the *nominal* edge zones given to :func:`measure_contour`
        (``nominal_zones``, e.g. one per B-rep edge): ``"line"``, ``"arc"`` or
        ``"curve"``; an arc's exact centre (3,), radius (mm) and unit plane
        normal (3,); where the zone came from (``"brep"``).
    """

    name: str
    vertex_ids: Optional[Sequence[int]] = None
    arc_interval: Optional[tuple[float, float]] = None
    polyline: Optional[np.ndarray] = None
    width: float = 1.0
    shape: str = ""
    center: Optional[np.ndarray] = None
    radius: Optional[float] = None
    axis: Optional[np.ndarray] = None
    source: str = ""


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
        ``"line"`` or ``"arc"`` for automatic zones (see :func:`contour_breaks`;
        ``"curve"`` too for nominal edge zones), ``""`` for user zones.
    source : str
        Where the nominal contour came from: ``"mesh"`` (the CAD mesh's
        corners and arcs) or that of the nominal zones (``"brep"``).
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
    source: str = "mesh"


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


def _turning_angles(points: np.ndarray) -> np.ndarray:
    """Turning angle at each vertex of a closed polyline (s, 3), degrees, shape (s,)."""
    p = np.asarray(points, dtype=np.float64)
    t_out = unit(np.roll(p, -1, axis=0) - p)
    t_in = np.roll(t_out, 1, axis=0)
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", t_in, t_out), -1.0, 1.0)))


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
    return np.nonzero(_turning_angles(points) > angle_deg)[0].astype(np.int64)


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
    turn = _turning_angles(points)
    bends = turn > straight_angle
    curved = bends & np.roll(bends, -1)
    change = curved != np.roll(curved, 1)
    corner = turn > corner_angle
    return np.nonzero(change | corner)[0].astype(np.int64), curved


def _segment_curvature(a: np.ndarray, seg_m: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Signed curvature of each closed-contour segment (1/mm, + = convex), 0 if straight.

    Menger curvature of the ends, in-plane share only, the smaller of two that
    bend the same way, 0 at corners: conservative (docs/measure.md, "Arcs").
    """
    prev, nxt = np.roll(a, 1, axis=0), np.roll(a, -1, axis=0)
    e1, e2 = a - prev, nxt - a
    l1, l2 = np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1)
    l3 = np.linalg.norm(nxt - prev, axis=1)
    area2 = np.linalg.norm(np.cross(e1, e2), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        kv = np.where(l1 * l2 * l3 > 0, 2.0 * area2 / (l1 * l2 * l3), 0.0)
    m_v = unit(np.roll(seg_m, 1, axis=0) + seg_m)  # segment i-1 ends at vertex i
    dt = unit(e2) - unit(e1)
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
                scan_ids: np.ndarray, cc: "_CadContour", tolerance: float, shape: str = "",
                source: str = "mesh") -> ZoneResult:
    """Statistics of the points assigned to the zone's CAD segments ``segs``."""
    inz = np.isin(point_seg, segs)
    d = dev[inz]
    if d.size:
        mean, med, lo, hi = float(d.mean()), float(np.median(d)), float(d.min()), float(d.max())
        ok = bool(np.all(np.abs(d) <= 0.5 * tolerance))
    else:
        mean = med = lo = hi = float("nan")
        ok = False
    return ZoneResult(name, kind, int(d.size), mean, med, lo, hi, ok, scan_ids[inz], segs,
                      float(cc.seg_len[segs].sum()), cc.a[segs[0]].copy(), cc.b[segs[-1]].copy(), shape, source)


@dataclass
class _CadContour:
    """The CAD outer contour as segments ``a[i] -> b[i]`` with their local frames.

    ``seg_n`` is the normal of the CAD face on each segment (the local tangent
    plane), ``seg_m`` its outward in-plane normal.
    """

    loop: np.ndarray  # (s,) CAD vertices, starting at the lexicographically smallest
    nxt: np.ndarray  # (s,) loop shifted by one
    a: np.ndarray  # (s, 3)
    b: np.ndarray  # (s, 3)
    seg_n: np.ndarray  # (s, 3)
    seg_m: np.ndarray  # (s, 3)
    seg_len: np.ndarray  # (s,)

    @classmethod
    def of(cls, cad: Mesh, loop: np.ndarray, bm: BoundaryModel) -> "_CadContour":
        cv = cad.vertices
        lex = np.lexsort((cv[loop, 2], cv[loop, 1], cv[loop, 0]))[0]
        loop = np.roll(loop, -int(lex))
        nxt = np.roll(loop, -1)
        a, b = cv[loop], cv[nxt]
        fk = np.array([bm.edge_lookup.get((int(min(i, j)), int(max(i, j))), (-1, -1)) for i, j in zip(loop, nxt)])
        if np.any(fk[:, 0] < 0):  # cannot happen for a loop of boundary edges
            raise InputError(f"CAD mesh {cad.name!r}: outer contour is not made of boundary edges")
        return cls(loop, nxt, a, b, bm.face_normals[fk[:, 0]], bm.edge_out[fk[:, 0], fk[:, 1]],
                   np.linalg.norm(b - a, axis=1))

    def deviation(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Segment, closest point (q, 3) and signed in-plane deviation of points ``p`` (q, 3)."""
        a, b, seg_m, s_count = self.a, self.b, self.seg_m, len(self.loop)
        seg, t = nearest_segment(p, a, b)
        q = a[seg] + (b[seg] - a[seg]) * t[:, None]
        w = p - q
        nn = self.seg_n[seg]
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
        return seg, q, dev

    def arc_deviation(self, p: np.ndarray, seg: np.ndarray, dev: np.ndarray, corners: np.ndarray) -> None:
        """Replace ``dev`` in place by the distance to the circular arc through the
        ends of each curved segment (the CAD mesh's chords cut inside convex arcs)."""
        a, b = self.a, self.b
        kappa = _segment_curvature(a, self.seg_m, corners)
        curved = kappa[seg] != 0.0
        if not np.any(curved):
            return
        j = seg[curved]
        nj, mj = self.seg_n[j], self.seg_m[j]
        wj = p[curved] - a[j]
        p_in = a[j] + wj - np.einsum("ij,ij->i", wj, nj)[:, None] * nj
        k = kappa[j]
        rho = 1.0 / np.abs(k)
        half = 0.5 * self.seg_len[j]
        centre = 0.5 * (a[j] + b[j]) - np.sign(k)[:, None] * mj * np.sqrt(rho**2 - half**2)[:, None]
        r_p = np.linalg.norm(p_in - centre, axis=1)
        dev[curved] = np.sign(k) * (r_p - rho)

    def auto_zones(self, corner_angle: float) -> list[tuple[str, np.ndarray, str]]:
        """Automatic zones: name, segments (in contour order) and ``"line"``/``"arc"``."""
        s_count = len(self.loop)
        breaks, seg_curved = contour_breaks(self.a, corner_angle)
        if len(breaks) <= 1:
            start = int(breaks[0]) if len(breaks) else 0
            groups = [("contour" if len(breaks) == 0 else "E1", np.roll(np.arange(s_count), -start))]
        else:
            groups = []
            for zi in range(len(breaks)):
                c0, c1 = int(breaks[zi]), int(breaks[(zi + 1) % len(breaks)])
                segs = np.arange(c0, c1) if c1 > c0 else np.r_[np.arange(c0, s_count), np.arange(0, c1)]
                groups.append((f"E{zi + 1}", segs))
        return [(name, segs.astype(np.int64), "arc" if seg_curved[int(segs[0])] else "line")
                for name, segs in groups]

    def nominal_zones(self, zones: Sequence[Zone]) -> list[tuple[str, np.ndarray, Zone]]:
        """Nominal edge zones in contour order, named ``E1``, ``E2``... like the
        automatic ones; each CAD contour segment must be in exactly one."""
        found = sorted(((self.zone_segments(z), z) for z in zones), key=lambda t: int(t[0][0]))
        count = np.bincount(np.concatenate([segs for segs, _ in found]), minlength=len(self.loop))
        if np.any(count != 1):
            bad = np.nonzero(count != 1)[0]
            raise InputError(f"the nominal contour zones do not cover the CAD outer contour once each "
                             f"({len(bad)} segments covered {sorted(set(count[bad].tolist()))} times); "
                             "the features do not belong to this CAD mesh")
        return [(f"E{i + 1}", segs, z) for i, (segs, z) in enumerate(found)]

    def exact_arc_deviation(self, p: np.ndarray, seg: np.ndarray, dev: np.ndarray,
                            arcs: Sequence[tuple[np.ndarray, Zone]]) -> None:
        """Replace ``dev`` in place, for points on the segments of nominal arcs,
        by their in-plane distance to that exact circle (+ outward)."""
        for segs, z in arcs:
            on = np.isin(seg, segs)
            if not np.any(on):
                continue
            c = np.asarray(z.center, dtype=np.float64)
            ax = unit(np.asarray(z.axis, dtype=np.float64)[None])[0]
            q = p[on] - c
            r_p = np.linalg.norm(q - np.outer(q @ ax, ax), axis=1)
            mid = 0.5 * (self.a[segs[0]] + self.b[segs[0]])
            convex = float((mid - c) @ self.seg_m[segs[0]]) > 0  # the centre is on the material side
            dev[on] = (r_p - float(z.radius)) if convex else (float(z.radius) - r_p)

    def zone_segments(self, z: Zone) -> np.ndarray:
        """Segments of a user zone, in contour order (wrapping past the start)."""
        s_count = len(self.loop)
        given = [x is not None for x in (z.vertex_ids, z.arc_interval, z.polyline)]
        if sum(given) != 1:
            raise InputError(f"contour zone {z.name!r}: give exactly one of vertex_ids, arc_interval, polyline")
        if z.vertex_ids is not None:
            ids = {int(i) for i in z.vertex_ids}
            segs = np.array([i for i in range(s_count) if int(self.loop[i]) in ids and int(self.nxt[i]) in ids],
                            dtype=np.int64)
            on_contour = {int(v) for v in self.loop}
            missing = [i for i in ids if i not in on_contour]
            if missing and not segs.size:
                raise InputError(f"contour zone {z.name!r}: vertices {missing[:5]} are not on the CAD outer contour")
        elif z.arc_interval is not None:
            arc = np.r_[0.0, np.cumsum(self.seg_len)]
            mid_s = 0.5 * (arc[:-1] + arc[1:])
            s0, s1 = float(z.arc_interval[0]), float(z.arc_interval[1])
            inside = (mid_s >= s0) & (mid_s <= s1) if s0 <= s1 else (mid_s >= s0) | (mid_s <= s1)
            segs = np.nonzero(inside)[0].astype(np.int64)
        else:
            pl = np.asarray(z.polyline, dtype=np.float64)
            if pl.ndim != 2 or pl.shape[1] not in (2, 3) or len(pl) < 1:
                raise InputError(f"contour zone {z.name!r}: polyline must be (k, 3) points")
            if pl.shape[1] == 2:
                pl = np.c_[pl, np.zeros(len(pl))]
            mid_p = 0.5 * (self.a + self.b)
            pa, pb = (pl[:-1], pl[1:]) if len(pl) > 1 else (pl, pl)
            js, ts = nearest_segment(mid_p, pa, pb)
            dd = np.linalg.norm(mid_p - (pa[js] + (pb[js] - pa[js]) * ts[:, None]), axis=1)
            segs = np.nonzero(dd <= z.width)[0].astype(np.int64)
        if segs.size == 0:
            raise InputError(f"contour zone {z.name!r} covers no segment of the CAD outer contour")
        # Keep contour order when the zone wraps past the start.
        if segs[0] == 0 and segs[-1] == s_count - 1 and segs.size < s_count:
            gap = np.nonzero(np.diff(segs) > 1)[0]
            if gap.size:
                segs = np.r_[segs[gap[0] + 1 :], segs[: gap[0] + 1]]
        return segs


def measure_contour(
    registered: Mesh,
    cad: Mesh,
    *,
    tolerance: float = DEFAULT_TOLERANCE_MM,
    zones: Optional[Iterable[ZoneSpec]] = None,
    corner_angle: float = DEFAULT_CORNER_ANGLE_DEG,
    arc_correction: bool = True,
    nominal_zones: Optional[Sequence[ZoneSpec]] = None,
    _boundary: Optional[BoundaryModel] = None,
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
    nominal_zones : sequence of Zone, optional
        The contour's nominal edges (e.g. one per B-rep edge, with ``shape``
        and, for arcs, the exact circle): they replace the automatic zones, and
        the arcs are measured against their exact circles instead of circles
        estimated from the mesh.

    Returns
    -------
    ContourProfile or None
        None when either mesh has no boundary.

    Notes
    -----
    The deviation of a REG contour vertex is the in-plane part, along the
    outward normal, of its offset from the closest CAD contour point; at a
    contour vertex it goes to the better-aligned adjacent segment. Curved
    segments are measured against a circular arc (docs/measure.md, "Contour
    profile").
    """
    c_loop = outer_loop(cad)
    r_loop = outer_loop(registered)
    if c_loop is None or r_loop is None:
        return None
    cc = _CadContour.of(cad, c_loop, _boundary if _boundary is not None else BoundaryModel(cad))
    p = registered.vertices[r_loop]
    seg, q, dev = cc.deviation(p)
    corners = contour_corners(cc.a, corner_angle)
    if nominal_zones is not None:
        edges = cc.nominal_zones([_coerce_zone(z) for z in nominal_zones])
        source = (edges[0][2].source or "nominal") if edges else "mesh"
        if arc_correction:
            cc.exact_arc_deviation(p, seg, dev, [(segs, z) for _, segs, z in edges
                                                 if z.shape == "arc" and z.center is not None])
        results = [_zone_stats(name, "auto", segs, seg, dev, r_loop, cc, tolerance, z.shape, z.source or "nominal")
                   for name, segs, z in edges]
    else:
        source = "mesh"
        if arc_correction:
            cc.arc_deviation(p, seg, dev, corners)
        results = [_zone_stats(name, "auto", segs, seg, dev, r_loop, cc, tolerance, shape)
                   for name, segs, shape in cc.auto_zones(corner_angle)]
    for zs in zones or ():
        z = _coerce_zone(zs)
        results.append(_zone_stats(z.name, "user", cc.zone_segments(z), seg, dev, r_loop, cc, tolerance,
                                   source=source))
    return ContourProfile(cc.loop, corners, r_loop, dev, q, seg, results)
