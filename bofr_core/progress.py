"""Progress and cancellation
=========================

Plain-Python progress reporting and cooperative cancellation, so that long
computations in the core can be driven by a CLI, a test or a Qt worker thread
without the core knowing about any of them.

A long function takes ``progress: ProgressCallback | None`` and
``cancel: CancelToken | None``. It calls ``progress(Progress(...))`` now and then
and ``cancel.raise_if_cancelled()`` between iterations.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from .errors import Cancelled


@dataclass
class Progress:
    """One progress event.

    Attributes
    ----------
    stage : str
        Short machine-readable stage name, e.g. ``"align"``, ``"cpd"``, ``"search"``.
    done : float
        Units of work finished so far.
    total : float or None
        Total units of work if known.
    message : str
        Human-readable one-liner.
    data : dict
        Stage-specific payload (e.g. the evaluation record and current front).
    """

    stage: str
    done: float = 0.0
    total: Optional[float] = None
    message: str = ""
    data: dict[str, Any] = field(default_factory=dict)

    @property
    def fraction(self) -> Optional[float]:
        """Fraction done in [0, 1], or None when the total is unknown."""
        if not self.total:
            return None
        return max(0.0, min(1.0, self.done / self.total))


ProgressCallback = Callable[[Progress], None]


class CancelToken:
    """Thread-safe cancellation flag checked by long computations."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def cancel(self) -> None:
        """Ask the computation to stop at its next check."""
        self._event.set()

    @property
    def cancelled(self) -> bool:
        """True once :meth:`cancel` has been called."""
        return self._event.is_set()

    def raise_if_cancelled(self) -> None:
        """Raise :class:`~bofr_core.errors.Cancelled` if cancellation was requested."""
        if self._event.is_set():
            raise Cancelled("cancelled by the user")


def check(cancel: Optional[CancelToken]) -> None:
    """Raise Cancelled if ``cancel`` is set; a no-op for None."""
    if cancel is not None:
        cancel.raise_if_cancelled()


def emit(progress: Optional[ProgressCallback], event: Progress) -> None:
    """Call ``progress(event)`` if a callback was given."""
    if progress is not None:
        progress(event)
