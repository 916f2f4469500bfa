"""Criteria
========

The BOFR objectives, exactly as the paper defines them:

* :func:`hausdorff` -- two-way vertex-to-triangle Hausdorff distance REG <-> CAD
  (Eq. 1-2), with exact point-to-triangle distances in both directions; the
  CAD -> REG direction over the CAD the scan covers (not beyond the rims of
  occlusions and exclusions: :mod:`bofr_core.measure.coverage`).
* :func:`stretch` -- BOFR-1's stretch (Eq. 3-4): per vertex, the absolute change
  of the mean length of its edges, SCAN -> REG; the norm over vertices.
* :func:`strain` -- BOFR-2's strain (Eq. 5-6): per vertex, the largest relative
  change of the lengths of its edges, SCAN -> REG; the norm over vertices.
* :func:`qos` -- quality of superposition (Eq. 7): percent of REG vertices
  farther than the scanner noise from the CAD surface.

And one that is not the paper's, the thin-sheet method's first objective:

* :func:`robust_fit` -- RMS of the two-way vertex-to-surface distances left
  once the generalised ESD test has removed the outliers (the defects): how
  well the registration fits where the part is good, which the defects do
  not pin as they pin the Hausdorff distance (README, "The method").

"The norm over vertices" (Eq. 4 and 6) is ``sqrt(sum(delta**2) / (n - 1))``:
an RMS with Bessel's ``n - 1``, as the paper writes it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .measure.coverage import Coverage, cad_coverage
from .measure.outliers import generalized_esd
from .mesh import Mesh
from .proximity import SurfaceQuery

DEFAULT_NOISE_MM = 0.025
"""Scanner noise of the paper's Creaform MetraScan, the QoS threshold (mm)."""


@dataclass
class HausdorffResult:
    """Two-way Hausdorff distance and its per-vertex parts.

    Attributes
    ----------
    value : float
        ``max(forward, backward)`` (Eq. 2), mm.
    forward : float
        ``h(RV, CT)``: largest distance of a REG vertex to the CAD triangles (Eq. 1).
    backward : float
        ``h(CV, RT)``: largest distance of a covered CAD vertex to the REG triangles.
    reg_to_cad : ndarray, shape (n_reg,)
        Distance of every REG vertex to the CAD surface, mm.
    cad_to_reg : ndarray, shape (n_cad,)
        Distance of every CAD vertex to the REG surface, mm (covered or not).
    covered : ndarray of bool, shape (n_cad,), optional
        CAD vertices the scan covers (:func:`bofr_core.measure.coverage.cad_coverage`);
        None: all.
    coverage : float
        Covered share of the CAD's area.
    """

    value: float
    forward: float
    backward: float
    reg_to_cad: np.ndarray
    cad_to_reg: np.ndarray
    covered: Optional[np.ndarray] = None
    coverage: float = 1.0

    @property
    def covered_cad_to_reg(self) -> np.ndarray:
        """``cad_to_reg`` of the covered CAD vertices (the array itself when all are)."""
        return self.cad_to_reg if self.covered is None else self.cad_to_reg[self.covered]


def hausdorff(
    reg: Mesh,
    cad: Mesh,
    *,
    reg_vertices: Optional[np.ndarray] = None,
    cad_query: Optional[SurfaceQuery] = None,
    noise: float = DEFAULT_NOISE_MM,
    covered_only: bool = True,
) -> HausdorffResult:
    """Two-way vertex-to-triangle Hausdorff distance (paper Eq. 1-2), CAD -> REG over the covered CAD.

    Parameters
    ----------
    reg : Mesh
        The registered scan (its faces are used for the CAD -> REG direction).
    cad : Mesh
        The nominal CAD mesh.
    reg_vertices : ndarray, shape (n_reg, 3), optional
        Registered positions to use instead of ``reg.vertices`` (saves a copy
        inside a parameter search).
    cad_query : SurfaceQuery, optional
        A prebuilt query on the CAD, reused across calls.
    noise : float
        Scanner noise, mm: a CAD vertex within a few noise levels of REG is covered.
    covered_only : bool
        Measure CAD -> REG over the covered CAD vertices only (default); False:
        over every CAD vertex, the paper's Eq. 1-2 as written.

    Returns
    -------
    HausdorffResult

    Notes
    -----
    The CAD under an occluded or excluded patch of the scan has no scan to be
    measured against: its distance to REG is the patch's size, not a
    deviation of the part. A scan without cuts in its boundary (every
    boundary edge the part's own edge) covers every CAD vertex, and the value
    is Eq. 2's (docs/measure.md, "Coverage").
    """
    rv = reg.vertices if reg_vertices is None else np.asarray(reg_vertices, dtype=np.float64)
    cq = cad_query if cad_query is not None else SurfaceQuery(cad)
    fwd = cq.closest(rv).distance
    back = SurfaceQuery(reg, vertices=rv).closest(cad.vertices)
    bwd = back.distance
    cov = (cad_coverage(reg, cad, back, vertices=rv, noise=noise) if covered_only
           else Coverage.full(cad.n_vertices))
    if cov.covered.all():
        f, b = float(fwd.max()), float(bwd.max())
        return HausdorffResult(max(f, b), f, b, fwd, bwd)
    f = float(fwd.max())
    b = float(bwd[cov.covered].max()) if cov.covered.any() else 0.0
    return HausdorffResult(max(f, b), f, b, fwd, bwd, cov.covered, cov.fraction)


def _vertex_norm(delta: np.ndarray) -> float:
    """``sqrt(sum(delta**2) / (n - 1))`` (paper Eq. 4 and 6)."""
    n = len(delta)
    return float(np.sqrt(np.sum(delta**2) / max(n - 1, 1)))


def per_vertex_strain(mesh: Mesh, scan_vertices: np.ndarray, reg_vertices: np.ndarray) -> np.ndarray:
    """Largest relative edge-length change at each vertex (paper Eq. 5).

    Parameters
    ----------
    mesh : Mesh
        Connectivity shared by SCAN and REG.
    scan_vertices, reg_vertices : ndarray, shape (n, 3)
        Vertex positions before and after registration, mm.

    Returns
    -------
    ndarray, shape (n,)
        ``max_j |D_R,ij - D_S,ij| / D_S,ij`` over the edges j at vertex i
        (engineering strain, dimensionless); 0 for isolated vertices.
    """
    e = mesh.edges
    ds = mesh.edge_lengths(scan_vertices)
    dr = mesh.edge_lengths(reg_vertices)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(ds > 0, np.abs(dr - ds) / ds, 0.0)
    out = np.zeros(len(scan_vertices))
    np.maximum.at(out, e[:, 0], rel)
    np.maximum.at(out, e[:, 1], rel)
    return out


def per_vertex_stretch(mesh: Mesh, scan_vertices: np.ndarray, reg_vertices: np.ndarray) -> np.ndarray:
    """Absolute change of each vertex's mean edge length (paper Eq. 3), mm.

    Returns
    -------
    ndarray, shape (n,)
        ``|mean_j D_R,ij - mean_j D_S,ij|``; 0 for isolated vertices.
    """
    e = mesh.edges
    diff = mesh.edge_lengths(reg_vertices) - mesh.edge_lengths(scan_vertices)
    n = len(scan_vertices)
    total = np.bincount(e[:, 0], diff, n) + np.bincount(e[:, 1], diff, n)
    count = np.bincount(e[:, 0], None, n) + np.bincount(e[:, 1], None, n)
    return np.abs(np.divide(total, count, out=np.zeros(n), where=count > 0))


def strain(mesh: Mesh, scan_vertices: np.ndarray, reg_vertices: np.ndarray) -> float:
    """BOFR-2 strain criterion ``Delta_ST`` (paper Eq. 6), dimensionless."""
    return _vertex_norm(per_vertex_strain(mesh, scan_vertices, reg_vertices))


def stretch(mesh: Mesh, scan_vertices: np.ndarray, reg_vertices: np.ndarray) -> float:
    """BOFR-1 stretch criterion ``Delta_SC`` (paper Eq. 4), mm."""
    return _vertex_norm(per_vertex_stretch(mesh, scan_vertices, reg_vertices))


def robust_fit(reg_to_cad: np.ndarray, cad_to_reg: np.ndarray, *, alpha: float = 0.05,
               max_outlier_fraction: float = 0.1) -> float:
    """Robust two-way fit distance, mm: RMS of the distances that are not outliers.

    The two-way distances (every REG vertex to the CAD surface, every CAD
    vertex to the REG surface, as in the Hausdorff distance) are pooled; the
    generalised ESD test (:func:`bofr_core.measure.generalized_esd`, the
    defect test's, same ``alpha`` and outlier fraction) removes their
    outliers -- dents, shifted holes and contour zones, which no
    registration should pull in -- and the RMS of the rest is returned.

    Parameters
    ----------
    reg_to_cad : ndarray, shape (n_reg,)
        Distance of every REG vertex to the CAD surface, mm.
    cad_to_reg : ndarray, shape (n_cad,)
        Distance of every CAD vertex to the REG surface, mm.
    alpha, max_outlier_fraction : float
        Of the ESD test.

    Returns
    -------
    float
        mm; NaN when there are no distances.
    """
    d = np.concatenate([np.asarray(reg_to_cad, dtype=np.float64).ravel(),
                        np.asarray(cad_to_reg, dtype=np.float64).ravel()])
    if d.size == 0:
        return float("nan")
    keep = np.ones(d.size, dtype=bool)
    if d.size > 3:
        keep[generalized_esd(d, alpha=alpha, max_outlier_fraction=max_outlier_fraction)] = False
    return float(np.sqrt(np.mean(d[keep] ** 2)))


def qos(reg_to_cad: np.ndarray, threshold: float = DEFAULT_NOISE_MM) -> float:
    """Quality of superposition (paper Eq. 7), percent.

    Parameters
    ----------
    reg_to_cad : ndarray, shape (n,)
        Distance of each REG vertex to the CAD surface, mm.
    threshold : float
        Scanner noise, mm (default 0.025).

    Returns
    -------
    float
        ``100 - percent(d < threshold)``: the percentage of vertices *not*
        within the noise; 0 is a perfect superposition.
    """
    d = np.asarray(reg_to_cad)
    if d.size == 0:
        return 100.0
    return float(100.0 - 100.0 * np.count_nonzero(d < threshold) / d.size)


@dataclass
class Criteria:
    """Every criterion of one registration.

    Attributes
    ----------
    hausdorff, strain, stretch, qos : float
        Scalars as in the paper (mm, -, mm, percent).
    fit : float
        Robust two-way fit distance (:func:`robust_fit`), mm.
    reg_to_cad : ndarray, shape (n,)
        Per-vertex distance REG -> CAD surface, mm.
    vertex_strain : ndarray, shape (n,)
        Per-vertex strain (Eq. 5).
    coverage : float
        Share of the CAD's area the scan covers (the CAD -> REG distances
        of the Hausdorff distance and the fit are taken there only).
    cad_covered : ndarray of bool, shape (n_cad,), optional
        The covered CAD vertices; None: all.
    """

    hausdorff: float
    strain: float
    stretch: float
    qos: float
    reg_to_cad: np.ndarray
    vertex_strain: np.ndarray
    fit: float = float("nan")
    coverage: float = 1.0
    cad_covered: Optional[np.ndarray] = None

    def scalars(self) -> dict[str, float]:
        """The five scalars and the CAD coverage as a JSON-ready dict."""
        return {"hausdorff": self.hausdorff, "strain": self.strain, "stretch": self.stretch, "qos": self.qos,
                "fit": self.fit, "coverage": self.coverage}


def evaluate(
    scan: Mesh,
    reg_vertices: np.ndarray,
    cad: Mesh,
    *,
    noise: float = DEFAULT_NOISE_MM,
    cad_query: Optional[SurfaceQuery] = None,
) -> Criteria:
    """All criteria of a registration of ``scan`` onto ``cad``.

    Parameters
    ----------
    scan : Mesh
        The (rigidly pre-aligned) free-state scan: the rest shape for strain.
    reg_vertices : ndarray, shape (n, 3)
        Registered scan vertices, mm.
    cad : Mesh
        Nominal CAD mesh.
    noise : float
        QoS threshold and the scanner noise of the coverage, mm.
    cad_query : SurfaceQuery, optional
        Prebuilt CAD query to reuse.
    """
    h = hausdorff(scan, cad, reg_vertices=reg_vertices, cad_query=cad_query, noise=noise)
    vs = per_vertex_strain(scan, scan.vertices, reg_vertices)
    return Criteria(
        hausdorff=h.value,
        strain=_vertex_norm(vs),
        stretch=stretch(scan, scan.vertices, reg_vertices),
        qos=qos(h.reg_to_cad, noise),
        reg_to_cad=h.reg_to_cad,
        vertex_strain=vs,
        fit=robust_fit(h.reg_to_cad, h.covered_cad_to_reg),
        coverage=h.coverage,
        cad_covered=h.covered,
    )
