"""Ctrl-C and SIGTERM on the command line
=====================================

A ``bofr`` command stops cleanly on SIGINT and SIGTERM: the first signal
sets the run's :class:`~bofr_core.progress.CancelToken` (the search stops its
workers within one registration iteration; nothing half-done is written, the
outputs being one unit: :mod:`bofr_core.staging`), and the command exits 130
(SIGINT) or 143 (SIGTERM) with one line. A second signal stops at once: the
worker processes are killed, this process's staging folders removed, and it
exits with the same code and one line.

Why the signals are blocked and waited for by a thread instead of handled:
NOMAD installs its own SIGINT handler inside ``PyNomad.optimize`` and leaves
it installed (measured with ``sigaction``: the process's handler changes on
the first evaluation and is not restored). That handler prints, throws a C++
exception out of a signal handler on the second Ctrl-C, and made the run
segfault or hang. A signal blocked in every thread is delivered to no
handler at all; :func:`signal.sigtimedwait` in a thread of ours takes it
instead. The mask is inherited by the forked search workers, so a Ctrl-C sent
to the terminal's whole process group does not reach them either (no
traceback from a worker): the parent stops them through the shared token.
"""
from __future__ import annotations

import os
import shutil
import signal
import sys
import threading
from typing import Any, Optional

from .progress import CancelToken

SIGNALS = {signal.SIGINT, signal.SIGTERM}
_NAMES = {signal.SIGINT: "SIGINT (Ctrl-C)", signal.SIGTERM: "SIGTERM"}


class SignalGuard:
    """Turn SIGINT/SIGTERM into a cancellation while the block runs (main thread only).

    Attributes
    ----------
    token : CancelToken
        Set by the first signal; pass it to the core.
    signum : int or None
        The first signal received.
    """

    def __init__(self, poll_s: float = 0.05) -> None:
        self.token = CancelToken()
        self.signum: Optional[int] = None
        self.poll_s = poll_s
        self._old: Optional[set] = None
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._handlers: dict[int, Any] = {}

    @property
    def exit_code(self) -> int:
        """128 + the signal's number (130 for SIGINT, 143 for SIGTERM)."""
        return 128 + int(self.signum or signal.SIGINT)

    def describe(self) -> str:
        """The signal received, in words."""
        return _NAMES.get(self.signum, f"signal {self.signum}")

    def __enter__(self) -> "SignalGuard":
        if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "sigtimedwait"):
            return self  # the default handling (KeyboardInterrupt) stays
        self._old = signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
        # Threads started before (a caller's BLAS pool) do not block them: a signal they receive
        # reaches these handlers, in the main thread, with the same effect.
        self._handlers = {s: signal.signal(s, self._handle) for s in SIGNALS}
        self._thread = threading.Thread(target=self._wait, name="bofr-signals", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> bool:
        self.release()
        return False

    def release(self) -> None:
        """Stop waiting for the signals and give them back their handlers and mask.

        After a signal was received they stay blocked: the process is on its
        way out, and a repeated Ctrl-C must not interrupt its clean-up.
        """
        if self._old is None:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        while True:  # a signal that came after the thread's last wait: take it, do not deliver it on unblocking
            info = signal.sigtimedwait(SIGNALS, 0)
            if info is None:
                break
            self._first(info.si_signo)
        for s, h in self._handlers.items():
            signal.signal(s, h)
        if self.signum is None:
            signal.pthread_sigmask(signal.SIG_SETMASK, self._old)
        self._old = None

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is None:
            self._first(signum)
        else:
            self._stop_now(signum)

    def _wait(self) -> None:
        while not self._stop.is_set():
            info = signal.sigtimedwait(SIGNALS, self.poll_s)
            if info is None:
                continue
            if self.signum is None:
                self._first(info.si_signo)
            else:
                self._stop_now(info.si_signo)

    def _first(self, signum: int) -> None:
        if self.signum is None:
            self.signum = signum
        self.token.cancel()

    def _stop_now(self, signum: int) -> None:
        """The second signal: kill the workers, remove the staging folders, exit now."""
        for pid in _children():
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        from .staging import active_stages

        for d in active_stages():
            shutil.rmtree(d, ignore_errors=True)
        msg = (f"bofr: stopped at once by a second {_NAMES.get(signum, signum)}: the workers were killed and "
               "nothing was written\n")
        try:
            sys.stdout.flush()
        except Exception:
            pass
        os.write(2, msg.encode())
        os._exit(self.exit_code)


def _children() -> list[int]:
    """Process ids of this process's children (Linux /proc; multiprocessing's elsewhere)."""
    pids: set[int] = set()
    try:
        for tid in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{tid}/children") as fh:
                    pids.update(int(x) for x in fh.read().split())
            except OSError:
                continue
    except OSError:
        import multiprocessing

        pids.update(p.pid for p in multiprocessing.active_children() if p.pid)
    return sorted(pids)
