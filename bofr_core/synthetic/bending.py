"""Bending
=======

Isometric (developable) embeddings of the flat sheet: the nominal shape
(flat or a cylinder) and the free state under gravity, a beam-moment
curvature scaled to the case's sag and placed on its supports.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
from scipy.integrate import cumulative_simpson
from scipy.interpolate import CubicHermiteSpline

from .designs import BendSpec, Design


class Embedding:
    """Isometric map of the developed sheet (u, v, n) into 3D.

    A bend along the in-plane direction ``d`` (angle ``phi``): s = uv . d,
    t = uv . d_perp; point = X(s) d + t d_perp + Z(s) e_z + n N(s) with
    N = -sin(theta) d + cos(theta) e_z. No curve means the identity (flat).
    """

    def __init__(self, phi_deg: float = 0.0, s: Optional[np.ndarray] = None, theta: Optional[np.ndarray] = None,
                 X: Optional[np.ndarray] = None, Z: Optional[np.ndarray] = None,
                 kappa: Optional[np.ndarray] = None) -> None:
        a = np.deg2rad(phi_deg)
        self.d2 = np.array([np.cos(a), np.sin(a)])
        self.p2 = np.array([-np.sin(a), np.cos(a)])
        self.d3 = np.array([self.d2[0], self.d2[1], 0.0])
        self.p3 = np.array([self.p2[0], self.p2[1], 0.0])
        self.flat = s is None
        if not self.flat:
            self.s, self.theta, self.X, self.Z, self.kappa = s, theta, X, Z, kappa
            self._X = CubicHermiteSpline(s, X, np.cos(theta))
            self._Z = CubicHermiteSpline(s, Z, np.sin(theta))
            self._T = CubicHermiteSpline(s, theta, kappa)

    def curve(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """X, Z and theta at s, each shape (k,)."""
        s = np.asarray(s, float)
        if self.flat:
            return s.copy(), np.zeros_like(s), np.zeros_like(s)
        if s.min() < self.s[0] or s.max() > self.s[-1]:
            raise RuntimeError("point outside the bending grid")
        return self._X(s), self._Z(s), self._T(s)

    def map(self, uv: np.ndarray, n: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
        """3D points and unit normals of sheet points, shapes (k, 3) and (k, 3)."""
        uv = np.asarray(uv, float)
        n = np.zeros(len(uv)) if n is None else np.asarray(n, float)
        if self.flat:
            pts = np.c_[uv, n]
            nrm = np.tile([0.0, 0.0, 1.0], (len(uv), 1))
            return pts, nrm
        s, t = uv @ self.d2, uv @ self.p2
        X, Z, th = self.curve(s)
        nrm = -np.sin(th)[:, None] * self.d3 + np.cos(th)[:, None] * np.array([0.0, 0.0, 1.0])
        pts = X[:, None] * self.d3 + t[:, None] * self.p3 + Z[:, None] * np.array([0.0, 0.0, 1.0])
        return pts + n[:, None] * nrm, nrm

    def push(self, uv: np.ndarray, w: np.ndarray) -> np.ndarray:
        """3D tangent vectors of in-plane directions w (k, 2) at uv (k, 2), shape (k, 3)."""
        uv = np.atleast_2d(np.asarray(uv, float))
        w = np.atleast_2d(np.asarray(w, float))
        if self.flat:
            return np.c_[w, np.zeros(len(w))]
        _, _, th = self.curve(uv @ self.d2)
        ts = np.cos(th)[:, None] * self.d3 + np.sin(th)[:, None] * np.array([0.0, 0.0, 1.0])
        return (w @ self.d2)[:, None] * ts + (w @ self.p2)[:, None] * self.p3


def _integrate_curve(s: np.ndarray, kappa: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """theta = int kappa, X = s0 + int cos(theta), Z = int sin(theta) (cumulative Simpson)."""
    theta = cumulative_simpson(kappa, x=s, initial=0.0)
    X = s[0] + cumulative_simpson(np.cos(theta), x=s, initial=0.0)
    Z = cumulative_simpson(np.sin(theta), x=s, initial=0.0)
    return theta, X, Z


def _rigid2(theta, X, Z, alpha, tx, tz):
    c, s_ = np.cos(alpha), np.sin(alpha)
    return theta + alpha, c * X - s_ * Z + tx, s_ * X + c * Z + tz


def _moment(s: np.ndarray, lo: float, hi: float, bend: BendSpec) -> np.ndarray:
    """Bending moment of a uniformly loaded beam on [lo, hi] (sagging > 0), shape (k,)."""
    sc = np.clip(s, lo, hi)
    if bend.profile == "cantilever":  # clamp at hi, free end at lo
        return -0.5 * (sc - lo) ** 2
    a = lo + bend.supports[0] * (hi - lo)
    b = lo + bend.supports[1] * (hi - lo)
    rb = 0.5 * ((hi - a) ** 2 - (lo - a) ** 2) / (b - a)
    ra = (hi - lo) - rb
    return ra * np.maximum(sc - a, 0.0) + rb * np.maximum(sc - b, 0.0) - 0.5 * (sc - lo) ** 2


class Bender:
    """Builds nominal and free-state embeddings of one design."""

    def __init__(self, design: Design, uv_extent: np.ndarray) -> None:
        self.design = design
        self.phi = design.bend.angle_deg if design.radius is None else 0.0
        d2 = np.array([np.cos(np.deg2rad(self.phi)), np.sin(np.deg2rad(self.phi))])
        sv = uv_extent @ d2
        self.lo, self.hi = float(sv.min()), float(sv.max())
        n = int(np.ceil((self.hi - self.lo + 20.0) / 0.1)) // 2 * 2 + 1
        self.s = np.linspace(self.lo - 10.0, self.hi + 10.0, n)
        self.kappa0 = 0.0 if design.radius is None else -1.0 / design.radius
        self.m = _moment(self.s, self.lo, self.hi, design.bend)
        self.nominal = self._nominal()

    def _nominal(self) -> Embedding:
        if self.design.radius is None:
            return Embedding(0.0)
        kappa = np.full_like(self.s, self.kappa0)
        th, X, Z = _integrate_curve(self.s, kappa)
        # crest of the cylinder at the middle of the part, horizontal there
        mid = 0.5 * (self.lo + self.hi)
        e = Embedding(self.phi, self.s, th, X, Z, kappa)
        Xm, Zm, Tm = e.curve(np.array([mid]))
        c, s_ = np.cos(-Tm[0]), np.sin(-Tm[0])
        th, X, Z = _rigid2(th, X, Z, -Tm[0], mid - (c * Xm[0] - s_ * Zm[0]), -(s_ * Xm[0] + c * Zm[0]))
        return Embedding(self.phi, self.s, th, X, Z, kappa)

    def _nominal_curve(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.design.radius is None:
            s = np.asarray(s, float)
            return s.copy(), np.zeros_like(s), np.zeros_like(s)
        return self.nominal.curve(s)

    def free(self, scale: float) -> Embedding:
        """Free-state embedding for curvature kappa0 + scale * M(s), placed on its supports."""
        kappa = self.kappa0 + scale * self.m
        th, X, Z = _integrate_curve(self.s, kappa)
        raw = Embedding(self.phi, self.s, th, X, Z, kappa)
        bend = self.design.bend
        if bend.profile == "cantilever":
            sc = np.array([self.hi])
            Xf, Zf, Tf = raw.curve(sc)
            Xn, Zn, Tn = self._nominal_curve(sc)
            alpha = Tn[0] - Tf[0]
            c, s_ = np.cos(alpha), np.sin(alpha)
            tx = Xn[0] - (c * Xf[0] - s_ * Zf[0])
            tz = Zn[0] - (s_ * Xf[0] + c * Zf[0])
        else:
            sab = self.lo + np.asarray(bend.supports) * (self.hi - self.lo)
            Xf, Zf, _ = raw.curve(sab)
            Xn, Zn, _ = self._nominal_curve(sab)
            alpha = np.arctan2(Zn[1] - Zn[0], Xn[1] - Xn[0]) - np.arctan2(Zf[1] - Zf[0], Xf[1] - Xf[0])
            c, s_ = np.cos(alpha), np.sin(alpha)
            mxf, mzf = 0.5 * (Xf[0] + Xf[1]), 0.5 * (Zf[0] + Zf[1])
            tx = 0.5 * (Xn[0] + Xn[1]) - (c * mxf - s_ * mzf)
            tz = 0.5 * (Zn[0] + Zn[1]) - (s_ * mxf + c * mzf)
        th, X, Z = _rigid2(th, X, Z, alpha, tx, tz)
        return Embedding(self.phi, self.s, th, X, Z, kappa)

    def solve(self, uv: np.ndarray, n: np.ndarray, target: float) -> tuple[Embedding, float, float]:
        """Curvature scale whose max deflection over the points equals target (mm)."""
        p0, _ = self.nominal.map(uv, n)
        mref = float(np.abs(self.m).max())
        scale = target / (0.1 * mref * (self.hi - self.lo) ** 2)  # small-deflection guess
        for _ in range(30):
            emb = self.free(scale)
            sag = float(np.linalg.norm(emb.map(uv, n)[0] - p0, axis=1).max())
            if abs(sag / target - 1.0) < 1e-9:
                break
            scale *= target / sag
        return emb, scale, sag
