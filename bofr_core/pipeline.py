"""Pipeline
========

:func:`run_inspection` is the one orchestration that the CLI, the GUI and the
tests share: read and validate the meshes, pre-align the scan rigidly,
simplify it if over-sampled, run the bi-objective search with the chosen
registrar, select a member, carry it to the full-resolution scan, identify
defects, and return a plain :class:`Inspection` that :func:`write_outputs`
serialises (``registered.ply``, ``result.json``, ``members.npz``).

Methods
-------
``sheet``
    The thin-sheet registrar (:mod:`bofr_core.registration.sheet`): bending free, stretch
    expensive; objectives (Hausdorff, strain). The default.
``bofr2``
    The paper's BOFR-2: nonrigid CPD, objectives (Hausdorff, strain), QoS
    selection.
``bofr1``
    BOFR-1: nonrigid CPD, objectives (Hausdorff, stretch), smallest-stretch
    selection.
"""
from __future__ import annotations

import hashlib
import json
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from . import __version__
from .errors import InputError
from .files import to_json
from .mesh import Mesh
from .progress import CancelToken, Progress, ProgressCallback, check, emit
from .proximity import SurfaceQuery
from .registration.base import Registrar
from .registration.methods import DEFAULT_METHOD, METHODS, get_method
from .registration.methods import make_registrar as _make_registrar

RESULT_FORMAT = "bofr-inspect-result"


@dataclass
class InspectionSettings:
    """Every setting of an inspection, with the CLI's defaults.

    Attributes
    ----------
    method : str
        ``"sheet"`` (default), ``"bofr2"`` or ``"bofr1"``; see the module docstring.
    evals : int or None
        Black-box evaluation budget of the search; None takes the method's
        default (:data:`bofr_core.registration.METHODS`: 50 for CPD as in the paper,
        20 for sheet).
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
    """

    method: str = DEFAULT_METHOD
    evals: Optional[int] = None
    tolerance: float = 1.0
    noise: float = 0.025
    w: float = 0.1
    seed: int = 0
    align: bool = True
    select: Optional[int] = None
    max_scan_triangles: int = 20_000
    workers: int = 2
    elastic_limit: bool = False
    yield_strength_mpa: float = 469.0
    youngs_modulus_mpa: float = 71_700.0
    bounds: dict[str, tuple[float, float]] = field(default_factory=dict)
    alpha: float = 0.05
    zones: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.evals is None:
            self.evals = METHODS[self.method].default_evals if self.method in METHODS else 50

    def validate(self) -> None:
        """Raise InputError naming the first unusable setting."""
        get_method(self.method)
        if not (1 <= int(self.evals) <= 10_000):
            raise InputError(f"--evals must be between 1 and 10000, got {self.evals}")
        for name in ("tolerance", "noise"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"--{name} must be a positive number of millimetres, got {v}")
        if not (np.isfinite(self.w) and 0.0 <= self.w < 1.0):
            raise InputError(f"--w (CPD outlier weight) must be in [0, 1), got {self.w}")
        if self.max_scan_triangles < 100:
            raise InputError(f"--max-scan-triangles must be at least 100, got {self.max_scan_triangles}")
        if self.workers < 1:
            raise InputError(f"--workers must be at least 1, got {self.workers}")
        if not (0 < self.alpha < 0.5):
            raise InputError(f"alpha (ESD significance) must be in (0, 0.5), got {self.alpha}")
        if self.yield_strength_mpa <= 0 or self.youngs_modulus_mpa <= 0:
            raise InputError("yield strength and Young's modulus must be positive (MPa)")
        for z in self.zones:
            if not isinstance(z, dict) or not isinstance(z.get("name"), str):
                raise InputError(f"contour zone {z!r}: each zone needs a name and one of polyline, "
                                 "arc_interval or vertex_ids")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings."""
        d = asdict(self)
        d["bounds"] = {k: list(v) for k, v in self.bounds.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "InspectionSettings":
        """Inverse of :meth:`to_dict` (unknown keys ignored)."""
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        if "bounds" in known:
            known["bounds"] = {k: tuple(v) for k, v in known["bounds"].items()}
        return cls(**known)


@dataclass
class InputInfo:
    """What was read: for result files and reports."""

    path: str
    name: str
    n_vertices: int
    n_faces: int
    sha256: str
    validation: dict[str, Any]


@dataclass
class Inspection:
    """Everything an inspection produced; plain data.

    Attributes
    ----------
    cad, scan : Mesh
        The meshes as read (scan in the scanner's frame).
    aligned_scan : Mesh
        The scan after the rigid pre-alignment (the registration's rest shape).
    work_scan : Mesh
        The mesh the search registered: ``aligned_scan`` or its simplification.
    registered : Mesh
        The selected member carried to the full-resolution scan: the input's
        vertices (same order) and faces, in the CAD frame.
    search : SearchResult
        Every evaluation, the front, the selection.
    defects : DefectReport
    criteria : Criteria
        Criteria of ``registered`` against the CAD.
    """

    settings: InspectionSettings
    cad: Mesh
    scan: Mesh
    cad_info: InputInfo
    scan_info: InputInfo
    alignment: Any
    aligned_scan: Mesh
    work_scan: Mesh
    search: Any
    registered: Mesh
    criteria: Any
    defects: Any
    timing: dict[str, float]
    member_vertices: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def selected(self) -> Optional[int]:
        """Index of the shown member in ``search.evaluations``."""
        return self.search.selected

    @property
    def warnings(self) -> list[str]:
        """Every validation and alignment warning, for the summary."""
        w = [f"{self.cad_info.name}: {x}" for x in self.cad_info.validation.get("warnings", [])]
        w += [f"{self.scan_info.name}: {x}" for x in self.scan_info.validation.get("warnings", [])]
        if getattr(self.alignment, "ambiguous", False):
            w.append(alignment_warning(self.alignment))
        return w


def alignment_warning(al: Any) -> str:
    """The sentence that says a pre-alignment was ambiguous."""
    return (
        "rigid pre-alignment was ambiguous (near-symmetric part): the runner-up pose scored "
        f"{al.runner_up_score:.3f} mm vs {al.score:.3f} mm and is {al.runner_up_angle_deg:.0f} deg away; "
        "check the registered scan's orientation"
    )


def sha256_of(path: Path) -> str:
    """SHA-256 hex digest of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_mesh(path: Path | str) -> tuple[Mesh, InputInfo]:
    """Read and validate one input mesh (raises InputError on bad input)."""
    from .io import read_mesh

    p = Path(path)
    mesh, report = read_mesh(p)
    info = InputInfo(str(p.resolve()), p.name, mesh.n_vertices, mesh.n_faces, sha256_of(p), report.to_dict())
    return mesh, info


def make_registrar(settings: InspectionSettings) -> Registrar:
    """The registrar of ``settings.method``, with bounds overridden as asked."""
    return _make_registrar(settings.method, w=settings.w, bounds=settings.bounds)


def search_settings(settings: InspectionSettings) -> Any:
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
    )


def run_inspection(
    cad_path: Path | str,
    scan_path: Path | str,
    settings: Optional[InspectionSettings] = None,
    *,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
) -> Inspection:
    """Inspect a free-state scan against its CAD.

    Parameters
    ----------
    cad_path, scan_path : path
        Input meshes (STL, OFF, PLY, OBJ, VTK, VTP), mm.
    settings : InspectionSettings, optional
    progress : callable, optional
        Receives :class:`~bofr_core.progress.Progress` events (stages ``read``,
        ``align``, ``simplify``, ``search``, ``defects``).
    cancel : CancelToken, optional
        Checked between stages and inside the search. A cancelled search still
        returns an Inspection built from the evaluations made so far
        (``inspection.search.cancelled``); cancelling before any evaluation
        finished raises :class:`~bofr_core.errors.Cancelled`.

    Returns
    -------
    Inspection
    """
    s = settings or InspectionSettings()
    s.validate()
    timing: dict[str, float] = {}
    t_all = time.perf_counter()

    t0 = time.perf_counter()
    emit(progress, Progress("read", 0, 2, "reading the CAD"))
    cad, cad_info = load_mesh(cad_path)
    emit(progress, Progress("read", 1, 2, "reading the scan"))
    scan, scan_info = load_mesh(scan_path)
    if Path(cad_path).resolve() == Path(scan_path).resolve():
        raise InputError(f"the CAD and the scan are the same file ({cad_path}): give the scan of the part as SCAN")
    timing["read_s"] = time.perf_counter() - t0
    return inspect_meshes(cad, scan, s, cad_info=cad_info, scan_info=scan_info, progress=progress,
                          cancel=cancel, timing=timing, t_start=t_all)


def inspect_meshes(
    cad: Mesh,
    scan: Mesh,
    settings: InspectionSettings,
    *,
    cad_info: Optional[InputInfo] = None,
    scan_info: Optional[InputInfo] = None,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
    timing: Optional[dict[str, float]] = None,
    t_start: Optional[float] = None,
) -> Inspection:
    """:func:`run_inspection` on meshes already in memory (same parameters)."""
    from .align import AlignmentResult, align_rigid
    from .search import run_search
    from .simplify import simplify

    s = settings
    s.validate()
    timing = {} if timing is None else timing
    t_start = time.perf_counter() if t_start is None else t_start
    cad_info = cad_info or InputInfo("", cad.name, cad.n_vertices, cad.n_faces, "", {"warnings": []})
    scan_info = scan_info or InputInfo("", scan.name, scan.n_vertices, scan.n_faces, "", {"warnings": []})
    cad_query = SurfaceQuery(cad)

    # Simplify first (in the scanner's frame), so that the alignment and the
    # search both work on the small mesh; a rigid motion commutes with it.
    t0 = time.perf_counter()
    check(cancel)
    if scan.n_faces > s.max_scan_triangles:
        emit(progress, Progress("simplify", 0, 1, f"simplifying the scan to {s.max_scan_triangles} triangles"))
    coarse = simplify(scan, s.max_scan_triangles)
    timing["simplify_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    check(cancel)
    if s.align:
        alignment = align_rigid(coarse, cad, cad_query=cad_query, progress=progress, cancel=cancel)
    else:
        alignment = AlignmentResult.identity()
    aligned = scan.copy(vertices=alignment.apply(scan.vertices))
    work = aligned if coarse is scan else coarse.copy(vertices=alignment.apply(coarse.vertices))
    timing["align_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    registrar = make_registrar(s)
    registrar.prepare(work, cad, cad_query)
    timing["prepare_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = run_search(registrar, work, cad, search_settings(s), cad_query=cad_query, progress=progress,
                        cancel=cancel)
    timing["search_s"] = time.perf_counter() - t0
    if result.selected is None:
        check(cancel)
        errors = "; ".join(sorted({e.error or "failed" for e in result.evaluations if not e.ok}))[:500]
        raise InputError(
            f"no registration succeeded in {len(result.evaluations)} evaluations ({errors}). "
            "Check that the scan and the CAD are the same part, in millimetres"
        )
    member_vertices = {e.index: e.vertices for e in result.evaluations if e.ok and e.vertices is not None}
    insp = Inspection(
        settings=s, cad=cad, scan=scan, cad_info=cad_info, scan_info=scan_info, alignment=alignment,
        aligned_scan=aligned, work_scan=work, search=result, registered=aligned, criteria=None, defects=None,
        timing=timing, member_vertices=member_vertices,
    )
    t0 = time.perf_counter()
    show_member(insp, result.selected, cad_query=cad_query, progress=progress)
    timing["defects_s"] = time.perf_counter() - t0
    timing["total_s"] = time.perf_counter() - t_start
    return insp


def show_member(
    insp: Inspection,
    index: int,
    *,
    cad_query: Optional[SurfaceQuery] = None,
    progress: Optional[ProgressCallback] = None,
) -> None:
    """Make evaluation ``index`` the shown member: carry it to full resolution,
    recompute its criteria and defects (in place).

    Raises InputError if ``index`` is not a successful evaluation.
    """
    from .criteria import evaluate
    from .measure import identify_defects
    from .simplify import carry_displacement

    if index not in insp.member_vertices:
        ok = sorted(insp.member_vertices)
        raise InputError(f"evaluation {index} cannot be shown: choose one of the successful evaluations {ok}")
    v = insp.member_vertices[index]
    if insp.work_scan is insp.aligned_scan or insp.work_scan.n_vertices == insp.aligned_scan.n_vertices:
        full = np.asarray(v, dtype=np.float64)
    else:
        full = carry_displacement(insp.work_scan, v, insp.aligned_scan.vertices)
    cad_query = cad_query or SurfaceQuery(insp.cad)
    emit(progress, Progress("defects", 0, 1, "identifying defects"))
    crit = evaluate(insp.aligned_scan, full, insp.cad, noise=insp.settings.noise, cad_query=cad_query)
    registered = insp.scan.copy(vertices=full, name=f"{insp.scan.name} (registered)")
    defects = identify_defects(
        registered, insp.cad, cad_query=cad_query, tolerance=insp.settings.tolerance,
        alpha=insp.settings.alpha, vertex_strain=crit.vertex_strain, zones=insp.settings.zones or None,
    )
    insp.search.selected = index
    insp.registered = registered
    insp.criteria = crit
    insp.defects = defects
    emit(progress, Progress("defects", 1, 1, "done"))


# ---------------------------------------------------------------------- output
def result_dict(insp: Inspection) -> dict[str, Any]:
    """The JSON document of an inspection (``result.json``)."""
    search = insp.search.to_dict()
    d: dict[str, Any] = {
        "format": RESULT_FORMAT,
        "version": __version__,
        "units": "mm",
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "software": {"bofr_inspect": __version__, "python": platform.python_version(), "numpy": np.__version__},
        "inputs": {"cad": asdict(insp.cad_info), "scan": asdict(insp.scan_info)},
        "settings": insp.settings.to_dict(),
        "warnings": insp.warnings,
        "alignment": insp.alignment.to_dict(),
        "registration_mesh": {
            "n_vertices": insp.work_scan.n_vertices,
            "n_faces": insp.work_scan.n_faces,
            "simplified": insp.work_scan is not insp.aligned_scan,
        },
        "method": insp.settings.method,
        "objectives": list(search.get("objectives", [])),
        "parameters": search.get("parameters", []),
        "evaluations": search["evaluations"],
        "pareto": search["pareto"],
        "selected": insp.search.selected,
        "recommended": search.get("recommended", insp.search.selected),
        "selection_reason": search.get("selection_reason", ""),
        "cancelled": bool(search.get("cancelled", False)),
        "registered": {**insp.criteria.scalars(), "p95_distance": float(np.percentile(insp.criteria.reg_to_cad, 95))},
        "search": {k: search.get(k) for k in ("nomad_pareto", "stop_reason", "nomad_parameters", "settings",
                                               "seconds")},
        "timing": {k: round(float(v), 4) for k, v in insp.timing.items()},
    }
    d.update(insp.defects.to_dict())
    return d


def point_data(insp: Inspection) -> dict[str, np.ndarray]:
    """Per-vertex arrays written as properties of ``registered.ply``."""
    df = insp.defects
    return {
        "deviation": np.asarray(df.deviation, dtype=np.float64),
        "strain": np.asarray(insp.criteria.vertex_strain, dtype=np.float64),
        "distance": np.asarray(insp.criteria.reg_to_cad, dtype=np.float64),
        "outlier": np.asarray(df.outlier, dtype=np.float64),
        "region_id": np.asarray(df.region_id, dtype=np.float64),
    }


def write_outputs(insp: Inspection, outdir: Path | str, *, inputs: tuple[Path | str, ...] = ()) -> dict[str, Path]:
    """Write ``registered.ply``, ``result.json`` and ``members.npz`` atomically.

    Parameters
    ----------
    insp : Inspection
    outdir : path
        Created if missing.
    inputs : paths
        Input files that must never be overwritten (checked).

    Returns
    -------
    dict
        Name -> path of every file written.
    """
    from .files import atomic_write_bytes, atomic_write_text
    from .io import write_mesh

    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output directory {out} exists and is not a directory: choose another -o")
    out.mkdir(parents=True, exist_ok=True)
    paths = {"registered": out / "registered.ply", "result": out / "result.json", "members": out / "members.npz"}
    protected = {Path(p).resolve() for p in inputs if p}
    protected |= {Path(i.path).resolve() for i in (insp.cad_info, insp.scan_info) if i.path}
    for p in paths.values():
        if p.resolve() in protected:
            raise InputError(f"refusing to overwrite the input file {p}: choose another output directory")
    write_mesh(paths["registered"], insp.registered, point_data=point_data(insp),
               comment=f"BOFR Inspect {__version__} registered scan, method {insp.settings.method}, "
                       f"evaluation {insp.selected}")
    atomic_write_bytes(paths["members"], members_npz(insp))
    atomic_write_text(paths["result"], to_json(result_dict(insp)))
    return paths


def members_npz(insp: Inspection) -> bytes:
    """Registered vertices of every successful evaluation (on the mesh the
    search registered), plus that mesh, so a session reopens without
    recomputing. Units mm."""
    import io as _io

    buf = _io.BytesIO()
    arrays = {f"eval_{i:04d}": v for i, v in insp.member_vertices.items()}
    np.savez_compressed(
        buf, units=np.array("mm"), version=np.array(__version__),
        cad_vertices=insp.cad.vertices, cad_faces=insp.cad.faces,
        scan_vertices=insp.scan.vertices, scan_faces=insp.scan.faces,
        aligned_vertices=insp.aligned_scan.vertices,
        work_vertices=insp.work_scan.vertices, work_faces=insp.work_scan.faces, **arrays,
    )
    return buf.getvalue()


def load_inspection(outdir: Path | str) -> Inspection:
    """Reopen an inspection written by :func:`write_outputs`, without re-running
    the search.

    Every evaluation's registered vertices come from ``members.npz``; only the
    shown member's full-resolution carry, criteria and defects are recomputed
    (deterministic, well under a second at case-A size).

    Raises
    ------
    InputError
        The folder is not a BOFR Inspect output folder, or its files are damaged.
    """
    from .align import AlignmentResult
    from .search import SearchResult

    out = Path(outdir)
    rpath, npath = out / "result.json", out / "members.npz"
    if not rpath.is_file() or not npath.is_file():
        raise InputError(f"{out} is not a saved inspection: it needs result.json and members.npz "
                         "(written by bofr inspect or the GUI's Save session)")
    try:
        d = json.loads(rpath.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{rpath}: cannot be read as JSON ({exc}); the session is damaged") from None
    if d.get("format") != RESULT_FORMAT:
        raise InputError(f"{rpath}: not a BOFR Inspect result (format {d.get('format')!r})")
    try:
        z = np.load(npath, allow_pickle=False)
        arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"{npath}: cannot be read ({exc}); the session is damaged") from None
    try:
        inputs = d["inputs"]
        cad_info, scan_info = InputInfo(**inputs["cad"]), InputInfo(**inputs["scan"])
        cad = Mesh(arrays["cad_vertices"], arrays["cad_faces"], Path(cad_info.name).stem)
        scan = Mesh(arrays["scan_vertices"], arrays["scan_faces"], Path(scan_info.name).stem)
        aligned = scan.copy(vertices=arrays["aligned_vertices"])
        simplified = bool(d.get("registration_mesh", {}).get("simplified", False))
        work = Mesh(arrays["work_vertices"], arrays["work_faces"], f"{scan.name} (simplified)") if simplified else aligned
        search = SearchResult.from_dict({**d.get("search", {}), **{k: d[k] for k in (
            "objectives", "parameters", "evaluations", "pareto", "selected", "recommended", "selection_reason",
            "cancelled")}})
        members = {int(k[5:]): v for k, v in arrays.items() if k.startswith("eval_")}
        settings = InspectionSettings.from_dict(d["settings"])
        alignment = AlignmentResult.from_dict(d["alignment"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{out}: the saved inspection is incomplete or from another version ({exc})") from None
    insp = Inspection(
        settings=settings, cad=cad, scan=scan, cad_info=cad_info, scan_info=scan_info, alignment=alignment,
        aligned_scan=aligned, work_scan=work, search=search, registered=aligned, criteria=None, defects=None,
        timing={k: float(v) for k, v in d.get("timing", {}).items()}, member_vertices=members,
    )
    if search.selected is not None:
        show_member(insp, int(search.selected))
    return insp
