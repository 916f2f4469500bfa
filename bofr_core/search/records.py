"""Search records
==============

What a search produces and is given: one :class:`Evaluation` per black-box
call, the :class:`SearchSettings` and the :class:`SearchResult`, each with its
JSON form; and the search's default constants.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field as dataclass_field
from typing import Any, Callable, Optional

import numpy as np

from .. import criteria as _criteria
from ..files import json_float
from ..registration.methods import get_method

SEED = 0
"""Default NOMAD seed: the same front every time."""

DEFAULT_BUDGET = 50
"""Black-box evaluations per search (the paper's Table 7)."""

AL7050_T7451_YIELD_MPA = 469.0
"""Tensile yield strength of Al 7050-T7451, MPa (Aluminum Association typical, via ASM/MatWeb)."""

AL7050_T7451_YOUNGS_MPA = 71_700.0
"""Young's modulus of Al 7050-T7451, MPa (71.7 GPa, average of tension and compression)."""

CRITERIA_NAMES = ("hausdorff", "strain", "stretch", "qos", "fit")
"""Criteria an objective may name (``fit``: :func:`bofr_core.criteria.robust_fit`)."""

CRITERIA_RESOLUTION = {"hausdorff": 1e-3, "fit": 1e-3, "stretch": 1e-3, "strain": 1e-6, "qos": 1.0}
"""Smallest difference of each criterion that counts as a trade-off (mm, -, mm, -, percent): 1 um
(a 25th of the scanner noise), a microstrain, one percentage point of QoS. Used by the
``nearest-origin-resolved`` and ``earliest-tied`` selection rules (:mod:`bofr_core.registration.methods`):
differences below it are ties."""

_FLOAT_KEYS = ("hausdorff", "strain", "stretch", "qos", "fit", "max_vertex_strain", "seconds", "register_seconds",
               "criteria_seconds")
RECORD_KEYS = ("index",) + _FLOAT_KEYS + ("iterations", "ok", "error", "feasible", "warm_start_from", "converged")
"""Keys of :meth:`Evaluation.to_dict` besides the parameters' (no parameter may take one)."""


@dataclass
class Evaluation:
    """One black-box evaluation.

    Attributes
    ----------
    index : int
        Position in the search, 0-based, in NOMAD's order.
    params : dict
        Registrar parameters, in their own units.
    hausdorff, strain, stretch, qos : float
        Criteria of the registration (mm, -, mm, %); NaN when it failed.
    max_vertex_strain : float
        Largest per-vertex strain (Eq. 5), for the elastic limit; NaN on failure.
    iterations : int
        Registrar iterations.
    seconds : float
        Wall time of registration plus criteria.
    register_seconds, criteria_seconds : float
        Its two parts (NaN when the evaluation failed before them).
    fit : float
        Robust two-way fit distance (mm, :func:`bofr_core.criteria.robust_fit`);
        NaN when it failed (or in a result file written before it existed).
    ok : bool
        False when the registrar raised or returned non-finite values.
    error : str or None
        Why it failed.
    feasible : bool
        ``ok`` and within the elastic limit (when that limit is enforced).
    warm_start_from : int or None
        Index of the evaluation whose registered vertices were the start.
    converged : bool or None
        Whether the registrar's own stopping test was met (False: it stopped
        at its iteration cap); None when it failed or in older result files.
    vertices : ndarray, shape (n, 3) or None
        Registered scan vertices (in memory only).
    field : callable or None
        The registrar's displacement field (in memory only).
    """

    index: int
    params: dict[str, float]
    hausdorff: float
    strain: float
    stretch: float
    qos: float
    max_vertex_strain: float
    iterations: int
    seconds: float
    ok: bool
    error: Optional[str]
    feasible: bool
    warm_start_from: Optional[int] = None
    register_seconds: float = math.nan
    criteria_seconds: float = math.nan
    fit: float = math.nan
    converged: Optional[bool] = None
    vertices: Optional[np.ndarray] = dataclass_field(default=None, repr=False, compare=False)
    field: Optional[Callable[[np.ndarray], np.ndarray]] = dataclass_field(default=None, repr=False, compare=False)

    def value(self, name: str) -> float:
        """The criterion ``name`` (one of :data:`CRITERIA_NAMES`)."""
        return float(getattr(self, name))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record: every parameter under its own name, then the criteria (NaN -> None)."""
        d: dict[str, Any] = {"index": self.index}
        d.update({k: float(v) for k, v in self.params.items()})
        for k in _FLOAT_KEYS:
            d[k] = json_float(getattr(self, k))
        d.update(
            iterations=int(self.iterations),
            ok=bool(self.ok),
            error=self.error,
            feasible=bool(self.feasible),
            warm_start_from=self.warm_start_from,
            converged=None if self.converged is None else bool(self.converged),
        )
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], param_names: list[str]) -> "Evaluation":
        """Inverse of :meth:`to_dict` (no vertices); ``param_names`` from ``SearchResult.parameters``."""

        def f(key: str) -> float:
            v = d.get(key)
            return float("nan") if v is None else float(v)

        return cls(
            index=int(d["index"]), params={n: float(d[n]) for n in param_names},
            hausdorff=f("hausdorff"), strain=f("strain"), stretch=f("stretch"), qos=f("qos"),
            max_vertex_strain=f("max_vertex_strain"), iterations=int(d.get("iterations", 0)),
            seconds=f("seconds"), ok=bool(d["ok"]), error=d.get("error"), feasible=bool(d.get("feasible", True)),
            warm_start_from=d.get("warm_start_from"), register_seconds=f("register_seconds"),
            criteria_seconds=f("criteria_seconds"), fit=f("fit"), converged=d.get("converged"),
        )


@dataclass
class SearchSettings:
    """Settings of :func:`run_search` (checked by :func:`validate_settings`).

    Attributes
    ----------
    method : str
        ``"bofr2"``, ``"bofr1"`` or ``"sheet"`` (:mod:`bofr_core.registration.methods`).
    budget : int
        Black-box evaluations (hard cap).
    seed : int
        NOMAD seed, 0 .. 2**31 - 1.
    noise : float
        Scanner noise, mm: the QoS threshold (Eq. 7).
    workers : int
        Processes evaluating a block in parallel (1: in this process).
    block_size : int
        NOMAD's ``BB_MAX_BLOCK_SIZE``; changes the search path, unlike ``workers``.
    elastic_limit : bool
        Make members whose largest vertex strain exceeds yield / E infeasible.
    yield_strength_mpa, youngs_modulus_mpa : float
        Material for the elastic limit (defaults Al 7050-T7451).
    bounds : dict or None
        ``{name: (lower, upper)}`` overriding registrar parameter bounds.
    warm_start : bool
        Start each registration from the vertices of the nearest earlier
        evaluation, when the registrar's ``register`` accepts ``initial=``.
    select : int or None
        Choose this evaluation instead of the heuristic.
    objectives : tuple of two str or None
        Override the method's objective pair (names from :data:`CRITERIA_NAMES`).
    model_search : bool
        NOMAD's quadratic-model and Nelder-Mead search steps (on by default);
        off gives larger blocks (better parallel use) at some cost in front quality.
    time_limit : float or None
        Seconds for the whole search (``--time-limit``; None: no limit). When
        it is up nothing new starts and running evaluations are stopped.
    eval_time_factor, eval_time_floor : float
        Each evaluation after the first may take ``max(factor x first, floor)``
        seconds; over that it is stopped and recorded as failed
        (:mod:`bofr_core.search._guard`).
    """

    method: str = "bofr2"
    budget: int = DEFAULT_BUDGET
    seed: int = SEED
    noise: float = _criteria.DEFAULT_NOISE_MM
    workers: int = 2
    block_size: int = 2
    elastic_limit: bool = False
    yield_strength_mpa: float = AL7050_T7451_YIELD_MPA
    youngs_modulus_mpa: float = AL7050_T7451_YOUNGS_MPA
    bounds: Optional[dict[str, tuple[float, float]]] = None
    warm_start: bool = True
    select: Optional[int] = None
    objectives: Optional[tuple[str, str]] = None
    model_search: bool = True
    time_limit: Optional[float] = None
    eval_time_factor: float = 10.0
    eval_time_floor: float = 10.0

    @property
    def strain_limit(self) -> float:
        """Elastic strain limit ``yield / E`` (dimensionless)."""
        return float(self.yield_strength_mpa) / float(self.youngs_modulus_mpa)

    def objective_names(self) -> tuple[str, str]:
        """The objective pair in use."""
        if self.objectives is not None:
            return (str(self.objectives[0]), str(self.objectives[1]))
        return get_method(self.method).objectives

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready copy."""
        d = asdict(self)
        if d["bounds"] is not None:
            d["bounds"] = {k: [float(a), float(b)] for k, (a, b) in d["bounds"].items()}
        if d["objectives"] is not None:
            d["objectives"] = list(d["objectives"])
        return d


@dataclass
class SearchResult:
    """Outcome of :func:`run_search`.

    Attributes
    ----------
    evaluations : list of Evaluation
        Every recorded evaluation, in NOMAD's order (``evaluations[i].index == i``).
    pareto : list of int
        Indices of the non-dominated ok and feasible evaluations, ascending.
    selected : int or None
        Index of the chosen member (None if nothing succeeded / was feasible).
    selection_reason : str
        Why it was chosen.
    cancelled : bool
        The user cancelled; ``evaluations`` holds what finished before.
    objectives : tuple of two str
        The minimised criteria.
    parameters : list of dict
        The searched parameters (name, lower, upper, initial, log, doc).
    nomad_pareto : list of int
        The front NOMAD itself reported (``x_best_feas``), mapped to indices.
    seconds : float
        Wall time of the search.
    stop_reason : str
        NOMAD's stop reason.
    nomad_parameters : list of str
        The NOMAD parameter lines used.
    settings : dict
        The settings, JSON-ready.
    recommended : int or None
        The heuristic's choice (equals ``selected`` unless ``select`` chose another).
    time_guard : dict
        The time limits used and what they stopped (:class:`~._guard.TimeGuard`).
    """

    evaluations: list[Evaluation]
    pareto: list[int]
    selected: Optional[int]
    selection_reason: str
    cancelled: bool
    objectives: tuple[str, str]
    parameters: list[dict]
    nomad_pareto: list[int]
    seconds: float
    stop_reason: str = ""
    nomad_parameters: list[str] = dataclass_field(default_factory=list)
    settings: dict[str, Any] = dataclass_field(default_factory=dict)
    recommended: Optional[int] = None
    time_guard: dict[str, Any] = dataclass_field(default_factory=dict)
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (no vertices, no fields)."""
        return {
            "objectives": list(self.objectives),
            "parameters": [dict(p) for p in self.parameters],
            "evaluations": [e.to_dict() for e in self.evaluations],
            "pareto": list(self.pareto),
            "nomad_pareto": list(self.nomad_pareto),
            "selected": self.selected,
            "recommended": self.recommended,
            "time_guard": dict(self.time_guard),
            "selection_reason": self.selection_reason,
            "cancelled": bool(self.cancelled),
            "seconds": float(self.seconds),
            "stop_reason": self.stop_reason,
            "nomad_parameters": list(self.nomad_parameters),
            "settings": dict(self.settings),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SearchResult":
        """Inverse of :meth:`to_dict` (evaluations without vertices)."""
        names = [p["name"] for p in d.get("parameters", [])]
        return cls(
            evaluations=[Evaluation.from_dict(e, names) for e in d["evaluations"]],
            pareto=[int(i) for i in d["pareto"]], selected=d.get("selected"),
            selection_reason=d.get("selection_reason", ""), cancelled=bool(d.get("cancelled", False)),
            objectives=tuple(d.get("objectives", ("hausdorff", "strain"))), parameters=list(d.get("parameters", [])),
            nomad_pareto=[int(i) for i in d.get("nomad_pareto", [])], seconds=float(d.get("seconds", 0.0)),
            stop_reason=d.get("stop_reason", ""), nomad_parameters=list(d.get("nomad_parameters", [])),
            settings=dict(d.get("settings", {})), recommended=d.get("recommended"),
            time_guard=dict(d.get("time_guard") or {}),
        )
