"""Contour profile
===============

Signed in-plane deviation of REG's outer boundary from the CAD outer contour,
per zone: automatic zones between corners and line/arc changes, plus user
zones (:class:`Zone`, :mod:`.zones`). Curved CAD contours are measured against
the circular arcs the mesh's chords sample (:mod:`bofr_core.contour_arcs`,
the thin-sheet registrar's rule). Samples on the rim of an occlusion or an
exclusion (:mod:`.coverage`) are not measured. See docs/measure.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional, Sequence

import numpy as np

from ..contour_arcs import CORNER_ANGLE_DEG, arc_distance, edge_curvature
from ..errors import InputError
from ..geometry import nearest_segment, unit
from ..mesh import Mesh
from ._base import DEFAULT_TOLERANCE_MM, BoundaryModel, outer_loop
from .coverage import ScanEdges, scan_edges
from .zones import Zone, ZoneResult, ZoneSpec, measured_length, measured_lengths, zone_stats
from .zones import coerce_zone as _coerce_zone

__all__ = ["STRAIGHT_ANGLE_DEG", "DEFAULT_CORNER_ANGLE_DEG", "Zone", "ZoneResult", "ZoneSpec", "ContourProfile",
           "contour_corners", "contour_breaks", "measure_contour"]

STRAIGHT_ANGLE_DEG = 2.0
"""Contour vertices turning less than this (degrees) lie on straight edges."""
DEFAULT_CORNER_ANGLE_DEG = CORNER_ANGLE_DEG
"""Turning angle above which a CAD contour vertex is a corner (zone break, no arc through it), degrees."""
SPAN_EPS_MM = 1e-9
"""Slack at the ends of a user zone's arc-length span (round-off of the arc lengths), mm."""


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
    measured : ndarray of bool, shape (q,), optional
        Points on the part's own edge (False: on an occlusion's or exclusion's
        rim, left out of the zones); None: all.
    """

    cad_contour: np.ndarray
    corners: np.ndarray
    scan_vertices: np.ndarray
    deviation: np.ndarray
    closest: np.ndarray
    segment: np.ndarray
    zones: list[ZoneResult]
    measured: Optional[np.ndarray] = None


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
    arc: np.ndarray  # (s + 1,) arc length of the vertices from the start (arc[-1]: the perimeter)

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
        seg_len = np.linalg.norm(b - a, axis=1)
        return cls(loop, nxt, a, b, bm.face_normals[fk[:, 0]], bm.edge_out[fk[:, 0], fk[:, 1]], seg_len,
                   np.r_[0.0, np.cumsum(seg_len)])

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

    def arc_deviation(self, p: np.ndarray, seg: np.ndarray, dev: np.ndarray, corner_angle: float) -> None:
        """Replace ``dev`` in place by the distance to the circular arc each curved segment
        is a chord of (:func:`~bofr_core.contour_arcs.edge_curvature`; the CAD mesh's chords
        cut inside convex arcs)."""
        a, b = self.a, self.b
        kappa = edge_curvature(a, b, self.seg_m, np.c_[self.loop, self.nxt], corner_angle)
        curved = kappa[seg] != 0.0
        if not np.any(curved):
            return
        j = seg[curved]
        t = unit(b[j] - a[j])
        dev[curved] = arc_distance(p[curved], 0.5 * (a[j] + b[j]), t, self.seg_m[j], 0.5 * self.seg_len[j],
                                   kappa[j])[0]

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
        return self.zone_extent(z)[0]

    def zone_extent(self, z: Zone) -> tuple[np.ndarray, Optional[tuple[float, float]]]:
        """Segments of a user zone in contour order, and its arc-length span.

        The span ``(lo, hi)``, ``0 <= lo < hi <= lo + perimeter`` (``hi`` past
        the perimeter: it wraps past the start), is the stretch an arc
        interval or a polyline names, tessellation-free: its samples are those
        whose closest contour point is in it, and its segments those it
        overlaps. None for vertex ids (whole segments) and for a polyline of
        one point or along pieces of contour that do not join.
        """
        s_count = len(self.loop)
        given = [x is not None for x in (z.vertex_ids, z.arc_interval, z.polyline)]
        if sum(given) != 1:
            raise InputError(f"contour zone {z.name!r}: give exactly one of vertex_ids, arc_interval, polyline")
        pl = None
        if z.vertex_ids is not None:
            ids = {int(i) for i in z.vertex_ids}
            segs = np.array([i for i in range(s_count) if int(self.loop[i]) in ids and int(self.nxt[i]) in ids],
                            dtype=np.int64)
            on_contour = {int(v) for v in self.loop}
            missing = [i for i in ids if i not in on_contour]
            if missing and not segs.size:
                raise InputError(f"contour zone {z.name!r}: vertices {missing[:5]} are not on the CAD outer contour")
        elif z.arc_interval is not None:
            per = float(self.arc[-1])
            s0, s1 = (min(max(float(x), 0.0), per) for x in z.arc_interval)
            lo, hi = (s0, s1) if s0 <= s1 else (s0, s1 + per)
            if hi - lo > 0.0:
                lo, hi = (lo - per, hi - per) if lo >= per else (lo, hi)
                return self.span_segments(lo, hi), (lo, hi)
            segs = np.zeros(0, dtype=np.int64)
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
        span = None if pl is None else self.polyline_span(pl, segs)
        return (segs, None) if span is None else (self.span_segments(*span), span)

    def polyline_span(self, pl: np.ndarray, segs: np.ndarray) -> Optional[tuple[float, float]]:
        """Arc-length span from the contour point nearest a polyline's (k, 3) first point to that
        nearest its last, on its segments ``segs`` (contour order) and one more at each end; None
        for one point, for segments that do not join or that go round the whole contour."""
        s_count, per = len(self.loop), float(self.arc[-1])
        if len(pl) < 2 or segs.size >= s_count - 1 or np.any(np.diff(segs) % s_count != 1):
            return None
        ext = np.r_[(segs[0] - 1) % s_count, segs, (segs[-1] + 1) % s_count]
        j, t = nearest_segment(pl[[0, -1]], self.a[ext], self.b[ext])
        r0 = float(self.arc[ext[0]])
        u = np.sort((self.arc[ext[j]] + t * self.seg_len[ext[j]] - r0) % per)
        if u[1] - u[0] <= SPAN_EPS_MM:
            return None
        lo = (r0 + u[0]) % per
        return lo, lo + (u[1] - u[0])

    def span_segments(self, lo: float, hi: float) -> np.ndarray:
        """Segments (contour order, from the one holding ``lo``) overlapping the arc-length span ``lo``..``hi``."""
        per, s_count = float(self.arc[-1]), len(self.loop)
        starts = np.r_[self.arc[:-1], self.arc[:-1] + per]
        ends = np.r_[self.arc[1:], self.arc[1:] + per]
        over = np.flatnonzero(np.minimum(ends, hi) - np.maximum(starts, lo) > SPAN_EPS_MM)
        return np.array(list(dict.fromkeys((over % s_count).tolist())), dtype=np.int64)

    def in_span(self, pos: np.ndarray, lo: float, hi: float) -> np.ndarray:
        """Whether arc lengths ``pos`` (q,) along the contour are in the span ``lo``..``hi``."""
        per = float(self.arc[-1])
        lo, hi = lo - SPAN_EPS_MM, hi + SPAN_EPS_MM
        return ((pos >= lo) & (pos <= hi)) | ((pos + per >= lo) & (pos + per <= hi))

    def point_at(self, s: float) -> np.ndarray:
        """The CAD contour point (3,) at arc length ``s`` from the start (taken modulo the perimeter)."""
        per = float(self.arc[-1])
        s = s - per if s > per else s
        j = int(np.clip(np.searchsorted(self.arc, s, side="right") - 1, 0, len(self.loop) - 1))
        f = (s - self.arc[j]) / self.seg_len[j] if self.seg_len[j] > 0 else 0.0
        return self.a[j] + (self.b[j] - self.a[j]) * min(max(f, 0.0), 1.0)


def measure_contour(
    registered: Mesh,
    cad: Mesh,
    *,
    tolerance: float = DEFAULT_TOLERANCE_MM,
    zones: Optional[Iterable[ZoneSpec]] = None,
    corner_angle: float = DEFAULT_CORNER_ANGLE_DEG,
    arc_correction: bool = True,
    nominal_zones: Optional[Sequence[ZoneSpec]] = None,
    aligned_vertices: Optional[np.ndarray] = None,
    _boundary: Optional[BoundaryModel] = None,
    _edges: Optional[ScanEdges] = None,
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
    aligned_vertices : ndarray, shape (n, 3), optional
        REG's scan as rigidly aligned, before registration: a boundary edge
        that runs along the CAD's edge there or in REG is the part's own, not
        a cut (``also`` of :func:`~bofr_core.measure.coverage.scan_edges`; a
        registration that pulls the edge millimetres off the CAD's, like a
        poor CPD member, would otherwise leave its zones "not measured").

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
    profile"). Vertices on a cut of REG's boundary (an occlusion's or an
    exclusion's rim, :func:`~bofr_core.measure.coverage.scan_edges`) are not
    measured; each measured vertex speaks for the contour within its longer
    REG edge of its closest point, and a zone seen along too little of its
    length is ``"not measured"``.
    """
    c_loop = outer_loop(cad)
    r_loop = outer_loop(registered)
    if c_loop is None or r_loop is None:
        return None
    cc = _CadContour.of(cad, c_loop, _boundary if _boundary is not None else BoundaryModel(cad))
    p = registered.vertices[r_loop]
    seg, q, dev = cc.deviation(p)
    corners = contour_corners(cc.a, corner_angle)
    ed = _edges if _edges is not None else scan_edges(registered, cad, also=aligned_vertices)
    measured = ~ed.vertex_cut[r_loop]
    arc, per = cc.arc, float(cc.arc[-1])
    pos = arc[seg] + np.minimum(np.linalg.norm(q - cc.a[seg], axis=1), cc.seg_len[seg])
    step = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    reach = np.maximum(step, np.roll(step, 1))
    seg_measured = measured_lengths(arc, pos[measured], reach[measured])

    def stats(name: str, kind: str, segs: np.ndarray, shape: str = "", src: str = "mesh") -> ZoneResult:
        """A zone of whole CAD segments."""
        length = float(cc.seg_len[segs].sum())
        return zone_stats(name, kind, segs, np.isin(seg, segs) & measured, dev, r_loop, length,
                          float(seg_measured[segs].sum()), (cc.a[segs[0]], cc.b[segs[-1]]), tolerance, shape, src)

    def span_stats(name: str, segs: np.ndarray, lo: float, hi: float, src: str) -> ZoneResult:
        """A user zone of the arc-length span ``lo``..``hi``: its samples and length are the span's,
        not its segments', so it names the same stretch of contour on any tessellation."""
        seen = measured_length(per, pos[measured], reach[measured], lo, hi)
        return zone_stats(name, "user", segs, cc.in_span(pos, lo, hi) & measured, dev, r_loop, hi - lo, seen,
                          (cc.point_at(lo), cc.point_at(hi)), tolerance, "", src)

    if nominal_zones is not None:
        edges = cc.nominal_zones([_coerce_zone(z) for z in nominal_zones])
        source = (edges[0][2].source or "nominal") if edges else "mesh"
        if arc_correction:
            cc.exact_arc_deviation(p, seg, dev, [(segs, z) for _, segs, z in edges
                                                 if z.shape == "arc" and z.center is not None])
        results = [stats(name, "auto", segs, z.shape, z.source or "nominal") for name, segs, z in edges]
    else:
        source = "mesh"
        if arc_correction:
            cc.arc_deviation(p, seg, dev, corner_angle)
        results = [stats(name, "auto", segs, shape) for name, segs, shape in cc.auto_zones(corner_angle)]
    for zs in zones or ():
        z = _coerce_zone(zs)
        segs, span = cc.zone_extent(z)
        results.append(stats(z.name, "user", segs, src=source) if span is None
                       else span_stats(z.name, segs, span[0], span[1], source))
    return ContourProfile(cc.loop, corners, r_loop, dev, q, seg, results, None if measured.all() else measured)
