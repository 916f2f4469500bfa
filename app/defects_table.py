"""Defects table
=============

The measured features of the shown member, from ``DefectReport.to_dict()``:
holes (position deviation), contour zones (median in-plane profile) and the
Grubbs defect regions (peak surface deviation), each with its deviation and
pass/fail. Selecting a row emits :attr:`DefectsTable.locationRequested` so
the 3D view can point the camera at the feature.
"""
from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np
from PySide6.QtCore import Qt, Signal
from PySide6.QtGui import QBrush, QColor
from PySide6.QtWidgets import QAbstractItemView, QHeaderView, QTreeWidget, QTreeWidgetItem, QVBoxLayout, QWidget

COLUMNS = ("Feature", "Deviation (mm)", "Detail", "Result")
PASS_COLOR, FAIL_COLOR = QColor(20, 130, 40), QColor(200, 30, 30)
ROLE_LOCATION = Qt.ItemDataRole.UserRole + 1


def _num(x: Any) -> Optional[float]:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if np.isfinite(v) else None


def _fmt(x: Any, signed: bool = True) -> str:
    v = _num(x)
    if v is None:
        return "-"
    return f"{v:+.3f}" if signed else f"{v:.3f}"


def _point(x: Any) -> Optional[list[float]]:
    if x is None:
        return None
    a = np.asarray(x, dtype=float).reshape(-1)
    return a.tolist() if a.size == 3 and np.all(np.isfinite(a)) else None


class DefectsTable(QWidget):
    """Tree of holes, contour zones and defect regions.

    Signals
    -------
    locationRequested(object, float)
        Centre ``[x, y, z]`` (mm) and a radius (mm) of the selected feature.
    """

    locationRequested = Signal(object, float)

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.tree = QTreeWidget()
        self.tree.setColumnCount(len(COLUMNS))
        self.tree.setHeaderLabels(list(COLUMNS))
        self.tree.setSelectionMode(QAbstractItemView.SelectionMode.SingleSelection)
        self.tree.setAlternatingRowColors(True)
        self.tree.setRootIsDecorated(True)
        hdr = self.tree.header()
        hdr.setSectionResizeMode(0, QHeaderView.ResizeMode.ResizeToContents)
        hdr.setSectionResizeMode(2, QHeaderView.ResizeMode.Stretch)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.tree)
        self.tree.itemSelectionChanged.connect(self._on_selection)
        self.groups: dict[str, QTreeWidgetItem] = {}
        self.clear()

    # ------------------------------------------------------------------ content
    def clear(self) -> None:
        """No member shown."""
        self.tree.clear()
        self.groups = {}

    def set_report(self, report: dict, tolerance: Optional[float] = None) -> None:
        """Show a ``DefectReport.to_dict()``.

        Parameters
        ----------
        report : dict
            Keys ``holes``, ``contours``, ``defect_regions`` (lists of dicts),
            ``surface`` (statistics including ``tolerance``).
        tolerance : float, optional
            Profile tolerance, mm (default: ``report["surface"]["tolerance"]``):
            a defect region passes when its peak deviation is within +/- tolerance/2.
        """
        self.tree.clear()
        surface = report.get("surface") or {}
        tol = _num(tolerance) if tolerance is not None else _num(surface.get("tolerance"))
        self.groups = {}
        holes = list(report.get("holes") or [])
        self._group("holes", "Holes", holes, self._hole_row)
        self._group("contours", "Contour zones", list(report.get("contours") or []), self._zone_row)
        self._group("regions", "Defect regions", list(report.get("defect_regions") or report.get("regions") or []),
                    lambda r: self._region_row(r, tol))
        for g in self.groups.values():
            g.setExpanded(True)
        for c in range(len(COLUMNS)):
            if c != 2:
                self.tree.resizeColumnToContents(c)

    def _group(self, key: str, title: str, items: Sequence[dict], row_of) -> None:
        g = QTreeWidgetItem(self.tree)
        rows = [row_of(x) for x in items]
        n_fail = sum(1 for r in rows if r.data(3, Qt.ItemDataRole.UserRole) is False)
        g.setText(0, f"{title} ({len(rows)}" + (f", {n_fail} failed)" if n_fail else ")"))
        g.setFlags(g.flags() & ~Qt.ItemFlag.ItemIsSelectable)
        for r in rows:
            g.addChild(r)
        self.groups[key] = g

    @staticmethod
    def _item(name: str, dev: str, detail: str, passed: Optional[bool], loc: Optional[list[float]],
              radius: float) -> QTreeWidgetItem:
        it = QTreeWidgetItem([name, dev, detail, "-" if passed is None else ("PASS" if passed else "FAIL")])
        it.setTextAlignment(1, Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
        if passed is not None:
            it.setForeground(3, QBrush(PASS_COLOR if passed else FAIL_COLOR))
            it.setData(3, Qt.ItemDataRole.UserRole, bool(passed))
        it.setData(0, ROLE_LOCATION, (loc, float(radius)) if loc is not None else None)
        return it

    def _hole_row(self, h: dict) -> QTreeWidgetItem:
        loc = _point(h.get("measured_center")) or _point(h.get("nominal_center"))
        r = _num(h.get("nominal_radius")) or _num(h.get("radius")) or 5.0
        if h.get("missing"):
            detail = "not found in the scan"
        else:
            detail = f"radius {_fmt(h.get('radius'), False)} (nominal {_fmt(h.get('nominal_radius'), False)})"
            if _num(h.get("normal_offset")) is not None:
                detail += f", normal offset {_fmt(h.get('normal_offset'))}"
        passed = False if h.get("missing") else bool(h.get("pass"))  # a missing hole fails
        return self._item(str(h.get("name", "hole")), _fmt(h.get("deviation"), False), detail, passed, loc, 4.0 * r)

    def _zone_row(self, z: dict) -> QTreeWidgetItem:
        a, b = _point(z.get("start")), _point(z.get("end"))
        loc = (np.add(a, b) / 2).tolist() if a and b else (a or b)
        length = _num(z.get("length")) or 20.0
        detail = (f"{z.get('kind', '')} {_fmt(length, False)} mm, {z.get('n_points', 0)} points, "
                  f"min {_fmt(z.get('min'))}, max {_fmt(z.get('max'))}").strip()
        status = str(z.get("status") or "measured")
        seen = _num(z.get("measured_length"))
        if status != "measured" and seen is not None and length > 0:
            # an occlusion or a hand exclusion cut the scan's edge here: say how much of the zone was seen
            detail += f"; {status}, {100 * seen / length:.0f} % of its length seen"
        it = self._item(str(z.get("name", "zone")), _fmt(z.get("median")), detail,
                        bool(z.get("pass")), loc, max(length / 2, 5.0))
        if status == "not measured":  # fails the verdict, but is not a deviation: say so in the column
            it.setText(3, "NOT MEASURED")
        return it

    def _region_row(self, r: dict, tol: Optional[float]) -> QTreeWidgetItem:
        loc = _point(r.get("location")) or _point(r.get("centroid"))
        peak = _num(r.get("peak_deviation"))
        passed = None if tol is None or peak is None else abs(peak) <= tol / 2
        detail = (f"{r.get('size', 0)} vertices, {_fmt(r.get('area'), False)} mm2, "
                  f"mean {_fmt(r.get('mean_deviation'))}")
        if _num(r.get("max_strain")) is not None:
            detail += f", max strain {float(r['max_strain']):.2e}"
        rad = _num(r.get("radius")) or 5.0
        return self._item(f"region {r.get('id', '?')}", _fmt(peak), detail, passed, loc, max(3.0 * rad, 5.0))

    # ------------------------------------------------------------------ queries (also for tests)
    def rows(self, key: str) -> list[QTreeWidgetItem]:
        """The rows of group ``key`` (``holes``, ``contours``, ``regions``)."""
        g = self.groups.get(key)
        return [g.child(i) for i in range(g.childCount())] if g is not None else []

    def _on_selection(self) -> None:
        items = self.tree.selectedItems()
        if not items:
            return
        data = items[0].data(0, ROLE_LOCATION)
        if data:
            loc, radius = data
            self.locationRequested.emit(list(loc), float(radius))
