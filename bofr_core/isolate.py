"""Isolating the part
==================

A scan may hold more than the part: support bars, the table, clamps, stray
patches, separate or joined to the part. :func:`select_part` finds the part
before anything is registered: the scan's connected pieces are judged
against the CAD after a rigid fit of the most CAD-like large piece (a piece
lying as a second layer over the part's footprint, outside the CAD's
outline, far from it or tiny is not the part), then vertices joined to the
part but beyond the CAD's outline are cut away. The result, an
:class:`Isolation`, says which input vertices were left out and why; the
inspection runs on the part alone (docs/isolate.md). Vertices the user
excluded by hand (the GUI's box, ``exclude_vertices``) are left out first.
"""
from __future__ import annotations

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


def _judge_pieces(scan: Mesh, labels: np.ndarray, k: int, cad: Mesh, cad_query: SurfaceQuery, align: bool,
                  prepare: Prepare, outline: float, progress, cancel) -> tuple[list[dict], int, tuple]:
    """Decide which pieces are the part: (pieces, seed piece, (prepared, aligned mesh, best fit) of the seed)."""
    areas = np.bincount(labels[scan.faces[:, 0]], weights=scan.face_areas(), minlength=k)
    counts = np.bincount(labels[labels >= 0], minlength=k)
    big = max(SEED_SHARE * areas.max(), SEED_CAD_SHARE * cad.area)
    fits = (areas >= big) & (areas <= SEED_CAD_MAX * cad.area)  # a piece far larger than the CAD is not the part
    seeds = [i for i in range(k) if fits[i]][:MAX_SEEDS] or [int(np.argmin(np.abs(np.log(areas / cad.area))))]
    best = None
    for i in seeds:  # the piece the CAD fits best is the part (a big table ring fits it badly)
        check(cancel)
        bundle, piece = prepare(submesh(scan, labels == i))
        al = _align(piece, cad, "best-fit", align, cad_query, None, cancel)
        if best is None or al.score < best[1][2].score:
            best = (i, (bundle, piece, al))
    seed, seed_fit = best
    al = seed_fit[2]
    emit(progress, Progress("align", 0, 1, f"the part is piece {seed + 1} of {k} (score {al.score:.3g} mm)"))
    x_seed = al.apply(scan.vertices[labels == seed])
    _, nrm_seed, foot_seed = _residuals(x_seed, cad_query)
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
        x = al.apply(scan.vertices[labels == i])
        tang, nrm, foot = _residuals(x, cad_query)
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
    return pieces, seed, seed_fit


def _apply(T: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x @ T[:3, :3].T + T[:3, 3]


def _beyond_outline(part: Mesh, x: np.ndarray, cad_query: SurfaceQuery, hi: float) -> np.ndarray:
    """Part vertices beyond the CAD outline: farther than ``hi`` in-plane, grown through the mesh into
    neighbours farther than ``hi / 2`` (a tab joined to the edge goes whole, the edge itself stays)."""
    tang, _, _ = _residuals(x, cad_query)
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
        change, by the tie-break).

    Raises
    ------
    InputError
        The scan has no triangles, is mostly not the part (more than half of
        its vertices left out), or does not overlap the CAD (the part covers
        less than 30 % of it after the best fit); ``exclude`` names a vertex
        the scan does not have, or every vertex.
    """
    from .align._tiebreak import refine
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
    seed = 0
    if k > 1:
        pieces, seed, seed_fit = _judge_pieces(scan, labels, k, cad, cq, align, prepare, outline, progress, cancel)
        for p in pieces:
            if not p["part"]:
                reason[labels == p["piece"]] = SEPARATE
        if alignment == "best-fit" and np.array_equal(reason == 0, labels == seed):
            fit = seed_fit  # the part is the seed: its alignment is the one wanted
    check(cancel)
    _refuse_mostly_clutter(scan, reason)
    part = submesh(scan, reason == 0)
    if fit is None:
        bundle, mesh = prepare(part)
        fit = (bundle, mesh, _align(mesh, cad, alignment, align, cq, progress, cancel))
    # Vertices joined to the part beyond the CAD outline, judged with a fit of what is left, again
    # until that no longer changes (a tab pulls the first fit, which then misjudges the part's edges):
    # cheap refinements in between, the full alignment once more at the end if the part changed.
    cand = reason == 0
    aligned_set = cand.copy()
    T = fit[2].transform
    for _ in range(5):
        beyond = np.zeros(n, bool)
        beyond[np.flatnonzero(cand)] = _beyond_outline(part, _apply(T, part.vertices), cq, outline)
        keep = cand & ~beyond
        if np.array_equal(keep, aligned_set):
            break
        aligned_set = keep
        T = refine(prepare(submesh(scan, keep))[1], T, cad, cq, cancel)[0] if align else T
    if not np.array_equal(aligned_set, cand):  # part: the candidates until here
        part = submesh(scan, aligned_set)
        bundle, mesh = prepare(part)
        fit = (bundle, mesh, _align(mesh, cad, alignment, align, cq, progress, cancel))
    al = fit[2]
    reason[cand & ~aligned_set] = BEYOND
    iso = Isolation(reason, tuple(pieces), {"outline_mm": outline, "outline_grow_mm": 0.5 * outline})
    _refuse_mostly_clutter(scan, reason)
    if part.n_faces == 0:
        raise InputError(f"scan {scan.name or ''}: nothing of it is the part; check that it is a scan of this CAD")
    cover = _coverage(part, al.apply(part.vertices), cad)
    if cover < MIN_COVERAGE:
        raise InputError(f"scan {scan.name or ''} does not overlap the CAD: after the best rigid fit it covers "
                         f"{100 * cover:.0f} % of the CAD's area (at least {100 * MIN_COVERAGE:.0f} % needed); "
                         "check that SCAN is a scan of this part, in millimetres")
    return PartSelection(part=part, prepared=fit[0], aligned_mesh=fit[1], alignment=al, isolation=iso)
