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


# ---------------------------------------------------------------- running a batch from the window
def grid_plate(h: float, sag: float = 0.0, seed: int = 0):
    """A tiny 60 x 40 mm plate on a grid of step ``h``, bent by ``sag`` (a few hundred vertices)."""
    import numpy as np

    from bofr_core.mesh import Mesh

    xs, ys = np.meshgrid(np.arange(0.0, 60.0 + 1e-9, h), np.arange(0.0, 40.0 + 1e-9, h), indexing="ij")
    nx, ny = xs.shape
    z = sag * np.sin(np.pi * xs / 60.0) + 0.003 * np.random.default_rng(seed).standard_normal(xs.shape)
    i = (np.arange(nx - 1)[:, None] * ny + np.arange(ny - 1)[None, :]).ravel()
    return Mesh(np.c_[xs.ravel(), ys.ravel(), z.ravel()], np.r_[np.c_[i, i + ny, i + 1], np.c_[i + 1, i + ny, i + ny + 1]])


@pytest.fixture
def lot(tmp_path):
    """A CAD and a folder of scans: two tiny virtual parts and one unreadable scan."""
    from bofr_core.io import write_mesh

    scans = tmp_path / "scans"
    scans.mkdir()
    write_mesh(tmp_path / "cad.ply", grid_plate(5.0))
    for k in (1, 2):
        write_mesh(scans / f"sn{k}.ply", grid_plate(4.0, sag=1.0, seed=k))
    (scans / "sn9.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    return tmp_path


def _batch_dialog(window, lot, out, evals):
    from bofr_core.pipeline import InspectionSettings

    window.settings_panel.set_settings(InspectionSettings(method="sheet", evals=evals, workers=1))
    window.actions["run_batch"].trigger()
    dlg = window.batch_run
    assert dlg.isVisible()
    dlg.cad.setText(str(lot / "cad.ply"))
    dlg.add_scans([lot / "scans"])
    dlg.output.setText(str(out))
    dlg.workers.setValue(1)
    assert dlg.run_button.isEnabled()
    return dlg


def _tree(pid):
    import psutil

    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def test_run_batch_from_the_window_lists_the_parts_with_the_exit_status(window, qtbot, lot):
    dlg = _batch_dialog(window, lot, lot / "lot", evals=2)
    from PySide6.QtWidgets import QAbstractButton, QAbstractSpinBox, QLineEdit, QListWidget

    for kind in (QAbstractButton, QLineEdit, QAbstractSpinBox, QListWidget):  # every control says what it does
        for w in dlg.findChildren(kind):
            assert w.toolTip() or isinstance(w.parent(), QAbstractSpinBox), f"{w} has no tooltip"
    cmd = dlg.command.toPlainText()
    assert " -m bofr_core batch " in cmd and "--evals 2" in cmd and "--workers 1" in cmd and "--method sheet" in cmd
    seen = []
    dlg.process.progressed.connect(lambda done, total, msg: seen.append((done, total)))
    qtbot.mouseClick(dlg.run_button, Qt.MouseButton.LeftButton)
    assert dlg.process.running and dlg.cancel_button.isEnabled()
    with qtbot.waitSignal(dlg.batchEnded, timeout=180_000) as ended:
        pass
    out, code, text, ok = ended.args
    assert code == 3 and not ok, "\n".join(dlg.process.stderr[-20:])
    assert text.startswith("Batch finished: 1 part could not be inspected (3 parts: ")
    assert (3, 3) in seen and dlg.progress.value() == 3  # parts done / total, from the CLI's progress lines
    view = window.batch
    assert window.docks["batch"].isVisible() and view.folder == (lot / "lot").resolve()
    t = view.table
    rows = {t.item(i, 0).text(): t.item(i, 1).text() for i in range(t.rowCount())}
    assert set(rows) == {"sn1", "sn2", "sn9"} and rows["sn9"] == "ERROR"
    assert rows["sn1"] in ("PASS", "FAIL") and rows["sn2"] in ("PASS", "FAIL")
    assert view.run_status.isVisible() and "could not be inspected" in view.run_status.text()
    assert window.statusBar().currentMessage() == text
    assert not dlg.process.running and dlg.run_button.isEnabled() and not _tree(dlg.process.pid)
    dlg.close()


def test_cancel_a_batch_stops_the_child_and_its_dask_workers(window, qtbot, lot):
    import os
    import time

    import psutil

    dlg = _batch_dialog(window, lot, lot / "lot", evals=40)
    msgs = []
    dlg.process.progressed.connect(lambda done, total, msg: msgs.append(msg))
    dlg.start()
    pid = dlg.process.pid
    tree: list = []

    def workers_up():  # the cluster is up and the parts are submitted: the Dask worker runs one
        tree[:] = _tree(pid)
        return any("parts to inspect" in m for m in msgs) and len(tree) >= 1

    qtbot.waitUntil(workers_up, timeout=120_000)
    t0 = time.perf_counter()
    with qtbot.waitSignal(dlg.batchEnded, timeout=60_000) as ended:
        qtbot.mouseClick(dlg.cancel_button, Qt.MouseButton.LeftButton)
    out, code, text, ok = ended.args
    assert text.startswith("Batch cancelled") and not ok and "cancelled" in dlg.status.text()
    assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    for p in tree:  # every process the batch started is gone (none reparented and left running)
        assert not p.is_running() or p.status() == psutil.STATUS_ZOMBIE, p

    def group_gone():  # nothing left in the batch's process group (the killed ones are reaped in a moment)
        try:
            os.killpg(pid, 0)
        except ProcessLookupError:
            return True
        return False

    qtbot.waitUntil(group_gone, timeout=10_000)
    print(f"cancel: exit code {code}, {len(tree)} descendants, {time.perf_counter() - t0:.1f} s")
    assert not (lot / "lot" / "batch.json").exists() and window.batch.batch is None
    assert "cancelled" in window.batch.run_status.text()
    dlg.close()


def test_the_dialog_passes_the_window_settings_as_bofr_batch_flags(tmp_path):
    """Every setting with a flag survives the trip through the command line; the others are named."""
    from app.batch_run import batch_argv
    from bofr_core.cli import _settings_from, build_parser
    from bofr_core.pipeline import InspectionSettings

    s = InspectionSettings(method="bofr2", evals=7, tolerance=0.8, noise=0.03, w=0.2, seed=5, align=False,
                           max_scan_triangles=5000, elastic_limit=True, bounds={"lam": (0.1, 10.0)},
                           time_limit=60.0, cad_chord_tol=0.004, cad_side="inner", cad_units="m", scan_units="in",
                           alignment="holes:H1,H2", alpha=0.01)
    argv, dropped = batch_argv(tmp_path / "cad.step", [tmp_path / "a.ply"], tmp_path / "out", s, workers=3,
                               scheduler="tcp://127.0.0.1:8786")
    assert argv[:3] == ["-m", "bofr_core", "batch"]
    args = build_parser().parse_args(argv[2:])
    assert (args.workers, args.scheduler, args.output) == (3, "tcp://127.0.0.1:8786", str((tmp_path / "out").resolve()))
    args.workers = 1
    got = _settings_from(args).to_dict()
    want = s.to_dict()
    for k in ("workers", "alpha"):
        got.pop(k), want.pop(k)
    assert got == want
    assert len(dropped) == 1 and "alpha" in dropped[0]
