"""Registrars
==========

The small interface the bi-objective search is built around. A registrar
deforms the (rigidly pre-aligned) SCAN onto the CAD given a dict of named
parameters; the search only knows the parameters' names, bounds and scales.

Two registrars exist: :class:`bofr_core.registration.cpd_registrar.CPDRegistrar` (the paper's
nonrigid CPD, parameters ``lam`` and ``beta``, docs/registration-cpd.md) and
:class:`bofr_core.registration.sheet.SheetRegistrar` (bending free, stretch
expensive, docs/registration-sheet.md).
"""
from __future__ import annotations

from dataclasses import dataclass, field as dataclass_field
from typing import Any, Callable, Optional, Protocol, runtime_checkable

import numpy as np

from ..errors import InputError
from ..mesh import Mesh
from ..progress import CancelToken, ProgressCallback
from ..proximity import SurfaceQuery


@dataclass(frozen=True)
class Parameter:
    """One searchable parameter of a registrar.

    Attributes
    ----------
    name : str
        Key in the parameter dict and in result files (e.g. ``"lam"``).
    lower, upper : float
        Search bounds (inclusive), in the parameter's own units.
    initial : float
        Documented starting point of the search.
    log : bool
        Search on a log10 scale (True for scale-like parameters).
    doc : str
        One line: what the parameter does (shown as a tooltip in the GUI).
    """

    name: str
    lower: float
    upper: float
    initial: float
    log: bool = True
    doc: str = ""

    def __post_init__(self) -> None:
        # InputError is also a ValueError: callers catching ValueError still do.
        if not (self.lower < self.upper):
            raise InputError(f"parameter {self.name}: lower {self.lower} must be < upper {self.upper}")
        if self.log and self.lower <= 0:
            raise InputError(f"parameter {self.name}: a log-scale parameter needs lower > 0")
        if not (self.lower <= self.initial <= self.upper):
            raise InputError(f"parameter {self.name}: initial {self.initial} outside [{self.lower}, {self.upper}]")

    def with_bounds(self, lower: float, upper: float) -> "Parameter":
        """A copy with new bounds; the initial point is clipped into them."""
        init = float(np.clip(self.initial, lower, upper))
        return Parameter(self.name, lower, upper, init, self.log, self.doc)


@dataclass
class RegistrationOutput:
    """What one registration returns.

    Attributes
    ----------
    vertices : ndarray, shape (n, 3)
        Registered SCAN vertices, mm, in the scan's vertex order.
    iterations : int
        Iterations the registrar ran.
    converged : bool
        Whether its own stopping test was met (False: hit max iterations).
    field : callable or None
        ``field(points (k, 3) mm) -> displacement (k, 3) mm``, when the registrar
        can evaluate its deformation away from the scan's vertices.
    info : dict
        Registrar-specific JSON-ready details.
    """

    vertices: np.ndarray
    iterations: int
    converged: bool
    field: Optional[Callable[[np.ndarray], np.ndarray]] = None
    info: dict[str, Any] = dataclass_field(default_factory=dict)


@runtime_checkable
class Registrar(Protocol):
    """A flexible registration with named, bounded parameters.

    ``prepare`` is called once per inspection with the pre-aligned scan and the
    CAD (the registrar may cache factorisations, neighbourhoods ...), then
    ``register`` once per black-box evaluation. ``register`` must be
    deterministic for given parameters, must not depend on which evaluations
    ran before it in the same process (the search runs them in any order, in
    several processes), must check ``cancel`` at least once per iteration, and
    raises :class:`~bofr_core.errors.NotPreparedError` before ``prepare``.
    """

    name: str
    parameters: tuple[Parameter, ...]

    def prepare(self, scan: Mesh, cad: Mesh, cad_query: SurfaceQuery) -> None: ...

    def register(
        self,
        params: dict[str, float],
        *,
        progress: Optional[ProgressCallback] = None,
        cancel: Optional[CancelToken] = None,
        initial: Optional[np.ndarray] = None,
        threads: int = 1,
    ) -> RegistrationOutput:
        """One registration with ``params`` (``{parameter name: value}``).

        Parameters
        ----------
        params : dict
            A value for every entry of :attr:`parameters`.
        progress : callable, optional
            Receives :class:`~bofr_core.progress.Progress` events.
        cancel : CancelToken, optional
            Checked at least once per iteration (raises Cancelled).
        initial : ndarray, shape (n, 3), optional
            Optional keyword: registered vertices of an earlier evaluation to
            warm-start from.
        threads : int
            Optional keyword: how many threads it may use now; a speed hint
            only, the result must not depend on it.
        thread_budget : callable, optional
            Optional keyword, passed with ``threads`` to registrars that declare
            it: returns how many of those threads may run *now* (all of them
            once the job runs alone in its block). A speed hint too.

        ``initial``, ``threads`` and ``thread_budget`` are optional for an implementation: one
        that cannot use a keyword leaves it out of its own signature, and the
        search passes each keyword only to registrars whose ``register``
        declares it (``inspect.signature``). :class:`~.sheet.SheetRegistrar`
        declares ``initial``; :class:`~.cpd_registrar.CPDRegistrar` declares
        ``threads`` and ``thread_budget``.
        """
        ...
