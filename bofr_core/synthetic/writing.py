"""Case files
==========

:func:`write_case`: the case's meshes (PLY, mm), its truth (JSON and NPZ)
and its named contour zones (as ``bofr inspect --zones`` reads them).
"""
from __future__ import annotations

import io as _io
from pathlib import Path
from typing import Union

import numpy as np

from .case import Case

PathLike = Union[str, Path]


def write_case(case: Case, directory: PathLike) -> dict[str, Path]:
    """Write a case beside its truth.

    Files: ``cad.ply``, ``scan.ply`` and ``manufactured.ply`` (binary PLY,
    float64, header comment ``units mm``; manufactured carries the
    per-vertex ``kda``), ``truth.json`` (``"units": "mm"``, defects with their
    params, kda and defect vertex ids as lists, pose, info) and ``truth.npz``
    (kda, noise, normals, defect ids as arrays). A case scanned as a point
    cloud (``info["scan_conditions"]["points"]``) has ``scan.ply`` without
    faces or ``scan.xyz`` instead; one with clutter lists its clutter
    vertices in ``truth.json`` (``clutter_vertex_ids``, per kind) and
    ``truth.npz`` (``clutter/<kind>``).

    Parameters
    ----------
    case : Case
    directory : str or Path
        Created if missing.

    Returns
    -------
    dict of str to Path
        ``"cad"``, ``"scan"``, ``"manufactured"``, ``"truth"``, ``"arrays"``.
    """
    from ..files import atomic_write_bytes, atomic_write_text, to_json
    from ..io import write_mesh, write_points  # VTK: only when writing

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = {k: d / f"{k}.ply" for k in ("cad", "scan", "manufactured")}
    points = (case.info.get("scan_conditions") or {}).get("points")
    if points == "xyz":
        paths["scan"] = d / "scan.xyz"
    paths["truth"] = d / "truth.json"
    paths["arrays"] = d / "truth.npz"
    paths["zones"] = d / "zones.json"
    note = f"BOFR synthetic case {case.name} (seed {case.info.get('seed')})"
    write_mesh(paths["cad"], case.cad, {}, comment=f"{note}: nominal CAD")
    # The scan carries no ground truth: it must look like a scanner's output.
    if points:
        write_points(paths["scan"], case.scan.vertices, comment=f"{note}: free-state scan, points only")
    else:
        write_mesh(paths["scan"], case.scan, {}, comment=f"{note}: free-state scan")
    write_mesh(paths["manufactured"], case.manufactured, {"kda": case.kda},
               comment=f"{note}: true registration of the scan vertices (CAD frame)")
    truth = dict(
        format="bofr-synthetic-truth", version=1, units="mm", name=case.name,
        files={k: p.name for k, p in paths.items() if k != "truth"},
        pose=case.pose, noise_sigma_mm=case.noise_sigma_mm, info=case.info,
        defects=[dict(id=df.id, kind=df.kind, zone=df.zone, amplitude_mm=df.amplitude_mm, params=df.params)
                 for df in case.defects],
        kda=case.kda, defect_vertex_ids=case.defect_vertex_ids)
    if case.clutter_vertex_ids:
        truth["clutter_vertex_ids"] = case.clutter_vertex_ids
    atomic_write_text(paths["truth"], to_json(truth))
    atomic_write_text(paths["zones"], to_json(contour_zones(case), indent=None))
    buf = _io.BytesIO()
    np.savez_compressed(buf, kda=case.kda, noise=case.noise, manufactured_normals=case.manufactured_normals,
                        scan_normals=case.scan_normals, pose=case.pose,
                        **{f"ids/{k}": v for k, v in case.defect_vertex_ids.items()},
                        **{f"clutter/{k}": v for k, v in case.clutter_vertex_ids.items()})
    atomic_write_bytes(paths["arrays"], buf.getvalue())
    return paths


def contour_zones(case: "Case") -> dict:
    """The case's named contour zones, as ``bofr inspect --zones`` reads them.

    One zone per contour defect (zero amplitudes included), on the CAD's
    nominal contour polyline of the fully offset stretch. Units mm.
    """
    zones = [
        {"name": d.zone if d.zone.startswith("contour") else f"contour-{d.zone}",
         "polyline": np.asarray(d.params["polyline"], dtype=np.float64).tolist()}
        for d in case.defects if d.kind == "contour"
    ]
    return {"units": "mm", "zones": zones}
