"""Batches
=======

:func:`run_batch` inspects many scans of one part number against one CAD,
one Dask task per scan -- on a ``LocalCluster`` by default (nothing to
start), on an existing cluster given its scheduler's address -- each part
into its usual output folder ``OUTDIR/<serial>/``, then writes
``summary.csv`` (one row per part) and ``batch.json``. A failing part is
recorded and does not stop the batch; running the same batch again skips
the parts already complete. How to run it on a cluster: docs/batch.md.

* ``parts`` -- the scans of a batch, one part's task, completeness;
* ``summary`` -- part and batch results, summary.csv, batch.json.
"""
from __future__ import annotations

import contextlib
import logging
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Optional, Sequence

from ..errors import Cancelled, InputError
from ..progress import CancelToken, Progress, ProgressCallback, check, emit
from .parts import PartSpec, PathLike, inspect_part, is_complete, load_result, read_scans, serial_dir, sha256
from .summary import (BATCH_FORMAT, BatchResult, PartResult, feature_columns, load_batch, part_features,
                      part_result, summary_csv, write_summary)

if TYPE_CHECKING:
    from ..pipeline import InspectionSettings

__all__ = ["run_batch", "read_scans", "inspect_part", "load_batch", "load_result", "part_features", "summary_csv",
           "write_summary", "feature_columns", "PartSpec", "PartResult", "BatchResult", "BATCH_FORMAT",
           "DEFAULT_RETRIES"]

DEFAULT_RETRIES = 2
"""Extra attempts of a part whose task raised (a worker that dies is handled by the scheduler)."""


@contextlib.contextmanager
def _client(scheduler: Optional[str], workers: Optional[int], n_parts: int) -> Iterator[tuple[Any, str]]:
    """A Dask client: on the scheduler given, or on a LocalCluster of single-threaded
    worker processes (closed after)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:
        raise InputError(f"bofr batch needs Dask ({exc}): install the batch extra: pip install -e '.[batch]'") from None

    if scheduler:
        try:
            client = Client(scheduler, timeout=20)
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc}); start it "
                             "with 'dask scheduler' and give its tcp://host:port") from None
        try:
            yield client, scheduler
        finally:
            client.close()
        return
    n = int(workers or max(1, min(os.cpu_count() or 1, n_parts)))
    if n < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None, silence_logs=logging.ERROR)
    try:
        client = Client(cluster)
        try:
            yield client, f"LocalCluster({n} workers)"
        finally:
            client.close()
    finally:
        cluster.close()


def run_batch(
    cad: PathLike,
    scans: Sequence[PathLike],
    outdir: PathLike,
    settings: Optional[InspectionSettings] = None,
    scheduler: Optional[str] = None,
    workers: Optional[int] = None,
    progress: Optional[ProgressCallback] = None,
    *,
    report: bool = False,
    retries: int = DEFAULT_RETRIES,
    cancel: Optional[CancelToken] = None,
) -> BatchResult:
    """Inspect every scan of a batch against one CAD, as Dask tasks.

    Parameters
    ----------
    cad : path
        Nominal CAD (a mesh, or STEP/IGES).
    scans : sequence of path
        Scan files, folders of scans and CSV lists (``serial,scan``); see :func:`read_scans`.
    outdir : path
        Batch folder: ``<serial>/`` per part (``registered.ply``,
        ``result.json``, ``members.npz``; ``error.json`` if it failed),
        ``summary.csv``, ``batch.json``.
    settings : InspectionSettings, optional
        Of every inspection (``workers`` is forced to 1 inside a task).
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``); default a
        LocalCluster on this machine. The paths must be visible to the workers.
    workers : int, optional
        LocalCluster worker processes (one thread each); default the cores,
        at most one per part.
    progress : callable, optional
        Receives ``Progress("batch", done, total, message)`` as parts finish,
        with ``data`` ``{"serial", "verdict", "eta_s"}``.
    report : bool
        Also write each part's report (needs bofr_report).
    retries : int
        Extra attempts of a task that raised (a part's own BofrError is a
        result, not retried; a dead worker's tasks are rescheduled by Dask).
    cancel : CancelToken, optional
        Checked as parts finish; cancels the tasks not done.

    Returns
    -------
    BatchResult
    """
    from ..pipeline import InspectionSettings

    t0 = time.perf_counter()
    s = settings if settings is not None else InspectionSettings()
    s.validate()
    sd = s.to_dict()
    cad_p = Path(cad).resolve()
    if not cad_p.is_file():
        raise InputError(f"{cad}: CAD file not found; check the path")
    specs = read_scans(scans)
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise InputError(f"-o {out} exists and is not a folder: choose another")
    out.mkdir(parents=True, exist_ok=True)
    cad_sha = sha256(cad_p)
    dirs = {p.serial: out / serial_dir(p.serial) for p in specs}
    results: dict[str, PartResult] = {}
    for p in specs:
        if is_complete(dirs[p.serial], cad_sha, p.scan, sd):
            results[p.serial] = part_result(p, dirs[p.serial], "skipped", load_result(dirs[p.serial]) or {})
    todo = [p for p in specs if p.serial not in results]
    total, done = len(specs), len(results)
    where = "none needed"
    if todo:
        with _client(scheduler, workers, len(todo)) as (client, where):
            results.update(_run_tasks(client, cad_p, todo, dirs, sd, report, retries, progress, cancel,
                                      done, total))
    else:
        emit(progress, Progress("batch", done, total, f"all {total} parts already complete", {"eta_s": 0.0}))
    batch = BatchResult(str(cad_p), str(out.resolve()), [results[p.serial] for p in specs], float(s.tolerance),
                        float(s.tolerance), sd, where, time.perf_counter() - t0)
    write_summary(batch)
    return batch


def _run_tasks(client: Any, cad: Path, todo: list[PartSpec], dirs: dict[str, Path], sd: dict[str, Any],
               report: bool, retries: int, progress: Optional[ProgressCallback], cancel: Optional[CancelToken],
               done: int, total: int) -> dict[str, PartResult]:
    """Submit one task per part and collect them as they finish."""
    t0 = time.perf_counter()
    futures = {client.submit(inspect_part, str(cad), p.scan, str(dirs[p.serial]), sd, report,
                             key=f"bofr-part-{serial_dir(p.serial)}-{time.time_ns()}", retries=int(retries),
                             pure=False): p for p in todo}
    out: dict[str, PartResult] = {}
    new = 0
    emit(progress, Progress("batch", done, total, f"{len(todo)} parts to inspect, {done} already complete"))
    try:
        for fut, lost in _completed(client, list(futures), cancel):
            p = futures[fut]
            try:
                r = _outcome_on_disk(dirs[p.serial]) if lost else fut.result()
            except Exception as exc:  # the task raised after its retries, or its workers kept dying
                r = {"status": "failed", "error": f"internal error ({type(exc).__name__}: {exc})",
                     "wall_s": float("nan")}
            d = load_result(dirs[p.serial]) if r["status"] == "done" else None
            if d is not None:
                out[p.serial] = part_result(p, dirs[p.serial], "done", d)
            else:
                out[p.serial] = PartResult(p.serial, p.scan, str(dirs[p.serial]), "failed", "ERROR",
                                           r.get("error") or "no result was written", float(r.get("wall_s", float("nan"))))
            done, new = done + 1, new + 1
            el = time.perf_counter() - t0
            eta = el / new * (total - done)
            part = out[p.serial]
            emit(progress, Progress("batch", done, total,
                                    f"{p.serial}: {part.verdict} ({done} of {total} parts, ETA {eta:.0f} s)",
                                    {"serial": p.serial, "verdict": part.verdict, "eta_s": eta}))
            check(cancel)
    except Cancelled:
        client.cancel(list(futures))
        raise
    return out


POLL_S = 2.0
"""While no part finishes, how often the scheduler is asked for the states of the tasks, s."""


def _completed(client: Any, futures: list[Any], cancel: Optional[CancelToken]) -> Iterator[tuple[Any, bool]]:
    """Each future as it finishes, and whether its notification was lost.

    Instead of ``distributed.as_completed``, which can wait forever after a
    worker died (dask/distributed#6074; seen in tests/core/test_batch.py's
    killed-worker test in about 3 runs of 4 in one test order: the scheduler
    held all four results, the batch waited): the futures' own states are
    polled (6 runs of 6 passed), and as a last resort, while
    nothing finishes, the scheduler is asked every :data:`POLL_S` s; a task
    it holds finished (``memory``/``erred``) is yielded as lost, its outcome
    read from the part's folder instead of Dask.
    """
    pending = list(futures)
    asked = time.perf_counter()
    while pending:
        check(cancel)
        ready, lost = [f for f in pending if f.done()], False
        if not ready and time.perf_counter() - asked > POLL_S:
            asked = time.perf_counter()
            states = _task_states(client, [f.key for f in pending])
            ready, lost = [f for f in pending if states.get(f.key) in ("memory", "erred")], True
        if not ready:
            time.sleep(0.05)
            continue
        for f in ready:
            pending.remove(f)
            yield f, lost


def _task_states(client: Any, keys: list[str]) -> dict[str, str]:
    """The scheduler's state of each task ({} if it cannot be asked)."""
    def states(dask_scheduler: Any, keys: list[str]) -> dict[str, str]:
        return {k: (dask_scheduler.tasks[k].state if k in dask_scheduler.tasks else "forgotten") for k in keys}

    try:
        return client.run_on_scheduler(states, keys=keys)
    except Exception:  # noqa: BLE001 (the scheduler is going away: the next poll or the client says so)
        return {}


def _outcome_on_disk(outdir: Path) -> dict[str, Any]:
    """A finished part's outcome from its folder (``result.json``, else ``error.json``)."""
    import json

    if load_result(outdir) is not None:
        return {"status": "done", "error": "", "wall_s": float("nan")}
    try:
        err = json.loads((outdir / "error.json").read_text(encoding="utf-8"))["error"]
    except (OSError, ValueError, KeyError, TypeError):
        err = "internal error (the task ended but wrote neither result.json nor error.json)"
    return {"status": "failed", "error": str(err), "wall_s": float("nan")}
