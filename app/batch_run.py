"""Running a batch from the window
===============================

*File > Run batch...* (and the Batch panel's button) opens
:class:`RunBatchDialog`: the CAD, the scans (files, folders or a CSV list),
the output folder, the Dask workers or a scheduler's address, and the
window's inspection settings. It runs exactly ``bofr batch`` -- ``python -m
bofr_core batch ...``, the command shown in the dialog, which a script can
run again -- in a :class:`QProcess`, so the batch and its Dask cluster never
share the GUI's process. Its progress lines (``k of n parts``) drive the
progress bar; when it ends the window shows the batch folder in the Batch
panel with the exit status in words (``bofr_core.cli``: 0 every part
inspected, 3 some could not be, 2 bad input, 130 cancelled).

Cancel sends SIGINT (the CLI closes its cluster and exits 130); what is
still alive a few seconds later -- the child and every process it started,
found by their process group (the child leads a session of its own) and by
the process tree -- is killed with SIGKILL, so no Dask worker survives a
cancelled or abandoned batch (closing the window does the same).

Settings without a ``bofr batch`` flag (the ESD significance level, the
material of the elastic limit, the colour scale, probes, sections and user
zones, the vertices excluded by hand on one scan) are not passed; when one
differs from the default the dialog says so before the run.

Why one module of ~570 lines: the command line, the child process that runs
it and the dialog that shows both change together; :class:`BatchProcess`
(no widget) is the part to move out if it grows.
"""
from __future__ import annotations

import os
import re
import signal
import sys
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

from PySide6.QtCore import QEvent, QObject, QProcess, QProcessEnvironment, QTimer, Signal
from PySide6.QtWidgets import (QCheckBox, QDialog, QFileDialog, QFormLayout, QHBoxLayout, QLabel, QLineEdit,
                               QListWidget, QMenu, QPlainTextEdit, QProgressBar, QPushButton, QSpinBox,
                               QVBoxLayout, QWidget)

from bofr_core import pipeline

from .file_roles import FILTERS

#: After Cancel, how long the batch may take to close its cluster before everything is killed, ms.
GRACE_MS = 8000

_DONE = re.compile(r"batch: .*\((\d+) of (\d+) parts")
_START = re.compile(r"batch: (\d+) parts to inspect, (\d+) already complete")
_ALL = re.compile(r"batch: all (\d+) parts already complete")

#: Settings that have no ``bofr batch`` flag: name -> how to say it.
_NO_FLAG = {"alpha": "outlier significance level alpha", "yield_strength_mpa": "yield strength (MPa)",
            "youngs_modulus_mpa": "Young's modulus (MPa)", "zones": "user contour zones",
            "colour_scale": "colour scale", "probes": "probes", "sections": "sections",
            "exclude_vertices": "vertices excluded by hand (they belong to one scan)"}


def _num(x: float) -> str:
    return repr(float(x))  # round-trips exactly through argparse's float()


def settings_flags(s: pipeline.InspectionSettings) -> tuple[list[str], list[str]]:
    """``bofr batch`` flags that give ``s``, and the settings no flag can carry.

    Returns
    -------
    flags : list of str
    dropped : list of str
        One phrase per setting of ``s`` that differs from the default and has
        no flag (the batch runs with the default instead).
    """
    f = ["--method", s.method, "--evals", str(int(s.evals)), "--tolerance", _num(s.tolerance),
         "--noise", _num(s.noise), "--w", _num(s.w), "--seed", str(int(s.seed)),
         "--max-scan-triangles", str(int(s.max_scan_triangles)), "--cad-chord-tol", _num(s.cad_chord_tol),
         "--cad-units", s.cad_units, "--scan-units", s.scan_units]
    if not s.align:
        f.append("--no-align")
    if s.alignment != "best-fit":
        f += ["--align", s.alignment]
    if s.select is not None:
        f += ["--select", str(int(s.select))]
    if s.elastic_limit:
        f.append("--elastic-limit")
    for name, (lo, hi) in sorted(s.bounds.items()):
        f.append(f"--bounds={name}={_num(lo)}:{_num(hi)}")
    if s.time_limit is not None:
        f += ["--time-limit", _num(s.time_limit)]
    if s.cad_side is not None:
        f += ["--cad-side", s.cad_side]
    default = pipeline.InspectionSettings(method=s.method)
    dropped = [f"{what} ({getattr(s, k)!r:.40})" for k, what in _NO_FLAG.items()
               if getattr(s, k) != getattr(default, k)]
    return f, dropped


def batch_argv(cad: str | Path, scans: Sequence[str | Path], outdir: str | Path, settings: pipeline.InspectionSettings,
               workers: Optional[int] = None, scheduler: Optional[str] = None, report: bool = False
               ) -> tuple[list[str], list[str]]:
    """Arguments of ``python`` that run the batch (``-m bofr_core batch ...``), and the settings dropped."""
    flags, dropped = settings_flags(settings)
    argv = ["-m", "bofr_core", "batch", str(Path(cad).resolve()), *(str(Path(p).resolve()) for p in scans),
            "-o", str(Path(outdir).resolve()), *flags]
    if workers:
        argv += ["--workers", str(int(workers))]
    if scheduler:
        argv += ["--scheduler", scheduler]
    if report:
        argv.append("--report")
    return argv, dropped


def exit_text(code: int, outdir: str | Path, stderr_tail: Sequence[str], cancelled: bool = False) -> tuple[str, bool]:
    """The end of a batch in words, and whether every part was inspected (exit 0)."""
    from bofr_core.cli import EXIT_CANCELLED, EXIT_INPUT, EXIT_NOT_INSPECTED, EXIT_OK

    last = next((ln for ln in reversed(stderr_tail) if ln.startswith("bofr:")), stderr_tail[-1] if stderr_tail
                else "")
    if cancelled or code in (EXIT_CANCELLED, 128 + signal.SIGTERM):
        return (f"Batch cancelled: the parts finished so far are in {outdir}; running the same batch again "
                "skips them"), False
    if code in (EXIT_OK, EXIT_NOT_INSPECTED):
        try:
            from bofr_core.batch import load_batch

            b = load_batch(outdir)
        except Exception:  # noqa: BLE001 (a batch that ended without its batch.json: say what the code says)
            return f"Batch finished with exit code {code}, but {outdir} holds no batch.json", False
        n = b.counts()
        if code == EXIT_OK:
            return f"Batch finished: every part inspected, {n['passed']} passed, {n['failed']} failed", True
        k = n["not_inspected"]
        return (f"Batch finished: {k} part{'s' if k != 1 else ''} could not be inspected ({b.tally()})"), False
    if code == EXIT_INPUT:
        return f"Batch not run: {last.removeprefix('bofr: error: ')}", False
    return f"Batch failed (exit code {code}): {last or 'no message'}", False


class BatchProcess(QObject):
    """One ``bofr batch`` run in a child process (a session leader of its own).

    Signals
    -------
    progressed(int, int, str)
        Parts done, parts in the batch, the progress line.
    ended(int, bool)
        Exit code (-1: crashed or killed) and whether the user cancelled.
    """

    progressed = Signal(int, int, str)
    ended = Signal(int, bool)

    def __init__(self, parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self.proc: Optional[QProcess] = None
        self.cancelled = False
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._buf = {"out": "", "err": ""}
        self._tree: list[Any] = []  # psutil.Process of every descendant seen (create time guards pid reuse)
        self._pid: Optional[int] = None
        self._watch = QTimer(self)
        self._watch.setInterval(500)
        self._watch.timeout.connect(self._note_tree)
        self._kill_timer = QTimer(self)
        self._kill_timer.setSingleShot(True)
        self._kill_timer.timeout.connect(self.kill)

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.state() != QProcess.ProcessState.NotRunning

    @property
    def pid(self) -> Optional[int]:
        return self._pid

    def start(self, argv: Sequence[str]) -> None:
        """Run ``python argv...`` (the interpreter of this GUI)."""
        if self.running:
            raise RuntimeError("a batch is already running")
        p = QProcess(self)
        env = QProcessEnvironment.systemEnvironment()
        env.insert("PYTHONUNBUFFERED", "1")
        p.setProcessEnvironment(env)
        # its own session and process group: Dask's worker processes join it, so they can all be found
        p.setUnixProcessParameters(QProcess.UnixProcessFlag.CreateNewSession)
        p.readyReadStandardOutput.connect(lambda: self._read("out"))
        p.readyReadStandardError.connect(lambda: self._read("err"))
        p.finished.connect(self._finished)
        self.proc, self.cancelled, self.stdout, self.stderr = p, False, [], []
        self._buf, self._tree = {"out": "", "err": ""}, []
        p.start(sys.executable, list(argv))
        p.waitForStarted(10_000)
        self._pid = int(p.processId()) or None
        self._watch.start()

    def cancel(self) -> None:
        """SIGINT (the CLI stops and closes its cluster); everything is killed after :data:`GRACE_MS`."""
        if not self.running or self._pid is None:
            return
        self.cancelled = True
        self._note_tree()
        try:
            os.kill(self._pid, signal.SIGINT)
        except ProcessLookupError:
            pass
        self._kill_timer.start(GRACE_MS)

    def kill(self) -> None:
        """SIGKILL the child, its process group and every descendant seen; wait for the child."""
        self._note_tree()
        if self._pid is not None:
            try:
                os.killpg(self._pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        for q in self._tree:
            try:
                if q.is_running():
                    q.kill()
            except Exception:  # noqa: BLE001 (gone meanwhile)
                pass
        if self.proc is not None and self.running:
            self.proc.waitForFinished(5000)

    def _note_tree(self) -> None:
        if self._pid is None or not self.running:
            return
        try:
            import psutil

            known = {q.pid for q in self._tree}
            self._tree += [q for q in psutil.Process(self._pid).children(recursive=True) if q.pid not in known]
        except Exception:  # noqa: BLE001 (psutil missing, or the child just ended: the group remains)
            pass

    def _read(self, which: str) -> None:
        p = self.proc
        if p is None:
            return
        data = p.readAllStandardOutput() if which == "out" else p.readAllStandardError()
        text = self._buf[which] + bytes(data).decode("utf-8", "replace").replace("\r", "\n")
        *lines, self._buf[which] = text.split("\n")
        sink = self.stdout if which == "out" else self.stderr
        for ln in lines:
            if not ln.strip():
                continue
            sink.append(ln)
            del sink[:-200]
            if which == "err":
                self._progress_line(ln)

    def _progress_line(self, ln: str) -> None:
        m = _DONE.search(ln)
        if m:
            self.progressed.emit(int(m[1]), int(m[2]), ln.split("batch: ", 1)[1])
            return
        m = _START.search(ln)
        if m:
            self.progressed.emit(int(m[2]), int(m[1]) + int(m[2]), ln.split("batch: ", 1)[1])
            return
        m = _ALL.search(ln)
        if m:
            self.progressed.emit(int(m[1]), int(m[1]), ln.split("batch: ", 1)[1])

    def _finished(self, code: int, status: QProcess.ExitStatus) -> None:
        for which in ("out", "err"):
            self._read(which)
            if self._buf[which].strip():
                (self.stdout if which == "out" else self.stderr).append(self._buf[which])
                self._buf[which] = ""
        self._watch.stop()
        self._kill_timer.stop()
        self.kill()  # a Dask worker the child left behind (its group, its tree) does not outlive it
        crashed = status != QProcess.ExitStatus.NormalExit
        self.ended.emit(-1 if crashed else int(code), self.cancelled)


class RunBatchDialog(QDialog):
    """Run ``bofr batch`` with the window's settings.

    Parameters
    ----------
    settings : callable
        Returns the window's current :class:`~bofr_core.pipeline.InspectionSettings`.
    cad : str, optional
        The CAD to propose (the window's).

    Signals
    -------
    batchEnded(str, int, str, bool)
        Output folder, exit code, the exit status in words, every part inspected.
    """

    batchEnded = Signal(str, int, str, bool)

    def __init__(self, settings: Callable[[], pipeline.InspectionSettings], cad: Optional[str] = None,
                 parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.setWindowTitle("Run batch")
        self.setObjectName("run_batch_dialog")
        self._settings = settings
        self._closing = False  # the window is closing: a batch killed now reports nothing
        self.process = BatchProcess(self)
        self.process.progressed.connect(self._progressed)
        self.process.ended.connect(self._ended)
        self.cad = QLineEdit(cad or "")
        self.cad.setToolTip("The nominal CAD of the part number: a mesh, or STEP/IGES")
        self.cad_browse = _button("...", "Choose the CAD file", self._ask_cad)
        self.scans = QListWidget()
        self.scans.setToolTip("Scan files (serial = file name), folders of scans, or CSV lists (serial,scan)")
        self.add_files = _button("Add scans...", "Add scan files (each one part; its serial is the file name)",
                                 self._ask_files)
        self.add_folder = _button("Add folder...", "Add a folder: every scan mesh in it, by name", self._ask_folder)
        self.add_csv = _button("Add CSV list...", "Add a CSV with the columns serial,scan (paths relative to "
                               "the CSV)", self._ask_csv)
        self.remove = _button("Remove", "Remove the selected entries", self._remove_selected)
        self.output = QLineEdit()
        self.output.setToolTip("The batch folder: one subfolder per part, summary.csv, trend.pdf/html")
        self.out_browse = _button("...", "Choose the batch folder", self._ask_output)
        self.workers = QSpinBox()
        self.workers.setRange(0, 256)
        self.workers.setSpecialValueText("auto (the cores, at most one per part)")
        self.workers.setToolTip("Dask worker processes of the local cluster, one thread each")
        self.scheduler = QLineEdit()
        self.scheduler.setPlaceholderText("tcp://host:port (empty: a local cluster on this machine)")
        self.scheduler.setToolTip("A running Dask scheduler; its workers must see the same paths")
        self.report = QCheckBox("Also write each part's report (PDF, HTML)")
        self.report.setToolTip("bofr batch --report: slower; the trend report is always written")
        self.command = QPlainTextEdit()
        self.command.setReadOnly(True)
        self.command.setMaximumHeight(90)
        self.command.setToolTip("The command that runs (the same from a terminal or a script)")
        self.notes = QLabel("")
        self.notes.setWordWrap(True)
        self.progress = QProgressBar()
        self.progress.setRange(0, 1)
        self.progress.setValue(0)
        self.progress.setFormat("%v of %m parts")
        self.status = QLabel("")
        self.status.setWordWrap(True)
        self.run_button = _button("Run", "Start the batch with these files and the window's settings", self.start)
        self.cancel_button = QPushButton("Cancel batch")
        self.cancel_button.setToolTip("Stop the batch and its workers; the parts already done are kept")
        self.cancel_button.setEnabled(False)
        self.cancel_button.clicked.connect(self.cancel)
        self.close_button = _button("Close", "Close this dialog (a running batch goes on; Cancel stops it)", self.hide)
        for w in (self.cad, self.output, self.scheduler):
            w.textChanged.connect(self.refresh)
        self.workers.valueChanged.connect(self.refresh)
        self.report.toggled.connect(self.refresh)
        self.scans.model().rowsInserted.connect(self.refresh)
        self.scans.model().rowsRemoved.connect(self.refresh)

        form = QFormLayout()
        form.addRow("CAD", _row(self.cad, self.cad_browse))
        buttons = QVBoxLayout()
        for b in (self.add_files, self.add_folder, self.add_csv, self.remove):
            buttons.addWidget(b)
        buttons.addStretch(1)
        scans = QHBoxLayout()
        scans.addWidget(self.scans, 1)
        scans.addLayout(buttons)
        form.addRow("Scans", scans)
        form.addRow("Output folder", _row(self.output, self.out_browse))
        form.addRow("Workers", self.workers)
        form.addRow("Scheduler", self.scheduler)
        form.addRow("", self.report)
        form.addRow("Command", self.command)
        lay = QVBoxLayout(self)
        lay.addLayout(form)
        lay.addWidget(self.notes)
        lay.addWidget(self.progress)
        lay.addWidget(self.status)
        bottom = QHBoxLayout()
        bottom.addStretch(1)
        for b in (self.run_button, self.cancel_button, self.close_button):
            bottom.addWidget(b)
        lay.addLayout(bottom)
        self.resize(720, 560)

    # ------------------------------------------------------------------ inputs
    def add_scans(self, paths: Sequence[str | Path]) -> None:
        """Add scan files, folders or CSV lists."""
        for p in paths:
            self.scans.addItem(str(p))

    def _remove_selected(self) -> None:
        for item in self.scans.selectedItems():
            self.scans.takeItem(self.scans.row(item))

    def scan_items(self) -> list[str]:
        return [self.scans.item(i).text() for i in range(self.scans.count())]

    def argv(self) -> tuple[list[str], list[str]]:
        """The child's arguments and the settings not carried (see :func:`batch_argv`)."""
        return batch_argv(self.cad.text().strip() or ".", self.scan_items(), self.output.text().strip() or ".",
                          self._settings(), self.workers.value() or None, self.scheduler.text().strip() or None,
                          self.report.isChecked())

    def refresh(self, *_: Any) -> None:
        """Show the command and what it cannot carry."""
        argv, dropped = self.argv()
        self.command.setPlainText(" ".join(_quote(a) for a in ["python", *argv]))
        self.notes.setText("" if not dropped else "Not passed to the batch (no bofr batch flag; the default is "
                           "used): " + "; ".join(dropped))
        ready = bool(self.cad.text().strip() and self.scan_items() and self.output.text().strip())
        self.run_button.setEnabled(ready and not self.process.running)

    def showEvent(self, ev) -> None:  # noqa: N802 (Qt)
        self.refresh()  # the window's settings may have changed since
        super().showEvent(ev)

    def _ask_cad(self) -> None:
        p, _ = QFileDialog.getOpenFileName(self, "The CAD of the batch", self.cad.text(), FILTERS["cad"])
        if p:
            self.cad.setText(p)

    def _ask_files(self) -> None:
        ps, _ = QFileDialog.getOpenFileNames(self, "Scans of the batch", "", FILTERS["scan"])
        self.add_scans(ps)

    def _ask_folder(self) -> None:
        d = QFileDialog.getExistingDirectory(self, "A folder of scans")
        if d:
            self.add_scans([d])

    def _ask_csv(self) -> None:
        p, _ = QFileDialog.getOpenFileName(self, "A list of scans (serial,scan)", "", "CSV (*.csv)")
        if p:
            self.add_scans([p])

    def _ask_output(self) -> None:
        d = QFileDialog.getExistingDirectory(self, "The batch folder", self.output.text())
        if d:
            self.output.setText(d)

    # ------------------------------------------------------------------ running
    def start(self) -> bool:
        """Start the batch; False if it cannot start (the reason in the status line)."""
        if self.process.running:
            return False
        try:
            s = pipeline.InspectionSettings.from_dict(self._settings().to_dict(), "the settings")
            s.validate()
        except Exception as exc:  # noqa: BLE001 (an InputError, shown as the window would)
            self._say(f"Settings: {exc}", False)
            return False
        argv, _ = self.argv()
        self.progress.setRange(0, max(1, len(self.scan_items())))
        self.progress.setValue(0)
        self._say("starting the batch ...", True)
        self.process.start(argv)
        self._set_running(True)
        return True

    def cancel(self) -> None:
        if self.process.running:
            self._say("cancelling: the batch closes its workers ...", True)
            self.process.cancel()

    def _set_running(self, on: bool) -> None:
        for w in (self.cad, self.cad_browse, self.scans, self.add_files, self.add_folder, self.add_csv,
                  self.remove, self.output, self.out_browse, self.workers, self.scheduler, self.report):
            w.setEnabled(not on)
        self.cancel_button.setEnabled(on)
        self.refresh()

    def _progressed(self, done: int, total: int, message: str) -> None:
        self.progress.setRange(0, max(1, total))
        self.progress.setValue(done)
        self._say(message, True)

    def _ended(self, code: int, cancelled: bool) -> None:
        if self._closing:
            return
        out = str(Path(self.output.text().strip()).resolve())
        text, ok = exit_text(code, out, self.process.stderr, cancelled)
        self._set_running(False)
        self._say(text, ok)
        self.batchEnded.emit(out, code, text, ok)

    def _say(self, text: str, ok: bool) -> None:
        self.status.setText(text)
        self.status.setStyleSheet("" if ok else "color: #b41e1e")

    def shutdown(self) -> None:
        """Kill a running batch and every process it started (the window is closing)."""
        self._closing = True
        if self.process.running or self.process.pid is not None:
            self.process.kill()


def _button(text: str, tip: str, slot: Callable[[], Any]) -> QPushButton:
    b = QPushButton(text)
    b.setToolTip(tip)
    b.clicked.connect(slot)
    return b


def _row(*widgets: QWidget) -> QHBoxLayout:
    lay = QHBoxLayout()
    lay.setContentsMargins(0, 0, 0, 0)
    for i, w in enumerate(widgets):
        lay.addWidget(w, 1 if i == 0 else 0)
    return lay


def _quote(a: str) -> str:
    import shlex

    return shlex.quote(a)


class _CloseGuard(QObject):
    """Kills a running batch when the main window closes."""

    def __init__(self, dialog: RunBatchDialog, parent: QObject) -> None:
        super().__init__(parent)
        self.dialog = dialog

    def eventFilter(self, obj, ev) -> bool:  # noqa: N802 (Qt)
        if ev.type() == QEvent.Type.Close:
            self.dialog.shutdown()
        return False


def window_settings(window: Any) -> pipeline.InspectionSettings:
    """The settings a run from ``window`` would use (its panel, the units of its inputs)."""
    s = window.settings_panel.settings()
    s.cad_units, s.scan_units = window.controller.units["cad"], window.controller.units["scan"]
    return s


def install_batch_run(window: Any) -> RunBatchDialog:
    """Add *File > Run batch...* and the Batch panel's *Run batch...* to the main window.

    When a batch ends its folder is shown in the Batch panel (if it wrote
    one) with the exit status; the status bar says it too.
    """
    cad = window.controller.paths.get("cad")
    dialog = RunBatchDialog(lambda: window_settings(window), str(cad) if cad else None, window)
    window.batch_run = dialog

    def show() -> None:
        if not dialog.process.running and not dialog.cad.text().strip() and window.controller.paths.get("cad"):
            dialog.cad.setText(str(window.controller.paths["cad"]))
        dialog.show()
        dialog.raise_()
        dialog.activateWindow()

    def ended(out: str, code: int, text: str, ok: bool) -> None:
        if (Path(out) / "batch.json").is_file() and not dialog.process.cancelled:
            window.open_batch(out)
        window.batch.show_run_status(text, ok)
        window.docks["batch"].show()
        window.docks["batch"].raise_()
        window.statusBar().showMessage(text)

    act = window._action("Run &batch...", show, None, "Inspect many scans of one part with the shown settings "
                         "(bofr batch, in a separate process); the parts are listed in the Batch panel")
    window.actions["run_batch"] = act
    for menu in window.menuBar().findChildren(QMenu):
        acts = menu.actions()
        if window.actions["open_batch"] in acts:
            i = acts.index(window.actions["open_batch"])
            if i + 1 < len(acts):
                menu.insertAction(acts[i + 1], act)
            else:
                menu.addAction(act)
            break
    window.batch.runRequested.connect(show)
    dialog.batchEnded.connect(ended)
    window.installEventFilter(_CloseGuard(dialog, window))
    return dialog
