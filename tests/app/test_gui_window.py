"""End-to-end tests of the main window with the real core (small demo case,
thin-sheet registrar, a handful of evaluations, in-process)."""
from __future__ import annotations

import time

import numpy as np
import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QApplication, QMessageBox

from app.controller import SessionController
from app.defects_table import ROLE_LOCATION
from guitools import LONG, fast_settings, open_inputs, wait_idle


@pytest.fixture
def boxes(monkeypatch):
    """Record error message boxes instead of showing them (they are modal)."""
    shown = []
    monkeypatch.setattr(QMessageBox, "critical", lambda parent, title, text, *a, **k: shown.append((title, text)))
    return shown


def test_window_starts(window):
    a = window.actions
    assert window.isVisible()
    assert not a["run"].isEnabled() and not a["cancel"].isEnabled() and not a["save_session"].isEnabled()
    assert window.run_panel.bar.format() == "idle"
    for title in ("Inspection", "Pareto front", "Defects"):
        assert any(d.windowTitle() == title for d in window.docks.values())
    rep = a["export_report"]
    assert not rep.isEnabled()
    if not SessionController.report_available():
        assert "not installed" in rep.toolTip()


def test_demo_opens(window, qtbot, demo_paths):
    open_inputs(qtbot, window, *demo_paths)
    cad = window.controller.meshes["cad"]
    box = window.inputs.boxes["cad"]
    assert box.name.text() == f"<b>{demo_paths[0].name}</b>"
    assert f"{cad.n_vertices:,} vertices" in box.stats.text()
    assert window.actions["run"].isEnabled()
    assert window.scene.meshes["cad"].n_points == cad.n_vertices
    assert set(window.controller.recent_files()[:2]) == {str(p.resolve()) for p in demo_paths}
    window._fill_recent()
    assert len(window.recent_menu.actions()) == 2


def test_bad_file_shows_a_message_and_the_app_carries_on(window, qtbot, boxes, tmp_path, demo_paths):
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"solid x\n facet normal 0 0 1\n  outer loop\n   vertex 0 0\n")
    window.controller.open_input("cad", bad)
    qtbot.waitUntil(lambda: bool(boxes), timeout=10_000)
    title, text = boxes[0]
    assert "CAD" in title and "broken.stl" in text
    assert window.controller.meshes["cad"] is None
    # still responsive: the event loop turns and a good file opens
    t0 = time.perf_counter()
    QApplication.processEvents()
    assert time.perf_counter() - t0 < 0.5
    open_inputs(qtbot, window, *demo_paths)
    assert window.actions["run"].isEnabled()
    assert len(boxes) == 1


def test_run_streams_the_front_and_never_blocks_the_event_loop(window, qtbot, demo_paths, stall_meter, tmp_path):
    c = window.controller
    open_inputs(qtbot, window, *demo_paths)
    window.settings_panel.set_settings(fast_settings())
    seen = []
    c.evaluationAdded.connect(lambda e, front, best: seen.append(e["index"]))
    during = {}
    c.runEnded.connect(lambda status: during.update(max_gap=stall_meter.max_gap_ms, gaps=list(stall_meter.gaps)))
    bars = []
    c.runProgress.connect(lambda p: bars.append((window.run_panel.bar.format(), window.run_panel.detail.text())))
    stall_meter.start()
    with qtbot.waitSignal(c.runEnded, timeout=LONG) as ended:
        window.actions["run"].trigger()
        assert not window.actions["run"].isEnabled() and window.actions["cancel"].isEnabled()
    wait_idle(qtbot, window)
    qtbot.waitUntil(window.pareto.is_current, timeout=10_000)
    qtbot.wait(200)  # the 3D view's render of the result
    stall_meter.stop()
    assert ended.args == ["finished"]
    insp = c.inspection
    n = len(insp.search.evaluations)
    assert seen == list(range(n)) and n == 5
    # the event loop kept turning every ~10 ms while the run went on ...
    assert stall_meter.ticks > 50
    assert during["max_gap"] < 100, f"event loop stalled {during['max_gap']:.0f} ms during the run: {during['gaps']}"
    # ... and showing the result (first render of the coloured scan, software OpenGL) is one short hiccup
    assert stall_meter.max_gap_ms < 400, f"showing the result stalled {stall_meter.max_gap_ms:.0f} ms"
    # the plot holds one point per successful evaluation and draws the front
    ok = [e.index for e in insp.search.evaluations if e.ok]
    assert sorted(window.pareto.plotted_indices()) == ok == sorted(window.pareto.frame.indices)
    assert window.pareto.front_line_data().shape[0] == len(insp.search.pareto) >= 1
    assert window.pareto.selected == insp.selected == c.recommended
    assert window.run_panel.bar.format() == "finished"
    # progress: evaluation k of N, elapsed time and ETA
    texts = [b for b, _ in bars]
    assert [f"evaluation {k} of 5" for k in range(1, 6)] == [t for t in texts if t.startswith("evaluation")]
    assert any("ETA" in d and "elapsed" in d for _, d in bars)
    # every view shows the member
    assert window.scene.meshes["registered"].n_points == insp.scan.n_vertices
    assert np.allclose(window.scene.current_scalars(), insp.defects.deviation)
    assert len(window.defects.rows("holes")) == len(insp.defects.holes)
    assert window.actions["save_session"].isEnabled() and window.actions["run"].isEnabled()
    # the 3D view is not blank
    img = window.scene.image()
    assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    png = window.scene.screenshot(tmp_path / "view.png")
    assert png.stat().st_size > 5000


def _other_member(insp):
    return next(i for i in sorted(insp.member_vertices) if i != insp.selected)


def test_selecting_another_member_updates_every_view(window, qtbot, core_inspection):
    c = window.controller
    c.adopt(core_inspection)
    wait_idle(qtbot, window)
    before = window.scene.current_scalars().copy()
    first = core_inspection.selected
    other = _other_member(core_inspection)
    qtbot.waitUntil(window.pareto.is_current, timeout=10_000)
    pos = window.pareto.widget_pos(other)
    with qtbot.waitSignal(c.memberChanged, timeout=30_000) as sig:
        qtbot.mouseClick(window.pareto.canvas, Qt.MouseButton.LeftButton, pos=pos)
    assert sig.args[0].selected == other == c.inspection.selected and sig.args[0] is c.inspection
    assert core_inspection.selected == first  # a new inspection: the adopted one is unchanged
    assert window.pareto.selected == other
    after = window.scene.current_scalars()
    assert after.shape == before.shape and not np.allclose(after, before)
    assert np.allclose(after, sig.args[0].defects.deviation)
    # what the renderer draws: the mapper's input after the shading pipeline ran
    from vtkmodules.util.numpy_support import vtk_to_numpy

    window.scene.render_now()
    drawn = window.scene.plotter.actors["registered"].mapper.GetInput()
    assert np.allclose(vtk_to_numpy(drawn.GetPointData().GetArray("deviation")), sig.args[0].defects.deviation)
    assert np.allclose(vtk_to_numpy(drawn.GetPoints().GetData()), c.inspection.registered.vertices)
    window.scene.color_mode.setCurrentIndex(window.scene.color_mode.findData("strain"))
    assert np.allclose(window.scene.current_scalars(), sig.args[0].criteria.vertex_strain)
    wait_idle(qtbot, window)
    # back to the recommended member
    assert window.actions["accept"].isEnabled() == (other != c.recommended)
    with qtbot.waitSignal(c.memberChanged, timeout=30_000):
        c.select_member(first)
    wait_idle(qtbot, window)


def test_defect_row_points_the_camera(window, qtbot, core_inspection):
    window.controller.adopt(core_inspection)
    rows = window.defects.rows("holes") or window.defects.rows("regions")
    assert rows
    before = np.array(window.scene.plotter.camera.focal_point)
    window.defects.tree.setCurrentItem(rows[-1])
    loc, _ = rows[-1].data(0, ROLE_LOCATION)
    after = np.array(window.scene.plotter.camera.focal_point)
    assert np.allclose(after, loc) and not np.allclose(after, before)


def test_cancel_mid_run_keeps_the_partial_front(window, qtbot, demo_paths, boxes):
    c = window.controller
    open_inputs(qtbot, window, *demo_paths)
    window.settings_panel.set_settings(fast_settings(evals=60))
    with qtbot.waitSignal(c.evaluationAdded, timeout=LONG):
        window.actions["run"].trigger()
    t0 = time.perf_counter()
    with qtbot.waitSignal(c.runEnded, timeout=10_000) as ended:
        window.actions["cancel"].trigger()
    latency = time.perf_counter() - t0
    assert ended.args == ["cancelled"]
    wait_idle(qtbot, window)
    insp = c.inspection
    assert insp is not None and insp.search.cancelled
    # The search stops within a second; the core then computes the partial
    # result's shown member (criteria and defects, timing["defects_s"]).
    member_s = insp.timing.get("defects_s", 0.0)
    assert latency - member_s < 1.0, f"cancel took {latency:.2f} s, of which {member_s:.2f} s the partial member"
    assert latency < 2.5, f"cancel took {latency:.2f} s"
    n = len(insp.search.evaluations)
    assert 1 <= n < 60
    assert len(window.pareto.plotted_indices()) == sum(e.ok for e in insp.search.evaluations)
    assert window.pareto.front_line_data().shape[0] == len(insp.search.pareto)
    assert window.run_panel.bar.format().startswith("cancelled")
    # the UI is usable again
    assert window.actions["run"].isEnabled() and not window.actions["cancel"].isEnabled()
    assert window.settings_panel.isEnabled()
    assert not boxes


def test_session_saves_and_reopens_without_recomputing(window, qtbot, core_inspection, tmp_path, monkeypatch,
                                                       store):
    c = window.controller
    c.adopt(core_inspection)
    other = _other_member(core_inspection)
    with qtbot.waitSignal(c.memberChanged, timeout=30_000):
        c.select_member(other)
    wait_idle(qtbot, window)
    with qtbot.waitSignal(c.saved, timeout=30_000) as sig:
        window.controller.save_session(tmp_path / "session")
    assert {"registered", "result", "members"} <= set(sig.args[0])
    wait_idle(qtbot, window)
    import bofr_core.search

    def no_search(*a, **k):
        raise AssertionError("reopening a session must not run the search")

    monkeypatch.setattr(bofr_core.search, "run_search", no_search)
    from app.main_window import MainWindow

    w2 = MainWindow(store)
    try:
        w2.show()
        with qtbot.waitSignal(w2.controller.memberChanged, timeout=30_000) as sig:
            w2.controller.open_session(tmp_path / "session")
        wait_idle(qtbot, w2)
        insp = w2.controller.inspection
        assert insp.selected == other == sig.args[0].selected
        assert len(insp.search.evaluations) == len(core_inspection.search.evaluations)
        assert w2.pareto.selected == other
        assert np.allclose(sig.args[0].defects.deviation, c.inspection.defects.deviation, atol=1e-9)
    finally:
        w2.close()


def test_closing_the_window_mid_run_stops_everything(qtbot, store, demo_paths):
    import multiprocessing

    from app import worker
    from app.main_window import MainWindow

    w = MainWindow(store)
    w.show()
    open_inputs(qtbot, w, *demo_paths)
    w.settings_panel.set_settings(fast_settings(evals=60))
    with qtbot.waitSignal(w.controller.evaluationAdded, timeout=LONG):
        w.run()
    t0 = time.perf_counter()
    w.close()
    assert time.perf_counter() - t0 < 5.0
    assert not worker.running_threads()
    assert not [p for p in multiprocessing.active_children() if p.name == "bofr-inspection"]
