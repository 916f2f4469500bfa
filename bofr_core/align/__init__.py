"""Rigid alignment
===============

Brings the SCAN, delivered in the scanner's frame, rigidly onto the CAD before
the flexible registration: by best fit (:func:`align_rigid`, the default) or
on datums the way drawings specify them (:func:`align_datums`: two holes, a
3-2-1 plane-line-point or RPS points). :func:`parse_alignment` reads the
``--align`` text; :func:`align_scan` runs whichever it names. The methods, the
score and what was measured: docs/align.md.
"""
from __future__ import annotations

from ._hypotheses import EIGEN_CLOSE, coarse_hypotheses, principal_frame, surface_moments
from ._result import AlignmentResult
from ._sample import voxel_subsample
from ._score import KAPPA
from ._transforms import apply_transform, rotation_angle_deg
from .best_fit import N_CONTOUR, N_SUBSAMPLE, align_rigid
from .datums import align_datums, align_scan
from .spec import AlignmentSpec, DatumTarget, parse_alignment, read_datum_file

__all__ = [
    "AlignmentResult", "align_rigid", "align_datums", "align_scan", "parse_alignment", "read_datum_file",
    "AlignmentSpec", "DatumTarget", "apply_transform", "rotation_angle_deg", "principal_frame",
    "surface_moments", "coarse_hypotheses", "voxel_subsample", "KAPPA", "EIGEN_CLOSE", "N_SUBSAMPLE", "N_CONTOUR",
]
