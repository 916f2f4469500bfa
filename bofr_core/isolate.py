"""Isolating the part
==================

A scan may hold more than the part: support bars, the table, clamps, stray
patches, separate or joined to the part. :func:`select_part` finds the part
before anything is registered: the scan's connected pieces are judged
against the CAD after a rigid fit of the most CAD-like large piece (a piece
lying as a second layer over the part's footprint, outside the CAD's
outline, far from it or tiny is not the part), then vertices joined to the
part but beyond the CAD's outline are cut away (and the fit refined on
what is left). The result, an
:class:`Isolation`, says which input vertices were left out and why; the
inspection runs on the part alone (docs/isolate.md). Vertices the user
excluded by hand (the GUI's box, ``exclude_vertices``) are left out first.

(Over 500 lines: the steps share the thresholds and the fit, and each is a
few short functions; the record :class:`Isolation` is the place to split.)
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Callable, Optional, Sequence

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .errors import InputError
from .mesh import Mesh
from .progress import CancelToken, Progress, ProgressCallback, check, emit
from .proximity import SurfaceQuery

if TYPE_CHECKING:
    from .align import AlignmentResult

REASONS: tuple[str, ...] = ("part", "separate piece", "beyond the CAD outline", "on no triangle",
                            "excluded by the user")
"""Why a vertex was left out, by code (0: it is the part)."""

SEPARATE, BEYOND, LOOSE, USER = 1, 2, 3, 4

OUTLINE_MM = 5.0  # a vertex this far beyond the CAD outline (in-plane) is not the part ...
OUTLINE_TOLERANCES = 3.0  # ... nor beyond this many profile tolerances, if that is more
SEED_SHARE = 0.25  # pieces with this share of the largest one's area ...
SEED_CAD_SHARE = 0.5  # ... and of the CAD's, but at most SEED_CAD_MAX times it, are tried as the part
SEED_CAD_MAX = 3.0  # (when none is, the piece whose area is nearest the CAD's)
MAX_SEEDS = 3
GYRATION_MAX = 1.25  # a seed whose in-plane radius of gyration exceeds the CAD's this much (a table ring: 1.4-2.3)
JUDGE_POINTS = 500  # the other pieces are judged on about this many of their vertices each
_OUTLINE_STEP = 1.0  # the CAD outline is sampled this finely (mm) to tell the vertices near it
OVERLAP_SHARE = 0.5  # a piece with more of its points over the part's footprint is a second layer
OUTSIDE_SHARE = 0.5  # ... or with more beyond the outline is outside the CAD
STRAY_SHARE = 0.002  # pieces below this share of the vertices (or 10 vertices) are stray patches
MIN_COVERAGE = 0.3  # the part must cover this share of the CAD's area
MAX_EXCLUDED = 0.5  # a scan with more left out than this is mostly not the part


@dataclass(frozen=True)
class Isolation:
    """Which vertices of the input scan are the part, and why the others are not.

    Attributes
    ----------
    reason : ndarray, shape (n,), int8
        Per input vertex: 0 the part, else an index into :data:`REASONS`.
    pieces : tuple of dict
        The scan's connected pieces, largest first: ``vertices``, ``area_mm2``,
        ``part`` (bool) and ``why`` (a sentence), plus the shares measured.
    thresholds : dict
        The distances used, mm (``outline_mm``: also the distance from the CAD
        beyond which a registered vertex is flagged, :meth:`far`).
    """

    reason: np.ndarray
    pieces: tuple = ()
    thresholds: dict = field(default_factory=dict)

    @property
    def n_input(self) -> int:
        return int(len(self.reason))

    @property
    def excluded(self) -> np.ndarray:
        """True for the input vertices left out, shape (n,)."""
        return self.reason != 0

    @property
    def part_index(self) -> np.ndarray:
        """Input indices of the part's vertices, ascending, shape (m,)."""
        return np.flatnonzero(self.reason == 0)

    @property
    def n_excluded(self) -> int:
        return int(np.count_nonzero(self.reason))

    def counts(self) -> dict[str, int]:
        """Excluded vertices per reason (reasons with none left out)."""
        c = np.bincount(self.reason.astype(np.int64), minlength=len(REASONS))
        return {REASONS[i]: int(c[i]) for i in range(1, len(REASONS)) if c[i]}

    def submesh(self, mesh: Mesh) -> Mesh:
        """The part of ``mesh`` (the input scan): kept vertices in input order, faces with all three kept.

        ``mesh`` itself when nothing is excluded.
        """
        return submesh(mesh, self.reason == 0)

    def expand(self, values: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """Per-part-vertex values (m, ...) as per-input-vertex values (n, ...), ``fill`` where excluded."""
        v = np.asarray(values)
        out = np.full((self.n_input,) + v.shape[1:], fill, dtype=np.result_type(v.dtype, np.asarray(fill).dtype))
        out[self.part_index] = v
        return out

    def far(self, distance: np.ndarray) -> int:
        """Part vertices farther than ``outline_mm`` from the CAD after registration (``distance``: (m,) mm).

        They are flagged (summary, result.json), not excluded: at that point
        the search has used them, and only the user can tell a fixture from a
        gross defect.
        """
        return int(np.count_nonzero(np.asarray(distance) > self.thresholds.get("outline_mm", OUTLINE_MM)))

    def summary(self) -> str:
        """One line: how many vertices were left out and why (empty when none)."""
        if not self.n_excluded:
            return ""
        why = "; ".join(f"{k} {v}" for k, v in self.counts().items())
        pieces = [p for p in self.pieces if not p["part"]]
        extra = f" ({len(pieces)} pieces: {'; '.join(sorted({p['why'] for p in pieces}))})" if pieces else ""
        return (f"excluded {self.n_excluded} of {self.n_input} scan vertices as not the part: {why}{extra}; "
                "they are kept in registered.ply with excluded = 1 and left out of every criterion and defect")

    def to_dict(self, distance: Optional[np.ndarray] = None) -> dict[str, Any]:
        """JSON-ready record (``result.json``'s ``excluded``); with the registered part's
        ``distance`` to the CAD, also the count of vertices flagged far from it."""
        d = {"count": self.n_excluded, "of": self.n_input, "by_reason": self.counts(),
             "pieces": [dict(p) for p in self.pieces], "thresholds_mm": dict(self.thresholds)}
        if distance is not None:
            d["far_after_registration"] = self.far(distance)
        return d

    @classmethod
    def none(cls, n: int) -> "Isolation":
        """Nothing excluded from a scan of ``n`` vertices."""
        return cls(np.zeros(n, np.int8))


Prepare = Callable[[Mesh], tuple[Any, Mesh]]
"""``prepare(part) -> (bundle, mesh to align)``: how the caller simplifies a part before aligning it."""


@dataclass(frozen=True)
class PartSelection:
    """What :func:`select_part` found: the part, what was prepared from it, its alignment.

    Attributes
    ----------
    part : Mesh
        The part: the input scan's kept vertices (input order) and faces.
    prepared : Any
        What ``prepare(part)`` returned first (e.g. the simplified meshes).
    aligned_mesh : Mesh
        The mesh the alignment was computed on (``prepare(part)``'s second value).
    alignment : AlignmentResult
        Its rigid alignment onto the CAD (ties of an ambiguous best fit broken
        by the boundaries, :mod:`bofr_core.align._tiebreak`).
    isolation : Isolation
    """

    part: Mesh
    prepared: Any
    aligned_mesh: Mesh
    alignment: AlignmentResult
    isolation: Isolation


def submesh(mesh: Mesh, keep: np.ndarray) -> Mesh:
    """Kept vertices (input order) and the faces whose three vertices are kept; ``mesh`` if all are kept."""
    keep = np.asarray(keep, bool)
    if keep.all():
        return mesh
    idx = np.flatnonzero(keep)
    new = np.full(mesh.n_vertices, -1, np.int64)
    new[idx] = np.arange(len(idx))
    faces = mesh.faces[keep[mesh.faces].all(axis=1)]
    return Mesh(mesh.vertices[idx], new[faces], mesh.name)


def user_mask(scan: Mesh, exclude: Optional[Sequence[int]]) -> np.ndarray:
    """The vertices excluded by hand as a mask, shape (n,); InputError for an index the scan does not have."""
    n = scan.n_vertices
    mask = np.zeros(n, bool)
    if exclude is None or not len(exclude):
        return mask
    idx = np.asarray(exclude)
    ints = idx.ndim == 1 and np.issubdtype(idx.dtype, np.integer)
    bad = idx[(idx < 0) | (idx >= n)] if ints else idx
    if bad.size:
        what = f"index {int(bad[0])}" if ints else f"{str(exclude)[:60]} (not a list of vertex indices)"
        raise InputError(f"exclude_vertices: {what} is not a vertex of scan {scan.name or ''} (it has {n} "
                         "vertices): the exclusion was made on another scan; clear it and select again")
    mask[idx] = True
    if mask.all():
        raise InputError(f"exclude_vertices: every vertex of scan {scan.name or ''} is excluded by hand: "
                         "keep the part")
    return mask


def vertex_pieces(mesh: Mesh) -> tuple[np.ndarray, int]:
    """Connected pieces through the faces: a label per vertex (-1 on no face) and their number."""
    n = mesh.n_vertices
    used = np.zeros(n, bool)
    used[mesh.faces.ravel()] = True
    if not used.any():
        return np.full(n, -1, np.int64), 0
    _, lab = connected_components(mesh.adjacency, directed=False)
    # renumber the used pieces 0.. by decreasing size (ties: first vertex), unused -1
    lab = np.where(used, lab, -1)
    ids, first, counts = np.unique(lab[used], return_index=True, return_counts=True)
    order = np.lexsort((first, -counts))
    remap = np.full(lab.max() + 1, -1, np.int64)
    remap[ids[order]] = np.arange(len(ids))
    out = np.where(used, remap[np.maximum(lab, 0)], -1)
    return out, len(ids)


def _residuals(points: np.ndarray, cad_query: SurfaceQuery) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In-plane (beyond the CAD's edges) and normal parts of each point's offset from the CAD, and
    the closest CAD points, shapes (k,), (k,), (k, 3)."""
    from .align._score import split_residual

    cq = cad_query.closest(points)
    tang, nrm = split_residual(points, cq, cad_query.face_normals)
    return tang, nrm, cq.points


def _align(mesh: Mesh, cad: Mesh, spec: str, align: bool, cad_query: SurfaceQuery, progress, cancel
           ) -> "AlignmentResult":
    from .align import AlignmentResult, align_scan
    from .align._tiebreak import break_tie

    if not align:
        return AlignmentResult.identity()
    al = align_scan(mesh, cad, spec, cad_query=cad_query, progress=progress, cancel=cancel)
    return break_tie(al, mesh, cad, cad_query, cancel)  # ambiguous or near-ambiguous best fits only


def _gyration(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Area-weighted radii of gyration of points ``x`` (k, 3) with weights ``w`` (k,) about their
    centroid, largest first, shape (3,), mm."""
    d = x - (w[:, None] * x).sum(axis=0) / w.sum()
    cov = (d * w[:, None]).T @ d / w.sum()
    return np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[::-1], 0.0))


def _seeds(scan: Mesh, labels: np.ndarray, k: int, areas: np.ndarray, cad: Mesh) -> list[int]:
    """The pieces tried as the part (each is aligned): by area against the largest piece and the CAD,
    then, of several, those no wider than the CAD (cheap: a table ring around the part passes the area
    test but is 1.4-2.3 times as wide, and aligning it costs a full best fit)."""
    big = max(SEED_SHARE * areas.max(), SEED_CAD_SHARE * cad.area)
    fits = (areas >= big) & (areas <= SEED_CAD_MAX * cad.area)  # a piece far larger than the CAD is not the part
    seeds = [i for i in range(k) if fits[i]][:MAX_SEEDS] or [int(np.argmin(np.abs(np.log(areas / cad.area))))]
    if len(seeds) > 1:
        g_cad = GYRATION_MAX * _gyration(cad.vertices, cad.vertex_areas())[:2]
        va = scan.vertex_areas()
        narrow = [i for i in seeds if np.all(_gyration(scan.vertices[labels == i], va[labels == i])[:2] <= g_cad)]
        seeds = narrow or seeds
    return seeds


def _judge_pieces(scan: Mesh, labels: np.ndarray, k: int, cad: Mesh, cad_query: SurfaceQuery, align: bool,
                  prep: Callable[[np.ndarray], tuple[Any, Mesh]], outline: float, progress, cancel
                  ) -> tuple[list[dict], int, tuple, tuple[np.ndarray, np.ndarray]]:
    """Decide which pieces are the part: (pieces, seed piece, (prepared, aligned mesh, best fit) of the seed,
    the in-plane residuals (m,) and closest CAD points (m, 3) of the seed's vertices after that fit)."""
    areas = np.bincount(labels[scan.faces[:, 0]], weights=scan.face_areas(), minlength=k)
    counts = np.bincount(labels[labels >= 0], minlength=k)
    best = None
    for i in _seeds(scan, labels, k, areas, cad):  # the piece the CAD fits best is the part
        check(cancel)
        bundle, piece = prep(labels == i)
        al = _align(piece, cad, "best-fit", align, cad_query, None, cancel)
        if best is None or al.score < best[1][2].score:
            best = (i, (bundle, piece, al))
    seed, seed_fit = best
    al = seed_fit[2]
    emit(progress, Progress("align", 0, 1, f"the part is piece {seed + 1} of {k} (score {al.score:.3g} mm)"))
    tang_seed, nrm_seed, foot_seed = _residuals(_apply(al.transform, scan.vertices[labels == seed]), cad_query)
    edge = float(np.median(scan.edge_lengths())) if scan.n_faces else 1.0
    tree = cKDTree(foot_seed)
    normal_range = max(10.0, 3.0 * float(np.percentile(np.abs(nrm_seed), 95)))
    pieces = []
    for i in range(k):
        d: dict[str, Any] = {"piece": i, "vertices": int(counts[i]), "area_mm2": float(areas[i])}
        if i == seed:
            d.update(part=True, why="the part (best fit to the CAD)")
            pieces.append(d)
            continue
        idx = np.flatnonzero(labels == i)
        idx = idx[::-(-len(idx) // JUDGE_POINTS)]  # shares and a median: an even subsample tells them
        tang, nrm, foot = _residuals(_apply(al.transform, scan.vertices[idx]), cad_query)
        over = float(np.mean(tree.query(foot, distance_upper_bound=2.0 * edge)[0] < np.inf))
        outside = float(np.mean(tang > outline))
        far = float(np.median(np.abs(nrm)))
        d.update(over_part=over, outside_outline=outside, median_normal_mm=far)
        if counts[i] < max(10, STRAY_SHARE * scan.n_vertices):
            d.update(part=False, why="a stray patch")
        elif over > OVERLAP_SHARE:
            d.update(part=False, why="a second layer over the part's footprint (e.g. a support under it)")
        elif outside > OUTSIDE_SHARE:
            d.update(part=False, why="outside the CAD's outline (e.g. the table)")
        elif far > normal_range:
            d.update(part=False, why=f"more than {normal_range:.0f} mm from the CAD")
        else:
            d.update(part=True, why="another piece of the part")
        pieces.append(d)
    return pieces, seed, seed_fit, (tang_seed, foot_seed)


def _apply(T: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x @ T[:3, :3].T + T[:3, 3]


def _beyond_outline(part: Mesh, tang: np.ndarray, hi: float) -> np.ndarray:
    """Part vertices beyond the CAD outline: in-plane residual ``tang`` (m,) above ``hi``, grown through
    the mesh into neighbours above ``hi / 2`` (a tab joined to the edge goes whole, the edge itself stays)."""
    out = tang > hi
    if not out.any():
        return out
    low = tang > 0.5 * hi
    adj = part.adjacency
    while True:
        grown = out | (low & (adj @ out.astype(np.float64) > 0))
        if np.array_equal(grown, out):
            return out
        out = grown


def _moved_residuals(v: np.ndarray, resid: tuple[np.ndarray, np.ndarray], T0: np.ndarray, T1: np.ndarray,
                     cad_query: SurfaceQuery, low: float, outline: cKDTree) -> tuple[np.ndarray, np.ndarray]:
    """The in-plane residuals (m,) and closest CAD points (m, 3) ``resid`` of vertices ``v`` (m, 3) at pose
    ``T0``, brought to pose ``T1``.

    Only vertices that could now exceed ``low`` (the cut's lower threshold) are queried again: a vertex
    moving by ``s`` changes its in-plane residual by about ``s`` and its closest point by at most ``s``
    more (1 mm of margin on top), and cannot cross the CAD's ``outline`` (a tree of points along its
    boundary edges) from farther than that. The others keep theirs: they stay below ``low``.
    """
    tang, foot = resid
    reach = 2.0 * np.linalg.norm(_apply(T1, v) - _apply(T0, v), axis=1) + 1.0
    near = outline.query(foot, distance_upper_bound=float(reach.max()) + _OUTLINE_STEP)[0] < reach + _OUTLINE_STEP
    redo = np.flatnonzero((tang + reach > low) & near)
    tang, foot = tang.copy(), foot.copy()
    if len(redo):
        tang[redo], _, foot[redo] = _residuals(_apply(T1, v[redo]), cad_query)
    return tang, foot


def _cut_beyond(cand: np.ndarray, part: Mesh, fit: tuple, resid: tuple[np.ndarray, np.ndarray],
                prep: Callable[[np.ndarray], tuple[Any, Mesh]], cad: Mesh, cad_query: SurfaceQuery, hi: float,
                align: bool, cancel) -> tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]:
    """Cut the candidates' vertices beyond the CAD outline (:func:`_beyond_outline`) until that no longer
    changes: a tab pulls the candidates' fit (its in-plane rows have full weight), which then misjudges
    the part's edge, so each cut is judged again after a refinement of what is left from the last pose
    (robust ICP: on the fit's hypothesis sample after the first cut, then on the whole part).

    Parameters
    ----------
    cand : ndarray, shape (n,), bool
        The candidates (the part's pieces), ``part`` their sub-mesh.
    fit : tuple
        ``(prepared, aligned mesh, alignment)`` of ``part``.
    resid : tuple of ndarray
        In-plane residuals (m,) and closest CAD points (m, 3) of ``part``'s vertices at the fit.

    Returns
    -------
    keep : ndarray, shape (n,), bool
        The part: the candidates not cut.
    T : ndarray, shape (4, 4)
        Its pose (the fit's when nothing was cut or ``align`` is False).
    distance : ndarray or None
        The last refinement's distances over ``prep(keep)``'s aligned mesh, (p,) mm; None when not refined.
    """
    from .align._icp import icp
    from .align._sample import sheet_sample
    from .align._tiebreak import _polyline_samples, refine
    from .align._transforms import homogeneous
    from .align.best_fit import N_CONTOUR, N_SUBSAMPLE

    idx = np.flatnonzero(cand)
    T = fit[2].transform
    out = _beyond_outline(part, resid[0], hi)
    if not out.any() or not align:  # nothing beyond (the clean scan), or nothing can move
        keep = cand.copy()
        keep[idx[out]] = False
        return keep, T, None
    outline = cKDTree(_polyline_samples(cad, cad.vertices, _OUTLINE_STEP))
    mesh = fit[1]  # its hypothesis sample, each point standing for its closest part vertex
    s_idx, s_w = sheet_sample(mesh, mesh.vertex_areas(), N_SUBSAMPLE, N_CONTOUR)
    s_pts = mesh.vertices[s_idx]
    s_part = cKDTree(part.vertices).query(s_pts)[1]
    q = copy.copy(cad_query)
    q.k = int(max(q.k, min(16, len(q.faces))))  # as align_rigid: more first-pass candidates, same answers
    floor = max(float(np.median(mesh.edge_lengths())), 1e-3 * cad.size)
    prev, exact, d = None, False, None
    for _ in range(6):
        if exact and np.array_equal(out, prev):
            break
        if np.count_nonzero(out) > MAX_EXCLUDED * len(out):  # mostly beyond: not refined, the scan is refused
            keep = cand.copy()
            keep[idx[out]] = False
            return keep, T, None
        exact, prev = prev is not None, out  # the first cut's pose on the sample, then on the whole part
        keep = cand.copy()
        keep[idx[out]] = False
        if exact:
            T1, d = refine(prep(keep)[1], T, cad, cad_query, cancel)
        else:
            m = ~out[s_part]
            R, t, _, _, _ = icp(s_pts[m], s_w[m], T[:3, :3], T[:3, 3], q, 50, 1e-4 * cad.size, floor, cancel)
            T1 = homogeneous(R, t)
        resid = _moved_residuals(part.vertices, resid, T, T1, cad_query, 0.5 * hi, outline)
        T = T1
        out = _beyond_outline(part, resid[0], hi)
    keep = cand.copy()
    keep[idx[prev]] = False  # the last set refined (the loop ends on a refinement of the whole part)
    return keep, T, d


def _refined_fit(al: "AlignmentResult", T: np.ndarray, d: np.ndarray, mesh: Mesh, cut: int, cad: Mesh,
                 cad_query: SurfaceQuery, cancel) -> "AlignmentResult":
    """The best fit ``al`` of the candidates moved to ``T``, its refinement on the part ``mesh`` after
    ``cut`` vertices beyond the outline were cut (``d``: the refinement's last distances, (p,) mm).

    The hypotheses, the choice and the scores stay as the best fit of the candidates made them (the
    cut is a few edge rows: it does not change which pose is right); the boundary tie-break runs again,
    on the part, only when it ran on the candidates without a clear verdict.
    """
    from .align._sample import weighted_median
    from .align._tiebreak import break_tie

    recs = [dict(h) for h in al.hypotheses]
    for h in recs:
        if h.get("chosen"):
            h["refined_on_part"] = f"refined again after {cut} vertices beyond the CAD outline were cut"
    area = mesh.vertex_areas()
    out = replace(al, transform=T, hypotheses=recs, rms_mm=float(np.sqrt((area * d * d).sum() / area.sum())),
                  median_mm=weighted_median(d, area))
    if any(h.get("chosen_by") for h in recs):  # the tie-break reached a verdict: it stands
        return out
    return break_tie(out, mesh, cad, cad_query, cancel)  # ambiguous or near-ambiguous best fits only


def _coverage(part: Mesh, x: np.ndarray, cad: Mesh) -> float:
    """Share of the CAD's area within reach of the aligned part (in-plane within two edge lengths)."""
    from .align._score import split_residual

    q = SurfaceQuery(part, vertices=x)
    cq = q.closest(cad.vertices)
    tang, _ = split_residual(cad.vertices, cq, q.face_normals)
    edge = float(np.median(part.edge_lengths()))
    w = cad.vertex_areas()
    return float(w[tang < 2.0 * edge + 1.0].sum() / w.sum())


def _refuse_mostly_clutter(scan: Mesh, reason: np.ndarray) -> None:
    iso = Isolation(reason)
    n = scan.n_vertices
    if iso.n_excluded > MAX_EXCLUDED * n:
        raise InputError(f"scan {scan.name or ''}: {iso.n_excluded} of its {n} vertices are not the part "
                         f"({', '.join(f'{v} {k}' for k, v in iso.counts().items())}): crop the scan to the part "
                         "(remove the fixture and the table) and inspect it again")


def select_part(
    scan: Mesh,
    cad: Mesh,
    *,
    prepare: Optional[Prepare] = None,
    alignment: str = "best-fit",
    align: bool = True,
    max_scan_triangles: int = 20_000,
    tolerance: float = 1.0,
    cad_query: Optional[SurfaceQuery] = None,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
    exclude: Optional[Sequence[int]] = None,
) -> PartSelection:
    """Find the part in a scan, align it and say what was left out.

    Parameters
    ----------
    scan : Mesh
        The scan as read (scanner's frame), faces included.
    cad : Mesh
        The nominal CAD.
    prepare : callable, optional
        ``prepare(part) -> (bundle, mesh to align)``: how the caller simplifies
        a candidate part before it is aligned (default: the part simplified to
        ``max_scan_triangles``, for both).
    alignment : str
        The final alignment (``--align``); pieces are judged after a best fit.
    align : bool
        False: the scan is already in the CAD's frame (``--no-align``).
    max_scan_triangles : int
        The default ``prepare``'s triangle budget.
    tolerance : float
        Profile tolerance, mm: the outline threshold is ``max(5, 3 x tolerance)``.
    cad_query : SurfaceQuery, optional
    progress, cancel
        As for the alignment.
    exclude : sequence of int, optional
        Input vertices the user excluded by hand (``exclude_vertices``): left
        out first (reason ``USER``), the rest is judged as without them.

    Returns
    -------
    PartSelection
        When nothing is left out, ``part`` is ``scan`` itself, prepared and
        aligned once, as without this step (only an ambiguous best fit may
        change, by the tie-break). When vertices beyond the outline were cut,
        ``alignment`` is the candidates' best fit refined on the part (not a
        second best fit; :func:`_cut_beyond`).

    Raises
    ------
    InputError
        The scan has no triangles, is mostly not the part (more than half of
        its vertices left out), or does not overlap the CAD (the part covers
        less than 30 % of it after the best fit); ``exclude`` names a vertex
        the scan does not have, or every vertex.
    """
    from .simplify import simplify

    user = user_mask(scan, exclude)
    if user.any():  # judged on what the user kept; their vertices come back with reason USER
        inner = select_part(submesh(scan, ~user), cad, prepare=prepare, alignment=alignment, align=align,
                            max_scan_triangles=max_scan_triangles, tolerance=tolerance, cad_query=cad_query,
                            progress=progress, cancel=cancel)
        reason = np.full(scan.n_vertices, USER, np.int8)
        reason[~user] = inner.isolation.reason
        return replace(inner, isolation=replace(inner.isolation, reason=reason))

    if prepare is None:
        def prepare(m: Mesh) -> tuple[Any, Mesh]:
            c = simplify(m, max_scan_triangles)
            return c, c

    prepared: dict[bytes, tuple[Any, Mesh]] = {}

    def prep(keep: np.ndarray) -> tuple[Any, Mesh]:
        """``prepare`` of the scan's vertices ``keep`` (n,), once per set: the seed, the loop's sets and
        the final part are often the same."""
        key = np.packbits(keep).tobytes()
        if key not in prepared:
            prepared[key] = prepare(submesh(scan, keep))
        return prepared[key]

    cq = cad_query if cad_query is not None else SurfaceQuery(cad)
    n = scan.n_vertices
    outline = max(OUTLINE_MM, OUTLINE_TOLERANCES * float(tolerance))
    reason = np.zeros(n, np.int8)
    labels, k = vertex_pieces(scan)
    if k == 0:
        raise InputError(f"scan {scan.name or ''}: no triangles; BOFR needs a triangulated surface or a point cloud")
    reason[labels < 0] = LOOSE
    pieces: list[dict] = []
    fit = None
    resid = None
    if k > 1:
        pieces, seed, seed_fit, seed_resid = _judge_pieces(scan, labels, k, cad, cq, align, prep, outline, progress,
                                                           cancel)
        for p in pieces:
            if not p["part"]:
                reason[labels == p["piece"]] = SEPARATE
        if alignment == "best-fit" and np.array_equal(reason == 0, labels == seed):
            fit, resid = seed_fit, seed_resid  # the part is the seed: its alignment is the one wanted
    check(cancel)
    _refuse_mostly_clutter(scan, reason)
    cand = reason == 0
    part = submesh(scan, cand)
    if fit is None:
        bundle, mesh = prep(cand)
        fit = (bundle, mesh, _align(mesh, cad, alignment, align, cq, progress, cancel))
    if resid is None:
        tang, _, foot = _residuals(_apply(fit[2].transform, part.vertices), cq)
        resid = (tang, foot)
    # Vertices joined to the part beyond the CAD outline are cut; the last refinement of what is left
    # is the part's best fit (a datum alignment is made again on the part).
    aligned_set, T, d_last = _cut_beyond(cand, part, fit, resid, prep, cad, cq, outline, align, cancel)
    reason[cand & ~aligned_set] = BEYOND
    _refuse_mostly_clutter(scan, reason)
    if not np.array_equal(aligned_set, cand):  # part: the candidates until here
        part = submesh(scan, aligned_set)
        bundle, mesh = prep(aligned_set)
        if alignment == "best-fit" and d_last is not None:
            al = _refined_fit(fit[2], T, d_last, mesh, int(np.count_nonzero(cand & ~aligned_set)), cad, cq, cancel)
            emit(progress, Progress("align", 1, 1, f"refined on the part: rms {al.rms_mm:.4g} mm"))
        else:
            al = _align(mesh, cad, alignment, align, cq, progress, cancel)
        fit = (bundle, mesh, al)
    al = fit[2]
    iso = Isolation(reason, tuple(pieces), {"outline_mm": outline, "outline_grow_mm": 0.5 * outline})
    if part.n_faces == 0:
        raise InputError(f"scan {scan.name or ''}: nothing of it is the part; check that it is a scan of this CAD")
    cover = _coverage(part, al.apply(part.vertices), cad)
    if cover < MIN_COVERAGE:
        raise InputError(f"scan {scan.name or ''} does not overlap the CAD: after the best rigid fit it covers "
                         f"{100 * cover:.0f} % of the CAD's area (at least {100 * MIN_COVERAGE:.0f} % needed); "
                         "check that SCAN is a scan of this part, in millimetres")
    return PartSelection(part=part, prepared=fit[0], aligned_mesh=fit[1], alignment=al, isolation=iso)
