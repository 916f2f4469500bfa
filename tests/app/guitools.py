"""Helpers of the GUI tests (imported by conftest.py and the test modules)."""
from __future__ import annotations

import multiprocessing
import time
from pathlib import Path

from PySide6.QtCore import QElapsedTimer, QPoint, Qt, QTimer
from PySide6.QtWidgets import QApplication

from app import worker
from app.main import dispose
from bofr_core import pipeline

LONG = 120_000  # ms: generous timeout of a small run on a loaded 2-core machine


def click_3d(qtbot, scene, point) -> None:
    """A left click (press and release, no drag) on the 3D view over a 3D point."""
    scene.render_now()
    x, y = scene.display_position(point)
    qtbot.mouseClick(scene.plotter, Qt.MouseButton.LeftButton, pos=QPoint(int(round(x)), int(round(y))))


def drawn(scene, name) -> bool:
    """An overlay is in the 3D view (point labels add ``name-points`` and ``name-labels``)."""
    return any(k == name or k.startswith(name + "-") for k in scene.plotter.actors)


def fast_settings(**kw) -> pipeline.InspectionSettings:
    """A quick inspection: thin-sheet registrar, 5 evaluations, in-process."""
    s = pipeline.InspectionSettings(method="sheet", evals=5, workers=1)
    for k, v in kw.items():
        setattr(s, k, v)
    return s



def open_inputs(qtbot, w, cad: Path, scan: Path) -> None:
    """Open both inputs through the controller and wait until they are read."""
    c = w.controller
    c.open_input("cad", cad)
    c.open_input("scan", scan)
    qtbot.waitUntil(lambda: c.meshes["cad"] is not None and c.meshes["scan"] is not None and not c.busy,
                    timeout=30_000)


class StallMeter:
    """Largest gap between ticks of a 10 ms QTimer: how long the event loop stalled."""

    def __init__(self, interval_ms: int = 10) -> None:
        self.timer = QTimer()
        self.timer.setInterval(interval_ms)
        self.timer.timeout.connect(self._tick)
        self.clock = QElapsedTimer()
        self.last = None
        self.max_gap_ms = 0.0
        self.ticks = 0
        self.gaps: list[tuple[float, float]] = []  # (when, gap) of gaps over 50 ms

    def _tick(self) -> None:
        now = self.clock.nsecsElapsed() / 1e6
        if self.last is not None:
            gap = now - self.last
            if gap > 50:
                self.gaps.append((now, gap))
            self.max_gap_ms = max(self.max_gap_ms, gap)
        self.last = now
        self.ticks += 1

    def start(self) -> None:
        self.clock.start()
        self.last = None
        self.timer.start()

    def stop(self) -> None:
        self.timer.stop()

    def close(self) -> None:
        """Delete the timer on this thread (not later from a garbage collection elsewhere)."""
        self.timer.stop()
        self.timer.timeout.disconnect()
        self.timer.deleteLater()


def wait_idle(qtbot, w, timeout: int = 30_000) -> None:
    qtbot.waitUntil(lambda: not w.controller.busy, timeout=timeout)
    time.sleep(0.01)


class LeakCheck:
    """What a test leaves behind (napari's ``make_napari_viewer`` check):
    top-level widgets that did not exist when it was made, running worker
    QThreads, child processes."""

    def __init__(self) -> None:
        self.before = QApplication.topLevelWidgets()  # held: their ids stay unique
        self.known = {id(w) for w in self.before}

    def finish(self) -> list[str]:
        """Describe every leak, then clean it up so that it cannot disturb the next
        test (threads joined, widgets closed and deleted, processes terminated).
        Also deletes what was closed and collects the garbage on this (GUI) thread."""
        problems = []
        threads = worker.running_threads()
        if threads:
            problems.append(f"{len(threads)} running worker QThread(s)")
            worker.wait_all(20_000)
        dispose()  # deletes the widgets closed with WA_DeleteOnClose or by qtbot
        widgets = [w for w in QApplication.topLevelWidgets() if id(w) not in self.known]
        if widgets:
            problems.append("top-level widget(s) " + ", ".join(_describe(w) for w in widgets))
            for w in widgets:
                w.close()
                w.deleteLater()
            dispose()
        children = multiprocessing.active_children()  # also reaps the finished ones
        if children:
            problems.append("child process(es) " + ", ".join(f"{p.name} (pid {p.pid})" for p in children))
            for p in children:
                p.terminate()
                p.join(5.0)
        return problems


def _describe(w) -> str:
    try:
        return f"{type(w).__name__}({w.objectName() or w.windowTitle()!r})"
    except RuntimeError:  # deleted meanwhile
        return type(w).__name__


def drop(widget, paths) -> None:
    """Drop local files on ``widget`` as a file manager would."""
    from PySide6.QtCore import QMimeData, QPointF, Qt, QUrl
    from PySide6.QtGui import QDropEvent

    md = QMimeData()
    md.setUrls([QUrl.fromLocalFile(str(p)) for p in paths])
    ev = QDropEvent(QPointF(10, 10), Qt.DropAction.CopyAction, md, Qt.MouseButton.NoButton,
                    Qt.KeyboardModifier.NoModifier)
    widget.dropEvent(ev)
