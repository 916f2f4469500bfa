"""Best-fit alignment
==================

:func:`align_rigid` brings a scan, in the scanner's frame at any pose, rigidly
onto the CAD: principal-frame hypotheses, each refined by robust ICP on a
sample, the best two-way score wins (near-symmetric parts are reported as
ambiguous). The method and what it costs are in docs/align.md.
"""
from __future__ import annotations

import copy
from typing import Optional

import numpy as np

from ..errors import InputError
from ..mesh import Mesh
from ..progress import CancelToken, Progress, ProgressCallback, check, emit
from ..proximity import SurfaceQuery
from ._hypotheses import coarse_hypotheses, principal_frame
from ._icp import icp
from ._result import AlignmentResult
from ._sample import sheet_sample, weighted_median
from ._score import ScoreData, score_pose
from ._transforms import homogeneous, rotation_angle_deg

N_SUBSAMPLE = 500
"""Target number of interior sample points (scan and CAD) in the hypothesis stage."""

N_CONTOUR = 250
"""Target number of contour (boundary) sample points (scan and CAD) in the hypothesis stage."""

_SCORE_CAP = 0.05  # per-point score contribution capped at this fraction of the CAD diagonal
_QUERY_K = 16  # first-pass candidates of the closest-point queries (speed only)
_HYP_TOL = 1e-4  # ICP step tolerance of the hypothesis stage, fraction of the CAD diagonal
_FINAL_TOL = 1e-5  # ... and of the final refinement
_REFINE_RUNNER = 3.0  # refine the runner-up too when within this many margins of the best
_DISTINCT_FRAC = 0.01  # poses differing by less than this fraction of the diagonal (RMS) are "the same"


def validate_mesh(mesh: Mesh, role: str) -> None:
    """Raise InputError unless ``mesh`` has finite vertices and valid triangles (``role`` names it)."""
    if mesh.n_vertices < 3 or mesh.n_faces < 1:
        raise InputError(f"{role} mesh {mesh.name or '(unnamed)'} has no triangles: cannot align it")
    if not np.all(np.isfinite(mesh.vertices)):
        raise InputError(f"{role} mesh {mesh.name or '(unnamed)'} has non-finite vertex coordinates")
    if mesh.faces.min() < 0 or mesh.faces.max() >= mesh.n_vertices:
        raise InputError(f"{role} mesh {mesh.name or '(unnamed)'} has faces indexing missing vertices")


def align_rigid(
    scan: Mesh,
    cad: Mesh,
    *,
    cad_query: Optional[SurfaceQuery] = None,
    max_iter: int = 50,
    ambiguity_margin: float = 0.05,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
) -> AlignmentResult:
    """Rigidly align a scan onto the CAD from any initial pose.

    Parameters
    ----------
    scan : Mesh
        The scan in the scanner's frame (n vertices), possibly bent (free state).
    cad : Mesh
        The nominal CAD surface.
    cad_query : SurfaceQuery, optional
        A prebuilt query on ``cad`` (saves its construction when the caller
        already has one).
    max_iter : int
        ICP iterations per hypothesis, and again for the final refinement.
    ambiguity_margin : float
        Relative score margin under which a different pose counts as an equally
        good answer (the result is then flagged ambiguous).
    progress : callable, optional
        Receives :class:`~bofr_core.progress.Progress` events with stage ``"align"``.
    cancel : CancelToken, optional
        Checked between ICP iterations; raises :class:`~bofr_core.errors.Cancelled`.

    Returns
    -------
    AlignmentResult
        ``transform`` maps scan vertices onto the CAD.

    Raises
    ------
    InputError
        Empty, degenerate or non-finite meshes.
    Cancelled
        When ``cancel`` is set.
    """
    validate_mesh(scan, "scan")
    validate_mesh(cad, "CAD")
    check(cancel)
    if max_iter < 1:
        raise InputError(f"max_iter must be >= 1, got {max_iter}")
    if cad_query is None:
        cad_query = SurfaceQuery(cad, k=_QUERY_K)
    elif cad_query.k < _QUERY_K:
        # A shallow copy with more first-pass candidates: same answers (the
        # query is exact either way), fewer escalation rounds for points that
        # sit millimetres off the surface, which a sagging scan does.
        cad_query = copy.copy(cad_query)
        cad_query.k = int(min(_QUERY_K, len(cad_query.faces)))
    scan_frame = principal_frame(scan)
    cad_frame = principal_frame(cad)
    hyps = coarse_hypotheses(scan_frame, cad_frame)
    n_stages = len(hyps) + 2
    emit(progress, Progress("align", 0, n_stages, f"{len(hyps)} coarse hypotheses"))

    diag = cad.size
    scale_floor = max(float(np.median(scan.edge_lengths())), 1e-3 * diag)
    v_area = scan.vertex_areas()
    sub_idx, sub_w = sheet_sample(scan, v_area, N_SUBSAMPLE, N_CONTOUR)
    P_sub = scan.vertices[sub_idx]
    cad_idx, cad_w = sheet_sample(cad, cad.vertex_areas(), N_SUBSAMPLE, N_CONTOUR)
    sd = ScoreData(
        scan_pts=P_sub,
        scan_w=sub_w,
        cad_pts=cad.vertices[cad_idx],
        cad_w=cad_w,
        cad_query=cad_query,
        scan_query=SurfaceQuery(scan, k=_QUERY_K),
        cap=_SCORE_CAP * diag,
    )

    records = []
    poses = []
    for k, h in enumerate(hyps):
        check(cancel)
        R, t, n_it, s0, _ = icp(P_sub, sub_w, h["R"], h["t"], cad_query, max_iter, _HYP_TOL * diag, scale_floor,
                                 cancel, sd.cap)
        s1 = score_pose(R, t, sd)
        poses.append((R, t))
        records.append({
            "index": k,
            "permutation": h["permutation"],
            "signs": h["signs"],
            "initial_scan_to_cad": s0,
            "final_scan_to_cad": s1["scan_to_cad"],
            "final_score": s1["score"],
            "tangential_mm": s1["tangential_mm"],
            "normal_median_mm": s1["normal_median_mm"],
            "iterations": n_it,
            "chosen": False,
            "transform": homogeneous(R, t).tolist(),
        })
        emit(progress, Progress("align", k + 1, n_stages, f"hypothesis {k + 1}/{len(hyps)}: score {s1['score']:.4g} mm",
                                data={"hypothesis": records[-1]}))

    # Best first; ties broken by hypothesis index for determinism.
    order = sorted(range(len(hyps)), key=lambda i: (records[i]["final_score"], i))
    best = order[0]

    def moved(Ra: np.ndarray, ta: np.ndarray, Rc: np.ndarray, tc: np.ndarray) -> float:
        """RMS displacement of the scan sample between two poses, mm."""
        dx = P_sub @ (Ra - Rc).T + (ta - tc)
        return float(np.sqrt((sub_w * (dx * dx).sum(axis=1)).sum() / sub_w.sum()))

    runner = next((i for i in order[1:] if moved(*poses[best], *poses[i]) > _DISTINCT_FRAC * diag), None)

    # Final refinement on every scan vertex, area-weighted (density-unbiased).
    P_all = scan.vertices
    Rb, tb, it_b, _, d = icp(P_all, v_area, *poses[best], cad_query, max_iter, _FINAL_TOL * diag, scale_floor, cancel)
    best_score = score_pose(Rb, tb, sd)["score"]
    records[best].update(refined_score=best_score, refine_iterations=it_b, chosen=True)
    emit(progress, Progress("align", len(hyps) + 1, n_stages, f"refined best: score {best_score:.4g} mm"))

    runner_score = runner_angle = None
    if runner is not None:
        Rr, tr = poses[runner]
        runner_score = records[runner]["final_score"]
        # A close runner-up decides "ambiguous": refine it the same way so that
        # the two scores are comparable. A clearly worse one is left as is.
        if runner_score <= best_score * (1.0 + _REFINE_RUNNER * ambiguity_margin):
            Rr, tr, it_r, _, d_r = icp(P_all, v_area, Rr, tr, cad_query, max_iter, _FINAL_TOL * diag, scale_floor,
                                        cancel)
            runner_score = score_pose(Rr, tr, sd)["score"]
            records[runner].update(refined_score=runner_score, refine_iterations=it_r)
            if runner_score < best_score:
                # Refinement reordered the two: keep the better one.
                Rb, tb, Rr, tr = Rr, tr, Rb, tb
                d = d_r
                best_score, runner_score = runner_score, best_score
                records[best]["chosen"], records[runner]["chosen"] = False, True
        runner_angle = rotation_angle_deg(Rb, Rr)
    ambiguous = runner_score is not None and runner_score <= best_score * (1.0 + ambiguity_margin)

    rms = float(np.sqrt((v_area * d * d).sum() / v_area.sum()))
    med = weighted_median(d, v_area)
    emit(progress, Progress("align", n_stages, n_stages, f"aligned: score {best_score:.4g} mm, rms {rms:.4g} mm"
                            + (" (AMBIGUOUS)" if ambiguous else ""), data={"ambiguous": bool(ambiguous)}))
    return AlignmentResult(
        transform=homogeneous(Rb, tb),
        score=float(best_score),
        runner_up_score=None if runner_score is None else float(runner_score),
        ambiguous=bool(ambiguous),
        runner_up_angle_deg=runner_angle,
        hypotheses=records,
        rms_mm=rms,
        median_mm=med,
    )
