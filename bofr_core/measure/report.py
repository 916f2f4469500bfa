"""Defect report
=============

:func:`identify_defects` runs every measurement of the registered scan against
the CAD (paper steps #7 and #10) into a :class:`DefectReport`, which gives
them as JSON-ready dicts and as readable text.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Optional, Sequence

import numpy as np

from ..errors import InputError
from ..files import json_float, jsonable
from ..mesh import Mesh
from ..progress import CancelToken, Progress, ProgressCallback, check, emit
from ..proximity import SurfaceQuery
from ._base import DEFAULT_TOLERANCE_MM, BoundaryModel
from .contours import DEFAULT_CORNER_ANGLE_DEG, ZoneResult, ZoneSpec, measure_contour
from .deviation import surface_deviation
from .holes import HoleResult, NominalHole, measure_holes
from .outliers import DefectRegion, defect_regions, generalized_esd

#: JSON keys of each measured feature, in output order: its attribute names
#: (``pass`` is the attribute ``passed``).
_HOLE_KEYS = ("name", "nominal_center", "measured_center", "radius", "nominal_radius", "deviation",
              "deviation_vector", "normal_offset", "normal", "pass", "missing", "fit_rms", "source")
_ZONE_KEYS = ("name", "kind", "shape", "n_points", "median", "mean", "min", "max", "pass", "length", "start", "end",
              "source", "status", "measured_length")
_REGION_KEYS = ("id", "size", "area", "peak_deviation", "mean_deviation", "location", "centroid", "radius",
                "max_strain", "mean_strain")


def _record(obj: Any, keys: tuple[str, ...]) -> dict[str, Any]:
    """JSON-ready dict of the attributes ``keys`` of a result (NaN becomes None)."""
    return jsonable({k: getattr(obj, "passed" if k == "pass" else k) for k in keys})


def _mm(x: Optional[float], signed: bool = True) -> str:
    if x is None or not math.isfinite(x):
        return "n/a"
    return f"{x:+.3f}" if signed else f"{x:.3f}"


@dataclass
class DefectReport:
    """Everything :func:`identify_defects` measured.

    Attributes
    ----------
    deviation : ndarray, shape (n,)
        Signed surface deviation per REG vertex, mm (normal component for
        ``off_edge`` vertices).
    closest : ndarray, shape (n, 3)
        Closest CAD point per REG vertex.
    off_edge : ndarray of bool, shape (n,)
        REG vertices overhanging the CAD boundary.
    outlier : ndarray of bool, shape (n,)
        Flagged by the generalised ESD test.
    region_id : ndarray of int64, shape (n,)
        Defect region per vertex (index into ``regions``), -1 for none.
    holes : list of HoleResult
    contours : list of ZoneResult
    regions : list of DefectRegion
    contour_vertices : ndarray of int64, shape (q,)
        REG outer-boundary vertices, ordered (empty for a closed REG).
    contour_deviation : ndarray, shape (q,)
        Their signed in-plane contour deviation, mm (positive outward).
    cad_contour : ndarray of int64
        CAD outer contour (origin of user arc-length zones at index 0).
    tolerance, position_tolerance, alpha : float
        Settings used.
    contour_measured : ndarray of bool, shape (q,), optional
        Contour vertices on the part's own edge (False: an occlusion's or an
        exclusion's rim, not measured); None: all.
    """

    deviation: np.ndarray
    closest: np.ndarray
    off_edge: np.ndarray
    outlier: np.ndarray
    region_id: np.ndarray
    holes: list[HoleResult]
    contours: list[ZoneResult]
    regions: list[DefectRegion]
    contour_vertices: np.ndarray
    contour_deviation: np.ndarray
    cad_contour: np.ndarray
    tolerance: float
    position_tolerance: float
    alpha: float
    max_outlier_fraction: float = 0.1
    contour_measured: Optional[np.ndarray] = None

    def surface_stats(self) -> dict[str, Any]:
        """Summary statistics of the surface deviation (JSON-ready)."""
        d = self.deviation
        has = d.size > 0
        return {
            "n_vertices": int(d.size),
            "mean": json_float(d.mean()) if has else None,
            "std": json_float(d.std(ddof=1)) if d.size > 1 else None,
            "rms": json_float(np.sqrt(np.mean(d**2))) if has else None,
            "min": json_float(d.min()) if has else None,
            "max": json_float(d.max()) if has else None,
            "n_off_edge": int(np.count_nonzero(self.off_edge)),
            "n_outliers": int(np.count_nonzero(self.outlier)),
            "n_regions": len(self.regions),
            "alpha": float(self.alpha),
            "max_outlier_fraction": float(self.max_outlier_fraction),
            "tolerance": float(self.tolerance),
            "position_tolerance": float(self.position_tolerance),
        }

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: ``holes``, ``contours``, ``defect_regions``, ``surface``.

        Lengths in mm; NaN becomes None.
        """
        return {
            "holes": [_record(h, _HOLE_KEYS) for h in self.holes],
            "contours": [_record(z, _ZONE_KEYS) for z in self.contours],
            "defect_regions": [_record(r, _REGION_KEYS) for r in self.regions],
            "surface": self.surface_stats(),
        }

    def summary(self) -> str:
        """Readable multi-line report (mm with 3 decimals, µm for small values)."""
        s = self.surface_stats()
        lines = [
            f"Surface profile ({s['n_vertices']} vertices): mean {_mm(s['mean'])} mm, "
            f"std {_mm(s['std'], False)} mm ({(s['std'] or 0) * 1000:.1f} µm), "
            f"min {_mm(s['min'])} mm, max {_mm(s['max'])} mm; {s['n_off_edge']} off-edge",
            f"Outliers (generalised ESD, alpha={self.alpha:g}, at most "
            f"{100 * self.max_outlier_fraction:g} %): {s['n_outliers']} vertices, {len(self.regions)} region(s)",
        ]
        for r in self.regions:
            x, y, z = r.location
            lines.append(
                f"  R{r.id}: {r.size} vertices, {r.area:.1f} mm², peak {_mm(r.peak_deviation)} mm "
                f"at ({x:.3f}, {y:.3f}, {z:.3f}), mean {_mm(r.mean_deviation)} mm, radius {r.radius:.1f} mm"
                + (f", max strain {r.max_strain:.2e}" if r.max_strain is not None else "")
            )
        if self.holes:
            lines.append(f"Holes (position tolerance Ø{self.position_tolerance:.3f} mm: pass if 2|d| <= tol):")
            for h in self.holes:
                c = h.nominal_center
                if h.missing:
                    lines.append(f"  {h.name}: nominal ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) "
                                 f"r {h.nominal_radius:.3f} mm: MISSING on the scan  FAIL")
                    continue
                dv = h.deviation_vector
                lines.append(
                    f"  {h.name}: nominal ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) r {h.nominal_radius:.3f} -> "
                    f"{h.radius:.3f} mm; position deviation {h.deviation:.3f} mm ({1000 * h.deviation:.0f} µm) "
                    f"[{dv[0]:+.3f}, {dv[1]:+.3f}, {dv[2]:+.3f}]  {'PASS' if h.passed else 'FAIL'}"
                )
        if self.contours:
            lines.append(f"Contour zones (profile tolerance {self.tolerance:.3f} mm: pass if all |d| <= "
                         f"{0.5 * self.tolerance:.3f} mm; + = material added):")
            for z in self.contours:
                med = z.median
                status = getattr(z, "status", "measured")
                seen = (f", {100 * z.measured_length / z.length:.0f} % measured" if status != "measured" and z.length > 0
                        else "")
                verdict = ("NOT MEASURED (occluded or excluded)" if status == "not measured"
                           else "PASS" if z.passed else "FAIL")
                lines.append(
                    f"  {z.name} ({z.shape or z.kind}, {z.length:.1f} mm, {z.n_points} pts{seen}): median {_mm(med)} mm"
                    + (f" ({1000 * med:.0f} µm)" if math.isfinite(med) else "")
                    + f", mean {_mm(z.mean)}, min {_mm(z.min)}, max {_mm(z.max)}  {verdict}"
                )
        return "\n".join(lines)


def identify_defects(
    registered: Mesh,
    cad: Mesh,
    *,
    cad_query: Optional[SurfaceQuery] = None,
    tolerance: float = DEFAULT_TOLERANCE_MM,
    alpha: float = 0.05,
    max_outlier_fraction: float = 0.1,
    zones: Optional[Iterable[ZoneSpec]] = None,
    vertex_strain: Optional[np.ndarray] = None,
    position_tolerance: Optional[float] = None,
    min_region_size: int = 3,
    corner_angle: float = DEFAULT_CORNER_ANGLE_DEG,
    hole_match_radius: Optional[float] = None,
    arc_correction: bool = True,
    nominal_holes: Optional[Sequence[NominalHole]] = None,
    nominal_zones: Optional[Sequence[ZoneSpec]] = None,
    aligned_vertices: Optional[np.ndarray] = None,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
) -> DefectReport:
    """Inspect the registered scan against the CAD (paper steps #7 and #10).

    Parameters
    ----------
    registered : Mesh
        REG: the scan's faces with the registered vertices, CAD frame, mm.
    cad : Mesh
        Nominal CAD mesh.
    cad_query : SurfaceQuery, optional
        Prebuilt query on ``cad`` (e.g. the one the search used).
    tolerance : float
        Profile tolerance range, mm (paper: 1 mm).
    alpha : float
        Significance level of the ESD outlier test.
    max_outlier_fraction : float
        Upper bound of the ESD test as a fraction of the vertices.
    zones : iterable of Zone / (name, spec) / dict, optional
        User contour zones.
    vertex_strain : ndarray, shape (n,), optional
        Per-vertex registration strain, summarised per defect region.
    position_tolerance : float, optional
        Diameter of the hole position zone; default ``tolerance``.
    min_region_size : int
        Smallest defect region kept, in vertices.
    corner_angle : float
        Corner threshold of the automatic contour zones, degrees.
    hole_match_radius : float, optional
        See :func:`measure_holes`.
    arc_correction : bool
        See :func:`measure_contour`.
    nominal_holes, nominal_zones : optional
        Exact nominal holes and contour edges (e.g. from the B-rep), see
        :func:`measure_holes` and :func:`measure_contour`; default: from the CAD mesh.
    aligned_vertices : ndarray, shape (n, 3), optional
        The same scan as rigidly aligned, before registration: see
        :func:`measure_contour` (a poor registration must not turn the part's
        own edge into a "cut" whose zones are not measured).
    progress, cancel : optional
        Progress callback and cancel token.

    Returns
    -------
    DefectReport
    """
    if registered.n_faces == 0 or cad.n_faces == 0:
        raise InputError("defect identification needs triangle meshes for both the registered scan and the CAD")
    if not np.all(np.isfinite(registered.vertices)):
        raise InputError(f"registered mesh {registered.name!r} has non-finite vertices")
    if vertex_strain is not None and np.shape(vertex_strain) != (registered.n_vertices,):
        raise InputError(f"vertex_strain has shape {np.shape(vertex_strain)}, expected ({registered.n_vertices},)")
    ptol = float(tolerance if position_tolerance is None else position_tolerance)
    total = 4.0
    emit(progress, Progress("defects", 0, total, "surface deviation"))
    bm = BoundaryModel(cad)
    sd = surface_deviation(registered.vertices, cad, cad_query=cad_query, _boundary=bm)
    check(cancel)
    emit(progress, Progress("defects", 1, total, "outliers (generalised ESD)"))
    out_idx = generalized_esd(sd.deviation, alpha=alpha, max_outlier_fraction=max_outlier_fraction)
    outlier = np.zeros(registered.n_vertices, dtype=bool)
    outlier[out_idx] = True
    regions, region_id = defect_regions(registered, outlier, sd.deviation, min_size=min_region_size,
                                        vertex_strain=vertex_strain)
    check(cancel)
    emit(progress, Progress("defects", 2, total, "holes"))
    holes = measure_holes(registered, cad, position_tolerance=ptol, match_radius=hole_match_radius,
                          nominal_holes=nominal_holes)
    check(cancel)
    emit(progress, Progress("defects", 3, total, "contour profile"))
    prof = measure_contour(registered, cad, tolerance=tolerance, zones=zones, corner_angle=corner_angle,
                           arc_correction=arc_correction, nominal_zones=nominal_zones,
                           aligned_vertices=aligned_vertices, _boundary=bm)
    emit(progress, Progress("defects", 4, total, "done"))
    empty_i = np.zeros(0, dtype=np.int64)
    return DefectReport(
        deviation=sd.deviation,
        closest=sd.closest,
        off_edge=sd.off_edge,
        outlier=outlier,
        region_id=region_id,
        holes=holes,
        contours=prof.zones if prof else [],
        regions=regions,
        contour_vertices=prof.scan_vertices if prof else empty_i,
        contour_deviation=prof.deviation if prof else np.zeros(0),
        cad_contour=prof.cad_contour if prof else empty_i,
        tolerance=float(tolerance),
        position_tolerance=ptol,
        alpha=float(alpha),
        max_outlier_fraction=float(max_outlier_fraction),
        contour_measured=prof.measured if prof else None,
    )
