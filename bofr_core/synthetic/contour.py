"""Contour geometry
================

Straight and circular contour pieces in the sheet's flat (u, v) domain and
the closed counter-clockwise outline built from polygon corners, fillets
and edge bulges.
"""
from __future__ import annotations

from typing import Optional, Sequence, Union

import numpy as np

from .designs import CHORD_TOL_MM


class Line:
    kind = "line"

    def __init__(self, p0: Sequence[float], p1: Sequence[float]) -> None:
        self.p0 = np.asarray(p0, float)
        self.p1 = np.asarray(p1, float)
        self.length = float(np.linalg.norm(self.p1 - self.p0))
        self._t = (self.p1 - self.p0) / self.length

    def point(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, float)
        return self.p0 + (s / self.length)[:, None] * (self.p1 - self.p0)

    def tangent(self, s: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self._t, (len(np.atleast_1d(s)), 2)).copy()

    def spacing(self, h: float) -> float:
        return h


class Arc:
    kind = "arc"

    def __init__(self, centre: Sequence[float], radius: float, a0: float, sweep: float) -> None:
        self.centre = np.asarray(centre, float)
        self.radius = float(radius)
        self.a0 = float(a0)
        self.sweep = float(sweep)  # signed: > 0 counter-clockwise (convex for a CCW contour)
        self.length = self.radius * abs(self.sweep)

    def _angle(self, s: np.ndarray) -> np.ndarray:
        return self.a0 + np.sign(self.sweep) * np.asarray(s, float) / self.radius

    def point(self, s: np.ndarray) -> np.ndarray:
        a = self._angle(s)
        return self.centre + self.radius * np.c_[np.cos(a), np.sin(a)]

    def tangent(self, s: np.ndarray) -> np.ndarray:
        a = self._angle(s)
        return np.sign(self.sweep) * np.c_[-np.sin(a), np.cos(a)]

    def spacing(self, h: float) -> float:
        # chord deviation r (1 - cos(dphi / 2)) ~ L^2 / (8 r) <= CHORD_TOL_MM
        return min(h, float(np.sqrt(8.0 * self.radius * CHORD_TOL_MM)))


def normal_out(seg: Union[Line, Arc], s: np.ndarray) -> np.ndarray:
    """Outward in-plane normal of a counter-clockwise contour, shape (k, 2)."""
    t = seg.tangent(s)
    return np.c_[t[:, 1], -t[:, 0]]


def arc_bulge(p0: np.ndarray, p1: np.ndarray, sagitta: float) -> Arc:
    """Arc from p0 to p1 bulging outward (sagitta > 0) or inward (< 0) of a CCW contour."""
    chord = p1 - p0
    c = float(np.linalg.norm(chord))
    b = abs(sagitta)
    r = (c * c / 4.0 + b * b) / (2.0 * b)
    n_out = np.array([chord[1], -chord[0]]) / c
    mid = 0.5 * (p0 + p1)
    centre = mid - np.sign(sagitta) * (r - b) * n_out
    half = np.arctan2(c / 2.0, r - b)
    a0 = float(np.arctan2(*(p0 - centre)[::-1]))
    return Arc(centre, r, a0, np.sign(sagitta) * 2.0 * half)


def outline(corners: Sequence[Sequence[float]], fillets: Optional[dict] = None,
             bulges: Optional[dict] = None) -> tuple[list, list[int]]:
    """Closed CCW contour from polygon corners, corner fillets and edge bulges.

    Parameters
    ----------
    corners : sequence of (2,)
        Polygon corners, counter-clockwise, convex where filleted.
    fillets : dict int -> float
        Corner index -> fillet radius (both adjacent sides must be straight).
    bulges : dict int -> float
        Side index (corner i -> i+1) -> sagitta of a circular arc, mm
        (> 0 outward, < 0 inward).

    Returns
    -------
    segments : list of Line / Arc
        Contour pieces in order.
    side_seg : list of int
        Segment index of each polygon side.
    """
    P = np.asarray(corners, float)
    k = len(P)
    fillets = fillets or {}
    bulges = bulges or {}
    cut: dict[int, tuple[np.ndarray, np.ndarray, Arc]] = {}
    for i, rho in fillets.items():
        if bulges.get((i - 1) % k, 0.0) or bulges.get(i, 0.0):
            raise RuntimeError(f"fillet at corner {i} needs straight neighbours (a design error)")
        a = P[i] - P[i - 1]
        a /= np.linalg.norm(a)
        b = P[(i + 1) % k] - P[i]
        b /= np.linalg.norm(b)
        delta = float(np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b))  # left turn > 0
        if delta <= 0:
            raise RuntimeError(f"fillet at corner {i}: corner is not convex (a design error)")
        d = rho * np.tan(delta / 2.0)
        t1, t2 = P[i] - a * d, P[i] + b * d
        centre = t1 + rho * np.array([-a[1], a[0]])
        a0 = float(np.arctan2(*(t1 - centre)[::-1]))
        cut[i] = (t1, t2, Arc(centre, rho, a0, delta))
    segs: list = []
    side_seg: list[int] = []
    for i in range(k):
        j = (i + 1) % k
        p0 = cut[i][1] if i in cut else P[i]
        p1 = cut[j][0] if j in cut else P[j]
        side_seg.append(len(segs))
        segs.append(arc_bulge(p0, p1, bulges[i]) if bulges.get(i, 0.0) else Line(p0, p1))
        if j in cut:
            segs.append(cut[j][2])
    return segs, side_seg
