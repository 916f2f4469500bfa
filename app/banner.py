"""Warning banner
==============

Over the 3D view, in plain words, what makes the shown result doubtful:
registrations that did not converge (stopped at their iteration cap) or were
stopped by the time guard, a search that ran out of its time limit. The
sentences are the core's (:func:`bofr_core.scan_part.convergence_warnings`,
the same as in the summary and the report); the banner is hidden when there
are none.
"""
from __future__ import annotations

from html import escape
from typing import Any, Optional

from PySide6.QtCore import Qt
from PySide6.QtWidgets import QLabel, QWidget


def run_warnings(insp: Any) -> list[str]:
    """The convergence and time-guard sentences of ``insp`` (empty when all is well)."""
    from bofr_core.scan_part import convergence_warnings

    return [] if insp is None else list(convergence_warnings(insp.search))


def status_note(insp: Any) -> str:
    """A short clause for the status line ("" when all is well)."""
    w = run_warnings(insp)
    if not w:
        return ""
    return f"; WARNING: {w[0]}" + (f" (and {len(w) - 1} more: see the banner)" if len(w) > 1 else "")


class WarningBanner(QLabel):
    """A yellow strip listing :func:`run_warnings`; hidden without any."""

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.setWordWrap(True)
        self.setTextFormat(Qt.TextFormat.RichText)
        self.setStyleSheet("background: #fff3c4; color: #5c3c00; border: 1px solid #e0b000; padding: 4px 8px;")
        self.setToolTip("The registrations of this inspection did not all converge or were stopped by the time "
                        "guard: compare the members on the Pareto front, raise the budget or the time limit")
        self.lines: list[str] = []
        self.hide()

    def show_inspection(self, insp: Any) -> None:
        """Show the warnings of ``insp`` (None: hide)."""
        self.lines = run_warnings(insp)
        self.setText("<b>Check this result:</b> " + "<br>".join(escape(x[0].upper() + x[1:]) for x in self.lines))
        self.setVisible(bool(self.lines))
