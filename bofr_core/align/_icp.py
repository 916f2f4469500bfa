"""Robust point-to-plane ICP
=========================

Point-to-plane rows along the CAD normal, plus in-surface rows towards the
contour for points that overhang it (they fix the in-plane pose of a flat
panel), Tukey weights, damped Gauss-Newton steps. The last few refinements on
every vertex are kept (keyed by the inputs' bytes): the boundary tie-break
refines again a runner-up the best fit has just refined the same way. See
docs/align.md.
"""
from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from typing import Optional

import numpy as np

from ..errors import InputError
from ..progress import CancelToken, check
from ..proximity import SurfaceQuery
from ._sample import weighted_median
from ._score import KAPPA
from ._transforms import orthonormalise

_TUKEY_C = 4.685  # 95 % efficiency constant of Tukey's biweight
_MAD_TO_SIGMA = 1.4826
_MAX_STEP_RAD = 0.25  # per-iteration rotation cap: keeps early Gauss-Newton steps sane
_MEMO: "OrderedDict[bytes, tuple]" = OrderedDict()  # inputs' digest -> answer (a few, most recent last)
_MEMO_SIZE = 4  # the best fit's winner and runner-up refinements, and a spare pair
_MEMO_LOCK = threading.Lock()


def _digest(P: np.ndarray, w: np.ndarray, R: np.ndarray, t: np.ndarray, query: SurfaceQuery,
            scalars: tuple) -> bytes:
    """SHA-1 of everything :func:`icp`'s answer depends on (the surface by its triangles and normals)."""
    h = hashlib.sha1(repr(scalars).encode())
    for a in (P, w, R, t, query.a, query.b, query.c, query.face_normals):
        a = np.ascontiguousarray(a, dtype=np.float64)
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.digest()


def icp(
    P: np.ndarray,
    w: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    query: SurfaceQuery,
    max_iter: int,
    tol_mm: float,
    scale_floor: float,
    cancel: Optional[CancelToken],
    cap: float = np.inf,
) -> tuple[np.ndarray, np.ndarray, int, float, np.ndarray]:
    """Robust point-to-plane ICP of points P (scan frame) onto the query surface.

    Parameters
    ----------
    P : ndarray, shape (k, 3)
        Scan points in the scan frame.
    w : ndarray, shape (k,)
        Their areas (mm^2).
    R, t : ndarray, shapes (3, 3) and (3,)
        Initial pose.
    query : SurfaceQuery
        The CAD surface.
    max_iter : int
    tol_mm : float
        Stop when an update moves the points by less than this (rotation times
        RMS radius plus translation).
    scale_floor : float
        Lower bound of the robust scale, mm.
    cancel : CancelToken or None
    cap : float
        Cap of the score contribution, for the initial one-way score.

    Returns
    -------
    R, t : ndarray
        Refined pose.
    iterations : int
    initial_one_way : float
        Area-mean anisotropic score term (scan -> surface) at the initial pose.
    distance : ndarray, shape (k,)
        Point-to-surface distances at the last query (the pose before the last
        update, which moved the points by less than ``tol_mm`` if converged).

    Notes
    -----
    The answer depends only on the arguments (``cancel`` aside), so the last
    :data:`_MEMO_SIZE` answers of uncapped calls (the refinements on every
    vertex) are kept and a repeated call returns a copy of its answer, bit for
    bit, after checking ``cancel``: :func:`~._tiebreak.break_tie` refines the
    best fit's runner-up exactly as :func:`~.best_fit.align_rigid` has just
    done (0.14 s of 0.9 s on the held-out flat panel of issue 11). The key is
    the bytes of the points, weights, pose, the query's triangles and normals
    (and its class), and the scalars; the query's ``k`` is not in it (speed
    only: the answers are exact either way).
    """
    if not np.isinf(cap):  # the hypothesis stage: never repeated
        return _icp(P, w, R, t, query, max_iter, tol_mm, scale_floor, cancel, cap)
    key = _digest(P, w, R, t, query, (type(query).__module__, type(query).__qualname__, int(max_iter),
                                      float(tol_mm), float(scale_floor)))
    with _MEMO_LOCK:  # alignments in several threads (the GUI) share the memo
        kept = _MEMO.get(key)
        if kept is not None:
            _MEMO.move_to_end(key)
    if kept is not None:
        check(cancel)
        R1, t1, it, initial, d = kept
        return R1.copy(), t1.copy(), it, initial, d.copy()
    out = _icp(P, w, R, t, query, max_iter, tol_mm, scale_floor, cancel, cap)
    with _MEMO_LOCK:
        _MEMO[key] = tuple(x.copy() if isinstance(x, np.ndarray) else x for x in out)
        while len(_MEMO) > _MEMO_SIZE:
            _MEMO.popitem(last=False)
    return out


def _icp(P: np.ndarray, w: np.ndarray, R: np.ndarray, t: np.ndarray, query: SurfaceQuery, max_iter: int,
         tol_mm: float, scale_floor: float, cancel: Optional[CancelToken], cap: float
         ) -> tuple[np.ndarray, np.ndarray, int, float, np.ndarray]:
    """:func:`icp` itself (not memoised)."""
    normals = query.face_normals
    it = 0
    initial = float("nan")
    d_last = np.zeros(len(P))
    for it in range(1, max_iter + 1):
        check(cancel)
        X = P @ R.T + t
        cq = query.closest(X)
        v = X - cq.points
        n = normals[cq.faces]
        rn = np.einsum("ij,ij->i", v, n)
        vt = v - rn[:, None] * n
        lt = np.linalg.norm(vt, axis=1)
        d_last = cq.distance
        if it == 1:
            e = np.minimum(np.sqrt(lt * lt + (rn / KAPPA) ** 2), cap)
            initial = float((w * e).sum() / w.sum())
        # Points beyond a boundary edge (closest point on the contour) also get
        # an in-surface row along the direction to the contour; it is linear
        # in the in-plane motion, unlike the distance itself, which is flat in
        # that direction when the point also sits off the surface (sag).
        eps = 1e-9 * (1.0 + float(np.abs(X).max()))
        side = lt > eps
        tdir = vt[side] / lt[side, None]
        sigma = max(_MAD_TO_SIGMA * weighted_median(cq.distance, w), scale_floor)
        ct = _TUKEY_C * sigma
        rows_x = np.concatenate([X, X[side]])
        rows_m = np.concatenate([n, tdir])
        r = np.concatenate([rn, lt[side]])
        u = np.abs(r) / ct
        ww = np.concatenate([w, w[side]]) * np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)
        if not np.any(ww > 0):
            break
        c0 = (w[:, None] * X).sum(axis=0) / w.sum()
        Xc = rows_x - c0
        L = float(np.sqrt((ww * (Xc * Xc).sum(axis=1)).sum() / ww.sum())) or 1.0
        J = np.hstack([np.cross(Xc, rows_m) / L, rows_m])  # rotation columns scaled to mm
        A = (J * ww[:, None]).T @ J
        b = -(J * ww[:, None]).T @ r
        # Damping: a direction no point constrains (in-plane sliding of a flat
        # panel whose contour already fits) gets no step instead of noise.
        A += (1e-9 * np.trace(A) / 6.0 + 1e-300) * np.eye(6)
        x = np.linalg.solve(A, b)
        omega = x[:3] / L
        delta = x[3:]
        ang = float(np.linalg.norm(omega))
        if ang > _MAX_STEP_RAD:
            omega *= _MAX_STEP_RAD / ang
            ang = _MAX_STEP_RAD
        K = np.array([[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]])
        Ri = orthonormalise(np.eye(3) + K)
        R = orthonormalise(Ri @ R)
        t = Ri @ (t - c0) + c0 + delta
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise InputError("rigid alignment diverged (non-finite pose); check the meshes")
        if ang * L + float(np.linalg.norm(delta)) < tol_mm:
            break
    return R, t, it, initial, d_last
