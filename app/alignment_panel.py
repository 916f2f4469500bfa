"""Alignment choice and datum picking
==================================

How the scan is rigidly aligned onto the CAD before the flexible
registration, chosen the way the CLI's ``--align`` says it
(:func:`bofr_core.align.parse_alignment`): a best fit, two datum holes picked
on the CAD (``holes:H1,H2[,tilt=best-fit]``: the first fixes the position, the
second the rotation) or a 3-2-1 / RPS datum file (``rps:FILE.json``).
:class:`AlignmentPanel` is the form (in the settings panel);
:class:`AlignmentTool` wires it to the 3D view's *datum* pick mode, where a
click picks the nearest nominal hole, and to the session. The holes and their
names are the core's: :func:`bofr_core.measure.measure_holes` of the CAD on
itself, as the datum alignment and the report's hole table name them.
"""
from __future__ import annotations

import re
from html import escape
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
from PySide6.QtCore import QObject, Qt, Signal
from PySide6.QtWidgets import (QComboBox, QFileDialog, QFormLayout, QGroupBox, QHBoxLayout, QLabel, QLineEdit,
                               QListWidget, QPushButton, QVBoxLayout, QWidget)

from bofr_core.errors import InputError

MODES = (("best-fit", "Best fit"), ("holes", "Hole datums (picked on the CAD)"), ("rps", "RPS / 3-2-1 datum file"))
TILTS = (("normal", "Hole axis (normal at the primary hole)"), ("best-fit", "Best-fit surface"))
ROLES = ("primary: position", "secondary: rotation")
_PICKED = ("primary datum (fixes the position)", "secondary datum (fixes the rotation)")
_HOLE = re.compile(r"^H[1-9][0-9]*$")
_CACHE: list[tuple[Any, list]] = []  # (the CAD mesh, its holes): the last one only


def cad_holes(cad: Any) -> list:
    """The CAD's nominal holes, named ``H1``, ``H2``, ... (the core's
    :func:`~bofr_core.measure.measure_holes` of the CAD on itself, what
    ``--align holes:`` and the report use), ordered by name; cached for the
    last CAD."""
    if cad is None:
        return []
    if _CACHE and _CACHE[0][0] is cad:
        return _CACHE[0][1]
    from bofr_core.measure import measure_holes

    holes = list(measure_holes(cad, cad))
    _CACHE[:] = [(cad, holes)]
    return holes


def split_alignment(text: Optional[str]) -> dict[str, Any]:
    """The parts of an ``--align`` text, without checking it (a saved choice
    may be unfinished, e.g. one hole picked): ``mode`` (``best-fit``,
    ``holes``, ``rps`` or ``none``), ``holes`` (names, in order), ``tilt``,
    ``path`` and ``prefix`` (``rps`` or ``3-2-1``)."""
    t = (text or "best-fit").strip()
    head, sep, rest = t.partition(":")
    head = head.strip().lower()
    out: dict[str, Any] = {"mode": "best-fit", "holes": [], "tilt": "normal", "path": "", "prefix": "rps"}
    if head == "holes" and sep:
        out["mode"] = "holes"
        for tok in (x.strip() for x in rest.split(",")):
            if tok.lower().startswith("tilt="):
                out["tilt"] = "best-fit" if tok.split("=", 1)[1].strip().lower() == "best-fit" else "normal"
            elif _HOLE.match(tok.upper()) and tok.upper() not in out["holes"]:
                out["holes"].append(tok.upper())
    elif head in ("rps", "3-2-1") and sep:
        out.update(mode="rps", path=rest.strip(), prefix=head)
    elif head == "none" and not sep:
        out["mode"] = "none"
    return out


def join_alignment(mode: str, holes: Sequence[str] = (), tilt: str = "normal", path: str = "",
                   prefix: str = "rps") -> str:
    """The ``--align`` text of a choice (the inverse of :func:`split_alignment`)."""
    if mode == "holes":
        return "holes:" + ",".join(holes) + (",tilt=best-fit" if tilt == "best-fit" else "")
    if mode == "rps":
        return f"{prefix}:{path}"
    return "none" if mode == "none" else "best-fit"


def alignment_problem(text: Optional[str], holes: Optional[Sequence[Any]]) -> Optional[str]:
    """Why the alignment ``text`` cannot run, in the GUI's words (None: it can).

    ``holes``: the CAD's nominal holes (:func:`cad_holes`), None when no CAD
    is open (the hole names are then checked by the run)."""
    parts = split_alignment(text)
    if parts["mode"] == "holes":
        names = [h.name for h in holes] if holes is not None else None
        if names is not None and len(names) < 2:
            have = "no holes" if not names else f"only one hole ({names[0]})"
            return (f"Hole datums need two holes and the CAD has {have}: choose Best fit, or an RPS / 3-2-1 "
                    "datum file.")
        picked = parts["holes"]
        missing = [n for n in picked if names is not None and n not in names]
        if missing:
            return (f"The CAD has no hole {', '.join(missing)} (it has {', '.join(names or [])}): Clear the datums "
                    "and pick them again on the CAD.")
        if len(picked) < 2:
            which = ("the primary datum (fixes the position), then the secondary (fixes the rotation)" if not picked
                     else f"a second hole: {picked[0]} is the primary datum, the secondary fixes the rotation")
            return f"Hole datums: pick {which} with Pick on CAD, or choose Best fit."
        if len(picked) > 2:
            return f"Hole datums: {len(picked)} holes picked; keep two (Clear and pick again)."
        return None
    if parts["mode"] == "rps":
        if not parts["path"]:
            return "RPS / 3-2-1 alignment: choose the datum file (JSON, CAD frame, mm) with Browse."
        from bofr_core.align import parse_alignment

        try:
            parse_alignment(join_alignment("rps", path=parts["path"], prefix=parts["prefix"]))
        except InputError as exc:
            return str(exc)
    return None


def check_alignment(text: Optional[str], cad: Any) -> None:
    """Raise :class:`~bofr_core.errors.InputError` with :func:`alignment_problem`'s
    message when ``text`` cannot run on ``cad`` (the run's check before it starts)."""
    problem = alignment_problem(text, cad_holes(cad) if cad is not None else None)
    if problem:
        raise InputError(problem)


def alignment_summary(al: Any) -> str:
    """How the shown inspection's scan was aligned, as ``result.json`` records it (HTML)."""
    if al is None:
        return "No inspection shown yet."
    method = getattr(al, "method", "best-fit")
    if method == "none":
        return "Shown result: <b>not aligned</b> (the scan was used in its own frame)."
    fit = f"best-fit score {al.score:.4g} mm" + (", AMBIGUOUS (near-symmetric part)" if al.ambiguous else "")
    if not getattr(al, "datums", None):
        return f"Shown result aligned by <b>best fit</b> ({fit}; rms {al.rms_mm:.4g} mm)."
    res = al.residuals or {}
    names = ", ".join(escape(str(d.get("name"))) for d in al.datums)
    return (f"Shown result aligned by <b>{escape(str(al.spec))}</b>: datums {names}; residual max "
            f"{float(res.get('max_mm', np.nan)):.4g} mm; {float(res.get('from_best_fit_mm', np.nan)):.4g} mm RMS, "
            f"{float(res.get('from_best_fit_deg', np.nan)):.3g}° from the best fit ({fit}).")


def _combo(items: Sequence[tuple[str, str]], tip: str) -> QComboBox:
    """A combo box of ``(key, label)`` items (the key is the item's data)."""
    box = QComboBox()
    for key, label in items:
        box.addItem(label, key)
    box.setToolTip(tip)
    return box


class AlignmentPanel(QGroupBox):
    """The alignment form: method, datum holes (a list, Pick on CAD, Clear,
    the tilt), RPS file, Reset, the problem of the choice and the shown
    result's alignment.

    Signals
    -------
    changed(str)
        The ``--align`` text of the new choice.
    pickRequested(bool)
        Pick on CAD toggled.
    """

    changed = Signal(str)
    pickRequested = Signal(bool)

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__("Alignment", parent)
        self.setToolTip("How the scan is rigidly aligned onto the CAD before the flexible registration "
                        "(the CLI's --align); recorded in result.json and the report")
        self.holes: Optional[list] = None  # the CAD's nominal holes (None: no CAD open)
        self.picks: list[str] = []
        self._prefix = "rps"
        self.mode = _combo(MODES, "Best fit of the whole surface (default); two hole datums picked on the CAD (the "
                           "first fixes the position, the second the rotation: holes:H1,H2); or the datums of an "
                           "RPS / 3-2-1 JSON file (rps:FILE.json, docs/align.md)")
        self.list = QListWidget()
        self.list.setFixedHeight(2 * self.list.fontMetrics().height() + 14)  # the two datums, no scrolling
        self.list.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.list.setToolTip("The datum holes, primary (fixes the position) first, secondary (fixes the rotation) "
                             "second; named as in the report's hole table")
        self.pick = QPushButton("Pick on CAD")
        self.pick.setCheckable(True)
        self.pick.setToolTip("Click on the CAD in the 3D view near a hole to pick it: first the primary datum, "
                             "then the secondary; a click on a picked hole unpicks it")
        self.clear = QPushButton("Clear")
        self.clear.setToolTip("Forget the picked datum holes")
        self.tilt = _combo(TILTS, "What fixes the tilt: the scan's surface normal at the primary hole onto the "
                           "CAD's (a part on a pin and a pad; default), or the best fit's (tilt=best-fit: better on "
                           "a sagging free-state part, docs/align.md)")
        self.path = QLineEdit()
        self.path.setPlaceholderText("datum file (.json)")
        self.path.setToolTip("The RPS or 3-2-1 datum file: JSON, CAD frame, mm (format in docs/align.md)")
        self.browse = QPushButton("Browse...")
        self.browse.setToolTip("Choose the RPS or 3-2-1 datum file")
        self.reset = QPushButton("Reset")
        self.reset.setToolTip("Back to the default: best fit, no datums")
        self.message = QLabel()
        self.message.setWordWrap(True)
        self.message.setToolTip("What the chosen alignment needs before it can run")
        self.result = QLabel(alignment_summary(None))
        self.result.setWordWrap(True)
        self.result.setTextFormat(Qt.TextFormat.RichText)
        self.result.setToolTip("The alignment the shown result was computed with, as result.json records it")

        self.hole_box = QWidget()
        hl = QFormLayout(self.hole_box)
        hl.setContentsMargins(0, 0, 0, 0)
        row = QHBoxLayout()
        row.addWidget(self.pick)
        row.addWidget(self.clear)
        hl.addRow(self.list)
        hl.addRow(row)
        hl.addRow("Tilt", self.tilt)
        self.rps_box = QWidget()
        rl = QHBoxLayout(self.rps_box)
        rl.setContentsMargins(0, 0, 0, 0)
        rl.addWidget(self.path, 1)
        rl.addWidget(self.browse)
        top = QHBoxLayout()
        top.addWidget(self.mode, 1)
        top.addWidget(self.reset)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(6, 4, 6, 4)
        lay.addLayout(top)
        for w in (self.hole_box, self.rps_box, self.message, self.result):
            lay.addWidget(w)

        self.mode.currentIndexChanged.connect(lambda _: self._changed())
        self.tilt.currentIndexChanged.connect(lambda _: self._changed())
        self.path.editingFinished.connect(self._changed)
        self.pick.toggled.connect(self.pickRequested)
        self.clear.clicked.connect(self.clear_picks)
        self.reset.clicked.connect(lambda: self.set_text("best-fit"))
        self.browse.clicked.connect(self.ask_file)
        self._show()

    # ------------------------------------------------------------------ the choice
    def current_mode(self) -> str:
        return str(self.mode.currentData())

    def text(self) -> str:
        """The choice as the CLI's ``--align`` text (unfinished choices included: the run refuses them)."""
        return join_alignment(self.current_mode(), self.picks, str(self.tilt.currentData()), self.path.text().strip(),
                              self._prefix)

    def set_text(self, text: Optional[str]) -> None:
        """Show the ``--align`` choice ``text``."""
        parts = split_alignment(text)
        for w in (self.mode, self.tilt, self.path):
            w.blockSignals(True)
        self.mode.setCurrentIndex(max(self.mode.findData(parts["mode"] if parts["mode"] != "none" else "best-fit"),
                                      0))
        self.tilt.setCurrentIndex(max(self.tilt.findData(parts["tilt"]), 0))
        self.path.setText(parts["path"])
        for w in (self.mode, self.tilt, self.path):
            w.blockSignals(False)
        self.picks, self._prefix = list(parts["holes"]), parts["prefix"]
        self._changed()

    def problem(self) -> Optional[str]:
        """Why the choice cannot run (None: it can)."""
        return alignment_problem(self.text(), self.holes)

    # ------------------------------------------------------------------ datum holes
    def set_holes(self, holes: Optional[Sequence[Any]]) -> None:
        """The CAD's nominal holes (None: no CAD)."""
        self.holes = None if holes is None else list(holes)
        self._show()

    def pick_hole(self, name: str) -> str:
        """A click picked hole ``name``: it becomes the next datum (a picked one
        is unpicked); returns what happened, for the status line."""
        if name in self.picks:
            self.picks.remove(name)
            said = f"{name} unpicked"
        elif len(self.picks) >= 2:
            return (f"{self.picks[0]} and {self.picks[1]} are the datums already: click one of them to unpick it, "
                    "or Clear")
        else:
            self.picks.append(name)
            said = f"{name} picked as the {_PICKED[len(self.picks) - 1]}"
        self._changed()
        return said + (f"; alignment {self.text()}" if len(self.picks) == 2 else "")

    def clear_picks(self) -> None:
        if self.picks:
            self.picks = []
            self._changed()

    def ask_file(self) -> None:
        start = str(Path(self.path.text()).parent) if self.path.text() else ""
        p, _ = QFileDialog.getOpenFileName(self, "Choose an RPS or 3-2-1 datum file", start, "Datum file (*.json)")
        if p:
            self.set_rps_file(p)

    def set_rps_file(self, path: str) -> None:
        """RPS / 3-2-1 mode with the datum file ``path``."""
        self.path.setText(str(path))
        self.mode.blockSignals(True)
        self.mode.setCurrentIndex(self.mode.findData("rps"))
        self.mode.blockSignals(False)
        self._changed()

    # ------------------------------------------------------------------ view
    def show_result(self, insp: Any) -> None:
        """Show the shown inspection's recorded alignment (None: none shown)."""
        self.result.setText(alignment_summary(None if insp is None else insp.alignment))

    def _changed(self) -> None:
        self._show()
        self.changed.emit(self.text())

    def _show(self) -> None:
        mode = self.current_mode()
        self.hole_box.setVisible(mode == "holes")
        self.rps_box.setVisible(mode == "rps")
        can_pick = self.holes is None or len(self.holes) >= 2
        if (mode != "holes" or not can_pick) and self.pick.isChecked():
            self.pick.setChecked(False)  # leaves the view's datum mode
        self.list.clear()
        by_name = {h.name: h for h in self.holes or []}
        for k, name in enumerate(self.picks):
            h = by_name.get(name)
            self.list.addItem(f"{k + 1}. {name}  {ROLES[k] if k < 2 else 'extra'}"
                              + (f"  (diameter {2 * h.nominal_radius:.2f} mm)" if h is not None else ""))
            item = self.list.item(k)
            item.setToolTip(f"{name}: nominal centre ({', '.join(f'{c:.3f}' for c in h.nominal_center)}) mm, "
                            f"diameter {2 * h.nominal_radius:.3f} mm" if h is not None
                            else f"{name}: not a hole of the open CAD")
        if self.holes is not None and mode == "holes":
            names = ", ".join(h.name for h in self.holes) or "none"
            self.list.setToolTip(f"The datum holes, primary first. The CAD's holes: {names}")
        self.clear.setEnabled(bool(self.picks))
        self.pick.setEnabled(can_pick)
        problem = self.problem()
        self.message.setText(problem or ("" if mode == "best-fit" else f"Runs as --align {self.text()}"))
        self.message.setStyleSheet("color: #a01010;" if problem else "color: #2a5a2a;")
        self.message.setVisible(bool(self.message.text()))


class AlignmentTool(QObject):
    """The alignment panel wired to the 3D view and the session.

    The CAD's holes come from every new CAD; *Pick on CAD* puts the view in
    its ``datum`` mode, where a click picks the nearest nominal hole (and
    the view draws the holes' names and the datums highlighted); a new
    inspection (a run or a reopened session) shows the alignment it ran with,
    and its recorded alignment is summarised in the panel.
    """

    def __init__(self, scene: Any, controller: Any, panel: AlignmentPanel, parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self.scene, self.controller, self.panel = scene, controller, panel
        self.cad: Any = None
        panel.changed.connect(self._changed)
        panel.pickRequested.connect(self._pick_requested)
        scene.datumPicked.connect(self._picked)
        scene.pickModeChanged.connect(self._mode_changed)
        controller.inputChanged.connect(self._input)
        controller.inspectionReady.connect(lambda insp: panel.set_text(insp.settings.alignment))
        controller.memberChanged.connect(panel.show_result)
        controller.inputCleared.connect(lambda: panel.show_result(None))

    def _input(self, role: str, mesh: Any, *_: Any) -> None:
        if role == "cad":
            self.cad = mesh
            self.panel.set_holes(cad_holes(mesh) if mesh is not None else None)
            self._draw()

    def _pick_requested(self, on: bool) -> None:
        if on:
            if self.cad is None:
                self.controller.status.emit("open a CAD first: the datum holes are picked on it")
            self.scene.show_cad.setChecked(True)
            self.scene.set_pick_mode("datum")
        elif self.scene.pick_mode == "datum":
            self.scene.set_pick_mode("probe")

    def _mode_changed(self, mode: str) -> None:
        b = self.panel.pick
        b.blockSignals(True)
        b.setChecked(mode == "datum")
        b.blockSignals(False)
        if mode == "datum":
            self._hint()

    def _hint(self) -> None:
        from .scene_overlays import HINTS

        self.scene.hint.setText(HINTS[("datum", "datum2", "datum-full")[min(len(self.panel.picks), 2)]])

    def _picked(self, point: Any, display_xy: Any) -> None:
        from .scene_overlays import hole_at

        if not self.panel.isEnabled():
            self.controller.status.emit("the alignment cannot change now (an inspection runs, or the rigid "
                                        "pre-alignment is off in Advanced)")
            return
        holes = self.panel.holes or []
        if len(holes) < 2:
            self.controller.status.emit(self.panel.problem() or "the CAD has fewer than two holes")
            return
        h = hole_at(self.scene.plotter, holes, point, display_xy)
        if h is None:
            self.controller.status.emit("no hole there: click on the CAD near a hole, or inside its opening")
            return
        said = self.panel.pick_hole(h.name)
        if point is not None:
            said += f" ({np.linalg.norm(np.asarray(h.nominal_center) - np.asarray(point)):.1f} mm from the click)"
        self.controller.status.emit(said)
        if len(self.panel.picks) == 2:
            self.scene.set_pick_mode("probe")  # both datums are in: the pick is over, as for a section
        else:
            self._hint()

    def _changed(self, _text: str) -> None:
        if self.scene.pick_mode == "datum":
            if self.panel.current_mode() != "holes":
                self.scene.set_pick_mode("probe")
            else:
                self._hint()
        self._draw()

    def _draw(self) -> None:
        from .scene_overlays import draw_datums, remove_datums

        if self.cad is not None and self.panel.current_mode() == "holes":
            draw_datums(self.scene.plotter, self.panel.holes or [], self.panel.picks)
        else:
            remove_datums(self.scene.plotter)
        self.scene.render()
