"""Fixtures of the GUI tests (pytest-qt under Xvfb, started by pytest-xvfb).

* Every test gets a private QSettings scope (organisation, path, INI file
  in ``tmp_path``) so the user's settings are never read or written.
* ``window`` creates the main window, shows it and closes it afterwards
  (which cancels and joins its workers and releases the VTK window).
* A modal message box would block the test run forever (Qt's modal loop
  never returns to Python, so pytest-timeout cannot fire): every box is
  replaced by a recorder, and a test that opens one it did not expect fails
  with the box's text. Tests that expect a box patch it themselves.
* Every test fails if it leaks (napari's ``make_napari_viewer`` check) a
  top-level widget still alive after its fixtures closed, a worker QThread
  still running, or a child process (``multiprocessing.active_children``).
"""
from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("PySide6")
pytest.importorskip("pyvistaqt")

from PySide6.QtCore import QCoreApplication, QSettings  # noqa: E402
from PySide6.QtWidgets import QMessageBox  # noqa: E402

from bofr_core import pipeline  # noqa: E402
from bofr_core.data import demo_case  # noqa: E402
from guitools import LeakCheck, StallMeter, fast_settings  # noqa: E402

DEMO = demo_case()


@pytest.fixture(autouse=True)
def _private_qsettings(qapp, tmp_path):
    """Point every QSettings (default and explicit) at ``tmp_path``."""
    old = (QCoreApplication.organizationName(), QCoreApplication.applicationName(), QSettings.defaultFormat())
    QCoreApplication.setOrganizationName("BOFR-tests")
    QCoreApplication.setApplicationName("bofr-gui-tests")
    QSettings.setDefaultFormat(QSettings.Format.IniFormat)
    for scope in (QSettings.Scope.UserScope, QSettings.Scope.SystemScope):
        QSettings.setPath(QSettings.Format.IniFormat, scope, str(tmp_path / "qsettings"))
    yield
    QCoreApplication.setOrganizationName(old[0])
    QCoreApplication.setApplicationName(old[1])
    QSettings.setDefaultFormat(old[2])


@pytest.fixture(autouse=True)
def _no_modal_boxes(monkeypatch):
    """Record message boxes instead of blocking on them; fail on unexpected ones."""
    opened: list[str] = []

    def recorder(kind: str):
        def box(parent, title, text, *a, **k):
            opened.append(f"{kind} box {title!r}: {text}")
            return QMessageBox.StandardButton.Ok
        return staticmethod(box)

    for kind in ("critical", "warning", "information", "question", "about"):
        monkeypatch.setattr(QMessageBox, kind, recorder(kind).__func__)
    yield
    if opened:
        pytest.fail("unexpected message box(es): " + " | ".join(opened))


@pytest.fixture(autouse=True)
def _no_leaks(qapp):
    """Fail a test that leaks a top-level widget, a running worker QThread or a
    child process once its fixtures closed (they run before this teardown);
    on the way, delete what the test closed and collect its garbage on this
    (GUI) thread (:class:`guitools.LeakCheck`)."""
    check = LeakCheck()
    yield
    problems = check.finish()
    if problems:
        pytest.fail("the test leaked " + "; ".join(problems))


@pytest.fixture
def store(tmp_path) -> QSettings:
    return QSettings(str(tmp_path / "bofr-gui-test.ini"), QSettings.Format.IniFormat)


@pytest.fixture
def window(qtbot, store):
    from app.main_window import MainWindow

    w = MainWindow(store)
    w.resize(1280, 800)
    w.show()
    qtbot.waitExposed(w)
    yield w
    w.close()  # WA_DeleteOnClose: deleted by dispose() at the end of the test


@pytest.fixture(scope="session")
def demo_paths(tmp_path_factory) -> tuple[Path, Path]:
    """The bundled demo case, or synthetic case A1 when it is missing."""
    cad, scan = DEMO / "cad.ply", DEMO / "scan.ply"
    if cad.exists() and scan.exists():
        return cad, scan
    from bofr_core.synthetic import make_case, write_case

    paths = write_case(make_case("A1"), tmp_path_factory.mktemp("demo"))
    return paths["cad"], paths["scan"]


@pytest.fixture(scope="module")
def core_inspection(demo_paths):
    """One small inspection computed by the core alone (no GUI), shared by a
    module's tests: they must not assume which member is shown."""
    return pipeline.run_inspection(*demo_paths, fast_settings())


@pytest.fixture
def stall_meter():
    m = StallMeter()
    yield m
    m.close()
