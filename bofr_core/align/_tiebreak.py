"""Boundary tie-break
==================

When the best fit is ambiguous or nearly so (two distinct poses within
:data:`CHECK_MARGIN` of each other's score: a near-symmetric outline, with occluded patches
whose missing area swamps what the holes tell apart), :func:`break_tie` compares the two poses
by their boundaries instead: how far the scan's boundary vertices (holes,
outer contour) lie from the CAD's boundary and back. Holes that do not meet
are what tells a rotated pose; occlusion loops cost about the same in both.
Used by :func:`bofr_core.isolate.select_part`; :func:`align_rigid` itself is
unchanged (docs/isolate.md).
"""
from __future__ import annotations

import copy
import dataclasses
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from ..mesh import Mesh
from ..progress import CancelToken
from ..proximity import SurfaceQuery
from ._icp import icp
from ._result import AlignmentResult
from ._sample import weighted_median
from ._transforms import homogeneous, rotation_angle_deg

CHECK_MARGIN = 0.3  # the boundaries are compared when the distinct runner-up's score is within 30 % of the best's
CLEAR_RATIO = 0.8  # the runner-up wins when its boundary score is below this fraction of the chosen one's
_CAP_EDGES = 3.0  # boundary distances are capped at this many scan edge lengths
_SAMPLE_MM = 0.5  # CAD boundary polylines are sampled this finely


def _polyline_samples(mesh: Mesh, vertices: np.ndarray, step: float) -> np.ndarray:
    """Points along every boundary edge of ``mesh`` (with ``vertices``), about ``step`` apart, (k, 3)."""
    e = mesh.boundary_edges
    a, b = vertices[e[:, 0]], vertices[e[:, 1]]
    m = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / step).astype(np.int64))
    seg = np.repeat(np.arange(len(e)), m)
    t = (np.arange(m.sum()) - np.repeat(np.cumsum(m) - m, m)) / np.repeat(m, m)
    return a[seg] + t[:, None] * (b[seg] - a[seg])


def boundary_score(scan: Mesh, transform: np.ndarray, cad: Mesh, cad_query: SurfaceQuery, cap: float) -> float:
    """Two-way mean in-surface distance (mm, each capped at ``cap``) between the scan's and the CAD's
    boundaries: the scan's are first projected onto the CAD, so the free-state sag does not count."""
    x = scan.vertices @ transform[:3, :3].T + transform[:3, 3]
    sb = cad_query.closest(x[scan.boundary_vertices]).points
    s_line = cad_query.closest(_polyline_samples(scan, x, _SAMPLE_MM)).points
    cb = cad.vertices[cad.boundary_vertices]
    d1 = np.minimum(cKDTree(_polyline_samples(cad, cad.vertices, _SAMPLE_MM)).query(sb)[0], cap)
    d2 = np.minimum(cKDTree(s_line).query(cb)[0], cap)
    return 0.5 * (float(d1.mean()) + float(d2.mean()))


def refine(mesh: Mesh, T: np.ndarray, cad: Mesh, cad_query: SurfaceQuery, cancel: Optional[CancelToken] = None,
           max_iter: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Robust ICP of every vertex of ``mesh`` from pose ``T`` (4x4), area-weighted, with the tolerances of
    :func:`~.best_fit.align_rigid`'s final step: the refined 4x4 and each vertex's last distance (n,)."""
    q = cad_query
    if q.k < 16:  # as align_rigid: more first-pass candidates, same answers
        q = copy.copy(cad_query)
        q.k = int(min(16, len(q.faces)))
    diag = cad.size
    edge = float(np.median(mesh.edge_lengths()))
    R, t, _, _, d = icp(mesh.vertices, mesh.vertex_areas(), T[:3, :3], T[:3, 3], q, max_iter, 1e-5 * diag,
                        max(edge, 1e-3 * diag), cancel)
    return homogeneous(R, t), d


def break_tie(al: AlignmentResult, scan: Mesh, cad: Mesh, cad_query: SurfaceQuery,
              cancel: Optional[CancelToken] = None, max_iter: int = 50) -> AlignmentResult:
    """``al``, or the runner-up pose when the boundaries clearly prefer it (ambiguous best fits, and
    those whose distinct runner-up scored within :data:`CHECK_MARGIN`); ``ambiguous`` is cleared
    when the boundaries clearly prefer either pose.

    The distinct runner-up (the hypothesis not chosen) is refined again from
    its hypothesis exactly as :func:`~.best_fit.align_rigid` refines the
    winner (robust ICP on every vertex, area-weighted). Each compared pose's
    hypothesis record gets its ``boundary_score``; a switch marks the new
    winner ``chosen_by: "boundary tie-break"`` and clears ``ambiguous``
    (the scores stay as the best fit measured them, swapped).
    """
    # Also when the distinct runner-up is within CHECK_MARGIN: a near-symmetric outline with
    # occlusions can prefer the rotated pose by more than the ambiguity margin (held-out S2,
    # seed 1, 4 occlusions, uneven density: by 20 %, upside down).
    close = al.runner_up_score is not None and al.runner_up_score <= al.score * (1.0 + CHECK_MARGIN)
    if al.method != "best-fit" or not (al.ambiguous or close):
        return al
    recs = [dict(h) for h in al.hypotheses]
    chosen = next((i for i, h in enumerate(recs) if h.get("chosen")), None)
    # the distinct runner-up the best fit scored (refined when it was within a few margins)
    runner = next((i for i, h in enumerate(recs) if not h.get("chosen") and "transform" in h
                   and al.runner_up_score in (h.get("refined_score"), h.get("final_score"))), None)
    if chosen is None or runner is None:
        return al
    Tr, d = refine(scan, np.asarray(recs[runner]["transform"], dtype=np.float64), cad, cad_query, cancel, max_iter)
    cap = _CAP_EDGES * float(np.median(scan.edge_lengths()))
    s_chosen = boundary_score(scan, al.transform, cad, cad_query, cap)
    s_runner = boundary_score(scan, Tr, cad, cad_query, cap)
    recs[chosen]["boundary_score"] = s_chosen
    recs[runner]["boundary_score"] = s_runner
    if s_chosen < CLEAR_RATIO * s_runner:  # the boundaries confirm the best fit: not ambiguous after all
        recs[chosen]["chosen_by"] = "best fit, confirmed by the boundary tie-break"
        return dataclasses.replace(al, hypotheses=recs, ambiguous=False)
    if not s_runner < CLEAR_RATIO * s_chosen:
        return dataclasses.replace(al, hypotheses=recs)
    recs[chosen]["chosen"], recs[runner]["chosen"] = False, True
    recs[runner]["chosen_by"] = "boundary tie-break"
    area = scan.vertex_areas()
    rms = float(np.sqrt((area * d * d).sum() / area.sum()))
    return dataclasses.replace(
        al, transform=Tr, score=float(recs[runner].get("refined_score", recs[runner]["final_score"])), runner_up_score=float(al.score),
        ambiguous=False, runner_up_angle_deg=rotation_angle_deg(Tr[:3, :3], al.rotation), hypotheses=recs,
        rms_mm=rms, median_mm=weighted_median(d, area))
