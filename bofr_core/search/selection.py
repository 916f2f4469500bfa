"""Pareto front and selection
===========================

BOFR Step 5: the non-dominated evaluations of a search and the optimality
heuristic (paper Eq. 7, Sections 2.4 and 4) that picks one of them, or the
user's choice; for the thin sheet, whose front is flat, the earliest
evaluation tied with the front's best on every axis.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from ..errors import InputError
from ..registration.methods import EARLIEST_TIED, NEAREST_ORIGIN_RESOLVED, SMALLEST_SECOND, get_method
from .records import CRITERIA_RESOLUTION, Evaluation, SearchSettings

_LABELS = {"hausdorff": "Hausdorff", "strain": "strain", "stretch": "stretch", "qos": "QoS", "fit": "robust fit"}
_UNITS = {"hausdorff": " mm", "strain": "", "stretch": " mm", "qos": " %", "fit": " mm"}


def pareto_front(values: np.ndarray, ok: np.ndarray) -> list[int]:
    """Indices of the non-dominated rows (minimisation).

    Parameters
    ----------
    values : ndarray, shape (k, 2)
        Objective values per evaluation.
    ok : ndarray, shape (k,), bool
        Rows allowed on the front (successful and feasible); rows with
        non-finite values are excluded too.

    Returns
    -------
    list of int
        Ascending indices of rows that no other allowed row dominates (``<=``
        in both objectives and ``<`` in one). Identical rows are all kept.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1, 2)
    allowed = np.asarray(ok, dtype=bool).reshape(-1) & np.all(np.isfinite(v), axis=1)
    if allowed.shape[0] != v.shape[0]:
        raise ValueError(f"values has {v.shape[0]} rows but ok has {allowed.shape[0]}")
    idx = np.flatnonzero(allowed)
    if idx.size == 0:
        return []
    w = v[idx]
    le = np.all(w[:, None, :] <= w[None, :, :], axis=2)  # le[j, i]: j <= i everywhere
    lt = np.any(w[:, None, :] < w[None, :, :], axis=2)
    dominated = np.any(le & lt, axis=0)
    return [int(i) for i in idx[~dominated]]


def _compact(indices: Sequence[int]) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``"0-2, 5, 7-8"``."""
    out: list[str] = []
    s = sorted(indices)
    i = 0
    while i < len(s):
        j = i
        while j + 1 < len(s) and s[j + 1] == s[j] + 1:
            j += 1
        out.append(str(s[i]) if i == j else f"{s[i]}-{s[j]}")
        i = j + 1
    return ", ".join(out) if out else "none"


def _method_objectives(method: str, objectives: Optional[Sequence[str]]) -> tuple[str, str]:
    if objectives is None:
        return get_method(method).objectives
    get_method(method)
    return (str(objectives[0]), str(objectives[1]))


def tied_with_best(evaluations: Sequence[Evaluation], front: Sequence[int], axes: Sequence[str]) -> list[int]:
    """Evaluations that no axis resolves from the front's best: ties of the ideal point.

    Parameters
    ----------
    evaluations : sequence of Evaluation
    front : sequence of int
        Front indices; their per-axis minima are the ideal point.
    axes : sequence of str
        Criteria names (:data:`~.records.CRITERIA_NAMES`).

    Returns
    -------
    list of int
        Ascending indices of the ok, feasible evaluations (on the front or
        not) whose every ``axes`` value is less than that criterion's
        resolution (:data:`~.records.CRITERIA_RESOLUTION`; 0 for a criterion
        without one: only the exact minimum) above the ideal point. Being
        dominated by less than the resolution is not being dominated.
    """
    by_index = {int(e.index): e for e in evaluations}
    ideal = np.array([[by_index[int(i)].value(a) for a in axes] for i in front], dtype=np.float64).min(axis=0)
    res = np.array([CRITERIA_RESOLUTION.get(a, 0.0) for a in axes], dtype=np.float64)
    out = []
    for i, e in sorted(by_index.items()):
        if e.ok and e.feasible:
            v = np.array([e.value(a) for a in axes], dtype=np.float64)
            if np.all(np.isfinite(v)) and (np.all(v - ideal < res) or np.all(v <= ideal)):
                out.append(i)
    return out


def select_member(
    evaluations: Sequence[Evaluation],
    pareto: Sequence[int],
    method: str,
    index: Optional[int] = None,
    *,
    objectives: Optional[Sequence[str]] = None,
) -> tuple[int, str]:
    """Choose one evaluation: the optimality heuristic (Step 5) or a given index.

    Rules
    -----
    * ``index`` given: that evaluation, which must be ok (any ok evaluation,
      on the front or not).
    * ``bofr2`` (``nearest-origin``, paper Eq. 7 and Section 2.4): each front member
      becomes the point (obj1, obj2, QoS) -- (Hausdorff, strain, QoS) by
      default. Each axis is normalised over the front members as
      ``(v - min) / (max - min)`` (0 for every member when ``max == min``);
      the member with the smallest Euclidean norm of the normalised point is
      chosen; exact ties go to the lowest index.
    * ``nearest-origin-resolved``: the same, except that each axis's range
      is floored at the criterion's resolution (:data:`CRITERIA_RESOLUTION`:
      1 um for distances), so that a front spanning less than that along an
      axis does not have its noise stretched to [0, 1].
    * ``sheet`` (``earliest-tied``): the evaluations tied with the front's
      ideal point on every axis (obj1, obj2, QoS) within its resolution
      (:func:`tied_with_best`, on the front or dominated by less than the
      resolution) are equally good answers; the earliest of them is chosen
      (evaluation 0 is the start point, the registrar's defaults; then its
      first poll, which NOMAD generates before any value is known), so that
      noise in the objectives (another tessellation of the CAD or of the
      scan) cannot move the choice. With no such evaluation (a real
      trade-off) ``nearest-origin-resolved`` chooses.
    * ``bofr1`` (paper Section 4): the front member with the smallest second
      objective (stretch); ties go to the lowest index.

    Parameters
    ----------
    evaluations : sequence of Evaluation
    pareto : sequence of int
        Front indices (see :func:`pareto_front`).
    method : str
        ``"bofr2"``, ``"sheet"`` or ``"bofr1"``.
    index : int, optional
        Explicit choice.
    objectives : pair of str, optional
        The objective pair, when not the method's default.

    Returns
    -------
    (int, str)
        The chosen index and a one-line reason.

    Raises
    ------
    InputError
        Unknown method, invalid ``index`` (the message lists the valid ones),
        or an empty front.
    """
    obj = _method_objectives(method, objectives)
    by_index = {int(e.index): e for e in evaluations}
    front = sorted(int(i) for i in pareto)
    if index is not None:
        valid = sorted(i for i, e in by_index.items() if e.ok)
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or int(index) not in valid:
            raise InputError(
                f"select={index!r} is not a successful evaluation; valid indices: {_compact(valid)}"
            )
        i = int(index)
        where = "a Pareto front member" if i in front else "not on the Pareto front"
        feas = "" if by_index[i].feasible else ", infeasible"
        return i, f"chosen by the user: evaluation {i} ({where}{feas})"
    if not front:
        raise InputError("no Pareto front member to select from (no successful feasible evaluation)")
    for i in front:
        if i not in by_index:
            raise InputError(f"Pareto index {i} is not among the evaluations")
    k = len(front)
    rule = get_method(method).selection
    if rule == SMALLEST_SECOND:
        vals = np.array([by_index[i].value(obj[1]) for i in front])
        j = int(np.argmin(vals))  # first minimum: lowest index on ties
        name = obj[1]
        return front[j], (
            f"smallest {_LABELS.get(name, name)} among {k} front member{'s' if k != 1 else ''} "
            f"(BOFR-1 heuristic): {vals[j]:.4g}{_UNITS.get(name, '')}"
        )
    axes = list(dict.fromkeys([obj[0], obj[1], "qos"]))
    label = ", ".join(_LABELS.get(a, a) for a in axes)
    if rule == EARLIEST_TIED:
        tied = tied_with_best(evaluations, front, axes)
        if tied:
            i = tied[0]
            res = ", ".join(f"{CRITERIA_RESOLUTION.get(a, 0.0):g}{_UNITS.get(a, '')}" for a in axes)
            what = "the start point" if i == 0 else ("a front member" if i in front else "dominated by less than that")
            return i, (f"earliest of {len(tied)} evaluation{'s' if len(tied) != 1 else ''} tied with the best of "
                       f"the {k} front member{'s' if k != 1 else ''} on every axis ({label} within {res}): "
                       f"evaluation {i} ({what})")
    pts = np.array([[by_index[i].value(a) for a in axes] for i in front], dtype=np.float64)
    lo = pts.min(axis=0)
    rng = pts.max(axis=0) - lo
    if rule in (NEAREST_ORIGIN_RESOLVED, EARLIEST_TIED):
        rng = np.maximum(rng, [CRITERIA_RESOLUTION.get(a, 0.0) for a in axes])
    norm = np.divide(pts - lo, rng, out=np.zeros_like(pts), where=rng > 0)
    dist = np.sqrt(np.sum(norm**2, axis=1))
    j = int(np.argmin(dist))
    if k == 1:
        return front[0], f"the only Pareto front member (normalised ({label}) distance 0)"
    return front[j], (
        f"nearest the origin of the normalised ({label}) space among {k} front members: "
        f"distance {dist[j]:.3g}"
    )


def recommend(evaluations: Sequence[Evaluation], front: Sequence[int], settings: SearchSettings,
              objectives: tuple[str, str]) -> tuple[Optional[int], str]:
    """The heuristic's choice on ``front`` and why, or None and why nothing could be chosen."""
    if front:
        return select_member(evaluations, front, settings.method, objectives=objectives)
    if not any(e.ok for e in evaluations):
        return None, "nothing selected: no evaluation succeeded"
    return None, (f"nothing selected: every successful evaluation exceeds the elastic strain limit "
                  f"{settings.strain_limit:.4g} (yield {settings.yield_strength_mpa:g} MPa / "
                  f"E {settings.youngs_modulus_mpa:g} MPa)")
