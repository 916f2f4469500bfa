"""Synthetic case studies
======================

Virtual parts with known ground truth, shaped like the paper's A1-A3, B, C
and D (BOFR-2 paper, Sections 2.6, 3.1-3.2, Tables 1-4): a nominal CAD mesh,
a free-state SCAN of a manufactured part with known hole, contour and dent
defects, and the exact answer of a perfect registration; and cases scanned
the way real parts are (clutter, occlusions, uneven density, point clouds,
doubly curved nominals with an elastic free state). How a case is built
(sheet domain, meshing, bending, noise, scan conditions) and where it departs
from Table 1: docs/synthetic.md.
"""
from __future__ import annotations

from .assembly import make_case
from .case import Case, Defect
from .conditions import ALL_CASES, CLUTTER_KINDS, POINT_OUTPUTS, REAL_CASES, ScanConditions, conditions_from_options
from .designs import (
    CAD_CHORD_TOL_MM, CAD_MAX_ASPECT, CASES, CHORD_TOL_MM, NOISE_95_MM, NOISE_SIGMA_MM, PAPER_TABLE1, RAMP_MM,
)
from .oversampling import subdivided
from .writing import contour_zones, write_case

__all__ = [
    "make_case", "write_case", "subdivided", "contour_zones", "Case", "Defect", "CASES", "PAPER_TABLE1",
    "NOISE_95_MM", "NOISE_SIGMA_MM", "CHORD_TOL_MM", "CAD_CHORD_TOL_MM", "CAD_MAX_ASPECT", "RAMP_MM",
    "ALL_CASES", "REAL_CASES", "CLUTTER_KINDS", "POINT_OUTPUTS", "ScanConditions", "conditions_from_options",
]
