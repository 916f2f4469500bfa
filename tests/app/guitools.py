"""Helpers of the GUI tests (imported by conftest.py and the test modules)."""
from __future__ import annotations

import time
from pathlib import Path

from PySide6.QtCore import QElapsedTimer, QTimer

from bofr_core import pipeline

LONG = 120_000  # ms: generous timeout of a small run on a loaded 2-core machine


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
