"""Checking and repairing a parsed mesh
====================================

:func:`_assemble` turns what a reader parsed into a :class:`~bofr_core.mesh.Mesh`
and its :class:`ValidationReport`: polygons are fan-triangulated, degenerate and
duplicate faces dropped, and every repair is reported as a warning. Anything
that makes the mesh unusable raises :class:`~bofr_core.errors.InputError`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..mesh import Mesh
from ._common import EXPORT_AGAIN, MAX_COORD_MM, MAX_SIZE_MM, MIN_SIZE_MM, ValidationReport, _Raw


def _assemble(p: Path, raw: _Raw) -> tuple[Mesh, ValidationReport]:
    """Check and repair a parsed file; build the mesh and its report."""
    v, counts, flat = raw.vertices, raw.counts.astype(np.int64), raw.flat.astype(np.int64)
    n = len(v)
    rep = ValidationReport(path=str(p), format=raw.fmt, ignored_cells=raw.ignored_cells)
    if n == 0:
        raise InputError(f"{p}: the file contains no vertices (empty mesh); re-export the surface")
    _check_coordinates(p, v)
    if len(counts) == 0:
        raise InputError(f"{p}: no faces: this is a point cloud of {n} points, and BOFR needs a "
                         "triangulated surface; mesh it first (e.g. MeshLab's Screened Poisson "
                         "surface reconstruction) and export the mesh")
    # The readers check this; a last guard for _fan (bounded sizes first, so the sum cannot wrap).
    if counts.min() < 0 or counts.max() > len(flat) or int(counts.sum()) != len(flat):
        raise InputError(f"{p}: the polygon sizes do not match the list of vertex indices; {EXPORT_AGAIN}")
    oob = np.flatnonzero((flat < 0) | (flat >= n))
    if len(oob):
        face = int(np.searchsorted(np.cumsum(counts), oob[0], side="right"))
        raise InputError(f"{p}: {len(oob)} face indices are out of range (first: face {face} refers "
                         f"to vertex {flat[oob[0]]}, but the vertices are numbered 0..{n - 1}); "
                         "the file is corrupt: re-export it")
    tris, rep.polygons_triangulated, short = _fan(counts, flat)
    if rep.polygons_triangulated:
        rep.warnings.append(f"{rep.polygons_triangulated} polygons with more than 3 vertices were "
                            "fan-triangulated")
    if raw.ignored_cells:
        rep.warnings.append(f"{raw.ignored_cells} line or point cells were ignored "
                            "(only triangles and polygons are used)")

    a, b, c = v[tris[:, 0]], v[tris[:, 1]], v[tris[:, 2]]
    twice_area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest2 = np.max([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)], axis=0)
    # Relative test: the triangle is flat to round-off (covers repeated indices too).
    degenerate = twice_area <= 1e-12 * longest2
    rep.degenerate_faces = int(degenerate.sum()) + short
    tris = tris[~degenerate]
    if rep.degenerate_faces:
        rep.warnings.append(f"{rep.degenerate_faces} degenerate faces (repeated vertex or zero area) "
                            "were dropped")
    if len(tris) == 0:
        raise InputError(f"{p}: all {len(counts)} faces are degenerate (zero area); "
                         "BOFR needs a triangulated surface: re-export or re-mesh it")
    first, _ = _unique_rows(np.sort(tris, axis=1), n)
    rep.duplicate_faces = len(tris) - len(first)
    if rep.duplicate_faces:
        tris = tris[np.sort(first)]
        rep.warnings.append(f"{rep.duplicate_faces} duplicate faces (same three vertices) were dropped")

    edges = np.sort(np.vstack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    _, inv = _unique_rows(edges, n)
    rep.nonmanifold_edges = int((np.bincount(inv) > 2).sum())
    if rep.nonmanifold_edges:
        rep.warnings.append(f"{rep.nonmanifold_edges} non-manifold edges (shared by more than two "
                            "faces); results near them may be unreliable")
    rep.unreferenced_vertices = int((np.bincount(tris.ravel(), minlength=n) == 0).sum())
    if rep.unreferenced_vertices:
        rep.warnings.append(f"{rep.unreferenced_vertices} vertices are not used by any face; they were "
                            "kept so that vertex numbers match the file")

    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    rep.bbox_diagonal_mm = diag
    if diag < MIN_SIZE_MM:
        rep.warnings.append(f"the part is only {diag:.4g} mm across: is the file in metres or inches? "
                            "BOFR expects millimetres")
    elif diag > MAX_SIZE_MM:
        rep.warnings.append(f"the part is {diag:.4g} mm across: is the file in micrometres? "
                            "BOFR expects millimetres")
    mesh = Mesh(v, tris, name=p.stem, point_data=raw.point_data)
    rep.n_vertices, rep.n_faces = mesh.n_vertices, mesh.n_faces
    return mesh, rep


def _check_coordinates(p: Path, v: np.ndarray) -> None:
    """Refuse non-finite and absurdly large coordinates (one message, before any arithmetic)."""
    bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
    if len(bad):
        raise InputError(f"{p}: {len(bad)} vertices have NaN or infinite coordinates "
                         f"(first: vertex {bad[0]}); repair or re-export the mesh")
    huge = np.flatnonzero(np.abs(v).max(axis=1) > MAX_COORD_MM)
    if len(huge):
        x = float(np.abs(v[huge[0]]).max())
        raise InputError(f"{p}: {len(huge)} vertices lie absurdly far out (first: vertex {huge[0]}, "
                         f"a coordinate of {x:.3g} mm, beyond {MAX_COORD_MM:.0e} mm); "
                         f"{EXPORT_AGAIN}")


def _fan(counts: np.ndarray, flat: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Fan-triangulate polygons given as counts (m,) and flat indices.

    Returns triangles (t, 3), the number of polygons with > 3 vertices and the
    number with < 3 (which produce no triangle).
    """
    if np.all(counts == 3):
        return flat.reshape(-1, 3), 0, 0
    starts = np.cumsum(counts) - counts
    ntri = np.maximum(counts - 2, 0)
    poly = np.repeat(np.arange(len(counts)), ntri)
    j = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    s = starts[poly]
    tris = np.column_stack([flat[s], flat[s + j], flat[s + j + 1]])
    return tris, int((counts > 3).sum()), int((counts < 3).sum())


def _unique_rows(a: np.ndarray, n: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """First-occurrence indices and inverse of the unique rows of a 2-D array.

    Rows of indices below ``n`` are packed into one int64 when they fit (much
    faster to sort); otherwise rows are compared as raw bytes.
    """
    a = np.ascontiguousarray(a)
    if n and a.dtype.kind == "i" and float(n) ** a.shape[1] < 2.0 ** 62:
        key = np.zeros(len(a), dtype=np.int64)
        for j in range(a.shape[1]):
            key = key * n + a[:, j]
    else:
        key = a.view(np.dtype((np.void, a.dtype.itemsize * a.shape[1]))).ravel()
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    return first, inv.ravel()
