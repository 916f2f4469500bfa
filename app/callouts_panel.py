"""Probe readout and callouts
==========================

What a click on the part reads (coordinates, deviation, strain, the nearest
defect region, hole and contour zone), the button that pins it as a
numbered callout, and the table of callouts (double-click a name to edit
it; Delete removes the selected one). The widget shows what the
annotations model computed and sends the user's edits back as signals.
"""
from __future__ import annotations

from typing import Any, Optional

from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (QAbstractItemView, QHBoxLayout, QHeaderView, QLabel, QPushButton, QTableWidget,
                               QTableWidgetItem, QVBoxLayout, QWidget)

from bofr_core.measure.probes import nearest_text

COLUMNS = ("#", "Name", "x (mm)", "y (mm)", "z (mm)", "Deviation (mm)", "Strain", "Nearest")


def readout(p: Optional[dict[str, Any]]) -> str:
    """The probe line shown under the 3D view's click."""
    if p is None:
        return "Click on the part to probe it."
    x, y, z = p["snapped"]
    s = p.get("strain")
    tol = "" if p.get("in_tolerance") is None else ("  within tolerance" if p["in_tolerance"] else
                                                     "  OUT of tolerance")
    text = (f"({x:.3f}, {y:.3f}, {z:.3f}) mm: deviation {p['deviation']:+.4f} mm{tol}, "
            f"strain {'n/a' if s is None else f'{s:.2e}'}")
    near = nearest_text(p)
    text += f"; {near}" if near else ""
    if p.get("warning"):
        text += f" ({p['warning']})"
    return text


class CalloutsPanel(QWidget):
    """Probe readout, Add callout, and the callouts table."""

    addRequested = Signal()
    renamed = Signal(int, str)
    deleteRequested = Signal(int)

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self._filling = False
        self.readout = QLabel(readout(None))
        self.readout.setWordWrap(True)
        self.readout.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.add = QPushButton("Add callout")
        self.add.setToolTip("Pin the probed point as a numbered label on the part (saved with the session and "
                            "drawn on the report's maps)")
        self.add.setEnabled(False)
        self.delete = QPushButton("Delete")
        self.delete.setToolTip("Remove the selected callout")
        self.table = QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(COLUMNS)
        self.table.setToolTip("Pinned callouts: double-click a name to rename it")
        self.table.setSelectionBehavior(QAbstractItemView.SelectionBehavior.SelectRows)
        self.table.setSelectionMode(QAbstractItemView.SelectionMode.SingleSelection)
        self.table.verticalHeader().setVisible(False)
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.table.horizontalHeader().setStretchLastSection(True)
        top = QHBoxLayout()
        top.addWidget(self.readout, 1)
        top.addWidget(self.add)
        top.addWidget(self.delete)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(top)
        lay.addWidget(self.table, 1)
        self.add.clicked.connect(self.addRequested)
        self.delete.clicked.connect(self._delete)
        self.table.itemChanged.connect(self._item_changed)

    def show_probe(self, p: Optional[dict[str, Any]]) -> None:
        self.readout.setText(readout(p))
        self.add.setEnabled(p is not None)

    def set_callouts(self, callouts: list[dict[str, Any]]) -> None:
        self._filling = True
        try:
            self.table.setRowCount(len(callouts))
            for i, c in enumerate(callouts):
                pt = c.get("snapped") or c["point"]
                dev, st = c.get("deviation"), c.get("strain")
                cells = [str(i + 1), c["name"], *(f"{v:.3f}" for v in pt),
                         "" if dev is None else f"{dev:+.4f}", "" if st is None else f"{st:.2e}", nearest_text(c)]
                for j, text in enumerate(cells):
                    item = QTableWidgetItem(text)
                    flags = Qt.ItemFlag.ItemIsSelectable | Qt.ItemFlag.ItemIsEnabled
                    if j == 1:
                        flags |= Qt.ItemFlag.ItemIsEditable
                    item.setFlags(flags)
                    if j != 1 and j != 7:
                        item.setTextAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
                    self.table.setItem(i, j, item)
        finally:
            self._filling = False

    def _item_changed(self, item: QTableWidgetItem) -> None:
        if not self._filling and item.column() == 1:
            self.renamed.emit(item.row(), item.text())

    def _delete(self) -> None:
        rows = sorted({i.row() for i in self.table.selectedItems()})
        if rows:
            self.deleteRequested.emit(rows[0])
