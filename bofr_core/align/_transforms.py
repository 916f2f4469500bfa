"""Rigid transforms
================

Homogeneous 4x4 transforms, the nearest proper rotation and rotation angles.
"""
from __future__ import annotations

import numpy as np


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a homogeneous transform to points.

    Parameters
    ----------
    T : ndarray, shape (4, 4)
        ``x' = T[:3, :3] @ x + T[:3, 3]``.
    points : ndarray, shape (k, 3)

    Returns
    -------
    ndarray, shape (k, 3)
    """
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return p @ T[:3, :3].T + T[:3, 3]


def homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4x4 transform ``x -> R @ x + t``, shape (4, 4)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def orthonormalise(M: np.ndarray) -> np.ndarray:
    """Nearest proper rotation to M (polar factor by SVD), shape (3, 3)."""
    U, _, Vt = np.linalg.svd(M)
    if np.linalg.det(U @ Vt) < 0:
        U[:, -1] *= -1.0
    return U @ Vt


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle of the relative rotation ``Ra^T Rb``, degrees in [0, 180]."""
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
