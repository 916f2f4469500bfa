"""Settings panel
==============

A form over :class:`bofr_core.pipeline.InspectionSettings`: method, budget,
tolerance, QoS noise threshold, CPD outlier weight, the search bounds of the
method's two parameters (read from the registrar's ``parameters``), optional
material for the elastic limit, seed, the search's time limit, the rigid
alignment (:class:`app.alignment_panel.AlignmentPanel`: best fit, hole
datums picked on the CAD, an RPS file) and a few advanced settings. Defaults
are the CLI's (the dataclass defaults); every field has a tooltip; the
values are remembered in a :class:`QSettings`.
"""
from __future__ import annotations

import json
import math
from typing import Any, Optional

from PySide6.QtCore import QSettings, Signal
from PySide6.QtGui import QDoubleValidator
from PySide6.QtWidgets import (QCheckBox, QComboBox, QDoubleSpinBox, QFormLayout, QGroupBox, QHBoxLayout, QLabel,
                               QLineEdit, QSpinBox, QVBoxLayout, QWidget)

from bofr_core import pipeline
from bofr_core.errors import InputError
from bofr_core.registration import METHODS

from .alignment_panel import AlignmentPanel

STORE_KEY = "settings/inspection"

_PARAM_CACHE: dict[str, Optional[tuple]] = {}


def registrar_parameters(method: str) -> Optional[tuple]:
    """The default ``Parameter`` tuple of ``method``'s registrar, or None when
    its module is not available (cached: the registrars are cheap but not free)."""
    if method not in _PARAM_CACHE:
        try:
            _PARAM_CACHE[method] = tuple(pipeline.make_registrar(pipeline.InspectionSettings(method=method)).parameters)
        except ImportError:
            _PARAM_CACHE[method] = None
    return _PARAM_CACHE[method]


class FloatEdit(QLineEdit):
    """A line edit for a positive float over many decades (e.g. 1e-3 to 1e4)."""

    def __init__(self, value: float = 1.0, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        v = QDoubleValidator(1e-12, 1e12, 12, self)
        v.setNotation(QDoubleValidator.Notation.ScientificNotation)
        self.setValidator(v)
        self.setValue(value)
        self.setMaximumWidth(80)

    def value(self) -> float:
        try:
            return float(self.text())
        except ValueError:
            return math.nan

    def setValue(self, value: float) -> None:  # noqa: N802 (Qt naming)
        self.setText(f"{float(value):.6g}")


def _dspin(lo: float, hi: float, decimals: int, step: float, suffix: str = "") -> QDoubleSpinBox:
    w = QDoubleSpinBox()
    w.setRange(lo, hi)
    w.setDecimals(decimals)
    w.setSingleStep(step)
    if suffix:
        w.setSuffix(suffix)
    return w


def _spin(lo: int, hi: int, step: int = 1) -> QSpinBox:
    w = QSpinBox()
    w.setRange(lo, hi)
    w.setSingleStep(step)
    return w


class SettingsPanel(QWidget):
    """Edit an :class:`~bofr_core.pipeline.InspectionSettings`.

    Signals
    -------
    methodChanged(str)
    """

    methodChanged = Signal(str)

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        d = pipeline.InspectionSettings()
        self._bounds_by_method: dict[str, dict[str, tuple[float, float]]] = {}
        self._current_method = d.method

        self.method = QComboBox()
        for m in METHODS.values():
            self.method.addItem(m.label, m.name)
        self.method.setToolTip("Registrar and objectives. Thin sheet: bending is free, stretching expensive "
                               "(Hausdorff vs strain). BOFR-2: the paper's nonrigid CPD with QoS selection. "
                               "BOFR-1: nonrigid CPD, Hausdorff vs stretch, smallest-stretch selection.")
        self.evals = _spin(1, 10_000)
        self.evals.setToolTip("Black-box evaluation budget of the bi-objective search (the paper used 50). "
                              "Each evaluation is one flexible registration.")
        self.time_limit = _dspin(0.0, 86_400.0, 1, 30.0, " s")
        self.time_limit.setSpecialValueText("no limit")  # 0: the search runs its whole budget
        self.time_limit.setToolTip("Time limit of the whole search, seconds (the CLI's --time-limit; 0: none). "
                                   "Once it is up no new evaluation starts and the result says so; each "
                                   "evaluation is also limited to 10 x the first one's time (at least 10 s).")
        self.tolerance = _dspin(0.001, 100.0, 3, 0.1, " mm")
        self.tolerance.setToolTip("Overall profile tolerance, mm: deviations within +/- tolerance/2 pass "
                                  "(green on the deviation map).")
        self.noise = _dspin(0.0001, 10.0, 4, 0.005, " mm")
        self.noise.setToolTip("Scanner noise, mm: the QoS threshold. QoS is the percentage of registered vertices "
                              "farther than this from the CAD (lower is better).")
        self.w = _dspin(0.0, 0.99, 3, 0.05)
        self.w.setToolTip("CPD outlier weight in [0, 1): the share of scan points treated as outliers "
                          "(CPD methods only).")
        self.seed = _spin(0, 2**31 - 1)
        self.seed.setToolTip("Seed of every random choice (NOMAD's search, sampling): same seed, same result.")

        form = QFormLayout()
        form.addRow("Method", self.method)
        form.addRow("Evaluations", self.evals)
        form.addRow("Time limit", self.time_limit)
        form.addRow("Tolerance", self.tolerance)
        form.addRow("QoS noise", self.noise)
        form.addRow("CPD outlier w", self.w)
        form.addRow("Seed", self.seed)

        self.bounds_box = QGroupBox("Search bounds")
        self.bounds_box.setToolTip("Lower and upper bounds of the method's two searched parameters")
        self.bounds_form = QFormLayout(self.bounds_box)
        self.bound_rows: list[tuple[QLabel, FloatEdit, FloatEdit]] = []
        for _ in range(2):
            lab, lo, hi = QLabel("-"), FloatEdit(), FloatEdit()
            row = QHBoxLayout()
            row.addWidget(lo)
            row.addWidget(QLabel("to"))
            row.addWidget(hi)
            self.bounds_form.addRow(lab, row)
            self.bound_rows.append((lab, lo, hi))

        self.material = QGroupBox("Elastic limit (material)")
        self.material.setCheckable(True)
        self.material.setToolTip("Make members whose largest per-vertex strain exceeds yield strength / Young's "
                                 "modulus infeasible (they cannot be recommended). Default material Al 7050-T7451.")
        self.yield_strength = _dspin(1.0, 10_000.0, 1, 10.0, " MPa")
        self.yield_strength.setToolTip("Yield strength of the part's material, MPa")
        self.youngs = _dspin(100.0, 1_000_000.0, 0, 1000.0, " MPa")
        self.youngs.setToolTip("Young's modulus of the part's material, MPa")
        mf = QFormLayout(self.material)
        mf.addRow("Yield strength", self.yield_strength)
        mf.addRow("Young's modulus", self.youngs)

        self.alignment = AlignmentPanel()

        self.advanced = QGroupBox("Advanced")
        self.align = QCheckBox("Rigid pre-alignment")
        self.align.setToolTip("Rigidly pre-align the scan onto the CAD before the flexible registration "
                              "(switch off only if the scan is already in the CAD frame).")
        self.workers = _spin(1, 64)
        self.workers.setToolTip("Processes evaluating the search's blocks in parallel")
        self.max_tri = _spin(100, 10_000_000, 1000)
        self.max_tri.setToolTip("Scans with more triangles are simplified before the search; the chosen member is "
                                "carried back to the full-resolution scan.")
        self.alpha = _dspin(0.001, 0.499, 3, 0.01)
        self.alpha.setToolTip("Significance level of the generalised ESD (Grubbs) test that finds defect regions")
        af = QFormLayout(self.advanced)
        af.addRow(self.align)
        af.addRow("Workers", self.workers)
        af.addRow("Max scan triangles", self.max_tri)
        af.addRow("Outlier alpha", self.alpha)

        lay = QVBoxLayout(self)
        lay.setContentsMargins(4, 4, 4, 4)
        lay.addLayout(form)
        lay.addWidget(self.alignment)
        lay.addWidget(self.bounds_box)
        lay.addWidget(self.material)
        lay.addWidget(self.advanced)
        lay.addStretch(1)

        self.method.currentIndexChanged.connect(self._on_method)
        self.align.toggled.connect(self.alignment.setEnabled)  # no pre-alignment: nothing to choose
        self.set_settings(d)

    # ------------------------------------------------------------------ method and bounds
    def _on_method(self, _: int) -> None:
        self._bounds_by_method[self._current_method] = self._read_bounds()
        self._current_method = self.current_method()
        self._show_bounds(self._current_method, self._bounds_by_method.get(self._current_method, {}))
        self.w.setEnabled(METHODS[self._current_method].uses_outlier_weight)
        self.methodChanged.emit(self._current_method)

    def current_method(self) -> str:
        return str(self.method.currentData())

    def _show_bounds(self, method: str, bounds: dict[str, tuple[float, float]]) -> None:
        params = registrar_parameters(method)
        if not params:
            self.bounds_box.setEnabled(False)
            self.bounds_box.setToolTip(f"the registrar of method {method!r} is not available in this core")
            for lab, lo, hi in self.bound_rows:
                lab.setText("-")
            return
        self.bounds_box.setEnabled(True)
        self.bounds_box.setToolTip("Lower and upper bounds of the method's two searched parameters")
        for k, (lab, lo, hi) in enumerate(self.bound_rows):
            visible = k < len(params)
            for wdg in (lab, lo, hi):
                wdg.setVisible(visible)
            if not visible:
                continue
            p = params[k]
            lab.setText(p.name)
            a, b = bounds.get(p.name, (p.lower, p.upper))
            lo.setValue(a)
            hi.setValue(b)
            tip = (f"{p.doc} Default bounds {p.lower:g} to {p.upper:g}, start {p.initial:g}"
                   + (", searched on a log scale." if p.log else "."))
            for wdg in (lab, lo, hi):
                wdg.setToolTip(tip)

    def _read_bounds(self) -> dict[str, tuple[float, float]]:
        """Bounds that differ from the registrar's defaults."""
        params = registrar_parameters(self._current_method) or ()
        out = {}
        for p, (_, lo, hi) in zip(params, self.bound_rows):
            a, b = lo.value(), hi.value()
            if (a, b) != (p.lower, p.upper) and not (math.isclose(a, p.lower) and math.isclose(b, p.upper)):
                out[p.name] = (a, b)
        return out

    # ------------------------------------------------------------------ values
    def settings(self) -> pipeline.InspectionSettings:
        """The settings as shown (not validated: the controller validates)."""
        return pipeline.InspectionSettings(
            method=self.current_method(), evals=self.evals.value(), tolerance=self.tolerance.value(),
            noise=self.noise.value(), w=self.w.value(), seed=self.seed.value(), align=self.align.isChecked(),
            max_scan_triangles=self.max_tri.value(), workers=self.workers.value(),
            elastic_limit=self.material.isChecked(), yield_strength_mpa=self.yield_strength.value(),
            youngs_modulus_mpa=self.youngs.value(), bounds=self._read_bounds(), alpha=self.alpha.value(),
            time_limit=self.time_limit.value() or None, alignment=self.alignment.text(),
        )

    def set_settings(self, s: pipeline.InspectionSettings) -> None:
        """Show ``s`` in the form."""
        i = self.method.findData(s.method)
        self.method.blockSignals(True)
        self.method.setCurrentIndex(max(i, 0))
        self.method.blockSignals(False)
        self._current_method = self.current_method()
        self.evals.setValue(int(s.evals))
        self.time_limit.setValue(float(s.time_limit or 0.0))
        self.tolerance.setValue(float(s.tolerance))
        self.noise.setValue(float(s.noise))
        self.w.setValue(float(s.w))
        self.w.setEnabled(METHODS[self._current_method].uses_outlier_weight)
        self.seed.setValue(int(s.seed))
        self.align.setChecked(bool(s.align))
        self.alignment.setEnabled(bool(s.align))
        self.alignment.set_text(s.alignment)
        self.max_tri.setValue(int(s.max_scan_triangles))
        self.workers.setValue(int(s.workers))
        self.material.setChecked(bool(s.elastic_limit))
        self.yield_strength.setValue(float(s.yield_strength_mpa))
        self.youngs.setValue(float(s.youngs_modulus_mpa))
        self.alpha.setValue(float(s.alpha))
        self._bounds_by_method[self._current_method] = {k: tuple(v) for k, v in s.bounds.items()}
        self._show_bounds(self._current_method, self._bounds_by_method[self._current_method])

    def reset_defaults(self) -> None:
        """Back to the CLI's defaults."""
        self._bounds_by_method.clear()
        self.set_settings(pipeline.InspectionSettings())

    # ------------------------------------------------------------------ persistence
    def save(self, store: QSettings) -> None:
        """Remember the settings (and each method's bounds) in ``store``."""
        s = self.settings()
        self._bounds_by_method[s.method] = dict(s.bounds)
        doc: dict[str, Any] = {"settings": s.to_dict(),
                               "bounds_by_method": {m: {k: list(v) for k, v in b.items()}
                                                    for m, b in self._bounds_by_method.items()}}
        store.setValue(STORE_KEY, json.dumps(doc))

    def restore(self, store: QSettings) -> bool:
        """Show the remembered settings; False (defaults kept) if none or unreadable."""
        raw = store.value(STORE_KEY, "")
        if not raw:
            return False
        try:
            doc = json.loads(str(raw))
            s = pipeline.InspectionSettings.from_dict(doc.get("settings", {}))
            s.select = None
            alignment, s.alignment = s.alignment, "best-fit"  # shown as saved, even unfinished (one hole picked)
            s.validate()
            s.alignment = alignment
            bbm = {m: {k: (float(v[0]), float(v[1])) for k, v in b.items()}
                   for m, b in doc.get("bounds_by_method", {}).items() if m in METHODS}
        except (ValueError, TypeError, KeyError, AttributeError, InputError):
            return False
        self._bounds_by_method = bbm
        self.set_settings(s)
        return True
