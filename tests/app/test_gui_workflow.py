"""The rest of the inspector's workflow: opening (demo, drag and drop, recent
files), settings remembered between sessions, exports, sessions, the entry point."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtWidgets import QMessageBox

from app.main_window import MainWindow
from bofr_core import pipeline
from bofr_core.io import read_mesh
from guitools import LONG, drop, fast_settings, wait_idle


@pytest.fixture
def boxes(monkeypatch):
    shown = []
    monkeypatch.setattr(QMessageBox, "critical", lambda parent, title, text, *a, **k: shown.append((title, text)))
    return shown


def test_help_open_demo_case(window, qtbot):
    window.actions["demo"].trigger()
    c = window.controller
    qtbot.waitUntil(lambda: all(c.meshes[r] is not None for r in ("cad", "scan")) and not c.busy, timeout=60_000)
    assert window.actions["run"].isEnabled()
    assert "vertices" in window.inputs.boxes["scan"].stats.text()
    from bofr_core.data import demo_case

    assert c.paths["cad"] == demo_case() / "cad.ply"  # the packaged demo, not the synthetic fallback


def test_drag_and_drop_two_files(window, qtbot, demo_paths, tmp_path):
    # anonymous names: the first is the CAD, the second the SCAN
    a, b = tmp_path / "part_a.ply", tmp_path / "part_b.ply"
    a.write_bytes(demo_paths[0].read_bytes())
    b.write_bytes(demo_paths[1].read_bytes())
    drop(window, [a, b])
    c = window.controller
    qtbot.waitUntil(lambda: c.paths["cad"] == a and c.paths["scan"] == b and not c.busy, timeout=30_000)
    # a file dropped on an input box goes to that input
    drop(window.inputs.boxes["cad"], [b])
    qtbot.waitUntil(lambda: c.paths["cad"] == b and not c.busy, timeout=30_000)


def test_recent_files_reopen(window, qtbot, demo_paths):
    c = window.controller
    c.open_input("cad", demo_paths[0])
    qtbot.waitUntil(lambda: c.meshes["cad"] is not None and not c.busy, timeout=30_000)
    acts = window.recent_menu.actions()
    assert [a.text() for a in acts] == [str(demo_paths[0].resolve())]
    c.meshes["cad"] = None
    acts[0].trigger()  # no name hint and the CAD slot empty: opens as CAD
    qtbot.waitUntil(lambda: c.meshes["cad"] is not None and not c.busy, timeout=30_000)


def test_settings_are_remembered_between_sessions(qtbot, store):
    w = MainWindow(store)
    w.settings_panel.set_settings(pipeline.InspectionSettings(method="bofr1", evals=12, tolerance=0.4, seed=3))
    w.close()
    w2 = MainWindow(store)
    try:
        s = w2.settings_panel.settings()
        assert (s.method, s.evals, s.tolerance, s.seed) == ("bofr1", 12, 0.4, 3)
    finally:
        w2.close()


def test_run_with_unusable_settings_says_why(window, qtbot, demo_paths, boxes):
    from guitools import open_inputs

    open_inputs(qtbot, window, *demo_paths)
    s = fast_settings(bounds={"stiffness": (10.0, 1.0)})
    assert not window.controller.start_run(s)
    assert boxes and "stiffness" in boxes[0][1]
    assert not window.controller.busy


@pytest.fixture
def shown(window, qtbot, core_inspection):
    window.controller.adopt(core_inspection)
    wait_idle(qtbot, window)
    return window


def test_exports(shown, qtbot, tmp_path):
    c = shown.controller
    for kind, name in (("registered", "reg.ply"), ("registered", "reg.stl"), ("result", "result.json")):
        with qtbot.waitSignal(c.saved, timeout=30_000):
            c.export(kind, tmp_path / name)
        wait_idle(qtbot, shown)
    mesh, _ = read_mesh(tmp_path / "reg.ply")
    assert mesh.n_vertices == c.inspection.registered.n_vertices
    assert np.allclose(mesh.vertices, c.inspection.registered.vertices, atol=1e-6)
    assert "deviation" in mesh.point_data
    assert read_mesh(tmp_path / "reg.stl")[0].n_faces == c.inspection.registered.n_faces
    doc = json.loads((tmp_path / "result.json").read_text())
    assert doc["units"] == "mm" and doc["selected"] == c.inspection.selected
    rep = shown.actions["export_report"]
    assert c.report_available(), "the report extra (bofr_report) is part of the test install"
    assert rep.isEnabled()
    with qtbot.waitSignal(c.saved, timeout=LONG) as sig:
        c.export("report", tmp_path / "report")
    written = {Path(p).name for p in sig.args[0].values()}
    assert {"report.pdf", "report.html", "deviations.csv"} <= written
    assert all(Path(p).stat().st_size > 0 for p in sig.args[0].values())
    wait_idle(qtbot, shown)


def test_toggles_and_views(shown, qtbot, tmp_path):
    sc = shown.scene
    actors = sc.plotter.actors
    for box, name in ((sc.show_cad, "cad_edges"), (sc.show_scan, "scan"), (sc.show_reg, "registered")):
        box.setChecked(True)
        assert actors[name].GetVisibility()
        box.setChecked(False)
        assert not actors[name].GetVisibility()
        box.setChecked(True)
    # the CAD surface only without the registered scan (they coincide and would z-fight)
    assert not actors["cad"].GetVisibility()
    sc.show_reg.setChecked(False)
    assert actors["cad"].GetVisibility()
    sc.show_reg.setChecked(True)
    overlays = lambda: {k for k in sc.plotter.actors if k.startswith(("holes_", "regions"))}  # noqa: E731
    n = len(overlays())
    assert n >= 2
    sc.show_defects.setChecked(False)
    assert not overlays()
    sc.show_defects.setChecked(True)
    assert len(overlays()) == n
    shown.controller.select_member(shown.controller.inspection.selected)  # redraws do not pile up
    sc.show_member(shown.controller.inspection)
    assert len(overlays()) == n
    sc.color_mode.setCurrentIndex(sc.color_mode.findData("plain"))
    assert sc.current_scalars() is None and not sc.plotter.scalar_bars
    sc.color_mode.setCurrentIndex(sc.color_mode.findData("deviation"))
    assert "Deviation (mm)" in sc.plotter.scalar_bars
    shown.actions["top"].trigger()
    assert np.allclose(sc.plotter.camera.direction, [0, 0, -1], atol=1e-6)  # looking down
    shown.actions["iso"].trigger()
    d = np.array(sc.plotter.camera.direction)
    assert np.all(np.abs(d) > 0.3)  # the three axes foreshortened alike
    shown.actions["reset_camera"].trigger()
    assert np.allclose(sc.plotter.camera.direction, d)
    png = sc.screenshot(tmp_path / "shot.png")
    assert png.stat().st_size > 5000


def test_bad_session_folder(window, qtbot, boxes, tmp_path):
    if not window.controller.session_reopen_available():
        pytest.skip("bofr_core.session.load_inspection does not exist yet")
    window.controller.open_session(tmp_path)
    qtbot.waitUntil(lambda: bool(boxes), timeout=10_000)
    assert "session" in boxes[0][0].lower() and "result.json" in boxes[0][1]
    wait_idle(qtbot, window)


def test_entry_point_runs_the_demo_and_saves_a_picture(qtbot, tmp_path, monkeypatch):
    """``bofr-gui --demo --run --screenshot x.png --quit`` (remembered settings: a quick run)."""
    from PySide6.QtCore import QSettings

    import app.main as app_main

    store = QSettings()  # the per-test scope: main() adds only its organisation name
    monkeypatch.setattr(app_main, "ORGANIZATION", "BOFR-tests")
    monkeypatch.setattr(app_main, "APPLICATION", "bofr-gui-tests")
    from app.settings_panel import SettingsPanel

    p = SettingsPanel()
    qtbot.addWidget(p)
    p.set_settings(fast_settings(evals=3))
    p.save(store)
    store.sync()
    png = tmp_path / "window.png"
    assert app_main.main(["--demo", "--run", "--screenshot", str(png), "--quit"]) == 0
    assert png.stat().st_size > 20_000
    from PySide6.QtWidgets import QApplication

    assert QApplication.instance().windowIcon().availableSizes()  # the packaged icon set
