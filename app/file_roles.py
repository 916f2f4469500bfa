"""Input files and the window's small print
=========================================

The file dialogs' filters (the CAD: STEP/IGES B-rep or a mesh; the SCAN: a
mesh or a point cloud) and which input a dropped or recent file most likely
is: a B-rep can only be the CAD and a point cloud only the scan, else the
name says it (``part_cad.stl``, ``scan_03.ply``), else the first empty slot.
Also the tooltips of the buttons Qt makes itself (:func:`tip_qt_buttons`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

from PySide6.QtWidgets import QAbstractButton, QTabBar, QToolButton, QWidget

from bofr_core.brep import CAD_FORMATS
from bofr_core.io import POINT_FORMATS, READ_FORMATS


def _globs(suffixes: Sequence[str]) -> str:
    return " ".join(f"*{x}" for x in suffixes)


MESH_FILTER = f"Meshes ({_globs(READ_FORMATS)});;All files (*)"
CAD_FILTER = (f"CAD: B-rep or mesh ({_globs(CAD_FORMATS + READ_FORMATS)});;STEP and IGES ({_globs(CAD_FORMATS)});;"
              + MESH_FILTER)
SCAN_FILTER = (f"Scans: meshes and point clouds ({_globs(READ_FORMATS + POINT_FORMATS)});;"
               f"Point clouds ({_globs(POINT_FORMATS)});;" + MESH_FILTER)
FILTERS = {"cad": CAD_FILTER, "scan": SCAN_FILTER}


def name_hint(path: Path) -> Optional[str]:
    """``"cad"`` or ``"scan"`` when the file name says so, else None."""
    n = path.stem.lower()
    if "cad" in n or "nominal" in n:
        return "cad"
    if "scan" in n:
        return "scan"
    return None


def role_hint(path: Path) -> Optional[str]:
    """``"cad"`` for a STEP/IGES file, ``"scan"`` for a point cloud (only they can be), else by the name."""
    ext = path.suffix.lower()
    if ext in CAD_FORMATS:
        return "cad"
    return "scan" if ext in POINT_FORMATS else name_hint(path)


def role_for(path: Path, empty: list[str]) -> str:
    """Which input a dropped file most likely is: by its format or name, else the first empty slot."""
    return role_hint(path) or (empty[0] if empty else "scan")


#: Tooltips of the buttons Qt makes itself (dock title bars, tab and tool bar scrolling).
QT_BUTTON_TIPS = {"qt_dockwidget_floatbutton": "Undock this panel (or dock it back)",
                  "qt_dockwidget_closebutton": "Close this panel (View menu: show it again)",
                  "ScrollLeftButton": "Show the tabs to the left", "ScrollRightButton": "Show the tabs to the right",
                  "qt_toolbar_ext_button": "More tools", "qt_menubar_ext_button": "More menus",
                  "qt_tableview_cornerbutton": "Select the whole table"}


def tip_qt_buttons(window: QWidget) -> None:
    """Tooltips (:data:`QT_BUTTON_TIPS`) on the buttons Qt made itself inside ``window``, where they have none."""
    for b in window.findChildren(QAbstractButton):
        tip = QT_BUTTON_TIPS.get(b.objectName())
        if tip is None and isinstance(b, QToolButton) and isinstance(b.parent(), QTabBar):
            tip = "Show more tabs"
        if tip and not b.toolTip():
            b.setToolTip(tip)
