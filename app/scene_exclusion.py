"""Excluded vertices in the 3D view
================================

:class:`ExclusionLayer` draws, over the part, the scan vertices an inspection
left out (clutter found by :mod:`bofr_core.isolate`, and those excluded by
hand), grey in the colour scale's *excluded* colour, and the vertices the
user has selected by hand (purple dots, applied at the next run); it turns a
box or a lasso on the screen into input vertex indices. :class:`RegionSelector`
draws the rubber band (a box, or a free-form lasso polygon drawn while
dragging): in the view's *exclude* mode it takes the left button from VTK
(no camera rotation; right drag and the wheel still zoom, middle drag pans)
and reports the region dragged.

A region selects *through* the part, every vertex whose projection falls in
it (CloudCompare's segmentation tool does the same): a sheet seen from above
loses exactly what is under the box or inside the lasso. Indices are those of the scan as read
(input order), what :attr:`~bofr_core.pipeline.InspectionSettings.exclude_vertices`
takes; vertices left out automatically cannot be given back by hand.
"""
from __future__ import annotations

from typing import Any, Optional

import numpy as np
import pyvista as pv
from PySide6.QtCore import QEvent, QObject, QPoint, QRect, QSize, Qt, QTimer, Signal
from PySide6.QtWidgets import QRubberBand, QWidget

from bofr_core.isolate import USER
from bofr_core.mesh import Mesh

EXCLUDED_COLOR_FALLBACK = (158, 158, 158)
MANUAL_COLOR = "#7b2cbf"
#: Smallest box (widget pixels) that selects: a plain click selects nothing.
MIN_BOX_PX = 3
SHAPES = ("box", "lasso")
LASSO_COLOR = "#00a5d4"
#: A lasso point is recorded once the mouse moved this far (widget pixels) from the last one.
LASSO_STEP_PX = 2.0
LASSO_MAX_POINTS = 4000


def inside_polygon(xy: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Which points ``xy`` (n, 2) lie inside the closed ``polygon`` (k, 2),
    even-odd rule (a self-crossing lasso selects what it encloses an odd number
    of times, as a drawing program fills it); shape (n,) bool."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    poly = np.asarray(polygon, float).reshape(-1, 2)
    inside = np.zeros(len(xy), bool)
    if len(poly) < 3 or not len(xy):
        return inside
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    cand = np.flatnonzero((xy[:, 0] >= lo[0]) & (xy[:, 0] <= hi[0]) & (xy[:, 1] >= lo[1]) & (xy[:, 1] <= hi[1]))
    order = cand[np.argsort(xy[cand, 1], kind="stable")]
    ys = xy[order, 1]
    odd = np.zeros(len(xy), bool)
    for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0)):
        if y0 == y1:
            continue  # a horizontal edge never crosses the ray along +x
        # the points the ray along +x from them may cross this edge: min(y0, y1) <= y < max(y0, y1)
        i = order[np.searchsorted(ys, min(y0, y1), "left"):np.searchsorted(ys, max(y0, y1), "left")]
        xc = x0 + (xy[i, 1] - y0) * (x1 - x0) / (y1 - y0)
        odd[i] ^= xy[i, 0] < xc
    return odd


def project_points(plotter: Any, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Widget pixels (x, y from the top left), shape (n, 2), and normalised
    depth (in front of the camera and inside its clipping range: -1..1), shape
    (n,), of 3D points (n, 3); the same mapping as VTK's WorldToDisplay."""
    ren = plotter.renderer
    m = ren.GetActiveCamera().GetCompositeProjectionTransformMatrix(ren.GetTiledAspectRatio(), -1, 1)
    mat = np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])
    p = np.asarray(points, dtype=float)
    h = np.c_[p, np.ones(len(p))] @ mat.T
    with np.errstate(divide="ignore", invalid="ignore"):
        view = h[:, :3] / h[:, 3:4]
    w, hgt = ren.GetRenderWindow().GetSize()
    vx0, vy0, vx1, vy1 = ren.GetViewport()
    dx = (view[:, 0] + 1.0) * 0.5 * w * (vx1 - vx0) + w * vx0
    dy = (view[:, 1] + 1.0) * 0.5 * hgt * (vy1 - vy0) + hgt * vy0
    ratio = plotter.devicePixelRatioF() or 1.0
    return np.c_[dx / ratio, plotter.height() - 1 - dy / ratio], view[:, 2]


def input_frame(insp: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every vertex of the scan as read, where the view shows it (the part
    registered, the rest placed by the rigid alignment), with its faces and the
    reason it was left out (0: the part; :data:`bofr_core.isolate.REASONS`):
    shapes (n, 3), (f, 3), (n,)."""
    from bofr_core.scan_part import registered_output

    mesh, _ = registered_output(insp, {})
    iso = getattr(insp, "isolation", None)
    if iso is None or getattr(insp, "input_scan", None) is None or not iso.n_excluded:
        reason = np.zeros(mesh.n_vertices, np.int8)
    else:
        reason = np.asarray(iso.reason, np.int8)
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces), reason


class RegionSelector(QObject):
    """A rubber band over ``widget`` (a pyvista Qt plotter) while enabled: a
    box, or a lasso (``shape``) drawn into the 3D view while dragging.

    Signals
    -------
    selected(object, bool)
        The region dragged -- a ``QRect`` (widget pixels) for a box, the lasso
        polygon (k, 2) float widget pixels (x, y from the top left) -- and
        whether Ctrl was held (give back).
    """

    selected = Signal(object, bool)

    def __init__(self, widget: QWidget) -> None:
        super().__init__(widget)
        self.widget = widget
        self.band = QRubberBand(QRubberBand.Shape.Rectangle, widget)
        self.enabled = False
        self.shape = "box"
        self._origin: Optional[QPoint] = None
        self._remove = False
        self.lasso: list[tuple[float, float]] = []  # the lasso being drawn, widget pixels
        self.trace: Any = None  # its 2D actor in the view while dragging
        self._render = QTimer(self)  # one render per event-loop turn while the lasso grows
        self._render.setSingleShot(True)
        self._render.setInterval(0)
        self._render.timeout.connect(self._render_now)
        widget.installEventFilter(self)

    def set_enabled(self, on: bool) -> None:
        self.enabled = bool(on)
        self._origin = None
        self.band.hide()
        self._end_lasso()

    def set_shape(self, shape: str) -> None:
        """``"box"`` or ``"lasso"`` (a drag under way is dropped)."""
        if shape not in SHAPES:
            raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
        self.shape = shape
        self.set_enabled(self.enabled)

    def eventFilter(self, obj: QObject, ev: QEvent) -> bool:  # noqa: N802 (Qt)
        if not self.enabled or obj is not self.widget:
            return False
        t = ev.type()
        left = getattr(ev, "button", lambda: None)() == Qt.MouseButton.LeftButton
        if t == QEvent.Type.MouseButtonPress and left:
            self._origin = ev.position().toPoint()
            self._remove = bool(ev.modifiers() & Qt.KeyboardModifier.ControlModifier)
            if self.shape == "lasso":
                self._start_lasso(ev.position())
            else:
                self.band.setGeometry(QRect(self._origin, QSize()))
                self.band.show()
            return True
        if t == QEvent.Type.MouseMove and self._origin is not None:
            if self.shape == "lasso":
                self._grow_lasso(ev.position())
            else:
                self.band.setGeometry(QRect(self._origin, ev.position().toPoint()).normalized())
            return True
        if t == QEvent.Type.MouseButtonRelease and left and self._origin is not None:
            end = ev.position().toPoint()
            rect = QRect(self._origin, end).normalized()
            self._origin = None
            self.band.hide()
            if self.shape == "lasso":
                self._grow_lasso(ev.position())
                poly = np.array(self.lasso, float)
                self._end_lasso()
                if len(poly) >= 3 and np.ptp(poly[:, 0]) >= MIN_BOX_PX and np.ptp(poly[:, 1]) >= MIN_BOX_PX:
                    self.selected.emit(poly, self._remove)
            elif rect.width() >= MIN_BOX_PX and rect.height() >= MIN_BOX_PX:
                self.selected.emit(rect, self._remove)
            return True
        return t in (QEvent.Type.MouseButtonRelease, QEvent.Type.MouseButtonDblClick) and left

    # ------------------------------------------------------------------ the lasso drawn in the view
    def _start_lasso(self, pos: Any) -> None:
        from vtkmodules.vtkCommonCore import vtkPoints
        from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
        from vtkmodules.vtkRenderingCore import vtkActor2D, vtkPolyDataMapper2D

        self._end_lasso()
        self.lasso = [(float(pos.x()), float(pos.y()))]
        poly = vtkPolyData()
        poly.SetPoints(vtkPoints())
        poly.SetLines(vtkCellArray())
        mapper = vtkPolyDataMapper2D()
        mapper.SetInputData(poly)
        actor = vtkActor2D()
        actor.SetMapper(mapper)
        actor.GetProperty().SetColor(*[int(LASSO_COLOR[i:i + 2], 16) / 255.0 for i in (1, 3, 5)])
        actor.GetProperty().SetLineWidth(2.0)
        self.trace = actor
        self.widget.renderer.AddViewProp(actor)
        self._update_trace()

    def _grow_lasso(self, pos: Any) -> None:
        p = (float(pos.x()), float(pos.y()))
        last = self.lasso[-1] if self.lasso else None
        if last is not None and np.hypot(p[0] - last[0], p[1] - last[1]) < LASSO_STEP_PX:
            return
        if len(self.lasso) < LASSO_MAX_POINTS:
            self.lasso.append(p)
            self._update_trace()

    def display_points(self) -> np.ndarray:
        """The lasso in VTK display pixels (origin bottom left), shape (k, 2)."""
        r = self.widget.devicePixelRatioF() or 1.0
        xy = np.array(self.lasso, float).reshape(-1, 2)
        return np.c_[xy[:, 0] * r, (self.widget.height() - 1 - xy[:, 1]) * r]

    def _update_trace(self) -> None:
        """The polyline drawn so far, closed back to its start (what will be selected)."""
        from vtkmodules.vtkCommonCore import vtkPoints
        from vtkmodules.vtkCommonDataModel import vtkCellArray

        if self.trace is None:
            return
        d = self.display_points()
        pts = vtkPoints()
        for x, y in d:
            pts.InsertNextPoint(float(x), float(y), 0.0)
        lines = vtkCellArray()
        k = len(d)
        if k >= 2:
            lines.InsertNextCell(k + 1)
            for i in list(range(k)) + [0]:
                lines.InsertCellPoint(i)
        poly = self.trace.GetMapper().GetInput()
        poly.SetPoints(pts)
        poly.SetLines(lines)
        poly.Modified()
        self._render.start()

    def _end_lasso(self) -> None:
        self.lasso = []
        if self.trace is not None:
            self.widget.renderer.RemoveViewProp(self.trace)
            self.trace = None
            self._render.start()

    def _render_now(self) -> None:
        # the view's renders are suppressed between its own (pyvista); the lasso renders the window itself
        ren_win = getattr(self.widget, "ren_win", None)
        if ren_win is not None and not getattr(self.widget, "_closed", False):
            ren_win.Render()


BoxSelector = RegionSelector  # the name it had when it drew boxes only


class ExclusionLayer:
    """The excluded and hand-selected vertices of what the view shows (a
    plain helper of :class:`app.scene_view.SceneView`: it draws, the view renders)."""

    def __init__(self, plotter: Any) -> None:
        self.plotter = plotter
        self.positions = np.zeros((0, 3))
        self.faces = np.zeros((0, 3), np.int64)
        self.reason = np.zeros(0, np.int8)
        self._scan: Optional[np.ndarray] = None
        self.manual: np.ndarray = np.zeros(0, np.int64)
        self.color: tuple = EXCLUDED_COLOR_FALLBACK

    # ------------------------------------------------------------------ what is shown
    def set_scan(self, mesh: Optional[Mesh]) -> None:
        """The free-state scan as read (before an inspection: selected in the scanner's frame)."""
        self._scan = None if mesh is None else np.asarray(mesh.vertices, float)

    def set_member(self, insp: Any) -> None:
        """The shown inspection (None: back to the scan as read); draws its excluded vertices."""
        if insp is None:
            v = self._scan if self._scan is not None else np.zeros((0, 3))
            self.positions, self.faces, self.reason = v, np.zeros((0, 3), np.int64), np.zeros(len(v), np.int8)
        else:
            self.positions, self.faces, self.reason = input_frame(insp)
        self.draw()

    @property
    def n_input(self) -> int:
        return len(self.positions)

    def draw(self) -> None:
        """The ``excluded`` actor (grey surface, loose vertices as points) and the ``manual`` dots."""
        for name in ("excluded", "manual"):
            if name in self.plotter.actors:
                self.plotter.remove_actor(name, render=False)
        out = self.reason != 0
        if out.any():
            touched = out[self.faces].any(axis=1) if len(self.faces) else np.zeros(0, bool)
            on_face = np.zeros(len(out), bool)
            on_face[self.faces[touched].ravel()] = True
            loose = np.flatnonzero(out & ~on_face)
            cells = {}
            if touched.any():
                cells["faces"] = np.c_[np.full(int(touched.sum()), 3), self.faces[touched]].ravel()
            if loose.size:
                cells["verts"] = np.c_[np.ones(len(loose), np.int64), loose].ravel()
            poly = pv.PolyData(self.positions, **cells)
            self.plotter.add_mesh(poly, name="excluded", color=[c / 255.0 for c in self.color], point_size=4,
                                  smooth_shading=True, pickable=False, render=False, reset_camera=False)
        ids = self.manual[self.manual < self.n_input]
        if ids.size:
            self.plotter.add_mesh(pv.PolyData(self.positions[ids]), name="manual", color=MANUAL_COLOR, point_size=3,
                                  pickable=False, render=False, reset_camera=False)

    def show_manual(self, ids: Any) -> None:
        """The vertices selected by hand (input indices)."""
        self.manual = np.asarray(sorted(int(i) for i in ids), np.int64)
        self.draw()

    def set_visible(self, on: bool) -> None:
        a = self.plotter.actors.get("excluded")
        if a is not None:
            a.SetVisibility(bool(on))

    # ------------------------------------------------------------------ selection
    def in_box(self, rect: QRect) -> np.ndarray:
        """Input indices of the vertices shown inside ``rect`` (widget pixels), ascending."""
        if not self.n_input:
            return np.zeros(0, np.int64)
        xy, depth = project_points(self.plotter, self.positions)
        inside = ((xy[:, 0] >= rect.left()) & (xy[:, 0] <= rect.right()) & (xy[:, 1] >= rect.top())
                  & (xy[:, 1] <= rect.bottom()) & (np.abs(depth) <= 1.0))
        return np.flatnonzero(inside)

    def in_lasso(self, polygon: np.ndarray) -> np.ndarray:
        """Input indices of the vertices shown inside the closed ``polygon``
        (k, 2) widget pixels, ascending."""
        if not self.n_input:
            return np.zeros(0, np.int64)
        xy, depth = project_points(self.plotter, self.positions)
        return np.flatnonzero(inside_polygon(xy, polygon) & (np.abs(depth) <= 1.0))

    def in_region(self, region: Any) -> np.ndarray:
        """:meth:`in_box` of a ``QRect``, else :meth:`in_lasso` of a polygon."""
        return self.in_box(region) if isinstance(region, QRect) else self.in_lasso(region)

    def selectable(self, ids: np.ndarray) -> np.ndarray:
        """Of ``ids``, those a user may exclude: the part's and those already excluded by hand."""
        ids = np.asarray(ids, np.int64)
        if not len(self.reason):
            return ids
        r = self.reason[ids]
        return ids[(r == 0) | (r == USER)]
