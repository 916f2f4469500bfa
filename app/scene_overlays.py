"""3D view overlays
================

What :class:`app.scene_view.SceneView` draws over the part for the
inspector's tools (the probed point, the numbered callouts, the section
planes' traces, a measured distance, the defect regions and the hole
labels, the datum holes of a hole alignment) and the picking of a point or a
hole under a pixel; plain functions of a pyvista plotter, drawing without
rendering (the view renders once).
"""
from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np
import pyvista as pv

PROBE_COLOR, CALLOUT_COLOR, SECTION_COLOR = "#ffd400", "#202020", "#3d2b1f"
REGION_COLOR = "#e7298a"
#: Datum holes: the primary (position) and the secondary (rotation); the other CAD holes' names.
DATUM_COLORS, HOLE_NAME_COLOR = ("#0050d0", "#e06000"), "#404850"
DATUM_ROLES = ("primary: position", "secondary: rotation")
DATUM_ACTORS = ("datum_loops", "datum_labels", "datum_names")
#: The highlight ring around a datum hole: its radius, times the hole's (clear of the CAD's edge lines
#: drawn on the hole's edge), its segments, and how far it is lifted off the surface, times the radius.
RING, RING_SEGMENTS, RING_LIFT = 1.6, 64, 0.1
#: A click off the surface picks the hole whose centre is this close on the screen (plus its radius), pixels.
HOLE_PICK_PX = 12.0
PICKABLE = ("registered", "cad", "scan")
"""Actors a click picks on, first shown first."""
#: The hint line over the 3D view: what a click does in each mode.
HINTS = {
    "probe": "Click on the part: probe it (deviation, strain, nearest feature). Drag: rotate; wheel: zoom.",
    "section": "Section: click the first point on the part (the Pick button again: stop).",
    "section2": "Section: click the second point; the plane runs through both along the CAD normal.",
    "measure": "Measure: click the first point on the part (the Measure button again: stop).",
    "measure2": "Measure: click the second point; the distance shows in the view and the status bar.",
    "exclude": "Exclude: drag a box over vertices to leave them out (Ctrl+drag: give them back), then run again. "
               "Right drag or wheel: zoom; middle drag: pan.",
    "exclude-lasso": "Exclude: draw a lasso (hold the left button and drag around the vertices) to leave them out "
                     "(Ctrl+drag: give them back), then run again. Right drag or wheel: zoom; middle drag: pan.",
    "datum": "Datums: click on the CAD near a hole: it becomes the PRIMARY datum (fixes the position). "
             "Drag: rotate; wheel: zoom.",
    "datum2": "Datums: click near a second hole: the SECONDARY datum (fixes the rotation); a click on a picked "
              "hole unpicks it.",
    "datum-full": "Datums: both holes are picked; click a picked hole to unpick it, or Clear in Alignment.",
}


def mapped_colours(actor: Any, values: Sequence[float]) -> np.ndarray:
    """RGB (k, 3) uint8 an actor's lookup table gives ``values`` (empty without an actor)."""
    from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy

    if actor is None:
        return np.zeros((0, 3), dtype=np.uint8)
    out = actor.mapper.lookup_table.MapScalars(numpy_to_vtk(np.asarray(values, dtype=np.float64), deep=True), 0, -1)
    return vtk_to_numpy(out)[:, :3].copy()


def pick_point(plotter: Any, x: int, y: int) -> Optional[np.ndarray]:
    """The point of a shown mesh (:data:`PICKABLE`) under display pixel ``(x, y)``
    (VTK's origin: bottom left), shape (3,), or None."""
    from vtkmodules.vtkRenderingCore import vtkCellPicker

    picker = vtkCellPicker()
    picker.SetTolerance(0.0005)
    picker.PickFromListOn()
    for name in PICKABLE:
        a = plotter.actors.get(name)
        if a is not None and a.GetVisibility():
            picker.AddPickList(a)
    if not picker.Pick(x, y, 0, plotter.renderer) or picker.GetCellId() < 0:
        return None
    return np.array(picker.GetPickPosition(), dtype=float)


def display_position(plotter: Any, point: Sequence[float]) -> tuple[float, float]:
    """Widget pixel (x, y from the top left) of a 3D point."""
    ren = plotter.renderer
    ren.SetWorldPoint(*[float(c) for c in point], 1.0)
    ren.WorldToDisplay()
    dx, dy, _ = ren.GetDisplayPoint()
    ratio = plotter.devicePixelRatioF() or 1.0
    return dx / ratio, plotter.height() - 1 - dy / ratio


def draw_probe(plotter: Any, probe: Optional[dict]) -> None:
    """The probed point with its deviation (actor ``probe``)."""
    if probe is None:
        return
    plotter.add_point_labels(
        np.array([probe["snapped"]], dtype=float), [f"{probe['deviation']:+.4f} mm"], name="probe", font_size=12,
        text_color="black", shape_color=PROBE_COLOR, point_color=PROBE_COLOR, point_size=10,
        render_points_as_spheres=True, shape_opacity=0.9, always_visible=True, render=False)


def draw_callouts(plotter: Any, callouts: list[dict]) -> None:
    """The pinned callouts as numbered labels ``1 P1 +0.012`` (actor ``callouts``)."""
    shown = [c for c in callouts if c.get("snapped") is not None]
    if not shown:
        return
    plotter.add_point_labels(
        np.array([c["snapped"] for c in shown], dtype=float),
        [f"{i} {c['name']} {c['deviation']:+.3f}" for i, c in enumerate(shown, start=1)], name="callouts",
        font_size=12, text_color=CALLOUT_COLOR, shape_color="white", point_color=CALLOUT_COLOR, point_size=8,
        render_points_as_spheres=True, shape_opacity=0.85, always_visible=True, render=False)


def draw_sections(plotter: Any, sections: list) -> None:
    """The section planes' traces on the CAD, named at their start (actors
    ``sections`` and ``sections_labels``)."""
    cut = [s for s in sections if s.s.size]
    if not cut:
        return
    seg = np.concatenate([s.cad_segments for s in cut]).reshape(-1, 3)
    k = len(seg) // 2
    lines = np.c_[np.full(k, 2), 2 * np.arange(k), 2 * np.arange(k) + 1].ravel()
    plotter.add_mesh(pv.PolyData(seg, lines=lines), name="sections", color=SECTION_COLOR, line_width=3,
                     render=False, reset_camera=False)
    plotter.add_point_labels(np.array([s.cad_points[s.s.size // 20] for s in cut]), [s.name for s in cut],
                             name="sections_labels", font_size=12, text_color=SECTION_COLOR, shape_opacity=0.7,
                             always_visible=True, render=False)


def draw_measure(plotter: Any, p1: Sequence[float], p2: Sequence[float]) -> float:
    """A measured distance: the line between the points and its length (actor
    ``measure``); returns the distance, mm."""
    a, b = np.asarray(p1, dtype=float), np.asarray(p2, dtype=float)
    d = float(np.linalg.norm(b - a))
    dx, dy, dz = b - a
    plotter.add_mesh(pv.Line(a, b), name="measure", color=CALLOUT_COLOR, line_width=3, render=False,
                     reset_camera=False)
    plotter.add_point_labels(np.array([a, b]), ["", f"{d:.3f} mm (dx {dx:+.3f}, dy {dy:+.3f}, dz {dz:+.3f})"],
                             name="measure_labels", font_size=12, text_color=CALLOUT_COLOR, shape_color="white",
                             point_color=CALLOUT_COLOR, point_size=8, render_points_as_spheres=True,
                             shape_opacity=0.85, always_visible=True, render=False)
    return d


def draw_regions(plotter: Any, m: Any, poly: pv.PolyData) -> None:
    """The defect regions outlined and labelled (actors ``regions``, ``regions_labels``)."""
    rid = np.asarray(m.defects.region_id)
    faces = np.asarray(m.registered.faces)
    inside = (rid[faces] >= 0).all(axis=1)  # region ids start at 0; -1 is no region
    if inside.any():
        sub = pv.PolyData.from_regular_faces(np.asarray(m.registered.vertices), faces[inside])
        edges = sub.extract_feature_edges(boundary_edges=True, feature_edges=False, manifold_edges=False,
                                          non_manifold_edges=False)
        if edges.n_points:
            plotter.add_mesh(edges, name="regions", color=REGION_COLOR, line_width=3,
                             render_lines_as_tubes=False, render=False, reset_camera=False)
    elif (rid >= 0).any():  # regions too small to hold a whole face: glyphs
        pts = pv.PolyData(np.asarray(m.registered.vertices)[rid >= 0])
        plotter.add_mesh(pts, name="regions", color=REGION_COLOR, point_size=8,
                         render_points_as_spheres=True, render=False, reset_camera=False)
    regs = [r for r in m.defects.regions if r.location is not None]
    if regs:
        plotter.add_point_labels(
            np.array([r.location for r in regs], dtype=float),
            [f"R{r.id} {float(r.peak_deviation):+.2f}" for r in regs],
            name="regions_labels", font_size=11, point_color=REGION_COLOR, point_size=6, text_color="black",
            shape_opacity=0.55, always_visible=True, render=False)


def draw_holes(plotter: Any, m: Any) -> None:
    """The holes labelled with their position deviation, green pass / red fail (``holes_pass``, ``holes_fail``)."""
    def where(h):  # the measured centre, else the nominal one
        return h.measured_center if h.measured_center is not None else h.nominal_center

    for passed, name, color in ((True, "holes_pass", "darkgreen"), (False, "holes_fail", "darkred")):
        hs = [h for h in m.defects.holes if bool(h.passed) == passed and not h.missing and where(h) is not None]
        if not hs:
            continue
        pts = np.array([where(h) for h in hs], dtype=float)
        labels = [f"{h.name} {float(h.deviation) if np.isfinite(h.deviation) else 0.0:.3f} mm "
                  f"{'PASS' if passed else 'FAIL'}" for h in hs]
        plotter.add_point_labels(pts, labels, name=name, font_size=11, text_color=color, point_color=color,
                                 point_size=7, shape_opacity=0.6, always_visible=True, render=False)


def draw_focus(plotter: Any, center: Sequence[float], radius: float) -> None:
    """Point the camera at ``center`` (mm) from ``radius``-proportional distance, keeping its
    direction, and mark it with a wire sphere (actor ``focus``)."""
    c = np.asarray(center, dtype=float)
    cam = plotter.camera
    d = np.asarray(cam.position) - np.asarray(cam.focal_point)
    n = np.linalg.norm(d)
    d = d / n if n > 0 else np.array([0.0, 0.0, 1.0])
    r = max(float(radius), 1.0)
    cam.focal_point = c.tolist()
    cam.position = (c + d * r * 4.0).tolist()
    marker = pv.Sphere(radius=r, center=c, theta_resolution=24, phi_resolution=12)
    plotter.add_mesh(marker, name="focus", style="wireframe", color="#202020", opacity=0.2, line_width=1,
                     render=False, reset_camera=False)
    plotter.reset_camera_clipping_range()


# ---------------------------------------------------------------------------- datum holes
def remove_datums(plotter: Any) -> None:
    """Remove the datum actors (:data:`DATUM_ACTORS` and their point-label parts)."""
    for name in DATUM_ACTORS:
        for n in (name, f"{name}-points", f"{name}-labels"):
            if n in plotter.actors:
                plotter.remove_actor(n, render=False)


def draw_datums(plotter: Any, holes: Sequence[Any], picks: Sequence[str]) -> None:
    """The CAD's holes named (``datum_names``) and the picked datum holes
    highlighted: a thick ring around each, coloured by role
    (``datum_loops``), and labelled ``H2 primary: position`` (``datum_labels``).

    Parameters
    ----------
    holes : sequence of HoleResult
        The nominal holes (:func:`app.alignment_panel.cad_holes`): ``name``,
        ``nominal_center``, ``nominal_radius``, ``normal``.
    picks : sequence of str
        The datum holes' names, primary first.
    """
    remove_datums(plotter)
    by_name = {h.name: h for h in holes}
    others = [h for h in holes if h.name not in picks]
    if others:
        plotter.add_point_labels(np.array([h.nominal_center for h in others], float), [h.name for h in others],
                                 name="datum_names", font_size=11, text_color=HOLE_NAME_COLOR, shape_opacity=0.4,
                                 point_color=HOLE_NAME_COLOR, point_size=5, always_visible=True, render=False)
    chosen = [(k, by_name[n]) for k, n in enumerate(picks[:2]) if n in by_name]
    if not chosen:
        return
    t = np.linspace(0.0, 2.0 * np.pi, RING_SEGMENTS, endpoint=False)
    pts, lines, colours = [], [], []
    for k, h in chosen:
        for side in (1.0, -1.0):  # just off the surface on both sides: in front of it from either side
            start = RING_SEGMENTS * len(pts)
            pts.append(datum_ring(h, t, side))
            lines.append(np.r_[RING_SEGMENTS + 1, start + np.arange(RING_SEGMENTS), start])
            colours.append(np.tile([int(DATUM_COLORS[k][i:i + 2], 16) for i in (1, 3, 5)], (RING_SEGMENTS, 1)))
    poly = pv.PolyData(np.concatenate(pts), lines=np.concatenate(lines))
    poly.point_data["rgb"] = np.concatenate(colours).astype(np.uint8)
    plotter.add_mesh(poly, name="datum_loops", scalars="rgb", rgb=True, line_width=4, pickable=False, lighting=False,
                     show_scalar_bar=False, render=False, reset_camera=False)
    plotter.add_point_labels(np.array([h.nominal_center for _, h in chosen], float),
                             [f"{h.name} {DATUM_ROLES[k]}" for k, h in chosen], name="datum_labels", font_size=13,
                             text_color="white", shape_color="#303030", shape_opacity=0.85,
                             point_color=DATUM_COLORS[0], point_size=6, always_visible=True, render=False)


def datum_ring(hole: Any, t: np.ndarray, side: float = 1.0) -> np.ndarray:
    """Points (k, 3) of the highlight ring around a datum hole at angles ``t``
    (k,): :data:`RING` times its radius around its centre, lifted by
    :data:`RING_LIFT` times its radius along ``side`` times its normal (the
    surface, opaque or translucent, would hide or tint a ring drawn on it)."""
    n = np.asarray(hole.normal, float)
    n = n / (np.linalg.norm(n) or 1.0)
    u = _in_plane_unit(n)
    w = np.cross(n, u)
    r = float(hole.nominal_radius)
    c = np.asarray(hole.nominal_center, float) + side * RING_LIFT * r * n
    return c + RING * r * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * w)


def hole_at(plotter: Any, holes: Sequence[Any], point: Optional[np.ndarray], display_xy: Sequence[float]) -> Any:
    """The hole a datum click picks: the nominal hole whose centre is nearest to
    the ``point`` clicked on the part (mm), or, for a click off the surface
    (``point`` None: in a hole's opening), the hole whose centre is within
    its projected radius plus :data:`HOLE_PICK_PX` of the click's display pixel
    (VTK's origin: bottom left); None when there is none."""
    if not len(holes):
        return None
    c = np.array([h.nominal_center for h in holes], float)
    if point is not None:
        return holes[int(np.argmin(np.linalg.norm(c - np.asarray(point, float), axis=1)))]
    ren = plotter.renderer
    best, best_d = None, np.inf
    for h, centre in zip(holes, c):
        ren.SetWorldPoint(*centre, 1.0)
        ren.WorldToDisplay()
        x0, y0, _ = ren.GetDisplayPoint()
        edge = centre + float(h.nominal_radius) * _in_plane_unit(np.asarray(h.normal, float))
        ren.SetWorldPoint(*edge, 1.0)
        ren.WorldToDisplay()
        x1, y1, _ = ren.GetDisplayPoint()
        d = float(np.hypot(display_xy[0] - x0, display_xy[1] - y0))
        if d <= np.hypot(x1 - x0, y1 - y0) + HOLE_PICK_PX and d < best_d:
            best, best_d = h, d
    return best


def _in_plane_unit(n: np.ndarray) -> np.ndarray:
    """A unit vector normal to ``n`` (to reach a hole's edge from its centre)."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, a)
    return u / (np.linalg.norm(u) or 1.0)
