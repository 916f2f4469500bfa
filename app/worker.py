"""Worker threads
==============

Runs one blocking core call in a :class:`QThread` and adapts the core's
plain-Python progress callback and :class:`~bofr_core.progress.CancelToken`
to Qt signals. :class:`Worker` calls it on the thread itself (short calls:
``load_mesh``, ``show_member``, writing files); :class:`ProcessWorker` runs it
in a spawned child process and the thread only relays the child's messages
(the inspection: see :mod:`app._child` for why).

The core calls ``progress`` on the worker thread; the worker re-emits each
event as a signal, which Qt queues to the receiver's (GUI) thread. Frequent
events (CPD iterations) are throttled here, so a fast loop in the core can
never flood the GUI's event queue; ``search`` events (one per finished
evaluation) and final events always pass.

Every started thread is kept in a module-level registry until it has
finished, so the session can wait for them on exit and the tests can fail a
test that leaks a running thread (:func:`running_threads`).
"""
from __future__ import annotations

import multiprocessing
import queue as queue_mod
import time
from typing import Any, Callable, Optional

from PySide6.QtCore import QObject, Qt, QThread, Signal, Slot

from bofr_core.errors import Cancelled
from bofr_core.progress import CancelToken
from bofr_core.search import ProcessCancelToken

from ._child import Throttle, run_in_child

#: Threads started by :func:`start` and not seen finished yet, with their
#: workers: holding the Python references here means that neither object can
#: be deleted (by the garbage collector, from the GUI thread) while its thread
#: still runs code of the worker.
_LIVE: dict[QThread, "Worker"] = {}

#: How long a cancelled child may take to send its partial result before it is killed, s.
KILL_AFTER_S = 5.0


class Worker(QObject):
    """Run ``fn(*args, **kwargs)`` once on a worker thread.

    Parameters
    ----------
    fn : callable
        The blocking call. When ``with_progress`` is true it also receives
        ``progress=`` (a callback) and ``cancel=`` (this worker's token).
    with_progress : bool
        Pass ``progress`` and ``cancel`` keyword arguments to ``fn``.

    Signals
    -------
    progressed(Progress)
        A (throttled) progress event of the core.
    succeeded(object)
        ``fn`` returned this value.
    failed(object)
        ``fn`` raised this exception (including
        :class:`~bofr_core.errors.Cancelled`).
    done()
        Emitted last, after ``succeeded`` or ``failed``.
    """

    progressed = Signal(object)
    succeeded = Signal(object)
    failed = Signal(object)
    done = Signal()

    def __init__(self, fn: Callable[..., Any], *args: Any, with_progress: bool = False, **kwargs: Any) -> None:
        super().__init__()
        self.fn = fn
        self.args = args
        self.kwargs = kwargs
        self.with_progress = with_progress
        self.cancel_token = CancelToken()
        self._progress = Throttle(self.progressed.emit)  # called on the worker thread
        self.qthread: Optional[QThread] = None  # (not "thread": that would hide QObject.thread())

    def cancel(self) -> None:
        """Ask the core call to stop at its next check (thread-safe)."""
        self.cancel_token.cancel()

    @Slot()
    def run(self) -> None:
        """Call ``fn`` and report the outcome (runs on the worker thread).

        Subclasses override :meth:`_call`, never this slot: PySide6 runs an
        overriding Python method as a plain callable on the GUI thread.
        """
        try:
            ok, value = self._call()
        except Exception as exc:  # reported to the GUI thread, which decides how to show it
            ok, value = False, exc
        (self.succeeded if ok else self.failed).emit(value)
        try:
            self._cleanup()
        finally:
            self.done.emit()

    def _cleanup(self) -> None:
        """After the outcome was reported, before ``done`` (e.g. reap a child process)."""

    def _call(self) -> tuple[bool, Any]:
        """``(True, result)`` or ``(False, exception)``."""
        if self.with_progress:
            return True, self.fn(*self.args, progress=self._progress, cancel=self.cancel_token, **self.kwargs)
        return True, self.fn(*self.args, **self.kwargs)


class ProcessWorker(Worker):
    """Run ``fn(*args, **kwargs)`` in a spawned child process.

    Same signals and cancellation as :class:`Worker`; ``fn``, its arguments
    and its result must be picklable (:func:`app._child.picklable` strips the
    inspection's closures). The worker thread waits on the child's queue, so
    the GUI thread never competes with the computation for the GIL.
    """

    def __init__(self, fn: Callable[..., Any], *args: Any, with_progress: bool = False, **kwargs: Any) -> None:
        super().__init__(fn, *args, with_progress=with_progress, **kwargs)
        self._ctx = multiprocessing.get_context("spawn")  # never fork a process that runs Qt
        self._child_cancel = ProcessCancelToken(self._ctx)
        self._proc: Any = None
        self._queue: Any = None
        self.pid: Optional[int] = None

    def cancel(self) -> None:
        super().cancel()
        self._child_cancel.cancel()

    def _call(self) -> tuple[bool, Any]:
        """Start the child and relay its messages (runs on the worker thread)."""
        q = self._ctx.Queue()
        # not a daemon: the core's search may start its own worker processes
        proc = self._ctx.Process(target=run_in_child, name="bofr-inspection", daemon=False,
                                 args=(self.fn, self.args, self.kwargs, q, self._child_cancel, self.with_progress))
        self._proc, self._queue = proc, q
        outcome: Optional[tuple[str, Any]] = None
        try:
            proc.start()
            self.pid = proc.pid
            cancelled_at: Optional[float] = None
            while outcome is None:
                try:
                    kind, payload = q.get(timeout=0.05)
                except queue_mod.Empty:
                    if self.cancel_token.cancelled and cancelled_at is None:
                        cancelled_at = time.perf_counter()
                    if cancelled_at is not None and time.perf_counter() - cancelled_at > KILL_AFTER_S:
                        proc.terminate()
                        outcome = ("error", Cancelled("cancelled by the user (the computation was stopped)"))
                    elif not proc.is_alive() and q.empty():
                        outcome = ("error", RuntimeError(
                            f"the inspection process ended unexpectedly (exit code {proc.exitcode})"))
                    continue
                if kind == "progress":
                    self.progressed.emit(payload)
                else:
                    outcome = (kind, payload)
        except Exception as exc:  # e.g. the child could not be started
            outcome = ("error", exc)
        kind, payload = outcome
        return kind == "result", payload

    def _cleanup(self) -> None:
        # The result is already reported: the child's exit (interpreter
        # teardown, a few hundred ms) no longer delays the GUI.
        proc, q = self._proc, self._queue
        if proc is not None and proc.pid is not None:  # started
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=2.0)
        if q is not None:
            q.close()


class Relay(QObject):
    """Lives on the GUI thread so that worker signals are queued to it and
    the Python callbacks run on the GUI thread."""

    def __init__(self, on_success: Callable, on_failure: Callable, on_progress: Optional[Callable],
                 on_done: Callable) -> None:
        super().__init__()
        self._s, self._f, self._p, self._d = on_success, on_failure, on_progress, on_done
        #: False once the owner shuts down: late outcomes are dropped.
        self.enabled = True

    @Slot(object)
    def succeeded(self, value: Any) -> None:
        if self.enabled:
            self._s(value)

    @Slot(object)
    def failed(self, exc: Any) -> None:
        if self.enabled:
            self._f(exc)

    @Slot(object)
    def progressed(self, ev: Any) -> None:
        if self.enabled and self._p is not None:
            self._p(ev)

    @Slot()
    def done(self) -> None:
        self._d(self)


def start(worker: Worker, parent: Optional[QObject] = None) -> QThread:
    """Move ``worker`` to a new QThread and start it.

    The thread quits when the worker is done and both are deleted later; the
    thread stays in the registry until :func:`running_threads` sees it finished.
    """
    thread = QThread(parent)
    worker.qthread = thread
    worker.moveToThread(thread)
    running_threads()  # forget the finished ones
    thread.started.connect(worker.run)
    # direct: quit() is thread-safe, and a GUI thread blocked in wait() could not run a queued one
    worker.done.connect(thread.quit, Qt.ConnectionType.DirectConnection)
    # No deleteLater: a C++ object deleted on the worker thread while its
    # Python wrapper is collected on the GUI thread crashed (a race seen in
    # tests). The registry keeps both wrappers alive until the thread has
    # really finished; then running_threads() drops them on the GUI thread and
    # Python deletes them there.
    _LIVE[thread] = worker
    thread.start()
    return thread


def running_threads() -> list[QThread]:
    """Worker threads started and not finished yet."""
    alive = []
    for t in list(_LIVE):
        try:
            if t.isFinished():
                _LIVE.pop(t, None)
            else:
                alive.append(t)
        except RuntimeError:  # the C++ object is already gone (deleteLater)
            _LIVE.pop(t, None)
    return alive


def wait_all(timeout_ms: int = 5000) -> bool:
    """Wait for every running worker thread; True if all finished in time."""
    deadline = time.perf_counter() + timeout_ms / 1000.0
    for t in running_threads():
        left = max(0, int((deadline - time.perf_counter()) * 1000))
        if not t.wait(left):
            return False
    return True
