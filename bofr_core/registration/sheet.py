r"""Thin-sheet registrar
====================

A flexible registration whose regulariser is the mechanics of a thin sheet:
bending is (nearly) free, in-plane stretch is expensive. It deforms the
(rigidly pre-aligned) free-state SCAN onto the CAD by minimising

.. math::

    E(x) = \mu \sum_t A_t \lVert S_t(x) - I \rVert_F^2
         + L_b^4 \sum_e w_e (\theta_e(x) - \theta^*_e)^2
         + \sum_i a_i\, w_i \big(n_i \cdot (x_i - c_i)\big)^2
         + \beta \sum_{i \in \partial} \ell_i\, \rho_{s_b}\big(m_i \cdot (x_i - b_i)\big)

* **Membrane** (``stiffness`` = :math:`\mu`, mm^2). Each scan triangle ``t``
  of rest area ``A_t`` (the free-state scan is the rest shape) has a 3x2
  deformation gradient ``F_t`` from its flat rest frame to 3-D; its polar
  decomposition ``F_t = R_t S_t`` splits it into a rotation (free) and an
  in-plane stretch ``S_t`` (2x2, symmetric). :math:`\lVert S - I\rVert^2` is
  the squared membrane strain (the per-triangle as-rigid-as-possible energy,
  i.e. a co-rotational membrane with Poisson ratio 0). The rotation of each
  triangle is free, so *any* isometric (developable) bending -- which is what
  gravity does to a thin sheet -- costs no membrane energy, at any stiffness.
  The energy is an integral over the sheet: it does not depend on the mesh
  resolution. A strain ``e`` costs per unit area as much as a distance
  ``sqrt(mu) * e`` off the CAD.
* **Bending** (fixed, not searched). Discrete-shell energy of every interior
  edge ``e``: change of its dihedral angle, weighted by
  ``w_e = 3 |e|^2 / (A_1 + A_2)`` (an integral of the squared change of
  curvature), times ``L_b^4`` with the bending length ``L_b`` = one scan edge
  length by default. The change is counted from a *target*
  :math:`\theta^*_e`: the rest dihedrals carried by the smooth part of the
  current displacement, ``theta(rest + K (x - rest))`` with ``K`` a local
  quadratic regression over ``smooth_radius`` (8 scan edges by default;
  :func:`_local_quadratic_smoother`), refreshed after every accepted step
  like the robust weights. So a deformation that is locally quadratic over
  that radius -- the sag, up to the free edges and the supports -- costs no
  bending at all, while what does not fit it (a dent being ironed, mesh-scale
  wiggles, the scanner noise) costs as a bent shell: the registration keeps
  the dents and the noise and does not iron the scan flat. Measured why
  (benchmarks/accuracy.py, case A2): counted from the rest shape itself, the
  bending of undoing the sag pushed back where the sag's curvature changes
  abruptly -- along the support lines (+15 um) and where they meet a free
  edge that is not square to the bend (-98 um): fit p95 30 um against 25 um
  of noise, and any tighter robust scale let those edges curl further.
* **Surface** (weight 1, the reference). Point-to-plane distance of every
  vertex ``x_i`` to its exact closest point ``c_i`` on the CAD triangles,
  along the normal ``n_i`` of that CAD triangle, times the vertex's rest
  area ``a_i``. Point-to-plane lets the sheet slide along the CAD: in the
  plane only the membrane and the boundary term position it, so nothing pulls
  the scan's vertices toward the CAD's vertices.
* **Boundary** (``boundary`` = :math:`\beta`, mm). Every scan boundary vertex
  (outer contour *and* holes), weighted by its share ``l_i`` of the boundary
  length, is pulled to the closest point ``b_i`` of the CAD's boundary
  polylines, along ``m_i``: tangent to the CAD surface and normal to the CAD
  contour. The boundary may slide along itself and out-of-plane errors are
  left to the surface term. It is a weak, in-plane positioning term: a
  boundary residual costs as much as the same distance off the surface on a
  strip of width ``beta`` along the contour.
* **Robust weights.** A real defect (dent, shifted hole, contour offset) is a
  residual large compared to the fit and is down-weighted instead of pulled
  in. Surface: iteratively reweighted least squares with the Cauchy weight
  :math:`w_i = 1 / (1 + \bar r_i^2 / s^2)` of the *ring-averaged* residual
  :math:`\bar r_i` (area-weighted mean over the vertex and its neighbours),
  frozen during each step. Averaging shrinks the noise (~2.6x) but not a
  dent, whose flanks -- residuals of a few noise levels, indistinguishable
  from noise one vertex at a time -- are then down-weighted too; weighting
  each vertex by its own residual pulled A2's 300 um pit 65 um toward the
  CAD (SAE 62 um). Boundary: Cauchy :math:`\rho_s(r) = s^2 \log(1 + r^2/s^2)`.
  The scales follow the residuals (``2 x`` the 90th percentile of
  :math:`|\bar r|` for the surface, ``2 x`` the median for the boundary) and
  are floored (``surface_floor`` / ``boundary_floor``, tied to the scanner
  noise): far from the answer every residual counts (continuation from a
  wide basin), near it only the noise does. Scales never increase within one
  registration.

Solver
------
Levenberg-Marquardt (damped Gauss-Newton with a trust-region rule on the
damping) on the whole energy, one sparse LU factorisation per iteration
(``scipy.sparse.linalg.splu``, no pivoting on the SPD matrix, a fill-reducing
vertex order computed once in :meth:`SheetRegistrar.prepare`; the matrix
pattern is fixed, so assembling it is one ``bincount``). The membrane
residual is linearised in the co-rotated frame, :math:`\delta S \approx
\mathrm{sym}(R^T \delta F)`, so the linear model knows that rotations
(bending) are free -- unlike a local-global ARAP iteration, whose
fixed-rotation Laplacian resists bending at first order and crawls when the
membrane is stiff. What the linear model does not know is that mesh-scale
out-of-plane wiggles are *not* free (their membrane cost is quartic); the
damping therefore has the shape of the bending matrix (plus a little
identity), which damps those wiggles and leaves rigid motions, in-plane
sliding and smooth bending alone. Closest points, robust weights and the
bending target are refreshed after every accepted step (IRLS); a step is
accepted only if it lowers the energy (at those weights and that target) with
fresh closest points. Closest CAD points are tracked from
the previous iteration's triangles and re-queried exactly only where a point
may have left its triangle (:class:`_FaceTracker`, bit-identical answers).

The displacement field
----------------------
``RegistrationOutput.field(points)`` carries the registration to arbitrary
points near the scan (e.g. the full-resolution scan when the search ran on a
simplified one): each point ``q`` is projected on the rest scan (exact
closest point ``c`` in triangle ``t``, barycentric ``lambda``) and moved with
that triangle: ``q -> sum(lambda_k x_k) + Q_t (q - c)``, ``Q_t`` the
triangle's rest-to-registered rotation. Points on the scan get exactly the
barycentric interpolation of the vertex displacements; points slightly off it
(noise) keep their offset along the rotated normal.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from scipy.spatial import cKDTree

from ..criteria import DEFAULT_NOISE_MM
from ..errors import ConvergenceError, InputError
from ..mesh import Mesh
from ..progress import CancelToken, Progress, ProgressCallback, check, emit
from ..proximity import SurfaceQuery, closest_point_on_triangles
from .base import Parameter, RegistrationOutput
from ..simplify import barycentric

# Bounds, measured on the virtual cases (single registrations scored as in
# benchmarks/accuracy.py). Below a few 1e3 the boundary term pulls contour
# zones and holes in (boundary = 10, the top of its range: worst one 58-90 um
# at 1e3 on A1, A2 and C; 22-42 um at 3e3 on every case). Above 1e5 (boundary
# = 5) the membrane reshapes dents:
# bending a non-developable dent with the sheet strains it by about height x
# curvature change (~1e-4 on A2), which a stiffer membrane refuses by changing
# the dent's depth instead, now that the surface term no longer pulls the dent
# (peak of A2's 300 um pit off by 6 um at 1e5, 20 um at 2e5, 90 um at 5e5; of
# B's 450 um bump by 17 um at 1e5, 39 um at 3e5).
STIFFNESS = Parameter(
    name="stiffness",
    lower=3.0e3,
    upper=1.0e5,
    initial=1.0e4,
    log=True,
    doc="In-plane membrane stiffness relative to the surface pull, mm^2: "
    "a strain e costs as much as a distance sqrt(stiffness)*e off the CAD",
)
BOUNDARY = Parameter(
    name="boundary",
    lower=1.0e-2,
    upper=1.0e1,
    initial=1.0,
    log=True,
    doc="In-plane pull of the scan's contour and holes onto the CAD's, mm: "
    "width of the surface strip that pulls as hard as the contour",
)

_SQRT2 = math.sqrt(2.0)


# ============================================================================ helpers
def _polar_2(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Polar decomposition ``F = R S`` of stacked 3x2 matrices.

    Parameters
    ----------
    F : ndarray, shape (m, 3, 2)

    Returns
    -------
    R : ndarray, shape (m, 3, 2)
        Orthonormal columns (the rotation of each triangle's rest frame).
    S : ndarray, shape (m, 2, 2)
        Symmetric positive stretch.

    Notes
    -----
    Closed form: ``S = sqrt(F^T F) = (C + sqrt(det C) I) / sqrt(tr C + 2 sqrt(det C))``
    for a 2x2 SPD ``C``, then ``R = F S^-1``. Collapsed triangles (``det C``
    ~ 0) fall back to the SVD.
    """
    C = np.einsum("mki,mkj->mij", F, F)
    c11, c12, c22 = C[:, 0, 0], C[:, 0, 1], C[:, 1, 1]
    det = c11 * c22 - c12 * c12
    tr = c11 + c22
    sd = np.sqrt(np.maximum(det, 0.0))
    k = np.sqrt(np.maximum(tr + 2.0 * sd, 1e-300))
    S = C.copy()
    S[:, 0, 0] += sd
    S[:, 1, 1] += sd
    S /= k[:, None, None]
    detS = sd  # det(S) = sqrt(det C)
    ok = detS > 1e-12 * np.maximum(tr, 1e-300)
    inv = np.empty_like(S)
    d = np.where(ok, detS, 1.0)
    inv[:, 0, 0] = S[:, 1, 1] / d
    inv[:, 1, 1] = S[:, 0, 0] / d
    inv[:, 0, 1] = -S[:, 0, 1] / d
    inv[:, 1, 0] = -S[:, 1, 0] / d
    R = np.einsum("mij,mjk->mik", F, inv)
    if not np.all(ok):
        bad = ~ok
        U, sig, Vt = np.linalg.svd(F[bad], full_matrices=False)
        R[bad] = U @ Vt
        S[bad] = np.einsum("mji,mj,mjk->mik", Vt, sig, Vt)
    return R, S


def _closest_on_segments(
    p: np.ndarray, s0: np.ndarray, s1: np.ndarray, tree: cKDTree, half_max: float, k: int = 8
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact closest points on a set of line segments.

    Parameters
    ----------
    p : ndarray, shape (q, 3)
        Query points.
    s0, s1 : ndarray, shape (s, 3)
        Segment end points.
    tree : cKDTree
        KD-tree of the segment mid-points.
    half_max : float
        Largest half segment length (a segment whose mid-point is farther than
        ``d`` is farther than ``d - half_max``: the proof of exactness).
    k : int
        Initial number of candidate segments per point.

    Returns
    -------
    distance : ndarray, shape (q,)
    points : ndarray, shape (q, 3)
    segment : ndarray, shape (q,)
    """
    q = len(p)
    n_seg = len(s0)
    best_d = np.empty(q)
    best_p = np.empty((q, 3))
    best_s = np.empty(q, dtype=np.int64)
    todo = np.arange(q)
    k = min(k, n_seg)
    while len(todo):
        dk, ik = tree.query(p[todo], k=k)
        dk = dk.reshape(len(todo), k)
        ik = ik.reshape(len(todo), k)
        a = s0[ik]
        ab = s1[ik] - a
        pp = p[todo][:, None, :]
        t = np.einsum("qkj,qkj->qk", pp - a, ab) / np.maximum(np.einsum("qkj,qkj->qk", ab, ab), 1e-300)
        t = np.clip(t, 0.0, 1.0)
        cp = a + ab * t[..., None]
        d = np.linalg.norm(cp - pp, axis=2)
        j = np.argmin(d, axis=1)
        rows = np.arange(len(todo))
        dj = d[rows, j]
        proven = (dj <= dk[:, -1] - half_max) | (k >= n_seg)
        sel = todo[proven]
        best_d[sel] = dj[proven]
        best_p[sel] = cp[rows, j][proven]
        best_s[sel] = ik[rows, j][proven]
        todo = todo[~proven]
        if k >= n_seg:
            break
        k = min(4 * k, n_seg)
    return best_d, best_p, best_s


def _dihedral(x: np.ndarray, flaps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed dihedral angles of edge flaps and their gradients.

    Parameters
    ----------
    x : ndarray, shape (n, 3)
        Vertex positions.
    flaps : ndarray, shape (e, 4)
        ``(i, j, k, l)``: edge ``i-j`` with ``k`` opposite in one triangle and
        ``l`` in the other.

    Returns
    -------
    theta : ndarray, shape (e,)
        Bending angle (0 when flat), radians.
    grad : ndarray, shape (e, 12)
        ``d theta / d (x_i, x_j, x_k, x_l)`` (Bridson et al. 2003: the opposite
        vertices move along their triangle's normal over its height, the edge
        vertices take the reaction split by the altitudes' feet).
    """
    xi, xj, xk, xl = (x[flaps[:, c]] for c in range(4))
    e = xj - xi
    le2 = np.maximum(np.einsum("ij,ij->i", e, e), 1e-300)
    le = np.sqrt(le2)
    nA = np.cross(e, xk - xi)
    nB = np.cross(xi - xj, xl - xj)
    lA = np.maximum(np.linalg.norm(nA, axis=1), 1e-300)
    lB = np.maximum(np.linalg.norm(nB, axis=1), 1e-300)
    uA = nA / lA[:, None]
    uB = nB / lB[:, None]
    sin = np.einsum("ij,ij->i", np.cross(uA, uB), e) / le
    cos = np.einsum("ij,ij->i", uA, uB)
    theta = np.arctan2(sin, cos)
    gk = -(le / lA)[:, None] * uA
    gl = -(le / lB)[:, None] * uB
    sk = (np.einsum("ij,ij->i", xk - xi, e) / le2)[:, None]
    sl = (np.einsum("ij,ij->i", xl - xi, e) / le2)[:, None]
    gi = -(1.0 - sk) * gk - (1.0 - sl) * gl
    gj = -sk * gk - sl * gl
    return theta, np.concatenate([gi, gj, gk, gl], axis=1)


def _local_quadratic_smoother(points: np.ndarray, normals: np.ndarray, radius: float,
                              chunk: int = 2048) -> sp.csr_matrix:
    """Linear smoother reproducing every locally quadratic field (local quadratic regression).

    Row ``i`` gives the value at point ``i`` of the weighted least-squares
    quadratic ``c0 + c1 a + c2 b + c3 a^2 + c4 ab + c5 b^2`` fitted to the
    values at the points within ``radius``, ``(a, b)`` their offsets in the
    tangent plane of ``normals[i]``, tricube weights ``(1 - (r/radius)^3)^3``.
    Quadratic (hence constant, linear and rigidly moved) fields are reproduced
    exactly, up to a free edge too (a plain weighted mean would not).

    Parameters
    ----------
    points : ndarray, shape (n, 3)
    normals : ndarray, shape (n, 3)
        Unit normals (the tangent planes of the fits).
    radius : float
        Window radius, mm.
    chunk : int
        Points processed at a time (bounds the memory).

    Returns
    -------
    scipy.sparse.csr_matrix, shape (n, n)
    """
    n = len(points)
    tree = cKDTree(points)
    rows, cols, vals = [], [], []
    # Tangent frames: the global axis least aligned with the normal, projected.
    ax = np.eye(3)[np.argmin(np.abs(normals), axis=1)]
    t1 = ax - np.einsum("ij,ij->i", ax, normals)[:, None] * normals
    t1 /= np.linalg.norm(t1, axis=1)[:, None]
    t2 = np.cross(normals, t1)
    for start in range(0, n, chunk):
        idx = np.arange(start, min(n, start + chunk))
        nb = tree.query_ball_point(points[idx], radius)
        cnt = np.array([len(a) for a in nb], dtype=np.int64)
        i = np.repeat(idx, cnt)
        j = np.concatenate([np.asarray(a, dtype=np.int64) for a in nb])
        d = points[j] - points[i]
        a = np.einsum("ij,ij->i", d, t1[i]) / radius
        b = np.einsum("ij,ij->i", d, t2[i]) / radius
        wt = (1.0 - np.minimum(a * a + b * b, 1.0) ** 1.5) ** 3
        X = np.stack([np.ones_like(a), a, b, a * a, a * b, b * b], axis=1)  # (pairs, 6)
        loc = i - start
        A = np.empty((len(idx), 6, 6))
        for r in range(6):
            for c in range(r, 6):
                A[:, r, c] = A[:, c, r] = np.bincount(loc, wt * X[:, r] * X[:, c], len(idx))
        A += 1e-9 * np.eye(6)  # a few points or a straight row: still solvable
        g = np.linalg.solve(A, np.broadcast_to(np.eye(6)[0], (len(idx), 6))[..., None])[..., 0]
        rows.append(i)
        cols.append(j)
        vals.append(wt * np.einsum("pk,pk->p", X, g[loc]))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def _gm_energy(r: np.ndarray, s: float) -> np.ndarray:
    """Geman-McClure ``s^2 r^2 / (s^2 + r^2)``: ~ ``r^2`` for small residuals, bounded by ``s^2``."""
    r2 = r * r
    return s * s * r2 / (s * s + r2)


def _gm_weight(r: np.ndarray, s: float) -> np.ndarray:
    """IRLS weight of :func:`_gm_energy`: ``1 / (1 + (r/s)^2)^2`` (redescending)."""
    return 1.0 / (1.0 + (r / s) ** 2) ** 2


def _cauchy_energy(r: np.ndarray, s: float) -> np.ndarray:
    """``s^2 log(1 + (r/s)^2)``: ~ ``r^2`` for small residuals, grows like ``log`` beyond ``s``."""
    return s * s * np.log1p((r / s) ** 2)


def _cauchy_weight(r: np.ndarray, s: float) -> np.ndarray:
    """IRLS weight of :func:`_cauchy_energy`: ``1 / (1 + (r/s)^2)``."""
    return 1.0 / (1.0 + (r / s) ** 2)


# ============================================================================ state
@dataclass
class _Data:
    """Data-term residuals at one configuration."""

    d: np.ndarray  # (n,) signed point-to-plane distance to the CAD, mm
    normal: np.ndarray  # (n, 3) CAD face normal at the closest point
    cp: np.ndarray  # (n, 3) closest CAD point
    face: np.ndarray  # (n,) CAD face index
    db: np.ndarray  # (nb,) signed in-plane distance of boundary vertices to the CAD contour
    m: np.ndarray  # (nb, 3) in-plane outward normal of the CAD contour there
    bp: np.ndarray  # (nb, 3) closest CAD contour point


@dataclass
class _Terms:
    """Energy terms at one configuration for given scales."""

    membrane: float
    bending: float
    surface: float
    boundary: float

    @property
    def total(self) -> float:
        return self.membrane + self.bending + self.surface + self.boundary


@dataclass
class _State:
    """One configuration with everything the solver needs at it."""

    x: np.ndarray  # (n, 3) vertices
    R: np.ndarray  # (m, 3, 2) triangle rotations
    S: np.ndarray  # (m, 2, 2) triangle stretches
    en: np.ndarray  # (m,) A ||S - I||^2
    theta: np.ndarray  # (e,) dihedral angle of every interior edge
    dtheta: np.ndarray  # (e, 12) its gradient w.r.t. the 4 flap vertices
    data: _Data
    terms: _Terms


class _FaceTracker:
    """Closest points on the CAD, re-using each point's previous triangle when it is safe.

    During a registration the points move little between iterations; most of
    them stay above the same CAD triangle. A point whose projection falls
    inside its previous triangle with an in-plane margin (distance to the
    triangle's edges) at least its distance to the plane has that projection
    as its closest point unless the CAD surface folds back to within that
    distance of itself, which a sheet part does not (and distances above
    ``max_local`` are always re-queried). Every other point gets the exact
    :class:`~bofr_core.proximity.SurfaceQuery` answer.
    """

    def __init__(self, cad: Mesh, query: SurfaceQuery, normals: np.ndarray) -> None:
        v, f = cad.vertices, cad.faces
        self.query = query
        self.normals = normals
        self.a = v[f[:, 0]]
        self.e0 = v[f[:, 1]] - self.a
        self.e1 = v[f[:, 2]] - self.a
        g00 = np.einsum("ij,ij->i", self.e0, self.e0)
        g01 = np.einsum("ij,ij->i", self.e0, self.e1)
        g11 = np.einsum("ij,ij->i", self.e1, self.e1)
        det = g00 * g11 - g01 * g01
        self.ok = det > 1e-18 * np.maximum(g00 * g11, 1e-300)
        det = np.where(self.ok, det, 1.0)
        self.inv = np.stack([g11 / det, -g01 / det, g00 / det], axis=1)  # inverse Gram (sym)
        area2 = np.sqrt(np.maximum(det, 0.0))
        # Heights of the triangle over each edge opposite corner k: 2A / |edge|.
        l_opp = np.stack([np.linalg.norm(self.e1 - self.e0, axis=1), np.sqrt(g11), np.sqrt(g00)], axis=1)
        self.heights = area2[:, None] / np.maximum(l_opp, 1e-300)
        self.max_local = 0.25 * float(np.median(cad.edge_lengths()))

    def closest(self, x: np.ndarray, prev_face: Optional[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Closest CAD points (q, 3) and their triangles (q,) for points ``x`` (q, 3)."""
        if prev_face is None:
            cq = self.query.closest(x)
            return cq.points, cq.faces
        f = prev_face
        q = x - self.a[f]
        nrm = self.normals[f]
        d = np.einsum("ij,ij->i", q, nrm)
        b0 = np.einsum("ij,ij->i", q, self.e0[f])
        b1 = np.einsum("ij,ij->i", q, self.e1[f])
        inv = self.inv[f]
        l1 = inv[:, 0] * b0 + inv[:, 1] * b1
        l2 = inv[:, 1] * b0 + inv[:, 2] * b1
        lam = np.stack([1.0 - l1 - l2, l1, l2], axis=1)
        margin = np.min(lam * self.heights[f], axis=1)
        ad = np.abs(d)
        # Strictly inside with a margin: the neighbours are farther than sqrt(2)|d|, so
        # the exact query would pick this triangle too; computing the point with the
        # same routine makes the answer bit-identical to it.
        good = self.ok[f] & (margin > ad) & (margin > 1e-9 * self.heights[f].max(axis=1)) & (ad <= self.max_local)
        cp = np.empty_like(x)
        face = f.copy()
        if np.any(good):
            fg = f[good]
            q = self.query
            cp[good] = closest_point_on_triangles(x[good], q.a[fg], q.b[fg], q.c[fg])
        bad = ~good
        if np.any(bad):
            cq = self.query.closest(x[bad])
            cp[bad] = cq.points
            face[bad] = cq.faces
        return cp, face


class SheetRegistrar:
    """Thin-sheet flexible registrar: bending free, in-plane stretch expensive.

    Implements :class:`bofr_core.registration.Registrar`. See the module
    docstring for the energy and the solver.

    Parameters
    ----------
    name : str
        Registrar name used in result files.
    noise : float
        Scanner noise at 95 %, mm (default 0.025, the paper's MetraScan). Sets
        the floors of the robust scales.
    surface_floor : float or None
        Smallest scale of the surface term's robust weights, mm, on the
        ring-averaged residuals (default ``0.6 * noise``: 1.5 times the 95 %
        level of the noise averaged over a ring of ~7 vertices); averaged
        residuals well above it (dents) are down-weighted.
    boundary_floor : float or None
        Smallest scale of the boundary term's robust weights, mm (default
        ``4 * noise``).
    max_iterations : int
        Gauss-Newton iterations at most.
    step_tol : float
        Converged when the RMS vertex move of an iteration is below this, mm,
        (or the energy decreased by less than ``energy_tol``, relative) and
        the robust scales have settled.
    energy_tol : float
        Relative energy decrease under which an iteration counts as converged.
    damping : float
        Smallest Levenberg-Marquardt damping (adapted by a trust-region rule;
        see :meth:`_factor` for its shape).
    initial_damping : float
        Damping of the first step of a warm start (a cold start, whose first
        steps are large, starts 30 times higher).
    isotropic_damping : float
        Weight of the plain (per unit area) part of the damping relative to its
        mesh-scale bending part.
    bending_length : float or None
        Bending stiffness as a length ``L_b``, mm: the bending energy is
        ``L_b^4`` times the discrete-shell curvature-change energy (see the
        module docstring). Default ``bending_spacings`` times the scan's
        median edge length.
    bending_spacings : float
        Default bending length in scan edge lengths.
    smooth_radius : float or None
        Radius of the local quadratic regression whose deformations the
        bending leaves free, mm (see the module docstring). Default
        ``smooth_spacings`` times the scan's median edge length.
    smooth_spacings : float
        Default smooth radius in scan edge lengths (at least 3).
    surface_factor : float
        The surface scale is this times the 90th percentile of the
        ring-averaged residuals (floored by ``surface_floor``).
    robust : str
        Weight function of the surface term: ``"cauchy"`` (default) or the
        redescending ``"geman-mcclure"``. The boundary term is always Cauchy.
    """

    parameters: tuple[Parameter, ...] = (STIFFNESS, BOUNDARY)

    def __init__(
        self,
        name: str = "sheet",
        *,
        noise: float = DEFAULT_NOISE_MM,
        surface_floor: Optional[float] = None,
        boundary_floor: Optional[float] = None,
        max_iterations: int = 40,
        step_tol: float = 1e-3,
        energy_tol: float = 1e-5,
        damping: float = 1e-2,
        initial_damping: float = 1.0,
        isotropic_damping: float = 1e-2,
        bending_length: Optional[float] = None,
        bending_spacings: float = 1.0,
        smooth_radius: Optional[float] = None,
        smooth_spacings: float = 8.0,
        surface_factor: float = 2.0,
        robust: str = "cauchy",
    ) -> None:
        if not (np.isfinite(noise) and noise > 0):
            raise InputError(f"sheet registrar: noise must be a positive number of mm, got {noise!r}")
        self.name = name
        self.noise = float(noise)
        self.surface_floor = float(0.6 * noise if surface_floor is None else surface_floor)
        self.boundary_floor = float(4.0 * noise if boundary_floor is None else boundary_floor)
        self.max_iterations = int(max_iterations)
        self.step_tol = float(step_tol)
        self.energy_tol = float(energy_tol)
        self.damping = float(damping)
        self.initial_damping = float(initial_damping)
        self._iso_damping = float(isotropic_damping)
        self.bending_length = bending_length
        self.bending_spacings = float(bending_spacings)
        self.smooth_radius = smooth_radius
        self.smooth_spacings = float(smooth_spacings)
        self.surface_factor = float(surface_factor)
        if robust not in ("cauchy", "geman-mcclure"):
            raise InputError(f"sheet registrar: robust must be 'cauchy' or 'geman-mcclure', got {robust!r}")
        self.robust = robust
        self._w = _cauchy_weight if robust == "cauchy" else _gm_weight
        self._prepared = False

    # ------------------------------------------------------------------ prepare
    def prepare(self, scan: Mesh, cad: Mesh, cad_query: SurfaceQuery) -> None:
        """Cache everything that does not depend on the parameters.

        Parameters
        ----------
        scan : Mesh
            The rigidly pre-aligned free-state scan: the rest shape.
        cad : Mesh
            The nominal CAD mesh.
        cad_query : SurfaceQuery
            Exact closest-point queries on ``cad``.

        Raises
        ------
        InputError
            Empty or non-finite meshes, or a CAD without a boundary.
        """
        for m, role in ((scan, "scan"), (cad, "CAD")):
            if m.n_vertices < 3 or m.n_faces < 1:
                raise InputError(f"sheet registrar: the {role} mesh has no triangles")
            if not np.all(np.isfinite(m.vertices)):
                raise InputError(f"sheet registrar: the {role} mesh has non-finite vertex coordinates")
        self.scan = scan
        self.cad = cad
        self.cad_query = cad_query
        self.cad_normals = cad.face_normals()
        n = scan.n_vertices
        p = scan.vertices
        f = scan.faces

        # Membrane: rest frame of every triangle and its hat-function gradients.
        e1 = p[f[:, 1]] - p[f[:, 0]]
        e2 = p[f[:, 2]] - p[f[:, 0]]
        nrm = np.cross(e1, e2)
        area2 = np.linalg.norm(nrm, axis=1)
        l1 = np.linalg.norm(e1, axis=1)
        ok = (area2 > 1e-12 * np.maximum(l1, 1e-300) ** 2) & (l1 > 0)
        safe_l1 = np.where(ok, l1, 1.0)
        safe_a2 = np.where(ok, area2, 1.0)
        E1 = e1 / safe_l1[:, None]
        N = nrm / safe_a2[:, None]
        E2 = np.cross(N, E1)
        # Rest edge matrix in the 2-D frame: columns (|e1|, 0) and (e2.E1, e2.E2).
        a11, a21 = l1, np.zeros_like(l1)
        a12 = np.einsum("ij,ij->i", e2, E1)
        a22 = np.einsum("ij,ij->i", e2, E2)
        det = np.where(ok, a11 * a22 - a12 * a21, 1.0)
        inv = np.empty((len(f), 2, 2))
        inv[:, 0, 0] = a22 / det
        inv[:, 0, 1] = -a12 / det
        inv[:, 1, 0] = -a21 / det
        inv[:, 1, 1] = a11 / det
        D = np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]])
        G = np.einsum("ak,mkj->maj", D, inv)  # (m, 3 corners, 2): F = sum_a x_a G_a^T
        G[~ok] = 0.0
        self._G = G
        self._tri_area = np.where(ok, 0.5 * area2, 0.0)
        self._rest_frame = np.stack([E1, E2, N], axis=2)  # (m, 3, 3) columns E1, E2, N
        self._rest_frame[~ok] = np.eye(3)
        self._tri_ok = ok
        self._vertex_area = scan.vertex_areas()
        if not np.all(self._vertex_area > 0):
            # Unreferenced vertices: give them the mean area so they still follow the data.
            va = self._vertex_area
            va[va <= 0] = float(np.mean(va[va > 0])) if np.any(va > 0) else 1.0

        # Boundary of the scan (contour and holes) with each vertex's share of its length.
        be = scan.boundary_edges
        self._bnd = np.unique(be.ravel()) if len(be) else np.zeros(0, dtype=np.int64)
        blen = np.linalg.norm(p[be[:, 1]] - p[be[:, 0]], axis=1) if len(be) else np.zeros(0)
        lw = np.zeros(n)
        if len(be):
            np.add.at(lw, be[:, 0], 0.5 * blen)
            np.add.at(lw, be[:, 1], 0.5 * blen)
        self._bnd_len = lw[self._bnd]

        # CAD boundary polylines with the in-plane outward normal of each segment.
        cf = cad.faces
        he = np.vstack([cf[:, [0, 1]], cf[:, [1, 2]], cf[:, [2, 0]]])
        hface = np.tile(np.arange(len(cf)), 3)
        key = np.sort(he, axis=1)
        _, inv_k, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        isb = counts[inv_k.ravel()] == 1
        if self._bnd.size and not np.any(isb):
            raise InputError("sheet registrar: the CAD mesh has no boundary (contour) to register the scan's onto")
        seg = he[isb]
        cv = cad.vertices
        self._s0 = cv[seg[:, 0]]
        self._s1 = cv[seg[:, 1]]
        d = self._s1 - self._s0
        dl = np.linalg.norm(d, axis=1)
        tang = d / np.maximum(dl, 1e-300)[:, None]
        out = np.cross(tang, self.cad_normals[hface[isb]])  # faces are on the left of their half-edges
        self._seg_m = out / np.maximum(np.linalg.norm(out, axis=1), 1e-300)[:, None]
        self._seg_tree = cKDTree(0.5 * (self._s0 + self._s1)) if len(seg) else None
        self._seg_half = float(0.5 * dl.max()) if len(seg) else 0.0

        # Bending: every interior edge's flap, its rest angle and discrete-shell weight.
        fhe = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        fopp = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
        fface = np.tile(np.arange(len(f)), 3)
        fkey = np.sort(fhe, axis=1)
        order_e = np.lexsort((fkey[:, 1], fkey[:, 0]))
        sk = fkey[order_e]
        same = np.all(sk[1:] == sk[:-1], axis=1)
        # Exactly two half-edges on the edge (manifold interior edge).
        first = np.where(same & np.r_[True, ~same[:-1]] & np.r_[~same[1:], True])[0]
        ha, hb = order_e[first], order_e[first + 1]
        self._flaps = np.stack([fhe[ha, 0], fhe[ha, 1], fopp[ha], fopp[hb]], axis=1).astype(np.int64)
        tri_area = 0.5 * area2
        el = np.linalg.norm(p[self._flaps[:, 1]] - p[self._flaps[:, 0]], axis=1)
        aa = tri_area[fface[ha]] + tri_area[fface[hb]]
        self._flap_w = np.where(aa > 0, 3.0 * el * el / np.maximum(aa, 1e-300), 0.0)
        self._theta_rest, _ = _dihedral(p, self._flaps)
        self._flap_dof = (3 * self._flaps[:, :, None] + np.arange(3)).reshape(-1, 12)
        spacing = float(np.median(scan.edge_lengths()))
        self._spacing = spacing
        self.bending_length_mm = (self.bending_spacings * spacing if self.bending_length is None
                                  else float(self.bending_length))
        self._kb = self.bending_length_mm ** 4
        self._theta_target = self._theta_rest
        # Smooth part of a displacement (bending target) and ring means of residuals (robust weights).
        self.smooth_radius_mm = (max(self.smooth_spacings, 3.0) * spacing if self.smooth_radius is None
                                 else float(self.smooth_radius))
        self._smoother = _local_quadratic_smoother(p, scan.vertex_normals(), self.smooth_radius_mm)
        ring = (scan.adjacency + sp.identity(n, format="csr")).tocsr() @ sp.diags(self._vertex_area)
        self._ring_mean = (sp.diags(1.0 / np.asarray(ring.sum(axis=1)).ravel()) @ ring).tocsr()

        # Sparse pattern of the Gauss-Newton matrix (fixed), in a fill-reducing order.
        tri_dof = (3 * f[:, :, None] + np.arange(3)).reshape(-1, 9)  # (m, 9)
        self._tri_dof = tri_dof
        vtx_dof = (3 * np.arange(n)[:, None] + np.arange(3))  # (n, 3)
        fd = self._flap_dof
        rows = np.concatenate([np.repeat(tri_dof, 9, axis=1).ravel(), np.repeat(vtx_dof, 3, axis=1).ravel(),
                               np.repeat(fd, 12, axis=1).ravel()])
        cols = np.concatenate([np.tile(tri_dof, (1, 9)).ravel(), np.tile(vtx_dof, (1, 3)).ravel(),
                               np.tile(fd, (1, 12)).ravel()])
        order = self._vertex_order(scan, self._flaps)  # new position -> old vertex
        pos = np.empty(n, dtype=np.int64)
        pos[order] = np.arange(n)
        dof_pos = (3 * pos[:, None] + np.arange(3)).ravel()  # old dof -> new dof
        pr, pc = dof_pos[rows], dof_pos[cols]
        nd = 3 * n
        keys = pr * nd + pc
        ukeys, self._pat_inv = np.unique(keys, return_inverse=True)
        self._pat_inv = self._pat_inv.ravel()
        urow = ukeys // nd
        self._pat_indices = (ukeys % nd).astype(np.int32)
        self._pat_indptr = np.searchsorted(urow, np.arange(nd + 1)).astype(np.int32)
        self._dof_pos = dof_pos
        self._n_tri_entries = 81 * len(f)
        self._nd = nd

        self._tracker = _FaceTracker(cad, cad_query, self.cad_normals)
        self._last_faces: Optional[np.ndarray] = None
        self._rest_query: Optional[SurfaceQuery] = None
        self._prepared = True

    @staticmethod
    def _vertex_order(mesh: Mesh, flaps: np.ndarray) -> np.ndarray:
        """Fill-reducing vertex order (minimum degree on the vertex graph, flap diagonals included)."""
        n = mesh.n_vertices
        k, l_ = flaps[:, 2], flaps[:, 3]
        kl = sp.coo_matrix((np.ones(2 * len(flaps)), (np.r_[k, l_], np.r_[l_, k])), shape=(n, n))
        A = (mesh.adjacency + kl + sp.identity(n, format="csr")).tocsc()
        A.data[:] = 1.0
        A = A + sp.identity(n, format="csc") * 8.0  # diagonally dominant: no pivoting needed
        lu = sla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
        return np.asarray(lu.perm_c, dtype=np.int64).argsort()

    # ------------------------------------------------------------------ pieces
    def _state(self, x: np.ndarray, prev: Any, mu: float, beta: float, w: Optional[np.ndarray],
               sb: float) -> "_State":
        """Membrane and data residuals at ``x``.

        ``prev`` (a :class:`_State` or an array of CAD face indices) gives each
        vertex's likely closest CAD triangle (see :class:`_FaceTracker`).
        """
        f = self.scan.faces
        F = np.einsum("maj,mak->mjk", x[f], self._G)  # (m, 3, 2)
        R, S = _polar_2(F)
        e11 = S[:, 0, 0] - 1.0
        e22 = S[:, 1, 1] - 1.0
        e12 = S[:, 0, 1]
        en = self._tri_area * (e11 * e11 + e22 * e22 + 2.0 * e12 * e12)
        theta, dtheta = _dihedral(x, self._flaps)
        guess = prev.data.face if isinstance(prev, _State) else prev
        cp, face = self._tracker.closest(x, guess)
        nrm = self.cad_normals[face]
        d = np.einsum("ij,ij->i", x - cp, nrm)
        if self._bnd.size and self._seg_tree is not None:
            xb = x[self._bnd]
            _, bp, si = _closest_on_segments(xb, self._s0, self._s1, self._seg_tree, self._seg_half)
            m = self._seg_m[si]
            db = np.einsum("ij,ij->i", xb - bp, m)
        else:
            bp = np.zeros((0, 3))
            m = np.zeros((0, 3))
            db = np.zeros(0)
        data = _Data(d, nrm, cp, face, db, m, bp)
        st = _State(x, R, S, en, theta, dtheta, data, _Terms(0.0, 0.0, 0.0, 0.0))
        st.terms = self._terms(st, mu, beta, w, sb)
        return st

    def _terms(self, st: "_State", mu: float, beta: float, w: Optional[np.ndarray], sb: float) -> _Terms:
        data = st.data
        dth = st.theta - self._theta_target
        aw = self._vertex_area if w is None else self._vertex_area * w
        return _Terms(
            membrane=float(mu * st.en.sum()),
            bending=float(self._kb * np.dot(self._flap_w, dth * dth)),
            surface=float(np.dot(aw, data.d * data.d)),
            boundary=float(beta * np.dot(self._bnd_len, _cauchy_energy(data.db, sb))) if data.db.size else 0.0,
        )

    def _scales(self, data: _Data) -> tuple[float, float]:
        """Robust scales: surface (of the ring-averaged residuals) and boundary, mm."""
        rbar = self._ring_mean @ data.d
        s = max(self.surface_factor * float(np.percentile(np.abs(rbar), 90)), self.surface_floor)
        sb = max(2.0 * float(np.median(np.abs(data.db))), self.boundary_floor) if data.db.size else self.boundary_floor
        return s, sb

    def _surface_weights(self, data: _Data, s: float) -> np.ndarray:
        """Robust weights (n,) of the surface term from the ring-averaged residuals (see the module docstring)."""
        return self._w(self._ring_mean @ data.d, s)

    def _smooth_target(self, x: np.ndarray) -> np.ndarray:
        """Bending target (e,): the rest dihedrals carried by the smooth part of the displacement ``x - rest``."""
        rest = self.scan.vertices
        theta, _ = _dihedral(rest + self._smoother @ (x - rest), self._flaps)
        return theta

    def _strain_rows(self, st: "_State") -> tuple[np.ndarray, np.ndarray]:
        """Linearised membrane strain rows ``(e11, e22, sqrt2 e12)`` (m, 3, 9) and their values (m, 3)."""
        G = self._G
        r1 = st.R[:, :, 0]
        r2 = st.R[:, :, 1]
        B = np.empty((len(G), 3, 3, 3))
        B[:, 0] = G[:, :, 0, None] * r1[:, None, :]
        B[:, 1] = G[:, :, 1, None] * r2[:, None, :]
        B[:, 2] = (G[:, :, 1, None] * r1[:, None, :] + G[:, :, 0, None] * r2[:, None, :]) / _SQRT2
        S = st.S
        r0 = np.stack([S[:, 0, 0] - 1.0, S[:, 1, 1] - 1.0, _SQRT2 * S[:, 0, 1]], axis=1)
        return B.reshape(-1, 3, 9), r0

    def _gradient(self, st: "_State", mu: float, beta: float, w: np.ndarray, sb: float) -> np.ndarray:
        """Half the energy gradient, shape (n, 3) (the Gauss-Newton right-hand side)."""
        n = self.scan.n_vertices
        B, r0 = self._strain_rows(st)
        gt = np.einsum("m,mri,mr->mi", mu * self._tri_area, B, r0)
        gb = (self._kb * self._flap_w * (st.theta - self._theta_target))[:, None] * st.dtheta
        grad = (np.bincount(self._tri_dof.ravel(), gt.ravel(), 3 * n)
                + np.bincount(self._flap_dof.ravel(), gb.ravel(), 3 * n)).reshape(n, 3)
        data = st.data
        ws = self._vertex_area * w
        grad += (ws * data.d)[:, None] * data.normal
        if data.db.size:
            wb = beta * self._bnd_len * _cauchy_weight(data.db, sb)
            grad[self._bnd] += (wb * data.db)[:, None] * data.m
        return grad

    def _factor(self, st: "_State", mu: float, beta: float, w: np.ndarray, sb: float, damping: float) -> Any:
        """Factorise the damped Gauss-Newton matrix at ``st`` (permuted dof order).

        The damping is ``damping * (eps M + l^4 K_h)``: ``M`` the vertex areas,
        ``K_h`` the Gauss-Newton matrix of the unit bending energy and ``l`` the
        scan's edge length. It damps mesh-scale out-of-plane wiggles of the
        step (a flat sheet's linear model thinks they are free; the true
        membrane energy grows with their fourth power), barely touches the
        smooth, large-scale bending that undoes the sag (its cost falls with
        the fourth power of the wavelength) and, being rotation invariant,
        leaves rigid motions and in-plane sliding free.
        """
        B, _ = self._strain_rows(st)
        K = np.einsum("m,mri,mrj->mij", mu * self._tri_area, B, B)
        data = st.data
        # Surface: w a (n n^T) per vertex; boundary: beta w l (m m^T).
        ws = self._vertex_area * w
        blocks = ws[:, None, None] * np.einsum("ij,ik->ijk", data.normal, data.normal)
        if data.db.size:
            wb = beta * self._bnd_len * _cauchy_weight(data.db, sb)
            blocks[self._bnd] += wb[:, None, None] * np.einsum("ij,ik->ijk", data.m, data.m)
        blocks += (damping * self._iso_damping * self._vertex_area)[:, None, None] * np.eye(3)
        # Bending, plus the mesh-scale part of the damping (same shape, see the docstring).
        Kb = np.einsum("e,ei,ej->eij", (self._kb + damping * self._spacing ** 4) * self._flap_w, st.dtheta, st.dtheta)
        vals = np.concatenate([K.ravel(), blocks.ravel(), Kb.ravel()])
        data_arr = np.bincount(self._pat_inv, vals, len(self._pat_indices))
        # The pattern is symmetric, so the CSR arrays read as CSC describe the same matrix.
        H = sp.csc_matrix((data_arr, self._pat_indices, self._pat_indptr), shape=(self._nd, self._nd))
        return sla.splu(H, permc_spec="NATURAL", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))

    def _damping_norm(self, st: "_State", dx: np.ndarray) -> float:
        """``dx^T (eps M + l^4 K_h) dx`` (see :meth:`_factor`)."""
        dth = np.einsum("ei,ei->e", st.dtheta, dx[self._flaps].reshape(-1, 12))
        return float(self._iso_damping * np.dot(self._vertex_area, np.einsum("ij,ij->i", dx, dx))
                     + self._spacing ** 4 * np.dot(self._flap_w, dth * dth))

    def _step(self, lu: Any, grad: np.ndarray) -> np.ndarray:
        rhs = np.empty(self._nd)
        rhs[self._dof_pos] = -grad.ravel()
        sol = lu.solve(rhs)
        if not np.all(np.isfinite(sol)):
            raise ConvergenceError("sheet registrar: the linear solve produced non-finite values")
        return sol[self._dof_pos].reshape(-1, 3)

    # ------------------------------------------------------------------ register
    def _check_params(self, params: dict[str, float]) -> tuple[float, float]:
        vals = []
        for p in self.parameters:
            if p.name not in params:
                expected = [q.name for q in self.parameters]
                raise InputError(f"sheet registrar: missing parameter {p.name!r} (expected {expected})")
            try:
                v = float(params[p.name])
            except (TypeError, ValueError):
                raise InputError(
                    f"sheet registrar: parameter {p.name!r} must be a number, got {params[p.name]!r}"
                ) from None
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"sheet registrar: parameter {p.name!r} must be a positive finite number, got {v!r}")
            vals.append(v)
        return vals[0], vals[1]

    def register(
        self,
        params: dict[str, float],
        *,
        progress: Optional[ProgressCallback] = None,
        cancel: Optional[CancelToken] = None,
        initial: Optional[np.ndarray] = None,
    ) -> RegistrationOutput:
        """Deform the prepared scan onto the CAD.

        Parameters
        ----------
        params : dict
            ``{"stiffness": mu (mm^2), "boundary": beta (mm)}``, both > 0.
        progress : callable, optional
            Receives :class:`~bofr_core.progress.Progress` events, stage ``"sheet"``.
        cancel : CancelToken, optional
            Checked at every iteration.
        initial : ndarray, shape (n, 3), optional
            Starting vertex positions (warm start, e.g. the registration of the
            nearest parameters already evaluated); default the scan itself.

        Returns
        -------
        RegistrationOutput
            ``vertices`` (n, 3), ``iterations``, ``converged``, ``field`` (see
            the module docstring) and ``info`` (energy terms, residual
            statistics in mm, robust scales, strain, timings).

        Raises
        ------
        InputError
            Bad parameters or ``initial``; :meth:`prepare` not called.
        Cancelled
            When ``cancel`` is set.
        ConvergenceError
            Non-finite values (should not happen).
        """
        if not self._prepared:
            raise InputError("sheet registrar: call prepare(scan, cad, cad_query) before register()")
        mu, beta = self._check_params(params)
        n = self.scan.n_vertices
        if initial is None:
            x = self.scan.vertices.copy()
        else:
            x = np.array(initial, dtype=np.float64)
            if x.shape != (n, 3):
                raise InputError(f"sheet registrar: initial vertices have shape {x.shape}, expected {(n, 3)}")
            if not np.all(np.isfinite(x)):
                raise InputError("sheet registrar: initial vertices are not all finite")
        t_start = time.perf_counter()
        check(cancel)
        # Closest CAD triangles of the previous registration seed the tracker (it checks them).
        self._theta_target = self._smooth_target(x)
        st = self._state(x, self._last_faces, mu, beta, None, 1.0)
        s, sb = self._scales(st.data)
        w = self._surface_weights(st.data, s)
        st.terms = self._terms(st, mu, beta, w, sb)
        # A cold start takes large steps along which the linear model of a stiff sheet is
        # poor: start well damped. A warm start is near its answer.
        damping = max(self.initial_damping if initial is not None else 30.0 * self.initial_damping, self.damping)
        converged = False
        it = 0
        n_factor = 0
        last_move = rms_move = float("inf")
        rejected = 0
        while it < self.max_iterations:
            check(cancel)
            g = self._gradient(st, mu, beta, w, sb)
            lu = self._factor(st, mu, beta, w, sb, damping)
            n_factor += 1
            dx = self._step(lu, g)
            # Predicted decrease of the Gauss-Newton model: -2 g.dx - dx.H.dx with (H + D) dx = -g.
            pred = float(-np.dot(g.ravel(), dx.ravel()) + damping * self._damping_norm(st, dx))
            trial = self._state(st.x + dx, st, mu, beta, w, sb)
            gain = st.terms.total - trial.terms.total
            ratio = gain / pred if pred > 0 else -1.0
            if not (gain > 0 and np.isfinite(trial.terms.total)):
                rejected += 1
                damping *= 4.0
                if damping > 1e8 or rejected > 12:
                    converged = True  # no descent even with strong damping: a (numerical) minimum
                    break
                continue
            rejected = 0
            if ratio > 0.75:
                damping = max(damping / 3.0, self.damping)
            elif ratio < 0.25:
                damping *= 2.0
            it += 1
            moves = np.einsum("ij,ij->i", dx, dx)
            last_move = float(np.sqrt(np.max(moves)))
            rms_move = float(np.sqrt(np.mean(moves)))
            rel = gain / max(st.terms.total, 1e-300)
            st = trial
            s_new, sb_new = self._scales(st.data)
            s_new, sb_new = min(s_new, s), min(sb_new, sb)
            settled = s_new > 0.98 * s and sb_new > 0.98 * sb
            s, sb = s_new, sb_new
            # Re-linearise what the step keeps fixed: the smooth bending target and the weights.
            self._theta_target = self._smooth_target(st.x)
            w = self._surface_weights(st.data, s)
            st.terms = self._terms(st, mu, beta, w, sb)
            emit(progress, Progress(
                "sheet", it, self.max_iterations,
                f"iteration {it}: move {1e3 * last_move:.2f} um, p95 distance "
                f"{1e3 * float(np.percentile(np.abs(st.data.d), 95)):.1f} um",
                dict(iteration=it, energy=st.terms.total, move_mm=last_move, rms_move_mm=rms_move,
                     scale_mm=s, boundary_scale_mm=sb, relative_decrease=rel, damping=damping, ratio=ratio),
            ))
            if settled and (rms_move < self.step_tol or rel < self.energy_tol):
                converged = True
                break
        n_solve = n_factor
        x = st.x
        if not np.all(np.isfinite(x)):
            raise ConvergenceError("sheet registrar: the registration produced non-finite vertices")
        self._last_faces = st.data.face.copy()
        info = self._info(st, mu, beta, s, sb, w, it, n_factor, n_solve, last_move, time.perf_counter() - t_start)
        return RegistrationOutput(
            vertices=x.copy(), iterations=it, converged=converged, field=self._make_field(x, st.R), info=info
        )

    # ------------------------------------------------------------------ output
    def _info(self, st: "_State", mu: float, beta: float, s: float, sb: float, w: np.ndarray, it: int,
              n_factor: int,
              n_solve: int, last_move: float, seconds: float) -> dict[str, Any]:
        data = st.data
        S = st.S
        terms = st.terms
        ad = np.abs(data.d)
        adb = np.abs(data.db)
        # Principal membrane strains of every triangle (eigenvalues of S - I).
        tr = S[:, 0, 0] + S[:, 1, 1]
        disc = np.sqrt(0.25 * (S[:, 0, 0] - S[:, 1, 1]) ** 2 + S[:, 0, 1] ** 2)
        emax = np.maximum(np.abs(0.5 * tr + disc - 1.0), np.abs(0.5 * tr - disc - 1.0))[self._tri_ok]

        def q(a: np.ndarray, p: float) -> float:
            return float(np.percentile(a, p)) if a.size else 0.0

        return dict(
            stiffness=mu, boundary=beta,
            energy=dict(total=terms.total, membrane=terms.membrane, bending=terms.bending, surface=terms.surface,
                        boundary=terms.boundary),
            bending_length_mm=self.bending_length_mm, smooth_radius_mm=self.smooth_radius_mm,
            surface_scale_mm=s, boundary_scale_mm=sb,
            surface_distance_mm=dict(median=q(ad, 50), p95=q(ad, 95), max=float(ad.max()),
                                     rms=float(np.sqrt(np.mean(ad**2)))),
            boundary_distance_mm=dict(median=q(adb, 50), p95=q(adb, 95), max=float(adb.max()) if adb.size else 0.0),
            membrane_strain=dict(median=q(emax, 50), p95=q(emax, 95), max=float(emax.max()) if emax.size else 0.0),
            downweighted_surface_fraction=float(np.mean(w < 0.2)),
            downweighted_boundary_fraction=float(np.mean(adb > 2.0 * sb)) if adb.size else 0.0,
            iterations=it, factorisations=n_factor, linear_solves=n_solve, last_move_mm=last_move, seconds=seconds,
        )

    def _make_field(self, x: np.ndarray, R: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """Displacement field of the registration (see the module docstring)."""
        if self._rest_query is None:
            self._rest_query = SurfaceQuery(self.scan)
        rq = self._rest_query
        p = self.scan.vertices
        f = self.scan.faces
        xr = x.copy()
        # Rest-to-registered rotation of each triangle: (R e1, R e2, R e1 x R e2) (E1, E2, N)^T.
        Dm = np.empty((len(f), 3, 3))
        Dm[:, :, :2] = R
        Dm[:, :, 2] = np.cross(R[:, :, 0], R[:, :, 1])
        Q = np.einsum("mij,mkj->mik", Dm, self._rest_frame)

        def field(points: np.ndarray) -> np.ndarray:
            """Displacement (k, 3) mm of points (k, 3) mm near the rest scan."""
            q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
            cq = rq.closest(q)
            tri = f[cq.faces]
            a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
            lu, lv, lw = barycentric(cq.points, a, b, c).T
            y = lu[:, None] * xr[tri[:, 0]] + lv[:, None] * xr[tri[:, 1]] + lw[:, None] * xr[tri[:, 2]]
            off = np.einsum("kij,kj->ki", Q[cq.faces], q - cq.points)
            return y + off - q

        return field
