"""Results as the views see them
==============================

Plain helpers between the core's :class:`~bofr_core.pipeline.Inspection` and
the widgets: the immutable :class:`MemberView` snapshot of the shown member,
the recommended member, the message of a failed core call. No Qt.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from bofr_core import pipeline
from bofr_core.errors import BofrError
from bofr_core.files import to_json
from bofr_core.mesh import Mesh


@dataclass(frozen=True)
class MemberView:
    """What the views show of the selected member (a snapshot).

    Attributes
    ----------
    index : int
        Evaluation index of the member.
    recommended : int or None
        The search's recommended (QoS-optimal) member.
    evaluation : dict
        Its evaluation record (``Evaluation.to_dict()``).
    registered : Mesh
        The member carried to the full-resolution scan, CAD frame.
    aligned_scan : Mesh
        The free-state scan after the rigid pre-alignment.
    deviation, strain : ndarray, shape (n,)
        Signed deviation (mm) and strain per vertex of ``registered``.
    region_id : ndarray, shape (n,)
        Defect region of each vertex (-1: none; ids start at 0).
    defects : dict
        ``DefectReport.to_dict()``.
    criteria : dict
        Hausdorff, strain, stretch, QoS of ``registered``.
    tolerance : float
        Profile tolerance, mm.
    summary : str
        One paragraph for the status line.
    """

    index: int
    recommended: Optional[int]
    evaluation: dict
    registered: Mesh
    aligned_scan: Mesh
    deviation: np.ndarray
    strain: np.ndarray
    region_id: np.ndarray
    defects: dict
    criteria: dict
    tolerance: float
    summary: str = ""


#: Core modules an inspection's result is made of: imported up front so that
#: unpickling the first result (and showing members) does not import them.
CORE_MODULES = ("bofr_core.align", "bofr_core.search", "bofr_core.measure", "bofr_core.criteria",
                "bofr_core.simplify", "bofr_core.io")


def preload_core() -> None:
    """Import :data:`CORE_MODULES` (once, at start-up, not while a run goes on)."""
    for name in CORE_MODULES:
        try:
            importlib.import_module(name)
        except ImportError:  # a core still being written: the run will say what is missing
            pass


def error_text(exc: BaseException) -> str:
    """The message shown for a failed core call."""
    if isinstance(exc, BofrError):
        return str(exc)
    if isinstance(exc, MemoryError):
        return "out of memory: try a smaller 'max scan triangles' setting"
    if isinstance(exc, OSError):
        return f"{exc.strerror or exc} ({exc.filename or ''})"
    return f"internal error ({type(exc).__name__}: {exc}). Please report it."


def member_view(insp: pipeline.Inspection, recommended: Optional[int]) -> MemberView:
    """Snapshot of the shown member of ``insp`` (GUI thread, no worker running on it)."""
    idx = int(insp.selected)
    evs = insp.search.evaluations
    ev = next((e for e in evs if int(e.index) == idx), None)
    ev_d = ev.to_dict() if ev is not None else {"index": idx}
    d = insp.defects
    crit = insp.criteria.scalars() if insp.criteria is not None else {}
    params = ", ".join(f"{k} = {v:.4g}" for k, v in (ev.params if ev is not None else {}).items())
    summary = (f"evaluation {idx} ({params}): Hausdorff {crit.get('hausdorff', float('nan')):.4f} mm, "
               f"strain {crit.get('strain', float('nan')):.2e}, QoS {crit.get('qos', float('nan')):.1f} %"
               + ("  [recommended]" if idx == recommended else ""))
    return MemberView(
        index=idx, recommended=recommended, evaluation=ev_d, registered=insp.registered,
        aligned_scan=insp.aligned_scan,
        deviation=np.array(d.deviation, dtype=np.float64, copy=True),
        strain=np.array(insp.criteria.vertex_strain, dtype=np.float64, copy=True),
        region_id=np.array(d.region_id, dtype=np.int64, copy=True),
        defects=d.to_dict(), criteria=crit, tolerance=float(insp.settings.tolerance), summary=summary,
    )


def recommended_of(insp: pipeline.Inspection) -> Optional[int]:
    """The member the search's own heuristic recommends (the core decides;
    differs from ``selected`` when the user chose another member or a saved
    session was reopened on another member)."""
    search = insp.search
    rec = getattr(search, "recommended", None)
    if rec is not None:
        return int(rec)
    try:
        from bofr_core.search import select_member

        method = (getattr(search, "settings", None) or {}).get("method") or insp.settings.method
        if search.pareto:
            return int(select_member(search.evaluations, search.pareto, method,
                                     objectives=tuple(search.objectives))[0])
    except (ImportError, BofrError, ValueError, KeyError, TypeError, IndexError):
        pass
    return None if search.selected is None else int(search.selected)


# ---------------------------------------------------------------------- exports (run on worker threads)
def write_registered(insp: pipeline.Inspection, path: Path) -> dict[str, Path]:
    """The registered scan: PLY with deviation, strain, distance, outlier, region per vertex; or STL."""
    from bofr_core.io import write_mesh

    pdata = pipeline.point_data(insp) if path.suffix.lower() == ".ply" else None
    write_mesh(path, insp.registered, point_data=pdata)
    return {"registered": path}


def write_result_json(insp: pipeline.Inspection, path: Path) -> dict[str, Path]:
    """The inspection's result document (the CLI's ``result.json``)."""
    from bofr_core.files import atomic_write_text

    atomic_write_text(path, to_json(pipeline.result_dict(insp)))
    return {"result": path}


def write_report(insp: pipeline.Inspection, folder: Path) -> dict[str, Path]:
    """The report files (``bofr_report.write_report``: the CLI's ``--report`` code) in ``folder``."""
    from bofr_report import write_report as core_write_report

    return {str(k): Path(v) for k, v in dict(core_write_report(insp, folder)).items()}


EXPORTERS: dict[str, Callable[[pipeline.Inspection, Path], dict[str, Path]]] = {
    "registered": write_registered, "result": write_result_json, "report": write_report,
}
