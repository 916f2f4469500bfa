"""Settings
========

:class:`InspectionSettings`, every setting of an inspection with the CLI's
defaults, checked by the one settings schema (:mod:`bofr_core.schema`);
:class:`InputInfo`, what was read of an input file; and what the registrar
(:func:`make_registrar`) and the search (:func:`search_settings`) take from
the settings. Re-exported by :mod:`bofr_core.pipeline`, which runs them.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Optional

from .errors import InputError
from .registration.base import Registrar
from .registration.methods import DEFAULT_METHOD, METHODS, get_method
from .registration.methods import make_registrar as _make_registrar

if TYPE_CHECKING:
    from .search import SearchSettings

__all__ = ["InspectionSettings", "InputInfo", "make_registrar", "search_settings"]


@dataclass
class InspectionSettings:
    """Every setting of an inspection, with the CLI's defaults.

    Attributes
    ----------
    method : str
        ``"sheet"`` (default), ``"bofr2"`` or ``"bofr1"``
        (:data:`bofr_core.registration.METHODS`).
    evals : int or None
        Black-box evaluation budget of the search; None takes the method's
        default (:data:`bofr_core.registration.METHODS`: 50 for CPD as in the paper,
        8 for sheet).
    tolerance : float
        Overall profile tolerance, mm (the paper's virtual cases: 1.0).
    noise : float
        Scanner noise, mm: the QoS threshold (paper: 0.025).
    w : float
        CPD outlier weight in [0, 1) (CPD methods only).
    seed : int
        Seed of every random choice (NOMAD, sampling).
    align : bool
        Rigidly pre-align the scan onto the CAD first.
    alignment : str
        How (``--align``): ``"best-fit"`` (default), ``"holes:H1,H2"`` or
        ``"rps:FILE.json"`` (datums; :func:`bofr_core.align.parse_alignment`).
    select : int or None
        Choose this evaluation index instead of the recommended member.
    max_scan_triangles : int
        Scans with more triangles are simplified before the search.
    workers : int
        Processes evaluating NOMAD's blocks in parallel.
    elastic_limit : bool
        Make members whose largest per-vertex strain exceeds yield/E infeasible.
    yield_strength_mpa, youngs_modulus_mpa : float
        Material for the elastic limit (default Al 7050-T7451).
    bounds : dict
        Optional search bounds per parameter name, ``{"lam": (lo, hi)}``.
    alpha : float
        Significance level of the generalised ESD (Grubbs) outlier test.
    zones : list of dict
        User contour zones, each ``{"name": ..., "polyline": [[x, y, z], ...]}``
        (or ``"arc_interval": [s0, s1]`` mm, or ``"vertex_ids"`` of the CAD);
        measured in addition to the automatic edge zones.
    colour_scale : dict
        The deviation colour scale asked for: ``{"preset": "tolerance" |
        "surface", "low", "high", "step"}`` (mm; missing = the preset's; step 0
        continuous). See :mod:`bofr_core.measure.colour_scale`.
    probes : list of dict
        Probe points ``{"name", "point": [x, y, z]}`` (CAD frame, mm), the
        report's numbered callouts.
    sections : list of dict
        Cross-section planes ``{"name", "axis": "x", "value": 240}`` or
        ``{"name", "p1", "p2"}``. Scale, probes and sections are resolved on
        the shown member when results are written
        (:mod:`bofr_core.measure.annotations`); they never change the search.
    time_limit : float or None
        Seconds for the whole search (``--time-limit``); each evaluation is
        also limited to 10 x the first one's time (at least 10 s). Evaluations
        over a limit are recorded as failed (:mod:`bofr_core.search._guard`).
    cad_chord_tol : float
        STEP/IGES CAD: largest facet/chord distance from the B-rep, mm (``--cad-chord-tol``).
    cad_side : str or None
        STEP/IGES thin solid: the skin inspected (``--cad-side``; :data:`bofr_core.brep.SIDES`).
    exclude_vertices : list of int
        Vertices of the scan as read (input order) the user excluded by hand
        (the GUI's box selection): left out of the part like clutter, reason
        "excluded by the user" (:func:`bofr_core.isolate.select_part`).
    cad_units, scan_units : str
        The unit each mesh file is in, ``"mm"`` (default), ``"m"`` or ``"in"``
        (``--cad-units``, ``--scan-units``): converted to millimetres when read
        (:func:`bofr_core.units.convert`).

    Every value is checked by the one settings schema (:mod:`bofr_core.schema`):
    :meth:`validate` for settings made in code, the CLI or the GUI,
    :meth:`from_dict` for settings read from a file.
    """

    method: str = DEFAULT_METHOD
    evals: Optional[int] = None
    tolerance: float = 1.0
    noise: float = 0.025
    w: float = 0.1
    seed: int = 0
    align: bool = True
    alignment: str = "best-fit"
    select: Optional[int] = None
    max_scan_triangles: int = 20_000
    workers: int = 2
    elastic_limit: bool = False
    yield_strength_mpa: float = 469.0
    youngs_modulus_mpa: float = 71_700.0
    bounds: dict[str, tuple[float, float]] = field(default_factory=dict)
    alpha: float = 0.05
    zones: list[dict[str, Any]] = field(default_factory=list)
    colour_scale: dict[str, Any] = field(default_factory=dict)
    probes: list[dict[str, Any]] = field(default_factory=list)
    sections: list[dict[str, Any]] = field(default_factory=list)
    time_limit: Optional[float] = None
    cad_chord_tol: float = 0.005
    cad_side: Optional[str] = None
    exclude_vertices: list[int] = field(default_factory=list)
    cad_units: str = "mm"
    scan_units: str = "mm"

    def __post_init__(self) -> None:
        if self.evals is None:
            m = METHODS.get(self.method) if isinstance(self.method, str) else None
            self.evals = m.default_evals if m is not None else 50

    def validate(self, where: str = "") -> None:
        """Raise InputError naming the first unusable setting: the settings schema
        (:func:`bofr_core.schema.check_settings`: types, ranges, sizes), then the
        alignment, colour scale, probes and sections asked for. ``where`` names
        their source in the messages (empty: the CLI flags)."""
        from .schema import check_settings

        checked = check_settings({k: getattr(self, k) for k in self.__dataclass_fields__}, where)
        self.zones = checked["zones"]  # plain lists of numbers, as checked
        get_method(self.method)
        if self.select is not None and self.select >= int(self.evals):
            raise InputError(f"--select {self.select}: there are only {self.evals} evaluations, 0 to "
                             f"{int(self.evals) - 1}")
        from .align import parse_alignment
        from .measure.annotations import requests

        parse_alignment(self.alignment)  # a bad --align (or its datum file) fails before any work
        requests(self)  # the colour scale, probes and sections asked for

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings."""
        d = asdict(self)
        d["bounds"] = {k: list(v) for k, v in self.bounds.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "settings") -> "InspectionSettings":
        """Inverse of :meth:`to_dict` (unknown keys ignored), every value checked by
        the settings schema first (InputError naming ``where`` and the key)."""
        from .schema import check_settings

        return cls(**check_settings(d, where))


@dataclass(frozen=True)
class InputInfo:
    """What was read: for result files and reports."""

    path: str
    name: str
    n_vertices: int
    n_faces: int
    sha256: str
    validation: dict[str, Any]
    features: Optional[dict[str, Any]] = None  # a B-rep CAD's nominal features (bofr_core.brep)


def make_registrar(settings: InspectionSettings) -> Registrar:
    """The registrar of ``settings.method``, with bounds overridden as asked."""
    return _make_registrar(settings.method, w=settings.w, bounds=settings.bounds)


def search_settings(settings: InspectionSettings) -> SearchSettings:
    """The search's settings derived from the inspection's."""
    from .search import SearchSettings

    m = get_method(settings.method)
    return SearchSettings(
        block_size=m.block_size,
        model_search=m.model_search,
        method=m.name,
        budget=int(settings.evals),
        seed=int(settings.seed),
        noise=float(settings.noise),
        workers=int(settings.workers),
        elastic_limit=bool(settings.elastic_limit),
        yield_strength_mpa=float(settings.yield_strength_mpa),
        youngs_modulus_mpa=float(settings.youngs_modulus_mpa),
        select=settings.select,
        time_limit=settings.time_limit,
    )
