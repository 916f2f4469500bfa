"""Application bootstrap
=====================

``main()`` is the entry point of the ``bofr-gui`` script and of
``python -m app``: it creates the :class:`QApplication`, the main window, and
optionally opens inputs, runs an inspection and saves screenshots (for the
README and for smoke tests under Xvfb)::

    bofr-gui [CAD SCAN] [--demo] [--run] [--evals N] [--method M]
             [--scale surface|tolerance] [--probe [NAME=]X,Y,Z] [--section x=240]
             [--screenshot window.png] [--quit] [--version]

``--scale``, ``--probe`` and ``--section`` are the CLI's (``bofr inspect``):
the run shows them. The README's screenshot (docs/screenshot.png) is made so::

    xvfb-run -a -s "-screen 0 1600x1000x24" bofr-gui --demo --run --scale surface
        --probe P1=150,90,0 --probe P2=400,280,0 --section x=240 --section y=180
        --screenshot docs/screenshot.png --quit                  (one line)

With ``--run --quit`` the exit code says how the run ended (0 finished, 1
failed or cancelled), which the packaging check uses on the frozen bundle.
"""
from __future__ import annotations

import argparse
import sys
from typing import Optional, Sequence

ORGANIZATION = "BOFR"
APPLICATION = "BOFR Inspect"
EXIT_NO_QT = 2


def build_parser() -> argparse.ArgumentParser:
    from bofr_core import __version__

    p = argparse.ArgumentParser(prog="bofr-gui", description="BOFR Inspect desktop application")
    p.add_argument("--version", action="version", version=f"bofr-gui {__version__}")
    p.add_argument("cad", nargs="?", help="nominal CAD mesh to open")
    p.add_argument("scan", nargs="?", help="free-state scan mesh to open")
    p.add_argument("--demo", action="store_true", help="open the bundled demo case")
    p.add_argument("--run", action="store_true", help="start the inspection once both inputs are open")
    p.add_argument("--evals", type=int, help="evaluation budget of that run (default: the remembered setting)")
    p.add_argument("--method", help="method of that run (sheet, bofr2, bofr1)")
    p.add_argument("--scale", choices=["tolerance", "surface"], help="that run's deviation colour scale")
    p.add_argument("--probe", action="append", metavar="[NAME=]X,Y,Z", help="a callout of that run (CAD frame, mm)")
    p.add_argument("--section", action="append", metavar="x=240|X1,Y1,Z1:X2,Y2,Z2",
                   help="a cross-section of that run (shown in the Sections panel)")
    p.add_argument("--screenshot", metavar="PNG", help="after the run, save a picture of the whole window")
    p.add_argument("--quit", action="store_true",
                   help="quit after the run (and the screenshot); the exit code is 1 unless the run finished")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Start the application; returns the exit code."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        from PySide6.QtWidgets import QApplication
    except ImportError as exc:  # a core-only install
        print(f"bofr-gui: the desktop application needs PySide6 ({exc}): install the gui extra, "
              "pip install 'bofr-inspect[gui]'", file=sys.stderr)
        return EXIT_NO_QT

    from bofr_core import __version__

    from .icons import app_icon
    from .main_window import MainWindow

    app = QApplication.instance() or QApplication([sys.argv[0]])
    app.setOrganizationName(ORGANIZATION)
    app.setApplicationName(APPLICATION)
    app.setApplicationVersion(__version__)
    app.setDesktopFileName("bofr-inspect")  # matches packaging/bofr-inspect.desktop (Wayland, task bars)
    app.setWindowIcon(app_icon())  # every window, the task bar and the About box
    win = MainWindow()
    win.show()
    if args.demo:
        win.controller.open_demo()
    elif args.cad and args.scan:
        win.controller.open_input("cad", args.cad)
        win.controller.open_input("scan", args.scan)
    ended: dict[str, str] = {}
    if args.run or args.screenshot or args.quit:
        _script(app, win, args, ended)
    code = int(app.exec())
    dispose()
    if code == 0 and args.run and args.quit and ended.get("status") != "finished":
        print(f"bofr-gui: the run ended {ended.get('status', 'never')}", file=sys.stderr)
        code = 1
    return code


def dispose() -> None:
    """Delete closed widgets now, on the GUI thread, and collect their Python cycles
    here too (a collection triggered on a worker thread must not destroy Qt or
    OpenGL objects)."""
    import gc

    from PySide6.QtCore import QCoreApplication, QEvent

    QCoreApplication.sendPostedEvents(None, QEvent.Type.DeferredDelete)
    gc.collect()


def scripted_settings(win, args: argparse.Namespace):
    """The settings of the scripted run: the window's, with ``--evals`` and ``--method`` (shown in
    the settings panel), the CLI's ``--scale``, ``--probe`` and ``--section``, and the vertices
    excluded by hand."""
    from dataclasses import replace

    from bofr_core.measure.annotations import cli_requests

    s = win.settings_panel.settings()
    if args.evals:
        s.evals = args.evals
    if args.method:
        s.method = args.method
    win.settings_panel.set_settings(s)  # show what runs
    extra = cli_requests(args.scale, None, None, args.probe, args.section)
    return win.exclusion.apply_to(replace(win.settings_panel.settings(), **extra))


def _script(app, win, args: argparse.Namespace, ended: dict[str, str]) -> None:
    """Run once both inputs are in, then screenshot and quit as asked; the run's
    final status goes into ``ended["status"]``."""
    from PySide6.QtCore import QTimer

    c = win.controller
    started = {"run": False}

    def maybe_run(*_) -> None:
        if started["run"] or not c.can_run():
            return
        started["run"] = True
        win.settings_panel.save(win.store)
        c.start_run(scripted_settings(win, args))

    def finish(status: str) -> None:
        ended["status"] = status

        def shoot() -> None:
            if args.section:
                win.docks["sections"].raise_()
            if args.screenshot:
                win.grab().save(args.screenshot)
                print(f"wrote {args.screenshot}")
            if args.quit:
                win.close()
                app.quit()
        QTimer.singleShot(1500, shoot)  # let the views draw the result first

    if args.run:
        c.inputChanged.connect(lambda *_: QTimer.singleShot(0, maybe_run))
        c.busyChanged.connect(lambda busy: None if busy else QTimer.singleShot(0, maybe_run))
        c.runEnded.connect(finish)
    else:
        QTimer.singleShot(3000, lambda: finish("shown"))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
