"""Main window
===========

Layout, menus, toolbar, docks and the wiring between the controller's
signals and the widgets. No algorithm and no state beyond what Qt needs: the
session lives in :class:`app.controller.SessionController`.

Central: the warning banner over the 3D view. Left dock: inputs, run, the
excluded vertices, settings. Right docks: the colour scale editor and the
live Pareto front. Bottom docks (tabs): the defects table, the probe readout
with the callouts, the cross-sections, the parts of a batch folder. The
inspector's tools (scale, callouts, sections) live in
:class:`app.annotations.AnnotationsModel` and go into the inspection's
settings when the session is saved or exported.

About 500 lines: the layout, the actions and their wiring stay in one place;
panels, tools and file roles are modules of their own.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

from PySide6.QtCore import QSettings, Qt
from PySide6.QtGui import QAction, QCloseEvent, QDragEnterEvent, QDropEvent, QKeySequence
from PySide6.QtWidgets import (QDockWidget, QFileDialog, QMainWindow, QMessageBox, QScrollArea, QStyle, QVBoxLayout,
                               QWidget)

from bofr_core import __version__
from bofr_core.pipeline import Inspection

from .alignment_panel import AlignmentTool
from .annotations import AnnotationsModel
from .banner import WarningBanner
from .batch_view import BatchView
from .callouts_panel import CalloutsPanel
from .controller import SessionController
from .defects_table import DefectsTable
from .exclusion import ExclusionTool
from .file_roles import (CAD_FILTER, FILTERS, MESH_FILTER, SCAN_FILTER, name_hint, role_for,  # noqa: F401
                         role_hint, tip_qt_buttons)
from .inputs_panel import InputsPanel, RunPanel, dropped_paths
from .pareto_plot import ParetoPlot
from .results import member_summary
from .scale_editor import ScaleEditor
from .scene_view import SceneView
from .section_view import SectionsPanel
from .settings_panel import SettingsPanel

TITLE = "BOFR Inspect"


class MainWindow(QMainWindow):
    """The inspector's whole workflow in one window.

    Parameters
    ----------
    store : QSettings, optional
        Where settings, recent files and the window layout are remembered.
    """

    def __init__(self, store: Optional[QSettings] = None, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.store = store if store is not None else QSettings()
        self.setWindowTitle(TITLE)
        self.setAcceptDrops(True)
        # Deleted (C++ side, on the GUI thread) when closed: never later by Python's
        # garbage collector, which may run on a worker thread.
        self.setAttribute(Qt.WidgetAttribute.WA_DeleteOnClose)
        self.controller = SessionController(self.store, self)
        self._closed = False

        self.scene = SceneView()
        self.banner = WarningBanner()
        central = QWidget()
        cl = QVBoxLayout(central)
        cl.setContentsMargins(0, 0, 0, 0)
        cl.setSpacing(0)
        cl.addWidget(self.banner)
        cl.addWidget(self.scene, 1)
        self.setCentralWidget(central)
        self.inputs, self.run_panel, self.settings_panel = InputsPanel(), RunPanel(), SettingsPanel()
        self.settings_panel.restore(self.store)
        self.exclusion = ExclusionTool(self.scene, self.controller, self)
        self.alignment = AlignmentTool(self.scene, self.controller, self.settings_panel.alignment, self)
        left = QWidget()
        ll = QVBoxLayout(left)
        ll.setContentsMargins(2, 2, 2, 2)
        for w in (self.inputs, self.run_panel, self.exclusion.panel, self.settings_panel):
            ll.addWidget(w)
        scroll = QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setWidget(left)
        scroll.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        scroll.setMinimumWidth(left.minimumSizeHint().width() + scroll.verticalScrollBar().sizeHint().width() + 6)
        self.pareto = ParetoPlot()
        self.defects = DefectsTable()
        self.annotations = AnnotationsModel(self)
        self.scale_editor = ScaleEditor()
        self.callouts = CalloutsPanel()
        self.sections = SectionsPanel()
        self.batch = BatchView()
        self._load_annotations = False
        self.docks = {
            "inspection": self._dock("Inspection", scroll, Qt.DockWidgetArea.LeftDockWidgetArea),
            "scale": self._dock("Colour scale", self.scale_editor, Qt.DockWidgetArea.RightDockWidgetArea),
            "pareto": self._dock("Pareto front", self.pareto, Qt.DockWidgetArea.RightDockWidgetArea),
            "defects": self._dock("Defects", self.defects, Qt.DockWidgetArea.BottomDockWidgetArea),
            "callouts": self._dock("Probe and callouts", self.callouts, Qt.DockWidgetArea.BottomDockWidgetArea),
            "sections": self._dock("Sections", self.sections, Qt.DockWidgetArea.BottomDockWidgetArea),
            "batch": self._dock("Batch", self.batch, Qt.DockWidgetArea.BottomDockWidgetArea),
        }
        self.tabifyDockWidget(self.docks["defects"], self.docks["callouts"])
        self.tabifyDockWidget(self.docks["callouts"], self.docks["sections"])
        self.tabifyDockWidget(self.docks["sections"], self.docks["batch"])
        self.docks["defects"].raise_()
        self._make_actions()
        self._make_menus()
        self._wire()
        from .batch_run import install_batch_run  # File > Run batch...: runs bofr batch in a child process
        install_batch_run(self)
        self.resize(1500, 950)
        self.resizeDocks([self.docks["inspection"], self.docks["pareto"]], [370, 440], Qt.Orientation.Horizontal)
        self.resizeDocks([self.docks["defects"]], [230], Qt.Orientation.Vertical)
        self.resizeDocks([self.docks["scale"], self.docks["pareto"]], [170, 520], Qt.Orientation.Vertical)
        geo = self.store.value("window/geometry")
        if geo is not None:
            self.restoreGeometry(geo)
        self.statusBar().showMessage("Open a CAD and a SCAN (File menu, toolbar or drag and drop), "
                                     "or Help > Open demo case")
        self._update_actions()
        tip_qt_buttons(self)  # every control says what it does, Qt's own buttons too

    def _dock(self, title: str, widget: QWidget, area: Qt.DockWidgetArea) -> QDockWidget:
        d = QDockWidget(title, self)
        d.setObjectName(f"dock_{title.replace(' ', '_').lower()}")
        d.setWidget(widget)
        self.addDockWidget(area, d)
        return d

    # ------------------------------------------------------------------ actions and menus
    def _action(self, text: str, slot, shortcut=None, tip: str = "", icon=None) -> QAction:
        a = QAction(text, self)
        if shortcut is not None:
            a.setShortcut(QKeySequence(shortcut))
        if tip:
            a.setToolTip(tip)
            a.setStatusTip(tip)
        if icon is not None:
            a.setIcon(self.style().standardIcon(icon))
        a.triggered.connect(lambda _=False: slot())
        return a

    def _make_actions(self) -> None:
        sp = QStyle.StandardPixmap
        c = self.controller
        self.actions = {
            "open_cad": self._action("Open &CAD...", lambda: self.ask_open("cad"), QKeySequence.StandardKey.Open,
                                     "Open the nominal CAD mesh", sp.SP_DialogOpenButton),
            "open_scan": self._action("Open &SCAN...", lambda: self.ask_open("scan"), "Ctrl+Shift+O",
                                      "Open the free-state scan mesh", sp.SP_FileDialogStart),
            "open_session": self._action("Open session...", self.ask_open_session, None,
                                         "Reopen a saved inspection folder without recomputing"),
            "open_batch": self._action("Open &batch folder...", self.ask_open_batch, "Ctrl+B",
                                       "List the parts of a folder written by 'bofr batch' with their verdicts; "
                                       "open one to inspect it"),
            "save_session": self._action("Save session...", self.ask_save_session, QKeySequence.StandardKey.Save,
                                         "Save the inspection (registered.ply, result.json, members.npz) to a "
                                         "folder", sp.SP_DialogSaveButton),
            "export_mesh": self._action("Export registered mesh...", self.ask_export_mesh, None,
                                        "Write the registered scan as PLY (with deviation and strain) or STL"),
            "export_json": self._action("Export result.json...", self.ask_export_json, None,
                                        "Write the inspection's result document (JSON, mm)"),
            "export_report": self._action("Export report...", self.ask_export_report, None,
                                          "Write the inspection report (PDF, HTML, CSV) to a folder"),
            "screenshot": self._action("Save 3D screenshot...", self.ask_screenshot, "Ctrl+P",
                                       "Save the 3D view as a PNG image", sp.SP_DesktopIcon),
            "quit": self._action("&Quit", self.close, QKeySequence.StandardKey.Quit),
            "run": self._action("&Run inspection", self.run, "F5", "Start the inspection with the shown settings",
                                sp.SP_MediaPlay),
            "cancel": self._action("&Cancel", c.cancel_run, "Esc", "Stop the search, keep what was computed",
                                   sp.SP_MediaStop),
            "accept": self._action("&Accept recommended", c.accept_recommended, "Ctrl+R",
                                   "Show the search's recommended member again", sp.SP_DialogApplyButton),
            "defaults": self._action("Reset settings to defaults", self.settings_panel.reset_defaults),
            "top": self._action("Top view", self.scene.view_top, "Ctrl+1", "View from above, along -Z (Ctrl+1)"),
            "iso": self._action("Isometric view", self.scene.view_iso, "Ctrl+2", "Isometric view (Ctrl+2)"),
            "front": self._action("Front view", self.scene.view_front, "Ctrl+3",
                                  "View from the front, along +Y (Ctrl+3)"),
            "reset_camera": self._action("Fit to view", self.scene.reset_camera, "Ctrl+0",
                                         "Fit every shown mesh in the view (Ctrl+0)"),
            "measure": self._action("Measure distance", self.scene.measure.toggle, "Ctrl+M",
                                    "Measure the distance between two points clicked on the part (Ctrl+M)"),
            "exclude": self._action("Exclude vertices (box)", self.scene.exclude.toggle, "Ctrl+E",
                                    "Drag boxes over scan vertices to leave them out of the next run (Ctrl+E)"),
            "demo": self._action("Open &demo case", c.open_demo, None, "Open the bundled demo CAD and SCAN"),
            "about": self._action("About BOFR Inspect", self.about),
        }
        if not c.report_available():
            self.actions["export_report"].setToolTip("The report renderer (bofr_report) is not installed in "
                                                     "this version")
        if not c.session_reopen_available():
            self.actions["open_session"].setToolTip("This core cannot reopen sessions yet "
                                                    "(bofr_core.session.load_inspection is missing)")

    def _make_menus(self) -> None:
        a, mb = self.actions, self.menuBar()
        f = mb.addMenu("&File")
        for k in ("open_cad", "open_scan"):
            f.addAction(a[k])
        self.recent_menu = f.addMenu("Open &recent")
        f.addSeparator()
        for k in ("open_session", "save_session", "open_batch"):
            f.addAction(a[k])
        f.addSeparator()
        for k in ("export_mesh", "export_json", "export_report", "screenshot"):
            f.addAction(a[k])
        f.addSeparator()
        f.addAction(a["quit"])
        r = mb.addMenu("&Run")
        for k in ("run", "cancel", "accept", "defaults"):
            r.addAction(a[k])
        v = mb.addMenu("&View")
        for k in ("top", "front", "iso", "reset_camera"):
            v.addAction(a[k])
        v.addSeparator()
        for k in ("measure", "exclude"):
            v.addAction(a[k])
        v.addSeparator()
        for d in self.docks.values():
            v.addAction(d.toggleViewAction())
        h = mb.addMenu("&Help")
        h.addAction(a["demo"])
        h.addAction(a["about"])
        tb = self.addToolBar("Main")
        tb.setObjectName("toolbar_main")
        for k in ("open_cad", "open_scan", "run", "cancel", "accept", "save_session", "screenshot"):
            tb.addAction(a[k])
        self._fill_recent()

    def _fill_recent(self) -> None:
        self.recent_menu.clear()
        items = self.controller.recent_files()
        for p in items:
            act = self.recent_menu.addAction(p)
            act.triggered.connect(lambda _=False, p=p: self.open_path(Path(p)))
        self.recent_menu.setEnabled(bool(items))

    # ------------------------------------------------------------------ wiring
    def _wire(self) -> None:
        c = self.controller
        c.inputChanged.connect(self._on_input)
        c.inputCleared.connect(self._on_cleared)
        c.busyChanged.connect(lambda _: self._update_actions())
        c.runStarted.connect(self._on_run_started)
        c.runProgress.connect(self.run_panel.progressed)
        c.evaluationAdded.connect(self.pareto.add_evaluation)
        c.runEnded.connect(self.run_panel.ended)
        c.runEnded.connect(lambda _: self._update_actions())
        c.inspectionReady.connect(self._on_inspection)
        c.memberChanged.connect(self._on_member)
        c.recentChanged.connect(self._fill_recent)
        c.error.connect(self.show_error)
        c.status.connect(lambda s: self.statusBar().showMessage(s))
        c.unitsOffered.connect(self.offer_units)
        c.unitsChanged.connect(lambda role, unit: self.inputs.boxes[role].show_units(unit))
        self.pareto.memberSelected.connect(c.select_member)
        self.pareto.acceptRecommended.connect(c.accept_recommended)
        self.defects.locationRequested.connect(self.scene.focus_on)
        self.run_panel.runRequested.connect(self.run)
        self.run_panel.cancelRequested.connect(c.cancel_run)
        self.batch.browseRequested.connect(self.ask_open_batch)
        self.batch.openRequested.connect(self.controller.open_session)
        self.batch.error.connect(self.show_error)
        for box in self.inputs.boxes.values():
            box.openRequested.connect(self.ask_open)
            box.fileDropped.connect(lambda role, p: self.controller.open_input(role, p))
        self._wire_annotations()

    def _wire_annotations(self) -> None:
        m, sc = self.annotations, self.scene
        m.scaleChanged.connect(lambda scale: sc.set_scale(scale))
        m.scaleChanged.connect(self.scale_editor.show_scale)
        m.scaleChanged.connect(self.sections.set_scale)
        m.probeChanged.connect(sc.show_probe)
        m.probeChanged.connect(self.callouts.show_probe)
        m.calloutsChanged.connect(sc.show_callouts)
        m.calloutsChanged.connect(self.callouts.set_callouts)
        m.sectionsChanged.connect(sc.show_sections)
        m.sectionsChanged.connect(self.sections.set_sections)
        m.error.connect(lambda text: self.statusBar().showMessage(text))
        self.scale_editor.specChanged.connect(m.set_scale_spec)
        self.scale_editor.resetRequested.connect(m.reset_scale)
        sc.pointPicked.connect(self._probe)
        sc.sectionPicked.connect(self._section_picked)
        sc.pickModeChanged.connect(self._pick_mode_changed)
        sc.distanceMeasured.connect(lambda d, p1, p2: self.statusBar().showMessage(
            f"distance {d:.3f} mm from ({', '.join(f'{c:.2f}' for c in p1)}) to ({', '.join(f'{c:.2f}' for c in p2)})"))
        self.callouts.addRequested.connect(m.add_callout)
        self.callouts.renamed.connect(m.rename_callout)
        self.callouts.deleteRequested.connect(m.delete_callout)
        self.sections.addRequested.connect(self._add_section)
        self.sections.deleteRequested.connect(m.delete_section)
        self.sections.pickRequested.connect(lambda on: sc.set_pick_mode("section" if on else "probe"))

    def _probe(self, point) -> None:
        if self.annotations.probe_at(point) is not None:
            self.docks["callouts"].raise_()

    def _add_section(self, spec) -> None:
        if self.annotations.add_section(spec) is not None:
            self.docks["sections"].raise_()

    def _section_picked(self, p1, p2) -> None:
        self.scene.set_pick_mode("probe")
        self._add_section({"p1": list(p1), "p2": list(p2)})

    def _pick_mode_changed(self, mode: str) -> None:
        b = self.sections.pick
        b.blockSignals(True)
        b.setChecked(mode == "section")
        b.blockSignals(False)

    def _on_input(self, role: str, mesh, info) -> None:
        self.inputs.boxes[role].show_input(mesh, info)
        self.scene.set_mesh(role, mesh)
        self._update_actions()

    def _on_cleared(self) -> None:
        self.banner.show_inspection(None)
        self.annotations.clear()
        self.scene.clear_member()
        self.defects.clear()
        self.pareto.start(self.settings_panel.current_method())

    def _on_run_started(self, total: int, method: str) -> None:
        from .settings_panel import registrar_parameters

        self.pareto.start(method, total, [p.name for p in registrar_parameters(method) or ()])
        self.run_panel.started(total, method)
        self.defects.clear()
        self._update_actions()

    def _on_inspection(self, insp: Inspection) -> None:
        s = insp.search
        self.pareto.set_result([e.to_dict() for e in s.evaluations], s.pareto, insp.selected,
                               self.controller.recommended, insp.settings.method,
                               [p["name"] for p in getattr(s, "parameters", None) or [] if "name" in p])
        self.setWindowTitle(f"{TITLE} - {insp.scan_info.name} against {insp.cad_info.name}")
        self._load_annotations = True
        self._update_actions()

    def _on_member(self, insp: Inspection) -> None:
        # the scale first, so the map is drawn once, on it; a new inspection brings its saved requests
        self.annotations.set_inspection(insp, load=self._load_annotations)
        if self._load_annotations:
            self.scale_editor.set_spec(self.annotations.scale_spec)
        self._load_annotations = False
        self.scene.show_member(insp)
        self.banner.show_inspection(insp)
        self.defects.set_report(insp.defects.to_dict(), float(insp.settings.tolerance))
        self.pareto.set_selected(insp.selected)
        self.statusBar().showMessage(member_summary(insp))
        self._update_actions()

    def _update_actions(self) -> None:
        c, a = self.controller, self.actions
        has = c.inspection is not None and not c.busy
        a["run"].setEnabled(c.can_run())
        self.run_panel.run_button.setEnabled(c.can_run())
        a["cancel"].setEnabled(c.running)
        self.run_panel.cancel_button.setEnabled(c.running)
        a["accept"].setEnabled(has and c.recommended is not None and c.inspection.selected != c.recommended)
        for k in ("save_session", "export_mesh", "export_json"):
            a[k].setEnabled(has)
        a["export_report"].setEnabled(has and c.report_available())
        a["open_session"].setEnabled(c.session_reopen_available() and not c.busy)
        for k in ("open_cad", "open_scan", "demo", "open_batch"):
            a[k].setEnabled(not c.running)
        self.settings_panel.setEnabled(not c.running)

    # ------------------------------------------------------------------ commands
    def run(self) -> None:
        self.settings_panel.save(self.store)
        self.controller.start_run(self.exclusion.apply_to(self.settings_panel.settings()))

    def open_path(self, path: Path) -> None:
        """Open a recent or dropped file (as CAD or SCAN), session folder or batch folder."""
        if path.is_dir():
            if (path / "batch.json").is_file():
                self.open_batch(path)
            else:
                self.controller.open_session(path)
            return
        empty = [r for r in ("cad", "scan") if self.controller.meshes[r] is None]
        self.controller.open_input(role_for(path, empty), path)

    def _last_dir(self) -> str:
        return str(self.store.value("paths/last_dir", str(Path.home())))

    def _remember_dir(self, p: str) -> None:
        self.store.setValue("paths/last_dir", str(Path(p).parent if Path(p).is_file() else Path(p)))

    def ask_open(self, role: str) -> None:
        p, _ = QFileDialog.getOpenFileName(self, f"Open the {role.upper()}", self._last_dir(), FILTERS[role])
        if p:
            self._remember_dir(p)
            self.controller.open_input(role, p)

    def ask_open_session(self) -> None:
        d = QFileDialog.getExistingDirectory(self, "Open an inspection session folder", self._last_dir())
        if d:
            self._remember_dir(d)
            self.controller.open_session(d)

    def ask_open_batch(self) -> None:
        d = QFileDialog.getExistingDirectory(self, "Open a batch folder (written by bofr batch)", self._last_dir())
        if d:
            self._remember_dir(d)
            self.open_batch(d)

    def open_batch(self, folder) -> None:
        """Show the parts of the batch in ``folder`` in the Batch panel."""
        if self.batch.load(folder):
            self.docks["batch"].show()
            self.docks["batch"].raise_()
            self.statusBar().showMessage(f"batch {folder}: {len(self.batch.batch.parts)} parts; "
                                         "double-click one to open it")

    def ask_save_session(self) -> None:
        d = QFileDialog.getExistingDirectory(self, "Save the inspection session to a folder", self._last_dir())
        if d:
            self._remember_dir(d)
            self.save_session(d)

    def _sync_annotations(self) -> None:
        """Put the scale, callouts and sections into the shown inspection's
        settings, so that result.json, the report and the session keep them."""
        c = self.controller
        if c.inspection is not None and not c.busy:
            c.inspection = self.annotations.annotated(c.inspection)

    def save_session(self, folder) -> None:
        """Save the session with its annotations."""
        self._sync_annotations()
        self.controller.save_session(folder)

    def export(self, kind: str, path) -> None:
        """Export (``registered``, ``result``, ``report``) with the annotations."""
        self._sync_annotations()
        self.controller.export(kind, path)

    def ask_export_mesh(self) -> None:
        p, _ = QFileDialog.getSaveFileName(self, "Export the registered scan", str(Path(self._last_dir()) /
                                           "registered.ply"), "PLY with results (*.ply);;STL (*.stl)")
        if p:
            self.controller.export("registered", p)

    def ask_export_json(self) -> None:
        p, _ = QFileDialog.getSaveFileName(self, "Export result.json", str(Path(self._last_dir()) / "result.json"),
                                           "JSON (*.json)")
        if p:
            self.export("result", p)

    def ask_export_report(self) -> None:
        d = QFileDialog.getExistingDirectory(self, "Write the report to a folder", self._last_dir())
        if d:
            self.export("report", d)

    def ask_screenshot(self) -> None:
        p, _ = QFileDialog.getSaveFileName(self, "Save the 3D view", str(Path(self._last_dir()) / "view.png"),
                                           "PNG (*.png)")
        if p:
            self.scene.screenshot(p if p.lower().endswith(".png") else p + ".png")
            self.statusBar().showMessage(f"wrote {p}")

    def show_error(self, title: str, message: str) -> None:
        QMessageBox.critical(self, title, message)

    def offer_units(self, message: str, cad_unit: Optional[str], scan_unit: Optional[str]) -> None:
        """A run refused because the inputs are in other units: offer to convert them and run again."""
        from .inputs_panel import units_question

        answer = QMessageBox.question(self, "Units of the inputs", units_question(message, cad_unit, scan_unit))
        if answer == QMessageBox.StandardButton.Yes:
            self.controller.convert_and_run(cad_unit, scan_unit)

    def about(self) -> None:
        QMessageBox.about(self, "About BOFR Inspect",
                          f"<b>BOFR Inspect {__version__}</b><p>Fixtureless inspection of compliant parts by "
                          "bi-objective flexible registration (BOFR-2). Units are millimetres.</p>")

    # ------------------------------------------------------------------ drag and drop, close
    def dragEnterEvent(self, event: QDragEnterEvent) -> None:  # noqa: N802 (Qt)
        if dropped_paths(event):
            event.acceptProposedAction()

    def dropEvent(self, event: QDropEvent) -> None:  # noqa: N802 (Qt)
        paths = dropped_paths(event)
        dirs = [p for p in paths if p.is_dir()]
        if dirs:
            self.open_path(dirs[0])
        files = [p for p in paths if p.is_file()][:2]
        if len(files) == 2 and role_hint(files[0]) is None and role_hint(files[1]) is None:
            self.controller.open_input("cad", files[0])  # two anonymous files: CAD then SCAN
            self.controller.open_input("scan", files[1])
        else:
            for p in files:
                self.open_path(p)
        event.acceptProposedAction()

    def closeEvent(self, event: QCloseEvent) -> None:  # noqa: N802 (Qt)
        if self._closed:
            super().closeEvent(event)
            return
        self._closed = True
        self.settings_panel.save(self.store)
        self.store.setValue("window/geometry", self.saveGeometry())
        self.pareto.shutdown()
        self.controller.shutdown()
        self.scene.close_plotter()
        super().closeEvent(event)
