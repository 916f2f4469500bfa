"""Running a search
================

:func:`run_search`: BOFR Steps 1-5 (paper Algorithm 1) for a prepared
registrar -- NOMAD 4's DMultiMads over its parameters, then the Pareto front
and the selected member. The design and its measurements: ``docs/search.md``.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Any, Optional, Sequence

import numpy as np

from ..errors import InputError
from ..mesh import Mesh
from ..progress import CancelToken, ProgressCallback
from ..proximity import SurfaceQuery
from ..registration.base import Registrar
from ._nomad import _accepts, _BlackBox, _search_parameters, _Space, nomad_parameters, validate_settings
from ._pool import _Run
from .records import SearchResult, SearchSettings
from .selection import recommend, select_member

_NOMAD_LOCK = threading.Lock()  # NOMAD keeps static state: one optimisation per process at a time


def run_search(
    registrar: Registrar,
    scan: Mesh,
    cad: Mesh,
    settings: SearchSettings,
    *,
    cad_query: Optional[SurfaceQuery] = None,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
) -> SearchResult:
    """Bi-objective search over a prepared registrar's parameters (BOFR Steps 1-5).

    Parameters
    ----------
    registrar : Registrar
        Already ``prepare``-d with ``scan`` and ``cad``.
    scan : Mesh
        The pre-aligned free-state scan (n vertices).
    cad : Mesh
        The nominal CAD mesh.
    settings : SearchSettings
    cad_query : SurfaceQuery, optional
        Prebuilt query on ``cad`` (built here otherwise).
    progress : callable, optional
        Receives one ``Progress(stage="search", done=k, total=budget, data=
        {"evaluation": dict, "pareto": [indices], "best": index or None})`` per
        recorded evaluation, in NOMAD's order.
    cancel : CancelToken, optional
        Stops within one registrar iteration; the result then holds what
        finished, with ``cancelled=True``.

    Returns
    -------
    SearchResult

    Raises
    ------
    InputError
        Invalid settings or registrar parameters.
    """
    import PyNomad  # heavy C++ module: imported only when searching

    t0 = time.perf_counter()
    validate_settings(settings)
    objectives = settings.objective_names()
    params = _search_parameters(registrar, settings)
    lines = nomad_parameters(settings, len(params))
    space = _Space(params)
    cq = cad_query if cad_query is not None else SurfaceQuery(cad)
    warm = bool(settings.warm_start and _accepts(registrar, "initial"))
    limit = settings.strain_limit if settings.elastic_limit else None
    bb = _BlackBox(registrar, scan, cad, cq, settings.noise, limit, warm)
    run = _Run(bb, space, settings, objectives, progress, cancel)
    x0 = space.to_unit({p.name: p.initial for p in params})
    run.start[tuple(x0)] = {p.name: float(p.initial) for p in params}  # evaluate the start exactly
    n = len(params)
    workers = min(settings.workers, settings.block_size)
    result_raw: dict[str, Any] = {}
    with _NOMAD_LOCK:
        try:
            if workers > 1:
                run.start_pool(workers)
            result_raw = PyNomad.optimize(run.callback, x0, [0.0] * n, [1.0] * n, lines)
        finally:
            run.stop_pool()
    if run.error is not None:  # raised inside NOMAD's callback (a bug, or Ctrl-C): re-raise it here
        raise run.error

    evaluations = run.evaluations
    front = run.front()
    recommended, reason = recommend(evaluations, front, settings, objectives)
    selected = recommended
    if settings.select is not None:
        try:
            selected, reason = select_member(evaluations, front, settings.method, settings.select,
                                             objectives=objectives)
        except InputError as e:  # e.g. that evaluation failed: keep the search, say so
            reason = f"{e}; fell back to the heuristic: {reason}"
    if run.cancelled:
        reason = f"search cancelled after {len(evaluations)} evaluations; {reason}"
    elif run.guard.search_time_up:
        reason = f"search stopped at its time limit ({settings.time_limit:g} s) after {len(evaluations)} " \
                 f"evaluations; {reason}"

    return SearchResult(
        evaluations=evaluations,
        pareto=front,
        selected=selected,
        selection_reason=reason,
        cancelled=run.cancelled,
        objectives=objectives,
        parameters=[{"name": p.name, "lower": p.lower, "upper": p.upper, "initial": p.initial,
                     "log": p.log, "doc": p.doc} for p in params],
        nomad_pareto=_nomad_front(run, result_raw.get("x_best_feas", []) or []),
        seconds=time.perf_counter() - t0,
        stop_reason=str(result_raw.get("stop_reason", "")),
        nomad_parameters=lines,
        settings=settings.to_dict(),
        recommended=recommended,
        time_guard=run.guard.to_dict(),
    )


def _nomad_front(run: _Run, points: Sequence[Sequence[float]]) -> list[int]:
    """Indices of the ok evaluations at NOMAD's reported front ``points`` (unit coordinates)."""
    evaluations = run.evaluations
    index_of = {u: e.index for u, e in zip(run.units, evaluations)}
    found: list[int] = []
    for x in points:
        key = tuple(float(c) for c in x)
        i = index_of.get(key)
        if i is None and run.units:  # fall back to the nearest recorded point (rounding)
            d = [math.fsum((a - b) ** 2 for a, b in zip(key, u)) for u in run.units]
            j = int(np.argmin(d))
            i = evaluations[j].index if d[j] < 1e-20 else None
        if i is not None and evaluations[i].ok:
            found.append(i)
    return sorted(set(found))
