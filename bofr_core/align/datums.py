"""Datum alignment
===============

Aligns the scan the way a drawing specifies it, after a best fit has found
the datum features on the scan: on two holes (the first fixes the position,
its surface normal or the best fit the tilt, the second the rotation about
the normal), or on 3-2-1 / RPS datums (point targets that each lock a few
directions, solved level by level). Formats and choices: docs/align.md.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Optional, Union

import numpy as np

from ..errors import InputError
from ..geometry import closest_on_segments, plane_frame, unit
from ..mesh import Mesh
from ..progress import CancelToken, Progress, ProgressCallback, check, emit
from ..proximity import SurfaceQuery
from ._result import AlignmentResult
from ._sample import weighted_median
from ._transforms import apply_transform, homogeneous, orthonormalise, rotation_angle_deg
from .best_fit import align_rigid, validate_mesh
from .spec import DEFAULT_DIRECTIONS, LEVEL_NAMES, AlignmentSpec, DatumTarget, parse_alignment

if TYPE_CHECKING:
    from ..measure import HoleResult

_EDGE_SNAP = 1e-3  # an RPS point this close to the CAD contour (fraction of the diagonal) is an edge point
_MATCH_FRAC = 0.45  # scan holes are matched within this fraction of the smallest CAD hole spacing
_MAX_ITER = 50
_TOL = 1e-7  # convergence: a step moves the datums by less than this fraction of the CAD diagonal
_RANK_TOL = 1e-6  # singular values below this fraction of the largest lock nothing


def align_scan(scan: Mesh, cad: Mesh, spec: Union[str, AlignmentSpec, None] = None, *,
               cad_query: Optional[SurfaceQuery] = None, progress: Optional[ProgressCallback] = None,
               cancel: Optional[CancelToken] = None) -> AlignmentResult:
    """Align a scan onto the CAD as ``spec`` says (best fit when None).

    Parameters
    ----------
    scan, cad : Mesh
    spec : str or AlignmentSpec, optional
        See :func:`~bofr_core.align.parse_alignment`.
    cad_query : SurfaceQuery, optional
        A prebuilt query on ``cad``.
    progress, cancel
        As for :func:`align_rigid`.

    Returns
    -------
    AlignmentResult
    """
    sp = parse_alignment(spec)
    if sp.method == "none":
        return AlignmentResult.identity()
    if sp.method == "best-fit":
        return align_rigid(scan, cad, cad_query=cad_query, progress=progress, cancel=cancel)
    return align_datums(scan, cad, sp, cad_query=cad_query, progress=progress, cancel=cancel)


def align_datums(scan: Mesh, cad: Mesh, spec: Union[str, AlignmentSpec], *,
                 cad_query: Optional[SurfaceQuery] = None, best_fit: Optional[AlignmentResult] = None,
                 progress: Optional[ProgressCallback] = None, cancel: Optional[CancelToken] = None
                 ) -> AlignmentResult:
    """Datum alignment of a scan onto the CAD (holes, 3-2-1 or RPS).

    Parameters
    ----------
    scan : Mesh
        The scan in the scanner's frame (n vertices).
    cad : Mesh
        The nominal CAD; datum points and holes are in its frame, mm.
    spec : str or AlignmentSpec
        ``holes:H1,H2[,tilt=normal|best-fit]``, ``rps:FILE.json`` ...
    cad_query : SurfaceQuery, optional
        A prebuilt query on ``cad``.
    best_fit : AlignmentResult, optional
        A best fit of this scan already computed (else :func:`align_rigid`
        runs first); it finds the datum features on the scan and keeps the
        directions no datum locks.
    progress, cancel
        As for :func:`align_rigid`.

    Returns
    -------
    AlignmentResult
        ``method``, ``spec``, ``datums`` (CAD and aligned scan points),
        ``residuals`` (what the datums leave unmatched, mm) and
        ``best_fit_transform``; score, hypotheses and ambiguity are the best
        fit's; ``rms_mm``/``median_mm`` at the datum pose.

    Raises
    ------
    InputError
        A datum hole the CAD does not have or the scan does not show, datums
        that lock nothing, degenerate meshes.
    """
    sp = parse_alignment(spec)
    if not sp.is_datum:
        raise InputError(f"--align {sp.text!r}: align_datums needs holes:, rps: or 3-2-1: datums")
    validate_mesh(scan, "scan")
    validate_mesh(cad, "CAD")
    if cad_query is None:
        cad_query = SurfaceQuery(cad)
    if best_fit is None:
        best_fit = align_rigid(scan, cad, cad_query=cad_query, progress=progress, cancel=cancel)
    check(cancel)
    T0 = best_fit.transform
    aligned = scan.copy(vertices=apply_transform(T0, scan.vertices))
    holes = _datum_holes(aligned, cad, sp)
    if sp.method == "holes":
        C, datums, residuals = _hole_alignment(aligned, sp, holes)
    else:
        C, datums, residuals = _point_alignment(aligned, cad, cad_query, sp, holes, cancel)
    T = C @ T0
    X = apply_transform(T, scan.vertices)
    d = cad_query.closest(X).distance
    area = scan.vertex_areas()
    moved = X - aligned.vertices
    residuals["from_best_fit_deg"] = rotation_angle_deg(T0[:3, :3], T[:3, :3])
    residuals["from_best_fit_mm"] = float(np.sqrt((area * (moved * moved).sum(axis=1)).sum() / area.sum()))
    emit(progress, Progress("align", 1, 1, f"{sp.method} datum alignment: residual max "
                            f"{residuals.get('max_mm', float('nan')):.4g} mm, "
                            f"{residuals['from_best_fit_mm']:.4g} mm RMS from the best fit"))
    return AlignmentResult(
        transform=T, score=best_fit.score, runner_up_score=best_fit.runner_up_score, ambiguous=best_fit.ambiguous,
        runner_up_angle_deg=best_fit.runner_up_angle_deg, hypotheses=best_fit.hypotheses,
        rms_mm=float(np.sqrt((area * d * d).sum() / area.sum())), median_mm=weighted_median(d, area),
        method=sp.method, spec=sp.text, datums=datums, residuals=residuals, best_fit_transform=T0.copy(),
    )


# ---------------------------------------------------------------------------- holes
def _datum_holes(aligned: Mesh, cad: Mesh, sp: AlignmentSpec) -> dict[str, HoleResult]:
    """The datum holes the spec names, measured on the best-fit scan (CAD frame)."""
    from ..measure import measure_holes  # only datum holes need it (and scipy.optimize)

    wanted = list(sp.holes) + [t.hole for t in sp.targets if t.kind == "hole"]
    if not wanted:
        return {}
    nominal = measure_holes(cad, cad)
    names = [h.name for h in nominal]
    for w in wanted:
        if w not in names:
            have = f"it has {', '.join(names)}" if names else "it has none"
            raise InputError(f"--align {sp.text!r}: the CAD has no hole {w} ({have}; names as in the report)")
    c = np.array([h.nominal_center for h in nominal])
    gap = np.linalg.norm(c[:, None] - c[None], axis=2) + np.diag(np.full(len(c), np.inf))
    radius = max(_MATCH_FRAC * float(gap.min()), max(h.nominal_radius for h in nominal))
    measured = {h.name: h for h in measure_holes(aligned, cad, match_radius=radius)}
    for w in wanted:
        if measured[w].missing:
            raise InputError(f"--align {sp.text!r}: datum hole {w} was not found on the scan within "
                             f"{radius:.1f} mm of its nominal centre after the best fit; check that the scan "
                             "shows it, or choose other datums")
    return {w: measured[w] for w in wanted}


def _scan_normal(aligned: Mesh, h: HoleResult) -> np.ndarray:
    """Unit normal of the scan surface around a measured hole (its loop and a ring), oriented like the CAD's."""
    v = aligned.vertices
    loop = v[h.scan_loop]
    step = float(np.median(np.linalg.norm(np.roll(loop, -1, axis=0) - loop, axis=1)))
    near = np.linalg.norm(v - h.measured_center, axis=1) <= float(h.radius) + 2.0 * step
    return plane_frame(v[near], h.normal)[3]


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector ``a`` onto unit vector ``b``, shape (3, 3)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1.0 + 1e-12:  # opposite: half a turn about any perpendicular axis
        p = unit(np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))]))
        return 2.0 * np.outer(p, p) - np.eye(3)
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return orthonormalise(np.eye(3) + K + K @ K / (1.0 + c))


def _about(n: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about unit axis ``n``, shape (3, 3)."""
    K = np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K


def _hole_alignment(aligned: Mesh, sp: AlignmentSpec, holes: dict[str, HoleResult]) -> tuple[np.ndarray, list, dict]:
    """Correction (4, 4) after the best fit: H1 centre onto its nominal, H2 on the H1-H2 line, tilt as asked."""
    h1, h2 = holes[sp.holes[0]], holes[sp.holes[1]]
    n = h1.normal
    s1, s2 = np.asarray(h1.measured_center), np.asarray(h2.measured_center)
    c1, c2 = np.asarray(h1.nominal_center), np.asarray(h2.nominal_center)
    ns = _scan_normal(aligned, h1)
    R1 = _rotation_between(ns, n) if sp.tilt == "normal" else np.eye(3)
    us, uc = R1 @ (s2 - s1), c2 - c1
    us, uc = us - np.dot(us, n) * n, uc - np.dot(uc, n) * n
    if min(np.linalg.norm(us), np.linalg.norm(uc)) < 1e-9:
        raise InputError(f"--align {sp.text!r}: {h1.name} and {h2.name} lie on one normal line and cannot "
                         "fix the rotation; choose another second hole")
    R = _about(n, float(np.arctan2(np.dot(np.cross(us, uc), n), np.dot(us, uc)))) @ R1
    t = c1 - R @ s1
    if sp.tilt == "best-fit":  # the best fit keeps the position along the normal
        t -= np.dot(t, n) * n
    C = homogeneous(R, t)
    datums, res = [], {"tilt": sp.tilt}
    for h, role in ((h1, "position and tilt" if sp.tilt == "normal" else "position"), (h2, "rotation")):
        m = apply_transform(C, h.measured_center[None])[0]
        datums.append({"name": h.name, "kind": "hole", "role": role, "cad_point": h.nominal_center, "scan_point": m,
                       "cad_normal": h.normal, "radius_mm": h.nominal_radius})
    d1 = datums[0]["scan_point"] - c1
    n1 = float(np.dot(d1, n))
    tilt = float(np.degrees(np.arccos(np.clip(np.dot(R @ ns, n), -1.0, 1.0))))
    datums[0]["scan_normal"] = R @ ns
    res[h1.name] = {"in_plane_mm": float(np.linalg.norm(d1 - n1 * n)), "normal_mm": n1, "tilt_deg": tilt}
    # H2 locks only the rotation (across the H1 -> H2 line); its distance error and height are measured.
    d2 = datums[1]["scan_point"] - c1
    line = unit(uc)
    res[h2.name] = {"across_mm": float(np.dot(np.cross(line, d2), n)),
                    "along_mm": float(np.dot(d2, line)) - float(np.dot(c2 - c1, line)),
                    "normal_mm": float(np.dot(d2 - (c2 - c1), n))}
    locked = [res[h1.name]["in_plane_mm"], res[h2.name]["across_mm"]]
    if sp.tilt == "normal":
        locked.append(n1)
    res["max_mm"] = float(np.max(np.abs(locked)))
    return C, datums, res


# ---------------------------------------------------------------------------- 3-2-1 and RPS
class _Targets:
    """Datum targets resolved on the CAD (point, locked directions) and on the scan (how to find them)."""

    def __init__(self, cad: Mesh, cad_query: SurfaceQuery, sp: AlignmentSpec, holes: dict[str, HoleResult]) -> None:
        bhe = cad.boundary_half_edges
        if len(bhe.edges) == 0:
            raise InputError(f"--align {sp.text!r}: the CAD {cad.name or ''} has no contour (a closed surface); "
                             "3-2-1 and RPS datums need one")
        v = cad.vertices
        self.c0, self.c1 = v[bhe.edges[:, 0]], v[bhe.edges[:, 1]]
        fn = cad.face_normals()[bhe.faces]
        out = unit(np.cross(self.c1 - self.c0, fn))
        third = v[cad.faces[bhe.faces, (bhe.slots + 2) % 3]]  # on the material side of the edge
        inward = np.einsum("ij,ij->i", third - self.c0, out) > 0
        self.c_out = np.where(inward[:, None], -out, out)  # outward in the plane, whatever the winding
        self.entries: list[dict] = []
        diag = cad.size
        vn = cad.vertex_normals()
        for t in sp.targets:
            if t.kind == "hole":
                h = holes[t.hole]
                self._add(t, "hole", h.nominal_center[None], h.normal[None], self._contour_at(h.nominal_center[None]),
                          scan=np.asarray(h.measured_center)[None])
                continue
            p = np.asarray(t.point, dtype=np.float64)[None]
            if t.kind == "region":
                sel = np.flatnonzero(np.linalg.norm(cad.vertices - p, axis=1) <= t.radius)
                if len(sel) < 3:
                    raise InputError(f"--align {sp.text!r}: datum {t.name}: the region holds {len(sel)} CAD "
                                     "vertices (at least 3 are needed); enlarge its radius or move its centre")
                q = cad.vertices[sel]
                self._add(t, "region", q, vn[sel], self._contour_at(q))
                continue
            dist, qe, seg = closest_on_segments(p, self.c0, self.c1)
            kind = t.kind or ("edge" if dist[0] <= _EDGE_SNAP * diag else "surface")
            if kind == "edge":
                self._add(t, kind, qe, fn[seg], self.c_out[seg])
            else:
                cq = cad_query.closest(p)
                self._add(t, kind, cq.points, cad_query.face_normals[cq.faces], self._contour_at(cq.points))

    def _contour_at(self, q: np.ndarray) -> np.ndarray:
        """Outward in-plane contour normal of the nearest CAD boundary edge, shape (k, 3)."""
        return self.c_out[closest_on_segments(q, self.c0, self.c1)[2]]

    def _add(self, t: DatumTarget, kind: str, q: np.ndarray, normal: np.ndarray, contour: np.ndarray,
             scan: Optional[np.ndarray] = None) -> None:
        dirs = []
        for d in t.directions or DEFAULT_DIRECTIONS[kind]:
            if d == "normal":
                dirs.append(normal)
            elif d == "contour":
                dirs.append(contour)
            elif d == "plane":
                u, v = zip(*(_in_plane(n) for n in normal))
                dirs += [np.array(u), np.array(v)]
            else:
                dirs.append(np.tile(np.asarray(d, dtype=np.float64), (len(q), 1)))
        self.entries.append({"target": t, "kind": kind, "q": q, "dirs": dirs, "scan": scan})


def _in_plane(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing unit ``n`` to an orthonormal frame."""
    e = np.eye(3)[int(np.argmin(np.abs(n)))]
    u = unit(e - np.dot(e, n) * n)
    return u, np.cross(n, u)


def _lexicographic(levels: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, list[int], int]:
    """Least-squares step of ``J x = -r``, level by level, each only in what the levels before left free.

    Parameters
    ----------
    levels : list of (J (k, 6), r (k,))

    Returns
    -------
    x : ndarray, shape (6,)
        The step; directions no level locks get none (they keep the best fit).
    locked : list of int
        Degrees of freedom each level locked.
    free : int
        Degrees of freedom left.
    """
    x = np.zeros(6)
    N = np.eye(6)  # basis of the still free directions, columns
    locked = []
    for J, r in levels:
        if N.shape[1] == 0 or len(r) == 0:
            locked.append(0)
            continue
        A = J @ N
        U, s, Vt = np.linalg.svd(A, full_matrices=True)
        k = int(np.count_nonzero(s > _RANK_TOL * max(float(s.max()), 1e-300))) if len(s) else 0
        y = Vt[:k].T @ ((U[:, :k].T @ (-(r + J @ x))) / s[:k])
        x = x + N @ y
        N = N @ Vt[k:].T
        locked.append(k)
    return x, locked, N.shape[1]


def _point_alignment(aligned: Mesh, cad: Mesh, cad_query: SurfaceQuery, sp: AlignmentSpec,
                     holes: dict[str, HoleResult], cancel: Optional[CancelToken]) -> tuple[np.ndarray, list, dict]:
    """Correction (4, 4) after the best fit that meets the 3-2-1 / RPS datums, level by level."""
    tg = _Targets(cad, cad_query, sp, holes)
    scan_query = SurfaceQuery(aligned)
    be = aligned.boundary_edges
    s0, s1 = aligned.vertices[be[:, 0]], aligned.vertices[be[:, 1]]
    q_all = np.vstack([e["q"] for e in tg.entries])
    c0 = q_all.mean(axis=0)
    L = max(float(np.sqrt(((q_all - c0) ** 2).sum(axis=1).mean())), 1e-3 * cad.size)
    n_levels = len(LEVEL_NAMES) if sp.method == "3-2-1" else 1
    R, t = np.eye(3), np.zeros(3)

    def found() -> list[np.ndarray]:
        """Each target's scan point at the current pose, CAD frame."""
        out = []
        for e in tg.entries:
            if e["kind"] == "hole":
                p0 = e["scan"]
            else:
                qa = (e["q"] - t) @ R  # the CAD point in the best-fit frame
                p0 = closest_on_segments(qa, s0, s1)[1] if e["kind"] == "edge" else scan_query.closest(qa).points
            out.append(p0 @ R.T + t)
        return out

    it, locked, free = 0, [0] * n_levels, 6
    for it in range(1, _MAX_ITER + 1):
        check(cancel)
        rows: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in range(n_levels)]
        for e, p in zip(tg.entries, found()):
            for D in e["dirs"]:
                rows[e["target"].level].append((np.hstack([np.cross(p - c0, D) / L, D]),
                                                np.einsum("ij,ij->i", p - e["q"], D)))
        levels = [(np.vstack([j for j, _ in lv]), np.concatenate([r for _, r in lv])) if lv
                  else (np.zeros((0, 6)), np.zeros(0)) for lv in rows]
        x, locked, free = _lexicographic(levels)
        if free == 6:
            raise InputError(f"--align {sp.text!r}: the datums lock no direction; give points with directions "
                             "(docs/align.md)")
        omega, delta = x[:3] / L, x[3:]
        K = np.array([[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]])
        Ri = orthonormalise(np.eye(3) + K)
        R, t = orthonormalise(Ri @ R), Ri @ (t - c0) + c0 + delta
        if float(np.linalg.norm(omega)) * L + float(np.linalg.norm(delta)) < _TOL * cad.size:
            break

    datums, res_all, per_level = [], [], [[] for _ in range(n_levels)]
    for e, p in zip(tg.entries, found()):
        tgt = e["target"]
        r = np.array([np.einsum("ij,ij->i", p - e["q"], D) for D in e["dirs"]])  # (directions, points)
        res_all.append(r.ravel())
        per_level[tgt.level].append(r.ravel())
        entry = {"name": tgt.name, "kind": e["kind"], "level": LEVEL_NAMES[tgt.level] if sp.method == "3-2-1"
                 else "rps", "cad_point": e["q"].mean(axis=0), "scan_point": p.mean(axis=0)}
        if e["kind"] == "region":
            entry.update(n_points=len(p), residual_rms_mm=float(np.sqrt(np.mean(r * r))),
                         residual_max_mm=float(np.abs(r).max()))
        else:
            entry.update(directions=[D[0] for D in e["dirs"]], residual_mm=r[:, 0])
        if tgt.hole:
            entry["hole"] = tgt.hole
        datums.append(entry)
    flat = np.concatenate(res_all)
    res = {
        "max_mm": float(np.abs(flat).max()), "rms_mm": float(np.sqrt(np.mean(flat * flat))),
        "levels": [{"level": LEVEL_NAMES[i] if sp.method == "3-2-1" else "rps", "locked_dof": int(locked[i]),
                    "max_mm": float(np.abs(np.concatenate(v)).max()) if v else 0.0} for i, v in enumerate(per_level)],
        "free_dof": int(free), "iterations": it,
    }
    return homogeneous(R, t), datums, res
