"""Inputs and run panels
=====================

:class:`InputsPanel`: the CAD and the SCAN as read (name, vertex and triangle
counts, size, validation warnings), each with an Open button and accepting a
dropped file. :class:`RunPanel`: Run / Cancel, the progress bar (evaluation
k of N), elapsed time and ETA.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from PySide6.QtCore import Signal
from PySide6.QtGui import QDragEnterEvent, QDropEvent
from PySide6.QtWidgets import (QGroupBox, QHBoxLayout, QLabel, QProgressBar, QPushButton, QVBoxLayout, QWidget)

from bofr_core.mesh import Mesh


def dropped_paths(event: QDropEvent | QDragEnterEvent) -> list[Path]:
    """Local files and folders carried by a drag."""
    md = event.mimeData()
    if not md.hasUrls():
        return []
    return [Path(u.toLocalFile()) for u in md.urls() if u.isLocalFile() and u.toLocalFile()]


def _stack(owner: QWidget, margins: tuple[int, int, int, int], wide: QWidget, narrow: QWidget,
           *below: QWidget) -> QVBoxLayout:
    """``owner``'s layout: ``wide`` (stretched) beside ``narrow`` on top, then ``below``, one under another."""
    top = QHBoxLayout()
    top.addWidget(wide, 1)
    top.addWidget(narrow)
    lay = QVBoxLayout(owner)
    lay.setContentsMargins(*margins)
    lay.addLayout(top)
    for w in below:
        lay.addWidget(w)
    return lay


def fmt_duration(seconds: Optional[float]) -> str:
    """``'1 min 05 s'``, ``'12.3 s'`` or ``'-'``."""
    if seconds is None or seconds != seconds:
        return "-"
    if seconds >= 60:
        m, s = divmod(int(round(seconds)), 60)
        return f"{m} min {s:02d} s"
    return f"{seconds:.1f} s"


class InputBox(QGroupBox):
    """One input: what was read, its warnings; accepts a dropped file."""

    openRequested = Signal(str)
    fileDropped = Signal(str, str)  # role, path

    def __init__(self, role: str, title: str, parent: Optional[QWidget] = None) -> None:
        super().__init__(title, parent)
        self.role = role
        self.setAcceptDrops(True)
        self.name = QLabel("<i>none: open or drop a mesh file</i>")
        self.name.setWordWrap(True)
        self.stats = QLabel("")
        self.warnings = QLabel("")
        self.warnings.setWordWrap(True)
        self.warnings.setStyleSheet("color: #a35200;")
        self.open_button = QPushButton("Open...")
        kinds = ("a STEP/IGES B-rep or a mesh" if role == "cad" else "a mesh or a point cloud (XYZ, ASC, PTS, TXT, "
                 "PLY without faces)")
        self.open_button.setToolTip(f"Open the {title}: {kinds} (STL, OFF, PLY, OBJ, VTK, VTP; millimetres); "
                                    "or drop the file here")
        self.open_button.clicked.connect(lambda: self.openRequested.emit(self.role))
        self.units = QLabel("")  # shown once the file is read in other units than mm
        self.units.setVisible(False)
        self.unit, self._warns = "mm", []
        _stack(self, (6, 4, 6, 4), self.name, self.open_button, self.stats, self.warnings, self.units)

    def show_units(self, unit: str) -> None:
        """Say that the file is read in ``unit`` (``"mm"``: nothing to say); the reader's
        "is the file in metres?" warning is then answered and no longer shown."""
        self.unit = unit
        self.units.setText(f"read in {UNIT_NAMES.get(unit, unit)}, converted to millimetres for the inspection")
        self.units.setVisible(unit != "mm")
        self._show_warnings()

    def _show_warnings(self) -> None:
        warns = [w for w in self._warns if self.unit == "mm" or "is the file in " not in w]
        self.warnings.setText("\n".join(f"warning: {w}" for w in warns))
        self.warnings.setVisible(bool(warns))

    def show_input(self, mesh: Mesh, info: Any) -> None:
        """Describe a mesh read by ``pipeline.load_mesh``."""
        self.name.setText(f"<b>{info.name}</b>")
        self.name.setToolTip(str(info.path))
        ext = mesh.bounds[1] - mesh.bounds[0]
        self.stats.setText(f"{mesh.n_vertices:,} vertices, {mesh.n_faces:,} triangles\n"
                           f"{ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} mm (diagonal {mesh.size:.1f} mm)")
        self._warns = list((info.validation or {}).get("warnings", []))
        self._show_warnings()

    def dragEnterEvent(self, event: QDragEnterEvent) -> None:  # noqa: N802 (Qt)
        if any(p.is_file() for p in dropped_paths(event)):
            event.acceptProposedAction()

    def dropEvent(self, event: QDropEvent) -> None:  # noqa: N802 (Qt)
        files = [p for p in dropped_paths(event) if p.is_file()]
        if files:
            self.fileDropped.emit(self.role, str(files[0]))
            event.acceptProposedAction()


UNIT_NAMES = {"mm": "millimetres", "m": "metres", "in": "inches"}


def units_question(message: str, cad_unit: Optional[str], scan_unit: Optional[str]) -> str:
    """The question asked when a run was refused for units (:class:`bofr_core.units.UnitsMismatch`):
    ``message`` and "Convert the CAD from metres and run again?"."""
    parts = [f"the {'CAD' if role == 'cad' else 'scan'} from {UNIT_NAMES.get(u, u)}"
             for role, u in (("cad", cad_unit), ("scan", scan_unit)) if u and u != "mm"]
    return f"{message}\n\nConvert {' and '.join(parts)} and run again?"


class InputsPanel(QWidget):
    """The CAD and SCAN boxes."""

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.boxes = {"cad": InputBox("cad", "CAD (nominal)"), "scan": InputBox("scan", "SCAN (free state)")}
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        for b in self.boxes.values():
            lay.addWidget(b)


class RunPanel(QWidget):
    """Run and Cancel, progress bar, elapsed time and ETA."""

    runRequested = Signal()
    cancelRequested = Signal()

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.run_button = QPushButton("Run inspection")
        self.run_button.setToolTip("Search the registration parameters, select a member and identify defects "
                                   "(runs in the background; the window stays usable)")
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setToolTip("Stop the search; the evaluations finished so far are kept and shown")
        self.cancel_button.setEnabled(False)
        self.run_button.clicked.connect(self.runRequested)
        self.cancel_button.clicked.connect(self.cancelRequested)
        self.bar = QProgressBar()
        self.bar.setRange(0, 1)
        self.bar.setValue(0)
        self.bar.setFormat("idle")
        self.detail = QLabel("")
        self.detail.setWordWrap(True)
        _stack(self, (4, 4, 4, 4), self.run_button, self.cancel_button, self.bar, self.detail)

    def started(self, total: int, method: str) -> None:
        self.bar.setRange(0, max(1, int(total)))
        self.bar.setValue(0)
        self.bar.setFormat(f"preparing ({method})")
        self.detail.setText("")
        self.cancel_button.setEnabled(True)
        self.run_button.setEnabled(False)

    def progressed(self, p: dict) -> None:
        """Show a controller progress dict (stage, message, done, total, elapsed, eta)."""
        if p["stage"] == "search" and p.get("total"):
            k, n = int(p["done"]), int(p["total"])
            self.bar.setRange(0, n)
            self.bar.setValue(min(k, n))
            self.bar.setFormat(f"evaluation {k} of {n}")
            self.detail.setText(f"elapsed {fmt_duration(p['elapsed'])}, ETA {fmt_duration(p.get('eta'))}\n"
                                f"{p.get('message', '')}")
        else:
            self.bar.setFormat(f"{p['stage']}: {p.get('message', '')}"[:80])
            self.detail.setText(f"elapsed {fmt_duration(p['elapsed'])}")

    def ended(self, status: str) -> None:
        self.cancel_button.setEnabled(False)
        if status == "finished":
            self.bar.setValue(self.bar.maximum())
        self.bar.setFormat({"finished": "finished", "cancelled": "cancelled: partial result kept",
                            "failed": "failed", "reopened": "session reopened"}.get(status, status))
