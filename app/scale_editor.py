"""Colour scale editor
===================

Beside the 3D map: the preset (tolerance bands or the surface's own range),
the range and the band width in mm, banded or continuous, and Reset. Every
change is a request (:attr:`ScaleEditor.specChanged`) that the annotations
model resolves with the core; the editor then shows the scale it got
(:meth:`ScaleEditor.show_scale`), with its legend.
"""
from __future__ import annotations

from typing import Any, Optional

from PySide6.QtCore import Qt, Signal
from PySide6.QtGui import QColor, QPainter, QPaintEvent
from PySide6.QtWidgets import (QCheckBox, QComboBox, QDoubleSpinBox, QFormLayout, QHBoxLayout, QLabel, QPushButton,
                               QSizePolicy, QVBoxLayout, QWidget)

from bofr_core.measure.colour_scale import ColourScale

PRESET_LABELS = {"tolerance": "Tolerance bands", "surface": "Surface (measured range)"}


class LegendBar(QWidget):
    """The scale's colours, lowest left, with the below/above swatches at the ends."""

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.scale: Optional[ColourScale] = None
        self.setMinimumHeight(18)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Fixed)

    def set_scale(self, scale: ColourScale) -> None:
        self.scale = scale
        self.update()

    def paintEvent(self, event: QPaintEvent) -> None:  # noqa: N802 (Qt)
        if self.scale is None:
            return
        p = QPainter(self)
        colours = [self.scale.below] + [tuple(c) for c in self.scale.table()] + [self.scale.above]
        w, h = self.width(), self.height()
        end = max(6, w // 14)  # the below/above swatches
        inner = w - 2 * end - 4
        p.fillRect(0, 0, end, h, QColor(*colours[0]))
        p.fillRect(w - end, 0, end, h, QColor(*colours[-1]))
        n = len(colours) - 2
        for i, c in enumerate(colours[1:-1]):
            x0 = end + 2 + int(round(i * inner / n))
            x1 = end + 2 + int(round((i + 1) * inner / n))
            p.fillRect(x0, 0, max(x1 - x0, 1), h, QColor(*c))
        p.end()


class ScaleEditor(QWidget):
    """Preset, range, band width, continuous, Reset; applied live."""

    specChanged = Signal(object)  # dict: preset, low, high, step (None = the preset's)
    resetRequested = Signal()

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self._busy = False
        self._custom_range = False
        self._custom_step = False
        self.preset = QComboBox()
        for key, text in PRESET_LABELS.items():
            self.preset.addItem(text, key)
        self.preset.setToolTip("Tolerance: bands at the tolerance limits (green inside the zone), as the report "
                               "by default. Surface: a range from the measured deviations, to see the surface's "
                               "shape; defects beyond it take the above/below colours")
        self.low, self.high, self.step = (self._spin(-1e3, 1e3) for _ in range(3))
        self.step.setRange(0.0, 1e3)
        self.low.setToolTip("Lowest deviation of the scale (mm); below it: the 'below' colour")
        self.high.setToolTip("Highest deviation of the scale (mm); above it: the 'above' colour")
        self.step.setToolTip("Band width (mm); the range holds a whole number of bands")
        self.continuous = QCheckBox("Continuous")
        self.continuous.setToolTip("A continuous colour ramp instead of bands")
        self.reset = QPushButton("Reset")
        self.reset.setToolTip("Back to the preset's own range and bands")
        self.legend = LegendBar()
        self.legend.setToolTip("The colours of the scale, lowest left; the end swatches are below / above the range")
        self.info = QLabel("")
        self.info.setWordWrap(True)
        self.info.setStyleSheet("color: #555;")
        form = QFormLayout()
        form.setContentsMargins(0, 0, 0, 0)
        form.addRow("Preset", self.preset)
        rng = QHBoxLayout()
        rng.addWidget(self.low)
        rng.addWidget(QLabel("to"))
        rng.addWidget(self.high)
        form.addRow("Range (mm)", rng)
        stp = QHBoxLayout()
        stp.addWidget(self.step, 1)
        stp.addWidget(self.continuous)
        form.addRow("Band (mm)", stp)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(4, 4, 4, 4)
        lay.addLayout(form)
        row = QHBoxLayout()
        row.addWidget(self.legend, 1)
        row.addWidget(self.reset)
        lay.addLayout(row)
        lay.addWidget(self.info)
        lay.addStretch(1)
        self.preset.currentIndexChanged.connect(self._preset_changed)
        self.low.valueChanged.connect(lambda _: self._edited("range"))
        self.high.valueChanged.connect(lambda _: self._edited("range"))
        self.step.valueChanged.connect(lambda _: self._edited("step"))
        self.continuous.toggled.connect(lambda _: self._edited("step"))
        self.reset.clicked.connect(self._reset)

    @staticmethod
    def _spin(lo: float, hi: float) -> QDoubleSpinBox:
        s = QDoubleSpinBox()
        s.setDecimals(4)
        s.setRange(lo, hi)
        s.setSingleStep(0.005)
        s.setKeyboardTracking(False)  # apply when the typing is done, not per keystroke
        s.setAlignment(Qt.AlignmentFlag.AlignRight)
        return s

    # ------------------------------------------------------------------ requests
    def spec(self) -> dict[str, Any]:
        """The request the widgets show."""
        d: dict[str, Any] = {"preset": self.preset.currentData(), "low": None, "high": None, "step": None}
        if self._custom_range:
            d["low"], d["high"] = self.low.value(), self.high.value()
        if self.continuous.isChecked():
            d["step"] = 0.0
        elif self._custom_step:
            d["step"] = self.step.value()
        return d

    def _edited(self, what: str) -> None:
        if self._busy:
            return
        if what == "range":
            self._custom_range = True
        else:
            self._custom_step = True
        self.specChanged.emit(self.spec())

    def _preset_changed(self, _: int) -> None:
        if self._busy:
            return
        self._custom_range = self._custom_step = False
        self._busy = True
        self.continuous.setChecked(False)
        self._busy = False
        self.specChanged.emit(self.spec())

    def _reset(self) -> None:
        self._custom_range = self._custom_step = False
        self._busy = True
        self.continuous.setChecked(False)
        self._busy = False
        self.resetRequested.emit()

    def set_spec(self, spec: dict[str, Any]) -> None:
        """Show a request (e.g. a reopened session's) without emitting."""
        self._busy = True
        try:
            self.preset.setCurrentIndex(max(0, self.preset.findData(spec.get("preset") or "tolerance")))
            self._custom_range = spec.get("low") is not None
            self._custom_step = spec.get("step") not in (None, 0.0)
            self.continuous.setChecked(spec.get("step") == 0.0)
        finally:
            self._busy = False

    # ------------------------------------------------------------------ the scale got
    def show_scale(self, scale: ColourScale) -> None:
        """Show the resolved scale: its range, band width and legend."""
        self._busy = True
        try:
            self.low.setValue(scale.low)
            self.high.setValue(scale.high)
            if scale.banded:
                self.step.setValue(scale.step)
            self.step.setEnabled(scale.banded)
        finally:
            self._busy = False
        self.legend.set_scale(scale)
        bands = f"{scale.n_bands} bands of {scale.step:.4g} mm" if scale.banded else "continuous"
        self.info.setText(f"{scale.preset}: {scale.low:+.4g} .. {scale.high:+.4g} mm, {bands}")
