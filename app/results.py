"""Results as the views see them
==============================

Plain helpers between the core's frozen :class:`~bofr_core.pipeline.Inspection`
and the widgets: the status line of the shown member, the message of a failed
core call, the exporters. No Qt.
"""
from __future__ import annotations

import importlib
from pathlib import Path
from typing import Callable

from bofr_core import session
from bofr_core.errors import BofrError
from bofr_core.files import to_json
from bofr_core.pipeline import Inspection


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


def member_summary(insp: Inspection) -> str:
    """One line on the shown member of ``insp``, for the status bar."""
    idx = insp.selected
    ev = next((e for e in insp.search.evaluations if int(e.index) == idx), None)
    crit = insp.criteria.scalars()
    params = ", ".join(f"{k} = {v:.4g}" for k, v in (ev.params if ev is not None else {}).items())
    return (f"evaluation {idx} ({params}): Hausdorff {crit['hausdorff']:.4f} mm, "
            f"strain {crit['strain']:.2e}, QoS {crit['qos']:.1f} %"
            + ("  [recommended]" if idx == insp.recommended else "")
            + ("  [did NOT converge: stopped at its iteration cap]" if ev is not None and ev.converged is False
               else ""))


# ---------------------------------------------------------------------- exports (run on worker threads)
def write_registered(insp: Inspection, path: Path) -> dict[str, Path]:
    """The registered scan: PLY with deviation, strain, distance, outlier, region per vertex; or STL."""
    from bofr_core.io import write_mesh

    pdata = session.point_data(insp) if path.suffix.lower() == ".ply" else None
    write_mesh(path, insp.registered, point_data=pdata)
    return {"registered": path}


def write_result_json(insp: Inspection, path: Path) -> dict[str, Path]:
    """The inspection's result document (the CLI's ``result.json``)."""
    from bofr_core.files import atomic_write_text

    atomic_write_text(path, to_json(session.result_dict(insp)))
    return {"result": path}


def write_report(insp: Inspection, folder: Path) -> dict[str, Path]:
    """The report files (``bofr_report.write_report``: the CLI's ``--report`` code) in ``folder``."""
    from bofr_report import write_report as core_write_report

    return {str(k): Path(v) for k, v in dict(core_write_report(insp, folder)).items()}


EXPORTERS: dict[str, Callable[[Inspection, Path], dict[str, Path]]] = {
    "registered": write_registered, "result": write_result_json, "report": write_report,
}
