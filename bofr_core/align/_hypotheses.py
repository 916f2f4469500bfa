"""Coarse hypotheses
=================

Area-weighted principal frames of a surface and the rigid poses that match
two of them (every proper sign flip; axis swaps where principal values are
close). See docs/align.md.
"""
from __future__ import annotations

import itertools

import numpy as np

from ..errors import InputError
from ..mesh import Mesh
from ._transforms import orthonormalise

EIGEN_CLOSE = 0.10
"""Principal values within this relative difference are treated as equal (axes may swap)."""


def surface_moments(mesh: Mesh) -> tuple[float, np.ndarray, np.ndarray]:
    """Area, area centroid and area covariance of a triangle surface.

    Uses the exact second moment of a uniform density over each triangle,
    ``A / 12 * (sum_i v_i v_i^T + 9 g g^T)`` (``g`` its centroid), so the
    result depends on the surface, not on how densely it is sampled.

    Returns
    -------
    area : float
        mm^2.
    centroid : ndarray, shape (3,)
    covariance : ndarray, shape (3, 3)
        mm^2.
    """
    v = mesh.vertices
    f = mesh.faces
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    areas = mesh.face_areas()
    total = float(areas.sum())
    if not np.isfinite(total) or total <= 0:
        raise InputError(f"mesh {mesh.name or '(unnamed)'} has no surface area: cannot align it")
    g = (a + b + c) / 3.0
    centroid = (areas[:, None] * g).sum(axis=0) / total
    # Shift first: second moments about the centroid keep the sums well conditioned.
    a, b, c, g = a - centroid, b - centroid, c - centroid, g - centroid
    second = np.einsum("i,ij,ik->jk", areas, a, a) + np.einsum("i,ij,ik->jk", areas, b, b)
    second += np.einsum("i,ij,ik->jk", areas, c, c) + 9.0 * np.einsum("i,ij,ik->jk", areas, g, g)
    cov = second / (12.0 * total)
    return total, centroid, 0.5 * (cov + cov.T)


def principal_frame(mesh: Mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-weighted principal axes of a surface.

    Returns
    -------
    centroid : ndarray, shape (3,)
    values : ndarray, shape (3,)
        Principal variances, descending, mm^2.
    axes : ndarray, shape (3, 3)
        Unit principal axes as columns, in the order of ``values``.
    """
    _, centroid, cov = surface_moments(mesh)
    w, V = np.linalg.eigh(cov)
    order = np.argsort(w)[::-1]
    return centroid, np.maximum(w[order], 0.0), V[:, order]


def _close_clusters(*value_sets: np.ndarray, tol: float = EIGEN_CLOSE) -> list[int]:
    """Cluster label per principal axis: consecutive values within ``tol`` (in any set) merge."""
    labels = [0, 0, 0]
    for k in (1, 2):
        close = any(abs(vs[k - 1] - vs[k]) <= tol * max(vs[k - 1], vs[k], 1e-300) for vs in value_sets)
        labels[k] = labels[k - 1] if close else labels[k - 1] + 1
    return labels


def coarse_hypotheses(
    scan_frame: tuple[np.ndarray, np.ndarray, np.ndarray],
    cad_frame: tuple[np.ndarray, np.ndarray, np.ndarray],
    tol: float = EIGEN_CLOSE,
) -> list[dict]:
    """Initial rigid poses from matched principal frames.

    Parameters
    ----------
    scan_frame, cad_frame : tuple
        ``(centroid, values, axes)`` from :func:`principal_frame`.
    tol : float
        Relative closeness of principal values below which axes may be permuted.

    Returns
    -------
    list of dict
        ``R`` (3, 3), ``t`` (3,), ``permutation`` and ``signs``: scan axis ``i``
        goes to ``signs[i]`` times CAD axis ``permutation[i]``. Only proper
        rotations (det +1).
    """
    cs, vs, Es = scan_frame
    cc, vc, Ec = cad_frame
    labels = _close_clusters(vs, vc, tol=tol)
    out = []
    for perm in itertools.permutations(range(3)):
        if any(labels[i] != labels[perm[i]] for i in range(3)):
            continue
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = Ec[:, list(perm)] @ np.diag(signs) @ Es.T
            if np.linalg.det(R) < 0:
                continue
            R = orthonormalise(R)
            out.append({"R": R, "t": cc - R @ cs, "permutation": list(perm), "signs": [int(s) for s in signs]})
    return out
