"""Methods
=======

The one registry of inspection methods. Every per-method question (CLI
choices, GUI labels, report names, objectives, selection rule, default
budget, NOMAD block shape, bounds) is answered here, nowhere else.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Optional, Sequence

from ..errors import InputError
from .base import Parameter, Registrar

#: Selection rules of :func:`bofr_core.search.select_member`.
NEAREST_ORIGIN = "nearest-origin"   # paper Eq. 7: normalised (obj1, obj2, QoS), smallest norm
SMALLEST_SECOND = "smallest-second"  # BOFR-1: smallest second objective
# Eq. 7 with each axis's range floored at its criterion's resolution
# (bofr_core.search.CRITERIA_RESOLUTION): differences below it are ties, not a trade-off.
NEAREST_ORIGIN_RESOLVED = "nearest-origin-resolved"
# The earliest evaluation tied with the front's best value on every axis (obj1, obj2, QoS) within
# its resolution: a choice that the objectives' noise cannot move; nearest-origin-resolved when
# no evaluation is tied on every axis (a real trade-off). docs/search.md, "Objectives and selection".
EARLIEST_TIED = "earliest-tied"


def _sheet(w: float) -> Registrar:
    from .sheet import SheetRegistrar

    return SheetRegistrar()


def _cpd(w: float) -> Registrar:
    from .cpd_registrar import CPDRegistrar

    return CPDRegistrar(w=w)


@dataclass(frozen=True)
class Method:
    """One inspection method.

    Attributes
    ----------
    name : str
        Key used on the command line, in settings and in result files.
    label : str
        Short name for the GUI's method menu.
    description : str
        One line for reports.
    objectives : (str, str)
        The search's two objectives (criteria names).
    selection : str
        :data:`NEAREST_ORIGIN`, :data:`NEAREST_ORIGIN_RESOLVED`, :data:`EARLIEST_TIED` or
        :data:`SMALLEST_SECOND`.
    default_evals : int
        Default black-box budget.
    block_size : int
        NOMAD block size (points evaluated in parallel).
    model_search : bool
        NOMAD's model searches on.
    uses_outlier_weight : bool
        Whether the CPD outlier weight ``w`` applies.
    factory : callable
        ``factory(w) -> Registrar``.
    search_triangles : int or None
        Coarse-to-fine: the search registers a copy of the scan simplified to
        this many triangles, and the selected member is then registered once
        more, from there, on the full registration mesh (None: the search
        registers the full registration mesh).
    """

    name: str
    label: str
    description: str
    objectives: tuple[str, str]
    selection: str
    default_evals: int
    block_size: int
    model_search: bool
    uses_outlier_weight: bool
    factory: Callable[[float], Registrar]
    search_triangles: Optional[int] = None


# The thin sheet's registration hardly depends on its two parameters inside
# their bounds (issue 11: every member fits within 0.03 um of the others, only
# the strain changes), so 5 evaluations (the start point and its first poll),
# on the scan simplified to 4,000
# triangles, are enough (more find members with a little less strain, not a
# better inspection); the selected one is then registered again on the full
# registration mesh (docs/registration-sheet.md). Its front is flat (fits within
# hundredths of a micrometre, strains within a microstrain), so which member is
# least strained is noise: another tessellation of the CAD (case B, STEP) or of
# the scan (R4, a point cloud: a dent by 23 um) moved the choice (issues 13, 10).
# It selects the earliest evaluation tied with the best on every axis (the start
# point when it is tied), which that noise cannot move; on 28 held-out
# variants it chose one of the first five with a budget of 8 (evaluation 0 on
# 27), so the default budget is those five (benchmarks/held_out.py). CPD
# evaluations cost about 1 s each: with model searches off and blocks of 4 poll
# points both cores work (case A1, 50 evaluations: 31-34 s instead of 48 s,
# same member).
# The CPD methods search the full registration mesh on purpose (search_triangles None): on a
# copy simplified to 4,000 triangles the same (lam, beta) lands 2-14 mm (p95) away from the
# full-resolution run, since CPD's converged sigma2 grows with the centroid spacing (2-4x) and
# its regularisation is lam * sigma2, so the coarse search picks other members; with the
# selected one refined cold on the full mesh, BOFR-2 took 0.55-0.60x the time (flat panel, A1)
# but its fit p95 worsened on 5 of 6 cases (B 26 -> 566 um), and BOFR-1's C and D rows moved
# (issue 11: benchmarks/results/bofr2_coarse_to_fine.md).
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("sheet", "Thin sheet (default)", "thin-sheet registrar (bending free, stretch penalised)",
               ("fit", "strain"), EARLIEST_TIED, 5, 2, True, False, _sheet, search_triangles=4000),
        Method("bofr2", "BOFR-2: nonrigid CPD, QoS selection",
               "BOFR-2: nonrigid CPD, objectives Hausdorff / strain, QoS selection",
               ("hausdorff", "strain"), NEAREST_ORIGIN, 50, 4, False, True, _cpd),
        Method("bofr1", "BOFR-1: nonrigid CPD, smallest stretch",
               "BOFR-1: nonrigid CPD, objectives Hausdorff / stretch",
               ("hausdorff", "stretch"), SMALLEST_SECOND, 50, 4, False, True, _cpd),
    )
}
DEFAULT_METHOD = "sheet"


def get_method(name: str) -> Method:
    """The registry entry of ``name``; InputError listing the methods otherwise."""
    try:
        return METHODS[name]
    except (KeyError, TypeError):
        raise InputError(f"unknown method {name!r}: choose one of {', '.join(METHODS)}") from None


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v))


def apply_bounds(parameters: Sequence[Parameter],
                 bounds: Optional[Mapping[str, Sequence[float]]]) -> tuple[Parameter, ...]:
    """The parameters with user bounds applied: the one bounds validator.

    Parameters
    ----------
    parameters : sequence of Parameter
    bounds : mapping or None
        ``{name: (lower, upper)}``.

    Raises
    ------
    InputError
        Unknown names, a bound that is not a pair of finite numbers with
        lower < upper, or lower <= 0 on a log-scale parameter.
    """
    params = tuple(parameters)
    if not bounds:
        return params
    if not isinstance(bounds, Mapping):
        raise InputError("bounds must be a mapping {parameter name: (lower, upper)}")
    names = [p.name for p in params]
    unknown = set(bounds) - set(names)
    if unknown:
        raise InputError(f"bounds given for unknown parameter(s) {', '.join(sorted(map(str, unknown)))}: "
                         f"the parameters are {', '.join(names)}")
    out = []
    for p in params:
        if p.name not in bounds:
            out.append(p)
            continue
        try:
            lo, hi = bounds[p.name]
        except (TypeError, ValueError):
            raise InputError(f"bounds of {p.name} must be a pair (lower, upper)") from None
        if hasattr(lo, "item"):
            lo, hi = lo.item(), getattr(hi, "item", lambda: hi)()
        if not (_is_real(lo) and _is_real(hi) and float(lo) < float(hi)):
            raise InputError(f"bounds of {p.name} must be finite numbers with lower < upper, got ({lo}, {hi})")
        if p.log and float(lo) <= 0:
            raise InputError(f"bounds of {p.name} (log scale) need lower > 0, got {lo}")
        out.append(p.with_bounds(float(lo), float(hi)))
    return tuple(out)


def make_registrar(method: str, *, w: float = 0.1,
                   bounds: Optional[Mapping[str, Sequence[float]]] = None) -> Registrar:
    """A fresh registrar of ``method`` with ``bounds`` applied (validated)."""
    reg = get_method(method).factory(w)
    reg.parameters = apply_bounds(reg.parameters, bounds)
    return reg
