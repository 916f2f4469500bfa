"""Live Pareto front
=================

Every evaluation of the search on the two objectives (Hausdorff vs strain, or
vs stretch for BOFR-1), coloured by QoS, the non-dominated front as a line,
the recommended member as a star and the shown member as a ring. Points
appear as the evaluations finish. Clicking a point emits
:attr:`ParetoPlot.memberSelected`.

The figure is drawn by matplotlib's Agg renderer on a worker thread
(:class:`ParetoFigure`, no pyplot) and the GUI thread only paints the
finished image: a matplotlib draw costs 50-300 ms on a loaded machine, which
as a slot would stall the event loop while a search runs. Requests are
coalesced (at most one render in flight, the latest state wins) and each
rendered frame carries the display positions of its points for picking.

The widget only draws what it is given: evaluation records
(``Evaluation.to_dict()``), the front's indices and the recommended member,
as the core computed them.
"""
from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np
from PySide6.QtCore import QPoint, Qt, QTimer, Signal, Slot
from PySide6.QtGui import QImage, QMouseEvent, QPainter, QPaintEvent, QResizeEvent
from PySide6.QtWidgets import QHBoxLayout, QLabel, QPushButton, QSizePolicy, QVBoxLayout, QWidget

from . import worker
from .pareto_figure import Frame, ParetoFigure, PlotState, finite, objectives_of, params_of

#: Pixels within which a click picks a point.
PICK_RADIUS_PX = 10.0
#: Coalescing delay of redraws while points stream in, ms.
REDRAW_MS = 150



class _Canvas(QWidget):
    """Paints the last rendered frame; reports clicks and resizes."""

    clicked = Signal(QPoint)
    resized = Signal()

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.image: Optional[QImage] = None
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.setMinimumSize(260, 220)
        self.setAttribute(Qt.WidgetAttribute.WA_OpaquePaintEvent)

    def paintEvent(self, event: QPaintEvent) -> None:  # noqa: N802 (Qt)
        p = QPainter(self)
        p.fillRect(self.rect(), Qt.GlobalColor.white)
        if self.image is not None:  # scaled while a render at a new size is pending
            p.drawImage(self.rect(), self.image)
        p.end()

    def mousePressEvent(self, event: QMouseEvent) -> None:  # noqa: N802 (Qt)
        if event.button() == Qt.MouseButton.LeftButton:
            self.clicked.emit(event.position().toPoint())

    def resizeEvent(self, event: QResizeEvent) -> None:  # noqa: N802 (Qt)
        self.resized.emit()


class ParetoPlot(QWidget):
    """Scatter of the evaluations with the Pareto front.

    Signals
    -------
    memberSelected(int)
        The user clicked evaluation ``index``.
    acceptRecommended()
        The user asked to return to the recommended member.
    """

    memberSelected = Signal(int)
    acceptRecommended = Signal()

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.canvas = _Canvas()
        self.header = QLabel("No search yet")
        self.info = QLabel("No evaluation yet")
        self.info.setWordWrap(True)
        self.accept_button = QPushButton("Accept recommended")
        self.accept_button.setToolTip("Show the search's recommended member again (the optimality heuristic's "
                                      "choice on the Pareto front)")
        self.accept_button.setEnabled(False)
        self.accept_button.clicked.connect(self.acceptRecommended)
        row = QHBoxLayout()
        row.addWidget(self.info, 1)
        row.addWidget(self.accept_button)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.header)
        lay.addWidget(self.canvas, 1)
        lay.addLayout(row)

        self.state = PlotState()
        self.total: Optional[int] = None
        self.param_names: tuple[str, ...] = ()
        self.frame: Optional[Frame] = None
        self.render_count = 0
        self._figure = ParetoFigure()
        self._rendering: Optional[worker.Worker] = None
        self._dirty = False
        self._closed = False
        self._timer = QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.timeout.connect(self._render)
        self.canvas.clicked.connect(self._on_click)
        self.canvas.resized.connect(lambda: self._schedule(100))
        self._update_labels()

    # ------------------------------------------------------------------ feeding
    def _set(self, delay_ms: int = 0, **changes: Any) -> None:
        self.state = PlotState(**{**self.state.__dict__, **changes})
        self._update_labels()
        self._schedule(delay_ms)

    def start(self, method: str, total: Optional[int] = None, param_names: Sequence[str] = ()) -> None:
        """Forget every point: a new search with ``method``, budget ``total`` and
        registrar parameters ``param_names``."""
        self.total, self.param_names = total, tuple(param_names)
        self._set(evaluations={}, front=(), selected=None, recommended=None, provisional=True,
                  objectives=objectives_of(method))

    def add_evaluation(self, ev: dict, pareto: Sequence[int], best: Optional[int] = None) -> None:
        """Add one finished evaluation, the front after it and the core's current
        choice ``best`` (rendering coalesced)."""
        evs = dict(self.state.evaluations)
        evs[int(ev["index"])] = dict(ev)
        rec = (None if best is None else int(best)) if self.state.provisional else self.state.recommended
        self._set(REDRAW_MS, evaluations=evs, front=tuple(int(i) for i in pareto), recommended=rec)

    def set_result(self, evaluations: Sequence[dict], pareto: Sequence[int], selected: Optional[int],
                   recommended: Optional[int], method: Optional[str] = None, param_names: Sequence[str] = ()
                   ) -> None:
        """Show a finished (or reopened) search at once."""
        self.total = len(evaluations)
        self.param_names = tuple(param_names) or self.param_names
        self._set(evaluations={int(e["index"]): dict(e) for e in evaluations}, front=tuple(int(i) for i in pareto),
                  selected=None if selected is None else int(selected),
                  recommended=None if recommended is None else int(recommended), provisional=False,
                  objectives=objectives_of(method) if method else self.state.objectives)

    def set_selected(self, index: Optional[int]) -> None:
        """Ring the shown member."""
        self._set(selected=None if index is None else int(index))

    # ------------------------------------------------------------------ queries (also for tests)
    @property
    def selected(self) -> Optional[int]:
        return self.state.selected

    @property
    def recommended(self) -> Optional[int]:
        return self.state.recommended

    def xy(self, index: int) -> Optional[tuple[float, float]]:
        """Objective values of evaluation ``index``, or None when not plotted."""
        return self.state.xy(int(index))

    def plotted_indices(self) -> list[int]:
        """Indices of the evaluations drawn as points (feasible then infeasible)."""
        good, bad = self.state.points()
        return good + bad

    def front_line_data(self) -> np.ndarray:
        """Vertices of the front line, shape (k, 2)."""
        return self.state.front_xy()

    def is_current(self) -> bool:
        """The shown frame is of the current state and no render is pending."""
        return (self.frame is not None and self.frame.state is self.state and self._rendering is None
                and not self._timer.isActive())

    def widget_pos(self, index: int) -> Optional[QPoint]:
        """Where evaluation ``index`` is in the shown frame, in canvas pixels."""
        f = self.frame
        if f is None or int(index) not in f.indices:
            return None
        dx, dy = f.display_xy[f.indices.index(int(index))]
        return QPoint(int(round(dx / f.ratio)), int(round((f.height_px - dy) / f.ratio)))

    def index_at(self, pos: QPoint) -> Optional[int]:
        """The drawn evaluation nearest to canvas point ``pos`` within the pick radius."""
        f = self.frame
        if f is None or not f.indices:
            return None
        x, y = pos.x() * f.ratio, f.height_px - pos.y() * f.ratio
        d = np.hypot(f.display_xy[:, 0] - x, f.display_xy[:, 1] - y)
        k = int(np.argmin(d))
        return f.indices[k] if d[k] <= PICK_RADIUS_PX * f.ratio else None

    # ------------------------------------------------------------------ rendering
    def shutdown(self, timeout_ms: int = 5000) -> None:
        """Stop rendering and wait for a render in flight (before the window goes)."""
        self._closed = True
        self._timer.stop()
        r = self._rendering
        if r is not None and r.qthread is not None:
            try:
                r.qthread.wait(timeout_ms)
            except RuntimeError:  # already deleted
                pass

    def _schedule(self, delay_ms: int = 0) -> None:
        if self._closed:
            return
        if self._rendering is not None:
            self._dirty = True
        elif not self._timer.isActive() or delay_ms == 0:
            self._timer.start(delay_ms)

    def _render(self) -> None:
        if self._closed:
            return
        if self._rendering is not None:
            self._dirty = True
            return
        self._dirty = False
        ratio = float(self.canvas.devicePixelRatioF() or 1.0)
        w = worker.Worker(self._figure.render, self.state, self.canvas.width(), self.canvas.height(), ratio)
        w.succeeded.connect(self._on_rendered)
        w.failed.connect(self._on_render_failed)
        self._rendering = w
        worker.start(w)

    @Slot(object)
    def _on_rendered(self, frame: Frame) -> None:
        self._rendering = None
        self.frame = frame
        self.render_count += 1
        self.canvas.image = frame.image
        self.canvas.update()
        if self._dirty or frame.state is not self.state:
            self._schedule(0)

    @Slot(object)
    def _on_render_failed(self, exc: BaseException) -> None:
        self._rendering = None
        self.header.setText(f"the plot could not be drawn: {exc}")

    def _update_labels(self) -> None:
        s = self.state
        n = len(s.evaluations)
        nf = sum(1 for e in s.evaluations.values() if not e.get("ok", True))
        of = f" of {self.total}" if self.total else ""
        self.header.setText(f"{n}{of} evaluations, {len(s.front)} on the Pareto front"
                            + (f", {nf} failed" if nf else "") + ("" if s.provisional or not n else ", search done"))
        self.accept_button.setEnabled(not s.provisional and s.recommended is not None
                                      and s.selected != s.recommended)
        idx = s.selected if s.selected is not None else s.recommended
        ev = s.evaluations.get(idx) if idx is not None else None
        if ev is None:
            self.info.setText("No member shown yet" if n else "No evaluation yet")
            return
        params = ", ".join(f"{k} = {float(v):.4g}" for k, v in params_of(ev, self.param_names).items())
        tag = "recommended" if idx == s.recommended and not s.provisional else (
            "shown" if idx == s.selected else "recommended so far")
        vals = "  ".join(f"{k} {float(ev[k]):.3g}" for k in (*s.objectives, "qos") if finite(ev.get(k)))
        self.info.setText(f"#{idx} ({tag}): {params}\n{vals}")

    def _on_click(self, pos: QPoint) -> None:
        idx = self.index_at(pos)
        if idx is not None:
            self.memberSelected.emit(idx)
