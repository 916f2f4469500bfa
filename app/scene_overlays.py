"""3D view overlays
================

What :class:`app.scene_view.SceneView` draws over the part for the
inspector's tools (the probed point, the numbered callouts, the section
planes' traces, a measured distance, the defect regions and the hole
labels) and the picking of a point under a pixel; plain functions of a
pyvista plotter, drawing without rendering (the view renders once).
"""
from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np
import pyvista as pv

PROBE_COLOR, CALLOUT_COLOR, SECTION_COLOR = "#ffd400", "#202020", "#3d2b1f"
REGION_COLOR = "#e7298a"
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
