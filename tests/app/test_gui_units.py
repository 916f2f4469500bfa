"""Units in the GUI (issue 15): a CAD exported in metres is refused by the run in seconds, and
the message box offers "Convert the CAD from metres and run again", which does."""
from __future__ import annotations

import pytest
from PySide6.QtWidgets import QMessageBox

from bofr_core.io import read_mesh, write_mesh
from guitools import LONG, fast_settings, open_inputs, wait_idle


@pytest.fixture
def metres_cad(demo_paths, tmp_path):
    cad, _ = read_mesh(demo_paths[0])
    path = tmp_path / "cad_in_metres.ply"
    write_mesh(path, cad.copy(vertices=cad.vertices / 1000.0))
    return path


def test_a_metres_cad_is_converted_on_request(window, qtbot, demo_paths, metres_cad, monkeypatch):
    asked = []

    def answer(parent, title, text, *a, **k):
        asked.append(text)
        return QMessageBox.StandardButton.Yes

    monkeypatch.setattr(QMessageBox, "question", answer)
    open_inputs(qtbot, window, metres_cad, demo_paths[1])
    assert "is the file in metres" in window.inputs.boxes["cad"].warnings.text()  # what the reader suspects
    c = window.controller
    with qtbot.waitSignal(c.inspectionReady, timeout=LONG) as ready:
        assert c.start_run(fast_settings(evals=2))
    assert len(asked) == 1 and "in metres" in asked[0]
    assert asked[0].endswith("Convert the CAD from metres and run again?")
    insp = ready.args[0]
    assert insp.settings.cad_units == "m" and insp.settings.scan_units == "mm"
    assert 590 < insp.cad.size < 600  # the demo part's diagonal, in mm
    assert c.units == {"cad": "m", "scan": "mm"}
    box = window.inputs.boxes["cad"]
    assert box.units.isVisibleTo(window) and not window.inputs.boxes["scan"].units.isVisibleTo(window)
    assert "metres" in box.units.text() and "is the file in" not in box.warnings.text()
    wait_idle(qtbot, window)


def test_declining_the_conversion_runs_nothing(window, qtbot, demo_paths, metres_cad, monkeypatch):
    monkeypatch.setattr(QMessageBox, "question", lambda *a, **k: QMessageBox.StandardButton.No)
    open_inputs(qtbot, window, metres_cad, demo_paths[1])
    c = window.controller
    with qtbot.waitSignal(c.unitsOffered, timeout=LONG) as offered:
        assert c.start_run(fast_settings(evals=2))
    assert offered.args[1:] == ["m", "mm"]
    wait_idle(qtbot, window)
    assert c.inspection is None and c.units == {"cad": "mm", "scan": "mm"}
