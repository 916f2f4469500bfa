"""Small geometry
==============

Vector helpers shared by the core: row-normalised vectors, closest points on
line segments (paired, brute force and KD-tree pruned), least-squares plane
frames and closed-polyline measures. Plain numpy, millimetres, deterministic.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
from scipy.spatial import cKDTree


def unit(v: np.ndarray) -> np.ndarray:
    """Row-normalised copy of ``v``, shape (..., 3) (zero rows stay zero)."""
    ln = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, ln, out=np.zeros_like(v, dtype=np.float64), where=ln > 0)


def closest_on_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of segments ``[a, b]`` to ``p``, pair by pair.

    Parameters
    ----------
    p, a, b : ndarray, shape (..., 3)
        Points and segment ends, broadcast against each other.

    Returns
    -------
    points : ndarray, shape (..., 3)
        Closest point of each segment.
    t : ndarray, shape (...)
        Its segment parameter in [0, 1] (0 for a zero-length segment).
    """
    ab = b - a
    l2 = np.einsum("...j,...j->...", ab, ab)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(l2 > 0, np.einsum("...j,...j->...", p - a, ab) / l2, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return a + ab * t[..., None], t


def nearest_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact nearest of all segments ``[a_j, b_j]`` to each point (brute force, chunked).

    For a few thousand segments; see :func:`closest_on_segments` for many.

    Parameters
    ----------
    p : ndarray, shape (q, 3)
    a, b : ndarray, shape (s, 3)
        Segment ends.

    Returns
    -------
    segment : ndarray of int64, shape (q,)
        Nearest segment (the lowest index among ties).
    t : ndarray, shape (q,)
        Parameter of the closest point on it, in [0, 1].
    """
    ab = b - a
    l2 = np.einsum("ij,ij->i", ab, ab)
    l2 = np.where(l2 > 0, l2, 1.0)
    seg = np.empty(len(p), dtype=np.int64)
    tt = np.empty(len(p))
    chunk = max(1, 2_000_000 // max(len(a), 1))  # bounds the (chunk, s, 3) temporaries
    for s in range(0, len(p), chunk):
        ap = p[s : s + chunk, None, :] - a[None]
        t = np.clip(np.einsum("ijk,jk->ij", ap, ab) / l2, 0.0, 1.0)
        d2 = np.einsum("ijk,ijk->ij", ap - t[..., None] * ab, ap - t[..., None] * ab)
        j = np.argmin(d2, axis=1)
        seg[s : s + chunk] = j
        tt[s : s + chunk] = t[np.arange(len(j)), j]
    return seg, tt


def closest_on_segments(
    p: np.ndarray,
    s0: np.ndarray,
    s1: np.ndarray,
    tree: Optional[cKDTree] = None,
    half_max: Optional[float] = None,
    k: int = 8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact closest points on a large set of line segments (KD-tree pruned).

    Each point tries the ``k`` segments with the nearest mid-points; the answer
    is proven once its distance is at most the ``k``-th mid-point distance
    minus ``half_max`` (no farther segment can come closer), else ``k`` grows
    fourfold for the unproven points.

    Parameters
    ----------
    p : ndarray, shape (q, 3)
        Query points.
    s0, s1 : ndarray, shape (s, 3)
        Segment end points.
    tree : cKDTree, optional
        KD-tree of the segment mid-points (built when None).
    half_max : float, optional
        Largest half segment length (computed when None).
    k : int
        Initial number of candidate segments per point.

    Returns
    -------
    distance : ndarray, shape (q,)
    points : ndarray, shape (q, 3)
    segment : ndarray of int64, shape (q,)
    """
    if tree is None:
        tree = cKDTree(0.5 * (s0 + s1))
    if half_max is None:
        half_max = float(0.5 * np.linalg.norm(s1 - s0, axis=1).max()) if len(s0) else 0.0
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
        pp = p[todo][:, None, :]
        cp, _ = closest_on_segment(pp, s0[ik], s1[ik])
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


def plane_frame(
    points: np.ndarray, ref_normal: Optional[np.ndarray] = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares plane of points as an orthonormal right-handed frame.

    Parameters
    ----------
    points : ndarray, shape (k, 3)
    ref_normal : ndarray, shape (3,), optional
        The normal is flipped to agree with it.

    Returns
    -------
    origin, u, v, normal : ndarray, shape (3,)
        Centroid, two in-plane axes and the unit normal.
    """
    o = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - o, full_matrices=False)
    n = vt[2]
    if ref_normal is not None and np.dot(n, ref_normal) < 0:
        n = -n
    e = np.eye(3)[int(np.argmin(np.abs(n)))]  # the axis least aligned with n
    u = unit(e - np.dot(e, n) * n)
    v = np.cross(n, u)
    return o, u, v, n


def loop_perimeter(v: np.ndarray, loop: np.ndarray) -> float:
    """Perimeter of the closed polyline ``v[loop]``, mm."""
    p = v[loop]
    return float(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum())


def loop_centroid(v: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """Length-weighted centroid of the closed polyline ``v[loop]``, shape (3,).

    Weighting by segment length makes it independent of how unevenly the loop
    is sampled (a raw vertex mean is not).
    """
    p = v[loop]
    q = np.roll(p, -1, axis=0)
    w = np.linalg.norm(q - p, axis=1)
    if w.sum() <= 0:
        return p.mean(axis=0)
    return ((p + q) * 0.5 * w[:, None]).sum(axis=0) / w.sum()
