"""Excluded vertices: the model and its panel
=========================================

:class:`ExclusionModel` holds the scan vertices the user excluded by hand
(indices of the scan as read, what the core's
:attr:`~bofr_core.pipeline.InspectionSettings.exclude_vertices` takes), with
an undo history; the main window passes them to the next run, and a reopened
session brings back those it ran with. :class:`ExclusionPanel` says what the
shown inspection left out and why (clutter found by :mod:`bofr_core.isolate`,
and the vertices excluded by hand), what is not applied yet, and the map's
statistics, which count the part only; its Box / Lasso toggle chooses how
the view's *exclude* mode selects (:mod:`app.scene_exclusion`).
"""
from __future__ import annotations

from typing import Any, Iterable, Optional

from PySide6.QtCore import QObject, Signal
from PySide6.QtWidgets import (QButtonGroup, QGroupBox, QHBoxLayout, QLabel, QPushButton, QRadioButton, QVBoxLayout,
                               QWidget)


class ExclusionModel(QObject):
    """The vertices excluded by hand, as a sorted list of input indices.

    Signals
    -------
    changed(list)
        The new list (sorted ints).
    """

    changed = Signal(object)

    def __init__(self, parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self._ids: frozenset[int] = frozenset()
        self._history: list[frozenset[int]] = []

    def ids(self) -> list[int]:
        """Sorted input vertex indices."""
        return sorted(self._ids)

    def _set(self, ids: frozenset[int], *, undoable: bool = True) -> None:
        if ids == self._ids:
            return
        if undoable:
            self._history.append(self._ids)
        self._ids = ids
        self.changed.emit(self.ids())

    def add(self, ids: Iterable[int]) -> None:
        """Exclude ``ids`` too."""
        self._set(self._ids | {int(i) for i in ids})

    def remove(self, ids: Iterable[int]) -> None:
        """Give ``ids`` back to the part."""
        self._set(self._ids - {int(i) for i in ids})

    def undo(self) -> None:
        """Back to before the last change."""
        if self._history:
            self._set(self._history.pop(), undoable=False)

    def clear(self) -> None:
        """Exclude nothing by hand (undoable)."""
        self._set(frozenset())

    def reset(self, ids: Iterable[int] = ()) -> None:
        """Start over from ``ids`` (a new scan or a reopened session): no history."""
        self._history.clear()
        self._set(frozenset(int(i) for i in ids), undoable=False)

    def can_undo(self) -> bool:
        return bool(self._history)


def exclusion_text(insp: Any, manual: list[int]) -> str:
    """What the shown inspection left out, what by hand is pending, and the map's statistics (HTML)."""
    lines = []
    if insp is None:
        if manual:
            lines.append(f"{len(manual):,} vertices excluded by hand (purple): applied when the inspection runs.")
        else:
            lines.append("Nothing excluded. <i>Exclude</i> over the 3D view: drag a box (or draw a lasso) over "
                         "vertices to leave them out.")
        return "<br>".join(lines)
    iso = getattr(insp, "isolation", None)
    n_in = iso.n_input if iso is not None else insp.scan.n_vertices
    if iso is not None and iso.n_excluded:
        why = "; ".join(f"{k} {v:,}" for k, v in iso.counts().items())
        lines.append(f"<b>Left out</b> of this inspection (grey): {iso.n_excluded:,} of {n_in:,} scan vertices "
                     f"({why}).")
    else:
        lines.append(f"Nothing left out: all {n_in:,} scan vertices are the part.")
    todo = pending(insp, manual)
    if manual or todo:
        state = "applied" if not todo else f"<b>{todo:,} changes not applied yet: run the inspection again</b>"
        lines.append(f"By hand (purple): {len(manual):,} vertices, {state}.")
    s = insp.defects.surface_stats()
    lines.append(f"Map statistics (the part only, {int(s['n_vertices']):,} vertices): mean {s['mean']:+.4f} mm, "
                 f"std {s['std']:.4f} mm, min {s['min']:+.4f} / max {s['max']:+.4f} mm.")
    return "<br>".join(lines)


def pending(insp: Any, manual: list[int]) -> int:
    """How many hand exclusions differ from those the shown inspection ran with."""
    applied = set(int(i) for i in getattr(getattr(insp, "settings", None), "exclude_vertices", None) or [])
    return len(set(manual) ^ applied)


class ExclusionPanel(QGroupBox):
    """The excluded vertices of the shown inspection, with Undo and Clear.

    Signals
    -------
    undoRequested(), clearRequested()
    shapeChanged(str)
        ``"box"`` or ``"lasso"``: how a drag in the view's *exclude* mode selects.
    """

    undoRequested = Signal()
    clearRequested = Signal()
    shapeChanged = Signal(str)

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__("Excluded vertices", parent)
        self.setToolTip("Scan vertices left out of the inspection: clutter found automatically (supports, table, "
                        "stray pieces) and vertices excluded by hand with Exclude over the 3D view")
        self.text = QLabel(exclusion_text(None, []))
        self.text.setWordWrap(True)
        self.undo = QPushButton("Undo")
        self.undo.setToolTip("Undo the last change of the vertices excluded by hand")
        self.undo.clicked.connect(self.undoRequested)
        self.clear = QPushButton("Clear by hand")
        self.clear.setToolTip("Give back every vertex excluded by hand (the next run includes them)")
        self.clear.clicked.connect(self.clearRequested)
        self.box = QRadioButton("Box")
        self.box.setToolTip("Exclude mode selects with a rectangle: press, drag, release")
        self.lasso = QRadioButton("Lasso")
        self.lasso.setToolTip("Exclude mode selects with a free-form lasso: hold the left button and draw around "
                              "the vertices; it closes back to its start on release")
        self.box.setChecked(True)
        self.shapes = QButtonGroup(self)
        for button in (self.box, self.lasso):
            self.shapes.addButton(button)
        self.lasso.toggled.connect(lambda on: self.shapeChanged.emit("lasso" if on else "box"))
        row = QHBoxLayout()
        for button in (self.box, self.lasso, self.undo, self.clear):
            row.addWidget(button)
        row.addStretch(1)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(6, 4, 6, 4)
        lay.addWidget(self.text)
        lay.addLayout(row)
        self.show_state(None, [], False)

    def shape(self) -> str:
        """``"box"`` or ``"lasso"``."""
        return "lasso" if self.lasso.isChecked() else "box"

    def show_state(self, insp: Any, manual: list[int], can_undo: bool) -> None:
        """Describe ``insp``'s exclusion (None: no inspection yet) and the hand-picked ``manual``."""
        self.text.setText(exclusion_text(insp, manual))
        self.undo.setEnabled(bool(can_undo))
        self.clear.setEnabled(bool(manual))



class ExclusionTool(QObject):
    """The hand exclusion wired between the 3D view, the session and the panel.

    A box or a lasso (the panel's toggle) dragged in the view's *exclude*
    mode adds (Ctrl: removes) its vertices; a new scan clears them, a shown inspection brings those it ran
    with when it is new (a run or a reopened session), and
    :meth:`apply_to` puts them into the settings of the next run.
    """

    def __init__(self, scene: Any, controller: Any, parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self.scene, self.controller = scene, controller
        self.model = ExclusionModel(self)
        self.panel = ExclusionPanel()
        self.inspection: Any = None
        scene.boxSelected.connect(self._box)
        self.model.changed.connect(self._changed)
        self.panel.undoRequested.connect(self.model.undo)
        self.panel.clearRequested.connect(self.model.clear)
        self.panel.shapeChanged.connect(self._shape)
        scene.pickModeChanged.connect(lambda _: self._hint())
        controller.inputChanged.connect(self._input)
        controller.inspectionReady.connect(self._new_inspection)
        controller.memberChanged.connect(self._member)
        controller.inputCleared.connect(lambda: self._member(None))

    def _box(self, ids: Any, remove: bool) -> None:
        n = len(ids)
        (self.model.remove if remove else self.model.add)(ids)
        self.controller.status.emit(f"{n:,} vertices in the {self.panel.shape()} "
                                    f"{'given back' if remove else 'excluded by hand'}"
                                    f" ({len(self.model.ids()):,} in all): run the inspection again to apply")

    def _shape(self, shape: str) -> None:
        self.scene.box.set_shape(shape)
        self._hint()

    def _hint(self) -> None:
        """The hint line says how the exclude mode selects now."""
        from .scene_overlays import HINTS

        if self.scene.pick_mode == "exclude":
            self.scene.hint.setText(HINTS["exclude-lasso" if self.panel.shape() == "lasso" else "exclude"])

    def _changed(self, ids: list[int]) -> None:
        self.scene.show_manual(ids)
        self._show()

    def _input(self, role: str, *_: Any) -> None:
        if role == "scan" and self.controller.inspection is None:  # another scan: its own vertex numbers
            self.model.reset()

    def _new_inspection(self, insp: Any) -> None:
        self.model.reset(getattr(insp.settings, "exclude_vertices", None) or [])

    def _member(self, insp: Any) -> None:
        self.inspection = insp
        self._show()

    def _show(self) -> None:
        self.panel.show_state(self.inspection, self.model.ids(), self.model.can_undo())

    def apply_to(self, settings: Any) -> Any:
        """``settings`` with the vertices excluded by hand (for the next run)."""
        settings.exclude_vertices = self.model.ids()
        return settings
