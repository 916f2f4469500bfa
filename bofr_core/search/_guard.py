"""Time guard
==========

No evaluation and no search runs unbounded. :class:`TimeGuard` holds the
limits of one search: each evaluation may take ``factor`` times what the
first one took (at least ``floor`` seconds), the whole search
``search_limit`` seconds (``--time-limit``). An evaluation is stopped through
its cancel token (:class:`DeadlineToken`: the registrars already check it
every iteration) and recorded as failed with the reason; once the search's
time is up nothing new starts. Timing makes a stopped search depend on the
machine's speed: the guard is a safety net, set far from normal runs.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Optional

from ..errors import BofrError
from ..progress import CancelToken

EVALUATION_FACTOR = 10.0
"""An evaluation may take this many times the first one's time ..."""

EVALUATION_FLOOR_S = 10.0
"""... and at least this long, s."""

TIMEOUT_PREFIX = "time limit"
"""The start of a timed-out evaluation's ``error``."""


class EvaluationTimeout(BofrError):
    """An evaluation ran past its time limit (it is recorded as failed, the search goes on)."""


class DeadlineToken(CancelToken):
    """A cancel token that is also a deadline: the user's (or the pool's) token, plus limits.

    ``cancelled`` is the inner token's (a deadline is not a cancellation);
    :meth:`raise_if_cancelled` raises :class:`~bofr_core.errors.Cancelled` for
    that, and :class:`EvaluationTimeout` once ``seconds`` have passed since
    the token was made or the wall clock passes ``search_deadline``
    (``time.time()``: the same clock in the worker processes).
    """

    def __init__(self, inner: Optional[CancelToken], seconds: Optional[float], search_deadline: Optional[float]):
        self.inner = inner
        self.seconds = seconds
        self.search_deadline = search_deadline
        self.t0 = time.perf_counter()

    def cancel(self) -> None:
        if self.inner is not None:
            self.inner.cancel()

    @property
    def cancelled(self) -> bool:
        return bool(self.inner is not None and self.inner.cancelled)

    def raise_if_cancelled(self) -> None:
        if self.inner is not None:
            self.inner.raise_if_cancelled()
        if self.search_deadline is not None and time.time() > self.search_deadline:
            raise EvaluationTimeout(f"{TIMEOUT_PREFIX}: the search's time limit was reached during this "
                                    "registration")
        if self.seconds is not None and time.perf_counter() - self.t0 > self.seconds:
            raise EvaluationTimeout(f"{TIMEOUT_PREFIX}: stopped after {self.seconds:.1f} s, over the per-evaluation "
                                    f"limit ({EVALUATION_FACTOR:g} x the first evaluation, at least "
                                    f"{EVALUATION_FLOOR_S:g} s)")


def guarded(cancel: Optional[CancelToken], limits: tuple[Optional[float], Optional[float]]) -> Optional[CancelToken]:
    """``cancel`` wrapped with the limits ``(seconds, search deadline)``, or ``cancel`` itself when there are none."""
    seconds, deadline = limits
    if seconds is None and deadline is None:
        return cancel
    return DeadlineToken(cancel, seconds, deadline)


@dataclass
class TimeGuard:
    """The time limits of one search.

    Attributes
    ----------
    search_limit_s : float or None
        The whole search's budget, s (None: unlimited).
    factor, floor_s : float
        Per-evaluation limit: ``max(factor * first evaluation, floor_s)``.
    """

    search_limit_s: Optional[float] = None
    factor: float = EVALUATION_FACTOR
    floor_s: float = EVALUATION_FLOOR_S
    started: float = field(default_factory=time.time)
    evaluation_limit_s: Optional[float] = None
    first_evaluation_s: Optional[float] = None
    timed_out: list = field(default_factory=list)
    search_time_up: bool = False

    @property
    def deadline(self) -> Optional[float]:
        """The search's deadline on the wall clock (``time.time()``), or None."""
        return None if self.search_limit_s is None else self.started + float(self.search_limit_s)

    def limits(self) -> tuple[Optional[float], Optional[float]]:
        """``(seconds, search deadline)`` for an evaluation starting now."""
        return self.evaluation_limit_s, self.deadline

    def time_up(self) -> bool:
        """Whether the search's time is over (then nothing new starts)."""
        if self.deadline is not None and time.time() >= self.deadline:
            self.search_time_up = True
        return self.search_time_up

    def record(self, index: int, seconds: float, error: Optional[str]) -> None:
        """Note an evaluation's outcome: the first sets the per-evaluation limit; timeouts are listed."""
        if self.first_evaluation_s is None and not (error or "").startswith(TIMEOUT_PREFIX):
            self.first_evaluation_s = float(seconds)
            self.evaluation_limit_s = max(self.factor * float(seconds), self.floor_s)
        if (error or "").startswith(TIMEOUT_PREFIX):
            self.timed_out.append(int(index))
            if "search's time limit" in (error or ""):
                self.search_time_up = True

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record (``SearchResult.time_guard``)."""
        return {"search_limit_s": self.search_limit_s, "evaluation_limit_s": self.evaluation_limit_s,
                "first_evaluation_s": self.first_evaluation_s, "factor": self.factor, "floor_s": self.floor_s,
                "timed_out": list(self.timed_out), "search_time_up": bool(self.search_time_up)}
