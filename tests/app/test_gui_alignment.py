"""Datum alignment in the GUI (issue 12 item 4), driven as a user would: the
alignment control in the settings panel, holes picked by clicks on the CAD in
the 3D view (highlighted and labelled, primary then secondary), the tilt, the
run that aligns on them and records it in result.json, the session and the
stored settings that bring the choice back; unfinished or impossible choices
(one hole, a CAD with fewer than two holes, a bad RPS file) said plainly."""
from __future__ import annotations

import json

import numpy as np
import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QMessageBox

from app.alignment_panel import alignment_problem, cad_holes, join_alignment, split_alignment
from app.scene_overlays import DATUM_COLORS, HINTS, RING, RING_LIFT, RING_SEGMENTS
from bofr_core.io import write_mesh
from bofr_core.mesh import Mesh
from guitools import LONG, click_3d, drawn, open_inputs, wait_idle


def label_texts(scene, name):
    """The texts of the point labels ``name`` drawn in the 3D view."""
    hier = scene.plotter.actors[f"{name}-labels"].GetMapper().GetInputConnection(0, 0).GetProducer()
    arr = hier.GetInputDataObject(0, 0).GetPointData().GetAbstractArray("labels")
    return [arr.GetValue(i) for i in range(arr.GetNumberOfValues())]


def plate(holes=(), size=(200.0, 120.0), step=5.0) -> Mesh:
    """A flat plate (z = 0) with round-ish holes ``(x, y, r)`` cut out of its grid."""
    nx, ny = int(size[0] / step) + 1, int(size[1] / step) + 1
    x, y = np.meshgrid(np.linspace(0, size[0], nx), np.linspace(0, size[1], ny), indexing="ij")
    v = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    i = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    f = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    keep = np.ones(len(f), bool)
    for hx, hy, r in holes:
        keep &= np.linalg.norm(v[f].mean(axis=1)[:, :2] - [hx, hy], axis=1) > r
    f = f[keep]
    used = np.unique(f)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return Mesh(v[used], remap[f])


def test_the_alignment_text_round_trips():
    for text in ("best-fit", "holes:H2,H1", "holes:H1,H3,tilt=best-fit", "rps:/tmp/d.json", "3-2-1:/tmp/d.json"):
        p = split_alignment(text)
        assert join_alignment(p["mode"], p["holes"], p["tilt"], p["path"], p["prefix"]) == text
    assert split_alignment("holes:h1")["holes"] == ["H1"]  # unfinished choices are kept as they are
    holes = cad_holes(plate([(50, 60, 12), (150, 60, 12)]))
    assert [h.name for h in holes] == ["H1", "H2"]
    assert alignment_problem("holes:H1,H2", holes) is None and alignment_problem("best-fit", None) is None
    assert "no hole H3" in alignment_problem("holes:H1,H3", holes)
    assert "pick a second hole" in alignment_problem("holes:H1", holes)


def test_two_holes_picked_on_the_cad_align_the_run_and_the_session_keeps_them(window, qtbot, demo_paths, tmp_path,
                                                                              store):
    c, sc, sp = window.controller, window.scene, window.settings_panel
    al = sp.alignment
    open_inputs(qtbot, window, *demo_paths)
    sc.view_top()
    holes = {h.name: h for h in cad_holes(c.meshes["cad"])}
    assert list(holes) == ["H1", "H2", "H3"] and [h.name for h in al.holes] == list(holes)
    assert sp.settings().alignment == "best-fit" and not al.hole_box.isVisible()
    al.mode.setCurrentIndex(al.mode.findData("holes"))
    assert al.hole_box.isVisible() and "pick the primary datum" in al.message.text()
    assert sorted(label_texts(sc, "datum_names")) == ["H1", "H2", "H3"]  # the CAD's holes named in the view

    qtbot.mouseClick(al.pick, Qt.MouseButton.LeftButton)
    assert sc.pick_mode == "datum" and sc.hint.text() == HINTS["datum"] and al.pick.isChecked()
    h1, h2 = holes["H1"], holes["H2"]
    click_3d(qtbot, sc, h2.nominal_center + [0.0, h2.nominal_radius + 10.0, 0.0])  # on the CAD beside H2
    assert al.picks == ["H2"] and sc.hint.text() == HINTS["datum2"] and sc.pick_mode == "datum"
    assert al.list.count() == 1 and al.list.item(0).text().startswith("1. H2  primary: position")
    assert label_texts(sc, "datum_labels") == ["H2 primary: position"]
    assert sorted(label_texts(sc, "datum_names")) == ["H1", "H3"]
    mapper = sc.plotter.actors["datum_loops"].mapper
    mapper.Update()  # its input may come through a filter that runs at the next render
    loops = mapper.dataset
    d = np.linalg.norm((loops.points - h2.nominal_center)[:, :2], axis=1)  # rings around the nominal hole,
    assert loops.n_points == 2 * RING_SEGMENTS and np.allclose(d, RING * h2.nominal_radius)  # just off its plane
    assert np.allclose(np.abs(loops.points[:, 2]), RING_LIFT * h2.nominal_radius)
    assert "H2 picked as the primary datum" in window.statusBar().currentMessage()

    click_3d(qtbot, sc, h1.nominal_center)  # in H1's opening: no surface under the click, the hole is picked
    assert al.picks == ["H2", "H1"] and sp.settings().alignment == "holes:H2,H1"
    assert sc.pick_mode == "probe" and not al.pick.isChecked() and sc.hint.text() == HINTS["probe"]
    assert label_texts(sc, "datum_labels") == ["H2 primary: position", "H1 secondary: rotation"]
    assert [al.list.item(k).text().split("  ")[0] for k in range(2)] == ["1. H2", "2. H1"]
    assert al.message.text() == "Runs as --align holes:H2,H1"
    img = sc.image()  # the primary's ring drawn in its colour around H2
    x, y = sc.display_position(h2.nominal_center - [RING * h2.nominal_radius, 0.0, 0.0])
    near = img[int(y) - 3:int(y) + 4, int(x) - 3:int(x) + 4].reshape(-1, 3).astype(int)
    primary = np.array([int(DATUM_COLORS[0][i:i + 2], 16) for i in (1, 3, 5)])
    assert np.abs(near - primary).sum(axis=1).min() < 60
    al.tilt.setCurrentIndex(al.tilt.findData("best-fit"))
    spec = "holes:H2,H1,tilt=best-fit"
    assert sp.settings().alignment == spec

    sp.evals.setValue(3)
    sp.workers.setValue(1)
    qtbot.mouseClick(window.run_panel.run_button, Qt.MouseButton.LeftButton)
    qtbot.waitUntil(lambda: c.inspection is not None and not c.busy, timeout=LONG)
    insp = c.inspection
    assert insp.settings.alignment == spec and insp.alignment.method == "holes" and insp.alignment.spec == spec
    assert [d["name"] for d in insp.alignment.datums][:2] == ["H2", "H1"]
    assert f"aligned by <b>{spec}</b>" in al.result.text() and "datums H2, H1" in al.result.text()
    with qtbot.waitSignal(c.saved, timeout=30_000):
        window.save_session(tmp_path / "s")
    wait_idle(qtbot, window)
    doc = json.loads((tmp_path / "s" / "result.json").read_text())
    assert doc["settings"]["alignment"] == spec
    assert doc["alignment"]["method"] == "holes" and doc["alignment"]["spec"] == spec
    assert [d["name"] for d in doc["alignment"]["datums"]][:2] == ["H2", "H1"]

    sp.save(store)  # the stored settings bring the choice back too
    from app.settings_panel import SettingsPanel

    other = SettingsPanel(window)
    assert other.restore(store) and other.alignment.text() == spec and other.alignment.picks == ["H2", "H1"]
    other.setParent(None)
    other.deleteLater()

    qtbot.mouseClick(al.reset, Qt.MouseButton.LeftButton)
    assert sp.settings().alignment == "best-fit" and not drawn(sc, "datum_loops") and not drawn(sc, "datum_names")
    c.open_session(tmp_path / "s")
    qtbot.waitUntil(lambda: c.inspection is not insp and c.inspection is not None and not c.busy, timeout=30_000)
    assert sp.settings().alignment == spec and al.picks == ["H2", "H1"]  # the reopened session's choice
    assert drawn(sc, "datum_loops") and f"aligned by <b>{spec}</b>" in al.result.text()


def test_unfinished_or_impossible_choices_say_why(window, qtbot, demo_paths, tmp_path, monkeypatch):
    boxes = []
    monkeypatch.setattr(QMessageBox, "critical", staticmethod(lambda parent, title, text, *a, **k: boxes.append(
        (title, text)) or QMessageBox.StandardButton.Ok))
    c, sc, sp = window.controller, window.scene, window.settings_panel
    al = sp.alignment
    open_inputs(qtbot, window, *demo_paths)
    sc.view_top()
    al.mode.setCurrentIndex(al.mode.findData("holes"))
    al.pick.click()
    h1 = cad_holes(c.meshes["cad"])[0]
    click_3d(qtbot, sc, h1.nominal_center + [h1.nominal_radius + 8.0, 0.0, 0.0])
    assert al.picks == ["H1"] and "pick a second hole" in al.message.text()
    qtbot.mouseClick(window.run_panel.run_button, Qt.MouseButton.LeftButton)
    assert boxes[-1][0] == "Settings" and "pick a second hole: H1 is the primary datum" in boxes[-1][1]
    assert not c.running and c.inspection is None
    click_3d(qtbot, sc, h1.nominal_center + [0.0, h1.nominal_radius + 8.0, 0.0])  # a picked hole: unpicked
    assert al.picks == [] and sc.hint.text() == HINTS["datum"]
    click_3d(qtbot, sc, [470.0, 300.0, 0.0])  # a corner: the nearest hole is H3
    assert al.picks == ["H3"]
    al.clear.click()
    assert al.picks == [] and not drawn(sc, "datum_loops")

    for cut, have in (([(60.0, 60.0, 11.0)], "only one hole (H1)"), ([], "no holes")):
        path = tmp_path / f"plate{len(cut)}.ply"
        write_mesh(path, plate(cut))
        c.open_input("cad", path)
        qtbot.waitUntil(lambda: c.paths["cad"] == path and not c.busy, timeout=30_000)
        assert [h.name for h in al.holes] == ["H1"] * len(cut)
        assert f"the CAD has {have}" in al.message.text() and not al.pick.isEnabled()
        assert sc.pick_mode == "probe"
        n = len(boxes)
        qtbot.mouseClick(window.run_panel.run_button, Qt.MouseButton.LeftButton)
        assert len(boxes) == n + 1 and f"the CAD has {have}" in boxes[-1][1] and not c.running
        sc.set_pick_mode("datum")  # even in the pick mode a click picks nothing on such a CAD
        click_3d(qtbot, sc, [60.0, 60.0, 0.0])
        assert al.picks == [] and "Hole datums need two holes" in window.statusBar().currentMessage()
        sc.set_pick_mode("probe")

    al.mode.setCurrentIndex(al.mode.findData("rps"))
    assert al.rps_box.isVisible() and "choose the datum file" in al.message.text()
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    al.set_rps_file(str(bad))
    assert "not valid JSON" in al.message.text() and str(bad) in al.message.text()
    qtbot.mouseClick(window.run_panel.run_button, Qt.MouseButton.LeftButton)
    assert "not valid JSON" in boxes[-1][1] and not c.running
    good = tmp_path / "datums.json"
    good.write_text(json.dumps({"type": "3-2-1", "units": "mm",
                                "primary": {"points": [[60, 60, 0], [420, 60, 0], [240, 300, 0]]},
                                "secondary": {"points": [[60, 0, 0], [400, 0, 0]]},
                                "tertiary": {"point": [0, 60, 0]}}))
    al.path.setText(str(good))
    al.path.editingFinished.emit()
    assert sp.settings().alignment == f"rps:{good}" and al.message.text() == f"Runs as --align rps:{good}"

    from PySide6.QtWidgets import QAbstractButton, QComboBox, QLineEdit, QListWidget

    for w in (w for kind in (QAbstractButton, QComboBox, QLineEdit, QListWidget) for w in al.findChildren(kind)):
        assert w.toolTip() or isinstance(w.parent(), QComboBox), f"{w} has no tooltip"
    sp.align.setChecked(False)  # no rigid pre-alignment: nothing to choose
    assert not al.isEnabled()


@pytest.mark.parametrize("text", ["holes:H1,H2,tilt=best-fit", "rps:/nowhere/datums.json"])
def test_a_stored_choice_is_shown_even_when_it_cannot_run_here(qtbot, store, text):
    from app.settings_panel import SettingsPanel

    a = SettingsPanel()
    qtbot.addWidget(a)
    a.alignment.set_text(text)
    a.save(store)
    b = SettingsPanel()
    qtbot.addWidget(b)
    assert b.restore(store) and b.settings().alignment == text and b.alignment.text() == text
    if text.startswith("rps"):  # no such file here: said, not raised
        assert "cannot read it" in b.alignment.problem() and "cannot read it" in b.alignment.message.text()
