"""Outliers and defect regions
============================

Rosner's generalised ESD many-outlier test on the signed deviations, and the
connected regions of the REG mesh made of the flagged vertices, with their
peak, area, extent and registration strain. See docs/measure.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy import special
from scipy.sparse.csgraph import connected_components

from ..errors import InputError
from ..mesh import Mesh


def _esd_critical_values(n: int, r: int, alpha: float) -> np.ndarray:
    """Rosner's critical values lambda_1..lambda_r, shape (r,)."""
    i = np.arange(1, r + 1, dtype=np.float64)
    p = 1.0 - alpha / (2.0 * (n - i + 1.0))
    t = special.stdtrit(n - i - 1.0, p)  # Student's t quantile (stats.t.ppf; scipy.stats costs 0.4 s to import)
    return (n - i) * t / np.sqrt((n - i - 1.0 + t**2) * (n - i + 1.0))


def generalized_esd(
    x: np.ndarray,
    *,
    alpha: float = 0.05,
    max_outliers: Optional[int] = None,
    max_outlier_fraction: float = 0.1,
) -> np.ndarray:
    """Generalised ESD many-outlier test (Rosner 1983), O(n log n).

    Parameters
    ----------
    x : ndarray, shape (n,)
        Samples (e.g. signed deviations, mm). Must be finite.
    alpha : float
        Significance level of the test (default 0.05).
    max_outliers : int, optional
        Upper bound ``r`` on the number of outliers; default
        ``floor(max_outlier_fraction * n)``. Clamped to ``n - 3``.
    max_outlier_fraction : float
        Used when ``max_outliers`` is None.

    Returns
    -------
    ndarray of int64, shape (k,)
        Indices into ``x`` of the ``k`` outliers, most extreme first.

    Notes
    -----
    Rosner's statistic ``R_i`` and critical value ``lambda_i`` at step ``i``;
    the number of outliers is the largest ``i`` with ``R_i > lambda_i``. One
    sort, then O(1) per step with running sums (docs/measure.md, "Outliers").
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    n = x.size
    if not np.all(np.isfinite(x)):
        bad = int(np.count_nonzero(~np.isfinite(x)))
        raise InputError(f"generalized_esd: {bad} of {n} samples are NaN or infinite; pass finite "
                         "deviations (drop or fill the missing ones first)")
    r = int(math.floor(max_outlier_fraction * n)) if max_outliers is None else int(max_outliers)
    r = min(r, n - 3)
    if r < 1:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(x, kind="stable")
    xs = x[order] - np.median(x)
    s1 = float(xs.sum())
    s2 = float(np.dot(xs, xs))
    lo, hi = 0, n - 1
    big_r = np.zeros(r)
    removed = np.empty(r, dtype=np.int64)
    steps = r
    for i in range(r):
        m = hi - lo + 1
        mean = s1 / m
        var = (s2 - s1 * mean) / (m - 1)
        d_lo = mean - xs[lo]
        d_hi = xs[hi] - mean
        if d_hi >= d_lo:
            j, dev = hi, d_hi
            hi -= 1
        else:
            j, dev = lo, d_lo
            lo += 1
        if var <= 0.0:  # all remaining samples equal: nothing more is extreme
            steps = i
            break
        big_r[i] = dev / math.sqrt(var)
        removed[i] = j
        s1 -= xs[j]
        s2 -= xs[j] * xs[j]
    if steps == 0:
        return np.zeros(0, dtype=np.int64)
    lam = _esd_critical_values(n, steps, alpha)
    above = np.nonzero(big_r[:steps] > lam)[0]
    k = int(above[-1]) + 1 if above.size else 0
    return order[removed[:k]].astype(np.int64)


@dataclass
class DefectRegion:
    """A connected region of outlier vertices.

    Attributes
    ----------
    id : int
        Index in :attr:`DefectReport.regions` (0-based, ordered by decreasing
        ``|peak_deviation|``), the value in :attr:`DefectReport.region_id`.
    vertices : ndarray of int64, shape (k,)
        REG vertex indices, ascending.
    size : int
        Number of vertices.
    area : float
        Sum of the vertices' areas (one third of adjacent triangles), mm^2.
    peak_deviation : float
        Signed deviation at the vertex of largest ``|deviation|``, mm.
    peak_vertex : int
        That vertex.
    mean_deviation : float
        Area-weighted mean signed deviation, mm.
    location : ndarray, shape (3,)
        Position of the peak vertex, mm.
    centroid : ndarray, shape (3,)
        Area-weighted centroid, mm.
    radius : float
        Largest distance of a region vertex from the centroid, mm.
    max_strain, mean_strain : float or None
        Registration strain over the region when per-vertex strain is given
        (a high strain hints at a registration artefact rather than a defect).
    """

    id: int
    vertices: np.ndarray
    size: int
    area: float
    peak_deviation: float
    peak_vertex: int
    mean_deviation: float
    location: np.ndarray
    centroid: np.ndarray
    radius: float
    max_strain: Optional[float] = None
    mean_strain: Optional[float] = None


def defect_regions(
    mesh: Mesh,
    flagged: np.ndarray,
    deviation: np.ndarray,
    *,
    min_size: int = 3,
    vertex_strain: Optional[np.ndarray] = None,
    vertices: Optional[np.ndarray] = None,
) -> tuple[list[DefectRegion], np.ndarray]:
    """Group flagged vertices into connected defect regions.

    Parameters
    ----------
    mesh : Mesh
        REG connectivity (and positions unless ``vertices`` is given).
    flagged : ndarray of bool, shape (n,)
        Outlier mask.
    deviation : ndarray, shape (n,)
        Signed deviations, mm.
    min_size : int
        Regions with fewer vertices are dropped (isolated noise spikes).
    vertex_strain : ndarray, shape (n,), optional
        Per-vertex registration strain, summarised per region.
    vertices : ndarray, shape (n, 3), optional
        Positions to use instead of ``mesh.vertices``.

    Returns
    -------
    regions : list of DefectRegion
        Ordered by decreasing ``|peak_deviation|`` (ties: lowest vertex index).
    region_id : ndarray of int64, shape (n,)
        Region of each vertex, -1 for none.
    """
    v = mesh.vertices if vertices is None else np.asarray(vertices, dtype=np.float64)
    flagged = np.asarray(flagged, dtype=bool)
    dev = np.asarray(deviation, dtype=np.float64)
    n = mesh.n_vertices
    region_id = np.full(n, -1, dtype=np.int64)
    idx = np.nonzero(flagged)[0]
    if idx.size == 0:
        return [], region_id
    sub = mesh.adjacency[idx][:, idx]
    n_comp, labels = connected_components(sub, directed=False)
    areas = mesh.vertex_areas(v)
    found = []
    for c in range(n_comp):
        vid = idx[labels == c]
        if vid.size < min_size:
            continue
        a = areas[vid]
        wsum = a.sum()
        w = a / wsum if wsum > 0 else np.full(vid.size, 1.0 / vid.size)
        pk = int(vid[np.argmax(np.abs(dev[vid]))])
        cen = (v[vid] * w[:, None]).sum(axis=0)
        reg = DefectRegion(
            id=-1,
            vertices=vid,
            size=int(vid.size),
            area=float(wsum),
            peak_deviation=float(dev[pk]),
            peak_vertex=pk,
            mean_deviation=float(np.dot(w, dev[vid])),
            location=v[pk].copy(),
            centroid=cen,
            radius=float(np.linalg.norm(v[vid] - cen, axis=1).max()),
        )
        if vertex_strain is not None:
            s = np.asarray(vertex_strain, dtype=np.float64)[vid]
            reg.max_strain, reg.mean_strain = float(s.max()), float(s.mean())
        found.append(reg)
    found.sort(key=lambda r: (-abs(r.peak_deviation), int(r.vertices[0])))
    for i, r in enumerate(found):
        r.id = i
        region_id[r.vertices] = i
    return found, region_id
