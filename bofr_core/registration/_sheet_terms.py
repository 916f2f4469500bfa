"""Thin-sheet terms
=================

The pieces of the thin-sheet energy (:mod:`.sheet`): the polar decomposition
of triangle deformation gradients, dihedral angles and their gradients, the
local quadratic smoother of the bending target, the robust weights, exact
closest points on the CAD's triangles (tracked between iterations), and the
records of one registration's state.
See docs/registration-sheet.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..mesh import Mesh
from ..proximity import SurfaceQuery, closest_point_on_triangles


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """``a . b`` of two vectors (k,) without BLAS: one thread and the same bits whatever the machine.

    OpenBLAS threads a dot product of over 10,000 entries: its bits then depend
    on the thread count, and waking the second thread for each of the energy's
    reductions cost 0.45 s of D's 2.7 s refinement on the shared two-core VM
    (issue 11).
    """
    return float(np.einsum("i,i->", a, b))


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
                              chunk: int = 1 << 16) -> sp.csr_matrix:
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
        Neighbour pairs processed at a time. Small blocks keep the temporaries
        in cache and out of fresh pages: 1 << 20 (until issue 11) took 0.40 s
        on a 5,000-vertex scan's first call, 1 << 16 0.23 s; every row's
        arithmetic is the same whatever the blocks.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (n, n)
        With sorted column indices.
    """
    n = len(points)
    # Every pair within the radius, the point itself included, rows and columns ascending (one sort
    # of the keys: the pairs as ``sparse_distance_matrix`` finds them, without its distances).
    pr = cKDTree(points).query_pairs(radius, output_type="ndarray").astype(np.int64)
    diag = np.arange(n, dtype=np.int64)
    key = np.sort(np.concatenate([pr[:, 0] * n + pr[:, 1], pr[:, 1] * n + pr[:, 0], diag * (n + 1)]))
    del pr
    rows = key // n
    cols = key - rows * n
    indptr = np.r_[0, np.cumsum(np.bincount(rows, minlength=n))]
    del key, rows
    # Tangent frames: the global axis least aligned with the normal, projected.
    ax = np.eye(3)[np.argmin(np.abs(normals), axis=1)]
    t1 = ax - np.einsum("ij,ij->i", ax, normals)[:, None] * normals
    t1 /= np.linalg.norm(t1, axis=1)[:, None]
    t2 = np.cross(normals, t1)
    c1 = np.einsum("ij,ij->i", points, t1)
    c2 = np.einsum("ij,ij->i", points, t2)
    vals = np.empty(len(cols))
    e0 = np.eye(6)[0]
    # Rows in blocks of about `chunk` pairs.
    bounds = np.searchsorted(indptr, np.arange(0, len(cols) + chunk, chunk), side="right") - 1
    bounds = np.unique(np.r_[0, np.clip(bounds, 0, n), n])
    for r0, r1 in zip(bounds[:-1], bounds[1:]):
        p0, p1 = indptr[r0], indptr[r1]
        li = np.repeat(np.arange(r1 - r0), np.diff(indptr[r0:r1 + 1]))  # row of each pair, in the block
        pj = points[cols[p0:p1]]
        tt = np.concatenate([t1[r0:r1], t2[r0:r1]], axis=1)[li]  # both frame vectors in one gather
        a = np.einsum("ij,ij->i", pj, tt[:, :3])
        a -= c1[r0:r1][li]
        a /= radius
        b = np.einsum("ij,ij->i", pj, tt[:, 3:])
        b -= c2[r0:r1][li]
        b /= radius
        del pj, tt
        q = np.minimum(a * a + b * b, 1.0)
        q = 1.0 - q * np.sqrt(q)
        wt = q * q * q
        # The normal matrices need the 15 weighted moments a^p b^q, p + q <= 4, per row.
        aa, ab, bb = a * a, a * b, b * b
        W = sp.csr_matrix((wt, np.arange(p1 - p0), indptr[r0:r1 + 1] - p0), shape=(r1 - r0, p1 - p0))
        mom = np.stack([W @ m for m in (np.ones_like(a), a, b, aa, ab, bb, aa * a, aa * b, a * bb, bb * b,
                                        aa * aa, aa * ab, aa * bb, ab * bb, bb * bb)], axis=1)  # (rows, 15)
        # X = (1, a, b, a^2, ab, b^2); A[r, c] = sum w X_r X_c is the moment of their product.
        A = mom[:, _QUAD_MOMENTS]
        A += 1e-9 * np.eye(6)  # a few points or a straight row: still solvable
        g = np.linalg.solve(A, np.broadcast_to(e0, (r1 - r0, 6))[..., None])[..., 0][li]
        v = g[:, 0].copy()
        for k, m in ((1, a), (2, b), (3, aa), (4, ab), (5, bb)):
            v += g[:, k] * m
        vals[p0:p1] = wt * v
    return sp.csr_matrix((vals, cols, indptr), shape=(n, n))


# Index into the 15 moments (1, a, b, a2, ab, b2, a3, a2b, ab2, b3, a4, a3b, a2b2, ab3, b4) of
# the product X_r X_c of the quadratic basis X = (1, a, b, a2, ab, b2).
_QUAD_MOMENTS = np.array([
    [0, 1, 2, 3, 4, 5],
    [1, 3, 4, 6, 7, 8],
    [2, 4, 5, 7, 8, 9],
    [3, 6, 7, 10, 11, 12],
    [4, 7, 8, 11, 12, 13],
    [5, 8, 9, 12, 13, 14],
])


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


@dataclass
class _Data:
    """Data-term residuals at one configuration."""

    d: np.ndarray  # (n,) signed point-to-plane distance to the CAD, mm
    normal: np.ndarray  # (n, 3) CAD face normal at the closest point
    cp: np.ndarray  # (n, 3) closest CAD point
    face: np.ndarray  # (n,) CAD face index
    db: np.ndarray  # (nb,) signed in-plane distance of boundary vertices to the CAD contour's arcs (not chords)
    m: np.ndarray  # (nb, 3) in-plane outward normal of the CAD contour's arc there
    bp: np.ndarray  # (nb, 3) closest point of the CAD contour's arc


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
    terms: Optional[_Terms]  # at the current _Fixed; None until computed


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



@dataclass(frozen=True, eq=False)
class _Fixed:
    """What one Gauss-Newton step of a registration keeps fixed (IRLS).

    Built from the parameters and the current configuration, and rebuilt
    after every accepted step; a registration's state is its current
    :class:`_State` and this record, nothing is kept on the registrar.
    """

    mu: float  # membrane stiffness, mm^2
    beta: float  # boundary weight, mm
    theta_target: np.ndarray  # (e,) bending target: rest dihedrals carried by the smooth displacement
    w: np.ndarray  # (n,) robust weights of the surface term
    s: float  # robust scale of the surface term (ring-averaged residuals), mm
    sb: float  # robust scale of the boundary term, mm
    # rest_metric="smooth": degree of the polynomial strain field that is free (the membrane counts only
    # the strain that such a field does not explain, see SheetModel.strain_space); None: the scan's metric.
    strain_degree: Optional[int] = None
    # rest_metric "auto"/"normal"/"cad": (m, 3) rest strain rows (e11, e22, sqrt2 e12) of the scan's triangles.
    strain0: Optional[np.ndarray] = None
    strain_release: float = 1.0  # fraction of the polynomial strain field's membrane cost released (1: free)
