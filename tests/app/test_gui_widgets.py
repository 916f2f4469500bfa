"""Unit-level tests of the widgets, fed with hand-made data (no search runs)."""
from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import QPoint, Qt

from app import worker
from app.defects_table import DefectsTable
from app.main_window import name_hint, role_for
from app.pareto_plot import ParetoPlot, params_of
from app.settings_panel import SettingsPanel, registrar_parameters
from bofr_core import pipeline
from bofr_core.errors import Cancelled, InputError
from bofr_core.progress import Progress
from bofr_core.registration import METHODS


# ---------------------------------------------------------------------- Pareto plot
def ev(i, h, s, q, ok=True, feasible=True):
    return {"index": i, "stiffness": 10.0 ** i, "boundary": 0.5, "hausdorff": h if ok else None,
            "fit": h if ok else None, "strain": s if ok else None, "stretch": None, "qos": q if ok else None, "ok": ok, "feasible": feasible,
            "error": None if ok else "diverged", "iterations": 3, "seconds": 0.1, "warm_start_from": None}


EVS = [ev(0, 2.0, 1e-4, 30.0), ev(1, 1.0, 3e-4, 10.0), ev(2, 3.0, 2e-4, 50.0),  # 2 dominated by 0
       ev(3, 0.5, 9e-4, 5.0), ev(4, 9.0, 9e-4, 0.0, ok=False), ev(5, 4.0, 5e-5, 60.0, feasible=False)]
FRONT = [0, 1, 3]


@pytest.fixture
def plot(qtbot):
    p = ParetoPlot()
    qtbot.addWidget(p)
    p.resize(520, 420)
    p.show()
    qtbot.waitExposed(p)
    yield p
    qtbot.waitUntil(lambda: not worker.running_threads(), timeout=5000)


def test_pareto_points_stream_in_and_front_is_drawn(plot, qtbot):
    plot.start("sheet", total=6)
    for k, e in enumerate(EVS):
        plot.add_evaluation(e, [i for i in FRONT if i <= k], best=1)
    qtbot.waitUntil(plot.is_current, timeout=5000)
    # one point per successful evaluation (infeasible ones in grey), failed ones not drawn
    good, bad = plot.state.points()
    assert good == [0, 1, 2, 3] and bad == [5]
    assert sorted(plot.frame.indices) == [0, 1, 2, 3, 5]
    line = plot.front_line_data()
    assert line.shape == (3, 2)
    assert np.all(np.diff(line[:, 0]) > 0)  # drawn along the first objective
    assert {tuple(p) for p in line} == {plot.xy(i) for i in FRONT}
    assert plot.recommended == 1
    assert "6 of 6 evaluations, 3 on the Pareto front, 1 failed" in plot.header.text()
    # the frame is a real picture: points and line are visible
    img = plot.frame.image
    assert img.width() >= 260 and img.height() >= 200
    colours = {img.pixel(x, y) for x in range(0, img.width(), 3) for y in range(0, img.height(), 3)}
    assert len(colours) > 30


def test_pareto_renders_are_coalesced(plot, qtbot):
    plot.start("sheet", total=40)
    qtbot.waitUntil(plot.is_current, timeout=5000)
    n0 = plot.render_count
    for i in range(40):
        plot.add_evaluation(ev(i, 1.0 + i, 1e-4 * (40 - i), float(i)), list(range(i + 1)))
    assert plot.render_count == n0  # nothing drawn synchronously
    qtbot.waitUntil(plot.is_current, timeout=5000)
    assert 1 <= plot.render_count - n0 <= 2
    assert len(plot.plotted_indices()) == 40 and len(plot.frame.indices) == 40


def test_clicking_a_point_selects_it(plot, qtbot):
    plot.set_result(EVS, FRONT, selected=1, recommended=1, method="sheet")
    qtbot.waitUntil(plot.is_current, timeout=5000)
    pos = plot.widget_pos(3)
    assert pos is not None and plot.canvas.rect().contains(pos)
    with qtbot.waitSignal(plot.memberSelected, timeout=2000) as sig:
        qtbot.mouseClick(plot.canvas, Qt.MouseButton.LeftButton, pos=pos)
    assert sig.args == [3]
    # a click far from every point selects nothing
    with qtbot.assertNotEmitted(plot.memberSelected, wait=200):
        qtbot.mouseClick(plot.canvas, Qt.MouseButton.LeftButton, pos=QPoint(3, 3))


def test_accept_recommended_button(plot, qtbot):
    plot.set_result(EVS, FRONT, selected=1, recommended=1, method="sheet")
    assert not plot.accept_button.isEnabled()  # already showing it
    plot.set_selected(3)
    assert plot.accept_button.isEnabled() and plot.selected == 3
    assert plot.info.text().startswith("#3 (shown)")
    with qtbot.waitSignal(plot.acceptRecommended, timeout=1000):
        plot.accept_button.click()
    qtbot.waitUntil(plot.is_current, timeout=5000)


def test_pareto_bofr1_plots_stretch(plot, qtbot):
    e = ev(0, 1.0, 1e-4, 5.0)
    e["stretch"] = 0.25
    plot.set_result([e], [0], 0, 0, method="bofr1")
    assert plot.xy(0) == (1.0, 0.25)
    qtbot.waitUntil(plot.is_current, timeout=5000)
    assert "stretch" in plot._figure.ax.get_ylabel()
    assert params_of(e) == {"stiffness": 1.0, "boundary": 0.5}


# ---------------------------------------------------------------------- settings panel
def test_settings_defaults_are_the_cli_defaults(qtbot):
    panel = SettingsPanel()
    qtbot.addWidget(panel)
    assert panel.settings().to_dict() == pipeline.InspectionSettings().to_dict()


def test_every_setting_has_a_tooltip(qtbot):
    panel = SettingsPanel()
    qtbot.addWidget(panel)
    for w in (panel.method, panel.evals, panel.tolerance, panel.noise, panel.w, panel.seed, panel.material,
              panel.yield_strength, panel.youngs, panel.align, panel.workers, panel.max_tri, panel.alpha,
              *[x for row in panel.bound_rows for x in row[1:]]):
        assert w.toolTip().strip(), w


def test_settings_round_trip_through_qsettings(qtbot, store):
    s = pipeline.InspectionSettings(method="bofr2", evals=7, tolerance=0.5, noise=0.03, w=0.2, seed=11,
                                    align=False, max_scan_triangles=5000, workers=1, elastic_limit=True,
                                    yield_strength_mpa=300.0, youngs_modulus_mpa=70_000.0,
                                    bounds={"lam": (0.5, 50.0)}, alpha=0.01)
    a = SettingsPanel()
    qtbot.addWidget(a)
    a.set_settings(s)
    assert a.settings().to_dict() == s.to_dict()
    a.save(store)
    store.sync()
    b = SettingsPanel()
    qtbot.addWidget(b)
    assert b.settings().method == "sheet"
    assert b.restore(store)
    assert b.settings().to_dict() == s.to_dict()


def test_restore_ignores_garbage(qtbot, store):
    store.setValue("settings/inspection", "{not json")
    p = SettingsPanel()
    qtbot.addWidget(p)
    assert not p.restore(store)
    assert p.settings().to_dict() == pipeline.InspectionSettings().to_dict()


def test_bounds_follow_the_method(qtbot):
    p = SettingsPanel()
    qtbot.addWidget(p)
    for m in METHODS:
        params = registrar_parameters(m)
        p.method.setCurrentIndex(p.method.findData(m))
        if params is None:
            assert not p.bounds_box.isEnabled()
            continue
        names = [row[0].text() for row in p.bound_rows[: len(params)]]
        assert names == [q.name for q in params]
        lo, hi = p.bound_rows[0][1], p.bound_rows[0][2]
        assert math.isclose(lo.value(), params[0].lower) and math.isclose(hi.value(), params[0].upper)
        assert params[0].doc.split()[0] in lo.toolTip()
    # edited bounds are kept per method and only differences are reported
    p.method.setCurrentIndex(p.method.findData("sheet"))
    params = registrar_parameters("sheet")
    if params:
        p.bound_rows[0][1].setValue(params[0].lower * 10)
        assert p.settings().bounds == {params[0].name: (params[0].lower * 10, params[0].upper)}
        p.method.setCurrentIndex(p.method.findData("bofr2"))
        assert params[0].name not in p.settings().bounds
        p.method.setCurrentIndex(p.method.findData("sheet"))
        assert p.settings().bounds == {params[0].name: (params[0].lower * 10, params[0].upper)}


# ---------------------------------------------------------------------- defects table
REPORT = {
    "holes": [
        {"name": "H1", "nominal_center": [10, 20, 0], "measured_center": [10.1, 20, 0], "radius": 5.0,
         "nominal_radius": 5.0, "deviation": 0.1, "normal_offset": 0.0, "pass": True, "missing": False},
        {"name": "H2", "nominal_center": [50, 20, 0], "measured_center": [50.9, 20, 0], "radius": 4.0,
         "nominal_radius": 4.0, "deviation": 0.9, "pass": False, "missing": False},
        {"name": "H3", "nominal_center": [80, 20, 0], "measured_center": None, "radius": None,
         "nominal_radius": 3.0, "deviation": None, "pass": False, "missing": True},
    ],
    "contours": [{"name": "edge 1", "kind": "auto", "n_points": 40, "median": 0.8, "min": 0.1, "max": 1.2,
                  "pass": False, "length": 100.0, "start": [0, 0, 0], "end": [100, 0, 0]}],
    "defect_regions": [{"id": 0, "size": 12, "area": 30.0, "peak_deviation": 0.3, "mean_deviation": 0.2,
                        "location": [30, 30, 0.3], "centroid": [30, 30, 0.2], "radius": 3.0, "max_strain": 1e-4},
                       {"id": 1, "size": 5, "area": 9.0, "peak_deviation": -0.7, "mean_deviation": -0.5,
                        "location": [60, 40, -0.7], "centroid": [60, 40, -0.5], "radius": 2.0}],
    "surface": {"tolerance": 1.0},
}


def test_defects_table_rows_and_results(qtbot):
    t = DefectsTable()
    qtbot.addWidget(t)
    t.set_report(REPORT)
    holes, zones, regions = t.rows("holes"), t.rows("contours"), t.rows("regions")
    assert [r.text(0) for r in holes] == ["H1", "H2", "H3"]
    assert [r.text(3) for r in holes] == ["PASS", "FAIL", "FAIL"]  # a missing hole fails
    assert holes[1].text(1) == "0.900"
    assert [r.text(3) for r in zones] == ["FAIL"] and zones[0].text(1) == "+0.800"
    # regions pass when the peak is within +/- tolerance / 2
    assert [r.text(3) for r in regions] == ["PASS", "FAIL"]
    assert "2 failed" in t.groups["holes"].text(0)


def test_defects_table_says_a_zone_under_an_occlusion_was_not_measured(qtbot):
    zones = [dict(REPORT["contours"][0], name="E1", status="not measured", measured_length=4.0, length=40.0,
                  **{"pass": False}),
             dict(REPORT["contours"][0], name="E2", status="partly measured", measured_length=30.0, length=40.0,
                  **{"pass": True})]
    t = DefectsTable()
    qtbot.addWidget(t)
    t.set_report(dict(REPORT, contours=zones))
    rows = t.rows("contours")
    assert [r.text(3) for r in rows] == ["NOT MEASURED", "PASS"]
    assert "not measured, 10 % of its length seen" in rows[0].text(2)
    assert "partly measured, 75 % of its length seen" in rows[1].text(2)


def test_selecting_a_row_requests_its_location(qtbot):
    t = DefectsTable()
    qtbot.addWidget(t)
    t.set_report(REPORT)
    with qtbot.waitSignal(t.locationRequested, timeout=1000) as sig:
        t.tree.setCurrentItem(t.rows("holes")[1])
    assert sig.args[0] == [50.9, 20.0, 0.0] and sig.args[1] > 0
    with qtbot.waitSignal(t.locationRequested, timeout=1000) as sig:
        t.tree.setCurrentItem(t.rows("contours")[0])
    assert sig.args[0] == [50.0, 0.0, 0.0]


# ---------------------------------------------------------------------- worker
def test_worker_forwards_progress_and_result(qtbot):
    def job(x, progress=None, cancel=None):
        for k in range(200):  # a burst of fast events: throttled
            progress(Progress("cpd", k, None, "iterating"))
        for k in range(3):
            progress(Progress("search", k + 1, 3, "evaluation"))
        return x * 2

    w = worker.Worker(job, 21, with_progress=True)
    got = []
    w.progressed.connect(got.append, type=Qt.ConnectionType.DirectConnection)
    with qtbot.waitSignal(w.succeeded, timeout=5000) as sig:
        worker.start(w)
    assert sig.args == [42]
    qtbot.waitUntil(lambda: not worker.running_threads(), timeout=5000)
    assert sum(1 for e in got if e.stage == "search") == 3  # every evaluation passes
    assert sum(1 for e in got if e.stage == "cpd") < 20


def test_worker_cancel_and_failure(qtbot):
    started = threading.Event()

    def job(progress=None, cancel=None):
        started.set()
        while True:
            cancel.raise_if_cancelled()
            time.sleep(0.005)

    w = worker.Worker(job, with_progress=True)
    with qtbot.waitSignal(w.failed, timeout=5000) as sig:
        worker.start(w)
        assert started.wait(5)
        t0 = time.perf_counter()
        w.cancel()
    assert isinstance(sig.args[0], Cancelled)
    assert time.perf_counter() - t0 < 1.0

    def bad():
        raise InputError("nope")

    w2 = worker.Worker(bad)
    with qtbot.waitSignal(w2.failed, timeout=5000) as sig:
        worker.start(w2)
    assert str(sig.args[0]) == "nope"
    qtbot.waitUntil(lambda: not worker.running_threads(), timeout=5000)


def test_drop_roles():
    assert name_hint(Path("part_cad.stl")) == "cad" and name_hint(Path("Nominal.ply")) == "cad"
    assert name_hint(Path("scan_03.ply")) == "scan" and name_hint(Path("x.ply")) is None
    assert role_for(Path("x.ply"), ["cad", "scan"]) == "cad"
    assert role_for(Path("x.ply"), ["scan"]) == "scan"
    assert role_for(Path("x.ply"), []) == "scan"


def test_the_inspection_process_never_imports_qt(qtbot):
    """The child that runs the core is a clean process (no Qt: safe to fork from)."""
    w = worker.ProcessWorker(eval, "sorted(m for m in __import__('sys').modules if m.startswith(('PySide6', "
                                   "'pyvistaqt', 'matplotlib.pyplot')))")
    with qtbot.waitSignal(w.succeeded, timeout=60_000) as sig:
        worker.start(w)
    assert sig.args == [[]]
    qtbot.waitUntil(lambda: not worker.running_threads(), timeout=10_000)


def test_a_failing_child_reports_its_error(qtbot):
    w = worker.ProcessWorker(pipeline.load_mesh, "/nonexistent/part.stl")
    with qtbot.waitSignal(w.failed, timeout=60_000) as sig:
        worker.start(w)
    assert isinstance(sig.args[0], InputError) and "part.stl" in str(sig.args[0])
    qtbot.waitUntil(lambda: not worker.running_threads(), timeout=10_000)


def test_leak_check_reports_and_cleans_up_every_kind_of_leak(qtbot):
    """The autouse ``_no_leaks`` fixture's check fails a test for each kind of leak."""
    import multiprocessing

    from PySide6.QtWidgets import QWidget

    from guitools import LeakCheck

    check = LeakCheck()
    assert check.finish() == []
    check = LeakCheck()
    stray = QWidget()
    stray.setObjectName("stray")
    stray.show()
    child = multiprocessing.get_context("spawn").Process(target=time.sleep, args=(30,), name="stray-child")
    child.start()
    worker.start(worker.Worker(time.sleep, 0.3))
    problems = check.finish()
    assert len(problems) == 3, problems
    assert "running worker QThread" in problems[0]
    assert "QWidget('stray')" in problems[1] and "stray-child" in problems[2]
    assert not child.is_alive() and not worker.running_threads()
    assert LeakCheck().finish() == []  # cleaned up: nothing left for the next test
