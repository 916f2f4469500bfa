"""Batch view
==========

The parts of a finished batch folder (written by ``bofr batch``, read with
:func:`bofr_core.batch.load_batch`): serial, verdict, status, wall time and
why a part failed, one row each, PASS green and FAIL red. Opening a part
(double-click, Enter or *Open part*) asks the main window to reopen its saved
session (:func:`bofr_core.session.load_inspection`), so it is inspected with
every tool of the window. *Run batch...* asks for the dialog of
:mod:`app.batch_run`, which runs ``bofr batch`` in a child process and shows
its folder here when it ends, with its exit status (:meth:`BatchView.show_run_status`).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Optional

from PySide6.QtCore import Qt, Signal
from PySide6.QtGui import QBrush, QColor, QKeyEvent
from PySide6.QtWidgets import (QAbstractItemView, QHBoxLayout, QHeaderView, QLabel, QPushButton, QTableWidget,
                               QTableWidgetItem, QVBoxLayout, QWidget)

from bofr_core.errors import InputError

COLUMNS = ("Serial", "Verdict", "Status", "Time (s)", "Method", "Why")
VERDICT_COLORS = {"PASS": QColor(20, 130, 40), "FAIL": QColor(200, 30, 30), "ERROR": QColor(130, 90, 0)}


def part_folder(folder: Path, part: Any) -> Optional[Path]:
    """The saved session of ``part`` of the batch in ``folder``: its recorded folder, else
    ``<folder>/<serial>`` (a batch folder moved or copied); None when neither holds a complete inspection."""
    from bofr_core.batch import load_result
    from bofr_core.batch.parts import serial_dir

    for p in (Path(part.outdir), Path(folder) / serial_dir(part.serial)):
        if load_result(p) is not None:
            return p
    return None


class BatchView(QWidget):
    """The parts of a batch folder.

    Signals
    -------
    browseRequested()
        The user wants to choose a batch folder.
    runRequested()
        The user wants to run a new batch (the dialog of :mod:`app.batch_run`).
    openRequested(str)
        Reopen this part's session folder.
    error(str, str)
        Title and message of a folder that is not a batch.
    """

    browseRequested = Signal()
    runRequested = Signal()
    openRequested = Signal(str)
    error = Signal(str, str)

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.batch: Any = None  # bofr_core.batch.BatchResult
        self.folder: Optional[Path] = None  # where it is now (its outdir: where it was written)
        self.browse = QPushButton("Open batch folder...")
        self.browse.setToolTip("Choose a folder written by 'bofr batch' (it holds batch.json and summary.csv)")
        self.browse.clicked.connect(self.browseRequested)
        self.run_batch = QPushButton("Run batch...")
        self.run_batch.setToolTip("Inspect many scans of one part against one CAD with the shown settings "
                                  "(bofr batch, in a separate process), then list them here")
        self.run_batch.clicked.connect(self.runRequested)
        self.open_part = QPushButton("Open part")
        self.open_part.setToolTip("Reopen the selected part's inspection in the window (no recomputation); "
                                  "double-click a row does the same")
        self.open_part.setEnabled(False)
        self.open_part.clicked.connect(self._open_selected)
        self.summary = QLabel("<i>no batch: open a batch folder</i>")
        self.summary.setWordWrap(True)
        self.run_status = QLabel("")  # how the last batch run from the window ended (exit status)
        self.run_status.setWordWrap(True)
        self.run_status.setVisible(False)
        self.table = QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(COLUMNS)
        self.table.setToolTip("The batch's parts: double-click (or Enter) opens one")
        self.table.setSelectionBehavior(QAbstractItemView.SelectionBehavior.SelectRows)
        self.table.setSelectionMode(QAbstractItemView.SelectionMode.SingleSelection)
        self.table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.verticalHeader().setVisible(False)
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.table.horizontalHeader().setStretchLastSection(True)
        self.table.itemSelectionChanged.connect(self._selection_changed)
        self.table.cellDoubleClicked.connect(lambda row, _col: self.open_row(row))
        self.table.installEventFilter(self)
        top = QHBoxLayout()
        top.addWidget(self.browse)
        top.addWidget(self.run_batch)
        top.addWidget(self.open_part)
        top.addStretch(1)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(top)
        lay.addWidget(self.run_status)
        lay.addWidget(self.summary)
        lay.addWidget(self.table, 1)

    # ------------------------------------------------------------------ loading
    def load(self, folder: str | Path) -> bool:
        """Show the batch in ``folder``; False (with an ``error``) if it is not one."""
        from bofr_core.batch import load_batch

        try:
            batch = load_batch(folder)
        except InputError as exc:
            self.error.emit("Open batch", str(exc))
            return False
        self.batch, self.folder = batch, Path(folder).resolve()
        self._fill()
        return True

    def _fill(self) -> None:
        b = self.batch
        parts, n = b.parts, b.counts()
        self.summary.setText(f"<b>{self.folder.name}</b>: {len(parts)} parts of {Path(b.cad).name}, "
                             f"{n['passed']} PASS, {n['failed']} FAIL, {n['not_inspected']} not inspected "
                             f"(tolerance {b.tolerance:g} mm)")
        self.table.setRowCount(len(parts))
        for i, p in enumerate(parts):
            why = p.error or "; ".join(p.failures)
            cells = [p.serial, p.verdict, p.status, "" if not math.isfinite(p.wall_s) else f"{p.wall_s:.1f}",
                     p.method, why]
            for j, text in enumerate(cells):
                item = QTableWidgetItem(text)
                if j == 1:
                    item.setForeground(QBrush(VERDICT_COLORS.get(p.verdict, QColor(0, 0, 0))))
                if j == 5 and why:
                    item.setToolTip(why)
                self.table.setItem(i, j, item)
        self.table.clearSelection()
        self.open_part.setEnabled(False)

    def show_run_status(self, text: str, ok: bool) -> None:
        """Say how the batch run from the window ended (``ok``: every part inspected)."""
        color = "#148228" if ok else "#b41e1e"
        self.run_status.setText(f'<span style="color:{color}"><b>{text}</b></span>')
        self.run_status.setToolTip(text)
        self.run_status.setVisible(bool(text))

    # ------------------------------------------------------------------ opening a part
    def part_folder(self, row: int) -> Optional[Path]:
        """The session folder of the part in ``row`` (None: it has no inspection to open)."""
        if self.batch is None or not 0 <= row < len(self.batch.parts):
            return None
        return part_folder(self.folder, self.batch.parts[row])

    def open_row(self, row: int) -> None:
        folder = self.part_folder(row)
        if folder is None:
            p = self.batch.parts[row] if self.batch is not None and 0 <= row < len(self.batch.parts) else None
            if p is not None:
                self.error.emit("Open part", f"part {p.serial} has no saved inspection to open"
                                + (f": {p.error}" if p.error else ""))
            return
        self.openRequested.emit(str(folder))

    def selected_row(self) -> int:
        rows = sorted({i.row() for i in self.table.selectedItems()})
        return rows[0] if rows else -1

    def _selection_changed(self) -> None:
        self.open_part.setEnabled(self.part_folder(self.selected_row()) is not None)

    def _open_selected(self) -> None:
        if self.selected_row() >= 0:
            self.open_row(self.selected_row())

    def eventFilter(self, obj, ev) -> bool:  # noqa: N802 (Qt)
        if (obj is self.table and isinstance(ev, QKeyEvent) and ev.type() == QKeyEvent.Type.KeyPress
                and ev.key() in (Qt.Key.Key_Return, Qt.Key.Key_Enter) and self.selected_row() >= 0):
            self.open_row(self.selected_row())
            return True
        return False
