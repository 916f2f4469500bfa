"""Excluded scan vertices in the GUI (issue 10), driven as a user would: the
clutter the core leaves out drawn grey and kept out of the map's statistics;
a box dragged over the 3D view excludes vertices by hand (Ctrl gives them
back, Undo), the run takes them, the session keeps them; a lasso drawn while
dragging selects what it encloses; the time limit field;
the banner and the status line when registrations did not converge or the
time guard stopped the search."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from PySide6.QtCore import QPoint, Qt

from app.scene_exclusion import LASSO_COLOR, inside_polygon, project_points
from app.scene_overlays import HINTS
from bofr_core import pipeline
from bofr_core.io import write_mesh
from bofr_core.isolate import SEPARATE, USER
from bofr_core.mesh import Mesh
from guitools import LONG, fast_settings, wait_idle

CORNER = 60.0  # mm: the box dragged over the part's corner x, y < CORNER
MARGIN = 4.0  # mm: the box's corners are whole pixels (~1.5 mm of the part in the test window)


def bar_under_the_part(nx: int = 7, ny: int = 38) -> Mesh:
    """A support bar 20 mm under the demo part, across it: a separate piece of the scan."""
    x, y = np.meshgrid(np.linspace(200.0, 230.0, nx), np.linspace(-10.0, 360.0, ny), indexing="ij")
    v = np.c_[x.ravel(), y.ravel(), np.full(x.size, -25.0)]
    i = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    return Mesh(v, np.r_[np.c_[a, b, c], np.c_[a, c, d]])


@pytest.fixture(scope="module")
def cluttered(demo_paths, tmp_path_factory):
    """The demo scan with a support bar, and its inspection by the core."""
    scan, _ = pipeline.load_mesh(demo_paths[1])
    bar = bar_under_the_part()
    both = Mesh(np.r_[scan.vertices, bar.vertices], np.r_[scan.faces, bar.faces + scan.n_vertices], "cluttered")
    path = tmp_path_factory.mktemp("clutter") / "scan_with_bar.ply"
    write_mesh(path, both)
    insp = pipeline.run_inspection(demo_paths[0], path, fast_settings(evals=3))
    return path, insp, scan.n_vertices, bar.n_vertices


def actor_point_ids(actor) -> set[int]:
    """Point ids used by an actor's polygons and vertex cells."""
    poly = actor.mapper.dataset
    ids = set(np.asarray(poly.faces).reshape(-1, 4)[:, 1:].ravel().tolist()) if poly.n_faces else set()
    if poly.n_verts:
        ids |= set(np.asarray(poly.verts).reshape(-1, 2)[:, 1].tolist())
    return ids


def drag(qtbot, scene, a, b, modifier=Qt.KeyboardModifier.NoModifier):
    """A left-button drag on the 3D view from the screen position of 3D point ``a`` to that of ``b``."""
    scene.render_now()
    (x0, y0), (x1, y1) = scene.display_position(a), scene.display_position(b)
    p0, p1 = QPoint(round(x0), round(y0)), QPoint(round(x1), round(y1))
    qtbot.mousePress(scene.plotter, Qt.MouseButton.LeftButton, modifier, p0)
    qtbot.mouseMove(scene.plotter, (p0 + p1) / 2)
    qtbot.mouseMove(scene.plotter, p1)
    qtbot.mouseRelease(scene.plotter, Qt.MouseButton.LeftButton, modifier, p1)


def test_clutter_is_grey_and_out_of_the_statistics(window, qtbot, cluttered):
    _, insp, n_part, n_bar = cluttered
    iso = insp.isolation
    assert iso.n_excluded == n_bar and np.all(iso.reason[n_part:] == SEPARATE)
    window.controller.adopt(insp)
    wait_idle(qtbot, window)
    sc = window.scene
    actor = sc.plotter.actors["excluded"]
    assert actor_point_ids(actor) == set(range(n_part, n_part + n_bar))  # exactly the bar's vertices
    assert tuple(round(255 * c) for c in actor.prop.color)[:3] == tuple(window.annotations.scale.excluded)
    assert sc.meshes["registered"].n_points == n_part  # the map: the part only
    text = window.exclusion.panel.text.text()
    assert f"{n_bar:,} of {n_part + n_bar:,}" in text and "separate piece" in text
    assert f"the part only, {n_part:,} vertices" in text
    assert window.controller.meshes["scan"].n_vertices == n_part + n_bar  # the SCAN input: as read
    sc.show_reg.setChecked(False)  # the grey vertices belong to the registered scan's view
    assert not actor.GetVisibility()


def test_box_selection_excludes_and_the_run_and_session_keep_it(window, qtbot, core_inspection, demo_paths,
                                                                 tmp_path):
    c, sc, ex = window.controller, window.scene, window.exclusion
    c.open_input("cad", demo_paths[0])
    c.open_input("scan", demo_paths[1])
    wait_idle(qtbot, window)
    c.adopt(core_inspection, inputs=False)
    wait_idle(qtbot, window)
    window.scene.view_top()
    qtbot.mouseClick(sc.exclude, Qt.MouseButton.LeftButton)
    assert sc.pick_mode == "exclude" and sc.hint.text() == HINTS["exclude"]
    v = core_inspection.registered.vertices
    xy, _ = project_points(sc.plotter, v[:5])
    assert np.allclose(xy, [sc.display_position(p) for p in v[:5]], atol=1e-6)

    cam = tuple(sc.plotter.camera.position)
    drag(qtbot, sc, (-5.0, -5.0, 0.0), (CORNER, CORNER, 0.0))
    assert tuple(sc.plotter.camera.position) == cam  # the drag drew a box, it did not rotate the view
    ids = np.array(ex.model.ids())
    corner = np.flatnonzero((v[:, 0] < CORNER - MARGIN) & (v[:, 1] < CORNER - MARGIN))
    assert set(corner) <= set(ids) and np.all(v[ids, :2] < CORNER + MARGIN)  # what is under the box
    assert sc.plotter.actors["manual"].mapper.dataset.n_points == len(ids)
    assert "not applied yet" in ex.panel.text.text()

    drag(qtbot, sc, (-5.0, -5.0, 0.0), (20.0, 20.0, 0.0), Qt.KeyboardModifier.ControlModifier)  # give back
    back = np.array(ex.model.ids())
    assert 0 < len(back) < len(ids) and np.all((v[back, 0] > 20 - MARGIN) | (v[back, 1] > 20 - MARGIN))
    qtbot.mouseClick(ex.panel.undo, Qt.MouseButton.LeftButton)
    assert ex.model.ids() == ids.tolist()

    qtbot.mouseClick(sc.exclude, Qt.MouseButton.LeftButton)
    assert sc.pick_mode == "probe"
    window.settings_panel.set_settings(fast_settings(evals=3))
    qtbot.mouseClick(window.run_panel.run_button, Qt.MouseButton.LeftButton)
    qtbot.waitUntil(lambda: c.inspection is not None and c.inspection is not core_inspection and not c.busy,
                    timeout=LONG)
    insp = c.inspection
    assert insp.settings.exclude_vertices == ids.tolist()
    assert np.array_equal(np.flatnonzero(insp.isolation.reason == USER), ids)
    assert np.array_equal(np.flatnonzero(sc.exclusion.reason == USER), ids)
    assert set(ids.tolist()) <= actor_point_ids(sc.plotter.actors["excluded"])  # with the faces they touch
    assert "applied" in ex.panel.text.text() and "not applied" not in ex.panel.text.text()

    window.save_session(tmp_path)
    qtbot.waitUntil(lambda: (tmp_path / "result.json").is_file() and not c.busy, timeout=30_000)
    doc = json.loads((tmp_path / "result.json").read_text())
    assert doc["settings"]["exclude_vertices"] == ids.tolist()
    assert doc["excluded"]["by_reason"] == {"excluded by the user": len(ids)}
    qtbot.mouseClick(ex.panel.clear, Qt.MouseButton.LeftButton)
    assert ex.model.ids() == []
    c.open_session(tmp_path)
    qtbot.waitUntil(lambda: c.inspection is not insp and c.inspection is not None and not c.busy, timeout=30_000)
    assert ex.model.ids() == ids.tolist()  # the reopened session brings its exclusion back


def lasso(qtbot, scene, corners, modifier=Qt.KeyboardModifier.NoModifier, release=True):
    """Draw a lasso on the 3D view through the screen positions of 3D points ``corners``
    (the left button held, several moves per side); returns the corners' widget pixels."""
    scene.render_now()
    px = [QPoint(round(x), round(y)) for x, y in (scene.display_position(p) for p in corners)]
    qtbot.mousePress(scene.plotter, Qt.MouseButton.LeftButton, modifier, px[0])
    for a, b in zip(px, px[1:] + px[:1]):
        for t in np.linspace(0.0, 1.0, 9)[1:]:
            qtbot.mouseMove(scene.plotter, QPoint(round(a.x() + (b.x() - a.x()) * t),
                                                  round(a.y() + (b.y() - a.y()) * t)))
    if release:
        qtbot.mouseRelease(scene.plotter, Qt.MouseButton.LeftButton, modifier, px[0])
    return px


def test_inside_polygon_even_odd():
    square = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    pts = np.array([[5, 5], [-1, 5], [11, 5], [5, 11], [0.5, 9.5], [9.99, 0.01]])
    assert inside_polygon(pts, square).tolist() == [True, False, False, False, True, True]
    bow = np.array([[0, 0], [10, 10], [10, 0], [0, 10]], float)  # a self-crossing lasso: two lobes
    assert inside_polygon(np.array([[2, 5], [8, 5], [5, 2], [5, 8]]), bow).tolist() == [True, True, False, False]
    assert not inside_polygon(pts, square[:2]).any()  # fewer than three points enclose nothing
    rng = np.random.default_rng(1)  # a wiggly, self-crossing path against the plain crossing test
    t = np.linspace(0.0, 6.0 * np.pi, 300)
    path = np.c_[50 + (20 + 15 * np.sin(5 * t)) * np.cos(t), 50 + (20 + 15 * np.sin(3 * t)) * np.sin(t)]
    xy = rng.uniform(0.0, 100.0, (20_000, 2))
    plain = np.zeros(len(xy), bool)
    for (x0, y0), (x1, y1) in zip(path, np.roll(path, -1, axis=0)):
        with np.errstate(divide="ignore", invalid="ignore"):
            plain ^= ((y0 > xy[:, 1]) != (y1 > xy[:, 1])) & (xy[:, 0] < x0 + (xy[:, 1] - y0) * (x1 - x0) / (y1 - y0))
    got = inside_polygon(xy, path)
    assert np.array_equal(got, plain) and 0 < got.sum() < len(xy)


def test_lasso_selects_what_it_encloses_and_is_drawn_while_dragging(window, qtbot, core_inspection):
    c, sc, ex = window.controller, window.scene, window.exclusion
    c.adopt(core_inspection)
    wait_idle(qtbot, window)
    sc.view_top()
    qtbot.mouseClick(ex.panel.lasso, Qt.MouseButton.LeftButton)
    assert sc.box.shape == "lasso"
    qtbot.mouseClick(sc.exclude, Qt.MouseButton.LeftButton)
    assert sc.pick_mode == "exclude" and sc.hint.text() == HINTS["exclude-lasso"]
    tri = [(-5.0, -5.0, 0.0), (150.0, -5.0, 0.0), (-5.0, 150.0, 0.0)]  # inside: x + y < 145
    cam = tuple(sc.plotter.camera.position)
    px = lasso(qtbot, sc, tri, release=False)
    assert sc.box.trace is not None and len(sc.box.lasso) > 12  # drawn while dragging
    img = sc.image()
    lasso_rgb = np.array([int(LASSO_COLOR[i:i + 2], 16) for i in (1, 3, 5)])
    for a, b in zip(px, px[1:] + px[:1]):  # the middle of each side, the closing one included, is drawn
        x, y = (a.x() + b.x()) // 2, (a.y() + b.y()) // 2
        near = img[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3).astype(int)
        assert np.abs(near - lasso_rgb).sum(axis=1).min() < 60, (x, y)
    qtbot.mouseRelease(sc.plotter, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, px[0])
    assert sc.box.trace is None and tuple(sc.plotter.camera.position) == cam  # gone, and the view did not turn
    assert np.abs(sc.image().reshape(-1, 3).astype(int) - lasso_rgb).sum(axis=1).min() > 60
    v = core_inspection.registered.vertices
    ids = np.array(ex.model.ids())
    s = v[:, 0] + v[:, 1]
    assert set(np.flatnonzero(s < 145 - 2 * MARGIN)) <= set(ids.tolist())
    assert np.all(s[ids] < 145 + 2 * MARGIN)  # the lasso's box holds more: (100, 100) is not taken
    assert sc.plotter.actors["manual"].mapper.dataset.n_points == len(ids)
    assert "in the lasso excluded by hand" in window.statusBar().currentMessage()
    lasso(qtbot, sc, [(-5.0, -5.0, 0.0), (60.0, -5.0, 0.0), (-5.0, 60.0, 0.0)], Qt.KeyboardModifier.ControlModifier)
    back = np.array(ex.model.ids())
    assert 0 < len(back) < len(ids) and np.all(s[back] > 55 - 2 * MARGIN)  # Ctrl gave the small corner back
    qtbot.mouseClick(ex.panel.box, Qt.MouseButton.LeftButton)
    assert sc.box.shape == "box" and sc.hint.text() == HINTS["exclude"]
    for w in (ex.panel.box, ex.panel.lasso, ex.panel.undo, ex.panel.clear):
        assert w.toolTip()


def test_the_time_limit_field_and_the_warnings_of_a_stopped_search(window, qtbot, demo_paths):
    c, sp = window.controller, window.settings_panel
    c.open_input("cad", demo_paths[0])
    c.open_input("scan", demo_paths[1])
    wait_idle(qtbot, window)
    sp.set_settings(fast_settings(evals=300))
    assert sp.time_limit.text() == "no limit" and sp.settings().time_limit is None
    sp.time_limit.lineEdit().selectAll()
    qtbot.keyClicks(sp.time_limit, "5")
    assert sp.settings().time_limit == 5.0
    qtbot.mouseClick(window.run_panel.run_button, Qt.MouseButton.LeftButton)
    qtbot.waitUntil(lambda: c.inspection is not None and not c.busy, timeout=LONG)
    guard = c.inspection.search.time_guard
    assert guard["search_limit_s"] == 5.0 and guard["search_time_up"]
    assert window.banner.isVisible() and "time limit of 5 s" in window.banner.text()
    assert "WARNING: " in window.statusBar().currentMessage()


def test_a_registration_that_did_not_converge_is_said_plainly(window, qtbot, core_inspection):
    insp = core_inspection
    evs = [dataclasses.replace(e, converged=False) if e.index == insp.selected else e for e in insp.search.evaluations]
    window.controller.adopt(dataclasses.replace(insp, search=dataclasses.replace(insp.search, evaluations=evs)))
    wait_idle(qtbot, window)
    assert window.banner.isVisible() and "did NOT converge" in window.banner.text()
    assert "did NOT converge" in window.statusBar().currentMessage()
    window.controller.adopt(core_inspection)
    wait_idle(qtbot, window)
    assert not window.banner.isVisible()
