"""Point clouds
============

A scan with no faces becomes the triangle mesh the registrars need, with
every input point as a vertex in input order, so every per-vertex result maps
1:1 to the file's points. :func:`mesh_points`: the points are split into
pieces (a radius graph at a multiple of the local spacing: support bars
10 mm under the part stay apart), each piece is triangulated in its own
plane, flattened conformally (least-squares conformal map of that first
mesh) and triangulated again in the flat map, which for a bent sheet is its
developed shape; triangles wider than the local spacing (across holes,
occlusions and concave edges) are dropped (docs/pointcloud.md).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve
from scipy.spatial import Delaunay, cKDTree

from .errors import InputError
from .mesh import Mesh

MIN_POINTS = 50
"""Fewer points than this cannot be an inspectable scan."""

NEIGHBOURS = 6  # local spacing: median distance to this many nearest points
LINK = 1.4  # points closer than this many local spacings are one piece (1.3 splits parts, 1.6 joins bars)
CIRCUMRADIUS = 1.2  # triangles with a larger circumradius (in local spacings) span a gap: dropped


def local_spacing(points: np.ndarray, k: int = NEIGHBOURS) -> np.ndarray:
    """Median distance of each point to its ``k`` nearest others, shape (n,)."""
    k = min(k, len(points) - 1)
    d, _ = cKDTree(points).query(points, k=k + 1)
    return np.median(d[:, 1:], axis=1)


def point_pieces(points: np.ndarray, spacing: np.ndarray) -> tuple[np.ndarray, int]:
    """Pieces of a radius graph: points closer than ``LINK`` times the smaller local spacing are joined.

    Returns a label per point (0 the largest piece) and the number of pieces.
    """
    n = len(points)
    pairs = cKDTree(points).query_pairs(LINK * float(spacing.max()), output_type="ndarray")
    if len(pairs):
        d = np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1)
        pairs = pairs[d < LINK * np.minimum(spacing[pairs[:, 0]], spacing[pairs[:, 1]])]
    g = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
        sp.coo_matrix((n, n))
    k, lab = connected_components(g, directed=False)
    sizes = np.bincount(lab, minlength=k)
    order = np.argsort(-sizes, kind="stable")
    remap = np.empty(k, np.int64)
    remap[order] = np.arange(k)
    return remap[lab], k


def _delaunay(uv: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """Delaunay triangles of 2-D points without those spanning gaps, counter-clockwise, (t, 3)."""
    if len(uv) < 3:
        return np.zeros((0, 3), np.int64)
    try:
        tri = Delaunay(uv, qhull_options="Qbb Qc Qz Q12").simplices.astype(np.int64)
    except Exception:  # qhull refuses (all points on a line): no surface there
        return np.zeros((0, 3), np.int64)
    a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
    ab, ac = b - a, c - a
    cross = ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0]
    la, lb, lc = (np.linalg.norm(b - c, axis=1), np.linalg.norm(ac, axis=1), np.linalg.norm(ab, axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = la * lb * lc / (2.0 * np.abs(cross))
    local = spacing[tri].max(axis=1)
    keep = np.isfinite(radius) & (radius < CIRCUMRADIUS * local)
    tri = tri[keep]
    flip = cross[keep] < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


def _pca_plane(points: np.ndarray) -> np.ndarray:
    """Coordinates of the points in their best-fit plane, shape (k, 2)."""
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    return (points - c) @ vt[:2].T


def conformal_map(mesh: Mesh) -> np.ndarray:
    """Least-squares conformal map (Levy et al. 2002) of a triangle mesh to the plane, (n, 2).

    Two vertices far apart are pinned at their 3-D distance; vertices on no
    triangle get the mean of the others. For a developable (isometrically
    bent) sheet the map is its flat development, up to a similarity.
    """
    v, f = mesh.vertices, mesh.faces
    n = len(v)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e1 = p1 - p0
    l1 = np.linalg.norm(e1, axis=1)
    ok = l1 > 0
    x_axis = e1 / np.where(ok, l1, 1.0)[:, None]
    nrm = np.cross(e1, p2 - p0)
    area2 = np.linalg.norm(nrm, axis=1)
    ok &= area2 > 1e-12 * np.maximum(l1, 1e-300) ** 2
    y_axis = np.cross(nrm / np.where(area2 > 0, area2, 1.0)[:, None], x_axis)
    # local 2-D coordinates of the three corners: (0, 0), (l1, 0), (x2, y2)
    x2 = np.einsum("ij,ij->i", p2 - p0, x_axis)
    y2 = np.einsum("ij,ij->i", p2 - p0, y_axis)
    xs = np.c_[np.zeros(len(f)), l1, x2][ok]
    ys = np.c_[np.zeros(len(f)), np.zeros(len(f)), y2][ok]
    ff = f[ok]
    w = 1.0 / np.sqrt(area2[ok])
    rows, cols, vals = [], [], []
    m = len(ff)
    for j in range(3):  # W_j = (x_{j+2} - x_{j+1}) + i (y_{j+2} - y_{j+1})
        wr = (xs[:, (j + 2) % 3] - xs[:, (j + 1) % 3]) * w
        wi = (ys[:, (j + 2) % 3] - ys[:, (j + 1) % 3]) * w
        t = np.arange(m)
        # real part: wr u - wi v ; imaginary part: wi u + wr v
        rows += [t, t, m + t, m + t]
        cols += [ff[:, j], n + ff[:, j], ff[:, j], n + ff[:, j]]
        vals += [wr, -wi, wi, wr]
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(2 * m, 2 * n))
    used = np.zeros(n, bool)
    used[ff.ravel()] = True
    idx = np.flatnonzero(used)
    c = v[idx].mean(axis=0)
    axis = np.linalg.svd(v[idx] - c, full_matrices=False)[2][0]
    s = (v[idx] - c) @ axis
    i0, i1 = int(idx[np.argmin(s)]), int(idx[np.argmax(s)])
    pin = {i0: (0.0, 0.0), i1: (float(np.linalg.norm(v[i1] - v[i0])), 0.0)}
    fixed = np.zeros(2 * n, bool)
    x_fixed = np.zeros(2 * n)
    for i, (u0, v0) in pin.items():
        fixed[[i, n + i]] = True
        x_fixed[[i, n + i]] = (u0, v0)
    fixed |= np.r_[~used, ~used]
    free = np.flatnonzero(~fixed)
    Af = A[:, free]
    rhs = -(A[:, fixed] @ x_fixed[fixed])
    sol = spsolve((Af.T @ Af).tocsc(), Af.T @ rhs)
    x = x_fixed.copy()
    x[free] = sol
    uv = np.c_[x[:n], x[n:]]
    uv[~used] = uv[used].mean(axis=0)
    return uv


def mesh_points(points: np.ndarray, normals: Optional[np.ndarray] = None, name: str = "") -> Mesh:
    """The triangle mesh of a point cloud, every point a vertex in input order.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        The scan's points, mm.
    normals : ndarray, shape (n, 3), optional
        Their normals, when the file had them: the faces of each piece are
        oriented with them (otherwise towards its plane's normal).
    name : str

    Returns
    -------
    Mesh
        ``vertices`` are ``points`` exactly; faces per piece (pieces of fewer
        than 3 points, and points no kept triangle uses, are on no face).

    Raises
    ------
    InputError
        Fewer than :data:`MIN_POINTS` points.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if len(pts) < MIN_POINTS:
        raise InputError(f"point cloud {name or ''}: only {len(pts)} points; a scan needs at least {MIN_POINTS} "
                         "(check that the file holds the whole scan)")
    spacing = local_spacing(pts)
    if not np.all(spacing > 0):
        spacing = np.maximum(spacing, np.median(spacing[spacing > 0]) if np.any(spacing > 0) else 1.0)
    labels, k = point_pieces(pts, spacing)
    faces = []
    for i in range(k):
        idx = np.flatnonzero(labels == i)
        if len(idx) < 3:
            continue
        tri = _delaunay(_pca_plane(pts[idx]), spacing[idx])  # first mesh, in the piece's plane
        if len(tri) == 0:
            continue
        local = Mesh(pts[idx], tri)
        uv = conformal_map(local)
        sc = local_spacing(uv) if len(idx) > NEIGHBOURS else spacing[idx]
        tri = _delaunay(uv, sc)  # again in the developed shape
        if len(tri) == 0:
            continue
        fn = np.cross(pts[idx][tri[:, 1]] - pts[idx][tri[:, 0]], pts[idx][tri[:, 2]] - pts[idx][tri[:, 0]])
        ref = normals[idx].sum(axis=0) if normals is not None else _plane_normal(pts[idx])
        if float(fn.sum(axis=0) @ ref) < 0:
            tri = tri[:, [0, 2, 1]]
        faces.append(idx[tri])
    f = np.vstack(faces) if faces else np.zeros((0, 3), np.int64)
    return Mesh(pts, f, name)


def _plane_normal(points: np.ndarray) -> np.ndarray:
    """Unit normal of the best-fit plane, pointing to +z where it can (a deterministic side)."""
    n = np.linalg.svd(points - points.mean(axis=0), full_matrices=False)[2][2]
    j = int(np.argmax(np.abs(n)))
    return n if n[2] > 0 or (n[2] == 0 and n[j] > 0) else -n


def load_point_scan(path: Path | str) -> tuple[Mesh, dict]:
    """Read a point-cloud scan and mesh it: the mesh and what was read (for the input record).

    Raises InputError for a file that is not a point cloud, holds too few points or bad values.
    """
    from .io import read_points

    p = Path(path)
    pts, nrm, fmt = read_points(p)
    if len(pts) < MIN_POINTS:
        raise InputError(f"{p}: only {len(pts)} points; a scan needs at least {MIN_POINTS} (check that the file "
                         "holds the whole scan)")
    mesh = mesh_points(pts, nrm, name=p.stem)
    used = np.zeros(len(pts), bool)
    used[mesh.faces.ravel()] = True
    warnings = []
    if not used.all():
        warnings.append(f"{int((~used).sum())} points are on no triangle of the mesh built from the point cloud "
                        "(duplicates or isolated points); they are left out")
    report = {"path": str(p), "format": fmt, "n_vertices": len(pts), "n_faces": int(mesh.n_faces),
              "point_cloud": True, "normals": nrm is not None, "warnings": warnings,
              "meshed": "radius-graph pieces, Delaunay in each piece's conformal flattening"}
    return mesh, report
