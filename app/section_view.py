"""Cross-section view
==================

The sections of the shown member: a list (add an axis-aligned plane by its
coordinate, or pick two points on the part for the plane through them and
the CAD normal; delete), and a 2D view of the selected one: the CAD profile,
the deviation whiskers along the CAD normal (magnified, coloured on the
map's scale), the magnified scan profile and its min/max. Drawn with
matplotlib's Qt canvas on demand (never while a search streams in).
"""
from __future__ import annotations

from typing import Any, Optional

import numpy as np
from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from PySide6.QtCore import Signal
from PySide6.QtWidgets import (QComboBox, QDoubleSpinBox, QHBoxLayout, QListWidget, QPushButton, QSplitter,
                               QVBoxLayout, QWidget)

from bofr_core.measure.colour_scale import ColourScale, tolerance_scale
from bofr_core.measure.sections import Section


class SectionCanvas(FigureCanvasQTAgg):
    """One section in 2D (u along the profile, w along the CAD normal)."""

    def __init__(self) -> None:
        self.figure = Figure(figsize=(6, 2.6), dpi=90)
        super().__init__(self.figure)
        self.ax = self.figure.add_subplot(1, 1, 1)
        self.section: Optional[Section] = None
        self.whiskers: Optional[LineCollection] = None
        self.draw_count = 0

    def show_section(self, sec: Optional[Section], scale: ColourScale) -> None:
        ax = self.ax
        ax.clear()
        self.section, self.whiskers = sec, None
        if sec is None or sec.s.size == 0:
            ax.text(0.5, 0.5, "no section" if sec is None else f"{sec.name}: the plane does not cut the part",
                    transform=ax.transAxes, ha="center", va="center", color="0.4")
            ax.set_axis_off()
        else:
            ax.set_axis_on()
            v = sec.view()
            ok = sec.measured
            ax.add_collection(LineCollection(v["cad"], colors="black", linewidths=1.4, label="CAD"))
            self.whiskers = LineCollection(v["whiskers"][ok], colors=scale.colours(v["deviation"][ok]) / 255.0,
                                           linewidths=1.2)
            ax.add_collection(self.whiskers)
            ax.plot(v["tips"][:, 0], v["tips"][:, 1], color="#333333", lw=0.9,
                    label=f"scan (deviation ×{v['amplification']:g})")
            for key, e in sec.extremes().items():
                if e is not None:
                    tip = v["whiskers"][e["index"], 1]
                    ax.annotate(f"{key} {e['deviation']:+.3f}", tip, xytext=(0, 7 if key == "max" else -12),
                                textcoords="offset points", ha="center", fontsize=8, fontweight="bold")
                    ax.plot(*tip, "o", color="black", ms=3)
            ax.autoscale_view()
            lo, hi = ax.get_ylim()
            pad = 0.3 * (hi - lo) if hi > lo else 1.0
            ax.set_ylim(lo - pad, hi + pad)
            ax.set_title(f"{sec.name}: {sec.plane.label}", fontsize=9, loc="left")
            ax.set_xlabel("u (mm)", fontsize=8)
            ax.set_ylabel("w (mm)", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.legend(fontsize=7, loc="upper right")
            ax.grid(True, lw=0.3, alpha=0.5)
        self.figure.subplots_adjust(left=0.07, right=0.99, bottom=0.24, top=0.86)
        self.draw_idle()
        self.draw_count += 1


class SectionsPanel(QWidget):
    """The section list with its controls, and the 2D view."""

    addRequested = Signal(object)  # a section request: "x=240"
    pickRequested = Signal(bool)  # pick two points on the part (True) / stop
    deleteRequested = Signal(int)

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.sections: list[Section] = []
        self.scale: ColourScale = tolerance_scale(1.0)
        self.axis = QComboBox()
        for a in "xyz":
            self.axis.addItem(f"{a} =", a)
        self.axis.setToolTip("Axis of the section plane")
        self.value = QDoubleSpinBox()
        self.value.setRange(-1e6, 1e6)
        self.value.setDecimals(3)
        self.value.setSuffix(" mm")
        self.value.setToolTip("Coordinate of the axis-aligned section plane, CAD frame")
        self.add = QPushButton("Add")
        self.add.setToolTip("Add the section plane axis = value")
        self.pick = QPushButton("Pick 2 points")
        self.pick.setCheckable(True)
        self.pick.setToolTip("Click two points on the part: the section runs through them, along the CAD normal")
        self.delete = QPushButton("Delete")
        self.delete.setToolTip("Remove the selected section")
        self.list = QListWidget()
        self.list.setToolTip("The sections of this inspection (saved with the session, one figure each in the report)")
        self.canvas = SectionCanvas()
        self.canvas.setToolTip("The selected section: CAD profile, magnified deviation whiskers along the CAD normal")
        left = QWidget()
        ll = QVBoxLayout(left)
        ll.setContentsMargins(0, 0, 0, 0)
        row = QHBoxLayout()
        for w in (self.axis, self.value, self.add):
            row.addWidget(w)
        ll.addLayout(row)
        row2 = QHBoxLayout()
        row2.addWidget(self.pick)
        row2.addWidget(self.delete)
        ll.addLayout(row2)
        ll.addWidget(self.list, 1)
        split = QSplitter()
        split.addWidget(left)
        split.addWidget(self.canvas)
        split.setStretchFactor(1, 3)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(split)
        self.add.clicked.connect(lambda: self.addRequested.emit(f"{self.axis.currentData()}={self.value.value():g}"))
        self.pick.toggled.connect(self.pickRequested)
        self.delete.clicked.connect(self._delete)
        self.list.currentRowChanged.connect(lambda _: self._draw())

    def set_sections(self, sections: list[Section]) -> None:
        keep = self.list.currentRow()
        if len(sections) > len(self.sections):
            keep = len(sections) - 1  # a new section: show it
        self.sections = list(sections)
        self.list.blockSignals(True)
        self.list.clear()
        for s in self.sections:
            e = s.extremes()
            span = ("" if e["min"] is None else
                    f"  min {e['min']['deviation']:+.3f}, max {e['max']['deviation']:+.3f} mm")
            self.list.addItem(f"{s.name}  {s.plane.label}{span}")
        row = len(self.sections) - 1 if keep < 0 or keep >= len(self.sections) else keep
        self.list.setCurrentRow(row)
        self.list.blockSignals(False)
        self._draw()

    def select(self, row: int) -> None:
        self.list.setCurrentRow(row)

    def set_scale(self, scale: ColourScale) -> None:
        self.scale = scale
        self._draw()

    def current(self) -> Optional[Section]:
        r = self.list.currentRow()
        return self.sections[r] if 0 <= r < len(self.sections) else None

    def _draw(self) -> None:
        self.canvas.show_section(self.current(), self.scale)

    def _delete(self) -> None:
        r = self.list.currentRow()
        if r >= 0:
            self.deleteRequested.emit(r)

    def whisker_colours(self) -> np.ndarray:
        """RGB 0-255 of the drawn whiskers (for tests and screenshots)."""
        w = self.canvas.whiskers
        return np.zeros((0, 3)) if w is None else np.rint(np.asarray(w.get_colors())[:, :3] * 255).astype(int)

    def info(self) -> dict[str, Any]:
        """What the view shows: the section's name and how many whiskers."""
        s = self.current()
        return {"name": None if s is None else s.name,
                "whiskers": 0 if self.canvas.whiskers is None else len(self.canvas.whiskers.get_segments())}
