"""Proximity
=========

Exact closest points on a triangle mesh, vectorised: :class:`SurfaceQuery`
answers "which point of this surface is nearest to each of these points"
exactly (point-to-triangle, not point-to-vertex), as the paper's Hausdorff
distance (Eq. 1-2) and QoS (Eq. 7) require. Bounding spheres in radius
buckets, octree cells and one exact kernel; a point's answer depends only on
the point and the mesh, bit for bit. How and why: docs/proximity.md.

Why one module of ~600 lines: it is one algorithm. The frame table, the
kernel and the query share the same arithmetic (the query's points are
bit-identical to :func:`closest_point_on_triangles`) and the screening steps
share the query's private state; split, they would only be read together.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError
from .mesh import Mesh

_BLOCK = 8192  # query points per block
_PAIRS = 8192  # point-triangle pairs per kernel call (its temporaries stay in cache)
_SCREEN = 1 << 17  # point-triangle pairs per sphere-bound screening step
_ANSWER = 1 << 19  # entries of one k-nearest answer (far points)
_CELL_COST = 100.0  # cost of one cell (its ball query), in screened pairs
_MAX_BUCKETS = 6
_LUMP = 0.02  # smallest triangles are lumped into the previous bucket below this fraction
_R_SAFETY = 1.0 + 1e-12  # radii and ball radii are inflated so that rounding never breaks a bound
_K_CHOICES = (1, 2, 4, 8, 16, 32)
_CALIBRATION_POINTS = 512

# Rows of the per-triangle frame table (see _frames).
(_OX, _OY, _OZ, _E1X, _E1Y, _E1Z, _E2X, _E2Y, _E2Z, _NX, _NY, _NZ,
 _L, _CX, _CY, _U1X, _U1Y, _L1, _U2X, _U2Y, _L2) = range(21)


def _frames(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Per-triangle frames, shape (21, m) (rows: the ``_OX .. _L2`` constants).

    The origin ``O`` and first axis ``e1`` lie on the longest edge ``O -> B``
    (length ``L``); ``e2`` is the in-plane unit normal towards the third
    vertex ``C = (cx, cy)``, ``cy >= 0``; ``n = e1 x e2``. A degenerate
    triangle (segment or point) gets ``cy = 0`` and any orthonormal frame
    with ``e1`` along the segment. ``u1, l1`` and ``u2, l2`` are the
    unit directions and lengths of the 2-D edges ``B -> C`` and ``C -> O``.
    ``(O, B, C)`` is a cyclic rotation of ``(a, b, c)``, so ``n`` has the
    orientation of ``(b - a) x (c - a)``. Every operation is element-wise: a
    column depends only on its own triangle, bit for bit.
    """
    V = np.stack([np.asarray(w, dtype=np.float64).reshape(-1, 3) for w in (a, b, c)])  # (3, m, 3)
    m = V.shape[1]
    d = np.empty((3, m))  # squared lengths of the edges ab, bc, ca
    for i in range(3):
        e = V[(i + 1) % 3] - V[i]
        d[i] = e[:, 0] ** 2 + e[:, 1] ** 2 + e[:, 2] ** 2
    # Base on the longest edge (the first one on ties), keeping the orientation.
    base = np.where((d[1] > d[0]) & (d[1] >= d[2]), 1, np.where((d[2] > d[0]) & (d[2] > d[1]), 2, 0))
    j = np.arange(m)
    O = V[base, j].T.copy()
    u = V[(base + 1) % 3, j].T - O
    w = V[(base + 2) % 3, j].T - O
    T = np.empty((21, m))
    T[_OX:_OZ + 1] = O
    with np.errstate(divide="ignore", invalid="ignore"):
        L = np.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2], out=T[_L])
        e1 = T[_E1X:_E1Z + 1]
        np.divide(u, L, out=e1)
        e1[:, L == 0] = [[1.0], [0.0], [0.0]]  # a point: any frame
        cx = np.multiply(w[0], e1[0], out=T[_CX])
        cx += w[1] * e1[1]
        cx += w[2] * e1[2]
        h = w - cx * e1
        for _ in range(2):
            # Re-orthogonalise: for a sliver (or a segment up to rounding) the
            # first pass leaves mostly noise, part of it along e1.
            t = h[0] * e1[0] + h[1] * e1[1] + h[2] * e1[2]
            h -= t * e1
        hn = np.sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2])
        flat = hn == 0
        if flat.any():
            # A segment (or a point): complete e1 with the axis least aligned
            # with it, so that (e1, e2, n) stays orthonormal and y, z carry the
            # distance across the segment.
            e = e1[:, flat]
            k = np.argmin(np.abs(e), axis=0)
            g = np.zeros_like(e)
            g[k, np.arange(e.shape[1])] = 1.0
            for _ in range(2):
                g -= (g[0] * e[0] + g[1] * e[1] + g[2] * e[2]) * e
            h[:, flat] = g
            hn[flat] = np.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
        e2 = T[_E2X:_E2Z + 1]
        np.divide(h, hn, out=e2)
        cy = np.multiply(w[0], e2[0], out=T[_CY])
        cy += w[1] * e2[1]
        cy += w[2] * e2[2]
        cy[flat] = 0.0
        d1x = cx - L
        l1 = np.sqrt(d1x * d1x + cy * cy, out=T[_L1])
        np.divide(d1x, l1, out=T[_U1X])
        np.divide(cy, l1, out=T[_U1Y])
        T[_U1X:_U1Y + 1, l1 == 0] = 0.0
        l2 = np.sqrt(cx * cx + cy * cy, out=T[_L2])
        np.divide(-cx, l2, out=T[_U2X])
        np.divide(-cy, l2, out=T[_U2Y])
        T[_U2X:_U2Y + 1, l2 == 0] = 0.0
    np.subtract(e1[1] * e2[2], e1[2] * e2[1], out=T[_NX])
    np.subtract(e1[2] * e2[0], e1[0] * e2[2], out=T[_NY])
    np.subtract(e1[0] * e2[1], e1[1] * e2[0], out=T[_NZ])
    return T


def _kernel(px: np.ndarray, py: np.ndarray, pz: np.ndarray, T: np.ndarray,
            points: bool = False) -> tuple[np.ndarray, ...]:
    """Distances (and optionally closest points) of pairs (point, triangle frame).

    Parameters
    ----------
    px, py, pz : ndarray, shape (n,)
        Point coordinates.
    T : ndarray, shape (21, n)
        The triangles' frames (:func:`_frames`), one column per pair.
    points : bool
        Also return the closest points.

    Returns
    -------
    dist : ndarray, shape (n,)
        ``sqrt(z**2 + s)``, ``z`` the height over the triangle's plane and
        ``s`` the squared in-plane distance to the triangle (0 inside).
    qx, qy, qz : ndarray, shape (n,)
        The closest points, if ``points``.
    """
    ox, oy, oz = T[_OX], T[_OY], T[_OZ]
    e1x, e1y, e1z, e2x, e2y, e2z = T[_E1X], T[_E1Y], T[_E1Z], T[_E2X], T[_E2Y], T[_E2Z]
    L, cx, cy = T[_L], T[_CX], T[_CY]
    u1x, u1y, l1, u2x, u2y, l2 = T[_U1X], T[_U1Y], T[_L1], T[_U2X], T[_U2Y], T[_L2]
    dx = px - ox
    dy = py - oy
    dz = pz - oz
    x = dx * e1x + dy * e1y + dz * e1z
    y = dx * e2x + dy * e2y + dz * e2z
    z = dx * T[_NX] + dy * T[_NY] + dz * T[_NZ]
    # Nearest point of each edge segment, in the plane (clamped projections).
    x0 = np.minimum(np.maximum(x, 0.0), L)  # edge O -> B, on the x axis
    s = (x - x0) ** 2 + y * y
    rx = x - L
    t1 = np.minimum(np.maximum(rx * u1x + y * u1y, 0.0), l1)  # edge B -> C
    s1 = (rx - t1 * u1x) ** 2 + (y - t1 * u1y) ** 2
    m1 = s1 < s
    s = np.where(m1, s1, s)
    xc = x - cx
    yc = y - cy
    t2 = np.minimum(np.maximum(xc * u2x + yc * u2y, 0.0), l2)  # edge C -> O
    s2 = (xc - t2 * u2x) ** 2 + (yc - t2 * u2y) ** 2
    m2 = s2 < s
    s = np.where(m2, s2, s)
    # Inside: a proper triangle (cy > 0), strictly left of O -> B and left of
    # the other two edges.
    inside = (y > 0) & (cy > 0) & (y * u1x - rx * u1y >= 0) & (y * u2x - x * u2y >= 0)
    s[inside] = 0.0
    dist = np.sqrt(z * z + s)
    if not points:
        return (dist,)
    X = np.where(inside, x, np.where(m2, cx + t2 * u2x, np.where(m1, L + t1 * u1x, x0)))
    Y = np.where(inside, y, np.where(m2, cy + t2 * u2y, np.where(m1, t1 * u1y, 0.0)))
    return dist, ox + X * e1x + Y * e2x, oy + X * e1y + Y * e2y, oz + X * e1z + Y * e2z


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest point of triangle (a, b, c) to p, row by row.

    Parameters
    ----------
    p, a, b, c : ndarray, shape (k, 3)
        Query points and triangle corners.

    Returns
    -------
    ndarray, shape (k, 3)
        The closest point on each triangle: computed in an orthonormal frame
        on the triangle's longest edge (the projection if it falls inside,
        else the nearest point of the three edges), robust for slivers and
        degenerate triangles (segments, points). Bit-identical to the points
        :meth:`SurfaceQuery.closest` returns.
    """
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    _, qx, qy, qz = _kernel(p[:, 0], p[:, 1], p[:, 2], _frames(a, b, c), points=True)
    return np.stack([qx, qy, qz], axis=1)


def _morton(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Morton (Z-order) sort of points (n, 3).

    Returns
    -------
    order : ndarray, shape (n,)
        Stable permutation along the curve.
    code : ndarray of uint64, shape (n,)
        The sorted 63-bit codes (21 bits per axis of the bounding cube).
    span : float
        Side of the bounding cube, mm.
    """
    lo = x.min(axis=0)
    span = float(np.max(x.max(axis=0) - lo))
    if not np.isfinite(span):
        raise InputError("closest-point query: the points must be finite (NaN or infinite coordinates); "
                         "check the mesh or the transform that produced them")
    span = max(span, 1e-9)
    g = np.minimum((x - lo) * ((2**21 - 1) / span), 2**21 - 1).astype(np.uint64)
    code = np.zeros(len(x), dtype=np.uint64)
    for axis in range(3):
        v = g[:, axis]  # spread the 21 bits three apart
        v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
        v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
        v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
        code |= v << np.uint64(axis)
    order = np.argsort(code, kind="stable")
    return order, code[order], span


@dataclass
class ClosestPoints:
    """Result of a closest-point query.

    Attributes
    ----------
    distance : ndarray, shape (k,)
        Unsigned distance to the surface, mm.
    points : ndarray, shape (k, 3)
        Closest surface points, mm.
    faces : ndarray, shape (k,)
        Index of the triangle holding each closest point.
    """

    distance: np.ndarray
    points: np.ndarray
    faces: np.ndarray


class _Bucket:
    """Triangles ``ids`` of similar radius, with a KD-tree over their sphere centres."""

    def __init__(self, ids: np.ndarray, centres: np.ndarray, radius: np.ndarray) -> None:
        self.ids = ids
        self.n = len(ids)
        self.r_hi = float(radius[ids].max())
        # Sliding-midpoint tree: twice as fast to build, as fast to query here.
        self.tree = cKDTree(centres[ids], balanced_tree=False, compact_nodes=False)
        self.k0: Optional[int] = None  # first-pass k for far points, calibrated when first needed


class SurfaceQuery:
    """Exact point-to-surface queries on a fixed triangle mesh.

    Parameters
    ----------
    mesh : Mesh
        The surface (e.g. the CAD). Its vertices are copied: later changes to
        the mesh do not affect the query.
    vertices : ndarray, shape (n, 3), optional
        Use these vertex positions with ``mesh.faces`` instead of ``mesh.vertices``.
    k : int
        Minimum first-pass candidates, from the bucket holding most
        triangles, for points farther from the surface than that bucket's
        largest triangle radius (speed only: raise it when most points are
        far; points near the surface do not use it).
    """

    def __init__(self, mesh: Mesh, vertices: Optional[np.ndarray] = None, k: int = 8) -> None:
        v = np.array(mesh.vertices if vertices is None else vertices, dtype=np.float64)
        f = mesh.faces
        if len(f) == 0:
            raise InputError(f"mesh {mesh.name or '(unnamed)'} has no triangles: a surface query needs some; "
                             "check the file")
        self.faces = f
        self.a, self.b, self.c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        if not (np.isfinite(self.a).all() and np.isfinite(self.b).all() and np.isfinite(self.c).all()):
            raise InputError(f"mesh {mesh.name or '(unnamed)'} has non-finite vertex coordinates (NaN or "
                             "infinite): fix or re-export the file")
        self.k = int(min(k, len(f)))
        self._v = v
        self._face_normals: Optional[np.ndarray] = None  # computed on first use (hausdorff never needs them)
        self._build()

    @property
    def face_normals(self) -> np.ndarray:
        """Unit face normals, shape (m, 3) (:meth:`Mesh.face_normals` of the query's vertices)."""
        if self._face_normals is None:
            self._face_normals = Mesh(self._v, self.faces).face_normals()
        return self._face_normals

    @face_normals.setter
    def face_normals(self, value: np.ndarray) -> None:
        self._face_normals = value

    def _build(self) -> None:
        T = _frames(self.a, self.b, self.c)
        # Smallest enclosing sphere, in the frame: the midpoint of the longest
        # edge if the angle at C is not acute, else the circumcentre.
        L, cx, cy = T[_L], T[_CX], T[_CY]
        acute = cy * cy > cx * (L - cx)
        with np.errstate(divide="ignore", invalid="ignore"):
            y0 = np.where(acute, (cy * cy - cx * (L - cx)) / (2.0 * cy), 0.0)
        x0 = 0.5 * L
        sx = T[_OX] + x0 * T[_E1X] + y0 * T[_E2X]
        sy = T[_OY] + x0 * T[_E1Y] + y0 * T[_E2Y]
        sz = T[_OZ] + x0 * T[_E1Z] + y0 * T[_E2Z]
        r2 = np.zeros_like(L)
        for w in (self.a, self.b, self.c):  # measured to the real corners: a safe radius
            np.maximum(r2, (w[:, 0] - sx) ** 2 + (w[:, 1] - sy) ** 2 + (w[:, 2] - sz) ** 2, out=r2)
        r = np.sqrt(r2)
        r *= _R_SAFETY
        self._tab = T
        self._area = 0.5 * float(np.sum(L * cy))  # surface area, mm^2
        self._radius = r
        self._sx, self._sy, self._sz = sx, sy, sz
        # Buckets by radius, largest first: level j holds r in (r_top / 2**(j+1), r_top / 2**j].
        m = len(r)
        r_top = float(r.max())
        with np.errstate(divide="ignore"):
            level = np.floor(np.log2(r_top / r)) if r_top > 0 else np.zeros(m)
        level = np.minimum(np.nan_to_num(level, posinf=1100.0), 1100.0).astype(np.int64)
        counts = np.bincount(level)
        bucket_of_level = np.zeros(len(counts), dtype=np.int64)
        nb, done = 0, 0
        for j, cnt in enumerate(counts.tolist()):
            bucket_of_level[j] = nb
            done += cnt
            if cnt and nb < _MAX_BUCKETS - 1 and done < m and m - done >= _LUMP * m:
                nb += 1  # close this bucket: enough triangles are left for another
        centres = np.stack([sx, sy, sz], axis=1)
        if nb == 0:
            self._buckets = [_Bucket(np.arange(m), centres, r)]
        else:
            bid = bucket_of_level[level]
            order = np.argsort(bid, kind="stable")
            cuts = np.searchsorted(bid[order], np.arange(nb + 2))
            self._buckets = [_Bucket(order[s0:s1], centres, r) for s0, s1 in zip(cuts[:-1], cuts[1:]) if s1 > s0]
        self._main = int(np.argmax([b.n for b in self._buckets]))

    @property
    def centroids(self) -> np.ndarray:
        """Triangle centroids, shape (m, 3)."""
        return (self.a + self.b + self.c) / 3.0

    def _first_k(self, b: _Bucket) -> int:
        """First-pass k of a bucket for far points, calibrated on area-uniform sample points of the mesh.

        A sample point with ``c`` centres of the bucket within ``r_hi`` needs
        ``k = c + 1`` to be proven on the first pass; ``k`` minimises the
        expected cost (tree query ~ 1 + 0.3 k, escalation by 4). It depends
        only on the mesh.
        """
        if b.k0 is not None:
            return b.k0
        T = self._tab
        cum = np.cumsum(T[_L] * T[_CY])  # twice the areas
        s = min(_CALIBRATION_POINTS, len(cum))
        i = np.minimum(np.searchsorted(cum, (np.arange(s) + 0.5) / s * cum[-1]), len(cum) - 1)
        fx, fy = (T[_L, i] + T[_CX, i]) / 3.0, T[_CY, i] / 3.0  # centroids, in the frames
        pts = np.stack([T[_OX, i] + fx * T[_E1X, i] + fy * T[_E2X, i],
                        T[_OY, i] + fx * T[_E1Y, i] + fy * T[_E2Y, i],
                        T[_OZ, i] + fx * T[_E1Z, i] + fy * T[_E2Z, i]], axis=1)
        need = b.tree.query_ball_point(pts, b.r_hi, return_length=True) + 1
        best, best_cost = 1, np.inf
        for k0 in _K_CHOICES:
            k0 = min(k0, b.n)
            cost, kk = 1.0 + 0.3 * k0, k0
            while kk < b.n:
                frac = float(np.mean(need > kk))
                if frac == 0:
                    break
                kk = min(4 * kk, b.n)
                cost += frac * (1.0 + 0.3 * kk)
            if cost < best_cost:
                best, best_cost = k0, cost
        b.k0 = best
        return best

    # ------------------------------------------------------------------ queries
    def _pair_dist(self, P: tuple, rows: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """Exact distances of pairs (point rows, triangles), in cache-sized slices."""
        px, py, pz = P
        out = np.empty(len(rows))
        for s in range(0, len(rows), _PAIRS):
            r = rows[s:s + _PAIRS]
            out[s:s + _PAIRS] = _kernel(px[r], py[r], pz[r], self._tab[:, ids[s:s + _PAIRS]])[0]
        return out

    @staticmethod
    def _update(pt: np.ndarray, tri: np.ndarray, d: np.ndarray, best_d: np.ndarray, best_i: np.ndarray) -> None:
        """Keep, per point, a strictly better candidate (the first one on exact ties)."""
        better = d < best_d[pt]
        if not better.any():
            return
        pt, tri, d = pt[better], tri[better], d[better]
        np.minimum.at(best_d, pt, d)
        win = np.flatnonzero(d == best_d[pt])
        u, first = np.unique(pt[win], return_index=True)
        best_i[u] = tri[win[first]]

    def _test(self, P: tuple, pt: np.ndarray, tri: np.ndarray, best_d: np.ndarray, best_i: np.ndarray) -> None:
        """Sphere-bound screening of pairs, then exact distances of the survivors."""
        px, py, pz = P
        for s in range(0, len(pt), _SCREEN):
            a, t = pt[s:s + _SCREEN], tri[s:s + _SCREEN]
            lim = best_d[a] + self._radius[t]
            d2 = (px[a] - self._sx[t]) ** 2 + (py[a] - self._sy[t]) ** 2 + (pz[a] - self._sz[t]) ** 2
            keep = np.flatnonzero((d2 < lim * lim) & (t != best_i[a]))
            if len(keep):
                a, t = a[keep], t[keep]
                self._update(a, t, self._pair_dist(P, a, t), best_d, best_i)

    def _cell_level(self, code: np.ndarray, span: float, b: _Bucket, u: float) -> int:
        """Octree level of the cells for bucket ``b``: cheapest by a cost model.

        Cost = cells x (one ball query, ~_CELL_COST screened pairs) + points x
        expected candidates, with the bucket's mean centre density over the
        surface and a ball of radius ``0.87 h + u + r_hi`` (``h``: cell side,
        ``u``: the points' mean best distance).
        """
        if not (b.r_hi > 0 and self._area > 0):
            return 21
        base = int(np.clip(np.floor(np.log2(span / b.r_hi)), 0, 21))
        density = b.n / self._area
        best, best_cost = base, np.inf
        for level in range(max(0, base - 5), min(21, base + 2) + 1):
            pre = code >> np.uint64(3 * (21 - level))
            cells = 1 + int(np.count_nonzero(pre[1:] != pre[:-1]))
            h = span / 2.0**level
            cost = cells * _CELL_COST + len(code) * density * np.pi * (0.87 * h + u + b.r_hi) ** 2
            if cost < best_cost:
                best, best_cost = level, cost
        return best

    def _cells(self, P: tuple, code: np.ndarray, span: float, sub: np.ndarray, b: _Bucket,
               best_d: np.ndarray, best_i: np.ndarray) -> None:
        """Bucket ``b`` for points ``sub`` (best distance <= r_hi), one ball query per octree cell.

        A triangle of ``b`` can beat the best distance of a point of a cell
        only if its centre is within ``rho + U + r_hi`` of the cell centre
        (``rho``: cell radius, ``U``: the cell's largest best distance); the
        ball query returns all of them.
        """
        px, py, pz = P
        pre = code[sub] >> np.uint64(3 * (21 - self._cell_level(code[sub], span, b, float(np.mean(best_d[sub])))))
        starts = np.flatnonzero(np.r_[True, pre[1:] != pre[:-1]])
        g = np.diff(np.r_[starts, len(sub)])
        x, y, z = px[sub], py[sub], pz[sub]
        cx = 0.5 * (np.minimum.reduceat(x, starts) + np.maximum.reduceat(x, starts))
        cy = 0.5 * (np.minimum.reduceat(y, starts) + np.maximum.reduceat(y, starts))
        cz = 0.5 * (np.minimum.reduceat(z, starts) + np.maximum.reduceat(z, starts))
        cell = np.repeat(np.arange(len(starts)), g)
        rho = np.sqrt(np.maximum.reduceat((x - cx[cell]) ** 2 + (y - cy[cell]) ** 2 + (z - cz[cell]) ** 2, starts))
        rad = (rho + np.maximum.reduceat(best_d[sub], starts) + b.r_hi) * _R_SAFETY
        res = b.tree.query_ball_point(np.stack([cx, cy, cz], axis=1), rad, return_sorted=False)
        lens = np.fromiter(map(len, res), dtype=np.intp, count=len(res))
        flat = b.ids[np.fromiter(itertools.chain.from_iterable(res), dtype=np.intp, count=int(lens.sum()))]
        del res
        ccell = np.repeat(np.arange(len(starts)), lens)  # cell of each candidate
        # The same bound with the candidate's own radius (<= r_hi): drop it for the whole cell.
        lim = rad[ccell] - (b.r_hi - self._radius[flat])
        d2 = (cx[ccell] - self._sx[flat]) ** 2 + (cy[ccell] - self._sy[flat]) ** 2 + (cz[ccell] - self._sz[flat]) ** 2
        keep = d2 <= lim * lim
        flat, ccell = flat[keep], ccell[keep]
        cnt = g[ccell]  # pairs of each candidate: all points of its cell
        ends = np.cumsum(cnt)
        e0 = 0
        while e0 < len(flat):
            # Candidates e0 .. e1 - 1: at most about _SCREEN pairs (at least one candidate).
            base = int(ends[e0 - 1]) if e0 else 0
            e1 = max(e0 + 1, int(np.searchsorted(ends, base + _SCREEN, side="right")))
            c, n = ccell[e0:e1], cnt[e0:e1]
            local = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
            pt = sub[np.repeat(starts[c], n) + local]
            self._test(P, pt, np.repeat(flat[e0:e1], n), best_d, best_i)
            e0 = e1

    def _knn(self, P: tuple, sub: np.ndarray, b: _Bucket, k: int, best_d: np.ndarray, best_i: np.ndarray) -> None:
        """Bucket ``b`` for points ``sub`` far from the surface: k nearest centres, escalating."""
        px, py, pz = P
        todo = sub
        while len(todo):
            still = []
            step = max(1, _ANSWER // k)
            for s in range(0, len(todo), step):
                t = todo[s:s + step]
                dd, ii = b.tree.query(np.stack([px[t], py[t], pz[t]], axis=1), k=k)
                dd = dd.reshape(len(t), k)
                ii = b.ids[ii.reshape(len(t), k)]
                r, c = np.nonzero((dd - self._radius[ii] < best_d[t, None]) & (ii != best_i[t, None]))
                if len(r):
                    a, tri = t[r], ii[r, c]
                    self._update(a, tri, self._pair_dist(P, a, tri), best_d, best_i)
                # Unseen centres are beyond dd[:, -1]: their triangles beyond dd[:, -1] - r_hi.
                if k < b.n:
                    still.append(t[dd[:, -1] - b.r_hi < best_d[t]])
            todo = np.concatenate(still) if still else sub[:0]
            # All k nearest again next round, not ranks k+1 .. 4k: with
            # equidistant centres, separate queries may rank them differently.
            k = min(4 * k, b.n)

    def _block(self, P: tuple, code: np.ndarray, span: float) -> np.ndarray:
        """Closest triangle of each point of a block (Morton-sorted)."""
        px, py, pz = P
        q = len(px)
        rows = np.arange(q)
        main = self._buckets[self._main]
        # Seed: the triangle of the nearest centre of the main bucket, exactly.
        best_i = main.ids[main.tree.query(np.stack([px, py, pz], axis=1), k=1)[1].reshape(q)]
        best_d = self._pair_dist(P, rows, best_i)
        # The main bucket first: it usually holds the answer, which then prunes
        # the others. Points still far from a bucket are left to a second
        # round, when the other buckets may have brought them near.
        later = []
        for i in [self._main] + [j for j in range(len(self._buckets)) if j != self._main]:
            near = best_d <= self._buckets[i].r_hi
            if near.any():
                self._cells(P, code, span, rows[near], self._buckets[i], best_d, best_i)
            if not near.all():
                later.append((i, rows[~near]))
        if later:
            # Their seed was poor: offer them the nearest-centre triangle of every bucket.
            hard = np.unique(np.concatenate([sub for _, sub in later]))
            X = np.stack([px[hard], py[hard], pz[hard]], axis=1)
            for b in self._buckets:
                tri = b.ids[b.tree.query(X, k=1)[1].reshape(len(hard))]
                self._update(hard, tri, self._pair_dist(P, hard, tri), best_d, best_i)
        for i, sub in later:
            b = self._buckets[i]
            near = best_d[sub] <= b.r_hi
            if near.any():
                self._cells(P, code, span, sub[near], b, best_d, best_i)
            if not near.all():
                k0 = self._first_k(b)
                k0 = max(k0, min(self.k, b.n)) if i == self._main else k0
                self._knn(P, sub[~near], b, k0, best_d, best_i)
        return best_i

    def closest(self, points: np.ndarray) -> ClosestPoints:
        """Exact closest surface points.

        Parameters
        ----------
        points : ndarray, shape (q, 3)
            Finite query points (:class:`~bofr_core.errors.InputError`
            otherwise). Processed in blocks of 8192: memory stays bounded
            whatever ``q``.

        Returns
        -------
        ClosestPoints
            ``points`` bit-identical to :func:`closest_point_on_triangles` on
            the reported ``faces``; ``distance`` from the same computation
            (height over the plane and in-plane distance, within ~1e-15 of
            the coordinates' scale of ``|p - point|``).
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        q = len(p)
        dist = np.empty(q)
        cp = np.empty((q, 3))
        face = np.empty(q, dtype=np.int64)
        if q == 0:
            return ClosestPoints(dist, cp, face)
        order, code, span = _morton(p)
        for s in range(0, q, _BLOCK):
            idx = order[s:s + _BLOCK]
            P = (p[idx, 0], p[idx, 1], p[idx, 2])
            best = self._block(P, code[s:s + _BLOCK], span)
            # The winners again, with the same arithmetic as the selection.
            dist[idx], cp[idx, 0], cp[idx, 1], cp[idx, 2] = _kernel(*P, self._tab[:, best], points=True)
            face[idx] = best
        return ClosestPoints(dist, cp, face)

    def signed_distance(self, points: np.ndarray, normals: Optional[np.ndarray] = None) -> tuple[np.ndarray, ClosestPoints]:
        """Signed distance along the surface normal at the closest point.

        The sign is that of ``(p - closest) . n`` with ``n`` the normal of the
        closest triangle (or the supplied per-face ``normals``, shape (m, 3)),
        i.e. positive on the side the surface's normals point to.

        Returns
        -------
        signed : ndarray, shape (q,)
        closest : ClosestPoints
        """
        cpq = self.closest(points)
        n = (self.face_normals if normals is None else normals)[cpq.faces]
        s = np.einsum("ij,ij->i", np.asarray(points, dtype=np.float64).reshape(-1, 3) - cpq.points, n)
        sign = np.where(s < 0, -1.0, 1.0)
        return sign * cpq.distance, cpq
