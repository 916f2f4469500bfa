"""Rigid pre-alignment
===================

Brings a SCAN, delivered in the scanner's frame at any position and
orientation, rigidly onto the CAD before the flexible registration.

Method
------
1. **Coarse hypotheses.** The area-weighted principal frames of both surfaces
   (exact second moments of the triangles, so uneven scan density does not
   bias them) are matched with every sign combination that is a proper
   rotation (4 of the 8 sign flips), and with every axis permutation that
   mixes only principal values closer than 10 % (a square panel gets 8
   hypotheses, a near-isotropic part 24). Area centroids are matched.
2. **Refinement** of each hypothesis by robust point-to-plane ICP on a
   deterministic sample of the scan (voxel representatives of the interior,
   ~500, plus an even sample of the contour and hole vertices, ~250): scan
   points -> exact closest points ``q`` on the CAD surface
   (:class:`~bofr_core.proximity.SurfaceQuery`). Each point gives a
   point-to-plane row along the CAD face normal at ``q``; a point whose ``q``
   lies on a boundary edge (it overhangs the CAD's contour or a hole) also
   gives an in-surface row along the direction to the contour. So interior
   points slide freely in the tangent plane while overhanging points pull the
   part in plane -- on a flat panel they are the *only* in-plane constraint,
   and their row stays linear in the in-plane motion even when the point sits
   millimetres off the surface because of sag. Weights are Tukey's biweight
   (a soft trim: zero beyond ``c = 4.685 sigma``) with ``sigma`` from the
   area-weighted median distance; ``sigma`` never drops below the scan's
   median edge length, so the few contour rows that fix the in-plane pose are
   not discarded as outliers once the out-of-plane fit is tight. The
   linearised rotation is solved by damped least squares (a direction nothing
   constrains gets no step) and re-orthonormalised by SVD.
3. **Selection** by a symmetric (two-way) score; the winner is then refined on
   all scan vertices (area-weighted). The runner-up is the best hypothesis
   that converged to a *different* pose (RMS displacement of the sample over
   1 % of the CAD diagonal); when it is close (within three margins) it is
   refined the same way so that the two scores compare like with like.

The score
---------
A one-way distance cannot tell a flat panel from the same panel upside down,
and on a compliant part the free-state sag (tens of mm) dominates every
distance while being the same for each hypothesis. The score therefore splits
every residual into its part *in* the surface (``t``: contour and hole
mismatch, which the flexible step cannot undo without stretching) and its part
*along* the normal (``n``: sag, which bending undoes almost for free) and uses
the anisotropic distance ``e = sqrt(t**2 + (n / KAPPA)**2)`` with
``KAPPA = 30``, capped at 5 % of the CAD diagonal (scanner junk then costs the
same for every hypothesis). It is area-averaged scan -> CAD (scan sample) and
CAD -> scan (an equally built CAD sample against the scan surface), and the
two directions are averaged (mm). Features (holes, an asymmetric contour) thus
decide between poses whose sag-dominated distances are equal. A runner-up
whose score is within ``ambiguity_margin`` (relative) of the best's makes the
result *ambiguous*: the part is (nearly) symmetric; the result says how close
the runner-up was (score ratio) and how far it is rotated.

Cost: every closest-point query costs ~15-40 us per point (exact, numpy); a
4,000-vertex scan onto a 1,100-vertex CAD takes ~30,000 point queries, about
0.5 s of CPU. Large sag makes the queries slower (points far from the surface
need more candidate triangles).
"""
from __future__ import annotations

import copy
import itertools
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from .errors import InputError
from .files import jsonable
from .mesh import Mesh
from .progress import CancelToken, Progress, ProgressCallback, check, emit
from .proximity import ClosestPoints, SurfaceQuery

KAPPA = 30.0
"""Normal (sag-like) residuals count ``1 / KAPPA`` of in-surface ones in the score."""

EIGEN_CLOSE = 0.10
"""Principal values within this relative difference are treated as equal (axes may swap)."""

N_SUBSAMPLE = 500
"""Target number of interior sample points (scan and CAD) in the hypothesis stage."""

N_CONTOUR = 250
"""Target number of contour (boundary) sample points (scan and CAD) in the hypothesis stage."""

_SCORE_CAP = 0.05  # per-point score contribution capped at this fraction of the CAD diagonal
_TUKEY_C = 4.685  # 95 % efficiency constant of Tukey's biweight
_MAD_TO_SIGMA = 1.4826
_MAX_STEP_RAD = 0.25  # per-iteration rotation cap: keeps early Gauss-Newton steps sane
_QUERY_K = 16  # first-pass candidates of the closest-point queries (speed only)
_HYP_TOL = 1e-4  # ICP step tolerance of the hypothesis stage, fraction of the CAD diagonal
_FINAL_TOL = 1e-5  # ... and of the final refinement
_REFINE_RUNNER = 3.0  # refine the runner-up too when within this many margins of the best
_DISTINCT_FRAC = 0.01  # poses differing by less than this fraction of the diagonal (RMS) are "the same"


# ---------------------------------------------------------------------------- result
@dataclass
class AlignmentResult:
    """Outcome of :func:`align_rigid`.

    Attributes
    ----------
    transform : ndarray, shape (4, 4)
        Homogeneous rigid transform in mm mapping scan vertices onto the CAD:
        ``x_cad = R @ x + t``.
    score : float
        Two-way robust score of the chosen pose, mm (see the module docstring).
    runner_up_score : float or None
        Score of the best hypothesis at a *different* pose (refined like the
        winner when it is close); None when every hypothesis converged to the
        chosen pose.
    ambiguous : bool
        True when ``runner_up_score <= score * (1 + ambiguity_margin)``: the
        part is (nearly) symmetric and the choice is not trustworthy.
    runner_up_angle_deg : float or None
        Rotation angle between the chosen and the runner-up pose, degrees.
    hypotheses : list of dict
        Every hypothesis tried, in the order tried: ``index``; ``permutation``
        and ``signs`` (scan principal axis ``i`` -> ``signs[i]`` times CAD axis
        ``permutation[i]``); ``initial_scan_to_cad`` (one-way score term at
        the coarse pose) and ``final_scan_to_cad``; ``final_score`` (two-way,
        after ICP on the sample); ``tangential_mm`` and ``normal_median_mm``
        (the score's in-surface and normal parts); ``iterations``;
        ``transform`` (nested lists); ``chosen``; and for the refined ones
        ``refined_score`` and ``refine_iterations``.
    rms_mm, median_mm : float
        Area-weighted RMS and median distance of all aligned scan vertices to
        the CAD surface, mm (includes the free-state sag).
    """

    transform: np.ndarray
    score: float
    runner_up_score: Optional[float]
    ambiguous: bool
    runner_up_angle_deg: Optional[float]
    hypotheses: list[dict] = field(default_factory=list)
    rms_mm: float = float("nan")
    median_mm: float = float("nan")

    @classmethod
    def identity(cls) -> "AlignmentResult":
        """The result of skipping the pre-alignment (``--no-align``): the identity."""
        return cls(np.eye(4), float("nan"), None, False, None, [{"skipped": True}])

    @property
    def rotation(self) -> np.ndarray:
        """Rotation part ``R``, shape (3, 3)."""
        return self.transform[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        """Translation part ``t``, shape (3,), mm."""
        return self.transform[:3, 3]

    @property
    def score_ratio(self) -> Optional[float]:
        """``runner_up_score / score`` (>= 1 by construction up to rounding), or None."""
        if self.runner_up_score is None:
            return None
        return float(self.runner_up_score / self.score) if self.score > 0 else float("inf")

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map scan-frame points onto the CAD.

        Parameters
        ----------
        points : ndarray, shape (k, 3)

        Returns
        -------
        ndarray, shape (k, 3)
        """
        return apply_transform(self.transform, points)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (plain Python types, transform as nested lists)."""
        return {
            "transform": self.transform.tolist(),
            "score": float(self.score),
            "runner_up_score": None if self.runner_up_score is None else float(self.runner_up_score),
            "score_ratio": self.score_ratio,
            "ambiguous": bool(self.ambiguous),
            "runner_up_angle_deg": None if self.runner_up_angle_deg is None else float(self.runner_up_angle_deg),
            "rms_mm": float(self.rms_mm),
            "median_mm": float(self.median_mm),
            "hypotheses": [jsonable(h) for h in self.hypotheses],
        }


    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "AlignmentResult":
        """Inverse of :meth:`to_dict`."""

        def f(v: Any) -> float:
            return float("nan") if v is None else float(v)

        return cls(
            transform=np.asarray(d["transform"], dtype=np.float64), score=f(d.get("score")),
            runner_up_score=d.get("runner_up_score"), ambiguous=bool(d.get("ambiguous", False)),
            runner_up_angle_deg=d.get("runner_up_angle_deg"), hypotheses=list(d.get("hypotheses", [])),
            rms_mm=f(d.get("rms_mm")), median_mm=f(d.get("median_mm")),
        )


# ---------------------------------------------------------------------------- transforms
def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a homogeneous transform to points.

    Parameters
    ----------
    T : ndarray, shape (4, 4)
        ``x' = T[:3, :3] @ x + T[:3, 3]``.
    points : ndarray, shape (k, 3)

    Returns
    -------
    ndarray, shape (k, 3)
    """
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return p @ T[:3, :3].T + T[:3, 3]


def _homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _orthonormalise(M: np.ndarray) -> np.ndarray:
    """Nearest proper rotation to M (polar factor by SVD), shape (3, 3)."""
    U, _, Vt = np.linalg.svd(M)
    if np.linalg.det(U @ Vt) < 0:
        U[:, -1] *= -1.0
    return U @ Vt


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle of the relative rotation ``Ra^T Rb``, degrees in [0, 180]."""
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# ---------------------------------------------------------------------------- principal frames
def surface_moments(mesh: Mesh) -> tuple[float, np.ndarray, np.ndarray]:
    """Area, area centroid and area covariance of a triangle surface.

    Uses the exact second moment of a uniform density over each triangle,
    ``A / 12 * (sum_i v_i v_i^T + 9 g g^T)`` (``g`` its centroid), so the
    result depends on the surface, not on how densely it is sampled.

    Returns
    -------
    area : float
        mm^2.
    centroid : ndarray, shape (3,)
    covariance : ndarray, shape (3, 3)
        mm^2.
    """
    v = mesh.vertices
    f = mesh.faces
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    areas = mesh.face_areas()
    total = float(areas.sum())
    if not np.isfinite(total) or total <= 0:
        raise InputError(f"mesh {mesh.name or '(unnamed)'} has no surface area: cannot align it")
    g = (a + b + c) / 3.0
    centroid = (areas[:, None] * g).sum(axis=0) / total
    # Shift first: second moments about the centroid keep the sums well conditioned.
    a, b, c, g = a - centroid, b - centroid, c - centroid, g - centroid
    second = np.einsum("i,ij,ik->jk", areas, a, a) + np.einsum("i,ij,ik->jk", areas, b, b)
    second += np.einsum("i,ij,ik->jk", areas, c, c) + 9.0 * np.einsum("i,ij,ik->jk", areas, g, g)
    cov = second / (12.0 * total)
    return total, centroid, 0.5 * (cov + cov.T)


def principal_frame(mesh: Mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-weighted principal axes of a surface.

    Returns
    -------
    centroid : ndarray, shape (3,)
    values : ndarray, shape (3,)
        Principal variances, descending, mm^2.
    axes : ndarray, shape (3, 3)
        Unit principal axes as columns, in the order of ``values``.
    """
    _, centroid, cov = surface_moments(mesh)
    w, V = np.linalg.eigh(cov)
    order = np.argsort(w)[::-1]
    return centroid, np.maximum(w[order], 0.0), V[:, order]


def _close_clusters(*value_sets: np.ndarray, tol: float = EIGEN_CLOSE) -> list[int]:
    """Cluster label per principal axis: consecutive values within ``tol`` (in any set) merge."""
    labels = [0, 0, 0]
    for k in (1, 2):
        close = any(abs(vs[k - 1] - vs[k]) <= tol * max(vs[k - 1], vs[k], 1e-300) for vs in value_sets)
        labels[k] = labels[k - 1] if close else labels[k - 1] + 1
    return labels


def coarse_hypotheses(
    scan_frame: tuple[np.ndarray, np.ndarray, np.ndarray],
    cad_frame: tuple[np.ndarray, np.ndarray, np.ndarray],
    tol: float = EIGEN_CLOSE,
) -> list[dict]:
    """Initial rigid poses from matched principal frames.

    Parameters
    ----------
    scan_frame, cad_frame : tuple
        ``(centroid, values, axes)`` from :func:`principal_frame`.
    tol : float
        Relative closeness of principal values below which axes may be permuted.

    Returns
    -------
    list of dict
        ``R`` (3, 3), ``t`` (3,), ``permutation`` and ``signs``: scan axis ``i``
        goes to ``signs[i]`` times CAD axis ``permutation[i]``. Only proper
        rotations (det +1).
    """
    cs, vs, Es = scan_frame
    cc, vc, Ec = cad_frame
    labels = _close_clusters(vs, vc, tol=tol)
    out = []
    for perm in itertools.permutations(range(3)):
        if any(labels[i] != labels[perm[i]] for i in range(3)):
            continue
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = Ec[:, list(perm)] @ np.diag(signs) @ Es.T
            if np.linalg.det(R) < 0:
                continue
            R = _orthonormalise(R)
            out.append({"R": R, "t": cc - R @ cs, "permutation": list(perm), "signs": [int(s) for s in signs]})
    return out


# ---------------------------------------------------------------------------- sampling
def _boundary_vertices(mesh: Mesh) -> np.ndarray:
    be = mesh.boundary_edges
    return np.unique(be.ravel()) if len(be) else np.zeros(0, dtype=np.int64)


def voxel_subsample(points: np.ndarray, weights: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic, spatially even subsample with area bookkeeping.

    One representative per occupied voxel (the point nearest the voxel
    centre); its weight is the summed weight of the voxel, so sparse and dense
    regions keep their true share of the surface. The voxel size is adjusted
    (a few multiplicative steps) until about ``target`` voxels are occupied.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
    weights : ndarray, shape (n,)
    target : int

    Returns
    -------
    index : ndarray, shape (k,)
        Indices into ``points`` (sorted).
    weight : ndarray, shape (k,)
        Summed weights of each representative's voxel.
    """
    n = len(points)
    if n <= target:
        return np.arange(n), np.asarray(weights, dtype=np.float64).copy()
    lo = points.min(axis=0)
    ext = np.maximum(points.max(axis=0) - lo, 1e-12)
    # Start from a surface-like guess (area / target), then correct by the count.
    dims = np.sort(ext)[::-1]
    h = float(np.sqrt(dims[0] * dims[1] / target)) or float(dims[0] / target)
    best = None
    for _ in range(12):
        keys = np.floor((points - lo) / h).astype(np.int64)
        _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        k = len(counts)
        if best is None or abs(k - target) < abs(best[0] - target):
            best = (k, h, keys, inv.ravel())
        if abs(k - target) <= 0.05 * target:
            break
        h *= (k / target) ** 0.5  # occupied voxels of a surface scale like h^-2
    _, h, keys, inv = best
    centre = (keys + 0.5) * h + lo
    dist = np.linalg.norm(points - centre, axis=1)
    order = np.lexsort((np.arange(n), dist, inv))  # by voxel, then nearest, then index
    first = np.ones(n, dtype=bool)
    first[1:] = inv[order][1:] != inv[order][:-1]
    reps = order[first]
    w = np.bincount(inv, weights=weights, minlength=inv.max() + 1)[inv[reps]]
    srt = np.argsort(reps)
    return reps[srt], w[srt]


def _sheet_sample(mesh: Mesh, v_area: np.ndarray, n_interior: int, n_contour: int) -> tuple[np.ndarray, np.ndarray]:
    """Even interior sample plus an even sample of the contour (holes included).

    The contour points are kept apart from the interior ones because on a
    sheet part they carry all the in-plane information; each sample point
    carries the area of the vertices it stands for.

    Returns
    -------
    index : ndarray, shape (k,)
        Vertex indices.
    weight : ndarray, shape (k,)
        Represented area, mm^2.
    """
    bnd = _boundary_vertices(mesh)
    # Vertices no triangle uses (zero area) stand for no surface: leave them out.
    interior = np.setdiff1d(np.flatnonzero(v_area > 0), bnd)
    ii, wi = voxel_subsample(mesh.vertices[interior], v_area[interior], n_interior)
    if len(bnd):
        bi, wb = voxel_subsample(mesh.vertices[bnd], v_area[bnd], n_contour)
    else:
        bi, wb = np.zeros(0, dtype=np.int64), np.zeros(0)
    return np.concatenate([interior[ii], bnd[bi]]), np.concatenate([wi, wb])


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    if len(x) == 0:
        return 0.0
    o = np.argsort(x, kind="stable")
    cw = np.cumsum(w[o])
    if cw[-1] <= 0:
        return float(np.median(x))
    return float(x[o][np.searchsorted(cw, 0.5 * cw[-1])])


# ---------------------------------------------------------------------------- ICP
def _split_residual(points: np.ndarray, cq: ClosestPoints, face_normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-surface (tangential) and normal parts of ``points - closest``, shape (k,) each."""
    v = points - cq.points
    n = face_normals[cq.faces]
    vn = np.einsum("ij,ij->i", v, n)
    tang = np.linalg.norm(v - vn[:, None] * n, axis=1)
    return tang, np.abs(vn)


def _icp(
    P: np.ndarray,
    w: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    query: SurfaceQuery,
    max_iter: int,
    tol_mm: float,
    scale_floor: float,
    cancel: Optional[CancelToken],
    cap: float = np.inf,
) -> tuple[np.ndarray, np.ndarray, int, float, np.ndarray]:
    """Robust point-to-plane ICP of points P (scan frame) onto the query surface.

    Parameters
    ----------
    P : ndarray, shape (k, 3)
        Scan points in the scan frame.
    w : ndarray, shape (k,)
        Their areas (mm^2).
    R, t : ndarray, shapes (3, 3) and (3,)
        Initial pose.
    query : SurfaceQuery
        The CAD surface.
    max_iter : int
    tol_mm : float
        Stop when an update moves the points by less than this (rotation times
        RMS radius plus translation).
    scale_floor : float
        Lower bound of the robust scale, mm.
    cancel : CancelToken or None
    cap : float
        Cap of the score contribution, for the initial one-way score.

    Returns
    -------
    R, t : ndarray
        Refined pose.
    iterations : int
    initial_one_way : float
        Area-mean anisotropic score term (scan -> surface) at the initial pose.
    distance : ndarray, shape (k,)
        Point-to-surface distances at the last query (the pose before the last
        update, which moved the points by less than ``tol_mm`` if converged).
    """
    normals = query.face_normals
    it = 0
    initial = float("nan")
    d_last = np.zeros(len(P))
    for it in range(1, max_iter + 1):
        check(cancel)
        X = P @ R.T + t
        cq = query.closest(X)
        v = X - cq.points
        n = normals[cq.faces]
        rn = np.einsum("ij,ij->i", v, n)
        vt = v - rn[:, None] * n
        lt = np.linalg.norm(vt, axis=1)
        d_last = cq.distance
        if it == 1:
            e = np.minimum(np.sqrt(lt * lt + (rn / KAPPA) ** 2), cap)
            initial = float((w * e).sum() / w.sum())
        # Points beyond a boundary edge (closest point on the contour) also get
        # an in-surface row along the direction to the contour; it is linear
        # in the in-plane motion, unlike the distance itself, which is flat in
        # that direction when the point also sits off the surface (sag).
        eps = 1e-9 * (1.0 + float(np.abs(X).max()))
        side = lt > eps
        tdir = vt[side] / lt[side, None]
        sigma = max(_MAD_TO_SIGMA * _weighted_median(cq.distance, w), scale_floor)
        ct = _TUKEY_C * sigma
        rows_x = np.concatenate([X, X[side]])
        rows_m = np.concatenate([n, tdir])
        r = np.concatenate([rn, lt[side]])
        u = np.abs(r) / ct
        ww = np.concatenate([w, w[side]]) * np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)
        if not np.any(ww > 0):
            break
        c0 = (w[:, None] * X).sum(axis=0) / w.sum()
        Xc = rows_x - c0
        L = float(np.sqrt((ww * (Xc * Xc).sum(axis=1)).sum() / ww.sum())) or 1.0
        J = np.hstack([np.cross(Xc, rows_m) / L, rows_m])  # rotation columns scaled to mm
        A = (J * ww[:, None]).T @ J
        b = -(J * ww[:, None]).T @ r
        # Damping: a direction no point constrains (in-plane sliding of a flat
        # panel whose contour already fits) gets no step instead of noise.
        A += (1e-9 * np.trace(A) / 6.0 + 1e-300) * np.eye(6)
        x = np.linalg.solve(A, b)
        omega = x[:3] / L
        delta = x[3:]
        ang = float(np.linalg.norm(omega))
        if ang > _MAX_STEP_RAD:
            omega *= _MAX_STEP_RAD / ang
            ang = _MAX_STEP_RAD
        K = np.array([[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]])
        Ri = _orthonormalise(np.eye(3) + K)
        R = _orthonormalise(Ri @ R)
        t = Ri @ (t - c0) + c0 + delta
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise InputError("rigid alignment diverged (non-finite pose); check the meshes")
        if ang * L + float(np.linalg.norm(delta)) < tol_mm:
            break
    return R, t, it, initial, d_last


# ---------------------------------------------------------------------------- scoring
@dataclass
class _ScoreData:
    scan_pts: np.ndarray  # (k, 3) scan frame
    scan_w: np.ndarray
    cad_pts: np.ndarray  # (l, 3) CAD frame
    cad_w: np.ndarray
    cad_query: SurfaceQuery
    scan_query: SurfaceQuery
    cap: float


def _score(R: np.ndarray, t: np.ndarray, sd: _ScoreData) -> dict[str, float]:
    """Two-way anisotropic score of pose (R, t), mm, and its parts."""
    X = sd.scan_pts @ R.T + t
    cq = sd.cad_query.closest(X)
    ts, ns = _split_residual(X, cq, sd.cad_query.face_normals)
    Y = (sd.cad_pts - t) @ R  # CAD points in the scan frame
    cs = sd.scan_query.closest(Y)
    tc, nc = _split_residual(Y, cs, sd.scan_query.face_normals)
    es = np.minimum(np.sqrt(ts * ts + (ns / KAPPA) ** 2), sd.cap)
    ec = np.minimum(np.sqrt(tc * tc + (nc / KAPPA) ** 2), sd.cap)
    fwd = float((sd.scan_w * es).sum() / sd.scan_w.sum())
    bwd = float((sd.cad_w * ec).sum() / sd.cad_w.sum())
    return {
        "score": 0.5 * (fwd + bwd),
        "scan_to_cad": fwd,
        "cad_to_scan": bwd,
        "tangential_mm": 0.5 * float((sd.scan_w * ts).sum() / sd.scan_w.sum() + (sd.cad_w * tc).sum() / sd.cad_w.sum()),
        "normal_median_mm": 0.5 * (_weighted_median(ns, sd.scan_w) + _weighted_median(nc, sd.cad_w)),
    }


def _validate(mesh: Mesh, role: str) -> None:
    if mesh.n_vertices < 3 or mesh.n_faces < 1:
        raise InputError(f"{role} mesh {mesh.name or '(unnamed)'} has no triangles: cannot align it")
    if not np.all(np.isfinite(mesh.vertices)):
        raise InputError(f"{role} mesh {mesh.name or '(unnamed)'} has non-finite vertex coordinates")
    if mesh.faces.min() < 0 or mesh.faces.max() >= mesh.n_vertices:
        raise InputError(f"{role} mesh {mesh.name or '(unnamed)'} has faces indexing missing vertices")


# ---------------------------------------------------------------------------- main entry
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
    _validate(scan, "scan")
    _validate(cad, "CAD")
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
    sub_idx, sub_w = _sheet_sample(scan, v_area, N_SUBSAMPLE, N_CONTOUR)
    P_sub = scan.vertices[sub_idx]
    cad_idx, cad_w = _sheet_sample(cad, cad.vertex_areas(), N_SUBSAMPLE, N_CONTOUR)
    sd = _ScoreData(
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
        R, t, n_it, s0, _ = _icp(P_sub, sub_w, h["R"], h["t"], cad_query, max_iter, _HYP_TOL * diag, scale_floor,
                                 cancel, sd.cap)
        s1 = _score(R, t, sd)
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
            "transform": _homogeneous(R, t).tolist(),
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
    Rb, tb, it_b, _, d = _icp(P_all, v_area, *poses[best], cad_query, max_iter, _FINAL_TOL * diag, scale_floor, cancel)
    best_score = _score(Rb, tb, sd)["score"]
    records[best].update(refined_score=best_score, refine_iterations=it_b, chosen=True)
    emit(progress, Progress("align", len(hyps) + 1, n_stages, f"refined best: score {best_score:.4g} mm"))

    runner_score = runner_angle = None
    if runner is not None:
        Rr, tr = poses[runner]
        runner_score = records[runner]["final_score"]
        # A close runner-up decides "ambiguous": refine it the same way so that
        # the two scores are comparable. A clearly worse one is left as is.
        if runner_score <= best_score * (1.0 + _REFINE_RUNNER * ambiguity_margin):
            Rr, tr, it_r, _, d_r = _icp(P_all, v_area, Rr, tr, cad_query, max_iter, _FINAL_TOL * diag, scale_floor,
                                        cancel)
            runner_score = _score(Rr, tr, sd)["score"]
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
    med = _weighted_median(d, v_area)
    emit(progress, Progress("align", n_stages, n_stages, f"aligned: score {best_score:.4g} mm, rms {rms:.4g} mm"
                            + (" (AMBIGUOUS)" if ambiguous else ""), data={"ambiguous": bool(ambiguous)}))
    return AlignmentResult(
        transform=_homogeneous(Rb, tb),
        score=float(best_score),
        runner_up_score=None if runner_score is None else float(runner_score),
        ambiguous=bool(ambiguous),
        runner_up_angle_deg=runner_angle,
        hypotheses=records,
        rms_mm=rms,
        median_mm=med,
    )
