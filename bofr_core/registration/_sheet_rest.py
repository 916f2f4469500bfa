"""Thin-sheet rest metric of an elastic free state
===============================================

The membrane rest strain of ``rest_metric="auto"`` / ``"normal"``
(:class:`~.sheet.SheetRegistrar`). On a doubly curved nominal (measured by
:func:`curvedness`) the free state is taken to be the nominal moved along its
normals with its outer contour in place (the rigid position of a free state
is not in the data): the rest strain is that of the scan moved back along
the CAD's normals by the smooth, robust fit of its offsets, fitted once more
by smooth strain fields, so dents and noise keep the scan's own metric. On a
developable nominal the weight is 0 and nothing changes. The hypothesis, its
gauge and what was measured: docs/registration-sheet.md, "Elastic free states".
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import closest_on_segments
from ..mesh import Mesh
from ..simplify import barycentric
from ._cpd_common import _blas_threads
from ._sheet_terms import _polar_2

if TYPE_CHECKING:
    from ._sheet_model import SheetModel

_SQRT2 = np.sqrt(2.0)

#: Doubly-curvedness ``k D`` (``k = sqrt|K|`` of the nominal, ``D`` its diameter) below which the
#: free state is taken to be isometric (weight 0) and above which it is taken to be a normal
#: displacement (weight 1); linear in between. Case C's cylinder measures 4.3e-4, the R 2500 mm
#: sphere and saddle 0.24 (docs/registration-sheet.md).
CURVED_LOW, CURVED_HIGH = 0.02, 0.06


@dataclass(frozen=True)
class NormalRest:
    """The rest strain of the normal-displacement hypothesis and how it was obtained.

    ``strain`` (m, 3) rows ``(e11, e22, sqrt2 e12)`` in each scan triangle's
    rest frame, already multiplied by ``weight``; ``None`` when ``weight`` is 0.
    """

    strain: "np.ndarray | None"
    vertices: "np.ndarray | None"  # (n, 3) the rest scan moved back by ``weight`` x its smooth sag; None at weight 0
    weight: float  # in [0, 1]: how far the nominal metric replaces the scan's
    curvedness: float  # k D of the nominal (dimensionless)
    gauge_mm: float  # the scan was moved by -gauge_mm along the mean CAD normal
    fit_rms: float  # RMS of the moved scan's strain about its smooth fit (robust weights), strain
    strain_rms: float  # area-weighted RMS of the (weighted) rest strain

    def summary(self) -> dict:
        return dict(weight=self.weight, curvedness=self.curvedness, gauge_mm=self.gauge_mm,
                    fit_rms=self.fit_rms, strain_rms=self.strain_rms)


_CURVEDNESS: dict[tuple, float] = {}  # (vertices digest, samples) -> curvedness: one CAD, several prepares


def curvedness(cad: Mesh, samples: int = 400) -> float:
    """How doubly curved the nominal is: ``sqrt(|median K|) * D`` (dimensionless).

    ``K`` is the Gaussian curvature of local quartic fits (height over the
    tangent plane, radius six median CAD edges, at least 20 neighbours) at up
    to ``samples`` evenly indexed CAD vertices, ``D`` the diagonal of the
    CAD's bounding box. 0 for a flat or cylindrical nominal
    (a developable surface has K = 0), ``D / R`` for a sphere or a saddle of
    radius ``R``.
    """
    v = cad.vertices
    # The search's prepare and the refinement's see the same CAD: the 400 local fits once (0.2-0.3 s).
    key = (hashlib.sha1(np.ascontiguousarray(v, dtype=np.float64).tobytes()).digest(),
           hashlib.sha1(np.ascontiguousarray(cad.faces).tobytes()).digest(), int(samples))
    if key not in _CURVEDNESS:
        if len(_CURVEDNESS) > 8:
            _CURVEDNESS.clear()
        _CURVEDNESS[key] = _curvedness(cad, samples)
    return _CURVEDNESS[key]


def _curvedness(cad: Mesh, samples: int) -> float:
    ks = _gaussian_curvatures(cad, samples)
    if not ks:
        return 0.0
    v = cad.vertices
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    return float(np.sqrt(abs(float(np.median(ks)))) * diag)


def _gaussian_curvatures(cad: Mesh, samples: int) -> list[float]:
    """Gaussian curvature of the local quartic fit at each sampled CAD vertex with 20 neighbours or more.

    One ball query for all the samples, and their frames and the quartic's
    columns computed for all at once: elementwise, so every sample gets the
    bits a one-sample computation gives (before issue 11: one sample at a
    time, 0.11 s of the search's prepare); the projections and the fits stay
    one sample at a time (BLAS and LAPACK calls of each sample's size).
    """
    v = cad.vertices
    n = len(v)
    nrm = cad.vertex_normals()
    h = float(np.median(cad.edge_lengths()))
    picks = np.unique(np.linspace(0, n - 1, min(samples, n)).astype(np.int64))
    balls = cKDTree(v).query_ball_point(v[picks], 6.0 * h)
    kept = [(i, np.sort(idx)) for i, idx in zip(picks.tolist(), balls) if len(idx) >= 20]
    if not kept:
        return []
    centre = np.array([i for i, _ in kept], dtype=np.int64)
    lens = np.array([len(idx) for _, idx in kept], dtype=np.int64)
    d_all = v[np.concatenate([idx for _, idx in kept])] - v[np.repeat(centre, lens)]
    nz = nrm[centre]
    axis = np.where((np.abs(nz[:, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    a = np.cross(nz, axis)
    for k in range(len(a)):
        a[k] /= np.linalg.norm(a[k])
    b = np.cross(nz, a)
    ends = np.cumsum(lens)
    xyz = np.empty((len(d_all), 3))
    for k, (s0, s1) in enumerate(zip(ends - lens, ends)):
        d = d_all[s0:s1]
        xyz[s0:s1, 0], xyz[s0:s1, 1], xyz[s0:s1, 2] = d @ a[k], d @ b[k], d @ nz[k]
    x, y = xyz[:, 0], xyz[:, 1]
    # Quartic, not quadratic: the higher terms of a cylinder (x^4 / 8 R^3) would leak into the y^2 one.
    A_all = np.stack([x ** i * y ** j for i in range(5) for j in range(5 - i)], 1)
    ks = []
    for s0, s1 in zip(ends - lens, ends):
        c = np.linalg.lstsq(A_all[s0:s1], xyz[s0:s1, 2], rcond=None)[0]
        hxx, hxy, hyy = 2.0 * c[9], c[6], 2.0 * c[2]  # columns x^2, x y, y^2 of the (i, j) order above
        ks.append(hxx * hyy - hxy * hxy)
    return ks


def curved_weight(kd: float) -> float:
    """Weight in [0, 1] of the nominal metric for a nominal of doubly-curvedness ``kd``."""
    return float(np.clip((kd - CURVED_LOW) / (CURVED_HIGH - CURVED_LOW), 0.0, 1.0))


def strain_rows(G: np.ndarray, faces: np.ndarray, x: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Membrane strain rows (m, 3) of positions ``x`` relative to the rest frames (hat gradients ``G``)."""
    F = np.einsum("maj,mak->mjk", x[faces], G)
    _, S = _polar_2(F)
    r = np.stack([S[:, 0, 0] - 1.0, S[:, 1, 1] - 1.0, _SQRT2 * S[:, 0, 1]], axis=1)
    r[~ok] = 0.0
    return r


def _principal_coords(p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Coordinates (k, 2) of points ``p`` in their (``w``-weighted) principal plane, scaled to unit RMS."""
    mean = np.einsum("i,ij->j", w, p) / w.sum()
    _, _, vt = np.linalg.svd((p - mean) * np.sqrt(w)[:, None], full_matrices=False)
    uv = (p - mean) @ vt[:2].T
    return uv / max(float(np.sqrt(np.einsum("i,ij->", w, uv * uv) / w.sum())), 1e-300)


def robust_height_fit(uv: np.ndarray, h: np.ndarray, w: np.ndarray, degree: int, floor: float,
                      iterations: int = 8) -> np.ndarray:
    """Smooth part (k,) of heights ``h`` over ``uv`` (k, 2): polynomial of ``degree``, robust weights.

    ``w``-weighted least squares, reweighted ``iterations`` times with Cauchy
    weights (scale 3 x the median absolute residual, at least ``floor``), so
    that dents (a few hundred micrometres over a few centimetres) do not
    enter the fit of the sag (millimetres over the part).
    """
    A = np.stack([uv[:, 0] ** i * uv[:, 1] ** j for i in range(degree + 1) for j in range(degree + 1 - i)], 1)
    rw = np.ones(len(h))
    fit = np.zeros_like(h)
    for _ in range(iterations):
        sw = np.sqrt(w * rw)
        c = np.linalg.lstsq(A * sw[:, None], h * sw, rcond=None)[0]
        fit = A @ c
        res = np.abs(h - fit)
        s = max(3.0 * float(np.median(res)), floor)
        rw = 1.0 / (1.0 + (res / s) ** 2)
    return fit


def _contour_vertices(scan: Mesh, cad: Mesh, reach: float) -> np.ndarray:
    """Scan boundary vertices within ``reach`` mm of the CAD's outer contour (its longest boundary loop).

    Not the holes (the sag is not zero there) nor the edges of occluded
    patches; if none is that close, the scan's longest boundary loop, and
    every vertex for a scan with no boundary.
    """
    bnd = np.unique(scan.boundary_edges.ravel()) if len(scan.boundary_edges) else np.zeros(0, np.int64)
    cad_loops = cad.boundary_loops
    if bnd.size and cad_loops:
        loop = cad_loops[0]
        s0, s1 = cad.vertices[loop], cad.vertices[np.roll(loop, -1)]
        d, _, _ = closest_on_segments(scan.vertices[bnd], s0, s1)
        near = bnd[d <= reach]
        if near.size:
            return near
    loops = scan.boundary_loops if bnd.size else []
    return loops[0] if loops else np.arange(scan.n_vertices)


def sag_strain(model: "SheetModel", degree: int = 6, floor: float = 1e-3) -> tuple[np.ndarray, np.ndarray, float]:
    """Strain rows (m, 3) of the rest scan moved back along the CAD's normals by its smooth sag, the moved
    vertices (n, 3) and the gauge (mm).

    The scan is first moved by ``-gauge`` along the area-weighted mean CAD
    normal, ``gauge`` the median normal offset of its outer contour (its
    boundary vertices near the CAD's outer contour, :func:`_contour_vertices`):
    a rigid translation along the normal changes the projection's strain by
    about ``gauge / R`` and the
    data cannot tell it from a membrane strain, so the contour, where a
    sagging part is held, is taken to be in place. Each vertex is then moved
    by ``-s`` along the CAD's interpolated (smooth) normal at its closest
    point, ``s`` the robust smooth fit (:func:`robust_height_fit`) of the
    offsets from the CAD: the smooth part of the projection along the
    normals, while the dents and the noise stay on the moved scan, so they
    keep the scan's metric.
    """
    scan, cad, query = model.scan, model.cad, model.cad_query
    p = scan.vertices
    q = query.closest(p)
    off = np.einsum("ij,ij->i", p - q.points, model.cad_normals[q.faces])
    gauge = float(np.median(off[_contour_vertices(scan, cad, 3.0 * model.spacing)]))
    mean_n = np.einsum("i,ij->j", model.vertex_area, model.cad_normals[q.faces])
    mean_n /= max(float(np.linalg.norm(mean_n)), 1e-300)
    p1 = p - gauge * mean_n
    q = query.closest(p1)
    off = np.einsum("ij,ij->i", p1 - q.points, model.cad_normals[q.faces])
    tri = cad.faces[q.faces]
    vn = cad.vertex_normals()
    bary = barycentric(q.points, *(cad.vertices[tri[:, k]] for k in range(3)))
    nrm = np.einsum("ik,ikj->ij", bary, vn[tri])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    sag = robust_height_fit(_principal_coords(p1, model.vertex_area), off, model.vertex_area, degree, floor)
    moved = p1 - sag[:, None] * nrm
    return strain_rows(model.G, scan.faces, moved, model.tri_ok), moved, gauge


def robust_smooth_fit(model: "SheetModel", r: np.ndarray, degree: int, iterations: int = 6) -> tuple[np.ndarray,
                                                                                                      float]:
    """The smooth part (m, 3) of strain rows ``r``: polynomial fields of ``degree``, robust weights.

    Area-weighted least squares on :meth:`SheetModel.strain_space
    <._sheet_model.SheetModel.strain_space>`, reweighted ``iterations``
    times with Cauchy weights of each triangle's residual norm (scale 3 x
    their weighted median, floored at 1e-7), so that a dent's or a defect's
    local strain does not enter the fit. Returns the fit and the weighted RMS
    residual.
    """
    psi = model.strain_space(degree)  # (m, 3, q)
    a = model.tri_area
    w = np.ones(len(a))
    fit = np.zeros_like(r)
    res = np.linalg.norm(r, axis=1)
    flat = psi.reshape(-1, psi.shape[2])  # rows (m * 3, q): BLAS, not einsum
    for _ in range(iterations):
        aw = np.repeat(a * w, 3)
        # Normal equations: the fields are orthonormal for the unweighted areas, well conditioned.
        c = np.linalg.solve(flat.T @ (aw[:, None] * flat), flat.T @ (aw * r.ravel()))
        fit = (flat @ c).reshape(r.shape)
        res = np.linalg.norm(r - fit, axis=1)
        order = np.argsort(res, kind="stable")
        cw = np.cumsum(a[order])
        med = float(res[order][np.searchsorted(cw, 0.5 * cw[-1])])
        s = max(3.0 * med, 1e-7)
        w = 1.0 / (1.0 + (res / s) ** 2)
    rms = float(np.sqrt(np.dot(a * w, res * res) / max(float(np.dot(a, w)), 1e-300)))
    return fit, rms


def normal_rest(model: "SheetModel", degree: int, weight: "float | None" = None) -> NormalRest:
    """The rest strain of the normal-displacement hypothesis, weighted by the nominal's double curvature.

    ``weight`` None: :func:`curved_weight` of :func:`curvedness` (0 on a
    developable nominal, where the free state is taken to be isometric and
    the scan's metric is kept bit for bit); otherwise that weight.
    """
    # Small dense fits: one BLAS thread (several processes share the cores; also the same bits everywhere).
    with _blas_threads(1):
        kd = curvedness(model.cad)
        wgt = curved_weight(kd) if weight is None else float(weight)
        if wgt <= 0.0:
            return NormalRest(None, None, 0.0, kd, 0.0, 0.0, 0.0)
        r, moved, gauge = sag_strain(model)
        fit, rms = robust_smooth_fit(model, r, degree)
    e0 = wgt * fit
    a = model.tri_area
    srms = float(np.sqrt(np.dot(a, np.einsum("mr,mr->m", e0, e0)) / max(float(a.sum()), 1e-300)))
    p = model.scan.vertices
    return NormalRest(e0, p + wgt * (moved - p), wgt, kd, gauge, rms, srms)
