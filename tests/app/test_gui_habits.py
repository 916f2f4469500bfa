"""Keyboard and mouse habits of the field (issue 12, item 5), driven as a user
would: standard views and fit to view from the keyboard, the screenshot
shortcut, the measuring and excluding modes with the hint line saying what a
click does, and a tooltip on every control of the window."""
from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QAbstractButton, QAbstractSpinBox, QComboBox, QDoubleSpinBox, QFileDialog, QLineEdit,
                               QSpinBox)

from app.scene_exclusion import project_points
from app.scene_overlays import HINTS
from guitools import wait_idle

CONTROLS = (QAbstractButton, QLineEdit, QComboBox, QSpinBox, QDoubleSpinBox)


@pytest.fixture
def shown(window, qtbot, core_inspection):
    window.controller.adopt(core_inspection)
    wait_idle(qtbot, window)
    window.activateWindow()
    qtbot.waitUntil(window.isActiveWindow, timeout=5000)  # shortcuts go to the active window
    return window


def press(qtbot, window, key, modifier=Qt.KeyboardModifier.ControlModifier):
    qtbot.keyClick(window, key, modifier)


def view_direction(scene) -> np.ndarray:
    cam = scene.plotter.camera
    d = np.asarray(cam.focal_point) - np.asarray(cam.position)
    return d / np.linalg.norm(d)


def untipped(window) -> list[str]:
    """Controls without a tooltip (a spin box's own editor shows the spin box's)."""
    bad = []
    for w in window.findChildren(QAbstractButton) + window.findChildren(QLineEdit) + window.findChildren(QComboBox) \
            + window.findChildren(QAbstractSpinBox):
        if not isinstance(w, CONTROLS):
            continue
        owner = w.parent() if isinstance(w, QLineEdit) and isinstance(w.parent(), (QAbstractSpinBox, QComboBox)) else w
        if not owner.toolTip().strip():
            bad.append(f"{type(w).__name__} {w.objectName()!r} {getattr(w, 'text', lambda: '')()!r} "
                       f"in {type(w.parent()).__name__}")
    return bad


def test_every_control_has_a_tooltip(window, qtbot, core_inspection):
    assert untipped(window) == []
    window.controller.adopt(core_inspection)  # the views fill in: tables, rows, result widgets
    wait_idle(qtbot, window)
    assert untipped(window) == []


def test_standard_views_and_fit_from_the_keyboard(shown, qtbot):
    sc = shown.scene
    press(qtbot, shown, Qt.Key.Key_1)
    assert np.allclose(view_direction(sc), [0, 0, -1], atol=1e-6)  # top: looking down -Z
    press(qtbot, shown, Qt.Key.Key_3)
    assert np.allclose(view_direction(sc), [0, 1, 0], atol=1e-6)  # front: along +Y
    press(qtbot, shown, Qt.Key.Key_2)
    assert np.allclose(np.abs(view_direction(sc)), np.full(3, 3 ** -0.5), atol=1e-6)  # iso
    v = shown.controller.inspection.registered.vertices

    def fits() -> bool:
        sc.render_now()
        xy, depth = project_points(sc.plotter, v)
        return bool((xy >= 0).all() and (xy[:, 0] < sc.plotter.width()).all()
                    and (xy[:, 1] < sc.plotter.height()).all() and (np.abs(depth) <= 1).all())

    sc.plotter.camera.zoom(6.0)
    assert not fits()
    press(qtbot, shown, Qt.Key.Key_0)  # fit to view
    assert fits()
    assert "Ctrl+0" in shown.actions["reset_camera"].toolTip() and shown.actions["reset_camera"].text() == "Fit to view"


def test_screenshot_shortcut(shown, qtbot, tmp_path, monkeypatch):
    target = tmp_path / "view.png"
    monkeypatch.setattr(QFileDialog, "getSaveFileName", lambda *a, **k: (str(target), "PNG (*.png)"))
    press(qtbot, shown, Qt.Key.Key_P)
    assert target.is_file() and target.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(target) in shown.statusBar().currentMessage()


def test_modes_from_the_keyboard_and_the_hint_line(shown, qtbot):
    sc = shown.scene
    assert sc.hint.isVisible() and sc.hint.text() == HINTS["probe"]
    press(qtbot, shown, Qt.Key.Key_M)
    assert sc.pick_mode == "measure" and sc.measure.isChecked() and sc.hint.text() == HINTS["measure"]
    press(qtbot, shown, Qt.Key.Key_E)  # one mode at a time
    assert sc.pick_mode == "exclude" and sc.exclude.isChecked() and not sc.measure.isChecked()
    assert sc.hint.text() == HINTS["exclude"] and sc.box.enabled
    press(qtbot, shown, Qt.Key.Key_E)
    assert sc.pick_mode == "probe" and not sc.box.enabled and sc.hint.text() == HINTS["probe"]
    qtbot.mouseClick(shown.sections.pick, Qt.MouseButton.LeftButton)
    assert sc.pick_mode == "section" and sc.hint.text() == HINTS["section"]
    qtbot.mouseClick(shown.sections.pick, Qt.MouseButton.LeftButton)
    assert sc.pick_mode == "probe"



def test_the_readme_screenshot_command_shows_the_inspector_tools(window, qtbot, demo_paths):
    """``bofr-gui --demo --run --scale surface --probe ... --section ...`` (how docs/screenshot.png is
    made): the scripted run takes the CLI's requests and the window shows them."""
    from app.main import build_parser, scripted_settings
    from guitools import LONG, fast_settings, open_inputs

    args = build_parser().parse_args(["--demo", "--run", "--evals", "3", "--scale", "surface",
                                      "--probe", "P1=150,90,0", "--section", "x=240"])
    window.settings_panel.set_settings(fast_settings())
    s = scripted_settings(window, args)
    assert s.evals == 3 and window.settings_panel.evals.value() == 3  # shown as it runs
    assert s.colour_scale["preset"] == "surface" and [x["name"] for x in s.probes] == ["P1"]
    open_inputs(qtbot, window, *demo_paths)
    c = window.controller
    assert c.start_run(s)
    qtbot.waitUntil(lambda: c.inspection is not None and not c.busy, timeout=LONG)
    assert window.scale_editor.preset.currentData() == "surface" and window.annotations.scale.preset == "surface"
    assert window.callouts.table.rowCount() == 1 and window.sections.list.count() == 1
