"""Bi-objective parameter search
=============================

BOFR Steps 1-5 (paper Algorithm 1): a black box that registers the SCAN onto
the CAD with a :class:`~bofr_core.registration.Registrar` for given parameters and
returns two criteria; NOMAD 4's DMultiMads (the successor of the paper's
BiMADS) minimises both over the registrar's two parameters; the Pareto front of
the evaluated points; and the optimality heuristic that picks one member.

Objectives and selection per method (paper Sections 2.3, 2.4 and 4):

==========  =======================  ==============================================
method      objectives               selection heuristic
==========  =======================  ==============================================
``bofr2``   (hausdorff, strain)      nearest the origin in normalised (obj1, obj2, QoS)
``sheet``   (hausdorff, strain)      same as ``bofr2``
``bofr1``   (hausdorff, stretch)     smallest second objective (stretch)
==========  =======================  ==============================================

The objective pair can be overridden with :attr:`SearchSettings.objectives`.

Search space. NOMAD sees one variable ``u_i`` in ``[0, 1]`` per registrar
parameter: ``u = (log10(p) - log10(lower)) / (log10(upper) - log10(lower))``
for a log-scale :class:`~bofr_core.registration.Parameter` (``log=True``), and
``u = (p - lower) / (upper - lower)`` otherwise. The start point is the
parameter's ``initial``. With NOMAD's default initial frame (a tenth of each
variable's range) the first polls move by 0.1 decade-fractions of the range.

NOMAD settings (built, validated, in one place: :func:`nomad_parameters`)::

    DIMENSION n                       # number of registrar parameters
    BB_OUTPUT_TYPE OBJ OBJ [PB]       # PB: the elastic-limit constraint
    DMULTIMADS_OPTIMIZATION yes       # bi-objective MADS
    DIRECTION_TYPE ORTHO 2N           # DMultiMads refuses the default ORTHO N+1 QUAD
    MAX_BB_EVAL budget
    BB_MAX_BLOCK_SIZE block_size
    SEED seed
    DISPLAY_DEGREE 0                  # NOMAD prints nothing
    [QUAD_MODEL_SEARCH no, NM_SEARCH no]   # only when model_search=False

Determinism: PyNomad resets NOMAD's random generator and cache at every
``optimize`` call and then reads ``SEED``, so a given (settings, registrar,
inputs) gives the same evaluation sequence every time. The *block size* is part
of the algorithm (it changes which points NOMAD generates), the *number of
worker processes* is not: a block is evaluated in parallel but recorded, warm
started and reported in NOMAD's order, so ``workers=1`` and ``workers=2`` give
identical evaluations, front and selection.

How PyNomad hands points to Python (learned from PyNomad 4.6 and its source):
with ``BB_MAX_BLOCK_SIZE 1`` the callback receives one ``PyNomadEvalPoint`` and
must return an int; with a larger block size it receives a ``PyNomadBlock``
(``size()``, ``get_x(k)``) and must return a list of exactly ``size()`` ints
(1 = success). Blocks are usually smaller than the maximum (search steps
propose one point; the ORTHO 2N poll proposes 2n). Outputs are written with
``x.setBBO(b"f1 f2 [c]")``. The callback is ``noexcept`` in Cython: an escaping
exception is swallowed and a wrong-length return crashes the interpreter, so
:func:`run_search` catches everything inside it and re-raises bugs after NOMAD
returns. A bad parameter line (e.g. ``MEGA_SEARCH_POLL yes`` with DMultiMads)
makes NOMAD print an error and segfault, hence the single validated builder.
NOMAD may exceed ``MAX_BB_EVAL`` by part of a block; the budget is enforced
here (points beyond it are returned as failures, not evaluated, not recorded).
If the start point fails, NOMAD stops after that one evaluation.

Parallel evaluation uses a process pool in the ``fork`` context, created after
the registrar was prepared (children inherit it with the scan, CAD and CAD
query; nothing big is pickled). A registrar's ``field`` callable is only kept
from a worker process if it pickles (module-level functions, instances of
module-level classes); otherwise the evaluation's ``field`` is None. With
NOMAD's model searches on, most blocks hold one point (measured: 40 rounds of
two parallel evaluations for a budget of 50, block size 2 or 4); with
``model_search=False`` 32 rounds, i.e. about 1.3x vs 1.56x faster than serial
on two cores, with an equally good front on the test problems. Blocks still
often hold one or three points: a registrar whose ``register`` takes a
``threads`` keyword gets every worker's threads for the jobs past a block's
last full round (they run mostly alone), so the idle core helps them; it must
return the same result for any value (CPD, measured on A1's 50-evaluation
BOFR-2 search: 15.8 s -> 14.0 s of search wall time, one run each). Only one
NOMAD run can be active per process (NOMAD has static state): concurrent calls
of :func:`run_search` are serialised by a lock.

Elastic limit (end of Section 2.3): the member's largest per-vertex strain
(Eq. 5) must not exceed ``yield / E``. Defaults are Al 7050-T7451 plate
typical values of the Aluminum Association (as listed by ASM/MatWeb): tensile
yield 469 MPa, modulus 71.7 GPa, a limit of 0.654 %. NOMAD gets it as the
progressive-barrier constraint ``max_vertex_strain / limit - 1 <= 0`` (the
brief's ``max_vertex_strain - limit <= 0`` divided by the limit, so NOMAD's
squared violation is not ~1e-6 small).
"""
from __future__ import annotations

import concurrent.futures as cf
from concurrent.futures.process import BrokenProcessPool
import inspect
import itertools
import math
import multiprocessing
import os
import pickle
import threading
import time
from dataclasses import asdict, dataclass, field as dataclass_field
from typing import Any, Callable, Optional, Sequence

import numpy as np

from .. import criteria as _criteria
from ..errors import Cancelled, InputError
from ..mesh import Mesh
from ..progress import CancelToken, Progress, ProgressCallback, emit
from ..proximity import SurfaceQuery
from ..registration.base import Parameter, Registrar
from ..registration.methods import SMALLEST_SECOND, apply_bounds, get_method

SEED = 0
"""Default NOMAD seed: the same front every time."""

DEFAULT_BUDGET = 50
"""Black-box evaluations per search (the paper's Table 7)."""

AL7050_T7451_YIELD_MPA = 469.0
"""Tensile yield strength of Al 7050-T7451, MPa (Aluminum Association typical, via ASM/MatWeb)."""

AL7050_T7451_YOUNGS_MPA = 71_700.0
"""Young's modulus of Al 7050-T7451, MPa (71.7 GPa, average of tension and compression)."""


CRITERIA_NAMES = ("hausdorff", "strain", "stretch", "qos")
"""Criteria an objective may name."""

_LABELS = {"hausdorff": "Hausdorff", "strain": "strain", "stretch": "stretch", "qos": "QoS"}
_UNITS = {"hausdorff": " mm", "strain": "", "stretch": " mm", "qos": " %"}

_MAX_BUDGET = 100_000
_MAX_BLOCK = 64
_MAX_WORKERS = 64
_POLL_SECONDS = 0.05  # how often the parent checks the user's cancel token while workers run

_NOMAD_LOCK = threading.Lock()  # NOMAD keeps static state: one optimisation per process at a time
_FORK_STATE: dict[int, "_BlackBox"] = {}  # read by forked workers (inherited memory)
_RUN_IDS = itertools.count(1)


# --------------------------------------------------------------------------- records
def _json_float(v: float) -> Optional[float]:
    v = float(v)
    return v if math.isfinite(v) else None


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
    ok : bool
        False when the registrar raised or returned non-finite values.
    error : str or None
        Why it failed.
    feasible : bool
        ``ok`` and within the elastic limit (when that limit is enforced).
    warm_start_from : int or None
        Index of the evaluation whose registered vertices were the start.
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
    vertices: Optional[np.ndarray] = dataclass_field(default=None, repr=False, compare=False)
    field: Optional[Callable[[np.ndarray], np.ndarray]] = dataclass_field(default=None, repr=False, compare=False)

    def value(self, name: str) -> float:
        """The criterion ``name`` (one of :data:`CRITERIA_NAMES`)."""
        return float(getattr(self, name))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record: every parameter under its own name, then the criteria (NaN -> None)."""
        d: dict[str, Any] = {"index": self.index}
        d.update({k: float(v) for k, v in self.params.items()})
        for k in ("hausdorff", "strain", "stretch", "qos", "max_vertex_strain", "seconds", "register_seconds",
                  "criteria_seconds"):
            d[k] = _json_float(getattr(self, k))
        d.update(
            iterations=int(self.iterations),
            ok=bool(self.ok),
            error=self.error,
            feasible=bool(self.feasible),
            warm_start_from=self.warm_start_from,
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
            criteria_seconds=f("criteria_seconds"),
        )


@dataclass
class SearchSettings:
    """Settings of :func:`run_search` (validated by :func:`nomad_parameters`).

    Attributes
    ----------
    method : str
        ``"bofr2"``, ``"bofr1"`` or ``"sheet"`` (see the module table).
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

    @property
    def selected_evaluation(self) -> Optional[Evaluation]:
        """The chosen evaluation, or None."""
        return None if self.selected is None else self.evaluations[self.selected]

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
        )


# --------------------------------------------------------------------------- front & selection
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
    * ``bofr2`` / ``sheet`` (paper Eq. 7 and Section 2.4): each front member
      becomes the point (obj1, obj2, QoS) -- (Hausdorff, strain, QoS) by
      default. Each axis is normalised over the front members as
      ``(v - min) / (max - min)`` (0 for every member when ``max == min``);
      the member with the smallest Euclidean norm of the normalised point is
      chosen; exact ties go to the lowest index.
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
    if get_method(method).selection == SMALLEST_SECOND:
        vals = np.array([by_index[i].value(obj[1]) for i in front])
        j = int(np.argmin(vals))  # first minimum: lowest index on ties
        name = obj[1]
        return front[j], (
            f"smallest {_LABELS.get(name, name)} among {k} front member{'s' if k != 1 else ''} "
            f"(BOFR-1 heuristic): {vals[j]:.4g}{_UNITS.get(name, '')}"
        )
    axes = list(dict.fromkeys([obj[0], obj[1], "qos"]))
    pts = np.array([[by_index[i].value(a) for a in axes] for i in front], dtype=np.float64)
    lo = pts.min(axis=0)
    rng = pts.max(axis=0) - lo
    norm = np.divide(pts - lo, rng, out=np.zeros_like(pts), where=rng > 0)
    dist = np.sqrt(np.sum(norm**2, axis=1))
    j = int(np.argmin(dist))
    label = ", ".join(_LABELS.get(a, a) for a in axes)
    if k == 1:
        return front[0], f"the only Pareto front member (normalised ({label}) distance 0)"
    return front[j], (
        f"nearest the origin of the normalised ({label}) space among {k} front members: "
        f"distance {dist[j]:.3g}"
    )


# --------------------------------------------------------------------------- validation & NOMAD
def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(float(v))


def _search_parameters(registrar: Any, settings: SearchSettings) -> list[Parameter]:
    """The registrar's parameters with the settings' bounds applied (validated)."""
    params = list(getattr(registrar, "parameters", ()) or ())
    if not params:
        raise InputError(f"registrar {getattr(registrar, 'name', registrar)!r} has no searchable parameters")
    names = [p.name for p in params]
    if len(set(names)) != len(names):
        raise InputError(f"registrar parameters have duplicate names: {names}")
    reserved = {"index", "hausdorff", "strain", "stretch", "qos", "max_vertex_strain", "seconds", "register_seconds",
                "criteria_seconds",
                "iterations", "ok", "error", "feasible", "warm_start_from"}
    clash = reserved.intersection(names)
    if clash:
        raise InputError(f"registrar parameter names {sorted(clash)} clash with evaluation record keys")
    params = list(apply_bounds(params, settings.bounds))
    for p in params:
        if not (math.isfinite(p.lower) and math.isfinite(p.upper) and p.lower < p.upper):
            raise InputError(f"parameter {p.name}: bounds ({p.lower}, {p.upper}) are not finite and increasing")
    return params


def validate_settings(settings: SearchSettings) -> None:
    """Check every setting's type and range; raise :class:`InputError` naming the bad one."""
    s = settings
    get_method(s.method)
    if not _is_int(s.budget) or not (1 <= s.budget <= _MAX_BUDGET):
        raise InputError(f"search budget must be an integer in [1, {_MAX_BUDGET}], got {s.budget!r}")
    if not _is_int(s.seed) or not (0 <= s.seed <= 2**31 - 1):
        raise InputError(f"search seed must be an integer in [0, 2**31 - 1], got {s.seed!r}")
    if not _is_real(s.noise) or s.noise <= 0:
        raise InputError(f"scanner noise must be a positive number of mm, got {s.noise!r}")
    if not _is_int(s.workers) or not (1 <= s.workers <= _MAX_WORKERS):
        raise InputError(f"workers must be an integer in [1, {_MAX_WORKERS}], got {s.workers!r}")
    if not _is_int(s.block_size) or not (1 <= s.block_size <= _MAX_BLOCK):
        raise InputError(f"block_size must be an integer in [1, {_MAX_BLOCK}], got {s.block_size!r}")
    for name in ("elastic_limit", "warm_start", "model_search"):
        if not isinstance(getattr(s, name), (bool, np.bool_)):
            raise InputError(f"{name} must be True or False, got {getattr(s, name)!r}")
    for name in ("yield_strength_mpa", "youngs_modulus_mpa"):
        v = getattr(s, name)
        if not _is_real(v) or v <= 0:
            raise InputError(f"{name} must be a positive number (MPa), got {v!r}")
    if s.select is not None and (not _is_int(s.select) or not (0 <= s.select < s.budget)):
        raise InputError(f"select must be None or an evaluation index in [0, {s.budget - 1}], got {s.select!r}")
    if s.objectives is not None:
        try:
            a, b = s.objectives
        except (TypeError, ValueError):
            raise InputError(f"objectives must be a pair of criteria names, got {s.objectives!r}") from None
        if a not in CRITERIA_NAMES or b not in CRITERIA_NAMES or a == b:
            raise InputError(f"objectives must be two different names from {CRITERIA_NAMES}, got {s.objectives!r}")


def nomad_parameters(settings: SearchSettings, dimension: int) -> list[str]:
    """The NOMAD parameter lines of a search (the only place they are built).

    Parameters
    ----------
    settings : SearchSettings
        Validated here first (NOMAD segfaults on bad parameters).
    dimension : int
        Number of searched parameters, 1 .. 50.

    Returns
    -------
    list of str
        Lines for ``PyNomad.optimize`` (bounds and start point are passed separately).
    """
    validate_settings(settings)
    if not _is_int(dimension) or not (1 <= dimension <= 50):
        raise InputError(f"the search needs 1 to 50 parameters, got {dimension!r}")
    outputs = "OBJ OBJ" + (" PB" if settings.elastic_limit else "")
    lines = [
        f"DIMENSION {int(dimension)}",
        f"BB_OUTPUT_TYPE {outputs}",
        "DMULTIMADS_OPTIMIZATION yes",
        "DIRECTION_TYPE ORTHO 2N",
        f"MAX_BB_EVAL {int(settings.budget)}",
        f"BB_MAX_BLOCK_SIZE {int(settings.block_size)}",
        f"SEED {int(settings.seed)}",
        "DISPLAY_DEGREE 0",
    ]
    if not settings.model_search:
        lines += ["QUAD_MODEL_SEARCH no", "NM_SEARCH no"]
    return lines


class _Space:
    """Registrar parameters <-> NOMAD's unit box (log10 scale for log parameters)."""

    def __init__(self, params: Sequence[Parameter]) -> None:
        self.params = list(params)
        self.lo = np.array([math.log10(p.lower) if p.log else p.lower for p in params])
        self.hi = np.array([math.log10(p.upper) if p.log else p.upper for p in params])

    def to_unit(self, values: dict[str, float]) -> list[float]:
        u = []
        for k, p in enumerate(self.params):
            t = math.log10(values[p.name]) if p.log else float(values[p.name])
            u.append(float(np.clip((t - self.lo[k]) / (self.hi[k] - self.lo[k]), 0.0, 1.0)))
        return u

    def from_unit(self, u: Sequence[float]) -> dict[str, float]:
        out = {}
        for k, p in enumerate(self.params):
            t = self.lo[k] + float(np.clip(u[k], 0.0, 1.0)) * (self.hi[k] - self.lo[k])
            v = 10.0**t if p.log else t
            out[p.name] = float(np.clip(v, p.lower, p.upper))
        return out


# --------------------------------------------------------------------------- black box
class ProcessCancelToken(CancelToken):
    """A :class:`~bofr_core.progress.CancelToken` that forked worker processes see.

    Backed by a ``multiprocessing`` Event of the given context instead of a
    ``threading`` Event; create it before forking.
    """

    def __init__(self, context: Any = None) -> None:
        ctx = context if context is not None else multiprocessing.get_context("fork")
        self._event = ctx.Event()


class _BlackBox:
    """What one evaluation needs; shared with forked workers through memory."""

    def __init__(
        self,
        registrar: Any,
        scan: Mesh,
        cad: Mesh,
        cad_query: SurfaceQuery,
        noise: float,
        strain_limit: Optional[float],
        warm: bool,
    ) -> None:
        self.registrar = registrar
        self.scan = scan
        self.cad = cad
        self.cad_query = cad_query
        self.noise = float(noise)
        self.strain_limit = strain_limit
        self.warm = warm
        self.takes_threads = _accepts(registrar, "threads")
        self.cancel: Optional[CancelToken] = None  # the token workers check

    def __call__(
        self,
        params: dict[str, float],
        initial: Optional[np.ndarray],
        cancel: Optional[CancelToken],
        keep_field: str = "always",
        threads: int = 1,
    ) -> dict[str, Any]:
        """Register and measure. Exceptions become data: status ``ok``, ``failed`` or ``cancelled``.

        ``threads`` is passed to registrars whose ``register`` accepts it (a
        speed hint: results must not depend on it).
        """
        t0 = time.perf_counter()
        res: dict[str, Any] = {"status": "failed", "error": None, "iterations": 0, "vertices": None,
                               "field": None, "scalars": None, "max_vertex_strain": math.nan}
        try:
            kwargs: dict[str, Any] = {"progress": None, "cancel": cancel}
            if initial is not None:
                kwargs["initial"] = initial
            if threads > 1 and self.takes_threads:
                kwargs["threads"] = int(threads)
            out = self.registrar.register(dict(params), **kwargs)
            t_reg = time.perf_counter()
            res["register_seconds"] = t_reg - t0
            res["iterations"] = int(getattr(out, "iterations", 0) or 0)
            v = np.asarray(out.vertices, dtype=np.float64)
            if v.shape != self.scan.vertices.shape:
                raise ValueError(f"registrar returned vertices of shape {v.shape}, expected {self.scan.vertices.shape}")
            if not np.all(np.isfinite(v)):
                raise FloatingPointError("registrar returned non-finite vertices (diverged)")
            c = _criteria.evaluate(self.scan, v, self.cad, noise=self.noise, cad_query=self.cad_query)
            res["criteria_seconds"] = time.perf_counter() - t_reg
            sc = c.scalars()
            mvs = float(np.max(c.vertex_strain)) if c.vertex_strain.size else 0.0
            if not all(math.isfinite(x) for x in sc.values()) or not math.isfinite(mvs):
                raise FloatingPointError(f"non-finite criteria {sc}")
            res.update(status="ok", vertices=v, scalars=sc, max_vertex_strain=mvs)
            f = getattr(out, "field", None)
            if f is not None and keep_field == "picklable":
                try:
                    pickle.dumps(f)
                except Exception:
                    f = None
            res["field"] = f
        except Cancelled:
            res["status"] = "cancelled"
        except Exception as e:  # a failing black box is data, not a crash
            res["error"] = f"{type(e).__name__}: {e}"
        res["seconds"] = time.perf_counter() - t0
        return res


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


def _child_evaluate(run_id: int, params: dict[str, float], initial: Optional[np.ndarray],
                    threads: int = 1) -> dict[str, Any]:
    bb = _FORK_STATE[run_id]
    return bb(params, initial, bb.cancel, keep_field="picklable", threads=threads)


def _accepts(registrar: Any, keyword: str) -> bool:
    """Whether ``registrar.register`` takes the optional keyword ``keyword``."""
    try:
        sig = inspect.signature(registrar.register)
    except (TypeError, ValueError):
        return False
    return keyword in sig.parameters


def _accepts_initial(registrar: Any) -> bool:
    return _accepts(registrar, "initial")


def _threads_per_job(n_jobs: int, workers: int) -> list[int]:
    """Threads for each of a block's jobs on ``workers`` processes.

    A block that does not fill the pool leaves cores idle (DMultiMads often
    proposes one or three points): the jobs past the last full round get all
    the workers' threads, since they run (mostly) alone.
    """
    full = n_jobs - n_jobs % workers
    return [1 if k < full else workers for k in range(n_jobs)]


# --------------------------------------------------------------------------- the run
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

    # ---------------------------------------------------------------- pool
    def start_pool(self, workers: int) -> None:
        ctx = multiprocessing.get_context("fork")
        self.shared_cancel = ProcessCancelToken(ctx)
        self.bb.cancel = self.shared_cancel
        self.run_id = next(_RUN_IDS)
        _FORK_STATE[self.run_id] = self.bb
        self._ctx = ctx
        self._workers = workers
        self._new_executor()

    def _new_executor(self) -> None:
        self.executor = cf.ProcessPoolExecutor(max_workers=self._workers, mp_context=self._ctx,
                                               initializer=_child_init, initargs=(os.getpid(),))
        # Fork every worker now, outside NOMAD's callback where possible.
        for f in [self.executor.submit(_child_ping) for _ in range(self._workers)]:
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
            max_vertex_strain=mvs,
            iterations=int(res["iterations"]),
            seconds=float(res["seconds"]),
            register_seconds=float(res.get("register_seconds", math.nan)),
            criteria_seconds=float(res.get("criteria_seconds", math.nan)),
            ok=ok,
            error=res["error"],
            feasible=bool(feasible),
            warm_start_from=warm_from,
            vertices=res["vertices"],
            field=res["field"],
        )
        self.evaluations.append(ev)
        self.units.append(u)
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
                res = self.bb(params, init, self.user_cancel)
                if res["status"] == "cancelled":
                    self.cancelled = True
                out.append(res)
        return out

    def _parallel(self, jobs: list) -> list[Optional[dict]]:
        assert self.executor is not None and self.shared_cancel is not None
        threads = _threads_per_job(len(jobs), self._workers)
        futs = [self.executor.submit(_child_evaluate, self.run_id, params, init, th)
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
                out.append({"status": "failed", "error": f"{type(e).__name__}: {e}", "iterations": 0,
                            "vertices": None, "field": None, "scalars": None,
                            "max_vertex_strain": math.nan, "seconds": 0.0})
        if self.shared_cancel.cancelled:
            self.cancelled = True
        if broken and not self.cancelled:
            # A worker died (e.g. a crash inside the registrar): retry each affected
            # point alone in a fresh pool, so only the culprit is marked failed.
            for k in broken:
                self.executor.shutdown(wait=True, cancel_futures=True)
                self._new_executor()
                _x, _u, params, init, _src = jobs[k]
                f = self.executor.submit(_child_evaluate, self.run_id, params, init)
                try:
                    out[k] = f.result()
                except BrokenProcessPool:
                    out[k] = {"status": "failed", "error": "the worker process died during the registration",
                              "iterations": 0, "vertices": None, "field": None, "scalars": None,
                              "max_vertex_strain": math.nan, "seconds": 0.0}
                    self.executor.shutdown(wait=True, cancel_futures=True)
                    self._new_executor()
        return out

    def callback(self, block: Any) -> Any:
        """PyNomad's callback: a PyNomadEvalPoint (block size 1) or a PyNomadBlock."""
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
    warm = bool(settings.warm_start and _accepts_initial(registrar))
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
    index_of = {u: e.index for u, e in zip(run.units, evaluations)}
    nomad_front: list[int] = []
    for x in result_raw.get("x_best_feas", []) or []:
        key = tuple(float(c) for c in x)
        i = index_of.get(key)
        if i is None and run.units:  # fall back to the nearest recorded point (rounding)
            d = [math.fsum((a - b) ** 2 for a, b in zip(key, u)) for u in run.units]
            j = int(np.argmin(d))
            i = evaluations[j].index if d[j] < 1e-20 else None
        if i is not None and evaluations[i].ok:
            nomad_front.append(i)
    nomad_front = sorted(set(nomad_front))

    recommended, reason = _heuristic(evaluations, front, settings, objectives)
    selected = recommended
    if settings.select is not None:
        try:
            selected, reason = select_member(evaluations, front, settings.method, settings.select,
                                             objectives=objectives)
        except InputError as e:  # e.g. that evaluation failed: keep the search, say so
            reason = f"{e}; fell back to the heuristic: {reason}"
    if run.cancelled:
        reason = f"search cancelled after {len(evaluations)} evaluations; {reason}"

    return SearchResult(
        evaluations=evaluations,
        pareto=front,
        selected=selected,
        selection_reason=reason,
        cancelled=run.cancelled,
        objectives=objectives,
        parameters=[{"name": p.name, "lower": p.lower, "upper": p.upper, "initial": p.initial,
                     "log": p.log, "doc": p.doc} for p in params],
        nomad_pareto=nomad_front,
        seconds=time.perf_counter() - t0,
        stop_reason=str(result_raw.get("stop_reason", "")),
        nomad_parameters=lines,
        settings=settings.to_dict(),
        recommended=recommended,
    )


def _heuristic(evaluations: Sequence[Evaluation], front: Sequence[int], settings: SearchSettings,
               objectives: tuple[str, str]) -> tuple[Optional[int], str]:
    if front:
        return select_member(evaluations, front, settings.method, objectives=objectives)
    if not any(e.ok for e in evaluations):
        return None, "nothing selected: no evaluation succeeded"
    return None, (f"nothing selected: every successful evaluation exceeds the elastic strain limit "
                  f"{settings.strain_limit:.4g} (yield {settings.yield_strength_mpa:g} MPa / "
                  f"E {settings.youngs_modulus_mpa:g} MPa)")
