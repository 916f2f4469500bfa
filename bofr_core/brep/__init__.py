"""B-rep nominals
==============

STEP and IGES CAD through gmsh's OpenCASCADE kernel: :func:`read_brep`
tessellates the part within a chordal tolerance (checked by sampling the
B-rep against the facets), keeps one skin of a thin solid, and takes the
nominal features from the B-rep's own curves -- hole centres, radii and axes
from the hole edges, one contour zone per outer edge -- so that the
measurement never re-estimates them from facets. Choices and measurements:
docs/batch.md ("STEP and IGES nominals").

* ``units`` -- the length unit a file declares;
* ``kernel`` -- the gmsh session (global state, quiet), reading, topology;
* ``tessellate`` -- sizes, chordal check and refinement, skins and winding;
* ``features`` -- holes and contour edges, and their forms for the measurement.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ..errors import InputError
from ..io import ValidationReport
from ..mesh import Mesh
from .features import BrepEdge, BrepFeatures, BrepHole, extract, nominal_specs
from .kernel import body_faces, load, loose_entities, quiet, session
from .tessellate import MAX_REFINE, choose_side, orient_surface, skin_groups, tessellate
from .units import declared_unit

PathLike = Union[str, os.PathLike]

CAD_FORMATS = (".step", ".stp", ".iges", ".igs")
DEFAULT_CHORD_TOL_MM = 0.005
"""Largest distance of a facet from the true surface (and of a contour chord from its edge), mm."""
SIDES = ("outer", "inner", "+x", "-x", "+y", "-y", "+z", "-z")
"""Skin choices of a thin solid (``--cad-side``)."""

__all__ = ["read_brep", "BrepFeatures", "BrepHole", "BrepEdge", "BrepInfo", "nominal_specs", "declared_unit",
           "quiet", "CAD_FORMATS", "DEFAULT_CHORD_TOL_MM", "SIDES"]


@dataclass
class BrepInfo(ValidationReport):
    """What :func:`read_brep` read and did (the ``validation`` of a B-rep input).

    A :class:`~bofr_core.io.ValidationReport` (same checks on the
    tessellation as on a mesh file) with the B-rep's own fields.

    Attributes
    ----------
    kernel : str
        ``"gmsh <version> / OpenCASCADE"``.
    unit : str
        Length unit the file declares (``"MM"``, ``"IN"``, ``"M"``...).
    unit_to_mm : float or None
        Millimetres per file unit (None: a named unit the kernel converted).
    body : str
        ``"surface"`` (a surface model) or ``"thin solid"``.
    side : str or None
        The skin used of a thin solid; ``side_reason`` says why.
    thickness_mm : float or None
        Median thickness of a thin solid.
    chord_tol_mm, chord_error_mm : float
        Asked tolerance and the largest facet/chord error found by sampling.
    n_brep_faces, n_holes, n_edges : int
        B-rep faces tessellated, holes and contour edges found.
    seconds : float
        Time to read and tessellate.
    """

    kernel: str = ""
    unit: str = "MM"
    unit_to_mm: Optional[float] = 1.0
    body: str = "surface"
    side: Optional[str] = None
    side_reason: str = ""
    thickness_mm: Optional[float] = None
    chord_tol_mm: float = DEFAULT_CHORD_TOL_MM
    chord_error_mm: float = 0.0
    n_brep_faces: int = 0
    n_holes: int = 0
    n_edges: int = 0
    seconds: float = 0.0


def _check_path(p: Path, chord_tol: float, side: Optional[str]) -> None:
    if not p.exists():
        raise InputError(f"{p}: file not found; check the path and the file name")
    if p.is_dir():
        raise InputError(f"{p}: is a folder, not a CAD file; choose a file inside it")
    if p.suffix.lower() not in CAD_FORMATS:
        raise InputError(f"{p}: not a STEP or IGES file (extension {p.suffix or '(none)'}); "
                         f"BOFR reads B-rep CAD as {', '.join(CAD_FORMATS)}")
    if p.stat().st_size == 0:
        raise InputError(f"{p}: the file is empty (0 bytes); export the CAD again")
    if not (math.isfinite(chord_tol) and 1e-5 <= chord_tol <= 1.0):
        raise InputError(f"--cad-chord-tol must be between 0.00001 and 1 mm, got {chord_tol}")
    if side is not None and side not in SIDES:
        raise InputError(f"--cad-side {side!r}: choose one of {', '.join(SIDES)}")


def read_brep(path: PathLike, chord_tol: float = DEFAULT_CHORD_TOL_MM, side: Optional[str] = None, *,
              max_edge: Optional[float] = None) -> tuple[Mesh, BrepFeatures, BrepInfo]:
    """Read a STEP or IGES part as a nominal mesh with its B-rep features.

    Parameters
    ----------
    path : path
        ``.step``/``.stp`` or ``.iges``/``.igs``: one surface body (sewn faces)
        or one thin solid. Coordinates are converted to mm from the unit the
        file declares (said in the warnings when it is not mm).
    chord_tol : float
        Largest distance of a facet from the true surface and of a contour
        chord from its edge, mm (checked by sampling; refined up to
        :data:`MAX_REFINE` times).
    side : str, optional
        Skin of a thin solid, one of :data:`SIDES`; default ``"outer"`` (the
        convex skin) for a curved part, the skin facing the dominant +axis for
        a flat one. The choice and its reason are in the warnings.
    max_edge : float, optional
        Largest facet edge, mm (default: the bounding-box diagonal / 50, near
        the density of the paper's CAD meshes).

    Returns
    -------
    mesh : Mesh
        The skin's tessellation, mm, consistently wound (a thin solid's
        normals point out of the material; a surface's largest mean-normal
        component is positive).
    features : BrepFeatures
        Holes and outer-contour edges, with their tessellation vertex ids.
    info : BrepInfo
        Validation of the tessellation and what was done.

    Raises
    ------
    InputError
        Missing, empty, unreadable or unit-less file; an assembly of several
        parts; a solid that is not a thin sheet; a bad ``chord_tol``/``side``.
    """
    # the mesh reader's own checks and warnings, so a B-rep nominal is validated like a mesh file
    from ..io._common import _Raw
    from ..io._validate import _assemble

    t0 = time.perf_counter()
    p = Path(path)
    _check_path(p, float(chord_tol), side)
    with session() as gmsh:
        load(gmsh, p)
        unit_name, to_mm = declared_unit(p)  # after the kernel read: an unreadable file is said so first
        body, faces = body_faces(gmsh, p)
        box = np.array([gmsh.model.getBoundingBox(2, f) for f in faces]).reshape(-1, 6)
        diag = float(np.linalg.norm(box[:, 3:].max(axis=0) - box[:, :3].min(axis=0)))
        edge = float(max_edge) if max_edge else max(diag / 50.0, 10 * chord_tol)
        loose = loose_entities(gmsh)
        groups = skin_groups(gmsh, faces) if body == "thin solid" else [faces]
        used, xyz, tris, err = tessellate(gmsh, faces, float(chord_tol), edge, [f for g in groups[:2] for f in g])
        coord = dict(zip(used.tolist(), xyz))
        side_used, reason, thick = None, "", None
        if body == "thin solid":
            skin, oriented, side_used, reason, thick = choose_side(gmsh, p, groups, tris, coord, side)
        else:
            if side is not None:
                raise InputError(f"{p}: --cad-side {side}: the file is a surface model (one skin already); "
                                 "leave --cad-side out")
            skin, oriented = faces, orient_surface(tris, faces)
        t = np.vstack([oriented[f] for f in skin])
        tags = np.unique(t)
        idx = np.searchsorted(tags, t)
        v = np.array([coord[int(k)] for k in tags])
        if body == "surface":
            n = Mesh(v, idx).face_normals().T @ Mesh(v, idx).face_areas()
            if n[int(np.argmax(np.abs(n)))] < 0:
                idx = idx[:, [0, 2, 1]]
        mesh, rep = _assemble(p, _Raw("step" if p.suffix.lower() in (".step", ".stp") else "iges", v,
                                      np.full(len(idx), 3, np.int64), idx.ravel(), {}, 0))
        feats, fwarn = extract(gmsh, mesh, tags, skin)
        version = gmsh.__version__
    info = BrepInfo(**rep.to_dict())
    info.kernel = f"gmsh {version} / OpenCASCADE"
    info.unit, info.unit_to_mm = unit_name, to_mm
    if unit_name != "MM":
        f = f" (x {to_mm:g})" if to_mm else ""
        info.warnings.append(f"the CAD file is in {unit_name}: converted to mm{f} by the CAD kernel")
    info.body, info.side, info.side_reason, info.thickness_mm = body, side_used, reason, thick
    if body == "thin solid":
        info.warnings.append(f"thin solid ({thick:.3f} mm thick): inspecting its skin '{side_used}': {reason}")
    info.warnings += fwarn
    if loose:
        info.warnings.append(f"the file also holds {' and '.join(loose)} on no face (construction geometry): "
                             "ignored")
    info.chord_tol_mm, info.chord_error_mm = float(chord_tol), float(err)
    if err > chord_tol:
        info.warnings.append(f"the tessellation is within {err * 1000:.1f} um of the B-rep, above the asked "
                             f"{chord_tol * 1000:.1f} um after {MAX_REFINE} refinements")
    info.n_brep_faces, info.n_holes, info.n_edges = len(skin), len(feats.holes), len(feats.edges)
    info.seconds = time.perf_counter() - t0
    return mesh, feats, info
