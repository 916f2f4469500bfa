"""Clutter
=======

:func:`add_clutter`: pieces a real scan captures that are not the part,
added to a built case with exact truth: two support bars under the part
(separate pieces, 10 mm below it, about 9 % of the part's vertices), the
table plane around it, and a tab touching the outer edge (one mesh with the
part). Clutter vertices are interleaved with the part's (both keep their
own order), as a scanner's export mixes them.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import triangle

from ..mesh import Mesh
from .case import Case
from .conditions import CLUTTER_KINDS
from .contour import normal_out
from .designs import NOISE_SIGMA_MM, RAMP_MM

BAR_GAP_MM = 10.0  # bar tops below the lowest point of the part along the bar
BAR_SHARE = 0.09  # bar area, fraction of the part's
TABLE_MARGIN_MM = 40.0  # the table is seen this far around the part's footprint
TAB_LENGTH_MM, TAB_WIDTH_MM, TAB_SLOPE_DEG = 40.0, 30.0, 30.0  # the touching tab, sloping down and out

_UP = np.array([0.0, 0.0, 1.0])


def _mesh_rectangles(outer: tuple, h: float, inner: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh (spacing h, 30 deg) of the rectangle ``outer = (x0, y0, x1, y1)``, minus ``inner``.

    Returns the points (k, 2) and counter-clockwise triangles (t, 3).
    """
    def ring(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
        pts = []
        for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
            m = max(1, int(np.ceil(np.hypot(b[0] - a[0], b[1] - a[1]) / h)))
            t = np.arange(m)[:, None] / m
            pts.append(np.asarray(a) + t * (np.asarray(b) - np.asarray(a)))
        return np.vstack(pts)

    loops = [ring(*outer)] + ([ring(*inner)] if inner is not None else [])
    pts, segs, start = [], [], 0
    for lp in loops:
        i = start + np.arange(len(lp))
        segs.append(np.c_[i, start + (np.arange(len(lp)) + 1) % len(lp)])
        pts.append(lp)
        start += len(lp)
    spec = dict(vertices=np.vstack(pts), segments=np.vstack(segs))
    if inner is not None:
        spec["holes"] = np.array([[0.5 * (inner[0] + inner[2]), 0.5 * (inner[1] + inner[3])]])
    amax = 1.55 * np.sqrt(3.0) / 4.0 * h * h
    res = triangle.triangulate(spec, f"pq30a{amax:.10g}YQ")
    xy, tri = res["vertices"], res["triangles"].astype(np.int64)
    e1, e2 = xy[tri[:, 1]] - xy[tri[:, 0]], xy[tri[:, 2]] - xy[tri[:, 0]]
    flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return xy, tri


def _frame(st) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In-plane bend direction d (2,), and its 3D d3, p3 (free-state frame)."""
    a = np.deg2rad(st.bender.phi)
    d2 = np.array([np.cos(a), np.sin(a)])
    return d2, np.array([d2[0], d2[1], 0.0]), np.array([-d2[1], d2[0], 0.0])


def _bars(st, free_pts: np.ndarray, area: float, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The support bars' top faces: vertices (k, 3), faces (t, 3), normals (k, 3), free-state frame."""
    design = st.design
    d2, d3, p3 = _frame(st)
    su = st.uv @ d2
    lo, hi = float(su.min()), float(su.max())
    if design.surface is not None:
        fractions = (0.2, 0.8)
    elif design.bend.profile == "cantilever":
        fractions = (1.0,)
    else:
        fractions = tuple(design.bend.supports)
    across = free_pts @ p3
    t0, t1 = float(across.min()) - TABLE_MARGIN_MM, float(across.max()) + TABLE_MARGIN_MM
    width = BAR_SHARE * area / (len(fractions) * (t1 - t0))
    target = BAR_SHARE * len(free_pts)
    for _ in range(3):  # a thin strip's mesh is mostly boundary: size the width on the vertex count
        verts, faces, start = [], [], 0
        for f in fractions:
            s = lo + f * (hi - lo)
            near = np.abs(su - s) < max(h, 1e-3 * (hi - lo))
            centre = float(np.mean(free_pts[near] @ d3))
            top = float(free_pts[near, 2].min()) - BAR_GAP_MM
            xy, tri = _mesh_rectangles((centre - width / 2, t0, centre + width / 2, t1), h)
            verts.append(xy[:, :1] * d3 + xy[:, 1:] * p3 + top * _UP)
            faces.append(tri + start)
            start += len(xy)
        if abs(start / target - 1.0) < 0.03:
            break
        width *= target / start
    v = np.vstack(verts)
    return v, np.vstack(faces), np.tile(_UP, (len(v), 1))


def _table(st, free_pts: np.ndarray, h: float, floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The table plane seen around the part's footprint (a rectangular ring), 40 mm under ``floor``."""
    _, d3, p3 = _frame(st)
    a, b = free_pts @ d3, free_pts @ p3
    inner = (float(a.min()) - 3.0, float(b.min()) - 3.0, float(a.max()) + 3.0, float(b.max()) + 3.0)
    m = TABLE_MARGIN_MM
    outer = (inner[0] - m, inner[1] - m, inner[2] + m, inner[3] + m)
    xy, tri = _mesh_rectangles(outer, 1.2 * h, inner)
    v = xy[:, :1] * d3 + xy[:, 1:] * p3 + (floor - 40.0) * _UP
    return v, tri, np.tile(_UP, (len(v), 1))


def _tab_stretch(st, patches: list) -> tuple[int, float, float]:
    """The longest straight stretch of outer edge clear of zones, arcs and occlusions: (segment, s0, s1)."""
    sheet = st.man_sheet
    best = (-1.0, 0, 0.0, 0.0)
    for k, sg in enumerate(sheet.segs):
        if sg.kind != "line":
            continue
        s = np.arange(10.0, sg.length - 10.0, 1.0)
        ok = np.ones(len(s), bool)
        for _, kk, a, b in sheet.zones:
            if kk == k:
                ok &= (s < a - RAMP_MM - 10.0) | (s > b + RAMP_MM + 10.0)
        pts = sg.point(s)
        for p in patches:
            ok &= np.linalg.norm(pts - np.asarray(p["centre_uv"]), axis=1) > 1.35 * p["radius"] + 10.0
        # longest run of allowed samples
        edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(int), 0]))
        for r0, r1 in zip(edges[::2], edges[1::2]):
            if r1 - r0 > best[0]:
                best = (float(r1 - r0), k, float(s[r0]), float(s[r1 - 1]))
    length, k, a, b = best
    if length < TAB_LENGTH_MM:
        raise RuntimeError(f"{st.design.name}: no straight edge is free for the touching tab (a design error)")
    mid = 0.5 * (a + b)
    return k, mid - TAB_LENGTH_MM / 2, mid + TAB_LENGTH_MM / 2


def _tab(st, free_pts: np.ndarray, h: float, patches: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A tab joined to the outer edge: new vertices (k, 3), faces (t, 3) over [part ids | new ids],
    normals (k, 3), and the part's edge vertices it joins (j,)."""
    k, s0, s1 = _tab_stretch(st, patches)
    sel = np.flatnonzero((st.loop == 0) & (st.seg == k) & (st.s >= s0) & (st.s <= s1))
    sel = sel[np.argsort(st.s[sel])]
    seg = st.man_sheet.segs[k]
    uv = st.uv[sel]
    out = st.free.push(uv, normal_out(seg, st.s[sel]))
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    _, nrm = st.free.map(uv)
    a = np.deg2rad(TAB_SLOPE_DEG)
    step = np.cos(a) * out - np.sin(a) * nrm
    rows = max(3, int(round(TAB_WIDTH_MM / h)))
    spacing = TAB_WIDTH_MM / rows
    new = np.vstack([free_pts[sel] + (r * spacing) * step for r in range(1, rows + 1)])
    up = np.sin(a) * out + np.cos(a) * nrm  # the tab's upper normal
    n_part = len(free_pts)
    ids = [sel] + [n_part + (r - 1) * len(sel) + np.arange(len(sel)) for r in range(1, rows + 1)]
    faces = []
    allv = np.vstack([free_pts, new])
    for r in range(rows):
        a0, a1 = ids[r][:-1], ids[r][1:]
        b0, b1 = ids[r + 1][:-1], ids[r + 1][1:]
        faces += [np.c_[a0, a1, b1], np.c_[a0, b1, b0]]
    f = np.vstack(faces)
    fn = np.cross(allv[f[:, 1]] - allv[f[:, 0]], allv[f[:, 2]] - allv[f[:, 0]])
    flip = np.einsum("ij,j->i", fn, up.mean(axis=0)) < 0
    f[flip] = f[flip][:, [0, 2, 1]]
    return new, f, np.tile(up.mean(axis=0), (len(new), 1)), sel


def add_clutter(case: Case, kinds: tuple[str, ...], seed: int, key: str) -> Case:
    """``case`` with clutter pieces added to its scan (truth exact; see :class:`Case.clutter_vertex_ids`).

    Parameters
    ----------
    case : Case
        A case from :func:`~.assembly.make_case` (needs its sheet state).
    kinds : tuple of str
        From :data:`~.conditions.CLUTTER_KINDS`, each at most once.
    seed : int
        Seed of the clutter's noise and of the interleaving (streams 3 and 4).
    key : str
        The design name the seeds are keyed by (all R cases share one).

    Returns
    -------
    Case
        Same CAD and defects; scan, manufactured, kda, noise, normals and
        defect ids extended and renumbered; ``clutter_vertex_ids`` filled.
    """
    from .assembly import seeded_rng

    st = case._state
    T = case.pose
    R, t = T[:3, :3], T[:3, 3]
    free_pts = (case.scan.vertices - t) @ R  # the part in the free-state frame
    n = len(free_pts)
    area = case.manufactured.area
    h = float(np.sqrt(2.0 * area / (np.sqrt(3.0) * n)))
    pieces: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]] = []  # kind, vertices, faces (global), normals
    floor = float(free_pts[:, 2].min())
    n_new = n
    for kind in (k for k in CLUTTER_KINDS if k in kinds):
        if kind == "bars":
            v, f, nr = _bars(st, free_pts, area, h)
            floor = min(floor, float(v[:, 2].min()))
            f = f + n_new
        elif kind == "table":
            v, f, nr = _table(st, free_pts, h, floor)
            f = f + n_new
        else:
            v, f, nr, _ = _tab(st, free_pts, h, case.info.get("occlusions", []))
            f = np.where(f >= n, f - n + n_new, f)
        pieces.append((kind, v, f, nr))
        n_new += len(v)
    m = n_new - n
    rng = seeded_rng(seed, key, 3)
    noise = rng.normal(0.0, NOISE_SIGMA_MM, m)
    cv = np.vstack([p[1] for p in pieces])
    cn = np.vstack([p[3] for p in pieces])
    cv = cv + noise[:, None] * cn
    # interleave: clutter at random slots, both groups in their own order
    slots = np.sort(seeded_rng(seed, key, 4).choice(n + m, m, replace=False))
    is_clutter = np.zeros(n + m, bool)
    is_clutter[slots] = True
    new_id = np.empty(n + m, np.int64)  # old (part then clutter) -> new
    new_id[:n] = np.flatnonzero(~is_clutter)
    new_id[n:] = slots
    order = np.argsort(new_id)  # new -> old

    def merged(part: np.ndarray, extra: np.ndarray) -> np.ndarray:
        return np.concatenate([part, extra])[order]

    faces = new_id[np.vstack([case.scan.faces] + [p[2] for p in pieces])]
    scan_v = merged(case.scan.vertices, cv @ R.T + t)
    man_v = merged(case.manufactured.vertices, cv)
    clutter_ids, start = {}, n
    for kind, v, _, _ in pieces:
        clutter_ids[kind] = new_id[start:start + len(v)]
        start += len(v)
    info = case.info
    info["n_part"] = n
    info["n_scan"] = n + m
    info["clutter"] = {kind: dict(vertices=len(ids), fraction_of_part=len(ids) / n)
                       for kind, ids in clutter_ids.items()}
    return replace(
        case,
        scan=Mesh(scan_v, faces, case.scan.name),
        manufactured=Mesh(man_v, faces.copy(), case.manufactured.name),
        kda=merged(case.kda, np.zeros(m)),
        defect_vertex_ids={k: new_id[v] for k, v in case.defect_vertex_ids.items()},
        noise=merged(case.noise, noise),
        manufactured_normals=merged(case.manufactured_normals, cn),
        scan_normals=merged(case.scan_normals, cn @ R.T),
        clutter_vertex_ids=clutter_ids,
    )
