"""Over-sampling
=============

:func:`subdivided`: a denser scan of the same part (midpoint subdivision in
the sheet domain, boundary midpoints on the true curves), for benchmarks.
"""
from __future__ import annotations

import time

import numpy as np

from ..errors import InputError
from .assembly import State, assemble, unique_edges
from .case import Case


def _subdivide_once(st: State) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One midpoint subdivision in (u, v); boundary midpoints go onto the true curves."""
    uv, f, loop, seg, s = st.uv, st.faces, st.loop, st.seg, st.s
    n = len(uv)
    he = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.minimum(he[:, 0], he[:, 1]) * n + np.maximum(he[:, 0], he[:, 1])
    ukey, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    a, b = ukey // n, ukey % n
    mid = 0.5 * (uv[a] + uv[b])
    mloop = np.full(len(ukey), -1)
    mseg = np.full(len(ukey), -1)
    ms = np.zeros(len(ukey))
    bnd = np.flatnonzero(cnt == 1)
    man = st.man_sheet
    for e in bnd:
        i, j = int(a[e]), int(b[e])
        if loop[i] != loop[j] or loop[i] < 0:
            raise RuntimeError("boundary edge joins two loops")
        if loop[i] > 0:  # hole: mid angle, on the circle
            d = (s[j] - s[i] + np.pi) % (2 * np.pi) - np.pi
            ang = s[i] + 0.5 * d
            mid[e] = man.hole_point(int(loop[i]) - 1, np.array([ang]))[0]
            mloop[e], ms[e] = loop[i], ang
            continue
        ki, si, kj, sj = int(seg[i]), s[i], int(seg[j]), s[j]
        nseg = len(man.segs)
        if ki != kj:  # one end is a segment start = the previous segment's end
            if kj == (ki + 1) % nseg and sj == 0.0:
                kj, sj = ki, man.segs[ki].length
            elif ki == (kj + 1) % nseg and si == 0.0:
                ki, si = kj, man.segs[kj].length
            else:
                raise RuntimeError("boundary edge skips a contour segment")
        sm = 0.5 * (si + sj)
        mid[e] = man.contour_point(ki, np.array([sm]))[0]
        mloop[e], mseg[e], ms[e] = 0, ki, sm
    m = inv.reshape(3, -1).T + n  # new vertex of edges (01, 12, 20) of each face
    f0, f1, f2 = f[:, 0], f[:, 1], f[:, 2]
    e01, e12, e20 = m[:, 0], m[:, 1], m[:, 2]
    nf = np.vstack([np.c_[f0, e01, e20], np.c_[e01, f1, e12], np.c_[e20, e12, f2], np.c_[e01, e12, e20]])
    return (np.vstack([uv, mid]), nf, np.r_[loop, mloop], np.r_[seg, mseg], np.r_[s, ms])


def subdivided(case: Case, n_vertices: int = 200_000, seed: int = 1) -> Case:
    """An over-sampled SCAN of the same part (for benchmarks).

    The manufactured mesh is midpoint-subdivided in the sheet domain (new
    boundary vertices are put on the true hole circles and contour curves,
    dents evaluated exactly), then bent with the case's free state, given
    fresh noise (``seed``) and the case's pose. The number of subdivision
    levels is the one whose vertex count is closest to ``n_vertices`` (in
    log ratio); the first ``case.scan.n_vertices`` vertices are the original
    ones at the same sheet positions.

    Parameters
    ----------
    case : Case
        A case from :func:`make_case`.
    n_vertices : int
        Wanted vertex count (about 4x per level, so only roughly met).
    seed : int
        Seed of the fresh noise.

    Returns
    -------
    Case
        Named ``"<name>-sub"``, same CAD and defects, new scan / manufactured
        / kda / defect_vertex_ids.
    """
    st = case._state
    if st is None:
        raise InputError("subdivided() needs a case built by make_case() (this one has no sheet state, e.g. "
                         "it was read from files); build it with make_case(name)")
    if st.occluded or case.clutter_vertex_ids:
        raise InputError(f"subdivided() over-samples clean scans only; case {case.name} has occlusions or clutter: "
                         "build it without them (make_case(name, conditions=ScanConditions()))")
    V, E, F = len(st.uv), len(unique_edges(st.faces, len(st.uv))), len(st.faces)
    levels, best = 0, abs(np.log(V / n_vertices))
    for lev in range(1, 6):
        V, E, F = V + E, 2 * E + 3 * F, 4 * F
        if abs(np.log(V / n_vertices)) < best:
            levels, best = lev, abs(np.log(V / n_vertices))
    cur = st
    for _ in range(levels):
        uv, f, loop, seg, s = _subdivide_once(cur)
        cur = State(st.design, st.nominal_sheet, st.man_sheet, st.bender, st.free, uv, f, loop, seg, s,
                     st.cad_boundary, st.scale)
    info = {k: v for k, v in case.info.items()}
    info.update(name=f"{case.name}-sub", seed=int(seed), subdivision_levels=levels, parent=case.name)
    t0 = time.perf_counter()
    out = assemble(cur, case.cad, f"{case.name}-sub", seed, case.pose.copy(), info)
    info["build_seconds"] = time.perf_counter() - t0
    return out
