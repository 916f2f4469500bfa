"""Session controller
==================

The state of one inspection session (the two inputs, the last inspection, the
shown member) and the only place that starts and cancels work. Every core
call runs on a :mod:`app.worker` thread; results come back as signals that
the widgets subscribe to. The controller never touches a widget.

Inspections are frozen (:class:`~bofr_core.pipeline.Inspection`): showing
another member makes a new one on a worker thread
(:func:`~bofr_core.pipeline.show_member`), which the controller adopts on the
GUI thread and hands to the views (``memberChanged``).
"""
from __future__ import annotations

import importlib.util
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

from PySide6.QtCore import QObject, QSettings, Signal

from bofr_core import pipeline, session
from bofr_core.data import demo_case
from bofr_core.errors import Cancelled, InputError
from bofr_core.units import UnitsMismatch
from bofr_core.mesh import Mesh
from bofr_core.progress import Progress
from bofr_core.scan_part import load_scan

from . import worker as workers
from .alignment_panel import check_alignment
from .banner import status_note
from .results import EXPORTERS, error_text, member_summary, preload_core

ROLES = ("cad", "scan")
MAX_RECENT = 8


@dataclass
class RunState:
    """Bookkeeping of the running search (GUI thread only)."""

    total: int
    method: str
    t0: float = field(default_factory=time.perf_counter)
    t_search0: Optional[float] = None
    evaluations: list[dict] = field(default_factory=list)
    pareto: list[int] = field(default_factory=list)
    cancel_requested_at: Optional[float] = None
    cancel_latency: Optional[float] = None
    best: Optional[int] = None


class SessionController(QObject):
    """Inputs, runs, member selection, sessions and exports.

    Parameters
    ----------
    store : QSettings, optional
        Where recent files are remembered (tests pass a temporary one).
    """

    inputChanged = Signal(str, object, object)  # role, Mesh, InputInfo
    inputCleared = Signal()  # a new input made the shown inspection obsolete
    busyChanged = Signal(bool)
    runStarted = Signal(int, str)  # budget, method
    runProgress = Signal(object)  # dict: stage, message, done, total, elapsed, eta
    evaluationAdded = Signal(object, object, object)  # evaluation dict, pareto indices, best index or None
    runEnded = Signal(str)  # "finished", "cancelled", "failed"
    inspectionReady = Signal(object)  # Inspection: a new one (run or reopened session)
    memberChanged = Signal(object)  # Inspection showing a new member
    recentChanged = Signal()
    saved = Signal(object)  # dict name -> path
    error = Signal(str, str)  # title, message
    status = Signal(str)
    unitsOffered = Signal(str, object, object)  # the refusal, the CAD's and the scan's likely unit (or None)
    unitsChanged = Signal(str, str)  # role, the unit its file is read in

    def __init__(self, store: Optional[QSettings] = None, parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self.store = store if store is not None else QSettings()
        self.paths: dict[str, Optional[Path]] = {r: None for r in ROLES}
        self.meshes: dict[str, Optional[Mesh]] = {r: None for r in ROLES}
        self.infos: dict[str, Any] = {r: None for r in ROLES}
        self.inspection: Optional[pipeline.Inspection] = None
        self.run_state: Optional[RunState] = None
        self._run_worker: Optional[workers.Worker] = None
        self._tasks: dict[workers.Relay, workers.Worker] = {}
        self._member_busy = False
        self._pending_member: Optional[int] = None
        self._tmp: Optional[tempfile.TemporaryDirectory] = None
        self.units: dict[str, str] = {r: "mm" for r in ROLES}  # the unit each input file is in (converted to mm)
        self._last_settings: Optional[pipeline.InspectionSettings] = None
        self._units_offer: Optional[tuple] = None
        preload_core()

    # ------------------------------------------------------------------ state
    @property
    def busy(self) -> bool:
        """A worker is running."""
        return bool(self._tasks)

    @property
    def recommended(self) -> Optional[int]:
        """The search's recommended member of the shown inspection (the core decides)."""
        return None if self.inspection is None else self.inspection.recommended

    @property
    def running(self) -> bool:
        """A search is running."""
        return self._run_worker is not None

    def can_run(self) -> bool:
        """Both inputs are loaded and nothing else runs."""
        return all(self.meshes[r] is not None for r in ROLES) and not self.busy

    @staticmethod
    def report_available() -> bool:
        """The report renderer (``bofr_report``, the report extra) is installed."""
        return importlib.util.find_spec("bofr_report") is not None

    @staticmethod
    def session_reopen_available() -> bool:
        """The core can reopen a saved session (``session.load_inspection``)."""
        return hasattr(session, "load_inspection")

    # ------------------------------------------------------------------ tasks
    def _start(self, fn: Callable, *args: Any, on_success: Callable, on_failure: Optional[Callable] = None,
               on_progress: Optional[Callable] = None, with_progress: bool = False, in_process: bool = False,
               **kwargs: Any) -> workers.Worker:
        was_busy = self.busy
        cls = workers.ProcessWorker if in_process else workers.Worker
        w = cls(fn, *args, with_progress=with_progress, **kwargs)
        relay = workers.Relay(on_success, on_failure or self._report_failure, on_progress, self._task_done)
        w.succeeded.connect(relay.succeeded)
        w.failed.connect(relay.failed)
        w.progressed.connect(relay.progressed)
        w.done.connect(relay.done)
        self._tasks[relay] = w
        workers.start(w)
        if not was_busy:
            self.busyChanged.emit(True)
        return w

    def _task_done(self, relay: workers.Relay) -> None:
        self._tasks.pop(relay, None)
        relay.deleteLater()
        if not self.busy:
            self.busyChanged.emit(False)
            offer, self._units_offer = self._units_offer, None
            if offer is not None:  # now that nothing runs, the answer may start the run again
                self.unitsOffered.emit(*offer)

    def _report_failure(self, exc: BaseException) -> None:
        self.error.emit("BOFR Inspect", error_text(exc))

    def shutdown(self, timeout_ms: int = 15_000) -> bool:
        """Cancel whatever runs, drop its late results and wait for the worker
        threads (on close; a child process is killed after
        :data:`app.worker.KILL_AFTER_S`)."""
        for relay, w in list(self._tasks.items()):
            relay.enabled = False
            try:
                w.cancel()
            except RuntimeError:  # already deleted
                pass
        return workers.wait_all(timeout_ms)

    # ------------------------------------------------------------------ inputs
    def open_input(self, role: str, path: str | Path) -> None:
        """Read and validate the CAD (``role="cad"``) or the SCAN in a worker."""
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}")
        if self.running:
            self.error.emit("BOFR Inspect", "the inputs cannot change while an inspection runs: cancel it first")
            return
        p = Path(path)
        self.status.emit(f"reading {p.name} ...")

        def ok(result: tuple) -> None:
            mesh, info = result
            self.paths[role], self.meshes[role], self.infos[role] = p, mesh, info
            self._set_unit(role, "mm")  # a new file: millimetres until a run says otherwise
            self.add_recent(p)
            if self.inspection is not None:  # it was computed from the previous input
                self.inspection = None
                self.inputCleared.emit()
            self.inputChanged.emit(role, mesh, info)
            self.status.emit(f"{role.upper()} {p.name}: {mesh.n_vertices} vertices, {mesh.n_faces} triangles")

        def bad(exc: BaseException) -> None:
            self.status.emit(f"could not open {p.name}")
            self.error.emit(f"Cannot open the {role.upper()}", error_text(exc))

        # the scan may be a point cloud (meshed with every point a vertex); the CAD a STEP/IGES B-rep
        self._start(load_scan if role == "scan" else pipeline.load_mesh, p, on_success=ok, on_failure=bad)

    def open_demo(self) -> None:
        """Open the bundled demo case (or a synthetic case A1 if it is missing)."""
        try:
            demo = demo_case()
        except InputError:  # a partial install: fall back to generating the same case
            demo = None
        if demo is not None:
            self.open_input("cad", demo / "cad.ply")
            self.open_input("scan", demo / "scan.ply")
            return
        self.status.emit("the demo files are missing: generating synthetic case A1 ...")

        def make() -> dict:
            from bofr_core.synthetic import make_case, write_case

            self._tmp = self._tmp or tempfile.TemporaryDirectory(prefix="bofr-demo-")
            return write_case(make_case("A1"), self._tmp.name)

        def ok(paths: dict) -> None:
            self.open_input("cad", paths["cad"])
            self.open_input("scan", paths["scan"])

        self._start(make, on_success=ok)

    # ------------------------------------------------------------------ recent files
    def recent_files(self) -> list[str]:
        """Most recent first, existing files and folders only."""
        v = self.store.value("recent/files", [])
        items = [v] if isinstance(v, str) else list(v or [])
        return [x for x in items if Path(x).exists()][:MAX_RECENT]

    def add_recent(self, path: str | Path) -> None:
        p = str(Path(path).resolve())
        items = [p] + [x for x in self.recent_files() if x != p]
        self.store.setValue("recent/files", items[:MAX_RECENT])
        self.recentChanged.emit()

    # ------------------------------------------------------------------ run
    def start_run(self, settings: pipeline.InspectionSettings) -> bool:
        """Start an inspection in a worker; False (with an error) if impossible."""
        if self.busy:
            self.error.emit("BOFR Inspect", "wait for the current computation to finish (or cancel it)")
            return False
        if not all(self.paths[r] for r in ROLES):
            self.error.emit("BOFR Inspect", "open a CAD and a SCAN first")
            return False
        try:
            s = pipeline.InspectionSettings.from_dict(settings.to_dict(), "the settings")
            s.cad_units, s.scan_units = self.units["cad"], self.units["scan"]
            if s.align:  # the GUI's words for an unfinished datum choice (one hole picked, no file)
                check_alignment(s.alignment, self.meshes["cad"])
            s.validate()
            pipeline.make_registrar(s)  # bounds are checked here
        except (InputError, ImportError) as exc:
            self.error.emit("Settings", error_text(exc))
            return False
        self._last_settings = settings
        self.run_state = RunState(total=int(s.evals), method=s.method)
        self._run_worker = self._start(
            pipeline.run_inspection, self.paths["cad"], self.paths["scan"], s, with_progress=True, in_process=True,
            on_success=self._run_succeeded, on_failure=self._run_failed, on_progress=self._run_progress)
        self.runStarted.emit(int(s.evals), s.method)
        self.status.emit(f"inspection started: {s.method}, {s.evals} evaluations")
        return True

    def cancel_run(self) -> None:
        """Ask the running search to stop; what was computed is kept."""
        if self._run_worker is None or self.run_state is None:
            return
        self.run_state.cancel_requested_at = time.perf_counter()
        self._run_worker.cancel()
        self.status.emit("cancelling: the search stops after the current iteration ...")

    def _run_progress(self, ev: Progress) -> None:
        st = self.run_state
        if st is None:
            return
        now = time.perf_counter()
        if ev.stage in ("read", "align", "simplify"):
            st.t_search0 = now  # the search starts after the last of these
        rec = ev.data.get("evaluation") if ev.stage == "search" else None
        if rec is not None:
            st.evaluations.append(rec)
            st.pareto = [int(i) for i in ev.data.get("pareto", st.pareto)]
            st.best = ev.data.get("best")
            self.evaluationAdded.emit(rec, list(st.pareto), st.best)
        elapsed = now - st.t0
        done, total = ev.done, ev.total
        eta = None
        if ev.stage == "search" and total and done:
            t_search = now - (st.t_search0 if st.t_search0 is not None else st.t0)
            eta = t_search / float(done) * max(0.0, float(total) - float(done))
        self.runProgress.emit({"stage": ev.stage, "message": ev.message, "done": done, "total": total,
                               "elapsed": elapsed, "eta": eta, "evaluations": len(st.evaluations)})

    def _run_succeeded(self, insp: pipeline.Inspection) -> None:
        self._run_worker = None
        cancelled = bool(getattr(insp.search, "cancelled", False))
        self._report_cancel_latency()
        self.inspection = insp
        self.runEnded.emit("cancelled" if cancelled else "finished")  # the run is over; now the views
        self.adopt(insp, inputs=False)
        n = len(insp.search.evaluations)
        st = self.run_state
        stopped = (f", stopped {st.cancel_latency:.1f} s after Cancel"
                   if cancelled and st is not None and st.cancel_latency is not None else "")
        self.status.emit(f"inspection {'cancelled' if cancelled else 'finished'}: {n} evaluations, "
                         f"member {insp.selected} shown ({insp.timing.get('total_s', 0.0):.1f} s{stopped})"
                         + status_note(insp))

    def _run_failed(self, exc: BaseException) -> None:
        self._run_worker = None
        self._report_cancel_latency()
        if isinstance(exc, Cancelled):
            self.runEnded.emit("cancelled")
            self.status.emit("cancelled before any evaluation finished: nothing to show")
            return
        self.runEnded.emit("failed")
        if (isinstance(exc, UnitsMismatch) and (exc.cad_unit or exc.scan_unit)
                and set(self.units.values()) == {"mm"}):
            self._units_offer = (str(exc), exc.cad_unit, exc.scan_unit)  # offered once the worker is done
            return
        self.error.emit("Inspection failed", error_text(exc))

    def convert_and_run(self, cad_unit: Optional[str], scan_unit: Optional[str]) -> bool:
        """Read the inputs in these units (converted to mm) from now on, and run the last run again."""
        for role, unit in (("cad", cad_unit), ("scan", scan_unit)):
            self._set_unit(role, unit or "mm")
        if self._last_settings is None:
            return False
        return self.start_run(self._last_settings)

    def _set_unit(self, role: str, unit: str) -> None:
        if self.units[role] != unit:
            self.units[role] = unit
            self.unitsChanged.emit(role, unit)

    def _report_cancel_latency(self) -> None:
        st = self.run_state
        if st is not None and st.cancel_requested_at is not None:
            st.cancel_latency = time.perf_counter() - st.cancel_requested_at

    # ------------------------------------------------------------------ inspection and members
    def adopt(self, insp: pipeline.Inspection, *, inputs: bool = True) -> None:
        """Make ``insp`` the session's inspection and show it (GUI thread, nothing
        running on it). ``inputs``: also show its CAD and scan as the inputs."""
        if inputs:
            scan = insp.input_scan if insp.input_scan is not None else insp.scan  # as read, clutter included
            for role, mesh, info in (("cad", insp.cad, insp.cad_info), ("scan", scan, insp.scan_info)):
                self.meshes[role], self.infos[role] = mesh, info
                self.paths[role] = Path(info.path) if info.path and Path(info.path).exists() else None
                self.inputChanged.emit(role, mesh, info)
        self.inspection = insp
        self.inspectionReady.emit(insp)
        self.memberChanged.emit(insp)

    def select_member(self, index: int) -> None:
        """Show evaluation ``index`` (recomputes its defects in a worker)."""
        insp = self.inspection
        if insp is None or self.running:
            return
        index = int(index)
        if index == insp.selected and not self._member_busy:
            return
        if index not in insp.member_vertices:
            self.status.emit(f"evaluation {index} failed: it has no registration to show")
            return
        if self._member_busy:
            self._pending_member = index  # the latest click wins
            return
        self._member_busy = True
        self.status.emit(f"showing evaluation {index} ...")

        def ok(shown: pipeline.Inspection) -> None:
            self._member_busy = False
            if self.inspection is not insp:  # replaced meanwhile (a new input): drop it
                self._pending_member = None
                return
            self.inspection = shown
            self.memberChanged.emit(shown)
            nxt, self._pending_member = self._pending_member, None
            if nxt is not None and nxt != shown.selected:
                self.select_member(nxt)
            else:
                self.status.emit(member_summary(shown))

        def bad(exc: BaseException) -> None:
            self._member_busy = False
            self._pending_member = None
            self._report_failure(exc)

        self._start(pipeline.show_member, insp, index, on_success=ok, on_failure=bad)

    def accept_recommended(self) -> None:
        """Return to the search's recommended member."""
        if self.recommended is not None:
            self.select_member(self.recommended)

    # ------------------------------------------------------------------ sessions and exports
    def _need_inspection(self) -> Optional[pipeline.Inspection]:
        if self.inspection is None:
            self.error.emit("BOFR Inspect", "run an inspection (or open a session) first")
            return None
        if self.busy:
            self.error.emit("BOFR Inspect", "wait for the current computation to finish")
            return None
        return self.inspection

    def save_session(self, folder: str | Path) -> None:
        """Write the inspection (registered.ply, result.json, members.npz) to ``folder``."""
        insp = self._need_inspection()
        if insp is None:
            return

        def ok(paths: dict) -> None:
            self.add_recent(folder)
            self.status.emit(f"session saved to {folder}")
            self.saved.emit(paths)

        self._start(session.write_outputs, insp, Path(folder), on_success=ok)

    def open_session(self, folder: str | Path) -> None:
        """Reopen a saved session without recomputing the search."""
        if not self.session_reopen_available():
            self.error.emit("Open session", "this version of the core cannot reopen sessions "
                                            "(bofr_core.session.load_inspection is missing)")
            return
        if self.busy:
            self.error.emit("BOFR Inspect", "wait for the current computation to finish")
            return
        folder = Path(folder)

        def ok(insp: pipeline.Inspection) -> None:
            self.add_recent(folder)
            self.adopt(insp)
            self.runEnded.emit("reopened")
            self.status.emit(f"session {folder} reopened: member {insp.selected} shown" + status_note(insp))

        def bad(exc: BaseException) -> None:
            self.error.emit("Cannot open the session", error_text(exc))

        self._start(session.load_inspection, folder, on_success=ok, on_failure=bad)

    def export(self, kind: str, path: str | Path) -> None:
        """Write ``kind`` (``"registered"``: PLY with per-vertex results or STL;
        ``"result"``: result.json; ``"report"``: the report, into a folder) in a worker."""
        if kind == "report" and not self.report_available():
            self.error.emit("Export report", "the report renderer (bofr_report) is not installed: pip install -e '.[report]'")
            return
        insp = self._need_inspection()
        if insp is None:
            return
        p = Path(path)

        def ok(paths: dict) -> None:
            self.status.emit("wrote " + ", ".join(str(x) for x in paths.values()))
            self.saved.emit(paths)

        self._start(EXPORTERS[kind], insp, p, on_success=ok)
