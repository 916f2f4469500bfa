"""The alignment score
===================

Two-way anisotropic distance that tells poses apart by their features
(contour, holes) rather than by the free-state sag: residuals split into an
in-surface part and a normal part counted ``1 / KAPPA``. See docs/align.md.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..proximity import ClosestPoints, SurfaceQuery
from ._sample import weighted_median

KAPPA = 30.0
"""Normal (sag-like) residuals count ``1 / KAPPA`` of in-surface ones in the score."""


def split_residual(points: np.ndarray, cq: ClosestPoints, face_normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-surface (tangential) and normal parts of ``points - closest``, shape (k,) each."""
    v = points - cq.points
    n = face_normals[cq.faces]
    vn = np.einsum("ij,ij->i", v, n)
    tang = np.linalg.norm(v - vn[:, None] * n, axis=1)
    return tang, np.abs(vn)


@dataclass
class ScoreData:
    """The two samples of the score and the queries on both surfaces."""

    scan_pts: np.ndarray  # (k, 3) scan frame
    scan_w: np.ndarray
    cad_pts: np.ndarray  # (l, 3) CAD frame
    cad_w: np.ndarray
    cad_query: SurfaceQuery
    scan_query: SurfaceQuery
    cap: float


def score_pose(R: np.ndarray, t: np.ndarray, sd: ScoreData) -> dict[str, float]:
    """Two-way anisotropic score of pose (R, t), mm, and its parts."""
    X = sd.scan_pts @ R.T + t
    cq = sd.cad_query.closest(X)
    ts, ns = split_residual(X, cq, sd.cad_query.face_normals)
    Y = (sd.cad_pts - t) @ R  # CAD points in the scan frame
    cs = sd.scan_query.closest(Y)
    tc, nc = split_residual(Y, cs, sd.scan_query.face_normals)
    es = np.minimum(np.sqrt(ts * ts + (ns / KAPPA) ** 2), sd.cap)
    ec = np.minimum(np.sqrt(tc * tc + (nc / KAPPA) ** 2), sd.cap)
    fwd = float((sd.scan_w * es).sum() / sd.scan_w.sum())
    bwd = float((sd.cad_w * ec).sum() / sd.cad_w.sum())
    return {
        "score": 0.5 * (fwd + bwd),
        "scan_to_cad": fwd,
        "cad_to_scan": bwd,
        "tangential_mm": 0.5 * float((sd.scan_w * ts).sum() / sd.scan_w.sum() + (sd.cad_w * tc).sum() / sd.cad_w.sum()),
        "normal_median_mm": 0.5 * (weighted_median(ns, sd.scan_w) + weighted_median(nc, sd.cad_w)),
    }
