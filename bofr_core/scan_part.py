"""The scanned part in an inspection
==================================

What the pipeline and the session need to inspect the part of a real scan:
reading a scan that may be a point cloud (:func:`load_scan`), finding the
part (:func:`find_part`, over :mod:`bofr_core.isolate`), and carrying the
vertices left out into the outputs in input order (:func:`registered_output`
for ``registered.ply``, :func:`result_extras` for ``result.json``,
:func:`inspection_warnings` for the summary, :func:`npz_extras` and
:func:`restore` for ``members.npz``), plus the plain words on registrations
that did not converge or ran out of time.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

from .mesh import Mesh

if TYPE_CHECKING:
    from .isolate import Isolation, PartSelection
    from .pipeline import InputInfo, Inspection, InspectionSettings
    from .progress import CancelToken, ProgressCallback
    from .proximity import SurfaceQuery
    from .search import SearchResult


def load_scan(path: Path | str) -> tuple[Mesh, "InputInfo"]:
    """Read the scan: a mesh (:func:`~bofr_core.pipeline.load_mesh`) or a point cloud, meshed
    (:func:`~bofr_core.pointcloud.load_point_scan`; ``validation["point_cloud"]`` is True)."""
    from .io import is_point_cloud
    from .pipeline import InputInfo, load_mesh, sha256_of
    from .pointcloud import load_point_scan

    p = Path(path)
    if not is_point_cloud(p):
        return load_mesh(p)
    mesh, report = load_point_scan(p)
    return mesh, InputInfo(str(p.resolve()), p.name, mesh.n_vertices, mesh.n_faces, sha256_of(p), report)


def find_part(scan: Mesh, cad: Mesh, settings: "InspectionSettings", *, search_triangles: Optional[int] = None,
              cad_query: Optional["SurfaceQuery"] = None, progress: Optional["ProgressCallback"] = None,
              cancel: Optional["CancelToken"] = None, timing: Optional[dict[str, float]] = None
              ) -> "PartSelection":
    """The part of ``scan``, simplified as the pipeline searches it and aligned.

    ``prepared`` of the result is ``(coarse, small)``: the part simplified to
    ``settings.max_scan_triangles``, and that again to ``search_triangles``
    (the method's coarse-to-fine search mesh; ``coarse`` itself when None);
    the alignment is computed on ``small``, as the pipeline always did.
    ``timing["simplify_s"]`` gets the time spent simplifying.
    """
    import time

    from .isolate import select_part
    from .simplify import simplify

    spent = {"simplify_s": 0.0}

    def prepare(m: Mesh) -> tuple[Any, Mesh]:
        t0 = time.perf_counter()
        coarse = simplify(m, settings.max_scan_triangles)
        small = simplify(coarse, search_triangles) if search_triangles else coarse
        spent["simplify_s"] += time.perf_counter() - t0
        return (coarse, small), small

    found = select_part(scan, cad, prepare=prepare, alignment=settings.alignment, align=settings.align,
                        tolerance=settings.tolerance, cad_query=cad_query, progress=progress, cancel=cancel,
                        exclude=getattr(settings, "exclude_vertices", None))
    if timing is not None:
        timing.update(spent)
    return found


def _isolation(insp: "Inspection") -> Optional["Isolation"]:
    return getattr(insp, "isolation", None)


def convergence_warnings(search: "SearchResult") -> list[str]:
    """Plain sentences on registrations that did not converge or were stopped by the time guard."""
    evs = search.evaluations
    ok = [e for e in evs if e.ok]
    capped = [e for e in ok if getattr(e, "converged", None) is False]
    timed = [e for e in evs if not e.ok and (e.error or "").startswith("time limit")]
    guard = getattr(search, "time_guard", None) or {}
    out = []
    sel = search.selected
    if sel is not None and getattr(evs[sel], "converged", None) is False:
        out.append(f"the selected registration (evaluation {sel}) did NOT converge: it stopped at its iteration "
                   f"cap after {evs[sel].iterations} iterations, so its result may be off; compare it with the "
                   "other members or raise the budget")
    if capped:
        out.append(f"{len(capped)} of {len(ok)} successful registrations stopped at their iteration cap without "
                   "converging")
    if timed:
        limit = guard.get("evaluation_limit_s")
        out.append(f"{len(timed)} evaluations were stopped by the time guard and recorded as failed"
                   + (f" (limit {limit:.0f} s per evaluation)" if limit else ""))
    if guard.get("search_time_up"):
        out.append(f"the search stopped at its time limit of {guard.get('search_limit_s'):.0f} s after "
                   f"{len(evs)} evaluations: the front may be incomplete")
    return out


def inspection_warnings(insp: "Inspection") -> list[str]:
    """The sentences the summary and result.json add: vertices left out, vertices still far from the
    CAD after registration, registrations that did not converge or ran out of time."""
    out = []
    iso = _isolation(insp)
    if iso is not None and iso.n_excluded:
        out.append(iso.summary())
    if iso is not None:
        far = iso.far(insp.criteria.reg_to_cad)
        if far:
            out.append(f"{far} vertices of the part are more than {iso.thresholds['outline_mm']:g} mm from the CAD "
                       "after registration: flagged, not excluded; check them (a fixture, a clamp or a gross defect)")
    cov = float(getattr(insp.criteria, "coverage", 1.0))
    if cov < 1.0:  # bofr_core.measure.coverage
        out.append(f"the scan covers {100 * cov:.1f} % of the CAD's area (occlusions, excluded vertices): the "
                   "Hausdorff distance and the fit measure the CAD -> scan direction there only")
    out += convergence_warnings(insp.search)
    return out


def result_extras(insp: "Inspection") -> dict[str, Any]:
    """``result.json`` entries: ``excluded`` (what was left out and why) and ``convergence``."""
    iso = _isolation(insp)
    evs = insp.search.evaluations
    sel = insp.search.selected
    conv = {
        "selected_converged": None if sel is None else getattr(evs[sel], "converged", None),
        "not_converged": [e.index for e in evs if e.ok and getattr(e, "converged", None) is False],
        "timed_out": [e.index for e in evs if not e.ok and (e.error or "").startswith("time limit")],
        "time_guard": dict(getattr(insp.search, "time_guard", None) or {}),
    }
    excluded = ({"count": 0, "of": insp.scan.n_vertices, "by_reason": {}} if iso is None
                else iso.to_dict(insp.criteria.reg_to_cad))
    return {"excluded": excluded, "convergence": conv}


def registered_output(insp: "Inspection", point_data: dict[str, np.ndarray]) -> tuple[Mesh, dict[str, np.ndarray]]:
    """``registered.ply``: every input vertex in input order with the input's faces and
    ``point_data`` expanded (NaN, or 0 / -1 for ``outlier`` / ``region_id``, where excluded), plus the
    per-vertex ``excluded`` flag (1 left out: placed by the rigid alignment only)."""
    iso = _isolation(insp)
    full = getattr(insp, "input_scan", None)
    if iso is None or full is None or not iso.n_excluded:
        return insp.registered, {**point_data, "excluded": np.zeros(insp.registered.n_vertices)}
    v = insp.alignment.apply(full.vertices)
    v[iso.part_index] = insp.registered.vertices
    fills = {"outlier": 0.0, "region_id": -1.0}
    data = {k: iso.expand(np.asarray(a, np.float64), fills.get(k, np.nan)) for k, a in point_data.items()}
    data["excluded"] = iso.excluded.astype(np.float64)
    return Mesh(v, full.faces, insp.registered.name), data


def npz_extras(insp: "Inspection") -> dict[str, np.ndarray]:
    """``members.npz`` arrays that reopen the exclusion: the input scan and the reason per vertex."""
    iso = _isolation(insp)
    full = getattr(insp, "input_scan", None)
    if iso is None or full is None or not iso.n_excluded:
        return {}
    return {"input_scan_vertices": full.vertices, "input_scan_faces": full.faces, "excluded_reason": iso.reason}


def restore(insp: "Inspection", arrays: dict[str, np.ndarray], record: Optional[dict] = None) -> "Inspection":
    """``insp`` (reopened from ``members.npz``) with its exclusion, when the file holds one.

    ``record`` is ``result.json``'s ``excluded`` (pieces and thresholds)."""
    from .errors import InputError
    from .isolate import Isolation

    if "excluded_reason" not in arrays:
        return insp
    reason = np.asarray(arrays["excluded_reason"], np.int8)
    full = Mesh(arrays["input_scan_vertices"], arrays["input_scan_faces"], insp.scan.name)
    if reason.shape != (full.n_vertices,) or int((reason == 0).sum()) != insp.scan.n_vertices:
        raise InputError("members.npz: the excluded vertices do not match the scan; the session is damaged")
    rec = record or {}
    iso = Isolation(reason, tuple(rec.get("pieces", ())), dict(rec.get("thresholds_mm", {})))
    return dataclasses.replace(insp, isolation=iso, input_scan=full)
