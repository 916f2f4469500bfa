"""Child-process side of a long core call
=======================================

Imported by the spawned process that runs an inspection for the GUI; it
never imports Qt. The call's progress events (throttled) and its outcome go
back to the GUI process through a ``multiprocessing`` queue as
``("progress", Progress)``, then one ``("result", value)`` or
``("error", exception)``.

Why a process and not only a thread: the core spends long stretches in C
code that holds the GIL (VTK locators, sparse assembly, NumPy fancy
indexing), which froze the GUI thread for up to a second when the search ran
on a thread of the GUI process; and the core's parallel search forks, which
is unsafe in a process that runs Qt threads. The child is a clean process;
the GUI thread only waits for messages.
"""
from __future__ import annotations

import pickle
import time
import traceback
from typing import Any, Callable

from bofr_core.progress import Progress

#: Minimum interval between two forwarded non-essential progress events, s.
THROTTLE_S = 0.05
#: Stages whose every event is forwarded (one event per unit of real progress).
ESSENTIAL_STAGES = frozenset({"search", "read", "simplify", "defects"})


class Throttle:
    """Forward essential and final events, others at most every ``THROTTLE_S``."""

    def __init__(self, sink: Callable[[Progress], None]) -> None:
        self.sink = sink
        self.last = 0.0

    def __call__(self, event: Progress) -> None:
        now = time.perf_counter()
        final = event.total is not None and event.done >= event.total
        if event.stage in ESSENTIAL_STAGES or final or now - self.last >= THROTTLE_S:
            self.last = now
            self.sink(event)


def picklable(value: Any) -> Any:
    """Drop what cannot cross a process boundary: the evaluations' displacement
    fields (closures; the inspection keeps every member's vertices)."""
    search = getattr(value, "search", None)
    for ev in getattr(search, "evaluations", []) or []:
        if getattr(ev, "field", None) is not None:
            ev.field = None
    return value


def _portable_error(exc: BaseException) -> BaseException:
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # an unpicklable exception: keep its text
        return RuntimeError(f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")


def run_in_child(fn: Callable[..., Any], args: tuple, kwargs: dict, queue: Any, cancel: Any,
                 with_progress: bool) -> None:
    """Entry point of the child process (``multiprocessing`` target)."""
    try:
        if with_progress:
            progress = Throttle(lambda ev: queue.put(("progress", ev)))
            value = fn(*args, progress=progress, cancel=cancel, **kwargs)
        else:
            value = fn(*args, **kwargs)
        queue.put(("result", picklable(value)))
    except BaseException as exc:  # noqa: BLE001 - everything must reach the GUI, even KeyboardInterrupt
        queue.put(("error", _portable_error(exc)))
    finally:
        queue.close()
        queue.join_thread()  # the result is flushed before the process exits
