"""Session
=======

An :class:`~bofr_core.pipeline.Inspection` on disk and back: ``result.json``
(the JSON document, mm, with its format and version), ``registered.ply`` (the
shown member with per-vertex results) and ``members.npz`` (every member's
vertices), written atomically by :func:`write_outputs` and reopened, without
re-running the search, by :func:`load_inspection`.
"""
from __future__ import annotations

import dataclasses
import io
import json
import platform
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

from . import __version__
from .errors import InputError
from .files import to_json
from .measure.annotations import annotations_dict
from .mesh import Mesh
from .pipeline import InputInfo, Inspection, InspectionSettings, member_result
from .scan_part import npz_extras, registered_output, restore, result_extras

if TYPE_CHECKING:
    from .search import SearchResult

RESULT_FORMAT = "bofr-inspect-result"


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
                                               "seconds", "time_guard")},
        "timing": {k: round(float(v), 4) for k, v in insp.timing.items()},
    }
    d.update(insp.defects.to_dict())
    d.update(result_extras(insp))  # excluded vertices and convergence (bofr_core.scan_part)
    d.update(annotations_dict(insp))  # colour_scale, probes, sections (bofr_core.measure.annotations)
    return d


def point_data(insp: Inspection) -> dict[str, np.ndarray]:
    """Per-vertex arrays written as properties of ``registered.ply``, each shape (n,)."""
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
    registered, pdata = registered_output(insp, point_data(insp))  # every input vertex, with ``excluded``
    write_mesh(paths["registered"], registered, point_data=pdata,
               comment=f"BOFR Inspect {__version__} registered scan, method {insp.settings.method}, "
                       f"evaluation {insp.selected}")
    atomic_write_bytes(paths["members"], members_npz(insp))
    atomic_write_text(paths["result"], to_json(result_dict(insp)))
    return paths


def members_npz(insp: Inspection) -> bytes:
    """Registered vertices of every successful evaluation (on the mesh the
    search registered), plus that mesh, so a session reopens without
    recomputing. Units mm."""
    buf = io.BytesIO()
    arrays = {f"eval_{i:04d}": v for i, v in insp.member_vertices.items()}
    np.savez_compressed(
        buf, units=np.array("mm"), version=np.array(__version__),
        cad_vertices=insp.cad.vertices, cad_faces=insp.cad.faces,
        scan_vertices=insp.scan.vertices, scan_faces=insp.scan.faces,
        aligned_vertices=insp.aligned_scan.vertices,
        work_vertices=insp.work_scan.vertices, work_faces=insp.work_scan.faces, **arrays, **npz_extras(insp),
    )
    return buf.getvalue()


def with_recommended(search: SearchResult, method: str) -> SearchResult:
    """``search`` with its ``recommended`` member: the search's own heuristic
    (:func:`~bofr_core.search.select_member`) for results saved without one."""
    if search.recommended is not None or not search.pareto:
        return search
    from .search import select_member

    rec, _ = select_member(search.evaluations, search.pareto, method, objectives=tuple(search.objectives))
    return dataclasses.replace(search, recommended=int(rec))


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
        work = (Mesh(arrays["work_vertices"], arrays["work_faces"], f"{scan.name} (simplified)") if simplified
                else aligned)
        search = SearchResult.from_dict({**d.get("search", {}), **{k: d[k] for k in (
            "objectives", "parameters", "evaluations", "pareto", "selected", "recommended", "selection_reason",
            "cancelled") if k in d}})
        members = {int(k[5:]): v for k, v in arrays.items() if k.startswith("eval_")}
        settings = InspectionSettings.from_dict(d["settings"])
        alignment = AlignmentResult.from_dict(d["alignment"])
        search = with_recommended(search, settings.method)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{out}: the saved inspection is incomplete or from another version ({exc})") from None
    selected: Optional[int] = search.selected
    if selected is None:
        raise InputError(f"{rpath}: the saved inspection shows no member (\"selected\" is null): run it again")
    member = member_result(int(selected), settings=settings, cad=cad, scan=scan, aligned_scan=aligned,
                           work_scan=work, member_vertices=members, nominal=cad_info.features)
    insp = Inspection(
        settings=settings, cad=cad, scan=scan, cad_info=cad_info, scan_info=scan_info, alignment=alignment,
        aligned_scan=aligned, work_scan=work, search=search, member=member,
        timing={k: float(v) for k, v in d.get("timing", {}).items()}, member_vertices=members,
    )
    return restore(insp, arrays, d.get("excluded"))  # the vertices left out, if any
