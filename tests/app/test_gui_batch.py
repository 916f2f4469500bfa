"""STEP/IGES CAD and batch folders in the GUI (issue 13), driven as a user
would: the CAD dialog offers B-rep files and a STEP file dropped on the CAD
box (or on the window) is read with its B-rep features; a finished batch
folder lists its parts with their verdicts, and opening one reopens its saved
session in the window, also when the batch folder was moved."""
from __future__ import annotations

import shutil

import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QFileDialog

from app.batch_view import VERDICT_COLORS
from bofr_core import session
from bofr_core.batch import BatchResult, PartResult, PartSpec, write_summary
from bofr_core.batch.summary import part_result
from guitools import drop, wait_idle


@pytest.fixture
def batch_folder(tmp_path, core_inspection, demo_paths):
    """A finished batch as ``bofr batch`` leaves it: two inspected parts and one that failed."""
    out = tmp_path / "batch"
    parts = []
    for serial in ("SN-001", "SN-002"):
        d = out / serial
        session.write_outputs(core_inspection, d)
        parts.append(part_result(PartSpec(serial, str(demo_paths[1])), d, "done", session.result_dict(core_inspection)))
    parts.append(PartResult("SN-003", str(out / "missing.ply"), str(out / "SN-003"), "failed", "ERROR",
                            error="InputError: scan missing.ply: file not found"))
    write_summary(BatchResult(str(demo_paths[0]), str(out), parts, 1.0, 1.0, core_inspection.settings.to_dict()))
    return out


def test_a_batch_folder_lists_its_parts_and_opens_one(window, qtbot, batch_folder, monkeypatch, core_inspection):
    monkeypatch.setattr(QFileDialog, "getExistingDirectory", lambda *a, **k: str(batch_folder))
    view, c = window.batch, window.controller
    qtbot.mouseClick(view.browse, Qt.MouseButton.LeftButton)
    assert window.docks["batch"].isVisible()
    qtbot.waitUntil(lambda: view.open_part.isVisible() and view.open_part.height() > 0, timeout=5000)
    t = view.table
    assert t.rowCount() == 3
    assert [t.item(i, 0).text() for i in range(3)] == ["SN-001", "SN-002", "SN-003"]
    verdict = view.batch.parts[0].verdict
    assert t.item(0, 1).text() == verdict and t.item(2, 1).text() == "ERROR"
    assert t.item(0, 1).foreground().color() == VERDICT_COLORS[verdict]
    assert "file not found" in t.item(2, 5).text() and "3 parts" in view.summary.text()

    t.selectRow(2)  # the failed part has no session to open
    assert not view.open_part.isEnabled()
    t.selectRow(1)
    assert view.open_part.isEnabled()
    qtbot.mouseClick(view.open_part, Qt.MouseButton.LeftButton)
    qtbot.waitUntil(lambda: c.inspection is not None and not c.busy, timeout=30_000)
    assert c.inspection.selected == core_inspection.selected
    assert window.statusBar().currentMessage().startswith(f"session {batch_folder / 'SN-002'} reopened")


def test_a_moved_batch_folder_still_opens_its_parts(window, qtbot, batch_folder, tmp_path):
    moved = shutil.move(str(batch_folder), str(tmp_path / "moved"))
    drop(window, [moved])  # a folder with batch.json dropped on the window: the batch view
    view, c = window.batch, window.controller
    assert view.table.rowCount() == 3
    qtbot.waitUntil(lambda: view.table.visualItemRect(view.table.item(0, 0)).height() > 0, timeout=5000)
    pos = view.table.visualItemRect(view.table.item(0, 0)).center()
    qtbot.mouseClick(view.table.viewport(), Qt.MouseButton.LeftButton, pos=pos)  # a view takes the press first
    qtbot.mouseDClick(view.table.viewport(), Qt.MouseButton.LeftButton, pos=pos)
    qtbot.waitUntil(lambda: c.inspection is not None and not c.busy, timeout=30_000)
    assert str(tmp_path / "moved" / "SN-001") in window.statusBar().currentMessage()


def test_a_folder_that_is_not_a_batch_says_so(window, qtbot, tmp_path, monkeypatch):
    shown = []
    monkeypatch.setattr("PySide6.QtWidgets.QMessageBox.critical", lambda p, title, text, *a: shown.append(text))
    assert not window.batch.load(tmp_path)
    assert shown and "batch.json" in shown[0]


def test_the_cad_dialog_offers_step_and_iges(window, monkeypatch):
    seen = {}

    def dialog(parent, caption, folder, filters, *a, **k):
        seen[caption] = filters
        return "", ""

    monkeypatch.setattr(QFileDialog, "getOpenFileName", dialog)
    window.actions["open_cad"].trigger()
    window.actions["open_scan"].trigger()
    cad, scan = seen["Open the CAD"], seen["Open the SCAN"]
    for glob in ("*.step", "*.stp", "*.iges", "*.igs", "*.stl", "*.ply"):
        assert glob in cad
    for glob in ("*.xyz", "*.pts", "*.ply"):
        assert glob in scan
    assert "*.step" not in scan


def test_a_step_cad_dropped_is_read_with_its_features(window, qtbot, tmp_path):
    gmsh = pytest.importorskip("gmsh")
    from bofr_core.brep import quiet

    path = tmp_path / "panel.step"
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("panel")
        occ = gmsh.model.occ
        out, _ = occ.cut([(2, occ.addRectangle(0, 0, 0, 120, 80))], [(2, occ.addDisk(40, 40, 0, 6, 6))])
        occ.synchronize()
        with quiet():
            gmsh.write(str(path))
    finally:
        gmsh.finalize()
    c = window.controller
    drop(window.inputs.boxes["cad"], [path])
    qtbot.waitUntil(lambda: c.meshes["cad"] is not None and not c.busy, timeout=60_000)
    assert c.paths["cad"] == path and c.infos["cad"].features is not None
    assert len(c.infos["cad"].features["holes"]) == 1
    assert "panel.step" in window.inputs.boxes["cad"].name.text()
    other = tmp_path / "scan_of_the_model.stp"  # the name says scan, the CAD slot is taken: the format decides
    other.write_bytes(path.read_bytes())
    drop(window, [other])
    qtbot.waitUntil(lambda: c.paths["cad"] == other and not c.busy, timeout=60_000)
    wait_idle(qtbot, window)
