"""Sampling
========

Deterministic, spatially even samples of a surface with area bookkeeping
(voxel representatives), and the area-weighted median.
"""
from __future__ import annotations

import numpy as np

from ..mesh import Mesh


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


def sheet_sample(mesh: Mesh, v_area: np.ndarray, n_interior: int, n_contour: int) -> tuple[np.ndarray, np.ndarray]:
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
    bnd = mesh.boundary_vertices
    # Vertices no triangle uses (zero area) stand for no surface: leave them out.
    interior = np.setdiff1d(np.flatnonzero(v_area > 0), bnd)
    ii, wi = voxel_subsample(mesh.vertices[interior], v_area[interior], n_interior)
    if len(bnd):
        bi, wb = voxel_subsample(mesh.vertices[bnd], v_area[bnd], n_contour)
    else:
        bi, wb = np.zeros(0, dtype=np.int64), np.zeros(0)
    return np.concatenate([interior[ii], bnd[bi]]), np.concatenate([wi, wb])


def weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    """Weighted median of ``x`` (k,) with weights ``w`` (k,); 0 for no values."""
    if len(x) == 0:
        return 0.0
    o = np.argsort(x, kind="stable")
    cw = np.cumsum(w[o])
    if cw[-1] <= 0:
        return float(np.median(x))
    return float(x[o][np.searchsorted(cw, 0.5 * cw[-1])])
