"""The inspector's tools in the GUI, driven as a user would: the colour scale
editor (and the GUI's colours against the report's), a click on the 3D view
that probes and pins a callout, sections (by value and by two picked points),
all saved in the session and reopened."""
from __future__ import annotations

import json

import numpy as np
import pytest
from PySide6.QtCore import QPoint, Qt

from bofr_core.measure.colour_scale import surface_scale, tolerance_scale
from guitools import click_3d, drawn, wait_idle

VALUES = np.r_[np.linspace(-1.2, 1.2, 97), np.linspace(-0.05, 0.05, 101), 0.25, -0.75, np.nan]


@pytest.fixture
def shown(window, qtbot, core_inspection):
    window.controller.adopt(core_inspection)
    wait_idle(qtbot, window)
    window.scene.view_top()
    window.scene.render_now()
    return window


def report_actor_lut(monkeypatch, insp, ann):
    """The lookup table the report renderer's deviation actors draw with."""
    from bofr_report import render

    seen = []
    make = render.deviation_lut
    monkeypatch.setattr(render, "deviation_lut", lambda scale: seen.append(make(scale)) or seen[-1])
    render.render_3d(insp, window_size=(300, 200), annotations=ann)
    assert seen
    return seen[-1]


def test_gui_and_report_colours_agree(shown, qtbot, monkeypatch):
    from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy

    from bofr_core.measure.annotations import Annotations

    insp = shown.controller.inspection
    ed, sc = shown.scale_editor, shown.scene
    for preset in ("tolerance", "surface"):
        ed.preset.setCurrentIndex(ed.preset.findData(preset))
        scale = shown.annotations.scale
        expected = (tolerance_scale(insp.settings.tolerance) if preset == "tolerance"
                    else surface_scale(insp.defects.deviation))
        assert scale == expected and sc.scale == scale
        gui = sc.actor_colours(VALUES)
        lut = report_actor_lut(monkeypatch, insp, Annotations(scale, [], []))
        paper = vtk_to_numpy(lut.MapScalars(numpy_to_vtk(VALUES, deep=True), 0, -1))[:, :3]
        assert np.array_equal(gui, paper)
        assert np.array_equal(gui, scale.colours(VALUES))
        mapper = sc.plotter.actors["registered"].mapper
        assert tuple(mapper.scalar_range) == (scale.low, scale.high)
        assert mapper.GetInterpolateScalarsBeforeMapping()  # crisp band edges, as on paper


def test_scale_editor_is_applied_live(shown, qtbot):
    ed, sc, m = shown.scale_editor, shown.scene, shown.annotations
    ed.preset.setCurrentIndex(ed.preset.findData("surface"))
    base = m.scale
    assert base.preset == "surface" and ed.low.value() == pytest.approx(base.low) and ed.legend.scale == base
    before = sc.actor_colours([0.5 * base.high])
    ed.high.setValue(4 * base.high)  # a user typing a new range end
    assert m.scale.high == pytest.approx(4 * base.high) and m.scale.low == pytest.approx(base.low)
    assert sc.scale == m.scale and not np.array_equal(sc.actor_colours([0.5 * base.high]), before)
    bar = dict(sc.plotter.scalar_bars.items())["Deviation (mm)"]
    assert bar.GetNumberOfLabels() == m.scale.label_count()
    ed.step.setValue(m.scale.high - m.scale.low)  # one band
    assert m.scale.n_bands == 1
    ed.continuous.setChecked(True)
    assert not m.scale.banded and sc.plotter.actors["registered"].mapper.lookup_table.GetNumberOfTableValues() == 256
    ed.reset.click()
    assert m.scale == base and sc.scale == base and not ed.continuous.isChecked()
    assert "10 bands" in ed.info.text()


def test_a_click_on_the_part_probes_it_and_pins_a_callout(shown, qtbot, tmp_path, store):
    m, sc, panel = shown.annotations, shown.scene, shown.callouts
    target = np.array([240.0, 160.0, 0.0])
    with qtbot.waitSignal(m.probeChanged, timeout=5_000):
        click_3d(qtbot, sc, target)
    p = m.probe
    assert p is not None and np.linalg.norm(np.array(p["snapped"][:2]) - target[:2]) < 3.0
    assert f"{p['deviation']:+.4f}" in panel.readout.text() and drawn(sc, "probe")
    drag_from = sc.display_position(target)
    qtbot.mousePress(sc.plotter, Qt.MouseButton.LeftButton, pos=QPoint(*map(int, drag_from)))
    qtbot.mouseRelease(sc.plotter, Qt.MouseButton.LeftButton, pos=QPoint(int(drag_from[0]) + 40, int(drag_from[1])))
    assert m.probe is p  # a drag rotates, it does not probe
    assert panel.add.isEnabled()
    panel.add.click()
    assert panel.table.rowCount() == 1 and drawn(sc, "callouts") and not panel.add.isEnabled()
    panel.table.item(0, 1).setText("rib")  # the user renames it in the table
    assert m.callouts[0]["name"] == "rib"
    click_3d(qtbot, sc, [100.0, 80.0, 0.0])
    panel.add.click()
    assert [c["name"] for c in m.callouts] == ["rib", "P2"]
    panel.table.selectRow(1)
    panel.delete.click()
    assert panel.table.rowCount() == 1
    with qtbot.waitSignal(shown.controller.saved, timeout=30_000):
        shown.save_session(tmp_path / "s")
    wait_idle(qtbot, shown)
    doc = json.loads((tmp_path / "s" / "result.json").read_text())
    assert [q["name"] for q in doc["probes"]] == ["rib"] and doc["settings"]["probes"][0]["name"] == "rib"
    assert doc["probes"][0]["deviation"] == pytest.approx(m.callouts[0]["deviation"])
    reopened = _reopen(qtbot, store, tmp_path / "s")
    try:
        assert [c["name"] for c in reopened.annotations.callouts] == ["rib"]
        assert reopened.callouts.table.rowCount() == 1 and drawn(reopened.scene, "callouts")
    finally:
        reopened.close()


def test_sections_by_value_and_by_two_picked_points(shown, qtbot, tmp_path, store):
    m, sc, panel = shown.annotations, shown.scene, shown.sections
    ed = shown.scale_editor
    ed.preset.setCurrentIndex(ed.preset.findData("surface"))
    panel.axis.setCurrentIndex(panel.axis.findData("x"))
    panel.value.setValue(240.0)
    panel.add.click()
    assert [s.name for s in m.sections] == ["A-A"] and panel.list.count() == 1
    sec = m.sections[0]
    info = panel.info()
    assert info["name"] == "A-A" and info["whiskers"] == int(sec.measured.sum()) > 100
    assert np.array_equal(panel.whisker_colours(), m.scale.colours(sec.deviation[sec.measured]).astype(int))
    assert drawn(sc, "sections")
    panel.pick.click()  # pick two points on the part
    assert sc.pick_mode == "section" and "second" not in sc.hint.text()
    click_3d(qtbot, sc, [100.0, 60.0, 0.0])
    assert "second" in sc.hint.text()
    with qtbot.waitSignal(m.sectionsChanged, timeout=5_000):
        click_3d(qtbot, sc, [400.0, 300.0, 0.0])
    assert sc.pick_mode == "probe" and not panel.pick.isChecked()
    assert [s.name for s in m.sections] == ["A-A", "B-B"] and m.sections[1].plane.kind == "points"
    assert panel.info()["name"] == "B-B" and panel.info()["whiskers"] > 100
    with qtbot.waitSignal(shown.controller.saved, timeout=30_000):
        shown.save_session(tmp_path / "s")
    wait_idle(qtbot, shown)
    doc = json.loads((tmp_path / "s" / "result.json").read_text())
    assert [s["name"] for s in doc["sections"]] == ["A-A", "B-B"] and doc["colour_scale"]["preset"] == "surface"
    reopened = _reopen(qtbot, store, tmp_path / "s")
    try:
        r = reopened.annotations
        assert [s.name for s in r.sections] == ["A-A", "B-B"] and r.scale == m.scale
        assert reopened.scale_editor.preset.currentData() == "surface" and reopened.sections.list.count() == 2
    finally:
        reopened.close()


def test_measure_a_distance_views_and_tooltips(shown, qtbot):
    from PySide6.QtWidgets import QAbstractButton, QAbstractSpinBox, QComboBox, QListWidget, QTableWidget

    sc = shown.scene
    sc.measure.click()
    assert sc.pick_mode == "measure" and "first point" in sc.hint.text()
    a, b = np.array([100.0, 100.0, 0.0]), np.array([300.0, 250.0, 0.0])
    click_3d(qtbot, sc, a)
    assert "second point" in sc.hint.text()
    with qtbot.waitSignal(sc.distanceMeasured, timeout=5_000) as sig:
        click_3d(qtbot, sc, b)
    d, p1, p2 = sig.args
    assert d == pytest.approx(np.linalg.norm(p2 - p1)) and abs(d - np.linalg.norm(b - a)) < 5.0
    assert drawn(sc, "measure") and f"{d:.3f} mm" in shown.statusBar().currentMessage()
    sc.measure.click()
    assert sc.pick_mode == "probe" and "probe" in sc.hint.text()
    shown.actions["front"].trigger()
    assert abs(np.array(sc.plotter.camera.direction)[1]) == pytest.approx(1.0, abs=1e-6)
    kinds = (QAbstractButton, QAbstractSpinBox, QComboBox, QListWidget, QTableWidget)
    for panel in (shown.scale_editor, shown.callouts, shown.sections, sc):
        for w in (w for kind in kinds for w in panel.findChildren(kind)):
            assert w.toolTip() or isinstance(w.parent(), kinds), f"{type(panel).__name__}: {w} has no tooltip"


def _reopen(qtbot, store, folder):
    from app.main_window import MainWindow

    w = MainWindow(store)
    w.show()
    with qtbot.waitSignal(w.controller.memberChanged, timeout=30_000):
        w.controller.open_session(folder)
    wait_idle(qtbot, w)
    return w
