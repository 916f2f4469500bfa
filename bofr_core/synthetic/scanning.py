"""Uneven density and occlusions
============================

Two ways a real scan differs from a clean mesh of the part: half of the
part sampled at twice the density (:func:`mesh_sheet_uneven`, a Triangle
refinement), and patches the scanner did not see (:func:`place_occlusions`,
:func:`occlude`: irregular blobs removed from the manufactured mesh, some
cutting the outer edge, all clear of the holes, dents and contour zones).
"""
from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import triangle

from .designs import RAMP_MM, Design
from .meshing import mesh_sheet
from .sheet import Boundary, Sheet

_CLEARANCE_MM = 15.0  # a patch keeps this far from holes, dents, zones (with their ramps) and arcs


def mesh_sheet_uneven(sheet: Sheet, n_target: int) -> tuple[np.ndarray, np.ndarray, Boundary, float]:
    """A mesh of the sheet at ``n_target``'s spacing, refined to twice the density where ``u`` < its middle.

    The first mesh is :func:`~.meshing.mesh_sheet`'s; Triangle then refines
    (``r``) every triangle whose centroid lies in the dense half to half the
    area bound, keeping the boundary samples (``Y``: no vertex added on the
    true curves, which would leave chords) and the quality (30 deg). The
    input vertices keep their indices (boundary first), so the loop tags
    stay valid.
    """
    uv, tri, b, h = mesh_sheet(sheet, n_target)
    segs = [np.c_[start + np.arange(cnt), start + (np.arange(cnt) + 1) % cnt] for start, cnt in b.loops]
    amax = 1.55 * np.sqrt(3.0) / 4.0 * h * h  # as meshing._triangulate
    mid = 0.5 * (uv[:, 0].min() + uv[:, 0].max())
    dense = uv[tri].mean(axis=1)[:, 0] < mid
    area = np.where(dense, 0.5 * amax, amax)
    res = triangle.triangulate(dict(vertices=uv, triangles=tri, segments=np.vstack(segs),
                                    holes=np.asarray(sheet.hole_centres), triangle_max_area=area[:, None]),
                               "rpq30aYQ")
    uv2, tri2 = res["vertices"], res["triangles"].astype(np.int64)
    if len(uv2) < len(uv) or np.abs(uv2[: len(uv)] - uv).max() > 0.0:
        raise RuntimeError("Triangle's refinement did not keep the vertices in order")
    e1, e2 = uv2[tri2[:, 1]] - uv2[tri2[:, 0]], uv2[tri2[:, 2]] - uv2[tri2[:, 0]]
    flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    tri2[flip] = tri2[flip][:, [0, 2, 1]]
    return uv2, tri2, b, h


def _blob(uv: np.ndarray, patch: dict) -> np.ndarray:
    """Points inside an irregular patch (radius varying with the angle by up to +-32 %), shape (k,) bool."""
    d = uv - np.asarray(patch["centre_uv"])
    ang = np.arctan2(d[:, 1], d[:, 0])
    a, b = patch["phase"]
    r = patch["radius"] * (1.0 + 0.2 * np.sin(2 * ang + a) + 0.12 * np.cos(3 * ang + b))
    return np.linalg.norm(d, axis=1) < r


def _keep_out(design: Design, sheet: Sheet) -> tuple[np.ndarray, np.ndarray]:
    """Points (k, 2) a patch must keep clear of, with their own radii (k,): holes, dents, zones, arcs."""
    pts, rad = [], []
    for h in design.holes:
        pts.append(np.asarray(h.centre, float)[None])
        rad.append([h.radius])
    for d in design.dents:
        pts.append(np.asarray(d.centre, float)[None])
        rad.append([d.radius])
    for _, k, a, b in sheet.zones:
        s = np.arange(a - RAMP_MM, b + RAMP_MM + 1e-9, 2.0)
        pts.append(sheet.segs[k].point(s))
        rad.append(np.zeros(len(s)))
    for sg in sheet.segs:
        if sg.kind == "arc":
            s = np.linspace(0.0, sg.length, max(2, int(np.ceil(sg.length / 2.0)) + 1))
            pts.append(sg.point(s))
            rad.append(np.zeros(len(s)))
    return np.vstack(pts), np.concatenate([np.asarray(r, float) for r in rad])


def place_occlusions(design: Design, sheet: Sheet, count: int, rng: np.random.Generator) -> list[dict]:
    """``count`` occluded patches: the first ``count // 2`` centred on a straight outer edge, the rest inside.

    Radii are ``0.055 sqrt(area)`` times U(0.8, 1.25); every patch keeps
    ``_CLEARANCE_MM`` (plus its radius) from the holes, dents, contour zones
    with their ramps and the contour's arcs, and 20 mm from the other patches.
    Seeded: the same design and seed give the same patches.
    """
    outer = sheet.boundary(2.0)
    contour = outer.points[: outer.loops[0][1]]
    guard, guard_r = _keep_out(design, sheet)
    lines = [k for k, sg in enumerate(sheet.segs) if sg.kind == "line"]
    r0 = 0.055 * np.sqrt(sheet.area())
    patches: list[dict] = []
    n_edge = count // 2
    for i in range(count):
        for _ in range(5000):
            r = r0 * rng.uniform(0.8, 1.25)
            if i < n_edge:
                k = lines[int(rng.integers(len(lines)))]
                sg = sheet.segs[k]
                c = sg.point(np.array([rng.uniform(0.0, sg.length)]))[0]
            else:
                lo, hi = contour.min(axis=0), contour.max(axis=0)
                c = rng.uniform(lo, hi)
                if np.linalg.norm(contour - c, axis=1).min() < r + _CLEARANCE_MM or not _inside(contour, c):
                    continue
            if np.any(np.linalg.norm(guard - c, axis=1) < guard_r + 1.35 * r + _CLEARANCE_MM):
                continue
            if any(np.linalg.norm(c - p["centre_uv"]) < 1.35 * (r + p["radius"]) + 20.0 for p in patches):
                continue
            patches.append(dict(centre_uv=c, radius=float(r), phase=tuple(rng.uniform(0, 2 * np.pi, 2)),
                                cuts_edge=i < n_edge))
            break
        else:
            raise RuntimeError(f"{design.name}: no room for occlusion patch {i + 1} (a design error)")
    return patches


def _inside(poly: np.ndarray, p: np.ndarray) -> bool:
    """Even-odd test of point p (2,) against the closed polygon (k, 2)."""
    x, y = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = (y > p[1]) != (yn > p[1])
    xi = x + (p[1] - y) * (xn - x) / np.where(yn == y, 1.0, yn - y)
    return bool(np.count_nonzero(cross & (p[0] < xi)) % 2)


def occlude(st: Any, patches: list[dict]) -> tuple[Any, list[dict]]:
    """The state ``st`` with every vertex inside a patch removed, and the patches with their counts.

    Faces touching a removed vertex go; then, until none is left, every
    vertex where the remaining surface touches itself (more than two
    boundary edges: a bow tie) loses its faces, pieces cut off from the
    part are dropped with the vertices no face uses, so the scan stays one
    manifold sheet with clean boundary loops. Vertex order is kept.
    """
    n = len(st.uv)
    keep_v = np.ones(n, bool)
    for p in patches:
        inside = _blob(st.uv, p)
        p["removed_vertices"] = int(np.count_nonzero(inside & keep_v))
        keep_v &= ~inside
    faces = st.faces[keep_v[st.faces].all(axis=1)]
    for _ in range(100):
        he = np.sort(np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
        key, cnt = np.unique(he[:, 0] * n + he[:, 1], return_counts=True)
        bnd = key[cnt == 1]
        per_vertex = np.bincount(np.r_[bnd // n, bnd % n], minlength=n)
        bowtie = per_vertex > 2
        if not bowtie.any():
            break
        faces = faces[~bowtie[faces].any(axis=1)]
    faces = _largest_piece(faces, n)
    used = np.zeros(n, bool)
    used[faces.ravel()] = True
    idx = np.flatnonzero(used)
    new = np.full(n, -1, np.int64)
    new[idx] = np.arange(len(idx))
    out = replace(st, uv=st.uv[idx], faces=new[faces], loop=st.loop[idx], seg=st.seg[idx], s=st.s[idx])
    for p in patches:
        p["centre_uv"] = np.asarray(p["centre_uv"], float)
    return out, patches


def _largest_piece(faces: np.ndarray, n: int) -> np.ndarray:
    """The faces of the largest edge-connected piece, in their order."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    counts = np.bincount(lab[faces[:, 0]])
    return faces[lab[faces[:, 0]] == int(np.argmax(counts))]
