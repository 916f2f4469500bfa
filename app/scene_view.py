"""3D view
=======

Wraps a pyvistaqt :class:`~pyvistaqt.QtInteractor` (has-a, not is-a): the CAD,
the free-state SCAN and the registered SCAN, each toggled; the registered scan
coloured by signed deviation on the core's
:class:`~bofr_core.measure.colour_scale.ColourScale` (the report's lookup
table recipe, so a deviation has the same colour on screen and on paper) or
by strain, with a scalar bar; the Grubbs defect regions outlined and
labelled; hole position deviations labelled; the probed point, the numbered
callouts and the section planes; the scan vertices left out of the
inspection (grey) and those excluded by hand, chosen with a box or a lasso
(:mod:`app.scene_exclusion`); top / front / iso / fit views; PNG screenshots.
A click (press and release without a drag) on the part emits
:attr:`SceneView.pointPicked`, or collects the two points of a section, or
(*datum* mode) emits :attr:`SceneView.datumPicked` to pick a datum hole.

Meshes arrive as core :class:`~bofr_core.mesh.Mesh` objects and results as
frozen core :class:`~bofr_core.pipeline.Inspection` objects; the view renders
once per change (no rendering while a search streams evaluations in).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import pyvista as pv
from pyvistaqt import QtInteractor
from PySide6.QtCore import QTimer, Signal
from PySide6.QtWidgets import QCheckBox, QComboBox, QHBoxLayout, QLabel, QToolButton, QVBoxLayout, QWidget

from bofr_core.measure.colour_scale import ColourScale, fill_lookup_table, tolerance_scale
from bofr_core.mesh import Mesh
from bofr_core.pipeline import Inspection

from .scene_exclusion import BoxSelector, ExclusionLayer
from .scene_overlays import (HINTS, display_position, draw_callouts, draw_focus, draw_holes, draw_measure,
                             draw_probe, draw_regions, draw_sections, mapped_colours, pick_point)

COLOR_MODES = ("deviation", "strain", "plain")
CAD_COLOR, SCAN_COLOR, REG_COLOR = "#b0b7c0", "#e8a33d", "#d8d8d8"
CAD_EDGE_COLOR = "#303840"
#: Largest mouse travel between press and release of a click (a probe), pixels.
CLICK_PX = 4
TWO_POINT_MODES = ("section", "measure")
#: MSAA samples of the render window: pyvista's default 8 costs 2-4x per frame with
#: software OpenGL (llvmpipe: remote desktops, VMs, Xvfb); FXAA smooths edges instead.
MULTI_SAMPLES = 0
BAR = {"vertical": True, "position_x": 0.84, "position_y": 0.12, "height": 0.72, "width": 0.05,
       "title_font_size": 14, "label_font_size": 12}


def to_polydata(mesh: Mesh) -> pv.PolyData:
    """A pyvista surface of a core mesh (vertices mm, triangles)."""
    return pv.PolyData.from_regular_faces(np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces))


def deviation_lut(scale: ColourScale) -> pv.LookupTable:
    """The lookup table of a colour scale (the core's recipe, as the report's)."""
    return fill_lookup_table(pv.LookupTable(), scale)


class SceneView(QWidget):
    """The 3D view with its small tool row."""

    pointPicked = Signal(object)  # ndarray (3,): a click on the part, CAD frame, mm
    sectionPicked = Signal(object, object)  # the two points of a section plane
    distanceMeasured = Signal(float, object, object)  # mm, the two points
    boxSelected = Signal(object, bool)  # input vertex indices in a dragged box or lasso, give back (Ctrl)
    datumPicked = Signal(object, object)  # datum mode: the point clicked (or None: no surface), display (x, y)
    pickModeChanged = Signal(str)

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
            ("top", "Top", "View from above, along -Z (Ctrl+1)", self.view_top),
            ("front", "Front", "View from the front, along +Y (Ctrl+3)", self.view_front),
            ("iso", "Iso", "Isometric view (Ctrl+2)", self.view_iso),
            ("reset", "Fit", "Fit every shown mesh in the view (Ctrl+0)", self.reset_camera),
        ):
            b = QToolButton()
            b.setText(text)
            b.setToolTip(tip)
            b.clicked.connect(slot)
            row.addWidget(b)
            self.buttons[key] = b
        self.measure = QToolButton()
        self.measure.setText("Measure")
        self.measure.setCheckable(True)
        self.measure.setToolTip("Measure the distance between two points clicked on the part (Ctrl+M)")
        self.measure.toggled.connect(lambda on: self.set_pick_mode("measure" if on else "probe"))
        row.addWidget(self.measure)
        self.exclude = QToolButton()
        self.exclude.setText("Exclude")
        self.exclude.setCheckable(True)
        self.exclude.setToolTip("Exclude scan vertices by hand: drag a box or a lasso (chosen in Excluded vertices) "
                                "over the part (Ctrl+drag gives them back); run the inspection again to apply (Ctrl+E)")
        self.exclude.toggled.connect(lambda on: self.set_pick_mode("exclude" if on else "probe"))
        row.addWidget(self.exclude)
        self.hint = QLabel(HINTS["probe"])
        self.hint.setStyleSheet("color: #444; padding: 1px 4px;")
        self.hint.setToolTip("What a click on the 3D view does now")
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addLayout(row)
        lay.addWidget(self.hint)
        lay.addWidget(self.plotter, 1)

        self.scale: ColourScale = tolerance_scale(1.0)
        self.pick_mode = "probe"
        self._section_first: Optional[np.ndarray] = None
        self._press: Optional[tuple[int, int]] = None
        # pyvista puts the release observer on the interactor style: VTK's
        # interactor swallows release events (pyvista issue 4976)
        self.plotter.iren.add_observer("LeftButtonPressEvent", self._on_press)
        self.plotter.iren.add_observer("LeftButtonReleaseEvent", self._on_release)
        self.exclusion = ExclusionLayer(self.plotter)  # excluded vertices (grey) and those selected by hand
        self.box = BoxSelector(self.plotter)
        self.box.selected.connect(self._on_box)
        self.meshes: dict[str, Optional[pv.PolyData]] = {"cad": None, "scan": None, "registered": None}
        self.member: Optional[Inspection] = None  # the inspection whose member is shown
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
        if name == "scan":
            self.exclusion.set_scan(mesh)
            if self.member is None:
                self.exclusion.set_member(None)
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
        self._remove("registered", "regions", "holes_pass", "holes_fail", "regions_labels", "focus", "probe",
                     "callouts", "sections", "sections_labels", "measure", "measure_labels")
        self.exclusion.set_member(None)
        self._clear_scalar_bars()
        self.render()

    # ------------------------------------------------------------------ member
    def show_member(self, member: Inspection) -> None:
        """Show the shown member of an inspection: its registered scan, its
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
            poly.point_data["deviation"] = np.asarray(member.defects.deviation, dtype=float)
            poly.point_data["strain"] = np.asarray(member.criteria.vertex_strain, dtype=float)
            self.meshes["registered"] = poly
            self._draw_registered(render=False)
        self.exclusion.color = self.scale.excluded
        self.exclusion.set_member(member)
        self._draw_defects(render=False)
        self._apply_visibility(render=False)
        if not self._camera_set:
            self.view_iso()
            self._camera_set = True
        else:
            self.render()

    def _update_in_place(self, prev: Optional[Inspection], member: Inspection) -> bool:
        """Write the new member's vertices and arrays into the shown mesh (the
        source of the actor's smooth-shading pipeline, which re-runs on render)."""
        poly = self.meshes["registered"]
        if (poly is None or prev is None or "registered" not in self.plotter.actors
                or prev.settings.tolerance != member.settings.tolerance
                or poly.n_points != member.registered.n_vertices
                or prev.registered.faces is not member.registered.faces
                and not np.array_equal(prev.registered.faces, member.registered.faces)):
            return False
        poly.points = np.asarray(member.registered.vertices, dtype=float)
        strain = member.criteria.vertex_strain
        for name, arr in (("deviation", member.defects.deviation), ("strain", strain)):
            poly.point_data[name][:] = np.asarray(arr, dtype=float)
            poly.GetPointData().GetArray(name).Modified()
        poly.Modified()
        if self.current_mode() == "strain":
            self.plotter.actors["registered"].mapper.scalar_range = self._strain_range(strain)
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
            sc = self.scale
            # scalars interpolated before the table: crisp band edges, as in the report
            self.plotter.add_mesh(
                poly, scalars="deviation", cmap=deviation_lut(sc), clim=(sc.low, sc.high),
                interpolate_before_map=True,
                scalar_bar_args={"title": "Deviation (mm)", "n_labels": sc.label_count(), "fmt": sc.label_format(),
                                 **BAR}, **common)
        elif mode == "strain":
            self.plotter.add_mesh(
                poly, scalars="strain", cmap="inferno", clim=self._strain_range(m.criteria.vertex_strain),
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
            draw_regions(self.plotter, m, poly)
            draw_holes(self.plotter, m)
        if render:
            self.render()

    # ------------------------------------------------------------------ colour scale
    def set_scale(self, scale: ColourScale, render: bool = True) -> None:
        """Draw deviations on ``scale``: the shown actor's table, range and bar are updated in place."""
        self.scale = scale
        actor = self.plotter.actors.get("registered")
        if actor is None or self.current_mode() != "deviation" or self.meshes["registered"] is None:
            return
        fill_lookup_table(actor.mapper.lookup_table, scale)
        actor.mapper.scalar_range = (scale.low, scale.high)
        bar = dict(self.plotter.scalar_bars.items()).get("Deviation (mm)")
        if bar is not None:
            bar.SetNumberOfLabels(scale.label_count())
            bar.SetLabelFormat(scale.label_format())
        if render:
            self.render()

    def actor_colours(self, values: Sequence[float]) -> np.ndarray:
        """RGB (k, 3) uint8 the registered actor draws for deviations ``values``
        (its mapper's lookup table), empty when none is shown."""
        return mapped_colours(self.plotter.actors.get("registered"), values)

    # ------------------------------------------------------------------ clicks: probes and section points
    def set_pick_mode(self, mode: str) -> None:
        """What a click does: ``"probe"`` the part, collect the two points
        of a ``"section"`` or of a distance to ``"measure"``, pick a ``"datum"``
        hole, or (a drag) select a box or a lasso of vertices to ``"exclude"``."""
        self.pick_mode = mode if mode in ("probe", "exclude", "datum") + TWO_POINT_MODES else "probe"
        self._section_first = None
        self.hint.setText(HINTS[self.pick_mode])
        self.box.set_enabled(self.pick_mode == "exclude")
        if self.pick_mode == "exclude" and self.member is None and self.meshes["scan"] is not None:
            self.show_scan.setChecked(True)  # before a run the box selects on the scan as read: show it
        for button, own in ((self.measure, "measure"), (self.exclude, "exclude")):
            button.blockSignals(True)
            button.setChecked(self.pick_mode == own)
            button.blockSignals(False)
        self.pickModeChanged.emit(self.pick_mode)

    def _on_box(self, rect, remove: bool) -> None:
        ids = self.exclusion.in_region(rect)
        self.boxSelected.emit(ids if remove else self.exclusion.selectable(ids), bool(remove))

    def show_manual(self, ids) -> None:
        """Mark the vertices excluded by hand (input indices of the scan), applied at the next run."""
        self.exclusion.show_manual(ids)
        self.render()

    def _on_press(self, *_) -> None:
        self._press = tuple(self.plotter.iren.interactor.GetEventPosition())

    def _on_release(self, *_) -> None:
        start, self._press = self._press, None
        x, y = self.plotter.iren.interactor.GetEventPosition()
        if start is None or abs(x - start[0]) > CLICK_PX or abs(y - start[1]) > CLICK_PX:
            return  # a drag: the camera moved
        p = self.pick(x, y)
        if self.pick_mode == "datum":  # a datum hole: a click in its opening (no surface there) picks it too
            self.datumPicked.emit(p, (x, y))
            return
        if p is None:
            return
        mode = self.pick_mode
        if mode == "probe":
            self.pointPicked.emit(p)
        elif self._section_first is None:
            self._section_first = p
            self.hint.setText(HINTS[mode + "2"])
        else:
            first, self._section_first = self._section_first, None
            self.hint.setText(HINTS[mode])
            if mode == "section":
                self.sectionPicked.emit(first, p)
            else:
                self._remove("measure", "measure_labels")
                d = draw_measure(self.plotter, first, p)
                self.render()
                self.distanceMeasured.emit(d, first, p)

    def pick(self, x: int, y: int) -> Optional[np.ndarray]:
        """The point of the registered scan (else the CAD) under display pixel
        ``(x, y)`` (VTK's origin: bottom left), or None."""
        return pick_point(self.plotter, x, y)

    def display_position(self, point: Sequence[float]) -> tuple[float, float]:
        """Widget pixel (x, y from the top left) of a 3D point (for tests and hints)."""
        return display_position(self.plotter, point)

    # ------------------------------------------------------------------ probe, callouts, sections
    def show_probe(self, probe: Optional[dict]) -> None:
        """Mark the probed point (None: no marker)."""
        self._remove("probe")
        draw_probe(self.plotter, probe)
        self.render()

    def show_callouts(self, callouts: list[dict]) -> None:
        """The pinned callouts as numbered labels."""
        self._remove("callouts")
        draw_callouts(self.plotter, callouts)
        self.render()

    def show_sections(self, sections: list) -> None:
        """The section planes' traces on the CAD."""
        self._remove("sections", "sections_labels")
        draw_sections(self.plotter, sections)
        self.render()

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
        self.exclusion.set_visible(bar_visible)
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

    def view_front(self) -> None:
        self.plotter.view_xz(render=False)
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
        draw_focus(self.plotter, center, radius)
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
