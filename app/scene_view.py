"""3D view
=======

Wraps a pyvistaqt :class:`~pyvistaqt.QtInteractor` (has-a, not is-a): the CAD,
the free-state SCAN and the registered SCAN, each toggled; the registered scan
coloured by signed deviation (a diverging scale in mm banded by the tolerance,
green within +/- tolerance/2 as CAI tools show it) or by strain, with a scalar
bar; the Grubbs defect regions outlined and labelled; hole position
deviations labelled; top / iso / reset views; PNG screenshots.

Meshes arrive as core :class:`~bofr_core.mesh.Mesh` objects and results as
:class:`app.controller.MemberView` snapshots; the view renders once per
change (no rendering while a search streams evaluations in).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import pyvista as pv
from matplotlib.colors import ListedColormap
from pyvistaqt import QtInteractor
from PySide6.QtCore import QTimer
from PySide6.QtWidgets import QCheckBox, QComboBox, QHBoxLayout, QPushButton, QVBoxLayout, QWidget

from bofr_core.mesh import Mesh

#: Colours of the deviation bands, from most negative to most positive; the
#: middle four bands (|d| <= tolerance/2) are green.
DEVIATION_BANDS = ("#08306b", "#2171b5", "#6baed6", "#9ecae1",
                   "#2ca02c", "#2ca02c", "#2ca02c", "#2ca02c",
                   "#ffe135", "#fdae61", "#f46d43", "#d7191c")
ABOVE_COLOR, BELOW_COLOR = "#c51b7d", "#3f007d"
COLOR_MODES = ("deviation", "strain", "plain")
CAD_COLOR, SCAN_COLOR, REG_COLOR = "#b0b7c0", "#e8a33d", "#d8d8d8"
CAD_EDGE_COLOR = "#303840"
REGION_COLOR = "#e7298a"
#: MSAA samples of the render window: pyvista's default 8 costs 2-4x per frame with
#: software OpenGL (llvmpipe: remote desktops, VMs, Xvfb); FXAA smooths edges instead.
MULTI_SAMPLES = 0
BAR = {"vertical": True, "position_x": 0.84, "position_y": 0.12, "height": 0.72, "width": 0.05,
       "title_font_size": 14, "label_font_size": 12}


def to_polydata(mesh: Mesh) -> pv.PolyData:
    """A pyvista surface of a core mesh (vertices mm, triangles)."""
    return pv.PolyData.from_regular_faces(np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces))


def deviation_scale(tolerance: float) -> tuple[ListedColormap, tuple[float, float]]:
    """Banded diverging colour map and its range for a profile tolerance (mm).

    Twelve bands of ``tolerance / 4`` over ``[-1.5 tol, +1.5 tol]``; values
    beyond get the over/under colours.
    """
    tol = float(tolerance)
    return ListedColormap(DEVIATION_BANDS, name="bofr_deviation"), (-1.5 * tol, 1.5 * tol)


class SceneView(QWidget):
    """The 3D view with its small tool row."""

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        # no auto-update timer: every change renders once (a periodic render
        # competes with a running search for the GIL and the CPU)
        self.plotter = QtInteractor(self, auto_update=False, multi_samples=MULTI_SAMPLES)
        self.plotter.set_background("#f7f8fa", top="#c8d3e0")
        self.plotter.add_axes()
        # pyvista renders inside add_mesh & co.; we render once per change instead
        self.plotter.suppress_rendering = True
        self._render_timer = QTimer(self)
        self._render_timer.setSingleShot(True)
        self._render_timer.setInterval(0)
        self._render_timer.timeout.connect(self.render_now)

        self.show_cad = QCheckBox("CAD")
        self.show_cad.setToolTip("Show the nominal CAD: its contour and holes as dark lines, and its surface "
                                 "(translucent grey) while the registered scan is hidden")
        self.show_scan = QCheckBox("Free scan")
        self.show_scan.setToolTip("Show the free-state scan (orange), rigidly pre-aligned once an inspection ran")
        self.show_reg = QCheckBox("Registered")
        self.show_reg.setToolTip("Show the registered scan of the shown member, coloured as chosen")
        for box, on in ((self.show_cad, True), (self.show_scan, False), (self.show_reg, True)):
            box.setChecked(on)
            box.toggled.connect(self._apply_visibility)
        self.color_mode = QComboBox()
        self.color_mode.addItem("Deviation (mm)", "deviation")
        self.color_mode.addItem("Strain", "strain")
        self.color_mode.addItem("Plain", "plain")
        self.color_mode.setToolTip("Colour of the registered scan: signed deviation from the CAD, banded by the "
                                   "tolerance (green within +/- tolerance/2), or per-vertex strain")
        self.color_mode.currentIndexChanged.connect(lambda _: self._draw_registered())
        self.show_defects = QCheckBox("Defects")
        self.show_defects.setChecked(True)
        self.show_defects.setToolTip("Outline the defect regions found by the Grubbs (generalised ESD) test and "
                                     "label the hole position deviations")
        self.show_defects.toggled.connect(lambda _: self._draw_defects())
        row = QHBoxLayout()
        row.setContentsMargins(2, 2, 2, 2)
        for w in (self.show_cad, self.show_scan, self.show_reg, self.color_mode, self.show_defects):
            row.addWidget(w)
        row.addStretch(1)
        self.buttons = {}
        for key, text, tip, slot in (
            ("top", "Top", "View from above (along -Z)", self.view_top),
            ("iso", "Iso", "Isometric view", self.view_iso),
            ("reset", "Reset", "Fit every shown mesh in the view", self.reset_camera),
        ):
            b = QPushButton(text)
            b.setToolTip(tip)
            b.clicked.connect(slot)
            row.addWidget(b)
            self.buttons[key] = b
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addLayout(row)
        lay.addWidget(self.plotter, 1)

        self.meshes: dict[str, Optional[pv.PolyData]] = {"cad": None, "scan": None, "registered": None}
        self.member = None  # MemberView
        self._camera_set = False
        self.render_count = 0

    # ------------------------------------------------------------------ inputs
    def set_mesh(self, role: str, mesh: Optional[Mesh]) -> None:
        """Show the CAD (``role="cad"``) or the free-state scan (``"scan"``)."""
        name = {"cad": "cad", "scan": "scan"}[role]
        if mesh is None:
            self._remove(name, "cad_edges" if name == "cad" else name)
            self.meshes[name] = None
        else:
            poly = to_polydata(mesh)
            self.meshes[name] = poly
            if name == "cad":
                self.plotter.add_mesh(poly, name="cad", color=CAD_COLOR, opacity=0.35, smooth_shading=True,
                                      render=False, reset_camera=False)
                # The nominal contour and holes as lines: shown over the registered scan, which
                # lies on the CAD surface within the scanner noise (two surfaces there z-fight).
                edges = poly.extract_feature_edges(boundary_edges=True, feature_edges=True, feature_angle=45,
                                                   manifold_edges=False, non_manifold_edges=False)
                self.plotter.add_mesh(edges, name="cad_edges", color=CAD_EDGE_COLOR, line_width=2,
                                      render=False, reset_camera=False)
            else:
                self.plotter.add_mesh(poly, name="scan", color=SCAN_COLOR, opacity=0.85, smooth_shading=True,
                                      render=False, reset_camera=False)
        self._apply_visibility(render=False)
        if not self._camera_set and mesh is not None:
            self.view_iso()
            self._camera_set = True
        else:
            self.render()

    def clear_member(self) -> None:
        """Forget the registered scan and its defects."""
        self.member = None
        self.meshes["registered"] = None
        self._remove("registered", "regions", "holes_pass", "holes_fail", "regions_labels", "focus")
        self._clear_scalar_bars()
        self.render()

    # ------------------------------------------------------------------ member
    def show_member(self, member) -> None:
        """Show a :class:`~app.controller.MemberView`: its registered scan, its
        colour map and its defects; the free scan becomes the aligned one.

        Switching members of one inspection updates the registered actor's
        arrays in place (same faces): no new actor, no new scalar bar.
        """
        prev, self.member = self.member, member
        if prev is None or member.aligned_scan is not prev.aligned_scan:
            self.meshes["scan"] = to_polydata(member.aligned_scan)
            self.plotter.add_mesh(self.meshes["scan"], name="scan", color=SCAN_COLOR, opacity=0.85,
                                  smooth_shading=True, render=False, reset_camera=False)
        if not self._update_in_place(prev, member):
            poly = to_polydata(member.registered)
            poly.point_data["deviation"] = np.asarray(member.deviation, dtype=float)
            poly.point_data["strain"] = np.asarray(member.strain, dtype=float)
            self.meshes["registered"] = poly
            self._draw_registered(render=False)
        self._draw_defects(render=False)
        self._apply_visibility(render=False)
        if not self._camera_set:
            self.view_iso()
            self._camera_set = True
        else:
            self.render()

    def _update_in_place(self, prev, member) -> bool:
        """Write the new member's vertices and arrays into the shown mesh (the
        source of the actor's smooth-shading pipeline, which re-runs on render)."""
        poly = self.meshes["registered"]
        if (poly is None or prev is None or "registered" not in self.plotter.actors
                or prev.tolerance != member.tolerance or poly.n_points != member.registered.n_vertices
                or prev.registered.faces is not member.registered.faces
                and not np.array_equal(prev.registered.faces, member.registered.faces)):
            return False
        poly.points = np.asarray(member.registered.vertices, dtype=float)
        for name, arr in (("deviation", member.deviation), ("strain", member.strain)):
            poly.point_data[name][:] = np.asarray(arr, dtype=float)
            poly.GetPointData().GetArray(name).Modified()
        poly.Modified()
        if self.current_mode() == "strain":
            self.plotter.actors["registered"].mapper.scalar_range = self._strain_range(member.strain)
        return True

    @staticmethod
    def _strain_range(strain: np.ndarray) -> tuple[float, float]:
        s = np.asarray(strain, dtype=float)
        hi = float(np.nanpercentile(s, 99)) if np.isfinite(s).any() else 1.0
        return 0.0, hi if hi > 0 else 1.0

    def current_mode(self) -> str:
        return str(self.color_mode.currentData())

    def current_scalars(self) -> Optional[np.ndarray]:
        """The array colouring the registered scan (None when plain or absent)."""
        poly = self.meshes["registered"]
        mode = self.current_mode()
        if poly is None or mode == "plain" or "registered" not in self.plotter.actors:
            return None
        return np.array(poly.point_data[mode])

    def _remove(self, *names: str) -> None:
        """Remove actors by name, with the ``-points`` / ``-labels`` pair of point labels."""
        for name in names:
            for n in (name, f"{name}-points", f"{name}-labels"):
                if n in self.plotter.actors:
                    self.plotter.remove_actor(n, render=False)

    def _clear_scalar_bars(self) -> None:
        for title in list(self.plotter.scalar_bars.keys()):
            self.plotter.remove_scalar_bar(title, render=False)

    def _draw_registered(self, render: bool = True) -> None:
        poly, m = self.meshes["registered"], self.member
        if poly is None or m is None:
            return
        self._clear_scalar_bars()
        mode = self.current_mode()
        common = dict(name="registered", smooth_shading=True, render=False, reset_camera=False)
        if mode == "deviation":
            cmap, clim = deviation_scale(m.tolerance)
            self.plotter.add_mesh(
                poly, scalars="deviation", cmap=cmap, clim=clim, n_colors=len(DEVIATION_BANDS),
                above_color=ABOVE_COLOR, below_color=BELOW_COLOR, interpolate_before_map=False,
                scalar_bar_args={"title": "Deviation (mm)", "n_labels": 7, "fmt": "%+.2f", **BAR}, **common)
        elif mode == "strain":
            self.plotter.add_mesh(
                poly, scalars="strain", cmap="inferno", clim=self._strain_range(m.strain),
                scalar_bar_args={"title": "Strain", "n_labels": 5, "fmt": "%.1e", **BAR}, **common)
        else:
            self.plotter.add_mesh(poly, color=REG_COLOR, show_scalar_bar=False, **common)
        self._apply_visibility(render=False)
        if render:
            self.render()

    def _draw_defects(self, render: bool = True) -> None:
        self._remove("regions", "regions_labels", "holes_pass", "holes_fail")
        m, poly = self.member, self.meshes["registered"]
        if m is not None and poly is not None and self.show_defects.isChecked() and self.show_reg.isChecked():
            self._draw_regions(m, poly)
            self._draw_holes(m)
        if render:
            self.render()

    def _draw_regions(self, m, poly: pv.PolyData) -> None:
        rid = np.asarray(m.region_id)
        faces = np.asarray(m.registered.faces)
        inside = (rid[faces] >= 0).all(axis=1)  # region ids start at 0; -1 is no region
        if inside.any():
            sub = pv.PolyData.from_regular_faces(np.asarray(m.registered.vertices), faces[inside])
            edges = sub.extract_feature_edges(boundary_edges=True, feature_edges=False, manifold_edges=False,
                                              non_manifold_edges=False)
            if edges.n_points:
                self.plotter.add_mesh(edges, name="regions", color=REGION_COLOR, line_width=3,
                                      render_lines_as_tubes=False, render=False, reset_camera=False)
        elif (rid >= 0).any():  # regions too small to hold a whole face: glyphs
            pts = pv.PolyData(np.asarray(m.registered.vertices)[rid >= 0])
            self.plotter.add_mesh(pts, name="regions", color=REGION_COLOR, point_size=8,
                                  render_points_as_spheres=True, render=False, reset_camera=False)
        regs = [r for r in m.defects.get("defect_regions", []) if r.get("location") is not None]
        if regs:
            self.plotter.add_point_labels(
                np.array([r["location"] for r in regs], dtype=float),
                [f"R{r['id']} {float(r['peak_deviation']):+.2f}" for r in regs],
                name="regions_labels", font_size=11, point_color=REGION_COLOR, point_size=6, text_color="black",
                shape_opacity=0.55, always_visible=True, render=False)

    def _draw_holes(self, m) -> None:
        for passed, name, color in ((True, "holes_pass", "darkgreen"), (False, "holes_fail", "darkred")):
            hs = [h for h in m.defects.get("holes", []) if bool(h.get("pass")) == passed and not h.get("missing")
                  and (h.get("measured_center") or h.get("nominal_center")) is not None]
            if not hs:
                continue
            pts = np.array([h.get("measured_center") or h.get("nominal_center") for h in hs], dtype=float)
            labels = [f"{h.get('name', 'hole')} {float(h.get('deviation') or 0):.3f} mm "
                      f"{'PASS' if passed else 'FAIL'}" for h in hs]
            self.plotter.add_point_labels(pts, labels, name=name, font_size=11, text_color=color, point_color=color,
                                          point_size=7, shape_opacity=0.6, always_visible=True, render=False)

    # ------------------------------------------------------------------ visibility and camera
    def _apply_visibility(self, *_, render: bool = True) -> None:
        reg_shown = self.show_reg.isChecked() and self.meshes["registered"] is not None
        visible = {
            "cad": self.show_cad.isChecked() and not reg_shown,  # the surface only without the registered scan
            "cad_edges": self.show_cad.isChecked(),
            "scan": self.show_scan.isChecked(),
            "registered": self.show_reg.isChecked(),
        }
        for name, on in visible.items():
            actor = self.plotter.actors.get(name)
            if actor is not None:
                actor.SetVisibility(on)
        bar_visible = self.show_reg.isChecked()
        for bar in self.plotter.scalar_bars.values():
            bar.SetVisibility(bar_visible)
        if render:
            self._draw_defects(render=False)
            self.render()

    def render(self) -> None:
        """Ask for one render on the next event-loop turn (updates made in one
        slot coalesce into a single render, in its own turn)."""
        self._render_timer.start()

    def render_now(self) -> None:
        """Render synchronously (pyvista's own renders stay suppressed otherwise)."""
        self._render_timer.stop()
        self.render_count += 1
        self.plotter.suppress_rendering = False
        try:
            self.plotter.render()
        finally:
            self.plotter.suppress_rendering = True

    def view_top(self) -> None:
        self.plotter.view_xy(render=False)
        self.reset_camera()

    def view_iso(self) -> None:
        self.plotter.view_isometric(render=False)
        self.reset_camera()

    def reset_camera(self) -> None:
        """Fit the shown meshes, leaving room for the scalar bar."""
        self.plotter.reset_camera(render=False)
        self.plotter.camera.zoom(0.85)
        self.render()

    def focus_on(self, center: Sequence[float], radius: float) -> None:
        """Point the camera at ``center`` (mm) from ``radius``-proportional distance,
        marking it with a wire sphere."""
        c = np.asarray(center, dtype=float)
        cam = self.plotter.camera
        d = np.asarray(cam.position) - np.asarray(cam.focal_point)
        n = np.linalg.norm(d)
        d = d / n if n > 0 else np.array([0.0, 0.0, 1.0])
        r = max(float(radius), 1.0)
        cam.focal_point = c.tolist()
        cam.position = (c + d * r * 4.0).tolist()
        marker = pv.Sphere(radius=r, center=c, theta_resolution=24, phi_resolution=12)
        self.plotter.add_mesh(marker, name="focus", style="wireframe", color="#202020", opacity=0.2,
                              line_width=1, render=False, reset_camera=False)
        self.plotter.reset_camera_clipping_range()
        self.render()

    def screenshot(self, path: str | Path) -> Path:
        """Save the 3D view as PNG."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        self.image(save_to=p)
        return p

    def image(self, save_to: Optional[Path] = None) -> np.ndarray:
        """The 3D view rendered now, shape (h, w, 3) uint8 (optionally saved as PNG)."""
        self.render_now()
        self.plotter.suppress_rendering = False
        try:
            return np.asarray(self.plotter.screenshot(None if save_to is None else str(save_to), return_img=True))
        finally:
            self.plotter.suppress_rendering = True

    def close_plotter(self) -> None:
        """Release the VTK render window (call before the widget goes)."""
        self._render_timer.stop()
        self.plotter.close()
