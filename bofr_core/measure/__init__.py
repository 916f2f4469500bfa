"""Defect identification
=====================

Steps #7 and #10 of the paper (Sections 2.5 and 2.7): the registered scan (REG:
the scan's faces with the registered vertices, CAD frame) is inspected against
the nominal CAD mesh like a rigid part's scan in a conventional CAI tool.
:func:`identify_defects` runs it all; one module per measurement:

* ``deviation`` -- signed surface-profile deviation, off-edge vertices;
* ``outliers`` -- generalised ESD test and connected defect regions;
* ``holes`` -- circle fits and hole position (ISO 1101);
* ``contours`` -- contour profile by zone (corners, lines and arcs, user zones);
* ``report`` -- :class:`DefectReport`, its JSON and text forms.

Deterministic (no randomness; stable sorts). The method and its derivations:
docs/measure.md.
"""
from __future__ import annotations

from ._base import DEFAULT_TOLERANCE_MM, outer_loop
from .contours import (
    DEFAULT_CORNER_ANGLE_DEG,
    STRAIGHT_ANGLE_DEG,
    ContourProfile,
    Zone,
    ZoneResult,
    ZoneSpec,
    contour_breaks,
    contour_corners,
    measure_contour,
)
from .deviation import OVERHANG_RATIO, SurfaceDeviation, surface_deviation
from .holes import CircleFit, HoleResult, NominalHole, fit_circle_2d, fit_circle_3d, measure_holes
from .outliers import DefectRegion, defect_regions, generalized_esd
from .report import DefectReport, identify_defects
from .verdict import FeatureCheck, PartVerdict, inspection_verdict, judge, result_verdict

__all__ = [
    "DEFAULT_CORNER_ANGLE_DEG",
    "DEFAULT_TOLERANCE_MM",
    "OVERHANG_RATIO",
    "STRAIGHT_ANGLE_DEG",
    "CircleFit",
    "ContourProfile",
    "DefectRegion",
    "DefectReport",
    "FeatureCheck",
    "HoleResult",
    "NominalHole",
    "PartVerdict",
    "SurfaceDeviation",
    "Zone",
    "ZoneResult",
    "ZoneSpec",
    "contour_breaks",
    "contour_corners",
    "defect_regions",
    "fit_circle_2d",
    "fit_circle_3d",
    "generalized_esd",
    "identify_defects",
    "inspection_verdict",
    "judge",
    "measure_contour",
    "measure_holes",
    "outer_loop",
    "result_verdict",
    "surface_deviation",
]
