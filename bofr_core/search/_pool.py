"""Process pool and the NOMAD callback
===================================

The state of one NOMAD run (:class:`_Run`): PyNomad's callback, the budget,
warm starts, recording in NOMAD's order, progress, and the ``fork`` process
pool that evaluates a block in parallel (workers read the black box from
inherited memory, so nothing big is pickled), and the workers' shared count
of a block's unfinished jobs, from which a straggler learns that it may use
the idle workers' cores (:class:`_IdleCores`).
"""
from __future__ import annotations

import concurrent.futures as cf
from concurrent.futures.process import BrokenProcessPool
import itertools
import math
import multiprocessing
import os
from typing import Any, Optional, Sequence

import numpy as np

from ..errors import Cancelled, InputError
from ..progress import CancelToken, Progress, ProgressCallback, emit
from ._guard import TimeGuard
from ._nomad import _BlackBox, _Space, failed_result
from .records import Evaluation, SearchSettings
from .selection import pareto_front, select_member

_POLL_SECONDS = 0.05  # how often the parent checks the user's cancel token while workers run

_FORK_STATE: dict[int, _BlackBox] = {}  # read by forked workers (inherited memory)
_RUN_IDS = itertools.count(1)


class ProcessCancelToken(CancelToken):
    """A :class:`~bofr_core.progress.CancelToken` that forked worker processes see.

    Backed by a ``multiprocessing`` Event of the given context instead of a
    ``threading`` Event; create it before forking.
    """

    def __init__(self, context: Any = None) -> None:
        ctx = context if context is not None else multiprocessing.get_context("fork")
        self._event = ctx.Event()


def _child_init(parent: int) -> None:
    """Worker start-up: die with the parent, so a crashed GUI/CLI leaves no orphans."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG (Linux); harmless failure elsewhere
    except Exception:
        pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def _child_ping() -> int:
    return os.getpid()


class _IdleCores:
    """A worker's thread budget: all the workers' cores shared by the block's jobs still running.

    ``pending`` (shared memory) counts the jobs of the current block that have
    not finished; the parent sets it when it submits a block and each worker
    lowers it when its job ends. While every worker is busy a job gets one
    thread; once the others are idle (the block's straggler), it gets theirs.
    """

    def __init__(self, pending: Any, workers: int) -> None:
        self.pending = pending
        self.workers = workers

    def __call__(self) -> int:
        return max(1, self.workers // max(1, int(self.pending.value)))


def _child_evaluate(run_id: int, params: dict[str, float], initial: Optional[np.ndarray],
                    threads: int = 1, limits: tuple = (None, None)) -> dict[str, Any]:
    bb = _FORK_STATE[run_id]
    pending = getattr(bb, "pending", None)
    budget = None if pending is None else _IdleCores(pending, bb.workers)
    try:
        return bb(params, initial, bb.cancel, keep_field="picklable", threads=threads, limits=limits,
                  thread_budget=budget)
    finally:
        if pending is not None:
            with pending.get_lock():
                pending.value -= 1


def _threads_per_job(n_jobs: int, workers: int) -> list[int]:
    """Threads for each of a block's jobs on ``workers`` processes.

    A block that does not fill the pool leaves cores idle (DMultiMads often
    proposes one or three points): the jobs past the last full round get all
    the workers' threads, since they run (mostly) alone.
    """
    full = n_jobs - n_jobs % workers
    return [1 if k < full else workers for k in range(n_jobs)]


class _Run:
    """State of one NOMAD run; its :meth:`callback` is what PyNomad calls."""

    def __init__(self, bb: _BlackBox, space: _Space, settings: SearchSettings,
                 objectives: tuple[str, str], progress: Optional[ProgressCallback],
                 cancel: Optional[CancelToken]) -> None:
        self.bb = bb
        self.space = space
        self.settings = settings
        self.objectives = objectives
        self.progress = progress
        self.user_cancel = cancel
        self.evaluations: list[Evaluation] = []
        self.units: list[tuple[float, ...]] = []  # NOMAD coordinates of each recorded evaluation
        self.dispatched = 0
        self.cancelled = False
        self.error: Optional[BaseException] = None
        self.executor: Optional[cf.ProcessPoolExecutor] = None
        self.run_id = 0
        self.shared_cancel: Optional[ProcessCancelToken] = None
        self.limit = settings.strain_limit if settings.elastic_limit else None
        self.n_out = 3 if settings.elastic_limit else 2
        self.start: dict[tuple[float, ...], dict[str, float]] = {}  # NOMAD's x0 -> exact initial params
        self._ctx: Any = None
        self._workers = 1     # cores: the thread budget's total
        self._processes = 1   # worker processes
        self.guard = TimeGuard(settings.time_limit, settings.eval_time_factor, settings.eval_time_floor)

    # ---------------------------------------------------------------- pool
    def start_pool(self, workers: int) -> None:
        ctx = multiprocessing.get_context("fork")
        self.shared_cancel = ProcessCancelToken(ctx)
        self.bb.cancel = self.shared_cancel
        self.run_id = next(_RUN_IDS)
        _FORK_STATE[self.run_id] = self.bb
        self._ctx = ctx
        self._workers = workers
        self._processes = workers
        if self.bb.takes_budget:  # shared with the workers: how many of a block's jobs still run
            self.bb.pending = ctx.Value("i", 0)
            self.bb.workers = workers
            # A process per job of the largest block: a block of 3 on 2 cores then
            # runs its 3 jobs at once, one thread each (the cores shared), instead
            # of 2 and then a straggler that gains ~1.25x from the second thread;
            # the thread budget still counts cores (``workers``), not processes.
            self._processes = max(workers, self.settings.block_size)
        self._new_executor()

    def _new_executor(self) -> None:
        self.executor = cf.ProcessPoolExecutor(max_workers=self._processes, mp_context=self._ctx,
                                               initializer=_child_init, initargs=(os.getpid(),))
        # Fork every worker now, outside NOMAD's callback where possible.
        for f in [self.executor.submit(_child_ping) for _ in range(self._processes)]:
            f.result()

    def stop_pool(self) -> None:
        if self.executor is not None:
            self.executor.shutdown(wait=True, cancel_futures=True)
            self.executor = None
        _FORK_STATE.pop(self.run_id, None)

    # ---------------------------------------------------------------- helpers
    def _user_cancelled(self) -> bool:
        return bool(self.user_cancel is not None and self.user_cancel.cancelled)

    def _warm_start(self, u: Sequence[float], n_before: int) -> tuple[Optional[np.ndarray], Optional[int]]:
        """Vertices of the nearest (unit space) ok evaluation among the first n_before."""
        if not self.bb.warm:
            return None, None
        best, best_d = None, math.inf
        for e, ue in zip(self.evaluations[:n_before], self.units[:n_before]):
            if not e.ok or e.vertices is None:
                continue
            d = math.fsum((a - b) ** 2 for a, b in zip(u, ue))
            if d < best_d:  # strict: ties keep the lowest index
                best, best_d = e, d
        return (None, None) if best is None else (best.vertices, best.index)

    def _fail_point(self, x: Any) -> int:
        x.setBBO(" ".join(["inf"] * self.n_out).encode("ascii"))
        return 0

    def _record(self, u: tuple[float, ...], params: dict[str, float], res: dict[str, Any],
                warm_from: Optional[int]) -> Evaluation:
        ok = res["status"] == "ok"
        sc = res["scalars"] or {}
        mvs = float(res["max_vertex_strain"])
        feasible = ok and (self.limit is None or mvs <= self.limit)
        ev = Evaluation(
            index=len(self.evaluations),
            params=dict(params),
            hausdorff=float(sc.get("hausdorff", math.nan)),
            strain=float(sc.get("strain", math.nan)),
            stretch=float(sc.get("stretch", math.nan)),
            qos=float(sc.get("qos", math.nan)),
            fit=float(sc.get("fit", math.nan)),
            max_vertex_strain=mvs,
            iterations=int(res["iterations"]),
            seconds=float(res["seconds"]),
            register_seconds=float(res.get("register_seconds", math.nan)),
            criteria_seconds=float(res.get("criteria_seconds", math.nan)),
            ok=ok,
            error=res["error"],
            feasible=bool(feasible),
            warm_start_from=warm_from,
            converged=res.get("converged") if ok else None,
            vertices=res["vertices"],
            field=res["field"],
        )
        self.evaluations.append(ev)
        self.units.append(u)
        self.guard.record(ev.index, ev.seconds, ev.error)
        self._emit(ev)
        return ev

    def _emit(self, ev: Evaluation) -> None:
        if self.progress is None:
            return
        front = self.front()
        best = None
        if front:
            try:
                best = select_member(self.evaluations, front, self.settings.method, objectives=self.objectives)[0]
            except InputError:
                best = None
        ptxt = ", ".join(f"{k}={v:.4g}" for k, v in ev.params.items())
        if ev.ok:
            o1, o2 = self.objectives
            msg = (f"evaluation {ev.index + 1}/{self.settings.budget} ({ptxt}): "
                   f"{o1} {ev.value(o1):.4g}, {o2} {ev.value(o2):.4g}" + ("" if ev.feasible else ", infeasible"))
        else:
            msg = f"evaluation {ev.index + 1}/{self.settings.budget} ({ptxt}) failed: {ev.error}"
        emit(self.progress, Progress(
            "search", done=len(self.evaluations), total=self.settings.budget, message=msg,
            data={"evaluation": ev.to_dict(), "pareto": front, "best": best},
        ))

    def front(self) -> list[int]:
        if not self.evaluations:
            return []
        vals = np.array([[e.value(self.objectives[0]), e.value(self.objectives[1])] for e in self.evaluations])
        ok = np.array([e.ok and e.feasible for e in self.evaluations])
        return pareto_front(vals, ok)

    def _outputs(self, ev: Evaluation) -> bytes:
        vals = [ev.value(self.objectives[0]), ev.value(self.objectives[1])]
        if self.limit is not None:
            vals.append(ev.max_vertex_strain / self.limit - 1.0)
        return " ".join(repr(float(v)) for v in vals).encode("ascii")

    # ---------------------------------------------------------------- evaluation of a block
    def evaluate(self, points: list[Any]) -> list[int]:
        """Evaluate NOMAD points in order; returns success flags (sets each point's outputs)."""
        oks = [self._fail_point(x) for x in points]  # default: failure (also on early exit)
        if self.cancelled or self.error is not None:
            return oks
        if self._user_cancelled():
            self.cancelled = True
            return oks
        if self.guard.time_up():  # the search's time limit: nothing new starts
            return oks
        n_todo = max(0, min(len(points), self.settings.budget - self.dispatched))
        self.dispatched += n_todo
        jobs = []
        n_before = len(self.evaluations)  # warm starts only from earlier blocks
        for x in points[:n_todo]:
            u = tuple(float(x.get_coord(i)) for i in range(len(self.space.params)))
            params = dict(self.start[u]) if u in self.start else self.space.from_unit(u)
            init, src = self._warm_start(u, n_before)
            jobs.append((x, u, params, init, src))
        if self.executor is None or len(jobs) <= 1:
            results = self._serial(jobs)
        else:
            results = self._parallel(jobs)
        for k, ((x, u, params, _init, src), res) in enumerate(zip(jobs, results)):
            if res is None or res["status"] == "cancelled":
                self.cancelled = True
                continue
            ev = self._record(u, params, res, src)
            if ev.ok:
                x.setBBO(self._outputs(ev))
                oks[k] = 1
        return oks

    def _serial(self, jobs: list) -> list[Optional[dict]]:
        out: list[Optional[dict]] = []
        for x, u, params, init, src in jobs:
            if self.cancelled or self._user_cancelled():
                self.cancelled = True
                out.append(None)
                continue
            if self.executor is not None:  # single point while a pool exists: still run it in a worker
                out.extend(self._parallel([(x, u, params, init, src)]))
            else:
                res = self.bb(params, init, self.user_cancel, limits=self.guard.limits())
                if res["status"] == "cancelled":
                    self.cancelled = True
                out.append(res)
        return out

    def _parallel(self, jobs: list) -> list[Optional[dict]]:
        assert self.executor is not None and self.shared_cancel is not None
        if self.bb.pending is not None:
            # Every job may use every core; its budget (_IdleCores) says when.
            threads = [self._workers] * len(jobs)
            self.bb.pending.value = len(jobs)
        else:
            threads = _threads_per_job(len(jobs), self._workers)
        limits = self.guard.limits()
        futs = [self.executor.submit(_child_evaluate, self.run_id, params, init, th, limits)
                for (_x, _u, params, init, _src), th in zip(jobs, threads)]
        out: list[Optional[dict]] = []
        broken: list[int] = []
        for k, f in enumerate(futs):
            while True:
                if self._user_cancelled() and not self.shared_cancel.cancelled:
                    self.shared_cancel.cancel()
                done, _ = cf.wait([f], timeout=_POLL_SECONDS)
                if done:
                    break
            try:
                out.append(f.result())
            except BrokenProcessPool:
                out.append(None)
                broken.append(k)
            except Exception as e:  # e.g. an unpicklable result
                out.append(failed_result(f"{type(e).__name__}: {e}"))
        if self.shared_cancel.cancelled:
            self.cancelled = True
        if broken and not self.cancelled:
            # A worker died (e.g. a crash inside the registrar): retry each affected
            # point alone in a fresh pool, so only the culprit is marked failed.
            for k in broken:
                self.executor.shutdown(wait=True, cancel_futures=True)
                self._new_executor()
                _x, _u, params, init, _src = jobs[k]
                if self.bb.pending is not None:
                    self.bb.pending.value = 1
                f = self.executor.submit(_child_evaluate, self.run_id, params, init, 1, limits)
                try:
                    out[k] = f.result()
                except BrokenProcessPool:
                    out[k] = failed_result("the worker process died during the registration")
                    self.executor.shutdown(wait=True, cancel_futures=True)
                    self._new_executor()
        return out

    def callback(self, block: Any) -> Any:
        """PyNomad's callback: a PyNomadEvalPoint (block size 1) or a PyNomadBlock.

        Never raises and returns exactly one flag per point: the Cython callback
        is ``noexcept`` (an exception is swallowed, a wrong length crashes).
        """
        single = not hasattr(block, "get_x")
        try:
            n = 1 if single else int(block.size())
        except BaseException as e:  # cannot even size the block: nothing sane to return
            self.error = self.error or e
            return 0 if single else []
        flags = [0] * n
        try:
            points = [block] if single else [block.get_x(k) for k in range(n)]
            flags = self.evaluate(points)
        except Cancelled:  # e.g. raised by the progress callback: a cancellation, not a bug
            self.cancelled = True
            if self.shared_cancel is not None:
                self.shared_cancel.cancel()
        except BaseException as e:  # noexcept callback: keep it, stop the search, re-raise later
            self.error = self.error or e
            self.cancelled = True
            if self.shared_cancel is not None:
                self.shared_cancel.cancel()
        flags = [1 if f else 0 for f in flags][:n] + [0] * max(0, n - len(flags))
        return flags[0] if single else flags
