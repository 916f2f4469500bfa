"""Pipeline
========

:func:`run_inspection` is the one orchestration that the CLI, the GUI and the
tests share: read and validate the meshes, pre-align the scan rigidly,
simplify it if over-sampled, run the bi-objective search with the chosen
registrar (:data:`bofr_core.registration.METHODS`; coarse-to-fine methods
search on a further simplified copy and register the selected member once
more on the full registration mesh, :func:`refine_selected`), carry the
selected member to the full-resolution scan and identify its defects. It returns a frozen
:class:`Inspection`; :func:`show_member` returns a new one showing another
member. The settings (:class:`InspectionSettings`, :class:`InputInfo`):
:mod:`bofr_core.settings`, re-exported here. Writing and reopening results:
:mod:`bofr_core.session`.
"""
from __future__ import annotations

import dataclasses
import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

from .errors import Cancelled, InputError
from .mesh import Mesh
from .progress import CancelToken, Progress, ProgressCallback, check, emit
from .proximity import SurfaceQuery
from .registration.methods import get_method

# The settings and what is derived from them live in bofr_core.settings; re-exported so that
# ``from bofr_core.pipeline import InspectionSettings`` (and the rest) keeps working.
from .settings import InputInfo, InspectionSettings, make_registrar, search_settings

if TYPE_CHECKING:
    from .align import AlignmentResult
    from .criteria import Criteria
    from .isolate import Isolation
    from .measure import DefectReport
    from .search import SearchResult


@dataclass(frozen=True)
class MemberResult:
    """One member of the search carried to the full-resolution scan.

    Attributes
    ----------
    index : int
        Its index in ``search.evaluations``.
    registered : Mesh
        The scan's vertices (same order) and faces, registered, CAD frame.
    criteria : Criteria
        Criteria of ``registered`` against the CAD.
    defects : DefectReport
        The defects identified on ``registered``.
    """

    index: int
    registered: Mesh
    criteria: Criteria
    defects: DefectReport


@dataclass(frozen=True)
class Inspection:
    """Everything an inspection produced, showing one member; plain, frozen data.

    Build another view of the same search with :func:`show_member` (a new
    Inspection); the mappings and arrays inside are shared and never changed.

    Attributes
    ----------
    settings : InspectionSettings
    cad, scan : Mesh
        The meshes as read (scan in the scanner's frame).
    cad_info, scan_info : InputInfo
    alignment : AlignmentResult
        The rigid pre-alignment of the scan onto the CAD.
    aligned_scan : Mesh
        The scan after the rigid pre-alignment (the registration's rest shape).
    work_scan : Mesh
        The mesh the search registered: ``aligned_scan`` or its simplification.
    search : SearchResult
        Every evaluation, the front, the recommended member; ``search.selected``
        is the shown member.
    member : MemberResult
        The shown member: registered scan, criteria, defects.
    timing : dict
        Seconds per stage (``read_s`` ... ``total_s``) of the run.
    member_vertices : dict
        Evaluation index -> registered vertices on ``work_scan``, shape (m, 3),
        of every successful evaluation.
    isolation : Isolation or None
        Which vertices of the scan as read are the part (:mod:`bofr_core.isolate`);
        ``scan`` is then that part, ``input_scan`` the scan as read (a point
        cloud: its points with the triangles built for them).
    input_scan : Mesh or None
    """

    settings: InspectionSettings
    cad: Mesh
    scan: Mesh
    cad_info: InputInfo
    scan_info: InputInfo
    alignment: AlignmentResult
    aligned_scan: Mesh
    work_scan: Mesh
    search: SearchResult
    member: MemberResult
    timing: dict[str, float]
    member_vertices: dict[int, np.ndarray] = field(default_factory=dict)
    isolation: Optional[Isolation] = None
    input_scan: Optional[Mesh] = None

    @property
    def selected(self) -> int:
        """Index of the shown member in ``search.evaluations``."""
        return self.member.index

    @property
    def registered(self) -> Mesh:
        """The shown member's registered scan (``member.registered``)."""
        return self.member.registered

    @property
    def criteria(self) -> Criteria:
        """The shown member's criteria (``member.criteria``)."""
        return self.member.criteria

    @property
    def defects(self) -> DefectReport:
        """The shown member's defects (``member.defects``)."""
        return self.member.defects

    @property
    def recommended(self) -> Optional[int]:
        """The member the search's heuristic recommends (None without a front)."""
        return self.search.recommended

    @property
    def warnings(self) -> list[str]:
        """Every validation and alignment warning, for the summary."""
        w = [f"{self.cad_info.name}: {x}" for x in self.cad_info.validation.get("warnings", [])]
        w += [f"{self.scan_info.name}: {x}" for x in self.scan_info.validation.get("warnings", [])]
        if getattr(self.alignment, "ambiguous", False):
            w.append(alignment_warning(self.alignment))
        from .scan_part import inspection_warnings

        return w + inspection_warnings(self)  # vertices left out, registrations not converged


def alignment_warning(al: AlignmentResult) -> str:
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


def load_mesh(path: Path | str, *, cad_chord_tol: Optional[float] = None,
              cad_side: Optional[str] = None) -> tuple[Mesh, InputInfo]:
    """Read and validate one input mesh, or a STEP/IGES CAD tessellated with
    its B-rep features (:func:`bofr_core.brep.read_brep`); InputError on bad input."""
    from .io import read_mesh

    p = Path(path)
    if p.suffix.lower() in (".step", ".stp", ".iges", ".igs"):
        from .brep import DEFAULT_CHORD_TOL_MM, read_brep

        mesh, feats, rep = read_brep(p, DEFAULT_CHORD_TOL_MM if cad_chord_tol is None else cad_chord_tol, cad_side)
        return mesh, InputInfo(str(p.resolve()), p.name, mesh.n_vertices, mesh.n_faces, sha256_of(p),
                               rep.to_dict(), feats.to_dict())
    mesh, report = read_mesh(p)
    info = InputInfo(str(p.resolve()), p.name, mesh.n_vertices, mesh.n_faces, sha256_of(p), report.to_dict())
    return mesh, info


def in_millimetres(mesh: Mesh, info: InputInfo, unit: str, flag: str = "--units") -> tuple[Mesh, InputInfo]:
    """A mesh read from a file in ``unit`` (``"mm"``, ``"m"``, ``"in"``), in millimetres.

    The conversion is recorded in ``info.validation["units"]`` and replaces
    the reader's "is the file in metres?" warning (a size outside the usual
    range after it gets its own warning). A STEP/IGES CAD declares its unit
    and is already in mm: converting it again is refused.
    """
    if unit == "mm":
        return mesh, info
    from .io import MAX_SIZE_MM, MIN_SIZE_MM
    from .units import UNITS, convert

    if info.features is not None:
        raise InputError(f"{flag} {unit}: {info.name} is a STEP/IGES file, converted to millimetres from the unit it "
                         f"declares; leave out {flag}")
    out = convert(mesh, unit)
    v = dict(info.validation)
    warnings = [w for w in v.get("warnings", []) if "is the file in " not in w]
    if not MIN_SIZE_MM <= out.size <= MAX_SIZE_MM:
        warnings.append(f"converted from {unit}, the part is {out.size:.4g} mm across: check {flag}")
    v.update(warnings=warnings, units=f"{unit}, converted to mm (x {UNITS[unit]:g})")
    if v.get("bbox_diagonal_mm") is not None:
        v["bbox_diagonal_mm"] = float(out.size)
    return out, dataclasses.replace(info, validation=v)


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
        Input meshes (STL, OFF, PLY, OBJ, VTK, VTP), mm; the CAD may be STEP/IGES.
    settings : InspectionSettings, optional
    progress : callable, optional
        Receives :class:`~bofr_core.progress.Progress` events (stages ``read``,
        ``align``, ``simplify``, ``search``, ``refine`` (coarse-to-fine methods), ``defects``).
    cancel : CancelToken, optional
        Checked between stages and inside the search. A cancelled search still
        returns an Inspection built from the evaluations made so far
        (``inspection.search.cancelled``); cancelling before any evaluation
        finished raises :class:`~bofr_core.errors.Cancelled`.

    Returns
    -------
    Inspection
    """
    from .scan_part import load_scan

    s = settings or InspectionSettings()
    s.validate()
    timing: dict[str, float] = {}
    t_all = time.perf_counter()

    t0 = time.perf_counter()
    if Path(cad_path).resolve() == Path(scan_path).resolve():
        raise InputError(f"the CAD and the scan are the same file ({cad_path}): give the scan of the part as SCAN")
    emit(progress, Progress("read", 0, 2, "reading the CAD"))
    cad, cad_info = load_mesh(cad_path, cad_chord_tol=s.cad_chord_tol, cad_side=s.cad_side)
    emit(progress, Progress("read", 1, 2, "reading the scan"))
    scan, scan_info = load_scan(scan_path)  # a mesh, or a point cloud meshed (bofr_core.pointcloud)
    cad, cad_info = in_millimetres(cad, cad_info, s.cad_units, "--cad-units")
    scan, scan_info = in_millimetres(scan, scan_info, s.scan_units, "--scan-units")
    from .units import check_units

    check_units(cad, scan, cad_info.name, scan_info.name)  # other units, or not the same part: refused now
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
    from .scan_part import find_part
    from .search import run_search

    s = settings
    s.validate()
    timing = {} if timing is None else timing
    t_start = time.perf_counter() if t_start is None else t_start
    cad_info = cad_info or InputInfo("", cad.name, cad.n_vertices, cad.n_faces, "", {"warnings": []})
    scan_info = scan_info or InputInfo("", scan.name, scan.n_vertices, scan.n_faces, "", {"warnings": []})
    cad_query = SurfaceQuery(cad)

    # The part of the scan (pieces and vertices that are not it are left out: bofr_core.isolate),
    # simplified first (in the scanner's frame), so that the alignment and the search both work on
    # the small mesh; a rigid motion commutes with it. Coarse-to-fine methods search on a further
    # simplified copy (``small``), which is what is aligned.
    t0 = time.perf_counter()
    check(cancel)
    if scan.n_faces > s.max_scan_triangles:
        emit(progress, Progress("simplify", 0, 1, f"simplifying the scan to {s.max_scan_triangles} triangles"))
    found = find_part(scan, cad, s, search_triangles=get_method(s.method).search_triangles, cad_query=cad_query,
                      progress=progress, cancel=cancel, timing=timing)
    input_scan, scan = scan, found.part
    (coarse, small), alignment = found.prepared, found.alignment
    aligned = scan.copy(vertices=alignment.apply(scan.vertices))
    work = aligned if coarse is scan else coarse.copy(vertices=alignment.apply(coarse.vertices))
    searched = work if small is coarse else small.copy(vertices=alignment.apply(small.vertices))
    timing["align_s"] = time.perf_counter() - t0 - timing.get("simplify_s", 0.0)

    t0 = time.perf_counter()
    registrar = make_registrar(s)
    registrar.prepare(searched, cad, cad_query)
    timing["prepare_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = run_search(registrar, searched, cad, search_settings(s), cad_query=cad_query, progress=progress,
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
    if searched is not work:
        t0 = time.perf_counter()
        member_vertices = refine_selected(result, s, searched, work, member_vertices, cad=cad, cad_query=cad_query,
                                          progress=progress, cancel=cancel)
        timing["refine_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    member = member_result(result.selected, settings=s, cad=cad, scan=scan, aligned_scan=aligned, work_scan=work,
                           member_vertices=member_vertices, cad_query=cad_query, progress=progress,
                           nominal=cad_info.features)
    timing["defects_s"] = time.perf_counter() - t0
    timing["total_s"] = time.perf_counter() - t_start
    return Inspection(
        settings=s, cad=cad, scan=scan, cad_info=cad_info, scan_info=scan_info, alignment=alignment,
        aligned_scan=aligned, work_scan=work, search=result, member=member, timing=timing,
        member_vertices=member_vertices, isolation=found.isolation, input_scan=input_scan,
    )


def refine_selected(result: SearchResult, settings: InspectionSettings, searched: Mesh, work: Mesh,
                    member_vertices: dict[int, np.ndarray], *, cad: Mesh, cad_query: SurfaceQuery,
                    progress: Optional[ProgressCallback] = None,
                    cancel: Optional[CancelToken] = None) -> dict[int, np.ndarray]:
    """Coarse-to-fine: every member carried from ``searched`` to ``work``, the selected one registered again there.

    The selected member's parameters are registered once more on ``work``
    (a registrar of the method prepared on it), starting from its carried
    registration when the search warm-starts this registrar (its ``register``
    takes ``initial=``, as the search decides), from the scan otherwise (CPD:
    a cold run with the same ``lam``, ``beta``, on both cores); the other
    members are carried only (shown as searched). Skipped, carrying only, when
    the search was cancelled or the refinement hit its time limit.

    Returns
    -------
    dict
        Evaluation index -> registered vertices on ``work``, shape (m, 3).
    """
    from .simplify import Carrier

    carry = Carrier(searched, work.vertices)
    out = {i: carry(v) for i, v in member_vertices.items()}
    sel = result.selected
    if sel is None or result.cancelled or sel not in out:
        return out
    emit(progress, Progress("refine", 0, 1, f"registering evaluation {sel} on the {work.n_vertices}-vertex scan"))
    fine = make_registrar(settings)
    fine.prepare(work, cad, cad_query)
    # The time guard's per-evaluation limit, scaled to the finer mesh (a factorisation costs ~n^1.5) and
    # doubled (one cold registration, not a warm-started one): bofr_core.search._guard
    from .search._guard import EvaluationTimeout, guarded
    from .search._nomad import _accepts

    limit = (result.time_guard or {}).get("evaluation_limit_s")
    ratio = max(1.0, work.n_vertices / max(searched.n_vertices, 1))
    limit = None if limit is None else 2.0 * limit * ratio ** 1.5
    kwargs: dict[str, Any] = {"cancel": guarded(cancel, (limit, None))}
    if search_settings(settings).warm_start and _accepts(fine, "initial"):  # the search's own rule
        kwargs["initial"] = out[sel]
    if settings.workers > 1 and _accepts(fine, "threads"):  # nothing else runs now; results do not depend on it
        kwargs["threads"] = int(settings.workers)
    try:
        reg = fine.register(dict(result.evaluations[sel].params), **kwargs)
    except (Cancelled, EvaluationTimeout):  # keep the carried member, as a cancelled search keeps what it has
        return out
    out[sel] = np.asarray(reg.vertices, dtype=np.float64)
    emit(progress, Progress("refine", 1, 1, "done"))
    return out


def member_result(
    index: int,
    *,
    settings: InspectionSettings,
    cad: Mesh,
    scan: Mesh,
    aligned_scan: Mesh,
    work_scan: Mesh,
    member_vertices: dict[int, np.ndarray],
    cad_query: Optional[SurfaceQuery] = None,
    progress: Optional[ProgressCallback] = None,
    nominal: Optional[dict[str, Any]] = None,
) -> MemberResult:
    """Carry evaluation ``index`` to the full-resolution scan and measure it.

    Parameters
    ----------
    index : int
        A successful evaluation (a key of ``member_vertices``).
    settings : InspectionSettings
        Noise, tolerance, alpha and zones of the measurement.
    cad, scan, aligned_scan, work_scan : Mesh
        As in :class:`Inspection`.
    member_vertices : dict
        Evaluation index -> registered vertices on ``work_scan``, shape (m, 3).
    cad_query : SurfaceQuery, optional
        Prebuilt query of ``cad`` to reuse.
    nominal : dict, optional
        A B-rep CAD's features (:attr:`InputInfo.features`): its holes and
        contour edges are measured as given, not fitted to the CAD mesh.

    Raises
    ------
    InputError
        ``index`` is not a successful evaluation.
    """
    from .brep import nominal_specs
    from .criteria import evaluate
    from .measure import identify_defects
    from .simplify import carry_displacement

    if index not in member_vertices:
        ok = sorted(member_vertices)
        raise InputError(f"evaluation {index} cannot be shown: choose one of the successful evaluations {ok}")
    v = member_vertices[index]
    if work_scan is aligned_scan or work_scan.n_vertices == aligned_scan.n_vertices:
        full = np.asarray(v, dtype=np.float64)
    else:
        full = carry_displacement(work_scan, v, aligned_scan.vertices)
    cad_query = cad_query or SurfaceQuery(cad)
    emit(progress, Progress("defects", 0, 1, "identifying defects"))
    crit = evaluate(aligned_scan, full, cad, noise=settings.noise, cad_query=cad_query)
    registered = scan.copy(vertices=full, name=f"{scan.name} (registered)")
    holes, edges = nominal_specs(nominal)
    defects = identify_defects(
        registered, cad, cad_query=cad_query, tolerance=settings.tolerance,
        alpha=settings.alpha, vertex_strain=crit.vertex_strain, zones=settings.zones or None,
        nominal_holes=holes, nominal_zones=edges, aligned_vertices=aligned_scan.vertices,
    )
    emit(progress, Progress("defects", 1, 1, "done"))
    return MemberResult(index=int(index), registered=registered, criteria=crit, defects=defects)


def show_member(
    insp: Inspection,
    index: int,
    *,
    cad_query: Optional[SurfaceQuery] = None,
    progress: Optional[ProgressCallback] = None,
) -> Inspection:
    """A new Inspection showing evaluation ``index``: carried to full
    resolution, its criteria and defects recomputed. ``insp`` is unchanged.

    Raises InputError if ``index`` is not a successful evaluation.
    """
    member = member_result(index, settings=insp.settings, cad=insp.cad, scan=insp.scan,
                           aligned_scan=insp.aligned_scan, work_scan=insp.work_scan,
                           member_vertices=insp.member_vertices, cad_query=cad_query, progress=progress,
                           nominal=insp.cad_info.features)
    search = dataclasses.replace(insp.search, selected=member.index)
    return dataclasses.replace(insp, search=search, member=member)
