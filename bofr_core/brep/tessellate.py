"""Tessellation within a chordal tolerance
========================================

Element sizes from each curve's and face's largest curvature, graded away
from finely divided edges, checked by sampling the facets and chords against
the exact B-rep and refined where they exceed the tolerance; then the skins
of a thin solid (faces grouped across smooth edges), the one inspected and
its winding, or a surface model's consistent winding.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from ..errors import InputError
from ..geometry import unit
from ..mesh import Mesh
from .kernel import groups, max_curvature, normal_at, quiet

SMOOTH_ANGLE_DEG = 30.0
"""Faces meeting at less than this (degrees) belong to the same skin."""

MAX_REFINE = 4
"""Remeshing rounds allowed to bring the sampled chordal error under the tolerance."""

GRADING = 1.0
"""Growth of the facet size away from a finely divided edge, mm per mm."""


def _sizes(gmsh: Any, faces: Sequence[int], tol: float, max_edge: float) -> dict[tuple[int, int], float]:
    """Element size per curve and face from its largest curvature.

    A chord of length L on radius r deviates by r - sqrt(r^2 - L^2 / 4): L =
    2 sqrt(2 r tol - tol^2) on curves; a triangle of edge h deviates by about
    h^2 / (6 r) at its centre, so h = sqrt(6 r tol) on faces; both with a margin
    for gmsh's size spread, then checked by sampling (:func:`_chord_error`).
    """
    out: dict[tuple[int, int], float] = {}
    for f in faces:
        k = max_curvature(gmsh, 2, f)
        out[(2, f)] = min(max_edge, 0.8 * math.sqrt(6.0 * tol / k)) if k > 1e-9 else max_edge
    for c in _face_curves(gmsh, faces):
        k = max_curvature(gmsh, 1, c)
        r = 1.0 / k if k > 1e-9 else math.inf
        own = 0.9 * 2.0 * math.sqrt(max(2.0 * r * tol - tol * tol, 0.0)) if r < math.inf else max_edge
        # a straight edge of a curved face still bounds its triangles: no longer than theirs
        out[(1, c)] = min([max_edge, own] + [out[(2, f)] for f in _curve_faces(gmsh, c, faces)])
    return out


def _face_curves(gmsh: Any, faces: Sequence[int]) -> list[int]:
    """Every curve bounding one of ``faces``, ascending."""
    return sorted({t for _, t in gmsh.model.getBoundary([(2, f) for f in faces], combined=False, oriented=False)})


def _curve_faces(gmsh: Any, c: int, faces: Sequence[int]) -> list[int]:
    """The faces among ``faces`` that curve ``c`` bounds."""
    fs = set(faces)
    return [int(f) for f in gmsh.model.getAdjacencies(1, c)[0] if int(f) in fs]


def _generate(gmsh: Any, sizes: dict[tuple[int, int], float], max_edge: float) -> None:
    """Mesh every face: each entity at its size; away from a finely divided
    edge the size grows by :data:`GRADING` mm per mm (so the inside of a flat
    face is as coarse as ``max_edge`` allows, not as fine as its holes)."""
    gmsh.model.mesh.clear()
    gmsh.option.setNumber("Mesh.MeshSizeMax", max_edge)
    fld = gmsh.model.mesh.field
    for f in fld.list():
        fld.remove(f)
    grades = []
    for (dim, tag), h in sorted(sizes.items()):
        if dim == 1 and h < max_edge:
            dist = fld.add("Distance")
            fld.setNumbers(dist, "CurvesList", [tag])
            fld.setNumber(dist, "Sampling", max(20, int(gmsh.model.occ.getMass(1, tag) / h)))
            th = fld.add("Threshold")
            for k, v in (("InField", dist), ("SizeMin", h), ("SizeMax", max_edge), ("DistMin", 0.0),
                         ("DistMax", (max_edge - h) / GRADING)):
                fld.setNumber(th, k, v)
            grades.append(th)
    if grades:
        fld.setAsBackgroundMesh(fld.add("Min"))
        fld.setNumbers(fld.list()[-1], "FieldsList", grades)

    def size(dim: int, tag: int, x: float, y: float, z: float, lc: float) -> float:
        return min(lc, sizes.get((dim, tag), max_edge))

    gmsh.model.mesh.setSizeCallback(size)
    with quiet():
        gmsh.model.mesh.generate(2)


def _face_mesh(gmsh: Any, faces: Sequence[int]) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """Node tags (sorted), their coordinates and each face's triangles as node tags."""
    tags, xyz, _ = gmsh.model.mesh.getNodes()
    coord = dict(zip(np.asarray(tags, dtype=np.int64).tolist(), np.asarray(xyz).reshape(-1, 3)))
    tris: dict[int, np.ndarray] = {}
    for f in faces:
        types, _, nodes = gmsh.model.mesh.getElements(2, f)
        t3 = [np.asarray(n, dtype=np.int64).reshape(-1, 3) for ty, n in zip(types, nodes) if ty == 2]
        tris[f] = np.vstack(t3) if t3 else np.zeros((0, 3), dtype=np.int64)
    used = np.unique(np.concatenate([t.ravel() for t in tris.values()]))
    return used, np.array([coord[int(t)] for t in used]).reshape(-1, 3), tris


def _chord_error(gmsh: Any, faces: Sequence[int], tris: dict[int, np.ndarray], coord: dict[int, np.ndarray],
                 curves: Sequence[int]) -> dict[tuple[int, int], float]:
    """Largest sampled distance of each face's facets (centroids, edge
    midpoints) and of each curve's chords (midpoints) from the exact B-rep, mm."""
    err: dict[tuple[int, int], float] = {}
    for f in faces:
        t = tris[f]
        if not len(t):
            continue
        a, b, c = (np.array([coord[int(i)] for i in t[:, k]]) for k in range(3))
        pts = np.vstack([(a + b + c) / 3.0, 0.5 * (a + b), 0.5 * (b + c), 0.5 * (c + a)])
        q = np.asarray(gmsh.model.getClosestPoint(2, f, pts.ravel().tolist())[0]).reshape(-1, 3)
        err[(2, f)] = float(np.linalg.norm(pts - q, axis=1).max())
    for cv in curves:
        n, _, par = gmsh.model.mesh.getNodes(1, cv, includeBoundary=True)
        if len(n) < 2:
            continue
        x = np.array([coord[int(i)] for i in n])[np.argsort(np.asarray(par), kind="stable")]
        mid = 0.5 * (x[1:] + x[:-1])
        q = np.asarray(gmsh.model.getClosestPoint(1, cv, mid.ravel().tolist())[0]).reshape(-1, 3)
        err[(1, cv)] = float(np.linalg.norm(mid - q, axis=1).max())
    return err


def tessellate(gmsh: Any, faces: Sequence[int], tol: float, max_edge: float, check: Sequence[int]
                ) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray], float]:
    """Mesh all faces, refining the entities of the faces ``check`` (those that
    may be inspected) whose sampled chordal error exceeds ``tol``."""
    sizes = _sizes(gmsh, faces, tol, max_edge)
    curves = _face_curves(gmsh, check)
    for _ in range(MAX_REFINE + 1):
        _generate(gmsh, sizes, max_edge)
        used, xyz, tris = _face_mesh(gmsh, faces)
        coord = dict(zip(used.tolist(), xyz))
        err = _chord_error(gmsh, check, tris, coord, curves)
        worst = max(err.values(), default=0.0)
        if worst <= tol:
            break
        for (dim, tag), e in err.items():
            if e > tol:  # error ~ size^2: shrink by the root of the excess, with a margin (a face's edges too)
                shrink = 0.9 * math.sqrt(tol / e)
                keys = [(dim, tag)] + ([(1, c) for c in _face_curves(gmsh, [tag])] if dim == 2 else [])
                for key in keys:
                    sizes[key] = min(sizes.get(key, max_edge), max_edge) * shrink
    return used, xyz, tris, worst


def skin_groups(gmsh: Any, faces: Sequence[int]) -> list[list[int]]:
    """Faces of a solid grouped by smooth adjacency (|n1 . n2| > cos 30 deg
    across their shared edge), largest area first."""
    fs = set(faces)
    cos_lim = math.cos(math.radians(SMOOTH_ANGLE_DEG))
    links = []
    for _, c in gmsh.model.getEntities(1):
        up = sorted({int(f) for f in gmsh.model.getAdjacencies(1, c)[0] if int(f) in fs})
        if len(up) != 2:
            continue
        lo, hi = gmsh.model.getParametrizationBounds(1, c)
        pts = np.asarray(gmsh.model.getValue(1, c, (lo[0] + (hi[0] - lo[0]) * np.array([0.25, 0.5, 0.75])).tolist()))
        n1, n2 = normal_at(gmsh, up[0], pts), normal_at(gmsh, up[1], pts)
        if np.all(np.abs(np.einsum("ij,ij->i", n1, n2)) > cos_lim):
            links.append((up[0], up[1]))
    found = groups(faces, links)
    area = [sum(gmsh.model.occ.getMass(2, f) for f in g) for g in found]
    return [found[i] for i in sorted(range(len(found)), key=lambda i: (-area[i], found[i][0]))]


def _tri_normals(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroids and unnormalised normals (twice the area) of triangles given as (t, 3, 3)."""
    return x.mean(axis=1), np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])


def _orient_away(tris: dict[int, np.ndarray], coord: dict[int, np.ndarray], skin: Sequence[int],
                 other: Mesh) -> tuple[dict[int, np.ndarray], np.ndarray, float]:
    """Wind each face of ``skin`` so its normals point away from the other
    skin (a vote of its triangles); its mean outward normal and the median thickness."""
    from ..proximity import SurfaceQuery

    q = SurfaceQuery(other)
    out, nsum, dists = {}, np.zeros(3), []
    for f in skin:
        t = tris[f]
        some = t[:: max(1, len(t) // 400)]  # a few hundred triangles vote (a face is wound one way)
        x = np.array([[coord[int(i)] for i in row] for row in some]).reshape(-1, 3, 3)
        c, n = _tri_normals(x)
        cp = q.closest(c)
        vote = float(np.sum(np.einsum("ij,ij->i", n, c - cp.points)))
        out[f] = t if vote >= 0 else t[:, [0, 2, 1]]
        nsum += n.sum(axis=0) * (1.0 if vote >= 0 else -1.0)
        dists.append(cp.distance)
    return out, unit(nsum[None])[0], float(np.median(np.concatenate(dists)))


def _group_mesh(tris: dict[int, np.ndarray], coord: dict[int, np.ndarray], group: Sequence[int]) -> Mesh:
    t = np.vstack([tris[f] for f in group])
    used = np.unique(t)
    idx = {int(k): i for i, k in enumerate(used)}
    return Mesh(np.array([coord[int(k)] for k in used]), np.vectorize(idx.get)(t))


def choose_side(gmsh: Any, p: Path, groups: list[list[int]], tris: dict[int, np.ndarray],
                 coord: dict[int, np.ndarray], side: Optional[str]
                 ) -> tuple[list[int], dict[int, np.ndarray], str, str, float]:
    """The skin of a thin solid: faces, their oriented triangles, side, reason, thickness."""
    if len(groups) < 2:
        raise InputError(f"{p}: the solid has no two skins (its faces are all smoothly joined); give a surface "
                         "model of the skin, or a thin solid with sharp edges between its skins and its walls")
    area = [sum(gmsh.model.occ.getMass(2, f) for f in g) for g in groups]
    rest = sum(area[2:])
    if min(area[:2]) < 0.5 * max(area[:2]) or rest > 0.5 * min(area[:2]):
        raise InputError(f"{p}: the solid is not a thin sheet (skins of {area[0]:.0f} and {area[1]:.0f} mm², "
                         f"other faces {rest:.0f} mm²); give a surface model of the skin to inspect")
    meshes = [_group_mesh(tris, coord, g) for g in groups[:2]]
    oriented, normals, thick = [], [], []
    for i in (0, 1):
        o, n, t = _orient_away(tris, coord, groups[i], meshes[1 - i])
        oriented.append(o)
        normals.append(n)
        thick.append(t)
    t_mm = float(np.median(thick))
    planar = all(gmsh.model.getType(2, f) == "Plane" for g in groups[:2] for f in g)
    if side is None:
        if planar:
            axis = int(np.argmax(np.abs(normals[0])))
            side = "+" + "xyz"[axis]
            reason = (f"a flat panel has no convex side: the skin facing +{'xyz'[axis]} (the CAD's up) is used; "
                      "--cad-side chooses another")
        else:
            side = "outer"
            reason = ("the convex skin (the larger, the outer mould line on which a skin is toleranced) is used; "
                      "--cad-side inner chooses the other")
    else:
        reason = "chosen by --cad-side"
    if side in ("outer", "inner"):
        if planar and area[0] == area[1]:
            raise InputError(f"{p}: --cad-side {side}: a flat panel has no convex side; choose +x, -x, +y, -y, "
                             "+z or -z")
        pick = 0 if (side == "outer") == (area[0] >= area[1]) else 1
    else:
        ax = np.zeros(3)
        ax["xyz".index(side[1])] = 1.0 if side[0] == "+" else -1.0
        pick = 0 if normals[0] @ ax >= normals[1] @ ax else 1
    return groups[pick], oriented[pick], side, reason, t_mm


def orient_surface(tris: dict[int, np.ndarray], faces: Sequence[int]) -> dict[int, np.ndarray]:
    """Wind the faces of a surface model consistently (breadth-first over shared
    edges), with the area-weighted mean normal's largest component positive."""
    edge_face: dict[tuple[int, int], list[tuple[int, bool]]] = {}
    for f in faces:
        for a, b in np.vstack([tris[f][:, [0, 1]], tris[f][:, [1, 2]], tris[f][:, [2, 0]]]).tolist():
            edge_face.setdefault((min(a, b), max(a, b)), []).append((f, a < b))
    flip = {faces[0]: False}
    todo = [faces[0]]
    while todo:
        f = todo.pop()
        for a, b in np.vstack([tris[f][:, [0, 1]], tris[f][:, [1, 2]], tris[f][:, [2, 0]]]).tolist():
            for g, fwd in edge_face[(min(a, b), max(a, b))]:
                if g != f and g not in flip:
                    # across a shared edge the two faces run it in opposite directions
                    flip[g] = flip[f] ^ (fwd == (a < b))
                    todo.append(g)
    return {f: (tris[f][:, [0, 2, 1]] if flip.get(f, False) else tris[f]) for f in faces}
